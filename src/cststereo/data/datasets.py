"""Readers for the real stereo datasets, in their original layouts, as torch ``Dataset``s.

Every reader returns :class:`cststereo.types.StereoSample` (left/right 3,H,W float32 0..255,
disp 1,H,W px, valid/nocc 1,H,W bool) and is registered, e.g.
``build_dataset("kitti2015", root="/data/kitti15", labels=False)``.

Common keyword arguments:

* ``labels``: False = never open label files (disparity, masks, object maps) and return
  unlabelled samples, which is what self-training is allowed to see. Calibration files
  (not labels) are still read.
* ``limit``: keep the first ``limit`` pairs after sorting by name (deterministic).
* ``scale``: resize factor, e.g. 0.5 for half resolution (see :func:`rescale_sample`).

Layouts and file formats follow the datasets' public releases (each reader's docstring says which). A missing root or a
root that does not match the layout raises :class:`FileFormatError` showing the layout.
"""
from __future__ import annotations

import json

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from cststereo import io
from cststereo.data.registry import register_dataset
from cststereo.errors import ConfigError, FileFormatError
from cststereo.resize import resize_view, scaled_size
from cststereo.types import StereoSample

__all__ = [
    "ETH3D", "FolderDataset", "Holopix50k", "InStereo2K", "KITTI2012", "KITTI2015",
    "MIDDEVAL3_OFFICIAL_TRAIN", "MIDDEVAL3_TRAINING_SCENES", "Middlebury2014", "Motorcycle",
    "PairFiles", "PairListDataset", "SceneFlow", "rescale_sample",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".tif", ".tiff", ".webp")
DISP_SUFFIXES = (".pfm", ".png", ".npy")

MIDDEVAL3_TRAINING_SCENES = (
    "Adirondack", "ArtL", "Jadeplant", "Motorcycle", "MotorcycleE", "Piano", "PianoL", "Pipes",
    "Playroom", "Playtable", "PlaytableP", "Recycle", "Shelves", "Teddy", "Vintage",
)
# The 10 "evaluation-training" scenes (RAFT-Stereo's official_train.txt per its maintainer:
# the E/L/P variants, ArtL and Teddy dropped). Not read from the file itself.
MIDDEVAL3_OFFICIAL_TRAIN = (
    "Adirondack", "Jadeplant", "Motorcycle", "Piano", "Pipes", "Playroom", "Playtable",
    "Recycle", "Shelves", "Vintage",
)


# ----------------------------------------------------------------------------------------------
# resizing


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


# ----------------------------------------------------------------------------------------------
# the generic pair-list dataset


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


# ----------------------------------------------------------------------------------------------
# helpers for the readers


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


# ----------------------------------------------------------------------------------------------
# SceneFlow

_SCENEFLOW_LAYOUT = """\
  RAFT-Stereo layout:
    <root>/FlyingThings3D/frames_{clean,final}pass/{TRAIN,TEST}/{A,B,C}/NNNN/{left,right}/*.png
    <root>/Monkaa/frames_<pass>/<scene>/{left,right}/*.png
    <root>/Driving/frames_<pass>/{15mm,35mm}_focallength/scene_*/{fast,slow}/{left,right}/*.png
    disparity: the same paths with frames_<pass> -> disparity and .png -> .pfm
  merged (IGEV) layout:
    <root>/frames_<pass>/TRAIN/{A,B,C}/NNNN/left (things), TRAIN/<scene>/left (monkaa),
    TRAIN/<focal>/<scene>/<speed>/left (driving), TEST/{A,B,C}/NNNN/left; <root>/disparity/..."""

# glob of left images below a pass folder, per subset: (RAFT layout, merged layout)
_SF_GLOBS = {
    "things": ("{split}/*/*/left/*.png", "{split}/*/*/left/*.png"),
    "monkaa": ("*/left/*.png", "{split}/*/left/*.png"),
    "driving": ("*/*/*/left/*.png", "{split}/*/*/*/left/*.png"),
}
_SF_DIRS = {"things": "FlyingThings3D", "monkaa": "Monkaa", "driving": "Driving"}


