"""Export a stereo model's fixed-iteration inference graph to ONNX or TorchScript, and run it.

The graph (:class:`InferenceGraph`) is generic over :class:`~cststereo.models.base.StereoModel`:
it pads the pair to the model's ``divisor`` (centred, replicate, as ``StereoModel.forward``),
calls the subclass hook ``forward_padded`` for a fixed number of iterations and crops back, so
any registered family that implements the hook exports the same way. Its contract:

* inputs ``left``, ``right``: float32 B,3,H,W, RGB in 0..255 (the Python API's convention), at
  the FIXED H x W given at export time; the batch axis B is dynamic;
* outputs ``disp`` B,1,H,W (positive disparity in input pixels, not clamped: a negative value is a
  network error, as in the Python API) and, with ``confidence``, ``w_ic`` B,1,H,W in [0, 1]: the
  IPCF weight of the same pass (its iterations; no extra network evaluation), exactly the
  ``w_ic`` of ``cststereo predict --confidence`` (:func:`cststereo.selftrain.teacher.teacher_pass`
  with the default :class:`~cststereo.selftrain.teacher.FilterConfig`).

H and W are fixed because the padding, the correlation widths and the GRU grids are traced as
constants: onnxruntime rejects another size ("Got invalid dimensions"), the TorchScript module
raises. Export once per input size (or resize the pair to the exported size).

ONNX needs the optional packages ``onnx`` and ``onnxruntime`` (``pip install 'cststereo[export]'``);
TorchScript needs only torch.
"""
from __future__ import annotations

import contextlib
import importlib
import json
import logging
import time
import warnings
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from cststereo.errors import ConfigError, InputError
from cststereo.models.base import StereoModel, centred_padding, pad_images, unpad

FORMATS = ("onnx", "torchscript")
INPUT_NAMES = ("left", "right")
OUTPUT_NAMES = ("disp", "w_ic")
QUANTIZE = ("none", "int8")
METADATA_KEY = "cststereo"
ONNX_OPSET = 17
EXTRA_HINT = "pip install 'cststereo[export]' (or: pip install onnx onnxruntime)"


# ---------------------------------------------------------------------- optional packages
def require(*modules: str, what: str = "ONNX export") -> None:
    """Raise a one-line ConfigError naming what to install when a module of the extra is missing."""
    missing = []
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError:
            missing.append(name)
    if missing:
        raise ConfigError(f"{what} needs the optional package(s) {', '.join(missing)}, which are not "
                          f"installed; install them with: {EXTRA_HINT}")


# ---------------------------------------------------------------------- the graph
def parse_size(text: str) -> tuple[int, int]:
    """'HxW' (height x width, e.g. 384x512) -> (H, W); ConfigError otherwise."""
    parts = str(text).lower().replace(" ", "").split("x")
    try:
        h, w = (int(p) for p in parts)
    except ValueError:
        raise ConfigError(f"--size {text!r}: expected HxW (height x width), e.g. 384x512") from None
    if h < 1 or w < 1:
        raise ConfigError(f"--size {text!r}: height and width must be >= 1")
    return h, w


