//! The Franka Panda (any 7-DoF serial arm of revolute joints) loaded from URDF: validation, forward
//! kinematics, geometric Jacobians, Jdot*qd, the mass matrix (CRBA), a Coriolis matrix (Christoffel
//! symbols, so that dM/dt - 2C is skew-symmetric) and gravity (RNEA).
//!
//! Pinocchio's Model/Data split: [`RobotModel`] never changes after loading, [`RobotData`] is the
//! workspace built once from it and reused; [`RobotModel::update`] allocates nothing.
//!
//! ```no_run
//! use nscbf_model::{RobotData, RobotModel, Vec7};
//! let model = RobotModel::from_urdf_file("models/panda.urdf".as_ref(), "panda_link8")?;
//! let mut data = RobotData::new(&model);
//! model.update(&mut data, &model.q_mid(), &Vec7::zeros());
//! println!("tip at {}, M[0,0] = {}", data.tip_pose.translation.vector, data.mass[(0, 0)]);
//! # Ok::<(), nscbf_model::ModelError>(())
//! ```

mod dynamics;
mod error;
mod loader;
mod spatial;
mod xml;

use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Matrix6, SMatrix, SVector, Unit, Vector3, Vector6};

pub use dynamics::{point_force, point_motion};
pub use error::ModelError;

/// Number of joints (degrees of freedom), fixed at compile time.
pub const NV: usize = 7;
/// A joint-space vector (dim NV).
pub type Vec7 = SVector<f64, NV>;
/// A joint-space matrix (NV x NV).
pub type Mat7 = SMatrix<f64, NV, NV>;
/// A 6 x NV Jacobian, linear rows first.
pub type Mat6x7 = SMatrix<f64, 6, NV>;
/// A 3 x NV point Jacobian.
pub type Mat3x7 = SMatrix<f64, 3, NV>;
/// An NV x 6 map from a spatial force to joint space (see [`RobotModel::body_inverse_inertia_jacobians`]).
pub type Mat7x6 = SMatrix<f64, NV, 6>;

/// A collision capsule: the segment `a`-`b` in the frame `frame`, inflated by `radius`.
#[derive(Debug, Clone, PartialEq)]
pub struct Capsule {
    /// Index into [`RobotModel::frame_names`] of the frame the capsule is fixed to.
    pub frame: usize,
    /// Segment end, in the frame `frame` (m).
    pub a: Vector3<f64>,
    /// Other segment end, in the frame `frame` (m).
    pub b: Vector3<f64>,
    /// Radius (m), > 0.
    pub radius: f64,
    /// The `<collision name=..>`, or the link name when the collision is unnamed.
    pub name: String,
}

/// One link of the chain, in chain order (frame k's parent is frame k-1).
#[derive(Debug, Clone)]
struct Frame {
    /// Pose in the parent frame at q = 0 (the joint origin); identity for the root.
    origin: Isometry3<f64>,
    /// The revolute joint (0..NV) that rotates this frame about its own axis, if any.
    joint: Option<usize>,
    /// The moving body (index of the last revolute joint up to here); None before the first joint.
    body: Option<usize>,
}

/// Mass properties of one moving body (a revolute joint's child plus the frames fixed to it), in the
/// frame of that child link.
#[derive(Debug, Clone)]
struct Body {
    mass: f64,
    com: Vector3<f64>,
    /// Rotational inertia about `com`.
    inertia: Matrix3<f64>,
}

/// The immutable robot: chain, limits, mass properties, capsules.
#[derive(Debug, Clone)]
pub struct RobotModel {
    frame_names: Vec<String>,
    joint_names: Vec<String>,
    frames: Vec<Frame>,
    /// Joint axes, unit, in the frame of the joint's child link.
    axes: [Unit<Vector3<f64>>; NV],
    /// Frame index of each joint's child link.
    joint_frame: [usize; NV],
    bodies: [Body; NV],
    tip: usize,
    q_min: Vec7,
    q_max: Vec7,
    qd_max: Vec7,
    tau_max: Vec7,
    capsules: Vec<Capsule>,
    /// Gravity acceleration in the world frame (m/s^2).
    gravity: Vector3<f64>,
}

