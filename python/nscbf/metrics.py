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
    speed_guarded (N,)     optional boolean: the joint speed guard clamped some joint (absent: never)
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


#: Ticks per chunk in which an episode's series are fed to EpisodeMetrics, by the runner and by the
#: recording's read-back (recording.SeriesStream) alike: sums then add up in the same order, bit for bit.
SERIES_CHUNK = 4096


class Runs:
    """Runs of True in a boolean series fed chunk by chunk: their count and, if asked, their [start, end]
    times as `intervals` gives them for the whole series."""

    def __init__(self, keep_times: bool = True) -> None:
        self.count = 0
        self.keep_times = keep_times
        self.times: list[list[float]] = []
        self._open: float | None = None
        self._last = False

    def add(self, flags: F64, t: F64) -> None:
        f = np.asarray(flags, dtype=bool)
        if f.size == 0:
            return
        edges = np.diff(np.r_[np.int8(self._last), f.astype(np.int8)])
        starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        self.count += starts.size
        if self.keep_times:
            times = np.round(t, 9)  # k * dt without the float dust
            for i in np.sort(np.r_[starts, stops]):  # alternating: a start, then its stop
                if edges[i] == 1:
                    self._open = float(times[i])
                else:
                    self.times.append([self._open if self._open is not None else 0.0, float(times[i])])
                    self._open = None
        self._last = bool(f[-1])

    def intervals(self, t_end: float) -> list[list[float]]:
        """The runs, the open one closed at t_end."""
        if self._open is None:
            return list(self.times)
        return self.times + [[self._open, float(np.round(t_end, 9))]]


class _ArgMin:
    """The smallest value fed so far and the payload of its first occurrence (np.argmin's tie rule)."""

    def __init__(self) -> None:
        self.value = math.inf
        self.at: Any = None

    def offer(self, value: float, at: Any) -> None:
        if value < self.value or self.at is None:
            self.value, self.at = float(value), at


