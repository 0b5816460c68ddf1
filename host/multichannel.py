"""Rendering 2-4 channels together: one launch for all channels, blended in colour.

The channels are interleaved in one :class:`lscem.volume.ChannelVolume` and rendered by
the kernels' multi-channel build (build parameter ``CHANNELS``,
kernels/include/channels.h): one fetch serves every channel of a sample.  In ``mip``,
``minip``, ``average`` and ``nearest`` each channel composites on its own (its own
extremum, average or first hit, nearest with its own threshold) into a partial image of
its own -- bit for bit what :meth:`lscem.Renderer.render` gives for that channel alone
-- finished as today and blended additively by :func:`lscem.colour.composite` (the rule
is in :mod:`lscem.colour`).  ``alpha`` merges the channels *per sample* in the kernel
(each through its own transfer function, times its colour; :func:`lscem.colour.merge_samples`)
and composites the merged samples front to back: one RGBA image
(:func:`lscem.colour.composite_rays` is its float64 reference).  This module does that
for a still render (:func:`render_channels`) and for the online accumulation
(:class:`ChannelAccumulator`: the channels' growing Volumes mirrored into one growing
ChannelVolume, one :class:`lscem.accumulate.Accumulator` over it).

The kernels' multi-channel build has no per-channel gradients or block keys, so shading
and empty-space skipping take one channel there.  In the grey modes the channels are
independent, so with shading (nearest's shade factor) or a skipping renderer the
channels render one launch each instead -- exactly what each channel's single-channel
render gives; alpha merges channels per sample and cannot be split that way: shading
or skipping with several channels in alpha is a :class:`lscem.render.RenderError`.

One channel (C = 1) gives exactly today's single-channel results: its Frame (and each
AccumUpdate) is what :meth:`lscem.Renderer.render` (and :class:`Accumulator`) return
for that volume; only the picture is coloured (grey for a grey channel).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from .channels import ChannelSettings, ChannelSpec
from .colour import GREY_MODES, composite
from .render import ERT_DEFAULT, Frame, RenderError
from .view import View
from .volume import ChannelVolume, Volume

__all__ = ["ChannelFrame", "ChannelUpdate", "ChannelAccumulator", "render_channels",
           "channel_volumes", "channel_volume", "split_frame", "resolve_settings", "check_mode",
           "per_channel_launches", "replay_channels"]

def check_mode(mode: str, n_channels: int) -> None:
    """RenderError for a mode that cannot render ``n_channels`` channels (1..4)."""
    if not 1 <= n_channels <= ChannelVolume.MAX_CHANNELS:
        raise RenderError(f"{n_channels} channels: lscem renders 1..{ChannelVolume.MAX_CHANNELS} "
                          f"together (build parameter CHANNELS)")
    if mode != "alpha" and mode not in GREY_MODES:
        raise RenderError(f"unknown mode {mode!r}")


def channel_volumes(source, spacing=None) -> list[Volume]:
    """One Volume per channel from a :class:`lscem.io.ChannelStack`, a ``(c, z, y, x)``
    array (with ``spacing``) or a sequence of Volumes (returned as a list)."""
    from .io import ChannelStack

    if isinstance(source, ChannelStack):
        if source.spacing is None:
            raise RenderError(f"{source.source}: no voxel size; give spacing")
        return [Volume(source.data[k], source.spacing) for k in range(source.n_channels)]
    if isinstance(source, Volume):
        return [source]
    if isinstance(source, np.ndarray):
        if source.ndim != 4:
            raise RenderError(f"a multi-channel array is (c, z, y, x), got {source.shape}")
        if spacing is None:
            raise RenderError("a (c, z, y, x) array needs spacing=(z, y, x) in µm")
        return [Volume(source[k], spacing) for k in range(source.shape[0])]
    vols = list(source)
    if not vols or not all(isinstance(v, Volume) for v in vols):
        raise RenderError("render_channels takes a ChannelStack, a (c, z, y, x) array or a "
                          "sequence of lscem.Volume, one per channel")
    shapes = {v.global_shape for v in vols}
    if len(shapes) != 1 or len({tuple(v.spacing) for v in vols}) != 1:
        raise RenderError(f"the channels' volumes differ in shape or spacing: "
                          f"{[v.global_shape for v in vols]}")
    return vols


def _default_window(vol: Volume, n_channels: int) -> tuple[float, float]:
    """A blend's channel: its own range (lscem.outputs.channel_window); one channel
    alone: today's picture (lscem.outputs.default_window)."""
    from .outputs import channel_window, default_window

    data = vol.data if vol.nz else np.zeros((1, 1, 1), vol.dtype)
    return channel_window(data) if n_channels > 1 else default_window(data)


