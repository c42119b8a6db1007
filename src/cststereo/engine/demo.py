"""The main job: evaluate the shipped model, self-train it with CST on unlabelled REAL images,
evaluate again next to the classical SGBM baseline, and write a report a person can read.

Data (all offline, inside the package): real Middlebury scenes at half size (``assets/real_demo``:
``unlabelled/`` scenes of the project's ``train`` split, images only, used for self-training;
``test/`` 7 held-out scenes of other scene families, with ground truth, used for evaluation only)
and the Middlebury 2014 Motorcycle pair bundled with scikit-image (self-trained on without its GT,
evaluated with it). A user's own pairs go to ``cststereo adapt`` (:mod:`cststereo.engine.adapt`).

No label is used to train or to choose: the student is the checkpoint with the lowest label-free
score (:mod:`cststereo.selftrain.selection`) on the unlabelled images themselves.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from cststereo.config import to_dict
from cststereo.engine.batches import DatasetSpec
from cststereo.errors import ConfigError
from cststereo.io import write_json

METRIC_KEYS = ("epe", "d1", "bad1", "bad2", "bad3", "bad4", "rmse", "n_pixels")
REAL_DEMO = Path(__file__).resolve().parents[1] / "assets" / "real_demo"


@dataclass(frozen=True)
class DemoConfig:
    """The demo's own choices; its self-training is the recipe ``recipe`` of the recipe table
    (:mod:`cststereo.engine.recipes`) with ``selftrain`` (SelfTrainConfig keys, grouped or flat)
    applied. Build one from user keys with :func:`demo_config`."""

    checkpoint: str | None = None  # the model to start from; None: the recipe's init
    recipe: str = "demo"
    selftrain: dict[str, Any] = field(default_factory=dict)
    real_scale: float = 0.5  # Motorcycle 500x741 -> 250x370
    unlabelled: int = 8  # bundled unlabelled real scenes to self-train on (at most 8)
    # "full": the teacher on the full images, its labels cached (the bundled half-size scenes are
    # small); "crop": on the training crops (the paper's Algorithm 1)
    teacher_input: Literal["full", "crop"] = "full"
    # "sgbm": OpenCV SGBM's left-right-checked disparities of the unlabelled images replace the
    # pseudo-labels where they exist and join the label-free selection (SelfTrainConfig.anchor);
    # "none": the paper's self-training (the demo's default)
    anchor: Literal["none", "sgbm"] = "none"
    sgbm: bool = True  # compare with OpenCV SGBM when opencv-python-headless is installed
    seed: int = 0
    device: str = "cpu"


# keys of the demo's earlier flat config -> the recipe's key they set (check_every sets the
# selection interval, and the checkpoint interval with it)
DEMO_ALIASES = {"check_every": "selection.every", "select_images": "selection.images", "scales": "filters.scales",
                "mode": "filters.mode", "filter": "filters.filter"}


def demo_config(keys: dict[str, Any]) -> DemoConfig:
    """A DemoConfig from user keys: the demo's own fields, and any other key (a SelfTrainConfig
    key, or one of :data:`DEMO_ALIASES`) as an override of its self-training recipe (checked at once)."""
    import dataclasses

    from cststereo.config import replace

    own = {f.name for f in dataclasses.fields(DemoConfig)}
    mine = {k: v for k, v in keys.items() if k in own}
    recipe = {DEMO_ALIASES.get(k, k): v for k, v in keys.items() if k not in own}
    cfg = replace(DemoConfig(), mine)
    if recipe:
        cfg = dataclasses.replace(cfg, selftrain={**cfg.selftrain, **recipe})
    selftrain_config(cfg, [], "full", "none")  # an unknown or bad key fails here, before any work
    return cfg


QUICK = dict(steps=12, check_every=6, select_images=2, unlabelled=2)


def _metrics(m: dict) -> dict:
    return {k: m[k] for k in METRIC_KEYS if k in m}


def _save_pred(path: Path, arr: np.ndarray) -> None:
    from cststereo.io import write_pfm

    path.parent.mkdir(parents=True, exist_ok=True)
    write_pfm(path, arr.astype(np.float32))


def demo_datasets(cfg: DemoConfig):
    """The demo's data for ``cfg``: (evaluation sets {key: dataset}, unlabelled DatasetSpecs, the key
    of the main set). Public for benchmarks that rerun the demo's self-training
    (``benchmarks/demo_budget.py``) with :func:`selftrain_config`."""
    from cststereo.data.registry import build_dataset

    test = build_dataset("folder", root=str(REAL_DEMO / "test"))
    if not 0 <= cfg.unlabelled <= 8:
        raise ConfigError(f"unlabelled must be in 0..8 (bundled scenes), got {cfg.unlabelled}")
    unl = [DatasetSpec("motorcycle", {"scale": cfg.real_scale})]
    if cfg.unlabelled:
        unl.insert(0, DatasetSpec("folder", {"root": str(REAL_DEMO / "unlabelled"), "limit": cfg.unlabelled}))
    evals = {"real_test": test, "motorcycle": build_dataset("motorcycle", scale=cfg.real_scale)}
    return evals, unl, "real_test"


def _sgbm_scores(evals: dict, enabled: bool) -> tuple[dict, dict, str]:
    """SGBM metrics and per-scene EPE on every labelled evaluation set (or a note why not)."""
    from cststereo.baselines import evaluate_sgbm, have_opencv

    if not enabled:
        return {}, {}, "SGBM comparison switched off (sgbm=false)"
    if not have_opencv():
        return {}, {}, "SGBM not shown: pip install opencv-python-headless (make demo installs it)"
    scores, per_scene = {}, {}
    for key, ds in evals.items():
        r = evaluate_sgbm(ds)
        scores[key] = _metrics(r["aggregate"])
        per_scene[key] = {row["name"]: row["epe"] for row in r["per_image"]}
    return scores, per_scene, ("OpenCV SGBM 3-way, block 5, numDisparities from each scene's GT range "
                               "(SGBM is given the range; the networks are not), holes filled from the "
                               "background side")


def resolve_anchor(cfg: DemoConfig) -> tuple[str, str]:
    """(the anchor mode the self-training uses, a sentence for the report)."""
    from cststereo.baselines import require_opencv

    if cfg.anchor == "sgbm":
        require_opencv("anchor=sgbm")  # before any work
        return "sgbm", "SGBM anchors (anchor=sgbm)"
    return "none", "no anchors (anchor=none)"


def selftrain_config(cfg: DemoConfig, unl_specs, teacher_input: str, anchor: str):
    """The demo's self-training run on ``unl_specs``: its recipe with its overrides, the teacher
    input and anchors the demo chose (also what benchmarks/demo_budget.py runs)."""
    from cststereo.config import replace
    from cststereo.engine.recipes import get_preset
    from cststereo.engine.selftrain_config import SelfTrainConfig
    from cststereo.models import resolve_checkpoint

    base = get_preset(cfg.recipe)
    over = {SelfTrainConfig.translate_key(k, v): v for k, v in cfg.selftrain.items()}
    if "selection.every" in over:  # a checkpoint at each check, as the recipe has
        over.setdefault("save_every", over["selection.every"])
    st = replace(base, over)
    init = cfg.checkpoint or st.init
    return replace(st, {"init": str(resolve_checkpoint(init)) if unl_specs else init,
                        "data.datasets": list(unl_specs), "teacher.input": teacher_input,
                        "anchor.method": anchor, "seed": cfg.seed, "device": cfg.device})


def run_demo(cfg: DemoConfig, out_dir: str | Path, *, progress: bool = True) -> dict[str, Any]:
    """Run the whole job; returns the metrics.json content (also written to ``out_dir``)."""
    from cststereo.engine.confidence import evaluate_confidence
    from cststereo.engine.recipes import get_preset
    from cststereo.engine.evaluate import evaluate
    from cststereo.engine.selftrain import selftrain
    from cststereo.models import load_checkpoint

    t_start = time.time()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    anchor, anchor_note = resolve_anchor(cfg)
    evals, unl_specs, main_key = demo_datasets(cfg)
    teacher_input = cfg.teacher_input
    st_cfg = selftrain_config(cfg, unl_specs, teacher_input, anchor)
    checkpoint = cfg.checkpoint or get_preset(cfg.recipe).init
    model = load_checkpoint(checkpoint, device=cfg.device)
    say = (lambda s: print(s, flush=True)) if progress else (lambda s: None)
    first_pred: dict[str, np.ndarray] = {}  # tag -> prediction of the main set's first pair
    per_scene: dict[str, dict[str, dict[str, float]]] = {}  # set -> model -> scene -> EPE

    kept: dict[str, dict[str, dict[str, np.ndarray]]] = {}  # tag -> set -> scene -> prediction

    def score(m, tag: str) -> dict[str, dict]:
        res: dict[str, dict] = {}
        for key, ds in evals.items():
            r = evaluate(m, ds, benchmark=None, device=cfg.device, progress=False, keep_predictions=True)
            kept.setdefault(tag, {})[key] = r["predictions"]
            res[key] = _metrics(r["tables"]["all"])
            per_scene.setdefault(key, {})[tag] = {row["name"]: row["all"]["epe"] for row in r["per_image"]}
            for name, pred in r["predictions"].items():
                _save_pred(out / "predictions" / key / f"{name}_{tag}.pfm", pred)
            if key == main_key:
                first_pred[tag] = next(iter(r["predictions"].values()))
        return res

    say(f"[1/4] evaluating {checkpoint} and SGBM before self-training")
    before = score(model, "before")
    sgbm, sgbm_scenes, sgbm_note = _sgbm_scores(evals, cfg.sgbm)
    for key, scenes in sgbm_scenes.items():
        per_scene[key]["sgbm"] = scenes
    filt = st_cfg.filters
    say("[2/4] ranking quality of the pseudo-label weights on the pretrained teacher")
    confidence, conf_curves = {}, {}
    for key, ds in evals.items():
        c = evaluate_confidence(model, ds, cfg=filt, device=cfg.device, progress=False)
        confidence[key] = {k: {"ause": v["ause"], "keep50_epe": v.get("keep50_epe"), "auc": v["auc"]}
                           for k, v in c["filters"].items()}
        if key == main_key:
            conf_curves = c["curves"]
    say(f"[3/4] self-training for {st_cfg.steps} steps on the unlabelled real images "
        f"(teacher on the {'crops' if teacher_input == 'crop' else 'full images, cached'}; {anchor_note})")
    run_dir = out / "selftrain"
    paths = selftrain(st_cfg, run_dir, progress=progress, tensorboard=False)
    best = json.loads((run_dir / "best_student.json").read_text())
    say(f"[4/4] evaluating the chosen student (step {best['step']}) and the final teacher")
    chosen = load_checkpoint(paths["best_student"], device=cfg.device)
    after = score(chosen, "after")
    after_teacher = score(load_checkpoint(paths["teacher"], device=cfg.device), "after_teacher")
    after_fused = {}
    if sgbm:  # the hybrid of `predict --fuse-sgbm` with the chosen student (SGBM searched from its
        for key, ds in evals.items():  # prediction, no label read), where SGBM is shown; the
            r = evaluate(None, ds, benchmark=None, progress=False, fuse_sgbm=True,  # student's
                         predictions=kept["after"][key])  # predictions scored above, not re-run
            after_fused[key] = {**_metrics(r["tables"]["all"]), "sgbm_share": r["sgbm_share"]}
            per_scene[key]["after_fused"] = {row["name"]: row["all"]["epe"] for row in r["per_image"]}
    unchanged = best["step"] == 0
    keep = ("selftrain/best_student.safetensors is the unchanged pretrained model: no self-trained "
            "checkpoint scored better on the label-free criterion, so keep using "
            f"{checkpoint}" if unchanged else
            f"selftrain/best_student.safetensors (the student of step {best['step']}, best label-free "
            "score on the unlabelled images); use it with `cststereo predict -c OUT/selftrain/"
            "best_student.safetensors` (add `--fuse-sgbm` to take OpenCV SGBM's disparity where its "
            "left-right check passes and the student's elsewhere, measured in docs/anchors.md)")
    result = {
        "before": before, "after": after, "after_teacher": after_teacher, "after_fused": after_fused, "sgbm": sgbm,
        "sgbm_settings": sgbm_note, "per_scene_epe": per_scene, "confidence": confidence,
        "main_set": main_key, "steps": st_cfg.steps, "selected_step": best["step"],
        "selected_is_start": unchanged, "keep": keep, "teacher_input": teacher_input,
        "seconds": time.time() - t_start, "resolution": _resolution(evals, cfg),
        "selection": ("student checkpoint with the lowest label-free score"
                      + (", or a later one within 1 % of it (select_tolerance)" if anchor == "sgbm" else "")
                      + " (photometric error of the right view warped by the prediction "
                      "+ left-right consistency"
                      + (", half and half with the share of SGBM-anchored pixels it disagrees with"
                         if anchor == "sgbm" else "")
                      + f", {st_cfg.selection.images} unlabelled images, every {st_cfg.select_interval} steps, step 0 "
                      "included); no ground truth used to train or to choose"),
        "anchor": anchor, "anchor_note": anchor_note,
        "config": to_dict(cfg), "selftrain_config": to_dict(st_cfg), "checkpoint": checkpoint,
    }
    write_json(out / "metrics.json", result)
    from cststereo.engine.demo_report import build_demo_report

    build_demo_report(out, result, evals[main_key], model, first_pred["before"], first_pred["after"],
                      conf_curves, filt, main_key)
    result["seconds"] = time.time() - t_start
    write_json(out / "metrics.json", result)
    return result


def _resolution(evals: dict, cfg: DemoConfig) -> str:
    parts = []
    for key, ds in evals.items():
        sizes = {ds[i].size for i in range(len(ds))}
        hs, ws = [s[0] for s in sizes], [s[1] for s in sizes]
        size = f"{hs[0]}x{ws[0]}" if len(sizes) == 1 else f"{min(hs)}-{max(hs)}x{min(ws)}-{max(ws)}"
        scale = "half of the stored Middlebury size" if key == "real_test" else f"scale {cfg.real_scale} of the files"
        parts.append(f"{key}: {len(ds)} pair(s) at {size} (HxW, {scale})")
    return "; ".join(parts) + "; disparities in pixels of the evaluated size"
