"""The training loop: short, generic, extended by hooks.

The loop knows nothing of stereo: a ``step_fn(step) -> (loss, logs)`` computes the loss of
one optimiser step (it draws its own batch deterministically from the step index, which is
what makes ``--resume`` exact), and hooks do everything else.

A step whose loss or gradient is not finite changes nothing: the optimiser step is skipped
(hooks see ``logs["skipped"] == 1``, so the EMA does not move either), the skip is counted
(``nonfinite_total``) and the run stops with :class:`NonFiniteError` only after
``max_nonfinite_in_a_row`` consecutive skips.
"""
from __future__ import annotations

import math
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal, Sequence

import torch

from cststereo.errors import ConfigError, CSTStereoError
from cststereo.engine.distributed import SINGLE, Dist
from cststereo.engine.hooks import Hook

StepFn = Callable[[int], "tuple[torch.Tensor, dict[str, float]]"]


class NonFiniteError(CSTStereoError):
    """Too many consecutive steps with a non-finite loss or gradient."""


@dataclass(frozen=True)
class OptimConfig:
    """The optimiser fields that ``train`` and ``selftrain`` share (same ``--set`` keys in both).

    max_nonfinite_in_a_row: consecutive skipped (non-finite) steps after which the run stops.
    amp: ``bf16`` runs the trained model's forward pass under bf16 autocast (losses in float32).
    schedule_pad: the one-cycle schedule runs over ``steps + schedule_pad`` steps (the RAFT-Stereo
    recipe's 100, negligible in a long run); the lr at the last step is then about ``lr * schedule_pad /
    (steps + schedule_pad)``, half the peak in a 100-step run; 0 decays it to zero at the last step.
    """

    lr: float = 2e-4
    weight_decay: float = 1e-5
    pct_start: float = 0.01
    grad_clip: float = 1.0
    max_nonfinite_in_a_row: int = 10
    amp: Literal["none", "bf16"] = "none"
    schedule_pad: int = 100

    def __post_init__(self) -> None:
        if self.max_nonfinite_in_a_row < 1:
            raise ConfigError(f"max_nonfinite_in_a_row must be >= 1, got {self.max_nonfinite_in_a_row}")
        if self.schedule_pad < 0:
            raise ConfigError(f"schedule_pad must be >= 0, got {self.schedule_pad}")

    def build_optimizer(self, params, total_steps: int, **kwargs):
        """:func:`make_optimizer` with these fields over ``total_steps`` (``kwargs``: its other options)."""
        return make_optimizer(params, lr=self.lr, weight_decay=self.weight_decay, total_steps=total_steps,
                              pct_start=self.pct_start, pad=self.schedule_pad, **kwargs)

    def autocast(self, device: torch.device):
        """The autocast context of the trained model's forward pass."""
        return torch.autocast(device.type, dtype=torch.bfloat16, enabled=self.amp == "bf16")


