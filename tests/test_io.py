"""Tests of lscem.io: reading stacks, CLI parsers, PNG output."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import pytest
import tifffile

from lscem.io import Stack, StackError, parse_size, parse_spacing, read_stack, write_png

# --------------------------------------------------------------------------
# real data in ../shared/data (documented in its README.md)
# --------------------------------------------------------------------------


def _shared_data() -> Path:
    env = os.environ.get("LSCEM_SHARED_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1].parent / "shared" / "data"


# file -> (shape zyx, dtype, spacing zyx or None, partial spacing, read kwargs)
_XY_DNA = 0.5119
REAL = {
    "neubias_xyzc_16bit__dna_conf_wf.tif": ((45, 130, 133), np.uint16, (0.4994, _XY_DNA, _XY_DNA), {}),
    "fiji-coloc_colocsample1b-green.tif": ((33, 152, 172), np.uint8, (0.6461, 0.3282, 0.3282), {}),
    "fiji-coloc_colocsample1b-red.tif": ((33, 152, 172), np.uint8, (0.6461, 0.3282, 0.3282), {}),
    "morpholibj-samples_arabidopsis-embryo.tif": ((106, 112, 109), np.uint8, (None, None, None), {}),
    "neubias_xyz_nuclear_envelope_drosophila.tif": ((14, 224, 305), np.uint8, (None, 0.2417, 0.2417), {}),
    "neubias_xyz_calibrated_16bit__golgi_bfa.tif": ((25, 137, 147), np.uint16, (0.3876, 0.3514, 0.3514), {}),
    "jimpipeline_test_2d.lsm": ((1, 512, 512), np.uint16, (None, 0.6919, 0.6919), {}),
}


def _real(name: str) -> Path:
    folder = _shared_data()
    if not folder.is_dir():
        pytest.skip(f"shared data folder {folder} is absent (set LSCEM_SHARED_DATA)")
    path = folder / name
    if not path.is_file():
        pytest.skip(f"{name} is absent from {folder}")
    return path


def _assert_spacing(got, expected):
    for g, e in zip(got, expected):
        if e is None:
            assert g is None
        else:
            assert g == pytest.approx(e, rel=1e-3)


@pytest.mark.realdata
@pytest.mark.parametrize("name", sorted(REAL))
def test_real_file_reads_with_documented_shape_and_spacing(name):
    shape, dtype, spacing, kwargs = REAL[name]
    st = read_stack(_real(name), **kwargs)
    assert isinstance(st, Stack)
    assert st.data.shape == shape
    assert st.data.dtype == dtype
    assert st.data.dtype.isnative and st.data.flags.c_contiguous
    if None in spacing:
        assert st.spacing is None
    else:
        _assert_spacing(st.spacing, spacing)
    _assert_spacing(st.metadata["partial_spacing"], spacing)
    assert st.data.max() > st.data.min()  # real content, not zeros


@pytest.mark.realdata
def test_real_hyperstack_channels():
    path = _real("neubias_xyzc_16bit__dna_conf_wf.tif")
    c0 = read_stack(path)
    c1 = read_stack(path, channel=1)
    assert c0.metadata["channel"] == 0 and c0.metadata["channels"] == 2
    assert any("channel 0 of 2" in n for n in c0.metadata["notes"])
    assert c1.data.shape == c0.data.shape
    assert not np.array_equal(c0.data, c1.data)
    # big-endian on disk, native in memory, and the same values as tifffile gives
    ref = tifffile.imread(path)[:, 1]
    np.testing.assert_array_equal(c1.data, ref)
    with pytest.raises(StackError, match="channel 2 out of range"):
        read_stack(path, channel=2)


@pytest.mark.realdata
def test_real_palette_file_gives_raw_indices():
    path = _real("fiji-coloc_colocsample1b-green.tif")
    st = read_stack(path)
    with tifffile.TiffFile(path) as tif:
        assert tif.pages.first.photometric == tifffile.PHOTOMETRIC.PALETTE
        raw = tif.pages.first.asarray()
    np.testing.assert_array_equal(st.data[0], raw)
    assert st.data.ndim == 3  # not RGB


@pytest.mark.realdata
def test_real_lsm_ignores_thumbnail_and_spacing_override():
    path = _real("jimpipeline_test_2d.lsm")
    st = read_stack(path, spacing=(1.0, 0.6919, 0.6919))
    assert st.data.shape == (1, 512, 512)
    assert st.spacing == (1.0, 0.6919, 0.6919)
    assert st.metadata["spacing_source"] == "argument"
    assert st.metadata["format"] == "lsm"


# --------------------------------------------------------------------------
# synthetic round trips
# --------------------------------------------------------------------------


def _vol(shape=(4, 6, 5), dtype=np.uint16):
    return (np.arange(np.prod(shape)) % 251).astype(dtype).reshape(shape)


def test_npy_round_trip(tmp_path):
    v = _vol()
    np.save(tmp_path / "v.npy", v)
    st = read_stack(tmp_path / "v.npy")
    np.testing.assert_array_equal(st.data, v)
    assert st.spacing is None and st.metadata["format"] == "npy"
    st = read_stack(tmp_path / "v.npy", spacing=[2, 0.5, 0.25])
    assert st.spacing == (2.0, 0.5, 0.25)


def test_npy_2d_gives_one_plane(tmp_path):
    np.save(tmp_path / "p.npy", _vol((6, 5), np.float32))
    st = read_stack(tmp_path / "p.npy")
    assert st.data.shape == (1, 6, 5) and st.data.dtype == np.float32


def test_npy_4d_with_channel(tmp_path):
    v = np.stack([_vol(), _vol() + 1], axis=1)  # z, c, y, x
    np.save(tmp_path / "c.npy", v)
    np.testing.assert_array_equal(read_stack(tmp_path / "c.npy", channel=1).data, v[:, 1])


def test_npy_big_endian_becomes_native(tmp_path):
    v = _vol().astype(">u2")
    np.save(tmp_path / "be.npy", v)
    st = read_stack(tmp_path / "be.npy")
    assert st.data.dtype.isnative and st.data.dtype == np.uint16
    np.testing.assert_array_equal(st.data, v)


def test_format_recognised_by_content_not_name(tmp_path):
    v = _vol()
    np.save(tmp_path / "v.npy", v)
    (tmp_path / "v.npy").rename(tmp_path / "v.data")
    np.testing.assert_array_equal(read_stack(tmp_path / "v.data").data, v)


def test_ome_round_trip(tmp_path):
    v = _vol((5, 8, 7))
    path = tmp_path / "v.ome.tif"
    tifffile.imwrite(
        path,
        v,
        ome=True,
        metadata={"axes": "ZYX", "PhysicalSizeZ": 2.5, "PhysicalSizeY": 0.4, "PhysicalSizeX": 0.3},
    )
    st = read_stack(path)
    np.testing.assert_array_equal(st.data, v)
    assert st.metadata["format"] == "ome"
    _assert_spacing(st.spacing, (2.5, 0.4, 0.3))


def test_ome_units_and_channels(tmp_path):
    v = np.stack([_vol((3, 4, 5)), _vol((3, 4, 5)) * 2], axis=1)  # ZCYX
    path = tmp_path / "c.ome.tif"
    tifffile.imwrite(
        path,
        v,
        ome=True,
        metadata={
            "axes": "ZCYX",
            "PhysicalSizeZ": 1500.0,
            "PhysicalSizeZUnit": "nm",
            "PhysicalSizeY": 0.5,
            "PhysicalSizeX": 0.5,
        },
    )
    st = read_stack(path, channel=1)
    np.testing.assert_array_equal(st.data, v[:, 1])
    _assert_spacing(st.spacing, (1.5, 0.5, 0.5))


@pytest.mark.parametrize("unit", ["um", "micron", "microns", "\\u00B5m"])
def test_imagej_spacing_units(tmp_path, unit):
    v = _vol((3, 8, 9), np.uint8)
    path = tmp_path / "ij.tif"
    tifffile.imwrite(path, v, imagej=True, resolution=(1 / 0.25, 1 / 0.5), metadata={"axes": "ZYX", "spacing": 1.5, "unit": unit})
    st = read_stack(path)
    np.testing.assert_array_equal(st.data, v)
    _assert_spacing(st.spacing, (1.5, 0.5, 0.25))


def test_unicode_micro_units():
    from lscem.io import _unit_factor

    # ImageJ descriptions are ASCII with escapes, but other writers use the characters
    assert _unit_factor("\u00b5m") == 1.0  # micro sign
    assert _unit_factor("\u03bcm") == 1.0  # Greek mu
    assert _unit_factor("\\u00B5m") == 1.0  # ImageJ's escaped form
    assert _unit_factor("pixel") is None and _unit_factor(None) is None


def test_imagej_nm_unit_and_no_unit(tmp_path):
    v = _vol((3, 8, 9), np.uint8)
    tifffile.imwrite(tmp_path / "nm.tif", v, imagej=True, resolution=(1 / 250, 1 / 250), metadata={"axes": "ZYX", "spacing": 1000, "unit": "nm"})
    _assert_spacing(read_stack(tmp_path / "nm.tif").spacing, (1.0, 0.25, 0.25))
    tifffile.imwrite(tmp_path / "px.tif", v, imagej=True, resolution=(2.0, 2.0), metadata={"axes": "ZYX", "spacing": 3.0, "unit": "pixel"})
    st = read_stack(tmp_path / "px.tif")
    assert st.spacing is None and st.metadata["partial_spacing"] == (None, None, None)


def test_imagej_hyperstack_channel_and_big_endian(tmp_path):
    v = np.stack([_vol(), _vol() + 7], axis=1)  # ZCYX
    path = tmp_path / "hs.tif"
    tifffile.imwrite(path, v, imagej=True, byteorder=">", metadata={"axes": "ZCYX"})
    with tifffile.TiffFile(path) as tif:
        assert tif.byteorder == ">"
    st = read_stack(path)
    assert st.data.dtype.isnative
    np.testing.assert_array_equal(st.data, v[:, 0])
    assert any("channel 0 of 2" in n for n in st.metadata["notes"])
    np.testing.assert_array_equal(read_stack(path, channel=1).data, v[:, 1])
    with pytest.raises(StackError, match=r"hs\.tif.*channel 5 out of range.*2 channel"):
        read_stack(path, channel=5)


def test_palette_tiff_gives_indices(tmp_path):
    idx = _vol((6, 7), np.uint8)
    cmap = np.zeros((3, 256), np.uint16)
    cmap[1] = np.arange(256) * 257  # green ramp
    path = tmp_path / "pal.tif"
    tifffile.imwrite(path, idx, photometric="palette", colormap=cmap)
    st = read_stack(path)
    assert st.data.shape == (1, 6, 7)
    np.testing.assert_array_equal(st.data[0], idx)


def test_plain_tiff_2d_and_time_axis(tmp_path):
    tifffile.imwrite(tmp_path / "p.tif", _vol((6, 7), np.float32), photometric="minisblack")
    assert read_stack(tmp_path / "p.tif").data.shape == (1, 6, 7)
    tifffile.imwrite(tmp_path / "t.tif", _vol(), photometric="minisblack", metadata={"axes": "TYX"})
    st = read_stack(tmp_path / "t.tif")
    assert st.data.shape == (4, 6, 5)
    assert any("used as depth" in n for n in st.metadata["notes"])


def test_dtype_conversions(tmp_path):
    cases = {
        "bool": (np.array([[[True, False]]]), np.uint8),
        "f64": (np.linspace(0, 1, 6).reshape(1, 2, 3), np.float32),
        "i16": (np.arange(6, dtype=np.int16).reshape(1, 2, 3), np.uint16),
        "u32": (np.arange(6, dtype=np.uint32).reshape(1, 2, 3) * 1000, np.uint16),
    }
    for name, (arr, dtype) in cases.items():
        np.save(tmp_path / f"{name}.npy", arr)
        st = read_stack(tmp_path / f"{name}.npy")
        assert st.data.dtype == dtype, name
        np.testing.assert_allclose(st.data, arr.astype(np.float64), rtol=1e-6)
        assert st.metadata["notes"], name


# --------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------


def test_missing_file(tmp_path):
    with pytest.raises(StackError, match=r"nope\.tif: no such file"):
        read_stack(tmp_path / "nope.tif")


def test_directory(tmp_path):
    with pytest.raises(StackError, match="directory"):
        read_stack(tmp_path)


def test_empty_file(tmp_path):
    (tmp_path / "e.tif").write_bytes(b"")
    with pytest.raises(StackError, match=r"e\.tif: file is empty"):
        read_stack(tmp_path / "e.tif")


def test_random_bytes(tmp_path):
    (tmp_path / "r.tif").write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(StackError, match=r"r\.tif: not a TIFF or \.npy file"):
        read_stack(tmp_path / "r.tif")


def test_tiff_magic_then_garbage(tmp_path):
    (tmp_path / "g.tif").write_bytes(b"II*\x00" + np.random.default_rng(1).bytes(4096))
    with pytest.raises(StackError, match=r"g\.tif"):
        read_stack(tmp_path / "g.tif")


@pytest.mark.parametrize("kind", ["plain", "imagej", "ome"])
def test_truncated_tiff_at_many_offsets(tmp_path, kind):
    v = _vol((3, 16, 16))
    full = tmp_path / "full.tif"
    kwargs = {"imagej": kind == "imagej", "ome": kind == "ome", "photometric": "minisblack"}
    tifffile.imwrite(full, v, **kwargs)
    blob = full.read_bytes()
    cut = tmp_path / "cut.tif"
    for n in sorted({8, 12, 100, 200, len(blob) // 2, len(blob) - 600, len(blob) - 1} - {0}):
        if not 0 < n < len(blob):
            continue
        cut.write_bytes(blob[:n])
        try:
            st = read_stack(cut)
        except StackError as exc:
            assert "cut.tif" in str(exc)
        else:  # only acceptable if tifffile could still read complete, correct data
            np.testing.assert_array_equal(st.data, v[: st.data.shape[0]])


def test_truncated_npy(tmp_path):
    np.save(tmp_path / "v.npy", _vol())
    blob = (tmp_path / "v.npy").read_bytes()
    (tmp_path / "t.npy").write_bytes(blob[: len(blob) - 10])
    with pytest.raises(StackError, match=r"t\.npy.*corrupt"):
        read_stack(tmp_path / "t.npy")


@pytest.mark.parametrize(
    ("arr", "kwargs", "match"),
    [
        (np.zeros((2, 3, 4, 5), np.uint8), {}, "4-D.*channel="),
        (np.zeros((2, 3, 4, 5, 6), np.uint8), {"channel": 0}, "5-D after channel selection"),
        (np.zeros(5, np.uint8), {}, "1 dimension"),
        (np.zeros((3, 4, 5), np.uint8), {"channel": 1}, "channel 1 out of range.*1 channel"),
        (np.zeros((2, 3, 4, 5), np.uint8), {"channel": 3}, "channel 3 out of range.*3 channel"),
        (np.zeros((2, 3, 4), np.complex64), {}, "unsupported dtype complex64"),
        (np.zeros((2, 3, 4), [("a", "u1"), ("b", "f4")]), {}, "unsupported dtype"),
        (np.full((2, 3, 4), -1, np.int16), {}, "unsupported dtype int16.*-1"),
        (np.full((2, 3, 4), 70000, np.uint32), {}, "outside 0..65535"),
        (np.array([[[np.nan, 1.0]]], np.float32), {}, "NaN or Inf"),
        (np.array([[[np.inf, 1.0]]], np.float64), {}, "NaN or Inf"),
        (np.array([[[1e300, 1.0]]], np.float64), {}, "overflow float32"),
        (np.zeros((0, 3, 4), np.uint8), {}, "empty"),
    ],
)
def test_bad_arrays(tmp_path, arr, kwargs, match):
    path = tmp_path / "bad.npy"
    np.save(path, arr)
    with pytest.raises(StackError, match=r"bad\.npy.*" + match):
        read_stack(path, **kwargs)


def test_object_npy_refused(tmp_path):
    path = tmp_path / "obj.npy"
    np.save(path, np.array([[1, "a"]], dtype=object), allow_pickle=True)
    with pytest.raises(StackError, match=r"obj\.npy"):
        read_stack(path)


def test_tiff_nan(tmp_path):
    v = np.ones((2, 3, 4), np.float32)
    v[1, 2, 3] = np.nan
    tifffile.imwrite(tmp_path / "nan.tif", v, photometric="minisblack")
    with pytest.raises(StackError, match=r"nan\.tif.*NaN"):
        read_stack(tmp_path / "nan.tif")


@pytest.mark.parametrize("spacing", [(1.0, 2.0), (1.0, -2.0, 1.0), (0, 1, 1), (1, float("nan"), 1), (1, float("inf"), 1), "1,1,1", ("a", 1, 1)])
def test_bad_spacing_argument(tmp_path, spacing):
    np.save(tmp_path / "v.npy", _vol())
    with pytest.raises(StackError, match=r"v\.npy: invalid spacing"):
        read_stack(tmp_path / "v.npy", spacing=spacing)


# --------------------------------------------------------------------------
# CLI parsers
# --------------------------------------------------------------------------


def test_parse_spacing():
    assert parse_spacing("3,0.5,0.5") == (3.0, 0.5, 0.5)
    assert parse_spacing(" 3 , 0.5 ,1e-1 ") == (3.0, 0.5, 0.1)
    for bad in ["3,0.5", "3,0.5,0.5,1", "a,b,c", "3,,0.5", "3,-1,1", "3,0,1", "nan,1,1", ""]:
        with pytest.raises(ValueError, match="spacing"):
            parse_spacing(bad)


def test_parse_size():
    assert parse_size("512x256") == (512, 256)
    assert parse_size(" 64 X 32 ") == (64, 32)
    assert parse_size("10\u00d720") == (10, 20)
    for bad in ["512", "512x", "x512", "0x10", "-5x5", "1.5x2", "axb", "1x2x3"]:
        with pytest.raises(ValueError, match="size"):
            parse_size(bad)


def test_parsers_give_their_message_through_argparse(capsys):
    ap = argparse.ArgumentParser(prog="lscem")
    ap.add_argument("--spacing", type=parse_spacing)
    ap.add_argument("--size", type=parse_size)
    assert ap.parse_args(["--spacing", "3,0.5,0.5", "--size", "4x3"]).size == (4, 3)
    with pytest.raises(SystemExit):
        ap.parse_args(["--spacing", "3,0.5"])
    assert "z,y,x" in capsys.readouterr().err


# --------------------------------------------------------------------------
# PNG output
# --------------------------------------------------------------------------


def test_write_png_grey_default_window(tmp_path):
    import skimage.io

    img = np.linspace(0, 10, 100 * 50, dtype=np.float32).reshape(50, 100)
    img[0, 0] = 1e6  # an outlier above the 99.9th percentile saturates alone
    img[0, 1] = np.nan
    path = write_png(tmp_path / "a" / "b" / "g.png", img)
    assert path.is_file()
    out = skimage.io.imread(path)
    assert out.shape == (50, 100) and out.dtype == np.uint8
    assert out[0, 0] == 255 and out[0, 1] == 0
    assert out[-1, -1] >= 250  # near the percentile
    assert out[0, 2] == 0


def test_write_png_grey_window_and_flat_images(tmp_path):
    import skimage.io

    img = np.full((4, 5), 2.0, np.float32)
    out = skimage.io.imread(write_png(tmp_path / "w.png", img, window=(1.0, 3.0)))
    assert np.all(out == 128)
    # all zeros, all negative: still hi > lo, no warning, no division by zero
    assert np.all(skimage.io.imread(write_png(tmp_path / "z.png", np.zeros((4, 5), np.float32))) == 0)
    assert np.all(skimage.io.imread(write_png(tmp_path / "n.png", -np.ones((4, 5), np.float32))) == 0)
    with pytest.raises(ValueError, match="window"):
        write_png(tmp_path / "bad.png", img, window=(3.0, 1.0))


def test_write_png_rgba_premultiplied_over_black(tmp_path):
    import skimage.io

    rgba = np.zeros((3, 4, 4), np.float32)
    rgba[0, 0] = (0.5, 0.25, 0.0, 0.5)  # premultiplied: 50 % opaque (1, 0.5, 0)
    rgba[1, 1] = (1.0, 1.0, 1.0, 1.0)
    rgba[2, 2] = (2.0, -1.0, 0.0, 1.0)  # out of range is clipped
    out = skimage.io.imread(write_png(tmp_path / "c.png", rgba))
    assert out.shape == (3, 4, 3) and out.dtype == np.uint8
    assert tuple(out[0, 0]) == (128, 64, 0)
    assert tuple(out[1, 1]) == (255, 255, 255)
    assert tuple(out[2, 2]) == (255, 0, 0)
    assert tuple(out[2, 0]) == (0, 0, 0)


def test_write_png_bad_shape(tmp_path):
    with pytest.raises(ValueError, match="shape"):
        write_png(tmp_path / "x.png", np.zeros((2, 3, 5), np.float32))
    with pytest.raises(ValueError, match="shape"):
        write_png(tmp_path / "x.png", np.zeros(5, np.float32))