@register_dataset("sceneflow", "SceneFlow (FlyingThings3D, Monkaa, Driving), RAFT-Stereo or merged IGEV layout")
class SceneFlow(PairListDataset):
    """SceneFlow: dense PFM disparity, valid = 0 < d < ``valid_max`` (512 as in RAFT-Stereo/IGEV).

    ``subsets``: any of things/monkaa/driving (default: all present; TEST holds things only).
    ``render_pass``: "clean" or "final"; ``split``: "TRAIN" or "TEST".
    """

    LAYOUT = _SCENEFLOW_LAYOUT

    def __init__(self, root, *, subsets: Sequence[str] | str | None = None, render_pass: str = "final",
                 split: str = "TRAIN", valid_max: float | None = 512.0, labels: bool = True,
                 limit: int | None = None, scale: float = 1.0):
        base = _root(root, "sceneflow", self.LAYOUT)
        _choice("sceneflow", "render_pass", render_pass, ("clean", "final"))
        _choice("sceneflow", "split", split, ("TRAIN", "TEST"))
        wanted = self._subsets(subsets, split)
        pass_dir = f"frames_{render_pass}pass"
        if any((base / d).is_dir() for d in _SF_DIRS.values()):
            files = self._raft_layout(base, pass_dir, split, wanted, explicit=subsets is not None, labels=labels)
        elif (base / pass_dir).is_dir():
            files = self._merged_layout(base / pass_dir, split, wanted, labels=labels)
        else:
            raise FileFormatError(f"sceneflow: {base} has neither FlyingThings3D/, Monkaa/, Driving/ "
                                  f"nor {pass_dir}/; expected layout:\n{self.LAYOUT}")
        _nonempty(files, "sceneflow", base, self.LAYOUT)
        super().__init__(files, dataset="sceneflow", labels=labels, limit=limit, scale=scale, valid_max=valid_max)

    @staticmethod
    def _subsets(subsets, split: str) -> tuple[str, ...]:
        if subsets is None:
            return ("things",) if split == "TEST" else ("things", "monkaa", "driving")
        names = (subsets,) if isinstance(subsets, str) else tuple(subsets)
        for n in names:
            _choice("sceneflow", "subsets", n, tuple(_SF_DIRS))
        if split == "TEST" and set(names) - {"things"}:
            raise ConfigError("sceneflow: split TEST exists for subset 'things' only")
        return names

    @classmethod
    def _raft_layout(cls, base: Path, pass_dir: str, split: str, wanted, *, explicit: bool,
                     labels: bool) -> list[PairFiles]:
        files = []
        for subset in wanted:
            top = base / _SF_DIRS[subset] / pass_dir
            if not top.is_dir():
                if explicit:
                    raise FileFormatError(f"sceneflow: {top} not found; expected layout:\n{cls.LAYOUT}")
                continue
            files += cls._pairs(top, _SF_GLOBS[subset][0].format(split=split), subset, labels)
        return files

    @classmethod
    def _merged_layout(cls, top: Path, split: str, wanted, *, labels: bool) -> list[PairFiles]:
        files = []
        for subset in wanted:
            files += cls._pairs(top, _SF_GLOBS[subset][1].format(split=split), subset, labels)
        return files

    @staticmethod
    def _pairs(top: Path, pattern: str, subset: str, labels: bool) -> list[PairFiles]:
        out = []
        for left in sorted(top.glob(pattern)):
            rel = left.relative_to(top)  # .../left/0006.png
            right = _require(left.parent.parent / "right" / left.name, "sceneflow: right image")
            disp = None
            if labels:
                disp = _require(top.parent / "disparity" / rel.with_suffix(".pfm"), "sceneflow: disparity", _NO_LABELS)
            name = "/".join((subset, *rel.parent.parent.parts, left.stem))
            out.append(PairFiles(name, left, right, disp=disp, meta={"subset": subset}))
        return out


