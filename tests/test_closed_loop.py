"""Closed loop in MuJoCo, measured on MuJoCo's true state.

Issue 2: the end effector converges to a fixed reference pose; with the null-space term on, |q - q_mid|
decreases while the end effector stays put. Issue 3 (scenarios/join_boxes.toml, all variants): ns_qp keeps
the true h_min >= 0 with no head-robot contact, no_qp violates the barrier, the end-effector paths of the
variants agree, and the tank stays above delta at every tick."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from nscbf import _native, runner
from nscbf import scenario as scn
from nscbf.metrics import quat_angle

from conftest import REPO, URDF

Q_OFF_MID = [0.6, -0.5, -0.7, -2.0, 0.5, 2.4, 0.3]  # |q - q_mid| ~ 1.3 rad, reachable, inside the limits


def with_controller(sc: scn.Scenario, **settings) -> scn.Scenario:
    """The scenario with these top-level [controller] settings replaced."""
    return dataclasses.replace(sc, controller={**scn._thaw(sc.controller), **settings})


def scenario_file(tmp_path: Path, *, q0, duration: float, task: str, head=(1.5, 1.5, 1.5), name="cl") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(f"""
[scenario]
name = "{name}"
duration = {duration}
seed = 0
[robot]
urdf = "{URDF}"
tip = "panda_hand_tcp"
q0 = {[float(x) for x in q0]}
[task]
waypoints = [{task}]
[head]
radius = 0.1
waypoints = [{{ t = 0.0, position = {list(head)} }}]
[controller]
""")
    return path


def test_fallback_heads_back_to_nominal_where_no_z_meets_the_hard_rows() -> None:
    """any_start episode 913: the head shoves the arm until joint 6 sits on its stop; the least violation
    has left k low and d high (k_n + dk_n 6.25, d_n + dd_n 60.75 Nm/rad, Nms/rad), and from 4.45 s on no z
    in the box that the rate limits allow around it meets the hard rows (a speed row is active on each of
    those ticks), so the least violation's first stage fails on every tick. Holding last tick's z there
    (before 2026-12-25) kept k and d to the end of the episode, 2.4 s after the last demanding row; heading
    back to nominal restores them."""
    from nscbf.campaign import family as fam

    sc = fam.sample(fam.load(REPO / "scenarios" / "families" / "any_start.toml"), 913).scenario
    m = runner.run_variants(sc, ["ns_qp"], None, progress=False, record=False)[0].metrics
    print(f"\nany_start 913: released {m['stiffness_release_t']:.3f} s, restored after {m['stiffness_restore_s']} s")
    assert m["contacts"] > 0 and m["stiffness_release_t"] <= m["duration_s"] - 2.0
    assert m["stiffness_restore_s"] is not None and m["stiffness_restore_s"] <= 2.0
    assert abs(m["k_n_final_ratio"] - 1.0) < 0.01 and abs(m["d_n_final_ratio"] - 1.0) < 0.01


def episode(path: Path, variant: str, out: Path) -> runner.EpisodeResult:
    sc = scn.load(path)
    res = runner.run_episode(sc, variant, out, progress=False)
    assert res.error is None, res.error
    return res


def test_end_effector_converges_to_a_fixed_pose(tmp_path: Path) -> None:
    q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
    tcp = scn.load(scenario_file(tmp_path, q0=q0, duration=0.1, task=""))
    pose0 = np.asarray(scn.load_model(tcp).pose(q0))
    goal = pose0[:3, 3] + [0.06, -0.04, 0.05]
    # rpy of the start orientation plus a small roll: R0 = Rz Ry Rx from the matrix
    r = pose0[:3, :3]
    rpy = [float(np.arctan2(r[2, 1], r[2, 2]) + 0.1), float(-np.arcsin(r[2, 0])), float(np.arctan2(r[1, 0], r[0, 0]))]
    path = scenario_file(tmp_path, q0=q0, duration=3.5,
                         task=f"{{ t = 0.6, position = {goal.tolist()}, rpy = {rpy} }}")
    res = episode(path, "ns_qp", tmp_path)
    s = res.series
    err_p = np.linalg.norm(s["tip_position"] - goal, axis=1)
    err_r = quat_angle(s["tip_quat"], s["ref_quat"][-1])
    early, late = err_p[1000:1500].max(), err_p[3000:].max()
    print(f"\nconvergence: |p - p_goal| max over 1.0-1.5 s {early*1e3:.3f} mm, over 3.0-3.5 s {late*1e3:.3f} mm, "
          f"final {err_p[-1]*1e3:.4f} mm; orientation final {err_r[-1]:.2e} rad")
    assert err_p[0] > 0.08  # the goal is really away from the start
    assert late < early / 4  # the error decays after the reference stops ...
    assert err_p[-1] < 5e-4 and err_r[-1] < 2e-3  # ... to below half a millimetre
    assert res.metrics["task_error_final_m"] == pytest.approx(err_p[-1], abs=1e-12)
    assert res.metrics["contacts"] == 0


def test_null_space_motion_lowers_q_mid_distance_while_tip_stays(tmp_path: Path) -> None:
    # 6 s: the self-motion covers |q - q_D| = 0.9 rad at the spring's 0.2 rad/s, then settles
    path = scenario_file(tmp_path, q0=Q_OFF_MID, duration=6.0, task="")
    out = {v: episode(path, v, tmp_path / v) for v in ("ns_qp", "no_ns")}
    ns = out["ns_qp"].series
    nn = out["no_ns"].series
    q_mid = np.array([0.0, 0.0, 0.0, -1.5708, 0.0, 1.8675, 0.0])  # ../shared/reference/panda.md
    dist_ns = np.linalg.norm(ns["q"] - q_mid, axis=1)
    dist_nn = np.linalg.norm(nn["q"] - q_mid, axis=1)
    moved_ns = np.linalg.norm(ns["tip_position"] - ns["tip_position"][0], axis=1).max()
    turned_ns = quat_angle(ns["tip_quat"], ns["tip_quat"][0]).max()
    moved_nn = np.linalg.norm(nn["tip_position"] - nn["tip_position"][0], axis=1).max()
    to_qd = np.linalg.norm(ns["q"] - ns["q_d"], axis=1)
    print(f"\nnull space: |q - q_mid| {dist_ns[0]:.3f} -> {dist_ns[-1]:.3f} rad (no_ns: -> {dist_nn[-1]:.3f}); "
          f"|q - q_D| {to_qd[0]:.3f} -> {to_qd[-1]:.4f} rad; "
          f"tip moved at most {moved_ns*1e3:.3f} mm / {turned_ns:.2e} rad (no_ns {moved_nn*1e3:.3f} mm)")
    assert dist_ns[-1] < dist_ns[0] - 0.2  # the configuration really moved toward q_mid ...
    assert to_qd[-1] < 0.05 * to_qd[0]  # ... to the optimum q_D of (16) that keeps the pose
    assert np.all(np.diff(dist_ns[::100]) < 1e-3)  # monotonically (at 10 Hz), no overshoot worth the name
    assert abs(dist_nn[-1] - dist_nn[0]) < 0.05  # without null-space torque it does not
    assert moved_ns < 2e-3 and turned_ns < 5e-3


# ---- issue 3: join_boxes ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def join_boxes(tmp_path_factory) -> dict[str, runner.EpisodeResult]:
    out = tmp_path_factory.mktemp("join_boxes")
    results = runner.run(REPO / "scenarios" / "join_boxes.toml", "all", out, progress=False)
    return {r.variant: r for r in results}


def test_join_boxes_ns_qp_is_safe(join_boxes) -> None:
    m = join_boxes["ns_qp"].metrics
    print(f"\nns_qp: h_min {m['h_min']:.4f} at {m['h_min_t']:.3f} s, D_min {m['d_min_m']:.4f} m, "
          f"TTC {m['ttc_s']}, active {m['qp_active_intervals']}, infeasible {m['qp_infeasible_ticks']}")
    assert join_boxes["ns_qp"].error is None
    assert m["h_min"] >= 0
    assert m["contacts"] == 0
    assert m["qp_active_ticks"] > 0  # the QP had to act: the scenario is not trivially safe


def test_join_boxes_no_qp_violates(join_boxes) -> None:
    m = join_boxes["no_qp"].metrics
    print(f"\nno_qp: h_min {m['h_min']:.4f} at {m['h_min_t']:.3f} s, surface min {m['d_surface_min_m']:.4f} m")
    sc = scn.load(REPO / "scenarios" / "join_boxes.toml")
    d_s = np.array([c["radius"] for c in scn.load_model(sc).capsules()]) + sc.head.radius
    inside = join_boxes["no_qp"].series["centre"] < d_s[None, :]
    assert m["h_min"] < 0 or inside.any()


def test_join_boxes_main_task_is_not_perturbed(join_boxes) -> None:
    for v in ("ns_qp", "no_ns"):
        m = join_boxes[v].metrics
        print(f"\n{v} vs no_qp: {m['main_task_deviation_m']*1e3:.4f} mm, {m['main_task_deviation_rad']:.2e} rad")
    # The variation of k_n and d_n is a null-space torque, and the task feedforward (default) makes the task
    # error's dynamics the same in every posture: the tip path of ns_qp is no_qp's to a few hundredths of a
    # millimetre over the whole episode (measured 0.009 mm; 2.2 mm without the feedforward, see the next test).
    ns, base = join_boxes["ns_qp"].series, join_boxes["no_qp"].series
    assert ns["demanding"].sum() > 500  # the rows did demand a variation: the comparison is not vacuous
    dp = np.linalg.norm(ns["tip_position"] - base["tip_position"], axis=1)
    print(f"while rows demand: {dp[ns['demanding']].max() * 1e3:.4f} mm")
    assert join_boxes["ns_qp"].metrics["main_task_deviation_m"] <= 1e-4
    assert join_boxes["ns_qp"].metrics["main_task_deviation_rad"] <= 1e-3
    # the tracking itself: the task error stays below 0.1 mm while the reference moves 12 cm and presses down
    assert join_boxes["no_qp"].metrics["task_error_max_m"] <= 1e-4


def test_task_feedforward_removes_the_posture_effect(join_boxes) -> None:
    """The same episode pair with the paper's (14) alone (task_feedforward = false): the tip lags the
    moving reference by a posture-dependent amount, so the elbow's yielding shows at the tip."""
    sc = scn.load(REPO / "scenarios" / "join_boxes.toml")
    off = with_controller(sc, task_feedforward=False)
    res = {r.variant: r for r in runner.run_variants(off, ["no_qp", "ns_qp"], None, progress=False, record=False)}
    dev_off = res["ns_qp"].metrics["main_task_deviation_m"]
    dev_on = join_boxes["ns_qp"].metrics["main_task_deviation_m"]
    print(f"\ndeviation against no_qp: {dev_off * 1e3:.3f} mm without, {dev_on * 1e3:.4f} mm with the feedforward")
    assert dev_off > 1e-3 and dev_on < dev_off / 20
    # the safety outcome does not depend on it: same h_min to 0.01 m/s
    assert abs(res["ns_qp"].metrics["h_min"] - join_boxes["ns_qp"].metrics["h_min"]) < 0.01


