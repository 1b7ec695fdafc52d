"""compute_metrics on synthetic series whose answers are known in closed form."""

import numpy as np
import pytest

from nscbf.metrics import barrier, compute_metrics, deviation_metrics, intervals, main_task_deviation, stiffness_metrics
from nscbf.trajectory import quat_from_rpy

DT = 0.001


def series(n: int = 1000) -> dict[str, np.ndarray]:
    t = np.arange(n) * DT
    # link 1 approaches the head at 0.2 m/s until t = 0.5 s, then recedes; link 0 stays far
    centre = np.stack([np.full(n, 1.0), 0.5 - 0.2 * np.minimum(t, 0.5) + 0.2 * np.maximum(t - 0.5, 0)], axis=1)
    closing = np.stack([np.zeros(n), np.where(t < 0.5, -0.2, 0.2)], axis=1)
    surface = centre - 0.25  # r_link + r_contact = 0.25
    flags = np.zeros(n, dtype=bool)
    flags[100:200] = flags[700:] = True
    contacts = np.zeros(n, dtype=int)
    contacts[300:310] = 1
    contacts[400:402] = 2
    q = np.tile(np.linspace(0.0, 1.0, 7), (n, 1)) * (1 - t[:, None])
    qd = np.tile(-np.linspace(0.0, 1.0, 7), (n, 1))  # dq/dt of q above
    tip = np.c_[t * (1 + t), np.zeros(n), np.zeros(n)]  # speed 1 + 2t
    quat = np.tile(quat_from_rpy([0.0, 0.0, 0.0]), (n, 1))
    return {
        "t": t, "q": q, "qd": qd, "tip_position": tip, "tip_quat": quat, "ref_position": tip + [0, 0, 0.001],
        "ref_quat": quat, "surface": surface, "centre": centre, "closing": closing, "contacts": contacts,
        "ctrl_h_min": np.linspace(1.0, 0.5, n), "qp_active": flags, "qp_infeasible": flags & (t > 0.9),
        "torque_saturated": np.arange(n) % 100 == 0, "rate_limited": np.zeros(n, dtype=bool),
        "tank": 1.0 - 0.5 * t,
    }


def test_metrics_of_a_known_episode() -> None:
    s = series()
    d_s = np.array([0.3, 0.3])
    m = compute_metrics(s, a_br=2.0, safety_distance=d_s, q_mid=np.zeros(7), dt=DT, tank_delta=0.01, qd_max=np.full(7, 2.0))
    # h of link 1 at t: sqrt(2 * 2 * (D - 0.3)) - 0.2 before 0.5 s; minimal at t = 0.499 (last closing tick)
    h1 = np.sqrt(4.0 * (0.5 - 0.2 * 0.499 - 0.3)) - 0.2
    assert m["h_min"] == pytest.approx(h1, abs=1e-12)
    assert m["h_min_t"] == pytest.approx(0.499)
    assert m["h_min_link"] == 1
    assert m["d_min_m"] == pytest.approx(0.4) and m["d_min_t"] == pytest.approx(0.5)
    assert m["d_surface_min_m"] == pytest.approx(0.15)
    # TTC at the highest-risk instant: surface 0.5 - 0.0998 - 0.25 over 0.2 m/s
    assert m["ttc_s"] == pytest.approx((0.5 - 0.2 * 0.499 - 0.25) / 0.2, abs=1e-12)
    np.testing.assert_allclose(m["qp_active_intervals"], [[0.1, 0.2], [0.7, 1.0]], atol=1e-12)
    assert m["qp_active_ticks"] == 400 and m["qp_infeasible_ticks"] == 99
    assert m["contacts"] == 12 and m["contact_events"] == 2
    assert m["torque_saturation_ticks"] == 10 and m["rate_limit_ticks"] == 0
    assert m["tank_min"] == pytest.approx(1.0 - 0.5 * 0.999)
    assert m["task_error_max_m"] == pytest.approx(0.001, abs=1e-12) and m["task_error_final_rad"] == 0.0
    qn = np.linalg.norm(np.linspace(0.0, 1.0, 7))
    assert m["q_mid_dist_max"] == pytest.approx(qn) and m["q_mid_dist_mean"] == pytest.approx(qn * (1 - 0.4995))
    assert m["controller_h_min"] == pytest.approx(0.5)
    assert m["qd_limit_ratio_max"] == pytest.approx(1.0 / 2.0)  # |qd_7| = 1 against qd_max 2
    assert m["tip_speed_max_m_s"] == pytest.approx(1 + 2 * 0.9985, abs=1e-9)  # last step's mean speed
    assert m["steps"] == 1000 and m["duration_s"] == pytest.approx(1.0)


