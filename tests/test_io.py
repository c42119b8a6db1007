"""cststereo.io: formats checked against hand-built bytes/PIL files, round trips and errors."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from cststereo import io
from cststereo.errors import FileFormatError, InputError

# asymmetric in both axes: row 0 (top) differs from the last row, column 0 from the last
ASYM = np.array([[1.0, 2.0, 3.0], [4.0, 5.5, -6.25]], dtype=np.float32)  # H=2, W=3


def _pfm_bytes(arr: np.ndarray, header: bytes, big: bool) -> bytes:
    """PFM written by hand: rows bottom to top, explicit byte order."""
    return header + np.flipud(arr).astype(">f4" if big else "<f4").tobytes()


# ---------------------------------------------------------------------------------------------- PFM


@pytest.mark.parametrize("big,scale", [(True, b"1.0"), (False, b"-1.0"), (True, b"2.5"), (False, b"-0.003")])
def test_read_pfm_orientation_and_endianness(tmp_path, big, scale):
    p = tmp_path / "a.pfm"
    p.write_bytes(_pfm_bytes(ASYM, b"Pf\n3 2\n" + scale + b"\n", big))
    out = io.read_pfm(p)
    assert out.dtype == np.float32 and out.shape == (2, 3)
    np.testing.assert_array_equal(out, ASYM)  # top row first, |scale| ignored


def test_read_pfm_three_channels(tmp_path):
    arr = np.arange(2 * 3 * 3, dtype=np.float32).reshape(2, 3, 3)
    p = tmp_path / "c.pfm"
    p.write_bytes(_pfm_bytes(arr, b"PF\n3 2\n-1\n", big=False))
    np.testing.assert_array_equal(io.read_pfm(p), arr)


@pytest.mark.parametrize("header", [b"Pf\n3\t2\n-1.0\n", b"Pf\n3  2\n-1.0\n", b"Pf\n3\n2\n-1.0\n",
                                    b"Pf 3 2 -1.0\n", b"Pf\r\n3 2\r\n-1.0\r\n"])
def test_read_pfm_tolerant_header(tmp_path, header):
    p = tmp_path / "h.pfm"
    p.write_bytes(_pfm_bytes(ASYM, header, big=False))
    np.testing.assert_array_equal(io.read_pfm(p), ASYM)


@pytest.mark.parametrize("little", [True, False])
def test_write_pfm_bytes_and_round_trip(tmp_path, little):
    p = tmp_path / "w.pfm"
    io.write_pfm(p, ASYM, little_endian=little)
    raw = p.read_bytes()
    lines = raw.split(b"\n", 3)
    assert lines[0] == b"Pf" and lines[1].split() == [b"3", b"2"]
    assert (float(lines[2]) < 0) == little
    stored = np.frombuffer(lines[3], dtype="<f4" if little else ">f4").reshape(2, 3)
    np.testing.assert_array_equal(stored, np.flipud(ASYM))  # bottom row stored first
    np.testing.assert_array_equal(io.read_pfm(p), ASYM)


def test_write_pfm_rgb_round_trip(tmp_path):
    arr = np.random.default_rng(0).normal(size=(4, 5, 3)).astype(np.float32)
    io.write_pfm(tmp_path / "rgb.pfm", arr, little_endian=False)
    np.testing.assert_array_equal(io.read_pfm(tmp_path / "rgb.pfm"), arr)
    with pytest.raises(InputError, match="H,W or H,W,3"):
        io.write_pfm(tmp_path / "bad.pfm", np.zeros((2, 3, 2)))


def test_read_pfm_truncated_names_file(tmp_path):
    p = tmp_path / "trunc.pfm"
    p.write_bytes(_pfm_bytes(ASYM, b"Pf\n3 2\n-1.0\n", big=False)[:-5])
    with pytest.raises(FileFormatError, match=r"trunc\.pfm.*truncated"):
        io.read_pfm(p)


@pytest.mark.parametrize("content,what", [
    (b"P6\n3 2\n255\n", "not a PFM"),
    (b"Pf\n3 x\n-1.0\n" + b"\0" * 24, "not integers"),
    (b"Pf\n3 2\n0.0\n" + b"\0" * 24, "non-zero"),
    (b"Pf\n3 2\nabc\n" + b"\0" * 24, "not a number"),
    (b"Pf\n0 2\n-1\n", "positive"),
    (b"Pf\n3", "header"),
])
def test_read_pfm_bad_header(tmp_path, content, what):
    p = tmp_path / "bad.pfm"
    p.write_bytes(content)
    with pytest.raises(FileFormatError, match=what) as info:
        io.read_pfm(p)
    assert "bad.pfm" in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(FileFormatError, match="not found"):
        io.read_pfm(tmp_path / "nope.pfm")
    with pytest.raises(FileFormatError, match="not found"):
        io.read_image(tmp_path / "nope.png")


# ---------------------------------------------------------------------------------------------- disparity


def test_read_disparity_pfm_validity(tmp_path):
    d = np.array([[1.5, np.inf, 0.0], [-2.0, np.nan, 300.0]], dtype=np.float32)
    io.write_pfm(tmp_path / "d.pfm", d)
    disp, valid = io.read_disparity(tmp_path / "d.pfm")
    np.testing.assert_array_equal(valid, [[True, False, False], [False, False, True]])
    np.testing.assert_array_equal(disp, [[1.5, 0, 0], [0, 0, 300.0]])  # invalid -> 0
    assert disp.dtype == np.float32 and valid.dtype == bool
    raw = io.read_disparity_raw(tmp_path / "d.pfm")  # the values as stored, nothing zeroed
    np.testing.assert_array_equal(raw, d)
    assert raw.dtype == np.float32
    np.save(tmp_path / "d.npy", d[..., None])  # H,W,1 accepted
    np.testing.assert_array_equal(io.read_disparity_raw(tmp_path / "d.npy"), d)
    io.write_pfm(tmp_path / "rgb.pfm", np.zeros((2, 3, 3), np.float32))
    with pytest.raises(FileFormatError, match="1 channel"):
        io.read_disparity_raw(tmp_path / "rgb.pfm")


def _png16(path, values: np.ndarray) -> None:
    Image.fromarray(values.astype(np.uint16)).save(path)


@pytest.mark.parametrize("scale", [None, 100.0, 32.0])
def test_read_disparity_png_scales(tmp_path, scale):
    raw = np.array([[0, 256, 25600], [65535, 1, 12345]], dtype=np.uint16)
    _png16(tmp_path / "d.png", raw)
    disp, valid = io.read_disparity(tmp_path / "d.png", scale=scale)
    div = 256.0 if scale is None else scale
    np.testing.assert_allclose(disp, raw.astype(np.float64) / div, rtol=1e-6)
    np.testing.assert_array_equal(valid, raw > 0)


def test_read_disparity_npy_and_errors(tmp_path):
    d = np.array([[3.0, np.inf], [0.0, 7.0]], dtype=np.float32)
    np.save(tmp_path / "d.npy", d[None])  # 1,H,W accepted
    disp, valid = io.read_disparity(tmp_path / "d.npy")
    np.testing.assert_array_equal(disp, [[3.0, 0.0], [0.0, 7.0]])
    np.testing.assert_array_equal(valid, [[True, False], [False, True]])
    Image.fromarray(np.zeros((2, 2), np.uint8)).save(tmp_path / "eight.png")
    with pytest.raises(FileFormatError, match="16-bit"):
        io.read_disparity(tmp_path / "eight.png")
    (tmp_path / "d.exr").write_bytes(b"x")
    with pytest.raises(FileFormatError, match="unknown disparity format"):
        io.read_disparity(tmp_path / "d.exr")
    with pytest.raises(InputError, match="PNG"):
        io.read_disparity(tmp_path / "d.npy", scale=100)
    np.save(tmp_path / "bad.npy", np.zeros((2, 2, 2)))
    with pytest.raises(FileFormatError, match="H,W"):
        io.read_disparity(tmp_path / "bad.npy")


def test_write_kitti_disparity_encoding(tmp_path):
    d = np.array([[1.0, 2.3, np.nan], [-1.0, 300.0, 0.5]], dtype=np.float32)
    valid = np.array([[True, True, True], [True, True, False]])
    io.write_kitti_disparity(tmp_path / "k.png", d, valid)
    img = Image.open(tmp_path / "k.png")
    raw = np.asarray(img)
    assert raw.dtype == np.uint16 and raw.shape == (2, 3)
    # 2.3*256 = 588.8 -> 589; 300*256 = 76800 -> clipped to 65535; NaN, negative, invalid -> 0
    np.testing.assert_array_equal(raw, [[256, 589, 0], [0, 65535, 0]])
    disp, ok = io.read_disparity(tmp_path / "k.png")
    np.testing.assert_allclose(disp[0, :2], [1.0, 589 / 256])
    np.testing.assert_array_equal(ok, raw > 0)


def test_kitti_round_trip_within_quantisation(tmp_path):
    rng = np.random.default_rng(1)
    d = rng.uniform(0.5, 200, size=(8, 12)).astype(np.float32)
    io.write_kitti_disparity(tmp_path / "r.png", d)
    back, valid = io.read_disparity(tmp_path / "r.png")
    assert valid.all()
    assert np.abs(back - d).max() <= 0.5 / 256 + 1e-6


# ---------------------------------------------------------------------------------------------- colour


def _luma(rgb: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722])


def test_colorize_disparity_ramp_and_invalid():
    ramp = np.tile(np.linspace(0, 10, 64, dtype=np.float32), (3, 1))  # 3,64
    ramp[0, 5] = np.inf
    invalid = np.zeros_like(ramp, dtype=bool)
    invalid[2, 7] = True
    rgb = io.colorize_disparity(ramp, 0.0, 10.0, invalid=invalid)
    assert rgb.dtype == np.uint8 and rgb.shape == (3, 64, 3)
    assert (rgb[0, 5] == 0).all() and (rgb[2, 7] == 0).all()
    valid_rgb = rgb[1]
    assert (valid_rgb.sum(axis=1) > 0).all()  # the colour map never reaches black
    np.testing.assert_allclose(valid_rgb[0], [68, 1, 84], atol=1)  # viridis ends
    np.testing.assert_allclose(valid_rgb[-1], [253, 231, 37], atol=1)
    assert (np.diff(_luma(valid_rgb)) >= -1e-9).all()  # perceptual map: lightness increases
    clipped = io.colorize_disparity(np.array([[-5.0, 50.0]]), 0.0, 10.0)
    np.testing.assert_array_equal(clipped, io.colorize_disparity(np.array([[0.0, 10.0]]), 0.0, 10.0))
    with pytest.raises(InputError):
        io.colorize_disparity(ramp, 5.0, 1.0)


def test_write_disparity_png_default_range(tmp_path):
    d = np.random.default_rng(2).uniform(1, 50, size=(8, 12)).astype(np.float32)
    d[0, 0] = np.inf
    vmin, vmax = io.write_disparity_png(tmp_path / "c.png", d)
    assert vmin == 0.0
    assert vmax == pytest.approx(np.percentile(d[np.isfinite(d)], 99))
    back = np.asarray(Image.open(tmp_path / "c.png").convert("RGB"))
    np.testing.assert_array_equal(back, io.colorize_disparity(d, vmin, vmax))
    assert io.write_disparity_png(tmp_path / "e.png", d, vmin=2.0, vmax=20.0) == (2.0, 20.0)


# ---------------------------------------------------------------------------------------------- images


def test_read_image_modes(tmp_path):
    rng = np.random.default_rng(3)
    gray = rng.integers(0, 256, size=(8, 12), dtype=np.uint8)
    Image.fromarray(gray, mode="L").save(tmp_path / "g.png")
    out = io.read_image(tmp_path / "g.png")
    assert out.shape == (8, 12, 3) and out.dtype == np.uint8
    assert (out == gray[..., None]).all()

    g16 = rng.integers(0, 65536, size=(8, 12)).astype(np.uint16)
    Image.fromarray(g16).save(tmp_path / "g16.png")
    f32 = io.read_image(tmp_path / "g16.png", dtype="float32")
    assert f32.dtype == np.float32
    np.testing.assert_allclose(f32[..., 1], g16 / 257.0, rtol=1e-6)  # keeps fractions in 0..255
    np.testing.assert_array_equal(io.read_image(tmp_path / "g16.png")[..., 0], np.round(g16 / 257.0))

    rgba = rng.integers(0, 256, size=(8, 12, 4), dtype=np.uint8)
    Image.fromarray(rgba, mode="RGBA").save(tmp_path / "a.png")
    np.testing.assert_array_equal(io.read_image(tmp_path / "a.png"), rgba[..., :3])  # alpha dropped

    idx = rng.integers(0, 3, size=(8, 12), dtype=np.uint8)
    pal = Image.fromarray(idx, mode="P")
    colours = [(10, 20, 30), (200, 100, 0), (0, 255, 7)]
    pal.putpalette([c for rgb in colours for c in rgb] + [0] * (768 - 9))
    pal.save(tmp_path / "p.png")
    np.testing.assert_array_equal(io.read_image(tmp_path / "p.png"), np.array(colours, np.uint8)[idx])


def test_read_image_corrupt_and_truncated(tmp_path):
    rgb = np.random.default_rng(4).integers(0, 256, size=(40, 60, 3), dtype=np.uint8)
    Image.fromarray(rgb).save(tmp_path / "ok.png")
    data = (tmp_path / "ok.png").read_bytes()
    (tmp_path / "trunc.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(FileFormatError, match="trunc.png"):
        io.read_image(tmp_path / "trunc.png")
    (tmp_path / "junk.jpg").write_bytes(b"definitely not an image")
    with pytest.raises(FileFormatError, match="junk.jpg.*cannot decode"):
        io.read_image(tmp_path / "junk.jpg")
    with pytest.raises(InputError, match="dtype"):
        io.read_image(tmp_path / "ok.png", dtype="float64")


def test_write_image_round_trip(tmp_path):
    arr = np.random.default_rng(5).uniform(-10, 300, size=(8, 12, 3))
    io.write_image(tmp_path / "w.png", arr)
    np.testing.assert_array_equal(io.read_image(tmp_path / "w.png"), np.clip(np.round(arr), 0, 255))
    with pytest.raises(InputError):
        io.write_image(tmp_path / "x.png", np.full((2, 2), np.nan))
    with pytest.raises(InputError, match="cannot write"):
        io.write_image(tmp_path / "x.unknownsuffix", arr)


# ---------------------------------------------------------------------------------------------- calib, masks

CALIB = """cam0=[1758.23 0 953.34; 0 1758.23 552.29; 0 0 1]
cam1=[1758.23 0 953.34; 0 1758.23 552.29; 0 0 1]
doffs=0
baseline=97.99
width=1920
height=1080
ndisp=290
isint=0
vmin=75
vmax=262
dyavg=0
dymax=0
"""


def test_read_middlebury_calib(tmp_path):
    (tmp_path / "calib.txt").write_text(CALIB)
    c = io.read_middlebury_calib(tmp_path / "calib.txt")
    assert (c.focal, c.cx, c.cy) == (1758.23, 953.34, 552.29)
    assert (c.doffs, c.baseline, c.width, c.height, c.ndisp, c.vmin, c.vmax) == (0, 97.99, 1920, 1080, 290, 75, 262)
    assert c.to_dict()["ndisp"] == 290
    assert c.depth(100.0) == pytest.approx(97.99 * 1758.23 / 100.0)


def test_read_middlebury_calib_missing_keys(tmp_path):
    text = "\n".join(line for line in CALIB.splitlines() if not line.startswith(("ndisp", "baseline")))
    (tmp_path / "calib.txt").write_text(text)
    with pytest.raises(FileFormatError, match="lacks baseline, ndisp"):
        io.read_middlebury_calib(tmp_path / "calib.txt")
    (tmp_path / "c2.txt").write_text(CALIB.replace("[1758.23 0 953.34; 0 1758.23 552.29; 0 0 1]", "[1 2; 3 4]", 1))
    with pytest.raises(FileFormatError, match="3x3"):
        io.read_middlebury_calib(tmp_path / "c2.txt")


def test_read_mask_png(tmp_path):
    m = np.array([[255, 128, 0], [0, 255, 255]], dtype=np.uint8)
    Image.fromarray(m, mode="L").save(tmp_path / "mask0nocc.png")
    np.testing.assert_array_equal(io.read_mask_png(tmp_path / "mask0nocc.png"), m == 255)
    np.testing.assert_array_equal(io.read_mask_png(tmp_path / "mask0nocc.png", value=128), m == 128)
    Image.fromarray(np.stack([m, m, m], axis=2)).save(tmp_path / "rgb.png")
    np.testing.assert_array_equal(io.read_mask_png(tmp_path / "rgb.png"), m == 255)
    colour = np.stack([m, 255 - m, m], axis=2)
    Image.fromarray(colour).save(tmp_path / "colour.png")
    with pytest.raises(FileFormatError, match="grayscale"):
        io.read_mask_png(tmp_path / "colour.png")