def test_fallback_look_ahead_keeps_a_self_motion_that_carries_a_link_away(tmp_path: Path) -> None:
    """assembly_cell episode 962 (no contact): the head leans toward the upper arm while the self-motion
    is carrying panda_link4 away; the one-tick least violation (fallback_horizon = 0) drops k_n to its floor
    for a sliver of the shoulder row's dh/dt, stops that motion, and ends less safe than constant stiffness
    (in MuJoCo's true state, h_min and D_min below no_qp's). With the look-ahead (the default) it heads back
    to nominal where that is predicted safer: h_min and D_min at no_qp's or better, and /safety names those
    ticks' fallback "nominal". At the self-motion's speed of the day the look-ahead was made for, 0.5 rad/s:
    at the default 0.2 rad/s the spring carries the link away slowly enough that stopping it costs little
    here (the one-tick rule's h_min -0.196 against no_qp's -0.222)."""
    from nscbf.campaign import family as fam
    from nscbf.recording import read_recording

    sc = fam.sample(fam.load(REPO / "scenarios" / "families" / "assembly_cell.toml"), 962).scenario
    sc = with_controller(sc, nullspace_velocity_limit=0.5)
    res = {"no_qp": runner.run_variants(sc, ["no_qp"], None, progress=False, record=False)[0].metrics}
    recorded = runner.run_episode(sc, "ns_qp", tmp_path, progress=False)
    assert recorded.error is None, recorded.error
    res["ns_qp"] = recorded.metrics
    fallback = read_recording(recorded.mcap_path).topics["/safety"].fields["fallback"]
    n_back, n_least = sum(f == "nominal" for f in fallback), sum(f == "least_violation" for f in fallback)
    ctl = scn._thaw(sc.controller)
    ctl.setdefault("safety", {})["fallback_horizon"] = 0.0
    one_tick = dataclasses.replace(sc, controller=ctl)
    myopic = runner.run_variants(one_tick, ["ns_qp"], None, progress=False, record=False)[0].metrics
    a, b = res["ns_qp"], res["no_qp"]
    print(f"\nh_min: no_qp {b['h_min']:.3f}, ns_qp {a['h_min']:.3f} with the look-ahead, {myopic['h_min']:.3f} without; "
          f"D_min {b['d_min_m']:.4f}, {a['d_min_m']:.4f}, {myopic['d_min_m']:.4f} m")
    for m in (a, b, myopic):
        assert m["contacts"] == 0
    assert myopic["h_min"] < b["h_min"] - 0.1 and myopic["d_min_m"] < b["d_min_m"] - 0.002
    assert a["h_min"] >= b["h_min"] - 0.001 and a["d_min_m"] >= b["d_min_m"] - 0.001
    # both kinds of fallback tick occur, and they are all the fallback ticks there are
    assert n_back > 0 and n_least > 0 and n_back + n_least == a["fallback_ticks"]


