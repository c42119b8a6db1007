"""predict's outputs explain themselves: a colour bar with units and range, one colour range per
run (--vmax), confidence PNGs that say what white means, negative disparities written as 0."""
from pathlib import Path

import numpy as np
import pytest

from cststereo import io
from cststereo.cli import main
from cststereo.data.synthetic import write_dataset

H, W = 48, 80


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    root = tmp_path_factory.mktemp("outputs")
    write_dataset(root / "pairs", "source", n=2, size=(H, W), seed=3, progress=False)
    return root


def _predict(root, out, *extra):
    return main(["predict", "-c", "raft_stereo_tiny-synth", "--left", str(root / "pairs" / "left"),
                 "--right", str(root / "pairs" / "right"), "--out", str(out), "--iters", "3",
                 "--no-progress", "--threads", "1", *extra])


def _png(path):
    return io.read_image(path)  # H,W,3 uint8


def test_colour_png_has_a_bar_and_one_range_per_run(pairs, capsys):
    out = pairs / "pred"
    assert _predict(pairs, out) == 0
    printed = capsys.readouterr().out
    names = sorted(p.stem for p in out.glob("*.pfm"))
    assert names == ["000000", "000001"]
    disps = {n: io.read_pfm(out / f"{n}.pfm") for n in names}
    run_max = max(float(d.max()) for d in disps.values())
    assert f"colour PNGs: disparity 0..{run_max:.1f} px" in printed
    for n, d in disps.items():
        assert d.min() >= 0  # negatives are written as 0
        img = _png(out / f"{n}.png")
        # the map at the top left, a bar below it, padded to a width the text fits in
        assert img.shape == (H + io.COLOUR_BAR_HEIGHT, max(W, io.COLOUR_BAR_MIN_WIDTH), 3)
        # the map's colours use the run's range, not the image's own
        np.testing.assert_array_equal(img[:H, :W], io.colorize_disparity(d, 0.0, run_max))
        # the bar runs from the lowest colour on the left to the highest on the right
        row = img[H + 4 + 5]
        assert tuple(row[8]) == tuple(io.colorize_disparity(np.zeros((1, 1)), 0, 1)[0, 0])
        assert tuple(row[img.shape[1] - 9]) == tuple(io.colorize_disparity(np.ones((1, 1)), 0, 1)[0, 0])
        # text (range and "disparity [px]") below the bar: dark pixels in the label rows
        assert (img[H + 16:, :, :].max(axis=2) < 100).sum() > 50
    # equal disparities get equal colours across the two images of the folder
    lo_img = min(disps, key=lambda n: disps[n].max())
    assert disps[lo_img].max() < run_max  # so per-image ranges would have differed
    brightest = tuple(io.colorize_disparity(np.ones((1, 1)), 0, 1)[0, 0])
    top = _png(out / f"{lo_img}.png")[:H, :W].reshape(-1, 3)
    assert brightest not in {tuple(c) for c in top}


def test_fixed_vmax_gives_identical_colours_across_images(pairs, capsys):
    out = pairs / "pred_vmax"
    assert _predict(pairs, out, "--vmax", "5") == 0
    assert "colour PNGs: disparity 0..5.0 px (--vmax)" in capsys.readouterr().out
    for n in ("000000", "000001"):
        d = io.read_pfm(out / f"{n}.pfm")
        np.testing.assert_array_equal(_png(out / f"{n}.png")[:H, :W], io.colorize_disparity(d, 0.0, 5.0))
    # a pixel of disparity v has the same colour in both images
    a, b = (io.read_pfm(out / f"{n}.pfm") for n in ("000000", "000001"))
    ia, ib = (_png(out / f"{n}.png")[:H, :W] for n in ("000000", "000001"))
    ka = np.round(a * 255 / 5).astype(int)
    kb = np.round(b * 255 / 5).astype(int)
    common = np.intersect1d(ka[a < 5], kb[b < 5])
    assert common.size > 3
    for k in common[:10]:
        ca = ia[ka == k][0]
        cb = ib[kb == k][0]
        np.testing.assert_array_equal(ca, cb)


