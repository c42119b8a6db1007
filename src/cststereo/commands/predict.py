"""``cststereo predict``: disparity (and confidence) for a pair or for folders of pairs."""
from __future__ import annotations

HELP = "predict disparity for a stereo pair or folders/globs of pairs (PFM + colour PNG)"
DESCRIPTION = """\
Predict the left view's disparity for rectified stereo pairs. For each pair writes
<name>.pfm (float disparity in pixels), <name>.png (colourised, fixed range, colour bar range
printed) and with --kitti <name>_kitti.png (uint16, d*256). With --confidence also the
consistency maps w_rc (multi-resolution), w_ic (iterations) and w_soft = w_rc * w_ic.

--left/--right take a file each, a folder each or quoted globs; pairs are matched by name: the
same file stem, or stems that differ only in _L/_R, left/right, im0/im1 or view1/view5.

Examples:
  cststereo predict -c raft_stereo_tiny-synth --left im0.png --right im1.png --out pred
  cststereo predict -c run/last.safetensors --left 'data/left/*.png' --right 'data/right/*.png' --out pred --kitti
"""


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff")


def add_arguments(p) -> None:
    from cststereo.commands._common import add_model_args, add_runtime_args

    add_model_args(p)
    p.add_argument("--left", required=True, help="left image, folder or glob")
    p.add_argument("--right", required=True, help="right image, folder or glob")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--kitti", action="store_true", help="also write KITTI 16-bit PNG disparities")
    p.add_argument("--vmax", type=float, default=None, help="upper end of the colour range (default: 99th percentile)")
    p.add_argument("--confidence", action="store_true",
                   help="also write the w_rc, w_ic and w_soft confidence maps (PFM + PNG)")
    p.add_argument("--scales", default="1.5,1,0.75", help="teacher scales for --confidence (default 1.5,1,0.75)")
    add_runtime_args(p)


def _pairs(left: str, right: str) -> list[tuple[str, str]]:
    """Left/right files, folders or globs -> list of (left, right) paths, paired by name (the
    same stem, or stems that differ only in _L/_R, left/right, im0/im1, view1/view5). One file
    given on each side is paired as given (with a note when the names do not correspond)."""
    import sys
    from pathlib import Path

    from cststereo.commands._common import list_files
    from cststereo.data.datasets import PAIR_NAMING, match_pairs, unmatched_left
    from cststereo.errors import InputError

    lefts, rights = list_files(left, IMAGE_SUFFIXES), list_files(right, IMAGE_SUFFIXES)
    if not lefts:
        raise InputError(f"no left images found for {left!r}")
    if not rights:
        raise InputError(f"no right images found for {right!r}")
    matched = match_pairs(lefts, rights)
    if matched is None and len(lefts) == 1 and len(rights) == 1 and Path(left).is_file() and Path(right).is_file():
        print(f"cststereo: note: pairing {lefts[0]} with {rights[0]} as given; their names do not "
              f"correspond ({PAIR_NAMING})", file=sys.stderr)
        return [(str(lefts[0]), str(rights[0]))]
    if matched is None:
        q = unmatched_left(lefts, rights)
        raise InputError(f"no right image for left image {q} among the {len(rights)} of {right!r}; "
                         f"left and right images are paired by {PAIR_NAMING}")
    return [(str(lq), str(rq)) for _, lq, rq in matched]


def run(args) -> int:
    import time
    from pathlib import Path

    import numpy as np
    import torch
    from tqdm.auto import tqdm

    from cststereo import io
    from cststereo.commands._common import load_model, setup_runtime
    from cststereo.engine.evaluate import predict
    from cststereo.errors import check_same_size

    setup_runtime(args)
    pairs = _pairs(args.left, args.right)
    model = load_model(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    device = torch.device(args.device)
    scales = tuple(float(s) for s in args.scales.split(","))
    times = []
    for lpath, rpath in tqdm(pairs, desc="predict", disable=args.no_progress or len(pairs) == 1):
        left = torch.from_numpy(io.read_image(lpath, dtype="float32")).permute(2, 0, 1)[None]
        right = torch.from_numpy(io.read_image(rpath, dtype="float32")).permute(2, 0, 1)[None]
        check_same_size(f"left image {lpath}", left, f"right image {rpath}", right)
        left, right = left.to(device), right.to(device)
        t0 = time.perf_counter()
        disp = predict(model, left, right, iters=args.iters).disp[0, 0].float().cpu().numpy()
        times.append(time.perf_counter() - t0)
        name = Path(lpath).stem
        io.write_pfm(out / f"{name}.pfm", disp)
        vmin, vmax = io.write_disparity_png(out / f"{name}.png", disp, vmin=0.0, vmax=args.vmax)
        if args.kitti:
            io.write_kitti_disparity(out / f"{name}_kitti.png", disp)
        if args.confidence:
            _write_confidence(model, left, right, out, name, scales, args.iters)
        print(f"{lpath}: {disp.shape[1]}x{disp.shape[0]}, disparity {np.min(disp):.2f}..{np.max(disp):.2f} px "
              f"(colour range {vmin:.1f}..{vmax:.1f}), {times[-1]:.2f} s")
    if len(times) > 1:
        print(f"{len(times)} pairs, mean {sum(times) / len(times):.2f} s per pair")
    return 0


def _write_confidence(model, left, right, out, name, scales, iters) -> None:
    import numpy as np

    from cststereo import io
    from cststereo.selftrain.teacher import FilterConfig, teacher_pass

    t = teacher_pass(model, left, right, FilterConfig(scales=scales, iters=iters))
    for key in ("w_rc", "w_ic", "w_soft"):
        arr = getattr(t, key)[0, 0].float().cpu().numpy()
        io.write_pfm(out / f"{name}_{key}.pfm", arr)
        io.write_image(out / f"{name}_{key}.png", (np.clip(arr, 0, 1) * 255).astype("uint8"))
