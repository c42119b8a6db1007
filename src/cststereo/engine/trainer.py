"""The training loop: short, generic, extended by hooks.

The loop knows nothing of stereo: a ``step_fn(step) -> (loss, logs)`` computes the loss of
one optimiser step (it draws its own batch deterministically from the step index, which is
what makes ``--resume`` exact), and hooks do everything else.
"""
from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Callable, Sequence

import torch

from cststereo.errors import ConfigError, CSTStereoError
from cststereo.engine.hooks import Hook

StepFn = Callable[[int], "tuple[torch.Tensor, dict[str, float]]"]


def make_optimizer(params, *, lr: float, weight_decay: float, total_steps: int,
                   pct_start: float = 0.01, eps: float = 1e-8, optimizer: str = "adamw",
                   schedule: str = "onecycle", epoch_steps: int = 500):
    """Optimiser and per-step schedule.

    Default: AdamW + linear one-cycle (the RAFT-Stereo recipe; it schedules over steps + 100).
    ``optimizer="adam"`` takes Adam (weight_decay as its L2 term); ``schedule="crestereo"`` the
    CREStereo authors' per-epoch rule (:func:`crestereo_lr_factor`, ``epoch_steps`` steps an epoch).
    """
    if optimizer not in ("adamw", "adam") or schedule not in ("onecycle", "crestereo"):
        raise ConfigError(f"optimizer must be adamw or adam and schedule onecycle or crestereo, "
                          f"got {optimizer!r} / {schedule!r}")
    cls = torch.optim.AdamW if optimizer == "adamw" else torch.optim.Adam
    opt = cls(params, lr=lr, weight_decay=weight_decay, eps=eps)
    if schedule == "crestereo":
        if epoch_steps < 1:
            raise ConfigError(f"epoch_steps must be >= 1, got {epoch_steps}")
        n_epochs = total_steps / epoch_steps
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda step: crestereo_lr_factor(step // epoch_steps + 1, n_epochs))
        return opt, sched
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=lr, total_steps=total_steps + 100, pct_start=pct_start,
        cycle_momentum=False, anneal_strategy="linear")
    return opt, sched


def crestereo_lr_factor(epoch: float, n_epochs: float, warm_up: float = 0.02, const_range: float = 0.6,
                        min_rate: float = 0.05) -> float:
    """lr / base lr in epoch ``epoch`` (1-based) of ``n_epochs`` (megvii CREStereo train.py):
    linear warm-up from ``min_rate`` over the first 2 %, constant until 60 %, then linear decay
    reaching ``min_rate`` at the last epoch. Clamped to [min_rate, 1] (the authors' line goes
    below ``min_rate`` past the last epoch, e.g. in a last partial epoch)."""
    if epoch <= n_epochs * warm_up:
        rate = (1 - min_rate) / (n_epochs * warm_up) * epoch + min_rate
    elif epoch <= n_epochs * const_range:
        rate = 1.0
    else:
        rate = ((min_rate - 1) / ((1 - const_range) * n_epochs) * epoch
                + (1 - min_rate * const_range) / (1 - const_range))
    return min(1.0, max(min_rate, rate))


class Trainer:
    """Runs ``total_steps`` optimiser steps of ``step_fn`` with gradient clipping and hooks.

    ``state`` is a dict of extra objects with ``state_dict``/``load_state_dict`` (for example the
    EMA teacher) saved with the trainer state for an exact resume.
    """

    def __init__(self, model: torch.nn.Module, optimizer, scheduler, step_fn: StepFn, *,
                 total_steps: int, grad_clip: float | None = 1.0, hooks: Sequence[Hook] = (),
                 extra_state: dict | None = None):
        self.model = model
        self.optimizer = optimizer
        self.scheduler = scheduler
        self.step_fn = step_fn
        self.total_steps = int(total_steps)
        self.grad_clip = grad_clip
        self.hooks = list(hooks)
        self.extra_state = dict(extra_state or {})
        self.step = 0
        self.stop_requested = False

    def fit(self) -> int:
        for h in self.hooks:
            h.on_start(self)
        try:
            while self.step < self.total_steps and not self.stop_requested:
                logs = self._one_step(self.step)
                self.step += 1
                for h in self.hooks:
                    h.after_step(self, self.step, logs)
        finally:
            for h in self.hooks:
                h.on_end(self)
        return self.step

    def _one_step(self, step: int) -> dict[str, float]:
        t0 = time.perf_counter()
        self.model.train()
        loss, logs = self.step_fn(step)
        if not torch.isfinite(loss):
            raise CSTStereoError(
                f"loss is {float(loss.detach())} at step {step}: training diverged; lower the learning rate "
                "or check the input data for NaN/inf")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        logs = {k: float(v) for k, v in logs.items()}
        logs["loss"] = float(loss.detach())
        logs["lr"] = float(self.scheduler.get_last_lr()[0])
        logs["step_time"] = time.perf_counter() - t0
        return logs

    # -- exact resume -------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "step": self.step,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "extra": {k: v.state_dict() for k, v in self.extra_state.items()},
        }

    def load_state_dict(self, state: dict) -> None:
        self.step = int(state["step"])
        self.optimizer.load_state_dict(state["optimizer"])
        sched = dict(state["scheduler"])
        stretched = "total_steps" in sched and getattr(self.scheduler, "total_steps", None) not in (
            None, sched["total_steps"]) and self.scheduler.total_steps >= int(sched.get("last_epoch", 0))
        if stretched:  # a resume with more (or fewer) steps: the schedule of the new total, same position
            for key in ("total_steps", "_schedule_phases"):
                if key in sched:
                    sched[key] = getattr(self.scheduler, key)
        self.scheduler.load_state_dict(sched)
        if stretched:
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                lrs = self.scheduler.get_lr()
            for group, lr in zip(self.optimizer.param_groups, lrs):
                group["lr"] = lr
            self.scheduler._last_lr = list(lrs)
        for k, v in state.get("extra", {}).items():
            if k not in self.extra_state:
                raise CSTStereoError(f"resume state has {k!r} that this run does not use")
            self.extra_state[k].load_state_dict(v)


