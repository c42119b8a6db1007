"""Dataset readers on tiny fake trees in the real layouts and formats, plus the bundled Motorcycle pair."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from cststereo.data import build_dataset, datasets, list_datasets
from cststereo.errors import ConfigError, FileFormatError
from cststereo.types import StereoSample, collate

H, W = 8, 12
RNG = np.random.default_rng(0)


def _rgb(path: Path, *, gray: bool = False, size=(H, W)) -> np.ndarray:
    """Write a random image (RGB, or 8-bit grayscale) with PIL and return what it holds as H,W,3."""
    path.parent.mkdir(parents=True, exist_ok=True)
    arr = RNG.integers(0, 256, size=size if gray else (*size, 3), dtype=np.uint8)
    Image.fromarray(arr).save(path)
    return np.repeat(arr[..., None], 3, axis=2) if gray else arr


def _pfm(path: Path, disp: np.ndarray) -> None:
    """PFM by hand (little-endian, rows bottom to top), independent of io.write_pfm."""
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = disp.shape
    path.write_bytes(f"Pf\n{w} {h}\n-1.0\n".encode() + np.flipud(disp).astype("<f4").tobytes())


def _png16(path: Path, raw: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(raw.astype(np.uint16)).save(path)


def _png8(path: Path, raw: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(raw.astype(np.uint8), mode="L").save(path)


def _disp_with_holes(invalid_value=np.inf) -> np.ndarray:
    d = RNG.uniform(1, 20, size=(H, W)).astype(np.float32)
    d[0, :3] = invalid_value
    return d


def _check_sample(s: StereoSample, labelled: bool) -> None:
    assert s.left.shape == s.right.shape == (3, H, W) and s.left.dtype == torch.float32
    assert float(s.left.min()) >= 0 and float(s.left.max()) <= 255
    if labelled:
        assert s.disp.shape == s.valid.shape == (1, H, W)
        assert s.disp.dtype == torch.float32 and s.valid.dtype == torch.bool
        assert (s.disp[~s.valid] == 0).all() and (s.disp[s.valid] > 0).all()
    else:
        assert s.disp is None and s.valid is None and s.nocc is None


def _corrupt(paths) -> None:
    for p in paths:
        p.write_bytes(b"corrupt label file")


def _forbid_label_reads(monkeypatch) -> None:
    def boom(*a, **k):
        raise AssertionError("a label file was opened with labels=False")

    monkeypatch.setattr(datasets.common.io, "read_disparity", boom)  # PairListDataset reads labels here
    monkeypatch.setattr(datasets.common.io, "read_mask_png", boom)


# ---------------------------------------------------------------------------------------------- SceneFlow


def _sceneflow_raft(root: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Tiny RAFT-Stereo layout; returns name -> (left image, disparity)."""
    out = {}
    dirs = {
        "things": ("FlyingThings3D", ["TRAIN/A/0000", "TRAIN/B/0001", "TEST/A/0002"]),
        "monkaa": ("Monkaa", ["a_rain_of_stones_x2"]),
        "driving": ("Driving", ["15mm_focallength/scene_forwards/fast"]),
    }
    for subset, (top, rels) in dirs.items():
        for rel in rels:
            for pass_ in ("frames_cleanpass", "frames_finalpass"):
                img = _rgb(root / top / pass_ / rel / "left" / "0006.png")
                _rgb(root / top / pass_ / rel / "right" / "0006.png")
            d = _disp_with_holes(invalid_value=600.0)  # >= 512: invalid by the SceneFlow rule
            _pfm(root / top / "disparity" / rel / "left" / "0006.pfm", d)
            out[f"{subset}/{rel}/0006"] = (img, d)
    return out


