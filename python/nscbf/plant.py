"""The MuJoCo plant: the Panda compiled from the project's URDF, torque motors, a table, the assembly's
boxes and the operator's head as a mocap sphere; plus ground truth for the metrics, read only from
MuJoCo's state.

Built with MjSpec from the same URDF the controller loads:
- `compiler.fusestatic = False` so that the fixed frames (panda_link8, panda_hand, panda_hand_tcp) stay
  bodies; their presence is checked.
- one motor per joint (gear 1), ctrlrange = +-effort of the URDF joint, ctrllimited.
- joint damping, armature and friction loss are 0: the controller's rigid-body model has none, so the
  plant is the controller's model exactly (model error can be added later as a scenario option).
- joint ranges from the URDF limits, limited: MuJoCo's limit constraint acts like the hardware's stops.
- the added geoms (table, boxes, head, reference marker) carry no mass: a box attached to the hand
  is a picture of the held part, not a payload the controller does not know about.
- collision filtering: robot geoms contype=1 conaffinity=0 (no self-collision: neighbouring capsules
  overlap on purpose), the head and the table conaffinity=1 contype=0 (they touch the robot, not each
  other), the assembly boxes and the reference marker are visual only (0/0).

Tick protocol (MuJoCo's split step, Euler integrator):
    plant.begin_tick(head_pos, head_vel)  # mocap set, mj_step1: kinematics + collisions at the state
    q, qd = plant.q, plant.qd             # ... that the controller sees and truth() measures
    plant.truth(...)                      # distances/contacts at t
    plant.step(tau)                       # ctrl checked and written, mj_step2 integrates to t + dt
MuJoCo's warning counters are read after both halves; any increase is a PlantError (MuJoCo would
otherwise reset the state or zero the control silently).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import mujoco
import numpy as np
from numpy.typing import NDArray

from nscbf.errors import PlantError

F64 = NDArray[np.float64]

#: frames that the URDF's fixed joints must keep as bodies
REQUIRED_FRAMES = ("panda_link8", "panda_hand", "panda_hand_tcp")

ROBOT_CONTYPE, ROBOT_CONAFFINITY = 1, 0
TOUCH_CONTYPE, TOUCH_CONAFFINITY = 0, 1  # head and table: collide with the robot only

TABLE_SIZE = (1.4, 1.2, 0.04)  # m, full extents; top surface at z = 0 (the robot base stands on it)
TABLE_CENTRE = (0.35, 0.0, -0.02)
TABLE_RGBA = (0.55, 0.45, 0.35, 1.0)

_WARNINGS = tuple(
    (w, w.name) for w in mujoco.mjtWarning.__members__.values() if w.name != "mjNWARNING"
)
_WARNING_INDEX = np.array([int(w) for w, _ in _WARNINGS])


@dataclass(frozen=True)
class BoxGeom:
    """A visual box: name, centre (m) and full size (m) in the frame of body `attach`, rgba."""

    name: str
    position: Sequence[float]
    size: Sequence[float]
    rgba: Sequence[float] = (0.8, 0.2, 0.2, 1.0)
    attach: str = "world"


class Plant:
    """One MuJoCo model and data for an episode."""

    def __init__(
        self,
        urdf: str | Path,
        head_radius: float,
        *,
        tip: str = "panda_link8",
        link_order: Iterable[str] | None = None,
        boxes: Iterable[BoxGeom] = (),
        timestep: float = 0.001,
    ) -> None:
        """urdf: the robot; head_radius: the head sphere's radius (m); link_order: body names in the order
        truth() reports them (default: every robot body with a capsule collision geom, in tree order)."""
        try:
            spec = mujoco.MjSpec.from_file(str(urdf))
        except ValueError as e:
            raise PlantError(f"{urdf}: MuJoCo cannot load it: {e}") from None
        spec.compiler.fusestatic = False
        spec.option.timestep = timestep
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER  # mj_step1/2 split needs Euler or implicit

        robot_bodies = [b for b in spec.bodies if b.name != "world"]
        body_names = {b.name for b in robot_bodies}
        missing = [f for f in REQUIRED_FRAMES if f not in body_names]
        if missing:
            raise PlantError(f"{urdf}: frames {missing} missing in the MuJoCo model")
        if tip not in body_names:
            raise PlantError(f"{urdf}: tip frame {tip!r} missing in the MuJoCo model")

        self.joint_names: list[str] = []
        for j in spec.joints:
            if j.type != mujoco.mjtJoint.mjJNT_HINGE:
                raise PlantError(f"{urdf}: joint {j.name} is not revolute")
            j.damping = np.zeros_like(j.damping)  # MuJoCo 4 keeps polynomial damping coefficients
            j.armature = 0.0
            j.frictionloss = 0.0
            j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
            effort = float(j.actfrcrange[1])
            if not effort > 0:
                raise PlantError(f"{urdf}: joint {j.name} has no effort limit")
            act = spec.add_actuator()
            act.name = f"motor_{j.name}"
            act.set_to_motor()
            act.target = j.name
            act.trntype = mujoco.mjtTrn.mjTRN_JOINT
            act.gear = [1.0, 0, 0, 0, 0, 0]
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.ctrlrange = [-effort, effort]
            self.joint_names.append(j.name)

        capsule_bodies: list[str] = []
        for b in robot_bodies:
            for g in b.geoms:
                colliding = g.contype != 0 or g.conaffinity != 0
                if colliding:
                    g.contype, g.conaffinity = ROBOT_CONTYPE, ROBOT_CONAFFINITY
                    if g.type == mujoco.mjtGeom.mjGEOM_CAPSULE and b.name not in capsule_bodies:
                        capsule_bodies.append(b.name)

        world = spec.worldbody
        world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[s / 2 for s in TABLE_SIZE],
                       pos=list(TABLE_CENTRE), rgba=list(TABLE_RGBA),
                       contype=TOUCH_CONTYPE, conaffinity=TOUCH_CONAFFINITY, density=0.0)
        for box in boxes:
            parent = world if box.attach == "world" else spec.body(box.attach)
            if parent is None:
                raise PlantError(f"box {box.name!r}: no body {box.attach!r} to attach it to")
            # visual only: no collision and no mass (a held part must not load the robot's dynamics)
            parent.add_geom(name=box.name, type=mujoco.mjtGeom.mjGEOM_BOX,
                            size=[s / 2 for s in box.size], pos=list(box.position), rgba=list(box.rgba),
                            contype=0, conaffinity=0, density=0.0)
        head = world.add_body(name="head", mocap=True, pos=[0, 0, -10])
        head.add_geom(name="head", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[head_radius, 0, 0],
                      rgba=[0.95, 0.75, 0.6, 0.6], contype=TOUCH_CONTYPE, conaffinity=TOUCH_CONAFFINITY,
                      density=0.0)
        ref = world.add_body(name="ee_reference", mocap=True)
        ref.add_geom(name="ee_reference", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01, 0, 0],
                     rgba=[0.1, 0.8, 0.1, 0.5], contype=0, conaffinity=0, density=0.0)

        try:
            self.model = spec.compile()
        except ValueError as e:  # MuJoCo's compiler refuses what the checks before it let through
            raise PlantError(f"{urdf}: MuJoCo cannot compile the scene: {str(e).strip()}") from None
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.head_radius = float(head_radius)
        self.tip = tip
        self.tip_body = m.body(tip).id
        self.head_geom = m.geom("head").id
        self.head_mocap = m.body_mocapid[m.body("head").id]
        self.ref_mocap = m.body_mocapid[m.body("ee_reference").id]
        self.qpos_adr = np.array([m.jnt_qposadr[m.joint(n).id] for n in self.joint_names])
        self.dof_adr = np.array([m.jnt_dofadr[m.joint(n).id] for n in self.joint_names])
        self.ctrl_max = m.actuator_ctrlrange[:, 1].copy()
        self.q_min = m.jnt_range[[m.joint(n).id for n in self.joint_names], 0].copy()
        self.q_max = m.jnt_range[[m.joint(n).id for n in self.joint_names], 1].copy()

        self.link_names = list(link_order) if link_order is not None else capsule_bodies
        self.link_geoms = np.array([self._capsule_geom(n) for n in self.link_names], dtype=int)
        self.link_bodies = np.array([m.geom_bodyid[g] for g in self.link_geoms], dtype=int)
        self.link_radius = m.geom_size[self.link_geoms, 0].copy()
        self.link_half = m.geom_size[self.link_geoms, 1].copy()
        robot_geom = np.zeros(m.ngeom, dtype=bool)
        robot_geom[[g for g in range(m.ngeom) if m.geom_bodyid[g] in self._robot_body_ids()]] = True
        self._robot_geom = robot_geom

        self.head_velocity = np.zeros(3)
        self._warnings = np.zeros(len(_WARNINGS), dtype=int)
        self._jacp = np.zeros((3, m.nv))
        self._fromto = np.zeros(6)
        self._in_tick = False

    # ---- setup -------------------------------------------------------------------------------
    def _robot_body_ids(self) -> set[int]:
        m = self.model
        return {i for i in range(1, m.nbody) if m.body_mocapid[i] < 0}

    def _capsule_geom(self, body: str) -> int:
        m = self.model
        try:
            bid = m.body(body).id
        except KeyError:
            raise PlantError(f"link {body!r} is not a body of the MuJoCo model") from None
        for g in range(m.ngeom):
            if m.geom_bodyid[g] == bid and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE and m.geom_contype[g]:
                return g
        raise PlantError(f"link {body!r} has no capsule collision geom")

    def reset(self, q0: F64, head_position: F64, head_velocity: F64 | None = None) -> None:
        """Start an episode at rest at q0 with the head at head_position."""
        q0 = np.asarray(q0, dtype=float)
        if q0.shape != (len(self.joint_names),) or not np.all(np.isfinite(q0)):
            raise PlantError(f"q0 must be {len(self.joint_names)} finite values, got {q0}")
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.qpos_adr] = q0
        self.set_head(head_position, np.zeros(3) if head_velocity is None else head_velocity)
        mujoco.mj_forward(self.model, self.data)
        self._warnings[:] = self._read_warnings()
        self._check("reset")

    # ---- the tick ----------------------------------------------------------------------------
    def set_head(self, position: F64, velocity: F64) -> None:
        """Moves the mocap head; its velocity is kept for the truth's relative velocity (a mocap body
        has no velocity of its own in MuJoCo)."""
        position = np.asarray(position, dtype=float)
        velocity = np.asarray(velocity, dtype=float)
        if not (np.all(np.isfinite(position)) and np.all(np.isfinite(velocity))):
            raise PlantError(f"t = {self.time:.3f} s: non-finite head state {position}, {velocity}")
        self.data.mocap_pos[self.head_mocap] = position
        self.head_velocity = velocity.copy()

    def set_reference(self, position: F64, quat: F64) -> None:
        """Moves the visual end-effector reference marker."""
        self.data.mocap_pos[self.ref_mocap] = position
        self.data.mocap_quat[self.ref_mocap] = quat

    def begin_tick(self, head_position: F64, head_velocity: F64) -> None:
        """Sets the head and runs mj_step1: positions, velocities, kinematics and contacts at time t."""
        self.set_head(head_position, head_velocity)
        mujoco.mj_step1(self.model, self.data)
        self._check("mj_step1")
        self._in_tick = True

    def step(self, tau: F64) -> None:
        """Applies the commanded joint torque for one period (mj_step2). Refuses non-finite or
        out-of-range torque before it reaches MuJoCo: the controller saturates, so either is a bug."""
        if not self._in_tick:
            mujoco.mj_step1(self.model, self.data)
            self._check("mj_step1")
        self._in_tick = False
        tau = np.asarray(tau, dtype=float)
        if tau.shape != (len(self.joint_names),):
            raise PlantError(f"t = {self.time:.3f} s: torque must have shape ({len(self.joint_names)},), got {tau.shape}")
        if not np.all(np.isfinite(tau)):
            raise PlantError(f"t = {self.time:.3f} s: non-finite torque {tau}")
        over = np.abs(tau) > self.ctrl_max * (1 + 1e-12)
        if np.any(over):
            j = int(np.argmax(over))
            raise PlantError(
                f"t = {self.time:.3f} s: torque {tau[j]:.6g} Nm on {self.joint_names[j]} exceeds its limit "
                f"{self.ctrl_max[j]:.6g} Nm (the controller must saturate)"
            )
        self.data.ctrl[:] = tau
        mujoco.mj_step2(self.model, self.data)
        self._check("mj_step2")

    def _read_warnings(self) -> F64:
        return self.data.warning.number[_WARNING_INDEX]

    def _check(self, where: str) -> None:
        now = self._read_warnings()
        grew = now > self._warnings
        if np.any(grew):
            names = [name for (w, name), g in zip(_WARNINGS, grew) if g]
            self._warnings[:] = now
            raise PlantError(
                f"t = {self.time:.3f} s: MuJoCo warning {', '.join(names)} in {where} "
                "(MuJoCo would reset the state or zero the control; the episode is stopped)"
            )

    # ---- state -------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def q(self) -> F64:
        return self.data.qpos[self.qpos_adr].copy()

    @property
    def qd(self) -> F64:
        return self.data.qvel[self.dof_adr].copy()

    def tip_pose(self) -> tuple[F64, F64]:
        """True tip position (3,) and quaternion [w, x, y, z] from MuJoCo's kinematics."""
        return self.data.xpos[self.tip_body].copy(), self.data.xquat[self.tip_body].copy()

    def head_position(self) -> F64:
        return self.data.mocap_pos[self.head_mocap].copy()

    # ---- ground truth ------------------------------------------------------------------------
    def truth(self) -> dict[str, F64 | int]:
        """Per link (in link_names order), from MuJoCo's state at the current kinematics:
        surface: signed head-to-capsule surface distance (mj_geomDistance; < 0 is penetration);
        centre: distance from the head centre to the closest point of the link's segment (the paper's
        |Delta rho_i|; equals surface + r_o + r_link for a sphere and a capsule);
        closing: d/dt of centre, (rho_i - p_o)/|.| . (v(rho_i) - v_o), v(rho_i) = mj_jac(rho_i) qvel;
        point: rho_i (n, 3); fromto: (n, 6) closest surface points (head, link);
        contacts: number of head-robot contacts in data.contact."""
        m, d = self.model, self.data
        n = self.link_geoms.size
        surface = np.empty(n)
        fromto = np.empty((n, 6))
        p_o = d.geom_xpos[self.head_geom]
        for i, g in enumerate(self.link_geoms):
            surface[i] = mujoco.mj_geomDistance(m, d, self.head_geom, int(g), 10.0, self._fromto)
            fromto[i] = self._fromto
        # closest point of each capsule's segment (the geom's z axis, half-length size[1])
        centre_g = d.geom_xpos[self.link_geoms]
        axis = d.geom_xmat[self.link_geoms][:, [2, 5, 8]]
        s = np.clip(np.einsum("ij,ij->i", p_o - centre_g, axis), -self.link_half, self.link_half)
        point = centre_g + s[:, None] * axis
        delta = point - p_o
        centre = np.linalg.norm(delta, axis=1)
        v_point = np.empty((n, 3))
        for i, b in enumerate(self.link_bodies):
            mujoco.mj_jac(m, d, self._jacp, None, point[i], int(b))
            v_point[i] = self._jacp @ d.qvel
        rate = np.einsum("ij,ij->i", delta, v_point - self.head_velocity)
        closing = np.divide(rate, centre, out=np.zeros(n), where=centre > 0)
        pairs = d.contact.geom[: d.ncon]
        head_robot = ((pairs[:, 0] == self.head_geom) & self._robot_geom[pairs[:, 1]]) | (
            (pairs[:, 1] == self.head_geom) & self._robot_geom[pairs[:, 0]]
        )
        contacts = int(np.count_nonzero(head_robot))
        return {"surface": surface, "centre": centre, "closing": closing, "point": point,
                "fromto": fromto, "contacts": contacts}
