"""Episode metrics from per-tick series, as a pure function of arrays that the recording also carries
(the /truth, /joint_states and /controller channels), so that they can be recomputed from an MCAP.

Series (row i belongs to the tick at time t[i]; L links in the order of the model's capsules, P body
parts in Scenario.parts order; per-pair series may also be (N, L), one part):
    t (N,)                 simulation time of the tick (s)
    q (N, 7)               true joint positions (rad), qd (N, 7) velocities (rad/s)
    tip_position (N, 3)    true tip position (MuJoCo), tip_quat (N, 4) [w, x, y, z]
    ref_position (N, 3)    task reference, ref_quat (N, 4)
    surface (N, P, L)      signed surface distance between the body part and the link capsule, m
    centre (N, P, L)       between the closest points of the part's segment (its centre for a sphere) and
                           the link's segment, |Delta rho_i|, m
    closing (N, P, L)      d/dt of centre (relative velocity along the normal), m/s
    contacts (N,)          part-robot contacts in MuJoCo at the tick
    safety_distance_t (N, L)  optional: D_s,i per tick (a recording's /truth: the reported part's), which
                           replaces the safety_distance argument
    ctrl_h_min (N,)        the controller's own h_min
    qp_active (N,), qp_infeasible (N,), torque_saturated (N,), rate_limited (N,)  booleans
    tank (N,)              energy tank T (J)
    k_n, d_n, dk_n, dd_n (N,)  nominal null-space stiffness and damping and the QP's variation of them

Definitions (docs/scenarios.md repeats them):
- h_i = sgn(D_i - D_s,i) sqrt(2 a_br |D_i - D_s,i|) + dD_i/dt, D_s,i = r_link,i + r_o: the paper's (31)
  with the relative velocity, evaluated on MuJoCo's true state for every (part, link) pair; the signed
  root continues it below D_s. r_o is the part's protective radius; the physical sphere or capsule that
  MuJoCo collides may be smaller (contact_radius), so D < D_s need not mean contact.
- h_min over time, parts and links; h_min_link (index) and h_min_part (name) say where; h_min_by_part
  and d_min_m_by_part give each part's own minimum.
- d_min_m: min over time, parts and links of D_i (the paper's D_min); d_surface_min_m the same for the
  surface distance (negative: penetration).
- ttc_s: at the highest-risk instant (argmin of h_min), for the link with the smallest h: the time
  until the physical surfaces touch at the current closing speed (surface distance / closing speed),
  null when that link is not closing or already touching.
- qp_active_intervals: [[start, end], ...] where start is the first active tick's time and end the time
  of the first inactive tick after it (or the episode's end time).
- contacts: ticks with a head-robot contact; contact_events: runs of consecutive such ticks.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

METRICS_VERSION = 1


def barrier(centre: F64, safety_distance: F64, closing: F64, a_br: float) -> F64:
    """Truth h (31) per element: signed sqrt(2 a_br (D - D_s)) + dD/dt."""
    gap = centre - safety_distance
    return np.sign(gap) * np.sqrt(2.0 * a_br * np.abs(gap)) + closing


def quat_angle(a: F64, b: F64) -> F64:
    """Rotation angle (rad) between unit quaternions a and b (..., 4); q and -q are the same rotation."""
    dot = np.abs(np.sum(a * b, axis=-1))
    return 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))


def intervals(flags: F64, t: F64, t_end: float) -> list[list[float]]:
    """[[start, end], ...] of the runs of True in flags."""
    f = np.asarray(flags, dtype=bool)
    if f.size == 0:
        return []
    edges = np.diff(np.r_[0, f.astype(np.int8), 0])
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    times = np.round(np.r_[t, t_end], 9)  # k * dt without the float dust
    return [[float(times[a]), float(times[b])] for a, b in zip(starts, stops)]


def compute_metrics(
    series: dict[str, F64],
    *,
    a_br: float,
    safety_distance: F64,
    q_mid: F64,
    dt: float,
    tank_delta: float,
    qd_max: F64,
    parts: list[str] | None = None,
    links: list[str] | None = None,
) -> dict[str, Any]:
    """Metrics of one episode (without identity keys such as scenario/variant/wall_s, which the
    runner adds). safety_distance: (P, L) or (L,) D_s,i = r_link,i + r_o; q_mid: (7,); tank_delta: the
    tank's floor; qd_max: (7,) the Panda's joint speed limits; parts: the part names (default "0", "1", ...)."""
    t = np.asarray(series["t"], dtype=float)
    n = t.size
    if n == 0:
        raise ValueError("empty series")
    t_end = float(t[-1] + dt)

    pos_err = np.linalg.norm(series["tip_position"] - series["ref_position"], axis=1)
    rot_err = quat_angle(series["tip_quat"], series["ref_quat"])
    q_mid_dist = np.linalg.norm(series["q"] - q_mid, axis=1)
    qd_ratio = np.abs(series["qd"]) / np.asarray(qd_max)[None, :]
    tip_speed = np.linalg.norm(np.diff(series["tip_position"], axis=0), axis=1) / dt if n > 1 else np.zeros(1)

    centre, surface, closing = (_per_pair(series[k]) for k in ("centre", "surface", "closing"))
    n_parts, n_links = centre.shape[1:]
    parts = parts if parts is not None else [str(j) for j in range(n_parts)]
    if "safety_distance_t" in series:  # per tick, as a recording's /truth carries it (one value per link)
        sd = np.asarray(series["safety_distance_t"], dtype=float).reshape(n, n_parts, n_links)
    else:
        sd = np.broadcast_to(np.asarray(safety_distance, dtype=float).reshape(-1, n_links), (n_parts, n_links))[None]
    h = barrier(centre, sd, closing, a_br)
    h_min_t_series = h.min(axis=(1, 2))
    i_h = int(np.argmin(h_min_t_series))
    part_h, link_h = (int(x) for x in np.unravel_index(np.argmin(h[i_h]), h[i_h].shape))
    closing_speed = -float(closing[i_h, part_h, link_h])
    gap = float(surface[i_h, part_h, link_h])
    ttc = gap / closing_speed if closing_speed > 0 and gap > 0 else None

    d_series = centre.min(axis=(1, 2))
    i_d = int(np.argmin(d_series))
    s_series = surface.min(axis=(1, 2))
    i_s = int(np.argmin(s_series))

    contact_ticks = np.asarray(series["contacts"]) > 0
    events = len(intervals(contact_ticks, t, t_end))

    out: dict[str, Any] = {
        "metrics_version": METRICS_VERSION,
        "duration_s": t_end,
        "steps": n,
        "task_error_final_m": float(pos_err[-1]),
        "task_error_max_m": float(pos_err.max()),
        "task_error_final_rad": float(rot_err[-1]),
        "task_error_max_rad": float(rot_err.max()),
        "q_mid_dist_max": float(q_mid_dist.max()),
        "q_mid_dist_mean": float(q_mid_dist.mean()),
        "q_mid_dist_final": float(q_mid_dist[-1]),
        "qd_limit_ratio_max": float(qd_ratio.max()),
        "tip_speed_max_m_s": float(tip_speed.max()),
        "h_min": float(h_min_t_series[i_h]),
        "h_min_t": float(t[i_h]),
        "h_min_link": link_h,
        "h_min_part": parts[part_h],
        "h_min_by_part": {name: float(h[:, j].min()) for j, name in enumerate(parts)},
        "d_at_h_min_m": float(centre[i_h, part_h, link_h]),
        "d_min_m_by_part": {name: float(centre[:, j].min()) for j, name in enumerate(parts)},
        "d_min_m": float(d_series[i_d]),
        "d_min_t": float(t[i_d]),
        "d_surface_min_m": float(s_series[i_s]),
        "d_surface_min_t": float(t[i_s]),
        "ttc_s": ttc,
        "qp_active_intervals": intervals(series["qp_active"], t, t_end),
        "qp_active_ticks": int(np.count_nonzero(series["qp_active"])),
        "qp_infeasible_ticks": int(np.count_nonzero(series["qp_infeasible"])),
        "tank_min": float(np.min(series["tank"])),
        "tank_delta": float(tank_delta),
        "contacts": int(np.count_nonzero(contact_ticks)),
        "contact_events": events,
        "torque_saturation_ticks": int(np.count_nonzero(series["torque_saturated"])),
        "rate_limit_ticks": int(np.count_nonzero(series["rate_limited"])),
        # the null-space stiffness and damping the QP left at the end, as a fraction of nominal (1: restored)
        "k_n_final_ratio": _final_ratio(series, "k_n", "dk_n"),
        "d_n_final_ratio": _final_ratio(series, "d_n", "dd_n"),
        "controller_h_min": float(np.min(series["ctrl_h_min"])),
        "controller_h_min_t": float(t[int(np.argmin(series["ctrl_h_min"]))]),
    }
    over = qd_ratio > 1.0
    out["qd_limit_violation_ticks"] = int(np.count_nonzero(over.any(axis=1)))
    out["speed_reflex_events"] = len(intervals(over.any(axis=1), t, t_end))
    out["tip_speed_violation_ticks"] = int(np.count_nonzero(tip_speed > TIP_SPEED_LIMIT))
    out.update(stiffness_metrics(series, t, dt))
    if "manipulability" in series:
        out["manipulability_min"] = float(np.min(series["manipulability"]))
    return out


#: The Panda's Cartesian speed limit (m/s).
TIP_SPEED_LIMIT = 1.7
#: k and d count as back to nominal within this fraction of it.
RESTORED_TOL = 0.01


def stiffness_metrics(series: dict[str, F64], t: F64, dt: float) -> dict[str, Any]:
    """How the QP varied k_n and d_n and whether they came back (docs/metrics.md):
    k_rate_max, d_rate_max (largest per-tick change of the applied values over dt), fallback_ticks,
    stiffness_release_t (end of the last tick where a barrier row demanded action, None if none did),
    stiffness_restored_t (from when on k and d stayed within 1 % of nominal to the end; None if they
    are off at the end; 0 if they never left) and stiffness_restore_s (restored - release)."""
    needed = ("k_n", "d_n", "dk_n", "dd_n")
    if any(k not in series for k in needed):
        return {}
    k = series["k_n"] + series["dk_n"]
    d = series["d_n"] + series["dd_n"]
    out: dict[str, Any] = {
        "k_rate_max": float(np.abs(np.diff(k)).max() / dt) if k.size > 1 else 0.0,
        "d_rate_max": float(np.abs(np.diff(d)).max() / dt) if d.size > 1 else 0.0,
    }
    if "fallback_ticks" in series:
        out["fallback_ticks"] = int(series["fallback_ticks"][-1])
    off = (np.abs(series["dk_n"]) > RESTORED_TOL * np.abs(series["k_n"])) | (
        np.abs(series["dd_n"]) > RESTORED_TOL * np.abs(series["d_n"]))
    release = None
    if "demanding" in series and np.any(series["demanding"]):
        release = float(np.round(t[np.flatnonzero(series["demanding"])[-1]] + dt, 9))
    if not np.any(off):
        restored: float | None = 0.0
    elif off[-1]:
        restored = None
    else:
        restored = float(np.round(t[np.flatnonzero(off)[-1]] + dt, 9))
    out["stiffness_release_t"] = release
    out["stiffness_restored_t"] = restored
    out["stiffness_restore_s"] = (max(0.0, restored - release) if restored is not None and release is not None
                                  else None)
    return out


def _per_pair(x: F64) -> F64:
    """(N, P, L) from (N, P, L) or the one-part (N, L)."""
    x = np.asarray(x, dtype=float)
    return x[:, None, :] if x.ndim == 2 else x


def _final_ratio(series: dict[str, F64], nominal: str, change: str) -> float | None:
    """(nominal + change) / nominal at the last tick; None when the series lacks them or nominal is 0."""
    if nominal not in series or change not in series:
        return None
    nom = float(series[nominal][-1])
    return (nom + float(series[change][-1])) / nom if nom != 0.0 else None


def main_task_deviation(a: dict[str, F64], b: dict[str, F64]) -> tuple[float, float]:
    """Max over time of the true tip position (m) and orientation (rad) difference of two episodes
    of the same scenario (same ticks)."""
    d = deviation_metrics(a, b)
    return d["main_task_deviation_m"], d["main_task_deviation_rad"]


#: Deviation against no_qp above which an episode is flagged with a cause (m).
DEVIATION_FLAG_M = 0.005
#: Manipulability below which a flagged deviation is put down to a near-singular posture.
LOW_MANIPULABILITY = 0.02


def deviation_metrics(a: dict[str, F64], b: dict[str, F64]) -> dict[str, Any]:
    """main_task_deviation_m/_rad of episode a against b (no_qp), when the position deviation peaked
    (main_task_deviation_t), a's manipulability then, and for a deviation above 5 mm its likely cause
    (main_task_flag, checked in this order over the 0.5 s up to that instant: "contact" (the head touched
    the robot in either episode: its push is no controller's doing), "singular posture" (manipulability
    below 0.02), "fallback" (a's fallback acted) or "posture" (the null-space posture differs, so the task
    tracks from another configuration))."""
    n = min(len(a["t"]), len(b["t"]))
    dp = np.linalg.norm(a["tip_position"][:n] - b["tip_position"][:n], axis=1)
    dr = quat_angle(a["tip_quat"][:n], b["tip_quat"][:n])
    i = int(np.argmax(dp))
    manip = float(a["manipulability"][i]) if "manipulability" in a else None
    flag = None
    if dp[i] > DEVIATION_FLAG_M:
        recent = slice(max(0, i - 500), i + 1)
        fallback = "fallback_ticks" in a and a["fallback_ticks"][i] > a["fallback_ticks"][recent.start]
        contact = any(np.any(np.asarray(e["contacts"][recent]) > 0) for e in (a, b) if "contacts" in e)
        if contact:
            flag = "contact"
        elif manip is not None and manip < LOW_MANIPULABILITY:
            flag = "singular posture"
        elif fallback:
            flag = "fallback"
        else:
            flag = "posture"
    return {"main_task_deviation_m": float(dp.max()), "main_task_deviation_rad": float(dr.max()),
            "main_task_deviation_t": float(a["t"][i]), "manipulability_at_deviation_max": manip,
            "main_task_flag": flag}


def json_ready(value: Any) -> Any:
    """Replaces non-finite floats with None (JSON has no NaN/inf) and numpy scalars with Python ones."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
