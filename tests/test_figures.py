"""Tests of cststereo.report.figures: PNGs are written, decodable, of the requested size."""
from __future__ import annotations

import base64
import io
import subprocess
import sys

import numpy as np
import pytest
import torch
from PIL import Image

from cststereo import metrics as M
from cststereo.errors import InputError
from cststereo.report import figures as F

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _png(path) -> Image.Image:
    data = open(path, "rb").read()
    assert data[:8] == PNG_MAGIC
    img = Image.open(io.BytesIO(data))
    img.load()
    return img


@pytest.fixture()
def maps():
    rng = np.random.default_rng(0)
    gt = rng.uniform(2, 40, (24, 32))
    pred = gt + rng.normal(0, 2, gt.shape)
    valid = rng.random(gt.shape) > 0.2
    return pred, gt, valid


def test_disparity_figure_png_size_and_fixed_range(tmp_path, maps):
    pred, _, _ = maps
    out = F.disparity_figure(pred, 0, 50, "pred", path=tmp_path / "a" / "d.png", size_px=(320, 200))
    assert out == tmp_path / "a" / "d.png"
    assert _png(out).size == (320, 200)
    # fixed range: a map and the same map shifted out of range render differently
    same = F.disparity_figure(pred, 0, 50, "pred", path=tmp_path / "s.png", size_px=(320, 200))
    shifted = F.disparity_figure(pred + 100, 0, 50, "pred", path=tmp_path / "t.png", size_px=(320, 200))
    a, b, c = (np.asarray(_png(p).convert("RGB")) for p in (out, same, shifted))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a.astype(int) - c.astype(int)).sum() > 0
    fig = F.disparity_figure(torch.from_numpy(pred)[None], 0, 50, "t")
    assert fig.get_size_inches()[0] * F.DPI == pytest.approx(F.PANEL_WIDTH_PX)


def test_error_map_and_invalid_pixels(tmp_path, maps):
    pred, gt, valid = maps
    out = F.error_map(pred, gt, valid, vmax=4.0, path=tmp_path / "e.png", size_px=(300, 240))
    assert _png(out).size == (300, 240)
    # invalid GT (False in valid, or NaN) is drawn grey: only the pixels of the invalid block change,
    # to 0.55 grey, from the colour of a zero error (and a NaN block is drawn the same)
    block = np.ones_like(valid)
    block[:, 16:] = False
    nan_gt = gt.copy()
    nan_gt[:, 16:] = np.nan
    a, b, c = (np.asarray(_png(F.error_map(gt, g, v, vmax=4.0, path=tmp_path / f"{k}.png", size_px=(300, 240)))
                          .convert("RGB")).astype(int)
               for k, g, v in (("all", gt, None), ("block", gt, block), ("nan", nan_gt, None)))
    changed = np.abs(a - b).sum(-1) > 0
    assert changed.mean() > 0.15
    assert np.abs(b[changed] - 140).max() <= 2 and a[changed].max() < 60  # grey, where a zero error is dark
    np.testing.assert_array_equal(b, c)
    with pytest.raises(InputError, match="sizes differ"):
        F.error_map(pred[:, 1:], gt, path=tmp_path / "x.png")


def test_sparsification_plot(tmp_path, maps):
    pred, gt, valid = maps
    err = M.abs_error(pred, gt)
    curves = {"perfect": M.sparsification_curve(-err, err, valid),
              "random": M.sparsification_curve(np.random.default_rng(1).random(err.shape), err, valid)}
    out = F.sparsification_plot(curves, M.oracle_curve(err, valid), tmp_path / "sp.png")
    assert _png(out).size == (640, 480)
    with pytest.raises(InputError):
        F.sparsification_plot({}, None, tmp_path / "none.png")


def test_side_by_side_grid_and_kinds(tmp_path, maps):
    pred, gt, valid = maps
    left = np.random.default_rng(2).uniform(0, 255, (3, 24, 32)).astype(np.float32)
    panels = [("left", left, "image"), ("pred", pred, "disparity"), ("gt", gt, "disparity"),
              ("error", np.abs(pred - gt), "error"), ("conf", np.exp(-np.abs(pred - gt)), "confidence")]
    out = F.side_by_side(panels, tmp_path / "grid.png", ncols=3, size_px=(900, 500))
    assert _png(out).size == (900, 500)
    default = _png(F.side_by_side(panels, tmp_path / "g2.png", ncols=2))
    assert default.size == (2 * F.PANEL_WIDTH_PX, 3 * (480 + 60))  # 24x32 panel -> 480 px high
    with pytest.raises(InputError, match="unknown kind"):
        F.side_by_side([("x", pred, "depth")], tmp_path / "bad.png")


def test_fig_to_base64_png_roundtrip(maps):
    pred, gt, valid = maps
    fig = F.error_map(pred, gt, valid, size_px=(200, 150))
    text = F.fig_to_base64_png(fig)
    assert isinstance(text, str)
    img = Image.open(io.BytesIO(base64.b64decode(text)))
    assert img.format == "PNG" and img.size == (200, 150)


def test_no_display_or_pyplot_needed(tmp_path):
    code = (
        "import sys, numpy as np\n"
        "from cststereo.report import figures as F\n"
        f"F.disparity_figure(np.ones((4, 6)), 0, 2, 'x', path={str(tmp_path / 'p.png')!r})\n"
        "assert 'matplotlib.pyplot' not in sys.modules\n"
    )
    env = {"PATH": "/usr/bin:/bin", "MPLBACKEND": "", "DISPLAY": "", "OMP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "p.png").stat().st_size > 0