def make_optimizer(params, *, lr: float, weight_decay: float, total_steps: int,
                   pct_start: float = 0.01, eps: float = 1e-8, optimizer: str = "adamw",
                   schedule: str = "onecycle", epoch_steps: int = 500, pad: int = 100):
    """Optimiser and per-step schedule.

    Default: AdamW + linear one-cycle over ``total_steps + pad`` steps (the RAFT-Stereo recipe's
    pad is 100; with 0 the lr reaches zero at the last step).
    ``optimizer="adam"`` takes Adam (weight_decay as its L2 term); ``schedule="crestereo"`` the
    CREStereo authors' per-epoch rule (:func:`crestereo_lr_factor`, ``epoch_steps`` steps an epoch).
    """
    if optimizer not in ("adamw", "adam") or schedule not in ("onecycle", "crestereo"):
        raise ConfigError(f"optimizer must be adamw or adam and schedule onecycle or crestereo, "
                          f"got {optimizer!r} / {schedule!r}")
    cls = torch.optim.AdamW if optimizer == "adamw" else torch.optim.Adam
    opt = cls(params, lr=lr, weight_decay=weight_decay, eps=eps)
    if schedule == "crestereo":
        if pad != 100:
            raise ConfigError(f"schedule_pad applies to the onecycle schedule only, not schedule=crestereo "
                              f"(got {pad}); leave it at 100")
        if epoch_steps < 1:
            raise ConfigError(f"epoch_steps must be >= 1, got {epoch_steps}")
        n_epochs = total_steps / epoch_steps
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda step: crestereo_lr_factor(step // epoch_steps + 1, n_epochs))
        return opt, sched
    return opt, one_cycle(opt, lr=lr, total_steps=total_steps, pct_start=pct_start, pad=pad)


def one_cycle(opt, *, lr: float, total_steps: int, pct_start: float = 0.01, pad: int = 100, at_step: int = 0):
    """The linear one-cycle schedule of :func:`make_optimizer` on ``opt``, advanced to ``at_step``
    (a run whose length changes mid-way: the schedule of the new length from the step it is at)."""
    total = max(total_steps + pad, 3)
    # torch's warm-up phase ends at step pct_start * total - 1; at step 0 or before it divides by
    # zero (e.g. 100 steps, pad 0, pct_start 0.01): then the warm-up takes the first step
    if pct_start * total <= 1:
        pct_start = 2.0 / total
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=lr, total_steps=total, pct_start=pct_start,
        cycle_momentum=False, anneal_strategy="linear")
    with warnings.catch_warnings():  # "scheduler.step() before optimizer.step()"
        warnings.simplefilter("ignore", UserWarning)
        for _ in range(at_step):
            sched.step()
    return sched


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


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The module inside a (Distributed)DataParallel wrapper, else the model itself."""
    wrappers = (torch.nn.parallel.DistributedDataParallel, torch.nn.DataParallel)
    return model.module if isinstance(model, wrappers) else model


class Trainer:
    """Runs ``total_steps`` optimiser steps of ``step_fn`` with gradient clipping and hooks.

    ``extra_state`` is a dict of extra objects with ``state_dict``/``load_state_dict`` (for
    example the EMA teacher) saved with the trainer state for an exact resume; the state holds
    the model's weights too. ``model`` may be wrapped in DistributedDataParallel (``dist``
    then averages the logged values over the ranks; every rank takes the same skip decisions).
    """

    def __init__(self, model: torch.nn.Module, optimizer, scheduler, step_fn: StepFn, *,
                 total_steps: int, grad_clip: float | None = 1.0, hooks: Sequence[Hook] = (),
                 extra_state: dict | None = None, max_nonfinite_in_a_row: int = 10,
                 dist: Dist = SINGLE):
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
        self.max_nonfinite_in_a_row = int(max_nonfinite_in_a_row)
        self.nonfinite_total = 0
        self.nonfinite_in_a_row = 0
        self.dist = dist
        self.phases = None  # a cststereo.engine.phases.Phases: each step is timed as "student steps"

    @property
    def module(self) -> torch.nn.Module:
        """The trained model without its DDP wrapper."""
        return unwrap(self.model)

    def fit(self) -> int:
        for h in self.hooks:
            h.on_start(self)
        try:
            while self.step < self.total_steps and not self.stop_requested:
                if self.phases is None:
                    logs = self._one_step(self.step)
                else:
                    with self.phases("student steps"):
                        logs = self._one_step(self.step)
                self.step += 1
                for h in self.hooks:
                    h.after_step(self, self.step, logs)
                if self.nonfinite_in_a_row >= self.max_nonfinite_in_a_row:
                    k = self.nonfinite_in_a_row
                    raise NonFiniteError(
                        f"the loss or the gradients were not finite in {k} consecutive steps "
                        f"({self.step - k + 1}..{self.step}; max_nonfinite_in_a_row={self.max_nonfinite_in_a_row}): "
                        "training diverged and was stopped; the weights are those of the last finite step; "
                        "lower the learning rate (lr) or check the input data for NaN/inf")
        finally:
            for h in self.hooks:
                h.on_end(self)
        return self.step

    def _one_step(self, step: int) -> dict[str, float]:
        t0 = time.perf_counter()
        self.model.train()
        loss, logs = self.step_fn(step)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()  # on every rank, finite or not: DDP reduces the gradients here
        # one all-reduce for every logged value; "loss" becomes the loss of the global batch
        logs = self.dist.mean_logs({**{k: float(v) for k, v in logs.items()}, "loss": float(loss.detach())})
        loss_value = logs["loss"]
        params = [p for p in self.module.parameters() if p.grad is not None]
        if self.grad_clip:
            norm = torch.nn.utils.clip_grad_norm_(params, self.grad_clip)
        else:
            norm = torch.nn.utils.get_total_norm([p.grad for p in params]) if params else torch.zeros(())
        finite = math.isfinite(loss_value) and bool(torch.isfinite(norm))
        if finite:
            self.optimizer.step()
            self.nonfinite_in_a_row = 0
        else:  # nothing moves; the schedule still advances so that lr stays a function of the step
            self.optimizer.zero_grad(set_to_none=True)
            self.nonfinite_total += 1
            self.nonfinite_in_a_row += 1
        with warnings.catch_warnings():  # "scheduler.step() before optimizer.step()" after a skip
            warnings.simplefilter("ignore", UserWarning)
            self.scheduler.step()
        logs["lr"] = float(self.scheduler.get_last_lr()[0])
        logs["step_time"] = time.perf_counter() - t0
        logs["skipped"] = 0.0 if finite else 1.0
        logs["nonfinite_total"] = float(self.nonfinite_total)
        if not finite:
            for h in self.hooks:
                getattr(h, "on_skip", lambda *a: None)(self, step + 1, loss_value, float(norm))
        return logs

    # -- exact resume -------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "step": self.step,
            "model": self.module.state_dict(),
            "nonfinite": {"total": self.nonfinite_total, "in_a_row": self.nonfinite_in_a_row},
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "extra": {k: v.state_dict() for k, v in self.extra_state.items()},
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore step, weights (when the state holds them), optimiser, schedule and extras."""
        self.step = int(state["step"])
        if "model" in state:
            self.module.load_state_dict(state["model"])
        nonfinite = state.get("nonfinite", {})
        self.nonfinite_total = int(nonfinite.get("total", 0))
        self.nonfinite_in_a_row = int(nonfinite.get("in_a_row", 0))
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


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # not possible on every platform (Windows)
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_torch_save(obj, path: str | os.PathLike, keep_previous: bool = False) -> None:
    """torch.save to a temporary file in the same folder, flushed to disk, then renamed over
    ``path``: a crash leaves the old file or the new one, never a half-written one. With
    ``keep_previous`` the file it replaces stays as :func:`previous_path` (``x.prev.pt``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            torch.save(obj, fh)
            fh.flush()
            os.fsync(fh.fileno())
        if keep_previous and path.exists():
            prev, prev_tmp = previous_path(path), path.with_name(f".{path.name}.prevtmp{os.getpid()}")
            try:
                os.link(path, prev_tmp)  # path stays in place until the new file replaces it
            except OSError:
                import shutil

                shutil.copy2(path, prev_tmp)
            os.replace(prev_tmp, prev)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    _fsync_dir(path.parent)


def previous_path(path: str | os.PathLike) -> Path:
    """Where :func:`atomic_torch_save` keeps the previous version: ``trainer_state.prev.pt``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def load_trainer_state(path: str | os.PathLike) -> dict:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as exc:
        raise CSTStereoError(f"cannot read trainer state {path}: {exc}; it may be corrupt, "
                             "resume from an earlier run directory or start afresh") from None
    if not isinstance(state, dict):
        raise CSTStereoError(f"cannot read trainer state {path}: not a dict; it may be corrupt")
    return state