def test_sceneflow_raft_layout(tmp_path):
    truth = _sceneflow_raft(tmp_path)
    ds = build_dataset("sceneflow", root=tmp_path)
    names = [f.name for f in ds.files]
    assert names == sorted(n for n in truth if "TEST" not in n)
    for i, name in enumerate(names):
        s = ds[i]
        _check_sample(s, labelled=True)
        img, d = truth[name]
        np.testing.assert_array_equal(s.left.permute(1, 2, 0).numpy(), img)  # final pass, last written
        ok = d < 512
        np.testing.assert_array_equal(s.valid[0].numpy(), ok)
        np.testing.assert_allclose(s.disp[0].numpy()[ok], d[ok])
        assert s.dataset == "sceneflow" and s.name == name and s.meta["subset"] == name.split("/")[0]
    test = build_dataset("sceneflow", root=tmp_path, split="TEST", render_pass="clean")
    assert [f.name for f in test.files] == ["things/TEST/A/0002/0006"]
    assert "frames_cleanpass" in str(test.files[0].left)
    assert len(build_dataset("sceneflow", root=tmp_path, subsets="monkaa")) == 1
    with pytest.raises(ConfigError, match="TEST"):
        build_dataset("sceneflow", root=tmp_path, split="TEST", subsets=["monkaa"])
    with pytest.raises(ConfigError, match="render_pass"):
        build_dataset("sceneflow", root=tmp_path, render_pass="dirty")


def test_sceneflow_merged_layout_and_missing_disparity(tmp_path):
    top = tmp_path / "frames_finalpass" / "TRAIN"
    for rel in ("A/0000", "scene_x", "35mm_focallength/scene_backwards/slow"):
        _rgb(top / rel / "left" / "0010.png")
        _rgb(top / rel / "right" / "0010.png")
        _pfm(tmp_path / "disparity" / "TRAIN" / rel / "left" / "0010.pfm", _disp_with_holes())
    ds = datasets.SceneFlow(tmp_path)
    assert sorted(f.meta["subset"] for f in ds.files) == ["driving", "monkaa", "things"]
    assert [f.name for f in datasets.SceneFlow(tmp_path, subsets=["monkaa"]).files] == ["monkaa/TRAIN/scene_x/0010"]
    _check_sample(ds[0], labelled=True)
    (tmp_path / "disparity" / "TRAIN" / "scene_x" / "left" / "0010.pfm").unlink()
    with pytest.raises(FileFormatError, match=r"disparity .*0010\.pfm not found.*labels=False"):
        datasets.SceneFlow(tmp_path)
    assert len(datasets.SceneFlow(tmp_path, labels=False)) == 3


# ---------------------------------------------------------------------------------------------- KITTI


def _kitti_tree(root: Path, year: str) -> dict[str, dict]:
    left, right, occ, noc = (("colored_0", "colored_1", "disp_occ", "disp_noc") if year == "2012"
                             else ("image_2", "image_3", "disp_occ_0", "disp_noc_0"))
    truth = {}
    for ident in ("000001", "000000"):
        img = _rgb(root / "training" / left / f"{ident}_10.png")
        _rgb(root / "training" / right / f"{ident}_10.png")
        _rgb(root / "training" / left / f"{ident}_11.png")  # next frame: must be skipped
        raw_occ = RNG.integers(1, 60000, size=(H, W))
        raw_occ[RNG.random((H, W)) < 0.4] = 0
        raw_noc = np.where(RNG.random((H, W)) < 0.7, raw_occ, 0)
        _png16(root / "training" / occ / f"{ident}_10.png", raw_occ)
        _png16(root / "training" / noc / f"{ident}_10.png", raw_noc)
        obj = RNG.integers(0, 3, size=(H, W))
        if year == "2015":
            _png8(root / "training" / "obj_map" / f"{ident}_10.png", obj)
        truth[f"{ident}_10"] = {"img": img, "occ": raw_occ, "noc": raw_noc, "obj": obj}
        _rgb(root / "testing" / left / f"{ident}_10.png")
        _rgb(root / "testing" / right / f"{ident}_10.png")
    return truth


