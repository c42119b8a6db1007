"""Classical anchors for self-training (an option of this project, not the paper's).

With ``anchor.method="sgbm"`` OpenCV SGBM's left-right-checked disparity of each full unlabelled
image replaces the teacher's pseudo-label wherever SGBM has one, with weight ``anchor.weight``
(the teacher's label and w_soft elsewhere). SGBM runs once per image; its search range comes from
the start model's prediction (:func:`anchor_range`), so no label is ever read.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

from cststereo.baselines import range_from_prediction as anchor_range  # SGBM's range from a prediction
from cststereo.errors import ConfigError

__all__ = ["AnchorConfig", "anchor_range", "sgbm_anchor", "with_anchor"]


@dataclass(frozen=True)
class AnchorConfig:
    """The anchors of a self-training run (``--set anchor.KEY=VALUE``).

    method: "none" (the paper: the teacher's labels alone) or "sgbm" (needs opencv-python-headless).
    weight: the loss weight of an anchored pixel.
    uniqueness: SGBM's uniqueness ratio (%, OpenCV's uniquenessRatio): a larger one leaves out more
        ambiguous matches (fewer, cleaner anchors; the teacher labels the pixels left out). 10 is
        the SGBM baseline's setting; 30 (42 % fewer wrong anchors) gained a little on `train` and
        lost on `test` (docs/anchors.md "Stricter anchors").
    fill: what trains the pixels SGBM leaves without an anchor: "teacher" (its label with the
        filter's weight, the recipes) or "none" (weight 0: the anchors alone, an ablation that
        measures what the teacher's labels add).
    """

    method: Literal["none", "sgbm"] = "none"
    weight: float = 1.0
    uniqueness: int = 10
    fill: Literal["teacher", "none"] = "teacher"

    def __post_init__(self) -> None:
        if self.method != "none" and not self.weight > 0:
            raise ConfigError(f"anchor.weight must be > 0, got {self.weight}")
        u = self.uniqueness
        if not (isinstance(u, int) and not isinstance(u, bool) and 0 <= u <= 100):
            raise ConfigError("anchor.uniqueness is SGBM's uniqueness ratio, a whole percentage in "
                              f"0..100; got {u!r}")

    @property
    def enabled(self) -> bool:
        return self.method != "none"


def sgbm_anchor(left: torch.Tensor, right: torch.Tensor, max_disp: float, uniqueness: int = 10) -> torch.Tensor:
    """OpenCV SGBM's left-right-checked disparity of one unlabelled pair (3,H,W views), 1,H,W,
    NaN where SGBM has none, searched up to ``max_disp`` (see :func:`anchor_range`) with
    uniqueness ratio ``uniqueness``."""
    from cststereo.baselines import sgbm_views

    return torch.from_numpy(sgbm_views(left, right, max_disp, fill=False, uniqueness=uniqueness))[None]


def with_anchor(maps: dict[str, torch.Tensor], anchor: torch.Tensor, weight: float,
                fill: str = "teacher") -> dict[str, torch.Tensor]:
    """Teacher maps with the pseudo-label replaced by ``anchor`` where it is finite (weight
    ``weight`` there); adds ``anchored`` (1 where replaced). Elsewhere the teacher's weight stays
    (``fill="teacher"``) or is 0 (``fill="none"``)."""
    anchor = anchor.to(maps["disp"].device)
    ok = torch.isfinite(anchor)
    rest = maps["weight"] if fill == "teacher" else torch.zeros_like(maps["weight"])
    return {**maps, "disp": torch.where(ok, anchor, maps["disp"]), "anchored": ok.float(),
            "weight": torch.where(ok, torch.full_like(rest, weight), rest)}