def _read_run_state(path: Path) -> dict:
    state = load_trainer_state(path)
    if "step" not in state:
        raise CSTStereoError(f"cannot read trainer state {path}: it has no step; it may be corrupt")
    return state


def load_resume_state(out: str | os.PathLike, warn: bool = True) -> tuple[dict, Path]:
    """The trainer state to resume the run in ``out`` from, and its file.

    ``trainer_state.pt`` when it reads; when it is missing, partial or corrupt, the previous good
    one (``trainer_state.prev.pt``) with a warning naming both files; else a CSTStereoError.
    """
    path = Path(out) / STATE_FILE
    prev = previous_path(path)
    try:
        return _read_run_state(path), path
    except (FileNotFoundError, CSTStereoError) as exc:
        first = "is missing" if isinstance(exc, FileNotFoundError) else "is unreadable (partial or corrupt)"
        if not prev.exists():
            if isinstance(exc, FileNotFoundError):
                raise
            raise CSTStereoError(f"{exc}; there is no previous trainer state {prev.name} to fall back to") from None
    try:
        state = _read_run_state(prev)
    except CSTStereoError:
        raise CSTStereoError(f"trainer state {path} {first} and the previous one {prev} is unreadable too; "
                             "start the run afresh (--overwrite)") from None
    if warn:
        warnings.warn(f"trainer state {path} {first}; resuming from the previous good one {prev} "
                      f"(step {int(state['step'])})", stacklevel=2)
    return state, prev