class EpisodeMetrics:
    """The metrics of one episode computed online: `add` takes the series chunk by chunk (consecutive
    ticks, the keys of the module docstring), `result` gives what `compute_metrics` gives for the whole
    series, so an episode's memory does not grow with its length. Arguments as compute_metrics'."""

    def __init__(self, *, a_br: float, safety_distance: F64, q_mid: F64, dt: float, tank_delta: float,
                 qd_max: F64, parts: list[str] | None = None, links: list[str] | None = None,
                 q_min: F64 | None = None, q_max: F64 | None = None) -> None:
        self.a_br, self.dt, self.tank_delta = a_br, dt, tank_delta
        self.safety_distance = np.asarray(safety_distance, dtype=float)
        self.q_mid, self.qd_max = np.asarray(q_mid, dtype=float), np.asarray(qd_max, dtype=float)
        # the joints' position limits (None: not known, e.g. a recording made before they were stored)
        self.q_limits = None if q_min is None or q_max is None else (np.asarray(q_min, float), np.asarray(q_max, float))
        self.q_margin = _ArgMin()
        self.parts = parts
        self.n = 0
        self.t_last = 0.0
        self._prev: dict[str, Any] = {}  # the last tick of the previous chunk, for differences
        self._max: dict[str, float] = {}
        self._final: dict[str, Any] = {}
        self._count: dict[str, int] = {}
        self.q_mid_sum = 0.0
        self.h, self.d, self.s, self.ctrl = _ArgMin(), _ArgMin(), _ArgMin(), _ArgMin()
        self.h_by_part: F64 | None = None
        self.d_by_part: F64 | None = None
        self.runs = {"qp_active": Runs(), "contacts": Runs(False), "over": Runs(False)}
        self.tank_min = math.inf
        self.manipulability_min: float | None = None
        self.stiffness = True  # the series carry k_n, d_n, dk_n, dd_n
        self.any_off, self.last_off_t, self.release_t = False, None, None

    def _bump(self, key: str, value: float) -> None:
        self._max[key] = max(self._max.get(key, -math.inf), float(value))

    def _add_count(self, key: str, flags: F64) -> None:
        self._count[key] = self._count.get(key, 0) + int(np.count_nonzero(flags))

    def add(self, series: dict[str, F64]) -> None:
        t = np.asarray(series["t"], dtype=float)
        n = t.size
        if n == 0:
            return
        dt = self.dt
        pos_err = np.linalg.norm(series["tip_position"] - series["ref_position"], axis=1)
        rot_err = quat_angle(series["tip_quat"], series["ref_quat"])
        q_mid_dist = np.linalg.norm(series["q"] - self.q_mid, axis=1)
        qd_ratio = np.abs(series["qd"]) / self.qd_max[None, :]
        for key, v in (("pos_err", pos_err), ("rot_err", rot_err), ("q_mid_dist", q_mid_dist)):
            self._bump(key, v.max())
            self._final[key] = float(v[-1])
        self.q_mid_sum += float(q_mid_dist.sum())
        self._bump("qd_ratio", qd_ratio.max())
        if self.q_limits is not None:
            q_lo, q_hi = self.q_limits
            margin = np.minimum(series["q"] - q_lo[None, :], q_hi[None, :] - series["q"]).min(axis=1)
            i = int(np.argmin(margin))
            self.q_margin.offer(margin[i], float(t[i]))
            self._add_count("q_limit", margin < 0.0)
        tip = np.asarray(series["tip_position"], dtype=float)
        if "tip" in self._prev:
            tip = np.vstack([self._prev["tip"], tip])
        if tip.shape[0] > 1:
            tip_speed = np.linalg.norm(np.diff(tip, axis=0), axis=1) / dt
            self._bump("tip_speed", tip_speed.max())
            self._add_count("tip_speed_violation", tip_speed > TIP_SPEED_LIMIT)
        self._prev["tip"] = tip[-1]
        quat = np.asarray(series["tip_quat"], dtype=float)
        if "quat" in self._prev:
            quat = np.vstack([self._prev["quat"], quat])
        if quat.shape[0] > 1:
            turn_rate = quat_angle(quat[:-1], quat[1:]) / dt
            self._bump("tip_turn_rate", turn_rate.max())
            self._add_count("tip_turn_rate_violation", turn_rate > TIP_ANGULAR_SPEED_LIMIT)
        self._prev["quat"] = quat[-1]

        centre, surface, closing = (_per_pair(series[k]) for k in ("centre", "surface", "closing"))
        n_parts, n_links = centre.shape[1:]
        if self.parts is None:
            self.parts = [str(j) for j in range(n_parts)]
        if "safety_distance_t" in series:  # per tick, as a recording's /truth carries it (one value per link)
            sd = np.asarray(series["safety_distance_t"], dtype=float).reshape(n, n_parts, n_links)
        else:
            sd = np.broadcast_to(self.safety_distance.reshape(-1, n_links), (n_parts, n_links))[None]
        h = barrier(centre, sd, closing, self.a_br)
        h_min_t = h.min(axis=(1, 2))
        i = int(np.argmin(h_min_t))
        part, link = (int(x) for x in np.unravel_index(np.argmin(h[i]), h[i].shape))
        self.h.offer(h_min_t[i], (float(t[i]), part, link, float(closing[i, part, link]),
                                  float(surface[i, part, link]), float(centre[i, part, link])))
        d_t, s_t = centre.min(axis=(1, 2)), surface.min(axis=(1, 2))
        i_d, i_s = int(np.argmin(d_t)), int(np.argmin(s_t))
        self.d.offer(d_t[i_d], float(t[i_d]))
        self.s.offer(s_t[i_s], float(t[i_s]))
        hp, dp = h.min(axis=(0, 2)), centre.min(axis=(0, 2))
        self.h_by_part = hp if self.h_by_part is None else np.minimum(self.h_by_part, hp)
        self.d_by_part = dp if self.d_by_part is None else np.minimum(self.d_by_part, dp)

        contact_ticks = np.asarray(series["contacts"]) > 0
        self._add_count("contacts", contact_ticks)
        self.runs["contacts"].add(contact_ticks, t)
        self.runs["qp_active"].add(series["qp_active"], t)
        for key in ("qp_active", "qp_infeasible", "torque_saturated", "rate_limited"):
            self._add_count(key, series[key])
        # Recordings made before the speed guard carry no such field: no tick was guarded.
        if "speed_guarded" in series:
            self._add_count("speed_guarded", series["speed_guarded"])
        self.tank_min = min(self.tank_min, float(np.min(series["tank"])))
        ctrl = np.asarray(series["ctrl_h_min"], dtype=float)
        i_c = int(np.argmin(ctrl))
        if not (self.ctrl.at is not None and math.isnan(self.ctrl.value)):  # np.min: the first NaN wins
            if math.isnan(ctrl[i_c]):
                self.ctrl.value, self.ctrl.at = math.nan, float(t[i_c])
            else:
                self.ctrl.offer(ctrl[i_c], float(t[i_c]))
        over = (qd_ratio > 1.0).any(axis=1)
        self._add_count("over", over)
        self.runs["over"].add(over, t)
        for key in ("k_n", "dk_n", "d_n", "dd_n", "fallback_ticks"):
            if key in series:
                self._final[key] = series[key][-1]
        self._stiffness(series, t)
        if "manipulability" in series:
            m = float(np.min(series["manipulability"]))
            self.manipulability_min = m if self.manipulability_min is None else min(self.manipulability_min, m)
        self.n += n
        self.t_last = float(t[-1])

    def _stiffness(self, series: dict[str, F64], t: F64) -> None:
        if not self.stiffness or any(k not in series for k in ("k_n", "d_n", "dk_n", "dd_n")):
            self.stiffness = False
            return
        for name, nominal, change in (("k", "k_n", "dk_n"), ("d", "d_n", "dd_n")):
            x = series[nominal] + series[change]
            if name in self._prev:
                x = np.r_[self._prev[name], x]
            if x.size > 1:
                self._bump(f"{name}_rate", np.abs(np.diff(x)).max())
            self._prev[name] = x[-1]
        off = (np.abs(series["dk_n"]) > RESTORED_TOL * np.abs(series["k_n"])) | (
            np.abs(series["dd_n"]) > RESTORED_TOL * np.abs(series["d_n"]))
        if np.any(off):
            self.any_off = True
            self.last_off_t = float(t[np.flatnonzero(off)[-1]])
        self._final["off"] = bool(off[-1])
        if "demanding" in series and np.any(series["demanding"]):
            self.release_t = float(t[np.flatnonzero(series["demanding"])[-1]])

    def result(self) -> dict[str, Any]:
        """The metrics of everything added (compute_metrics' keys, in its order)."""
        if self.n == 0:
            raise ValueError("empty series")
        t_end = float(self.t_last + self.dt)
        t_h, part_h, link_h, closing_h, gap, d_at_h = self.h.at
        closing_speed = -closing_h
        parts = self.parts or []
        f, mx, c = self._final, self._max, self._count
        out: dict[str, Any] = {
            "metrics_version": METRICS_VERSION,
            "duration_s": t_end,
            "steps": self.n,
            "task_error_final_m": f["pos_err"],
            "task_error_max_m": mx["pos_err"],
            "task_error_final_rad": f["rot_err"],
            "task_error_max_rad": mx["rot_err"],
            "q_mid_dist_max": mx["q_mid_dist"],
            "q_mid_dist_mean": self.q_mid_sum / self.n,
            "q_mid_dist_final": f["q_mid_dist"],
            "qd_limit_ratio_max": mx["qd_ratio"],
            "tip_speed_max_m_s": mx.get("tip_speed", 0.0),
            "h_min": self.h.value,
            "h_min_t": t_h,
            "h_min_link": link_h,
            "h_min_part": parts[part_h],
            "h_min_by_part": {name: float(v) for name, v in zip(parts, self.h_by_part)},
            "d_at_h_min_m": d_at_h,
            "d_min_m_by_part": {name: float(v) for name, v in zip(parts, self.d_by_part)},
            "d_min_m": self.d.value,
            "d_min_t": self.d.at,
            "d_surface_min_m": self.s.value,
            "d_surface_min_t": self.s.at,
            "ttc_s": gap / closing_speed if closing_speed > 0 and gap > 0 else None,
            "qp_active_intervals": self.runs["qp_active"].intervals(t_end),
            "qp_active_ticks": c.get("qp_active", 0),
            "qp_infeasible_ticks": c.get("qp_infeasible", 0),
            "tank_min": self.tank_min,
            "tank_delta": float(self.tank_delta),
            "contacts": c.get("contacts", 0),
            "contact_events": self.runs["contacts"].count,
            "torque_saturation_ticks": c.get("torque_saturated", 0),
            "rate_limit_ticks": c.get("rate_limited", 0),
            "speed_guard_ticks": c.get("speed_guarded", 0),
            # the null-space stiffness and damping the QP left at the end, as a fraction of nominal (1: restored)
            "k_n_final_ratio": self._final_ratio("k_n", "dk_n"),
            "d_n_final_ratio": self._final_ratio("d_n", "dd_n"),
            "controller_h_min": self.ctrl.value,
            "controller_h_min_t": self.ctrl.at,
            "qd_limit_violation_ticks": c.get("over", 0),
            "speed_reflex_events": self.runs["over"].count,
            "tip_speed_violation_ticks": c.get("tip_speed_violation", 0),
            "tip_angular_speed_max_rad_s": mx.get("tip_turn_rate", 0.0),
            "tip_angular_speed_violation_ticks": c.get("tip_turn_rate_violation", 0),
        }
        if self.q_limits is not None:
            out["q_limit_margin_min_rad"] = self.q_margin.value
            out["q_limit_margin_min_t"] = self.q_margin.at
            out["q_limit_violation_ticks"] = c.get("q_limit", 0)
        if self.stiffness:
            out.update(self._stiffness_result())
        if self.manipulability_min is not None:
            out["manipulability_min"] = self.manipulability_min
        return out

    def _stiffness_result(self) -> dict[str, Any]:
        f, mx = self._final, self._max
        restored: float | None
        if not self.any_off:
            restored = 0.0
        elif f["off"]:
            restored = None
        else:
            restored = float(np.round(self.last_off_t + self.dt, 9))
        release = float(np.round(self.release_t + self.dt, 9)) if self.release_t is not None else None
        out: dict[str, Any] = {"k_rate_max": mx["k_rate"] / self.dt if "k_rate" in mx else 0.0,
                               "d_rate_max": mx["d_rate"] / self.dt if "d_rate" in mx else 0.0}
        if "fallback_ticks" in f:
            out["fallback_ticks"] = int(f["fallback_ticks"])
        out["stiffness_release_t"] = release
        out["stiffness_restored_t"] = restored
        out["stiffness_restore_s"] = (max(0.0, restored - release) if restored is not None and release is not None
                                      else None)
        return out

    def _final_ratio(self, nominal: str, change: str) -> float | None:
        if nominal not in self._final or change not in self._final:
            return None
        nom = float(self._final[nominal])
        return (nom + float(self._final[change])) / nom if nom != 0.0 else None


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
    q_min: F64 | None = None,
    q_max: F64 | None = None,
) -> dict[str, Any]:
    """Metrics of one episode (without identity keys such as scenario/variant/wall_s, which the
    runner adds). safety_distance: (P, L) or (L,) D_s,i = r_link,i + r_o; q_mid: (7,); tank_delta: the
    tank's floor; qd_max: (7,) the Panda's joint speed limits; parts: the part names (default "0", "1", ...);
    q_min, q_max: (7,) the joints' position limits (both or neither; without them the q_limit_* metrics are
    left out). The whole series at once through EpisodeMetrics (the runner feeds it chunk by chunk)."""
    acc = EpisodeMetrics(a_br=a_br, safety_distance=safety_distance, q_mid=q_mid, dt=dt, tank_delta=tank_delta,
                         qd_max=qd_max, parts=parts, links=links, q_min=q_min, q_max=q_max)
    acc.add(series)
    return acc.result()


