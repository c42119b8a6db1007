"""``cststereo evaluate --submit`` / ``--check-submission``: benchmark submission folders."""
from __future__ import annotations


def _test_dataset(args, kwargs: dict, bench: str):
    """The benchmark's reader on its test split (unless --data split=... says otherwise), no labels."""
    from cststereo.data.registry import build_dataset
    from cststereo.engine.submission import SUBMISSIONS
    from cststereo.errors import ConfigError

    name, split = SUBMISSIONS[bench]
    if args.dataset is not None and args.dataset != name:
        raise ConfigError(f"--submit {bench} reads --dataset {name}, not {args.dataset}; leave --dataset out")
    if "scale" in kwargs:
        raise ConfigError("--submit: --data scale=S would write predictions at the reduced size; use --scale S "
                          "(the network runs resized, the disparities come back at the images' size)")
    if "root" not in kwargs:
        raise ConfigError(f"--submit {bench} needs --root (the {name} dataset folder holding its test split)")
    kwargs = {"split": split, **kwargs, "labels": False}
    return build_dataset(name, **kwargs), kwargs


def _print_check(rep, folder) -> int:
    status = "OK" if rep.ok else f"{len(rep.problems)} problem(s)"
    print(f"{folder}: {rep.benchmark} layout, {rep.pairs} pairs: {status}")
    for line in rep.problems[:20]:
        print(f"  problem: {line}")
    if len(rep.problems) > 20:
        print(f"  ... and {len(rep.problems) - 20} more")
    for line in rep.notes:
        print(f"  note: {line}")
    return 0 if rep.ok else 1


def run_submission(args, kwargs: dict) -> int:
    import sys

    from cststereo.commands._common import load_model
    from cststereo.engine.submission import (check_benchmark, check_method_name, check_submission, expected_pairs,
                                             write_submission)
    from cststereo.errors import ConfigError

    if args.submit is None:
        raise ConfigError("--check-submission DIR needs --submit BENCHMARK (kitti2015, kitti2012, middlebury, eth3d)")
    bench = check_benchmark(args.submit)
    if args.name is not None:
        check_method_name(args.name)
    if args.check_submission is not None:
        expected = None
        if "root" in kwargs:
            dataset, _ = _test_dataset(args, kwargs, bench)
            expected = expected_pairs(dataset, bench)
        rep = check_submission(args.check_submission, bench, name=args.name, expected=expected)
        return _print_check(rep, args.check_submission)
    if args.checkpoint is None or args.out is None:
        raise ConfigError("--submit needs --checkpoint/-c and --out DIR")
    dataset, used = _test_dataset(args, kwargs, bench)
    model = load_model(args)
    name = args.name or "CST"
    scale = 1.0 if args.scale is None else args.scale
    res = write_submission(model, dataset, bench, args.out, name=name, iters=args.iters, scale=scale,
                           device=args.device, progress=not args.no_progress, limit=args.limit)
    print(f"{bench}: {len(res['seconds'])} pairs of split {used['split']} written to {args.out} "
          f"(--scale {scale:g}), {res['seconds_per_image']:.3f} s per pair (network time, written to the time files)"
          if bench in ("middlebury", "eth3d") else
          f"{bench}: {len(res['seconds'])} pairs of split {used['split']} written to {args.out}/disp_0 "
          f"(--scale {scale:g}), {res['seconds_per_image']:.3f} s per pair (network time; KITTI asks for it on upload)")
    expected = expected_pairs(dataset, bench)
    if args.limit is not None:
        expected = {k: v for k, v in list(expected.items())[:args.limit]}
    rep = check_submission(args.out, bench, name=name, expected=expected)
    rc = _print_check(rep, args.out)
    if rc:
        print(f"cststereo evaluate: the folder {args.out} fails the {bench} check (it held other files?)",
              file=sys.stderr)
    return rc
