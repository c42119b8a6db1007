"""``cststereo metrics``: score one predicted disparity map against ground truth."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from cststereo.errors import FileFormatError, InputError

HELP = "score a predicted disparity file against a ground-truth file (EPE, D1, bad-x, RMSE)"

DESCRIPTION = """\
Score one predicted disparity map against ground truth and print EPE (px), KITTI D1 (%:
error > 3 px AND > 5 % of the GT), bad-1/2/3/4 (% of pixels with error > 1/2/3/4 px), RMSE (px)
and the number of scored pixels.

Files (by extension): .pfm (float, +inf = unknown), .png (KITTI 16-bit, d = value / 256,
0 = unknown), .npy (H,W float array).

Scored pixels = GT valid (finite and > 0) AND --valid mask AND GT < --max-disp (when given).

Prediction rules:
  * a NaN or inf anywhere in a .pfm/.npy prediction is an error (not silently masked);
  * a 0 in a KITTI .png prediction is scored as disparity 0 (no background interpolation).

--valid: a mask PNG, where pixels equal to --mask-value (default 255) are valid; this matches
Middlebury/ETH3D mask0nocc.png (255 = non-occluded, 128 = occluded, 0 = unknown) and any
0/255 or 1-bit mask. Or a .npy array: nonzero / True = valid.

All inputs must have the same height and width. Bad input (missing or truncated file, size
mismatch, NaN/inf prediction, no pixel left to score) gives a one-line error and exit code 1.

Example:
  cststereo metrics --pred out/disp0.pfm --gt MiddEval3/trainingH/Adirondack/disp0GT.pfm \\
      --valid MiddEval3/trainingH/Adirondack/mask0nocc.png --max-disp 192 --json
"""

KEYS = ("epe", "d1", "bad1", "bad2", "bad3", "bad4", "rmse")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pred", required=True, metavar="FILE", help="predicted disparity (.pfm/.png/.npy)")
    parser.add_argument("--gt", required=True, metavar="FILE", help="ground-truth disparity (.pfm/.png/.npy)")
    parser.add_argument("--valid", metavar="FILE", default=None,
                        help="extra mask of pixels to score (.png: == --mask-value; .npy: nonzero)")
    parser.add_argument("--mask-value", type=int, default=255, metavar="N",
                        help="pixel value that marks a valid pixel in a --valid PNG (default 255)")
    parser.add_argument("--max-disp", type=float, default=None, metavar="D",
                        help="score only pixels with GT disparity < D (e.g. 192)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")


def _drop_channel(arr: np.ndarray) -> np.ndarray:
    """H,W from 1,H,W or H,W,1 (as :func:`cststereo.io.read_disparity` accepts)."""
    if arr.ndim == 3 and arr.shape[0] == 1:
        return arr[0]
    if arr.ndim == 3 and arr.shape[-1] == 1:
        return arr[..., 0]
    return arr


def read_prediction(path: str | Path) -> np.ndarray:
    """Read a predicted disparity as float32 H,W with its raw values (no invalid-pixel zeroing).

    Raises :class:`InputError` when a .pfm/.npy prediction holds NaN or inf.
    """
    from cststereo.io import read_disparity_raw

    p = Path(path)
    disp = read_disparity_raw(p)
    bad = int((~np.isfinite(disp)).sum())
    if bad:
        raise InputError(f"{p}: prediction has {bad} NaN/inf values of {disp.size}; "
                         "a prediction must be finite everywhere")
    return disp


def read_valid_mask(path: str | Path, mask_value: int = 255) -> np.ndarray:
    """Read a ``--valid`` mask: PNG pixels equal to ``mask_value``, or a .npy array's nonzero."""
    from cststereo.io import read_mask_png

    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".png":
        return read_mask_png(p, value=mask_value)
    if suffix == ".npy":
        if not p.is_file():
            raise FileFormatError(f"{p}: not found")
        from cststereo.io import load_npy

        arr = _drop_channel(load_npy(p, "mask"))
        if arr.ndim != 2:
            raise FileFormatError(f"{p}: mask must be an H,W array, got shape {arr.shape}")
        return arr.astype(bool)
    raise FileFormatError(f"{p}: unknown mask format {suffix!r}; expected .png or .npy")


def compute(pred_path, gt_path, valid_path=None, *, max_disp=None, mask_value: int = 255) -> dict:
    """Metrics of one prediction file against one GT file (see :func:`cststereo.metrics.disparity_metrics`)."""
    from cststereo.io import read_disparity
    from cststereo.metrics import disparity_metrics

    pred = read_prediction(pred_path)
    gt, gt_valid = read_disparity(gt_path)
    if pred.shape != gt.shape:
        raise InputError(f"pred {pred.shape[0]}x{pred.shape[1]} and gt {gt.shape[0]}x{gt.shape[1]} "
                         "sizes differ")
    valid = gt_valid
    if valid_path is not None:
        extra = read_valid_mask(valid_path, mask_value)
        if extra.shape != gt.shape:
            raise InputError(f"mask {extra.shape[0]}x{extra.shape[1]} (--valid) and gt "
                             f"{gt.shape[0]}x{gt.shape[1]} sizes differ")
        valid = valid & extra
    result = disparity_metrics(pred, gt, valid, max_disp=max_disp)
    if result["n_pixels"] == 0:
        raise InputError("no pixel left to score: the GT has no valid pixel inside the mask"
                         + (f" with d < {max_disp:g}" if max_disp is not None else "")
                         + (f" (a --valid PNG counts pixels == {mask_value} as valid)" if valid_path else ""))
    return result


def format_table(result: dict) -> str:
    """A small human-readable table of the metrics."""
    units = {"epe": "px", "rmse": "px"}
    lines = [f"{'metric':<8}{'value':>12}"]
    for k in KEYS:
        lines.append(f"{k:<8}{result[k]:>12.4f} {units.get(k, '%')}")
    lines.append(f"{'pixels':<8}{result['n_pixels']:>12d}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    result = compute(args.pred, args.gt, args.valid, max_disp=args.max_disp, mask_value=args.mask_value)
    if args.json:
        print(json.dumps({k: result[k] for k in KEYS + ("n_pixels",)}))
    else:
        print(format_table(result))
    return 0
