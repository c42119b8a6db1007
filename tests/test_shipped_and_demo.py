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
    """The quick demo is `cststereo adapt` on two bundled scenes: its choice, the three methods'
    outputs at the scenes' size, the report, and the student kept by the label-free score."""
    from cststereo.engine.demo import demo_pairs

    out = quick_demo
    res = json.loads((out / "metrics.json").read_text())
    pairs, _ = demo_pairs(2)
    names = [Path(lp).stem for lp, _ in pairs]
    assert res["pairs"] == names and res["preset"] == "real-wide" and res["steps"] == 6 == res["steps_done"]
    # --quick runs the scenes at their own size (the full demo: the rule's scale)
    assert res["choice"]["predict_scale"] == 1.0 and res["choice"]["train_scales"] == [1.0]
    for name, (lp, _) in zip(names, pairs):
        h, w = io.read_image(lp).shape[:2]
        for sub in ("student", "pretrained", "sgbm"):
            assert io.read_pfm(out / sub / f"{name}.pfm").shape == (h, w) and (out / sub / f"{name}.png").exists()
        assert (out / "figures" / f"{name}.png").exists()
    assert {r["method"] for r in res["metrics"]} == {"pretrained", "SGBM (OpenCV)", "CST student",
                                                     "student + SGBM where its left-right check passes"}
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 2 and "With your ground truth" in html
    md = (out / "report.md").read_text()
    assert "Label-free agreement" in md and "best_student.safetensors records its prediction scale (x1)" in md
    # the label-free choice is one of the run's checks, and best_student records the scale
    log = [json.loads(x) for x in open(out / "selftrain" / "log.jsonl")]
    scores = {r["step"]: r["select_score"] for r in log if "select_score" in r}
    assert set(scores) == {0, 3, 6} and res["selected_step"] in scores
    assert read_checkpoint_metadata(out / "best_student.safetensors")["extra"]["predict_scale"] == 1.0


def test_demo_metrics_recompute_from_predictions_and_gt(quick_demo):
    """The report's metrics are those of the written maps against the bundled ground truth (the
    hybrid's: the student's map fused with SGBM by hand)."""
    from cststereo.engine.demo import demo_pairs

    res = json.loads((quick_demo / "metrics.json").read_text())
    rows = {r["method"]: r for r in res["metrics"]}
    pairs, gts = demo_pairs(2)
    got: dict[str, list] = {}
    for (lp, rp), g in zip(pairs, gts):
        name = Path(lp).stem
        gt, valid = io.read_disparity(g)
        left, right = (torch.from_numpy(io.read_image(p, dtype="float32")).permute(2, 0, 1) for p in (lp, rp))
        maps = {sub: io.read_pfm(quick_demo / sub / f"{name}.pfm") for sub in ("student", "pretrained", "sgbm")}
        maps["hybrid"] = baselines.fuse_sgbm(maps["student"], left, right)[0]
        for sub, d in maps.items():
            got.setdefault(sub, []).append(disparity_metrics(d, gt, valid))
    for sub, label in (("student", "CST student"), ("pretrained", "pretrained"), ("sgbm", "SGBM (OpenCV)"),
                       ("hybrid", "student + SGBM where its left-right check passes")):
        for key, col in (("epe", "EPE px"), ("bad2", "bad-2 %")):
            assert np.mean([m[key] for m in got[sub]]) == pytest.approx(rows[label][col], abs=1e-3), (sub, key)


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
