"""Hostile input through the CLI: every case is a one-line error naming the problem (no traceback
without --debug, nothing written) or, with --skip-bad, a named and counted skip; sizes in headers
are checked against the file before anything is allocated or decoded."""
from __future__ import annotations

import json
import pickle
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image, ImageFile

from cststereo import io
from cststereo.cli import main
from cststereo.data.registry import build_dataset
from cststereo.errors import FileFormatError
from cststereo.models import create_model, save_checkpoint

SHIPPED = "raft_stereo_tiny-synth"
H, W = 64, 96
RNG = np.random.default_rng(11)


# ---------------------------------------------------------------------------------------------- helpers


def _one_line_error(capsys, rc, *must) -> str:
    """rc 1 and exactly one stderr line 'cststereo CMD: error: ...' holding every string of ``must``."""
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.strip()]
    assert rc == 1, err
    assert "Traceback" not in err, err
    assert len(lines) == 1, err
    assert ": error: " in lines[0], err
    for m in must:
        assert m in lines[0], (m, lines[0])
    return lines[0]


def _image(path: Path, size=(H, W), seed=0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    arr = np.random.default_rng(seed).integers(0, 256, size=(*size, 3), dtype=np.uint8)
    Image.fromarray(arr).save(path)
    return path


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def _png_bytes(width: int, height: int, idat: bytes, colour_type: int = 0) -> bytes:
    """A PNG written by hand (8-bit): any header, any IDAT payload."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, colour_type, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", idat) + _chunk(b"IEND", b"")


def _zero_rows(width: int, height: int) -> bytes:
    """The deflated pixel data of an all-black 8-bit gray image, built row by row (never held whole)."""
    comp = zlib.compressobj(9)
    row = b"\0" * (width + 1)
    return b"".join(comp.compress(row) for _ in range(height)) + comp.flush()


def _pfm_bytes(w: int, h: int, data: bytes, magic: bytes = b"Pf") -> bytes:
    return magic + f"\n{w} {h}\n-1.0\n".encode() + data


def _pair_dir(root: Path, names=("a", "b"), sizes=None) -> Path:
    for i, n in enumerate(names):
        size = (sizes or {}).get(n, (H, W))
        _image(root / "left" / f"{n}.png", size, seed=i)
        _image(root / "right" / f"{n}.png", (sizes or {}).get(n + "_r", size), seed=i + 10)
    return root


@pytest.fixture()
def no_decoding(monkeypatch):
    """Fail the test if any image's pixels are decoded (the header check must come first)."""
    def refuse(self, *a, **k):
        raise AssertionError(f"pixels of {getattr(self, 'filename', '?')} were decoded")

    monkeypatch.setattr(ImageFile.ImageFile, "load", refuse)


def _predict(tmp_path, left, right, *extra):
    return main(["predict", "-c", SHIPPED, "--left", str(left), "--right", str(right),
                 "--out", str(tmp_path / "pred"), "--iters", "1", "--no-progress", *extra])


# ---------------------------------------------------------------------------------------------- images


def _bad_images(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """name -> (file, text the one-line error must hold)."""
    ok = _image(tmp_path / "ok.png").read_bytes()
    cases = {
        "truncated": (ok[: len(ok) // 2], "cannot decode"),
        "empty": (b"", "cannot decode"),
        "wrong_magic": (b"GIF89a this is no PNG at all" * 4, "cannot decode"),
        "bomb_header": (_png_bytes(100_000, 100_000, zlib.compress(b"\0" * 100)), "decompression bomb"),
        "lying_header": (_png_bytes(9000, 9000, zlib.compress(b"\0" * 100)), "cannot hold"),
    }
    out = {}
    for name, (data, msg) in cases.items():
        p = tmp_path / f"{name}.png"
        p.write_bytes(data)
        out[name] = (p, msg)
    return out


@pytest.mark.parametrize("case", ["truncated", "empty", "wrong_magic", "bomb_header", "lying_header"])
def test_hostile_image_is_one_line_and_writes_nothing(tmp_path, capsys, case):
    bad, msg = _bad_images(tmp_path)[case]
    good = _image(tmp_path / "right" / bad.name)
    rc = _predict(tmp_path, bad, good)
    _one_line_error(capsys, rc, bad.name, msg)
    assert not (tmp_path / "pred").exists()


def test_hostile_decompression_bomb_is_refused_before_decoding(tmp_path, no_decoding):
    # a real bomb: 12000 x 12000 black pixels (144 MB) deflated into ~140 kB
    p = tmp_path / "bomb.png"
    p.write_bytes(_png_bytes(12_000, 12_000, _zero_rows(12_000, 12_000)))
    assert p.stat().st_size < 1_000_000
    with pytest.raises(FileFormatError, match=r"12000x12000 \(HxW\) = 144 M pixels, above the limit of 100 M"):
        io.read_image(p)
    with pytest.raises(FileFormatError, match="decompression bomb"):
        io.read_mask_png(p)
    # a header far beyond PIL's own hard limit is our one-line error too, not PIL's exception
    (tmp_path / "huge.png").write_bytes(_png_bytes(1 << 30, 1 << 30, b""))
    with pytest.raises(FileFormatError, match="huge.png"):
        io.read_image(tmp_path / "huge.png")


def test_hostile_pixel_limit_is_configurable(tmp_path, monkeypatch):
    p = _image(tmp_path / "x.png", size=(40, 50))
    monkeypatch.setenv("CSTSTEREO_MAX_PIXELS", "1999")
    with pytest.raises(FileFormatError, match=r"40x50 \(HxW\).*CSTSTEREO_MAX_PIXELS"):
        io.read_image(p)
    monkeypatch.setenv("CSTSTEREO_MAX_PIXELS", "2000")
    assert io.read_image(p).shape == (40, 50, 3)


# ---------------------------------------------------------------------------------------------- PFM / disparity


def _bad_disparities(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    good = np.flipud(RNG.uniform(1, 9, size=(H, W))).astype("<f4").tobytes()
    cases = {
        "pfm_truncated": ("d.pfm", _pfm_bytes(W, H, good[:-40]), "truncated PFM data"),
        "pfm_empty": ("d.pfm", b"", "not a PFM file"),
        "pfm_wrong_magic": ("d.pfm", b"P6\n96 64\n255\n" + b"\0" * 100, "not a PFM file"),
        "pfm_huge_header": ("d.pfm", _pfm_bytes(10**9, 10**9, good), "need 4000000000000000000 bytes"),
        "pfm_float64": ("d.pfm", _pfm_bytes(W, H, RNG.uniform(1, 9, size=(H, W)).astype("<f8").tobytes()),
                        "float64 data?"),
        "pfm_three_channels": ("d.pfm", _pfm_bytes(W, H, good * 3, magic=b"PF"), "must have 1 channel"),
        "png_8bit": ("d.png", None, "must be 16-bit single channel"),
        "png_rgb": ("d.png", None, "must be 16-bit single channel"),
        "npy_huge_header": ("d.npy", None, "header claims shape (1000000000, 1000000000)"),
        "npy_pickle": ("d.npy", None, "needs pickle"),
    }
    out = {}
    for name, (fname, data, msg) in cases.items():
        p = tmp_path / name / fname
        p.parent.mkdir()
        if name == "png_8bit":
            Image.fromarray(np.full((H, W), 7, np.uint8), mode="L").save(p)
        elif name == "png_rgb":
            Image.fromarray(np.full((H, W, 3), 7, np.uint8)).save(p)
        elif name == "npy_huge_header":
            np.save(p, np.ones((2, 3), np.float32))
            raw = p.read_bytes().replace(b"(2, 3)", b"(1000000000, 1000000000)")
            p.write_bytes(raw)
        elif name == "npy_pickle":
            np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True)
        else:
            p.write_bytes(data)
        out[name] = (p, msg)
    return out


DISPARITY_CASES = ["pfm_truncated", "pfm_empty", "pfm_wrong_magic", "pfm_huge_header", "pfm_float64",
                   "pfm_three_channels", "png_8bit", "png_rgb", "npy_huge_header", "npy_pickle"]


@pytest.mark.parametrize("case", DISPARITY_CASES)
def test_hostile_disparity_file_through_metrics(tmp_path, capsys, case):
    bad, msg = _bad_disparities(tmp_path)[case]
    pred = tmp_path / "pred.pfm"
    io.write_pfm(pred, np.ones((H, W), np.float32))
    rc = main(["metrics", "--pred", str(pred), "--gt", str(bad)])
    _one_line_error(capsys, rc, str(bad), msg)


def test_hostile_npy_mask_header_checked(tmp_path, capsys):
    bad, _ = _bad_disparities(tmp_path)["npy_huge_header"]
    io.write_pfm(tmp_path / "p.pfm", np.ones((H, W), np.float32))
    rc = main(["metrics", "--pred", str(tmp_path / "p.pfm"), "--gt", str(tmp_path / "p.pfm"), "--valid", str(bad)])
    _one_line_error(capsys, rc, "header claims shape")


# ---------------------------------------------------------------------------------------------- calib


CALIB = ("cam0=[1000.5 0 5.5; 0 1000.5 3.5; 0 0 1]\ncam1=[1000.5 0 6.5; 0 1000.5 3.5; 0 0 1]\n"
         "doffs=1\nbaseline=170.5\nwidth=96\nheight=64\nndisp=64\nvmin=2\nvmax=19\n")


@pytest.mark.parametrize("data, msg", [
    (CALIB.encode("utf-16"), "NUL bytes"),
    (b"", "lacks cam0"),
    (b"\x89PNG\r\n\x1a\n" + bytes(range(1, 256)), "lacks cam0"),
    (CALIB.replace("width=96", "width=95.5").encode(), "width='95.5' must be a positive whole number"),
    (CALIB.replace("ndisp=64", "ndisp=-3").encode(), "ndisp='-3'"),
    (CALIB.replace("baseline=170.5", "baseline=nan").encode(), "baseline='nan' must be finite"),
    (CALIB.encode() + b"#" * (70 * 1024), "too large for a calib.txt"),
], ids=["utf16", "empty", "binary", "width_float", "ndisp_negative", "baseline_nan", "huge"])
def test_hostile_calib(tmp_path, data, msg):
    (tmp_path / "calib.txt").write_bytes(data)
    with pytest.raises(FileFormatError, match=msg.replace("(", r"\(").replace("[", r"\[")) as info:
        io.read_middlebury_calib(tmp_path / "calib.txt")
    assert "calib.txt" in str(info.value) and "\n" not in str(info.value)


def _middlebury(root: Path, bad_calib: bytes | None) -> Path:
    for i, scene in enumerate(("Adirondack", "Piano")):
        d = root / "MiddEval3" / "trainingQ" / scene
        _image(d / "im0.png", seed=i)
        _image(d / "im1.png", seed=i + 5)
        io.write_pfm(d / "disp0GT.pfm", np.full((H, W), 4.0, np.float32))
        Image.fromarray(np.full((H, W), 255, np.uint8), mode="L").save(d / "mask0nocc.png")
        (d / "calib.txt").write_bytes(bad_calib if (bad_calib is not None and scene == "Piano") else CALIB.encode())
    return root


def test_hostile_calib_through_evaluate_and_skip_bad(tmp_path, capsys):
    root = _middlebury(tmp_path / "mb", CALIB.encode("utf-16"))
    argv = ["evaluate", "-c", SHIPPED, "--dataset", "middlebury2014", "--root", str(root), "--data", "resolution=Q",
            "--iters", "1", "--no-progress", "--out", str(tmp_path / "ev")]
    _one_line_error(capsys, main(argv), "Piano", "calib.txt", "NUL bytes")
    assert not (tmp_path / "ev").exists()
    assert main(argv + ["--skip-bad"]) == 0
    cap = capsys.readouterr()
    assert "skipped sample Piano" in cap.err and "skipped 1 of 2 samples" in cap.err
    assert "1 images (1 bad ones skipped)" in cap.out
    metrics = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert [r["name"] for r in metrics["per_image"]] == ["Adirondack"]
    assert metrics["skipped"][0]["name"] == "Piano" and "NUL bytes" in metrics["skipped"][0]["error"]


# ---------------------------------------------------------------------------------------------- pairs and folders


def test_hostile_pairs_of_different_sizes(tmp_path, capsys):
    root = _pair_dir(tmp_path / "p", names=("a", "b", "c"), sizes={"b_r": (H, W + 32)})
    rc = _predict(tmp_path, root / "left", root / "right")
    _one_line_error(capsys, rc, "b.png", "sizes differ", f"{H}x{W} vs {H}x{W + 32}")
    assert not (tmp_path / "pred").exists()  # a.png was predicted first: its outputs are removed again
    # --skip-bad: the bad pair named and counted, the others written
    assert _predict(tmp_path, root / "left", root / "right", "--skip-bad") == 0
    err = capsys.readouterr().err
    assert "skipped pair" in err and "b.png" in err and "skipped 1 of 3 pairs" in err
    assert sorted(p.name for p in (tmp_path / "pred").glob("*.pfm")) == ["a.pfm", "c.pfm"]
    # the folder dataset: an error naming both files, or a skip
    (root / "disp").mkdir()
    for n in "abc":
        io.write_pfm(root / "disp" / f"{n}.pfm", np.full((H, W), 3.0, np.float32))
    argv = ["evaluate", "-c", SHIPPED, "--dataset", "folder", "--root", str(root), "--iters", "1", "--no-progress"]
    _one_line_error(capsys, main(argv), "right/b.png", "left/b.png")
    assert main(argv + ["--skip-bad"]) == 0
    assert "2 images (1 bad ones skipped)" in capsys.readouterr().out


def test_hostile_all_pairs_bad_with_skip_bad_is_an_error(tmp_path, capsys):
    bad = tmp_path / "l.png"
    bad.write_bytes(b"")
    rc = _predict(tmp_path, bad, _image(tmp_path / "right" / "l.png"), "--skip-bad")
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err and "all 1 pair(s) were skipped" in err
    assert not (tmp_path / "pred").exists()


def test_hostile_unmatched_stems(tmp_path, capsys):
    root = tmp_path / "u"
    _image(root / "left" / "scene1.png")
    _image(root / "left" / "scene2.png")
    _image(root / "right" / "scene1.png")
    _image(root / "right" / "other.png")
    rc = _predict(tmp_path, root / "left", root / "right")
    _one_line_error(capsys, rc, "scene2.png", "no right image")
    rc = main(["evaluate", "-c", SHIPPED, "--dataset", "folder", "--root", str(root), "--data", "labels=false"])
    _one_line_error(capsys, rc, "scene2.png", "has no right image")
    assert not (tmp_path / "pred").exists()


def test_hostile_missing_paths_and_empty_folders(tmp_path, capsys):
    good = _image(tmp_path / "nope.png")
    _one_line_error(capsys, _predict(tmp_path, tmp_path / "left" / "nope.png", good), "nope.png")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("no images here")
    _one_line_error(capsys, _predict(tmp_path, tmp_path / "empty", tmp_path / "empty"), "no left images")
    # a dataset root that does not exist / holds no images: the layout joined onto the one line
    for root in (tmp_path / "nope", tmp_path / "emptyds"):
        if root.name == "emptyds":
            (root / "left").mkdir(parents=True)
            (root / "right").mkdir()
        rc = main(["evaluate", "-c", SHIPPED, "--dataset", "folder", "--root", str(root)])
        _one_line_error(capsys, rc, str(root), "expected layout: <root>/left/")
    rc = main(["metrics", "--pred", str(tmp_path / "p.pfm"), "--gt", str(tmp_path / "g.pfm")])
    _one_line_error(capsys, rc, "p.pfm", "not found")
    rc = main(["predict", "-c", str(tmp_path / "missing.safetensors"), "--left", str(good), "--right", str(good),
               "--out", str(tmp_path / "pred")])
    _one_line_error(capsys, rc, "missing.safetensors")
    (tmp_path / "afile").write_text("x")
    rc = main(["predict", "-c", SHIPPED, "--left", str(good), "--right", str(good), "--out", str(tmp_path / "afile")])
    _one_line_error(capsys, rc, "afile", "not a folder")
    assert not (tmp_path / "pred").exists()


def test_hostile_debug_shows_the_traceback(tmp_path):
    bad = tmp_path / "l.png"
    bad.write_bytes(b"junk")
    with pytest.raises(FileFormatError, match="cannot decode"):
        main(["--debug", "predict", "-c", SHIPPED, "--left", str(bad), "--right", str(bad), "--out", str(tmp_path)])


# ---------------------------------------------------------------------------------------------- --set / --data


@pytest.mark.parametrize("item, msg", [
    ("stepz=5", "unknown config key 'stepz'"),
    ("steps=abc", "steps: expected int, got 'abc'"),
    ("steps=2.5", "steps: expected an integer"),
    ("crop=abc", "crop: expected 2 values"),
    ("filters.mode=bogus", "filters.mode: 'bogus' is not one of"),
    ("filters.nosuch=1", "unknown config key 'filters.nosuch'"),
    ("cache=maybe", "cache: expected true/false"),
    ("steps", "take key=value"),
])
def test_hostile_set_values(tmp_path, capsys, item, msg):
    out = tmp_path / "run"
    rc = main(["selftrain", "--init", SHIPPED, "--unlabelled", "motorcycle", "--out", str(out), "--set", item])
    _one_line_error(capsys, rc, msg)
    assert not out.exists()


@pytest.mark.parametrize("item, msg", [("scal=0.5", "has no option 'scal'"), ("scale=abc", "scale must be a number"),
                                       ("limit=-1", "limit must be"), ("skip_bad=maybe", "skip_bad must be true")])
def test_hostile_data_values(capsys, item, msg):
    rc = main(["evaluate", "-c", SHIPPED, "--dataset", "motorcycle", "--data", item, "--no-progress"])
    _one_line_error(capsys, rc, msg)


def test_hostile_selftrain_skip_bad_is_kept_in_the_config(tmp_path, capsys):
    root = _pair_dir(tmp_path / "u", names=("a", "b", "c"))
    (root / "right" / "b.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    rc = main(["selftrain", "--init", SHIPPED, "--unlabelled", "folder", "--root", str(root), "--out",
               str(tmp_path / "run"), "--skip-bad", "--print-config"])
    assert rc == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["data"]["datasets"][0]["kwargs"] == {"root": str(root), "skip_bad": True}
    ds = build_dataset("folder", **cfg["data"]["datasets"][0]["kwargs"], labels=False)
    assert len(ds) == 2 and [name for name, _ in ds.skipped] == ["b"]
    assert [ds[i].name for i in range(len(ds))] == ["a", "c"]  # order kept, the bad one left out
    with pytest.raises(FileFormatError, match="b.png"):
        build_dataset("folder", root=str(root), labels=False)[1]


# ---------------------------------------------------------------------------------------------- checkpoints


class NeedsCode:  # unpickling an instance needs this module's code: weights_only refuses it
    def __reduce__(self):
        return (print, ("this ran while loading a checkpoint",))


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("hostile_ckpt") / "tiny.safetensors"
    save_checkpoint(path, create_model("raft_stereo_tiny"), step=0)
    return path


def _bad_checkpoints(tmp_path: Path, tiny: Path) -> dict[str, tuple[Path, list[str], list[str]]]:
    """name -> (file, extra CLI args, texts the one-line error must hold)."""
    raw = tiny.read_bytes()
    cases: dict[str, tuple[Path, list[str], list[str]]] = {}

    def put(name, data, extra, *msg):
        p = tmp_path / name
        p.write_bytes(data)
        cases[name.split(".")[0]] = (p, extra, list(msg))

    put("truncated.safetensors", raw[: len(raw) // 2], [], "unreadable safetensors")
    (n,) = struct.unpack("<Q", raw[:8])
    put("header_cut.safetensors", raw[: 8 + n // 2], [], "truncated safetensors file")
    put("huge_header.safetensors", struct.pack("<Q", 1 << 60) + b"{" + raw[9:200], [], "truncated safetensors")
    put("empty.safetensors", b"", [], "neither a safetensors nor a PyTorch checkpoint")
    put("wrong_magic.pth", b"GIF89a" + raw[:100], [], "neither a safetensors nor a PyTorch checkpoint")
    put("needs_code.pth", pickle.dumps({"weight": NeedsCode()}, protocol=2), [],
        "unreadable PyTorch checkpoint", "weights_only=True")
    cases["other_model"] = (tiny, ["--model", "raft_stereo"], ["holds a 'raft_stereo_tiny' model, not 'raft_stereo'"])
    foreign = tmp_path / "foreign.pth"
    torch.save({"backbone.conv.weight": torch.zeros(8, 3, 3, 3)}, foreign)
    cases["foreign_state_dict"] = (foreign, [], ["plain state dict", "fits no registered configuration"])
    return cases


@pytest.mark.parametrize("case", ["truncated", "header_cut", "huge_header", "empty", "wrong_magic", "needs_code",
                                  "other_model", "foreign_state_dict"])
def test_hostile_checkpoints(tmp_path, capsys, tiny_ckpt, case):
    path, extra, msgs = _bad_checkpoints(tmp_path, tiny_ckpt)[case]
    good = _image(tmp_path / "l.png")  # given as left and right: the same name, no pairing note
    rc = main(["predict", "-c", str(path), *extra, "--left", str(good), "--right", str(good),
               "--out", str(tmp_path / "pred"), "--no-progress"])
    line = _one_line_error(capsys, rc, *msgs)
    assert "this ran while loading" not in capsys.readouterr().out
    if case != "other_model":
        assert path.name in line
    assert not (tmp_path / "pred").exists()


def test_hostile_selftrain_bad_images_leave_no_run_behind(tmp_path, capsys):
    root = _pair_dir(tmp_path / "u", names=("a", "b"))
    for n in ("a", "b"):
        (root / "right" / f"{n}.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    out = tmp_path / "run"
    argv = ["selftrain", "--init", SHIPPED, "--unlabelled", "folder", "--root", str(root), "--out", str(out),
            "--set", "steps=1", "--set", "ema_every=never", "--set", "crop=[32,64]", "--no-progress", "--threads", "1"]
    _one_line_error(capsys, main(argv), "right/", "cannot decode")
    assert not out.exists()
    rc = main(argv + ["--skip-bad"])  # each skip logged, then one error line: nothing is left
    lines = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and [ln.split(" (")[0] for ln in lines[:2]] == ["cststereo: folder: skipped sample a",
                                                                    "cststereo: folder: skipped sample b"]
    assert lines[-1].startswith("cststereo selftrain: error: folder: all 2 samples are bad") and len(lines) == 4
    assert not out.exists()


def test_hostile_label_of_another_size(tmp_path, capsys):
    root = _pair_dir(tmp_path / "f", names=("a", "b"))
    (root / "disp").mkdir()
    io.write_pfm(root / "disp" / "a.pfm", np.full((H, W), 3.0, np.float32))
    io.write_pfm(root / "disp" / "b.pfm", np.full((H // 2, W), 3.0, np.float32))
    argv = ["evaluate", "-c", SHIPPED, "--dataset", "folder", "--root", str(root), "--iters", "1", "--no-progress"]
    _one_line_error(capsys, main(argv), "disp/b.pfm is 32x96", "left/b.png is 64x96")
    assert main(argv + ["--skip-bad", "--json"]) == 0
    cap = capsys.readouterr()
    assert "skipped sample b" in cap.err and json.loads(cap.out)["benchmark"] == "plain"


def test_hostile_pfm_and_npy_pixel_limit(tmp_path, monkeypatch):
    io.write_pfm(tmp_path / "d.pfm", np.ones((40, 50), np.float32))
    np.save(tmp_path / "d.npy", np.ones((40, 50), np.float32))
    monkeypatch.setenv("CSTSTEREO_MAX_PIXELS", "1999")
    for name in ("d.pfm", "d.npy"):
        with pytest.raises(FileFormatError, match=r"40x50 \(HxW\).*CSTSTEREO_MAX_PIXELS"):
            io.read_disparity(tmp_path / name)
    monkeypatch.setenv("CSTSTEREO_MAX_PIXELS", "2000")
    for name in ("d.pfm", "d.npy"):
        assert io.read_disparity(tmp_path / name)[0].shape == (40, 50)