class InferenceGraph(nn.Module):
    """``(left, right) -> (disp,)`` or ``(disp, w_ic)`` for one input size and iteration count.

    model: a :class:`StereoModel` (put in eval mode). height, width: the input size (any size
    >= the model's ``min_size``; the padding to ``divisor`` happens inside). iters: update
    iterations (default the model's ``eval_iters``; >= 2 with ``confidence``).
    """

    def __init__(self, model: StereoModel, height: int, width: int, iters: int | None = None,
                 confidence: bool = False):
        super().__init__()
        if not isinstance(model, StereoModel):
            raise ConfigError(f"export needs a cststereo StereoModel, got {type(model).__name__}")
        iters = int(model.eval_iters if iters is None else iters)
        if iters < 1:
            raise ConfigError(f"--iters must be >= 1, got {iters}")
        if confidence and iters < 2:
            raise ConfigError(f"--confidence (w_ic, the spread of the last iterations) needs --iters >= 2, got {iters}")
        label = model.name or type(model).__name__
        if height < model.min_size or width < model.min_size:
            raise ConfigError(f"--size {height}x{width} is too small for {label}: the minimum is "
                              f"{model.min_size}x{model.min_size} pixels")
        self.model = model.eval()
        self.height, self.width, self.iters, self.confidence = int(height), int(width), iters, bool(confidence)
        self.pad = centred_padding(self.height, self.width, model.divisor)
        if confidence:
            from cststereo.selftrain.teacher import FilterConfig

            self.filter_config = FilterConfig(scales=(1.0,), filter="ipcf", iters=iters)
        self.eval()

    def train(self, mode: bool = True) -> "InferenceGraph":
        """Always eval mode: an exporter that restores the 'previous' mode cannot flip it (nor the model's)."""
        return super().train(False)

    @property
    def output_names(self) -> tuple[str, ...]:
        return OUTPUT_NAMES if self.confidence else OUTPUT_NAMES[:1]

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, ...]:
        disp_iters, aux = self.model.forward_padded(pad_images(left, self.pad), pad_images(right, self.pad),
                                                    iters=self.iters, disp_init=None)
        disp = unpad(disp_iters[-1], self.pad).float()
        if not self.confidence:
            return (disp,)
        # a cascaded model's IPCF reads its finest level only (aux["finest_start"], as teacher_pass)
        finest = [unpad(d, self.pad).float() for d in disp_iters[int(aux.get("finest_start", 0)):]]
        return disp, self._w_ic(finest, disp)

    def _w_ic(self, iters: list[torch.Tensor], disp: torch.Tensor) -> torch.Tensor:
        """w_ic as ``teacher_pass`` computes it from the scale-1 pass (same functions, same config)."""
        from cststereo.selftrain import filters
        from cststereo.selftrain.teacher import normalised_stats

        cfg = self.filter_config
        w_ic, delta = filters.ipcf(iters, eps=cfg.eps_ic, tau=cfg.tau_ic)
        if cfg.norm != "px":
            _, x_ic = normalised_stats(None, delta, disp, cfg)
            w_ic = filters.soft_weight(x_ic, cfg.eps_ic, cfg.tau_ic)
        return w_ic

    def example_inputs(self, batch: int = 1, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
        """A textured pair at the graph's size (the right view the left one shifted by 4 px)."""
        gen = torch.Generator().manual_seed(seed)
        left = torch.rand(batch, 3, self.height, self.width + 4, generator=gen) * 255.0
        left = torch.nn.functional.avg_pool2d(left, 3, stride=1, padding=1)  # some local structure
        return left[..., 4:].contiguous(), left[..., :-4].contiguous()

    def metadata(self) -> dict[str, Any]:
        from cststereo import __version__

        m = self.model
        return {"model": m.name or type(m).__name__, "config": getattr(m, "config", {}), "iters": self.iters,
                "size": [self.height, self.width], "pad": list(self.pad), "inputs": list(INPUT_NAMES),
                "outputs": list(self.output_names), "input_range": "float32 RGB 0..255, B,3,H,W",
                "disp": "positive disparity in input pixels, B,1,H,W", "cststereo": __version__,
                "torch": torch.__version__}


# ---------------------------------------------------------------------- writing
@contextlib.contextmanager
def _quiet():
    """Silence the tracers' and torch.jit's warnings (shapes are constants here by design)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def export_graph(graph: InferenceGraph, path: str | Path, fmt: str, *, quantize: str = "none",
                 opset: int = ONNX_OPSET, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write ``graph`` as ``fmt`` (onnx / torchscript) to ``path``; returns the metadata written
    (``extra``: more entries, e.g. the checkpoint's ``predict_scale``).

    ``quantize="int8"`` (onnx only): onnxruntime's dynamic int8 quantisation of the weights of
    every Conv and MatMul (activations quantised per batch at run time), written to ``path``.
    """
    if fmt not in FORMATS:
        raise ConfigError(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")
    if quantize not in QUANTIZE:
        raise ConfigError(f"--quantize {quantize!r}: choose one of {', '.join(QUANTIZE)}")
    if quantize != "none" and fmt != "onnx":
        raise ConfigError("--quantize int8 is for --format onnx (onnxruntime's dynamic quantisation)")
    if fmt == "onnx":
        require("onnx", "onnxruntime")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {**graph.metadata(), "format": fmt, "quantize": quantize, **(extra or {})}
    example = graph.example_inputs()
    with _quiet(), torch.no_grad():
        if fmt == "torchscript":
            _write_torchscript(graph, path, example, meta)
        else:
            _write_onnx(graph, path, example, meta, opset, quantize)
    return meta


class _SizeGuard(nn.Module):
    """Scripted shell of the traced graph: refuses inputs of another size or layout in one line."""

    def __init__(self, traced: nn.Module, height: int, width: int):
        super().__init__()
        self.graph = traced
        self.height = height
        self.width = width

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> list[torch.Tensor]:
        if (left.dim() != 4 or left.shape[1] != 3 or left.shape[2] != self.height or left.shape[3] != self.width
                or right.shape != left.shape):
            raise ValueError("cststereo export: this graph takes left and right of shape B,3,"
                             + str(self.height) + "," + str(self.width) + " (float32 0..255); got "
                             + str(left.shape) + " and " + str(right.shape) + "; export again with --size HxW")
        return [t for t in self.graph(left.float(), right.float())]


def _write_torchscript(graph: InferenceGraph, path: Path, example, meta: dict) -> None:
    traced = torch.jit.trace(graph, example, check_trace=False)
    # frozen: the weights become constants (no autograd on the outputs, no parameters to train)
    scripted = torch.jit.freeze(torch.jit.script(_SizeGuard(traced, graph.height, graph.width).eval()))
    scripted.save(str(path), _extra_files={f"{METADATA_KEY}.json": json.dumps(meta)})


def _write_onnx(graph: InferenceGraph, path: Path, example, meta: dict, opset: int, quantize: str) -> None:
    import onnx

    names = graph.output_names
    axes = {n: {0: "batch"} for n in (*INPUT_NAMES, *names)}
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        torch.onnx.export(graph, example, str(tmp), input_names=list(INPUT_NAMES), output_names=list(names),
                          dynamic_axes=axes, opset_version=opset, dynamo=False, do_constant_folding=True)
        proto = onnx.load(str(tmp))
        if quantize == "int8":
            proto = _quantize_int8(proto, tmp)
        proto.doc_string = "cststereo stereo graph: " + json.dumps({k: meta[k] for k in ("model", "iters", "size")})
        entry = proto.metadata_props.add()
        entry.key, entry.value = METADATA_KEY, json.dumps(meta)
        onnx.checker.check_model(proto)
        onnx.save(proto, str(path))
    finally:
        for p in (tmp, tmp.with_suffix(".q.tmp")):
            if p.exists():
                p.unlink()


def _quantize_int8(proto, tmp: Path):
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    qpath = tmp.with_suffix(".q.tmp")
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)  # its advice to pre-process and its per-tensor notes
    try:
        quantize_dynamic(str(tmp), str(qpath), weight_type=QuantType.QUInt8)
    finally:
        root.setLevel(level)
    return onnx.load(str(qpath))


# ---------------------------------------------------------------------- reading and running
def read_metadata(path: str | Path) -> dict[str, Any]:
    """The metadata :func:`export_graph` stored in an exported file (either format)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(2, "no such file or directory", str(path))
    if _is_zip(path):  # a TorchScript archive: the extra file is <archive>/extra/cststereo.json
        import zipfile

        with zipfile.ZipFile(path) as zf:
            name = next((n for n in zf.namelist() if n.endswith(f"/extra/{METADATA_KEY}.json")), None)
            return json.loads(zf.read(name)) if name else {}
    require("onnx", what="reading an ONNX file")
    import onnx

    proto = onnx.load(str(path), load_external_data=False)
    for entry in proto.metadata_props:
        if entry.key == METADATA_KEY:
            return json.loads(entry.value)
    return {}


def _is_zip(path: Path) -> bool:
    with open(path, "rb") as fh:
        return fh.read(4) == b"PK\x03\x04"


class ExportedModel:
    """An exported file, run on CPU: ONNX through onnxruntime, TorchScript through torch.jit.

    ``__call__(left, right)`` takes float32 B,3,H,W arrays or tensors (0..255) and returns a dict
    ``{"disp": ndarray B,1,H,W, "w_ic": ...}`` by output name. ``threads`` sets onnxruntime's
    intra-op threads (torch's own setting otherwise).
    """

    def __init__(self, path: str | Path, threads: int | None = None):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(2, "no such file or directory", str(self.path))
        self.format = "torchscript" if _is_zip(self.path) else "onnx"
        self.meta = read_metadata(self.path)
        if self.format == "onnx":
            require("onnxruntime", what="running an ONNX file")
            import onnxruntime as ort

            opts = ort.SessionOptions()
            if threads:
                opts.intra_op_num_threads = int(threads)
                opts.inter_op_num_threads = 1
            self.session = ort.InferenceSession(str(self.path), opts, providers=["CPUExecutionProvider"])
            self.output_names = [o.name for o in self.session.get_outputs()]
        else:
            with _quiet():
                self.module = torch.jit.load(str(self.path), map_location="cpu")
            self.output_names = list(self.meta.get("outputs", OUTPUT_NAMES[:1]))

    @property
    def size(self) -> tuple[int, int] | None:
        s = self.meta.get("size")
        return (int(s[0]), int(s[1])) if s else None

    def __call__(self, left, right) -> dict[str, np.ndarray]:
        left, right = (np.ascontiguousarray(_numpy(x), dtype=np.float32) for x in (left, right))
        if self.size is not None and (left.ndim != 4 or tuple(left.shape[-2:]) != self.size
                                      or right.shape != left.shape):
            raise InputError(f"{self.path} takes left and right of shape B,3,{self.size[0]},{self.size[1]}; got "
                             f"{tuple(left.shape)} and {tuple(right.shape)} (export again with --size HxW)")
        if self.format == "onnx":
            outs = self.session.run(None, {"left": left, "right": right})
        else:
            with torch.no_grad():
                outs = [t.numpy() for t in self.module(torch.from_numpy(left), torch.from_numpy(right))]
        return dict(zip(self.output_names, outs))


def _numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def compare_with_model(graph: InferenceGraph, exported: ExportedModel, batch: int = 1,
                       seed: int = 1) -> dict[str, dict[str, float]]:
    """``{output: {"max": .., "mean": ..}}`` of |exported - PyTorch| on a textured example pair (px for disp)."""
    left, right = graph.example_inputs(batch=batch, seed=seed)
    with torch.no_grad():
        ref = dict(zip(graph.output_names, graph(left, right)))
    got = exported(left, right)
    diffs = {name: np.abs(got[name] - ref[name].numpy()) for name in graph.output_names}
    return {name: {"max": float(d.max()), "mean": float(d.mean())} for name, d in diffs.items()}


def time_call(fn, args: Sequence, reps: int) -> list[float]:
    """Wall-clock seconds of ``reps`` calls of ``fn(*args)`` (after one warm-up call)."""
    fn(*args)
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn(*args)
        out.append(time.perf_counter() - t0)
    return out
