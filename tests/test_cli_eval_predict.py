"""evaluate / predict commands end to end on data the test writes (tiny untrained model)."""
import json

import numpy as np
import pytest
import torch

from cststereo import io
from cststereo.cli import main
from cststereo.data.synthetic import write_dataset
from cststereo.models import create_model, load_checkpoint, save_checkpoint


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    torch.manual_seed(0)
    ckpt = root / "tiny.safetensors"
    save_checkpoint(ckpt, create_model("raft_stereo_tiny"))
    write_dataset(root / "pairs", "source", n=2, size=(48, 80), seed=0, progress=False)
    return root, ckpt


def test_evaluate_folder_writes_consistent_json(setup, capsys):
    root, ckpt = setup
    out = root / "eval"
    rc = main(["evaluate", "-c", str(ckpt), "--dataset", "folder", "--root", str(root / "pairs"), "--iters", "3",
               "--out", str(out), "--save-predictions", "--no-progress"])
    assert rc == 0
    res = json.loads((out / "metrics.json").read_text())
    assert res["benchmark"] == "plain" and len(res["per_image"]) == 2
    assert set(res["tables"]) == {"all", "noc"}
    # recompute the per-image EPE from the written prediction and the GT files
    from cststereo.metrics import disparity_metrics

    for row in res["per_image"]:
        pred = io.read_pfm(out / "predictions" / f"{row['name']}.pfm")
        gt, valid = io.read_disparity(root / "pairs" / "disp" / f"{row['name']}.pfm")
        m = disparity_metrics(pred, gt, valid)
        assert m["epe"] == pytest.approx(row["all"]["epe"], rel=1e-6)
    mean = np.mean([r["all"]["epe"] for r in res["per_image"]])
    assert res["tables"]["all"]["epe"] == pytest.approx(mean)
    assert "epe" in capsys.readouterr().out


@pytest.mark.skipif(not __import__("cststereo.baselines").baselines.have_opencv(),
                    reason="opencv-python-headless is not installed")
def test_evaluate_fuse_sgbm_scores_the_hybrid(setup, capsys):
    """--fuse-sgbm scores the plain prediction with SGBM's checked disparity put in (recomputed
    here from the plain run's saved predictions and the views); SGBM is searched from the
    prediction, so it is the same hybrid as predict --fuse-sgbm."""
    from cststereo.baselines import fuse_sgbm
    from cststereo.selftrain.anchors import anchor_range
    from cststereo.metrics import disparity_metrics

    root, ckpt = setup
    res = {}
    for tag, extra in (("plain", []), ("fused", ["--fuse-sgbm"])):
        rc = main(["evaluate", "-c", str(ckpt), "--dataset", "folder", "--root", str(root / "pairs"), "--iters", "3",
                   "--out", str(root / f"eval_{tag}"), "--save-predictions", "--no-progress", *extra])
        assert rc == 0
        res[tag] = json.loads((root / f"eval_{tag}" / "metrics.json").read_text())
    assert "--fuse-sgbm: SGBM's left-right-checked disparity in" in capsys.readouterr().out
    shares = []
    for row in res["fused"]["per_image"]:
        name = row["name"]
        plain = io.read_pfm(root / "eval_plain" / "predictions" / f"{name}.pfm")
        views = [torch.from_numpy(io.read_image(root / "pairs" / v / f"{name}.png", dtype="float32")).permute(2, 0, 1)
                 for v in ("left", "right")]
        expect, took = fuse_sgbm(plain, *views, anchor_range(torch.from_numpy(plain)[None]))
        np.testing.assert_allclose(io.read_pfm(root / "eval_fused" / "predictions" / f"{name}.pfm"), expect, atol=1e-5)
        gt, valid = io.read_disparity(root / "pairs" / "disp" / f"{name}.pfm")
        assert disparity_metrics(expect, gt, valid)["epe"] == pytest.approx(row["all"]["epe"], rel=1e-5)
        assert row["sgbm_share"] == pytest.approx(took.mean())
        shares.append(took.mean())
    assert res["fused"]["sgbm_share"] == pytest.approx(np.mean(shares)) and 0.2 < np.mean(shares) < 1
    # the untrained network is far off; SGBM's matched pixels pull the hybrid's error down
    assert res["fused"]["tables"]["all"]["epe"] < 0.7 * res["plain"]["tables"]["all"]["epe"]


