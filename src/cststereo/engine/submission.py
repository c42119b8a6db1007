"""Benchmark submission folders: write a model's predictions in the official layouts, and check one.

Layouts (``out`` is the folder to zip and upload):

* ``kitti2015`` / ``kitti2012``: ``out/disp_0/NNNNNN_10.png``, uint16 PNG, value = round(d * 256),
  0 = no prediction (KITTI's devkit interpolates those);
* ``middlebury`` (MiddEval3): ``out/<split><res>/<Scene>/disp0<NAME>.pfm`` (float32, +inf =
  unknown) and ``time<NAME>.txt`` (the run time in seconds, one number), e.g. ``testH/Australia/``;
* ``eth3d`` (low-res two-view): ``out/low_res_two_view/<scene>.pfm`` and ``<scene>.txt`` holding
  ``runtime <seconds>``.

Disparities are those of :func:`cststereo.engine.evaluate.predict` at the images' size (negative
values written as 0, as ``cststereo predict`` does). The time of a pair is the network's forward
pass (after the image is on the device, CUDA synchronised), not the file I/O.
"""
from __future__ import annotations

import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from cststereo import io
from cststereo.errors import ConfigError, FileFormatError

#: --submit name -> (registered dataset, the dataset's test split)
SUBMISSIONS = {
    "kitti2015": ("kitti2015", "testing"),
    "kitti2012": ("kitti2012", "testing"),
    "middlebury": ("middlebury2014", "test"),
    "eth3d": ("eth3d", "test"),
}
#: the number of test pairs of each benchmark (for a note when a folder holds another count)
OFFICIAL_TEST_COUNT = {"kitti2015": 200, "kitti2012": 195, "middlebury": 15, "eth3d": 20}

_MIDDLEBURY_DIR = re.compile(r"(training|test)[FHQ]")
_KITTI_NAME = re.compile(r"\d{6}_10\.png")
_METHOD_NAME = re.compile(r"[A-Za-z0-9_-]+")


def check_benchmark(benchmark: str) -> str:
    if benchmark not in SUBMISSIONS:
        raise ConfigError(f"--submit {benchmark!r}: choose one of {', '.join(SUBMISSIONS)}")
    return benchmark


def check_method_name(name: str) -> str:
    if not _METHOD_NAME.fullmatch(name or ""):
        raise ConfigError(f"--name {name!r}: the method name goes into file names (disp0<NAME>.pfm); "
                          "use letters, digits, _ and - only")
    return name


def submission_files(benchmark: str, sample_name: str, left_path: str | None, name: str) -> tuple[Path, Path | None]:
    """(disparity file, time file or None) of one pair, relative to the submission folder."""
    if benchmark.startswith("kitti"):
        return Path("disp_0") / f"{sample_name}.png", None
    if benchmark == "eth3d":
        return Path("low_res_two_view") / f"{sample_name}.pfm", Path("low_res_two_view") / f"{sample_name}.txt"
    split_res = Path(left_path).parent.parent.name if left_path else ""
    if not _MIDDLEBURY_DIR.fullmatch(split_res):
        raise FileFormatError(f"middlebury submission: {left_path} is not in a MiddEval3 <split><res>/<Scene>/ "
                              "folder (e.g. testH/Australia/im0.png); read the dataset with layout=middeval3")
    scene = Path(left_path).parent.name
    return Path(split_res) / scene / f"disp0{name}.pfm", Path(split_res) / scene / f"time{name}.txt"


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def write_submission(model, dataset, benchmark: str, out, *, name: str = "CST", iters: int | None = None,
                     scale: float = 1.0, device: torch.device | str = "cpu", progress: bool = True,
                     limit: int | None = None) -> dict:
    """Predict every pair of ``dataset`` and write it into ``out`` in ``benchmark``'s layout.

    Returns ``{"files": [relative paths], "seconds": {sample: s}, "seconds_per_image": mean}``.
    """
    from tqdm.auto import tqdm

    from cststereo.engine.evaluate import predict

    check_benchmark(benchmark)
    check_method_name(name)
    device = torch.device(device)
    out = Path(out)
    n = len(dataset) if limit is None else min(limit, len(dataset))
    files, seconds = [], {}
    for i in tqdm(range(n), desc="submit", disable=not progress, dynamic_ncols=True):
        sample = dataset[i]
        left, right = sample.left[None].to(device), sample.right[None].to(device)
        _sync(device)
        t0 = time.perf_counter()
        res = predict(model, left, right, iters=iters, scale=scale)
        _sync(device)
        dt = time.perf_counter() - t0
        disp = res.disp[0, 0].float().cpu().numpy()
        disp = np.where(disp < 0, np.float32(0), disp).astype(np.float32)
        rel_disp, rel_time = submission_files(benchmark, sample.name, sample.meta.get("left_path"), name)
        (out / rel_disp).parent.mkdir(parents=True, exist_ok=True)
        if benchmark.startswith("kitti"):
            io.write_kitti_disparity(out / rel_disp, disp)
        else:
            io.write_pfm(out / rel_disp, disp)
        if rel_time is not None:
            text = f"runtime {dt:.4f}\n" if benchmark == "eth3d" else f"{dt:.4f}\n"
            (out / rel_time).write_text(text)
        files += [p for p in (rel_disp, rel_time) if p is not None]
        seconds[sample.name] = dt
    return {"files": [str(f) for f in files], "seconds": seconds,
            "seconds_per_image": sum(seconds.values()) / max(len(seconds), 1)}


