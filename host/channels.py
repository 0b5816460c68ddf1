"""Channels of a multi-channel stack: which ones, in which colour, through which window.

A confocal stack usually has 2-4 channels (nuclei, membranes, a marker).  lscem renders
up to :data:`MAX_CHANNELS` of them together, each in its own colour
(:mod:`lscem.colour` states how they are blended).  This module holds what says *which*
channels and *how* each one is shown, and checks it; it does no I/O and imports no
OpenCL:

* :func:`check_channels` -- a list of channel indices: 1..4 of them, each an integer
  >= 0, none repeated, each below the file's channel count when that is known;
* :func:`parse_channels` -- ``"0,1[,2,3]"`` (``--channels``);
* :func:`parse_colour`, :func:`parse_colours` -- a colour name (:data:`COLOURS`) or
  ``#rrggbb``; a comma-separated list of them (``--colors``);
* :class:`ChannelSpec` -- one channel: index in the file, colour (RGB floats in
  [0, 1]), display window, transfer function (alpha) and threshold (nearest);
* :class:`ChannelSettings` -- the channels rendered together, in ``--channels`` order,
  with :meth:`ChannelSettings.build` filling in default colours (:data:`DEFAULT_COLOURS`
  in order: green, magenta, cyan, yellow) and broadcasting one window / transfer
  function / threshold to every channel.

Every check raises :class:`ChannelError` (a ValueError) with a message that says what
is wrong and names the value; the command line turns it into a usage error (exit 2).
"""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = ["MAX_CHANNELS", "COLOURS", "DEFAULT_COLOURS", "ChannelError", "ChannelSpec",
           "ChannelSettings", "check_channels", "parse_channels", "parse_colour",
           "parse_colours", "colour_name"]

#: Most channels rendered (and carried per slice by the imager) together.
MAX_CHANNELS = 4

#: Colour names ``--colors`` understands, as RGB in [0, 1].
COLOURS: dict[str, tuple[float, float, float]] = {
    "green": (0.0, 1.0, 0.0),
    "magenta": (1.0, 0.0, 1.0),
    "cyan": (0.0, 1.0, 1.0),
    "yellow": (1.0, 1.0, 0.0),
    "red": (1.0, 0.0, 0.0),
    "blue": (0.0, 0.0, 1.0),
    "grey": (1.0, 1.0, 1.0),
    "gray": (1.0, 1.0, 1.0),
    "white": (1.0, 1.0, 1.0),
}

#: Colours of the channels in ``--channels`` order when ``--colors`` is not given
#: (Fiji's and napari's usual pairing: green/magenta stays readable for red-green
#: colour blindness; cyan and yellow complete it).
DEFAULT_COLOURS = ("green", "magenta", "cyan", "yellow")

_HEX = re.compile(r"#([0-9a-fA-F]{6})")


class ChannelError(ValueError):
    """A channel list, colour, window or transfer function that cannot be used."""


def _where(source) -> str:
    return f"{source}: " if source else ""


def check_channels(channels: Iterable[Any], available: int | None = None, *,
                   source: str | None = None) -> tuple[int, ...]:
    """Check a list of channel indices and return it as a tuple of ints.

    Parameters
    ----------
    channels : iterable of int
        Channel indices into the file, in the order they are rendered (and coloured).
    available : int, optional
        Channels the file has; every index must be below it.
    source : str, optional
        The file, named at the start of the messages.

    Raises
    ------
    ChannelError
        Empty list, more than :data:`MAX_CHANNELS`, an index that is not an integer
        or is negative, a repeated index, or an index out of range (``available``).
    """
    pre = _where(source)
    if isinstance(channels, (str, bytes)) or not isinstance(channels, Iterable):
        raise ChannelError(f"{pre}channels must be a list of channel indices, got {channels!r}")
    out = []
    for c in channels:
        if isinstance(c, bool) or not isinstance(c, numbers.Integral):
            raise ChannelError(f"{pre}channel indices must be integers, got {c!r}")
        out.append(int(c))
    if not out:
        raise ChannelError(f"{pre}no channel given: name 1 to {MAX_CHANNELS} channels")
    if len(out) > MAX_CHANNELS:
        raise ChannelError(f"{pre}{len(out)} channels given ({','.join(map(str, out))}); at "
                           f"most {MAX_CHANNELS} are rendered together")
    neg = [c for c in out if c < 0]
    if neg:
        raise ChannelError(f"{pre}channel {neg[0]} is negative; channels count from 0")
    seen: set[int] = set()
    for c in out:
        if c in seen:
            raise ChannelError(f"{pre}channel {c} is given twice in "
                               f"{','.join(map(str, out))}; name each channel once")
        seen.add(c)
    if available is not None:
        bad = [c for c in out if c >= available]
        if bad:
            have = f"0..{available - 1}" if available > 1 else "0 only"
            raise ChannelError(f"{pre}channel {bad[0]} out of range: the file has {available} "
                               f"channel(s) ({have})")
    return tuple(out)