def remove_stale_temps(out: str | os.PathLike) -> list[str]:
    """Delete the temporary files a killed run left in ``out`` (``.NAME.tmp*`` of the atomic writes)."""
    removed = []
    out = Path(out)
    if not out.is_dir():
        return removed
    for p in sorted(out.iterdir()):
        if p.is_file() and _is_temp(p.name):
            p.unlink()
            removed.append(p.name)
    return removed


def _is_temp(name: str) -> bool:
    stems = RUN_FILES + (STATE_FILE,)
    return name.startswith(".") and (
        any(name.startswith(f".{s}.tmp") or name.startswith(f".{s}.prevtmp") for s in stems)
        or (name.endswith(".tmp") and ".safetensors." in name))


def trim_log(path: str | os.PathLike, step: int) -> int:
    """Drop the rows of ``log.jsonl`` after ``step`` (written after the state a resume starts
    from, so the resumed run logs them again); returns the number of rows dropped."""
    import json

    path = Path(path)
    if not path.is_file():
        return 0
    kept, dropped = [], 0
    for line in path.read_text().splitlines():
        try:
            row_step = json.loads(line).get("step", 0)
        except ValueError:  # a row cut by the kill
            dropped += 1
            continue
        if isinstance(row_step, (int, float)) and row_step > step:
            dropped += 1
        else:
            kept.append(line)
    if dropped:
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        tmp.write_text("".join(line + "\n" for line in kept))
        os.replace(tmp, path)
    return dropped


# Files a training run writes into its directory (``--overwrite`` removes them, every top-level
# ``*.safetensors`` too); a directory holding any of RUN_MARKERS holds a run.
STATE_FILE = "trainer_state.pt"
RUN_MARKERS = ("config.json", STATE_FILE, "log.jsonl")
RUN_FILES = RUN_MARKERS + ("best_student.json", "trainer_state.prev.pt")
# Config keys a resume may change: the length of the run, where it runs, the divergence patience,
# the label-free stopping patience and selection tolerance (selftrain).
RESUME_MAY_CHANGE = ("steps", "device", "max_nonfinite_in_a_row", "selection.stop_patience", "selection.tolerance",
                     "teacher.precompute")
# Keys added after runs were saved without them: a saved config lacking one ran with this value.
ADDED_KEYS = {"amp": "none", "max_nonfinite_in_a_row": 10, "compile_teacher": False, "schedule_pad": 100,
              "freeze_bn": False, "mask_out_of_view": False, "anchor_uniqueness": 10, "volume_max_disp": 0,
              "teacher.precompute": False, "selection.after": 0.0, "anchor.fill": "teacher"}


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


def run_config_changes(saved: dict, now: dict) -> list[str]:
    """The dotted keys in which a run's config ``now`` differs from one ``saved`` earlier; a key
    added since (``ADDED_KEYS``) that ``saved`` lacks counts as equal where ``now`` has the value
    such a run ran with."""
    return [k for k in config_diff(saved, now)
            if not (k in ADDED_KEYS and _lookup(saved, k) == "<absent>" and _lookup(now, k) == ADDED_KEYS[k])]


def holds_run(out: Path) -> bool:
    """True when ``out`` holds the files of a training run (config, log or trainer state)."""
    out = Path(out)
    return out.is_dir() and any((out / name).exists() for name in RUN_MARKERS)


def saved_step(out: Path) -> int | None:
    """The step of the trainer state saved in ``out`` (None when there is none)."""
    out = Path(out)
    if not has_state(out):
        return None
    return int(load_resume_state(out, warn=False)[0]["step"])


def has_state(out: Path) -> bool:
    """True when ``out`` holds a trainer state (the last or the previous one) to resume from."""
    path = Path(out) / STATE_FILE
    return path.exists() or previous_path(path).exists()