def test_speed_guard_holds_qd_max_through_a_near_singular_posture() -> None:
    """assembly_cell episode 981: its random task takes ns_qp's arm through a near-singular posture, where
    tracking the reference asks more joint speed than the Panda has (docs/soundness.md). With the joint speed guard (default) no joint of either variant exceeds the guard's 0.95 qd_max
    beyond the 1 kHz steps; without it ns_qp passes qd_max, so the case exercises the guard. At the
    self-motion's 0.5 rad/s of the day it was found: at the default 0.2 rad/s this arm no longer reaches
    that posture at speed (0.42 qd_max without the guard)."""
    from nscbf.campaign import family as fam

    sc = fam.sample(fam.load(REPO / "scenarios" / "families" / "assembly_cell.toml"), 981).scenario
    sc = with_controller(sc, nullspace_velocity_limit=0.5)
    res = {r.variant: r.metrics for r in runner.run_variants(sc, ["no_qp", "ns_qp"], None, progress=False,
                                                              record=False)}
    off = with_controller(sc, speed_guard=False)
    unguarded = runner.run_variants(off, ["ns_qp"], None, progress=False, record=False)[0].metrics
    print(f"\nqd / qd_max: ns_qp {res['ns_qp']['qd_limit_ratio_max']:.3f}, no_qp {res['no_qp']['qd_limit_ratio_max']:.3f}, "
          f"ns_qp without the guard {unguarded['qd_limit_ratio_max']:.3f}")
    assert unguarded["qd_limit_ratio_max"] > 1.0 and unguarded["speed_guard_ticks"] == 0
    assert res["ns_qp"]["speed_guard_ticks"] > 0
    for m in res.values():
        assert m["contacts"] == 0
        assert m["qd_limit_ratio_max"] <= 0.95 * 1.01


