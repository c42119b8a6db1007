"""The report of ``cststereo adapt`` (:mod:`cststereo.engine.adapt`): report.html + report.md."""
from __future__ import annotations

import shlex
from pathlib import Path
from typing import Any

from cststereo.report.report import Section, write_report


def build_adapt_report(out: Path, result: dict[str, Any], pairs: list[tuple[str, str]]) -> tuple[Path, Path]:
    """Sections: what was chosen and why, the label-free figures of the three methods (and their
    metrics with ground truth), every pair side by side, and how to use the student next."""
    c = result["choice"]
    scales = " and ".join(f"x{s:g}" for s in c["train_scales"])
    ckpt = shlex.quote(str(result["checkpoint"]))
    sections = [
        Section("What was run", text=(
            f"Self-training recipe `{result['preset']}` from {result['init']} on your {len(pairs)} unlabelled "
            f"pair(s), at {scales} of their size, predicting at x{c['predict_scale']:g}: {c['reason']}.\n\n"
            f"{result['budget_note'][0].upper()}{result['budget_note'][1:]} (budget {result['budget_minutes']:g} "
            f"min; the whole command took {result['seconds'] / 60:.1f} min). No ground truth was used to train "
            "or to choose the student.")),
        Section("Label-free agreement (mean over your pairs)", text=(
            "Left-right consistency: share of pixels whose match passes the left-right check (SGBM: its own "
            "check). Photometric error: the locally normalised grey views compared at the matched pixels "
            "(lower is better). Agreement with SGBM: share of the pixels where SGBM has a checked disparity "
            "at which the method is within 1 px + 2 % of it. None of these needs labels; none is an error "
            "measure: a method can agree and be wrong."), table=result["label_free"]),
    ]
    if "metrics" in result:
        sections.append(Section("With your ground truth (mean over pairs)", text=(
            "SGBM searched up to each pair's largest ground-truth disparity (the networks were not given "
            "it); the hybrid takes SGBM's disparity where its left-right check passes and the student's "
            "elsewhere (`cststereo predict --fuse-sgbm`)."), table=result["metrics"]))
    for name in result["pairs"]:
        sections.append(Section(f"Pair {name}", figures=[(
            f"{name}: left image, the pretrained model, SGBM and the CST student (one colour range), the "
            "student's confidence w_soft", f"figures/{name}.png")]))
    sections.append(Section("Use the student", text=(
        f"{result['checkpoint']} records its prediction scale (x{c['predict_scale']:g}), so "
        f"`cststereo predict -c {ckpt} --left L --right R --out OUT` runs it at that scale without --scale; "
        "evaluate and export use it too. Every pair's outputs: student/, pretrained/ and sgbm/ hold NAME.pfm "
        "(disparity in px of your images) and NAME.png (colour, with its bar); student/NAME_w_soft.* is the "
        "student's confidence; metrics.json holds every number of this report.")))
    intro = "cststereo adapt: your pairs, self-trained without labels, side by side with SGBM and the start model."
    return write_report(out, "Self-training on your pairs", sections, intro=intro)
