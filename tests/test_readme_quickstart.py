"""The README's quick start, followed verbatim (issue 14 item 7): the lines between the
quickstart markers run in order on a folder of pairs with ground truth, with tiny settings
appended (a later option wins in argparse) so that the test stays quick."""
import json
import re
import shlex
from pathlib import Path

import numpy as np

from cststereo import io
from cststereo.cli import main

README = Path(__file__).resolve().parents[1] / "README.md"
QUICK = {
    "adapt": ["--set", "steps=2", "--set", "batch_size=1", "--set", "crop=[32,64]", "--set", "train_iters=2",
              "--set", "filters.iters=2", "--set", "save_every=1", "--set", "selection.every=1",
              "--set", "select_images=1", "--train-scales", "0.5", "--predict-scale", "0.5", "--budget", "10",
              "--no-progress", "--threads", "1"],
    "predict": ["--no-progress"],
}


def quickstart_lines() -> list[str]:
    text = README.read_text()
    block = re.search(r"<!-- quickstart[^>]*-->\s*```\n(.*?)```\s*<!-- /quickstart -->", text, re.S)
    assert block, "README has no quickstart block"
    return [line.strip() for line in block.group(1).splitlines() if line.strip()]


def test_readme_quickstart_runs_as_written(tmp_path, monkeypatch, capsys):
    import pytest

    pytest.importorskip("cv2")  # adapt needs OpenCV (make installs it)
    from cststereo.data.synthetic import write_dataset

    write_dataset(tmp_path / "my_pairs", "source_wide", n=2, size=(128, 256), seed=2, progress=False)
    monkeypatch.chdir(tmp_path)
    lines = quickstart_lines()
    assert [shlex.split(x)[1] for x in lines] == ["adapt", "predict"]
    for line in lines:
        argv = shlex.split(line)
        assert argv[0] == "cststereo"
        rc = main(argv[1:] + QUICK[argv[1]])
        assert rc == 0, (line, capsys.readouterr().err)
    out = capsys.readouterr().out
    assert "choice: selective_igev_tiny-synth" in out and "report: adapted/report.html" in out
    # predict takes the scale the student records, and says so; its map is the report's
    assert "using --scale 0.5" in out
    for d in ("adapted/student", "adapted/sgbm", "adapted/pretrained", "pred"):
        pfm = sorted(p for p in (tmp_path / d).glob("*.pfm") if "_w_soft" not in p.name)
        assert len(pfm) == 2, d
        assert io.read_pfm(pfm[0]).shape == (128, 256) and np.isfinite(io.read_pfm(pfm[0])).all()
    np.testing.assert_allclose(io.read_pfm(tmp_path / "pred" / "000000.pfm"),
                               io.read_pfm(tmp_path / "adapted" / "student" / "000000.pfm"), atol=1e-4, rtol=0)
    res = json.loads((tmp_path / "adapted" / "metrics.json").read_text())
    assert res["choice"]["predict_scale"] == 0.5 and (tmp_path / "adapted" / "report.html").exists()
