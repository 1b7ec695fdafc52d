"""The Rust model against independent oracles: Pinocchio and MuJoCo on our URDF, example-robot-data's
Panda URDF for the kinematics, and finite differences for the properties no library gives directly.

Tolerance: |ours - oracle| <= 1e-9 * max(1, |oracle|) elementwise, unless stated."""

import importlib.metadata
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
import pytest

RTOL = 1e-9
N_UNIFORM = 1000
N_NEAR_LIMIT = 300
LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def rel_err(ours: np.ndarray, ref: np.ndarray) -> float:
    """max |a - b| / max(1, |b|), elementwise: <= RTOL is the pass criterion."""
    return float(np.max(np.abs(ours - ref) / np.maximum(1.0, np.abs(ref))))


@pytest.fixture(scope="module")
def states(model):
    """(q, qd) pairs: uniform in the joint limits, then near-limit ones (every joint within 1e-3 of a
    randomly chosen bound), qd uniform up to qd_max."""
    rng = np.random.default_rng(20240607)
    lo, hi, vmax = model.q_min, model.q_max, model.qd_max
    out = []
    for _ in range(N_UNIFORM):
        out.append((rng.uniform(lo, hi), rng.uniform(-vmax, vmax)))
    for _ in range(N_NEAR_LIMIT):
        inset = rng.uniform(0.0, 1e-3, 7)
        q = np.where(rng.random(7) < 0.5, lo + inset, hi - inset)
        out.append((q, rng.uniform(-vmax, vmax)))
    return out


@pytest.fixture(scope="module")
def pin_model(urdf_path):
    m = pin.buildModelFromUrdf(str(urdf_path))
    assert list(m.names)[1:] == [f"panda_joint{i}" for i in range(1, 8)]
    assert np.allclose(m.gravity.linear, [0, 0, -9.81])
    return m


class Worst:
    """Collects the worst relative error per quantity, printed at the end (pytest -s)."""

    def __init__(self, name):
        self.name, self.worst = name, {}

    def add(self, key, ours, ref):
        e = rel_err(np.asarray(ours), np.asarray(ref))
        self.worst[key] = max(self.worst.get(key, 0.0), e)
        assert e <= RTOL, f"{self.name} {key}: relative error {e:.3e}"

    def report(self):
        print(f"\n{self.name} max relative errors: " + ", ".join(f"{k} {v:.2e}" for k, v in self.worst.items()))


def test_against_pinocchio(model, pin_model, states):
    data = pin_model.createData()
    tip = pin_model.getFrameId(model.tip)
    frames = {name: pin_model.getFrameId(name) for name in model.link_names}
    worst = Worst("pinocchio")
    zero = np.zeros(7)
    for k, (q, qd) in enumerate(states):
        pin.forwardKinematics(pin_model, data, q, qd, zero)
        pin.updateFramePlacements(pin_model, data)
        worst.add("tip pose", model.pose(q), data.oMf[tip].homogeneous)
        if k % 10 == 0:
            poses = model.link_poses(q)
            for i, name in enumerate(model.link_names):
                worst.add("frame poses", poses[i], data.oMf[frames[name]].homogeneous)
        acc = pin.getFrameClassicalAcceleration(pin_model, data, tip, LWA).vector
        worst.add("Jdot*qd", model.jdot_qd(q, qd), acc)
        worst.add("J", model.jacobian(q), pin.computeFrameJacobian(pin_model, data, q, tip, LWA))
        if k % 10 == 0:
            hand = frames["panda_hand_tcp"]
            worst.add("J (tcp frame)", model.frame_jacobian(q, "panda_hand_tcp"),
                      pin.computeFrameJacobian(pin_model, data, q, hand, LWA))
        m_pin = pin.crba(pin_model, data, q)
        m_pin = np.triu(m_pin) + np.triu(m_pin, 1).T
        worst.add("M", model.mass_matrix(q), m_pin)
        c_ours = model.coriolis_matrix(q, qd)
        c_pin = pin.computeCoriolisMatrix(pin_model, data, q, qd)
        worst.add("C*qd", c_ours @ qd, c_pin @ qd)
        # Our C is the Christoffel one, as is Pinocchio's construction: the full matrices agree.
        worst.add("C", c_ours, c_pin)
        worst.add("G", model.gravity(q), pin.computeGeneralizedGravity(pin_model, data, q))
        if k % 10 == 0:
            # Independent of Pinocchio's C: for the Christoffel C, d(C(q,qd) qd)/d qd = 2 C.
            _, dtau_dv, _ = pin.computeRNEADerivatives(pin_model, data, q, qd, zero)
            g = pin.computeGeneralizedGravity(pin_model, data, q)
            assert np.allclose(pin.rnea(pin_model, data, q, qd, zero) - g, c_pin @ qd, atol=1e-9)
            worst.add("C vs dRNEA/dqd / 2", c_ours, 0.5 * dtau_dv)
    worst.report()


