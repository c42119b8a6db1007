"""Stereo file I/O: PFM, KITTI-style 16-bit PNG disparity, images, Middlebury calib, masks.

Conventions (as in the package docstring of :mod:`cststereo`):

* disparity belongs to the LEFT image, is positive, in pixels; left ``(x, y)`` matches right
  ``(x - d, y)``;
* arrays returned here are numpy, row 0 = TOP of the image (PFM files are stored bottom to
  top and are flipped on read and write);
* every user-caused problem (missing, truncated or malformed file) raises
  :class:`~cststereo.errors.FileFormatError` naming the file and what is wrong.

Only numpy and Pillow are imported; nothing here imports matplotlib or torch.

The code lives in submodules, all re-exported here: :mod:`~cststereo.io.pfm` (PFM),
:mod:`~cststereo.io.images` (images, masks and the pixel limit), :mod:`~cststereo.io.disparity`
(disparity files: PFM, 16-bit PNG, .npy), :mod:`~cststereo.io.colourmaps` (colour-mapped PNGs),
:mod:`~cststereo.io.calib` (Middlebury ``calib.txt``), :mod:`~cststereo.io.jsonfile`
(:func:`write_json`) and :mod:`~cststereo.io.common` (path and array helpers).
"""
from cststereo.io.calib import MiddleburyCalib, read_middlebury_calib
from cststereo.io.colourmaps import (
    COLOUR_BAR_HEIGHT,
    COLOUR_BAR_MIN_WIDTH,
    add_colour_bar,
    colorize_disparity,
    write_confidence_png,
    write_disparity_png,
)
from cststereo.io.common import PathLike, _as_2d, _existing
from cststereo.io.disparity import (
    check_npy_size,
    load_npy,
    read_disparity,
    read_disparity_raw,
    write_kitti_disparity,
)
from cststereo.io.images import MAX_IMAGE_PIXELS, max_image_pixels, read_image, read_mask_png, write_image
from cststereo.io.jsonfile import write_json
from cststereo.io.pfm import read_pfm, write_pfm

__all__ = [
    "MiddleburyCalib",
    "colorize_disparity",
    "read_disparity",
    "read_image",
    "read_mask_png",
    "read_middlebury_calib",
    "read_pfm",
    "write_disparity_png",
    "write_image",
    "write_kitti_disparity",
    "write_pfm",
]
