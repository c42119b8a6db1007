"""Real-data adaptation: the real folder and its splits, the label-free selection criterion,
a few-step self-training run on real unlabelled scenes from the CLI."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from cststereo import config
from cststereo.data.registry import build_dataset
from cststereo.engine.batches import DatasetSpec
from cststereo.engine.selftrain import SelfTrainConfig, selftrain
from cststereo.errors import ConfigError, FileFormatError
from cststereo.models import load_checkpoint, read_checkpoint_metadata
from cststereo.selftrain import selection
from cststereo.selftrain.teacher import FilterConfig

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
needs_real = pytest.mark.skipif(not (REAL / "splits.json").exists(),
                                reason="../shared/data/real is not beside the checkout")


# ------------------------------------------------------------------------------ the real folder
@needs_real
def test_real_folder_loads_with_its_splits():
    splits = json.loads((REAL / "splits.json").read_text())
    train = build_dataset("folder", root=str(REAL), split="train")
    test = build_dataset("folder", root=str(REAL), split="test", scale=0.5)
    full = build_dataset("folder", root=str(REAL))
    assert [train[i].name for i in range(len(train))] == splits["train"]
    assert [test[i].name for i in range(len(test))] == splits["test"]
    assert not set(splits["train"]) & set(splits["test"])
    assert len(full) == len(train) + len(test) == 27
    s_full = full[[full[i].name for i in range(len(full))].index(splits["test"][0])]
    s_half = test[0]
    h, w = s_full.size
    assert s_half.size == (round(h * 0.5), round(w * 0.5))
    # inf = unknown in the files; valid marks the known pixels; a half-size GT holds half the px
    fin = s_full.valid[0] & torch.isfinite(s_full.disp[0])
    assert fin.float().mean() > 0.8
    hv = s_half.valid[0]
    ratio = float(s_half.disp[0][hv].median() / s_full.disp[0][fin].median())
    assert abs(ratio - 0.5) < 0.03
    unl = build_dataset("folder", root=str(REAL), split="train", labels=False)
    assert unl[0].disp is None


def test_folder_split_errors_are_clear(tmp_path):
    from cststereo.io import write_image

    for sub in ("left", "right"):
        (tmp_path / sub).mkdir()
        write_image(tmp_path / sub / "a.png", np.zeros((16, 16, 3), np.uint8))
    with pytest.raises(FileFormatError, match="splits.json"):
        build_dataset("folder", root=str(tmp_path), split="train")
    (tmp_path / "splits.json").write_text(json.dumps({"train": ["a"], "test": ["b"]}))
    assert len(build_dataset("folder", root=str(tmp_path), split="train")) == 1
    with pytest.raises(FileFormatError, match="'val' is not in"):
        build_dataset("folder", root=str(tmp_path), split="val")
    with pytest.raises(FileFormatError, match="b"):
        build_dataset("folder", root=str(tmp_path), split="test")


# ------------------------------------------------------------------------- selection criterion
def _synth_pair(seed=3, size=(64, 128)):
    from cststereo.data.synthetic import render_pair

    p = render_pair("source", *size, seed=seed)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1))).float()[None]  # noqa: E731
    return t(p["left"]), t(p["right"]), torch.from_numpy(p["disp"])[None, None], \
        torch.from_numpy(p["disp_right"])[None, None]


def test_criterion_prefers_the_true_disparity():
    left, right, d_l, d_r = _synth_pair()
    true = selection.score_prediction(left, right, d_l, d_r)
    for err in (1.0, 3.0, -3.0):
        assert selection.score_prediction(left, right, d_l + err, d_r + err) > true + 0.05
    # a blurry or noisy prediction is worse too
    noisy = d_l + torch.randn(d_l.shape, generator=torch.Generator().manual_seed(0)) * 2
    assert selection.score_prediction(left, right, noisy, d_r) > true + 0.05
    # consistent but wrong everywhere (zero disparity) is the worst of these
    assert selection.score_prediction(left, right, d_l * 0, d_r * 0) > true + 0.2


def test_criterion_ignores_exposure_differences_between_views():
    left, right, d_l, d_r = _synth_pair()
    base = selection.score_prediction(left, right, d_l, d_r)
    darker = selection.score_prediction(left, (right * 0.7 + 10).clamp(0, 255), d_l, d_r)
    off_by_one = selection.score_prediction(left, right, d_l + 1, d_r + 1)
    assert abs(darker - base) < 0.5 * (off_by_one - base)


def test_error_map_by_hand():
    # 1 row, constant disparity 2: pixels x < 2 fall outside the right image and count as cap
    cfg = selection.SelectionConfig(cap=1.0)
    rng = np.random.default_rng(0)
    img = torch.from_numpy(rng.uniform(0, 255, (1, 3, 9, 20)).astype(np.float32))
    right = torch.roll(img, -2, dims=-1)  # right(x) = left(x + 2): true disparity 2
    d = torch.full((1, 1, 9, 20), 2.0)
    e = selection.pair_error_map(img, right, d, d, cfg)
    assert torch.all(e[..., :2] == 1.0)
    # interior (the 7x7 normalisation windows see the same pixels in both views): exact match
    assert float(e[..., 5:-5].max()) < 1e-4
    # a left-right disagreement larger than lrc_abs + lrc_rel * d is charged cap
    bad_r = d + 2.0
    assert torch.all(selection.pair_error_map(img, right, d, bad_r, cfg)[..., 2:] == 1.0)
    ok_r = d + 0.9  # within 1 + 0.02 * 2 px
    assert float(selection.pair_error_map(img, right, d, ok_r, cfg)[..., 5:-5].max()) < 1e-4


def test_anchor_disagreement_by_hand():
    """Share of anchored pixels off by more than lrc_abs + lrc_rel * anchor; NaN pixels of the
    anchor do not count; the score mixes it with the photometric term by anchor_share."""
    from types import SimpleNamespace

    cfg = selection.SelectionConfig(lrc_abs=1.0, lrc_rel=0.02)
    anchor = torch.full((1, 4, 10), 50.0)
    anchor[..., :2] = float("nan")  # 8 of 40 pixels have no anchor
    disp = torch.full((1, 1, 4, 10), 50.0)
    assert selection.anchor_disagreement(disp, anchor, cfg) == 0.0
    disp[..., 2:4] += 1.9  # within 1 + 0.02 * 50 = 2 px
    disp[..., 4:6] += 2.5  # 8 anchored pixels beyond it
    disp[..., 0:2] += 100.0  # not anchored: ignored
    assert selection.anchor_disagreement(disp, anchor, cfg) == pytest.approx(8 / 32)
    assert selection.anchor_disagreement(disp, torch.full((1, 4, 10), float("nan")), cfg) != \
        selection.anchor_disagreement(disp, torch.full((1, 4, 10), float("nan")), cfg)  # NaN
    with pytest.raises(Exception, match="anchor_share"):
        selection.SelectionConfig(anchor_share=1.5)

    class Shift(torch.nn.Module):  # predicts the true disparity 3 px of a synthetic pair
        eval_iters = 1

        def forward(self, left, right, iters=None, **kw):
            return SimpleNamespace(disp=torch.full_like(left[:, :1], 3.0), disp_iters=[], aux={})

    left, right, _, _ = _synth_pair()
    ds = [SimpleNamespace(left=left[0], right=right[0], name="a")]
    plain = selection.unsupervised_score(Shift(), ds)
    assert "anchor" not in plain and plain["photo"]["a"] == plain["score"]
    far = torch.full((1,) + left.shape[-2:], 9.0)
    mixed = selection.unsupervised_score(Shift(), ds, anchors={"a": far},
                                         cfg=selection.SelectionConfig(anchor_share=0.25))
    assert mixed["anchor"]["a"] == 1.0 and mixed["photo"]["a"] == pytest.approx(plain["score"])
    assert mixed["score"] == pytest.approx(0.75 * plain["score"] + 0.25)


def test_spread_indices():
    assert selection.spread_indices(10, 3) == [0, 4, 9] or selection.spread_indices(10, 3) == [0, 5, 9]
    assert selection.spread_indices(3, 8) == [0, 1, 2]
    assert selection.spread_indices(5, 1) == [0]
    assert selection.spread_indices(0, 4) == []


def _poisoned_copy(src: Path, dst: Path, stems: list[str], poison: bool) -> Path:
    for sub in ("left", "right", "disp"):
        (dst / sub).mkdir(parents=True)
    for stem in stems:
        for sub in ("left", "right"):
            shutil.copy(src / sub / f"{stem}.png", dst / sub / f"{stem}.png")
        if poison:
            (dst / "disp" / f"{stem}.pfm").write_bytes(b"poisoned: not a PFM at all")
        else:
            shutil.copy(src / "disp" / f"{stem}.pfm", dst / "disp" / f"{stem}.pfm")
    (dst / "splits.json").write_text(json.dumps({"train": stems}))
    return dst


@needs_real
@pytest.mark.parametrize("anchor", ["none", "sgbm"])
def test_selection_reads_no_label(init_ckpt, tmp_path, anchor):
    """Poisoned label files give the same selection scores and the same chosen student (with
    SGBM anchors too: in the pseudo-labels, with the teacher on the crops, and in the score)."""
    if anchor == "sgbm":
        pytest.importorskip("cv2")
    stems = json.loads((REAL / "splits.json").read_text())["train"][:2]
    runs = {}
    extra = {"anchor": "sgbm", "teacher_input": "crop"} if anchor == "sgbm" else {}
    crop = (48, 96) if anchor == "sgbm" else (32, 64)  # the crop teacher's 0.75x pass needs >= 32 px
    for poison in (False, True):
        root = _poisoned_copy(REAL, tmp_path / f"data_{poison}", stems, poison)
        if poison:
            with pytest.raises(Exception):
                build_dataset("folder", root=str(root))[0]  # the labels really are unreadable
        spec = DatasetSpec("folder", {"root": str(root), "split": "train", "scale": 0.25})
        # with anchors: the same images at two scales too (two datasets, same names, own anchors)
        specs = (spec, DatasetSpec("folder", {"root": str(root), "split": "train", "scale": 0.3})) \
            if anchor == "sgbm" else (spec,)
        cfg = SelfTrainConfig.build(init=init_ckpt, datasets=specs, batch_size=1, crop=crop, steps=4,
                              train_iters=2, filters=FilterConfig(iters=3), ema_every=2, save_every=2,
                              select="unsupervised", select_images=2, select_every=2, log_every=1, seed=1,
                              **extra)
        selftrain(cfg, tmp_path / f"run_{poison}", progress=False, tensorboard=False)
        log = [json.loads(x) for x in open(tmp_path / f"run_{poison}" / "log.jsonl")]
        runs[poison] = ([(r["step"], r["select_score"]) for r in log if "select_score" in r],
                        json.loads((tmp_path / f"run_{poison}" / "best_student.json").read_text()))
        for r in (r for r in log if "select_score" in r):  # each image's own score is logged too
            per = r["select_per_image"]
            assert len(per) == 2 and np.mean(list(per.values())) == pytest.approx(r["select_score"], rel=1e-9)
            if anchor == "sgbm":  # one image of each dataset, told apart though their names match
                assert sorted(k.split("/")[0] for k in per) == ["0", "1"]
        if anchor == "sgbm":  # the score's two terms are logged, and mixed half and half
            checks = [r for r in log if "select_score" in r]
            assert all(0 < r["select_anchor"] < 1 for r in checks)
            assert all(r["select_score"] == pytest.approx(0.5 * r["select_photo"] + 0.5 * r["select_anchor"],
                                                          rel=1e-6) for r in checks)
            assert all("anchor_frac" in r for r in log if "loss" in r)
    assert runs[False] == runs[True]
    scores = [s for _, s in runs[False][0]]
    assert [st for st, _ in runs[False][0]] == [0, 2, 4]
    # the kept step: the last whose score is within the default select_tolerance of the lowest so
    # far (1 % with anchors, 0 without)
    tol = 1.01 if anchor == "sgbm" else 1.0
    kept = [st for i, st in enumerate([0, 2, 4]) if scores[i] <= min(scores[:i + 1]) * tol][-1]
    assert runs[False][1]["step"] == kept and runs[False][1]["min_step"] == [0, 2, 4][int(np.argmin(scores))]
    assert runs[False][1]["select"] == "unsupervised"


def test_select_modes(init_ckpt, tmp_path):
    syn = DatasetSpec("synthetic", {"preset": "source", "n": 2, "size": [48, 80], "seed": 5})
    base = dict(init=init_ckpt, datasets=(syn,), batch_size=1, crop=(32, 64), steps=2, train_iters=2,
                filters=FilterConfig(iters=3), ema_every=1, save_every=1, log_every=1)
    with pytest.raises(ConfigError, match="selection.rule=val needs"):
        SelfTrainConfig.build(**base, select="val")
    cfg = SelfTrainConfig.build(**base, select="last")
    paths = selftrain(cfg, tmp_path / "last", progress=False, tensorboard=False)
    best = json.loads((tmp_path / "last" / "best_student.json").read_text())
    assert best["step"] == 2 and best["select"] == "last"
    a, b = load_checkpoint(paths["best_student"]), load_checkpoint(paths["student"])
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    cfg = SelfTrainConfig.build(**base, select="val", val_dataset=syn, val_every=1)
    selftrain(cfg, tmp_path / "val", progress=False, tensorboard=False)
    log = [json.loads(x) for x in open(tmp_path / "val" / "log.jsonl")]
    val = {r["step"]: r["val_student_epe"] for r in log if "val_student_epe" in r}
    best = json.loads((tmp_path / "val" / "best_student.json").read_text())
    assert best["step"] == min(val, key=val.get)


@pytest.mark.parametrize("ema_every", [1, "never"])
def test_validation_at_an_inference_scale_and_a_frozen_teacher_scored_once(init_ckpt, tmp_path, ema_every):
    """val_scale=1.5: the logged validation EPE is that of the saved student predicted at 1.5x its
    views' size (computed here with predict + disparity_metrics); a frozen teacher's validation is
    the start model's at every check, an EMA teacher's moves."""
    from cststereo.engine.evaluate import predict
    from cststereo.metrics import disparity_metrics

    syn = DatasetSpec("synthetic", {"preset": "source", "n": 2, "size": [48, 80], "seed": 5})
    base = dict(init=init_ckpt, datasets=(syn,), batch_size=1, crop=(32, 64), steps=2, train_iters=2,
                filters=FilterConfig(iters=3), ema_every=ema_every, save_every=1, log_every=1,
                val_dataset=syn, val_every=1, val_iters=3, strong_augment=False, lr=1e-3)
    with pytest.raises(ConfigError, match="val_scale"):
        SelfTrainConfig.build(**base, val_scale=0)
    paths = selftrain(SelfTrainConfig.build(**base, val_scale=1.5), tmp_path / "r", progress=False, tensorboard=False)
    log = [json.loads(x) for x in open(tmp_path / "r" / "log.jsonl")]
    checks = [r for r in log if "val_student_epe" in r]
    assert [r["step"] for r in checks] == [0, 1, 2]

    def epe_at(model, scale):
        ds, errs = syn.build(), []
        for i in range(len(ds)):
            s = ds[i]
            with torch.no_grad():
                d = predict(model, s.left[None].float(), s.right[None].float(), iters=3, scale=scale).disp
            errs.append(disparity_metrics(d[0, 0].numpy(), s.disp[0].numpy(), s.valid[0].numpy())["epe"])
        return float(np.mean(errs))

    student = load_checkpoint(paths["student"])
    assert checks[-1]["val_student_epe"] == pytest.approx(epe_at(student, 1.5), rel=1e-5)
    assert abs(epe_at(student, 1.5) - epe_at(student, 1.0)) > 1e-3  # the scale matters here
    start = epe_at(load_checkpoint(init_ckpt), 1.5)
    assert checks[0]["val_teacher_epe"] == pytest.approx(start, rel=1e-5)
    teacher = [r["val_teacher_epe"] for r in checks]
    if ema_every == "never":
        assert teacher == [teacher[0]] * 3
    else:
        assert teacher[2] != teacher[1] and teacher[2] == pytest.approx(
            epe_at(load_checkpoint(paths["teacher"]), 1.5), rel=1e-5)

def _stopping_replay():
    """experiments/stopping_replay.py as a module (it replays the engine's selection rules)."""
    from _scripts import load_script

    return load_script("experiments/stopping_replay.py")


def test_label_free_stopping_ends_the_run_after_patience_checks_without_a_better_score(
        init_ckpt, tmp_path, monkeypatch, capsys):
    """stop_patience=2: the run stops at the second check in a row that does not beat the best
    score (scripted scores), keeps the best student, says so in the log, and a resume with
    stop_patience=0 trains on to the end."""
    from cststereo.selftrain import selector as st

    scripted = iter([0.5, 0.4, 0.45, 0.41, 0.3, 0.2, 0.1])

    def fake_score(self, model, metrics):
        return {"select_score": next(scripted)}

    monkeypatch.setattr(st.Selector, "score", fake_score)
    syn = DatasetSpec("synthetic", {"preset": "source", "n": 2, "size": [48, 80], "seed": 5})
    cfg = SelfTrainConfig.build(init=init_ckpt, datasets=(syn,), batch_size=1, crop=(32, 64), steps=12,
                          train_iters=2, filters=FilterConfig(iters=3), ema_every=1, save_every=2,
                          select_every=2, log_every=1, stop_patience=2)
    out = tmp_path / "run"
    paths = selftrain(cfg, out, progress=False, tensorboard=False)
    log = [json.loads(x) for x in open(out / "log.jsonl")]
    assert [r["step"] for r in log if "select_score" in r] == [0, 2, 4, 6]  # 0.5 0.4 0.45 0.41: stop
    assert [(r["step"], r["best_step"]) for r in log if r.get("stopped_early")] == [(6, 2)]
    assert json.loads((out / "best_student.json").read_text())["step"] == 2
    # experiments/stopping_replay.py, which replays the rule on recorded curves, decides the same
    replay = _stopping_replay()
    points = [(st_, sc, 0.0) for st_, sc in zip(range(0, 13, 2), [0.5, 0.4, 0.45, 0.41, 0.3, 0.2, 0.1])]
    assert replay.replay(points, 2) == (6, 2) and replay.replay(points, 0) == (12, 12)
    assert torch.load(out / "trainer_state.pt", weights_only=True)["step"] == 6
    assert read_checkpoint_metadata(paths["student"])["step"] == 6  # the last student is saved
    selftrain(config.replace(cfg, {"stop_patience": 0}), out, resume=True, progress=False, tensorboard=False)
    log = [json.loads(x) for x in open(out / "log.jsonl")]
    assert [r["step"] for r in log if "select_score" in r] == [0, 2, 4, 6, 8, 10, 12]
    assert json.loads((out / "best_student.json").read_text())["step"] == 12  # 0.3 0.2 0.1
    # the CLI says where and why it stopped, and how to train on
    from cststereo.cli import main

    scripted = iter([0.5, 0.4, 0.45, 0.41])
    rc = main(["selftrain", "--init", init_ckpt, "--unlabelled", "synthetic", "--data", "preset=source",
               "--data", "n=2", "--data", "size=[48,80]", "--out", str(tmp_path / "cli"), "--no-progress",
               "--set", "steps=12", "--set", "batch_size=1", "--set", "crop=[32,64]", "--set", "train_iters=2",
               "--set", "filters.iters=3", "--set", "ema_every=1", "--set", "select_every=2",
               "--set", "save_every=2", "--set", "stop_patience=2"])
    text = capsys.readouterr().out
    assert rc == 0
    assert "stopped at step 6 of steps=12" in text and "--set selection.stop_patience=0" in text
    assert "the student of step 2" in text and "(6 updates" in text
    with pytest.raises(ConfigError, match="selection.rule=last has no score"):
        config.replace(cfg, {"select": "last"})
    with pytest.raises(ConfigError, match="selection.stop_patience must be >= 0"):
        config.replace(cfg, {"stop_patience": -1})


def test_select_tolerance_keeps_the_later_of_near_equal_students(init_ckpt, tmp_path, monkeypatch, capsys):
    """select_tolerance=0.01: a later check within 1 % of the lowest score replaces the kept
    student (the saved best_student is that step's student), the stopping patience still counts
    from the lowest score, select_tolerance=0 keeps the lowest; stopping_replay.py agrees."""
    from cststereo.cli import main
    from cststereo.selftrain import selector as st

    scores = [0.5, 0.4, 0.403, 0.41, 0.45]
    scripted = iter([])

    def fake_score(self, model, metrics):
        return {"select_score": next(scripted)}

    monkeypatch.setattr(st.Selector, "score", fake_score)
    args = ["selftrain", "--init", init_ckpt, "--unlabelled", "synthetic", "--data", "preset=source",
            "--data", "n=2", "--data", "size=[48,80]", "--no-progress", "--set", "batch_size=1",
            "--set", "crop=[32,64]", "--set", "train_iters=2", "--set", "filters.iters=3",
            "--set", "ema_every=1", "--set", "select_every=2", "--set", "save_every=2"]
    kept = {}
    for tol, steps, patience in ((0.01, 8, 0), (0.0, 8, 0), (0.01, 12, 2)):
        scripted = iter(scores)
        out = tmp_path / f"run_{tol}_{patience}"
        rc = main(args + ["--out", str(out), "--set", f"steps={steps}", "--set", f"select_tolerance={tol}",
                          "--set", f"stop_patience={patience}"])
        assert rc == 0, capsys.readouterr().err
        text = capsys.readouterr().out
        best = json.loads((out / "best_student.json").read_text())
        log = [json.loads(x) for x in open(out / "log.jsonl")]
        assert read_checkpoint_metadata(out / "best_student.safetensors")["step"] == best["step"]
        assert best["value"] == 0.4 and best["min_step"] == 2
        kept[tol, patience] = (best["step"], [r["step"] for r in log if "select_score" in r])
        if tol:
            assert "within selection.tolerance=0.01 of the lowest, 0.4 at step 2" in text
    assert kept[0.01, 0] == (4, [0, 2, 4, 6, 8])  # 0.403 <= 0.404; 0.41 and 0.45 are not
    assert kept[0.0, 0] == (2, [0, 2, 4, 6, 8])
    assert kept[0.01, 2] == (4, [0, 2, 4, 6])  # two checks after the lowest (step 2): stop at 6
    replay = _stopping_replay()
    points = [(s, v, 0.0) for s, v in zip(range(0, 9, 2), scores)]
    assert replay.replay(points, 0, 0.01) == (8, 4) and replay.replay(points, 0, 0.0) == (8, 2)
    assert replay.replay(points, 2, 0.01) == (6, 4)
    with pytest.raises(ConfigError, match="selection.tolerance is a fraction"):
        SelfTrainConfig.build(select_tolerance=1.5)
    # the default: 1 % with SGBM anchors (chosen on anchored train curves), the lowest score without
    assert SelfTrainConfig().tolerance == 0.0 and SelfTrainConfig.build(anchor="sgbm").tolerance == 0.01
    assert SelfTrainConfig.build(anchor="sgbm", select_tolerance=0.0).tolerance == 0.0


# ---------------------------------------------------------------- real self-training from the CLI
@needs_real
def test_real_selftrain_cli_few_steps(init_ckpt, tmp_path, capsys):
    from cststereo.cli import main

    out = tmp_path / "real_run"
    rc = main(["selftrain", "--init", init_ckpt, "--unlabelled", "folder", "--root", str(REAL),
               "--data", "split=train", "--data", "scale=0.25", "--out", str(out), "--no-progress",
               "--set", "steps=2", "--set", "batch_size=2", "--set", "crop=[48,96]", "--set", "train_iters=2",
               "--set", "filters.iters=3", "--set", "ema_every=1", "--set", "select_images=2",
               "--set", "select_every=1", "--set", "save_every=1"])
    assert rc == 0, capsys.readouterr().err
    log = [json.loads(x) for x in open(out / "log.jsonl")]
    assert [r["step"] for r in log if "select_score" in r] == [0, 1, 2]
    best = json.loads((out / "best_student.json").read_text())
    assert best["select"] == "unsupervised" and (out / "best_student.safetensors").exists()
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["data"]["datasets"][0]["kwargs"]["split"] == "train"


@needs_real
def test_real_preset_self_trains_with_anchors_at_two_scales(tmp_path, capsys):
    """``--preset real`` (the shipped Selective-IGEV tiny, SGBM anchors) on real unlabelled
    scenes at two scales, cut to one step: the run's checkpoint records the two datasets and the
    anchors took part (anchored pixels in the step's crops)."""
    pytest.importorskip("cv2")
    from cststereo.cli import main

    out = tmp_path / "real_preset"
    rc = main(["selftrain", "--preset", "real", "--unlabelled", "folder", "--root", str(REAL), "--data", "split=test",
               "--scale", "0.25", "0.125", "--out", str(out), "--no-progress", "--threads", "1",
               "--set", "steps=1", "--set", "batch_size=2", "--set", "crop=[32,48]", "--set", "train_iters=2",
               "--set", "filters.iters=2", "--set", "select_images=2", "--set", "select_every=1",
               "--set", "save_every=1", "--set", "log_every=1"])
    assert rc == 0, capsys.readouterr().err
    meta = read_checkpoint_metadata(out / "best_student.safetensors")
    cfg = meta["extra"]["selftrain_config"]
    assert [d["kwargs"]["scale"] for d in cfg["data"]["datasets"]] == [0.25, 0.125] and cfg["anchor"]["method"] == "sgbm"
    assert meta["extra"]["predict_scale"] == 0.25  # the largest scale self-trained at: predict's default
    assert "at --scale 0.25 by default" in capsys.readouterr().out  # the run's last line names it too
    step = [r for r in map(json.loads, open(out / "log.jsonl")) if r.get("step") == 1 and "loss" in r]
    assert step and 0 < step[0]["anchor_frac"] <= 1


def test_anchor_fill_keeps_or_drops_the_teachers_labels_where_sgbm_has_none():
    """anchor.fill: anchored pixels take the anchor with anchor.weight either way; elsewhere the
    teacher's label keeps its filter weight ("teacher") or gets weight 0 ("none": anchors alone),
    also through the pseudo-labeller a run uses."""
    from cststereo.models import create_model
    from cststereo.selftrain.anchors import with_anchor
    from cststereo.selftrain.ema import EMATeacher
    from cststereo.selftrain.labels import PseudoLabeller

    maps = {"disp": torch.full((1, 2, 3), 5.0), "weight": torch.tensor([[[0.2, 0.9, 0.4], [0.7, 0.1, 0.6]]])}
    anchor = torch.tensor([[[7.0, float("nan"), 8.0], [float("nan"), 9.0, float("nan")]]])
    ok = torch.isfinite(anchor)
    for fill, rest in (("teacher", maps["weight"]), ("none", torch.zeros(1, 2, 3))):
        out = with_anchor(maps, anchor, 2.0, fill)
        assert torch.equal(out["disp"], torch.where(ok, anchor, maps["disp"]))
        assert torch.equal(out["weight"], torch.where(ok, torch.full_like(rest, 2.0), rest))
        assert torch.equal(out["anchored"], ok.float())
    with pytest.raises(ConfigError, match="anchor.fill: 'sgbm' is not one of 'teacher', 'none'"):
        SelfTrainConfig.build(**{"anchor.fill": "sgbm"})

    torch.manual_seed(0)
    teacher = EMATeacher(create_model("raft_stereo_tiny"), every="never")
    left, right = torch.rand(3, 32, 64) * 255, torch.rand(3, 32, 64) * 255
    big = torch.full((1, 32, 64), float("nan"))
    big[..., :16] = 3.0
    weights = {}
    for fill in ("teacher", "none"):
        lab = PseudoLabeller(teacher, FilterConfig(scales=(1.0,), iters=2, mode="none"), torch.device("cpu"),
                             anchor="sgbm", anchor_fill=fill)
        lab.anchor_for = lambda *a, **k: big
        weights[fill] = lab(("d", 0), left, right)["weight"]
    assert torch.equal(weights["teacher"], torch.ones(1, 32, 64))  # mode none: the teacher's w = 1
    assert torch.equal(weights["none"], torch.isfinite(big).float())


def test_small_images_are_enlarged_to_cover_the_crop():
    from cststereo.engine.selftrain import _cover_crop
    from cststereo.types import StereoSample

    left = torch.rand(3, 20, 30) * 255
    disp = torch.full((1, 20, 30), 4.0)
    s = StereoSample(left, left.clone(), disp, torch.ones_like(disp, dtype=torch.bool), name="small")
    with pytest.warns(UserWarning, match="smaller than the crop"):
        big = _cover_crop(s, (32, 40))
    h, w = big.size
    assert h >= 32 and w >= 40
    assert torch.allclose(big.disp, torch.full_like(big.disp, 4.0 * w / 30), atol=1e-4)
    assert _cover_crop(s, (16, 16)) is s
