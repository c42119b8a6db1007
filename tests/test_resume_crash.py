"""Crash-proof resume: a selftrain run SIGKILLed after a checkpoint and again in the middle of
writing one, or left with a damaged last trainer state, resumes to the uninterrupted numbers."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from cststereo.cli import main
from cststereo.engine.trainer import saved_step

ARGS = ["selftrain", "--init", "raft_stereo_tiny-synth", "--unlabelled", "synthetic", "--data", "preset=target_weak",
        "--data", "n=3", "--data", "size=[48,80]", "--no-progress", "--threads", "1"]
for _k, _v in {"steps": 4, "batch_size": 2, "crop": "[32,64]", "train_iters": 2, "filters.iters": 3,
               "filters.filter": "ipcf", "ema_every": 1, "ema_decay": 0.5, "save_every": 1, "log_every": 1,
               "select": "last", "lr": 1e-3}.items():
    ARGS += ["--set", f"{_k}={_v}"]
# In the child: the first trainer-state save writes half of its bytes, then the process SIGKILLs itself.
KILL_MID_SAVE = """
import io, os, signal, sys, torch
real = torch.save
def save(obj, f, *a, **k):
    if isinstance(obj, dict) and "optimizer" in obj:
        buf = io.BytesIO(); real(obj, buf, *a, **k); data = buf.getvalue()
        f.write(data[: len(data) // 2]); f.flush(); os.fsync(f.fileno())
        os.kill(os.getpid(), signal.SIGKILL)
    return real(obj, f, *a, **k)
torch.save = save
from cststereo.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _losses(out):
    rows = [json.loads(x) for x in open(Path(out) / "log.jsonl")]
    losses = [(r["step"], r["loss"]) for r in rows if "loss" in r]
    assert len(losses) == len({s for s, _ in losses}), "a step was logged twice"
    return dict(losses)


def _weights(out):
    state = torch.load(Path(out) / "trainer_state.pt", weights_only=True)
    return state["model"], state["extra"]["ema"]["module"]


def _same(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "run"
    assert main([*ARGS, "--out", str(out)]) == 0
    return _losses(out), _weights(out)


def _child(args, code=None):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-c", code, *args] if code else [sys.executable, "-m", "cststereo", *args]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def test_sigkill_after_a_checkpoint_and_mid_save_resumes_exactly(tmp_path, reference):
    out = tmp_path / "run"
    # 1. SIGKILL from outside as soon as the first checkpoint is on disk
    proc = _child([*ARGS, "--out", str(out)])
    deadline = time.time() + 120
    while not (out / "trainer_state.pt").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    first = saved_step(out)
    assert first is not None and 1 <= first < 4
    # 2. resume; killed while writing the next trainer state (after the student/teacher exports)
    proc = _child([*ARGS[:1], "--out", str(out), "--resume", "--no-progress", "--threads", "1"], KILL_MID_SAVE)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == -signal.SIGKILL, err[-2000:]
    partial = [p for p in out.iterdir() if p.name.startswith(".trainer_state.pt.tmp")]
    assert partial and partial[0].stat().st_size > 0
    from cststereo.models import read_checkpoint_metadata

    assert read_checkpoint_metadata(out / "student.safetensors")["step"] == first + 1  # newer than the state
    assert saved_step(out) == first
    # 3. resume to the end: the same losses and bit-identical student and teacher
    assert main([*ARGS[:1], "--out", str(out), "--resume", "--no-progress", "--threads", "1"]) == 0
    assert not [p for p in out.iterdir() if ".tmp" in p.name]
    losses, (student, teacher) = reference
    assert _losses(out) == losses
    got_s, got_t = _weights(out)
    assert _same(got_s, student) and _same(got_t, teacher)


def test_corrupt_last_state_falls_back_to_previous_with_a_warning(tmp_path, reference, capsys):
    from cststereo.config import from_dict
    from cststereo.engine.selftrain import SelfTrainConfig, selftrain

    out = tmp_path / "run"
    assert main([*ARGS, "--out", str(tmp_path / "cfg"), "--print-config"]) == 0
    cfg = from_dict(SelfTrainConfig, json.loads(capsys.readouterr().out))
    selftrain(cfg, out, progress=False, tensorboard=False, stop_after=2)
    assert saved_step(out) == 2 and (out / "trainer_state.prev.pt").exists()
    data = (out / "trainer_state.pt").read_bytes()
    (out / "trainer_state.pt").write_bytes(data[: len(data) // 3])  # a partial last state
    with pytest.warns(UserWarning, match=r"trainer_state\.pt is unreadable.*trainer_state\.prev\.pt \(step 1\)"):
        assert main([*ARGS[:1], "--out", str(out), "--resume", "--no-progress", "--threads", "1"]) == 0
    losses, (student, teacher) = reference
    assert _losses(out) == losses
    got_s, got_t = _weights(out)
    assert _same(got_s, student) and _same(got_t, teacher)
    # both damaged: a clear error naming both files
    (out / "trainer_state.pt").write_bytes(b"junk")
    (out / "trainer_state.prev.pt").write_bytes(b"junk")
    assert main([*ARGS[:1], "--out", str(out), "--resume", "--set", "steps=6"]) == 1
    err = capsys.readouterr().err
    assert "trainer_state.pt" in err and "trainer_state.prev.pt" in err and "Traceback" not in err


def test_resume_of_a_run_saved_before_the_new_keys_is_accepted(tmp_path):
    """config.json of runs saved in the flat layout before amp / max_nonfinite_in_a_row /
    compile_teacher / select_tolerance / schedule_pad / freeze_bn / mask_out_of_view /
    anchor_uniqueness / volume_max_disp existed still resumes (select_tolerance and
    max_nonfinite_in_a_row with any value now, the others with their old behaviour only)."""
    from cststereo.config import replace, to_dict
    from cststereo.engine.selftrain import SelfTrainConfig
    from cststereo.engine.selftrain_config import FLAT_ALIASES
    from cststereo.engine.trainer import check_resume_config
    from cststereo.errors import ConfigError

    base = SelfTrainConfig.build(init="x")
    cfg = to_dict(base)
    flat = {k: v for k, v in cfg.items() if k not in ("data", "teacher", "anchor", "selection")}
    flat["augment"] = {k: v for k, v in cfg["augment"].items() if k != "enabled"}
    for key, dotted in FLAT_ALIASES.items():  # the layout before the config was grouped
        group, sub = dotted.split(".")
        flat[key] = cfg[group][sub]
    old = {k: v for k, v in flat.items()
           if k not in ("amp", "max_nonfinite_in_a_row", "compile_teacher", "select_tolerance",
                        "schedule_pad", "freeze_bn", "mask_out_of_view", "anchor_uniqueness",
                        "volume_max_disp")}
    (tmp_path / "config.json").write_text(json.dumps(old))
    up = SelfTrainConfig.upgrade_dict

    def check(over):
        return check_resume_config(tmp_path, to_dict(replace(base, over)), up)

    assert check({}) == up(old)
    assert check({"max_nonfinite_in_a_row": 3}) == up(old)  # may change
    assert check({"select_tolerance": 0.0}) == up(old)
    with pytest.raises(ConfigError, match=r"teacher.compile \(False saved, True now\)"):
        check({"compile_teacher": True})
    with pytest.raises(ConfigError, match=r"schedule_pad \('<absent>' saved, 0 now\)"):
        check({"schedule_pad": 0})
    with pytest.raises(ConfigError, match=r"freeze_bn \('<absent>' saved, True now\)"):
        check({"freeze_bn": True})
    with pytest.raises(ConfigError, match=r"mask_out_of_view \('<absent>' saved, True now\)"):
        check({"mask_out_of_view": True})
    with pytest.raises(ConfigError, match=r"anchor.uniqueness \(10 saved, 30 now\)"):
        check({"anchor.uniqueness": 30})
    with pytest.raises(ConfigError, match=r"volume_max_disp \('<absent>' saved, 192 now\)"):
        check({"volume_max_disp": 192})
    with pytest.raises(ConfigError, match=r"amp \('<absent>' saved, 'bf16' now\)"):
        check({"amp": "bf16"})
    with pytest.raises(ConfigError, match=r"teacher.ema_every \(100 saved, 5 now\)"):
        check({"ema_every": 5})


def test_resume_alone_gives_a_key_the_saved_run_lacks_the_value_it_ran_with(tmp_path, monkeypatch):
    """``--resume`` without a recipe rebuilds the saved config: a key added after the run was saved
    takes the value such runs ran with (ADDED_KEYS), not today's default, so that changing a
    default never makes an old run refuse to resume or resume with another recipe."""
    from cststereo.commands._common import resume_alone_config
    from cststereo.config import to_dict
    from cststereo.engine import trainer
    from cststereo.engine.selftrain import SelfTrainConfig
    from cststereo.engine.trainer import check_resume_config

    saved = {k: v for k, v in to_dict(SelfTrainConfig.build(init="x")).items() if k not in ("schedule_pad", "freeze_bn")}
    (tmp_path / "config.json").write_text(json.dumps(saved))
    # pretend such runs ran with values other than today's defaults (100, False)
    monkeypatch.setitem(trainer.ADDED_KEYS, "schedule_pad", 7)
    monkeypatch.setitem(trainer.ADDED_KEYS, "freeze_bn", True)
    cfg = resume_alone_config(SelfTrainConfig, str(tmp_path))
    assert (cfg.schedule_pad, cfg.freeze_bn) == (7, True)
    check_resume_config(tmp_path, to_dict(cfg))  # and the resume check accepts it


def test_resume_of_a_state_saved_before_it_held_the_weights(tmp_path, reference, capsys):
    """Trainer states of older runs (no weights, selector or counters inside) resume from the
    exported student.safetensors and best_student.json as before, to the same numbers."""
    from cststereo.config import from_dict
    from cststereo.engine.selftrain import SelfTrainConfig, selftrain

    assert main([*ARGS, "--out", str(tmp_path / "cfg"), "--print-config"]) == 0
    cfg = from_dict(SelfTrainConfig, json.loads(capsys.readouterr().out))
    out = tmp_path / "run"
    selftrain(cfg, out, progress=False, tensorboard=False, stop_after=2)
    state = torch.load(out / "trainer_state.pt", weights_only=True)
    old = {k: v for k, v in state.items() if k not in ("model", "nonfinite")}
    old["extra"] = {"ema": state["extra"]["ema"]}
    torch.save(old, out / "trainer_state.pt")
    (out / "trainer_state.prev.pt").unlink()
    assert main([*ARGS[:1], "--out", str(out), "--resume", "--no-progress", "--threads", "1"]) == 0
    losses, (student, teacher) = reference
    assert _losses(out) == losses
    got_s, got_t = _weights(out)
    assert _same(got_s, student) and _same(got_t, teacher)
