"""The SGBM baseline: hole filling by hand, accuracy on exact synthetic pairs, clear errors."""
import sys

import numpy as np
import pytest

from cststereo import baselines
from cststereo.errors import ConfigError, InputError


def test_fill_holes_by_hand():
    d = np.array([[0, 5, 0, 0, 3, 0],
                  [7, 7, 7, 7, 7, 7],
                  [0, 0, 0, 0, 0, 0],
                  [np.nan, 2, -1, 9, 0, 0]], np.float32)
    f = baselines.fill_holes(d)
    np.testing.assert_array_equal(f[0], [5, 5, 3, 3, 3, 3])  # the smaller (background) neighbour
    np.testing.assert_array_equal(f[1], d[1])
    np.testing.assert_array_equal(f[2], 0)
    np.testing.assert_array_equal(f[3], [2, 2, 2, 9, 9, 9])
    assert np.isnan(d[3, 0])  # the input is not modified


@pytest.mark.skipif(not baselines.have_opencv(), reason="opencv-python-headless is not installed")
def test_sgbm_is_accurate_on_an_exact_synthetic_pair():
    from cststereo.data.synthetic import render_pair

    p = render_pair("source", 128, 256, seed=11, degrade=False)
    pred = baselines.sgbm_disparity(p["left"], p["right"], float(p["disp"].max()))
    assert pred.shape == p["disp"].shape and np.isfinite(pred).all() and (pred >= 0).all()
    err = np.abs(pred - p["disp"])[p["nocc"]]
    assert np.median(err) < 0.5 and (err > 3).mean() < 0.15
    # a right view shifted by 4 more pixels moves the answer by 4 px
    shifted = np.roll(p["right"], -4, axis=1)
    pred4 = baselines.sgbm_disparity(p["left"], shifted, float(p["disp"].max()) + 4)
    inner = p["nocc"].copy()
    inner[:, -8:] = False
    assert abs(np.median((pred4 - pred)[inner]) - 4.0) < 0.3


@pytest.mark.skipif(not baselines.have_opencv(), reason="opencv-python-headless is not installed")
def test_a_larger_uniqueness_ratio_keeps_fewer_and_cleaner_matches():
    """uniqueness (OpenCV's uniquenessRatio) removes matches: almost none appear and almost all of
    the kept ones keep their disparity (OpenCV's left-right check sees the removals, so not all),
    and on an exact synthetic pair the removed ones are wrong far more often than the kept."""
    from cststereo.data.synthetic import render_pair

    p = render_pair("source", 128, 256, seed=5, degrade=True)
    maps = {u: baselines.sgbm_disparity(p["left"], p["right"], float(p["disp"].max()), fill=False, uniqueness=u)
            for u in (10, 30)}
    k10, k30 = np.isfinite(maps[10]), np.isfinite(maps[30])
    assert (k30 & ~k10).mean() < 0.001
    both = k10 & k30
    assert (maps[30][both] == maps[10][both]).mean() > 0.97
    gone = k10 & ~k30
    assert gone.mean() > 0.005
    wrong = np.abs(maps[10] - p["disp"]) > 2
    assert wrong[gone].mean() > 5 * wrong[k30].mean()  # measured 47 % against 2.8 %
    for bad in (-1, 101, 2.5):
        with pytest.raises(InputError, match="uniqueness"):
            baselines.sgbm_disparity(p["left"], p["right"], 16, uniqueness=bad)


