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

The code lives in submodules, all re-exported here: :mod:`~cststereo.data.datasets.common`
(:class:`PairListDataset`, :class:`PairFiles`, :func:`rescale_sample` and the readers' shared
checks), :mod:`~cststereo.data.datasets.benchmarks` (SceneFlow, KITTI, Middlebury 2014, ETH3D,
InStereo2K, Holopix50k), :mod:`~cststereo.data.datasets.folder` (pairing by file name, the
``folder`` and ``pairs`` readers) and :mod:`~cststereo.data.datasets.motorcycle` (the pair bundled
with scikit-image).
"""
from cststereo.data.datasets.common import (
    DISP_SUFFIXES,
    IMAGE_SUFFIXES,
    PairFiles,
    PairListDataset,
    rescale_sample,
)
from cststereo.data.datasets.benchmarks import (
    ETH3D,
    KITTI2012,
    KITTI2015,
    MIDDEVAL3_OFFICIAL_TRAIN,
    MIDDEVAL3_TRAINING_SCENES,
    Holopix50k,
    InStereo2K,
    Middlebury2014,
    SceneFlow,
)
from cststereo.data.datasets.folder import (
    PAIR_CONVENTIONS,
    PAIR_NAMING,
    FolderDataset,
    Pairs,
    match_pairs,
    unmatched_error,
    unmatched_left,
    unmatched_right,
)
from cststereo.data.datasets.motorcycle import _MOTORCYCLE_CALIB, Motorcycle

__all__ = [
    "ETH3D", "FolderDataset", "Holopix50k", "InStereo2K", "KITTI2012", "KITTI2015",
    "MIDDEVAL3_OFFICIAL_TRAIN", "MIDDEVAL3_TRAINING_SCENES", "Middlebury2014", "Motorcycle",
    "PairFiles", "PairListDataset", "SceneFlow", "rescale_sample",
]