def without_and_with(sc: scn.Scenario, **off) -> tuple[dict, dict[str, dict]]:
    """no_qp's metrics with the [controller] settings `off` (a bound switched off), and both variants'
    with the scenario's own, by variant."""
    lifted = with_controller(sc, **off)
    without = runner.run_variants(lifted, ["no_qp"], None, progress=False, record=False)[0].metrics
    return without, {r.variant: r.metrics for r in runner.run_variants(sc, ["no_qp", "ns_qp"], None, progress=False,
                                                                       record=False)}


def test_speed_guard_holds_the_tip_speed_toward_a_far_reference(tmp_path: Path) -> None:
    """A waypoint 0.52 m away (up, back and sideways, clear of the table) reached in 0.1 s with a stiffer
    task (1500 N/m, as a user may set it) and the task spring's saturation off (it alone would keep the
    tip slow here; the guard must hold whatever the laws ask): in MuJoCo (the tip speed of its true tip
    positions) the joints' speeds add up to more than the Panda's 1.7 m/s without the tip's bound; with it
    (the default) the tip stays within the guard's 0.95 x 1.7 m/s and every joint within 0.95 qd_max, in
    both variants, and the tip still arrives."""
    q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
    probe = scn.load(scenario_file(tmp_path, q0=q0, duration=0.1, task=""))
    goal = np.asarray(scn.load_model(probe).pose(q0))[:3, 3] + [-0.3, 0.3, 0.3]
    path = scenario_file(tmp_path, q0=q0, duration=2.0, task=f"{{ t = 0.1, position = {goal.tolist()} }}", name="far")
    path.write_text(path.read_text().replace("[controller]\n", "[controller]\ncartesian_stiffness = [1500.0, 1500.0, 1500.0, 50.0, 50.0, 50.0]\n"
                                                   + NO_TASK_SATURATION))
    sc = scn.load(path)
    unbounded, res = without_and_with(sc, tip_speed_max=1e3)
    print(f"\ntip speed: {unbounded['tip_speed_max_m_s']:.2f} m/s without the tip's bound, "
          + ", ".join(f"{v} {m['tip_speed_max_m_s']:.3f} m/s" for v, m in res.items()) + " with it")
    assert unbounded["tip_speed_max_m_s"] > 1.7
    for m in res.values():
        assert m["contacts"] == 0 and m["speed_guard_ticks"] > 0
        assert m["tip_speed_max_m_s"] <= 0.95 * 1.7 * 1.01
        assert m["qd_limit_ratio_max"] <= 0.95 * 1.01
        assert m["task_error_final_m"] < 0.005