@pytest.mark.skipif(not baselines.have_opencv(), reason="opencv-python-headless is not installed")
def test_sgbm_at_scale_searches_the_scaled_range_and_answers_in_the_samples_pixels(monkeypatch):
    import torch

    from cststereo.data.synthetic import render_pair
    from cststereo.types import StereoSample

    p = render_pair("source", 96, 192, seed=11, degrade=False)
    view = lambda a: torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1).float()  # noqa: E731
    s = StereoSample(view(p["left"]), view(p["right"]), torch.from_numpy(p["disp"])[None],
                     torch.ones(1, 96, 192, dtype=torch.bool), name="p")
    np.testing.assert_array_equal(baselines.sgbm_at_scale(s, 1.0), baselines.sgbm_sample(s))
    seen = []
    real_views = baselines.sgbm_views
    monkeypatch.setattr(baselines, "sgbm_views", lambda l, r, m, **kw: seen.append((l.shape, m)) or real_views(l, r, m, **kw))
    up = baselines.sgbm_at_scale(s, 2.0)
    assert seen == [((3, 192, 384), pytest.approx(2 * float(p["disp"].max())))]
    assert up.shape == (96, 192)
    err = np.abs(up - p["disp"])[p["nocc"]]  # in the sample's pixels: not twice the disparity
    assert np.median(err) < 0.5 and (err > 3).mean() < 0.25  # (edges blur when upsampled)
    unlabelled = StereoSample(s.left, s.right, name="u")
    with pytest.raises(InputError, match="no ground truth.*give max_disp"):
        baselines.sgbm_at_scale(unlabelled, 2.0)
    assert baselines.sgbm_at_scale(unlabelled, 2.0, max_disp=float(p["disp"].max())).shape == (96, 192)
    r = baselines.evaluate_sgbm([s], scale=2.0)
    assert r["aggregate"]["epe"] == pytest.approx(float(np.abs(up - p["disp"]).mean()), rel=1e-5)


def test_sgbm_errors(monkeypatch):
    img = np.zeros((16, 32, 3), np.uint8)
    if baselines.have_opencv():
        with pytest.raises(InputError, match="uint8"):
            baselines.sgbm_disparity(img.astype(np.float32), img, 8)
        with pytest.raises(InputError, match="one size"):
            baselines.sgbm_disparity(img, img[:8], 8)
    monkeypatch.setitem(sys.modules, "cv2", None)  # as if OpenCV were not installed
    assert not baselines.have_opencv()
    with pytest.raises(ConfigError, match="pip install opencv-python-headless"):
        baselines.sgbm_disparity(img, img, 8)


@pytest.mark.skipif(not baselines.have_opencv(), reason="opencv-python-headless is not installed")
def test_fuse_sgbm_takes_sgbm_where_it_checks_and_the_network_elsewhere():
    import torch

    from cststereo.data.synthetic import render_pair

    p = render_pair("source", 128, 256, seed=11, degrade=False)
    views = [torch.from_numpy(p[v]).permute(2, 0, 1).float() for v in ("left", "right")]
    network = np.full(p["disp"].shape, 100.0, np.float32)  # a network that is wrong everywhere
    fused, took = baselines.fuse_sgbm(network, *views, float(p["disp"].max()))
    checked = baselines.sgbm_disparity(p["left"], p["right"], float(p["disp"].max()), fill=False)
    np.testing.assert_array_equal(took, np.isfinite(checked))
    np.testing.assert_array_equal(fused[took], checked[took])
    np.testing.assert_array_equal(fused[~took], 100.0)
    assert 0.5 < took.mean() < 1.0  # SGBM has holes (occlusions) that the network keeps
    err = np.abs(fused - p["disp"])[p["nocc"] & took]
    assert np.median(err) < 0.5
    with pytest.raises(InputError, match="differ in size"):
        baselines.fuse_sgbm(network[:-1], *views, 40.0)


def test_sgbm_range_beyond_the_width_is_capped_below_it():
    """A search range wider than the image (OpenCV fails on it) is capped below the width."""
    pytest.importorskip("cv2")
    from cststereo.baselines import sgbm_disparity

    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (40, 70, 3), dtype=np.uint8)
    right = np.roll(left, -5, axis=1)
    d = sgbm_disparity(left, right, max_disp=500)
    assert d.shape == (40, 70) and np.median(d[:, 20:60]) == pytest.approx(5, abs=0.5)
    with pytest.raises(Exception, match="wider than 16 px"):
        sgbm_disparity(left[:, :16], right[:, :16], max_disp=8)