def test_confidence_pngs_say_what_white_means(pairs):
    out = pairs / "pred_conf"
    root = pairs / "pairs"
    assert main(["predict", "-c", "raft_stereo_tiny-synth", "--left", str(root / "left" / "000000.png"),
                 "--right", str(root / "right" / "000000.png"), "--out", str(out), "--iters", "3",
                 "--confidence", "--threads", "1"]) == 0
    for key in ("w_rc", "w_ic", "w_soft"):
        w = io.read_pfm(out / f"000000_{key}.pfm")
        img = _png(out / f"000000_{key}.png")
        assert img.shape == (H + io.COLOUR_BAR_HEIGHT, max(W, io.COLOUR_BAR_MIN_WIDTH), 3)
        # grey: white = 1 (trusted), black = 0
        np.testing.assert_array_equal(img[:H, :W, 0], np.round(np.clip(w, 0, 1) * 255).astype(np.uint8))
        row = img[H + 4 + 5]
        assert tuple(row[8]) == (0, 0, 0) and tuple(row[img.shape[1] - 9]) == (255, 255, 255)
        assert (img[H + 16:].max(axis=2) < 100).sum() > 50  # the "0 rejected / 1 trusted" text


def test_help_documents_the_negative_rule_and_the_colour_range(capsys):
    with pytest.raises(SystemExit):
        main(["predict", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "Negative disparities" in text and "are written as 0 in the PFM, PNG and KITTI outputs" in text
    assert "not per image" in text and "HxW" in text


def test_compile_option_predicts_through_the_compiled_model(pairs, capsys, monkeypatch):
    """--compile hands the model to torch.compile (one graph per size) and predicts through what it
    returns; the real compile (minutes on a CPU) is measured in benchmarks/raft_speed.py and
    docs/speed.md, so here torch.compile is a stand-in that records its use."""
    import torch

    calls, kwargs = [], {}

    class Compiled(torch.nn.Module):  # like torch.compile's wrapper: a module, attributes passed on
        def __init__(self, model):
            super().__init__()
            self.inner = model

        def forward(self, *args, **kw):
            calls.append(tuple(args[0].shape))
            return self.inner(*args, **kw)

        def __getattr__(self, name):
            try:
                return super().__getattr__(name)
            except AttributeError:
                return getattr(self.inner, name)

    def fake_compile(model, **kw):
        kwargs.update(kw)
        return Compiled(model)

    assert _predict(pairs, pairs / "eager") == 0
    monkeypatch.setattr(torch, "compile", fake_compile)
    assert _predict(pairs, pairs / "compiled", "--compile") == 0
    assert kwargs == {"dynamic": False} and len(calls) == 2  # one forward per pair, all compiled
    assert "--compile: the first pair" in capsys.readouterr().err
    for n in ("000000", "000001"):
        np.testing.assert_array_equal(io.read_pfm(pairs / "compiled" / f"{n}.pfm"),
                                      io.read_pfm(pairs / "eager" / f"{n}.pfm"))


@pytest.mark.skipif(not __import__("cststereo.baselines").baselines.have_opencv(),
                    reason="opencv-python-headless is not installed")
def test_fuse_sgbm_writes_sgbm_where_it_checks_and_the_network_elsewhere(pairs, capsys):
    """--fuse-sgbm: the written disparity is the plain prediction with SGBM's left-right-checked
    disparity put in where it has one, SGBM searched from the prediction (computed here from the
    plain run's output and the views, independently of the command)."""
    import torch

    from cststereo.baselines import fuse_sgbm
    from cststereo.selftrain.anchors import anchor_range

    assert _predict(pairs, pairs / "plain") == 0
    capsys.readouterr()
    assert _predict(pairs, pairs / "fused", "--fuse-sgbm") == 0
    printed = capsys.readouterr().out
    for name in ("000000", "000001"):
        plain = io.read_pfm(pairs / "plain" / f"{name}.pfm")
        views = [torch.from_numpy(io.read_image(pairs / "pairs" / v / f"{name}.png", dtype="float32")).permute(2, 0, 1)
                 for v in ("left", "right")]
        expect, took = fuse_sgbm(plain, *views, anchor_range(torch.from_numpy(plain)[None]))
        got = io.read_pfm(pairs / "fused" / f"{name}.pfm")
        assert 0.2 < took.mean() < 1.0 and not np.allclose(got, plain)
        np.testing.assert_allclose(got, expect, atol=1e-4)
        assert f"SGBM's disparity in {100 * took.mean():.0f} % (--fuse-sgbm)" in printed


def test_fuse_sgbm_without_opencv_is_a_clear_error_before_any_output(pairs, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "cv2", None)  # as if OpenCV were not installed
    assert _predict(pairs, pairs / "no_cv", "--fuse-sgbm") != 0
    assert "--fuse-sgbm needs OpenCV: pip install opencv-python-headless" in capsys.readouterr().err
    assert not (pairs / "no_cv").exists()


@pytest.mark.skipif(not __import__("cststereo.baselines").baselines.have_opencv(),
                    reason="opencv-python-headless is not installed")
def test_predict_with_sgbm_writes_the_outputs_of_a_network(tmp_path, capsys):
    """``-c sgbm``: OpenCV SGBM's disparity (holes filled) in the same files as a network's, equal
    to cv2's own output on the images; --confidence writes where its left-right check passed;
    options meant for a network are refused."""
    import cv2

    from cststereo.baselines import fill_holes

    real = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
    lpath, rpath = real / "left" / "mb2001_tsukuba.png", real / "right" / "mb2001_tsukuba.png"
    out = tmp_path / "sgbm"
    assert main(["predict", "-c", "sgbm", "--left", str(lpath), "--right", str(rpath), "--out", str(out),
                 "--max-disp", "30", "--confidence", "--kitti", "--no-progress"]) == 0
    assert "SGBM searched up to 30 px" in capsys.readouterr().out
    got = io.read_pfm(out / "mb2001_tsukuba.pfm")
    # an independent run of OpenCV on the files: numDisparities 30 * 1.1 -> 48, block 5
    left, right = (io.read_image(p) for p in (lpath, rpath))
    m = cv2.StereoSGBM_create(minDisparity=0, numDisparities=48, blockSize=5, P1=8 * 3 * 25, P2=32 * 3 * 25,
                              disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                              mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    raw = m.compute(np.ascontiguousarray(left[..., ::-1]), np.ascontiguousarray(right[..., ::-1])) / 16.0
    np.testing.assert_array_equal(got, fill_holes(raw.astype(np.float32)))
    checked = io.read_pfm(out / "mb2001_tsukuba_checked.pfm")
    np.testing.assert_array_equal(checked, (raw > 0).astype(np.float32))
    assert 0.5 < checked.mean() < 1 and (out / "mb2001_tsukuba.png").exists()
    assert (out / "mb2001_tsukuba_kitti.png").exists() and (out / "mb2001_tsukuba_checked.png").exists()
    # at --scale 0.5 the disparity comes back at the input size in input pixels
    assert main(["predict", "-c", "sgbm", "--left", str(lpath), "--right", str(rpath), "--out",
                 str(tmp_path / "half"), "--max-disp", "30", "--scale", "0.5", "--no-progress"]) == 0
    half = io.read_pfm(tmp_path / "half" / "mb2001_tsukuba.pfm")
    assert half.shape == got.shape and abs(np.median(half) - np.median(got)) < 0.15 * np.median(got)
    for extra, msg in ((["--fuse-sgbm"], "--fuse-sgbm is for a network"), (["--iters", "3"], "--iters is for a network")):
        assert main(["predict", "-c", "sgbm", "--left", str(lpath), "--right", str(rpath), "--out",
                     str(tmp_path / "x"), *extra]) == 1
        assert msg in capsys.readouterr().err
    assert main(["predict", "-c", "raft_stereo_tiny-synth", "--left", str(lpath), "--right", str(rpath), "--out",
                 str(tmp_path / "y"), "--max-disp", "30"]) == 1
    assert "--max-disp is SGBM's search range" in capsys.readouterr().err
