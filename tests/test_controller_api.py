"""The Controller binding: settings errors name the key, bad arguments name the argument, and a step
always returns a finite torque within the torque and torque-rate limits."""

import re

import numpy as np
import pytest

from nscbf import Controller, _native

Q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])


def quat_wxyz(r):
    """[w, x, y, z] of a rotation matrix (trace > -1 branch suffices for the poses used here)."""
    w = np.sqrt(max(1e-12, 1 + np.trace(r))) / 2
    return np.array([w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w)])


def reference(model, q):
    pose = model.pose(q)
    return pose[:3, 3].copy(), quat_wxyz(pose[:3, :3])


def step(c, model, t=0.0, q=Q0, qd=None, obstacles=None, **over):
    p, quat = reference(model, Q0)
    args = dict(
        t=t, q=q, qd=np.zeros(7) if qd is None else qd, ref_position=p, ref_quat=quat,
        ref_linear_velocity=np.zeros(3), ref_angular_velocity=np.zeros(3),
        obstacles=np.zeros((0, 7)) if obstacles is None else obstacles,
    )
    args.update(over)
    return c.step(**args)


@pytest.mark.parametrize(
    "settings, key",
    [
        ({"nullspace_stifness": 1.0}, "controller.nullspace_stifness"),
        ({"nullspace_stiffness": -1.0}, "controller.nullspace_stiffness"),
        ({"nullspace_damping": "high"}, "controller.nullspace_damping"),
        ({"nullspace_stiffness": float("nan")}, "controller.nullspace_stiffness"),
        ({"cartesian_stiffness": [600.0, 600.0, 600.0]}, "controller.cartesian_stiffness"),
        ({"cartesian_damping": [1, 1, 1, -1, 1, 1]}, "controller.cartesian_damping[3]"),
        ({"q_desired": {"tolerance": 0.0}}, "controller.q_desired.tolerance"),
        ({"q_desired": {"iterations": 3}}, "controller.q_desired.iterations"),
        ({"torque_limit_scale": 2.0}, "controller.torque_limit_scale"),
        ({"variant": "ns-qp"}, "controller.variant"),
        ({"safety": {"a_br": -1.0}}, "controller.safety.a_br"),
    ],
)
def test_bad_settings_name_the_key(model, settings, key):
    with pytest.raises(ValueError, match="^" + re.escape(key) + ":"):
        Controller(model, settings)


def test_settings_arrive(model):
    assert Controller(model, {}).variant == "ns_qp"
    c = Controller(model, {"variant": "no_ns", "nullspace_stiffness": 20})
    assert c.variant == "no_ns"
    c.reset(Q0)
    step(c, model)
    tel = c.telemetry()
    assert tel["k_n"] == 20.0
    assert tel["k_n_applied"] == 0.0 and np.all(np.array(tel["tau_ns"]) == 0.0)
    with pytest.raises(ValueError, match="^dt"):
        Controller(model, {}, dt=0.0)


def test_bad_arguments_name_the_argument(model):
    c = Controller(model, {})
    c.reset(Q0)
    with pytest.raises(ValueError, match="^q:"):
        step(c, model, q=np.zeros(6))
    with pytest.raises(ValueError, match="^qd:"):
        step(c, model, qd=np.array([0, 0, np.nan, 0, 0, 0, 0.0]))
    with pytest.raises(ValueError, match="^t:"):
        step(c, model, t=float("inf"))
    with pytest.raises(ValueError, match="^ref_quat:"):
        step(c, model, ref_quat=np.zeros(4))
    with pytest.raises(ValueError, match="^ref_position:"):
        step(c, model, ref_position=np.array([0.3, np.inf, 0.5]))
    with pytest.raises(ValueError, match="^ref_angular_velocity:"):
        step(c, model, ref_angular_velocity=np.zeros(4))
    with pytest.raises(ValueError, match="^obstacles:"):
        step(c, model, obstacles=np.zeros((1, 6)))
    with pytest.raises(ValueError, match="^obstacles:"):
        step(c, model, obstacles=np.array([[0.5, 0.0, 0.5, 0.0, 0.0, np.nan, 0.1]]))
    with pytest.raises(ValueError, match="^obstacles:"):
        step(c, model, obstacles=np.array([[0.5, 0.0, 0.5, 0.0, 0.0, 0.0, -0.1]]))
    with pytest.raises(ValueError, match="^obstacles:"):
        step(c, model, obstacles=np.tile([0.5, 0.0, 0.5, 0.0, 0.0, 0.0, 0.1], (33, 1)))
    with pytest.raises(ValueError, match="^q:"):
        c.reset(np.full(7, np.nan))
    # After all the rejected calls the controller still works.
    assert np.all(np.isfinite(step(c, model)))


