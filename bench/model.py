"""FPGA performance model: what the pipeline design would do on a named board.

This is a *model*, not a measurement.  What the kernel claims comes from the kernel's
own per-loop table, ``kernels/raycast_pipeline.loops.json`` (:func:`loops`): the II of
every loop (a number, or the name of a latency for a loop that carries a float
recurrence), which loops run once per sample, the volume reads per lane and voxels per
read, and what an empty packet costs.  What the board offers is :data:`TARGETS`: clock,
memory ports, the float latencies that a named II stands for.  For a frame of
``samples`` samples over ``rays`` rays, on a target with ``cu`` compute units of
``lanes`` ray pipelines each:

    II             = max over the per-sample loops (MARCH, COMPOSITE) of their II for
                     the mode and march (stages run concurrently: the slowest sets the pace)
    compute cycles = fill + (samples * II + empty_packets * empty_packet_iterations * II)
                     / (lanes * cu)
    memory words   = samples * words_per_sample
        words_per_sample = volume reads per lane * ceil(voxels per read * itemsize * 8
                           / bus_bits)   (cubic: one read of 8 voxels; pair: two reads
                           of 4 voxels, two entries each; linear: eight narrow reads, one
                           bus word each: no coalescing, no cache)
    memory seconds = memory words * bus_bytes / (ports * port_GB/s * efficiency)
    frame seconds  = max(compute cycles / clock, memory seconds)

The MARCH and COMPOSITE loops are flattened over packets (raycast_pipeline.cl), so a
packet costs its samples and nothing more unless it has none (then one iteration).
Msamples/s and frames/s follow; ``bound`` says which term wins.  The samples are the
brute-force count (every sample inside the volume): the pipeline's sample_fetch stage
cannot stop early, so early ray termination saves compositing work only.  With the
instrumented build (``COUNT_ACCESS=1``), :func:`predict` also takes the counted bytes
and gives the memory time they imply (``memory_s_counted``).

Assumptions per target are in :data:`TARGETS` and :func:`assumptions_table`; the loop
table as markdown in :func:`loops_table`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math

__all__ = ["Target", "TARGETS", "predict", "predict_all", "assumptions_table", "MODEL_LABEL",
           "loops", "loop_ii", "frame_ii", "words_per_sample", "volume_reads", "loops_table"]

MODEL_LABEL = "FPGA model (prediction, not a measurement)"

_ITEM = {"uint8": 1, "uint16": 2, "float32": 4}


@dataclasses.dataclass(frozen=True)
class Target:
    """One FPGA board as the model sees it."""

    name: str
    preset: str            #: build preset of lscem.params.PRESETS
    board: str
    clock_mhz: float       #: kernel clock (assumed, typical achieved fmax)
    bus_bits: int          #: width of the kernel's memory port
    ports: int             #: independent memory ports/banks the compute units use
    port_gbps: float       #: peak GB/s per port (the smaller of port and bank)
    efficiency: float      #: fraction of peak achieved by one-word random reads
    latencies: dict        #: cycles of the float recurrences a loop's named II stands for
    lanes: int | None = None  #: ray pipelines per compute unit (None: the preset's LANES)
    fill_cycles: int = 300   #: pipeline depth, once per frame (stages launched once)
    memory: str = ""
    notes: str = ""
    aoc_board: str = ""    #: aoc -board= (the BSP's name for this board)
    vitis_platform: str = ""  #: v++ --platform

    def values(self) -> dict:
        from lscem.params import resolve

        return resolve(self.preset)

    def num_cu(self) -> int:
        return int(self.values()["NUM_CU"])

    def num_lanes(self) -> int:
        return int(self.lanes) if self.lanes is not None else int(self.values()["LANES"])

    def march(self) -> str:
        return str(self.values()["MARCH"])


TARGETS: dict[str, Target] = {
    "stratix10": Target(
        name="stratix10", preset="stratix10",
        board="Intel Stratix 10 GX 2800 board (e.g. Bittware 520N), 4 banks DDR4-2400",
        clock_mhz=300.0, bus_bits=512, ports=4, port_gbps=19.2, efficiency=0.6,
        latencies={"fadd": 4, "fmadd": 4},
        memory="DDR4-2400, 19.2 GB/s per bank, volume interleaved over 4 banks",
        notes="fadd/fmadd: a float add or multiply-add carried through the loop in the hard "
              "FP DSP, ~4 cycles at 300 MHz (aoc may infer its single-cycle accumulator for "
              "a plain sum; not assumed); random 64-byte reads at ~60% of peak",
        aoc_board="p520_max_sg280h"),
    "alveo-u280": Target(
        name="alveo-u280", preset="alveo-u280",
        board="AMD-Xilinx Alveo U280, 8 GB HBM2 (32 pseudo-channels, 460 GB/s)",
        clock_mhz=300.0, bus_bits=256, ports=4, port_gbps=9.6, efficiency=0.6,
        latencies={"fadd": 7, "fmadd": 7},
        memory="HBM2: one 256-bit AXI port per compute unit at 300 MHz (9.6 GB/s, below "
               "a pseudo-channel's 14.4 GB/s), each port over a group of pseudo-channels",
        notes="fadd/fmadd: fp32 add latency on UltraScale+ DSP48 logic (~7 cycles at "
              "300 MHz); random 32-byte reads at ~60% of port peak",
        vitis_platform="xilinx_u280_gen3x16_xdma_1_202211_1"),
}


@functools.lru_cache(maxsize=1)
def loops() -> dict:
    """The pipeline's per-loop table (kernels/raycast_pipeline.loops.json)."""
    from lscem.runtime import kernel_dir

    return json.loads((kernel_dir() / "raycast_pipeline.loops.json").read_text())


