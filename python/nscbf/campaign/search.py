"""`nscbf campaign search FAMILY --budget N --minimize METRIC`: looks for the worst case of a family with
CMA-ES (the `cma` package, Hansen's reference implementation) over the family's continuous parameters,
and puts the worst it finds beside the worst of N random episodes (the same budget).

Every continuous draw of an episode is a u in [0, 1) mapped by its distribution (nscbf.campaign.family);
the search sets those u's (box-bounded CMA-ES in [0, 1]^d) and keeps the discrete draws (which link,
which side, how many approaches, which start posture) of one reference episode: by default the worst of
the random phase, so the search refines the most dangerous situation random sampling found.
METRIC is VARIANT.KEY (e.g. ns_qp.h_min, ns_qp.d_min_m) or gap.KEY (ns_qp minus no_qp, e.g. gap.h_min:
where the method does worse than doing nothing).

Writes DIR/search.md, DIR/search.png (best so far against evaluations), DIR/search.json (every
evaluation) and the two worst episodes as scenario files (DIR/worst-search.toml, DIR/worst-random.toml)
that `nscbf run ... --variant all` replays.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from tqdm import tqdm

from nscbf import scenario as scn
from nscbf.campaign import family as fam
from nscbf.campaign.backends import _ignore_sigint
from nscbf.errors import NscbfError, ScenarioError

Objective = Callable[[fam.Sample], float]


@dataclass(frozen=True)
class Metric:
    """What the search minimizes: VARIANT.KEY, or gap.KEY = ns_qp's KEY minus no_qp's."""

    variant: str  # a variant, or "gap"
    key: str

    @staticmethod
    def parse(text: str) -> "Metric":
        variant, _, key = text.partition(".")
        if variant not in (*scn.VARIANTS, "gap") or not key:
            raise ScenarioError(f"--minimize: {text!r}: expected VARIANT.KEY (e.g. ns_qp.h_min) or gap.KEY "
                                f"(ns_qp minus no_qp, e.g. gap.h_min)")
        return Metric(variant, key)

    @property
    def variants(self) -> tuple[str, ...]:
        return ("no_qp", "ns_qp") if self.variant == "gap" else (self.variant,)

    def __str__(self) -> str:
        return f"{self.variant}.{self.key}"


def episode_value(smp: fam.Sample, metric: Metric) -> float:
    """Runs the episode's variants (metrics only) and returns the metric; NaN if an episode failed or the
    metric is null (e.g. ttc_s when nothing closes in)."""
    from nscbf.runner import run_variants

    results = {r.variant: r for r in run_variants(smp.scenario, metric.variants, None, progress=False, record=False)}
    if any(r.error for r in results.values()):
        return math.nan
    vals = {v: results[v].metrics.get(metric.key) for v in metric.variants}
    if any(x is None for x in vals.values()):
        return math.nan
    return float(vals["ns_qp"] - vals["no_qp"]) if metric.variant == "gap" else float(vals[metric.variant])


def _evaluate(family_text: str, family_path: str, index: int, fixed: dict[str, float] | None, metric: Metric,
              objective: Objective | None = None) -> tuple[float, dict[str, Any], str | None]:
    """(value, sampled parameters, error) of one episode; a sample the generators reject is an error."""
    from nscbf.campaign.episodes import _family

    family = _family(family_text, family_path)
    try:
        smp = fam.sample(family, index, fixed)
    except NscbfError as e:
        return math.nan, {}, f"sampling: {e}"
    value = objective(smp) if objective is not None else episode_value(smp, metric)
    return value, smp.params, None if math.isfinite(value) else "episode failed or metric null"


class _Evaluator:
    """Evaluates batches of episodes, in a process pool (or in-process for a pluggable objective)."""

    def __init__(self, family: fam.Family, metric: Metric, workers: int, objective: Objective | None) -> None:
        self.args = (family.text, str(family.path.resolve()))
        self.metric = metric
        self.objective = objective
        self.pool = None
        if objective is None and workers > 1:
            self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                            initializer=_ignore_sigint)

    def __call__(self, batch: Sequence[tuple[int, dict[str, float] | None]]) -> list[tuple[float, dict, str | None]]:
        if self.pool is None:
            return [_evaluate(*self.args, i, fx, self.metric, self.objective) for i, fx in batch]
        futures = [self.pool.submit(_evaluate, *self.args, i, fx, self.metric) for i, fx in batch]
        return [f.result() for f in futures]

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


def search(family: fam.Family, budget: int, metric: Metric, *, index: int | None = None, workers: int = 1,
           seed: int = 0, objective: Objective | None = None, progress: bool = False) -> dict[str, Any]:
    """Random phase (episodes 0 .. budget-1) then CMA-ES (budget evaluations) around the discrete context
    of episode `index` (default: the random phase's worst). Returns both phases' evaluations."""
    import cma

    if budget < 2:
        raise ScenarioError(f"--budget: must be >= 2, got {budget}")
    evaluate = _Evaluator(family, metric, workers, objective)
    bar = tqdm(total=2 * budget, unit="episode", desc=f"search {family.name}", disable=not progress)
    try:
        random_evals = []
        for start in range(0, budget, 16):
            batch = [(i, None) for i in range(start, min(budget, start + 16))]
            for (i, _), (value, params, error) in zip(batch, evaluate(batch)):
                random_evals.append({"eval": len(random_evals), "index": i, "value": value, "params": params,
                                     "error": error})
            bar.update(len(batch))
        finite = [e for e in random_evals if math.isfinite(e["value"])]
        if index is None:
            index = min(finite, key=lambda e: e["value"])["index"] if finite else 0
        ref = fam.sample(family, index)
        names = sorted(ref.continuous)
        if not names:
            raise ScenarioError(f"{family.path}: the family has no continuous parameters to search")
        x0 = [min(max(ref.continuous[n], 0.05), 0.95) for n in names]
        opts = cma.CMAOptions()
        opts.set({"bounds": [0.0, 1.0], "seed": seed + 1, "verbose": -9, "maxfevals": budget})
        if len(names) == 1:
            raise ScenarioError(f"{family.path}: CMA-ES needs at least 2 continuous parameters, the family has 1")
        es = cma.CMAEvolutionStrategy(x0, 0.25, opts)
        search_evals: list[dict[str, Any]] = []
        worst_seen = max((e["value"] for e in finite), default=0.0)
        while len(search_evals) < budget:
            xs = es.ask()
            xs = xs[: budget - len(search_evals)]
            batch = [(index, dict(zip(names, map(float, x)))) for x in xs]
            fs = []
            for (_, fixed), (value, params, error) in zip(batch, evaluate(batch)):
                search_evals.append({"eval": len(search_evals), "index": index, "value": value, "params": params,
                                     "error": error, "u": fixed})
                if math.isfinite(value):
                    worst_seen = max(worst_seen, value)
                fs.append(value)
            bar.update(len(batch))
            if len(xs) == es.popsize:
                # a rejected or failed sample is penalised above the worst value seen, not chosen
                es.tell(xs, [f if math.isfinite(f) else worst_seen + 1.0 for f in fs])
    finally:
        bar.close()
        evaluate.close()
    return {"metric": str(metric), "budget": budget, "index": index, "dimensions": names,
            "random": random_evals, "search": search_evals}


def best_so_far(evals: Sequence[dict[str, Any]]) -> np.ndarray:
    vals = np.array([e["value"] if math.isfinite(e["value"]) else np.inf for e in evals])
    return np.minimum.accumulate(vals)


def write_search(out: Path, family: fam.Family, result: dict[str, Any]) -> Path:
    """search.md, search.png, search.json and the two worst episodes as scenario files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    (out / "search.json").write_text(json.dumps(result, indent=1, default=float) + "\n")
    lines = [f"# Worst-case search on `{family.name}`", "",
             f"Minimizing `{result['metric']}` with a budget of {result['budget']} episodes for each of random "
             f"sampling (episodes 0..{result['budget'] - 1}) and CMA-ES (package `cma`) over the "
             f"{len(result['dimensions'])} continuous parameters, discrete draws of episode {result['index']}.", "",
             "| method | worst value | at evaluation | failed or rejected | scenario file |", "|---|---|---|---|---|"]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for method, label in (("random", "random sampling"), ("search", "CMA-ES")):
        evals = result[method]
        curve = best_so_far(evals)
        ax.plot(np.arange(1, len(curve) + 1), curve, label=label)
        finite = [e for e in evals if math.isfinite(e["value"])]
        failed = len(evals) - len(finite)
        if not finite:
            lines.append(f"| {label} | – | – | {failed} | – |")
            continue
        worst = min(finite, key=lambda e: e["value"])
        smp = fam.sample(family, worst["index"], worst.get("u"))
        path = out / f"worst-{method}.toml"
        path.write_text(smp.toml(urdf_relative_to=out.resolve()))
        lines.append(f"| {label} | {worst['value']:.4g} | {worst['eval'] + 1} | {failed} | `{path.name}` |")
    ax.set_xlabel("episodes evaluated")
    ax.set_ylabel(f"lowest {result['metric']} so far")
    ax.set_title(f"{family.name}: worst case found")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "search.png", dpi=90)
    plt.close(fig)
    lines += ["", "![search](search.png)", "",
              f"Replay a worst case with `nscbf run {out}/worst-search.toml --variant all --out REC`.", ""]
    path = out / "search.md"
    path.write_text("\n".join(lines))
    return path