def test_receding_at_the_highest_risk_instant_has_no_ttc() -> None:
    s = series()
    s["closing"][:, 1] = 0.05  # never closing
    m = compute_metrics(s, a_br=2.0, safety_distance=np.array([0.3, 0.3]), q_mid=np.zeros(7), dt=DT, tank_delta=0.01, qd_max=np.full(7, 2.0))
    assert m["ttc_s"] is None


def test_barrier_continues_below_the_safety_distance() -> None:
    h = barrier(np.array([0.35, 0.3, 0.25]), np.full(3, 0.3), np.zeros(3), 2.0)
    np.testing.assert_allclose(h, [np.sqrt(0.2), 0.0, -np.sqrt(0.2)])


def test_intervals_edges() -> None:
    t = np.arange(5) * 0.1
    assert intervals(np.array([1, 1, 0, 0, 1], bool), t, 0.5) == [[0.0, pytest.approx(0.2)], [pytest.approx(0.4), 0.5]]
    assert intervals(np.zeros(5, bool), t, 0.5) == []


def test_main_task_deviation() -> None:
    a, b = series(), series()
    b["tip_position"] = b["tip_position"] + [0.0, 0.002, 0.0]
    b["tip_quat"] = np.tile(quat_from_rpy([0.0, 0.0, 0.01]), (1000, 1))
    dm, drad = main_task_deviation(a, b)
    assert dm == pytest.approx(0.002) and drad == pytest.approx(0.01)


def test_stiffness_metrics_release_restoration_and_rates() -> None:
    # k dips from 10 to 2 and back: off the 1 % band on ticks 200..649, a row demands until tick 300.
    n = 1000
    t = np.arange(n) * DT
    dk = np.zeros(n)
    dk[200:600] = -8.0 * np.minimum(1.0, (np.arange(200, 600) - 199) / 10)
    dk[600:650] = np.linspace(-8.0, -0.5, 50)
    demanding = np.zeros(n, dtype=bool)
    demanding[210:300] = True
    fallback = np.cumsum((np.arange(n) >= 250) & (np.arange(n) < 260))
    s = {"t": t, "k_n": np.full(n, 10.0), "d_n": np.full(n, 3.5), "dk_n": dk, "dd_n": np.zeros(n),
         "demanding": demanding, "fallback_ticks": fallback}
    m = stiffness_metrics(s, t, DT)
    assert m["stiffness_release_t"] == pytest.approx(0.300)
    assert m["stiffness_restored_t"] == pytest.approx(0.650)  # first tick inside the band for good
    assert m["stiffness_restore_s"] == pytest.approx(0.350)
    assert m["k_rate_max"] == pytest.approx(0.8 / DT)  # the ramp down, 0.8 per tick (the others are smaller)
    assert m["d_rate_max"] == 0.0
    assert m["fallback_ticks"] == 10
    # never restored: off at the end; never varied: 0
    s["dk_n"] = np.where(t > 0.2, -1.0, 0.0)
    assert stiffness_metrics(s, t, DT)["stiffness_restored_t"] is None
    s["dk_n"] = np.zeros(n)
    s["demanding"] = np.zeros(n, dtype=bool)
    m = stiffness_metrics(s, t, DT)
    assert m["stiffness_restored_t"] == 0.0 and m["stiffness_release_t"] is None and m["stiffness_restore_s"] is None


def test_speed_violations_are_counted_as_reflex_events() -> None:
    s = series()
    s["qd"] = s["qd"].copy()
    s["qd"][100:110, 3] = 3.0   # above 2.175: one event of 10 ticks
    s["qd"][500:502, 6] = -2.7  # above 2.61: a second event
    qd_max = np.array([2.175] * 4 + [2.61] * 3)
    m = compute_metrics(s, a_br=1.0, safety_distance=np.array([0.3, 0.3]), q_mid=np.zeros(7), dt=DT,
                        tank_delta=0.01, qd_max=qd_max)
    assert m["qd_limit_violation_ticks"] == 12 and m["speed_reflex_events"] == 2
    assert m["qd_limit_ratio_max"] == pytest.approx(3.0 / 2.175)


