"""`nscbf check`: the regression gate. Runs scenarios (all three variants each, scenarios in parallel),
compares their metrics against the scenario's `[expect]` table and against its baseline
(`<scenario dir>/baselines/<name>.json`, per-metric tolerances), prints one table and sets the exit code:
0 everything holds, 1 something falls short, 2 bad input.

Expectations (in the scenario file):

    [expect]              # the method (ns_qp)
    h_min = ">= 0"
    contacts = "== 0"
    [expect.no_qp]        # another variant
    h_min = "< 0"

A condition is `OP NUMBER` with OP one of >=, <=, >, <, ==, !=; a metric that is null (e.g. ttc_s when
nothing closes in) fails every condition but `== null`, which is also accepted.
"""

from __future__ import annotations

import argparse
import json
import math
import operator
import os
import re
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from tqdm import tqdm

from nscbf import scenario as scn
from nscbf.errors import ScenarioError

BASELINE_FORMAT = 1

#: Metrics kept in baselines, with their default tolerance (absolute, relative): |got - base| <= abs + rel*|base|.
#: Deterministic simulation makes most deltas exactly 0 on one machine; the tolerances allow for other
#: CPUs' floating point (FMA, libm) and say how much drift a change may bring before it must re-baseline.
BASELINE_TOLERANCES: dict[str, tuple[float, float]] = {
    "h_min": (0.02, 0.0),
    "h_min_t": (0.05, 0.0),
    "d_min_m": (0.002, 0.0),
    "d_min_t": (0.05, 0.0),
    "ttc_s": (0.05, 0.1),
    "qp_active_s": (0.05, 0.0),
    "qp_infeasible_ticks": (5.0, 0.02),
    "tank_min": (1e-3, 0.05),
    "contacts": (0.0, 0.0),
    "task_error_final_m": (2e-4, 0.0),
    "q_mid_dist_max": (0.01, 0.0),
    "q_mid_dist_mean": (0.01, 0.0),
    "main_task_deviation_m": (2e-4, 0.0),
    "main_task_deviation_rad": (2e-3, 0.0),
    "torque_saturation_ticks": (10.0, 0.02),
    "rate_limit_ticks": (10.0, 0.02),
    "qd_limit_ratio_max": (0.02, 0.02),
    "tip_speed_max_m_s": (0.01, 0.05),
}

#: Upper limits every episode must respect: |qd_i| <= qd_max,i, and the Panda's Cartesian limits (1.7 m/s,
#: 2.5 rad/s).
INVARIANT_LIMITS: dict[str, float] = {"qd_limit_ratio_max": 1.0, "tip_speed_max_m_s": 1.7, "tip_angular_speed_max_rad_s": 2.5}
#: Lower limits every episode must respect: no joint beyond its position limit (in MuJoCo, in the stop).
INVARIANT_FLOORS: dict[str, float] = {"q_limit_margin_min_rad": 0.0}

OPS: dict[str, Callable[[float, float], bool]] = {
    ">=": operator.ge, "<=": operator.le, ">": operator.gt, "<": operator.lt, "==": operator.eq, "!=": operator.ne,
}
_COND = re.compile(r"^\s*(>=|<=|==|!=|>|<)\s*(\S+)\s*$")


@dataclass(frozen=True)
class Condition:
    op: str
    value: float | None  # None: the metric must be null

    @staticmethod
    def parse(text: str, where: str) -> "Condition":
        m = _COND.match(text)
        if not m:
            raise ScenarioError(f"{where}: {text!r} is not a condition like '>= 0'")
        op, raw = m.groups()
        if raw == "null":
            if op != "==":
                raise ScenarioError(f"{where}: only '== null' is allowed with null")
            return Condition(op, None)
        try:
            value = float(raw)
        except ValueError:
            raise ScenarioError(f"{where}: {raw!r} is not a number") from None
        if not math.isfinite(value):
            raise ScenarioError(f"{where}: {raw!r} must be finite")
        return Condition(op, value)

    def holds(self, got: Any) -> bool:
        if self.value is None:
            return got is None
        return isinstance(got, (int, float)) and math.isfinite(got) and OPS[self.op](float(got), self.value)

    def __str__(self) -> str:
        return f"{self.op} {'null' if self.value is None else _fmt(self.value)}"


@dataclass(frozen=True)
class Row:
    """One line of the table."""

    scenario: str
    variant: str
    metric: str
    expected: str
    got: str
    delta: str
    ok: bool


@dataclass(frozen=True)
class Plan:
    """A scenario to check: its file, expectations per variant and baseline path (all validated)."""

    path: Path
    name: str
    expect: dict[str, dict[str, Condition]]
    baseline_path: Path


