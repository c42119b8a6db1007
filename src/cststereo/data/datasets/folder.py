"""A user's own pairs: pairing left and right images by file name (:func:`match_pairs` under
:data:`PAIR_CONVENTIONS`, and :func:`unmatched_left` for the error message), the generic
``folder`` reader (left/, right/, optional disp/, nocc/ and splits.json) and ``pairs``, explicit
lists of files.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

from cststereo.data.datasets.common import (
    _NO_LABELS,
    DISP_SUFFIXES,
    IMAGE_SUFFIXES,
    PairFiles,
    PairListDataset,
    _nonempty,
    _root,
)
from cststereo.data.registry import register_dataset
from cststereo.errors import ConfigError, FileFormatError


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


def unmatched_right(matched: Sequence[tuple[str, Path, Path]], rights: Sequence[Path]) -> list[Path]:
    """The right images that ``matched`` (from :func:`match_pairs`) paired with no left image."""
    used = {Path(r) for _, _, r in matched}
    return [Path(r) for r in rights if Path(r) not in used]


def unmatched_error(extra: Sequence[Path], where: str) -> str:
    """The message for right images without a left image (at most 5 named, then a count)."""
    shown = ", ".join(str(p) for p in extra[:5]) + (f" and {len(extra) - 5} more" if len(extra) > 5 else "")
    return (f"{len(extra)} right image(s) in {where} have no left image: {shown}; left and right images are "
            f"paired by {PAIR_NAMING}: remove the extra files or add their left images")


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
        extra = unmatched_right(matched, list(rights.values())) if split is None else []
        if extra:
            raise FileFormatError("folder: " + unmatched_error(extra, str(base / "right")))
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
# explicit lists of files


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
