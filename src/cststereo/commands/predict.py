"""``cststereo predict``: disparity (and confidence) for a pair or for folders of pairs."""
from __future__ import annotations

HELP = "predict disparity for a stereo pair or folders/globs of pairs (PFM + colour PNG; depth and PLY with --calib)"
DESCRIPTION = """\
Predict the left view's disparity for rectified stereo pairs. For each pair writes
<name>.pfm (float disparity in pixels), <name>.png (colourised, with a colour bar giving the
range in px) and with --kitti <name>_kitti.png (uint16, d*256). With --confidence also the
consistency maps w_rc (multi-resolution), w_ic (iterations) and w_soft = w_rc * w_ic, as PFM
and as grey PNG with a bar (white = 1 = trusted, black = 0 = rejected).

The colour range is 0..--vmax; by default --vmax is the largest disparity predicted in the
run (over all its pairs, not per image), so the PNGs of one folder share their colours.
Negative disparities (a match to the right of the left pixel, impossible for a rectified pair:
a network error) are written as 0 in the PFM, PNG and KITTI outputs; the line printed for each
pair says how many pixels were clamped. Sizes are printed as HxW (height x width).

--scale S runs the network on the pair resized by S; the outputs are at the input size with
disparities in input pixels. Without --scale a self-trained checkpoint's recorded prediction
scale is used (the largest scale it was self-trained at; a line says so), else 1. A warning gives the share of pixels whose disparity (at the
network's working scale) lies above the range the model was trained on, where known.

--fuse-sgbm (needs opencv-python-headless) keeps OpenCV SGBM's disparity wherever its left-right
check passes and the network's elsewhere: on real scenes SGBM is the more accurate where it
matches and the self-trained students are in its holes (docs/anchors.md).

-c sgbm runs OpenCV SGBM (3-way, block 5; needs opencv-python-headless) instead of a network and
writes the same outputs (PFM, PNG, --kitti, depth and --ply), so its disparity can be compared
with a network's on pairs without ground truth: SGBM searches up to --max-disp px (default a
quarter of the image width), its holes are filled from the background side, and --confidence
writes <name>_checked (1 where its left-right check passed, 0 where the value was filled).

--left/--right take a file each, a folder each or quoted globs; pairs are matched by name: the
same file stem, or stems that differ only in _L/_R, left/right, im0/im1 or view1/view5.
A pair that cannot be read (damaged file, sizes that differ) is an error and the outputs of
the run are removed again; --skip-bad instead names it on stderr, counts it and goes on.
Large pairs (Middlebury F, about 2000x2900): --corr alt keeps the peak memory within 8 GB on
a CPU (see the README's high-resolution table).

Depth: --calib FILE (Middlebury/ETH3D calib.txt, KITTI calib_cam_to_cam.txt or a P2:/P3: file;
a folder: <name>.txt per pair, KITTI 000000_10.png -> 000000.txt) or --focal F (px) --baseline B
(metres) [--doffs D (px)] also writes <name>_depth.pfm (metres, +inf = unknown) and
<name>_depth_mm.png (uint16 millimetres, 0 = unknown) with depth = f * B / (d + doffs); unknown
where d <= 0 or, with --min-confidence C, where the CST confidence w_soft is below C. --ply writes
<name>.ply, a binary coloured point cloud in metres (left camera: x right, y down, z forward)
with the w_soft confidence as a vertex property (MeshLab, Open3D, CloudCompare). A calibration
for another image size (calib.txt width/height, KITTI S_rect_02) is rescaled to the image (fx,
cx, doffs by the width ratio, fy, cy by the height ratio; a note says so); --scale needs nothing:
the disparities come back in the input image's pixels.

Examples:
  cststereo predict -c raft_stereo_tiny-synth --left im0.png --right im1.png --out pred
  cststereo predict -c runs/cst/best_student.safetensors --left 'data/left/*.png' --right 'data/right/*.png' --out pred --kitti
  cststereo predict -c raft_stereo_tiny-synth --left my_pairs/left --right my_pairs/right --out pred_half --scale 0.5 --confidence
  cststereo predict -c raft_stereo_tiny-synth --left im0.png --right im1.png --out pred_depth --calib calib.txt --ply --min-confidence 0.5
  cststereo predict -c raft_stereo_tiny-synth --left im0.png --right im1.png --out pred_depth --focal 721.5 --baseline 0.54
  cststereo predict -c sgbm --left my_pairs/left --right my_pairs/right --out pred_sgbm --max-disp 128 --confidence
  cststereo predict -c raftstereo-middlebury.pth --model raft_stereo --left im0.png --right im1.png --out pred_f --corr alt
"""


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff")


