"""`python -m nscbf.soundness DIR [DIR ...]`: the soundness criteria of issue 8 from campaign folders
(`nscbf campaign run` on scenarios/families/assembly_cell.toml, variants ns_qp and no_qp), one column per
folder, as the Markdown table of docs/soundness.md. `python -m nscbf.soundness --mechanisms SCENARIO`:
what each of issue 8's mechanisms costs on one scenario (ns_qp and no_qp with that mechanism off).

Episodes are paired by index; a pair counts only when both variants ran without error. Criteria:
- joint speed: episodes with qd_limit_ratio_max > 1 (the Panda's qd_max), per variant, in all episodes and
  in those where the head never touched the robot (the scripted head is a kinematic body: MuJoCo's
  contact pushes the arm as hard as it takes, which no controller setting can bound);
- tip speed: episodes with tip_speed_max_m_s > 1.7 m/s, per variant, likewise; and with
  tip_angular_speed_max_rad_s > 2.5 rad/s (the Panda's rotational limit), where the folder has it;
- joint position: episodes with a joint beyond its position limit (q_limit_violation_ticks > 0: in
  MuJoCo's limit constraint, the mechanical stop), per variant, likewise, where the folder has it;
- back on the task: episodes with contact whose tip ends more than 5 cm off its reference, per variant (an
  arm shoved far off its task that did not return in the 2 s after the head left);
- worse than nothing: ns_qp's h_min below no_qp's by more than 0.01 m/s and its d_min_m below no_qp's by
  more than 2 mm;
- stiffness restored at the end (k and d of ns_qp within 1 % of nominal, k_n_final_ratio/d_n_final_ratio;
  the family's head leaves 2 s before the end), and within 2 s of the last demanding row
  (stiffness_restore_s <= 2, where the folder has it) in the episodes where that row was at least 2 s
  before the end;
- main task: ns_qp's deviation against no_qp <= 2 mm and 0.02 rad; above 5 mm, and of those flagged with
  a cause (main_task_flag, where the folder has it); and among the contact-free episodes where neither
  run's joint speed guard acted (speed_guard_ticks, where the folder has it), i.e. where the task stayed
  within the Panda's joint speed;
- with several folders, each one's ns_qp against the first folder's ns_qp in the same episodes (h_min lower
  by more than 0.01, D_min lower by more than 2 mm): what a change costs where the first one helped.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any, Sequence

import copy
import dataclasses

import pyarrow.parquet as pq

from nscbf.campaign.stats import released_early, restored_late

RESTORED_TOL = 0.01
#: An arm this far from its task at the end of an episode never came back to it (m).
OFF_TASK_M = 0.05


def pairs(folder: Path) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """(ns_qp row, no_qp row) per episode index where both ran without error."""
    rows = pq.read_table(folder / "results.parquet").to_pylist()
    by: dict[str, dict[int, dict[str, Any]]] = {"ns_qp": {}, "no_qp": {}}
    for r in rows:
        if r.get("variant") in by and not r.get("error"):
            by[r["variant"]][int(r["index"])] = r
    return [(by["ns_qp"][i], by["no_qp"][i]) for i in sorted(set(by["ns_qp"]) & set(by["no_qp"]))]


def _num(r: dict[str, Any], key: str) -> float | None:
    v = r.get(key)
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)


def _pct(k: int, n: int) -> str:
    return f"{k} / {n} ({100 * k / n:.1f} %)" if n else "–"


def _partner(p: list[tuple[dict[str, Any], dict[str, Any]]], a: dict[str, Any]) -> dict[str, Any]:
    """a's no_qp row."""
    return next(b for x, b in p if x is a)


def _contact_in(p: list[tuple[dict[str, Any], dict[str, Any]]], a: dict[str, Any]) -> bool:
    """Whether a's no_qp partner had a head contact."""
    return bool(_partner(p, a).get("contacts"))


