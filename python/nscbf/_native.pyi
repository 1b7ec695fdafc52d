"""Typed stub for the native module built from crates/nscbf-py (pyo3).

Arrays are float64 numpy arrays. Every function checks its array inputs and names the argument:
TypeError for what is not a float64 array (a list, float32), ValueError for a wrong shape or a NaN/inf;
a Rust panic never reaches Python (it becomes RuntimeError).
Quaternions are [w, x, y, z].
"""

from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray
from typing_extensions import Self, final

_F64 = NDArray[np.float64]

__all__ = ["__version__", "PLOT_MANTISSA_BITS", "ModelError", "RobotModel", "Controller", "null_space", "solve_q_desired",
           "capsule_distances", "barrier_rows_at", "barrier_rows", "solve_qp_instance", "Recorder",
           "EpisodeStepper", "GroundTruth"]

__version__: str
#: Mantissa bits (of float32's 23) that a recording's plot-only floats keep, rounded to nearest.
PLOT_MANTISSA_BITS: int

class ModelError(ValueError):
    """A URDF that cannot be loaded or fails validation; the message names the file and the link/joint."""

@final
class RobotModel:
    @staticmethod
    def from_urdf(path: str, tip: str = "panda_link8") -> RobotModel:
        """Loads and validates a URDF (docs/model.md); ModelError naming the file and the link, joint or
        tip otherwise (a tip moved by fewer than 6 joints is refused: its Jacobian is singular everywhere)."""
    @property
    def tip(self) -> str: ...
    @property
    def link_names(self) -> list[str]:
        """Every frame of the chain, root first (panda_link0 ... panda_hand_tcp)."""
    @property
    def joint_names(self) -> list[str]: ...
    @property
    def q_min(self) -> _F64: ...
    @property
    def q_max(self) -> _F64: ...
    @property
    def q_mid(self) -> _F64: ...
    @property
    def qd_max(self) -> _F64: ...
    @property
    def tau_max(self) -> _F64: ...
    def capsules(self) -> list[dict[str, Any]]:
        """One dict per capsule: name, link (frame name), a (3,), b (3,) segment ends in the link frame, radius."""
    def pose(self, q: _F64) -> _F64:
        """4x4 world pose of the tip frame."""
    def frame_pose(self, q: _F64, frame: str) -> _F64:
        """4x4 world pose of a named frame."""
    def link_poses(self, q: _F64) -> _F64:
        """(len(link_names), 4, 4) world poses of every frame."""
    def jacobian(self, q: _F64) -> _F64:
        """6x7 geometric Jacobian of the tip, world frame, linear rows first."""
    def frame_jacobian(self, q: _F64, frame: str) -> _F64: ...
    def point_jacobian(self, q: _F64, frame: str, point: _F64) -> _F64:
        """3x7 Jacobian of the world point `point` held fixed on `frame`."""
    def jdot_qd(self, q: _F64, qd: _F64) -> _F64:
        """(6,) Jdot*qd of the tip (classical linear acceleration of its origin; angular)."""
    def point_jdot_qd(self, q: _F64, qd: _F64, frame: str, point: _F64) -> _F64: ...
    def mass_matrix(self, q: _F64) -> _F64: ...
    def coriolis_matrix(self, q: _F64, qd: _F64) -> _F64: ...
    def gravity(self, q: _F64) -> _F64: ...

def null_space(model: RobotModel, q: _F64) -> tuple[_F64, _F64]:
    """(Z, N) at q: the unit null-space row of the tip Jacobian (signed 6x6 minors, normalised) and
    N = (Z M Z^T)^-1 Z M."""

def solve_q_desired(model: RobotModel, pose: _F64, q_init: _F64) -> _F64:
    """q_D of the paper's (16): the configuration nearest q_mid whose tip pose is `pose` (4x4), solved from
    q_init, without the controller's band inside the joint limits (`q_desired.within_limits`); ValueError if
    it does not converge or `pose` is not a rigid transform."""

def capsule_distances(model: RobotModel, q: _F64, points: _F64) -> dict[str, _F64]:
    """For obstacle points (k,3): closest points "rho" (n_caps,k,3) on each capsule's segment, "d" (n_caps,k)
    point-to-segment distances, "n" (n_caps,k,3) unit directions rho - p, and "J" (n_caps,k,3,7) the Jacobians of
    rho held fixed on the capsule's link. Capsule order is model.capsules()."""

def barrier_rows(controller: Controller) -> dict[str, Any]:
    """The last tick's barrier rows (32)-(34), obstacle-major (row = obstacle * n_capsules + capsule): A_bf (rows,7),
    b_bf, kappa (= d_i gamma sign(h)|h|^omega), A_z (rows,2), b_z, h, d, gap (d - D_s), d_dot, rho (rows,3),
    n (rows,3), and per row capsule, obstacle, interior, obstacle_interior, inside, floored. For a
    gravity-compensated input u,
    the rows predict d_i dh_i/dt = -A_bf u + b_bf - kappa."""