@pytest.mark.parametrize("year", ["2012", "2015"])
def test_kitti(tmp_path, year):
    truth = _kitti_tree(tmp_path, year)
    ds = build_dataset(f"kitti{year}", root=tmp_path)
    assert [f.name for f in ds.files] == ["000000_10", "000001_10"]
    for s in ds:
        _check_sample(s, labelled=True)
        t = truth[s.name]
        np.testing.assert_array_equal(s.left.permute(1, 2, 0).numpy(), t["img"])
        np.testing.assert_allclose(s.disp[0].numpy(), t["occ"] / 256.0, rtol=1e-6)
        np.testing.assert_array_equal(s.valid[0].numpy(), t["occ"] > 0)
        np.testing.assert_array_equal(s.nocc[0].numpy(), t["noc"] > 0)
        if year == "2015":
            np.testing.assert_array_equal(s.meta["obj_map"][0].numpy(), t["obj"])
    assert s.dataset == f"kitti{year}"
    test = build_dataset(f"kitti{year}", root=tmp_path, split="testing")
    assert len(test) == 2 and not test[0].labelled
    assert len(build_dataset(f"kitti{year}", root=tmp_path / "training", limit=1)) == 1
    batch = collate([ds[0], ds[1]])
    assert batch["disp"].shape == (2, 1, H, W)


# ---------------------------------------------------------------------------------------------- Middlebury


CALIB = ("cam0=[1000.5 0 5.5; 0 1000.5 3.5; 0 0 1]\ncam1=[1000.5 0 6.5; 0 1000.5 3.5; 0 0 1]\n"
         "doffs=1\nbaseline=170.5\nwidth=12\nheight=8\nndisp=64\nisint=0\nvmin=2\nvmax=19\ndyavg=0\ndymax=0\n")


def _middeval3(root: Path, res: str = "Q") -> dict[str, dict]:
    truth = {}
    for scene in ("Piano", "Adirondack", "ArtL"):
        d = root / "MiddEval3" / f"training{res}" / scene
        img = _rgb(d / "im0.png")
        _rgb(d / "im1.png")
        disp = _disp_with_holes()
        _pfm(d / "disp0GT.pfm", disp)
        mask = RNG.choice(np.array([0, 128, 255]), size=(H, W))
        _png8(d / "mask0nocc.png", mask)
        (d / "calib.txt").write_text(CALIB)
        truth[scene] = {"img": img, "disp": disp, "mask": mask}
        t = root / "MiddEval3" / f"test{res}" / f"{scene}Test"
        _rgb(t / "im0.png")
        _rgb(t / "im1.png")
        (t / "calib.txt").write_text(CALIB)
    return truth


def test_middeval3(tmp_path):
    truth = _middeval3(tmp_path)
    ds = build_dataset("middlebury2014", root=tmp_path, resolution="Q")
    assert [f.name for f in ds.files] == ["Adirondack", "ArtL", "Piano"]
    for s in ds:
        _check_sample(s, labelled=True)
        t = truth[s.name]
        finite = np.isfinite(t["disp"])
        np.testing.assert_array_equal(s.valid[0].numpy(), finite)
        np.testing.assert_allclose(s.disp[0].numpy()[finite], t["disp"][finite])
        np.testing.assert_array_equal(s.nocc[0].numpy(), (t["mask"] == 255) & finite)
        assert s.meta["ndisp"] == 64 and s.meta["calib"]["focal"] == 1000.5
    picked = datasets.Middlebury2014(tmp_path / "MiddEval3", resolution="Q", scenes=["Piano", "ArtL"])
    assert [f.name for f in picked.files] == ["ArtL", "Piano"]
    with pytest.raises(ConfigError, match="Jadeplant.*found: Adirondack, ArtL, Piano"):
        datasets.Middlebury2014(tmp_path, resolution="Q", scenes=["Jadeplant"])
    with pytest.raises(FileFormatError, match="trainingH"):
        datasets.Middlebury2014(tmp_path, resolution="H")
    test = datasets.Middlebury2014(tmp_path, resolution="Q", split="test")
    assert len(test) == 3 and not test[0].labelled and test[0].meta["ndisp"] == 64


