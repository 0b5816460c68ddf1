"""The quick and full benchmark suites and their runner.

:func:`build_suite` lists the benchmarks of a suite (as zero-argument factories, so that
nothing is generated before it runs); :func:`run_suite` runs them through the lifecycle
and returns one record.  The suites:

``quick`` (under 2 minutes on 2 cores): phantom 32x256x256, 256x256 images.
``full``: phantom 64x512x512 and 40x1024x1024, 512x512 and 1024x1024 images.
``emulator`` (``lscem bench --emulator``, device "FPGA Emulation" unless --device says
otherwise): the INTEL_FPGA device pipeline on Intel's FPGA emulator, NUM_CU 1, 2, 4 x
CHANNEL_DEPTH 16, 64, 512, 2048 (every replica of every stage a blocking task on its
own thread), depth 1 on a small frame, and the NDRange kernel on the same device;
emulator timings say what the emulator costs, not what a board would do.

Both contain: the matrix variant (ndrange, pipeline) x layout (cubic, linear) x mode x
view (axis-aligned, 30/20 degrees oblique) [x dtype in the full suite] and the
slice-pair layout's MIP and alpha oblique rows beside it, a dtype sweep,
the native C baseline (vectorised and scalar, MIP and alpha with and without early
termination), empty-space skipping and access counts where the renderer has them,
scaling with image size, brick size, compute units, threads (PoCL in subprocesses with
POCL_MAX_PTHREAD_COUNT; native C with its thread count), depth (full re-render, and the
accumulative update where lscem.accumulate exists), overheads (transfers, program
build warm and cold, empty-kernel launch), the multi-channel rows of the full suite
(2- and 4-channel MIP and nearest, a 2-channel accumulative update:
:mod:`lscem.bench.channels_bench`) and the "phantom build" row (host NumPy/SciPy
time of lscem.phantom.phantom_slice per 1024x1024 slice of the default volume, four
slices across the strata; the record's ``phantom_version`` says which model).
"""

from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import Callable

from .benchmarks import (AccumulateBench, BuildBench, Context, EmptyKernelBench, NativeBench,
                         PhantomBench, RenderBench, TransferBench)
from .lifecycle import PairedBench, run_benchmark
from .live_bench import OverviewLatencyBench, SessionRateBench, SessionRatePair
from .quality_bench import QualityBench
from .accumulate_bench import LiveUpdateBench
from .channels_bench import ChannelAccumulateBench, ChannelRenderBench

__all__ = ["SUITES", "SuiteConfig", "build_suite", "run_suite", "feature_support", "Item"]

AXIS, OBLIQUE = (0, 0, 0), (30, 20, 0)
MODES = ("mip", "minip", "average", "nearest", "alpha")


@dataclass(frozen=True)
class SuiteConfig:
    name: str
    main_shape: tuple
    main_size: tuple
    big_shape: tuple | None
    big_size: tuple | None
    dtypes_matrix: tuple
    image_sizes: tuple
    depths: tuple
    depth_chunk: int
    reps: int
    warmup: int
    validate_budget: int


SUITES = {
    "tiny": SuiteConfig("tiny", (6, 24, 20), (16, 12), None, None, ("uint16",), (8, 16),
                        (4, 6), 1, 2, 0, 100_000),
    "quick": SuiteConfig("quick", (32, 256, 256), (256, 256), None, None, ("uint16",),
                         (128, 256), (8, 16, 24, 32), 1, 3, 1, 1_000_000),
    "full": SuiteConfig("full", (64, 512, 512), (512, 512), (40, 1024, 1024), (1024, 1024),
                        ("uint8", "uint16", "float32"), (256, 512, 1024), (8, 16, 24, 32, 40),
                        1, 7, 2, 4_000_000),
    "emulator": SuiteConfig("emulator", (32, 128, 128), (128, 128), None, None, ("uint16",),
                            (), (), 1, 7, 1, 500_000),
}

#: The emulator suite's device when --device is not given.
EMULATOR_DEVICE = "FPGA Emulation"


@dataclass
class Item:
    """A benchmark to run: a factory, or a subprocess spec, or a skip with its reason."""

    name: str
    make: Callable | None = None
    subprocess_spec: dict | None = None
    env: dict = field(default_factory=dict)
    skip: str | None = None
    reps: int | None = None
    warmup: int | None = None