@pytest.fixture(scope="module")
def mj(urdf_path):
    spec = mujoco.MjSpec.from_file(str(urdf_path))
    spec.compiler.fusestatic = False
    m = spec.compile()
    # The oracle must carry exactly our dynamics: the URDF import adds no damping, armature or friction.
    for field in (m.dof_damping, m.dof_armature, m.dof_frictionloss):
        assert np.all(field == 0.0)
    assert np.allclose(m.opt.gravity, [0, 0, -9.81])
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, i) for i in range(m.njnt)]
    assert names == [f"panda_joint{i}" for i in range(1, 8)]
    return m


def test_against_mujoco(model, mj, states):
    d = mujoco.MjData(mj)
    worst = Worst("mujoco")
    body = {name: mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, name) for name in model.link_names}
    assert all(i >= 0 for i in body.values()), "fusestatic must keep every frame as a body"
    full = np.zeros((7, 7))
    jacp, jacr = np.zeros((3, 7)), np.zeros((3, 7))
    for k, (q, qd) in enumerate(states):
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(mj, d)
        mujoco.mj_fullM(mj, d, full)
        worst.add("M", model.mass_matrix(q), full)
        worst.add("C*qd+G", model.coriolis_matrix(q, qd) @ qd + model.gravity(q), d.qfrc_bias)
        mujoco.mj_jacBody(mj, d, jacp, jacr, body[model.tip])
        worst.add("J (mj_jacBody)", model.jacobian(q), np.vstack([jacp, jacr]))
        if k % 10 == 0:
            # A point fixed on link5, away from its origin (mj_jac at a world point).
            point = d.xpos[body["panda_link5"]] + d.xmat[body["panda_link5"]].reshape(3, 3) @ [0.03, 0.1, -0.2]
            mujoco.mj_jac(mj, d, jacp, jacr, point, body["panda_link5"])
            worst.add("point J (mj_jac)", model.point_jacobian(q, "panda_link5", point), jacp)
            for name in model.link_names:
                pose = model.frame_pose(q, name)
                worst.add("frame position", pose[:3, 3], d.xpos[body[name]])
                worst.add("frame rotation", pose[:3, :3], d.xmat[body[name]].reshape(3, 3))
    worst.report()


def test_skew_symmetry_of_mdot_minus_2c(model, states):
    """dM/dt (central differences along qd) - 2C is skew; the finite difference sets the tolerance."""
    h, worst = 1e-6, 0.0
    for q, qd in states[::5]:
        mdot = (model.mass_matrix(q + h * qd) - model.mass_matrix(q - h * qd)) / (2 * h)
        n = mdot - 2.0 * model.coriolis_matrix(q, qd)
        scale = 1.0 + np.abs(mdot).max()
        worst = max(worst, np.abs(n + n.T).max() / scale)
        assert abs(qd @ n @ qd) <= 1e-6 * scale * (qd @ qd)
    print(f"\nskew: max |N + N^T| / (1 + |dM/dt|) = {worst:.2e}")
    assert worst < 1e-6