def add_arguments(p) -> None:
    from cststereo.commands._common import add_model_args, add_runtime_args, add_scale_arg

    add_model_args(p)
    p.add_argument("--left", required=True, help="left image, folder or glob")
    p.add_argument("--right", required=True, help="right image, folder or glob")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--kitti", action="store_true", help="also write KITTI 16-bit PNG disparities")
    p.add_argument("--vmax", type=float, default=None,
                   help="upper end of the colour range in px (default: the largest disparity of the run, "
                        "shared by all its PNGs)")
    p.add_argument("--confidence", action="store_true",
                   help="also write the w_rc, w_ic and w_soft confidence maps (PFM + PNG); with -c sgbm the "
                        "map 'checked' (1 where SGBM's left-right check passed)")
    p.add_argument("--scales", default="1.5,1,0.75", help="teacher scales for --confidence (default 1.5,1,0.75)")
    p.add_argument("--corr", choices=("reg", "alt"), default=None,
                   help="RAFT-Stereo correlation backend (same weights, same results up to rounding): reg = "
                        "all-pairs volume (faster, memory grows with H*W*W), alt = on the fly (memory grows "
                        "with H*W; use it for large images, e.g. Middlebury F); default: the checkpoint's")
    p.add_argument("--skip-bad", action="store_true",
                   help="skip pairs that cannot be read (damaged file, different sizes, too small ...): each "
                        "is named on stderr and counted; without it the first bad pair is an error and "
                        "nothing is written")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the model (opt-in): the first pair of each new size pays the "
                        "compile (about 2 min for raft_stereo_tiny on a CPU, seconds once inductor's disk "
                        "cache holds it), later pairs run faster (measured 0.70x the eager time per pair, "
                        "docs/speed.md); for folders of many pairs of one size")
    p.add_argument("--fuse-sgbm", action="store_true",
                   help="replace the network's disparity by OpenCV SGBM's wherever SGBM's left-right check "
                        "passes (searched up to 1.25x the network's 99th percentile; no label read), "
                        "keeping the network's elsewhere: a hybrid, not the paper's (measured in "
                        "docs/anchors.md); needs opencv-python-headless; confidence maps stay the network's")
    p.add_argument("--max-disp", type=float, default=None, metavar="D",
                   help="with -c sgbm: SGBM's search range in px of the input images (default: a quarter of "
                        "each image's width)")
    add_scale_arg(p, "outputs are at the input size with disparities in input pixels (default: the "
                     "prediction scale a self-trained checkpoint records, said when used, else 1)")
    g = p.add_argument_group("depth and point clouds (see 'Depth' above)")
    g.add_argument("--calib", default=None, metavar="FILE",
                   help="calibration: Middlebury/ETH3D calib.txt, KITTI calib_cam_to_cam.txt or a P2:/P3: file, "
                        "or a folder holding one <name>.txt per pair; writes <name>_depth.pfm (m) and "
                        "<name>_depth_mm.png (uint16 mm)")
    g.add_argument("--focal", type=float, default=None, metavar="F", help="focal length in px (instead of --calib)")
    g.add_argument("--baseline", type=float, default=None, metavar="B", help="baseline in metres (with --focal)")
    g.add_argument("--doffs", type=float, default=None, metavar="D",
                   help="cx_right - cx_left in px (with --focal; default 0)")
    g.add_argument("--min-confidence", type=float, default=None, metavar="C",
                   help="depth unknown where the CST confidence w_soft (0..1) is below C")
    g.add_argument("--ply", action="store_true",
                   help="also write <name>.ply: binary coloured point cloud (m) with a 'confidence' (w_soft) "
                        "vertex property")
    add_runtime_args(p)