def resolve_settings(settings: ChannelSettings | None, volumes: Sequence[Volume], mode: str,
                     thresholds: Sequence[float | None] | None = None) -> ChannelSettings:
    """``settings`` (default: channels 0..C-1 in the default colours) with every grey
    window filled in (each channel's :func:`lscem.outputs.channel_window`) and, given
    ``thresholds``, those in place of unset ones."""
    n = len(volumes)
    if settings is None:
        settings = ChannelSettings.build(range(n))
    if not isinstance(settings, ChannelSettings):
        raise RenderError("settings must be a lscem.channels.ChannelSettings")
    if len(settings) != n:
        raise RenderError(f"{len(settings)} channel setting(s) for {n} channel volume(s)")
    specs = []
    for k, (s, vol) in enumerate(zip(settings, volumes)):
        win = s.window
        if win is None and mode != "alpha":
            win = _default_window(vol, n)
        th = s.threshold
        if th is None and thresholds is not None and thresholds[k] is not None:
            th = float(thresholds[k])
        specs.append(ChannelSpec(s.index, s.colour, win, s.tf, th))
    return ChannelSettings(tuple(specs))


@dataclasses.dataclass
class ChannelFrame:
    """A multi-channel render: one :class:`lscem.Frame` per channel and their blend."""

    mode: str
    frames: list              #: one Frame per channel, in settings order
    settings: ChannelSettings  #: with the windows (and nearest's thresholds) used
    rgb: np.ndarray           #: (H, W, 3) float32 in [0, 1], colour.composite's
    rgb8: np.ndarray          #: (H, W, 3) uint8, the picture

    @property
    def images(self) -> np.ndarray:
        """``(C, H, W)`` float32 finished images in data units (grey modes)."""
        return np.stack([f.image for f in self.frames])

    @property
    def partials(self) -> np.ndarray:
        """``(C, H, W, 4)`` partial images."""
        return np.stack([f.partial for f in self.frames])

    @property
    def depths(self) -> list:
        return [f.depth for f in self.frames]

    @property
    def image(self) -> np.ndarray:
        """The colour picture as floats (what a session shows): :attr:`rgb`."""
        return self.rgb

    #: a blend has no one depth map (each channel's is in :attr:`depths`)
    depth = None

    @property
    def geometry(self):
        return self.frames[0].geometry

    @property
    def view(self) -> View:
        return self.frames[0].view

    @property
    def kernel_ms(self) -> float:
        """Device time of all channels' renders."""
        return float(sum(f.kernel_ms for f in self.frames))

    @property
    def channel_ms(self) -> list[float]:
        return [float(f.kernel_ms) for f in self.frames]

    @property
    def samples(self) -> int:
        return int(sum(f.samples for f in self.frames))

    @property
    def thresholds(self) -> list:
        return [f.threshold for f in self.frames]

    @property
    def msamples_per_s(self) -> float:
        ms = self.kernel_ms
        return self.samples / (ms * 1e3) if ms > 0 else float("inf")

    def channel_dicts(self) -> list[dict]:
        """Per-channel figures for ``--json`` and reports."""
        out = []
        for s, f in zip(self.settings, self.frames):
            d = s.as_dict()
            d.update({"kernel_ms": float(f.kernel_ms), "samples": int(f.samples),
                      "msamples_per_s": f.msamples_per_s
                      if np.isfinite(f.msamples_per_s) else None})
            if f.threshold is not None:
                d["threshold"] = float(f.threshold)
            out.append(d)
        return out


def _blend(mode: str, images, settings: ChannelSettings):
    if mode == "alpha":
        return composite("alpha", images[0], settings)
    return composite(mode, np.stack(images), settings)