def test_task_spring_saturation_bounds_the_return_from_a_large_error(tmp_path: Path) -> None:
    """The reference steps 0.32 m away at the start and stays there (an arm shoved far off its task sees
    the same): in MuJoCo (the tip speed of its true tip positions) the saturated task spring brings the tip
    back at the default 0.5 m/s at most, in both variants, and it arrives; with the linear spring of (14)
    (the saturation off) it comes back at more than twice that. The recording's /controller says when the
    spring was saturated."""
    from nscbf.recording import read_recording

    q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
    probe = scn.load(scenario_file(tmp_path, q0=q0, duration=0.1, task=""))
    goal = np.asarray(scn.load_model(probe).pose(q0))[:3, 3] + [-0.2, 0.2, 0.15]
    path = scenario_file(tmp_path, q0=q0, duration=2.5, task=f"{{ t = 0.001, position = {goal.tolist()} }}", name="step")
    sc = scn.load(path)
    fast, res = without_and_with(sc, task_velocity_limit=1e6, task_angular_velocity_limit=1e6)
    print(f"\ntip speed back from 0.32 m: {fast['tip_speed_max_m_s']:.3f} m/s with the linear spring, "
          + ", ".join(f"{v} {m['tip_speed_max_m_s']:.3f} m/s" for v, m in res.items()) + " saturated")
    assert fast["tip_speed_max_m_s"] > 2 * 0.5
    for m in res.values():
        assert m["contacts"] == 0 and m["tip_speed_max_m_s"] <= 0.5 * 1.01
        assert m["task_error_final_m"] < 1e-3
    rec = episode(path, "ns_qp", tmp_path / "rec")
    ctl = read_recording(rec.mcap_path).topics["/controller"].fields
    flags, err = np.asarray(ctl["task_spring_saturated"], dtype=bool), np.asarray(ctl["task_error_norm_m"])
    # saturated exactly while the (true) error is beyond 0.5 m/s x 100 / 600 (the recording keeps the
    # error to plotting precision: ticks within 1 mm of the threshold are not compared); the reference
    # starts at the start pose, so the first tick has no error
    x_s = 0.5 * 100.0 / 600.0
    assert not flags[0] and flags[1] and not flags[-1]
    clear = np.abs(err - x_s) > 1e-3
    assert clear.sum() > 0.9 * len(err) and np.array_equal(flags[clear], err[clear] > x_s)