def test_tip_angular_speed_from_the_tip_orientations() -> None:
    """The tip turns about z at 1 rad/s until t = 0.5 s, then at 3 rad/s (above the Panda's 2.5 rad/s): the
    maximum is 3 rad/s and the 499 steps after t = 0.5 s count as violations, from the quaternions alone."""
    s = series()
    t = s["t"]
    yaw = np.where(t < 0.5, t, 0.5 + 3.0 * (t - 0.5))
    s["tip_quat"] = np.array([quat_from_rpy([0.0, 0.0, float(y)]) for y in yaw])
    m = compute_metrics(s, a_br=1.0, safety_distance=np.array([0.3, 0.3]), q_mid=np.zeros(7), dt=DT,
                        tank_delta=0.01, qd_max=np.full(7, 2.0))
    assert m["tip_angular_speed_max_rad_s"] == pytest.approx(3.0, rel=1e-6)
    assert m["tip_angular_speed_violation_ticks"] == int(np.count_nonzero(np.diff(yaw) / DT > 2.5)) == 499


def test_joint_position_limit_margin_and_violations() -> None:
    """q of series(): joint j at linspace(0, 1, 7)[j] (1 - t), so joint 6 falls from 1.0 to ~0.001. With
    q_max = 0.9 on joint 6 it starts 0.1 rad beyond (ticks with t < 0.1 beyond it); with q_min = 0.2 on it,
    it ends 0.199 rad below that. The margin is the smallest distance to either limit over all joints
    (negative: beyond), at its first tick; without limits the metrics are left out."""
    s = series()
    kw = dict(a_br=1.0, safety_distance=np.array([0.3, 0.3]), q_mid=np.zeros(7), dt=DT, tank_delta=0.01,
              qd_max=np.full(7, 2.0))
    assert "q_limit_margin_min_rad" not in compute_metrics(s, **kw)
    q_min, q_max = np.full(7, -3.0), np.full(7, 3.0)
    q_max[6] = 0.9
    m = compute_metrics(s, **kw, q_min=q_min, q_max=q_max)
    assert m["q_limit_margin_min_rad"] == pytest.approx(-0.1) and m["q_limit_margin_min_t"] == 0.0
    expected = int(np.count_nonzero(s["q"][:, 6] > 0.9))
    assert expected == 100 and m["q_limit_violation_ticks"] == expected
    q_max[6], q_min[6] = 3.0, 0.2
    m = compute_metrics(s, **kw, q_min=q_min, q_max=q_max)
    assert m["q_limit_margin_min_rad"] == pytest.approx(s["q"][-1, 6] - 0.2) and m["q_limit_margin_min_t"] == s["t"][-1]
    assert m["q_limit_violation_ticks"] == int(np.count_nonzero(s["q"][:, 6] < 0.2))
    q_min[6] = -3.0
    m = compute_metrics(s, **kw, q_min=q_min, q_max=q_max)
    assert m["q_limit_violation_ticks"] == 0 and m["q_limit_margin_min_rad"] == pytest.approx(2.0)


def deviation(a: dict, b: dict) -> dict:
    """deviation_metrics, checked against MainTaskDeviation fed the same ticks in chunks of 97 (the cause's
    window then spans chunks)."""
    from nscbf.metrics import MainTaskDeviation

    whole = deviation_metrics(a, b)
    online = MainTaskDeviation()
    for i in range(0, a["t"].size, 97):
        online.add({k: v[i:i + 97] for k, v in a.items()}, {k: v[i:i + 97] for k, v in b.items()})
    assert online.result() == whole
    return whole