def test_jdot_qd_against_finite_differences_of_j(model, states):
    h, worst = 1e-6, 0.0
    offset = np.array([0.02, -0.05, 0.1])
    for q, qd in states[::5]:
        fd = (model.jacobian(q + h * qd) - model.jacobian(q - h * qd)) / (2 * h) @ qd
        worst = max(worst, rel_err(model.jdot_qd(q, qd), fd))
        # A world point held fixed on link6: the point moves with the link along the trajectory.
        def point_jac(qq):
            pose = model.frame_pose(qq, "panda_link6")
            return model.point_jacobian(qq, "panda_link6", pose[:3, :3] @ offset + pose[:3, 3])
        pose = model.frame_pose(q, "panda_link6")
        fd_p = (point_jac(q + h * qd) - point_jac(q - h * qd)) / (2 * h) @ qd
        ours_p = model.point_jdot_qd(q, qd, "panda_link6", pose[:3, :3] @ offset + pose[:3, 3])
        worst = max(worst, rel_err(ours_p, fd_p))
    print(f"\nJdot*qd vs FD of J: max relative error {worst:.2e}")
    assert worst < 1e-6


def erd_panda_urdf() -> Path:
    """example-robot-data 6 ships only data (no Python module): find its Panda URDF in the package files."""
    files = importlib.metadata.files("example-robot-data") or []
    hits = [f for f in files if str(f).endswith("panda_description/urdf/panda.urdf")]
    assert hits, "example-robot-data's panda.urdf not found"
    return Path(hits[0].locate())


def test_link_frames_against_example_robot_data(model, states):
    erd = pin.buildModelFromUrdf(str(erd_panda_urdf()))  # kinematics only: meshes are not loaded
    data = erd.createData()
    arm = [erd.getJointId(f"panda_joint{i}") for i in range(1, 8)]
    names = [f"panda_link{i}" for i in range(9)] + ["panda_hand", "panda_hand_tcp"]
    assert set(names) <= set(model.link_names)
    ids = [erd.getFrameId(n) for n in names]
    worst = 0.0
    for q, _ in states:
        q_erd = pin.neutral(erd)  # the two finger joints stay closed
        for jid, qi in zip(arm, q):
            q_erd[erd.joints[jid].idx_q] = qi
        pin.framesForwardKinematics(erd, data, q_erd)
        poses = model.link_poses(q)
        for n, fid in zip(names, ids):
            ref = data.oMf[fid].homogeneous
            e = rel_err(poses[model.link_names.index(n)], ref)
            worst = max(worst, e)
            assert e <= RTOL, f"{n}: {e:.3e}"
    print(f"\nexample-robot-data link frames: max relative error {worst:.2e}")


def read_stl(path: Path) -> np.ndarray:
    """Vertices of a binary STL (example-robot-data's collision hulls of the Panda links)."""
    raw = path.read_bytes()
    n = int(np.frombuffer(raw, "<u4", 1, 80)[0])
    rec = np.frombuffer(raw, np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")]), n, 84)
    return rec["v"].reshape(-1, 3).astype(float)


def test_capsules_enclose_the_real_links(model):
    """Every vertex of example-robot-data's collision hull of each link (the hand with both fingers
    closed and fully open) lies inside our capsule, and no capsule is more than 5 mm fatter than needed."""
    meshes = erd_panda_urdf().parent.parent / "meshes" / "collision"
    finger = read_stl(meshes / "finger.stl")
    z_finger = 0.0584  # finger joints' origin in the hand frame (example-robot-data's URDF)
    for cap in model.capsules():
        if cap["link"] == "panda_hand":
            parts = [read_stl(meshes / "hand.stl")]
            for s in (0.0, 0.04):  # finger travel 0 .. 0.04 m each; the right finger is turned by pi about z
                parts += [finger + [0, s, z_finger], finger * [-1, -1, 1] + [0, -s, z_finger]]
            pts = np.vstack(parts)
        else:
            pts = read_stl(meshes / (cap["link"].removeprefix("panda_") + ".stl"))
        a, b = cap["a"], cap["b"]
        t = np.clip((pts - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
        dist = np.linalg.norm(pts - (a + t[:, None] * (b - a)), axis=1)
        print(f"\n{cap['link']}: radius {cap['radius']:.3f}, farthest vertex {dist.max():.4f}")
        assert dist.max() <= cap["radius"], cap["link"]
        assert cap["radius"] - dist.max() <= 0.005, f"{cap['link']} capsule is oversized"