def feature_support(ctx: Context) -> dict:
    """Which optional renderer features exist: skipping, access counts, accumulator."""
    from lscem.render import Renderer

    out = {}
    try:
        params = inspect.signature(Renderer.__init__).parameters
        explicit = "skip" in params
        ctx.renderer("ndrange", "cubic", skip=True)
        out["skip"] = None
    except TypeError as e:
        explicit = False
        out["skip"] = f"Renderer(..., skip=True) not supported yet ({e})"
    except Exception as e:
        out["skip"] = f"Renderer(..., skip=True) failed: {type(e).__name__}: {e}"
    else:
        if not explicit and out["skip"] is None:
            pass
    try:
        import lscem

        r = ctx.renderer("ndrange", "cubic", COUNT_ACCESS=1)
        from lscem.phantom import phantom

        vol = lscem.Volume(phantom((4, 16, 16)), (1.0, 1.0, 1.0))
        f = r.render(vol, lscem.View(size=(8, 8)), "mip")
        out["access"] = None if getattr(f, "access", None) else \
            "the COUNT_ACCESS=1 build gives no frame.access yet"
    except Exception as e:
        out["access"] = f"COUNT_ACCESS=1 build failed: {type(e).__name__}: {e}"
    try:
        from lscem.accumulate import Accumulator  # noqa: F401

        out["accumulate"] = None
    except ImportError as e:
        out["accumulate"] = f"lscem.accumulate.Accumulator not importable ({e})"
    try:
        ctx.native()
        out["native"] = None
    except Exception as e:
        out["native"] = str(e)
    return out