def parse_channels(text: str) -> tuple[int, ...]:
    """``"0,1[,2,3]"`` (spaces allowed) as checked channel indices (:func:`check_channels`)."""
    parts = [p.strip() for p in str(text).split(",")]
    if not any(parts):
        raise ChannelError(f"--channels takes a comma-separated list of channel indices, "
                           f"e.g. 0,1, got {text!r}")
    vals = []
    for p in parts:
        if not re.fullmatch(r"[+-]?\d+", p):
            raise ChannelError(f"--channels takes channel indices (integers from 0) separated "
                               f"by commas, e.g. 0,1, got {text!r}")
        vals.append(int(p))
    return check_channels(vals)


def parse_colour(text: str) -> tuple[float, float, float]:
    """A colour name (:data:`COLOURS`, any case) or ``#rrggbb`` as RGB floats in [0, 1]."""
    t = str(text).strip()
    if t.lower() in COLOURS:
        return COLOURS[t.lower()]
    m = _HEX.fullmatch(t)
    if m:
        h = m.group(1)
        return tuple(int(h[i:i + 2], 16) / 255.0 for i in (0, 2, 4))  # type: ignore[return-value]
    raise ChannelError(f"unknown colour {text!r}: use one of {', '.join(COLOURS)} or #rrggbb")


def parse_colours(text: str, n: int | None = None) -> tuple[tuple[float, float, float], ...]:
    """``"green,magenta"`` or ``"#00ff00,#ff00ff"``: one colour per channel.

    ``n``, when given, is the number of channels: the list must have exactly that many.
    """
    parts = [p.strip() for p in str(text).split(",")]
    if not all(parts):
        raise ChannelError(f"--colors takes a comma-separated list of colours, e.g. "
                           f"green,magenta, got {text!r}")
    cols = tuple(parse_colour(p) for p in parts)
    if len(cols) > MAX_CHANNELS:
        raise ChannelError(f"--colors gives {len(cols)} colours; at most {MAX_CHANNELS} "
                           f"channels are rendered together")
    if n is not None and len(cols) != n:
        raise ChannelError(f"--colors gives {len(cols)} colour(s) for {n} channel(s); give one "
                           f"colour per channel, in --channels order")
    return cols


def colour_name(rgb: Sequence[float]) -> str:
    """The name of ``rgb`` in :data:`COLOURS` (``grey`` for white), else ``#rrggbb``."""
    t = tuple(float(v) for v in rgb)
    for name, val in COLOURS.items():
        if val == t and name not in ("gray", "white"):
            return name
    return "#" + "".join(f"{int(round(min(max(v, 0.0), 1.0) * 255)):02x}" for v in t)


def _check_colour(rgb, pre: str) -> tuple[float, float, float]:
    if isinstance(rgb, str):
        try:
            return parse_colour(rgb)
        except ChannelError as exc:
            raise ChannelError(f"{pre}{exc}") from None
    try:
        t = tuple(float(v) for v in rgb)
    except (TypeError, ValueError):
        raise ChannelError(f"{pre}a colour is a name, #rrggbb or three numbers in [0, 1], "
                           f"got {rgb!r}") from None
    if len(t) != 3 or not all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in t):
        raise ChannelError(f"{pre}a colour is three numbers in [0, 1], got {rgb!r}")
    return t  # type: ignore[return-value]