# ----------------------------------------------------------------------------------------------
# KITTI


class _KITTI(PairListDataset):
    """KITTI: uint16 PNG disparity (value / 256, 0 = invalid); disp/valid from the occ map,
    nocc from the noc map (when that folder exists). Only the reference frames ``*_10.png``."""

    YEAR = ""
    LEFT = RIGHT = OCC = NOC = ""
    OBJ: str | None = None

    @classmethod
    def layout(cls) -> str:
        obj = f", {cls.OBJ}/ (optional)" if cls.OBJ else ""
        return (f"  <root>/{{training,testing}}/{cls.LEFT}/NNNNNN_10.png, {cls.RIGHT}/NNNNNN_10.png\n"
                f"  <root>/training/{cls.OCC}/NNNNNN_10.png, {cls.NOC}/ (optional){obj}\n"
                f"  (root may also be the training or testing folder itself)")

    def __init__(self, root, *, split: str = "training", labels: bool = True, limit: int | None = None,
                 scale: float = 1.0):
        name = f"kitti{self.YEAR}"
        base = _root(root, name, self.layout())
        _choice(name, "split", split, ("training", "testing"))
        folder = base if (base / self.LEFT).is_dir() else base / split
        if not (folder / self.LEFT).is_dir():
            raise FileFormatError(f"{name}: {folder / self.LEFT} not found; expected layout:\n{self.layout()}")
        use_labels = labels and (folder / self.OCC).is_dir()
        if labels and split == "training" and not use_labels:
            raise FileFormatError(f"{name}: ground truth folder {folder / self.OCC} not found{_NO_LABELS}")
        files = [self._pair(left, folder, use_labels) for left in sorted((folder / self.LEFT).glob("*_10.png"))]
        _nonempty(files, name, folder, self.layout())
        super().__init__(files, dataset=name, labels=labels, limit=limit, scale=scale)

    def _pair(self, left: Path, folder: Path, labels: bool) -> PairFiles:
        right = _require(folder / self.RIGHT / left.name, "kitti: right image")
        if not labels:
            return PairFiles(left.stem, left, right)
        occ = _require(folder / self.OCC / left.name, "kitti: disparity", _NO_LABELS)
        noc = _require(folder / self.NOC / left.name, "kitti: disparity") if (folder / self.NOC).is_dir() else None
        obj = folder / self.OBJ / left.name if self.OBJ else None
        return PairFiles(left.stem, left, right, disp=occ, disp_scale=256.0, nocc_disp=noc,
                         obj_map=obj if obj is not None and obj.is_file() else None)


@register_dataset("kitti2012", "KITTI 2012 stereo (colored_0/1, disp_occ / disp_noc)")
class KITTI2012(_KITTI):
    __doc__ = _KITTI.__doc__
    YEAR, LEFT, RIGHT, OCC, NOC = "2012", "colored_0", "colored_1", "disp_occ", "disp_noc"


@register_dataset("kitti2015", "KITTI 2015 stereo (image_2/3, disp_occ_0 / disp_noc_0, obj_map)")
class KITTI2015(_KITTI):
    __doc__ = (_KITTI.__doc__ or "") + "\n    ``obj_map`` (0 = background) goes to meta['obj_map'] (1,H,W uint8)."
    YEAR, LEFT, RIGHT, OCC, NOC, OBJ = "2015", "image_2", "image_3", "disp_occ_0", "disp_noc_0", "obj_map"


# ----------------------------------------------------------------------------------------------
# Middlebury

_MIDDLEBURY_LAYOUT = """\
  MiddEval3: <root>[/MiddEval3]/{training,test}{F,H,Q}/<Scene>/im0.png, im1.png, calib.txt,
             training also disp0GT.pfm (+inf = unknown) and mask0nocc.png (255 = non-occluded),
             in the scene folder or in training{F,H,Q}_GT/<Scene>/
  scenes2014: <root>/<Scene>-{perfect,imperfect}/im0.png, im1.png (im1E.png, im1L.png), disp0.pfm, calib.txt"""


