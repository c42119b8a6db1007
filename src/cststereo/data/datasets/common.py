"""What every dataset reader shares: the image and disparity file suffixes,
:func:`rescale_sample`, :class:`PairFiles` (the files of one pair), :class:`PairListDataset`
(which reads a list of them into samples, opening label files only when asked) and the checks
with which the readers explain a wrong root, option or missing file.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from cststereo import io
from cststereo.errors import ConfigError, FileFormatError
from cststereo.resize import resize_view, scaled_size
from cststereo.types import StereoSample


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".tif", ".tiff", ".webp")
DISP_SUFFIXES = (".pfm", ".png", ".npy")


def _resize_nearest(x: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """C,H,W (any dtype) -> C,h,w by nearest sampling at pixel centres: no values are mixed."""
    out = F.interpolate(x[None].float(), size=(h, w), mode="nearest-exact")[0]
    return out.to(x.dtype)


def rescale_sample(sample: StereoSample, scale: float) -> StereoSample:
    """Resize a sample by ``scale`` (e.g. 0.5): images antialiased-bilinear, labels nearest.

    Output size is round(H * scale) x round(W * scale). Disparity values are multiplied by the
    actual width ratio. Ground truth uses nearest sampling at pixel centres so invalid pixels
    never mix into valid ones (and occlusion edges are not blurred). Tensors in ``meta`` with
    the image size (e.g. KITTI ``obj_map``) are resized the same way. ``sample.scale`` is
    multiplied by ``scale``; other meta (calibration, ndisp) stays in the files' pixels.
    """
    if scale <= 0:
        raise ConfigError(f"scale must be > 0, got {scale}")
    if scale == 1.0:
        return sample
    H, W = sample.size
    h, w = scaled_size(H, W, scale)
    meta = {k: (_resize_nearest(v, h, w) if isinstance(v, torch.Tensor) and v.shape[-2:] == (H, W) else v)
            for k, v in sample.meta.items()}
    out = StereoSample(resize_view(sample.left[None], (h, w))[0], resize_view(sample.right[None], (h, w))[0],
                       name=sample.name, dataset=sample.dataset, scale=sample.scale * scale, meta=meta)
    if sample.disp is not None:
        out.disp = _resize_nearest(sample.disp, h, w) * (w / W)  # 1,h,w
        out.valid = _resize_nearest(sample.valid, h, w) if sample.valid is not None else None
        out.nocc = _resize_nearest(sample.nocc, h, w) if sample.nocc is not None else None
    return out


@dataclass(frozen=True)
class PairFiles:
    """Files of one stereo pair; label paths are None when absent or not wanted.

    disp_scale: divisor for 16-bit PNG disparity (None: 256). nocc_mask: PNG, 255 = visible.
    nocc_disp: a second disparity whose valid pixels are the non-occluded ones (KITTI disp_noc).
    """

    name: str
    left: Path
    right: Path
    disp: Path | None = None
    disp_scale: float | None = None
    nocc_mask: Path | None = None
    nocc_disp: Path | None = None
    obj_map: Path | None = None
    calib: Path | None = None
    meta: dict[str, Any] = field(default_factory=dict)


def _to_chw(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))  # 3,H,W


def _check_size(what: Path, shape: tuple[int, ...], ref: Path, size: tuple[int, int]) -> None:
    if tuple(shape[:2]) != tuple(size):
        raise FileFormatError(f"{what} is {shape[0]}x{shape[1]} but {ref} is {size[0]}x{size[1]}")


def _check_common(labels: bool, limit: int | None, scale: float) -> None:
    if not isinstance(labels, bool):
        raise ConfigError(f"labels must be True or False, got {labels!r}")
    if limit is not None and (not isinstance(limit, int) or limit < 0):
        raise ConfigError(f"limit must be None or an integer >= 0, got {limit!r}")
    if not (isinstance(scale, (int, float)) and scale > 0):
        raise ConfigError(f"scale must be a number > 0, got {scale!r}")


class PairListDataset(Dataset):
    """A sorted list of :class:`PairFiles` read into :class:`StereoSample`s.

    ``valid_max``: pixels with d >= valid_max are marked invalid (SceneFlow: 512).
    The dataset readers below only build the file list; this class does the reading.
    """

    def __init__(self, files: Iterable[PairFiles], *, dataset: str, labels: bool = True,
                 limit: int | None = None, scale: float = 1.0, valid_max: float | None = None):
        _check_common(labels, limit, scale)
        self.files = sorted(files, key=lambda f: (f.name, str(f.left)))
        if limit is not None:
            self.files = self.files[:limit]
        self.dataset, self.labels, self.scale, self.valid_max = dataset, labels, float(scale), valid_max

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> StereoSample:
        f = self.files[index]
        left = io.read_image(f.left, dtype="float32")  # H,W,3
        right = io.read_image(f.right, dtype="float32")
        _check_size(f.right, right.shape, f.left, left.shape[:2])
        meta = dict(f.meta, left_path=str(f.left))
        if f.calib is not None and f.calib.is_file():
            calib = io.read_middlebury_calib(f.calib)
            meta.update(calib=calib.to_dict(), ndisp=calib.ndisp)
        sample = StereoSample(_to_chw(left), _to_chw(right), name=f.name, dataset=self.dataset, meta=meta)
        if self.labels and f.disp is not None:
            self._attach_labels(sample, f, left.shape[:2])
        return rescale_sample(sample, self.scale)

    def _attach_labels(self, sample: StereoSample, f: PairFiles, size: tuple[int, int]) -> None:
        png_scale = f.disp_scale if f.disp.suffix.lower() == ".png" else None
        disp, valid = io.read_disparity(f.disp, scale=png_scale)  # H,W float32, H,W bool
        _check_size(f.disp, disp.shape, f.left, size)
        if self.valid_max is not None:
            valid &= disp < self.valid_max
            disp = np.where(valid, disp, np.float32(0))
        nocc = None
        if f.nocc_mask is not None:
            nocc = io.read_mask_png(f.nocc_mask, value=255)
            _check_size(f.nocc_mask, nocc.shape, f.left, size)
        elif f.nocc_disp is not None:
            noc_d, nocc = io.read_disparity(f.nocc_disp, scale=f.disp_scale)
            _check_size(f.nocc_disp, noc_d.shape, f.left, size)
        sample.disp = torch.from_numpy(np.ascontiguousarray(disp))[None]  # 1,H,W
        sample.valid = torch.from_numpy(valid)[None]  # 1,H,W
        sample.nocc = torch.from_numpy(nocc & valid)[None] if nocc is not None else None  # 1,H,W
        if f.obj_map is not None:
            obj = io.read_image(f.obj_map)[..., 0]
            _check_size(f.obj_map, obj.shape, f.left, size)
            sample.meta["obj_map"] = torch.from_numpy(np.ascontiguousarray(obj))[None]  # 1,H,W uint8


def _root(root, dataset: str, layout: str) -> Path:
    if root is None or str(root) == "":
        raise ConfigError(f"{dataset}: 'root' is required; expected layout:\n{layout}")
    p = Path(root).expanduser()
    if not p.is_dir():
        raise FileFormatError(f"{dataset}: root {p} is not a directory; expected layout:\n{layout}")
    return p


def _choice(dataset: str, key: str, value, options: Sequence) -> Any:
    if value not in options:
        raise ConfigError(f"{dataset}: {key}={value!r} is not one of {', '.join(map(repr, options))}")
    return value


def _require(path: Path, what: str, hint: str = "") -> Path:
    if not path.is_file():
        raise FileFormatError(f"{what} {path} not found{hint}")
    return path


def _nonempty(files: list[PairFiles], dataset: str, where: Path, layout: str) -> list[PairFiles]:
    if not files:
        raise FileFormatError(f"{dataset}: no stereo pairs found under {where}; expected layout:\n{layout}")
    return files


_NO_LABELS = " (to read the images only: --data labels=false on the command line, labels=False in Python)"
