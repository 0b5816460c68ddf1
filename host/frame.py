"""The kernel-argument struct ``frame_t``, matched on the host.

``kernels/include/frame.h`` declares ``frame_t`` once: a frame's ray geometry and
compositing parameters, which every kernel and pipeline stage takes as one pointer.
This module reads the field list from that header, turns it into a NumPy dtype and
has the device confirm the layout twice:

* :func:`pyopencl.tools.match_dtype_to_c_struct` compiles the declaration it derives
  from the dtype and returns the dtype with the device's offsets;
* a probe kernel generated from the parsed field names includes the header itself and
  reports ``sizeof(frame_t)`` and every field's offset.

Both must agree with the dtype the host packs (:func:`frame_dtype`), or
:class:`FrameLayoutError` names the first field that differs.  A prebuilt binary
(``Renderer(binary=...)``) cannot compile a probe; its sidecar records the layout it
was built with, and :func:`layout_record` is compared with that instead.
"""

from __future__ import annotations

import re

import numpy as np

__all__ = ["FrameLayoutError", "frame_fields", "frame_dtype", "layout_record", "check_device",
           "device_dtype", "probe_source", "pack", "clip_planes_max", "clip_fields"]


class FrameLayoutError(RuntimeError):
    """The host's frame_t dtype and the device's layout of frame.h disagree."""


#: OpenCL C types frame.h may use -> (NumPy scalar type, lanes)
_TYPES = {"float4": (np.float32, 4), "int4": (np.int32, 4), "uint4": (np.uint32, 4),
          "float": (np.float32, 1), "int": (np.int32, 1), "uint": (np.uint32, 1)}

_cache: dict = {}


def _header_text() -> str:
    from .runtime import kernel_dir

    return (kernel_dir() / "include" / "frame.h").read_text()


def frame_fields(text: str | None = None) -> list[tuple[str, str]]:
    """(type, name) of every field of frame_t, in declaration order, parsed from frame.h."""
    text = _header_text() if text is None else text
    m = re.search(r"FRAME_FIELDS_BEGIN.*?typedef\s+struct\s*\{(.*?)\}\s*frame_t\s*;.*?FRAME_FIELDS_END",
                  text, re.S)
    if not m:
        raise FrameLayoutError("kernels/include/frame.h: no `typedef struct { ... } frame_t;` "
                               "between FRAME_FIELDS_BEGIN and FRAME_FIELDS_END")
    fields = []
    for decl in m.group(1).split(";"):
        decl = decl.strip()
        if not decl:
            continue
        dm = re.fullmatch(r"(\w+)\s+(\w+(?:\s*,\s*\w+)*)", decl)
        if not dm or dm.group(1) not in _TYPES:
            raise FrameLayoutError(f"kernels/include/frame.h: cannot read field declaration "
                                   f"{decl!r} (types understood: {', '.join(_TYPES)})")
        fields += [(dm.group(1), n.strip()) for n in dm.group(2).split(",")]
    return fields


def clip_planes_max(text: str | None = None) -> int:
    """How many clip planes frame_t holds: its fields ``plane0``, ``plane1``, ...; checked
    against frame.h's ``CLIP_PLANES``, so the count is written once in the declaration."""
    if text is None:
        if "clip_planes" not in _cache:
            _cache["clip_planes"] = clip_planes_max(_header_text())
        return _cache["clip_planes"]
    names = [n for _, n in frame_fields(text)]
    k = 0
    while f"plane{k}" in names:
        k += 1
    m = re.search(r"#define\s+CLIP_PLANES\s+(\d+)", text)
    if not m or int(m.group(1)) != k:
        raise FrameLayoutError(f"kernels/include/frame.h: CLIP_PLANES must equal the {k} "
                               f"plane fields of frame_t")
    return k