@register_dataset("middlebury2014", "Middlebury 2014: MiddEval3 training/test F/H/Q, or scenes2014 folders")
class Middlebury2014(PairListDataset):
    """Middlebury 2014. valid = finite GT; nocc = mask0nocc == 255 (MiddEval3 only).

    ``resolution``: F, H or Q (MiddEval3); ``split``: training or test; ``scenes``: names to keep
    (e.g. :data:`MIDDEVAL3_OFFICIAL_TRAIN`); ``layout``: auto, middeval3 or scenes2014;
    ``variant`` (perfect/imperfect) and ``right_image`` (im1, im1E, im1L) for scenes2014.
    meta holds ``calib`` (dict) and ``ndisp`` from calib.txt, in the files' pixels.
    """

    LAYOUT = _MIDDLEBURY_LAYOUT

    def __init__(self, root, *, resolution: str = "H", split: str = "training",
                 scenes: Sequence[str] | None = None, layout: str = "auto", variant: str = "perfect",
                 right_image: str = "im1", labels: bool = True, limit: int | None = None, scale: float = 1.0):
        base = _root(root, "middlebury2014", self.LAYOUT)
        _choice("middlebury2014", "resolution", resolution, ("F", "H", "Q"))
        _choice("middlebury2014", "split", split, ("training", "test"))
        _choice("middlebury2014", "layout", layout, ("auto", "middeval3", "scenes2014"))
        _choice("middlebury2014", "variant", variant, ("perfect", "imperfect"))
        _choice("middlebury2014", "right_image", right_image, ("im1", "im1E", "im1L"))
        midd = base / "MiddEval3" if (base / "MiddEval3").is_dir() else base
        if layout == "middeval3" or (layout == "auto" and (midd / f"{split}{resolution}").is_dir()):
            top = midd / f"{split}{resolution}"
            gt_top = midd / f"{split}{resolution}_GT"  # GT zip unpacked beside the images
            dirs = self._scene_dirs(top, "", scenes)
            use_labels = labels and split == "training"
            files = [self._middeval3(d, gt_top / d.name, use_labels) for d in dirs]
        elif layout == "scenes2014" or (layout == "auto" and any(base.glob(f"*-{variant}"))):
            top = base
            dirs = self._scene_dirs(base, f"-{variant}", scenes)
            files = [self._scenes2014(d, variant, right_image, labels) for d in dirs]
        else:
            raise FileFormatError(f"middlebury2014: {base} has neither {split}{resolution}/ nor *-{variant}/ "
                                  f"folders; expected layout:\n{self.LAYOUT}")
        _nonempty(files, "middlebury2014", top, self.LAYOUT)
        super().__init__(files, dataset="middlebury2014", labels=labels, limit=limit, scale=scale)

    @classmethod
    def _scene_dirs(cls, top: Path, suffix: str, scenes) -> list[Path]:
        if not top.is_dir():
            raise FileFormatError(f"middlebury2014: {top} not found; expected layout:\n{cls.LAYOUT}")
        found = {d.name[:len(d.name) - len(suffix)]: d for d in sorted(top.iterdir())
                 if d.is_dir() and d.name.endswith(suffix) and (d / "im0.png").is_file()}
        if scenes is None:
            return list(found.values())
        unknown = [s for s in scenes if s not in found]
        if unknown:
            raise ConfigError(f"middlebury2014: scenes {unknown} not under {top}; found: {', '.join(found) or 'none'}")
        return [found[s] for s in scenes]

    @staticmethod
    def _middeval3(d: Path, gt: Path, labels: bool) -> PairFiles:
        right = _require(d / "im1.png", "middlebury2014: right image")
        if not labels:
            return PairFiles(d.name, d / "im0.png", right, calib=d / "calib.txt")
        gt = d if (d / "disp0GT.pfm").is_file() or not gt.is_dir() else gt
        disp = _require(gt / "disp0GT.pfm", "middlebury2014: ground truth", _NO_LABELS)
        mask = gt / "mask0nocc.png" if (gt / "mask0nocc.png").is_file() else None
        return PairFiles(d.name, d / "im0.png", right, disp=disp, nocc_mask=mask, calib=d / "calib.txt")

    @staticmethod
    def _scenes2014(d: Path, variant: str, right_image: str, labels: bool) -> PairFiles:
        right = _require(d / f"{right_image}.png", "middlebury2014: right image")
        disp = _require(d / "disp0.pfm", "middlebury2014: ground truth", _NO_LABELS) if labels else None
        scene = d.name[: -len(variant) - 1]
        return PairFiles(scene, d / "im0.png", right, disp=disp, calib=d / "calib.txt",
                         meta={"variant": variant, "right_image": right_image})


