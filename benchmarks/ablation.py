"""The paper's Tables 1-3 on a synthetic domain shift with exact ground truth, 3 seeds per row.

One command per table; each merges its rows into ``--out`` (JSON ``{"rows", "verdicts",
"search"}``) and prints the table. The rows are config switches of ``cststereo selftrain``:

  Table 1  no filter / hard / soft (filters.mode), and the start without self-training
  Table 2  MRPCF only / IPCF only / both / LRC / DDE (filters.filter, soft weights)
  Table 3  EMA interval K = 10 / 100 / 1000 / never (teacher.ema_every); a K larger than the run
           never updates the teacher and is the K = never row, so it is listed as not run
  recipe   CST's parts inside the recipe that beats SGBM (``cststereo adapt`` on a split of real
           scenes, its ground truth read only to score): the recipe (SGBM anchors, soft weights of a
           frozen teacher's labels elsewhere), no filter, hard, the EMA teacher (K = 20, 50), and
           the anchors alone (anchor.fill=none); the start and SGBM as reference rows
  search   the start's error on the source and on each candidate target, and the change that plain
           self-training (no filter) makes on each (which shift lets self-training act)

Every run self-trains the shipped ``FAMILY-synth`` (trained on ``source_wide`` + ``source``) on
``--n-train`` unlabelled pairs of the target preset and scores on ``--n-test`` held-out pairs of
it: the student the label-free check selects (the recommended output, ``epe`` / ``bad2``) and the
last one (``last``). Each seed also reports the final teacher's pseudo-labels on the unlabelled
pairs, weighted as the row weights them: their EPE where the weight > 0.5, the share of the weight
on labels more than 2 px wrong, the mean weight (how much of each image trains the student), and
the AUSE of the weights (ties broken at random).

Each ordering is judged on the selected and on the last student, on EPE and on bad-2. A pair of
rows counts as separated when every seed of one lies below every seed of the other
(with 3 seeds a row: p = 1/20 that chance orders them so). An ordering of the paper is
``reproduced`` when all its pairs are separated its way, ``contradicted`` when one is separated the
other way, else ``inside the noise``; such a pair reports the seeds per row that its difference
and spread would need (n > 8 s^2 / d^2).

    python benchmarks/ablation.py --table search --family raft_stereo_tiny
    python benchmarks/ablation.py --table 1 --family raft_stereo_tiny --setting target_weak
    python benchmarks/ablation.py --table 2 --family selective_igev_tiny --steps 150
    python benchmarks/ablation.py --table recipe --root ../shared/data/real --split test
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from _common import git_commit

DEFAULT_K = 100  # the project's default and the paper's best K: the row K of Tables 1 and 2
TABLES = {
    "1": [("none", {"filters.mode": "none"}), ("hard", {"filters.mode": "hard"}), ("soft", {})],
    "2": [("mrpcf", {"filters.filter": "mrpcf"}), ("ipcf", {"filters.filter": "ipcf"}), ("both", {}),
          ("lrc", {"filters.filter": "lrc"}),
          ("dde", {"filters.filter": "dde", "filters.dde_rule": "percentile"})],
    "3": [("K=10", {"teacher.ema_every": 10}), ("K=100", {"teacher.ema_every": 100}),
          ("K=1000", {"teacher.ema_every": 1000}), ("K=never", {"teacher.ema_every": "never"})],
}
# the paper's claims, as pairs (a, b) meaning "a has the lower error"
ORDERINGS = {
    "1": ("soft < hard < no filter", [("soft", "hard"), ("hard", "none")]),
    "2": ("both < one filter (MRPCF, IPCF) < LRC < DDE",
          [("both", "mrpcf"), ("both", "ipcf"), ("mrpcf", "lrc"), ("ipcf", "lrc"), ("lrc", "dde")]),
    "3": ("K = 100 best", [("K=100", "K=10"), ("K=100", "K=1000"), ("K=100", "K=never")]),
}
# CST's parts inside the recipe that beats SGBM (``cststereo adapt``, preset real-wide: SGBM anchors,
# soft weights of a frozen teacher's labels elsewhere), each row one change of it
RECIPE_ROWS = [("recipe", []), ("none", ["--set", "filters.mode=none"]), ("hard", ["--set", "filters.mode=hard"]),
               ("K=20", ["--set", "teacher.ema_every=20"]), ("K=50", ["--set", "teacher.ema_every=50"]),
               ("anchors alone", ["--set", "anchor.fill=none"])]
ORDERINGS["recipe"] = ("with anchors: soft (the recipe) < hard < no filter, and the teacher's labels help "
                       "(recipe < anchors alone)",
                       [("recipe", "hard"), ("hard", "none"), ("recipe", "anchors alone")])
METRICS = ("epe", "bad2")
OPTIONAL_ROWS = {"K=1000"}


def _size(text: str) -> tuple[int, int]:
    h, _, w = text.partition("x")
    try:
        return int(h), int(w)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW, e.g. 128x256; got {text!r}") from None


def _score(model, dataset) -> dict:
    from cststereo.engine.evaluate import evaluate

    t = evaluate(model, dataset, benchmark=None, progress=False)["tables"]["all"]
    return {k: float(t[k]) for k in METRICS}


def label_quality(teacher, dataset, fcfg, n: int, seed: int) -> dict:
    """The teacher's pseudo-labels on ``n`` labelled images, weighted by ``fcfg``: their EPE where
    the weight > 0.5, the share of the weight on labels > 2 px wrong, the mean weight (how much of
    the image trains the student), the AUSE of the weights."""
    from cststereo import metrics as M
    from cststereo.selftrain.teacher import teacher_pass

    rng = np.random.default_rng(seed)
    err_kept, n_kept, w_wrong, w_sum, n_valid, auses = 0.0, 0, 0.0, 0.0, 0, []
    for i in range(min(n, len(dataset))):
        s = dataset[i]
        t = teacher_pass(teacher, s.left[None], s.right[None], fcfg)
        gt, mask = s.disp[0].numpy(), s.valid[0].numpy() & np.isfinite(s.disp[0].numpy())
        err = M.abs_error(t.disp[0, 0].numpy(), np.where(mask, gt, 0.0))
        w = t.weight[0, 0].numpy().astype(np.float64)
        kept = mask & (w > 0.5)
        err_kept, n_kept = err_kept + float(err[kept].sum()), n_kept + int(kept.sum())
        w_wrong += float((w * (err > 2.0))[mask].sum())
        w_sum, n_valid = w_sum + float(w[mask].sum()), n_valid + int(mask.sum())
        jitter = w + rng.random(w.shape) * 1e-9  # ties (hard weights, w = 1) in random order
        auses.append(M.confidence_report(jitter, err, mask)["ause"])
    return {"label_epe_kept": err_kept / n_kept if n_kept else None,
            "wrong_weight_share": w_wrong / w_sum if w_sum else None,
            "mean_weight": w_sum / n_valid if n_valid else None,
            "weights_ause": float(np.mean(auses))}


class Runner:
    """Self-training runs of one family on one target, each config and seed run once."""

    def __init__(self, args):
        from cststereo.models import load_checkpoint, resolve_checkpoint

        self.args = args
        self.init = str(resolve_checkpoint(f"{args.family}-synth"))
        self.start = load_checkpoint(self.init)
        self.done: dict[tuple, dict] = {}

    def specs(self, preset: str):
        """The unlabelled (train) and the scored (test) pairs of a synthetic preset."""
        from cststereo.engine.batches import DatasetSpec

        a = self.args
        train = DatasetSpec("synthetic", {"preset": preset, "n": a.n_train, "size": list(a.size), "seed": 1000})
        test = DatasetSpec("synthetic", {"preset": preset, "n": a.n_test, "size": list(a.size), "seed": 5000})
        return train, test

    def run(self, preset: str, overrides: dict, seed: int) -> dict:
        from cststereo.config import to_dict
        from cststereo.engine.selftrain import SelfTrainConfig, selftrain
        from cststereo.engine.trainer import run_config_changes
        from cststereo.models import load_checkpoint, read_checkpoint_metadata

        a = self.args
        train, test = self.specs(preset)
        base = {"init": self.init, "datasets": (train,), "batch_size": a.batch, "crop": a.crop, "steps": a.steps,
                "lr": a.lr, "seed": seed, "save_every": max(1, a.steps // 4), "log_every": max(1, a.steps // 10),
                "teacher.ema_every": DEFAULT_K, "selection.images": min(8, a.n_train)}
        cfg = SelfTrainConfig.build(**{**base, **overrides})
        default = SelfTrainConfig.build(**base)
        # an override that leaves the config as it is (both, K=100) names no run: soft = both = K=100
        overrides = {k: v for k, v in overrides.items() if SelfTrainConfig.build(**{**base, k: v}) != default}
        key = (preset, tuple(sorted((k, str(v)) for k, v in overrides.items())), seed)
        if key in self.done:
            return self.done[key]
        name = "_".join(f"{k.split('.')[-1]}-{v}" for k, v in key[1]) or "soft"
        out = Path(a.work) / a.family / preset / f"{name}_s{seed}"
        saved = out / "ablation_result.json"
        config = json.loads(json.dumps(to_dict(cfg)))
        if saved.exists():  # the same run made by another table's command
            prior = json.loads(saved.read_text())
            # as a resume compares configs: a key added since the run was made counts as equal
            if not run_config_changes(prior["config"], config) and prior["label_images"] == a.label_images:
                self.done[key] = prior["result"]
                return prior["result"]
        t0 = time.time()
        paths = selftrain(cfg, out, progress=False, tensorboard=False)
        seconds = time.time() - t0
        test_ds = test.build()
        best = load_checkpoint(paths["best_student"])
        res = {"seed": seed, **_score(best, test_ds),
               "selected_step": int(read_checkpoint_metadata(paths["best_student"]).get("step", -1)),
               "last": _score(load_checkpoint(paths["student"]), test_ds), "seconds": round(seconds, 1)}
        res.update(label_quality(load_checkpoint(paths["teacher"]), train.build(), cfg.filters,
                                 a.label_images, seed))
        self.done[key] = res
        saved.write_text(json.dumps({"config": config, "label_images": a.label_images, "result": res}))
        print(f"  {a.family} {preset} {name} seed {seed}: EPE {res['epe']:.3f} bad-2 {res['bad2']:.2f} "
              f"(last {res['last']['epe']:.3f}) in {seconds:.0f} s", flush=True)
        return res


def separated(a: list[float], b: list[float]) -> int:
    """-1 when every value of ``a`` is below every value of ``b``, 1 the other way, else 0."""
    if max(a) < min(b):
        return -1
    if max(b) < min(a):
        return 1
    return 0


def seeds_to_separate(a: list[float], b: list[float]) -> int | None:
    """Seeds per row for the difference of the means to exceed 2 standard errors (n > 8 s^2 / d^2,
    s the pooled standard deviation), or None when the means are equal."""
    d = abs(statistics.mean(a) - statistics.mean(b))
    s2 = (statistics.variance(a) + statistics.variance(b)) / 2 if min(len(a), len(b)) > 1 else 0.0
    if d == 0:
        return None
    return max(len(a), int(np.floor(8 * s2 / d ** 2)) + 1)


def verdicts(rows: list[dict]) -> list[dict]:
    """Each paper ordering per (family, setting) and metric, from the rows present."""
    out = []
    groups = sorted({(r["family"], r["setting"]) for r in rows})
    for table, (claim, all_pairs) in ORDERINGS.items():
        for family, setting in groups:
            have = {r["row"]: r for r in rows if str(r["table"]) == table and r["family"] == family
                    and r["setting"] == setting}
            # K=1000 is not run when the run is shorter (it is then the K=never row): judged without it
            pairs = [p for p in all_pairs if not (OPTIONAL_ROWS & set(p) - set(have))]
            if not pairs or not all(p in have for pair in pairs for p in pair):
                continue
            for metric in METRICS + tuple(f"last {m}" for m in METRICS):
                student, _, key = metric.rpartition(" ")
                if student and not all("last" in s for p in pairs for x in p for s in have[x]["seeds"]):
                    continue  # the recipe's rows report the selected student only
                vals = {k: [s["last"][key] if student else s[key] for s in have[k]["seeds"]]
                        for k in {x for pair in pairs for x in pair}}
                details, signs = [], []
                for lo, hi in pairs:
                    sign = separated(vals[lo], vals[hi])
                    signs.append(sign)
                    details.append({"pair": f"{lo} < {hi}", "means": [round(statistics.mean(vals[lo]), 4),
                                                                     round(statistics.mean(vals[hi]), 4)],
                                    "separated": {-1: "as claimed", 1: "the other way", 0: "no"}[sign],
                                    **({"seeds_to_separate": seeds_to_separate(vals[lo], vals[hi])}
                                       if sign == 0 else {})})
                verdict = ("contradicted" if 1 in signs else "reproduced" if all(s == -1 for s in signs)
                           else "inside the noise")
                out.append({"table": int(table) if table.isdigit() else table, "family": family,
                            "setting": setting, "metric": metric, "ordering": claim, "verdict": verdict,
                            "pairs": details,
                            **({"not_judged": [f"{a} < {b}" for a, b in all_pairs if (a, b) not in pairs]}
                               if len(pairs) < len(all_pairs) else {})})
    return out


def _cell(vals: list[float]) -> str:
    if len(vals) == 1:
        return f"{vals[0]:.3f}"
    return f"{statistics.mean(vals):.3f} ± {statistics.stdev(vals):.3f}"


def render(rows: list[dict], table: str) -> str:
    lines = ["| family | setting | row | seeds | EPE | bad-2 % | kept steps | last EPE | last bad-2 % | "
             "label EPE (w > 0.5) | weight on > 2 px labels | mean weight | AUSE of weights |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if str(r["table"]) != table:
            continue
        s = r["seeds"]

        def col(key, sub=None):
            vals = [(x[sub][key] if sub in x else None) if sub else x.get(key) for x in s]
            return "-" if any(v is None for v in vals) else _cell(vals)

        kept = ", ".join(str(x["selected_step"]) for x in s) if all("selected_step" in x for x in s) else "-"
        lines.append(f"| {r['family']} | {r['setting']} | {r['row']} | {len(s)} | {col('epe')} | {col('bad2')} | "
                     f"{kept} | {col('epe', 'last')} | {col('bad2', 'last')} | {col('label_epe_kept')} | "
                     f"{col('wrong_weight_share')} | {col('mean_weight')} | {col('weights_ause')} |")
    return "\n".join(lines)


def _n(n: int | None) -> str:
    return "any: equal means" if n is None else "> 1000" if n > 1000 else str(n)


def report(data: dict) -> str:
    """Every table of an ablations JSON, the search and the verdicts, as markdown."""
    out = []
    if data.get("search"):
        out += ["## The search", "", "| family | target | start EPE on the source | start EPE / bad-2 on the target | "
                "no filter: change of the selected / last student's EPE (beyond the seeds' spread) |",
                "|---|---|---|---|---|"]
        for x in data["search"]:
            b = x["beyond_seed_spread"]
            chg = " / ".join(f"{x['change'][k]:+.3f}{' (yes)' if b.get(k) else ''}" for k in ("epe", "last epe")
                             if k in x["change"])
            out.append(f"| {x['family']} | {x['target']} | {x['source']['epe']:.3f} | {x['start']['epe']:.3f} / "
                       f"{x['start']['bad2']:.2f} | {chg} |")
        out.append("")
    for table in sorted({str(r["table"]) for r in data["rows"]}):
        out += [f"## Table {table}", "", render(data["rows"], table), ""]
    out += ["## Verdicts", "", "| table | family | setting | student, metric | the paper's ordering | verdict | "
            "pairs (means; seeds per row to separate those inside the noise) |", "|---|---|---|---|---|---|---|"]
    for v in verdicts(data["rows"]):  # as this version judges them
        pairs = "; ".join(f"{p['pair']}: {p['means'][0]:.3f} vs {p['means'][1]:.3f}"
                          + (f" ({p['separated']})" if p["separated"] != "no" else f" (n = {_n(p.get('seeds_to_separate'))})")
                          for p in v["pairs"])
        if v.get("not_judged"):
            pairs += "; not run: " + ", ".join(v["not_judged"])
        who = v["metric"] if v["metric"].startswith("last") else f"selected {v['metric']}"
        out.append(f"| {v['table']} | {v['family']} | {v['setting']} | {who} | {v['ordering']} | {v['verdict']} | "
                   f"{pairs} |")
    return "\n".join(out)


def table_rows(runner: Runner, table: str, setting: str) -> tuple[list[dict], list[str]]:
    a = runner.args
    rows, not_run = [], []
    if table == "1":
        _, test = runner.specs(setting)
        rows.append({"table": 1, "family": a.family, "setting": setting, "row": "start",
                     "seeds": [{"seed": None, **_score(runner.start, test.build())}]})
    for name, over in TABLES[table]:
        k = over.get("teacher.ema_every")
        if isinstance(k, int) and k >= a.steps:
            not_run.append(f"{name}: with {a.steps} steps the teacher never updates, which is the K=never row")
            continue
        seeds = [runner.run(setting, over, seed) for seed in range(a.seeds)]
        rows.append({"table": int(table), "family": a.family, "setting": setting, "row": name,
                     "overrides": over, "seeds": seeds})
    return rows, not_run


def recipe_rows(args) -> list[dict]:
    """The recipe table: ``cststereo adapt`` on the split's scenes of ``--root`` (ground truth read
    only to score), once per row and seed; the selected student's EPE / bad-2, and the start and
    SGBM of the first run as reference rows."""
    import shlex
    import tempfile

    from adapt_real import adapt_argv, split_folders
    from cststereo.cli import main as cli

    setting = f"real {args.split}" + (f" (every {args.every})" if args.every > 1 else "")
    extra = shlex.split(args.adapt_args)
    rows, refs = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        left, right, disp = split_folders(Path(args.root), args.split, Path(tmp), args.every)
        for name, over in RECIPE_ROWS:
            seeds = []
            for seed in range(args.seeds):
                out = Path(args.work) / "recipe" / f"{name.replace(' ', '-')}_s{seed}"
                marker, made = out / "ablation_run.json", {"seed": seed, "args": over + extra}
                if not (marker.exists() and json.loads(marker.read_text()) == made):  # else: made before
                    if cli(adapt_argv(left, right, disp, out, seed, args.threads, over + extra)):
                        raise SystemExit(f"ablation: cststereo adapt failed for row {name!r} seed {seed}")
                    marker.write_text(json.dumps(made))
                res = json.loads((out / "metrics.json").read_text())
                by = {r["method"]: r for r in res["metrics"]}
                seeds.append({"seed": seed, "epe": by["CST student"]["EPE px"], "bad2": by["CST student"]["bad-2 %"],
                              "minutes": round(res["seconds"] / 60, 2)})
                for ref, label in (("start", "pretrained"), ("SGBM", "SGBM (OpenCV)")):
                    refs.setdefault(ref, {"seed": None, "epe": by[label]["EPE px"], "bad2": by[label]["bad-2 %"]})
                print(f"  recipe {name} seed {seed}: EPE {seeds[-1]['epe']:.3f} bad-2 {seeds[-1]['bad2']:.2f} "
                      f"({seeds[-1]['minutes']:.1f} min)", flush=True)
            rows.append({"table": "recipe", "family": "selective_igev_tiny", "setting": setting, "row": name,
                         "overrides": over, "seeds": seeds})
    return [{"table": "recipe", "family": "selective_igev_tiny", "setting": setting, "row": ref, "seeds": [v]}
            for ref, v in refs.items()] + rows


def search_rows(runner: Runner, presets: list[str]) -> list[dict]:
    a = runner.args
    out = []
    _, source = runner.specs("source")
    src = _score(runner.start, source.build())
    for preset in presets:
        _, test = runner.specs(preset)
        start = _score(runner.start, test.build())
        seeds = [runner.run(preset, {"filters.mode": "none"}, seed) for seed in range(a.seeds)]
        change = {f"{who}{m}": [(s["last"] if who else s)[m] - start[m] for s in seeds]
                  for who in ("", "last ") for m in METRICS}
        # beyond the spread: every seed moved the same way, each by more than the seeds' spread
        beyond = {k: bool((max(c) < 0 or min(c) > 0)
                          and min(abs(x) for x in c) > (statistics.stdev(c) if len(c) > 1 else 0))
                  for k, c in change.items()}
        out.append({"family": a.family, "target": preset, "source": src, "start": start, "no_filter": seeds,
                    "change": {k: round(statistics.mean(v), 4) for k, v in change.items()},
                    "beyond_seed_spread": beyond})
        print(f"search {a.family} {preset}: start EPE {start['epe']:.3f} (source {src['epe']:.3f}); no filter: "
              + ", ".join(f"{k} {statistics.mean(change[k]):+.3f}{' (beyond the spread)' if beyond[k] else ''}"
                          for k in change), flush=True)
    return out


def merge(path: Path, rows: list[dict], search: list[dict], args, minutes: float) -> dict:
    data = json.loads(path.read_text()) if path.exists() else {}
    old = data.get("rows", [])
    keys = {(r["table"], r["family"], r["setting"], r["row"]) for r in rows}
    merged = [r for r in old if (r["table"], r["family"], r["setting"], r["row"]) not in keys] + rows
    old_search = [s for s in data.get("search", []) if (s["family"], s["target"]) not in
                  {(x["family"], x["target"]) for x in search}]
    runs = data.get("runs", [])
    runs.append({**{k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()},
                 "commit": git_commit(), "minutes": round(minutes, 1)})
    out = {"rows": merged, "verdicts": verdicts(merged), "search": old_search + search, "runs": runs}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--table", choices=["1", "2", "3", "recipe", "search"], default=None,
                    help="the table to run (its rows are merged into --out)")
    ap.add_argument("--report", action="store_true",
                    help="run nothing: print every table, the search and the verdicts of --out as markdown")
    ap.add_argument("--family", default="raft_stereo_tiny", choices=["raft_stereo_tiny", "selective_igev_tiny"],
                    help="the shipped FAMILY-synth is the start")
    ap.add_argument("--setting", default="target_weak", help="the synthetic target preset (Tables 1-3)")
    ap.add_argument("--presets", default="target_weak,target_blur,target_real",
                    help="--table search: the candidate targets, comma-separated")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--size", type=_size, default=(128, 256), help="image size HxW of the synthetic pairs")
    ap.add_argument("--crop", type=_size, default=(96, 192), help="the student's crop HxW")
    ap.add_argument("--n-train", type=int, default=32, help="unlabelled target pairs")
    ap.add_argument("--n-test", type=int, default=16, help="held-out target pairs scored")
    ap.add_argument("--label-images", type=int, default=8, help="unlabelled pairs whose labels are scored")
    ap.add_argument("--root", default=None, help="--table recipe: a folder of real scenes (left/ right/ disp/ "
                    "splits.json), e.g. ../shared/data/real")
    ap.add_argument("--split", default="test", help="--table recipe: the split of --root")
    ap.add_argument("--every", type=int, default=1, help="--table recipe: every N-th scene of the split")
    ap.add_argument("--adapt-args", default="", help="--table recipe: more arguments for every cststereo adapt")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="docs/experiments/ablations.json")
    ap.add_argument("--work", default="runs/ablation")
    args = ap.parse_args(argv)
    if args.report:
        print(report(json.loads(Path(args.out).read_text())))
        return 0
    if args.table is None:
        ap.error("give --table 1|2|3|recipe|search (or --report)")
    if args.seeds < 1 or args.steps < 1:
        ap.error("--seeds and --steps must be >= 1")
    if args.crop[0] > args.size[0] or args.crop[1] > args.size[1]:
        ap.error(f"--crop {args.crop} must fit inside --size {args.size}")
    if args.table == "recipe" and not args.root:
        ap.error("--table recipe needs --root, a folder of real scenes (e.g. ../shared/data/real)")
    torch.set_num_threads(args.threads)
    from cststereo.data.synthetic.presets import PRESETS

    wanted = args.presets.split(",") if args.table == "search" else [args.setting]
    unknown = [p for p in wanted if p not in PRESETS]
    if unknown:
        ap.error(f"unknown synthetic preset(s) {unknown}; known: {', '.join(PRESETS)}")
    t0 = time.time()
    if args.table == "recipe":
        rows, not_run, search = recipe_rows(args), [], []
    elif args.table == "search":
        rows, not_run, search = [], [], search_rows(Runner(args), wanted)
    else:
        (rows, not_run), search = table_rows(Runner(args), args.table, args.setting), []
    data = merge(Path(args.out), rows, search, args, (time.time() - t0) / 60)
    if rows:
        print(render(data["rows"], args.table))
    for v in data["verdicts"]:
        if str(v["table"]) == args.table and (v["family"] == args.family or args.table == "recipe"):
            print(f"Table {v['table']} {v['family']} {v['setting']} {v['metric']}: {v['ordering']}: {v['verdict']}")
    for line in not_run:
        print(f"not run: {line}")
    print(f"wrote {args.out} ({(time.time() - t0) / 60:.1f} min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