def test_predict_pair_writes_pfm_png_kitti_and_confidence(setup):
    root, ckpt = setup
    out = root / "pred"
    rc = main(["predict", "-c", str(ckpt), "--left", str(root / "pairs" / "left" / "000000.png"),
               "--right", str(root / "pairs" / "right" / "000000.png"), "--out", str(out), "--iters", "3",
               "--kitti", "--confidence"])
    assert rc == 0
    disp = io.read_pfm(out / "000000.pfm")
    assert disp.shape == (48, 80) and np.isfinite(disp).all()
    model = load_checkpoint(ckpt)
    left = torch.from_numpy(io.read_image(root / "pairs" / "left" / "000000.png", dtype="float32")).permute(2, 0, 1)
    right = torch.from_numpy(io.read_image(root / "pairs" / "right" / "000000.png", dtype="float32")).permute(2, 0, 1)
    with torch.no_grad():
        ref = model(left[None], right[None], iters=3).disp[0, 0].numpy()
    # negative disparities are written as 0 (the rule predict --help documents)
    np.testing.assert_allclose(disp, np.clip(ref, 0, None), atol=1e-5)
    kitti, valid = io.read_disparity(out / "000000_kitti.png")
    np.testing.assert_allclose(kitti[valid], np.clip(ref, 0, None)[valid], atol=1 / 256)
    for key in ("w_rc", "w_ic", "w_soft"):
        w = io.read_pfm(out / f"000000_{key}.pfm")
        assert w.shape == (48, 80) and w.min() >= 0 and w.max() <= 1
    np.testing.assert_allclose(io.read_pfm(out / "000000_w_soft.pfm"),
                               io.read_pfm(out / "000000_w_rc.pfm") * io.read_pfm(out / "000000_w_ic.pfm"), atol=1e-6)


def test_predict_folders_and_errors(setup, capsys):
    root, ckpt = setup
    rc = main(["predict", "-c", str(ckpt), "--left", str(root / "pairs" / "left"), "--right",
               str(root / "pairs" / "right"), "--out", str(root / "pred2"), "--iters", "2", "--no-progress"])
    assert rc == 0 and len(list((root / "pred2").glob("*.pfm"))) == 2
    # left/right size mismatch: one line, no traceback
    small = root / "small.png"
    io.write_image(small, np.zeros((40, 80, 3), np.uint8))
    rc = main(["predict", "-c", str(ckpt), "--left", str(root / "pairs" / "left" / "000000.png"),
               "--right", str(small), "--out", str(root / "pred3")])
    err = capsys.readouterr().err
    assert rc == 1 and "sizes differ: 48x80 vs 40x80" in err and "Traceback" not in err
    rc = main(["predict", "-c", str(root / "missing.safetensors"), "--left", str(small), "--right", str(small),
               "--out", str(root / "pred4")])
    assert rc == 1 and "missing.safetensors" in capsys.readouterr().err
    bad = root / "corrupt.safetensors"
    bad.write_bytes(b"\x00" * 100)
    rc = main(["evaluate", "-c", str(bad), "--dataset", "folder", "--root", str(root / "pairs")])
    assert rc == 1 and "corrupt.safetensors" in capsys.readouterr().err


def test_unknown_dataset_and_model_list_the_known_ones(setup, capsys):
    root, ckpt = setup
    assert main(["evaluate", "-c", str(ckpt), "--dataset", "kitty"]) == 1
    assert "kitti2015" in capsys.readouterr().err
    assert main(["evaluate", "-c", str(ckpt), "--model", "raft_stereo_huge", "--dataset", "folder",
                 "--root", str(root / "pairs")]) == 1
    assert "raft_stereo_tiny" in capsys.readouterr().err


def test_help_lists_every_registered_dataset_and_every_command_has_help(capsys):
    from cststereo.cli import COMMANDS, build_parser
    from cststereo.commands.evaluate import DATASET_NAMES
    from cststereo.data.registry import list_datasets

    assert tuple(sorted(list_datasets())) == DATASET_NAMES
    parser = build_parser()
    for name in COMMANDS:
        with pytest.raises(SystemExit) as e:
            parser.parse_args([name, "--help"])
        assert e.value.code == 0
        assert "Example" in capsys.readouterr().out, name