# ----------------------------------------------------------------------------------------------
# ETH3D

_ETH3D_LAYOUT = """\
  <root>/two_view_training/<scene>/im0.png, im1.png, calib.txt
  <root>/two_view_training_gt/<scene>/disp0GT.pfm (+inf = invalid), mask0nocc.png (255 = non-occluded)
  <root>/two_view_test/<scene>/... (or two_view_testing)"""


@register_dataset("eth3d", "ETH3D low-res two-view (two_view_training + two_view_training_gt)")
class ETH3D(PairListDataset):
    """ETH3D two-view: grayscale content as 3 channels; valid = finite GT, nocc = mask == 255."""

    LAYOUT = _ETH3D_LAYOUT

    def __init__(self, root, *, split: str = "training", labels: bool = True, limit: int | None = None,
                 scale: float = 1.0):
        base = _root(root, "eth3d", self.LAYOUT)
        _choice("eth3d", "split", split, ("training", "test"))
        names = ("two_view_training",) if split == "training" else ("two_view_test", "two_view_testing")
        top = next((base / n for n in names if (base / n).is_dir()), None)
        if top is None:
            raise FileFormatError(f"eth3d: {base / names[0]} not found; expected layout:\n{self.LAYOUT}")
        gt = base / "two_view_training_gt"
        use_labels = labels and split == "training"
        if use_labels and not gt.is_dir():
            raise FileFormatError(f"eth3d: ground truth folder {gt} not found{_NO_LABELS}")
        files = [self._pair(d, gt, use_labels) for d in sorted(top.iterdir()) if (d / "im0.png").is_file()]
        _nonempty(files, "eth3d", top, self.LAYOUT)
        super().__init__(files, dataset="eth3d", labels=labels, limit=limit, scale=scale)

    @staticmethod
    def _pair(d: Path, gt: Path, labels: bool) -> PairFiles:
        right = _require(d / "im1.png", "eth3d: right image")
        disp = _require(gt / d.name / "disp0GT.pfm", "eth3d: ground truth", _NO_LABELS) if labels else None
        mask = gt / d.name / "mask0nocc.png"
        return PairFiles(d.name, d / "im0.png", right, disp=disp,
                         nocc_mask=mask if labels and mask.is_file() else None, calib=d / "calib.txt")


# ----------------------------------------------------------------------------------------------
# InStereo2K, Holopix50k

_INSTEREO2K_LAYOUT = """\
  <root>/train/part{1..5}/<id>/left.png, right.png, left_disp.png (uint16, d = value / 100)
  <root>/test/<id>/left.png, right.png, left_disp.png"""


@register_dataset("instereo2k", "InStereo2K indoor (left_disp.png: uint16 / 100)")
class InStereo2K(PairListDataset):
    """InStereo2K: disparity = value / 100 (official README; not torchvision's / 1024), 0 = invalid."""

    LAYOUT = _INSTEREO2K_LAYOUT

    def __init__(self, root, *, split: str = "train", labels: bool = True, limit: int | None = None,
                 scale: float = 1.0):
        base = _root(root, "instereo2k", self.LAYOUT)
        _choice("instereo2k", "split", split, ("train", "test"))
        top = base / split
        if not top.is_dir():
            raise FileFormatError(f"instereo2k: {top} not found; expected layout:\n{self.LAYOUT}")
        files = []
        for left in sorted(top.rglob("left.png")):
            right = _require(left.parent / "right.png", "instereo2k: right image")
            disp = _require(left.parent / "left_disp.png", "instereo2k: disparity", _NO_LABELS) if labels else None
            name = left.parent.relative_to(top).as_posix()
            files.append(PairFiles(name, left, right, disp=disp, disp_scale=100.0))
        _nonempty(files, "instereo2k", top, self.LAYOUT)
        super().__init__(files, dataset="instereo2k", labels=labels, limit=limit, scale=scale)