def test_q_d_inside_the_joint_limits_keeps_a_flipped_wrist_on_its_task(tmp_path: Path) -> None:
    """The start of the any-start family's episode 270 (docs/soundness.md), holding its pose with no one
    near: (16)'s q_D puts joint 6 at 3.94 rad, past its 3.75 limit, and its spring pushes the wrist into the
    stop; the guard brakes joint 6 and the task gives way (hundreds of mm). With q_D kept 0.1 rad inside
    the limits (the default) the pose is held and no joint comes near its stop, in both variants."""
    q0 = [-0.49413225891530166, -0.9486482695032408, 1.4163436359351227, -2.387352577649919,
          1.2200493468404359, 3.62557677892941, 2.4872560826384706]
    sc = scn.load(scenario_file(tmp_path, q0=q0, duration=3.0, task="", name="flipped_wrist"))
    paper, res = without_and_with(sc, q_desired={"within_limits": False})
    print(f"\nflipped wrist: task error max {1e3 * paper['task_error_max_m']:.0f} mm with (16)'s q_D, "
          + ", ".join(f"{v} {1e3 * m['task_error_max_m']:.3f} mm" for v, m in res.items()) + " inside the limits")
    assert paper["task_error_max_m"] > 0.1 and paper["speed_guard_ticks"] > 0
    for m in res.values():
        assert m["contacts"] == 0 and m["task_error_max_m"] < 1e-3 and m["speed_guard_ticks"] == 0
        assert m["qd_limit_ratio_max"] < 0.5 and m["q_limit_margin_min_rad"] > 0.05


NO_TASK_SATURATION = "task_velocity_limit = 1e6\ntask_angular_velocity_limit = 1e6\n"


