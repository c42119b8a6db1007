"""The Middlebury 2014 Motorcycle pair bundled with scikit-image (4x smaller than the original):
one real calibrated pair with dense ground truth that needs no download.
"""
from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from cststereo.data.datasets.common import _check_common, _to_chw, rescale_sample
from cststereo.data.registry import register_dataset
from cststereo.types import StereoSample


# calibration of the 741x500 skimage copy (its docstring); doffs and focal in these pixels
_MOTORCYCLE_CALIB = {"focal": 994.978, "cx": 311.193, "cy": 254.877, "doffs": 31.086, "baseline": 193.001,
                     "width": 741, "height": 500}


@register_dataset("motorcycle", "Middlebury 2014 Motorcycle (4x smaller) bundled in scikit-image, offline")
class Motorcycle(Dataset):
    """One real calibrated pair with dense GT, no download: ``skimage.data.stereo_motorcycle()``.

    500x741; GT +inf (about 7.35 %) becomes valid = False; left (x, y) matches right (x - d, y).
    ``scale`` resizes the images (antialiased) and the GT (nearest) and multiplies d by it.
    """

    def __init__(self, *, scale: float = 1.0, labels: bool = True, limit: int | None = None):
        _check_common(labels, limit, scale)
        self.scale, self.labels = float(scale), labels
        self._len = 1 if limit is None else min(1, limit)
        self._cache: StereoSample | None = None

    def __len__(self) -> int:
        return self._len

    def _load(self) -> StereoSample:
        from skimage import data as skdata

        left, right, disp = skdata.stereo_motorcycle()  # H,W,3 uint8 x2; H,W float32 (+inf = no GT)
        valid = np.isfinite(disp)
        disp = np.where(valid, disp, 0).astype(np.float32)
        t = lambda a: _to_chw(a.astype(np.float32))  # noqa: E731
        return StereoSample(t(left), t(right), torch.from_numpy(disp)[None], torch.from_numpy(valid)[None],
                            None, name="Motorcycle", dataset="motorcycle",
                            meta={"calib": dict(_MOTORCYCLE_CALIB)})

    def __getitem__(self, index: int) -> StereoSample:
        if not -self._len <= index < self._len:
            raise IndexError(f"motorcycle: index {index} out of range for {self._len} sample(s)")
        if self._cache is None:
            self._cache = self._load()
        s = self._cache
        s = StereoSample(s.left.clone(), s.right.clone(), s.disp.clone(), s.valid.clone(), None,
                         s.name, s.dataset, 1.0, {"calib": dict(s.meta["calib"])})
        if not self.labels:
            s = s.unlabelled()
        return rescale_sample(s, self.scale)