def atomic_torch_save(obj, path: str | os.PathLike) -> None:
    """torch.save to a temporary file in the same folder, then rename: never a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_trainer_state(path: str | os.PathLike) -> dict:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as exc:
        raise CSTStereoError(f"cannot read trainer state {path}: {exc}; it may be corrupt, "
                             "resume from an earlier run directory or start afresh") from None


# Files a training run writes into its directory (``--overwrite`` removes them, every top-level
# ``*.safetensors`` too); a directory holding any of RUN_MARKERS holds a run.
RUN_MARKERS = ("config.json", "trainer_state.pt", "log.jsonl")
RUN_FILES = RUN_MARKERS + ("best_student.json",)
# Config keys a resume may change: the length of the run and where it runs.
RESUME_MAY_CHANGE = ("steps", "device")


def config_diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two (nested) config dicts, sorted."""
    out = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key, "<absent>"), b.get(key, "<absent>")
        if isinstance(va, dict) and isinstance(vb, dict):
            out += config_diff(va, vb, f"{prefix}{key}.")
        elif va != vb:
            out.append(prefix + key)
    return out


def holds_run(out: Path) -> bool:
    """True when ``out`` holds the files of a training run (config, log or trainer state)."""
    out = Path(out)
    return out.is_dir() and any((out / name).exists() for name in RUN_MARKERS)


def saved_step(out: Path) -> int | None:
    """The step of the trainer state saved in ``out`` (None when there is none)."""
    path = Path(out) / "trainer_state.pt"
    if not path.exists():
        return None
    return int(load_trainer_state(path)["step"])


def clear_run_dir(out: Path) -> list[str]:
    """Remove the files of a run from ``out`` (config, log, trainer state, checkpoints, TensorBoard
    logs); other files are kept. Returns the names removed."""
    import shutil

    out = Path(out)
    removed = []
    if not out.is_dir():
        return removed
    for p in sorted(out.iterdir()):
        run_file = p.name in RUN_FILES or p.suffix == ".safetensors" or p.name.startswith(".trainer_state.pt.tmp")
        if p.is_file() and run_file:
            p.unlink()
            removed.append(p.name)
        elif p.is_dir() and p.name == "tensorboard":
            shutil.rmtree(p)
            removed.append(p.name)
    return removed


def check_resume_config(out: Path, cfg_dict: dict) -> dict:
    """Compare ``cfg_dict`` with the config saved in ``out``; returns the saved one.

    Only ``steps`` (to extend or shorten the run) and ``device`` may differ; any other difference
    is refused with the keys that differ, since the run would not continue exactly.
    """
    import json

    path = Path(out) / "config.json"
    if not path.exists():
        raise ConfigError(f"--resume: no config.json in {out}; run without --resume to start")
    saved = json.loads(path.read_text())
    keys = [k for k in config_diff(saved, cfg_dict) if k not in RESUME_MAY_CHANGE]
    if keys:
        shown = ", ".join(f"{k} ({_lookup(saved, k)!r} saved, {_lookup(cfg_dict, k)!r} now)" for k in keys[:6])
        more = f" and {len(keys) - 6} more" if len(keys) > 6 else ""
        raise ConfigError(f"--resume: the config differs from the one saved in {path} in {shown}{more}; "
                          "only steps and device may change on a resume (give --resume without other "
                          "options to continue with the saved config)")
    return saved


def _lookup(d: dict, dotted: str):
    for part in dotted.split("."):
        if not isinstance(d, dict) or part not in d:
            return "<absent>"
        d = d[part]
    return d


def prepare_run_dir(out: Path, cfg_dict: dict, resume: bool) -> Path:
    """Check (resume) or write (fresh run) ``out/config.json``; returns the trainer-state path.

    A resume needs the saved trainer state and the same config, except ``steps`` (a run may be
    extended) and ``device``; anything else would not continue the run exactly, so it is refused
    naming the keys that differ. The config of a resume is saved again (its steps may be new).
    """
    import json

    state_path = out / "trainer_state.pt"
    if resume:
        if not state_path.exists():
            raise ConfigError(f"--resume: no trainer state in {out}; run without --resume to start")
        check_resume_config(out, cfg_dict)
    (out / "config.json").write_text(json.dumps(cfg_dict, indent=2))
    return state_path


def is_finite_number(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)