@pytest.mark.parametrize("variant", ["ns_qp", "no_qp", "no_ns"])
def test_step_is_finite_and_within_limits(model, variant):
    """Held on a reference 0.3 m away with a head nearby: saturation and rate limiting must both act."""
    c = Controller(model, {"variant": variant})
    c.reset(Q0)
    last = model.gravity(Q0)  # the first command is rate-limited against G(q0)
    p, quat = reference(model, Q0)
    head = np.array([[p[0] + 0.2, p[1] - 0.3, p[2], 0.0, 0.3, 0.0, 0.1]])
    rng = np.random.default_rng(15)
    saturated = rate_limited = 0
    for k in range(300):
        q = Q0 + 0.05 * rng.standard_normal(7)
        qd = 0.5 * rng.standard_normal(7)
        tau = step(c, model, t=k * 1e-3, q=q, qd=qd, obstacles=head, ref_position=p + [0.3, 0.0, 0.0])
        assert tau.shape == (7,) and np.all(np.isfinite(tau))
        assert np.all(np.abs(tau) <= model.tau_max + 1e-12)
        assert np.all(np.abs(tau - last) <= 1000.0 * 1e-3 + 1e-9)
        tel = c.telemetry()
        np.testing.assert_array_equal(tel["tau"], tau)
        saturated += tel["torque_saturated"]
        rate_limited += tel["rate_limited"]
        last = tau
    assert saturated > 0 and rate_limited > 0
    for key in ("task_error", "z_dq", "v_n", "k_n", "d_n", "q_d", "q_mid_dist", "dk_n", "dd_n", "h_min", "tank"):
        assert key in tel, key
    assert len(tel["task_error"]) == 6 and len(tel["q_d"]) == 7


def test_barrier_rows_of_the_last_tick_are_the_rows_at_that_state(model):
    """`barrier_rows(controller)` gives the rows of the tick just taken: the state-dependent parts equal
    `barrier_rows_at` at the same (q, qd, obstacles) and settings (an evaluation without controller
    state), the null-space columns are the controller's (non-zero), and the rows are obstacle-major."""
    settings = {"safety": {"a_br": 2.0, "gamma": 3.0}}
    c = Controller(model, settings)
    c.reset(Q0)
    qd = np.array([0.1, -0.2, 0.15, 0.1, -0.1, 0.2, 0.05])
    tip = model.pose(Q0)[:3, 3]
    # two heads, one near the elbow's side of the tip, one farther, both moving
    obstacles = np.array([[tip[0] + 0.25, tip[1] + 0.2, tip[2] + 0.25, -0.3, 0.0, 0.0, 0.1],
                          [tip[0] - 0.4, tip[1] - 0.3, tip[2] + 0.4, 0.0, 0.2, -0.1, 0.15]])
    step(c, model, q=Q0, qd=np.zeros(7), obstacles=obstacles)
    q1 = Q0 + 0.001 * qd
    step(c, model, t=0.001, q=q1, qd=qd, obstacles=obstacles)  # the rows must be this tick's, not the first's
    live = _native.barrier_rows(c)
    fresh = _native.barrier_rows_at(model, q1, qd, obstacles, settings["safety"])
    stale = _native.barrier_rows_at(model, Q0, np.zeros(7), obstacles, settings["safety"])
    assert not np.allclose(stale["d_dot"], fresh["d_dot"])  # the two ticks are told apart
    n_caps = len(model.capsules())
    assert len(live["h"]) == 2 * n_caps
    assert list(live["obstacle"]) == [o for o in range(2) for _ in range(n_caps)]
    assert list(live["capsule"]) == list(range(n_caps)) * 2
    for key in ("h", "d", "gap", "d_dot", "kappa", "b_bf", "A_bf", "rho", "n"):
        assert np.allclose(live[key], fresh[key], rtol=1e-12, atol=1e-12), key
    assert np.all(np.asarray(fresh["A_z"]) == 0.0)
    assert np.any(np.asarray(live["A_z"]) != 0.0)