def test_middeval3_separate_gt_folder(tmp_path):
    truth = _middeval3(tmp_path)
    top = tmp_path / "MiddEval3"
    for scene in truth:  # IGEV-style tree: trainingQ/ + trainingQ_GT/
        (top / "trainingQ_GT" / scene).mkdir(parents=True)
        for f in ("disp0GT.pfm", "mask0nocc.png"):
            (top / "trainingQ" / scene / f).rename(top / "trainingQ_GT" / scene / f)
    s = datasets.Middlebury2014(top, resolution="Q", scenes=["Piano"])[0]
    t = truth["Piano"]
    np.testing.assert_array_equal(s.valid[0].numpy(), np.isfinite(t["disp"]))
    np.testing.assert_array_equal(s.nocc[0].numpy(), (t["mask"] == 255) & np.isfinite(t["disp"]))
    assert set(datasets.MIDDEVAL3_OFFICIAL_TRAIN) < set(datasets.MIDDEVAL3_TRAINING_SCENES)


def test_middlebury_scenes2014(tmp_path):
    d = tmp_path / "Umbrella-imperfect"
    img = _rgb(d / "im0.png")
    _rgb(d / "im1.png")
    im1e = _rgb(d / "im1E.png")
    disp = _disp_with_holes()
    _pfm(d / "disp0.pfm", disp)
    (d / "calib.txt").write_text(CALIB)
    ds = datasets.Middlebury2014(tmp_path, variant="imperfect", right_image="im1E")
    s = ds[0]
    _check_sample(s, labelled=True)
    assert s.name == "Umbrella" and s.nocc is None and s.meta["variant"] == "imperfect"
    np.testing.assert_array_equal(s.right.permute(1, 2, 0).numpy(), im1e)
    np.testing.assert_array_equal(s.left.permute(1, 2, 0).numpy(), img)
    np.testing.assert_array_equal(s.valid[0].numpy(), np.isfinite(disp))


# ------------------------------------------------------------------------------ ETH3D, InStereo2K, Holopix


def _eth3d(root: Path) -> dict[str, dict]:
    truth = {}
    for scene in ("playground_1l", "delivery_area_1l"):
        gray = _rgb(root / "two_view_training" / scene / "im0.png", gray=True)
        _rgb(root / "two_view_training" / scene / "im1.png", gray=True)
        (root / "two_view_training" / scene / "calib.txt").write_text(CALIB)
        disp = _disp_with_holes()
        _pfm(root / "two_view_training_gt" / scene / "disp0GT.pfm", disp)
        mask = RNG.choice(np.array([0, 128, 255]), size=(H, W))
        _png8(root / "two_view_training_gt" / scene / "mask0nocc.png", mask)
        truth[scene] = {"img": gray, "disp": disp, "mask": mask}
    _rgb(root / "two_view_test" / "lakeside_1l" / "im0.png", gray=True)
    _rgb(root / "two_view_test" / "lakeside_1l" / "im1.png", gray=True)
    return truth


def test_eth3d(tmp_path):
    truth = _eth3d(tmp_path)
    ds = build_dataset("eth3d", root=tmp_path)
    assert [f.name for f in ds.files] == ["delivery_area_1l", "playground_1l"]
    for s in ds:
        _check_sample(s, labelled=True)
        t = truth[s.name]
        np.testing.assert_array_equal(s.left.permute(1, 2, 0).numpy(), t["img"])  # gray tiled to 3 channels
        finite = np.isfinite(t["disp"])
        np.testing.assert_array_equal(s.valid[0].numpy(), finite)
        np.testing.assert_array_equal(s.nocc[0].numpy(), (t["mask"] == 255) & finite)
    test = build_dataset("eth3d", root=tmp_path, split="test")
    assert [s.name for s in test] == ["lakeside_1l"] and not test[0].labelled
    shutil.rmtree(tmp_path / "two_view_training_gt")
    with pytest.raises(FileFormatError, match="two_view_training_gt not found.*labels=False"):
        build_dataset("eth3d", root=tmp_path)
    assert len(build_dataset("eth3d", root=tmp_path, labels=False)) == 2


