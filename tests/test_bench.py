"""The benchmark suite's own machinery: lifecycle, native baseline, records, model,
compare, table and plots.  Tiny sizes; no timing is asserted (the machine is shared)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lscem import params as lscem_params

from lscem.bench import lifecycle, model, records
from lscem.bench.benchmarks import Context, NativeBench, RenderBench
from lscem.bench.lifecycle import PairedBench, run_benchmark
from lscem.bench.native import cpu_flags

TINY = dict(shape=(6, 24, 20), size=(16, 12))


@pytest.fixture(scope="module")
def ctx(runtime):
    return Context(runtime=runtime, validate_budget=None)


@pytest.fixture(scope="module")
def native(ctx):
    from lscem.bench.native import NativeUnavailable

    try:
        return ctx.native()
    except NativeUnavailable as e:
        pytest.skip(str(e))


class _Wrong(RenderBench):
    """A renderer whose output is deliberately off by 1% of the value range."""

    def execute(self):
        o = super().execute()
        p = o.output.copy()
        p[..., 0] += 0.01 * 4095
        o.output = p
        o.extra["frame"].partial = p
        return o


@pytest.mark.parametrize("mode", ["mip", "nearest", "alpha"])
@pytest.mark.parametrize("variant,layout", [("ndrange", "cubic"), ("pipeline", "linear")])
def test_lifecycle_validates_and_times(ctx, mode, variant, layout):
    b = RenderBench(ctx, variant=variant, layout=layout, mode=mode, **TINY)
    e = run_benchmark(b, reps=2, warmup=0)
    assert e["status"] == "ok", e
    assert e["validation"]["ok"] and e["validation"]["error"] <= e["validation"]["tolerance"]
    assert len(e["reps"]) == 2 and e["min"] <= e["median"] <= e["max"]
    assert e["samples"] > 0 and e["defines"]["MODE"] == mode
    assert set(e["model"]) == set(model.TARGETS)


def test_wrong_result_is_flagged_and_not_timed(ctx):
    e = run_benchmark(_Wrong(ctx, mode="mip", **TINY), reps=3, warmup=1)
    assert e["status"] == "invalid"
    assert e["reps"] == [] and e["median"] is None
    assert not e["validation"]["ok"] and e["validation"]["error"] > lifecycle.TOL_REL


def test_wrong_alpha_is_flagged():
    ref = np.zeros((3, 4, 4))
    ref[..., 3] = 0.5
    got = ref.copy()
    assert lifecycle.compare_partials("alpha", got, ref, np.uint16).ok
    got[1, 2, 3] += 0.01
    assert not lifecycle.compare_partials("alpha", got, ref, np.uint16).ok
    mip = np.zeros((2, 2, 4))
    mip[..., 1] = 5
    bad = mip.copy()
    bad[0, 0, 1] = 4                        # one ray with another sample count
    assert not lifecycle.compare_partials("mip", bad, mip, np.uint16).ok
    assert lifecycle.compare_partials("mip", bad, mip, np.uint16, strict_counts=False).ok


def test_nearest_hits_on_another_sample_count_as_flips():
    """A hit one sample later (value within rounding of the threshold one sample
    earlier) is a flip of which sample is hit: a few pass, their values not compared;
    many fail; a wrong value on the same sample fails."""
    dt = 1.25
    ref = np.zeros((40, 50, 4))
    ref[..., 0] = 1000.0                     # value at the hit
    ref[..., 1] = 7 * dt                     # depth: sample 7
    ref[..., 2] = 1.0
    got = ref.copy()
    assert lifecycle.compare_partials("nearest", got, ref, np.uint16).ok
    got[3, 4, :2] = (600.0, 6 * dt)          # one ray hits sample 6: 1 of 2000 rays
    v = lifecycle.compare_partials("nearest", got, ref, np.uint16)
    assert v.ok and v.details["moved_hits"] == 1 and v.details["flips"] == 0
    got[:2, :, :2] = (600.0, 6 * dt)         # 100 rays: 5 %
    v = lifecycle.compare_partials("nearest", got, ref, np.uint16)
    assert not v.ok and v.details["moved_hits"] >= 100
    got = ref.copy()
    got[5, 5, 0] += 10.0                     # the same sample, another value
    assert not lifecycle.compare_partials("nearest", got, ref, np.uint16).ok
    got = ref.copy()
    got[5, 5, 1] += 1e-6 * got[5, 5, 1]      # float32 rounding of the same depth
    assert lifecycle.compare_partials("nearest", got, ref, np.uint16).details["moved_hits"] == 0


def test_row_stride_is_power_of_two():
    assert lifecycle.row_stride(100, 64, None) == 1
    assert lifecycle.row_stride(100, 64, 1000) == 1
    assert lifecycle.row_stride(10_000, 64, 1000) == 16


def test_row_subsampled_validation_matches_full(ctx):
    """Every k-th row validated against a k-row reference gives the full frame's rows."""
    b = RenderBench(ctx, mode="mip", shape=(6, 24, 20), size=(16, 16))
    b.generate()
    o = b.execute()
    ctx.validate_budget = 1
    try:
        v = b.validate(o)
    finally:
        ctx.validate_budget = None
    assert v.ok and v.details["row_stride"] >= 2
    assert v.details["rows_validated"] == -(-16 // v.details["row_stride"])


@pytest.mark.parametrize("dtype", ["uint8", "uint16", "float32"])
@pytest.mark.parametrize("mode,ert", [("mip", None), ("alpha", None), ("alpha", 2.0)])
@pytest.mark.parametrize("vectorised,narrow", [(True, False), (True, True), (False, False)])
def test_native_matches_reference(ctx, native, dtype, mode, ert, vectorised, narrow):
    b = NativeBench(ctx, mode=mode, dtype=dtype, vectorised=vectorised, ert=ert,
                    shape=(7, 21, 19), size=(13, 11), rotate=(-35, 25, 10), narrow=narrow)
    e = run_benchmark(b, reps=1, warmup=0)
    assert e["status"] == "ok", e
    assert e["validation"]["ok"]
    # the widest path the CPU has: AVX-512 where it has AVX-512F
    flags = cpu_flags()
    want = ("avx512-gather-16" if {"avx512f", "avx2", "fma"} <= flags
            else "avx2-gather-8" if {"avx2", "fma"} <= flags else "generic-8")
    assert e["native"]["isa"] == want


def test_native_paths_agree_bit_for_bit(ctx, native):
    """16-lane AVX-512, 8-lane AVX2 (or generic) and scalar: the same operations in the
    same order, so the same bits."""
    import lscem

    vol = lscem.phantom((9, 40, 37))
    g = lscem.ray_geometry(lscem.View(rotate=(25, -30, 15), size=(45, 31)), vol.shape,
                           (3.0, 0.5, 0.5))
    buf = native.prepare(vol)
    outs = [native.render(buf, g, "mip", vectorised=v, narrow=nw)[0]
            for v, nw in ((True, False), (True, True), (False, False))]
    for o in outs[1:]:
        np.testing.assert_array_equal(o, outs[0])


def test_native_equals_ndrange_linear(ctx, native):
    """Same rays and sample counts; values within float32 march rounding."""
    rb = RenderBench(ctx, variant="ndrange", layout="linear", mode="mip", **TINY)
    nb = NativeBench(ctx, mode="mip", **TINY)
    rb.generate()
    nb.generate()
    a, b = rb.execute().output, nb.execute().output
    np.testing.assert_array_equal(a[..., 1], b[..., 1])
    np.testing.assert_allclose(a[..., 0], b[..., 0], rtol=0, atol=2e-5 * 4095)


def test_paired_bench(ctx, native):
    p = PairedBench(RenderBench(ctx, mode="mip", **TINY), NativeBench(ctx, mode="mip", **TINY),
                    "goal/test")
    e = run_benchmark(p, reps=2, warmup=0)
    assert e["status"] == "ok", e
    assert e["unit"] == "A/B time ratio"
    assert all(r > 0 for r in e["reps"])
    assert e["a_samples"] > 0


def test_model_hand_computed():
    t = model.Target(name="t", preset="stratix10", board="b", clock_mhz=200.0, bus_bits=512,
                     ports=2, port_gbps=10.0, efficiency=0.5, latencies={"fadd": 3, "fmadd": 4},
                     lanes=2, fill_cycles=100)
    # mip, fixed march: II 1; 100 + (1e6 + 5e3 empty packets * 1 iteration) / (2 lanes * 4 CUs)
    p = model.predict(t, samples=1_000_000, rays=10_000, mode="mip", layout="cubic",
                      dtype="uint16", num_cu=4, empty_packets=5000)
    assert p["ii"] == 1 and p["march"] == "fixed"
    assert p["cycles"] == pytest.approx(100 + 1_005_000 / 8)
    assert p["compute_s"] == pytest.approx(p["cycles"] / 200e6)
    # cubic uint16: 16 bytes in one 512-bit word; 1e6 words * 64 B / (2 * 10 GB/s * 0.5)
    assert p["words_per_sample"] == 1
    assert p["memory_s"] == pytest.approx(64e6 / 10e9)
    assert p["bound"] == "memory" and p["frame_s"] == pytest.approx(6.4e-3)
    assert p["msamples_per_s"] == pytest.approx(1e6 / 6.4e-3 / 1e6)
    assert p["fps"] == pytest.approx(1 / 6.4e-3)
    # alpha: COMPOSITE's II is the target's fmadd latency; the float march's MARCH an fadd
    lin = model.predict(t, samples=1_000_000, rays=10_000, mode="alpha", layout="linear",
                        dtype="float32", num_cu=4)
    assert lin["words_per_sample"] == 8 and lin["ii"] == 4
    assert lin["cycles"] == pytest.approx(100 + 4e6 / 8)
    avg_float = model.predict(t, samples=1_000_000, rays=10_000, mode="mip", layout="cubic",
                              dtype="uint16", num_cu=4, march="float")
    assert avg_float["ii"] == 3
    assert model.words_per_sample("cubic", "float32", 256) == 1
    assert model.words_per_sample("cubic", "float32", 128) == 2
    assert "stratix10" in model.assumptions_table() and "alveo-u280" in model.assumptions_table()


def test_model_reads_the_kernels_loop_table():
    """The II and the words per sample come from kernels/raycast_pipeline.loops.json."""
    t = model.TARGETS["stratix10"]
    for mode, want in (("mip", 1), ("minip", 1), ("nearest", 1), ("average", 4), ("alpha", 4)):
        assert model.frame_ii(t, mode, "fixed") == want
    assert model.frame_ii(t, "mip", "float") == t.latencies["fadd"]
    table = model.loops()
    assert {r["label"] for r in table["loops"]} == {"SETUP_RAYS", "MARCH", "COMPOSITE", "WRITE"}
    assert model.words_per_sample("linear", "uint16", 512) == \
        table["loops"][1]["memory"]["volume_reads_per_lane"]["linear"]
    assert t.num_lanes() == lscem_params.resolve("stratix10")["LANES"]


def _fake(name, reps, **extra):
    e = {"name": name, "kind": "render", "group": "matrix", "label": "x", "params": {},
         "metric": "kernel_ms", "unit": "ms", "status": "ok", "reps": reps,
         "validation": {"error": 0.0}, **lifecycle.summarise(reps)}
    e.update(extra)
    return e


def test_compare_ratios():
    a = {"results": [_fake("k1", [10.0, 11.0, 12.0]), _fake("k2", [5.0, 5.0, 5.0]),
                     _fake("only-a", [1.0])]}
    b = {"results": [_fake("k1", [20.0, 22.0, 24.0]), _fake("k2", [4.9, 5.0, 5.2])]}
    rows = {r["name"]: r for r in records.compare_records(a, b)}
    assert set(rows) == {"k1", "k2"}
    assert rows["k1"]["ratio"] == pytest.approx(2.0)
    assert rows["k1"]["low"] == pytest.approx(20 / 12) and rows["k1"]["high"] == pytest.approx(24 / 10)
    assert rows["k1"]["significant"] and not rows["k2"]["significant"]
    text = records.format_compare(list(rows.values()))
    assert "B slower" in text and "within noise" in text


@pytest.fixture(scope="module")
def tiny_record(ctx, tmp_path_factory):
    from lscem.bench.suites import run_suite

    rec = run_suite("tiny", ctx=ctx, only=["ndrange/cubic/mip/uint16/6x24x20/16x12/oblique",
                                           "ndrange/linear/mip/uint16/6x24x20/16x12/oblique",
                                           "ndrange/pair/mip/uint16/6x24x20/16x12/oblique",
                                           "native-vector/linear/mip/uint16/6x24x20/16x12/oblique",
                                           "scaling", "transfer/", "empty-kernel", "goal/ndrange-cubic-mip",
                                           "build/warm/raycast_ndrange", "skip", "accumulate"])
    path = records.write_record(rec, tmp_path_factory.mktemp("rec") / "tiny.json")
    return rec, path


def test_record_has_required_fields(tiny_record):
    rec, path = tiny_record
    loaded = records.load_record(path)
    for k in records.REQUIRED_FIELDS:
        assert k in loaded, k
    assert {"commit", "dirty"} <= set(loaded["git"])
    assert loaded["platform"]["cpu_model"] and loaded["platform"]["cpu_count"]
    assert loaded["device"]["device"] and "pocl_version" in loaded["device"]
    assert loaded["results"], "no results"
    kinds = {e["kind"] for e in loaded["results"]}
    assert {"render", "transfer", "empty-kernel", "build"} <= kinds
    for e in loaded["results"]:
        for k in records.ENTRY_FIELDS:
            assert k in e, (e["name"], k)
        assert e["status"] in ("ok", "unstable"), (e["name"], e.get("error"), e.get("validation"))
        assert e["unit"] and all(isinstance(r, (int, float)) for r in e["reps"])
    r = next(e for e in loaded["results"] if e["kind"] == "render" and e["group"] == "matrix")
    assert r["defines"]["BRICK"] and r["build_options"] and "samples" in r
    assert r["model"]["stratix10"]["label"] == model.MODEL_LABEL
    assert r["label"] == "CPU emulation (PoCL)"
    for s in loaded["skipped"]:
        assert s["reason"]
    json.dumps(loaded)


def test_record_rows_carry_each_layouts_memory_and_reads(tiny_record):
    """Render rows say what their layout costs: device bytes per voxel (linear 1x the raw
    volume, pair 2x less one slice, cubic about 8x), reads and words per sample by the
    kernel's table (the pocl preset's linear build pairs its reads: PAIR_READS=1), and
    the instrumented rows count at least as many (lanes march the union of their ranges)."""
    rec, _ = tiny_record
    rows = {e["name"]: e for e in rec["results"]}
    base = "ndrange/{}/mip/uint16/6x24x20/16x12/oblique"
    want = {"linear": (4, 8), "pair": (2, 8), "cubic": (1, 8)}    # linear: PAIR_READS=1
    ratio = {}
    for layout, (reads, words) in want.items():
        lay = rows[base.format(layout)]["volume_layout"]
        assert lay["layout"] == layout
        assert (lay["reads_per_sample"], lay["words_per_sample"]) == (reads, words)
        assert lay["bytes_per_voxel"] == lay["device_bytes"] / (6 * 24 * 20)
        ratio[layout] = lay["memory_vs_raw"]
        counted = rows[base.format(layout) + "/COUNT_ACCESS=1"]["access"]
        assert counted["volume_reads_per_sample"] >= reads
        assert counted["volume_bytes_per_sample"] >= 2 * words
        assert counted["volume_bytes_per_sample"] == \
            pytest.approx(2 * words / reads * counted["volume_reads_per_sample"])
    assert ratio["linear"] == 1.0 and ratio["pair"] == pytest.approx(2 * 5 / 6)
    assert ratio["cubic"] > 7
    for what, bpv in (("linear", 2.0), ("pair", 4 * 5 / 6)):
        e = rows[f"transfer/upload/{what}/6x24x20/uint16"]
        assert e["bytes_per_voxel"] == pytest.approx(bpv)
    assert rows["transfer/upload/pair/6x24x20/uint16"]["pair_layout_build_ms"] >= 0
    text = records.markdown_table([rec])
    assert "| pair: 3.3 B, 2 / 8 (counted" in text


def test_only_patterns_anchor_with_a_dollar(ctx):
    from lscem.bench.suites import SUITES, _selects, build_suite, feature_support

    base = "ndrange/pair/mip/uint16/6x24x20/16x12/oblique"
    names = [it.name for it in build_suite(ctx, SUITES["tiny"], feature_support(ctx))]
    assert {n for n in names if _selects(base + "$", n)} == {base}
    assert {base, base + "/COUNT_ACCESS=1"} <= {n for n in names if _selects(base, n)}
    quick = [it.name for it in build_suite(ctx, SUITES["quick"], {"native": "off"})]
    assert any("/pair/" in n for n in quick) and not any("/pair/" in n and "COUNT_ACCESS" in n
                                                         for n in quick)


def test_table_and_plots(tiny_record, tmp_path):
    rec, path = tiny_record
    text = records.markdown_table([rec, rec])
    assert text.count("| benchmark |") == 2 and "ndrange/cubic/mip" in text
    fake = {"suite": "fake", "results": [
        _fake(f"img{n}", [n / 10, n / 9], group="scaling-image", series="s", x=n, x_label="px",
              msamples_per_s={"median": 1.0, "min": 0.9, "max": 1.1}) for n in (8, 16, 32)]}
    files = records.plot_records([rec, fake], tmp_path / "plots")
    assert files and all(f.exists() and f.stat().st_size > 1000 for f in files)
    assert any("scaling-image" in f.name for f in files)


def test_cli_table_compare_model(tiny_record, tmp_path, capsys):
    from lscem.cli import main

    rec, path = tiny_record
    assert main(["bench", "--table", str(path)]) == 0
    assert "| benchmark |" in capsys.readouterr().out
    assert main(["bench", "--compare", str(path), str(path)]) == 0
    out = capsys.readouterr().out
    assert "1.000" in out
    assert main(["bench", "--model"]) == 0
    assert "alveo-u280" in capsys.readouterr().out
    assert main(["bench", "--plot", str(path), "-o", str(tmp_path / "p")]) == 0
    assert list((tmp_path / "p").glob("*.png"))
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    assert main(["bench", "--table", str(bad)]) == 2


def test_feature_rows_perspective_and_shading_validate(ctx):
    """The issue-14 rows (perspective MIP, shaded alpha, beside their twins) run and
    validate against the float64 reference, row-subsampled as every render row is."""
    from lscem.bench.suites import run_suite

    rec = run_suite("tiny", ctx=ctx, only=["perspective", "shade"])
    rows = [e for e in rec["results"] if e.get("group") == "features" or
            "perspective" in e["name"] or "shade" in e["name"]]
    names = {e["name"] for e in rows}
    assert any("perspective=40" in n and "/mip/" in n for n in names), names
    assert any(n.endswith("/shade") and "/alpha/" in n for n in names), names
    for e in rows:
        assert e["status"] in ("ok", "unstable"), (e["name"], e.get("error"))
        assert e["validation"]["ok"], (e["name"], e["validation"])
        assert e["params"]["shade"] == e["name"].endswith("/shade")


def test_live_and_quality_rows_run_and_validate(ctx):
    """The live page's rows (drag-to-frame latency over a real socket; page open vs
    none, subprocess sessions) and the quality monitor's row run and validate in the
    tiny suite; the pair carries both sides' rates."""
    from lscem.bench.suites import run_suite

    rec = run_suite("tiny", ctx=ctx, only=["live", "quality"])
    rows = {e["name"]: e for e in rec["results"]}
    assert any(n.startswith("quality metrics/") for n in rows), sorted(rows)
    assert any(n.startswith("live overview latency/") for n in rows), sorted(rows)
    pair = [e for n, e in rows.items() if n.startswith("pair/live session/")]
    assert len(pair) == 1, sorted(rows)
    for e in rows.values():
        assert e["status"] in ("ok", "unstable"), (e["name"], e.get("error"))
        assert e["validation"]["ok"], (e["name"], e["validation"])
    p = pair[0]
    assert p["a_rendered_slices_per_s"] > 0 and p["b_rendered_slices_per_s"] > 0
    assert p["validation"]["details"]["a"]["details"]["client"]["last_nz"] == 6


def test_live_update_goal_rows(tiny_record):
    """The accumulative live image's goal rows (bench/accumulate_bench.py): one whole
    acquisition per repetition, validated against a full re-render, with every update's
    kernel time and the goal figures computed from them."""
    rec, _ = tiny_record
    rows = [e for e in rec["results"] if e["kind"] == "accumulate-live"]
    assert {tuple(e["params"]["rotate"]) for e in rows} == {(0.0, 0.0, 0.0), (30.0, 20.0, 0.0)}
    for e in rows:
        assert e["status"] == "ok" and e["validation"]["ok"], e
        nz = e["params"]["shape"][0]
        per = e["update_kernel_ms"]
        assert len(per) == len(e["reps"]) and all(len(p) == nz for p in per)
        med = [float(np.median(p[1:])) for p in per]
        assert e["reps"] == pytest.approx(med)
        assert e["flatness"] == pytest.approx(float(np.median(
            [np.median(p[-5:]) / np.median(p[1:6]) for p in per])))
        assert e["full_over_update"] > 0 and e["full_ms"] > 0
        assert e["device_bytes"] == 2 * e["params"]["shape"][1] * e["params"]["shape"][2] * 2
        assert set(e["goals"]) == {"median update <= 5 ms", "late / early <= 1.1", "full / update >= 30"}
    assert "| live update |" in records.markdown_table([rec])


def test_channel_rows_run_validate_and_name_their_path(ctx, monkeypatch):
    """The multi-channel rows (bench/channels_bench.py, full and tiny suites; not the
    quick one): 2- and 4-channel MIP and nearest renders and a 2-channel accumulative
    update, each validated per channel against the float64 reference and its blend
    against lscem.colour's rule on those references; samples over all channels; the
    channels and the path ("one launch (CHANNELS=C)") named. A wrong blend fails validation."""
    from lscem.bench.suites import SUITES, build_suite, run_suite

    rec = run_suite("tiny", ctx=ctx, only=["channels/"])
    rows = {e["name"]: e for e in rec["results"]}
    # one launch against per-channel launches: paired, both sides validated, the ratio
    paired = {n: rows.pop(n) for n in list(rows) if "one-launch-vs-per-channel" in n}
    assert set(paired) == {f"channels/{n}ch-{lay}-mip-one-launch-vs-per-channel"
                           for n in (2, 4) for lay in ("linear", "cubic")}
    for name, e in paired.items():
        assert e["status"] in ("ok", "unstable") and e["validation"]["ok"], (name, e)
        assert e["params"]["a_params"]["channel_path"] == "one launch (CHANNELS=C)"
        assert e["params"]["b_params"]["channel_path"] == "per-channel launches"
        assert e["median"] > 0 and e["unit"] == "A/B time ratio"
    want = {f"channels/{n}ch/ndrange/cubic/{m}/uint16/6x24x20/16x12/oblique"
            for n in (2, 4) for m in ("mip", "nearest")}
    want.add("channels/accumulate/2ch/ndrange/cubic/mip/uint16/6x24x20/16x12/oblique/"
             "depth=6/chunk=1")
    assert set(rows) == want
    for name, e in rows.items():
        for k in records.ENTRY_FIELDS:
            assert k in e, (name, k)
        assert e["status"] in ("ok", "unstable") and e["validation"]["ok"], (name, e)
        n = e["params"]["n_channels"]
        assert e["params"]["channels"] == list(range(n)) and len(e["channels"]) == n
        assert e["params"]["channel_path"] == e["channel_path"] == "one launch (CHANNELS=C)"
        assert len(e["reps"]) == 2 and all(r > 0 for r in e["reps"])
        det = e["validation"]["details"]
        assert len(det["channels"]) == n and det["blend_error"] <= det["blend_tolerance"]
        assert len(e["channel_kernel_ms"]) == n
        assert e["msamples_per_s"]["median"] == pytest.approx(e["samples"] / (e["median"] * 1e3))
        if e["kind"] == "render-channels":
            # every channel's samples counted: the reference's own counts, summed
            assert e["samples"] == sum(c["reference_samples"] for c in det["channels"])
            assert e["channel_samples"] == [c["reference_samples"] for c in det["channels"]]
    acc = next(e for n, e in rows.items() if "/accumulate/" in n)
    assert acc["samples"] > 0 and acc["full_render"] is False
    text = records.markdown_table([rec])
    assert "channels/4ch/ndrange/cubic/nearest" in text
    quick = [it.name for it in build_suite(ctx, SUITES["quick"], {"native": "off"})]
    assert not any(n.startswith("channels/") for n in quick)        # the quick suite stays short
    # the validation can fail: a blend that is not lscem.colour's rule is caught
    import lscem.multichannel as mc

    real = mc.composite

    def dim(mode, images, settings):
        rgb, rgb8 = real(mode, images, settings)
        return rgb * 0.9, rgb8

    monkeypatch.setattr(mc, "composite", dim)
    bad = run_suite("tiny", ctx=ctx, only=["channels/2ch/ndrange/cubic/mip"])
    (e,) = bad["results"]
    assert e["status"] == "invalid" and "blend" in e["validation"]["reason"], e["validation"]


def test_the_record_grows_row_by_row_and_device_copies_are_dropped(ctx, tmp_path):
    """run_suite hands the record to on_entry after every row but the last (marked
    incomplete, every finished row in it), and drops the renderers' device copies
    between rows, so that a full suite's memory does not grow with its rows."""
    from lscem.bench.suites import run_suite

    names = ["ndrange/cubic/mip/uint16/6x24x20/16x12/oblique",
             "ndrange/linear/mip/uint16/6x24x20/16x12/oblique",
             "ndrange/pair/mip/uint16/6x24x20/16x12/oblique"]
    seen, held = [], []

    def on_entry(rec):
        seen.append((rec["incomplete"]["rows_done"], len(rec["results"])))
        held.append(sum(r.device_bytes(ds.volume) for r in ctx._renderers.values()
                        for ds in ctx._datasets.values()))
        records.write_record(rec, tmp_path / "growing.json")

    rec = run_suite("tiny", ctx=ctx, only=[n + "$" for n in names], reps=1, warmup=0,
                    on_entry=on_entry)
    n = len(rec["results"])
    assert set(names) <= {e["name"] for e in rec["results"]} and "incomplete" not in rec
    assert seen == [(i, i) for i in range(1, n)]     # after every row but the last
    assert held == [0] * (n - 1)
    part = records.load_record(tmp_path / "growing.json")
    assert part["incomplete"]["rows_done"] == n - 1 and len(part["results"]) == n - 1


def test_cli_bench_writes_the_record_as_it_grows(monkeypatch, tmp_path):
    """lscem bench: a run killed after its first row leaves a record of that row."""
    from lscem.bench import suites
    from lscem.cli import main

    real = suites.run_suite

    class Killed(Exception):
        pass

    def killed_after_one(*a, on_entry=None, **kw):
        def hook(rec):
            on_entry(rec)
            raise Killed
        return real(*a, on_entry=hook, **kw)

    monkeypatch.setattr(suites, "run_suite", killed_after_one)
    out = tmp_path / "r.json"
    with pytest.raises(Killed):
        main(["bench", "--only", "ndrange/cubic/mip/uint16/32x256x256/256x256/axis$",
              "ndrange/linear/mip/uint16/32x256x256/256x256/axis$", "--reps", "1",
              "--warmup", "0", "--no-native", "--quiet", "-o", str(out)])
    rec = records.load_record(out)
    assert len(rec["results"]) == 1 and rec["incomplete"] == {"rows_done": 1, "rows": 2}


def test_value_tolerance_by_frame():
    """Wide volumes (float32 positions of half the resolution) and perspective views get
    more; everything else the base tolerance."""
    assert lifecycle.value_tolerance((512, 512, 64)) == lifecycle.TOL_REL
    assert lifecycle.value_tolerance((1024, 1024, 40)) == lifecycle.TOL_REL_WIDE
    assert lifecycle.value_tolerance((20, 600, 5)) == lifecycle.TOL_REL_WIDE
    assert lifecycle.value_tolerance((256, 256, 32), True) == lifecycle.TOL_REL_PERSPECTIVE
    assert lifecycle.TOL_REL < lifecycle.TOL_REL_PERSPECTIVE < lifecycle.TOL_REL_WIDE


def test_native_openmp_threads_wait_passively():
    """The native baseline's OpenMP threads do not spin after their region (libgomp's
    default), where they would take a core from the OpenCL run alternated with them: a
    fresh process that imports lscem and its bench and loads the baseline gets
    OMP_WAIT_POLICY=passive before libgomp reads it, and a user's value wins."""
    import os
    import subprocess
    import sys

    code = ("import lscem, lscem.bench.suites\n"
            "from lscem.bench.native import load, NativeUnavailable\n"
            "try:\n    print('POLICY', load().describe()['omp_wait_policy'])\n"
            "except NativeUnavailable as e:\n    print('UNAVAILABLE', e)\n")
    for env, want in (({}, "passive"), ({"OMP_WAIT_POLICY": "active"}, "active")):
        e = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"} | env
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             env=e, timeout=300).stdout
        if "UNAVAILABLE" in out:
            pytest.skip(out.strip())
        assert f"POLICY {want}" in out, out