def expectations(sc: scn.Scenario) -> dict[str, dict[str, Condition]]:
    """The [expect] table as {variant: {metric: Condition}}; unscoped keys belong to ns_qp."""
    out: dict[str, dict[str, Condition]] = {v: {} for v in scn.VARIANTS}
    for key, value in sc.expect.items():
        if isinstance(value, str):
            out["ns_qp"][key] = Condition.parse(value, f"{sc.path}: expect.{key}")
        else:
            if key not in scn.VARIANTS:
                raise ScenarioError(f"{sc.path}: expect.{key}: unknown variant (choose from {', '.join(scn.VARIANTS)})")
            for metric, cond in value.items():
                out[key][metric] = Condition.parse(cond, f"{sc.path}: expect.{key}.{metric}")
    return out


def baseline_path(sc: scn.Scenario) -> Path:
    return sc.path.parent / "baselines" / f"{sc.name}.json"


def plan(paths: Iterable[str | Path]) -> list[Plan]:
    """Loads and validates every scenario before anything runs (bad input -> ScenarioError)."""
    plans = []
    for p in paths:
        sc = scn.load(p)
        model = scn.load_model(sc)
        for v in scn.VARIANTS:
            scn.make_controller(sc, model, v)
        bp = baseline_path(sc)
        if bp.exists():
            load_baseline(bp)  # validate now, not after minutes of simulation
        plans.append(Plan(sc.path, sc.name, expectations(sc), bp))
    names = [p.name for p in plans]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise ScenarioError(f"scenario names must be unique, repeated: {', '.join(sorted(dup))}")
    return plans


