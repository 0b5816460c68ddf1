"""``--channels`` on the command line: ``lscem render`` of 2-4 channels blended in colour
(the grey modes; lscem.multichannel), and the helpers ``lscem view`` and ``lscem
acquire`` share with it."""

from __future__ import annotations

import json
import statistics
import time

import numpy as np

from .common import CliError, check_channels_mode, json_record

__all__ = ["check_channels_mode", "render_channels_cmd", "channel_json", "write_outputs"]


def _compensate(cs, mode):
    """Depth-attenuation compensation per channel (each channel its own fit)."""
    from ..attenuation import compensate_stack

    data, reports = [], []
    for k in range(cs.n_channels):
        d, rep = compensate_stack(cs.data[k], float(cs.spacing[0]), mode)
        data.append(d)
        reports.append({"channel": cs.channels[k], **rep})
    return np.stack(data), reports


def channel_meta(settings) -> dict:
    return {"channels": list(settings.indices),
            "colours": [s["colour"] for s in settings.as_dict()["channels"]],
            "windows": [list(w) if w else None for w in settings.windows]}


def write_outputs(out, mode: str, cf, meta: dict) -> dict:
    """Write a ChannelFrame by extension; the JSON field ``outputs``."""
    from ..outputs import write_channel_image

    if out is None:
        return {"outputs": []}
    try:
        files = write_channel_image(out, mode, cf.images if mode != "alpha" else
                                    cf.frames[0].image, cf.rgb8, cf.depths,
                                    meta={**meta, **channel_meta(cf.settings)})
    except OSError as e:
        raise CliError(f"-o {out}: cannot write ({e.strerror or e})") from None
    return {"outputs": [str(f) for f in files]}


def channel_json(cfs) -> list[dict]:
    """Per-channel figures over repeated renders: the settings of each channel and its
    kernel ms (median, all), samples, Msamples/s."""
    last = cfs[-1]
    out = []
    for k, d in enumerate(last.channel_dicts()):
        ms = [cf.frames[k].kernel_ms for cf in cfs]
        med = statistics.median(ms)
        d["kernel_ms"] = {"median": med, "min": min(ms), "max": max(ms), "all": ms}
        d["msamples_per_s"] = d["samples"] / (med * 1e3) if med > 0 else None
        out.append(d)
    return out


def render_channels_cmd(args, out) -> int:
    """``lscem render --channels C0,C1,...``."""
    from ..multichannel import render_channels
    from .common import load_channels, renderer_from_args, shading_from_args, view_from_args

    cs, settings = load_channels(args)          # checks the options, then the mode
    attenuation = None
    if getattr(args, "attenuation", "off") != "off":
        from ..io import ChannelStack

        data, attenuation = _compensate(cs, args.attenuation)
        cs = ChannelStack(data, cs.channels, cs.spacing, cs.source, cs.metadata)
    shading = shading_from_args(args)
    view = view_from_args(args)
    r = renderer_from_args(args)
    cfs = []
    t0 = time.perf_counter()
    for _ in range(args.repeat):
        cfs.append(render_channels(r, cs, view, args.mode, settings, shading=shading))
    wall = time.perf_counter() - t0
    cf = cfs[-1]
    src = str(args.stack) if args.stack is not None else "phantom"
    extra = write_outputs(out, args.mode, cf, {"input": src})
    ms = [x.kernel_ms for x in cfs]
    shown = str(out) if out is not None else "/dev/null"
    desc = {"input": src, "shape": list(cs.shape), "dtype": str(cs.data.dtype),
            "spacing": list(cs.spacing)}
    if args.json:
        rec = {
            # kernel times: all channels' renders of one frame together
            **json_record(r, args, view, cf.samples, ms, wall, shown, extra, desc),
            "n_channels": len(settings),
            "channels": channel_json(cfs),
            "settings": cf.settings.as_dict(),
            "blend": "additive" if args.mode != "alpha" else (
                "alpha (merged per sample)" if len(settings) > 1 else "alpha (one channel)"),
            "params": {k: v for k, v in cf.frames[0].params.items()},
            "attenuation": attenuation if attenuation is not None else {"mode": "off"},
        }
        print(json.dumps(rec, default=float))
    else:
        cols = ",".join(s["colour"] for s in cf.settings.as_dict()["channels"])
        print(f"{src} {tuple(cs.shape)} {cs.data.dtype} channels "
              f"{','.join(map(str, settings.indices))} ({cols}) -> {shown} "
              f"({args.mode}, {view.size[0]}x{view.size[1]}, {r.strategy.name}/{r.layout}) on "
              f"{r.device_info.device} [{r.device_info.platform_version}]: "
              f"{statistics.median(ms):.1f} ms/frame for {len(settings)} channels "
              f"({', '.join(f'{m:.1f}' for m in cf.channel_ms)} ms)")
    return 0
