"""Synthetic pairs as data: :func:`sample_seed` (the seed of one index), :func:`pair_to_sample`
(rendered arrays to a :class:`~cststereo.types.StereoSample`), the registered dataset
:class:`SyntheticStereo` (rendered on demand) and :func:`write_dataset`, which renders pairs
into the generic folder layout on disk.
"""
from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np
import torch

from cststereo.data.registry import register_dataset
from cststereo.data.synthetic.presets import PRESETS, SynthPreset, get_preset
from cststereo.data.synthetic.render import _check_size, render_pair
from cststereo.errors import ConfigError
from cststereo.types import StereoSample


def sample_seed(seed: int, index: int, preset_name: str) -> np.random.SeedSequence:
    """Seed of sample ``index`` of a dataset: independent of every other index."""
    return np.random.SeedSequence([int(seed), int(index), zlib.crc32(preset_name.encode())])


def pair_to_sample(pair: dict[str, np.ndarray], name: str, labels: bool = True,
                   meta: dict | None = None) -> StereoSample:
    """Convert :func:`render_pair` arrays to a :class:`StereoSample` (right-view labels in meta)."""
    def img(a):  # H,W,3 uint8 -> 3,H,W float32
        return torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1))).float()

    def mapt(a):  # H,W -> 1,H,W
        return torch.from_numpy(np.ascontiguousarray(a))[None]

    meta = dict(meta or {})
    if not labels:
        return StereoSample(img(pair["left"]), img(pair["right"]), name=name, dataset="synthetic",
                            meta=meta)
    disp = mapt(pair["disp"])
    meta.update(disp_right=mapt(pair["disp_right"]), nocc_right=mapt(pair["nocc_right"]),
                valid_right=torch.ones_like(disp, dtype=torch.bool))
    return StereoSample(img(pair["left"]), img(pair["right"]), disp,
                        torch.ones_like(disp, dtype=torch.bool), mapt(pair["nocc"]), name,
                        "synthetic", 1.0, meta)


@register_dataset("synthetic", "procedural stereo pairs with exact dense disparity and nocc, "
                               f"rendered on the fly (presets: {', '.join(PRESETS)})")
class SyntheticStereo(torch.utils.data.Dataset):
    """``n`` synthetic pairs of ``preset`` at ``size`` = (H, W), rendered on demand (no disk).

    Sample ``i`` is seeded by (seed, i, preset name) only, so any index is reproducible on its
    own. ``labels=False`` returns unlabelled samples. Labelled samples carry the right view's
    ``disp_right``, ``valid_right`` and ``nocc_right`` (1,H,W) in ``meta`` (for flips and LRC).
    """

    def __init__(self, preset: str | SynthPreset = "source", n: int = 100,
                 size: tuple[int, int] = (128, 256), seed: int = 0, labels: bool = True,
                 degrade: bool = True):
        self.preset = get_preset(preset)
        if int(n) != n or n < 0:
            raise ConfigError(f"synthetic dataset size n must be a non-negative integer, got {n!r}")
        self.n, self.size, self.seed = int(n), (int(size[0]), int(size[1])), int(seed)
        _check_size(*self.size)
        self.labels, self.degrade = bool(labels), bool(degrade)

    def __len__(self) -> int:
        return self.n

    def name_of(self, index: int) -> str:
        return f"synthetic_{self.preset.name}_{index:06d}"

    def __getitem__(self, index: int) -> StereoSample:
        index = int(index)
        if index < 0:
            index += self.n
        if not 0 <= index < self.n:
            raise IndexError(f"index {index} out of range for {self.n} synthetic pairs")
        pair = render_pair(self.preset, *self.size, seed=sample_seed(self.seed, index, self.preset.name),
                           degrade=self.degrade)
        return pair_to_sample(pair, self.name_of(index), self.labels,
                              {"preset": self.preset.name, "index": index, "seed": self.seed})


def write_dataset(out_dir: str | Path, preset: str | SynthPreset = "source", n: int = 100,
                  size: tuple[int, int] = (128, 256), seed: int = 0, progress: bool = True,
                  right_disp: bool = False, degrade: bool = True) -> Path:
    """Render ``n`` pairs into the generic folder layout and return ``out_dir``.

    Layout: ``left/NNNNNN.png``, ``right/NNNNNN.png`` (RGB), ``disp/NNNNNN.pfm`` (float32 px),
    ``nocc/NNNNNN.png`` (255 = visible in both views, 0 = occluded), optionally
    ``disp_right/NNNNNN.pfm``, plus ``synth.json`` (preset, size, seed, n). Pair ``i`` is the
    same as ``SyntheticStereo(preset, n, size, seed)[i]``.
    """
    from PIL import Image

    from cststereo.io import write_pfm

    preset = get_preset(preset)
    height, width = int(size[0]), int(size[1])
    _check_size(height, width)
    out = Path(out_dir)
    subdirs = ["left", "right", "disp", "nocc"] + (["disp_right"] if right_disp else [])
    for sub in subdirs:
        (out / sub).mkdir(parents=True, exist_ok=True)
    indices = range(int(n))
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc=f"synth {preset.name}", unit="pair")
    for i in indices:
        pair = render_pair(preset, height, width, seed=sample_seed(seed, i, preset.name),
                           degrade=degrade)
        stem = f"{i:06d}"
        Image.fromarray(pair["left"]).save(out / "left" / f"{stem}.png")
        Image.fromarray(pair["right"]).save(out / "right" / f"{stem}.png")
        Image.fromarray(pair["nocc"].astype(np.uint8) * 255).save(out / "nocc" / f"{stem}.png")
        write_pfm(out / "disp" / f"{stem}.pfm", pair["disp"])
        if right_disp:
            write_pfm(out / "disp_right" / f"{stem}.pfm", pair["disp_right"])
    info = {"generator": "cststereo.data.synthetic", "preset": preset.to_dict(), "n": int(n),
            "size": [height, width], "seed": int(seed), "degrade": bool(degrade)}
    (out / "synth.json").write_text(json.dumps(info, indent=2))
    return out