def _pairs(left: str, right: str) -> list[tuple[str, str]]:
    """Left/right files, folders or globs -> list of (left, right) paths, paired by name (the
    same stem, or stems that differ only in _L/_R, left/right, im0/im1, view1/view5). One file
    given on each side is paired as given (with a note when the names do not correspond); a right
    image that no left image pairs with is an error naming it (never silently left out)."""
    import sys
    from pathlib import Path

    from cststereo.commands._common import list_files
    from cststereo.data.datasets import PAIR_NAMING, match_pairs, unmatched_error, unmatched_left, unmatched_right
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
    extra = unmatched_right(matched, rights)
    if extra:
        raise InputError(unmatched_error(extra, repr(right)))
    return [(str(lq), str(rq)) for _, lq, rq in matched]


def run(args) -> int:
    import sys
    import time
    from pathlib import Path

    import numpy as np
    import torch
    from tqdm.auto import tqdm

    from cststereo import io
    from cststereo.commands._common import (beyond_range_warning, checkpoint_facts, default_scale, fmt_size,
                                            load_model, setup_runtime)
    from cststereo.resize import scaled_size
    from cststereo.errors import ConfigError, CSTStereoError, InputError

    setup_runtime(args)
    from cststereo.baselines import fuse_sgbm, require_opencv

    if args.fuse_sgbm:
        require_opencv("--fuse-sgbm")
    if args.vmax is not None and not args.vmax > 0:
        raise ConfigError(f"--vmax must be > 0 (px), got {args.vmax:g}")
    sgbm = args.checkpoint.lower() == "sgbm"
    if sgbm:
        _check_sgbm_args(args)
    elif args.max_disp is not None:
        raise ConfigError("--max-disp is SGBM's search range: it goes with -c sgbm")
    pairs = _pairs(args.left, args.right)
    calib_of = _calibration_source(args)
    model = None if sgbm else load_model(args)
    if args.corr is not None:
        set_corr(model, args.corr)
    if not (args.confidence or args.ply or args.min_confidence is not None) and hasattr(model, "keep_iters"):
        model.keep_iters = False  # nothing needs every iteration: upsample only the last one
    if args.compile:
        # one graph per size: the dynamic-shape path failed in inductor (torch 2.13, CPU; docs/speed.md)
        model = torch.compile(model, dynamic=False)
        print("cststereo predict: --compile: the first pair (and each new size) includes the compile time",
              file=sys.stderr)
    facts = {"predict_scale": None, "disp_range": None} if sgbm else checkpoint_facts(args.checkpoint)
    scale = default_scale(args, facts, "predict")
    rng = facts["disp_range"]
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a folder")
    created = not out.exists()
    device = torch.device(args.device)
    scales = tuple(float(s) for s in args.scales.split(","))
    times, names, skipped = [], [], []
    n_beyond = n_pixels = 0
    run_max = 0.0
    written: list[Path] = []
    try:
        for lpath, rpath in tqdm(pairs, desc="predict", disable=args.no_progress or len(pairs) == 1):
            try:
                left, right = _read_pair(lpath, rpath, device)
                t0 = time.perf_counter()
                if sgbm:
                    res = _sgbm(left, right, args.max_disp, scale)
                else:
                    res = _predict(model, left, right, args.iters, scale)
            except (CSTStereoError, OSError) as exc:
                if not args.skip_bad:
                    raise
                skipped.append(lpath)
                print(f"cststereo predict: skipped pair {lpath} / {rpath} ({len(skipped)} so far, --skip-bad): "
                      f"{exc}", file=sys.stderr)
                continue
            times.append(time.perf_counter() - t0)
            disp = res.disp[0, 0].float().cpu().numpy()
            fused = ""
            if args.fuse_sgbm:
                disp, took = fuse_sgbm(disp, left[0], right[0])  # range from this prediction
                fused = f", SGBM's disparity in {100 * took.mean():.0f} % (--fuse-sgbm)"
            if rng is not None:
                work = res.aux.get("disp_work", res.disp)
                n_beyond += int((work > rng[1]).sum())
                n_pixels += work.numel()
            lo, hi = float(np.nanmin(disp)), float(np.nanmax(disp))
            n_neg = int((disp < 0).sum())
            disp = np.where(disp < 0, np.float32(0), disp).astype(np.float32)  # the documented rule
            run_max = max(run_max, float(np.nanmax(disp)) if np.isfinite(disp).any() else 0.0)
            name = Path(lpath).stem
            names.append(name)
            out.mkdir(parents=True, exist_ok=True)
            written += [out / f"{name}.pfm", out / f"{name}.png"]
            io.write_pfm(out / f"{name}.pfm", disp)
            if args.kitti:
                written.append(out / f"{name}_kitti.png")
                io.write_kitti_disparity(written[-1], disp)
            conf = None
            if sgbm and (args.confidence or args.ply or args.min_confidence is not None):
                conf = {"checked": res.aux["checked"]}  # 1 where SGBM's left-right check passed
                if args.confidence:
                    written += [out / f"{name}_checked.{e}" for e in ("pfm", "png")]
                    _write_confidence(conf, out, name)
            elif args.confidence or args.ply or args.min_confidence is not None:
                conf = _confidence_maps(model, left, right, scales, args.iters, scale)
                if args.confidence:
                    written += [out / f"{name}_{k}.{e}" for k in conf for e in ("pfm", "png")]
                    _write_confidence(conf, out, name)
            H, W = disp.shape
            at = "" if scale == 1 else f", network at {fmt_size(*scaled_size(H, W, scale))} (--scale {scale:g})"
            neg = f" ({n_neg} negative pixels written as 0)" if n_neg else ""
            if sgbm:
                fused = f", SGBM searched up to {res.aux['max_disp']:.0f} px, {100 * res.aux['checked'].mean():.0f} % checked"
            print(f"{lpath}: {fmt_size(H, W)}{at}, disparity {lo:.2f}..{hi:.2f} px{neg}{fused}, {times[-1]:.2f} s")
            if calib_of is not None:
                written += [out / f"{name}_depth.pfm", out / f"{name}_depth_mm.png", out / f"{name}.ply"]
                _write_depth(args, calib_of(lpath, H, W), disp, conf, left, out, name)
        if not names:
            raise InputError(f"all {len(pairs)} pair(s) were skipped as bad (--skip-bad); nothing written")
        # the PNGs once every pair is predicted: one colour range for the whole run
        vmax = args.vmax if args.vmax is not None else (run_max if run_max > 0 else 1.0)
        for name in names:
            io.write_disparity_png(out / f"{name}.png", io.read_pfm(out / f"{name}.pfm"), vmin=0.0, vmax=vmax,
                                   colorbar=True, label="disparity [px]")
    except BaseException:
        _remove(written, out if created else None)
        raise
    how = "--vmax" if args.vmax is not None else "the largest disparity of this run; --vmax V fixes it"
    print(f"colour PNGs: disparity 0..{vmax:.1f} px ({how})")
    if len(times) > 1:
        print(f"{len(times)} pairs, mean {sum(times) / len(times):.2f} s per pair")
    if skipped:
        print(f"cststereo predict: skipped {len(skipped)} of {len(pairs)} pairs as bad (--skip-bad; reasons above)",
              file=sys.stderr)
    msg = beyond_range_warning(n_beyond, n_pixels, rng, scale, "predict")
    if msg:
        print(msg, file=sys.stderr)
    return 0


