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
    "predict": ["--iters", "2", "--no-progress"],
    "selftrain": ["--set", "steps=2", "--set", "batch_size=1", "--set", "crop=[32,64]", "--set", "train_iters=2",
                  "--set", "filters.iters=2", "--set", "ema_every=1", "--set", "save_every=1",
                  "--set", "select_images=1", "--no-progress", "--threads", "1"],
    "evaluate": ["--iters", "2", "--no-progress"],
}


def quickstart_lines() -> list[str]:
    text = README.read_text()
    block = re.search(r"<!-- quickstart[^>]*-->\s*```\n(.*?)```\s*<!-- /quickstart -->", text, re.S)
    assert block, "README has no quickstart block"
    return [line.strip() for line in block.group(1).splitlines() if line.strip()]


def test_readme_quickstart_runs_as_written(tmp_path, monkeypatch, capsys):
    from cststereo.data.synthetic import write_dataset

    write_dataset(tmp_path / "my_pairs", "source_wide", n=2, size=(128, 256), seed=2, progress=False)
    monkeypatch.chdir(tmp_path)
    lines = quickstart_lines()
    assert [shlex.split(x)[1] for x in lines] == ["predict", "selftrain", "predict", "evaluate"]
    for line in lines:
        argv = shlex.split(line)
        assert argv[0] == "cststereo"
        rc = main(argv[1:] + QUICK[argv[1]])
        assert rc == 0, (line, capsys.readouterr().err)
    out = capsys.readouterr().out
    # the second predict takes the scale the checkpoint was self-trained at, and says so
    assert "0.5" in out and "scale" in out
    # the evaluation states its units, averaging and scale
    assert "units: EPE and RMSE in px" in out and "averaging: per image" in out and "--scale 0.5" in out
    for d in ("before", "after"):
        pfm = sorted((tmp_path / d).glob("*.pfm"))
        assert pfm, d
        pred = io.read_pfm(pfm[0])
        assert pred.shape == (128, 256) and np.isfinite(pred).all()
    assert (tmp_path / "runs" / "mine" / "best_student.safetensors").exists()
    best = json.loads((tmp_path / "runs" / "mine" / "best_student.json").read_text())
    assert best["select"] == "unsupervised"