def add_search_parser(csub: Any) -> None:
    p = csub.add_parser("search", help="CMA-ES search for the worst case, beside random sampling",
                        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("family", metavar="FAMILY")
    p.add_argument("--budget", type=int, required=True, metavar="N",
                   help="episodes for each of random sampling and the search")
    p.add_argument("--minimize", default="ns_qp.h_min", metavar="METRIC",
                   help="VARIANT.KEY or gap.KEY (ns_qp minus no_qp); default ns_qp.h_min")
    p.add_argument("--index", type=int, metavar="I",
                   help="episode whose discrete draws the search keeps (default: the random phase's worst)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, metavar="K",
                   help="local worker processes (default: the number of cores)")
    p.add_argument("--seed", type=int, default=0, help="the optimizer's seed (default 0)")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_search)


def _cmd_search(args: argparse.Namespace) -> int:
    metric = Metric.parse(args.minimize)
    family = fam.load(args.family)
    if args.workers < 1:
        raise ScenarioError(f"--workers: must be >= 1, got {args.workers}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ScenarioError(f"--out: {out} exists and is not a folder")
    result = search(family, args.budget, metric, index=args.index, workers=args.workers, seed=args.seed,
                    progress=not args.quiet)
    path = write_search(out, family, result)
    print(path.read_text())
    return 0