# ----------------------------------------------------------------------------------------------
# checker


@dataclass
class SubmissionCheck:
    """What :func:`check_submission` found: ``problems`` (the folder would be rejected or scored
    wrongly), ``notes`` (worth a look, e.g. fewer pairs than the official test set), ``pairs``."""

    benchmark: str
    pairs: int = 0
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _png_mode(path: Path) -> tuple[str, tuple[int, int]] | None:
    from PIL import Image

    try:
        with Image.open(path) as img:
            return img.mode, (img.size[1], img.size[0])
    except (OSError, SyntaxError, ValueError):
        return None


def _check_pfm(path: Path, rel: str, problems: list[str]) -> tuple[int, int] | None:
    try:
        disp = io.read_pfm(path)
    except FileFormatError as exc:
        problems.append(f"{rel}: {exc}")
        return None
    if disp.ndim != 2:
        problems.append(f"{rel}: a disparity PFM has 1 channel ('Pf'), this one has 3 ('PF')")
        return None
    if np.isnan(disp).any() or (disp < 0).any() or np.isneginf(disp).any():
        problems.append(f"{rel}: holds NaN or negative values (unknown must be +inf)")
    return disp.shape


def _check_time(path: Path, rel: str, prefix: str, problems: list[str]) -> None:
    if not path.is_file():
        problems.append(f"{rel}: missing")
        return
    text = path.read_text(errors="replace").strip()
    m = re.fullmatch(rf"{prefix}([0-9.eE+-]+)", text)
    try:
        ok = m is not None and float(m.group(1)) > 0
    except ValueError:
        ok = False
    if not ok:
        want = f"'{prefix}<seconds>'" if prefix else "one number (seconds)"
        problems.append(f"{rel}: must hold {want} > 0, holds {text[:40]!r}")


def check_submission(folder, benchmark: str, *, name: str | None = None,
                     expected: dict[str, tuple[int, int]] | None = None) -> SubmissionCheck:
    """Validate ``folder`` against ``benchmark``'s layout (see the module docstring).

    ``name``: the MiddEval3 method name (default: the one the folder uses, which must be one).
    ``expected``: pair name (KITTI ``NNNNNN_10``, ETH3D scene, MiddEval3 ``<split><res>/<Scene>``)
    -> image size H,W of the dataset's images; every pair must be there at that size, no others.
    """
    check_benchmark(benchmark)
    folder = Path(folder)
    rep = SubmissionCheck(benchmark)
    if not folder.is_dir():
        rep.problems.append(f"{folder} is not a folder")
        return rep
    found: dict[str, tuple[int, int] | None] = {}
    if benchmark.startswith("kitti"):
        _check_kitti(folder, rep, found)
    elif benchmark == "eth3d":
        _check_eth3d(folder, rep, found)
    else:
        _check_middlebury(folder, rep, found, name)
    rep.pairs = len(found)
    if expected is not None:
        missing = sorted(set(expected) - set(found))
        extra = sorted(set(found) - set(expected))
        if missing:
            rep.problems.append(f"{len(missing)} pairs of the dataset have no prediction: {', '.join(missing[:5])}"
                                + (" ..." if len(missing) > 5 else ""))
        if extra:
            rep.problems.append(f"{len(extra)} predictions are not pairs of the dataset: {', '.join(extra[:5])}"
                                + (" ..." if len(extra) > 5 else ""))
        for key in sorted(set(found) & set(expected)):
            if found[key] is not None and tuple(found[key]) != tuple(expected[key]):
                h, w = found[key]
                rep.problems.append(f"{key}: prediction is {h}x{w} (HxW) but the image is "
                                    f"{expected[key][0]}x{expected[key][1]}")
    elif rep.pairs and rep.pairs != OFFICIAL_TEST_COUNT[benchmark] and benchmark != "middlebury":
        rep.notes.append(f"{rep.pairs} pairs; the {benchmark} test set has {OFFICIAL_TEST_COUNT[benchmark]}")
    if not found and not rep.problems:
        rep.problems.append(f"{folder} holds no {benchmark} predictions")
    return rep


