"""Statistics of a campaign's rows: the rates the report and `[expect]` use, Wilson intervals, the paired
comparison of ns_qp against no_qp and its sign test. Pure functions of the rows (dicts)."""

from __future__ import annotations

import math
from typing import Any, Callable, Iterable, Mapping, Sequence

from nscbf.check import INVARIANT_LIMITS

#: Paired "same" bands: differences within these count as ties (h in m/s, D in m); the thresholds of
#: the "Sound by default" issue (worse = h_min below no_qp's by more than 0.01 m/s and D_min by 2 mm).
H_TIE, D_TIE = 0.01, 0.002
#: k_n_final_ratio below this: the QP had not given the null-space stiffness back by the episode's end.
RESTORED_RATIO = 0.99


#: Issue 8's recovery time: k and d back to nominal within this long (s) once no barrier row demands.
RESTORE_WITHIN_S = 2.0


def released_early(m: Mapping[str, Any]) -> bool:
    """The last demanding row ended at least RESTORE_WITHIN_S before the end (time left to restore)."""
    release, duration = m.get("stiffness_release_t"), m.get("duration_s")
    return release is not None and duration is not None and release <= duration - RESTORE_WITHIN_S


def restored_late(m: Mapping[str, Any]) -> bool:
    """released_early, and k and d were not back within RESTORE_WITHIN_S of it (rows of campaigns run
    before the metrics count as in time)."""
    if not released_early(m):
        return False
    restore = m.get("stiffness_restore_s", 0.0)
    return restore is None or restore > RESTORE_WITHIN_S


def _unrestored(m: Mapping[str, Any]) -> bool:
    if "stiffness_restored_t" in m and m.get("stiffness_restored_t", "absent") != "absent":
        return m["stiffness_restored_t"] is None
    r = m.get("k_n_final_ratio")
    return r is not None and r < RESTORED_RATIO


#: rate name -> (what it counts, predicate on one row). Episodes that failed count in `failed` only.
RATES: dict[str, tuple[str, Callable[[Mapping[str, Any]], bool]]] = {
    "h_min_negative": ("true h_min < 0 (inside the protective distance at the braking limit)",
                       lambda m: m["h_min"] < 0),
    "contact": ("a body part-robot contact in MuJoCo", lambda m: m["contacts"] > 0),
    # rows of campaigns run before contact severity existed lack the keys: they count as not beyond
    "contact_beyond_iso": ("a contact faster than its body region's ISO/TS 15066 limit, or any head contact",
                           lambda m: (m.get("contact_speed_ratio_max") or 0) > 1 or (m.get("contacts_forbidden") or 0) > 0),
    "joint_speed_violation": ("a joint faster than its limit qd_max",
                              lambda m: m["qd_limit_ratio_max"] > INVARIANT_LIMITS["qd_limit_ratio_max"]),
    "tip_speed_violation": ("tip speed > 1.7 m/s", lambda m: m["tip_speed_max_m_s"] > INVARIANT_LIMITS["tip_speed_max_m_s"]),
    # rows of campaigns run before the metric lack the key: they count as within
    "tip_turn_rate_violation": ("tip turning faster than 2.5 rad/s",
                                lambda m: (m.get("tip_angular_speed_max_rad_s") or 0) > INVARIANT_LIMITS["tip_angular_speed_max_rad_s"]),
    # the scripted head is a kinematic body: where it hits the arm, MuJoCo's contact shoves it as hard as it
    # takes, which no controller can bound; without contact a speed violation is the controller's doing
    "speed_violation_without_contact": (
        "a joint or the tip faster than its limit, in an episode without head contact",
        lambda m: m["contacts"] == 0 and (m["qd_limit_ratio_max"] > INVARIANT_LIMITS["qd_limit_ratio_max"]
                                          or m["tip_speed_max_m_s"] > INVARIANT_LIMITS["tip_speed_max_m_s"])),
    # rows of campaigns run before the position limits were measured lack the key: they count as within
    "joint_position_violation": ("a joint beyond its position limit (in MuJoCo's stop)",
                                 lambda m: (m.get("q_limit_violation_ticks") or 0) > 0),
    "stiffness_unrestored": (f"k_n + dk_n < {RESTORED_RATIO} k_n at the end", _unrestored),
    # the end state counts episodes whose head is still near at the end too; this one only recoveries
    "stiffness_restore_late": (f"k and d not back within {RESTORE_WITHIN_S:g} s of the last demanding row, "
                               f"where that row ended at least {RESTORE_WITHIN_S:g} s before the end", restored_late),
    "qp_infeasible": ("at least one infeasible QP tick", lambda m: m["qp_infeasible_ticks"] > 0),
}
#: rates of the paired comparison (ns_qp rows only), and `failed`.
PAIRED_RATES = ("worse_than_no_qp", "h_worse_than_no_qp", "d_worse_than_no_qp")
RATE_NAMES = (*RATES, *PAIRED_RATES, "failed")


def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n (95 % by default); (0, 1) when n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def sign_test(better: int, worse: int) -> float:
    """Two-sided exact sign test (ties dropped): P(at least this lopsided | p = 1/2)."""
    n = better + worse
    if n == 0:
        return 1.0
    k = min(better, worse)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def ok_rows(rows: Iterable[Mapping[str, Any]], variant: str) -> list[Mapping[str, Any]]:
    return [r for r in rows if r["variant"] == variant and not r.get("error")]


def compare(a: float, b: float, tie: float) -> int:
    """+1 when a is better (larger) than b beyond the tie band, -1 when worse, 0 the same."""
    return 1 if a > b + tie else -1 if a < b - tie else 0


def pairs(rows: Sequence[Mapping[str, Any]], a: str = "ns_qp", b: str = "no_qp") -> list[tuple[Mapping[str, Any], Mapping[str, Any]]]:
    """(row of a, row of b) per episode index where both ran without error."""
    by_b = {r["index"]: r for r in ok_rows(rows, b)}
    return [(r, by_b[r["index"]]) for r in ok_rows(rows, a) if r["index"] in by_b]


def paired_counts(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per-episode ns_qp against no_qp on h_min and D_min: better / worse / same, sign-test p-values,
    and `worse_than_no_qp` (worse on both)."""
    ps = pairs(rows)
    out: dict[str, Any] = {"n": len(ps)}
    for metric, tie in (("h_min", H_TIE), ("d_min_m", D_TIE)):
        c = [compare(x[metric], y[metric], tie) for x, y in ps]
        better, worse = c.count(1), c.count(-1)
        out[metric] = {"better": better, "worse": worse, "same": c.count(0), "p": sign_test(better, worse)}
    out["worse_both"] = sum(1 for x, y in ps if compare(x["h_min"], y["h_min"], H_TIE) < 0
                            and compare(x["d_min_m"], y["d_min_m"], D_TIE) < 0)
    return out


def rates(rows: Sequence[Mapping[str, Any]], variant: str) -> dict[str, tuple[int, int]]:
    """rate name -> (count, episodes) for one variant; the paired rates for ns_qp only."""
    all_v = [r for r in rows if r["variant"] == variant]
    good = ok_rows(rows, variant)
    out = {name: (sum(1 for r in good if pred(r)), len(good)) for name, (_, pred) in RATES.items()}
    if variant == "ns_qp":
        pc = paired_counts(rows)
        out["worse_than_no_qp"] = (pc["worse_both"], pc["n"])
        out["h_worse_than_no_qp"] = (pc["h_min"]["worse"], pc["n"])
        out["d_worse_than_no_qp"] = (pc["d_min_m"]["worse"], pc["n"])
    out["failed"] = (len(all_v) - len(good), len(all_v))
    return out
