"""cststereo export (issue 13 item 1): ONNX / TorchScript graphs against the PyTorch model."""
import json
import sys

import numpy as np
import pytest
import torch

from cststereo.cli import main
from cststereo.data.synthetic import SyntheticStereo
from cststereo.engine.export import ExportedModel, InferenceGraph, export_graph, read_metadata
from cststereo.errors import ConfigError, InputError
from cststereo.models import CREStereo, RAFTStereo, create_model, list_models, load_checkpoint
from cststereo.selftrain.teacher import FilterConfig, teacher_pass

H, W, ITERS = 90, 150, 4  # not multiples of the divisor (32): the padding is inside the graph


@pytest.fixture(scope="module")
def tiny():
    return load_checkpoint("raft_stereo_tiny-synth")


@pytest.fixture(scope="module")
def pairs():
    """Two rendered pairs (batch 2: the batch axis is dynamic, the graph is traced at batch 1)."""
    ds = SyntheticStereo("source", n=2, size=(H, W), seed=7)
    left = torch.stack([ds[i].left for i in range(2)])
    right = torch.stack([ds[i].right for i in range(2)])
    return left, right


@pytest.fixture(scope="module")
def reference(tiny, pairs):
    """What the Python API gives: model(left, right) and teacher_pass's w_ic (scale-1 pass)."""
    left, right = pairs
    with torch.no_grad():
        disp = tiny(left, right, iters=ITERS).disp
    t = teacher_pass(tiny, left, right, FilterConfig(scales=(1.0,), filter="ipcf", iters=ITERS))
    assert torch.equal(t.disp, disp)
    return disp.numpy(), t.w_ic.numpy()


@pytest.fixture(scope="module")
def exported(tiny, tmp_path_factory):
    """The CLI's output: raft_stereo_tiny with w_ic in both formats."""
    out = tmp_path_factory.mktemp("export")
    paths = {"onnx": out / "tiny.onnx", "torchscript": out / "tiny.pt"}
    for fmt, path in paths.items():
        rc = main(["export", "-c", "raft_stereo_tiny-synth", "--format", fmt, "--size", f"{H}x{W}",
                   "--iters", str(ITERS), "--confidence", "--out", str(path), "--threads", "1"])
        assert rc == 0 and path.is_file()
    return paths


