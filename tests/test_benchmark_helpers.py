"""Helpers of the benchmark scripts whose numbers the docs report (loaded from benchmarks/)."""
import argparse
import importlib.util
import sys
from pathlib import Path

import pytest
import torch

BENCH = Path(__file__).parents[1] / "benchmarks"


def _load(name: str):
    if str(BENCH) not in sys.path:  # the scripts import their sibling _common
        sys.path.insert(0, str(BENCH))
    spec = importlib.util.spec_from_file_location(f"bench_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _parser():
    common = _load("_common")
    p = argparse.ArgumentParser(prog="x", exit_on_error=False)
    common.add_scene_arguments(p, split="train")
    return common, p


def test_models_parse_in_order_and_bad_items_are_parser_errors(capsys):
    common, p = _parser()
    args = p.parse_args(["--root", "r", "--model", "a=x.safetensors", "--model", "b=selective_igev_tiny-synth"])
    assert args.split == "train"
    assert list(common.parse_models(p, args.model).items()) == [("a", "x.safetensors"),
                                                                ("b", "selective_igev_tiny-synth")]
    for items, reserved, says in ((["a=x", "a=y"], (), "used twice"), (["SGBM=x"], ("SGBM",), "reserved: SGBM"),
                                  (["nolabel"], (), "LABEL=CHECKPOINT"), (["=x"], (), "LABEL=CHECKPOINT")):
        with pytest.raises(SystemExit):
            common.parse_models(p, items, reserved)
        assert says in capsys.readouterr().err


def test_lowres_floor_restores_a_plane_and_loses_a_step_edge():
    floor = _load("lowres_floor")
    h, w = 32, 48
    y, x = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    plane = 10 + 0.3 * x + 0.1 * y
    valid = torch.ones(h, w, dtype=torch.bool)
    back = floor.reduce_and_restore(plane, valid, 4)
    # average-pooling a plane gives its value at the block centre; bilinear restores it in the interior
    assert torch.allclose(back[4:-4, 4:-4], plane[4:-4, 4:-4], atol=1e-4)
    # unknown pixels (NaN/inf in the GT) do not leak into the average of their block
    holes = valid.clone()
    holes[8:12, 8:12] = False
    gt = plane.masked_fill(~holes, float("inf"))
    assert torch.isfinite(floor.reduce_and_restore(gt, holes, 4)).all()
    # a 20 px step: the restored map is wrong within a few pixels of the edge only
    step = torch.where(x < 24, torch.full_like(x, 5.0), torch.full_like(x, 25.0))
    err = (floor.reduce_and_restore(step, valid, 4) - step).abs()
    assert err[:, :20].max() < 1e-4 and err[:, 28:].max() < 1e-4 and err[:, 20:28].max() > 2