def criteria(folder: Path) -> dict[str, str]:
    p = pairs(folder)
    n = len(p)
    out: dict[str, str] = {"episodes (pairs ns_qp, no_qp)": str(n)}
    for v, idx in (("ns_qp", 0), ("no_qp", 1)):
        free = [x for x in p if not x[idx].get("contacts")]
        for label, key, limit in (("joint speed > qd_max", "qd_limit_ratio_max", 1.0),
                                  ("tip speed > 1.7 m/s", "tip_speed_max_m_s", 1.7),
                                  ("tip turning > 2.5 rad/s", "tip_angular_speed_max_rad_s", 2.5)):
            if p and key not in p[0][idx]:
                continue  # a folder from before the metric
            out[f"{v}: {label}"] = _pct(sum((_num(x[idx], key) or 0) > limit for x in p), n)
            out[f"{v}: {label}, episodes without contact"] = _pct(sum((_num(x[idx], key) or 0) > limit for x in free),
                                                                  len(free))
        if p and "task_error_final_m" in p[0][idx]:
            # after a shove: did the arm come back to its task by the end (the head leaves 2 s before it)?
            touched = [x for x in p if x[idx].get("contacts")]
            out[f"{v}: more than {OFF_TASK_M * 100:.0f} cm off its task at the end, episodes with contact"] = _pct(
                sum((_num(x[idx], "task_error_final_m") or 0) > OFF_TASK_M for x in touched), len(touched))
        if p and "q_limit_violation_ticks" in p[0][idx]:
            beyond = {id(x) for x in p if (_num(x[idx], "q_limit_violation_ticks") or 0) > 0}
            out[f"{v}: a joint beyond its position limit"] = _pct(len(beyond), n)
            out[f"{v}: a joint beyond its position limit, episodes without contact"] = _pct(
                sum(id(x) in beyond for x in free), len(free))
    worse = [(a, b) for a, b in p
             if _num(a, "h_min") < _num(b, "h_min") - 0.01 and _num(a, "d_min_m") < _num(b, "d_min_m") - 0.002]
    out["ns_qp worse than no_qp (h_min by > 0.01 and D_min by > 2 mm)"] = _pct(len(worse), n)
    # without contact in either run; and of those, how many keep h_min >= 0 in both (never inside the
    # protective distance at the braking limit: worse by the criterion, safe in both)
    worse_free = [(a, b) for a, b in worse if not a.get("contacts") and not b.get("contacts")]
    both_free = sum(not a.get("contacts") and not b.get("contacts") for a, b in p)
    out["ns_qp worse than no_qp, episodes without contact"] = _pct(len(worse_free), both_free)
    out["  of which h_min >= 0 in both runs"] = str(sum(_num(a, "h_min") >= 0 and _num(b, "h_min") >= 0 for a, b in worse_free))
    out["ns_qp h_min < no_qp h_min - 0.01"] = _pct(sum(_num(a, "h_min") < _num(b, "h_min") - 0.01 for a, b in p), n)
    out["ns_qp h_min > no_qp h_min + 0.01"] = _pct(sum(_num(a, "h_min") > _num(b, "h_min") + 0.01 for a, b in p), n)

    def restored(a: dict[str, Any]) -> bool:
        k, d = _num(a, "k_n_final_ratio"), _num(a, "d_n_final_ratio")
        return k is not None and d is not None and abs(k - 1) <= RESTORED_TOL and abs(d - 1) <= RESTORED_TOL
    out["ns_qp: k, d restored at the end"] = _pct(sum(restored(a) for a, _ in p), n)
    if p and "stiffness_restore_s" in p[0][0]:
        # the head left (no row demanded anything) at least 2 s before the end
        released = [a for a, _ in p if released_early(a)]
        ok = sum(not restored_late(a) for a in released)
        out["ns_qp: restored within 2 s, episodes where no row demands during the last 2 s"] = _pct(ok, len(released))
    dev = [(_num(a, "main_task_deviation_m"), _num(a, "main_task_deviation_rad"), a) for a, _ in p]
    dev = [d for d in dev if d[0] is not None]
    out["ns_qp: deviation <= 2 mm and 0.02 rad"] = _pct(sum(m <= 0.002 and r <= 0.02 for m, r, _ in dev), len(dev))
    big = [a for m, _, a in dev if m > 0.005]
    out["ns_qp: deviation > 5 mm"] = _pct(len(big), len(dev))
    free = [(m, r) for m, r, a in dev if not a.get("contacts") and not _contact_in(p, a)]
    out["ns_qp: deviation <= 2 mm and 0.02 rad, episodes without contact"] = _pct(
        sum(m <= 0.002 and r <= 0.02 for m, r in free), len(free))
    out["ns_qp: deviation > 5 mm, episodes without contact"] = _pct(sum(m > 0.005 for m, _ in free), len(free))
    if p and "main_task_flag" in p[0][0]:
        causes: dict[str, int] = {}
        for a in big:
            causes[str(a.get("main_task_flag"))] = causes.get(str(a.get("main_task_flag")), 0) + 1
        out["  of which flagged, by cause"] = ", ".join(f"{k}: {v}" for k, v in sorted(causes.items())) or "–"
    if p and "speed_guard_ticks" in p[0][0]:
        # the task within the Panda's joint speed: neither run's speed guard had to give the task up
        unguarded = [(m, r) for m, r, a in dev if not a.get("contacts") and not _contact_in(p, a)
                     and not a.get("speed_guard_ticks") and not _partner(p, a).get("speed_guard_ticks")]
        out["ns_qp: deviation <= 2 mm and 0.02 rad, without contact and without the speed guard in either run"] = _pct(
            sum(m <= 0.002 and r <= 0.02 for m, r in unguarded), len(unguarded))
    hs = sorted(_num(a, "h_min") for a, _ in p)
    hn = sorted(_num(b, "h_min") for _, b in p)
    if n:
        out["median h_min ns_qp / no_qp (m/s)"] = f"{hs[n // 2]:.3f} / {hn[n // 2]:.3f}"
        infeasible = [(_num(a, "qp_infeasible_ticks") or 0) for a, _ in p]
        out["ns_qp: mean infeasible ticks"] = f"{sum(infeasible) / n:.0f}"
    return out


