"""The MuJoCo plant: the model is the URDF's (read here independently with ElementTree), bad commands
and MuJoCo warnings stop the episode, the head follows the script, and the ground truth matches a hand
computation."""

import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from nscbf.errors import PlantError
from nscbf.plant import REQUIRED_FRAMES, BoxGeom, Plant
from nscbf.trajectory import Trajectory

from conftest import URDF

Q_REST = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
FAR = np.array([2.0, 2.0, 2.0])


@pytest.fixture(scope="module")
def urdf_joints() -> dict[str, dict[str, float]]:
    root = ET.parse(URDF).getroot()
    out = {}
    for j in root.iter("joint"):
        if j.get("type") == "revolute":
            lim = j.find("limit")
            out[j.get("name")] = {k: float(lim.get(k)) for k in ("lower", "upper", "effort")}
    return out


@pytest.fixture(scope="module")
def urdf_capsules() -> dict[str, tuple[np.ndarray, float, float]]:
    """link -> (origin xyz, origin rpy, radius, length) of its collision capsule."""
    root = ET.parse(URDF).getroot()
    out = {}
    for link in root.iter("link"):
        col = link.find("collision")
        if col is None:
            continue
        origin = col.find("origin")
        cap = col.find("geometry/capsule")
        out[link.get("name")] = (np.array([float(x) for x in origin.get("xyz").split()]),
                                 np.array([float(x) for x in origin.get("rpy", "0 0 0").split()]),
                                 float(cap.get("radius")), float(cap.get("length")))
    return out


@pytest.fixture
def plant() -> Plant:
    p = Plant(URDF, 0.1, tip="panda_hand_tcp")
    p.reset(Q_REST, FAR)
    return p


def test_model_is_the_urdf(plant: Plant, urdf_joints) -> None:
    m = plant.model
    assert plant.joint_names == list(urdf_joints)
    for name in REQUIRED_FRAMES:
        assert m.body(name).id > 0
    assert m.nu == 7
    for i, name in enumerate(plant.joint_names):
        lim = urdf_joints[name]
        jid = m.joint(name).id
        assert m.actuator_trnid[i, 0] == jid and m.actuator_gear[i, 0] == 1.0
        assert m.actuator_ctrllimited[i]
        np.testing.assert_array_equal(m.actuator_ctrlrange[i], [-lim["effort"], lim["effort"]])
        assert m.jnt_limited[jid]
        np.testing.assert_array_equal(m.jnt_range[jid], [lim["lower"], lim["upper"]])
        dof = m.jnt_dofadr[jid]
        assert m.dof_damping[dof] == 0 and m.dof_armature[dof] == 0 and m.dof_frictionloss[dof] == 0
    assert m.opt.timestep == 0.001
    # one capsule per moving link and the hand, in tree order
    assert plant.link_names == [f"panda_link{i}" for i in range(1, 8)] + ["panda_hand"]


def test_attached_boxes_add_no_mass() -> None:
    """The robot's mass is the URDF's, with or without a visual box held at the tip."""
    urdf_mass = sum(float(i.find("mass").get("value")) for i in ET.parse(URDF).getroot().iter("inertial"))
    for boxes in ((), (BoxGeom("part", (0, 0, 0.04), (0.08, 0.08, 0.08), attach="panda_hand_tcp"),)):
        m = Plant(URDF, 0.1, tip="panda_hand_tcp", boxes=boxes).model
        assert m.body_subtreemass[m.body("panda_link0").id] == pytest.approx(urdf_mass, rel=1e-12)


def test_gravity_compensation_holds_still(plant: Plant) -> None:
    for _ in range(200):
        plant.begin_tick(FAR, np.zeros(3))
        plant.step(plant.data.qfrc_bias[plant.dof_adr])  # at rest the bias is gravity alone
    np.testing.assert_allclose(plant.q, Q_REST, atol=1e-9)
    assert plant.time == pytest.approx(0.2)


def test_non_finite_torque_is_refused_before_mujoco(plant: Plant) -> None:
    plant.begin_tick(FAR, np.zeros(3))
    ctrl_before = plant.data.ctrl.copy()
    tau = np.zeros(7)
    tau[2] = np.nan
    with pytest.raises(PlantError, match=r"t = 0.000 s: non-finite torque"):
        plant.step(tau)
    np.testing.assert_array_equal(plant.data.ctrl, ctrl_before)
    assert plant.data.warning[mujoco.mjtWarning.mjWARN_BADCTRL].number == 0
    assert plant.time == 0.0


def test_torque_beyond_limit_is_a_bug_not_clamped(plant: Plant) -> None:
    tau = np.zeros(7)
    tau[5] = 12.5  # joint 6 limit is 12 Nm
    plant.begin_tick(FAR, np.zeros(3))
    with pytest.raises(PlantError, match=r"12.5 Nm on panda_joint6 exceeds its limit 12 Nm"):
        plant.step(tau)
    plant.step(np.r_[np.zeros(5), 12.0, 0.0])  # the limit itself is fine