def _loop(label: str) -> dict:
    for row in loops()["loops"]:
        if row["label"] == label:
            return row
    raise KeyError(f"no loop {label!r} in raycast_pipeline.loops.json")


def loop_ii(label: str, *, mode: str, march: str, target: Target | None = None):
    """The II the table gives loop ``label`` for ``mode`` and ``march``: a number, or, with
    ``target``, the target's latency for a named II."""
    ii = _loop(label)["ii"]
    for key in ("any", f"mode={mode}", f"march={march}"):
        if key in ii:
            v = ii[key]
            break
    else:
        raise KeyError(f"loop {label}: no II for mode={mode}, march={march}")
    if isinstance(v, str) and target is not None:
        return target.latencies[v]
    return v


def frame_ii(target: Target, mode: str, march: str | None = None) -> int:
    """Cycles per sample per lane: the slowest per-sample loop."""
    march = march or target.march()
    return max(int(loop_ii(lb, mode=mode, march=march, target=target))
               for lb in loops()["per_sample_loops"])


def volume_reads(layout: str) -> tuple[int, int]:
    """(reads, voxels per read) one lane-sample makes in ``layout`` (the MARCH loop's
    memory row): cubic (1, 8), pair (2, 4), linear (8, 1)."""
    mem = _loop("MARCH")["memory"]
    return int(mem["volume_reads_per_lane"][layout]), int(mem["voxels_per_read"][layout])


def words_per_sample(layout: str, dtype: str, bus_bits: int) -> int:
    """Bus words one lane-sample reads from the volume (the MARCH loop's memory row)."""
    mem = _loop("MARCH")["memory"]
    item = _ITEM[str(dtype)]
    reads = int(mem["volume_reads_per_lane"][layout])
    voxels = int(mem["voxels_per_read"][layout])
    return reads * max(1, math.ceil(voxels * item * 8 / bus_bits))


