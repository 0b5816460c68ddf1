"""The one table of kernel build parameters.

Every compile-time parameter of the OpenCL kernels is declared here exactly once, with
its default, a help text and its constraints.  From this table lscem

* validates a configuration before building (:func:`validate`),
* renders the ``-D`` options handed to the OpenCL compiler (:func:`build_options`),
* renders the parameter table of the documentation (:func:`markdown_table`).

The kernels re-check every parameter with ``#error`` (``kernels/include/params.h``),
so a build driven by something else than this module (a vendor SDK's command line,
say) still fails loudly on a bad value.  No constant is written both here and in a
kernel: the kernels only ever see the values through ``-D``.

Presets name the configurations that matter: the PoCL CPU emulation build used by the
tests and benchmarks, and the FPGA builds (an Intel Stratix 10 board, an AMD-Xilinx
Alveo U280) whose numbers feed the performance model.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping

__all__ = [
    "Param",
    "PARAMS",
    "PRESETS",
    "VOXEL_TYPES",
    "MODES",
    "LAYOUTS",
    "MARCHES",
    "ParamError",
    "resolve",
    "validate",
    "validate_for_target",
    "TARGET_CONSTRAINTS",
    "build_options",
    "markdown_table",
]


class ParamError(ValueError):
    """A build parameter has a value outside its constraints."""


#: Voxel data types by name, with their size in bytes.  A choice parameter reaches the
#: kernel as a flag, ``-DVOXEL_TYPE_UINT16`` for example, so no numeric code is shared
#: between host and kernel.
VOXEL_TYPES = {"uint8": 1, "uint16": 2, "float32": 4}

#: Compositing modes.
MODES = ("mip", "minip", "average", "nearest", "alpha")

#: Volume layouts.
LAYOUTS = ("linear", "pair", "cubic")

#: Ray march arithmetic.
MARCHES = ("float", "fixed")


def _pow2(v: int) -> bool:
    return v > 0 and (v & (v - 1)) == 0


@dataclasses.dataclass(frozen=True)
class Param:
    """One build parameter: its ``-D`` name, default, help and constraint."""

    name: str
    default: Any
    help: str
    check: Callable[[Any], bool]
    constraint: str
    choices: tuple[str, ...] | None = None

    def to_define(self, value: Any) -> str:
        """The ``-D`` option for ``value``: ``-DNAME=value``, or ``-DNAME_CHOICE`` for a
        choice parameter."""
        if self.choices is not None:
            return f"-D{self.name}_{value.upper()}"
        return f"-D{self.name}={int(value)}"


PARAMS: dict[str, Param] = {
    p.name: p
    for p in [
        Param(
            "VOXEL_TYPE", "uint16",
            "Voxel data type of the volume buffer.",
            lambda v: v in VOXEL_TYPES, "one of " + ", ".join(VOXEL_TYPES),
            choices=tuple(VOXEL_TYPES),
        ),
        Param(
            "LAYOUT", "cubic",
            "Volume layout: `linear` (plain z,y,x array, eight reads per sample; 1x the "
            "raw volume), `pair` (slice pairs: each entry a voxel and the one below it, "
            "two reads of two adjacent entries per sample; 2x) or `cubic` "
            "(cubic-bricked: each cell stores its 2x2x2 neighbourhood, one wide read per "
            "sample; about 8x).",
            lambda v: v in LAYOUTS, "one of " + ", ".join(LAYOUTS),
            choices=LAYOUTS,
        ),
        Param(
            "BRICK", 8,
            "Edge of a brick in cells (cubic layout). Cells of a brick are contiguous; "
            "addressing uses shifts and masks.",
            lambda v: isinstance(v, int) and _pow2(v) and v <= 64,
            "power of two, 1..64",
        ),
        Param(
            "MARCH", "float",
            "Ray march arithmetic: `float` (positions += dstep in float32) or `fixed` "
            "(integer positions with FIX_BITS fractional bits: the march's only "
            "loop-carried value is an integer add, II 1 on an FPGA; sample n lies at "
            "exactly P0 + n*D in every slab).",
            lambda v: v in MARCHES, "one of " + ", ".join(MARCHES),
            choices=MARCHES,
        ),
        Param(
            "FIX_BITS", 16,
            "Fractional bits of the fixed-point march (MARCH=fixed): positions up to "
            "2^(30 - FIX_BITS) voxels, trilinear weights in steps of 2^-FIX_BITS.",
            lambda v: isinstance(v, int) and 8 <= v <= 20, "8..20",
        ),
        Param(
            "PERSPECTIVE", 0,
            "Ray set-up for a perspective view (1: every ray from the eye, a step of its "
            "own, computed once per ray; the march still only adds) or a parallel one (0). "
            "Chosen per render from the view.",
            lambda v: v in (0, 1), "0 or 1",
        ),
        Param(
            "SHADE", 0,
            "Gradient shading (1: six more samples per sample give a central-difference "
            "gradient; Blinn-Phong with a head light for alpha and nearest) or none (0). "
            "Chosen per render from its shading.",
            lambda v: v in (0, 1), "0 or 1",
        ),
        Param(
            "MODE", "mip",
            "Compositing mode compiled into the pipeline.",
            lambda v: v in MODES, "one of " + ", ".join(MODES),
            choices=MODES,
        ),
        Param(
            "TF_SIZE", 256,
            "Entries of the 1-D RGBA transfer function (alpha mode).",
            lambda v: isinstance(v, int) and 2 <= v <= 4096, "2..4096",
        ),
        Param(
            "CHANNELS", 1,
            "Channels of the volume (1..4), interleaved in every layout: a voxel (linear), "
            "a slice-pair entry and a cubic cell hold all channels' values together, so "
            "one fetch serves every channel. Grey modes composite each channel on its own "
            "(its own threshold) into a partial image per channel; alpha classifies each "
            "channel through its own transfer function and merges them per sample "
            "(lscem.colour.merge_samples) into one RGBA image. Chosen per render from the "
            "volume; SHADE=1 and SKIP=1 take one channel.",
            lambda v: isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 4, "1..4",
        ),
        Param(
            "LANES", 8,
            "Rays per packet: adjacent pixels marched in lockstep (a SIMD vector on a "
            "CPU, parallel sample pipelines behind one wide channel on an FPGA).",
            lambda v: v in (1, 2, 4, 8, 16), "1, 2, 4, 8 or 16",
        ),
        Param(
            "NUM_CU", 2,
            "Compute units (replicas) of each single work-item pipeline stage; replica c "
            "takes every NUM_CU-th ray packet. FPGA builds emit NUM_CU kernels per stage "
            "(`ray_setup_0`, ...); emulation launches NUM_CU work-items.",
            lambda v: isinstance(v, int) and 1 <= v <= 16, "1..16",
        ),
        Param(
            "CHANNEL_DEPTH", 64,
            "Declared FIFO depth of each inter-stage channel on FPGA targets "
            "(emulated channels hold a whole tile instead). Vitis pipes take 16..32768.",
            lambda v: isinstance(v, int) and _pow2(v) and v <= 32768,
            "power of two, 1..32768 (XILINX_FPGA: 16..32768)",
        ),
        Param(
            "WG_X", 16,
            "NDRange work-group width in ray packets (LANES pixels each).",
            lambda v: isinstance(v, int) and 1 <= v <= 256, "1..256",
        ),
        Param(
            "WG_Y", 4,
            "NDRange work-group height in image rows.",
            lambda v: isinstance(v, int) and 1 <= v <= 256, "1..256",
        ),
        Param(
            "SKIP", 0,
            "Empty-space skipping with a per-block min/max table (1) or not (0).",
            lambda v: v in (0, 1), "0 or 1",
        ),
        Param(
            "SKIP_BLOCK", 8,
            "Edge, in cells, of a block of the empty-space-skipping table.",
            lambda v: isinstance(v, int) and _pow2(v) and 2 <= v <= 64,
            "power of two, 2..64",
        ),
        Param(
            "PARTIAL_PLANAR", 0,
            "Form of the partial image in device memory: 0, one float4 per pixel (what "
            "renders, slabs and MPI ranks exchange); 1, four planes updated in place, "
            "each update reading only what its mode continues from and writing only the "
            "pixels it changed (the one-channel accumulator's live image, NDRange; "
            "kernels/include/composite.h).",
            lambda v: v in (0, 1), "0 or 1",
        ),
        Param(
            "PAIR_READS", 0,
            "Linear layout, integer voxels: read the two x-neighbours of a row with one "
            "misaligned read of twice the width (CPU builds; x86 tolerates it).",
            lambda v: v in (0, 1), "0 or 1",
        ),
        Param(
            "ON_SLICES", 1,
            "NDRange builds of one integer-voxel channel, linear layout, parallel view, "
            "no shading, skipping or COUNT_ACCESS, modes but alpha: a packet whose every "
            "sample lies on a slice (the axis view) fetches that slice's four corners (1) "
            "instead of the eight of two slices (0); the same image bit for bit. Frames "
            "whose samples are not on slices build with 0 (one loop). FPGA builds have "
            "the one fetch.",
            lambda v: v in (0, 1), "0 or 1",
        ),
        Param(
            "INLINE_BUILTINS", 1,
            "Emulation builds: select, min, max, clamp, fmin, fmax, floor and ceil as "
            "compiler built-ins, one vector instruction each (kernels/include/builtins.h), "
            "instead of the OpenCL library's functions, which the PoCL 3.0 wheel leaves as "
            "calls where the host CPU lacks a feature its library was built for; 0 keeps "
            "the library's. FPGA builds ignore it.",
            lambda v: v in (0, 1), "0 or 1",
        ),
        Param(
            "GATHER", 0,
            "CPU builds: load the LANES words of a packet with one x86 gather (AVX2: LANES "
            "8 or 16; AVX-512F: LANES 16) where the device compiler is an x86 clang with "
            "it (PoCL); elsewhere, and with 0, one load per lane. Linear layout: the "
            "voxel pairs (PAIR_READS=1) or float32 voxels; also skip keys and alpha's "
            "transfer function.",
            lambda v: v in (0, 1), "0 or 1",
        ),
        Param(
            "GATHER_TF", 1,
            "With GATHER=1: read alpha's transfer-function rows with gathers (1) or one "
            "load per lane (0). Gathers pay for the voxels on every x86 CPU measured; for "
            "the table's eight per sample they lose on AMD Zen 5, whose CPUs get 0 "
            "(lscem.runtime.CPU_PARAMS).",
            lambda v: v in (0, 1), "0 or 1",
        ),
        Param(
            "GATHER_CELLS", 1,
            "With GATHER=1: read the pair layout's entries and the cubic layout's cells "
            "with gathers of 32-bit words (1) or one wide load per lane (0). Gathers "
            "doubled cubic MIP on an Intel Xeon with the PoCL 3.0 wheel; on AMD Zen 5 "
            "with PoCL 3.1 the lane loads are faster in both layouts, so AMD CPUs get 0 "
            "(lscem.runtime.CPU_PARAMS). The linear layout's gathers stay.",
            lambda v: v in (0, 1), "0 or 1",
        ),
        Param(
            "COUNT_ACCESS", 0,
            "Instrumented build: count words read per buffer (1) or not (0).",
            lambda v: v in (0, 1), "0 or 1",
        ),
    ]
}

#: Named presets. Each is a partial mapping over :data:`PARAMS`; missing names keep
#: their default.
PRESETS: dict[str, dict[str, Any]] = {
    # PoCL on CPUs: 16 lanes (one AVX-512 register; two AVX2 ones) read by gathers, and
    # work-groups of 8 x 4 packets (128 x 4 pixels, as 16 x 4 packets of 8 lanes were)
    "pocl": {"BRICK": 8, "NUM_CU": 2, "CHANNEL_DEPTH": 64, "PAIR_READS": 1,
             "LANES": 16, "GATHER": 1, "WG_X": 8},
    "pocl-small-brick": {"BRICK": 4, "NUM_CU": 2, "PAIR_READS": 1, "LANES": 16, "GATHER": 1,
                         "WG_X": 8},
    "pocl-large-brick": {"BRICK": 16, "NUM_CU": 2, "PAIR_READS": 1, "LANES": 16, "GATHER": 1,
                         "WG_X": 8},
    "pocl-unbricked": {"BRICK": 1, "NUM_CU": 2, "PAIR_READS": 0, "LANES": 16, "GATHER": 1,
                       "WG_X": 8},
    # Intel's FPGA emulator (lscem[intel]): the INTEL_FPGA design, every stage replica a
    # thread.  Measured (docs/fpga.md): one replica per stage and deep FIFOs are fastest
    # there (fewer blocked threads on 2 cores); 1024 is the deepest its compiler takes
    # without a "large channel" warning
    "intel-fpga-emu": {"BRICK": 8, "NUM_CU": 1, "CHANNEL_DEPTH": 1024, "MARCH": "fixed"},
    "stratix10": {"BRICK": 16, "NUM_CU": 4, "CHANNEL_DEPTH": 512, "MARCH": "fixed"},
    # one replica per group of HBM pseudo-channels (bench/model.py: 4 ports)
    "alveo-u280": {"BRICK": 8, "NUM_CU": 4, "CHANNEL_DEPTH": 256, "MARCH": "fixed"},
}


#: Constraints a vendor's compiler adds to the table's, by build target.
TARGET_CONSTRAINTS = {
    "XILINX_FPGA": [("CHANNEL_DEPTH", lambda v: 16 <= v <= 32768, "16..32768 (Vitis pipe depths)")],
    "INTEL_FPGA": [],
}


def validate_for_target(values: Mapping[str, Any], target: str | None) -> None:
    """:func:`validate`, then the constraints of ``target`` (``INTEL_FPGA``,
    ``XILINX_FPGA`` or None); FPGA targets also refuse PAIR_READS=1 (a CPU trick)."""
    validate(values)
    if target is None:
        return
    for name, check, text in TARGET_CONSTRAINTS.get(target, []):
        if name in values and not check(values[name]):
            raise ParamError(f"build parameter {name}={values[name]!r} is invalid for "
                             f"{target}: must be {text}")
    if values.get("PAIR_READS") == 1:
        raise ParamError(f"PAIR_READS=1 (misaligned paired reads) is for CPU builds; "
                         f"{target} takes PAIR_READS=0")
    if values.get("GATHER") == 1:
        raise ParamError(f"GATHER=1 (x86 gathers) is for CPU builds; {target} takes GATHER=0")


def resolve(preset: str | None = None, **overrides: Any) -> dict[str, Any]:
    """Full parameter dict: defaults, then ``preset``, then ``overrides``; validated."""
    values = {name: p.default for name, p in PARAMS.items()}
    if preset is not None:
        if preset not in PRESETS:
            raise ParamError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
        values.update(PRESETS[preset])
    for name, v in overrides.items():
        if name not in PARAMS:
            raise ParamError(f"unknown build parameter {name!r}; known: {', '.join(PARAMS)}")
        values[name] = v
    validate(values)
    return values


def validate(values: Mapping[str, Any]) -> None:
    """Raise :class:`ParamError` naming the first parameter that breaks its constraint."""
    for name, v in values.items():
        p = PARAMS.get(name)
        if p is None:
            raise ParamError(f"unknown build parameter {name!r}")
        if not p.check(v):
            raise ParamError(f"build parameter {name}={v!r} is invalid: must be {p.constraint}")
    # the combinations the kernels refuse (params.h): one channel per gradient and
    # per block key
    if values.get("CHANNELS", 1) > 1:
        for other, why in (("SHADE", "per-channel gradients are not built"),
                           ("SKIP", "the block table keys one channel")):
            if values.get(other, 0) == 1:
                raise ParamError(f"build parameter {other}=1 takes CHANNELS=1, got "
                                 f"CHANNELS={values['CHANNELS']}: {why}")


def build_options(values: Mapping[str, Any]) -> list[str]:
    """The ``-D NAME=value`` options for a validated parameter dict."""
    validate(values)
    return [PARAMS[name].to_define(v) for name, v in sorted(values.items())]


def markdown_table() -> str:
    """The documentation table of all build parameters."""
    rows = ["| parameter | default | constraint | meaning |", "|---|---|---|---|"]
    for p in PARAMS.values():
        rows.append(f"| `{p.name}` | `{p.default}` | {p.constraint} | {p.help} |")
    rows.append("")
    rows.append("| preset | values |")
    rows.append("|---|---|")
    for name, vals in PRESETS.items():
        rows.append(f"| `{name}` | " + ", ".join(f"{k}={v}" for k, v in vals.items()) + " |")
    return "\n".join(rows)


def parameters_doc() -> str:
    """docs/parameters.md, rendered from the table (``lscem params``)."""
    return ("# Kernel build parameters\n\n"
            "Generated from `host/params.py` (the one declaration of every `-D` parameter) by\n"
            "`lscem params > docs/parameters.md`; `tests/test_kernels_build.py` checks\n"
            "that this file is current.  The kernels re-check each value with `#error`\n"
            "(`kernels/include/params.h`).  A choice parameter reaches the kernel as a flag\n"
            "(`-DMODE_MIP`), the others as `-DNAME=value`.\n\n" + markdown_table() + "\n")