def _instereo2k(root: Path) -> dict[str, np.ndarray]:
    truth = {}
    for part, ident in (("part2", "000123"), ("part1", "000007")):
        d = root / "train" / part / ident
        _rgb(d / "left.png")
        _rgb(d / "right.png")
        raw = RNG.integers(0, 30000, size=(H, W))
        raw[0, 0] = 0
        _png16(d / "left_disp.png", raw)
        _png16(d / "right_disp.png", raw)
        truth[f"{part}/{ident}"] = raw
    return truth


def test_instereo2k_divides_by_100(tmp_path):
    truth = _instereo2k(tmp_path)
    ds = build_dataset("instereo2k", root=tmp_path)
    assert [f.name for f in ds.files] == ["part1/000007", "part2/000123"]
    for s in ds:
        _check_sample(s, labelled=True)
        raw = truth[s.name]
        np.testing.assert_allclose(s.disp[0].numpy(), raw / 100.0, rtol=1e-6)
        np.testing.assert_array_equal(s.valid[0].numpy(), raw > 0)


def _holopix(root: Path) -> None:
    for ident in ("b", "a"):
        _rgb(root / "Holopix50k" / "val" / "left" / f"{ident}_left.jpg")
        _rgb(root / "Holopix50k" / "val" / "right" / f"{ident}_right.jpg")


def test_holopix50k_unlabelled(tmp_path):
    _holopix(tmp_path)
    ds = build_dataset("holopix50k", root=tmp_path, split="val")
    assert [s.name for s in ds] == ["a", "b"]
    _check_sample(ds[0], labelled=False)
    with pytest.raises(FileFormatError, match="train/left not found"):
        build_dataset("holopix50k", root=tmp_path)


# ---------------------------------------------------------------------------------------------- folder


def _folder(root: Path) -> dict[str, np.ndarray]:
    d_pfm, d_png, d_npy = _disp_with_holes(), RNG.integers(0, 5000, size=(H, W)), _disp_with_holes(np.nan)
    _rgb(root / "left" / "c.png"), _rgb(root / "right" / "c.jpg")
    _rgb(root / "left" / "a.png"), _rgb(root / "right" / "a.png")
    _rgb(root / "left" / "b.jpg"), _rgb(root / "right" / "b.png")
    _pfm(root / "disp" / "a.pfm", d_pfm)
    _png16(root / "disp" / "b.png", d_png)
    (root / "disp").mkdir(exist_ok=True)
    np.save(root / "disp" / "c.npy", d_npy)
    masks = {k: RNG.choice(np.array([0, 255]), size=(H, W)) for k in "abc"}
    for k, m in masks.items():
        _png8(root / "nocc" / f"{k}.png", m)
    return {"a": d_pfm, "b": d_png / 256.0, "c": d_npy, **{f"mask_{k}": m for k, m in masks.items()}}


