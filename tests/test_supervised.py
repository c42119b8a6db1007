"""Supervised training end to end on tiny synthetic data: learning, resume, EMA, CLI."""
import json

import pytest
import torch

from cststereo.config import replace
from cststereo.engine.batches import DatasetSpec, StepBatches
from cststereo.engine.supervised import AugmentConfig, TrainConfig, build_transform, get_preset, train
from cststereo.errors import ConfigError
from cststereo.models import load_checkpoint, read_checkpoint_metadata

DATA = DatasetSpec("synthetic", {"preset": "source", "n": 8, "size": [48, 96], "seed": 0})


def _cfg(**kw):
    cfg = TrainConfig(model="raft_stereo_tiny", datasets=(DATA,), batch_size=2, steps=4, lr=2e-4,
                      train_iters=2, augment=AugmentConfig(crop=(32, 64), min_log2_scale=-0.1, max_log2_scale=0.1),
                      save_every=2, log_every=1, ema_decay=0.9)
    return replace(cfg, kw) if kw else cfg


def _sd(path):
    return load_checkpoint(path).state_dict()


def test_resume_is_exact_and_ema_is_saved(tmp_path):
    cfg = _cfg()
    full = train(cfg, tmp_path / "a", progress=False, tensorboard=False)
    train(cfg, tmp_path / "b", progress=False, tensorboard=False, stop_after=2)
    assert read_checkpoint_metadata(tmp_path / "b" / "last.safetensors")["step"] == 2
    resumed = train(cfg, tmp_path / "b", resume=True, progress=False, tensorboard=False)
    a, b = _sd(full), _sd(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)
    ea, eb = _sd(tmp_path / "a" / "ema.safetensors"), _sd(tmp_path / "b" / "ema.safetensors")
    assert all(torch.equal(ea[k], eb[k]) for k in ea)
    assert any(not torch.equal(ea[k], a[k]) for k in a if a[k].is_floating_point())
    meta = read_checkpoint_metadata(full)
    assert meta["model"] == "raft_stereo_tiny" and meta["step"] == 4
    assert meta["extra"]["train_config"]["batch_size"] == 2


def test_resume_with_another_config_is_refused(tmp_path):
    train(_cfg(steps=2), tmp_path / "r", progress=False, tensorboard=False)
    with pytest.raises(ConfigError, match="config differs"):
        train(_cfg(steps=2, lr=1e-3), tmp_path / "r", resume=True, progress=False, tensorboard=False)


def test_a_fresh_run_into_a_folder_holding_a_run_replaces_it(tmp_path):
    """resume=False into a folder with another run: that run's files go first (with a warning
    naming its step), so the log holds the new run's steps once and a later resume continues the
    new run, not the old one; other files in the folder stay."""
    out = tmp_path / "r"
    train(_cfg(steps=4, lr=1e-3), out, progress=False, tensorboard=False)
    (out / "notes.txt").write_text("mine")
    with pytest.warns(UserWarning, match="saved at step 4.*removed"):
        train(_cfg(steps=3), out, progress=False, tensorboard=False, stop_after=2)
    def logged():  # the step of each training row (the end of a call adds a wall_seconds row)
        return [r["step"] for r in map(json.loads, (out / "log.jsonl").read_text().splitlines()) if "loss" in r]

    assert logged() == [1, 2]
    assert (out / "notes.txt").read_text() == "mine"
    resumed = train(_cfg(steps=3), out, resume=True, progress=False, tensorboard=False)
    straight = train(_cfg(steps=3), tmp_path / "s", progress=False, tensorboard=False)
    a, b = _sd(resumed), _sd(straight)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert logged() == [1, 2, 3]


def test_batches_depend_on_step_only():
    ds = DATA.build()
    t = build_transform(_cfg().augment)
    a = StepBatches([ds], [1.0], batch_size=2, transform=t, seed=3, total_steps=10)
    b = StepBatches([ds], [1.0], batch_size=2, transform=t, seed=3, total_steps=10)
    assert torch.equal(a[5]["left"], b[5]["left"]) and torch.equal(a[5]["disp"], b[5]["disp"])
    assert not torch.equal(a[5]["left"], a[6]["left"])
    assert a[5]["left"].shape == (2, 3, 32, 64)


def test_training_fits_a_fixed_batch(tmp_path):
    """The whole supervised path (data, augmentation off, loss, optimiser) fits one pair."""
    from cststereo.engine.evaluate import evaluate

    one = DatasetSpec("synthetic", {"preset": "source", "n": 1, "size": [48, 96], "seed": 4})
    cfg = _cfg(datasets=[{"name": one.name, "kwargs": one.kwargs}], steps=60, batch_size=2, lr=5e-4,
               pct_start=0.1, save_every=60, ema_decay=None, train_iters=3,
               augment={"crop": [48, 96], "min_log2_scale": 0.0, "max_log2_scale": 0.0, "spatial_prob": 0.0,
                        "eraser_prob": 0.0, "asymmetric_prob": 0.0, "brightness": 0.0, "contrast": 0.0,
                        "saturation": [1.0, 1.0], "hue": 0.0})
    torch.manual_seed(cfg.seed)
    from cststereo.models import create_model

    before = evaluate(create_model("raft_stereo_tiny"), one.build(), iters=3, progress=False)["aggregate"]["epe"]
    path = train(cfg, tmp_path / "fit", progress=False, tensorboard=False)
    after = evaluate(load_checkpoint(path), one.build(), iters=3, progress=False)["aggregate"]["epe"]
    assert after < 0.5 * before, (before, after)


def test_init_with_model_kwargs_max_disp_widens_the_loaded_volume(tmp_path):
    """A run that starts from a checkpoint (init) takes its architecture from it; model_kwargs may
    only change a geometry volume's range (max_disp, applied with set_max_disp, so the weights are
    the checkpoint's and the run's checkpoints record the new range). Any other key, or max_disp for
    a model without a volume, is refused instead of silently ignored."""
    from cststereo.engine.supervised import build_model

    shipped = load_checkpoint("selective_igev_tiny-synth")
    wide = shipped.max_disp + 32
    cfg = _cfg(model="selective_igev_tiny", init="selective_igev_tiny-synth", model_kwargs={"max_disp": wide},
               steps=1, save_every=1, train_iters=1, augment={"crop": [64, 128]},
               datasets=[{"name": "synthetic", "kwargs": {"preset": "source", "n": 2, "size": [64, 128]}}])
    model = build_model(cfg, torch.device("cpu"))
    assert model.max_disp == wide
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), shipped.state_dict().values()))
    path = train(cfg, tmp_path / "wide", progress=False, tensorboard=False)
    assert load_checkpoint(path).max_disp == wide
    with pytest.raises(ConfigError, match=r"model_kwargs \['hidden_dims'\] cannot change a model loaded from init"):
        build_model(replace(cfg, {"model_kwargs": {"max_disp": wide, "hidden_dims": [32]}}), torch.device("cpu"))
    with pytest.raises(ConfigError, match="is for models with a volume"):
        build_model(_cfg(init="raft_stereo_tiny-synth", model_kwargs={"max_disp": 192}), torch.device("cpu"))


def test_train_cli_print_config_and_unknown_key(capsys):
    from cststereo.cli import main

    assert main(["train", "--preset", "tiny-synth", "--out", "unused", "--print-config", "--set", "steps=7"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 7
    assert main(["train", "--preset", "tiny-synth", "--out", "unused", "--set", "stepz=7"]) == 1
    assert "stepz" in capsys.readouterr().err
    assert get_preset("tiny-synth").model == "raft_stereo_tiny"
