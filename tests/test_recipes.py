"""The recipe table: every preset listed where a user looks, each one's first 20 steps' losses as
before the config was grouped, and runs saved with the earlier flat config still resuming."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cststereo.config import from_dict, replace, to_dict
from cststereo.engine import recipes
from cststereo.engine.selftrain import selftrain
from cststereo.engine.selftrain_config import FLAT_ALIASES, SelfTrainConfig
from cststereo.errors import ConfigError

FIXTURES = Path(__file__).parent / "fixtures"
REPO = Path(__file__).resolve().parents[1]
# every recipe shrunk to a CPU test (small synthetic images, small crops, batch 2, few
# iterations), everything else as the recipe has it; the flat keys of the earlier config, so
# that the aliases are exercised too
SYN = [{"name": "synthetic", "kwargs": {"preset": "target_weak", "n": 3, "size": [56, 96], "seed": 5}, "weight": 1.0}]
SHRINK = {"datasets": SYN, "val_dataset": None, "val_every": 0, "batch_size": 2, "crop": [48, 80],
          "train_iters": 2, "filters.iters": 3, "select_images": 2, "log_every": 1}


def _shrunk(name: str) -> SelfTrainConfig:
    """The config the fixture's losses were computed with for ``name``."""
    over = dict(SHRINK)
    if name == "paper":  # the full RAFT-Stereo from the authors' weights is a GPU job: the tiny one
        over.update(init="raft_stereo_tiny-synth", model=None)
    return replace(recipes.get_preset(name), over)


def _losses(cfg: SelfTrainConfig, out: Path, steps: int = 20) -> list[float]:
    selftrain(cfg, out, progress=False, tensorboard=False, stop_after=steps)
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    return [r["loss"] for r in rows if "loss" in r]


def test_the_fixture_covers_every_recipe():
    want = json.loads((FIXTURES / "recipe_losses.json").read_text())
    assert set(want) == set(recipes.RECIPES), (
        "a recipe was added or renamed: its first 20 steps' losses belong in tests/fixtures/recipe_losses.json")


@pytest.mark.parametrize("name", sorted(recipes.RECIPES))
def test_every_recipe_gives_the_first_20_losses_of_before(name, tmp_path):
    """Computed by the code before the recipes moved into one table and the config was grouped
    (real-wide's checks since start at half the run: no loss changes). A recipe changed on
    purpose gets its entry recomputed, with its change named here."""
    pytest.importorskip("cv2")
    torch.set_num_threads(1)
    want = json.loads((FIXTURES / "recipe_losses.json").read_text())[name]
    got = _losses(_shrunk(name), tmp_path / "run")
    assert len(got) == len(want) == 20
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


