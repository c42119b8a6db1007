"""Pairing left and right images by name: same stem, _L/_R, left/right, im0/im1, view1/view5."""
from pathlib import Path

import numpy as np
import pytest
import torch

from cststereo import io
from cststereo.cli import main
from cststereo.data.datasets import match_pairs
from cststereo.data.registry import build_dataset
from cststereo.errors import FileFormatError
from cststereo.models import create_model, save_checkpoint


@pytest.mark.parametrize("lefts, rights, names", [
    (["a/0001.png", "a/0002.png"], ["b/0002.jpg", "b/0001.png"], ["0001", "0002"]),
    (["a/0001_L.png", "a/0002_L.png"], ["b/0002_R.png", "b/0001_R.png"], ["0001", "0002"]),
    (["x/left_07.png"], ["y/right_07.png"], ["07"]),
    (["x/scene-Left.png"], ["y/scene-Right.png"], ["scene"]),
    (["Adirondack/im0.png"], ["Adirondack/im1.png"], ["im0"]),
    (["s/Art_view1.png", "s/Books_view1.png"], ["s/Books_view5.png", "s/Art_view5.png"], ["Art", "Books"]),
])
def test_match_pairs_conventions(lefts, rights, names):
    pairs = match_pairs([Path(p) for p in lefts], [Path(p) for p in rights])
    assert [n for n, _, _ in pairs] == names
    for _, lq, rq in pairs:  # each left got the right image of its own pair
        key = lambda p: p.stem.lower().replace("left", "").replace("right", "").replace("_l", "").replace(  # noqa: E731
            "_r", "").replace("view1", "").replace("view5", "").replace("im0", "").replace("im1", "")
        assert key(lq) == key(rq)


@pytest.mark.parametrize("lefts, rights", [
    (["a.png"], ["b.png"]),                     # unrelated names
    (["ArtL.png"], ["ArtR.png"]),               # L inside a word is not the _L token
    (["0001_L.png", "0002_L.png"], ["0001_R.png"]),  # one left has no partner
    (["0001_L.png"], ["0001_R.png", "0001_r.jpg"]),  # ambiguous right
])
def test_match_pairs_refuses_what_it_cannot_pair(lefts, rights):
    assert match_pairs([Path(p) for p in lefts], [Path(p) for p in rights]) is None


def _img(path, value=0):
    path.parent.mkdir(parents=True, exist_ok=True)
    io.write_image(path, np.full((48, 80, 3), value, np.uint8))


def test_folder_dataset_pairs_L_R_and_finds_labels_by_pair_name(tmp_path):
    for i, stem in enumerate(("0001", "0002")):
        _img(tmp_path / "left" / f"{stem}_L.png", 10 * i)
        _img(tmp_path / "right" / f"{stem}_R.png", 10 * i + 5)
        (tmp_path / "disp").mkdir(exist_ok=True)
        io.write_pfm(tmp_path / "disp" / f"{stem}.pfm", np.full((48, 80), i + 1.0, np.float32))
    ds = build_dataset("folder", root=str(tmp_path))
    assert [f.name for f in ds.files] == ["0001", "0002"]
    s = ds[1]
    assert float(s.left.mean()) == 10 and float(s.right.mean()) == 15 and float(s.disp.mean()) == 2.0


def test_folder_dataset_says_which_names_it_expects(tmp_path):
    _img(tmp_path / "left" / "a.png")
    _img(tmp_path / "right" / "b.png")
    with pytest.raises(FileFormatError, match="_L/_R, left/right, im0/im1 or view1/view5"):
        build_dataset("folder", root=str(tmp_path))


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.safetensors"
    save_checkpoint(path, create_model("raft_stereo_tiny"))
    return str(path)


def test_predict_single_files_in_folders_are_not_paired_silently(ckpt, tmp_path, capsys):
    _img(tmp_path / "L" / "a.png")
    _img(tmp_path / "R" / "b.png")
    out = tmp_path / "pred"
    rc = main(["predict", "-c", ckpt, "--left", str(tmp_path / "L"), "--right", str(tmp_path / "R"),
               "--out", str(out), "--iters", "1"])
    err = capsys.readouterr().err
    assert rc == 1 and "no right image for left image" in err and "_L/_R" in err
    assert not list(out.glob("*.pfm")) if out.exists() else True
    # the same two files named explicitly are paired as given, with a note
    rc = main(["predict", "-c", ckpt, "--left", str(tmp_path / "L" / "a.png"), "--right",
               str(tmp_path / "R" / "b.png"), "--out", str(out), "--iters", "1"])
    err = capsys.readouterr().err
    assert rc == 0 and "note: pairing" in err and (out / "a.pfm").exists()


def test_predict_folders_with_left_right_names(ckpt, tmp_path):
    for stem in ("s1", "s2"):
        _img(tmp_path / "L" / f"{stem}_left.png")
        _img(tmp_path / "R" / f"{stem}_right.png")
    out = tmp_path / "pred"
    rc = main(["predict", "-c", ckpt, "--left", str(tmp_path / "L"), "--right", str(tmp_path / "R"),
               "--out", str(out), "--iters", "1", "--no-progress"])
    assert rc == 0
    assert sorted(p.name for p in out.glob("*.pfm")) == ["s1_left.pfm", "s2_left.pfm"]


def test_pairs_dataset_is_documented(capsys):
    from cststereo.cli import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args(["evaluate", "--help"])
    out = capsys.readouterr().out
    assert "pairs" in out and "--data left=" in out
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert "--dataset pairs --data left=" in readme


def test_right_images_without_a_left_image_are_an_error_that_names_them(ckpt, tmp_path, capsys):
    """1 left and 2 right images: the extra right image is named, not silently left out, by
    predict (files, folders, globs) and by the folder reader; a split may leave rights unused."""
    import json

    _img(tmp_path / "left" / "a.png")
    _img(tmp_path / "right" / "a.png")
    _img(tmp_path / "right" / "b.png")
    out = tmp_path / "pred"
    for right in (str(tmp_path / "right"), str(tmp_path / "right" / "*.png")):
        rc = main(["predict", "-c", ckpt, "--left", str(tmp_path / "left"), "--right", right,
                   "--out", str(out), "--iters", "1"])
        err = capsys.readouterr().err
        assert rc == 1 and "1 right image(s)" in err and "have no left image: " in err and "b.png;" in err, err
        assert not out.exists() or not list(out.glob("*.pfm"))
    with pytest.raises(FileFormatError, match=r"folder: 1 right image\(s\) in .*right have no left image: .*b\.png"):
        build_dataset("folder", root=str(tmp_path))
    (tmp_path / "splits.json").write_text(json.dumps({"train": ["a"]}))
    assert len(build_dataset("folder", root=str(tmp_path), split="train")) == 1
    (tmp_path / "right" / "b.png").unlink()
    assert len(build_dataset("folder", root=str(tmp_path))) == 1
