"""Self-training pieces of CST-Stereo, each with its options where it is defined:

* ``filters`` / ``teacher``: MRPCF, IPCF, LRC, DDE and the teacher's multi-scale passes (FilterConfig);
* ``labels``: the pseudo-labeller, full images cached per teacher version (TeacherConfig);
* ``anchors``: OpenCV SGBM's checked disparities as anchors (AnchorConfig);
* ``ema``: the EMA teacher; ``augment``: strong augmentation of the student's input (StrongAugConfig);
* ``selection``: the label-free score; ``selector``: which student a run keeps (SelectorConfig).

All of them are independent of datasets and of the training loop (architecture.md, principle 7),
which lives in ``cststereo.engine.selftrain`` with its grouped config and the recipe table.
"""
from cststereo.selftrain.augment import AugParams, StrongAugConfig, apply_params, sample_params, strong_augment
from cststereo.selftrain.ema import EMAConfig, EMATeacher
from cststereo.selftrain.filters import (combine, dde_from_features, dde_weight, filter_score, ipcf, lrc,
                                         mrpcf, soft_weight)
from cststereo.selftrain.teacher import (FilterConfig, TeacherOutput, dde_from_output, multiscale_predict,
                                         predict_right, teacher_pass)

__all__ = [
    "AugParams", "EMAConfig", "EMATeacher", "FilterConfig", "StrongAugConfig", "TeacherOutput",
    "apply_params", "combine", "dde_from_features", "dde_from_output", "dde_weight", "filter_score",
    "ipcf", "lrc", "mrpcf", "multiscale_predict", "predict_right", "sample_params", "soft_weight",
    "strong_augment", "teacher_pass",
]
