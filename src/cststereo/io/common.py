"""Helpers shared by the readers and writers of :mod:`cststereo.io`: the ``PathLike`` type, the
existing-file check that turns a missing path into a :class:`~cststereo.errors.FileFormatError`,
and the conversion of array-likes and (CPU or GPU) torch tensors to numpy H,W arrays.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cststereo.errors import FileFormatError, InputError


PathLike = str | os.PathLike


def _existing(path: PathLike) -> Path:
    """``Path(path)``; raise :class:`FileFormatError` when it is not an existing file."""
    p = Path(path)
    if not p.is_file():
        what = "is a directory, not a file" if p.is_dir() else "not found"
        raise FileFormatError(f"{p}: {what}")
    return p


def _as_numpy(array) -> np.ndarray:
    """numpy view of an array-like or a (CPU or GPU) torch tensor."""
    if hasattr(array, "detach") and hasattr(array, "cpu"):
        array = array.detach().cpu().numpy()
    return np.asarray(array)


def _as_2d(name: str, array) -> np.ndarray:
    """An H,W array from H,W, 1,H,W or H,W,1 input."""
    arr = _as_numpy(array)
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    elif arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise InputError(f"{name}: expected an H,W array (or 1,H,W / H,W,1), got shape {arr.shape}")
    return arr
