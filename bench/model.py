"""FPGA performance model: what the pipeline design would do on a named board.

This is a *model*, not a measurement.  For a frame of ``samples`` samples over ``rays``
rays, on a target with ``cu`` compute units of ``lanes`` ray pipelines each:

    compute cycles = fill + (samples * II + rays * ray_overhead) / (lanes * cu)
    memory words   = samples * words_per_sample
        cubic:  one read of 8 voxels (uint8: 8 B, uint16: 16 B, float32: 32 B),
                ceil(8 * 8 * itemsize / bus_bits) bus words
        linear: eight narrow reads, one bus word each (no coalescing, no cache)
    memory seconds = memory words * bus_bytes / (ports * port_GB/s * efficiency)
    frame seconds  = max(compute cycles / clock, memory seconds)

Msamples/s and frames/s follow; ``bound`` says which term wins.  The samples are the
brute-force count (every sample inside the volume): the pipeline's sample_fetch stage
cannot stop early (raycast_pipeline.cl), so early ray termination saves compositing
work only.  With the instrumented build (``COUNT_ACCESS=1``), :func:`predict` also takes
the counted bytes and gives the memory time they imply (``memory_s_counted``).

Assumptions per target are in :data:`TARGETS` and :func:`assumptions_table`.
"""

from __future__ import annotations

import dataclasses
import math

__all__ = ["Target", "TARGETS", "predict", "predict_all", "assumptions_table", "MODEL_LABEL"]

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
    ii: dict               #: initiation interval per mode (cycles per sample per lane)
    lanes: int | None = None  #: ray pipelines per compute unit (None: the preset's LANES, else 1)
    fill_cycles: int = 300   #: pipeline depth, once per frame (stages launched once)
    ray_overhead: float = 2.0  #: cycles lost per ray at the MARCH loop's entry/exit
    memory: str = ""
    notes: str = ""

    def num_cu(self) -> int:
        from lscem.params import PRESETS

        return int(PRESETS[self.preset]["NUM_CU"])

    def num_lanes(self) -> int:
        from lscem.params import PRESETS

        if self.lanes is not None:
            return int(self.lanes)
        return int(PRESETS.get(self.preset, {}).get("LANES", 1))


TARGETS: dict[str, Target] = {
    "stratix10": Target(
        name="stratix10", preset="stratix10",
        board="Intel Stratix 10 GX 2800 board (e.g. Bittware 520N), 4 banks DDR4-2400",
        clock_mhz=300.0, bus_bits=512, ports=4, port_gbps=19.2, efficiency=0.6,
        ii={"mip": 1, "minip": 1, "average": 1, "nearest": 1, "alpha": 4},
        memory="DDR4-2400, 19.2 GB/s per bank, volume interleaved over 4 banks",
        notes="alpha II = latency of the FMA A' = A*(1-a) + a carried through the loop "
              "(hard FP DSP, ~4 cycles at 300 MHz); random 64-byte reads at ~60% of peak"),
    "alveo-u280": Target(
        name="alveo-u280", preset="alveo-u280",
        board="AMD-Xilinx Alveo U280, 8 GB HBM2 (32 pseudo-channels, 460 GB/s)",
        clock_mhz=300.0, bus_bits=256, ports=4, port_gbps=9.6, efficiency=0.6,
        ii={"mip": 1, "minip": 1, "average": 1, "nearest": 1, "alpha": 7},
        memory="HBM2: one 256-bit AXI port per compute unit at 300 MHz (9.6 GB/s, below "
               "a pseudo-channel's 14.4 GB/s), each port over a group of pseudo-channels",
        notes="alpha II = fp32 add latency on UltraScale+ DSP48 logic "
              "(~7 cycles at 300 MHz); random 32-byte reads at ~60% of port peak"),
}


def words_per_sample(layout: str, dtype: str, bus_bits: int) -> int:
    item = _ITEM[str(dtype)]
    if layout == "cubic":
        return max(1, math.ceil(8 * 8 * item / bus_bits))
    return 8


def predict(target: Target | str, *, samples: int, rays: int, mode: str, layout: str,
            dtype: str, num_cu: int | None = None, lanes: int | None = None,
            clock_mhz: float | None = None, counted_bytes: float | None = None) -> dict:
    """The model's figures for one frame on ``target`` (see the module docstring)."""
    t = TARGETS[target] if isinstance(target, str) else target
    cu = int(num_cu or t.num_cu())
    ln = int(lanes or t.num_lanes())
    f = float(clock_mhz or t.clock_mhz) * 1e6
    ii = t.ii[mode]
    cycles = t.fill_cycles + (samples * ii + rays * t.ray_overhead) / (ln * cu)
    wps = words_per_sample(layout, dtype, t.bus_bits)
    bus_bytes = t.bus_bits / 8
    bw = t.ports * t.port_gbps * 1e9 * t.efficiency
    mem_bytes = samples * wps * bus_bytes
    compute_s = cycles / f
    memory_s = mem_bytes / bw
    frame_s = max(compute_s, memory_s)
    out = {
        "label": MODEL_LABEL, "target": t.name, "preset": t.preset, "clock_mhz": f / 1e6,
        "num_cu": cu, "lanes": ln, "ii": ii, "fill_cycles": t.fill_cycles,
        "ray_overhead_cycles": t.ray_overhead, "cycles": cycles,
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
    rows = ["| target | board | clock | port | ports x GB/s | efficiency | II (mip / alpha) "
            "| CUs x lanes | fill | cycles/ray | memory | notes |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for t in TARGETS.values():
        rows.append(f"| `{t.name}` | {t.board} | {t.clock_mhz:g} MHz | {t.bus_bits} bit "
                    f"| {t.ports} x {t.port_gbps:g} | {t.efficiency:g} | {t.ii['mip']} / {t.ii['alpha']} "
                    f"| {t.num_cu()} x {t.num_lanes()} | {t.fill_cycles} | {t.ray_overhead:g} "
                    f"| {t.memory} | {t.notes} |")
    return "\n".join(rows)


def describe() -> dict:
    return {"label": MODEL_LABEL,
            "formula": "frame_s = max((fill + (samples*II + rays*ray_overhead)/(lanes*cu)) / clock, "
                       "samples*words_per_sample*bus_bytes / (ports*port_GBps*efficiency))",
            "targets": {n: {**dataclasses.asdict(t), "num_cu": t.num_cu(), "lanes": t.num_lanes()}
                        for n, t in TARGETS.items()}}
