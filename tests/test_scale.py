"""The shared --scale option: predict/evaluate at a scale, outputs at the input size in input
pixels; a self-trained checkpoint's train_scale as predict's default; the trained-range warning."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from cststereo import io
from cststereo.cli import main
from cststereo.engine.evaluate import predict
from cststereo.models import create_model, load_checkpoint, read_checkpoint_metadata, save_checkpoint
from cststereo.models.checkpoint import train_scale, trained_disp_range

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
PAIR = "mb2001_tsukuba"  # 288x384 (HxW): even sides, so half size is exactly 144x192
ITERS = "4"


def _read(path):
    return torch.from_numpy(io.read_image(path, dtype="float32")).permute(2, 0, 1)


def test_the_real_pair_is_there():
    assert (REAL / "left" / f"{PAIR}.png").is_file(), f"{REAL} must hold left/{PAIR}.png (the shared real pairs)"


def test_predict_scale_keeps_input_size_and_input_pixels():
    torch.manual_seed(0)
    model = create_model("raft_stereo_tiny").eval()
    left, right = torch.rand(1, 3, 64, 96) * 255, torch.rand(1, 3, 64, 96) * 255
    out = predict(model, left, right, iters=2, scale=0.5)
    assert out.disp.shape == (1, 1, 64, 96) and out.aux["disp_work"].shape == (1, 1, 32, 48)
    assert out.aux["work_scale"] == 0.5 and len(out.disp_iters) == 2
    # independently: the network on the half-size pair, brought back by hand
    lh = F.interpolate(left, size=(32, 48), mode="bilinear", antialias=True, align_corners=False)
    rh = F.interpolate(right, size=(32, 48), mode="bilinear", antialias=True, align_corners=False)
    with torch.no_grad():
        half = model(lh, rh, iters=2).disp
    torch.testing.assert_close(out.aux["disp_work"], half)
    up = F.interpolate(half, size=(64, 96), mode="bilinear", align_corners=False) * 2.0
    torch.testing.assert_close(out.disp, up)
    same = predict(model, left, right, iters=2, scale=1.0)
    assert "disp_work" not in same.aux and same.disp.shape == (1, 1, 64, 96)


def test_cli_scale_round_trip_on_a_real_pair(tmp_path, capsys):
    lpath, rpath = REAL / "left" / f"{PAIR}.png", REAL / "right" / f"{PAIR}.png"
    rc = main(["predict", "-c", "raft_stereo_tiny-synth", "--left", str(lpath), "--right", str(rpath),
               "--out", str(tmp_path), "--scale", "0.5", "--iters", ITERS, "--threads", "1"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "288x384 (HxW), network at 144x192 (HxW) (--scale 0.5)" in printed
    disp = io.read_pfm(tmp_path / f"{PAIR}.pfm")
    assert disp.shape == (288, 384)  # the input size
    # independent computation: the half-size pair as the dataset reader makes it (PIL images ->
    # rescale_sample), the model on it directly, without predict()
    from cststereo.data.registry import build_dataset

    ds = build_dataset("folder", root=str(REAL), scale=0.5)
    sample = next(ds[i] for i in range(len(ds)) if ds[i].name == PAIR)
    assert sample.left.shape[-2:] == (144, 192)
    model = load_checkpoint("raft_stereo_tiny-synth")
    with torch.no_grad():
        half = model(sample.left[None], sample.right[None], iters=int(ITERS)).disp[0, 0].numpy()
    half = np.clip(half, 0, None)  # predict writes negative disparities as 0
    # the full-size output averaged over 2x2 blocks is twice the half-size prediction
    blocks = disp.reshape(144, 2, 192, 2).mean(axis=(1, 3))
    ratio = np.median(blocks[half > 1] / half[half > 1])
    assert ratio == pytest.approx(2.0, abs=0.02)
    assert np.mean(np.abs(blocks - 2 * half)) < 0.1 * np.mean(2 * half)
    # and not what the model gives at the stored size (the option really changed something)
    rc = main(["predict", "-c", "raft_stereo_tiny-synth", "--left", str(lpath), "--right", str(rpath),
               "--out", str(tmp_path / "full"), "--iters", ITERS, "--threads", "1"])
    assert rc == 0
    assert np.mean(np.abs(io.read_pfm(tmp_path / "full" / f"{PAIR}.pfm") - disp)) > 0.5


def _selftrained_checkpoint(path, *, scale, init="raft_stereo_tiny-synth", extra=None, grouped=False):
    """A checkpoint whose metadata says it was self-trained on a folder at ``scale`` (a list:
    one dataset per scale), in the flat config layout of earlier versions or ``grouped``."""
    torch.manual_seed(0)
    specs = [{"name": "folder", "kwargs": {"root": "somewhere", "scale": s}, "weight": 1.0}
             for s in (scale if isinstance(scale, list) else [scale])]
    cfg = {"init": init, "data": {"datasets": specs}} if grouped else {"init": init, "datasets": specs}
    meta = {"selftrain_config": cfg, **(extra or {})}
    save_checkpoint(path, load_checkpoint("raft_stereo_tiny-synth"), step=3, extra=meta)
    return path


def test_train_scale_and_range_from_metadata(tmp_path):
    shipped = read_checkpoint_metadata("raft_stereo_tiny-synth")
    assert train_scale(shipped) is None  # supervised on synthetic data: no image scale
    lo, hi, what = trained_disp_range(shipped)
    # synthetic 'source_wide' (1..85 px at 256 px wide) and 'source' (1..40 px), widened by the
    # +-0.2 log2 rescaling of the augmentation
    assert lo == pytest.approx(2 ** -0.2) and hi == pytest.approx(85 * 2 ** 0.2)
    assert "source_wide" in what and "'source'" in what
    ck = _selftrained_checkpoint(tmp_path / "st.safetensors", scale=0.5)
    meta = read_checkpoint_metadata(ck)
    assert train_scale(meta) == 0.5
    assert trained_disp_range(meta)[:2] == (lo, hi)  # from the pretraining of its --init
    assert train_scale({"extra": {"train_scale": 0.25}}) == 0.25
    assert trained_disp_range({"extra": {}}) is None


def test_predict_uses_the_checkpoint_train_scale_and_says_so(tmp_path, capsys):
    ck = _selftrained_checkpoint(tmp_path / "st.safetensors", scale=0.5)
    lpath, rpath = REAL / "left" / f"{PAIR}.png", REAL / "right" / f"{PAIR}.png"
    args = ["predict", "-c", str(ck), "--left", str(lpath), "--right", str(rpath), "--iters", "2", "--threads", "1"]
    assert main(args + ["--out", str(tmp_path / "default")]) == 0
    out = capsys.readouterr().out
    assert "using --scale 0.5" in out and "the scale it was self-trained at (train_scale" in out
    assert main(args + ["--out", str(tmp_path / "explicit"), "--scale", "0.5"]) == 0
    assert "using --scale" not in capsys.readouterr().out
    np.testing.assert_array_equal(io.read_pfm(tmp_path / "default" / f"{PAIR}.pfm"),
                                  io.read_pfm(tmp_path / "explicit" / f"{PAIR}.pfm"))


def test_a_checkpoint_self_trained_at_several_scales_predicts_at_the_largest_by_default(tmp_path, capsys):
    """predict without --scale runs a checkpoint self-trained at 1 and 1.5 at 1.5 (the recorded
    predict_scale, or the largest of its scales when an older checkpoint did not record it) and
    says so; evaluate does the same relative to --data scale; export records it in the file."""
    from cststereo.models.checkpoint import predict_scale

    lpath, rpath = REAL / "left" / f"{PAIR}.png", REAL / "right" / f"{PAIR}.png"
    old = _selftrained_checkpoint(tmp_path / "old.safetensors", scale=[1.0, 1.5])
    new = _selftrained_checkpoint(tmp_path / "new.safetensors", scale=[1.0, 1.5], grouped=True,
                                  extra={"predict_scale": 1.5})
    assert predict_scale(read_checkpoint_metadata(old))[0] == 1.5
    assert predict_scale(read_checkpoint_metadata(new)) == (1.5, "the prediction scale recorded in its metadata")
    assert predict_scale(read_checkpoint_metadata("raft_stereo_tiny-synth")) is None
    args = ["predict", "--left", str(lpath), "--right", str(rpath), "--iters", "2", "--threads", "1"]
    for ck in (old, new):
        assert main(args + ["-c", str(ck), "--out", str(tmp_path / ck.stem)]) == 0
        assert "using --scale 1.5" in capsys.readouterr().out
    assert main(args + ["-c", str(new), "--out", str(tmp_path / "explicit"), "--scale", "1.5"]) == 0
    at1 = tmp_path / "at1"
    assert main(args + ["-c", str(new), "--out", str(at1), "--scale", "1"]) == 0
    got = io.read_pfm(tmp_path / "new" / f"{PAIR}.pfm")
    np.testing.assert_allclose(got, io.read_pfm(tmp_path / "explicit" / f"{PAIR}.pfm"), atol=1e-4, rtol=0)
    assert np.abs(got - io.read_pfm(at1 / f"{PAIR}.pfm")).mean() > 0.05  # the scale reached the model
    # evaluate: at --data scale=0.5 the files' 1.5 is 3x these images
    from cststereo.data.synthetic import write_dataset

    write_dataset(tmp_path / "pairs", "source", n=1, size=(64, 128), seed=0, progress=False)
    capsys.readouterr()
    assert main(["evaluate", "-c", str(new), "--dataset", "folder", "--root", str(tmp_path / "pairs"), "--data",
                 "scale=0.5", "--iters", "2", "--out", str(tmp_path / "ev"), "--no-progress", "--threads", "1"]) == 0
    assert "using --scale 3 for" in capsys.readouterr().out
    assert json.loads((tmp_path / "ev" / "metrics.json").read_text())["scale"] == 3.0
    pytest.importorskip("onnx")
    from cststereo.engine.export import read_metadata

    assert main(["export", "-c", str(new), "--format", "torchscript", "--size", "64x96", "--out",
                 str(tmp_path / "m.pt"), "--iters", "2", "--no-verify"]) == 0
    out = capsys.readouterr().out
    assert read_metadata(tmp_path / "m.pt")["predict_scale"] == 1.5 and "meant to predict at scale 1.5" in out


def test_warning_names_the_share_beyond_the_trained_range(tmp_path, capsys):
    lpath, rpath = REAL / "left" / f"{PAIR}.png", REAL / "right" / f"{PAIR}.png"
    # a checkpoint that says it was trained on 0..3 px: most of tsukuba lies beyond at scale 1
    ck = tmp_path / "narrow.safetensors"
    save_checkpoint(ck, load_checkpoint("raft_stereo_tiny-synth"), extra={"trained_disp_range": [0.0, 3.0]})
    assert main(["predict", "-c", str(ck), "--left", str(lpath), "--right", str(rpath), "--iters", "2",
                 "--out", str(tmp_path / "p"), "--threads", "1"]) == 0
    err = capsys.readouterr().err
    disp = io.read_pfm(tmp_path / "p" / f"{PAIR}.pfm")
    share = 100 * np.mean(disp > 3.0)  # at scale 1 the working scale is the input's
    assert share > 5 and f"{share:.1f} % of the predicted pixels have a disparity above 3.0 px" in err
    assert "smaller --scale" in err
    # a checkpoint whose range is unknown: no warning
    plain = tmp_path / "plain.safetensors"
    save_checkpoint(plain, create_model("raft_stereo_tiny"))
    assert main(["predict", "-c", str(plain), "--left", str(lpath), "--right", str(rpath), "--iters", "2",
                 "--out", str(tmp_path / "q"), "--threads", "1"]) == 0
    assert "warning" not in capsys.readouterr().err


def test_evaluate_scale_scores_at_the_dataset_size(tmp_path, capsys):
    from cststereo.data.synthetic import write_dataset

    write_dataset(tmp_path / "pairs", "source", n=1, size=(64, 128), seed=0, progress=False)
    out = tmp_path / "ev"
    assert main(["evaluate", "-c", "raft_stereo_tiny-synth", "--dataset", "folder", "--root", str(tmp_path / "pairs"),
                 "--scale", "0.5", "--iters", "2", "--out", str(out), "--save-predictions", "--no-progress",
                 "--threads", "1"]) == 0
    assert "--scale 0.5" in capsys.readouterr().out
    res = json.loads((out / "metrics.json").read_text())
    assert res["scale"] == 0.5 and res["beyond_range"]["of"] == 32 * 64
    pred = io.read_pfm(out / "predictions" / "000000.pfm")
    assert pred.shape == (64, 128)
    from cststereo.metrics import disparity_metrics

    gt, valid = io.read_disparity(tmp_path / "pairs" / "disp" / "000000.pfm")
    assert disparity_metrics(pred, gt, valid)["epe"] == pytest.approx(res["per_image"][0]["all"]["epe"], rel=1e-6)


def test_selftrain_scale_is_recorded_and_bad_values_are_refused(tmp_path, capsys):
    root = tmp_path / "unlab"
    for side in ("left", "right"):
        (root / side).mkdir(parents=True)
        for name in ("a", "b"):
            img = np.asarray(io.read_image(REAL / side / f"{PAIR}.png"))
            io.write_image(root / side / f"{name}.png", img)
    out = tmp_path / "run"
    rc = main(["selftrain", "--init", "raft_stereo_tiny-synth", "--unlabelled", "folder", "--root", str(root),
               "--data", "labels=false", "--scale", "0.25", "--out", str(out), "--no-progress", "--threads", "1",
               "--set", "steps=1", "--set", "batch_size=1", "--set", "crop=[48,64]", "--set", "train_iters=2",
               "--set", "filters.iters=2", "--set", "ema_every=1", "--set", "select=last", "--set", "save_every=1"])
    assert rc == 0, capsys.readouterr().err
    assert train_scale(read_checkpoint_metadata(out / "student.safetensors")) == 0.25
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["predict", "--scale", "0", "-c", "x", "--left", "l", "--right", "r", "--out", "o"])
    assert "--scale: must be a number > 0" in capsys.readouterr().err
    assert main(["selftrain", "--preset", "tiny-target", "--scale", "0.5", "--out", str(tmp_path / "r2"),
                 "--print-config"]) == 1
    assert "none of the unlabelled datasets (synthetic) has a scale option" in capsys.readouterr().err


def test_selftrain_several_scales_make_one_dataset_each(tmp_path, capsys):
    def resolved(*extra):
        assert main(["selftrain", *extra, "--out", str(tmp_path / "r"), "--print-config"]) == 0
        return json.loads(capsys.readouterr().out)

    cfg = resolved("--init", "x.safetensors", "--unlabelled", "folder", "--root", "pairs", "--data", "split=train",
                   "--scale", "0.5", "1")
    assert [(d["name"], d["kwargs"], d["weight"]) for d in cfg["data"]["datasets"]] == [
        ("folder", {"split": "train", "root": "pairs", "scale": 0.5}, 1.0),
        ("folder", {"split": "train", "root": "pairs", "scale": 1.0}, 1.0)]
    # a config's datasets: one copy per scale, the dataset's weight shared (relative weights kept)
    conf = tmp_path / "c.json"
    conf.write_text(json.dumps({"init": "x.safetensors", "datasets": [
        {"name": "folder", "kwargs": {"root": "a"}, "weight": 2.0},
        {"name": "synthetic", "kwargs": {"preset": "target_weak", "n": 2}, "weight": 1.0}]}))
    cfg = resolved("--config", str(conf), "--scale", "0.5", "0.25")
    assert [(d["name"], d["kwargs"].get("scale"), d["weight"]) for d in cfg["data"]["datasets"]] == [
        ("folder", 0.5, 1.0), ("folder", 0.25, 1.0), ("synthetic", None, 1.0)]
    # the same scale twice, or --data scale= that says otherwise, is refused
    for extra in (["--scale", "0.5", "0.5"], ["--scale", "0.5", "1", "--data", "scale=0.5"]):
        assert main(["selftrain", "--init", "x", "--unlabelled", "folder", "--root", "p", *extra,
                     "--out", str(tmp_path / "r"), "--print-config"]) == 1
    err = capsys.readouterr().err
    assert "a scale is given twice" in err and "disagree" in err


def test_real_preset_is_the_measured_recipe_and_needs_images(tmp_path, capsys):
    assert main(["selftrain", "--preset", "real", "--out", str(tmp_path / "r"), "--print-config"]) == 1
    assert "names no images to self-train on: give --unlabelled" in capsys.readouterr().err
    assert main(["selftrain", "--preset", "real", "--unlabelled", "folder", "--root", "pairs", "--scale", "0.5", "1",
                 "--set", "steps=300", "--out", str(tmp_path / "r"), "--print-config"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    # the recipe of docs/anchors.md (tuned on the real `train` split), --set on top of it
    assert (cfg["init"], cfg["anchor"]["method"], cfg["lr"], cfg["augment"]["enabled"], cfg["freeze_bn"], cfg["teacher"]["ema_every"],
            cfg["steps"]) == ("selective_igev_tiny-synth", "sgbm", 3e-4, False, True, 20, 300)
    assert [d["kwargs"]["scale"] for d in cfg["data"]["datasets"]] == [0.5, 1.0]


def test_real_wide_preset_is_the_measured_wide_recipe(tmp_path, capsys):
    """--preset real-wide: the real preset's anchors, lr and frozen BatchNorm2d with 128x256 crops, a
    frozen teacher and 400 steps (docs/anchors.md, chosen on the real `train` split), from the
    shipped Selective-IGEV whose 192 px volume holds the 1.5x views' disparities."""
    from cststereo.config import to_dict
    from cststereo.engine.recipes import get_preset

    assert main(["selftrain", "--preset", "real-wide", "--out", str(tmp_path / "r"), "--print-config"]) == 1
    assert "names no images to self-train on: give --unlabelled" in capsys.readouterr().err
    assert main(["selftrain", "--preset", "real-wide", "--unlabelled", "folder", "--root", "pairs", "--scale", "1", "1.5",
                 "--out", str(tmp_path / "r"), "--print-config"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    real = to_dict(get_preset("real"))  # JSON types, like the printed config
    for key in ("init", "anchor", "lr", "augment", "freeze_bn", "batch_size"):
        assert cfg[key] == real[key], key
    assert (cfg["crop"], cfg["teacher"]["ema_every"], cfg["steps"], cfg["selection"]["every"]) == ([128, 256], "never", 400, 50)
    assert [d["kwargs"]["scale"] for d in cfg["data"]["datasets"]] == [1.0, 1.5]
    assert load_checkpoint(cfg["init"]).max_disp >= 1.5 * 77  # the real scenes' largest disparity at 1.5x
