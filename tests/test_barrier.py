"""The barrier rows (32)-(33) predict dh/dt on MuJoCo trajectories.

The Panda is simulated in MuJoCo (the harness's plant model, switched to RK4 at 1e-4 s, contacts and joint
limits off so that the only forces are the applied torque, gravity and the rigid-body dynamics) under a
PD torque plus random excitation held constant over 1 ms, while the head moves at constant velocity.
h_i is evaluated by the Rust code (nscbf._native.barrier_rows_at) on the true states; its time
derivative is estimated from the trajectory by central differences at 1e-4 s and 2e-4 s, Richardson-
extrapolated (truncation O(dt^4)), and compared with the row's prediction for the applied input
u = tau - G(q): d_i dh_i/dt = -A_bf u + b_bf - kappa.

Tolerance: RK4 at 1e-4 s has a local error ~1e-16 relative here, the extrapolated difference a
truncation ~dt^4 h^(5)/... that the Rust test measured below 1e-6 of (1 + |dh/dt|); rounding of h (~1e-16)
divided by 1e-4 s gives ~1e-12. So 1e-5 of (1 + |dh/dt|) leaves margin without hiding a modelling error
(the paper's row without the sliding-point term is off by O(1), checked below). Pairs whose closest point
changes regime (interior/end of segment, inside/outside D_s) inside the stencil, or that are within
3 sqrt_floor of the D_s boundary, are skipped: there dh/dt is not differentiable or the floor applies.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from nscbf import _native
from nscbf.plant import Plant

DT = 1e-4          # simulation step (s)
HOLD = 10          # torque held constant for HOLD steps (1 ms, the control period)
HEAD_RADIUS = 0.1


def _sim(urdf_path):
    plant = Plant(urdf_path, HEAD_RADIUS, timestep=DT)
    m = plant.model
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)  # no contacts, no limit forces
    return plant


def _fd_errors(model, urdf_path, settings, seed, episodes=6, holds=30):
    plant = _sim(urdf_path)
    m, d = plant.model, plant.data
    rng = np.random.default_rng(seed)
    errors, skipped = [], 0
    floor = settings.get("sqrt_floor", 1e-2)
    a_br = settings.get("a_br", 1.0)
    clear = (3 * floor) ** 2 / (2 * a_br)
    for _ in range(episodes):
        q0 = model.q_mid + rng.uniform(-0.5, 0.5, 7)
        d.qpos[:] = 0
        d.qvel[:] = 0
        d.qpos[plant.qpos_adr] = q0
        d.qvel[plant.dof_adr] = rng.uniform(-0.5, 0.5, 7)
        d.time = 0.0
        mujoco.mj_forward(m, d)
        head0 = np.array([0.45, 0.0, 0.5]) + rng.uniform(-0.2, 0.2, 3)
        head_v = rng.uniform(-0.4, 0.4, 3)
        target = q0 + rng.uniform(-0.3, 0.3, 7)

        def obstacle(t):
            p = head0 + head_v * t
            return np.array([[*p, *head_v, HEAD_RADIUS]])

        for _ in range(holds):
            q = d.qpos[plant.qpos_adr].copy()
            qd = d.qvel[plant.dof_adr].copy()
            tau = model.gravity(q) + 30.0 * (target - q) - 3.0 * qd + rng.uniform(-5, 5, 7)
            d.qfrc_applied[plant.dof_adr] = tau
            states = []
            for _ in range(HOLD):
                states.append((d.time, d.qpos[plant.qpos_adr].copy(), d.qvel[plant.dof_adr].copy()))
                mujoco.mj_step(m, d)
            # Stencil around the middle of the hold: torque constant over it.
            c = HOLD // 2
            rows = [_native.barrier_rows_at(model, s[1], s[2], obstacle(s[0]), settings) for s in states[c - 2:c + 3]]
            t0, qc, qdc = states[c]
            r0 = rows[2]
            u = tau - model.gravity(qc)
            pred = (-(r0["A_bf"] @ u) + r0["b_bf"] - r0["kappa"]) / r0["d"]
            h = np.array([r["h"] for r in rows])
            c1 = (h[3] - h[1]) / (2 * DT)
            c2 = (h[4] - h[0]) / (4 * DT)
            fd = (4 * c1 - c2) / 3
            for i in range(len(pred)):
                regular = all(
                    r["interior"][i] == r0["interior"][i]
                    and r["inside"][i] == r0["inside"][i]
                    and abs(r["gap"][i]) >= clear
                    for r in rows
                )
                if not regular:
                    skipped += 1
                    continue
                errors.append(abs(fd[i] - pred[i]) / (1 + abs(pred[i])))
    return np.array(errors), skipped


def test_row_predicts_dh_dt_on_mujoco_trajectories(model, urdf_path):
    settings = {"omega": 0.7, "gamma": 5.0}
    err, skipped = _fd_errors(model, urdf_path, settings, seed=3)
    print(f"dh/dt on MuJoCo RK4 trajectories: {err.size} samples ({skipped} skipped), "
          f"max rel. error {err.max():.2e}, median {np.median(err):.2e}")
    assert err.size > 1000
    assert err.max() < 1e-5


def test_row_inside_the_safety_distance(model, urdf_path):
    # A large margin puts most pairs at d < D_s: the signed-root branch must be exact as well.
    settings = {"omega": 0.5, "margin": 0.35}
    err, skipped = _fd_errors(model, urdf_path, settings, seed=4, episodes=4)
    print(f"dh/dt inside D_s: {err.size} samples ({skipped} skipped), max rel. error {err.max():.2e}")
    assert err.size > 500
    assert err.max() < 1e-5


def test_paper_row_without_sliding_term_is_measurably_wrong(model, urdf_path):
    # Oracle sanity: the same comparison detects the missing d'' term of a sliding closest point.
    err, _ = _fd_errors(model, urdf_path, {"sliding_correction": False}, seed=3, episodes=3)
    print(f"without the sliding correction: max rel. error {err.max():.2e}")
    assert err.max() > 1e-2


def test_settings_errors_name_the_key(model):
    obs = np.array([[0.5, 0.0, 0.5, 0, 0, 0, 0.1]])
    with pytest.raises(ValueError, match="a_br"):
        _native.barrier_rows_at(model, model.q_mid, np.zeros(7), obs, {"a_br": -1.0})
    with pytest.raises(ValueError, match="unknown field"):
        _native.barrier_rows_at(model, model.q_mid, np.zeros(7), obs, {"no_such_key": 1.0})