def test_huge_force_raises_badqacc(plant: Plant, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory
    plant.begin_tick(FAR, np.zeros(3))
    plant.step(np.zeros(7))
    plant.data.qfrc_applied[0] = 1e30  # no actuator can do this: only a broken model or state would
    plant.begin_tick(FAR, np.zeros(3))
    with pytest.raises(PlantError, match=r"t = 0.001 s: MuJoCo warning mjWARN_BADQACC in mj_step2"):
        plant.step(np.zeros(7))


def test_bad_velocity_raises_badqvel(plant: Plant, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    plant.data.qvel[1] = 1e11
    with pytest.raises(PlantError, match=r"mjWARN_BADQVEL in mj_step1"):
        plant.begin_tick(FAR, np.zeros(3))


def test_head_follows_the_script(plant: Plant) -> None:
    traj = Trajectory(np.array([0.0, 0.3]), np.array([[0.6, 0.4, 0.9], [0.4, 0.2, 0.7]]))
    ref = traj.sample(np.arange(300) * 0.001)
    for k in range(300):
        plant.begin_tick(ref.position[k], ref.linear_velocity[k])
        np.testing.assert_array_equal(plant.data.geom_xpos[plant.part_geoms[0]], ref.position[k])
        np.testing.assert_array_equal(plant.part_velocities()[0], ref.linear_velocity[k])
        plant.step(plant.data.qfrc_bias[plant.dof_adr])
    assert np.linalg.norm(plant.part_positions()[0] - [0.4, 0.2, 0.7]) < 1e-6


def rot_rpy(rpy) -> np.ndarray:
    """URDF rpy: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def capsule_in_world(frame_pos, frame_rot, capsule) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Centre, unit axis, half-length and radius of a URDF capsule (axis z of its origin frame)."""
    xyz, rpy, radius, length = capsule
    return frame_pos + frame_rot @ xyz, frame_rot @ rot_rpy(rpy) @ [0, 0, 1], length / 2, radius


def perpendicular(axis: np.ndarray) -> np.ndarray:
    """World x made perpendicular to the axis (every capsule here is far from parallel to x)."""
    u = np.array([1.0, 0.0, 0.0]) - axis[0] * axis
    return u / np.linalg.norm(u)


# At q1 = q2 = 0 (panda.md): link1's frame is at (0, 0, 0.333) unrotated, link2's at the same point
# rotated by joint2's rpy (-pi/2, 0, 0). Joint 1 turns about the world z axis through the origin.
LINK_FRAMES = {"panda_link1": (np.array([0, 0, 0.333]), np.eye(3)),
               "panda_link2": (np.array([0, 0, 0.333]), rot_rpy([-np.pi / 2, 0, 0]))}
Q_STRAIGHT = np.array([0.0, 0.0, 0.0, -0.1, 0.0, 0.1, 0.0])  # q1 = q2 = 0, inside every limit


@pytest.mark.parametrize("link", ["panda_link1", "panda_link2"])
def test_truth_against_hand_computation(urdf_capsules, link: str) -> None:
    """A head 0.3 m off the capsule's axis, beside a point 0.4 half-lengths from its centre, with joint 1
    turning at w: closest point, centre and surface distance, and the closing speed from
    v(rho) = w z x rho, all computed here from the URDF numbers."""
    centre, axis, half, radius = capsule_in_world(*LINK_FRAMES[link], urdf_capsules[link])
    r_o, w = 0.1, 0.7
    rho = centre + 0.4 * half * axis
    head = rho + 0.3 * perpendicular(axis)
    plant = Plant(URDF, r_o, tip="panda_hand_tcp")
    plant.reset(Q_STRAIGHT, head)
    plant.data.qvel[plant.dof_adr[0]] = w
    plant.begin_tick(head, np.zeros(3))
    tr = plant.truth()
    i = plant.link_names.index(link)
    np.testing.assert_allclose(tr["point"][0, i], rho, atol=1e-12)
    assert tr["centre"][0, i] == pytest.approx(0.3, abs=1e-12)
    assert tr["surface"][0, i] == pytest.approx(0.3 - radius - r_o, abs=1e-9)
    n = (rho - head) / 0.3
    v_rho = np.cross([0.0, 0.0, w], rho)
    if link == "panda_link2":
        assert abs(n @ v_rho) > 0.01  # off joint 1's axis: the closing speed is not trivially 0
    assert tr["closing"][0, i] == pytest.approx(n @ v_rho, abs=1e-12)
    # the head's own velocity enters with the opposite sign
    v_head = np.array([0.2, -0.1, 0.05])
    plant.begin_tick(head, v_head)
    assert plant.truth()["closing"][0, i] == pytest.approx(n @ (v_rho - v_head), abs=1e-12)
    # surface = centre - r_link - r_o for every link (sphere against capsule, no penetration here)
    np.testing.assert_allclose(tr["surface"][0], tr["centre"][0] - plant.link_radius - r_o, atol=1e-9)
    assert tr["contacts"].sum() == 0


def test_contact_and_penetration_are_seen(urdf_capsules) -> None:
    centre, axis, half, radius = capsule_in_world(*LINK_FRAMES["panda_link1"], urdf_capsules["panda_link1"])
    gap = radius + 0.1 - 0.02  # 2 cm inside r_link + r_o
    head = centre + gap * perpendicular(axis)
    plant = Plant(URDF, 0.1, tip="panda_hand_tcp")
    plant.reset(Q_STRAIGHT, head)
    plant.begin_tick(head, np.zeros(3))
    tr = plant.truth()
    i = plant.link_names.index("panda_link1")
    assert tr["surface"][0, i] == pytest.approx(-0.02, abs=1e-9)
    assert tr["contacts"][0, i] >= 1


def test_plant_rejects_missing_frames(tmp_path) -> None:
    text = URDF.read_text().replace('"panda_hand_tcp"', '"tcp"')
    bad = tmp_path / "no_tcp.urdf"
    bad.write_text(text)
    with pytest.raises(PlantError, match="panda_hand_tcp"):
        Plant(bad, 0.1, tip="tcp")
