"""Procedural rectified stereo pairs with exact dense ground truth (see docs: synthetic.md).

A scene is a list of layers in the LEFT frame, back to front: a background plane that covers the
whole plane and ``N`` objects. Each layer has a support (ellipse, star polygon or blob) and an
affine disparity ``d(x, y) = a + b*x + c*y``.

* Left view: at every sample point the visible layer is the one with the largest disparity among
  the layers whose support holds the point.
* Right view: right point ``(u, y)`` sees, for layer ``k``, the left-frame point
  ``x_k = (u + a_k + c_k*y) / (1 - b_k)`` (the solution of ``x - d_k(x, y) = u``); the visible
  layer is the one with the largest ``d_k(x_k, y)`` among those whose support holds ``x_k``.
* Textures are functions of left-frame coordinates evaluated at those real-valued points, so both
  views sample one continuous function (no image warping).
* Anti-aliasing: every output pixel averages a 2x2 grid of sub-samples at offsets +-0.25 px (a 2x
  render box-downsampled). Ground truth is evaluated at the pixel centres, where for an affine
  layer it equals the box average of the sub-sample disparities.
* ``nocc``: left pixel ``(x, y)`` is visible in the right view when ``0 <= u <= W - 1`` for
  ``u = x - d(x, y)`` (the range where the right image can be sampled) and the right view's
  visible layer at ``(u, y)`` is the same layer at the same ``x`` (within ``1e-3`` px).

Pixel coordinates: pixel ``(i, j)`` has its centre at ``x = j, y = i``. Disparity convention of
the package: left pixel ``(x, y)`` matches right pixel ``(x - d, y)``.

Everything is vectorised numpy and deterministic for a seed. Public API: :class:`SynthPreset`,
:data:`PRESETS`, :func:`get_preset`, :func:`sample_scene`, :func:`render_scene`,
:func:`render_pair`, :func:`sample_seed`, :class:`SyntheticStereo`, :func:`write_dataset`.

The code lives in submodules, all re-exported here: :mod:`~cststereo.data.synthetic.presets`
(presets), :mod:`~cststereo.data.synthetic.textures` (texture banks and textures),
:mod:`~cststereo.data.synthetic.scene` (layers, shapes and scene sampling),
:mod:`~cststereo.data.synthetic.render` (visibility and rendering) and
:mod:`~cststereo.data.synthetic.dataset` (the dataset and the writer).
"""
from cststereo.data.synthetic.presets import MAX_SLANT, PRESETS, SHAPES, TEXTURES, SynthPreset, get_preset
from cststereo.data.synthetic.textures import (
    NOISE_BETAS,
    NOISE_SIZE,
    PHOTO_NAMES,
    _noise_bank,
    _photo_bank,
    texture_rgb,
)
from cststereo.data.synthetic.scene import Layer, Scene, sample_scene
from cststereo.data.synthetic.render import NOCC_TOL, render_pair, render_scene, visible_grid, visible_points
from cststereo.data.synthetic.dataset import SyntheticStereo, pair_to_sample, sample_seed, write_dataset

__all__ = [
    "MAX_SLANT", "NOCC_TOL", "NOISE_BETAS", "NOISE_SIZE", "PHOTO_NAMES", "PRESETS", "SHAPES", "TEXTURES",
    "Layer", "Scene", "SynthPreset", "SyntheticStereo", "get_preset", "pair_to_sample", "render_pair",
    "render_scene", "sample_scene", "sample_seed", "texture_rgb", "visible_grid", "visible_points",
    "write_dataset",
]