_HOLOPIX_LAYOUT = "  <root>[/Holopix50k]/{train,val,test}/left/<id>_left.jpg and right/<id>_right.jpg (no labels)"


@register_dataset("holopix50k", "Holopix50k in-the-wild phone pairs (no labels)")
class Holopix50k(PairListDataset):
    """Holopix50k: unlabelled (samples never carry disp); for self-training and qualitative use."""

    LAYOUT = _HOLOPIX_LAYOUT

    def __init__(self, root, *, split: str = "train", labels: bool = True, limit: int | None = None,
                 scale: float = 1.0):
        base = _root(root, "holopix50k", self.LAYOUT)
        _choice("holopix50k", "split", split, ("train", "val", "test"))
        top = (base / "Holopix50k" if (base / "Holopix50k").is_dir() else base) / split
        if not (top / "left").is_dir():
            raise FileFormatError(f"holopix50k: {top / 'left'} not found; expected layout:\n{self.LAYOUT}")
        files = []
        for left in sorted((top / "left").glob("*_left.jpg")):
            ident = left.name[: -len("_left.jpg")]
            right = _require(top / "right" / f"{ident}_right.jpg", "holopix50k: right image")
            files.append(PairFiles(ident, left, right))
        _nonempty(files, "holopix50k", top, self.LAYOUT)
        super().__init__(files, dataset="holopix50k", labels=labels, limit=limit, scale=scale)


# ----------------------------------------------------------------------------------------------
# generic folder

_FOLDER_LAYOUT = """\
  <root>/left/<stem>.<png|jpg|...>, <root>/right/<stem>.<same or other image suffix>
  (or stems that differ only in _L/_R, left/right, im0/im1, view1/view5: left/0001_L.png, right/0001_R.png)
  optional <root>/disp/<stem>.{pfm,png (16-bit, value / disp_scale),npy}
  optional <root>/nocc/<stem>.png (255 = visible in both views)"""


# How a left and a right image may be named apart, besides the same file stem: the left token
# and the right token, each standing alone in the stem (between non-alphanumerics or at an end),
# e.g. 0001_L / 0001_R, left_0001 / right_0001, scene-im0 / scene-im1, Art_view1 / Art_view5.
PAIR_CONVENTIONS = (("L", "R"), ("left", "right"), ("im0", "im1"), ("view1", "view5"))
PAIR_NAMING = ("the same file stem, or stems that differ only in _L/_R, left/right, im0/im1 or view1/view5 "
               "(e.g. 0001_L.png / 0001_R.png)")


def _token_key(stem: str, token: str) -> str | None:
    """``stem`` with its last stand-alone ``token`` (any case) replaced by '*', or None."""
    import re

    hits = list(re.finditer(rf"(?<![A-Za-z0-9]){re.escape(token)}(?![A-Za-z0-9])", stem, flags=re.IGNORECASE))
    if not hits:
        return None
    m = hits[-1]
    return stem[:m.start()] + "*" + stem[m.end():]


def _plain_name(key: str) -> str:
    """A pair's name from a convention key: the token and the separator next to it dropped."""
    import re

    name = re.sub(r"[_\-. ]*\*[_\-. ]*", "_", key).strip("_")
    return name or key.replace("*", "").strip("_-. ")