def channel_volume(source, spacing=None) -> ChannelVolume:
    """The channels as one interleaved :class:`lscem.volume.ChannelVolume` (what the
    one-launch kernels read) from a ChannelStack, a ``(c, z, y, x)`` array, a
    ChannelVolume (returned as it is) or a sequence of complete Volumes."""
    from .io import ChannelStack

    if isinstance(source, ChannelVolume):
        return source
    if isinstance(source, ChannelStack):
        if source.spacing is None:
            raise RenderError(f"{source.source}: no voxel size; give spacing")
        return ChannelVolume(source.data, source.spacing)
    if isinstance(source, np.ndarray):
        if spacing is None:
            raise RenderError("a (c, z, y, x) array needs spacing=(z, y, x) in µm")
        return ChannelVolume(source, spacing)
    vols = channel_volumes(source)
    v0 = vols[0]
    return ChannelVolume(np.stack([v.data for v in vols]), v0.spacing, z_offset=v0.z_offset,
                         global_nz=v0.global_nz)


def _channel_kw(mode: str, settings: ChannelSettings) -> dict:
    """The per-channel mode values of a ChannelVolume render (lscem.Renderer.render)."""
    if mode == "nearest":
        return {"threshold": [s.threshold for s in settings]}
    if mode == "alpha":
        return {"tf": [s.tf for s in settings], "colours": settings.colours}
    return {}


def split_frame(frame: Frame, n: int) -> list[Frame]:
    """One Frame per channel from a ChannelVolume's one-launch Frame: each channel's
    partial, image, depth and threshold (grey modes), or the merged RGBA (alpha) in
    every one; each holds its share of the launch's kernel time (``kernel_ms / n``), so
    that the channels' times add up to the launch's."""
    out = []
    for c in range(n):
        kw = {"kernel_ms": frame.kernel_ms / n}
        if frame.mode != "alpha":
            kw.update(partial=frame.partial[c], image=frame.image[c],
                      depth=None if frame.depth is None else frame.depth[c])
            if frame.threshold is not None:
                kw["threshold"] = float(frame.threshold[c])
        else:
            kw["tf"] = frame.tf[c] if frame.tf is not None else None
        out.append(dataclasses.replace(frame, **kw))
    return out


def per_channel_launches(renderer, mode: str, n_channels: int, shading=None) -> bool:
    """Whether C channels render one launch per channel (grey modes with shading or a
    skipping renderer: what the one-launch build does not have) rather than in one."""
    return (n_channels > 1 and mode != "alpha"
            and (shading is not None or renderer.base_params.get("SKIP") == 1))