#: The Panda's Cartesian speed limit (m/s).
TIP_SPEED_LIMIT = 1.7
#: The Panda's rotational Cartesian speed limit (rad/s).
TIP_ANGULAR_SPEED_LIMIT = 2.5
#: k and d count as back to nominal within this fraction of it.
RESTORED_TOL = 0.01


def stiffness_metrics(series: dict[str, F64], t: F64, dt: float) -> dict[str, Any]:
    """How the QP varied k_n and d_n and whether they came back (docs/metrics.md):
    k_rate_max, d_rate_max (largest per-tick change of the applied values over dt), fallback_ticks,
    stiffness_release_t (end of the last tick where a barrier row demanded action, None if none did),
    stiffness_restored_t (from when on k and d stayed within 1 % of nominal to the end; None if they
    are off at the end; 0 if they never left) and stiffness_restore_s (restored - release); {} without
    the stiffness series."""
    acc = EpisodeMetrics(a_br=1.0, safety_distance=np.zeros(1), q_mid=np.zeros(7), dt=dt, tank_delta=0.0,
                         qd_max=np.ones(7))
    acc._stiffness(series, np.asarray(t, dtype=float))
    if not acc.stiffness:
        return {}
    if "fallback_ticks" in series:
        acc._final["fallback_ticks"] = series["fallback_ticks"][-1]
    return acc._stiffness_result()