def load_baseline(path: Path) -> dict[str, dict[str, dict[str, float]]]:
    """{variant: {metric: {"value": v, "abs_tol": a, "rel_tol": r}}}; ScenarioError naming the key if malformed."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise ScenarioError(f"{path}: cannot read baseline: {e}") from None
    if not isinstance(doc, dict) or doc.get("format") != BASELINE_FORMAT or not isinstance(doc.get("variants"), dict):
        raise ScenarioError(f"{path}: format: expected a baseline of format {BASELINE_FORMAT} with 'variants'")
    for v, metrics in doc["variants"].items():
        if v not in scn.VARIANTS or not isinstance(metrics, dict):
            raise ScenarioError(f"{path}: variants.{v}: unknown variant or not a table")
        for m, entry in metrics.items():
            where = f"{path}: variants.{v}.{m}"
            if not isinstance(entry, dict) or set(entry) - {"value", "abs_tol", "rel_tol"} or "value" not in entry:
                raise ScenarioError(f"{where}: expected {{value, abs_tol, rel_tol}}")
            for k in ("abs_tol", "rel_tol"):
                tol = entry.get(k, 0.0)
                if not isinstance(tol, (int, float)) or tol < 0:
                    raise ScenarioError(f"{where}.{k}: must be a number >= 0")
            if entry["value"] is not None and not isinstance(entry["value"], (int, float)):
                raise ScenarioError(f"{where}.value: must be a number or null")
    return doc["variants"]


def derived(metrics: dict[str, Any]) -> dict[str, Any]:
    """Metrics plus the ones the gate derives (total QP-active time from the intervals)."""
    out = dict(metrics)
    intervals = metrics.get("qp_active_intervals") or []
    out["qp_active_s"] = float(sum(e - s for s, e in intervals))
    return out


def run_scenario(path: str, out_dir: str) -> dict[str, dict[str, Any]]:
    """Runs the three variants of one scenario (in a worker process); {variant: metrics}."""
    from nscbf.runner import run

    results = run(path, variant="all", out_dir=out_dir, progress=False)
    return {r.variant: derived(r.metrics) for r in results}


def compare(p: Plan, metrics: dict[str, dict[str, Any]], baseline: dict[str, dict[str, dict[str, float]]] | None) -> list[Row]:
    rows: list[Row] = []
    for v in scn.VARIANTS:
        m = metrics.get(v, {})
        if "error" in m:
            rows.append(Row(p.name, v, "episode", "runs to its end", "failed", m["error"], False))
        # Invariants of every scenario and variant: the energy tank never goes below delta (41), and the
        # arm stays within the Panda's joint speed limits and its Cartesian speed limit (a runaway that
        # touches nothing would otherwise pass every other row).
        if "tank_min" in m and "tank_delta" in m:
            rows.append(Row(p.name, v, "tank_min", f">= delta {_fmt(m['tank_delta'])}", _fmt(m["tank_min"]),
                            _fmt(m["tank_min"] - m["tank_delta"]), m["tank_min"] >= m["tank_delta"]))
        for metric, limit in INVARIANT_LIMITS.items():
            if metric in m:
                rows.append(Row(p.name, v, metric, f"<= {_fmt(limit)}", _fmt(m[metric]), _fmt(m[metric] - limit),
                                m[metric] <= limit))
        for metric, floor in INVARIANT_FLOORS.items():
            if metric in m:
                rows.append(Row(p.name, v, metric, f">= {_fmt(floor)}", _fmt(m[metric]), _fmt(m[metric] - floor),
                                m[metric] >= floor))
        for metric, cond in p.expect[v].items():
            got = m.get(metric, _MISSING)
            if got is _MISSING:
                rows.append(Row(p.name, v, metric, str(cond), "missing", "", False))
                continue
            delta = "" if cond.value is None or not isinstance(got, (int, float)) else _fmt(got - cond.value)
            rows.append(Row(p.name, v, metric, str(cond), _fmt(got), delta, cond.holds(got)))
        for metric, entry in (baseline or {}).get(v, {}).items():
            got = m.get(metric, _MISSING)
            base = entry["value"]
            tol = entry.get("abs_tol", 0.0) + entry.get("rel_tol", 0.0) * abs(base or 0.0)
            expected = f"{_fmt(base)} ± {_fmt(tol)}"
            if got is _MISSING:
                rows.append(Row(p.name, v, metric, expected, "missing", "", False))
            elif base is None or got is None:
                rows.append(Row(p.name, v, metric, expected, _fmt(got), "", base is None and got is None))
            else:
                d = float(got) - float(base)
                rows.append(Row(p.name, v, metric, expected, _fmt(got), _fmt(d), abs(d) <= tol))
    return rows


def write_baseline(p: Plan, metrics: dict[str, dict[str, Any]]) -> None:
    """Rewrites the baseline from this run, keeping tolerances someone edited by hand."""
    old = load_baseline(p.baseline_path) if p.baseline_path.exists() else {}
    variants: dict[str, dict[str, dict[str, Any]]] = {}
    for v in scn.VARIANTS:
        variants[v] = {}
        for metric, (abs_tol, rel_tol) in BASELINE_TOLERANCES.items():
            if metric not in metrics.get(v, {}):
                continue
            prev = old.get(v, {}).get(metric, {})
            variants[v][metric] = {"value": metrics[v][metric], "abs_tol": prev.get("abs_tol", abs_tol),
                                   "rel_tol": prev.get("rel_tol", rel_tol)}
    doc = {"format": BASELINE_FORMAT, "scenario": p.name, "note": "written by `nscbf check --update-baselines`",
           "variants": variants}
    from nscbf.runner import write_json_atomic

    p.baseline_path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(p.baseline_path, doc)


def table(rows: Sequence[Row]) -> str:
    header = ("scenario", "variant", "metric", "expected", "got", "delta", "verdict")
    body = [(r.scenario, r.variant, r.metric, r.expected, r.got, r.delta, "ok" if r.ok else "FAIL") for r in rows]
    widths = [max(len(str(x[i])) for x in [header, *body]) for i in range(len(header))]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(line, widths)).rstrip() for line in [header, *body]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def default_scenarios(root: Path) -> list[Path]:
    return sorted(root.glob("*.toml"))


def add_check_parser(sub: Any) -> None:
    p = sub.add_parser(
        "check", help="run scenarios and gate on expectations and baselines",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="exit codes: 0 every expectation and baseline holds; 1 any falls short (rows marked FAIL) or an "
               "episode failed; 2 bad input (scenario, expectation or baseline file, argument).")
    p.add_argument("scenarios", nargs="*", metavar="SCENARIO",
                   help="scenario files (default: every scenarios/*.toml)")
    p.add_argument("--update-baselines", action="store_true",
                   help="rewrite <scenario dir>/baselines/<name>.json from this run (tolerances kept)")
    p.add_argument("--out", metavar="DIR", default="recordings/check",
                   help="where the episodes' recordings and metrics go (default: recordings/check)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                   help="scenarios run in parallel (default: the number of cores)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_check)


def cmd_check(args: argparse.Namespace) -> int:
    paths = [Path(s) for s in args.scenarios] or default_scenarios(Path("scenarios"))
    if not paths:
        raise ScenarioError("no scenarios given and none found in scenarios/")
    if args.jobs < 1:
        raise ScenarioError("--jobs: must be >= 1")
    plans = plan(paths)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ScenarioError(f"--out: {out} exists and is not a folder")
    results: dict[str, dict[str, dict[str, Any]]] = {}
    with ProcessPoolExecutor(max_workers=min(args.jobs, len(plans))) as pool:
        futures = {pool.submit(run_scenario, str(p.path), str(out / p.name)): p for p in plans}
        bar = tqdm(total=len(plans), unit="scenario", desc="nscbf check", disable=args.quiet)
        for f in as_completed(futures):
            results[futures[f].name] = f.result()
            bar.update(1)
        bar.close()
    rows: list[Row] = []
    for p in plans:
        if args.update_baselines:
            write_baseline(p, results[p.name])
        baseline = load_baseline(p.baseline_path) if p.baseline_path.exists() else None
        if baseline is None:
            rows.append(Row(p.name, "-", "baseline", str(p.baseline_path), "missing", "", False))
        rows.extend(compare(p, results[p.name], baseline))
    print(table(rows))
    failed = [r for r in rows if not r.ok]
    print(f"\n{len(rows) - len(failed)} passed, {len(failed)} failed")
    return 1 if failed else 0


class _Missing:
    def __repr__(self) -> str:
        return "missing"


_MISSING: Any = _Missing()


def _fmt(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool) or isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(1)
