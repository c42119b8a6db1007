"""Arguments and helpers shared by several subcommands."""
from __future__ import annotations

import argparse
import json

from cststereo.errors import ConfigError
from cststereo.io import write_json  # noqa: F401  (the commands import it from here)


def add_runtime_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("runtime")
    g.add_argument("--device", default=None, help="torch device: cpu, cuda, cuda:N or mps (default: cpu)")
    g.add_argument("--threads", type=int, default=None,
                   help="CPU threads for torch (default: torch's choice; set it when running jobs side by side)")
    g.add_argument("--no-progress", action="store_true",
                   help="no progress bar (training still prints a plain line every few steps)")


def add_model_args(p: argparse.ArgumentParser, required: bool = True) -> None:
    g = p.add_argument_group("model")
    g.add_argument("--checkpoint", "-c", required=required,
                   help="checkpoint: a project .safetensors file, an authors' .pth file (then give "
                        "--model), or the name of a shipped checkpoint (e.g. raft_stereo_tiny-synth)")
    g.add_argument("--model", default=None,
                   help="registered model configuration for checkpoints without metadata (authors' .pth; "
                        "crestereo for the CREStereo port's crestereo_eth3d.pth)")
    g.add_argument("--iters", type=int, default=None, help="update iterations (default: the model's eval count)")


def setup_runtime(args) -> None:
    import torch

    if getattr(args, "threads", None):
        torch.set_num_threads(int(args.threads))
    given = getattr(args, "device", None)
    args.device_given = given is not None
    args.device = check_device(given if given is not None else "cpu")


def check_device(dev: str, option: str = "--device") -> str:
    """``dev`` when it names a device this machine has (cpu, cuda, cuda:N, mps); else a one-line
    ConfigError saying what to use instead."""
    import re

    import torch

    text = str(dev).strip()
    if text == "cpu":
        return text
    m = re.fullmatch(r"cuda(?::(\d+))?", text)
    if m:
        if not torch.cuda.is_available():
            raise ConfigError(f"{option} {text}: CUDA is not available on this machine "
                              "(no NVIDIA GPU or a CPU-only torch); use --device cpu")
        n = torch.cuda.device_count()
        if m.group(1) is not None and int(m.group(1)) >= n:
            raise ConfigError(f"{option} {text}: this machine has {n} CUDA device(s), cuda:0..cuda:{n - 1}")
        return text
    if text == "mps":
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            raise ConfigError(f"{option} mps: the Apple GPU (MPS) is not available on this machine; "
                              "use --device cpu" + (" or cuda" if torch.cuda.is_available() else ""))
        return text
    hint = " (for an NVIDIA GPU write cuda)" if text.lower() in ("gpu", "nvidia", "cuda0") else ""
    raise ConfigError(f"{option} {text}: unknown device{hint}; use cpu, cuda, cuda:N or mps")


def load_model(args):
    from cststereo.models import load_checkpoint

    return load_checkpoint(args.checkpoint, model=args.model, device=args.device)


def list_files(spec: str, suffixes: tuple[str, ...]) -> list:
    """A file, a folder (its files with ``suffixes``, sorted) or a glob -> sorted list of Paths."""
    import glob
    from pathlib import Path

    p = Path(spec)
    if p.is_dir():
        return sorted(q for q in p.iterdir() if q.suffix.lower() in suffixes)
    if any(c in spec for c in "*?["):
        return sorted(Path(q) for q in glob.glob(spec))
    if not p.exists():
        raise FileNotFoundError(2, "no such file or directory", spec)
    return [p]


# -- training runs that cannot be lost (train, selftrain) ---------------------------------------

def add_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out exactly; alone it reads the saved config.json "
                        "(--set steps=N extends the run)")
    p.add_argument("--overwrite", action="store_true",
                   help="start afresh in an --out that holds a run (deletes its checkpoints, trainer state and log)")
    p.add_argument("--dist-backend", choices=["auto", "nccl", "gloo"], default=None,
                   help="torch.distributed backend under torchrun (default auto: nccl on CUDA, gloo on CPU; "
                        "or $CSTSTEREO_DIST_BACKEND)")