def _check_sgbm_args(args) -> None:
    """``-c sgbm``: OpenCV is there and no option meant for a network is given."""
    from cststereo.baselines import require_opencv
    from cststereo.errors import ConfigError

    require_opencv("-c sgbm")
    for flag, given in (("--fuse-sgbm", args.fuse_sgbm), ("--compile", args.compile), ("--corr", args.corr),
                        ("--model", args.model), ("--iters", args.iters)):
        if given:
            raise ConfigError(f"{flag} is for a network; -c sgbm runs OpenCV SGBM (its options: --max-disp, --scale)")
    if args.max_disp is not None and not args.max_disp > 0:
        raise ConfigError(f"--max-disp must be > 0 (px), got {args.max_disp:g}")


def _sgbm(left, right, max_disp: float | None, scale: float):
    """SGBM's disparity of one pair (1,3,H,W) as a network's output: ``disp`` 1,1,H,W and in ``aux``
    the H,W float32 map ``checked`` (1 where its left-right check passed) and ``max_disp`` (px,
    default a quarter of the width)."""
    import torch

    from cststereo.baselines import sgbm_predict
    from cststereo.types import StereoOutput

    rng = float(max_disp) if max_disp is not None else left.shape[-1] / 4.0
    disp, checked = sgbm_predict(left[0].cpu(), right[0].cpu(), rng, scale)
    d = torch.from_numpy(disp)[None, None]
    return StereoOutput(disp=d, disp_iters=[d], aux={"checked": checked.astype("float32"), "max_disp": rng})