def hand_turn_scenario(tmp_path: Path, at: float = 0.5, angle: float = 2.4) -> Path:
    """The hand turned `angle` rad about its axis by t = `at` s; at 2.4 rad joint 7 (at 0.8 rad, limit
    2.8973) would have to pass its limit."""
    q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
    probe = scn.load(scenario_file(tmp_path, q0=q0, duration=0.1, task=""))
    pose0 = np.asarray(scn.load_model(probe).pose(q0))
    c, s = np.cos(angle), np.sin(angle)
    r = pose0[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    rpy = [float(np.arctan2(r[2, 1], r[2, 2])), float(-np.arcsin(r[2, 0])), float(np.arctan2(r[1, 0], r[0, 0]))]
    return scenario_file(tmp_path, q0=q0, duration=at + 2.5, name="turn",
                         task=f"{{ t = {at}, position = {pose0[:3, 3].tolist()}, rpy = {rpy} }}")


def test_speed_guard_keeps_the_joints_off_their_mechanical_stops(tmp_path: Path) -> None:
    """The hand turned 2.4 rad about its axis (hand_turn_scenario). In MuJoCo (its true joint positions,
    whose limits are the plant's stops) the unguarded command drives joint 7 into the stop, which `nscbf
    run` warns about; with the guard (the default) every joint stays the margin (0.03 rad) inside its
    limits, within 0.95 qd_max."""
    from nscbf.cli import episode_warnings

    path = hand_turn_scenario(tmp_path)
    sc = scn.load(path)
    off = with_controller(sc, speed_guard=False)
    unguarded = runner.run_variants(off, ["no_qp"], None, progress=False, record=False)[0].metrics
    guarded = runner.run_variants(sc, ["no_qp"], None, progress=False, record=False)[0].metrics
    print(f"\nclosest approach to a joint limit: {unguarded['q_limit_margin_min_rad']:.4f} rad unguarded, "
          f"{guarded['q_limit_margin_min_rad']:.4f} rad guarded")
    assert unguarded["q_limit_violation_ticks"] > 0 and unguarded["q_limit_margin_min_rad"] < 0
    assert any("beyond its position limit" in w for w in episode_warnings(unguarded))
    assert guarded["q_limit_violation_ticks"] == 0 and guarded["q_limit_margin_min_rad"] >= 0.03 - 0.005
    assert not any("beyond its position limit" in w for w in episode_warnings(guarded))
    assert guarded["qd_limit_ratio_max"] <= 0.95 * 1.01 and guarded["contacts"] == 0


def test_speed_guard_anticipates_the_torque_rate_limit(tmp_path: Path) -> None:
    """The hand turned 2.4 rad within 0.2 s at default settings: braking the shoulder (joint 1, the
    heaviest) needs more torque change than 1 Nm per tick allows, so a guard that bounds only the
    acceleration let it reach 1.05 x qd_max in MuJoCo. Each joint's acceleration is also bounded by what
    half the rate limit can take back before the limit: every joint stays within qd_max."""
    sc = scn.load(hand_turn_scenario(tmp_path, at=0.2))
    m = runner.run_variants(sc, ["no_qp"], None, progress=False, record=False)[0].metrics
    print(f"\n|qd| / qd_max: {m['qd_limit_ratio_max']:.3f}")
    assert m["speed_guard_ticks"] > 0 and m["contacts"] == 0
    assert m["qd_limit_ratio_max"] <= 1.0 and m["qd_limit_violation_ticks"] == 0
    assert m["q_limit_violation_ticks"] == 0


def test_speed_guard_holds_the_tip_rotation_in_a_fast_hand_turn(tmp_path: Path) -> None:
    """The hand turned 1.5 rad (within joint 7's range) within 0.2 s (hand_turn_scenario): in MuJoCo (the
    turn rate of its true tip orientations) the Cartesian impedance turns the tip faster than the Panda's
    2.5 rad/s without the rotational bound; with it (the default) the tip turns within the guard's 0.95 x
    2.5 rad/s, in both variants, every joint within qd_max and off its stops, and the hand still arrives.
    The task spring's saturation is off: the guard must hold whatever the laws ask."""
    path = hand_turn_scenario(tmp_path, at=0.2, angle=1.5)
    path.write_text(path.read_text().replace("[controller]\n", "[controller]\n" + NO_TASK_SATURATION))
    sc = scn.load(path)
    unbounded, res = without_and_with(sc, tip_angular_speed_max=1e3)
    print(f"\ntip turn rate: {unbounded['tip_angular_speed_max_rad_s']:.2f} rad/s without the bound, "
          + ", ".join(f"{v} {m['tip_angular_speed_max_rad_s']:.3f} rad/s" for v, m in res.items()) + " with it")
    assert unbounded["tip_angular_speed_max_rad_s"] > 2.5 and unbounded["tip_angular_speed_violation_ticks"] > 0
    for m in res.values():
        assert m["contacts"] == 0 and m["speed_guard_ticks"] > 0
        assert m["tip_angular_speed_max_rad_s"] <= 0.95 * 2.5 * 1.01 and m["tip_angular_speed_violation_ticks"] == 0
        assert m["qd_limit_ratio_max"] <= 1.0 and m["q_limit_violation_ticks"] == 0
        assert m["task_error_final_rad"] < 0.01 and m["task_error_final_m"] < 0.005


@pytest.mark.parametrize("reflex", ["log", "stop"])
def test_position_reflex_is_logged_and_can_stop(tmp_path: Path, reflex: str) -> None:
    """The unguarded hand turn, slow enough (over 3 s) that no joint exceeds its speed limit, with `[plant]
    reflex`: the plant logs joint 7 entering its stop on /log (read back from the recording), and "stop"
    ends the episode there with the reflex's error."""
    from nscbf.recording import read_recording

    sc = scn.load(hand_turn_scenario(tmp_path, at=3.0))
    sc = dataclasses.replace(with_controller(sc, speed_guard=False), plant=dataclasses.replace(sc.plant, reflex=reflex))
    res = runner.run_episode(sc, "no_qp", tmp_path / "out", progress=False)
    rec = read_recording(next((tmp_path / "out").glob("*.mcap")))
    entries = [e for e in rec.log if "joint position limit: panda_joint7" in e.message]
    assert entries and "mechanical stop" in entries[0].message
    if reflex == "stop":
        assert res.error is not None and "joint position limit: panda_joint7" in res.error
        assert 'plant.reflex = "stop"' in res.error
        assert res.metrics["q_limit_violation_ticks"] == 1  # it ended at the first tick beyond the limit
    else:
        assert res.error is None and res.metrics["q_limit_violation_ticks"] > 1
        assert res.metrics["qd_limit_violation_ticks"] == 0  # the position reflex, not the speed one


def test_join_boxes_tank_stays_above_delta(join_boxes) -> None:
    res = join_boxes["ns_qp"]
    sc = scn.load(REPO / "scenarios" / "join_boxes.toml")
    controller = scn.make_controller(sc, scn.load_model(sc), "ns_qp")
    delta = runner.controller_settings(controller)["safety"]["tank"]["delta"]
    assert np.all(res.series["tank"] >= delta)
    assert res.metrics["tank_min"] >= delta


def test_fast_null_space_at_small_inertia_stays_stable(tmp_path) -> None:
    """stress_near_base starting while the null space still swings (M_N down to ~0.02 kg m^2), with the
    Panda's 1000 Nm/s rate limit. Two bounds keep it stable (docs/safety.md): the applied damping stays
    below damping_step_limit * M_N / dt (without it the QP's d = 195 gave d dt / M_N = 11 and 11.8 rad/s),
    and z changes only as fast as the rate-limited torques can follow (without it the one-tick shutdown
    rang up to |qd| = 19 qd_max). Measured: |qd| <= 0.47 qd_max, no torque saturation."""
    text = (REPO / "scenarios" / "stress_near_base.toml").read_text()
    text = text.replace('"../models/panda.urdf"', f'"{URDF}"')
    lines = [("q0 = [1.3583, 0.1873, -1.4033, -2.0957, 0.2165, 2.1167, 0.6296]" if ln.startswith("q0 =") else ln)
             for ln in text.splitlines()]
    path = tmp_path / "near_base_swinging.toml"
    path.write_text("\n".join(lines) + "\n")
    sc = scn.load(path)
    model = scn.load_model(sc)
    controller = scn.make_controller(sc, model, "ns_qp")
    limit = float(runner.controller_settings(controller)["safety"]["damping_step_limit"])
    res = runner.run_episode(sc, "ns_qp", tmp_path / "out", progress=False)
    assert res.error is None
    from nscbf.recording import read_recording

    rec = read_recording(res.mcap_path)
    d_applied, m_n = rec["/safety"]["d_applied"], rec["/controller"]["m_n"]
    n = min(len(d_applied), len(m_n))
    assert np.min(m_n[:n]) < 0.03  # the case the bounds are for
    # m_n and d_applied are plot signals, recorded with PLOT_MANTISSA_BITS mantissa bits (relative error
    # < 2^-(bits + 1) each, docs/recording.md): their ratio is off by at most about twice that
    assert np.all(d_applied[:n] * sc.dt / m_n[:n] <= limit * (1 + 2.0 ** -(_native.PLOT_MANTISSA_BITS - 1)))
    assert res.metrics["qp_infeasible_ticks"] > 0  # the fallback is exercised too
    assert res.metrics["qd_limit_ratio_max"] < 1.0
    assert res.metrics["torque_saturation_ticks"] == 0
