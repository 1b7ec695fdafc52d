//! Point-to-capsule geometry: the closest point rho_i of a link's segment to an obstacle point, the
//! distance d_i, the unit direction n_i, the Jacobian J_i of rho_i held fixed on the link and
//! Jdot_i qd. Everything is written into caller-owned storage; nothing allocates.

use nalgebra::Vector3;
use nscbf_model::{Mat3x7, Mat6x7, RobotData, RobotModel, Vec7};

/// Below this centre distance (m) the direction (rho_i - rho_o)/d_i is numerically meaningless and the
/// fallback direction is used instead.
pub const MIN_DISTANCE: f64 = 1e-9;

/// A link capsule's segment in world coordinates at the current tick.
#[derive(Debug, Clone, Copy, Default)]
pub struct WorldSegment {
    /// Segment end a (world, m).
    pub a: Vector3<f64>,
    /// e = b - a (world, m).
    pub e: Vector3<f64>,
    /// de/dt = omega x e (world, m/s), omega the angular velocity of the capsule's frame.
    pub e_dot: Vector3<f64>,
}

impl WorldSegment {
    /// The segment of capsule `(frame, a, b)` at the pose in `data`; `frame_jac` is scratch for the
    /// frame's 6x7 Jacobian, whose angular rows give omega = J_w qd.
    pub fn compute(
        model: &RobotModel,
        data: &RobotData,
        frame: usize,
        a: &Vector3<f64>,
        b: &Vector3<f64>,
        qd: &Vec7,
        frame_jac: &mut Mat6x7,
    ) -> Self {
        let pose = match data.frame_poses.get(frame) {
            Some(p) => p,
            None => return Self::default(),
        };
        let wa = pose * nalgebra::Point3::from(*a);
        let wb = pose * nalgebra::Point3::from(*b);
        let e = wb - wa;
        model.frame_jacobian(data, frame, frame_jac);
        let omega = frame_jac.fixed_rows::<3>(3) * qd;
        Self { a: wa.coords, e, e_dot: omega.cross(&e) }
    }
}

/// Closest point of one segment to one obstacle point, and what the barrier needs about it.
#[derive(Debug, Clone, Copy)]
pub struct ClosestPoint {
    /// rho_i: closest point of the segment (world, m).
    pub rho: Vector3<f64>,
    /// Segment parameter of rho_i in [0, 1].
    pub t: f64,
    /// True when 0 < t < 1: the closest point slides along the segment as the link moves.
    pub interior: bool,
    /// d_i = |rho_i - rho_o| (m), >= 0.
    pub d: f64,
    /// n_i = (rho_i - rho_o) / d_i, unit; the fallback direction when d_i < MIN_DISTANCE.
    pub n: Vector3<f64>,
    /// True when `n` came from the fallback (d_i < MIN_DISTANCE).
    pub n_fallback: bool,
}

impl ClosestPoint {
    /// Closest point of `seg` to `p`. `previous`: the last tick's direction for this pair, used as the
    /// fallback when the point lies on the segment; otherwise a unit normal of the segment.
    pub fn compute(seg: &WorldSegment, p: &Vector3<f64>, previous: Option<&Vector3<f64>>) -> Self {
        let e2 = seg.e.norm_squared();
        let t = if e2 > 0.0 { ((p - seg.a).dot(&seg.e) / e2).clamp(0.0, 1.0) } else { 0.0 };
        let t = if t.is_finite() { t } else { 0.0 };
        let rho = seg.a + seg.e * t;
        let delta = rho - p;
        let d = delta.norm();
        let (n, n_fallback) = if d >= MIN_DISTANCE && d.is_finite() {
            (delta / d, false)
        } else {
            let prev = previous.filter(|v| v.iter().all(|x| x.is_finite()) && (v.norm() - 1.0).abs() < 1e-6);
            (prev.copied().unwrap_or_else(|| segment_normal(&seg.e)), true)
        };
        Self { rho, t, interior: t > 0.0 && t < 1.0 && e2 > 0.0, d: if d.is_finite() { d } else { 0.0 }, n, n_fallback }
    }
}

/// A unit vector perpendicular to `e` (world z when `e` is zero).
pub fn segment_normal(e: &Vector3<f64>) -> Vector3<f64> {
    let norm = e.norm();
    if !(norm > 0.0 && norm.is_finite()) {
        return Vector3::z();
    }
    let u = e / norm;
    // Cross with the world axis least aligned with e: never near-parallel.
    let axis = if u.x.abs() <= u.y.abs() && u.x.abs() <= u.z.abs() {
        Vector3::x()
    } else if u.y.abs() <= u.z.abs() {
        Vector3::y()
    } else {
        Vector3::z()
    };
    let c = u.cross(&axis);
    c / c.norm()
}

/// J_i (3x7) of the world point `rho` held fixed on `frame`, and Jdot_i qd (needs `model.update`).
pub fn point_kinematics(
    model: &RobotModel,
    data: &RobotData,
    frame: usize,
    rho: &Vector3<f64>,
    jac: &mut Mat3x7,
) -> Vector3<f64> {
    model.point_jacobian(data, frame, rho, jac);
    model.point_jdot_qd(data, frame, rho)
}