def test_deviation_flag_names_its_cause() -> None:
    a, b = series(), series()
    a["tip_position"] = a["tip_position"] + np.where(a["t"][:, None] > 0.6, [0.01, 0, 0], [0, 0, 0])
    a["manipulability"] = np.full(a["t"].size, 0.05)
    a["contacts"] = np.zeros(a["t"].size, dtype=int)
    b["contacts"] = np.zeros(b["t"].size, dtype=int)
    d = deviation(a, b)
    assert d["main_task_deviation_m"] == pytest.approx(0.01) and d["main_task_flag"] == "posture"
    assert d["main_task_deviation_t"] == pytest.approx(0.601)
    a["fallback_ticks"] = np.cumsum(a["t"] > 0.55)
    assert deviation(a, b)["main_task_flag"] == "fallback"
    b["manipulability"] = np.full(b["t"].size, 0.01)  # the baseline's posture may be the singular one
    assert deviation(a, b)["main_task_flag"] == "singular posture"
    a["manipulability"][:] = 0.01
    assert deviation(a, b)["main_task_flag"] == "singular posture"
    b["speed_guarded"] = np.zeros(b["t"].size, dtype=bool)
    b["speed_guarded"][580] = True
    assert deviation(a, b)["main_task_flag"] == "speed guard"
    b["contacts"][550] = 1
    assert deviation(a, b)["main_task_flag"] == "contact"
    a["tip_position"] = b["tip_position"] + [0.004, 0, 0]  # below 5 mm: no flag
    assert deviation(a, b)["main_task_flag"] is None


@pytest.mark.parametrize("chunk", [1, 7, 100, 333])
def test_online_metrics_in_chunks_equal_the_whole_series(chunk: int) -> None:
    """EpisodeMetrics fed in chunks (runs, argmins, differences and final values across their boundaries)
    gives compute_metrics' answer for the whole series, and ContactEvents contact_list's."""
    from nscbf.metrics import EpisodeMetrics
    from nscbf.severity import ContactEvents, contact_list

    rng = np.random.default_rng(4)
    s = series()
    n = s["t"].size
    s.update({"k_n": np.full(n, 10.0), "d_n": np.full(n, 2.0), "dk_n": np.where(s["qp_active"], -3.0, 0.0),
              "dd_n": np.where(s["qp_active"], 1.0, 0.0), "demanding": s["qp_active"] & (s["t"] < 0.15),
              "fallback_ticks": np.cumsum(s["qp_infeasible"]), "manipulability": rng.uniform(0.05, 0.1, n)})
    s["qd"] = s["qd"] * np.where((s["t"] > 0.25) & (s["t"] < 0.3), 3.0, 1.0)[:, None]  # a speed violation
    pairs = np.zeros((n, 1, 2), dtype=np.int16)
    pairs[300:310, 0, 1] = 1
    pairs[400:402, 0, :] = 1
    pairs[995:, 0, 0] = 1  # still touching at the end
    s.update({"contact_pairs": pairs, "rel_speed": rng.uniform(0, 1, (n, 1, 2)),
              "closing": s["closing"][:, None, :]})
    kw = dict(a_br=2.0, safety_distance=np.array([0.3, 0.3]), q_mid=np.zeros(7), dt=DT, tank_delta=0.01,
              qd_max=np.full(7, 2.0), parts=["p"], q_min=np.full(7, -0.5), q_max=np.full(7, 0.8))
    whole = compute_metrics(s, **kw)
    online = EpisodeMetrics(**kw)
    events = ContactEvents(["p"], ["hand"], ["a", "b"], DT, robot_mass_kg=18.0)
    for i in range(0, n, chunk):
        part = {k: v[i:i + chunk] for k, v in s.items()}
        online.add(part)
        events.add(part)
    got = online.result()
    assert list(got) == list(whole)
    for key, value in whole.items():
        assert got[key] == (pytest.approx(value, rel=1e-12) if isinstance(value, float) else value), key
    assert whole["speed_reflex_events"] == 1 and whole["qp_active_intervals"][-1][1] == pytest.approx(1.0)
    assert events.result() == contact_list(s, ["p"], ["hand"], ["a", "b"], DT, robot_mass_kg=18.0)
    lst = contact_list(s, ["p"], ["hand"], ["a", "b"], DT, robot_mass_kg=18.0)
    assert [(e["t_start"], e["link"]) for e in lst] == [(0.3, "b"), (0.4, "a"), (0.4, "b"), (0.995, "a")]
    assert lst[-1]["t_end"] == 1.0