def barrier_rows_at(model: RobotModel, q: _F64, qd: _F64, obstacles: _F64,
                    settings: dict[str, Any] | None = None) -> dict[str, Any]:
    """The same rows at any state (q, qd) for obstacles (k,7) spheres [x, y, z, vx, vy, vz, r] or (k,13)
    capsules [a, va, r, b, vb] (b = a, vb = va: a sphere), with the [controller.safety] settings given
    (defaults otherwise); the null-space columns are zero (no controller state)."""

def solve_qp_instance(a: _F64, b: _F64, beta: float = 1.0, lo: _F64 | None = None,
                      hi: _F64 | None = None) -> tuple[str, tuple[float, float]]:
    """One QP (45): min 1/2 (z0^2 + beta^2 z1^2) s.t. a z <= b, lo <= z <= hi, by the safety layer's Clarabel
    code; returns (status, z)."""

@final
class Controller:
    def __new__(cls, model: RobotModel, settings: dict[str, Any], dt: float = 0.001) -> Self:
        """settings: the scenario's [controller] table (nested [controller.safety]); unknown keys, wrong types and
        impossible values raise ValueError naming the key (e.g. 'controller.safety.a_br: must be > 0')."""
    def reset(self, q: _F64) -> None:
        """Start of an episode at q (ValueError if q is not finite or J(q) is singular)."""
    def step(
        self,
        t: float,
        q: _F64,
        qd: _F64,
        ref_position: _F64,
        ref_quat: _F64,
        ref_linear_velocity: _F64,
        ref_angular_velocity: _F64,
        obstacles: _F64,
        ref_linear_acceleration: _F64 | None = None,
        ref_angular_acceleration: _F64 | None = None,
    ) -> _F64:
        """One control tick. obstacles: (k,7) sphere rows [x, y, z, vx, vy, vz, radius] or (k,13) capsule rows
        [a, va, radius, b, vb] (b = a, vb = va: a sphere), k may be 0. The reference accelerations (fed
        forward by `task_feedforward`) are optional: None is zero.
        Returns the commanded joint torque (7,) including gravity, saturated and rate-limited, always finite."""
    def telemetry(self) -> dict[str, Any]:
        """The last tick's signals: tau (7,), task_error (6,), z_dq, v_n, k_n, d_n, dk_n, dd_n, q_d (7,),
        q_mid_dist, tank, alpha, qp_status, qp_active, infeasible, h (n_caps,), d (n_caps,), h_min, ..."""
    def settings(self) -> dict[str, Any]:
        """The effective settings (every default filled in), shaped like the [controller] table; an
        infinite threshold (activation_h, activation_distance, solver.time_limit) is None.
        Controller(model, c.settings()) builds the same controller again."""
    @property
    def variant(self) -> str: ...

@final
class Recorder:
    """An MCAP recording of one episode. OSError when the file cannot be created or written; ValueError for
    bad arguments and for use after close(). Usable as a context manager (closes on exit). The open chunk
    is written out whenever it spans flush_period_s of simulated time: a killed run loses at most that."""

    def __new__(
        cls, path: str, model: RobotModel, metadata: dict[str, dict[str, str]], flush_period_s: float = 0.1
    ) -> Self: ...
    @property
    def path(self) -> str: ...
    @property
    def links(self) -> list[str]:
        """Link names of the per-link entries of /safety and /truth (the model's capsule order)."""
    def __enter__(self) -> Self: ...
    def __exit__(self, _exc_type: object = None, _exc_value: object = None, _traceback: object = None) -> bool: ...
    def record_tick(
        self,
        t: float,
        controller: Controller,
        q: _F64,
        qd: _F64,
        obstacles: _F64,
        ref_position: _F64,
        ref_quat: _F64,
        visuals: bool,
    ) -> None:
        """Writes /joint_states, /controller, /safety from the controller's last tick; with visuals also /tf and
        /scene (head spheres, end-effector reference, head-to-closest-point lines; the capsules are on /models)."""
    def record_truth(
        self,
        t: float,
        centre: _F64,
        closing: _F64,
        h: _F64,
        contacts: int,
        tip_position: _F64,
        tip_quat: _F64,
        ref_position: _F64,
        ref_quat: _F64,
        part: list[str] | None = None,
        safety_distance: _F64 | None = None,
        link_radius: _F64 | None = None,
        part_radius: _F64 | None = None,
    ) -> None:
        """Writes /truth: per-link arrays (links order; NaN allowed), tip and reference poses ([w, x, y, z]);
        optionally the body part ("person/part") of each link's values, their safety distance D_s, and the
        link's and the part's radius (the surface distance is (centre - part_radius) - link_radius)."""
    def register_json_channel(self, topic: str, schema_name: str, json_schema: str) -> None:
        """Declares an extra JSON channel (e.g. /metrics) with its JSON schema; once per topic."""
    def log_json(self, topic: str, t: float, json: str) -> None:
        """A message on a JSON channel declared with register_json_channel."""
    def log(self, t: float, level: str, message: str) -> None:
        """/log entry; level in {debug, info, warning, error, fatal}."""
    def log_static_scene(
        self,
        t: float,
        models: list[tuple[str, str, Sequence[float], str, bytes]],
        boxes: list[tuple[str, str, Sequence[float], Sequence[float], Sequence[float]]],
    ) -> None:
        """The static scene, once, on /models: models as (id, frame, pose [x, y, z, qw, qx, qy, qz], media type,
        file bytes), e.g. the link meshes; boxes as (id, frame, centre, size, rgba); each frame-locked."""
    def serve_live(self, host: str, port: int) -> int:
        """Serves every channel, as it is written, on a Foxglove WebSocket server at host:port (0: any free
        port) until close(); returns the port. OSError if it cannot listen there."""
    def attach(self, name: str, media_type: str, t: float, data: bytes) -> None:
        """Stores a file in the recording as an MCAP attachment (e.g. the URDF, the scenario)."""
    def flush(self) -> None: ...
    def close(self) -> None: ...