def test_onnx_runs_in_onnxruntime_like_pytorch(exported, pairs, reference, capsys):
    import onnxruntime as ort

    left, right = pairs
    disp_ref, w_ic_ref = reference
    # onnxruntime directly, by the documented names and order
    sess = ort.InferenceSession(str(exported["onnx"]), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["left", "right"]
    assert [o.name for o in sess.get_outputs()] == ["disp", "w_ic"]
    assert sess.get_inputs()[0].shape[1:] == [3, H, W]
    disp, w_ic = sess.run(None, {"left": left.numpy(), "right": right.numpy()})
    assert disp.shape == (2, 1, H, W) and disp.dtype == np.float32
    assert np.abs(disp - disp_ref).max() < 1e-3  # px
    assert np.abs(w_ic - w_ic_ref).max() < 1e-3
    assert disp_ref.max() > 5 and 0.05 < w_ic_ref.mean() < 0.95  # a real prediction, not a trivial map
    # another size is refused: the graph is fixed-size
    with pytest.raises(Exception, match="dimensions"):
        sess.run(None, {"left": left[..., :-2].numpy(), "right": right[..., :-2].numpy()})


@pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")
def test_torchscript_round_trip(exported, pairs, reference):
    left, right = pairs
    disp_ref, w_ic_ref = reference
    files = {"cststereo.json": ""}
    module = torch.jit.load(str(exported["torchscript"]), map_location="cpu", _extra_files=files)
    meta = json.loads(files["cststereo.json"])
    assert meta["model"] == "raft_stereo_tiny" and meta["iters"] == ITERS and meta["size"] == [H, W]
    assert meta["outputs"] == ["disp", "w_ic"]
    disp, w_ic = module(left, right)
    # the eager reference runs the memory-lean (banded, in-place) encoder path of no_grad inference,
    # the trace the plain one: the summation order differs, by ~3e-5 px at most here
    np.testing.assert_allclose(disp.numpy(), disp_ref, atol=1e-4)
    np.testing.assert_allclose(w_ic.numpy(), w_ic_ref, atol=1e-4)
    with pytest.raises(Exception, match=f"B,3,{H},{W}"):
        module(left[..., :-2], right[..., :-2])


def test_metadata_and_runner(exported, pairs, reference):
    left, right = pairs
    for fmt, path in exported.items():
        meta = read_metadata(path)
        assert (meta["format"], meta["model"], meta["iters"], meta["size"]) == (fmt, "raft_stereo_tiny", ITERS, [H, W])
        runner = ExportedModel(path, threads=1)
        got = runner(left, right)
        assert list(got) == ["disp", "w_ic"]
        assert np.abs(got["disp"] - reference[0]).max() < 1e-3
        with pytest.raises(InputError, match=f"B,3,{H},{W}"):
            runner(left[..., :-2], right[..., :-2])


# narrow widths keep it quick; each preset keeps its structure (GRU levels, slow-fast, shared
# backbone, norms, resolution; CREStereo's cascade and attention), which the traced graph depends on
NARROW = {RAFTStereo: dict(hidden_dims=(16, 16, 16), encoder_widths=(8, 8, 16, 16), feature_dim=16),
          CREStereo: dict(feature_dim=32, encoder_widths=(8, 8, 16), nhead=2, motion_dims=(16, 16, 8, 8, 16),
                          head_dim=16)}


def _narrow(name):
    with torch.device("meta"):
        cls = type(create_model(name))
    torch.manual_seed(0)
    return create_model(name, **NARROW.get(cls, {})).eval()


def _distinct_presets() -> list[str]:
    """Registered names whose narrowed architecture differs (crestereo and crestereo_tiny narrow alike)."""
    seen, names = set(), []
    for name in list_models():
        with torch.device("meta"):
            model = _narrow(name)
        key = (type(model).__name__, json.dumps({k: v for k, v in model.config.items() if "iters" not in k}))
        if name != "raft_stereo_tiny" and key not in seen:
            seen.add(key)
            names.append(name)
    return names


@pytest.mark.parametrize("name", _distinct_presets())
def test_every_registered_family_exports(name, tmp_path):
    """Random weights of each other registered architecture, batch 2, 2 iterations, with w_ic."""
    model = _narrow(name)
    graph = InferenceGraph(model, 64, 96, iters=2, confidence=True)
    export_graph(graph, tmp_path / "m.onnx", "onnx")
    left, right = graph.example_inputs(batch=2, seed=3)
    with torch.no_grad():
        ref = model(left, right, iters=2).disp.numpy()
    t = teacher_pass(model, left, right, FilterConfig(scales=(1.0,), filter="ipcf", iters=2))
    got = ExportedModel(tmp_path / "m.onnx", threads=1)(left, right)
    assert list(got) == ["disp", "w_ic"]
    assert np.abs(got["disp"] - ref).max() < 1e-3 * max(1.0, np.abs(ref).max())
    assert np.abs(got["w_ic"] - t.w_ic.numpy()).max() < 1e-3  # cascades: the finest level's iterations
    assert not model.training  # the exporter's mode switching does not leak into the model


def test_int8_quantisation_is_smaller_and_close(tiny, pairs, reference, exported, tmp_path):
    import onnx

    left, right = pairs
    graph = InferenceGraph(tiny, H, W, iters=ITERS)
    export_graph(graph, tmp_path / "q.onnx", "onnx", quantize="int8")
    ops = {n.op_type for n in onnx.load(str(tmp_path / "q.onnx")).graph.node}
    assert {"DynamicQuantizeLinear", "ConvInteger"} <= ops
    assert (tmp_path / "q.onnx").stat().st_size < 0.5 * exported["onnx"].stat().st_size
    diff = np.abs(ExportedModel(tmp_path / "q.onnx", threads=1)(left, right)["disp"] - reference[0])
    assert 0 < diff.mean() < 0.5  # px: quantised (not the float graph), and close to it on average


def test_missing_extra_says_what_to_install(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime -> ImportError
    rc = main(["export", "-c", "raft_stereo_tiny-synth", "--format", "onnx", "--size", "64x64",
               "--out", str(tmp_path / "m.onnx")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1
    assert "onnxruntime" in err and "pip install 'cststereo[export]'" in err
    assert not (tmp_path / "m.onnx").exists()


@pytest.mark.parametrize("argv, message", [
    (["--format", "torchscript", "--size", "64x64", "--quantize", "int8"], "is for --format onnx"),
    (["--format", "onnx", "--size", "64"], "expected HxW"),
    (["--format", "onnx", "--size", "16x64"], "too small"),
    (["--format", "torchscript", "--size", "64x64", "--iters", "1", "--confidence"], "--iters >= 2"),
])
def test_bad_options_are_one_line_errors(argv, message, tmp_path, capsys):
    rc = main(["export", "-c", "raft_stereo_tiny-synth", *argv, "--out", str(tmp_path / "m")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and message in err and len(err.splitlines()) == 1


def test_no_verify_skips_the_check(tmp_path, capsys):
    out = tmp_path / "m.pt"
    assert main(["export", "-c", "raft_stereo_tiny-synth", "--format", "torchscript", "--size", "64x64",
                 "--iters", "2", "--no-verify", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert out.is_file() and "wrote" in text and "verified" not in text
    assert read_metadata(out)["size"] == [64, 64]


def test_graph_refuses_a_non_stereo_model():
    with pytest.raises(ConfigError, match="StereoModel"):
        InferenceGraph(torch.nn.Conv2d(3, 1, 1), 64, 64)


def test_help_has_examples(capsys):
    with pytest.raises(SystemExit):
        main(["export", "--help"])
    text = capsys.readouterr().out
    assert "Examples:" in text and "--format onnx" in text and "--format torchscript" in text
    assert "cststereo[export]" in text