def build_suite(ctx: Context, cfg: SuiteConfig, features: dict) -> list[Item]:
    items: list[Item] = []
    S, W = cfg.main_shape, cfg.main_size

    def add(bench_cls, **kw):
        b = bench_cls(ctx, **kw)
        items.append(Item(b.name, make=lambda b=b: b))
        return b

    def add_native(**kw):
        b = NativeBench(ctx, **kw)
        if features.get("native"):
            items.append(Item(b.name, skip=f"native baseline: {features['native']}"))
        else:
            items.append(Item(b.name, make=lambda b=b: b))

    # -- matrix: variant x layout x mode x view (x dtype)
    for dtype in cfg.dtypes_matrix:
        for rot in (AXIS, OBLIQUE):
            for mode in MODES:
                for variant in ("ndrange", "pipeline"):
                    for layout in ("cubic", "linear"):
                        add(RenderBench, variant=variant, layout=layout, mode=mode, dtype=dtype,
                            shape=S, size=W, rotate=rot)
                    # the slice-pair layout where it is compared: MIP and alpha, oblique
                    if rot == OBLIQUE and mode in ("mip", "alpha"):
                        add(RenderBench, variant=variant, layout="pair", mode=mode, dtype=dtype,
                            shape=S, size=W, rotate=rot)
    # -- dtypes (quick: a sweep on MIP and alpha)
    if len(cfg.dtypes_matrix) == 1:
        for dtype in ("uint8", "float32"):
            for mode, layouts in (("mip", ("cubic", "linear")), ("alpha", ("cubic",))):
                for layout in layouts:
                    add(RenderBench, variant="ndrange", layout=layout, mode=mode, dtype=dtype,
                        shape=S, size=W, group="dtype")
    # -- large images and the large volume (full)
    if cfg.big_shape:
        for shape in (S, cfg.big_shape):
            for mode in ("mip", "alpha"):
                for variant in ("ndrange", "pipeline"):
                    for layout in ("cubic", "linear"):
                        if shape == S and cfg.big_size == W:
                            continue
                        add(RenderBench, variant=variant, layout=layout, mode=mode,
                            shape=shape, size=cfg.big_size, group="large")
    # -- native C
    shapes = [(S, W)] + ([(S, cfg.big_size), (cfg.big_shape, cfg.big_size)] if cfg.big_shape else [])
    for shape, size in shapes:
        for vec in (True, False):
            add_native(mode="mip", shape=shape, size=size, vectorised=vec)
            add_native(mode="alpha", shape=shape, size=size, vectorised=vec)
            add_native(mode="alpha", shape=shape, size=size, vectorised=vec, ert=2.0)
    for dtype in ("uint8", "float32"):
        add_native(mode="mip", dtype=dtype, shape=S, size=W)
        add_native(mode="alpha", dtype=dtype, shape=S, size=W)
    # the 8-lane (AVX2) path beside the widest (AVX-512 where the CPU has it): the ISA's
    # share of the baseline, in the same run
    add_native(mode="mip", shape=S, size=W, narrow=True)
    add_native(mode="alpha", shape=S, size=W, narrow=True)
    # -- goals: PoCL against native C, timed alternately (robust to other load)
    def pair(name, a, b):
        if features.get("native"):
            items.append(Item(name, skip=f"native baseline: {features['native']}"))
        else:
            items.append(Item(name, make=lambda: PairedBench(a, b, name)))

    # the slice-pair layout's goal rows in the full suite (the quick one stays short)
    goal_layouts = ("cubic", "linear") + (("pair",) if cfg.name == "full" else ())
    for layout in goal_layouts:
        pair(f"goal/ndrange-{layout}-mip-oblique-vs-native-vector",
             RenderBench(ctx, variant="ndrange", layout=layout, mode="mip", shape=S, size=W),
             NativeBench(ctx, mode="mip", shape=S, size=W))
    skip_ok = not features.get("skip")
    for layout in goal_layouts:
        for ert_native, tag in ((2.0, "brute-force"), (None, "native-ert")):
            pair(f"goal/ndrange-{layout}-alpha{'-skip' if skip_ok else ''}-ert-vs-native-vector-{tag}",
                 RenderBench(ctx, variant="ndrange", layout=layout, mode="alpha", shape=S,
                             size=W, skip=skip_ok),
                 NativeBench(ctx, mode="alpha", shape=S, size=W, ert=ert_native))
    if cfg.big_shape:
        add_native(mode="mip", shape=S, size=W, rotate=AXIS)
    # -- empty-space skipping and access counts
    skip_shapes = [(S, W)] + ([(cfg.big_shape, cfg.big_size)] if cfg.big_shape else [])
    for shape, size in skip_shapes:
        for mode in ("mip", "alpha"):
            for variant in ("ndrange", "pipeline"):
                b = RenderBench(ctx, variant=variant, layout="cubic", mode=mode, shape=shape,
                                size=size, skip=True, group="skip")
                if features.get("skip"):
                    items.append(Item(b.name, skip=features["skip"]))
                else:
                    items.append(Item(b.name, make=lambda b=b: b))
    # (the slice-pair layout's counts in the full suite and the tests' tiny one)
    for layout in ("cubic", "linear") + (("pair",) if cfg.name != "quick" else ()):
        for mode in ("mip", "alpha"):
            for skip in (False, True):
                b = RenderBench(ctx, variant="ndrange", layout=layout, mode=mode, shape=S, size=W,
                                skip=skip, overrides={"COUNT_ACCESS": 1}, group="access")
                reason = features.get("access") or (features.get("skip") if skip else None)
                if reason:
                    items.append(Item(b.name, skip=reason))
                else:
                    items.append(Item(b.name, make=lambda b=b: b))
    # -- issue-14 features (full suite): perspective and gradient-shaded alpha, each beside
    #    its parallel / unshaded twin in the same run (tiny: the tests run them)
    if cfg.name in ("full", "tiny"):
        for mode, view_kw, shade in (("mip", {}, False), ("mip", {"perspective": 40.0}, False),
                                     ("alpha", {}, False), ("alpha", {}, True),
                                     ("alpha", {"perspective": 40.0}, True)):
            for variant in ("ndrange", "pipeline"):
                add(RenderBench, variant=variant, layout="cubic", mode=mode, shape=S, size=W,
                    view_kw=view_kw, shade=shade, group="features")
    # -- scaling: image size
    for n in cfg.image_sizes:
        add(RenderBench, variant="ndrange", layout="cubic", mode="mip", shape=S, size=(n, n),
            group="scaling-image", series="ndrange cubic", x=n, x_label="image edge (pixels)")
        add(RenderBench, variant="ndrange", layout="linear", mode="mip", shape=S, size=(n, n),
            group="scaling-image", series="ndrange linear", x=n, x_label="image edge (pixels)")
        add_native(mode="mip", shape=S, size=(n, n), group="scaling-image", series="native C",
                   x=n, x_label="image edge (pixels)")
    # -- scaling: brick size
    from lscem.params import PRESETS

    for preset in ("pocl-small-brick", "pocl", "pocl-large-brick"):
        for variant in ("ndrange", "pipeline"):
            add(RenderBench, variant=variant, layout="cubic", mode="mip", shape=S, size=W,
                preset=preset, group="scaling-brick", series=variant,
                x=PRESETS[preset]["BRICK"], x_label="BRICK (cells per brick edge)")
    # -- code generation on the CPU (issue 16): each of the pocl preset's choices undone
    #    alone, beside the preset itself, NDRange linear MIP and alpha (the profiled
    #    reasons: library calls the PoCL wheel does not inline, per-lane loads, packet width)
    if cfg.name in ("full", "tiny"):
        for mode in ("mip", "alpha"):
            for ov in ({}, {"INLINE_BUILTINS": 0}, {"GATHER": 0}, {"LANES": 8},
                       {"GATHER": 0, "LANES": 8, "INLINE_BUILTINS": 0}):
                add(RenderBench, variant="ndrange", layout="linear", mode=mode, shape=S,
                    size=W, overrides=ov, group="codegen",
                    series=" ".join(f"{k}={v}" for k, v in ov.items()) or "pocl preset")
    # -- samples on slices (ON_SLICES, kernels/include/sample.h): the axis view's rows of
    #    the matrix fetch one slice's four corners; these the eight of two slices
    for mode in ("mip", "alpha"):
        add(RenderBench, variant="ndrange", layout="linear", mode=mode, shape=S, size=W,
            rotate=AXIS, overrides={"ON_SLICES": 0}, group="on-slices", series="ON_SLICES=0")
    # -- scaling: compute units
    for cu in (1, 2, 4):
        for layout in ("cubic", "linear"):
            add(RenderBench, variant="pipeline", layout=layout, mode="mip", shape=S, size=W,
                overrides={"NUM_CU": cu}, group="scaling-cu", series=f"pipeline {layout}", x=cu,
                x_label="NUM_CU (compute units per stage)")
    # -- scaling: threads
    ncpu = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    threads = sorted({1, 2, ncpu} | ({4} if ncpu >= 4 else set()))
    for t in threads:
        spec = {"bench": "render", "kw": {"variant": "ndrange", "layout": "cubic", "mode": "mip",
                                          "shape": list(S), "size": list(W),
                                          "group": "scaling-threads", "series": "PoCL ndrange cubic",
                                          "x": t, "x_label": "threads"}}
        items.append(Item(f"ndrange/cubic/mip/threads={t} (POCL_MAX_PTHREAD_COUNT)",
                          subprocess_spec=spec, env={"POCL_MAX_PTHREAD_COUNT": str(t)}))
        add_native(mode="mip", shape=S, size=W, threads=t, group="scaling-threads",
                   series="native C vector", x=t, x_label="threads")
    # -- scaling: depth
    dshape = cfg.big_shape or S
    dsize = cfg.big_size or W
    for d in cfg.depths:
        if d > dshape[0]:
            continue
        add(RenderBench, variant="ndrange", layout="cubic", mode="mip", shape=dshape, size=dsize,
            depth=d, group="scaling-depth", series="full re-render", x=d, x_label="depth (slices)")
        b = AccumulateBench(ctx, depth=d, chunk=cfg.depth_chunk, shape=dshape, size=dsize)
        if features.get("accumulate"):
            items.append(Item(b.name, skip=features["accumulate"]))
        else:
            items.append(Item(b.name, make=lambda b=b: b))
    # -- the accumulative live image against its goal (issue 16): whole acquisitions at
    #    the depth suite's size, one slice per update, axis and oblique
    for rot in (AXIS, OBLIQUE):
        b = LiveUpdateBench(ctx, shape=dshape, size=dsize, rotate=rot)
        if features.get("accumulate"):
            items.append(Item(b.name, skip=features["accumulate"]))
        else:
            items.append(Item(b.name, make=lambda b=b: b))
    # -- several channels (issue 13): 2- and 4-channel renders of the phantom (channel c:
    #    seed c) at the suite's size, and a 2-channel accumulative update (one slice onto
    #    the rest), each beside the one-channel rows of the same configuration; samples of
    #    every channel; the rows name the path ("one launch (CHANNELS=C)")
    if cfg.name in ("full", "tiny"):
        for n in (2, 4):
            for mode in ("mip", "nearest"):
                add(ChannelRenderBench, n_channels=n, mode=mode, shape=S, size=W,
                    rotate=OBLIQUE)
        # one launch against C single-channel launches, alternated (the ratio per pair),
        # in the layout a CPU renders by default and the FPGA's cubic one
        for layout in ("linear", "cubic"):
            for n in (2, 4):
                one = ChannelRenderBench(ctx, n_channels=n, mode="mip", layout=layout, shape=S,
                                         size=W, rotate=OBLIQUE)
                each = ChannelRenderBench(ctx, n_channels=n, mode="mip", layout=layout, shape=S,
                                          size=W, rotate=OBLIQUE, per_channel=True)
                name = f"channels/{n}ch-{layout}-mip-one-launch-vs-per-channel"
                items.append(Item(name, make=lambda a=one, b=each, nm=name: PairedBench(a, b, nm)))
        b = ChannelAccumulateBench(ctx, n_channels=2, depth=S[0], chunk=1, shape=S, size=W)
        if features.get("accumulate"):
            items.append(Item(b.name, skip=features["accumulate"]))
        else:
            items.append(Item(b.name, make=lambda b=b: b))
    # -- overheads
    for what in ("linear", "pair", "cubic"):
        add(TransferBench, direction="upload", what=what, shape=S)
    add(TransferBench, direction="download", what="image", size=W)
    if cfg.big_shape:
        add(TransferBench, direction="upload", what="linear", shape=cfg.big_shape)
        add(TransferBench, direction="download", what="image", size=cfg.big_size)
    add(BuildBench, file="raycast_ndrange.cl")
    add(BuildBench, file="raycast_pipeline.cl")
    b = BuildBench(ctx, file="raycast_ndrange.cl", cold=True)
    items.append(Item(b.name, make=lambda b=b: b, reps=1 if cfg.name != "full" else 3, warmup=0))
    if cfg.name == "full":
        b = BuildBench(ctx, file="raycast_pipeline.cl", cold=True)
        items.append(Item(b.name, make=lambda b=b: b, reps=3, warmup=0))
    add(EmptyKernelBench, launches=50)
    # -- the phantom itself (host CPU): one 1024x1024 slice per stratum of the default volume
    add(PhantomBench, shape=(40, 64, 64) if cfg.name == "tiny" else (40, 1024, 1024))
    add(QualityBench, shape=(40, 128, 128) if cfg.name == "tiny" else (40, 1024, 1024))
    # -- the live page: drag-to-frame latency; its cost to the session rate at interval 0
    #    (subprocess sessions, page open vs none, alternated; full and tiny suites only)
    live = {"tiny": ((6, 64, 64), (64, 64)), "quick": ((32, 256, 256), (256, 256)),
            "full": ((40, 1024, 1024), (512, 512))}[cfg.name]
    add(OverviewLatencyBench, shape=live[0], size=live[1])
    if cfg.name in ("tiny", "full"):
        a = SessionRateBench(ctx, shape=live[0], size=live[1], page=True)
        b = SessionRateBench(ctx, shape=live[0], size=live[1], page=False)
        name = f"pair/live session/page open vs no page/{a.name.split('/', 2)[2]}"
        items.append(Item(name, make=lambda a=a, b=b, name=name: SessionRatePair(a, b, name),
                          reps=1 if cfg.name == "tiny" else 3,
                          warmup=0 if cfg.name == "tiny" else 1))
    return items


