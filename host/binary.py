"""Prebuilt kernel binaries (``.aocx``, ``.xclbin``, or a runtime's own) and their sidecars.

An FPGA board cannot compile OpenCL C at run time: its design is compiled offline (aoc,
v++: hours) into a binary that the host loads with ``clCreateProgramWithBinary``.  The
parameters a design was built with are fixed inside it, so lscem keeps them beside it,
in a *sidecar* ``FILE.json``::

    {"format": "lscem-binary/1", "kernel_file": "raycast_pipeline.cl",
     "variant": "pipeline", "target": "INTEL_FPGA", "params": {"MODE": "mip", ...},
     "build_options": ["-DBRICK=8", ...], "frame_t": {"size": 144, "offsets": {...}},
     "device": {...}, "lscem_version": "0.1.0"}

``Renderer(binary=FILE)`` / ``lscem render --binary FILE`` load it; a request the binary
cannot serve (another mode, voxel type, layout or variant, a parameter override) is a
:class:`BinaryError` naming the parameters that differ, before anything runs.

:func:`save` writes a binary built here (on any device, PoCL and Intel's FPGA emulator
included) with its sidecar (``lscem build``); :func:`write_sidecar` writes only the
sidecar, for a binary an offline vendor compiler will produce from the printed options.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from . import params as _params

__all__ = ["BinaryError", "Binary", "load", "save", "write_sidecar", "sidecar_path",
           "KERNEL_FILES"]

FORMAT = "lscem-binary/1"

#: variant -> the kernel file its binary holds
KERNEL_FILES = {"ndrange": "raycast_ndrange.cl", "pipeline": "raycast_pipeline.cl"}


class BinaryError(ValueError):
    """A binary or its sidecar is missing, unreadable, or cannot serve a request."""


def sidecar_path(path) -> Path:
    return Path(str(path) + ".json")


@dataclasses.dataclass
class Binary:
    """A loaded binary: its bytes and what its sidecar says."""

    path: Path
    data: bytes
    kernel_file: str
    variant: str
    target: str | None
    params: dict
    frame_layout: dict
    sidecar: dict

    def describe(self) -> str:
        keys = ("MODE", "VOXEL_TYPE", "LAYOUT")
        return ", ".join(f"{k}={self.params[k]}" for k in keys)

    def mismatches(self, values: dict) -> list[str]:
        """``NAME: binary X, requested Y`` for every parameter that differs."""
        out = []
        for k in sorted(set(self.params) | set(values)):
            a, b = self.params.get(k), values.get(k)
            if a != b:
                out.append(f"{k}: binary {a!r}, requested {b!r}")
        return out

    def check_values(self, values: dict, rt=None) -> None:
        bad = self.mismatches(values)
        if bad:
            raise BinaryError(f"{self.path} was built with {self.describe()} and cannot serve "
                              f"this render: " + "; ".join(bad))
        if rt is not None and rt.target != self.target:
            raise BinaryError(f"{self.path} was built for {self.target or 'emulation'}, but "
                              f"the device {rt.info.device!r} builds for "
                              f"{rt.target or 'emulation'}")

    def check_frame_layout(self) -> None:
        from .frame import layout_record

        here = layout_record()
        if self.frame_layout != here:
            raise BinaryError(f"{self.path} was built with another frame_t layout "
                              f"({self.frame_layout}) than this lscem's ({here}): rebuild it")


def _read_sidecar(path: Path) -> dict:
    sp = sidecar_path(path)
    if not sp.is_file():
        raise BinaryError(f"{path}: no sidecar {sp} recording the build parameters "
                          f"(`lscem build` writes both; `lscem build --sidecar-only` writes "
                          f"the sidecar for a binary compiled offline)")
    try:
        side = json.loads(sp.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BinaryError(f"{sp}: not a readable JSON sidecar ({e})") from None
    if not isinstance(side, dict) or side.get("format") != FORMAT:
        raise BinaryError(f"{sp}: not an lscem binary sidecar (format {FORMAT!r} expected)")
    for k in ("kernel_file", "variant", "params", "frame_t"):
        if k not in side:
            raise BinaryError(f"{sp}: sidecar lacks {k!r}")
    try:
        _params.validate(side["params"])
        missing = sorted(set(_params.PARAMS) - set(side["params"]))
        if missing:
            raise _params.ParamError(f"missing {', '.join(missing)}")
    except _params.ParamError as e:
        raise BinaryError(f"{sp}: invalid build parameters: {e}") from None
    if side["variant"] not in KERNEL_FILES or KERNEL_FILES[side["variant"]] != side["kernel_file"]:
        raise BinaryError(f"{sp}: variant {side['variant']!r} with kernel file "
                          f"{side['kernel_file']!r} is not a lscem design")
    return side


def load(path) -> Binary:
    """Read a binary and its sidecar; raises :class:`BinaryError`."""
    path = Path(path)
    if not path.is_file():
        raise BinaryError(f"{path}: no such binary")
    side = _read_sidecar(path)
    data = path.read_bytes()
    if not data:
        raise BinaryError(f"{path}: empty file")
    return Binary(path=path, data=data, kernel_file=side["kernel_file"], variant=side["variant"],
                  target=side.get("target"), params=dict(side["params"]),
                  frame_layout=side["frame_t"], sidecar=side)


def _sidecar(rt_info, target, variant, values, options) -> dict:
    from ._version import __version__
    from .frame import layout_record

    return {"format": FORMAT, "kernel_file": KERNEL_FILES[variant], "variant": variant,
            "target": target, "params": dict(values), "build_options": list(options),
            "frame_t": layout_record(), "device": rt_info, "lscem_version": __version__}


def write_sidecar(path, *, variant: str, values: dict, target: str | None) -> Path:
    """The sidecar for a binary to be compiled offline from the options it records."""
    if variant not in KERNEL_FILES:
        raise BinaryError(f"unknown variant {variant!r}")
    _params.validate(values)
    opts = _params.build_options(values) + ([f"-D{target}"] if target else [])
    sp = sidecar_path(path)
    sp.write_text(json.dumps(_sidecar(None, target, variant, values, opts), indent=1) + "\n")
    return sp


def save(rt, path, *, variant: str, values: dict) -> tuple[Path, Path]:
    """Build ``variant``'s kernel file with ``values`` on Runtime ``rt`` and write the
    device binary to ``path`` and its sidecar beside it."""
    import pyopencl as cl

    if variant not in KERNEL_FILES:
        raise BinaryError(f"unknown variant {variant!r}")
    prg = rt.program(KERNEL_FILES[variant], values)
    bins = prg.get_info(cl.program_info.BINARIES)
    if not bins or not bins[0]:
        raise BinaryError(f"the device {rt.info.device!r} returned no program binary")
    path = Path(path)
    path.write_bytes(bytes(bins[0]))
    sp = sidecar_path(path)
    sp.write_text(json.dumps(_sidecar(rt.info.as_dict(), rt.target, variant, values,
                                      rt.options(values)), indent=1) + "\n")
    return path, sp