def match_pairs(lefts: Sequence[Path], rights: Sequence[Path]) -> list[tuple[str, Path, Path]] | None:
    """Pair left and right image files by name: ``(name, left, right)`` sorted as ``lefts``.

    Same stems first; otherwise the first of :data:`PAIR_CONVENTIONS` under which every left
    image finds exactly one right image (then the name is the stem without the token, e.g.
    0001_L -> 0001). Right images without a left are ignored. None when no rule pairs them all.
    """
    lefts, rights = [Path(p) for p in lefts], [Path(p) for p in rights]
    if not lefts:
        return None
    by_stem: dict[str, Path] = {}
    for r in rights:
        by_stem.setdefault(r.stem, r)
    if all(q.stem in by_stem for q in lefts):
        return [(q.stem, q, by_stem[q.stem]) for q in lefts]
    for ltok, rtok in PAIR_CONVENTIONS:
        lkeys = [_token_key(q.stem, ltok) for q in lefts]
        if None in lkeys or len(set(lkeys)) != len(lkeys):
            continue
        rkeys: dict[str, list[Path]] = {}
        for r in rights:
            k = _token_key(r.stem, rtok)
            if k is not None:
                rkeys.setdefault(k, []).append(r)
        if all(len(rkeys.get(k, ())) == 1 for k in lkeys):
            return [(_plain_name(k) or q.stem, q, rkeys[k][0]) for k, q in zip(lkeys, lefts)]
    return None


def unmatched_left(lefts: Sequence[Path], rights: Sequence[Path]) -> Path:
    """The first left image that has no right image of the same stem (for an error message)."""
    stems = {Path(r).stem for r in rights}
    return next((Path(q) for q in lefts if Path(q).stem not in stems), Path(lefts[0]))


def _by_stem(folder: Path, suffixes: tuple[str, ...]) -> dict[str, Path]:
    """stem -> file for the files of ``folder`` with one of ``suffixes``; duplicates are an error."""
    out: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.suffix.lower() in suffixes:
            if p.stem in out:
                raise FileFormatError(f"folder: {out[p.stem]} and {p} share the stem {p.stem!r}")
            out[p.stem] = p
    return out


@register_dataset("folder", "generic folder: left/, right/, optional disp/ and nocc/, matched by file name")
class FolderDataset(PairListDataset):
    """Any pairs in ``left/`` + ``right/`` matched by name (:func:`match_pairs`: the same stem, or
    stems that differ only in _L/_R, left/right, im0/im1, view1/view5); ``disp/`` and ``nocc/``
    when present, named like the left image or like the pair (0001 for 0001_L / 0001_R).

    When ``disp/`` exists every left image needs a disparity (same for ``nocc/``).
    ``disp_scale``: divisor for 16-bit PNG disparity (default 256, KITTI convention).
    ``split``: keep only the stems listed under that key of ``root/splits.json``
    (``{"train": [stems], "test": [stems]}``), in the listed order.
    """

    LAYOUT = _FOLDER_LAYOUT

    def __init__(self, root, *, disp_scale: float | None = None, labels: bool = True, limit: int | None = None,
                 scale: float = 1.0, split: str | None = None):
        base = _root(root, "folder", self.LAYOUT)
        for sub in ("left", "right"):
            if not (base / sub).is_dir():
                raise FileFormatError(f"folder: {base / sub} not found; expected layout:\n{self.LAYOUT}")
        lefts, rights = _by_stem(base / "left", IMAGE_SUFFIXES), _by_stem(base / "right", IMAGE_SUFFIXES)
        if split is not None:
            lefts = self._select_split(base, split, lefts)
        disps = _by_stem(base / "disp", DISP_SUFFIXES) if labels and (base / "disp").is_dir() else None
        noccs = _by_stem(base / "nocc", (".png",)) if disps is not None and (base / "nocc").is_dir() else None
        files = []
        matched = match_pairs(list(lefts.values()), list(rights.values())) if lefts else []
        if matched is None:
            left = unmatched_left(list(lefts.values()), list(rights.values()))
            raise FileFormatError(f"folder: left image {left} has no right image in {base / 'right'}; "
                                  f"left and right images are paired by {PAIR_NAMING}")
        for name, left, right in matched:
            disp = self._label(disps, (left.stem, name), left, base / "disp")
            nocc = self._label(noccs, (left.stem, name), left, base / "nocc")
            files.append(PairFiles(name, left, right, disp=disp, disp_scale=disp_scale, nocc_mask=nocc))
        _nonempty(files, "folder", base, self.LAYOUT)
        super().__init__(files, dataset="folder", labels=labels, limit=limit, scale=scale)

    @staticmethod
    def _select_split(base: Path, split: str, lefts: dict[str, Path]) -> dict[str, Path]:
        path = base / "splits.json"
        if not path.is_file():
            raise FileFormatError(f"folder: split={split!r} needs {path} "
                                  '({"train": [stems], "test": [stems]}); it does not exist')
        try:
            splits = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise FileFormatError(f"folder: {path} is not valid JSON ({exc})") from None
        if not isinstance(splits, dict) or split not in splits or not isinstance(splits[split], list):
            known = ", ".join(sorted(splits)) if isinstance(splits, dict) else "none"
            raise FileFormatError(f"folder: split {split!r} is not in {path}; splits there: {known}")
        missing = [s for s in splits[split] if s not in lefts]
        if missing:
            raise FileFormatError(f"folder: {path} lists {', '.join(missing[:5])} under {split!r} but "
                                  f"{base / 'left'} has no such image")
        return {stem: lefts[stem] for stem in splits[split]}

    @staticmethod
    def _label(found: dict[str, Path] | None, stems: tuple[str, ...], left: Path, folder: Path) -> Path | None:
        """The label named like the left image (or like the pair, e.g. 0001 for 0001_L)."""
        if found is None:
            return None
        for stem in stems:
            if stem in found:
                return found[stem]
        raise FileFormatError(f"folder: left image {left} has no label {folder / stems[0]}.*{_NO_LABELS}")


