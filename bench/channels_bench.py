"""Multi-channel benchmarks (issue 13): C-channel renders and the C-channel accumulative
update of the phantom, blended additively (lscem.multichannel, lscem.colour).

The channels: channel c is the phantom generated with seed c (the same tissue model,
its own noise and cell placement), so every channel has the phantom's statistics and
each its own structure.  Rates count the samples of every channel (``samples`` is the
sum; Msamples/s over the frame's whole device time).  Each row names the path the
channels take through the device, ``channel_path``: ``"one launch (CHANNELS=C)"`` (the
kernels' multi-channel build renders all channels of a frame or update in one launch,
lscem.multichannel; over MPI the ranks still launch once per channel,
lscem.cluster.render.CHANNEL_PATH).

Validation, independent of the renderer: every channel against the float64 reference
(:func:`lscem.reference.reference_render`, exact sample positions, as the one-channel
rows, on the same rows), then the blend -- each channel's reference image through the
window the render used, times its colour, added and clipped (lscem.colour's rule) --
against the blend of the channels the renderer gave.  The blend's tolerance is each
channel's value tolerance carried through its window (``TOL_REL * range / (hi - lo)``,
summed over the channels); nearest's hit flips and hits on another sample (allowed per channel, ``TOL_FLIP``) are
left out of the blend's comparison and counted.
"""

from __future__ import annotations

import time

import numpy as np

from .benchmarks import POCL_LABEL, Dataset, shape_name, view_name
from .lifecycle import (TOL_FLIP, TOL_REL, Benchmark, Outcome, Validation, compare_partials, nearest_flips,
                        row_stride, value_range)

__all__ = ["ChannelRenderBench", "ChannelAccumulateBench", "channel_datasets", "CHANNEL_PATH",
           "PER_CHANNEL_PATH"]

#: How the rows' channels are rendered (lscem.cluster.render.CHANNEL_PATH names the path
#: over MPI: per-channel launches).
CHANNEL_PATH = "one launch (CHANNELS=C)"
#: The path of the rows that render each channel alone (C single-channel launches, the
#: same blend): what the one launch is measured against.
PER_CHANNEL_PATH = "per-channel launches"


def channel_datasets(ctx, shape, dtype, n: int) -> list[Dataset]:
    """The phantom of seeds 0..n-1 (seed 0: the suite's own dataset), cached in ctx."""
    out = [ctx.dataset(shape, dtype)]
    for seed in range(1, n):
        key = ("phantom", tuple(int(s) for s in shape), np.dtype(dtype).name, "seed", seed)
        ds = ctx._datasets.get(key)
        if ds is None:
            from lscem.phantom import PHANTOM_SPACING, phantom
            from lscem.render import Renderer

            t = time.perf_counter()
            stack = phantom(tuple(shape), seed=seed, dtype=np.dtype(dtype))
            vol = ctx.lscem.Volume(stack, PHANTOM_SPACING)
            r = ctx.renderer("ndrange", "cubic")
            ds = Dataset(key, stack, vol, PHANTOM_SPACING, Renderer.default_tf(vol),
                         float(r.default_threshold(vol)))
            ctx._datasets[key] = ds
            ctx.progress(f"generated phantom {shape_name(shape)} seed {seed} in "
                         f"{time.perf_counter() - t:.1f} s")
        out.append(ds)
    return out


def _reference_image(ctx, ds, stack, key, view, mode, geometry, stride, threshold):
    """One channel's float64 reference partial (rows ``::stride``) and its finished image."""
    from lscem.render import finish

    kw = {"threshold": threshold} if mode == "nearest" else {}
    ref, info = ctx.refs.get(key, stack, ds.spacing, view, mode, geometry, stride, **kw)
    return ref, finish(mode, np.asarray(ref, np.float32))[0].astype(np.float64), info


def _blend_rule(images, colours, windows) -> np.ndarray:
    """lscem.colour's additive rule written out in float64 (the reference's blend)."""
    out = np.zeros(images[0].shape + (3,))
    for img, k, (lo, hi) in zip(images, colours, windows):
        u = (np.asarray(img, np.float64) - lo) / (hi - lo)
        u = np.where(np.isfinite(u), np.clip(u, 0.0, 1.0), 0.0)
        out += u[..., None] * np.asarray(k, np.float64)
    return np.clip(out, 0.0, 1.0)


