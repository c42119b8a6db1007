"""Classical baselines to compare against: OpenCV's semi-global block matching (SGBM).

Needs the optional dependency ``opencv-python-headless`` (``pip install cststereo[sgbm]``); every
function raises :class:`cststereo.errors.ConfigError` saying so when it is missing.
"""
from __future__ import annotations

import math

import numpy as np

from cststereo.errors import ConfigError, InputError


def have_opencv() -> bool:
    try:
        import cv2  # noqa: F401
    except ImportError:
        return False
    return True


def require_opencv(what: str = "SGBM"):
    """The ``cv2`` module, or a ConfigError that says how to install it."""
    try:
        import cv2
    except ImportError:
        raise ConfigError(f"{what} needs OpenCV: pip install opencv-python-headless "
                          "(or pip install 'cststereo[sgbm]')") from None
    return cv2


def sgbm_disparity(left: np.ndarray, right: np.ndarray, max_disp: float, *, block: int = 5,
                   fill: bool = True, uniqueness: int = 10) -> np.ndarray:
    """SGBM (3-way) disparity of the left view, H,W float32 px, positive.

    left, right: H,W,3 uint8 RGB. ``max_disp`` sets ``numDisparities`` (10 % margin, a multiple of
    16, below the image width); ``P1 = 8 * 3 * block**2``, ``P2 = 32 * 3 * block**2``, speckle window 100 (range 2),
    left-right check 1 px, uniqueness ratio ``uniqueness`` (OpenCV's ``uniquenessRatio``, %: a
    pixel is left invalid unless its best cost beats the second best, more than one disparity
    away, by that margin; larger: fewer, cleaner matches). With ``fill`` the pixels SGBM leaves
    invalid get the background value of their row (:func:`fill_holes`), so every pixel has a
    disparity.
    """
    cv2 = require_opencv()
    left, right = np.asarray(left), np.asarray(right)
    if left.shape != right.shape or left.ndim != 3 or left.shape[2] != 3:
        raise InputError(f"SGBM needs two H,W,3 images of one size, got {left.shape} and {right.shape}")
    if left.dtype != np.uint8 or right.dtype != np.uint8:
        raise InputError(f"SGBM needs uint8 images, got {left.dtype} and {right.dtype}")
    if not (math.isfinite(max_disp) and max_disp > 0):
        raise InputError(f"SGBM: max_disp must be a positive number, got {max_disp}")
    if not (isinstance(uniqueness, (int, np.integer)) and 0 <= uniqueness <= 100):
        raise InputError(f"SGBM: uniqueness is a whole percentage in 0..100, got {uniqueness!r}")
    ndisp = max(16, int(math.ceil(max_disp * 1.1 / 16.0)) * 16)
    width = left.shape[1]
    if width <= 16:
        raise InputError(f"SGBM needs images wider than 16 px, got {width}")
    ndisp = min(ndisp, (width - 1) // 16 * 16)  # no disparity reaches the width (OpenCV fails beyond it)
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=ndisp, blockSize=block,
                                 P1=8 * 3 * block ** 2, P2=32 * 3 * block ** 2, disp12MaxDiff=1,
                                 uniquenessRatio=int(uniqueness), speckleWindowSize=100, speckleRange=2,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    bgr_l, bgr_r = np.ascontiguousarray(left[..., ::-1]), np.ascontiguousarray(right[..., ::-1])
    disp = sgbm.compute(bgr_l, bgr_r).astype(np.float32) / 16.0
    return fill_holes(disp) if fill else np.where(disp > 0, disp, np.nan).astype(np.float32)


def fill_holes(disp: np.ndarray) -> np.ndarray:
    """Invalid pixels (<= 0 or NaN) get the smaller of the nearest valid values to their left and
    right on the same row (the background side, as the KITTI devkit's interpolation does); a row
    with no valid pixel becomes 0."""
    d = np.asarray(disp, np.float32)
    if d.ndim != 2:
        raise InputError(f"fill_holes needs an H,W map, got shape {d.shape}")
    out = d.copy()
    h, w = out.shape
    idx = np.arange(w)
    for y in range(h):
        row = out[y]
        bad = ~(row > 0)
        if not bad.any():
            continue
        if bad.all():
            row[:] = 0.0
            continue
        last_left = np.maximum.accumulate(np.where(~bad, idx, -1))
        next_right = np.minimum.accumulate(np.where(~bad, idx, w)[::-1])[::-1]
        lv = np.where(last_left >= 0, row[np.clip(last_left, 0, w - 1)], np.inf)
        rv = np.where(next_right < w, row[np.clip(next_right, 0, w - 1)], np.inf)
        row[bad] = np.minimum(lv, rv)[bad]
    return out


def sgbm_sample(sample, max_disp: float | None = None) -> np.ndarray:
    """SGBM on a :class:`cststereo.types.StereoSample` (3,H,W float 0..255 views).

    ``max_disp`` defaults to the sample's largest ground-truth disparity (the setting of the
    project's real-scene comparisons: SGBM is given the scene's range) and must be given for an
    unlabelled sample.
    """
    return sgbm_views(sample.left, sample.right, _gt_range(sample) if max_disp is None else max_disp)


def _gt_range(sample) -> float:
    """The largest ground-truth disparity of a sample (SGBM's search range in the comparisons)."""
    if sample.disp is None:
        raise InputError(f"SGBM on {sample.name}: no ground truth to take the disparity range from; "
                         "give max_disp")
    gt = sample.disp[0].numpy()
    ok = np.isfinite(gt) & (sample.valid[0].numpy() if sample.valid is not None else True)
    return float(gt[ok].max())


def sgbm_views(left, right, max_disp: float, *, fill: bool = True, uniqueness: int = 10) -> np.ndarray:
    """:func:`sgbm_disparity` of two 3,H,W float tensors with values 0..255 (the project's views)."""
    to_u8 = lambda t: t.detach().cpu().permute(1, 2, 0).numpy().round().clip(0, 255).astype(np.uint8)  # noqa: E731
    return sgbm_disparity(to_u8(left), to_u8(right), max_disp, fill=fill, uniqueness=uniqueness)


def range_from_prediction(pred) -> float:
    """SGBM's search range from a model's prediction (tensor or array; no label read): 1.25x its
    99th percentile, at least 16 px (:func:`sgbm_disparity` adds its own 10 % margin). The range
    of the self-training anchors and of :func:`fuse_sgbm`."""
    import torch

    top = float(torch.quantile(torch.as_tensor(pred).detach().float().flatten().cpu(), 0.99))
    return max(16.0, 1.25 * top)


def fuse_sgbm(disp: np.ndarray, left, right, max_disp: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A network's disparity ``disp`` (H,W px) with SGBM's left-right-checked disparity of the
    views (3,H,W tensors, 0..255) put in wherever SGBM has one, searched up to ``max_disp``
    (default: :func:`range_from_prediction` of ``disp``, so no label is read). Returns (fused H,W
    float32, H,W bool: where SGBM's value was taken)."""
    disp = np.asarray(disp, np.float32)
    if disp.shape != tuple(left.shape[-2:]):
        raise InputError(f"fuse_sgbm: disparity {disp.shape} and views {tuple(left.shape[-2:])} differ in size")
    if max_disp is None:
        max_disp = range_from_prediction(disp)
    checked = sgbm_views(left, right, max_disp, fill=False)
    took = np.isfinite(checked)
    return np.where(took, checked, disp).astype(np.float32), took


def sgbm_predict(left, right, max_disp: float, scale: float = 1.0, *, uniqueness: int = 10
                 ) -> tuple[np.ndarray, np.ndarray]:
    """SGBM as a stereo method of its own (``cststereo predict -c sgbm``): views 3,H,W (0..255),
    run on the views resized by ``scale`` with the range ``max_disp`` (px of these views) scaled
    with them. Returns (disparity H,W float32 px of these views, every pixel filled as in
    :func:`sgbm_disparity`; H,W bool: where SGBM's left-right-checked match was kept, not filled)."""
    import torch

    from cststereo.resize import resize_disparity, resize_view, scaled_size

    h, w = left.shape[-2:]
    size = scaled_size(h, w, scale)
    if size != (h, w):
        left, right = (resize_view(v[None].float(), size)[0] for v in (left, right))
    raw = sgbm_views(left, right, max_disp * size[1] / w, fill=False, uniqueness=uniqueness)
    filled, checked = fill_holes(raw), np.isfinite(raw)
    if size != (h, w):
        filled = resize_disparity(torch.from_numpy(filled)[None, None], h, w)[0, 0].numpy()
        rows = np.minimum((np.arange(h) * size[0]) // h, size[0] - 1)
        cols = np.minimum((np.arange(w) * size[1]) // w, size[1] - 1)
        checked = checked[rows[:, None], cols[None, :]]
    return filled.astype(np.float32), checked


def sgbm_at_scale(sample, scale: float, max_disp: float | None = None) -> np.ndarray:
    """:func:`sgbm_sample` run on the views resized by ``scale`` (the range, in the sample's
    pixels, scaled with them), its disparity resized back to the sample's size in the sample's
    pixels (like ``evaluate --scale``); ``scale`` 1 is :func:`sgbm_sample` itself."""
    if scale == 1:
        return sgbm_sample(sample, max_disp)
    rng = _gt_range(sample) if max_disp is None else max_disp
    return sgbm_predict(sample.left, sample.right, rng, scale)[0]


def evaluate_sgbm(dataset, scale: float = 1.0) -> dict:
    """SGBM on every labelled sample of ``dataset`` (each given its own GT range), scored like
    ``cststereo evaluate --benchmark plain``: ``{"aggregate": mean over images of the per-image
    metrics, "per_image": [{"name", "epe", ...}]}`` on the valid, finite GT pixels. ``scale``: run
    on the views resized by it and score the disparity resized back (:func:`sgbm_at_scale`)."""
    from cststereo import metrics as M

    rows = []
    for i in range(len(dataset)):
        s = dataset[i]
        if s.disp is None:
            raise InputError(f"SGBM evaluation: sample {s.name or i} has no ground truth")
        gt = s.disp[0].numpy()
        valid = (s.valid[0].numpy() if s.valid is not None else True) & np.isfinite(gt)
        rows.append({"name": s.name or str(i), **M.disparity_metrics(sgbm_at_scale(s, scale), gt, valid)})
    return {"aggregate": M.aggregate(rows, "per_image"), "per_image": rows}
