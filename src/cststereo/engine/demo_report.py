"""Figures and the HTML/Markdown report of the demo (see :mod:`cststereo.engine.demo`)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cststereo.report import figures as FIG
from cststereo.report.report import Section, write_report

ROWS = (("EPE px", "epe"), ("D1 %", "d1"), ("bad-1 %", "bad1"), ("bad-2 %", "bad2"), ("bad-4 %", "bad4"))
CONF_ORDER = ("oracle", "w_soft", "w_rc", "w_ic", "lrc", "dde", "random")
CONF_LABEL = {"oracle": "oracle (by true error)", "w_soft": "w_soft = w_rc * w_ic (CST)", "w_rc": "w_rc (MRPCF)",
              "w_ic": "w_ic (IPCF)", "lrc": "LRC", "dde": "DDE (correlation softmax)", "random": "random"}
SET_LABEL = {"real_test": "held-out real scenes (7 Middlebury test scenes, half size)",
             "motorcycle": "Motorcycle (Middlebury 2014)"}
MODELS = (("pretrained", "before"), ("SGBM (OpenCV)", "sgbm"), ("CST student (chosen without labels)", "after"),
          ("CST teacher (EMA, final)", "after_teacher"),
          ("hybrid: CST student + SGBM where its left-right check passes (predict --fuse-sgbm)", "after_fused"))


def _metric_rows(result: dict) -> list[dict]:
    rows = []
    for data in result["before"]:
        for label, key in MODELS:
            m = result.get(key, {}).get(data)
            if m is None:
                continue
            rows.append({"data": SET_LABEL.get(data, data), "model": label,
                         **{name: m.get(k, float("nan")) for name, k in ROWS}})
    return rows


def _confidence_rows(conf: dict) -> list[dict]:
    return [{"weight map": CONF_LABEL[k], "EPE of most confident 50 % (px)": conf[k].get("keep50_epe", float("nan")),
             "AUSE (lower is better)": conf[k]["ause"]} for k in CONF_ORDER if k in conf]


def per_scene_figure(per_scene: dict[str, dict[str, float]], path: Path, title: str) -> Path:
    """Grouped bars: EPE of every scene for each model (``{model: {scene: epe}}``)."""
    labels = {"before": "pretrained", "sgbm": "SGBM", "after": "CST student", "after_teacher": "CST teacher",
              "after_fused": "student + SGBM"}
    models = [m for m in labels if m in per_scene]
    scenes = list(per_scene[models[0]])
    fig = FIG._new_figure((max(640, 90 * len(scenes) + 160), 360))
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / len(models)
    x = np.arange(len(scenes))
    for j, m in enumerate(models):
        ax.bar(x + (j - (len(models) - 1) / 2) * width, [per_scene[m].get(s, np.nan) for s in scenes], width,
               label=labels[m])
    ax.set_xticks(x)
    ax.set_xticklabels(scenes, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("EPE (px, lower is better)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return FIG._finish(fig, path)


SELECTION_PANELS = (("loss", ("loss",)), ("mean weight", ("mean_w_soft", "frac_w_soft_gt_0.5")),
                    ("label-free score (lower is better)", ("select_score",)))


def build_demo_report(out: Path, result: dict, main_ds, before_model, before: np.ndarray, after: np.ndarray,
                      conf_curves: dict, filt, main_key: str) -> None:
    """Figures + report; ``before``/``after``: H,W predictions of the main set's first pair."""
    from cststereo.selftrain.teacher import teacher_pass

    figdir = out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    s = main_ds[0]
    left = s.left.permute(1, 2, 0).numpy()
    t = teacher_pass(before_model, s.left[None], s.right[None], filt)
    gt = np.where(s.valid[0].numpy(), s.disp[0].numpy(), np.nan)
    err_b, err_a = np.abs(before - gt), np.abs(after - gt)
    FIG.side_by_side([("left image", left, "image"), ("ground truth (evaluation only)", gt, "disparity"),
                      ("before: pretrained", before, "disparity"), ("after: CST", after, "disparity"),
                      ("|error| before", err_b, "error"), ("|error| after", err_a, "error")],
                     figdir / "figure.png", ncols=3)
    err_t = np.abs(t.disp[0, 0].numpy() - gt)
    FIG.side_by_side([("w_rc (multi-resolution)", t.w_rc[0, 0].numpy(), "confidence"),
                      ("w_ic (iterations)", t.w_ic[0, 0].numpy(), "confidence"),
                      ("w_soft = w_rc * w_ic", t.w_soft[0, 0].numpy(), "confidence"),
                      ("|error| of the teacher", err_t, "error")], figdir / "weights.png", ncols=2)
    rows = [json.loads(x) for x in open(out / "selftrain" / "log.jsonl")]
    FIG.training_curves(rows, figdir / "training.png", panels=SELECTION_PANELS)
    sections = []
    intro = (f"{result['checkpoint']} self-trained with consistency-aware pseudo-labels for {result['steps']} "
             f"steps in {result['seconds']:.0f} s on unlabelled real images (their labels are never read). "
             f"{result['resolution']}."
             + (f" Pseudo-labels: {result['anchor_note']}." if result.get("anchor_note") else ""))
    sections.append(Section(
        "The checkpoint to keep",
        text=f"Keep {result['keep']}. Chosen by the {result['selection']}."))
    sections.append(Section(
        "Before and after self-training, next to SGBM",
        text=("Mean over pairs of per-pair metrics on the valid ground-truth pixels (EPE in px; D1 = error "
              "> 3 px and > 5 % of GT; bad-x = % of pixels with error > x px). "
              f"SGBM: {result.get('sgbm_settings', 'not run')}."
              + (" The hybrid takes SGBM's left-right-checked disparity (searched up to 1.25x the "
                 "student's 99th percentile, no label read) and the student's elsewhere; it is not the "
                 "self-trained network itself." if result.get("after_fused") else "")),
        table=_metric_rows(result),
        figures=[(f"{s.name}: left view, disparity and errors before/after (shared scales)", "figures/figure.png")]))
    figs = []
    for key, per_model in result.get("per_scene_epe", {}).items():
        if len(next(iter(per_model.values()))) > 1:
            rel = f"figures/per_scene_{key}.png"
            per_scene_figure(per_model, out / rel, f"EPE per scene: {SET_LABEL.get(key, key)}")
            figs.append((f"EPE of every scene of {SET_LABEL.get(key, key)}", rel))
    if figs:
        sections.append(Section("Scene by scene", text="Each scene's EPE for every model: the mean above "
                                "can hide a scene that got worse.", figures=figs))
    sections.append(Section(
        "Pseudo-label weights of the pretrained teacher",
        text=("w_rc is low where the teacher's predictions at scales "
              f"{', '.join(f'{x:g}' for x in filt.scales)} disagree, w_ic where its last iterations still move; "
              "the self-training loss weights each pixel by w_soft (white = trusted, 1; black = ignored, 0)."),
        figures=[("weight maps beside the teacher's error", "figures/weights.png")]))
    if conf_curves:
        curves = {CONF_LABEL.get(k, k): v for k, v in conf_curves.items() if k != "oracle"}
        FIG.sparsification_plot(curves, conf_curves["oracle"], figdir / "sparsification.png",
                                ylabel="EPE of kept pixels (px)", title=f"sparsification on {main_key}")
        tables = []
        for key, conf in result["confidence"].items():
            tables += [{"data": SET_LABEL.get(key, key), **r} for r in _confidence_rows(conf)]
        sections.append(Section(
            "How well each weight map ranks the teacher's errors",
            text=("Pixels are removed from least to most confident; the curve is the EPE of what is kept. "
                  "AUSE is the area between a curve and the oracle's (which removes by true error)."),
            table=tables, figures=[("sparsification curves against the oracle", "figures/sparsification.png")]))
    sections.append(Section("Training curves", text="Loss, mean pseudo-label weight and the label-free selection "
                            "score (computed on the unlabelled images; the student with the lowest one is kept).",
                            figures=[("self-training log", "figures/training.png")]))
    sections.append(Section("Files", text="metrics.json (all numbers), predictions/SET/*.pfm (disparities at the "
                            "evaluated resolution), selftrain/ (config, log, checkpoints)."))
    write_report(out, "cststereo demo: consistency-aware self-training on real images", sections, intro=intro)