def build_emulator_suite(ctx: Context, cfg: SuiteConfig) -> list[Item]:
    """What replicas and channel depth cost on Intel's FPGA emulator (see the module
    docstring)."""
    items: list[Item] = []
    S, W = cfg.main_shape, cfg.main_size
    preset = "intel-fpga-emu"

    def add(**kw):
        b = RenderBench(ctx, preset=preset, shape=kw.pop("shape", S), size=kw.pop("size", W), **kw)
        items.append(Item(b.name, make=lambda b=b: b))

    for mode in ("mip", "alpha"):
        for depth in (16, 64, 512, 2048):
            for cu in (1, 2, 4):
                add(variant="pipeline", layout="cubic", mode=mode,
                    overrides={"NUM_CU": cu, "CHANNEL_DEPTH": depth}, group="emulator-cu",
                    series=f"{mode} CHANNEL_DEPTH={depth}", x=cu,
                    x_label="NUM_CU (replicas per stage)")
        add(variant="ndrange", layout="cubic", mode=mode, group="emulator-ndrange")
    small = ((8, 32, 32), (32, 32))
    for depth in (1, 512):
        add(variant="pipeline", layout="cubic", mode="mip", shape=small[0], size=small[1],
            overrides={"NUM_CU": 2, "CHANNEL_DEPTH": depth}, group="emulator-depth1")
    return items