def _read_pair(lpath: str, rpath: str, device):
    """Both images as 1,3,H,W float tensors on ``device``; a one-line error when they cannot pair."""
    import torch

    from cststereo import io
    from cststereo.errors import check_same_size

    left = torch.from_numpy(io.read_image(lpath, dtype="float32")).permute(2, 0, 1)[None]
    right = torch.from_numpy(io.read_image(rpath, dtype="float32")).permute(2, 0, 1)[None]
    check_same_size(f"left image {lpath}", left, f"right image {rpath}", right)
    return left.to(device), right.to(device)


def _predict(model, left, right, iters, scale):
    """:func:`cststereo.engine.evaluate.predict`; running out of memory is a one-line error with a remedy."""
    from cststereo.engine.evaluate import predict
    from cststereo.errors import InputError

    try:
        return predict(model, left, right, iters=iters, scale=scale)
    except (RuntimeError, MemoryError) as exc:
        text = str(exc)
        if not isinstance(exc, MemoryError) and "alloc" not in text.lower() and "out of memory" not in text.lower():
            raise
        H, W = left.shape[-2:]
        raise InputError(f"out of memory predicting a {H}x{W} (HxW) pair ({text.splitlines()[0] if text else exc!r}); "
                         "try --corr alt (memory grows with H*W, not H*W*W) or a smaller --scale") from None


def _remove(paths, folder) -> None:
    """Delete what a failed run wrote: ``paths`` and ``folder`` when it was created and is now empty."""
    for q in paths:
        q.unlink(missing_ok=True)
    if folder is not None and folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()


def set_corr(model, corr: str) -> None:
    """Switch ``model`` to correlation backend ``corr``; a one-line error for models without one."""
    from cststereo.errors import ConfigError

    if not hasattr(model, "corr_implementation"):
        raise ConfigError(f"--corr {corr}: model {getattr(model, 'name', '') or type(model).__name__!r} has no "
                          "correlation backend to choose")
    model.corr_implementation = corr


def _calibration_source(args):
    """None without depth options; else a function (left path, H, W) -> :class:`StereoCalib` for
    that image (a calibration for another image size is rescaled, with a note)."""
    from pathlib import Path

    from cststereo.commands._common import fmt_size
    from cststereo.errors import ConfigError
    from cststereo.geometry import StereoCalib, read_calib

    focal = args.focal is not None or args.baseline is not None or args.doffs is not None
    if args.calib is None and not focal:
        for flag, given in (("--ply", args.ply), ("--min-confidence", args.min_confidence is not None)):
            if given:
                raise ConfigError(f"{flag} needs a calibration: --calib FILE or --focal F --baseline B")
        return None
    if args.calib is not None and focal:
        raise ConfigError("give --calib FILE or --focal F --baseline B [--doffs D], not both")
    if focal and (args.focal is None or args.baseline is None):
        raise ConfigError("--focal F (px) and --baseline B (metres) go together")
    if focal and not (args.focal > 0 and args.baseline > 0):
        raise ConfigError(f"--focal and --baseline must be > 0, got {args.focal:g} px and {args.baseline:g} m")
    if args.min_confidence is not None and not 0.0 <= args.min_confidence <= 1.0:
        raise ConfigError(f"--min-confidence must be in 0..1 (w_soft), got {args.min_confidence:g}")
    noted: set[tuple] = set()
    one = None if focal or Path(args.calib).is_dir() else read_calib(args.calib)  # errors before the model runs

    def calib_of(lpath: str, height: int, width: int) -> StereoCalib:
        if focal:
            return StereoCalib.from_focal(args.focal, args.baseline, args.doffs or 0.0, width=width, height=height)
        path = Path(args.calib)
        if one is None:
            stem = Path(lpath).stem
            names = [f"{stem}.txt", f"{stem.rsplit('_', 1)[0]}.txt"]  # KITTI 000000_10.png -> 000000.txt
            path = next((path / n for n in names if (path / n).is_file()), path / names[0])
        cal, resized = (one or read_calib(path)).for_image(width, height)
        if resized and (path, height, width) not in noted:
            noted.add((path, height, width))
            print(f"cststereo predict: note: {path} is for another image size; scaled to {fmt_size(height, width)}: "
                  f"{cal.describe()}")
        return cal

    return calib_of