/// The workspace of one [`RobotModel`], filled by [`RobotModel::update_kinematics`] /
/// [`RobotModel::update`]. Built once by [`RobotData::new`]; never reallocates.
#[derive(Debug, Clone)]
pub struct RobotData {
    /// World pose of every frame, indexed like [`RobotModel::frame_names`] (update_kinematics).
    pub frame_poses: Vec<Isometry3<f64>>,
    /// World pose of the tip frame (update_kinematics).
    pub tip_pose: Isometry3<f64>,
    /// Geometric Jacobian of the tip, world frame, `[linear; angular]` (6 x NV, update_kinematics).
    pub jacobian: Mat6x7,
    /// Jdot*qd of the tip: classical linear acceleration of its origin and angular acceleration at
    /// qdd = 0 (update).
    pub jdot_qd: Vector6<f64>,
    /// Joint-space mass matrix M(q) (NV x NV, update).
    pub mass: Mat7,
    /// Coriolis matrix C(q, qd), Christoffel form: dM/dt - 2C is skew-symmetric (update).
    pub coriolis: Mat7,
    /// C qd, the Coriolis and centrifugal torque at (q, qd), formed once (update): the controller's laws,
    /// rows and guard all need it.
    pub coriolis_qd: Vec7,
    /// Gravity torque G(q), so that tau = M qdd + C qd + G (update).
    pub gravity: Vec7,
    /// Per joint: motion subspace `[z; o x z]` in world coordinates (update_kinematics).
    motion: [Vector6<f64>; NV],
    /// Per body: spatial velocity (update).
    velocity: [Vector6<f64>; NV],
    /// Per joint: time derivative of `motion` (update).
    motion_dot: [Vector6<f64>; NV],
    /// Per body: spatial acceleration at qdd = 0, gravity excluded (update).
    bias_acc: [Vector6<f64>; NV],
    /// Per body: spatial inertia about the world origin (update).
    inertia: [Matrix6<f64>; NV],
}

impl RobotData {
    /// A workspace sized for `model` (the only allocation).
    pub fn new(model: &RobotModel) -> Self {
        Self {
            frame_poses: vec![Isometry3::identity(); model.frames.len()],
            tip_pose: Isometry3::identity(),
            jacobian: Mat6x7::zeros(),
            jdot_qd: Vector6::zeros(),
            mass: Mat7::identity(),
            coriolis: Mat7::zeros(),
            coriolis_qd: Vec7::zeros(),
            gravity: Vec7::zeros(),
            motion: [Vector6::zeros(); NV],
            velocity: [Vector6::zeros(); NV],
            motion_dot: [Vector6::zeros(); NV],
            bias_acc: [Vector6::zeros(); NV],
            inertia: [Matrix6::zeros(); NV],
        }
    }
}

impl RobotModel {
    /// Loads and validates a URDF file; `tip` names the frame of [`RobotData::tip_pose`]. Meshes are never
    /// resolved. Errors are [`ModelError::InFile`] naming `path`.
    pub fn from_urdf_file(path: &Path, tip: &str) -> Result<Self, ModelError> {
        use std::io::Read;
        let name = path.display().to_string();
        let io = |source| ModelError::Io { path: name.clone(), source };
        // Read at most one byte past the limit, so that a huge file is refused without reading it whole.
        let mut xml = String::new();
        std::fs::File::open(path)
            .and_then(|f| f.take(loader::MAX_URDF_BYTES as u64 + 1).read_to_string(&mut xml))
            .map_err(io)?;
        Self::from_urdf_str(&xml, tip).map_err(|e| ModelError::InFile {
            path: name,
            source: Box::new(e),
        })
    }

    /// Loads and validates a URDF document (see [`ModelError`] for what is checked).
    pub fn from_urdf_str(xml: &str, tip: &str) -> Result<Self, ModelError> {
        loader::load(xml, tip)
    }

    /// Every link of the chain, root first (panda_link0 .. panda_hand_tcp).
    pub fn frame_names(&self) -> &[String] {
        &self.frame_names
    }

    /// The NV revolute joints, root first.
    pub fn joint_names(&self) -> &[String] {
        &self.joint_names
    }

    /// Index of the frame called `name`.
    pub fn frame_index(&self, name: &str) -> Option<usize> {
        self.frame_names.iter().position(|n| n == name)
    }

    /// Index of the tip frame.
    pub fn tip_frame(&self) -> usize {
        self.tip
    }

    /// Lower joint limits (rad).
    pub fn q_min(&self) -> &Vec7 {
        &self.q_min
    }

    /// Upper joint limits (rad).
    pub fn q_max(&self) -> &Vec7 {
        &self.q_max
    }

    /// Joint speed limits (rad/s).
    pub fn qd_max(&self) -> &Vec7 {
        &self.qd_max
    }

    /// Joint torque limits (Nm).
    pub fn tau_max(&self) -> &Vec7 {
        &self.tau_max
    }

    /// The middle of the joint range, (q_min + q_max) / 2.
    pub fn q_mid(&self) -> Vec7 {
        (self.q_min + self.q_max) * 0.5
    }

    /// The collision capsules, in file order (root first).
    pub fn capsules(&self) -> &[Capsule] {
        &self.capsules
    }
}

#[cfg(test)]
mod tests;