def _per_pair(x: F64) -> F64:
    """(N, P, L) from (N, P, L) or the one-part (N, L)."""
    x = np.asarray(x, dtype=float)
    return x[:, None, :] if x.ndim == 2 else x


def main_task_deviation(a: dict[str, F64], b: dict[str, F64]) -> tuple[float, float]:
    """Max over time of the true tip position (m) and orientation (rad) difference of two episodes
    of the same scenario (same ticks)."""
    d = deviation_metrics(a, b)
    return d["main_task_deviation_m"], d["main_task_deviation_rad"]


#: Deviation against no_qp above which an episode is flagged with a cause (m).
DEVIATION_FLAG_M = 0.005
#: Manipulability below which a flagged deviation is put down to a near-singular posture.
LOW_MANIPULABILITY = 0.02


#: The window before the deviation's peak over which its cause is looked for (ticks).
DEVIATION_CAUSE_TICKS = 500


class MainTaskDeviation:
    """deviation_metrics online: `add` takes the same consecutive ticks of episode a and of b (no_qp),
    chunk by chunk (t, tip_position, tip_quat and, where present, manipulability, fallback_ticks,
    contacts, speed_guarded); only the last DEVIATION_CAUSE_TICKS ticks are kept, for the cause of a new peak."""

    def __init__(self) -> None:
        self.dp_max = -math.inf
        self.dr_max = -math.inf
        self.peak: tuple[float, float | None, str | None] | None = None  # t, manipulability, flag
        self._tail: dict[str, F64] = {}

    def add(self, a: dict[str, F64], b: dict[str, F64]) -> None:
        n = min(len(a["t"]), len(b["t"]))
        if n == 0:
            return
        dp = np.linalg.norm(a["tip_position"][:n] - b["tip_position"][:n], axis=1)
        dr = quat_angle(a["tip_quat"][:n], b["tip_quat"][:n])
        self.dr_max = max(self.dr_max, float(dr.max()))
        # the window's columns: the kept tail, then this chunk
        cols = {f"{x}_{k}": s[k][:n] for x, s in (("a", a), ("b", b)) for k in ("contacts", "speed_guarded") if k in s}
        cols.update({"a_fallback_ticks": a["fallback_ticks"][:n]} if "fallback_ticks" in a else {})
        ext = {k: np.r_[self._tail.get(k, v[:0]), v] for k, v in cols.items()}
        offset = len(next(iter(ext.values()))) - n if ext else 0
        i = int(np.argmax(dp))
        if dp[i] > self.dp_max or self.peak is None:
            self.dp_max = float(dp[i])
            manip = float(a["manipulability"][i]) if "manipulability" in a else None
            # the lower of the two episodes' manipulability: either may be the one that cannot track
            low = min((float(s["manipulability"][i]) for s in (a, b) if "manipulability" in s), default=None)
            flag = None
            if dp[i] > DEVIATION_FLAG_M:
                j = i + offset
                recent = slice(max(0, j - DEVIATION_CAUSE_TICKS), j + 1)
                fallback = "a_fallback_ticks" in ext and ext["a_fallback_ticks"][j] > ext["a_fallback_ticks"][recent.start]
                contact = any(np.any(ext[k][recent] > 0) for k in ("a_contacts", "b_contacts") if k in ext)
                guarded = any(np.any(ext[k][recent] > 0) for k in ("a_speed_guarded", "b_speed_guarded") if k in ext)
                if contact:
                    flag = "contact"
                elif guarded:
                    flag = "speed guard"
                elif low is not None and low < LOW_MANIPULABILITY:
                    flag = "singular posture"
                elif fallback:
                    flag = "fallback"
                else:
                    flag = "posture"
            self.peak = (float(a["t"][i]), manip, flag)
        self._tail = {k: v[-DEVIATION_CAUSE_TICKS:] for k, v in ext.items()}

    def result(self) -> dict[str, Any]:
        if self.peak is None:
            raise ValueError("empty series")
        t, manip, flag = self.peak
        return {"main_task_deviation_m": self.dp_max, "main_task_deviation_rad": self.dr_max,
                "main_task_deviation_t": t, "manipulability_at_deviation_max": manip, "main_task_flag": flag}


def deviation_metrics(a: dict[str, F64], b: dict[str, F64]) -> dict[str, Any]:
    """main_task_deviation_m/_rad of episode a against b (no_qp), when the position deviation peaked
    (main_task_deviation_t), a's manipulability then, and for a deviation above 5 mm its likely cause
    (main_task_flag, checked in this order over the 0.5 s up to that instant: "contact" (the head touched
    the robot in either episode: its push is no controller's doing), "speed guard" (the joint speed guard
    held a joint in either episode: the reference asked for more joint speed than the Panda has), "singular
    posture" (either episode's manipulability below 0.02 at the peak), "fallback" (a's fallback acted) or
    "posture" (the null-space posture differs, so the task tracks from another configuration)). The whole series at once through MainTaskDeviation."""
    dev = MainTaskDeviation()
    dev.add(a, b)
    return dev.result()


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
