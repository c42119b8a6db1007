"""The shipped pretrained model and the main job (`cststereo demo --quick`)."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from cststereo import baselines, io
from cststereo.data.registry import build_dataset
from cststereo.engine.demo import REAL_DEMO
from cststereo.engine.evaluate import evaluate
from cststereo.metrics import disparity_metrics
from cststereo.models import create_model, load_checkpoint, read_checkpoint_metadata, resolve_checkpoint

SHIPPED = "raft_stereo_tiny-synth"


def test_shipped_checkpoint_is_self_describing_and_small():
    path = resolve_checkpoint(SHIPPED)
    assert path.stat().st_size < 6e6
    meta = read_checkpoint_metadata(path)
    assert meta["model"] == "raft_stereo_tiny" and meta["step"] > 0
    extra = meta["extra"]
    assert extra["train_config"]["model"] == "raft_stereo_tiny" and "commit" in extra and "reproduce" in extra
    assert {"synthetic_source_test", "motorcycle_half"} <= set(meta["metrics"])


@pytest.mark.parametrize("name,model_name,max_mb", [(SHIPPED, "raft_stereo_tiny", 6),
                                                     ("selective_igev_tiny-synth", "selective_igev_tiny", 6)])
def test_every_shipped_model_is_positive_self_describing_and_beats_random_weights(name, model_name, max_mb):
    """Each shipped checkpoint: small, loadable by name, its metadata says how it was made, and on
    held-out synthetic source pairs it is far better than the same network untrained."""
    path = resolve_checkpoint(name)
    assert path.stat().st_size < max_mb * 1e6
    meta = read_checkpoint_metadata(path)
    assert meta["model"] == model_name and meta["step"] > 0 and "reproduce" in meta["extra"]
    ds = build_dataset("synthetic", preset="source", n=2, size=(128, 256), seed=4242)
    model = load_checkpoint(name)
    assert model.name == model_name and not model.training
    trained = evaluate(model, ds, benchmark=None, progress=False)["tables"]["all"]["epe"]
    torch.manual_seed(0)
    untrained = evaluate(create_model(model_name), ds, benchmark=None, progress=False)["tables"]["all"]["epe"]
    assert trained < 0.5 * untrained, (trained, untrained)
    with torch.no_grad():
        d = model(ds[0].left[None], ds[0].right[None]).disp
    assert float((d > 0).float().mean()) > 0.99


def test_demo_quick_writes_report_json_and_predictions(quick_demo):
    out = quick_demo
    res = json.loads((out / "metrics.json").read_text())
    keys = {"epe", "d1", "bad1", "bad2", "bad3", "bad4", "rmse"}
    for phase in ("before", "after", "after_teacher"):
        for data in ("real_test", "motorcycle"):
            assert keys <= set(res[phase][data]), (phase, data)
    assert res["anchor"] == "none"  # anchor=auto: the bundled scenes self-train without anchors
    if baselines.have_opencv():  # make installs it; SGBM sits beside the networks in the table
        assert keys <= set(res["sgbm"]["real_test"]) and keys <= set(res["sgbm"]["motorcycle"])
        # and the hybrid of the chosen student with SGBM (predict --fuse-sgbm)
        assert keys <= set(res["after_fused"]["real_test"]) and 0 < res["after_fused"]["motorcycle"]["sgbm_share"] < 1
        assert set(res["per_scene_epe"]["real_test"]["after_fused"]) == set(res["per_scene_epe"]["real_test"]["after"])
    per_scene = res["per_scene_epe"]["real_test"]
    assert len(per_scene["before"]) == 7 and set(per_scene["before"]) == set(per_scene["after"])
    assert np.mean(list(per_scene["before"].values())) == pytest.approx(res["before"]["real_test"]["epe"])
    conf = res["confidence"]["real_test"]
    for name in ("w_rc", "w_ic", "w_soft", "lrc", "dde", "random", "oracle"):
        assert {"ause", "keep50_epe"} <= set(conf[name]), name
    assert conf["oracle"]["ause"] == 0.0 and conf["oracle"]["keep50_epe"] <= conf["random"]["keep50_epe"]
    assert res["steps"] == 12 and res["seconds"] > 0 and "config" in res and "250x370" in res["resolution"]
    assert res["main_set"] == "real_test" and "best_student.safetensors" in res["keep"]
    assert res["selected_is_start"] == (res["selected_step"] == 0)
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 5 and "Before and after" in html and "SGBM" in html
    md = (out / "report.md").read_text()
    assert "sparsification" in md and "The checkpoint to keep" in md and "per_scene_real_test.png" in md
    # the label-free choice: the lowest select_score of the run's log
    log = [json.loads(x) for x in open(out / "selftrain" / "log.jsonl")]
    scores = {r["step"]: r["select_score"] for r in log if "select_score" in r}
    assert res["selected_step"] == min(scores, key=scores.get) and 0 in scores  # no anchors: tolerance 0
    if baselines.have_opencv():
        assert "hybrid: CST student + SGBM" in md


def test_demo_metrics_recompute_from_predictions_and_gt(quick_demo):
    res = json.loads((quick_demo / "metrics.json").read_text())
    s = build_dataset("motorcycle", scale=0.5)[0]
    gt, valid = s.disp[0].numpy(), s.valid[0].numpy()
    pred_dir = quick_demo / "predictions" / "motorcycle"
    for phase in ("before", "after"):
        pred = io.read_pfm(pred_dir / f"{s.name}_{phase}.pfm")
        assert pred.shape == gt.shape == (250, 370)
        m = disparity_metrics(pred, gt, valid)
        for k in ("epe", "d1", "bad2", "rmse"):
            assert m[k] == pytest.approx(res[phase]["motorcycle"][k], rel=1e-6, abs=1e-9), (phase, k)
    same = np.array_equal(io.read_pfm(pred_dir / f"{s.name}_before.pfm"), io.read_pfm(pred_dir / f"{s.name}_after.pfm"))
    assert same == (res["selected_step"] == 0)  # "after" is the checkpoint chosen without labels
    if baselines.have_opencv():  # the hybrid row: the chosen student's prediction fused by hand
        fused, took = baselines.fuse_sgbm(io.read_pfm(pred_dir / f"{s.name}_after.pfm"), s.left, s.right)
        m = disparity_metrics(fused, gt, valid)
        assert m["epe"] == pytest.approx(res["after_fused"]["motorcycle"]["epe"], rel=1e-6)
        assert float(took.mean()) == pytest.approx(res["after_fused"]["motorcycle"]["sgbm_share"], rel=1e-6)
    teacher = io.read_pfm(pred_dir / f"{s.name}_after_teacher.pfm")
    m = disparity_metrics(teacher, gt, valid)
    assert m["epe"] == pytest.approx(res["after_teacher"]["motorcycle"]["epe"], rel=1e-6)
    # the held-out real scenes: recomputed from the shipped GT
    test = build_dataset("folder", root=str(REAL_DEMO / "test"))
    rows = []
    for i in range(len(test)):
        t = test[i]
        pred = io.read_pfm(quick_demo / "predictions" / "real_test" / f"{t.name}_after.pfm")
        rows.append(disparity_metrics(pred, t.disp[0].numpy(), t.valid[0].numpy()))
    assert np.mean([r["bad2"] for r in rows]) == pytest.approx(res["after"]["real_test"]["bad2"], rel=1e-6)


def test_shipped_real_scenes_match_the_source_folder():
    """The half-size scenes in the package equal the 27-scene folder at scale 0.5 (and carry citations)."""
    import json as _json

    real = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
    assert "Scharstein" in (REAL_DEMO / "SOURCES.md").read_text()
    shipped = build_dataset("folder", root=str(REAL_DEMO / "test"))
    test_split = _json.loads((real / "splits.json").read_text())["test"]
    assert [shipped[i].name for i in range(len(shipped))] == sorted(test_split)
    unl = build_dataset("folder", root=str(REAL_DEMO / "unlabelled"))
    train_split = set(_json.loads((real / "splits.json").read_text())["train"])
    assert len(unl) == 8 and {unl[i].name for i in range(len(unl))} <= train_split
    assert not (REAL_DEMO / "unlabelled" / "disp").exists()  # no labels ship for the training scenes
    ref = build_dataset("folder", root=str(real), split="test", scale=0.5)
    for i in range(len(ref)):
        a, b = shipped[[shipped[j].name for j in range(len(shipped))].index(ref[i].name)], ref[i]
        assert a.size == b.size
        assert float((a.left - b.left).abs().max()) <= 0.5 + 1e-4  # 8-bit rounding only
        m = a.valid[0]
        assert torch.equal(m, b.valid[0])
        assert float((a.disp[0][m] - b.disp[0][m]).abs().max()) <= 1 / 256  # 16-bit PNG quantisation


def test_demo_on_own_pairs_points_to_adapt(capsys):
    """``demo --left/--right`` moved to ``cststereo adapt``: a pointer, before any work."""
    from cststereo.cli import main

    assert main(["demo", "--left", "l", "--right", "r", "--out", "x"]) == 1
    err = capsys.readouterr().err
    assert "cststereo adapt --left L --right R --out DIR" in err


def test_demo_anchor_resolution(monkeypatch):
    """anchor=none by default; anchor=sgbm without OpenCV fails before any work."""
    from cststereo.config import replace
    from cststereo.engine import demo
    from cststereo.errors import ConfigError

    assert demo.resolve_anchor(demo.DemoConfig())[0] == "none"
    def missing(what="SGBM"):
        raise ConfigError(f"{what} needs OpenCV")

    monkeypatch.setattr(baselines, "require_opencv", missing)
    with pytest.raises(ConfigError, match="anchor=sgbm needs OpenCV"):
        demo.resolve_anchor(replace(demo.DemoConfig(), {"anchor": "sgbm"}))


def test_demo_datasets_bundled():
    """The demo's data: the bundled unlabelled scenes (as many as asked, Motorcycle last) with the
    held-out real scenes as the main set."""
    from cststereo.config import replace
    from cststereo.engine import demo
    from cststereo.errors import ConfigError

    evals, unl, main_key = demo.demo_datasets(replace(demo.DemoConfig(), {"unlabelled": 3}))
    assert main_key == "real_test" and set(evals) == {"real_test", "motorcycle"}
    assert [s.name for s in unl] == ["folder", "motorcycle"] and unl[0].kwargs["limit"] == 3
    assert len(unl[0].build()) == 3
    evals, unl, main_key = demo.demo_datasets(replace(demo.DemoConfig(), {"unlabelled": 0}))
    assert [s.name for s in unl] == ["motorcycle"]
    with pytest.raises(ConfigError, match="unlabelled must be in 0..8"):
        demo.demo_datasets(replace(demo.DemoConfig(), {"unlabelled": 9}))


def test_evaluate_scores_given_predictions_as_it_scores_the_model():
    """evaluate(predictions=...) scores an earlier call's kept predictions without the model: the
    same tables as running the model, also for the SGBM hybrid (what the demo's hybrid row uses);
    a missing or mis-sized prediction is refused by name."""
    from cststereo.errors import InputError

    ds = build_dataset("synthetic", preset="source", n=2, size=(48, 96), seed=7)
    model = load_checkpoint(SHIPPED)
    ran = evaluate(model, ds, benchmark=None, progress=False, keep_predictions=True)
    given = evaluate(None, ds, benchmark=None, progress=False, predictions=ran["predictions"])
    assert given["tables"] == ran["tables"] and given["seconds_per_image"] == 0
    if baselines.have_opencv():
        fused = evaluate(model, ds, benchmark=None, progress=False, fuse_sgbm=True)
        again = evaluate(None, ds, benchmark=None, progress=False, fuse_sgbm=True, predictions=ran["predictions"])
        assert again["tables"] == fused["tables"] and again["sgbm_share"] == fused["sgbm_share"]
        assert again["tables"] != ran["tables"]
    first, second = ran["predictions"]
    with pytest.raises(InputError, match=f"no prediction given for sample '{second}'"):
        evaluate(None, ds, progress=False, predictions={first: ran["predictions"][first]})
    with pytest.raises(InputError, match=f"the prediction given for '{first}' is \\(48, 95\\)"):
        evaluate(None, ds, progress=False, predictions={k: v[:, :-1] for k, v in ran["predictions"].items()})


def test_ship_model_picks_by_validation_unless_told_which_weights_and_why(tmp_path):
    """tools/ship_model.py: by default the run's weights with the lower recorded validation EPE;
    --select ema|last takes that file, only with a note saying how it was chosen; a folder
    without weights or a missing file is refused with a message naming it."""
    from _scripts import load_script

    from cststereo.models import save_checkpoint

    pick = load_script("tools/ship_model.py").pick_weights
    model = create_model("raft_stereo_tiny")
    save_checkpoint(tmp_path / "ema.safetensors", model, step=5, metrics={"epe": 3.0})
    save_checkpoint(tmp_path / "last.safetensors", model, step=5, metrics={"epe": 2.0})
    best, val = pick(tmp_path)
    assert best == tmp_path / "last.safetensors" and val == {"ema.safetensors": 3.0, "last.safetensors": 2.0}
    assert pick(tmp_path, "ema", "chosen on the real train split")[0] == tmp_path / "ema.safetensors"
    with pytest.raises(ValueError, match="--select-note"):
        pick(tmp_path, "ema")
    (tmp_path / "last.safetensors").unlink()
    assert pick(tmp_path)[0] == tmp_path / "ema.safetensors"
    with pytest.raises(ValueError, match="last.safetensors does not exist"):
        pick(tmp_path, "last", "a note")
    with pytest.raises(ValueError, match="neither ema.safetensors nor last.safetensors"):
        pick(tmp_path / "nothing")