def resume_alone_config(cls, out: str):
    """The config saved in ``out/config.json`` as a ``cls`` (for a ``--resume`` without a recipe).
    A key the saved config lacks (the run predates it) takes the value such runs ran with
    (``trainer.ADDED_KEYS``), not today's default, which may differ."""
    import dataclasses
    from pathlib import Path

    from cststereo.config import from_dict
    from cststereo.engine.trainer import ADDED_KEYS

    path = Path(out) / "config.json"
    if not path.is_file():
        raise ConfigError(f"--resume: {out} holds no run (no config.json); start one without --resume")
    saved = json.loads(path.read_text())
    if isinstance(saved, dict):
        fields = {f.name for f in dataclasses.fields(cls)}
        saved = {**{k: v for k, v in ADDED_KEYS.items() if k in fields and k not in saved}, **saved}
    return from_dict(cls, saved)


def saved_device(out: str) -> str | None:
    from pathlib import Path

    path = Path(out) / "config.json"
    try:
        return json.loads(path.read_text()).get("device")
    except (OSError, ValueError, AttributeError):
        return None


def check_run_out(out: str, *, resume: bool, overwrite: bool, command: str) -> bool:
    """Refuse to start a run over another one; returns True when ``out`` did not exist yet.

    A fresh run into an ``out`` that holds a run needs ``--overwrite`` (which removes the old
    run's files first); ``--resume`` needs a saved trainer state.
    """
    from pathlib import Path

    from cststereo.engine.distributed import is_main_process
    from cststereo.engine.trainer import clear_run_dir, has_state, holds_run, saved_step

    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"--out {out} exists and is not a folder")
    if resume and overwrite:
        raise ConfigError("give --resume (continue the run) or --overwrite (start afresh), not both")
    if resume:
        if not has_state(path):
            raise ConfigError(f"--resume: {out} holds no saved step (no trainer_state.pt); "
                              f"start the run without --resume" + (" --overwrite" if holds_run(path) else ""))
        return False
    if not is_main_process():  # under torchrun rank 0 checks and prepares --out for every rank
        return False
    if holds_run(path):
        if not overwrite:
            step = saved_step(path)
            what = f"a run saved at step {step}" if step is not None else "a run (config.json or log.jsonl)"
            raise ConfigError(f"--out {out} already holds {what}; continue it with "
                              f"cststereo {command} --out {out} --resume, start afresh with --overwrite "
                              "(deletes its checkpoints and log), or choose another --out")
        clear_run_dir(path)
    return not path.exists()


def start_run(args, cfg, *, command: str, on_finished=None) -> tuple[int | None, bool]:
    """What ``train`` and ``selftrain`` do before their run: check ``cfg.device``, answer
    ``--print-config``, prepare ``--out`` (:func:`check_run_out`), and on ``--resume`` check the
    saved config and stop when the run already reached ``cfg.steps`` (the message, then
    ``on_finished()`` if given). Returns (exit code, or None to start the run; whether ``--out``
    was created)."""
    from cststereo.config import to_dict
    from cststereo.engine.trainer import check_resume_config, saved_step

    check_device(cfg.device, option="device")
    if args.print_config:
        print(json.dumps(to_dict(cfg), indent=2))
        return 0, False
    created = check_run_out(args.out, resume=args.resume, overwrite=args.overwrite, command=command)
    if args.resume:
        check_resume_config(args.out, to_dict(cfg), getattr(type(cfg), "upgrade_dict", None))
        step = saved_step(args.out)
        if step >= cfg.steps:
            print(finished_message(command, args, step, cfg.steps))
            if on_finished is not None:
                on_finished()
            return 0, created
    return None, created


def resume_command(command: str, args) -> str:
    import shlex

    cmd = f"cststereo {command} --out {shlex.quote(str(args.out))} --resume"
    if getattr(args, "threads", None):
        cmd += f" --threads {args.threads}"
    return cmd


def guard_run(fn, args, *, command: str, created: bool, total_steps: int):
    """Run ``fn()``; on Ctrl-C name the last saved step and the resume command (exit 130); after a
    failure that saved no step, remove what the run wrote (and ``--out`` if the run created it)."""
    import sys
    from pathlib import Path

    from cststereo.engine.distributed import is_main_process
    from cststereo.engine.trainer import clear_run_dir

    out = Path(args.out)

    def saved():
        try:
            from cststereo.engine.trainer import saved_step

            return saved_step(out)
        except Exception:  # a state that cannot be read counts as none
            return None

    def cleanup():
        if saved() is None and not getattr(args, "resume", False) and is_main_process():
            clear_run_dir(out)
            if created and out.is_dir() and not any(out.iterdir()):
                out.rmdir()

    try:
        return fn()
    except KeyboardInterrupt:
        step = saved()
        if step is None:
            cleanup()
            print(f"cststereo {command}: interrupted before the first checkpoint; nothing was saved"
                  + ("" if out.exists() else f" ({out} removed)"), file=sys.stderr)
        else:
            print(f"cststereo {command}: interrupted; the last saved step is {step} of {total_steps} in {out}; "
                  f"continue with: {resume_command(command, args)}", file=sys.stderr)
        return 130
    except BaseException:
        cleanup()
        raise


