"""The MuJoCo plant: the Panda compiled from the project's URDF, torque motors, a table, the assembly's
boxes and the people's body parts as mocap spheres and capsules; plus ground truth for the metrics,
read only from MuJoCo's state.

Built with MjSpec from the same URDF the controller loads:
- `compiler.fusestatic = False` so that the fixed frames (panda_link8, panda_hand, panda_hand_tcp) stay
  bodies; their presence is checked.
- one motor per joint (gear 1), ctrlrange = +-effort of the URDF joint, ctrllimited.
- joint damping, armature and friction loss are 0 and the masses are the URDF's: the plant is the
  controller's model exactly, unless the scenario's [plant] table (`Mismatch`) gives it a payload at
  the flange, scaled link masses, joint friction or armature, which the controller never learns of.
- joint ranges from the URDF limits, limited: MuJoCo's limit constraint acts like the hardware's stops.
- the added geoms (table, boxes, body parts, reference marker) carry no mass: a box attached to the hand
  is a picture of the held part, not a payload the controller does not know about.
- collision filtering: robot geoms contype=1 conaffinity=0 (no self-collision: neighbouring capsules
  overlap on purpose), the body parts and the table conaffinity=1 contype=0 (they touch the robot, not
  each other), the assembly boxes and the reference marker are visual only (0/0).

Tick protocol (MuJoCo's split step, Euler integrator):
    plant.begin_tick(a, va, b, vb)        # parts' mocaps set, mj_step1: kinematics + collisions at the state
    q, qd = plant.q, plant.qd             # ... that the controller sees and truth() measures
    plant.truth(...)                      # distances/contacts at t
    plant.step(tau)                       # ctrl checked and written, mj_step2 integrates to t + dt
The episode runner does the same through the native EpisodeStepper, which reads MuJoCo's arrays and
writes ctrl and the mocaps in place (`stepper_layout` says where everything is): its loop is
`plant.step1()`, `stepper.tick(k)`, `plant.integrate()`.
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

from nscbf._native import GroundTruth
from nscbf.errors import PlantError

F64 = NDArray[np.float64]

#: frames that the URDF's fixed joints must keep as bodies
REQUIRED_FRAMES = ("panda_link8", "panda_hand", "panda_hand_tcp")

ROBOT_CONTYPE, ROBOT_CONAFFINITY = 1, 0
TOUCH_CONTYPE, TOUCH_CONAFFINITY = 0, 1  # body parts and table: collide with the robot only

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


@dataclass(frozen=True)
class PartGeom:
    """A body part as MuJoCo collides it: a sphere (length 0) or a capsule of this radius and length (m)."""

    name: str
    radius: float
    length: float = 0.0


@dataclass(frozen=True)
class Mismatch:
    """The plant's differences from the URDF the controller uses: a point payload (kg) at payload_com
    in the flange frame panda_link8, per-link (panda_link1..7) mass and inertia factors, per-joint
    friction loss (Nm) and armature (kg m^2)."""

    payload_mass_kg: float = 0.0
    payload_com: Sequence[float] = (0.0, 0.0, 0.0)
    link_mass_scale: Sequence[float] = (1.0,) * 7
    joint_friction_nm: Sequence[float] = (0.0,) * 7
    armature: Sequence[float] = (0.0,) * 7


PAYLOAD_RADIUS = 0.03  # m: the payload's inertia is a solid sphere's of this radius (MuJoCo needs one)


class Plant:
    """One MuJoCo model and data for an episode."""

    def __init__(
        self,
        urdf: str | Path,
        parts: float | Sequence[PartGeom],
        *,
        tip: str = "panda_link8",
        link_order: Iterable[str] | None = None,
        boxes: Iterable[BoxGeom] = (),
        timestep: float = 0.001,
        mismatch: Mismatch = Mismatch(),
    ) -> None:
        """urdf: the robot; parts: the body parts (a number r: one sphere "head" of radius r); link_order:
        body names in the order truth() reports them (default: every robot body with a capsule collision
        geom, in tree order)."""
        if not isinstance(parts, Sequence):
            parts = [PartGeom("head", float(parts))]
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
            i = len(self.joint_names)
            j.damping = np.zeros_like(j.damping)  # MuJoCo 4 keeps polynomial damping coefficients
            j.armature = float(mismatch.armature[i])
            j.frictionloss = float(mismatch.joint_friction_nm[i])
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

        for i, scale in enumerate(mismatch.link_mass_scale):
            link = spec.body(f"panda_link{i + 1}")
            if link is None:
                raise PlantError(f"{urdf}: no body panda_link{i + 1} to scale (plant.link_mass_scale)")
            link.mass *= float(scale)
            link.inertia = [float(scale) * x for x in link.inertia]
        if mismatch.payload_mass_kg > 0:
            inertia = 0.4 * mismatch.payload_mass_kg * PAYLOAD_RADIUS**2
            payload = spec.body("panda_link8").add_body(name="payload")
            payload.explicitinertial = True
            payload.ipos = list(mismatch.payload_com)
            payload.mass = mismatch.payload_mass_kg
            payload.inertia = [inertia] * 3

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
        for part in parts:
            body = world.add_body(name=part.name, mocap=True, pos=[0, 0, -10])
            capsule = part.length > 0
            body.add_geom(name=part.name, type=mujoco.mjtGeom.mjGEOM_CAPSULE if capsule else mujoco.mjtGeom.mjGEOM_SPHERE,
                          size=[part.radius, part.length / 2, 0], rgba=[0.95, 0.75, 0.6, 0.6],
                          contype=TOUCH_CONTYPE, conaffinity=TOUCH_CONAFFINITY, density=0.0)
        ref = world.add_body(name="ee_reference", mocap=True)
        ref.add_geom(name="ee_reference", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01, 0, 0],
                     rgba=[0.1, 0.8, 0.1, 0.5], contype=0, conaffinity=0, density=0.0)

        try:
            self.model = spec.compile()
        except ValueError as e:  # MuJoCo's compiler refuses what the checks before it let through
            raise PlantError(f"{urdf}: MuJoCo cannot compile the scene: {str(e).strip()}") from None
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.part_names = [p.name for p in parts]
        self.part_radius = np.array([p.radius for p in parts])
        self.tip = tip
        self.tip_body = m.body(tip).id
        self.part_geoms = np.array([m.geom(p.name).id for p in parts], dtype=int)
        self.part_mocaps = np.array([m.body_mocapid[m.body(p.name).id] for p in parts], dtype=int)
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
        # contact lookups: geom -> part index, geom -> link index (-1: neither)
        self._geom_part = np.full(m.ngeom, -1, dtype=int)
        self._geom_part[self.part_geoms] = np.arange(len(parts))
        self._geom_link = np.full(m.ngeom, -1, dtype=int)
        robot_bodies_ids = self._robot_body_ids()
        for g in range(m.ngeom):
            if m.geom_bodyid[g] in robot_bodies_ids and (m.geom_contype[g] or m.geom_conaffinity[g]):
                hits = np.flatnonzero(self.link_bodies == m.geom_bodyid[g])
                if hits.size == 0:
                    raise PlantError(f"{urdf}: colliding geom {m.geom(g).name!r} on body "
                                     f"{m.body(m.geom_bodyid[g]).name!r}, which has no link capsule")
                self._geom_link[g] = int(hits[0])

        self._a = np.zeros((len(parts), 3))  # the parts' segments and velocities at the current tick
        self._b = np.zeros((len(parts), 3))
        self._va = np.zeros((len(parts), 3))
        self._vb = np.zeros((len(parts), 3))
        self._warnings = np.zeros(len(_WARNINGS), dtype=int)
        self._warning_counts = self.data.warning.number  # a view on MjData: read in place every half step
        self._in_tick = False
        m = self.model
        #: MuJoCo's truth per (part, link) pair, native (also the episode stepper's)
        self.ground_truth = GroundTruth(
            self.data, link_geoms=self.link_geoms.tolist(), link_bodies=self.link_bodies.tolist(),
            link_roots=m.body_rootid[self.link_bodies].tolist(), link_half=self.link_half.tolist(),
            link_radius=self.link_radius.tolist(), part_radius=self.part_radius.tolist(),
            geom_part=self._geom_part.tolist(), geom_link=self._geom_link.tolist())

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

    def reset(self, q0: F64, a: F64, va: F64 | None = None, b: F64 | None = None, vb: F64 | None = None) -> None:
        """Start an episode at rest at q0 with the parts where `set_parts` puts them."""
        q0 = np.asarray(q0, dtype=float)
        if q0.shape != (len(self.joint_names),) or not np.all(np.isfinite(q0)):
            raise PlantError(f"q0 must be {len(self.joint_names)} finite values, got {q0}")
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.qpos_adr] = q0
        self.set_parts(a, va, b, vb)
        mujoco.mj_forward(self.model, self.data)
        self._warnings[:] = self._read_warnings()
        self._check("reset")

    # ---- the tick ----------------------------------------------------------------------------
    def set_parts(self, a: F64, va: F64 | None = None, b: F64 | None = None, vb: F64 | None = None) -> None:
        """Moves the parts' mocap bodies: segment ends a, b (P, 3) (b = a, or omitted, for spheres; one
        part may be given as (3,)), with their velocities, kept for the truth's relative velocities (a
        mocap body has no velocity of its own in MuJoCo)."""
        n = self.part_geoms.size
        a = np.asarray(a, dtype=float).reshape(n, 3)
        b = a if b is None else np.asarray(b, dtype=float).reshape(n, 3)
        va = np.zeros((n, 3)) if va is None else np.asarray(va, dtype=float).reshape(n, 3)
        vb = va if vb is None else np.asarray(vb, dtype=float).reshape(n, 3)
        if not all(np.all(np.isfinite(x)) for x in (a, b, va, vb)):
            raise PlantError(f"t = {self.time:.3f} s: non-finite body part state {a}, {b}, {va}, {vb}")
        self._a[:], self._b[:], self._va[:], self._vb[:] = a, b, va, vb
        self.data.mocap_pos[self.part_mocaps] = (a + b) / 2
        self.data.mocap_quat[self.part_mocaps] = _z_to(b - a)

    def set_reference(self, position: F64, quat: F64) -> None:
        """Moves the visual end-effector reference marker."""
        self.data.mocap_pos[self.ref_mocap] = position
        self.data.mocap_quat[self.ref_mocap] = quat

    def begin_tick(self, a: F64, va: F64 | None = None, b: F64 | None = None, vb: F64 | None = None) -> None:
        """Sets the parts (as set_parts) and runs mj_step1: positions, velocities, kinematics and contacts
        at time t."""
        self.set_parts(a, va, b, vb)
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

    def step1(self) -> None:
        """mj_step1 alone: kinematics, velocities and collisions at the current state (the episode
        stepper moved the mocaps)."""
        mujoco.mj_step1(self.model, self.data)
        self._check("mj_step1")

    def integrate(self) -> None:
        """mj_step2 alone, with the torque the episode stepper checked and wrote into data.ctrl."""
        mujoco.mj_step2(self.model, self.data)
        self._check("mj_step2")

    def stepper_layout(self) -> dict:
        """Where the native EpisodeStepper finds the joints, tip, links, parts and mocaps in MuJoCo's
        arrays (keyword arguments of nscbf.EpisodeStepper)."""
        return {"qpos_adr": self.qpos_adr.tolist(), "dof_adr": self.dof_adr.tolist(),
                "ctrl_max": self.ctrl_max.tolist(), "joint_names": list(self.joint_names),
                "q_min": self.q_min.tolist(), "q_max": self.q_max.tolist(),
                "tip_body": int(self.tip_body), "part_mocaps": self.part_mocaps.tolist(),
                "ref_mocap": int(self.ref_mocap), "truth": self.ground_truth}

    def _read_warnings(self) -> F64:
        return self.data.warning.number[_WARNING_INDEX]

    def _check(self, where: str) -> None:
        if not (self._warning_counts > self._warnings).any():  # the common case, in one numpy call
            return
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

    def moving_mass(self) -> float:
        """Total mass of the robot's moving bodies (kg) without the payload: ISO/TS 15066's M."""
        m = self.model
        moving = [b for b in self._robot_body_ids() if m.body_weldid[b] != 0 and m.body(b).name != "payload"]
        return float(m.body_mass[moving].sum())

    def tip_pose(self) -> tuple[F64, F64]:
        """True tip position (3,) and quaternion [w, x, y, z] from MuJoCo's kinematics."""
        return self.data.xpos[self.tip_body].copy(), self.data.xquat[self.tip_body].copy()

    def part_velocities(self) -> F64:
        """The parts' centre velocities (P, 3), as last set."""
        return (self._va + self._vb) / 2

    def part_positions(self) -> F64:
        """The parts' centres (P, 3) as MuJoCo has them."""
        return self.data.mocap_pos[self.part_mocaps].copy()

    # ---- ground truth ------------------------------------------------------------------------
    def truth(self) -> dict[str, F64]:
        """Per (part, link) pair, (P, L) in part and link_names order, from MuJoCo's state at the current
        kinematics:
        centre: distance between the closest points of the part's segment (a point for a sphere) and the
        link's segment (the paper's |Delta rho_i|, with the obstacle's closest point where the part is a
        capsule);
        surface: signed surface distance, centre - r_part - r_link (< 0 is penetration); exact for
        spheres and capsules (tests check it against mj_geomDistance);
        closing: d/dt of centre, n . (v(rho_i) - v_part(rho_o)), v(rho_i) from the link body's twist
        (MuJoCo's cvel);
        rel_speed: |v(rho_i) - v_part(rho_o)|, the relative speed of the closest points;
        point: rho_i (P, L, 3);
        contacts: (P, L) MuJoCo contacts between the part's geom and the link's geoms.
        Computed natively (nscbf-record's truth module) from data.geom_xpos/geom_xmat/cvel, the same code
        the episode stepper runs every tick."""
        return self.ground_truth.compute(self._a, self._b, self._va, self._vb)


def _z_to(e: F64) -> F64:
    """Unit quaternions [w, x, y, z] (P, 4) that turn the z axis onto each row of e (P, 3) (identity
    for a zero row: a sphere)."""
    norm = np.linalg.norm(e, axis=1)
    u = np.where(norm[:, None] > 0, e / np.where(norm > 0, norm, 1.0)[:, None], [0.0, 0.0, 1.0])
    q = np.stack([1.0 + u[:, 2], -u[:, 1], u[:, 0], np.zeros(len(u))], axis=1)
    flipped = q[:, 0] < 1e-9  # u = -z: any half turn about a horizontal axis
    q[flipped] = [0.0, 1.0, 0.0, 0.0]
    return q / np.linalg.norm(q, axis=1)[:, None]