def test_a_run_saved_with_the_flat_config_resumes(tmp_path):
    """A config.json of the earlier flat layout: the run continues with ``--resume`` alone, its
    config is read in groups, and its 6 steps' losses are those of the earlier code's run."""
    pytest.importorskip("cv2")
    torch.set_num_threads(1)
    old = json.loads((FIXTURES / "flat_run.json").read_text())
    cfg = from_dict(SelfTrainConfig, old["config"])
    assert cfg.teacher.ema_every == "never" and cfg.anchor.method == "sgbm" and cfg.anchor.uniqueness == 20
    assert cfg.teacher.max_pixels == 5000 and cfg.selection.images == 2 and cfg.augment.enabled is False
    run = tmp_path / "run"
    first = _losses(cfg, run, steps=4)
    (run / "config.json").write_text(json.dumps(old["config"]))  # as the earlier version saved it
    r = subprocess.run([sys.executable, "-m", "cststereo", "selftrain", "--out", str(run), "--resume",
                        "--no-progress", "--threads", "1"], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    losses = [x["loss"] for x in rows if "loss" in x]
    assert losses[:4] == first and len(losses) == 6
    np.testing.assert_allclose(losses, old["losses"], rtol=0, atol=1e-5)
    saved = json.loads((run / "config.json").read_text())  # saved again, grouped
    assert saved["anchor"]["uniqueness"] == 20 and "anchor_uniqueness" not in saved
    assert from_dict(SelfTrainConfig, saved) == cfg
    # a changed value is still refused, in the grouped key's name
    r = subprocess.run([sys.executable, "-m", "cststereo", "selftrain", "--out", str(run), "--resume",
                        "--set", "anchor_uniqueness=30", "--set", "steps=8"], capture_output=True, text=True)
    assert r.returncode != 0 and "anchor.uniqueness (20 saved, 30 now)" in r.stderr


def test_flat_keys_are_aliases_of_the_grouped_ones():
    base = SelfTrainConfig()
    flat = {"ema_every": 7, "ema_decay": 0.9, "select_images": 3, "select": "last", "anchor": "sgbm",
            "anchor_weight": 2.0, "anchor_uniqueness": 30, "strong_augment": False, "teacher_input": "crop",
            "val_scale": 1.5, "compile_teacher": True, "teacher_max_pixels": 8000, "select_tolerance": 0.1}
    grouped = {FLAT_ALIASES[k]: v for k, v in flat.items()}
    a, b = replace(base, flat), replace(base, grouped)
    assert a == b == SelfTrainConfig.build(**flat)
    # a flat dict read as a saved config.json of the earlier version: it ran without teacher.precompute
    assert from_dict(SelfTrainConfig, flat) == replace(a, {"teacher.precompute": False})
    assert (b.teacher.ema_every, b.teacher.ema_decay, b.selection.images, b.selection.rule) == (7, 0.9, 3, "last")
    assert (b.anchor.method, b.anchor.weight, b.anchor.uniqueness) == ("sgbm", 2.0, 30)
    assert (b.augment.enabled, b.teacher.input, b.data.val_scale, b.teacher.compile) == (False, "crop", 1.5, True)
    assert b.tolerance == 0.1 and replace(base, {"anchor": "sgbm"}).tolerance == 0.01
    assert set(to_dict(b)) == {f for f in to_dict(base)}  # grouped: no flat key comes back
    assert not set(FLAT_ALIASES) - {"anchor"} & set(to_dict(b))
    with pytest.raises(ConfigError, match="unknown config key 'anchor.uniquenes'.*allowed: fill, method, uniqueness, weight"):
        replace(base, {"anchor.uniquenes": 3})
    with pytest.raises(ConfigError, match="anchor.uniqueness is SGBM's uniqueness ratio"):
        replace(base, {"anchor_uniqueness": 101})


def test_every_preset_is_listed_in_the_help_the_docs_and_the_readme():
    from cststereo.cli import build_parser

    help_text = " ".join(build_parser()._subparsers._group_actions[0].choices["selftrain"].format_help().split())
    table = recipes.markdown_table()
    doc = (REPO / "docs" / "recipes.md").read_text()
    assert table in doc, "docs/recipes.md is stale: paste `cststereo selftrain --list-presets` into it"
    readme = (REPO / "README.md").read_text()
    assert "docs/recipes.md" in readme
    for name, r in recipes.RECIPES.items():
        assert f" {name} " in help_text and " ".join(r.summary.split()) in help_text, name
        assert f"`{name}`" in table and f"| `{name}` | {r.summary} |" in table
        assert name in readme, name
    r = subprocess.run([sys.executable, "-m", "cststereo", "selftrain", "--list-presets"], capture_output=True,
                       text=True)
    assert r.returncode == 0 and r.stdout.strip() == table


def test_a_preset_sets_its_own_scales(tmp_path):
    """``--preset real-wide`` without --scale self-trains at the recipe's scales (1 and 1.5); an
    explicit --scale wins."""
    folder = tmp_path / "pairs"
    for side in ("left", "right"):
        (folder / side).mkdir(parents=True)
    def cfg_of(*extra):
        r = subprocess.run([sys.executable, "-m", "cststereo", "selftrain", "--preset", "real-wide", "--unlabelled",
                            "folder", "--root", str(folder), "--out", str(tmp_path / "o"), "--print-config", *extra],
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout), r.stderr
    cfg, err = cfg_of()
    assert [d["kwargs"]["scale"] for d in cfg["data"]["datasets"]] == [1.0, 1.5]
    assert "self-trains at --scale 1 1.5 and its students predict at --scale 1.5" in err
    cfg, _ = cfg_of("--scale", "1")
    assert [d["kwargs"]["scale"] for d in cfg["data"]["datasets"]] == [1.0]