def finished_message(command: str, args, step: int, steps: int) -> str:
    import shlex

    return (f"the run in {args.out} is finished (step {step} of steps={steps}); nothing to do. To train "
            f"longer: cststereo {command} --out {shlex.quote(str(args.out))} --resume --set steps=N with N > {step}")


# -- one --scale option (predict, evaluate, selftrain, demo) -----------------------------------

SCALE_HELP = ("resize the input pairs by S before the network (e.g. 0.5 for half size: a model "
              "trained on small images then sees disparities in its range)")


def _scale_value(text: str) -> float:
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number (e.g. 0.5)") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text}")
    return v


def add_scale_arg(p: argparse.ArgumentParser, effect: str, many: bool = False) -> None:
    """The shared ``--scale S`` option; ``effect`` says what it means for this subcommand;
    ``many``: one or more values (``--scale 0.5 1``, a list in ``args.scale``)."""
    p.add_argument("--scale", type=_scale_value, default=None, metavar="S", nargs="+" if many else None,
                   help=f"{SCALE_HELP}; {effect}")


def checkpoint_facts(checkpoint: str) -> dict:
    """What a checkpoint's metadata says about how it was trained: ``train_scale`` (or None),
    ``predict_scale`` ((scale, why) the checkpoint is meant to predict at, or None) and
    ``disp_range`` ((lo, hi, what) px at the working scale, or None). Never raises: a checkpoint
    without metadata (or one that cannot be read here) gives Nones."""
    from cststereo.models.checkpoint import predict_scale, read_checkpoint_metadata, train_scale, trained_disp_range

    try:
        meta = read_checkpoint_metadata(checkpoint)
    except Exception:  # load_model reports an unreadable checkpoint; these facts are optional
        return {"train_scale": None, "predict_scale": None, "disp_range": None}
    return {"train_scale": train_scale(meta), "predict_scale": predict_scale(meta),
            "disp_range": trained_disp_range(meta)}


def default_scale(args, facts: dict, command: str, images_scale: float = 1.0) -> float:
    """``--scale`` when given, else the scale the checkpoint is meant to predict at (said on
    stdout, with why), else 1. ``images_scale``: the images are already the files resized by it
    (a dataset's ``scale`` option), so the network runs them at ``predict_scale / images_scale``."""
    if args.scale is not None:
        return float(args.scale)
    if facts.get("predict_scale") is not None:
        meant, why = facts["predict_scale"]
        scale = meant / images_scale
        if scale != 1:
            of = "" if images_scale == 1 else f" (the files at {meant:g}; these images are at {images_scale:g})"
            print(f"cststereo {command}: using --scale {scale:g} for {args.checkpoint}: {why}{of}; give "
                  "--scale to choose another")
        return scale
    return 1.0


def fmt_size(h: int, w: int) -> str:
    """Sizes are written one way everywhere: height x width."""
    return f"{int(h)}x{int(w)} (HxW)"


def beyond_range_warning(n_beyond: int, n_total: int, disp_range, scale: float, command: str) -> str | None:
    """The warning naming the share of predicted pixels above the largest disparity the model was
    trained on (``disp_range`` from :func:`checkpoint_facts`), or None when there are none."""
    if disp_range is None or n_total <= 0 or n_beyond <= 0:
        return None
    lo, hi, what = disp_range
    share = 100.0 * n_beyond / n_total
    hint = f"; try a smaller --scale (e.g. {scale / 2:g})" if share >= 1.0 else ""
    return (f"cststereo {command}: warning: {share:.1f} % of the predicted pixels have a disparity above "
            f"{hi:.1f} px at the network's working scale (--scale {scale:g}), the largest the model was "
            f"trained on ({lo:.1f}..{hi:.1f} px, {what}); those predictions are unreliable{hint}")