AGAINST_FIRST = "ns_qp below the first column's ns_qp: h_min by > 0.01 / D_min by > 2 mm"


def against(folder: Path, reference: Path) -> str:
    """How often folder's ns_qp is less safe than reference's ns_qp in the same episode (paired by index,
    episodes that ran in both): h_min lower by more than 0.01, and separately D_min lower by more than 2 mm."""
    mine = {int(a["index"]): a for a, _ in pairs(folder)}
    ref = {int(a["index"]): a for a, _ in pairs(reference)}
    common = sorted(set(mine) & set(ref))
    h = sum(_num(mine[i], "h_min") < _num(ref[i], "h_min") - 0.01 for i in common)
    d = sum(_num(mine[i], "d_min_m") < _num(ref[i], "d_min_m") - 0.002 for i in common)
    return f"{h} / {d} of {len(common)}"


def table(folders: Sequence[Path], names: Sequence[str]) -> str:
    cols = [criteria(f) for f in folders]
    if len(folders) > 1:
        # what a change costs where the method did help: each column against the first (a trade-off's reference)
        for f, c in zip(folders[1:], cols[1:]):
            c[AGAINST_FIRST] = against(f, folders[0])
    keys = list(dict.fromkeys(k for c in cols for k in c))
    lines = ["| criterion | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    lines += ["| " + k + " | " + " | ".join(c.get(k, "–") for c in cols) + " |" for k in keys]
    return "\n".join(lines)


#: Each mechanism and the [controller] settings that switch it off (the paper's behaviour where it has one).
MECHANISMS_OFF: dict[str, dict[str, Any]] = {
    "none (defaults)": {},
    "task feedforward": {"task_feedforward": False},
    "saturated null-space spring": {"nullspace_velocity_limit": 1e6},
    "saturated task spring": {"task_velocity_limit": 1e6, "task_angular_velocity_limit": 1e6},
    "q_D inside the joint limits (-> (16))": {"q_desired": {"within_limits": False}},
    "speed guard (joint and tip speed and turn rate, joint position limits)": {"speed_guard": False},
    "joint and null-space speed rows": {"safety": {"speed_limit_fraction": 1.0, "speed_gamma": 1e6,
                                                   "nullspace_speed_limit": 1e6}},
    "least-violation fallback (-> shutdown)": {"safety": {"infeasible": "shutdown"}},
    "the fallback's look-ahead": {"safety": {"fallback_horizon": 0.0}},
    "k and d rate limits": {"safety": {"k_rate_limit": 1e9, "d_rate_limit": 1e9}},
    "tank: spring potential, 5 J / 10 J (-> paper, 1 J / 2 J)": {
        "safety": {"tank": {"potential": "paper", "initial": 1.0, "max": 2.0}}},
}


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in extra.items():
        out[k] = _merge(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


def mechanism_costs(scenario: Path) -> str:
    """A Markdown table: per mechanism switched off, ns_qp's h_min, D_min, deviation against no_qp,
    infeasible ticks, max joint speed ratio, stiffness_restored_t, and no_qp's h_min and speed ratio."""
    from nscbf import scenario as scn
    from nscbf.runner import run_variants

    sc = scn.load(scenario)
    lines = ["| mechanism off | ns_qp h_min | ns_qp D_min (m) | deviation (mm) | infeasible ticks | ns_qp qd/qd_max | "
             "stiffness restored (s) | no_qp h_min | no_qp qd/qd_max |", "|---|" + "---|" * 8]
    for name, off in MECHANISMS_OFF.items():
        variant = dataclasses.replace(sc, controller=_merge(scn._thaw(sc.controller), off))
        res = {r.variant: r for r in run_variants(variant, ["no_qp", "ns_qp"], None, progress=False, record=False)}
        a, b = res["ns_qp"].metrics, res["no_qp"].metrics
        restored = a.get("stiffness_restored_t")
        lines.append(f"| {name} | {a['h_min']:.3f} | {a['d_min_m']:.3f} | {1e3 * a['main_task_deviation_m']:.2f} | "
                     f"{a['qp_infeasible_ticks']} | {a['qd_limit_ratio_max']:.2f} | "
                     f"{'never' if restored is None else f'{restored:.2f}'} | {b['h_min']:.3f} | {b['qd_limit_ratio_max']:.2f} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nscbf.soundness", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="*", type=Path, metavar="DIR", help="campaign folders (results.parquet)")
    parser.add_argument("--mechanisms", type=Path, metavar="SCENARIO",
                        help="instead: the cost of each mechanism on this scenario (runs it 12 times)")
    parser.add_argument("--names", help="comma-separated column names (default: the folder names)")
    args = parser.parse_args(argv)
    if args.mechanisms is not None:
        if not args.mechanisms.is_file():
            parser.error(f"--mechanisms: no such file: {args.mechanisms}")
        print(mechanism_costs(args.mechanisms))
        return 0
    if not args.folders:
        parser.error("give campaign folders, or --mechanisms SCENARIO")
    names = args.names.split(",") if args.names else [f.name for f in args.folders]
    if len(names) != len(args.folders):
        parser.error("--names: one name per folder")
    for f in args.folders:
        if not (f / "results.parquet").is_file():
            parser.error(f"{f}: no results.parquet (run `nscbf campaign run` first)")
    print(table(args.folders, names))
    return 0


if __name__ == "__main__":
    sys.exit(main())