def render_channels(renderer, cstack_or_volumes, view: View, mode: str = "mip",
                    settings: ChannelSettings | None = None, *, spacing=None,
                    ert: float = ERT_DEFAULT, shading=None, z_range=None) -> ChannelFrame:
    """Render C channels and blend them (module docstring).

    Parameters
    ----------
    renderer : lscem.Renderer
    cstack_or_volumes : ChannelStack, (c, z, y, x) array, ChannelVolume, or sequence of Volume
        The channels, in ``settings`` order.
    view : lscem.View
    mode : str
        ``mip``, ``minip``, ``average``, ``nearest`` or ``alpha``.
    settings : lscem.channels.ChannelSettings, optional
        Colours, windows (default: each channel's default window), nearest's thresholds
        (default: each channel's Otsu threshold), alpha's transfer functions (default
        each channel's own ramp, :meth:`lscem.Renderer.default_tf` of that channel).
        Default: channels 0..C-1 in green, magenta, cyan, yellow.
    spacing : (z, y, x), optional
        For a bare array.
    ert, shading, z_range
        As :meth:`lscem.Renderer.render`, for every channel (shading: one channel only).

    Returns
    -------
    ChannelFrame
        Every channel's Frame and the blend.  Several channels render in one launch (a
        ChannelVolume, kernels/include/channels.h): each grey-mode channel's Frame is
        bit for bit ``renderer.render`` of that channel's volume with its threshold (the
        same march, the same fetch per channel), with its share of the launch's time;
        alpha's frames each hold the one merged RGBA image.  One channel is today's
        ``renderer.render``.
    """
    if isinstance(cstack_or_volumes, ChannelVolume):
        cv = cstack_or_volumes
        vols = [Volume(cv.channel_data(c), cv.spacing) for c in range(cv.n_channels)]
    else:
        cv = None
        vols = channel_volumes(cstack_or_volumes, spacing)
    check_mode(mode, len(vols))
    settings = resolve_settings(settings, vols, mode)
    kw: dict = {"ert": ert, "shading": shading, "z_range": z_range}
    if len(vols) == 1:
        if mode == "nearest":
            kw["threshold"] = settings[0].threshold
        if mode == "alpha":
            kw["tf"] = settings[0].tf
        frames = [renderer.render(vols[0], view, mode, **kw)]
    elif per_channel_launches(renderer, mode, len(vols), shading):
        frames = [renderer.render(v, view, mode, **kw,
                                  **({"threshold": st.threshold} if mode == "nearest" else {}))
                  for v, st in zip(vols, settings)]
    else:
        if cv is None:
            cv = channel_volume(cstack_or_volumes, spacing)
        frame = renderer.render(cv, view, mode, **kw, **_channel_kw(mode, settings))
        frames = split_frame(frame, len(vols))
    if mode == "nearest":
        settings = resolve_settings(settings, vols, mode, [f.threshold for f in frames])
    if mode == "alpha":
        # the transfer functions used: given, or each channel's default ramp
        settings = ChannelSettings(tuple(dataclasses.replace(s, tf=f.tf if f.tf is not None
                                                             else s.tf)
                                         for s, f in zip(settings, frames)))
    rgb, rgb8 = _blend(mode, [f.image for f in frames], settings)
    return ChannelFrame(mode=mode, frames=frames, settings=settings, rgb=rgb, rgb8=rgb8)


@dataclasses.dataclass
class ChannelUpdate:
    """What one :meth:`ChannelAccumulator.update` (or ``set_view``) did: every channel's
    :class:`lscem.accumulate.AccumUpdate` and the blended picture."""

    updates: list             #: one AccumUpdate per channel
    image: np.ndarray | None  #: (H, W, 3) float32 blend (None: update(read=False))
    rgb8: np.ndarray | None   #: its 8-bit picture
    slices: list              #: slice indices absorbed (every channel's are the same)
    kernel_ms: float          #: all channels' device time
    nz: int                   #: slices in the image (the fewest of any channel)
    full_render: bool
    depth: None = None        #: a blend has no one depth map (see :attr:`depths`)

    @property
    def images(self) -> np.ndarray | None:
        if any(u.image is None for u in self.updates):
            return None
        return np.stack([u.image for u in self.updates])

    @property
    def depths(self) -> list:
        return [u.depth for u in self.updates]

    @property
    def partial(self) -> np.ndarray | None:
        if any(u.partial is None for u in self.updates):
            return None
        return np.stack([u.partial for u in self.updates])


