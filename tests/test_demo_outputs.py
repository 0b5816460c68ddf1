"""What `make demo` shows a person: every output the README names, looked at as pictures.

The demo is ``lscem acquire --out lscem-out --overwrite`` on the built-in 40x1024x1024
phantom; here it runs in-process with ``--interval 0`` (the same slices, renders and
outputs, without the 1.4 s cadence).  The README's demo-outputs table is parsed, so a file
it names and the demo does not write fails here.

"Neither blank nor saturated": in every picture at most :data:`MAX_BLACK` of the pixels
are black (every channel 0) and at most :data:`MAX_WHITE` clipped (a channel at 255).
Pictures with a legend or an axis are measured on their picture part (the rows above
the colour bar; the columns right of the depth axis), since a caption strip is black by
design.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lscem import cli

README = Path(__file__).resolve().parent.parent / "README.md"
NZ = 40                 # the demo's slices (PHANTOM_SHAPE)
MAX_BLACK = 0.05        # fraction of pixels at 0
MAX_WHITE = 0.01        # fraction of pixels with a channel at 255
#: the oblique overview also shows the background around the tilted box (rays that miss
#: the volume are black): about 6 % of the 512x512 picture at 30,20,0
MAX_BLACK_OVERVIEW = 0.10


def readme_outputs() -> list[str]:
    text = README.read_text()
    m = re.search(r"<!-- demo-outputs.*?-->(.*?)<!-- /demo-outputs -->", text, re.S)
    assert m, "README lost its demo-outputs table"
    names = re.findall(r"^\| `([^`]+)` \|", m.group(1), re.M)
    assert len(names) >= 8
    return names


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "lscem-out"
    assert cli.main(["acquire", "--interval", "0", "--out", str(out), "--overwrite",
                     "--quiet"]) == 0
    return out


def _load(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB") if im.mode not in ("L", "RGB") else im)


def _picture_part(name: str, a: np.ndarray) -> np.ndarray:
    """The picture without its legend strip (rows below the image's own height) or its
    depth axis (the left margin): where blackness would be the design, not the image."""
    if name.startswith("slices/depth-") or name == "overview.png":
        return a[:512]              # acquire's --size and --overview-size: 512x512
    if name == "side.png":
        return a[a.shape[0] - NZ * 6:, a.shape[1] - 1024:]
    return a


def _fractions(a: np.ndarray) -> tuple[float, float]:
    if a.ndim == 2:
        return float((a == 0).mean()), float((a == 255).mean())
    return float((a == 0).all(axis=2).mean()), float((a == 255).any(axis=2).mean())


def test_every_readme_output_exists_and_is_a_picture(demo):
    for name in readme_outputs():
        paths = ([demo / name.replace("NNNN", f"{k:04d}") for k in range(1, NZ + 1)]
                 if "NNNN" in name else [demo / name])
        for p in paths:
            assert p.is_file(), f"the README names {name}; the demo did not write {p}"
            if p.suffix != ".png":
                continue
            a = _picture_part(name, _load(p))
            black, white = _fractions(a)
            # the montage's captions and gaps are black; its panels are checked as files
            bound = {"overview.png": MAX_BLACK_OVERVIEW, "montage.png": 1.0}.get(name, MAX_BLACK)
            assert black <= bound, f"{p.name}: {black:.1%} of pixels black"
            assert white <= MAX_WHITE, f"{p.name}: {white:.1%} of pixels clipped"
            # not flat: a picture, with contrast
            assert a.std() > 10, f"{p.name}: contrast {a.std():.1f} grey levels"


def test_live_image_changes_at_every_slice_to_the_last(demo):
    prev = {}
    for k in range(1, NZ + 1):
        for kind in ("acc", "depth"):
            a = _load(demo / "slices" / f"{kind}-{k:04d}.png").astype(np.int16)
            if kind in prev:
                changed = (np.abs(a - prev[kind]) >= 2)
                changed = changed if changed.ndim == 2 else changed.any(axis=2)
                assert changed.mean() >= 0.01, (
                    f"{kind}-{k:04d}.png: only {changed.mean():.2%} of pixels changed from "
                    f"slice {k - 1}")
            prev[kind] = a


def test_animation_and_side_view_cover_the_whole_session(demo):
    with Image.open(demo / "accumulation.gif") as gif:
        assert gif.n_frames == NZ
    side = _load(demo / "side.png")
    sec = side[side.shape[0] - NZ * 6:, side.shape[1] - 1024:]
    # every slice's rows hold signal: the section reached the last slice
    rows = sec.reshape(NZ, 6, -1).mean(axis=(1, 2))
    assert (rows > 2).all(), f"dark slice rows in the side view: {np.nonzero(rows <= 2)[0]}"
    # mean signal falls with depth (the phantom's attenuation), as the section shows it
    assert rows[-10:].mean() < rows[:10].mean()