def _validate_channels(ctx, mode, dtype, partials, rgb, settings, datasets, stacks, keys,
                       view, geometry, stride) -> Validation:
    """Per channel against its float64 reference, then the blend (module docstring)."""
    per, refs, flips = [], [], None
    ok = True
    for c, (ds, st, key) in enumerate(zip(datasets, stacks, keys)):
        ref, ref_img, info = _reference_image(ctx, ds, st, key, view, mode, geometry, stride,
                                              settings[c].threshold)
        v = compare_partials(mode, partials[c][::stride], ref, dtype)
        per.append({"channel": c, "ok": v.ok, "error": v.error, "details": v.details,
                    "reference_samples": int(info["samples"]), "reason": v.reason})
        ok = ok and v.ok
        refs.append(ref_img)
        if mode == "nearest":
            flipped, moved = nearest_flips(partials[c][::stride], ref)
            f = flipped | moved                  # hit on another sample, or not at all
            flips = f if flips is None else flips | f
    want = _blend_rule(refs, settings.colours, settings.windows)
    got = np.asarray(rgb, np.float64)[::stride]
    vr = value_range(dtype)
    tol = sum(TOL_REL * vr / (w[1] - w[0]) for w in settings.windows)
    keep = np.ones(want.shape[:2], bool) if flips is None else ~flips
    err_blend = float(np.max(np.abs(got - want)[keep], initial=0.0))
    blend_ok = err_blend <= tol and (flips is None or flips.mean() <= TOL_FLIP * len(refs))
    err = max(p["error"] for p in per)
    reason = "; ".join(f"channel {p['channel']}: {p['reason']}" for p in per if not p["ok"])
    if not blend_ok:
        reason = (reason + "; " if reason else "") + (
            f"blend max |RGB - reference blend| = {err_blend:.3g} > {tol:.3g}")
    details = {"channels": per, "blend_error": err_blend, "blend_tolerance": tol,
               "blend_unit": "absolute RGB in [0, 1]", "row_stride": stride,
               "rows_validated": int(want.shape[0]),
               "against": "float64 reference per channel, blended by lscem.colour's rule"}
    if flips is not None:
        details["blend_pixels_left_out_for_hit_flips"] = int(flips.sum())  # incl. moved hits
    return Validation(bool(ok and blend_ok), err, "fraction of value range (worst channel)",
                      TOL_REL, details, reason)


