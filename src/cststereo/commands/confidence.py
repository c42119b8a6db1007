"""``cststereo confidence``: how well each filter's weights rank the teacher's errors."""
from __future__ import annotations

HELP = "evaluate the confidence of each pseudo-label filter on a dataset with GT (sparsification, AUSE)"
DESCRIPTION = """\
For each labelled image: the teacher's prediction, its error against GT, and for each filter
(w_rc = MRPCF, w_ic = IPCF, w_soft = both, lrc = left-right consistency, dde = correlation
softmax peak, plus random and the oracle) the sparsification curve: the EPE (or bad-x rate)
of the pixels that remain when the least confident are removed first. Reports AUC, AUSE
(area between the filter's curve and the oracle's; lower is better) and the EPE of the 50 %
most confident pixels, per image then averaged. Writes confidence.json and a plot with --out.

Examples:
  cststereo confidence -c raft_stereo_tiny-synth --dataset motorcycle --data scale=0.5
  cststereo confidence -c runs/tiny/last.safetensors --dataset synthetic --data preset=target_weak --metric bad --threshold 2

Models with a max_disp (igev_stereo*, selective_igev*) also report on stderr the share of pixels
whose disparity, times the largest scale, reaches max_disp (the teacher's up-scaled pass cannot
see beyond it); their dde row uses the geometry volume's distribution over disparities.
"""


def add_arguments(p) -> None:
    from cststereo.commands._common import add_model_args, add_runtime_args

    add_model_args(p)
    p.add_argument("--dataset", required=True, help="registered dataset with ground truth")
    p.add_argument("--root", default=None, help="dataset root folder")
    p.add_argument("--data", action="append", default=[], metavar="KEY=VALUE", help="dataset option (repeatable)")
    p.add_argument("--scales", default="1.5,1,0.75", help="MRPCF scales (default 1.5,1,0.75)")
    p.add_argument("--metric", choices=["epe", "bad"], default="epe", help="curve metric (default epe)")
    p.add_argument("--threshold", type=float, default=None, help="bad-x threshold in px for --metric bad")
    p.add_argument("--nocc", action="store_true", help="score non-occluded pixels only (where known)")
    p.add_argument("--limit", type=int, default=None, help="use only the first N images")
    p.add_argument("--out", default=None, help="folder for confidence.json and sparsification.png")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    add_runtime_args(p)


def run(args) -> int:
    import json
    import sys
    from pathlib import Path

    from cststereo.commands._common import load_model, setup_runtime, write_json
    from cststereo.config import parse_overrides
    from cststereo.data.registry import build_dataset
    from cststereo.engine.confidence import evaluate_confidence, format_confidence_table
    from cststereo.errors import ConfigError
    from cststereo.selftrain.teacher import FilterConfig

    setup_runtime(args)
    if args.metric == "bad" and args.threshold is None:
        raise ConfigError("--metric bad needs --threshold (in px), e.g. --threshold 2")
    kwargs = parse_overrides(args.data)
    if args.root:
        kwargs["root"] = args.root
    dataset = build_dataset(args.dataset, **kwargs)
    model = load_model(args)
    scales = tuple(float(s) for s in args.scales.split(","))
    res = evaluate_confidence(model, dataset, cfg=FilterConfig(scales=scales, iters=args.iters),
                              metric=args.metric, threshold=args.threshold, use_nocc=args.nocc,
                              limit=args.limit, device=args.device, progress=not args.no_progress)
    if args.out:
        from cststereo.report.figures import sparsification_plot

        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        write_json(str(out / "confidence.json"), res)
        curves = {k: v for k, v in res["curves"].items() if k != "oracle"}
        sparsification_plot(curves, res["curves"]["oracle"], out / "sparsification.png",
                            ylabel=args.metric.upper() if args.metric == "epe" else f"bad-{args.threshold:g} fraction",
                            title=f"sparsification on {args.dataset}")
    if args.json:
        print(json.dumps(res["filters"], indent=2))
    else:
        print(f"{args.dataset}: {res['n_images']} images, metric {args.metric}")
        print(format_confidence_table(res["filters"]))
    if res.get("cap_exceed_frac") is not None:  # to stderr: --json keeps stdout pure JSON
        print(f"max_disp cap: {100 * res['cap_exceed_frac']:.2f} % of the pixels reach the model's max_disp at "
              "the largest teacher scale (raise max_disp or lower the scales if this is not ~0)", file=sys.stderr)
    return 0