# ----------------------------------------------------------------------------------------------
# Motorcycle (bundled with scikit-image)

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


@register_dataset("pairs", "explicit lists of left/right image files (optional GT files), e.g. a user's own pairs")
class Pairs(PairListDataset):
    """``left``/``right``: lists of image paths (same length, paired in order); ``gt``: optional
    list of disparity files (.pfm, KITTI .png, .npy) for evaluation. Names are the left stems.

    On the command line: ``--dataset pairs --data left=L.png --data right=R.png [--data gt=G.pfm]``,
    or lists: ``--data 'left=["a_L.png","b_L.png"]'``. For a folder of pairs use ``folder``."""

    USAGE = ("pairs takes lists of files, not a root folder: --data left=L.png --data right=R.png "
             "[--data gt=GT.pfm] (or JSON lists, --data 'left=[\"a.png\",\"b.png\"]'); for a folder "
             "holding left/ and right/ use --dataset folder --root DIR")

    def __init__(self, left: Sequence[str], right: Sequence[str], gt: Sequence[str] | None = None, *,
                 labels: bool = True, limit: int | None = None, scale: float = 1.0):
        left, right = [left] if isinstance(left, str) else list(left), [right] if isinstance(right, str) else list(right)
        gt = None if gt is None else ([gt] if isinstance(gt, str) else list(gt))
        if not left or len(left) != len(right) or (gt is not None and len(gt) != len(left)):
            raise ConfigError(f"pairs: need as many right images ({len(right)}) and GT files "
                              f"({'none' if gt is None else len(gt)}) as left images ({len(left)}), at least one")
        files = []
        for i, (lp, rp) in enumerate(zip(left, right)):
            for p in (lp, rp) + ((gt[i],) if gt else ()):
                if not Path(p).is_file():
                    raise FileNotFoundError(2, "no such file", str(p))
            files.append(PairFiles(name=Path(lp).stem, left=Path(lp), right=Path(rp),
                                   disp=Path(gt[i]) if gt else None))
        super().__init__(files, dataset="pairs", labels=labels, limit=limit, scale=scale)
        self.files = files if limit is None else files[:limit]  # keep the user's order