def frame_dtype() -> np.dtype:
    """The dtype of frame_t by the OpenCL C alignment rules (a vector of n lanes aligns
    to its size), computed on the host alone."""
    if "dtype" not in _cache:
        names, formats, offsets = [], [], []
        off = 0
        align_max = 1
        for ctype, name in frame_fields():
            base, lanes = _TYPES[ctype]
            size = np.dtype(base).itemsize * lanes
            off = -(-off // size) * size
            names.append(name)
            formats.append((base, lanes) if lanes > 1 else base)
            offsets.append(off)
            off += size
            align_max = max(align_max, size)
        itemsize = -(-off // align_max) * align_max
        _cache["dtype"] = np.dtype({"names": names, "formats": formats, "offsets": offsets,
                                    "itemsize": itemsize})
    return _cache["dtype"]


def layout_record(dtype: np.dtype | None = None) -> dict:
    """sizeof and field offsets, as a binary's sidecar records them."""
    dt = dtype or frame_dtype()
    return {"size": dt.itemsize, "offsets": {n: int(dt.fields[n][1]) for n in dt.names}}


def clip_fields(geom) -> dict:
    """frame_t's clip fields (nplanes, clip_box, clip_lo, clip_hi, plane0 ..) of a
    RayGeometry."""
    k = clip_planes_max()
    planes = np.asarray(geom.planes, np.float64).reshape(-1, 4)
    out = {"nplanes": planes.shape[0], "clip_box": int(geom.clip_box is not None),
           "clip_lo": geom.clip_box[0] if geom.clip_box is not None else np.zeros(3),
           "clip_hi": geom.clip_box[1] if geom.clip_box is not None else np.zeros(3)}
    for i in range(k):
        out[f"plane{i}"] = planes[i] if i < planes.shape[0] else np.zeros(4)
    return out


def probe_source() -> str:
    """A kernel that reports sizeof(frame_t) and the offset of each parsed field."""
    lines = ['#include "frame.h"',
             "__kernel void frame_layout(__global uint* restrict out)", "{",
             "    out[0] = (uint)sizeof(frame_t);"]
    for i, (_, name) in enumerate(frame_fields()):
        lines.append(f"    out[{i + 1}] = (uint)__builtin_offsetof(frame_t, {name});")
    lines.append("}")
    return "\n".join(lines) + "\n"


def _pyopencl_dtype(device, context) -> np.dtype:
    """frame_t's dtype as pyopencl.tools.match_dtype_to_c_struct lays it out on device."""
    import pyopencl.cltypes as clt
    from pyopencl.tools import match_dtype_to_c_struct

    cl_types = {"float4": clt.float4, "int4": clt.int4, "uint4": clt.uint4,
                "float": np.float32, "int": np.int32, "uint": np.uint32}
    dt = np.dtype([(name, cl_types[ctype]) for ctype, name in frame_fields()])
    matched, _decl = match_dtype_to_c_struct(device, "frame_t", dt, context)
    return matched


def check_device(rt) -> np.dtype:
    """Check the host's frame_t dtype against the device of Runtime ``rt`` (once per
    device); returns the dtype.  Raises :class:`FrameLayoutError`."""
    import pyopencl as cl

    from .runtime import kernel_dir

    key = (rt.info.platform, rt.info.platform_version, rt.info.device, rt.info.driver_version)
    if key in _cache:
        return _cache[key]
    host = frame_dtype()
    want = layout_record(host)
    with rt.build_log_filter():
        matched = _pyopencl_dtype(rt.device, rt.context)
    got = layout_record(matched)
    if got != want:
        raise FrameLayoutError(f"frame_t on {rt.info.device}: pyopencl's "
                               f"match_dtype_to_c_struct lays it out as {got}, the host as {want}")
    fields = frame_fields()
    with rt.build_log_filter():
        prg = cl.Program(rt.context, probe_source()).build(
            options=rt.platform_options() + ["-I", str(kernel_dir() / "include")])
    out = cl.Buffer(rt.context, cl.mem_flags.WRITE_ONLY, size=4 * (len(fields) + 1))
    prg.frame_layout(rt.queue, (1,), (1,), out)
    res = np.empty(len(fields) + 1, np.uint32)
    cl.enqueue_copy(rt.queue, res, out).wait()
    if int(res[0]) != host.itemsize:
        raise FrameLayoutError(f"sizeof(frame_t) is {int(res[0])} on {rt.info.device}, "
                               f"{host.itemsize} on the host")
    for (_, name), off in zip(fields, res[1:]):
        if int(off) != want["offsets"][name]:
            raise FrameLayoutError(f"frame_t.{name} is at byte {int(off)} on {rt.info.device}, "
                                   f"at {want['offsets'][name]} on the host")
    _cache[key] = host
    return host


def device_dtype(rt) -> np.dtype:
    """frame_t's dtype for the device of Runtime ``rt``: checked against the device
    (:func:`check_device`, once per device), or, where the runtime loads prebuilt
    binaries (which cannot compile a probe), against the layout their sidecars record."""
    if rt.binaries:
        for b in rt.binaries.values():
            b.check_frame_layout()
        return frame_dtype()
    return check_device(rt)


def pack(**values) -> np.ndarray:
    """A one-element frame_t array; every field must be given (a vector as 3 or 4
    numbers: a missing 4th is 0), padding fields excepted."""
    dt = frame_dtype()
    rec = np.zeros(1, dt)
    missing = [n for n in dt.names if n not in values and not n.startswith("pad")]
    unknown = [n for n in values if n not in dt.names]
    if missing or unknown:
        raise TypeError(f"frame_t: missing fields {missing}, unknown fields {unknown}")
    for name, v in values.items():
        field = rec[name]
        if field.ndim == 2:                      # a vector field, shape (1, lanes)
            a = np.zeros(field.shape[1], field.dtype)
            v = np.asarray(v, dtype=np.float64).ravel()
            a[:v.size] = v
            rec[name][0] = a
        else:
            rec[name] = v
    return rec