def _check_kitti(folder: Path, rep: SubmissionCheck, found: dict) -> None:
    top = folder / "disp_0"
    if not top.is_dir():
        rep.problems.append(f"{top} not found (KITTI wants disp_0/NNNNNN_10.png)")
        return
    for p in sorted(top.iterdir()):
        rel = f"disp_0/{p.name}"
        if not _KITTI_NAME.fullmatch(p.name):
            rep.problems.append(f"{rel}: not named NNNNNN_10.png")
            continue
        info = _png_mode(p)
        if info is None:
            rep.problems.append(f"{rel}: not a readable PNG")
            continue
        mode, size = info
        if mode not in ("I;16", "I;16B", "I;16L", "I"):
            rep.problems.append(f"{rel}: must be a 16-bit grayscale PNG (d * 256), got mode {mode!r}")
        found[p.stem] = size


def _check_eth3d(folder: Path, rep: SubmissionCheck, found: dict) -> None:
    top = folder / "low_res_two_view"
    if not top.is_dir():
        rep.problems.append(f"{top} not found (ETH3D wants low_res_two_view/<scene>.pfm and <scene>.txt)")
        return
    for p in sorted(top.iterdir()):
        if p.suffix == ".txt":
            if not (top / f"{p.stem}.pfm").is_file():
                rep.problems.append(f"low_res_two_view/{p.name}: no {p.stem}.pfm beside it")
            continue
        if p.suffix != ".pfm":
            rep.problems.append(f"low_res_two_view/{p.name}: unexpected file (only <scene>.pfm and <scene>.txt)")
            continue
        found[p.stem] = _check_pfm(p, f"low_res_two_view/{p.name}", rep.problems)
        _check_time(top / f"{p.stem}.txt", f"low_res_two_view/{p.stem}.txt", "runtime ", rep.problems)


def _check_middlebury(folder: Path, rep: SubmissionCheck, found: dict, name: str | None) -> None:
    tops = [d for d in sorted(folder.iterdir()) if d.is_dir() and _MIDDLEBURY_DIR.fullmatch(d.name)]
    if not tops:
        rep.problems.append(f"{folder} holds no <split><res> folder (trainingH, testH, trainingQ, ...)")
        return
    names = {m.group(1) for d in tops for s in d.iterdir() if s.is_dir() for f in s.iterdir()
             if (m := re.fullmatch(r"disp0(.+)\.pfm", f.name))}
    if name is None:
        if len(names) != 1:
            listed = ", ".join(sorted(names)) or "none"
            rep.problems.append(f"the scene folders hold {len(names)} method names ({listed}); "
                                "give the one to check (--name)")
            return
        name = names.pop()
    for top in tops:
        for scene in sorted(s for s in top.iterdir() if s.is_dir()):
            rel = f"{top.name}/{scene.name}"
            disp = scene / f"disp0{name}.pfm"
            if not disp.is_file():
                rep.problems.append(f"{rel}/disp0{name}.pfm: missing")
                continue
            found[rel] = _check_pfm(disp, f"{rel}/disp0{name}.pfm", rep.problems)
            _check_time(scene / f"time{name}.txt", f"{rel}/time{name}.txt", "", rep.problems)


def expected_pairs(dataset, benchmark: str) -> dict[str, tuple[int, int]]:
    """Pair name -> left image size (H, W) of a dataset, named as :func:`check_submission` names them."""
    from PIL import Image

    out = {}
    for f in dataset.files:
        with Image.open(f.left) as img:
            size = (img.size[1], img.size[0])
        if benchmark == "middlebury":
            key = f"{f.left.parent.parent.name}/{f.left.parent.name}"
        else:
            key = f.name
        out[key] = size
    return out