def _subprocess_entry(item: Item, ctx: Context, reps: int, warmup: int, budget: int) -> dict:
    env = dict(os.environ, **item.env)
    spec = dict(item.subprocess_spec, reps=reps, warmup=warmup, device=ctx.device,
                validate_budget=budget)
    r = subprocess.run([sys.executable, "-m", "lscem.bench", "_worker", json.dumps(spec)],
                       env=env, capture_output=True, text=True, timeout=1800)
    if r.returncode != 0:
        return {"name": item.name, "status": "error", "reps": [],
                "error": f"worker failed: {r.stderr.strip()[-800:]}"}
    entry = json.loads(r.stdout.strip().splitlines()[-1])
    entry["name"] = item.name
    entry["env"] = item.env
    return entry


def worker(spec_json: str) -> int:
    """Run one benchmark from a JSON spec and print its entry (for subprocess runs)."""
    spec = json.loads(spec_json)
    ctx = Context(spec.get("device"), validate_budget=spec.get("validate_budget"))
    if spec["bench"] == "render":
        b = RenderBench(ctx, **spec["kw"])
    elif spec["bench"] == "native":
        b = NativeBench(ctx, **spec["kw"])
    else:
        raise SystemExit(f"unknown bench {spec['bench']!r}")
    e = run_benchmark(b, reps=spec.get("reps", 5), warmup=spec.get("warmup", 1))
    e["device"] = ctx.rt.info.as_dict()
    print(json.dumps(e, default=str))
    return 0