class ChannelRenderBench(Benchmark):
    """One C-channel frame: :func:`lscem.multichannel.render_channels` (one launch for
    every channel, then the blend), or, ``per_channel=True``, each channel rendered alone
    and the same blend (C launches: what the one launch saves or costs); kernel time of
    all channels."""

    kind = "render-channels"
    group = "channels"
    label = POCL_LABEL

    def __init__(self, ctx, *, n_channels=2, mode="mip", variant="ndrange", layout="cubic",
                 dtype="uint16", shape=(32, 256, 256), size=(256, 256), rotate=(30, 20, 0),
                 per_channel: bool = False):
        self.ctx, self.n = ctx, int(n_channels)
        self.mode, self.variant, self.layout = mode, variant, layout
        self.dtype, self.shape, self.size = np.dtype(dtype).name, tuple(shape), tuple(size)
        self.rotate = tuple(float(a) for a in rotate)
        self.per_channel = bool(per_channel)
        self.path = PER_CHANNEL_PATH if self.per_channel else CHANNEL_PATH
        self.name = (f"channels/{self.n}ch/{variant}/{layout}/{mode}/{self.dtype}/"
                     f"{shape_name(self.shape)}/{shape_name(self.size)}/{view_name(self.rotate)}"
                     + ("/per-channel" if self.per_channel else ""))

    def params(self) -> dict:
        return {"n_channels": self.n, "channels": list(range(self.n)), "mode": self.mode,
                "variant": self.variant, "layout": self.layout, "dtype": self.dtype,
                "shape": list(self.shape), "size": list(self.size),
                "rotate": list(self.rotate), "channel_path": self.path,
                "volume": f"phantom seeds 0..{self.n - 1}", "blend": "additive"}

    def _per_channel(self, r, vols, view, mode, settings):
        """Each channel alone, then the same blend (lscem.multichannel's rule)."""
        from lscem.multichannel import ChannelFrame, _blend

        frames = [r.render(v, view, mode, **({"threshold": st.threshold} if mode == "nearest"
                                             else {}))
                  for v, st in zip(vols, settings)]
        rgb, rgb8 = _blend(mode, [f.image for f in frames], settings)
        return ChannelFrame(mode=mode, frames=frames, settings=settings, rgb=rgb, rgb8=rgb8)

    def generate(self):
        from lscem.channels import ChannelSettings
        from lscem.multichannel import render_channels, resolve_settings

        self.render_channels = self._per_channel if self.per_channel else render_channels
        self.dss = channel_datasets(self.ctx, self.shape, self.dtype, self.n)
        self.vols = [ds.volume for ds in self.dss]
        self.view = self.ctx.lscem.View(rotate=self.rotate, size=self.size)
        self.r = self.ctx.renderer(self.variant, self.layout)
        # windows (each channel's own range) and thresholds (each its Otsu) resolved once,
        # untimed, as a session resolves them
        st = ChannelSettings.build(range(self.n),
                                   thresholds=[ds.threshold for ds in self.dss]
                                   if self.mode == "nearest" else None)
        self.settings = resolve_settings(st, self.vols, self.mode)

    def execute(self) -> Outcome:
        t = time.perf_counter()
        cf = self.render_channels(self.r, self.vols, self.view, self.mode, self.settings)
        wall = (time.perf_counter() - t) * 1e3
        return Outcome(cf.partials, {"kernel_ms": cf.kernel_ms, "wall_ms": wall},
                       {"frame": cf, "channel_kernel_ms": cf.channel_ms})

    def validate(self, o: Outcome) -> Validation:
        cf = o.extra["frame"]
        stride = row_stride(cf.samples // self.n, self.size[1], self.ctx.validate_budget)
        return _validate_channels(self.ctx, self.mode, self.dtype, cf.partials, cf.rgb, cf.settings, self.dss, [ds.stack for ds in self.dss],
                                  [ds.key for ds in self.dss], self.view,
                                  cf.frames[0].geometry, stride)

    def report(self, entry, validation, reps):
        if not reps:
            return entry
        cf = reps[0].extra["frame"]
        entry["samples"] = int(cf.samples)
        entry["channel_samples"] = [int(f.samples) for f in cf.frames]
        entry["rays"] = int(self.size[0] * self.size[1])
        entry["channel_path"] = self.path
        entry["channels"] = cf.settings.as_dict()["channels"]
        entry["launch"] = self.r.describe()
        entry["defines"] = dict(cf.frames[0].params)
        entry["msamples_per_s"] = _msps(cf.samples, entry)
        ck = [r.extra["channel_kernel_ms"] for r in reps]
        entry["channel_kernel_ms"] = [
            {"median": float(np.median([x[c] for x in ck])), "all": [x[c] for x in ck]}
            for c in range(self.n)]
        return entry


def _msps(samples, e) -> dict:
    def f(ms):
        return samples / (ms * 1e3) if ms and ms > 0 else None

    return {"median": f(e.get("median")), "min": f(e.get("max")), "max": f(e.get("min")),
            "unit": "Msamples/s", "counts": "samples of every channel"}


class ChannelAccumulateBench(Benchmark):
    """C-channel accumulative update: :class:`lscem.multichannel.ChannelAccumulator`
    compositing ``chunk`` new slices of every channel onto volumes that already hold
    ``depth - chunk`` (the one-channel ``accumulate/...`` rows' measure); kernel time of
    all channels' updates."""

    kind = "accumulate-channels"
    group = "channels"
    label = POCL_LABEL

    def __init__(self, ctx, *, n_channels=2, depth, chunk=1, mode="mip", variant="ndrange",
                 layout="cubic", dtype="uint16", shape=(32, 256, 256), size=(256, 256),
                 rotate=(30, 20, 0)):
        self.ctx, self.n, self.depth, self.chunk = ctx, int(n_channels), int(depth), int(chunk)
        self.mode, self.variant, self.layout = mode, variant, layout
        self.dtype, self.shape, self.size = np.dtype(dtype).name, tuple(shape), tuple(size)
        self.rotate = tuple(float(a) for a in rotate)
        self.name = (f"channels/accumulate/{self.n}ch/{variant}/{layout}/{mode}/{self.dtype}/"
                     f"{shape_name(self.shape)}/{shape_name(self.size)}/"
                     f"{view_name(self.rotate)}/depth={self.depth}/chunk={self.chunk}")

    def params(self) -> dict:
        return {"n_channels": self.n, "channels": list(range(self.n)), "mode": self.mode,
                "variant": self.variant, "layout": self.layout, "dtype": self.dtype,
                "shape": list(self.shape), "size": list(self.size),
                "rotate": list(self.rotate), "depth": self.depth, "chunk": self.chunk,
                "channel_path": CHANNEL_PATH, "volume": f"phantom seeds 0..{self.n - 1}",
                "blend": "additive"}

    def generate(self):
        from lscem.channels import ChannelSettings
        from lscem.multichannel import ChannelAccumulator, resolve_settings

        self.Acc = ChannelAccumulator
        self.dss = channel_datasets(self.ctx, self.shape, self.dtype, self.n)
        self.view = self.ctx.lscem.View(rotate=self.rotate, size=self.size)
        self.r = self.ctx.renderer(self.variant, self.layout)
        st = ChannelSettings.build(range(self.n),
                                   thresholds=[ds.threshold for ds in self.dss]
                                   if self.mode == "nearest" else None)
        self.settings = resolve_settings(st, [ds.volume for ds in self.dss], self.mode)

    def execute(self) -> Outcome:
        lscem = self.ctx.lscem
        vols = [lscem.Volume.growing(ds.stack.shape[1:], self.shape[0], ds.stack.dtype,
                                     ds.spacing) for ds in self.dss]
        first = max(self.depth - self.chunk, 2)
        for k in range(first):
            for v, ds in zip(vols, self.dss):
                v.append(ds.stack[k])
        acc = self.Acc(self.r, vols, self.view, self.mode, self.settings)
        try:
            before = acc.update()
            for k in range(first, self.depth):
                for v, ds in zip(vols, self.dss):
                    v.append(ds.stack[k])
            t = time.perf_counter()
            up = acc.update()
            wall = (time.perf_counter() - t) * 1e3
        finally:
            acc.close()
        self._vols = vols
        # the samples this update composited, every channel: the partial's per-ray sample
        # counts (mip, minip, average) after the update less before it
        samples = None
        if self.mode in ("mip", "minip", "average"):
            samples = int(sum(np.rint(u.partial[..., 1].astype(np.float64)).sum()
                              - np.rint(b.partial[..., 1].astype(np.float64)).sum()
                              for u, b in zip(up.updates, before.updates)))
        return Outcome(np.stack([u.partial for u in up.updates]),
                       {"kernel_ms": float(up.kernel_ms), "wall_ms": wall},
                       {"update": up, "settings": acc.settings, "samples": samples,
                        "channel_kernel_ms": [float(u.kernel_ms) for u in up.updates]})

    def validate(self, o: Outcome) -> Validation:
        up = o.extra["update"]
        settings = o.extra["settings"]
        stacks = [ds.stack[: self.depth] for ds in self.dss]
        keys = [ds.key + ("depth", self.depth) for ds in self.dss]
        # the rays of the growing volumes (their geometry fixed by the capacity): a full
        # render of channel 0's slices so far gives them, and the sample count
        kw = {"threshold": settings[0].threshold} if self.mode == "nearest" else {}
        full = self.r.render(self._vols[0], self.view, self.mode, **kw)
        stride = row_stride(full.samples, self.size[1], self.ctx.validate_budget)
        v = _validate_channels(self.ctx, self.mode, self.dtype, o.output, up.image, settings,
                               self.dss, stacks, keys, self.view, full.geometry, stride)
        v.details["against_note"] = ("the accumulated image after depth slices against the "
                                     "float64 reference of those slices")
        return v

    def report(self, entry, validation, reps):
        entry.update(series="accumulative update, channels", x=self.depth,
                     x_label="depth (slices)", channel_path=CHANNEL_PATH)
        if reps:
            up = reps[0].extra["update"]
            entry["full_render"] = bool(up.full_render)
            entry["channels"] = reps[0].extra["settings"].as_dict()["channels"]
            smp = reps[0].extra["samples"]
            if smp is not None:
                entry["samples"] = smp
                entry["msamples_per_s"] = {**_msps(smp, entry),
                                           "counts": "samples of every channel this update "
                                                     "composited"}
            ck = [r.extra["channel_kernel_ms"] for r in reps]
            entry["channel_kernel_ms"] = [
                {"median": float(np.median([x[c] for x in ck])), "all": [x[c] for x in ck]}
                for c in range(self.n)]
        return entry