def test_folder_mixed_formats(tmp_path):
    truth = _folder(tmp_path)
    ds = build_dataset("folder", root=tmp_path)
    assert [s.name for s in ds] == ["a", "b", "c"]
    for s in ds:
        _check_sample(s, labelled=True)
        d = truth[s.name]
        ok = np.isfinite(d) & (d > 0)
        np.testing.assert_array_equal(s.valid[0].numpy(), ok)
        np.testing.assert_allclose(s.disp[0].numpy()[ok], d[ok], rtol=1e-6)
        np.testing.assert_array_equal(s.nocc[0].numpy(), (truth[f"mask_{s.name}"] == 255) & ok)
    (tmp_path / "disp" / "b.png").unlink()
    with pytest.raises(FileFormatError, match=r"b\.jpg has no label"):
        build_dataset("folder", root=tmp_path)
    (tmp_path / "right" / "c.jpg").unlink()
    with pytest.raises(FileFormatError, match=r"left image .*c\.png has no right image"):
        build_dataset("folder", root=tmp_path, labels=False)


def test_folder_size_mismatch_and_unlabelled(tmp_path):
    _rgb(tmp_path / "left" / "x.png")
    _rgb(tmp_path / "right" / "x.png", size=(H, W + 2))
    ds = build_dataset("folder", root=tmp_path)  # no disp/ -> unlabelled
    assert ds.files[0].disp is None
    with pytest.raises(FileFormatError, match=rf"right.x\.png is {H}x{W + 2} but .*left.x\.png is {H}x{W}"):
        ds[0]


# ---------------------------------------------------------------------------------------------- common behaviour

_TREES = {
    "sceneflow": (_sceneflow_raft, {}),
    "kitti2012": (lambda r: _kitti_tree(r, "2012"), {}),
    "kitti2015": (lambda r: _kitti_tree(r, "2015"), {}),
    "middlebury2014": (_middeval3, {"resolution": "Q"}),
    "eth3d": (_eth3d, {}),
    "instereo2k": (_instereo2k, {}),
    "folder": (_folder, {}),
}
_LABEL_GLOBS = ("**/disparity/**/*.pfm", "**/disp_*/*.png", "**/obj_map/*.png", "**/disp0GT.pfm",
                "**/mask0nocc.png", "**/left_disp.png", "disp/*", "nocc/*")


@pytest.mark.parametrize("name", sorted(_TREES))
def test_labels_false_never_opens_label_files(tmp_path, monkeypatch, name):
    make, kw = _TREES[name]
    make(tmp_path)
    labels = sorted({p for g in _LABEL_GLOBS for p in tmp_path.glob(g)})
    assert labels, "the fake tree should hold label files"
    _corrupt(labels)
    with pytest.raises(FileFormatError):  # the corruption is seen when labels are read ...
        build_dataset(name, root=tmp_path, **kw)[0]
    _forbid_label_reads(monkeypatch)  # ... but not with labels=False
    ds = build_dataset(name, root=tmp_path, labels=False, **kw)
    assert len(ds) >= 2
    for s in ds:
        _check_sample(s, labelled=False)


@pytest.mark.parametrize("name", sorted(set(_TREES) | {"holopix50k"}))
def test_missing_or_wrong_root_names_layout(tmp_path, name):
    with pytest.raises(FileFormatError, match="expected layout") as info:
        build_dataset(name, root=tmp_path / "does_not_exist")
    assert "not a directory" in str(info.value)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileFormatError, match="expected layout"):
        build_dataset(name, root=tmp_path / "empty")
    with pytest.raises(ConfigError, match="root"):
        build_dataset(name, root=None)


def test_registry_limit_and_options(tmp_path):
    assert set(_TREES) | {"holopix50k", "motorcycle"} <= set(list_datasets())
    _folder(tmp_path)
    assert [s.name for s in build_dataset("folder", root=tmp_path, limit=2)] == ["a", "b"]
    assert len(build_dataset("folder", root=tmp_path, limit=0)) == 0
    with pytest.raises(ConfigError, match="limit"):
        build_dataset("folder", root=tmp_path, limit=-1)
    with pytest.raises(ConfigError, match="scale"):
        build_dataset("folder", root=tmp_path, scale=0)


