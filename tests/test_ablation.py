"""benchmarks/ablation.py: the verdict rule on hand-made rows, and each table's command end to end
at a tiny size (rows, schema, shared runs, and the label scores against an independent evaluation)."""
import json

import pytest

from _scripts import load_script

abl = load_script("benchmarks/ablation.py")

TINY = ["--seeds", "1", "--size", "64x128", "--crop", "48x96", "--n-train", "3", "--n-test", "2",
        "--label-images", "2", "--batch", "2", "--threads", "1"]


def _row(table, row, epes, family="f", setting="s"):
    return {"table": table, "family": family, "setting": setting, "row": row,
            "seeds": [{"epe": e, "bad2": 10 * e, "last": {"epe": 3 - e, "bad2": 30 - 10 * e}} for e in epes]}


def test_separation_is_every_seed_of_one_row_below_every_seed_of_the_other():
    assert abl.separated([1.0, 1.1, 1.2], [1.3, 1.4, 1.5]) == -1
    assert abl.separated([1.3, 1.4, 1.5], [1.0, 1.1, 1.2]) == 1
    assert abl.separated([1.0, 1.3, 1.2], [1.25, 1.4, 1.5]) == 0
    # d = 0.1, pooled variance 0.01: n > 8 * 0.01 / 0.01 = 8 -> 9 seeds
    assert abl.seeds_to_separate([1.0, 1.1, 1.2], [1.1, 1.2, 1.3]) == 9
    assert abl.seeds_to_separate([1.0, 1.1], [1.0, 1.1]) is None


def test_verdicts_reproduced_contradicted_and_inside_the_noise():
    rows = [_row(1, "soft", [1.0, 1.1, 1.05]), _row(1, "hard", [1.2, 1.3, 1.25]),
            _row(1, "none", [1.4, 1.5, 1.45]), {**_row(1, "start", [1.3]), "seeds": [{"epe": 1.3, "bad2": 13}]}]
    v = {x["metric"]: x for x in abl.verdicts(rows)}
    assert v["epe"]["verdict"] == v["bad2"]["verdict"] == "reproduced"
    assert v["last epe"]["verdict"] == v["last bad2"]["verdict"] == "contradicted"  # the last students reversed
    assert v["epe"]["ordering"] == "soft < hard < no filter"
    rows[2] = _row(1, "none", [0.8, 0.85, 0.9])  # no filter beats hard: contradicted
    assert abl.verdicts(rows)[0]["verdict"] == "contradicted"
    rows[2] = _row(1, "none", [1.2, 1.6, 1.3])  # overlaps hard
    v = abl.verdicts(rows)[0]
    assert v["verdict"] == "inside the noise"
    assert v["pairs"][1]["separated"] == "no" and v["pairs"][1]["seeds_to_separate"] >= 3
    # Table 3 without K=1000 (not run when the run is shorter: it is then K=never) is judged without it
    k = [_row(3, "K=100", [1.0, 1.1, 1.05]), _row(3, "K=10", [1.2, 1.3, 1.25]), _row(3, "K=never", [1.4, 1.5, 1.6])]
    v = abl.verdicts(k)[0]
    assert v["verdict"] == "reproduced" and v["not_judged"] == ["K=100 < K=1000"] and len(v["pairs"]) == 2
    assert abl.verdicts(k[1:]) == []
    # an ordering is judged only where all its rows exist, per family and setting
    assert abl.verdicts(rows[:2]) == []  # no "none" row
    assert {x["family"] for x in abl.verdicts(rows + [_row(1, "soft", [1.0], family="g")])} == {"f"}


