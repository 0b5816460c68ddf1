"""`lscem render` and `lscem devices` as users run them."""

from __future__ import annotations

import json

import numpy as np
import pytest
import tifffile

from lscem.cli import main


def test_render_npy_json(tmp_path, capsys):
    rng = np.random.default_rng(0)
    stack = rng.integers(0, 4096, (6, 20, 24)).astype(np.uint16)
    np.save(tmp_path / "s.npy", stack)
    out = tmp_path / "o" / "mip.png"
    code = main(["render", str(tmp_path / "s.npy"), "--spacing", "2,0.5,0.5", "-o", str(out),
                 "--size", "24x20", "--repeat", "3", "--json"])
    assert code == 0
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("device", "platform", "mode", "image", "samples", "kernel_ms", "msamples_per_s"):
        assert key in rec
    assert rec["image"] == [24, 20] and rec["samples"] == 6 * 20 * 24
    assert set(rec["kernel_ms"]) >= {"median", "min", "max"} and len(rec["kernel_ms"]["all"]) == 3
    assert rec["params"]["VOXEL_TYPE"] == "uint16"
    from skimage.io import imread

    img = imread(out)
    assert img.shape[:2] == (20, 24)
    # the PNG is the MIP windowed to [0, 99.9th percentile] (the documented default)
    mip = stack.max(axis=0).astype(np.float64)
    want = np.rint(np.clip(mip / np.percentile(mip, 99.9), 0, 1) * 255)
    got = img if img.ndim == 2 else img[..., 0]
    assert np.abs(got.astype(np.float64) - want).max() <= 1


def test_render_imagej_tiff_uses_its_voxel_size(tmp_path, capsys):
    stack = (np.random.default_rng(1).random((5, 16, 16)) * 255).astype(np.uint8)
    p = tmp_path / "s.tif"
    tifffile.imwrite(p, stack, imagej=True, resolution=(1 / 0.25, 1 / 0.25),
                     metadata={"spacing": 1.5, "unit": "um", "axes": "ZYX"})
    code = main(["render", str(p), "-o", str(tmp_path / "a.png"), "--mode", "nearest",
                 "--size", "16x16", "--json"])
    assert code == 0
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rec["spacing"] == pytest.approx([1.5, 0.25, 0.25])
    assert (tmp_path / "a-depth.png").exists()


def test_render_phantom_default(tmp_path, capsys):
    code = main(["render", "--phantom-shape", "6x64x64", "-o", str(tmp_path / "p.png"),
                 "--rotate", "30,20,0", "--size", "48x48", "--mode", "alpha"])
    assert code == 0
    assert (tmp_path / "p.png").exists()
    assert "Msamples/s" in capsys.readouterr().out


@pytest.mark.parametrize("args,message", [
    (["render", "/nonexistent.tif"], "no such file"),
    (["render", "--phantom-shape", "4x8x8", "--step", "0"], "step must be a positive"),
    (["render", "--phantom-shape", "4x8x8", "--repeat", "0"], "--repeat must be at least 1"),
])
def test_render_errors_are_one_line(args, message, capsys, tmp_path):
    code = main(args + ["-o", str(tmp_path / "x.png")])
    assert code == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_render_needs_spacing_when_the_file_has_none(tmp_path, capsys):
    np.save(tmp_path / "s.npy", np.zeros((3, 8, 8), np.uint8))
    assert main(["render", str(tmp_path / "s.npy"), "-o", str(tmp_path / "x.png")]) == 2
    assert "--spacing" in capsys.readouterr().err


def test_bad_size_is_an_argparse_error(capsys):
    with pytest.raises(SystemExit) as e:
        main(["render", "--size", "0x10"])
    assert e.value.code == 2


def test_devices_lists_the_default(capsys):
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "*" in out and "0:0" in out


def test_nearest_with_every_hit_at_depth_zero(tmp_path, capsys):
    """Every ray hits on the first slice: the depth map is all 0 and must still write."""
    np.save(tmp_path / "s.npy", np.full((4, 8, 8), 100, np.uint8))
    code = main(["render", str(tmp_path / "s.npy"), "--spacing", "1,1,1", "--mode", "nearest",
                 "--threshold", "50", "--size", "8x8", "-o", str(tmp_path / "n.png")])
    assert code == 0, capsys.readouterr().err
    from skimage.io import imread

    assert not imread(tmp_path / "n-depth.png").any()
