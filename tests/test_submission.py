"""Benchmark submission writers and checker (issue 13 item 3) on fake test splits in the real formats."""
import re

import numpy as np
import pytest

from cststereo import io
from cststereo.cli import main
from cststereo.data.registry import build_dataset
from cststereo.engine.evaluate import predict
from cststereo.engine.submission import check_submission, expected_pairs
from cststereo.models import load_checkpoint

H, W = 40, 64


def _image(seed, h=H, w=W):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, size=(h, w, 3)).astype(np.uint8)


def _calib(path, h=H, w=W):
    path.write_text(f"cam0=[50 0 {w / 2}; 0 50 {h / 2}; 0 0 1]\ncam1=[50 0 {w / 2}; 0 50 {h / 2}; 0 0 1]\n"
                    f"doffs=0\nbaseline=100\nwidth={w}\nheight={h}\nndisp=32\nvmin=1\nvmax=30\n")


@pytest.fixture(scope="module")
def trees(tmp_path_factory):
    """Test splits as the benchmarks ship them: KITTI 2015/2012 testing (with the _11 frames the
    readers skip), MiddEval3 testH with calib.txt, ETH3D two_view_test."""
    root = tmp_path_factory.mktemp("bench")
    for year, (lft, rgt) in (("2015", ("image_2", "image_3")), ("2012", ("colored_0", "colored_1"))):
        for i in range(2):
            for side, folder in ((0, lft), (1, rgt)):
                d = root / f"kitti{year}" / "testing" / folder
                d.mkdir(parents=True, exist_ok=True)
                for frame in ("10", "11"):
                    io.write_image(d / f"{i:06d}_{frame}.png", _image(10 * i + side))
    for scene in ("Australia", "Crusade"):
        d = root / "MiddEval3" / "testH" / scene
        d.mkdir(parents=True)
        io.write_image(d / "im0.png", _image(1))
        io.write_image(d / "im1.png", _image(2))
        _calib(d / "calib.txt")
    for scene in ("lakeside_1l", "tunnel_2s"):
        d = root / "eth3d" / "two_view_test" / scene
        d.mkdir(parents=True)
        io.write_image(d / "im0.png", _image(3, 32, 48))
        io.write_image(d / "im1.png", _image(4, 32, 48))
        _calib(d / "calib.txt", 32, 48)
    return root


def _submit(bench, root, out, *extra):
    return main(["evaluate", "-c", "raft_stereo_tiny-synth", "--submit", bench, "--root", str(root), "--out", str(out),
                 "--iters", "2", "--no-progress", "--threads", "1", *extra])


@pytest.mark.parametrize("year", ["2015", "2012"])
def test_kitti_submission_layout_and_values(trees, year, capsys):
    out = trees / f"sub_kitti{year}"
    assert _submit(f"kitti{year}", trees / f"kitti{year}", out) == 0
    printed = capsys.readouterr().out
    assert f"kitti{year}: 2 pairs of split testing" in printed and "2 pairs: OK" in printed
    assert sorted(p.name for p in (out / "disp_0").iterdir()) == ["000000_10.png", "000001_10.png"]
    model = load_checkpoint("raft_stereo_tiny-synth")
    ds = build_dataset(f"kitti{year}", root=trees / f"kitti{year}", split="testing", labels=False)
    for sample in ds:
        from PIL import Image

        with Image.open(out / "disp_0" / f"{sample.name}.png") as img:
            assert img.mode.startswith("I") and img.size == (W, H)
            raw = np.asarray(img)
        ref = predict(model, sample.left[None], sample.right[None], iters=2).disp[0, 0].numpy()
        want = np.clip(np.round(np.maximum(ref, 0) * 256), 0, 65535)
        np.testing.assert_array_equal(raw, want)  # uint16, d * 256, what predict gives


def test_middlebury_and_eth3d_submissions_with_timings(trees, capsys):
    out = trees / "sub_mb"
    assert _submit("middlebury", trees / "MiddEval3", out, "--data", "resolution=H", "--name", "MyNet") == 0
    assert "2 pairs: OK" in capsys.readouterr().out
    model = load_checkpoint("raft_stereo_tiny-synth")

    def want(sample):  # what predict gives, negatives clipped to 0
        return np.maximum(predict(model, sample.left[None], sample.right[None], iters=2).disp[0, 0].numpy(), 0)

    mb = build_dataset("middlebury2014", root=trees / "MiddEval3", split="test", resolution="H", labels=False)
    assert sorted(s.name for s in mb) == ["Australia", "Crusade"]
    for sample in mb:
        d = out / "testH" / sample.name
        assert sorted(p.name for p in d.iterdir()) == ["disp0MyNet.pfm", "timeMyNet.txt"]
        np.testing.assert_allclose(io.read_pfm(d / "disp0MyNet.pfm"), want(sample), atol=1e-5)
        assert 0 < float((d / "timeMyNet.txt").read_text()) < 60
    out = trees / "sub_eth"
    assert _submit("eth3d", trees / "eth3d", out) == 0
    assert "2 pairs: OK" in capsys.readouterr().out
    names = sorted(p.name for p in (out / "low_res_two_view").iterdir())
    assert names == ["lakeside_1l.pfm", "lakeside_1l.txt", "tunnel_2s.pfm", "tunnel_2s.txt"]
    for scene in ("lakeside_1l", "tunnel_2s"):
        m = re.fullmatch(r"runtime (\S+)\n", (out / "low_res_two_view" / f"{scene}.txt").read_text())
        assert m and 0 < float(m.group(1)) < 60
    for sample in build_dataset("eth3d", root=trees / "eth3d", split="test", labels=False):
        d = io.read_pfm(out / "low_res_two_view" / f"{sample.name}.pfm")
        assert d.shape == (32, 48)
        np.testing.assert_allclose(d, want(sample), atol=1e-5)