def test_rescale_never_mixes_invalid_gt(tmp_path):
    d = RNG.uniform(5, 9, size=(16, 24)).astype(np.float32)
    d[::2, 1::2] = np.inf  # invalid checkerboard-ish pattern
    _rgb(tmp_path / "left" / "p.png", size=(16, 24))
    _rgb(tmp_path / "right" / "p.png", size=(16, 24))
    _pfm(tmp_path / "disp" / "p.pfm", d)
    full = build_dataset("folder", root=tmp_path)[0]
    half = build_dataset("folder", root=tmp_path, scale=0.5)[0]
    assert half.left.shape == (3, 8, 12) and half.disp.shape == (1, 8, 12) and half.scale == 0.5
    vals = half.disp[half.valid].numpy()
    source = np.unique(d[np.isfinite(d)] * 0.5)
    assert np.isin(vals, source).all()  # every valid value is one source value, halved
    assert (half.disp[~half.valid] == 0).all()
    # images: antialiased bilinear, the same filter as PIL's reducing BILINEAR resize
    pil = [np.asarray(Image.fromarray(c.numpy(), mode="F").resize((12, 8), Image.BILINEAR)) for c in full.left]
    torch.testing.assert_close(half.left, torch.from_numpy(np.stack(pil)), atol=1e-2, rtol=0)


# ---------------------------------------------------------------------------------------------- Motorcycle


def _photometric(left: np.ndarray, right: np.ndarray, disp: np.ndarray, valid: np.ndarray, sign: int) -> float:
    """mean |L(x, y) - R(x + sign * d, y)| over valid pixels landing inside R (linear interpolation)."""
    h, w = disp.shape
    xs = np.arange(w)[None, :] + sign * disp
    inside = valid & (xs >= 0) & (xs <= w - 1)
    x0 = np.clip(np.floor(xs).astype(int), 0, w - 2)
    a = np.clip(xs - x0, 0, 1)[..., None]
    rows = np.arange(h)[:, None]
    warped = (1 - a) * right[rows, x0] + a * right[rows, x0 + 1]
    return float(np.abs(left - warped).mean(axis=-1)[inside].mean())


def _np(s: StereoSample):
    return (s.left.permute(1, 2, 0).numpy(), s.right.permute(1, 2, 0).numpy(), s.disp[0].numpy(),
            s.valid[0].numpy())


def test_motorcycle_full_and_half():
    ds = build_dataset("motorcycle")
    assert len(ds) == 1
    s = ds[0]
    assert s.left.shape == (3, 500, 741) and s.disp.shape == (1, 500, 741)
    assert s.nocc is None and s.dataset == "motorcycle"
    invalid = 1.0 - float(s.valid.float().mean())
    from skimage import data as skdata

    raw = skdata.stereo_motorcycle()[2]  # the bundled GT itself: +inf where unknown
    assert 0.05 < invalid == pytest.approx(float((~np.isfinite(raw)).mean()), abs=1e-9)
    assert np.array_equal(s.disp[0].numpy()[s.valid[0].numpy()], raw[np.isfinite(raw)])
    left, right, disp, valid = _np(s)
    good, bad = _photometric(left, right, disp, valid, -1), _photometric(left, right, disp, valid, +1)
    assert good < 15 and good < 0.4 * bad  # left (x) matches right (x - d), not right (x + d)

    h = build_dataset("motorcycle", scale=0.5)[0]
    assert h.left.shape == (3, 250, 370) and h.scale == 0.5
    assert float(h.disp[h.valid].median()) == pytest.approx(0.5 * float(s.disp[s.valid].median()), rel=0.02)
    assert float(h.disp.max()) <= 0.5 * float(s.disp.max()) + 1e-4
    hl, hr, hd, hv = _np(h)
    assert _photometric(hl, hr, hd, hv, -1) < 0.4 * _photometric(hl, hr, hd, hv, +1)
    un = build_dataset("motorcycle", labels=False)[0]
    assert not un.labelled
    torch.testing.assert_close(un.left, s.left)
    with pytest.raises(IndexError):
        ds[1]
