"""``cststereo export``: the fixed-iteration inference graph as ONNX or TorchScript."""
from __future__ import annotations

HELP = "export a model's inference graph (fixed size and iterations) as ONNX or TorchScript"
DESCRIPTION = """\
Export the inference graph of a checkpoint for one input size and a fixed number of update
iterations, for use without this package (onnxruntime, TensorRT, C++ libtorch, ...).

The graph's inputs are left and right, float32 B,3,H,W, RGB in 0..255 (the Python API's
convention), in that order; its first output is disp, B,1,H,W, POSITIVE disparity in input
pixels (not clamped). With --confidence a second output w_ic, B,1,H,W in [0, 1], the IPCF weight
of the same pass (no extra network evaluation; the w_ic of predict --confidence).

Size: H and W are fixed at --size HxW (any size >= the model's minimum; the padding to the
network's divisor, centred and replicated, is inside the graph and cropped off again); another
size is refused (onnxruntime: "invalid dimensions"; TorchScript: a one-line error), so export once
per size or resize the pair to it. The batch axis is dynamic. The ONNX file holds the model,
config, iterations and size as metadata (metadata_props "cststereo"); the TorchScript file as
extra file cststereo.json. A TorchScript module returns a list: [disp] or [disp, w_ic].

After writing, the file is run once on a textured test pair (onnxruntime on CPU, or torch.jit) and
the largest difference to PyTorch is printed (--no-verify skips it).

ONNX needs the optional packages onnx and onnxruntime: pip install 'cststereo[export]'.
--quantize int8 (ONNX only) applies onnxruntime's dynamic int8 quantisation to every Conv and
MatMul weight: a file about 3x smaller with a similar error (see README), but not faster on the
CPUs measured.

Examples:
  cststereo export -c raft_stereo_tiny-synth --format onnx --size 384x512 --out tiny.onnx
  cststereo export -c raft_stereo_tiny-synth --format torchscript --size 256x320 --iters 8 --confidence --out tiny.pt
  cststereo export -c raft_stereo_tiny-synth --format onnx --size 128x256 --quantize int8 --out tiny-int8.onnx
"""


def add_arguments(p) -> None:
    from cststereo.commands._common import add_model_args, add_runtime_args
    from cststereo.engine.export import FORMATS, QUANTIZE

    add_model_args(p)
    p.add_argument("--format", required=True, choices=FORMATS, help="onnx (needs the export extra) or torchscript")
    p.add_argument("--size", required=True, metavar="HxW",
                   help="input height x width the graph takes (fixed; e.g. 384x512)")
    p.add_argument("--out", required=True, help="output file (.onnx / .pt)")
    p.add_argument("--confidence", action="store_true", help="second output w_ic (IPCF weight of the same pass)")
    p.add_argument("--quantize", choices=QUANTIZE, default="none",
                   help="int8: onnxruntime dynamic quantisation of the weights (onnx only; default none)")
    p.add_argument("--no-verify", action="store_true", help="do not run the written file against PyTorch")
    add_runtime_args(p)


def run(args) -> int:
    import os
    import time

    from cststereo.commands._common import checkpoint_facts, load_model, setup_runtime
    from cststereo.engine.export import ExportedModel, InferenceGraph, compare_with_model, export_graph, parse_size
    from cststereo.errors import ConfigError

    setup_runtime(args)
    if args.device != "cpu":
        raise ConfigError("export traces on the CPU; leave out --device (the exported file runs anywhere)")
    height, width = parse_size(args.size)
    if args.format == "onnx":  # say what to install before loading anything
        from cststereo.engine.export import require

        require("onnx", "onnxruntime")
    model = load_model(args)
    graph = InferenceGraph(model, height, width, iters=args.iters, confidence=args.confidence)
    meant = checkpoint_facts(args.checkpoint)["predict_scale"]
    extra = {} if meant is None else {"predict_scale": meant[0], "predict_scale_source": meant[1]}
    t0 = time.perf_counter()
    meta = export_graph(graph, args.out, args.format, quantize=args.quantize, extra=extra)
    seconds = time.perf_counter() - t0
    quant = ", int8 dynamic quantisation" if args.quantize != "none" else ""
    print(f"wrote {args.out} ({os.path.getsize(args.out) / 2**20:.1f} MiB, {args.format}{quant}) in {seconds:.1f} s: "
          f"{meta['model']}, {graph.iters} iterations, inputs left/right B,3,{height},{width} "
          f"(H={height}, W={width} fixed, batch B dynamic), outputs {', '.join(graph.output_names)}")
    if meant is not None and meant[0] != 1:
        print(f"{args.checkpoint} is meant to predict at scale {meant[0]:g} ({meant[1]}; recorded as predict_scale "
              f"in the file's metadata): give the exported graph the pair resized by {meant[0]:g}, i.e. this "
              f"{height}x{width} (HxW) export serves pairs of about {height / meant[0]:.0f}x{width / meant[0]:.0f}, "
              f"and divide its disparity by {meant[0]:g}")
    if not args.no_verify:
        runner = "onnxruntime (CPU)" if args.format == "onnx" else "torch.jit"
        diff = compare_with_model(graph, ExportedModel(args.out, threads=args.threads))
        unit = {"disp": " px"}
        told = "; ".join(f"{k} {d['max']:.2g}{unit.get(k, '')} (mean {d['mean']:.2g})" for k, d in diff.items())
        print(f"verified with {runner} against PyTorch on a test pair: largest difference {told}")
    return 0