def clear_run_dir(out: Path) -> list[str]:
    """Remove the files of a run from ``out`` (config, log, trainer state, checkpoints, TensorBoard
    logs); other files are kept. Returns the names removed."""
    import shutil

    out = Path(out)
    removed = []
    if not out.is_dir():
        return removed
    for p in sorted(out.iterdir()):
        run_file = p.name in RUN_FILES or p.suffix == ".safetensors" or _is_temp(p.name)
        if p.is_file() and run_file:
            p.unlink()
            removed.append(p.name)
        elif p.is_dir() and p.name == "tensorboard":
            shutil.rmtree(p)
            removed.append(p.name)
    return removed


def check_resume_config(out: Path, cfg_dict: dict, upgrade=None) -> dict:
    """Compare ``cfg_dict`` with the config saved in ``out``; returns the saved one (``upgrade``:
    a function that brings a config saved by an earlier version to today's keys first).

    Only ``steps`` (to extend or shorten the run) and ``device`` may differ; any other difference
    is refused with the keys that differ, since the run would not continue exactly.
    """
    import json

    path = Path(out) / "config.json"
    if not path.exists():
        raise ConfigError(f"--resume: no config.json in {out}; run without --resume to start")
    saved = json.loads(path.read_text())
    if upgrade is not None and isinstance(saved, dict):
        saved = upgrade(saved)
    keys = [k for k in run_config_changes(saved, cfg_dict) if k not in RESUME_MAY_CHANGE]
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


def prepare_run_dir(out: Path, cfg_dict: dict, resume: bool, upgrade=None) -> Path:
    """Check (resume) or write (fresh run) ``out/config.json``; returns the trainer-state path.

    A resume needs the saved trainer state and the same config, except ``steps`` (a run may be
    extended) and ``device``; anything else would not continue the run exactly, so it is refused
    naming the keys that differ. The config of a resume is saved again (its steps may be new).
    A fresh run into a folder that already holds one removes that run's files first, with a
    warning (:func:`clear_run_dir`; other files stay): its log rows would otherwise be mixed
    with the new run's and its trainer state resumed later as if it were the new run's. (The
    CLI refuses such a folder unless ``--overwrite`` is given.)
    """
    import json

    state_path = out / STATE_FILE
    if resume:
        if not has_state(out):
            raise ConfigError(f"--resume: no trainer state in {out}; run without --resume to start")
        check_resume_config(out, cfg_dict, upgrade)
    elif holds_run(out):
        try:
            step = saved_step(out)
        except Exception:  # a damaged state: it goes with the rest
            step = None
        removed = clear_run_dir(out)
        warnings.warn(f"{out} held another run{f' (saved at step {step})' if step is not None else ''}: "
                      f"its files were removed to start afresh ({', '.join(removed)}); pass "
                      "resume=True to continue a run instead", stacklevel=4)
    (out / "config.json").write_text(json.dumps(cfg_dict, indent=2))
    return state_path


def open_run(out: Path, cfg_dict: dict, resume: bool, dist: Dist = SINGLE,
             upgrade=None) -> tuple[Path, dict | None, int]:
    """Rank 0 checks (resume; ``upgrade`` as in :func:`check_resume_config`) or writes the run
    directory and reads the state to resume from (the previous one when the last is damaged),
    which every rank then gets: (state path, state or None, start step)."""
    state = None
    if dist.is_main:
        out.mkdir(parents=True, exist_ok=True)
        prepare_run_dir(out, cfg_dict, resume, upgrade)
        if resume:
            remove_stale_temps(out)
            state = load_resume_state(out)[0]
            trim_log(out / "log.jsonl", int(state["step"]))
    state_path = out / STATE_FILE
    state = dist.broadcast(state)
    return state_path, state, (int(state["step"]) if state is not None else 0)


def fit_run(trainer: Trainer, out: Path, dist: Dist = SINGLE) -> None:
    """``trainer.fit()``; a stop for non-finite steps names the last checkpoint, which is usable."""
    try:
        trainer.fit()
    except NonFiniteError as exc:
        step = saved_step(out) if dist.is_main else None
        where = (f"; the last checkpoint in {out} (step {step}) is usable" if step is not None
                 else "; no checkpoint was saved yet")
        raise NonFiniteError(f"{exc}{where}") from None


def is_finite_number(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)