@final
class GroundTruth:
    """MuJoCo's ground truth per (body part, link) pair at the current state (after mj_step1 or
    mj_forward), from data.geom_xpos / geom_xmat / cvel / subtree_com and the contact list, read in place:
    the computation the EpisodeStepper runs every tick. Plant builds one (Plant.ground_truth)."""

    def __new__(
        cls,
        data: object,
        *,
        link_geoms: Sequence[int],
        link_bodies: Sequence[int],
        link_roots: Sequence[int],
        link_half: Sequence[float],
        link_radius: Sequence[float],
        part_radius: Sequence[float],
        geom_part: Sequence[int],
        geom_link: Sequence[int],
    ) -> Self: ...
    def compute(self, a: _F64, b: _F64, va: _F64, vb: _F64) -> dict[str, np.ndarray]:
        """(P, L) centre, surface, closing, rel_speed, contacts and (P, L, 3) point for the parts' segments
        a, b (P, 3) moving with va, vb."""

@final
class EpisodeStepper:
    """One episode's control ticks in one call each: reads MuJoCo's state after mj_step1 in place (views on
    `data` taken once), runs the controller, computes the ground truth from MuJoCo's geom poses, body
    velocities and contacts, keeps the per-tick series, writes /joint_states, /controller, /safety,
    /truth (/tf, /scene every visual_every ticks) and the /log events through `recorder`, checks the torque
    and writes it into data.ctrl, and moves the parts' mocaps to the next tick. Per-tick inputs are
    (n, ...) arrays, row i for tick k0 + i, given run by run (set_inputs, before the first tick too); the
    layout keywords come from Plant.stepper_layout(), `truth` (the plant's GroundTruth) says which geoms
    and bodies the links and parts are, `safety_distance` (P x L, row-major) and `a_br` make its barrier."""

    def __new__(
        cls,
        controller: Controller,
        recorder: Recorder | None,
        data: object,
        *,
        ticks: int,
        dt: float,
        qpos_adr: Sequence[int],
        dof_adr: Sequence[int],
        ctrl_max: Sequence[float],
        qd_max: Sequence[float],
        q_min: Sequence[float],
        q_max: Sequence[float],
        joint_names: Sequence[str],
        stop_on_reflex: bool,
        tip_body: int,
        part_mocaps: Sequence[int],
        ref_mocap: int,
        part_names: Sequence[str],
        visual_every: int,
        truth: GroundTruth,
        safety_distance: Sequence[float],
        a_br: float,
    ) -> Self: ...
    def set_inputs(
        self,
        *,
        k0: int,
        ref_position: _F64,
        ref_quat: _F64,
        ref_linear_velocity: _F64,
        ref_angular_velocity: _F64,
        ref_linear_acceleration: _F64,
        ref_angular_acceleration: _F64,
        part_a: _F64,
        part_b: _F64,
        part_va: _F64,
        part_vb: _F64,
        obstacles: _F64,
        encoder_noise: tuple[_F64, _F64] | None = None,
    ) -> None:
        """The next run of per-tick inputs: row i is tick k0 + i (the episode is fed in runs, so that its
        memory does not grow with its length)."""
    def place_tick(self, k: int) -> str | None:
        """Moves the parts' mocaps and the reference marker to tick k; an error message for a non-finite
        part state."""
    def tick(self, k: int) -> tuple[str, str] | None:
        """Tick k (see the class); None to integrate, else (kind, message), kind "controller" (nothing of
        the tick kept), "torque", "plant" or "reflex" (the tick kept and recorded)."""
    def part_h_min(self) -> list[float]:
        """Per body part, the smallest truth h over the links at the last tick."""
    def last_step(self) -> tuple[_F64, _F64, _F64]:
        """q and qd as the controller was given them at the last tick, and the torque it commanded."""
    def take_series(self, capacity: int = 0) -> dict[str, np.ndarray]:
        """The series kept since the last call (moved out), keyed and shaped as nscbf.metrics reads them
        (per pair (n, P, L)); room is left for `capacity` more rows."""