class ChannelAccumulator:
    """Online compositing of C channels over one growing :class:`lscem.Volume` per
    channel, blended after each update.

    Several channels composite in one launch per update: the channels' slices are
    mirrored into one interleaved growing :class:`lscem.volume.ChannelVolume` and a
    single :class:`lscem.accumulate.Accumulator` composites all of them (grey modes:
    one partial image per channel; alpha: the per-sample merge), so an update reads each
    voxel's channels with one fetch.  One channel is today's Accumulator.

    The interface is the one a :class:`lscem.session.Session` uses of an Accumulator:
    :meth:`update`, :meth:`set_view`, :meth:`display`, :meth:`close`,
    :attr:`device_bytes`, :attr:`peak_device_bytes`, :attr:`exact`, :attr:`view`.
    Append each slice to *every* channel's volume before the next update.

    Parameters
    ----------
    renderer : lscem.Renderer
    volumes : sequence of Volume
        One per channel, in ``settings`` order, same shape and spacing.
    view : lscem.View
    mode : str
        A grey mode or alpha.
    settings : ChannelSettings, optional
        Colours, windows (unset: each channel's default window, from its slices at the
        first update), thresholds (unset: each channel's Otsu threshold from its slices
        at the first update, then kept), alpha's transfer functions (unset: each
        channel's default ramp at the first update).
    ert, shading, device, z_limits
        As :class:`Accumulator`, for every channel (shading: one channel only).
    """

    def __init__(self, renderer, volumes: Sequence[Volume], view: View, mode: str = "mip",
                 settings: ChannelSettings | None = None, *, ert: float = ERT_DEFAULT,
                 shading=None, device: str = "ring", z_limits=None):
        from .accumulate import Accumulator

        vols = channel_volumes(volumes)
        check_mode(mode, len(vols))
        if settings is None:
            settings = ChannelSettings.build(range(len(vols)))
        if len(settings) != len(vols):
            raise RenderError(f"{len(settings)} channel setting(s) for {len(vols)} volume(s)")
        self.renderer, self.volumes, self.mode = renderer, vols, mode
        self._settings = settings
        self._resolved: ChannelSettings | None = None
        self.accumulators = []
        kw: dict = {"ert": ert, "shading": shading, "device": device, "z_limits": z_limits}
        self._mirror = None
        if per_channel_launches(renderer, mode, len(vols), shading):
            for v, st in zip(vols, settings):        # one Accumulator per channel
                self.accumulators.append(Accumulator(
                    renderer, v, view, mode, **kw,
                    **({"threshold": st.threshold} if mode == "nearest" else {})))
            return
        if len(vols) == 1:
            source = vols[0]
            if mode == "nearest":
                kw["threshold"] = settings[0].threshold
            if mode == "alpha":
                kw["tf"] = settings[0].tf
        else:
            if shading is not None:
                renderer.params_for(mode, vols[0].dtype, shade=True, channels=len(vols))
            v0 = vols[0]
            self._mirror = source = ChannelVolume.growing(
                v0.shape[1:], v0.capacity, v0.dtype, v0.spacing, channels=len(vols),
                z_offset=v0.z_offset, global_nz=v0.global_nz)
            self._sync()
            kw.update(_channel_kw(mode, settings))
        self.accumulators.append(Accumulator(renderer, source, view, mode, **kw))

    def _sync(self) -> None:
        """Mirror the slices every channel's volume holds into the ChannelVolume."""
        m = self._mirror
        if m is None:
            return
        n = min(v.nz for v in self.volumes)
        if n < m.nz or any(v.generation for v in self.volumes):
            raise RenderError("a channel volume was refilled or shrank: ChannelAccumulator "
                              "follows volumes that only grow")
        for k in range(m.nz, n):
            m.append(np.stack([v.data[k] for v in self.volumes]))

    # ------------------------------------------------------------------ state
    @property
    def n_channels(self) -> int:
        return len(self.volumes)

    @property
    def volume(self) -> Volume:
        """The first channel's volume (what quality and the side view use)."""
        return self.volumes[0]

    @property
    def view(self) -> View:
        return self.accumulators[0].view

    @property
    def exact(self) -> bool:
        return all(a.exact for a in self.accumulators)

    @property
    def has_image(self) -> bool:
        return all(a.has_image for a in self.accumulators)

    @property
    def nz_done(self) -> int:
        return min(a.nz_done for a in self.accumulators)

    @property
    def updates(self) -> int:
        return sum(a.updates for a in self.accumulators)

    @property
    def device_bytes(self) -> int:
        """What the live image holds on the device, all channels together."""
        return int(sum(a.device_bytes for a in self.accumulators))

    @property
    def peak_device_bytes(self) -> int:
        return int(sum(a.peak_device_bytes for a in self.accumulators))

    @property
    def settings(self) -> ChannelSettings:
        """The settings in use: windows filled in, nearest's thresholds once resolved."""
        return self._resolved if self._resolved is not None else self._settings

    def _thresholds(self):
        if len(self.accumulators) > 1:
            return [a._kw.get("threshold") for a in self.accumulators]
        t = self.accumulators[0]._kw.get("threshold")
        if self._mirror is None or t is None:
            return [t]
        return list(t)

    def _resolve(self) -> ChannelSettings:
        if self._resolved is None:
            if any(v.nz == 0 for v in self.volumes) and any(
                    s.window is None for s in self._settings) and self.mode != "alpha":
                return resolve_settings(self._settings, self.volumes, self.mode)
            ths = self._thresholds() if self.mode == "nearest" else None
            if ths is not None and any(t is None for t in ths):
                return resolve_settings(self._settings, self.volumes, self.mode)
            self._resolved = resolve_settings(self._settings, self.volumes, self.mode, ths)
        return self._resolved

    def _blend(self, images):
        return _blend(self.mode, list(images), self._resolve())

    def _split(self, up):
        """One AccumUpdate per channel from the one update (as split_frame)."""
        if isinstance(up, list):                 # one launch per channel already
            return up
        if self._mirror is None:
            return [up]
        n = self.n_channels
        out = []
        for c in range(n):
            kw = {"kernel_ms": up.kernel_ms / n}
            if self.mode != "alpha":
                kw.update(image=None if up.image is None else up.image[c],
                          partial=None if up.partial is None else up.partial[c],
                          depth=None if up.depth is None else up.depth[c])
            out.append(dataclasses.replace(up, **kw))
        return out

    def _combine(self, ups, read: bool) -> ChannelUpdate:
        slices = sorted(set().union(*[set(int(s) for s in u.slices) for u in ups]))
        rgb = rgb8 = None
        if read:
            rgb, rgb8 = self._blend([u.image for u in ups])
        return ChannelUpdate(updates=list(ups), image=rgb, rgb8=rgb8, slices=slices,
                             kernel_ms=float(sum(u.kernel_ms for u in ups)),
                             nz=min(u.nz for u in ups),
                             full_render=any(u.full_render for u in ups))

    # ------------------------------------------------------------------ work
    def update(self, read: bool = True) -> ChannelUpdate:
        """Composite what every channel's volume gained (one launch), then the blend
        (``read=False``: no read-back and no blend; :meth:`display` blends the display
        images)."""
        self._sync()
        return self._combine(self._split(self._each(lambda a: a.update(read=read))), read)

    def set_view(self, view: View) -> ChannelUpdate:
        self._sync()
        return self._combine(self._split(self._each(lambda a: a.set_view(view))), True)

    def _each(self, fn):
        """fn of the one accumulator, or the list of fn of each (per-channel launches)."""
        if len(self.accumulators) > 1:
            return [fn(a) for a in self.accumulators]
        return fn(self.accumulators[0])

    def display(self) -> tuple[np.ndarray, int]:
        """The latest completed blend and its slice count; never waits."""
        if len(self.accumulators) > 1:
            shown = [a.display() for a in self.accumulators]
            rgb, _ = self._blend([im for im, _ in shown])
            return rgb, min(nz for _, nz in shown)
        im, nz = self.accumulators[0].display()
        images = [im] if self._mirror is None else (
            [im] * self.n_channels if self.mode == "alpha" else list(im))
        rgb, _ = self._blend(images)
        return rgb, nz

    def close(self) -> None:
        for a in self.accumulators:
            a.close()


def replay_channels(renderer, data, spacing, capacity: int, view: View, mode: str, counts,
                    settings: ChannelSettings | None = None, **kw) -> dict:
    """The blended live image after each of ``counts`` slices, by replaying ``data``
    ``(c, z, y, x)`` into fresh growing volumes (as
    :func:`lscem.session.replay_accumulation` does for one channel)."""
    data = np.asarray(data)
    vols = [Volume.growing(data.shape[2:], max(2, int(capacity)), data.dtype, spacing)
            for _ in range(data.shape[0])]
    acc = ChannelAccumulator(renderer, vols, view, mode, settings, **kw)
    out: dict[int, np.ndarray] = {}
    try:
        for n in sorted(set(int(c) for c in counts)):
            if not 1 <= n <= data.shape[1]:
                raise ValueError(f"slice count {n} outside 1..{data.shape[1]}")
            while vols[0].nz < n:
                k = vols[0].nz
                for c, v in enumerate(vols):
                    v.append(data[c, k])
            out[n] = np.array(acc.update().image, copy=True)
    finally:
        acc.close()
    return out