@pytest.mark.slow
def test_each_table_runs_end_to_end_and_scores_what_it_says(tmp_path, capsys):
    import numpy as np

    from cststereo.engine.evaluate import evaluate
    from cststereo.models import load_checkpoint

    out, work = tmp_path / "ablations.json", tmp_path / "work"
    common = TINY + ["--out", str(out), "--work", str(work), "--family", "raft_stereo_tiny"]
    assert abl.main(["--table", "1", "--steps", "3"] + common) == 0
    data = json.loads(out.read_text())
    rows = {r["row"]: r for r in data["rows"]}
    assert set(rows) == {"start", "none", "hard", "soft"}
    for r in rows.values():
        assert r["table"] == 1 and r["setting"] == "target_weak" and r["family"] == "raft_stereo_tiny"
        assert all({"epe", "bad2"} <= set(s) for s in r["seeds"])
    runner = abl.Runner(abl.main.__globals__["argparse"].Namespace(
        family="raft_stereo_tiny", n_train=3, n_test=2, size=(64, 128)))
    train, test = runner.specs("target_weak")
    start = evaluate(load_checkpoint("raft_stereo_tiny-synth"), test.build(), benchmark=None, progress=False)
    assert rows["start"]["seeds"][0]["epe"] == pytest.approx(start["tables"]["all"]["epe"], rel=1e-6)
    # with no filter every weight is 1: the labels' scores are the final teacher's EPE and bad-2
    seed0 = rows["none"]["seeds"][0]
    teacher = load_checkpoint(work / "raft_stereo_tiny" / "target_weak" / "mode-none_s0" / "teacher.safetensors")
    ds = train.build()
    preds = evaluate(teacher, ds, benchmark=None, progress=False, limit=2, keep_predictions=True)["predictions"]
    err = np.concatenate([np.abs(preds[ds[i].name] - ds[i].disp[0].numpy())[ds[i].valid[0].numpy()]
                          for i in range(2)])
    assert seed0["label_epe_kept"] == pytest.approx(float(err.mean()), rel=1e-4)
    assert seed0["wrong_weight_share"] == pytest.approx(float((err > 2).mean()), rel=1e-4)
    assert seed0["mean_weight"] == pytest.approx(1.0)
    assert rows["soft"]["seeds"][0]["wrong_weight_share"] < seed0["wrong_weight_share"]
    assert 0 < rows["soft"]["seeds"][0]["mean_weight"] < 1
    assert np.isfinite(rows["soft"]["seeds"][0]["weights_ause"])

    # the search: the no-filter run of Table 1 again (reused), its change from the start
    assert abl.main(["--table", "search", "--steps", "3", "--presets", "target_weak"] + common) == 0
    found = json.loads(out.read_text())["search"]
    assert [(x["family"], x["target"]) for x in found] == [("raft_stereo_tiny", "target_weak")]
    assert found[0]["no_filter"] == rows["none"]["seeds"]
    assert found[0]["change"]["epe"] == pytest.approx(seed0["epe"] - rows["start"]["seeds"][0]["epe"], abs=1e-4)
    assert found[0]["source"]["epe"] < found[0]["start"]["epe"]  # the shift: the start is worse on the target

    # Table 2 reuses Table 1's soft run (the same config) for its "both" row, and adds its own
    assert abl.main(["--table", "2", "--steps", "3"] + common) == 0
    data = json.loads(out.read_text())
    rows2 = {r["row"]: r for r in data["rows"] if r["table"] == 2}
    assert set(rows2) == {"mrpcf", "ipcf", "both", "lrc", "dde"}
    assert rows2["both"]["seeds"] == rows["soft"]["seeds"]
    assert rows2["lrc"]["seeds"][0]["epe"] != rows2["both"]["seeds"][0]["epe"]
    assert {(v["table"], v["metric"]) for v in data["verdicts"]} == {
        (t, m) for t in (1, 2) for m in ("epe", "bad2", "last epe", "last bad2")}

    # Table 3: a K at least the run's length is the K = never row, listed as not run
    assert abl.main(["--table", "3", "--steps", "12"] + common) == 0
    printed = capsys.readouterr().out
    assert "not run: K=100" in printed and "not run: K=1000" in printed
    rows3 = {r["row"] for r in json.loads(out.read_text())["rows"] if r["table"] == 3}
    assert rows3 == {"K=10", "K=never"}


@pytest.mark.slow
def test_the_recipe_table_runs_adapt_once_per_row_and_seed(tmp_path, capsys):
    """--table recipe on a one-scene folder (a crop of a real scene), adapt shrunk to 2 steps: every
    row, the start and SGBM rows, the student's numbers as adapt's report has them; a second call
    reuses the finished runs."""
    from cststereo import io

    real = abl.Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
    if not real.is_dir():
        pytest.skip("needs ../shared/data/real beside the checkout")
    pytest.importorskip("cv2")
    root, name = tmp_path / "scenes", "mb2001_tsukuba"
    for sub in ("left", "right"):
        (root / sub).mkdir(parents=True)
        io.write_image(root / sub / f"{name}.png", io.read_image(real / sub / f"{name}.png")[:128, :192])
    (root / "disp").mkdir()
    io.write_pfm(root / "disp" / f"{name}.pfm", io.read_disparity(real / "disp" / f"{name}.pfm")[0][:128, :192])
    (root / "splits.json").write_text(json.dumps({"test": [name]}))
    shrink = ("--budget 10 --train-scales 0.75 1 --predict-scale 1 --set steps=2 --set crop=[48,96] "
              "--set batch_size=1 --set select_images=1 --set selection.every=1 --set save_every=1 "
              "--set train_iters=2 --set filters.iters=2")
    out, work = tmp_path / "ablations.json", tmp_path / "work"
    argv = ["--table", "recipe", "--root", str(root), "--seeds", "1", "--threads", "1", "--adapt-args", shrink,
            "--out", str(out), "--work", str(work)]
    assert abl.main(argv) == 0
    rows = {r["row"]: r for r in json.loads(out.read_text())["rows"]}
    assert set(rows) == {"start", "SGBM", "recipe", "none", "hard", "K=20", "K=50", "anchors alone"}
    assert all(r["table"] == "recipe" and r["setting"] == "real test" for r in rows.values())
    adapt = {m["method"]: m for m in json.loads((work / "recipe" / "anchors-alone_s0" / "metrics.json").read_text())["metrics"]}
    assert rows["anchors alone"]["seeds"][0]["epe"] == adapt["CST student"]["EPE px"]
    assert rows["SGBM"]["seeds"][0]["epe"] == adapt["SGBM (OpenCV)"]["EPE px"]
    saved = json.loads((work / "recipe" / "none_s0" / "selftrain" / "config.json").read_text())
    assert saved["filters"]["mode"] == "none" and saved["anchor"]["method"] == "sgbm"
    assert json.loads((work / "recipe" / "anchors-alone_s0" / "selftrain" / "config.json").read_text())["anchor"]["fill"] == "none"
    capsys.readouterr()
    assert abl.main(argv) == 0  # every run is found made: adapt prints nothing
    assert "the self-training ran" not in capsys.readouterr().out