def _selects(pattern: str, name: str) -> bool:
    """--only: the name contains the pattern; a trailing ``$`` anchors it at the end (so
    ``ndrange/pair/mip/.../oblique$`` leaves out the /COUNT_ACCESS=1, /skip ... rows)."""
    if pattern.endswith("$"):
        return name.endswith(pattern[:-1]) if pattern[:-1] else True
    return pattern in name


def run_suite(suite: str = "quick", *, device: str | None = None, only: list[str] | None = None,
              reps: int | None = None, warmup: int | None = None, progress=None,
              ctx: Context | None = None, native: bool = True, on_entry=None) -> dict:
    """Run a suite; return its record (not yet written).

    ``on_entry(record)``: called after every row with the record so far (``incomplete``
    set until the last row), so that a caller can write it as it grows: a run that is
    killed keeps every row it finished."""
    from . import records

    cfg = SUITES[suite]
    say = progress or (lambda s: None)
    t0 = time.perf_counter()
    if suite == "emulator" and device is None:
        device = EMULATOR_DEVICE
    ctx = ctx or Context(device, validate_budget=cfg.validate_budget, progress=say)
    reps = cfg.reps if reps is None else reps
    warmup = cfg.warmup if warmup is None else warmup
    if suite == "emulator":
        native = False
        features = {"native": "not part of the emulator suite"}
        items = build_emulator_suite(ctx, cfg)
    else:
        features = feature_support(ctx)
        if not native:
            features["native"] = "disabled (--no-native)"
        items = build_suite(ctx, cfg, features)
    if only:
        items = [it for it in items if any(_selects(o, it.name) for o in only)]
    rec = records.new_record(suite, device=records.device_info(ctx.rt),
                             native=ctx.native_description() if native else {"unavailable": "disabled"},
                             settings={"reps": reps, "warmup": warmup,
                                       "validate_budget_samples": cfg.validate_budget,
                                       "only": only, "features": features,
                                       "config": {k: v for k, v in cfg.__dict__.items()}})
    n = len(items)
    rec["incomplete"] = {"rows_done": 0, "rows": n}
    for i, it in enumerate(items, 1):
        if it.skip:
            rec["skipped"].append({"name": it.name, "reason": it.skip})
            say(f"[{i}/{n}] skip {it.name}: {it.skip}")
            continue
        r_, w_ = it.reps or reps, warmup if it.warmup is None else it.warmup
        if it.subprocess_spec:
            e = _subprocess_entry(it, ctx, r_, w_, cfg.validate_budget)
        else:
            e = run_benchmark(it.make(), reps=r_, warmup=w_, progress=say)
        rec["results"].append(e)
        med = e.get("median")
        val = (e.get("validation") or {}).get("error")
        say(f"[{i}/{n}] {e['status']:>8} {it.name}: "
            + (f"{med:.3f} ms median" if med else "no time")
            + (f", err {val:.2g}" if isinstance(val, (int, float)) else ""))
        ctx.release_device_memory()
        rec["incomplete"]["rows_done"] = i
        if on_entry is not None and i < n:
            rec["wall_s"] = round(time.perf_counter() - t0, 2)
            on_entry(rec)
    del rec["incomplete"]
    rec["wall_s"] = round(time.perf_counter() - t0, 2)
    rec["settings"]["reference_s"] = round(ctx.refs.seconds, 2)
    return rec