def test_checker_finds_what_the_benchmarks_would_reject(trees, tmp_path, capsys):
    ds = build_dataset("kitti2015", root=trees / "kitti2015", split="testing", labels=False)
    expected = expected_pairs(ds, "kitti2015")
    assert expected == {"000000_10": (H, W), "000001_10": (H, W)}
    k = tmp_path / "k" / "disp_0"
    k.mkdir(parents=True)
    io.write_kitti_disparity(k / "000000_10.png", np.ones((H, W), np.float32))
    io.write_image(k / "000001_10.png", np.zeros((H, W), np.uint8))  # 8-bit
    io.write_kitti_disparity(k / "7.png", np.ones((H, W), np.float32))
    rep = check_submission(tmp_path / "k", "kitti2015", expected=expected)
    text = "\n".join(rep.problems)
    assert not rep.ok and "000001_10.png: must be a 16-bit" in text and "7.png: not named" in text
    io.write_kitti_disparity(k / "000001_10.png", np.ones((H, W - 1), np.float32))
    (k / "7.png").unlink()
    rep = check_submission(tmp_path / "k", "kitti2015", expected=expected)
    assert rep.problems == [f"000001_10: prediction is {H}x{W - 1} (HxW) but the image is {H}x{W}"]
    io.write_kitti_disparity(k / "000001_10.png", np.ones((H, W), np.float32))
    rep = check_submission(tmp_path / "k", "kitti2015", expected=expected)
    assert rep.ok and rep.pairs == 2
    assert check_submission(tmp_path / "k", "kitti2015").notes == ["2 pairs; the kitti2015 test set has 200"]
    # ETH3D: a missing and a malformed time file, a NaN, a pair too few
    e = tmp_path / "e" / "low_res_two_view"
    e.mkdir(parents=True)
    io.write_pfm(e / "lakeside_1l.pfm", np.full((32, 48), np.nan, np.float32))
    (e / "lakeside_1l.txt").write_text("0.5\n")  # no 'runtime'
    rep = check_submission(tmp_path / "e", "eth3d",
                           expected=expected_pairs(build_dataset("eth3d", root=trees / "eth3d", split="test",
                                                                 labels=False), "eth3d"))
    text = "\n".join(rep.problems)
    assert "NaN" in text and "'runtime <seconds>'" in text
    assert "1 pairs of the dataset have no prediction: tunnel_2s" in text
    # Middlebury: a scene without a time file; two method names need --name
    m = tmp_path / "m" / "testH" / "Australia"
    m.mkdir(parents=True)
    io.write_pfm(m / "disp0A.pfm", np.ones((H, W), np.float32))
    rep = check_submission(tmp_path / "m", "middlebury")
    assert rep.problems == ["testH/Australia/timeA.txt: missing"]
    io.write_pfm(m / "disp0B.pfm", np.ones((H, W), np.float32))
    assert "2 method names" in check_submission(tmp_path / "m", "middlebury").problems[0]
    # the CLI: no checkpoint needed, exit 1 and the problems listed
    assert main(["evaluate", "--check-submission", str(tmp_path / "m"), "--submit", "middlebury", "--name", "A"]) == 1
    assert "problem: testH/Australia/timeA.txt: missing" in capsys.readouterr().out
    (m / "timeA.txt").write_text("0.25\n")
    assert main(["evaluate", "--check-submission", str(tmp_path / "m"), "--submit", "middlebury", "--name", "A"]) == 0
    assert "1 pairs: OK" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["--submit", "kitti"], "choose one of kitti2015, kitti2012, middlebury, eth3d"),
    (["--submit", "kitti2015", "--dataset", "eth3d", "--out", "x", "--root", "."], "leave --dataset out"),
    (["--submit", "kitti2015", "--out", "x", "--root", ".", "--data", "scale=0.5"], "use --scale S"),
    (["--submit", "middlebury", "--out", "x", "--root", ".", "--name", "a b"], "--name 'a b'"),
    (["--submit", "kitti2015", "--out", "x"], "needs --root"),
    (["--check-submission", "x"], "needs --submit"),
    (["--dataset", "motorcycle"], "needs --checkpoint/-c"),
])
def test_submission_option_errors(argv, message, capsys):
    extra = ["-c", "raft_stereo_tiny-synth"] if "--dataset" not in argv or "--submit" in argv else []
    assert main(["evaluate", *extra, *argv]) == 1
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