def _write_depth(args, cal, disp, conf, left, out, name) -> None:
    """<name>_depth.pfm (m, +inf unknown), <name>_depth_mm.png (uint16 mm, 0 unknown), <name>.ply."""
    import numpy as np

    from cststereo import io
    from cststereo.geometry import DEPTH_PNG_MAX_M, depth_from_disparity, point_cloud, write_depth_png, write_ply

    w_soft = None if conf is None else conf.get("w_soft", conf.get("checked"))
    depth, known = depth_from_disparity(disp, cal, w_soft, args.min_confidence)
    io.write_pfm(out / f"{name}_depth.pfm", depth)
    far = write_depth_png(out / f"{name}_depth_mm.png", depth, known)
    z = depth[known]
    rng = f"{np.percentile(z, 1):.2f}..{np.percentile(z, 99):.2f} m (1st..99th percentile)" if z.size else "none"
    why = "d <= 0" + ("" if args.min_confidence is None else f" or w_soft < {args.min_confidence:g}")
    line = f"  depth: {100 * known.mean():.1f} % known ({why} = unknown), {rng}"
    if far:
        line += f"; {far} pixels beyond {DEPTH_PNG_MAX_M} m are 0 in the mm PNG (kept in the PFM)"
    if args.ply:
        pts, idx = point_cloud(depth, cal, known)
        rgb = np.clip(np.round(left[0].permute(1, 2, 0).cpu().numpy()), 0, 255).astype(np.uint8).reshape(-1, 3)
        write_ply(out / f"{name}.ply", pts, rgb[idx], {"confidence": w_soft.reshape(-1)[idx].astype(np.float32)},
                  comments=("cststereo predict: metres, left camera frame (x right, y down, z forward)",
                            f"calibration: {cal.describe()}"))
        line += f"; {len(pts)} points in {name}.ply"
    print(line)


def _confidence_maps(model, left, right, scales, iters, scale: float = 1.0) -> dict:
    """w_rc, w_ic, w_soft (H,W float32 numpy) at the input size; with ``scale`` != 1 the teacher
    runs on the resized pair (as the disparity) and the weights are resized back."""
    import torch.nn.functional as F

    from cststereo.resize import resize_view, scaled_size
    from cststereo.selftrain.teacher import FilterConfig, teacher_pass

    H, W = left.shape[-2:]
    h, w = scaled_size(H, W, scale)
    if (h, w) != (H, W):
        left, right = resize_view(left, (h, w)), resize_view(right, (h, w))
    t = teacher_pass(model, left, right, FilterConfig(scales=scales, iters=iters))
    maps = {}
    for key in ("w_rc", "w_ic", "w_soft"):
        m = getattr(t, key).float()
        if (h, w) != (H, W):
            m = F.interpolate(m, size=(H, W), mode="bilinear", align_corners=False).clamp_(0.0, 1.0)
        maps[key] = m[0, 0].cpu().numpy()
    return maps


def _write_confidence(maps: dict, out, name) -> None:
    """The confidence maps as PFM + grey PNG with a bar."""
    from cststereo import io

    for key, arr in maps.items():
        io.write_pfm(out / f"{name}_{key}.pfm", arr)
        io.write_confidence_png(out / f"{name}_{key}.png", arr,
                                label=f"{key}: white 1 = trusted, black 0 = rejected")