def predict(target: Target | str, *, samples: int, rays: int, mode: str, layout: str,
            dtype: str, num_cu: int | None = None, lanes: int | None = None,
            clock_mhz: float | None = None, counted_bytes: float | None = None,
            march: str | None = None, empty_packets: int = 0) -> dict:
    """The model's figures for one frame on ``target`` (see the module docstring)."""
    t = TARGETS[target] if isinstance(target, str) else target
    cu = int(num_cu or t.num_cu())
    ln = int(lanes or t.num_lanes())
    f = float(clock_mhz or t.clock_mhz) * 1e6
    march = march or t.march()
    ii = frame_ii(t, mode, march)
    empty_iters = loops()["empty_packet_iterations"] * int(empty_packets)
    cycles = t.fill_cycles + (samples * ii + empty_iters * ii) / (ln * cu)
    wps = words_per_sample(layout, dtype, t.bus_bits)
    bus_bytes = t.bus_bits / 8
    bw = t.ports * t.port_gbps * 1e9 * t.efficiency
    mem_bytes = samples * wps * bus_bytes
    compute_s = cycles / f
    memory_s = mem_bytes / bw
    frame_s = max(compute_s, memory_s)
    out = {
        "label": MODEL_LABEL, "target": t.name, "preset": t.preset, "clock_mhz": f / 1e6,
        "num_cu": cu, "lanes": ln, "march": march, "ii": ii, "fill_cycles": t.fill_cycles,
        "empty_packets": int(empty_packets), "cycles": cycles, "rays": int(rays),
        "words_per_sample": wps, "bus_bits": t.bus_bits, "memory_bytes": mem_bytes,
        "bandwidth_gbps": bw / 1e9, "compute_s": compute_s, "memory_s": memory_s,
        "frame_s": frame_s, "frame_ms": frame_s * 1e3,
        "msamples_per_s": samples / frame_s / 1e6 if frame_s > 0 else math.inf,
        "fps": 1.0 / frame_s if frame_s > 0 else math.inf,
        "bound": "memory" if memory_s > compute_s else "compute",
    }
    if counted_bytes is not None:
        out["memory_s_counted"] = counted_bytes / bw
    return out


def predict_all(**kw) -> dict:
    return {name: predict(t, **kw) for name, t in TARGETS.items()}


def assumptions_table() -> str:
    """Markdown table of every target's assumptions."""
    rows = ["| target | board | clock | port | ports x GB/s | efficiency | float latencies "
            "| II (mip / average / alpha) | CUs x lanes | march | fill | memory | notes |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for t in TARGETS.values():
        lat = ", ".join(f"{k} {v}" for k, v in t.latencies.items())
        iis = " / ".join(str(frame_ii(t, m)) for m in ("mip", "average", "alpha"))
        rows.append(f"| `{t.name}` | {t.board} | {t.clock_mhz:g} MHz | {t.bus_bits} bit "
                    f"| {t.ports} x {t.port_gbps:g} | {t.efficiency:g} | {lat} | {iis} "
                    f"| {t.num_cu()} x {t.num_lanes()} | {t.march()} | {t.fill_cycles} "
                    f"| {t.memory} | {t.notes} |")
    return "\n".join(rows)


def loops_table() -> str:
    """The per-loop table as markdown (docs/fpga.md carries it; a test keeps it current)."""
    rows = ["| loop | kernel | one iteration | trip count | loop-carried | II | memory per iteration |",
            "|---|---|---|---|---|---|---|"]
    for r in loops()["loops"]:
        ii = ", ".join(f"{k}: {v}" for k, v in r["ii"].items())
        mem = "; ".join(f"{k} {v if not isinstance(v, dict) else ', '.join(f'{a}: {b}' for a, b in v.items())}"
                        for k, v in r["memory"].items())
        rows.append(f"| `{r['label']}` | `{r['kernel']}` | {r['iteration']} | {r['trip']} "
                    f"| {r['carried']} | {ii} | {mem} |")
    return "\n".join(rows)


def describe() -> dict:
    return {"label": MODEL_LABEL,
            "formula": "frame_s = max((fill + (samples + empty_packets*empty_packet_iterations)*II"
                       "/(lanes*cu)) / clock, samples*words_per_sample*bus_bytes / "
                       "(ports*port_GBps*efficiency)); II and words_per_sample from "
                       "kernels/raycast_pipeline.loops.json",
            "loops": loops(),
            "targets": {n: {**dataclasses.asdict(t), "num_cu": t.num_cu(), "lanes": t.num_lanes(),
                            "march": t.march(),
                            "ii": {m: frame_ii(t, m) for m in ("mip", "minip", "average",
                                                               "nearest", "alpha")}}
                        for n, t in TARGETS.items()}}
