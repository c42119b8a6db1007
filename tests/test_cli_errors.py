"""One-line CLI errors: no abbreviations, a subcommand's own usage, devices, dataset options."""
import numpy as np
import pytest
import torch

from cststereo import io
from cststereo.cli import main
from cststereo.config import parse_overrides
from cststereo.data.registry import build_dataset
from cststereo.errors import ConfigError, FileFormatError


def _one_line_error(err: str) -> str:
    lines = [x for x in err.strip().splitlines() if x]
    assert len(lines) == 1, err
    assert "Traceback" not in err and "TypeError" not in err
    return lines[0]


@pytest.mark.parametrize("command, argv, abbrev", [
    ("predict", ["-c", "x", "--left", "l.png", "--right", "r.png", "--out", "o", "--conf"], "--conf"),
    ("predict", ["-c", "x", "--left", "l.png", "--right", "r.png", "--out", "o", "--kit"], "--kit"),
    ("predict", ["-c", "x", "--left", "l.png", "--right", "r.png", "--out", "o", "--scal", "1"], "--scal"),
    ("confidence", ["-c", "x", "--dataset", "motorcycle", "--thr", "2"], "--thr"),
    ("evaluate", ["-c", "x", "--dataset", "motorcycle", "--save-pred"], "--save-pred"),
    ("selftrain", ["--out", "o", "--over"], "--over"),
])
def test_abbreviations_are_refused_with_the_subcommands_usage(command, argv, abbrev, capsys):
    # an existing long option abbreviated (e.g. --conf for --confidence) must not be taken silently
    with pytest.raises(SystemExit) as e:
        main([command, *argv])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"usage: cststereo {command}" in err
    assert f"unrecognized arguments: {abbrev}" in err


def test_unknown_flag_prints_the_subcommand_usage_and_top_level_stays_top(capsys):
    with pytest.raises(SystemExit) as e:
        main(["metrics", "--pred", "a.pfm", "--gt", "b.pfm", "--frobnicate"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "usage: cststereo metrics" in err and "--frobnicate" in err
    with pytest.raises(SystemExit):
        main(["--frobnicate"])
    err = capsys.readouterr().err
    assert "usage: cststereo [-h]" in err and "--frobnicate" in err


def _evaluate(*extra):
    return main(["evaluate", "-c", "raft_stereo_tiny-synth", "--dataset", "motorcycle", "--no-progress", *extra])


def test_device_errors_are_one_line(monkeypatch, capsys):
    assert _evaluate("--device", "gpu") == 1
    line = _one_line_error(capsys.readouterr().err)
    assert "--device gpu" in line and "cuda" in line and "cpu" in line
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: False)
    assert _evaluate("--device", "mps") == 1
    line = _one_line_error(capsys.readouterr().err)
    assert "MPS" in line and "--device cpu" in line
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for dev in ("cuda", "cuda:1"):
        assert _evaluate("--device", dev) == 1
        line = _one_line_error(capsys.readouterr().err)
        assert "CUDA is not available" in line and "--device cpu" in line


def test_unknown_data_key_lists_the_allowed_keys(capsys):
    assert _evaluate("--data", "scal=0.5") == 1
    line = _one_line_error(capsys.readouterr().err)
    assert "'scal'" in line and "scale" in line and "labels" in line and "limit" in line
    with pytest.raises(ConfigError, match="its options: root, disp_scale"):
        build_dataset("folder", root=".", scal=0.5)


def test_pairs_with_root_says_how_pairs_are_given(tmp_path, capsys):
    rc = main(["evaluate", "-c", "raft_stereo_tiny-synth", "--dataset", "pairs", "--root", str(tmp_path)])
    assert rc == 1
    line = _one_line_error(capsys.readouterr().err)
    assert "--data left=" in line and "--dataset folder --root" in line
    rc = main(["evaluate", "-c", "raft_stereo_tiny-synth", "--dataset", "pairs", "--data", "left=a.png"])
    assert rc == 1
    assert "needs right" in _one_line_error(capsys.readouterr().err)


def test_missing_label_hint_is_a_typeable_cli_option(tmp_path):
    for sub in ("left", "right", "disp"):
        (tmp_path / sub).mkdir()
    img = np.zeros((8, 8, 3), np.uint8)
    for stem in ("a", "b"):
        io.write_image(tmp_path / "left" / f"{stem}.png", img)
        io.write_image(tmp_path / "right" / f"{stem}.png", img)
    io.write_pfm(tmp_path / "disp" / "a.pfm", np.ones((8, 8), np.float32))
    with pytest.raises(FileFormatError) as e:
        build_dataset("folder", root=str(tmp_path))
    assert "--data labels=false" in str(e.value) and "pass labels=False" not in str(e.value)
    # and the option as written works
    ds = build_dataset("folder", root=str(tmp_path), **parse_overrides(["labels=false"]))
    assert len(ds) == 2 and ds[1].disp is None