def _check_window(window, pre: str) -> tuple[float, float] | None:
    if window is None:
        return None
    try:
        lo, hi = (float(v) for v in window)
    except (TypeError, ValueError):
        raise ChannelError(f"{pre}a window is (lo, hi), got {window!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise ChannelError(f"{pre}a window needs finite lo < hi, got {window!r}")
    return lo, hi


@dataclass(frozen=True)
class ChannelSpec:
    """How one channel is rendered.

    Attributes
    ----------
    index : int
        The channel's index in the file (0-based), as ``--channels`` names it.
    colour : tuple of float
        RGB in [0, 1] that the channel is shown in (:mod:`lscem.colour`).
    window : tuple of float or None
        Display window ``(lo, hi)`` in data units (grey modes): ``lo`` shows as black,
        ``hi`` and above as the full colour.  None: the renderer's default.
    tf : lscem.TransferFunction or None
        Alpha's transfer function of this channel (its colour is multiplied by
        ``colour``; a grey ramp shows the channel in its own colour).  None: default.
    threshold : float or None
        Nearest's iso-level of this channel in data units.  None: default (Otsu's).
    """

    index: int
    colour: tuple[float, float, float]
    window: tuple[float, float] | None = None
    tf: Any = None
    threshold: float | None = None

    def __post_init__(self):
        pre = f"channel {self.index}: "
        check_channels([self.index])
        object.__setattr__(self, "index", int(self.index))
        object.__setattr__(self, "colour", _check_colour(self.colour, pre))
        object.__setattr__(self, "window", _check_window(self.window, pre))
        if self.threshold is not None:
            t = float(self.threshold)
            if not math.isfinite(t):
                raise ChannelError(f"{pre}threshold must be finite, got {self.threshold!r}")
            object.__setattr__(self, "threshold", t)

    def as_dict(self) -> dict:
        """JSON form (session reports): index, colour (name or #rrggbb), rgb, window,
        threshold, and the transfer function's :meth:`~lscem.TransferFunction.to_json`."""
        return {"index": self.index, "colour": colour_name(self.colour),
                "rgb": list(self.colour), "window": list(self.window) if self.window else None,
                "threshold": self.threshold,
                "tf": self.tf.to_json() if self.tf is not None else None}


def _per_channel(values, n: int, what: str, *, is_single) -> list:
    """``values`` as a list of n: None -> n Nones, one value -> repeated, n values -> as is."""
    if values is None:
        return [None] * n
    if is_single(values):
        return [values] * n
    vals = list(values)
    if len(vals) == 1:
        return vals * n
    if len(vals) != n:
        raise ChannelError(f"{len(vals)} {what}s for {n} channel(s): give one {what} for every "
                           f"channel, or one for all, in --channels order")
    return vals


def _is_pair(v) -> bool:
    return (isinstance(v, Sequence) and not isinstance(v, str) and len(v) == 2
            and all(isinstance(x, numbers.Real) for x in v))


@dataclass(frozen=True)
class ChannelSettings:
    """The channels rendered together, in order (the order of ``--channels``).

    Build it with :meth:`build`; iterate over it for the :class:`ChannelSpec` of each
    channel.  ``len(settings)`` is the channel count C (1..4).
    """

    channels: tuple[ChannelSpec, ...] = field(default_factory=tuple)

    def __post_init__(self):
        specs = tuple(self.channels)
        if not all(isinstance(s, ChannelSpec) for s in specs):
            raise ChannelError("ChannelSettings holds ChannelSpec objects")
        check_channels([s.index for s in specs])
        object.__setattr__(self, "channels", specs)

    @classmethod
    def build(cls, indices: Iterable[int], *, colours=None, windows=None, tfs=None,
              thresholds=None, available: int | None = None,
              source: str | None = None) -> "ChannelSettings":
        """Settings for channels ``indices`` with defaults filled in.

        Parameters
        ----------
        indices : iterable of int
            Channel indices (:func:`check_channels`, against ``available``).
        colours : sequence, optional
            One colour per channel (a name, ``#rrggbb`` or RGB floats); default
            :data:`DEFAULT_COLOURS` in order.
        windows, tfs, thresholds : optional
            One value for every channel, or a list with one per channel (None entries
            for the default).  A single window is ``(lo, hi)``.
        available : int, optional
            Channels in the file.
        source : str, optional
            The file, named in messages.
        """
        idx = check_channels(indices, available, source=source)
        n = len(idx)
        if colours is None:
            cols = [COLOURS[DEFAULT_COLOURS[k]] for k in range(n)]
        else:
            cols = list(colours) if not isinstance(colours, str) else [colours]
            if len(cols) != n:
                raise ChannelError(f"{len(cols)} colour(s) for {n} channel(s): give one colour "
                                   f"per channel, in --channels order")
        wins = _per_channel(windows, n, "window", is_single=_is_pair)
        tfl = _per_channel(tfs, n, "transfer function",
                           is_single=lambda v: not isinstance(v, (list, tuple)))
        ths = _per_channel(thresholds, n, "threshold",
                           is_single=lambda v: isinstance(v, numbers.Real))
        return cls(tuple(ChannelSpec(i, c, w, t, th)
                         for i, c, w, t, th in zip(idx, cols, wins, tfl, ths)))

    def __len__(self) -> int:
        return len(self.channels)

    def __iter__(self) -> Iterator[ChannelSpec]:
        return iter(self.channels)

    def __getitem__(self, k: int) -> ChannelSpec:
        return self.channels[k]

    @property
    def indices(self) -> tuple[int, ...]:
        """The file's channel indices, in rendering order."""
        return tuple(s.index for s in self.channels)

    @property
    def colours(self):
        """``(C, 3)`` float64 array of the colours."""
        import numpy as np

        return np.array([s.colour for s in self.channels], dtype=np.float64).reshape(-1, 3)

    @property
    def windows(self) -> tuple:
        return tuple(s.window for s in self.channels)

    @property
    def tfs(self) -> tuple:
        return tuple(s.tf for s in self.channels)

    @property
    def thresholds(self) -> tuple:
        return tuple(s.threshold for s in self.channels)

    def with_windows(self, windows) -> "ChannelSettings":
        """A copy with ``windows`` (one per channel) in place of the current ones."""
        wins = _per_channel(windows, len(self), "window", is_single=_is_pair)
        return ChannelSettings(tuple(ChannelSpec(s.index, s.colour, w, s.tf, s.threshold)
                                     for s, w in zip(self.channels, wins)))

    def as_dict(self) -> dict:
        return {"channels": [s.as_dict() for s in self.channels]}
