//! Capsule geometry: the closest points of a link's segment and an obstacle (a point, or a segment for a
//! capsule obstacle), the distance d_i, the unit direction n_i, the Jacobian J_i of rho_i held fixed on
//! the link and Jdot_i qd. Everything is written into caller-owned storage; nothing allocates.

use nalgebra::{Vector3, Vector6};
use nscbf_model::{point_force, point_motion, Mat3x7, Mat7, Mat7x6, RobotData, RobotModel, Vec7, NV};

use super::barrier::PointMotion;
use super::Obstacle;

/// Below this centre distance (m) the direction (rho_i - rho_o)/d_i is numerically meaningless and the
/// fallback direction is used instead.
pub const MIN_DISTANCE: f64 = 1e-9;

/// A segment shorter than this (m) is a point.
const MIN_LENGTH: f64 = 1e-9;

/// Two segments are parallel when sin^2 of their angle is below this: their closest points are not
/// unique, and the one on the link is taken at an end (it does not slide).
const PARALLEL_SIN2: f64 = 1e-12;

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
    /// The segment of capsule `(frame, a, b)` at the pose in `data`, turning at `omega`, the angular
    /// velocity of the frame ([`BodyTerms::angular_velocity`]; zero at rest).
    pub fn compute(data: &RobotData, frame: usize, a: &Vector3<f64>, b: &Vector3<f64>, omega: &Vector3<f64>) -> Self {
        let pose = match data.frame_poses.get(frame) {
            Some(p) => p,
            None => return Self::default(),
        };
        let wa = pose * nalgebra::Point3::from(*a);
        let wb = pose * nalgebra::Point3::from(*b);
        let e = wb - wa;
        Self { a: wa.coords, e, e_dot: omega.cross(&e) }
    }
}

/// Closest points of one link segment and one obstacle, and what the barrier needs about them.
#[derive(Debug, Clone, Copy)]
pub struct ClosestPoint {
    /// rho_i: closest point of the link's segment (world, m).
    pub rho: Vector3<f64>,
    /// Segment parameter of rho_i in [0, 1].
    pub t: f64,
    /// True when 0 < t < 1: the closest point slides along the link's segment as things move.
    pub interior: bool,
    /// rho_o: closest point of the obstacle (its centre for a sphere; world, m).
    pub rho_o: Vector3<f64>,
    /// Parameter of rho_o along the obstacle's segment in [0, 1] (0 for a sphere).
    pub t_o: f64,
    /// True when 0 < t_o < 1: rho_o slides along the obstacle's segment.
    pub obstacle_interior: bool,
    /// d_i = |rho_i - rho_o| (m), >= 0.
    pub d: f64,
    /// n_i = (rho_i - rho_o) / d_i, unit; the fallback direction when d_i < MIN_DISTANCE.
    pub n: Vector3<f64>,
    /// True when `n` came from the fallback (d_i < MIN_DISTANCE).
    pub n_fallback: bool,
}

impl ClosestPoint {
    /// Closest point of `seg` to the point `p`. `previous`: the last tick's direction for this pair, used
    /// as the fallback when the point lies on the segment; otherwise a unit normal of the segment.
    pub fn compute(seg: &WorldSegment, p: &Vector3<f64>, previous: Option<&Vector3<f64>>) -> Self {
        let e2 = seg.e.norm_squared();
        let t = if e2 > 0.0 { ((p - seg.a).dot(&seg.e) / e2).clamp(0.0, 1.0) } else { 0.0 };
        let t = if t.is_finite() { t } else { 0.0 };
        Self::at(seg, t, e2 > 0.0, p, &Vector3::zeros(), 0.0, false, previous)
    }

    /// Closest points of `seg` and `obstacle` (a point, or a segment for a capsule obstacle).
    pub fn to_obstacle(seg: &WorldSegment, obstacle: &Obstacle, previous: Option<&Vector3<f64>>) -> Self {
        let (f, _) = obstacle.axis();
        if f == Vector3::zeros() {
            return Self::compute(seg, &obstacle.position, previous);
        }
        let (s, t) = segment_parameters(&seg.a, &seg.e, &obstacle.position, &f);
        let p = obstacle.position + f * t;
        let free = |x: f64, v: &Vector3<f64>| x > 0.0 && x < 1.0 && v.norm() >= MIN_LENGTH;
        Self::at(seg, s, free(s, &seg.e), &p, &f, t, free(t, &f), previous)
    }

    #[allow(clippy::too_many_arguments)]
    fn at(
        seg: &WorldSegment,
        t: f64,
        slides: bool,
        rho_o: &Vector3<f64>,
        f: &Vector3<f64>,
        t_o: f64,
        obstacle_interior: bool,
        previous: Option<&Vector3<f64>>,
    ) -> Self {
        let rho = seg.a + seg.e * t;
        let delta = rho - rho_o;
        let d = delta.norm();
        let (n, n_fallback) = if d >= MIN_DISTANCE && d.is_finite() {
            (delta / d, false)
        } else {
            let prev = previous.filter(|v| v.iter().all(|x| x.is_finite()) && (v.norm() - 1.0).abs() < 1e-6);
            (prev.copied().unwrap_or_else(|| common_normal(&seg.e, f)), true)
        };
        Self {
            rho,
            t,
            interior: slides && t > 0.0 && t < 1.0,
            rho_o: *rho_o,
            t_o,
            obstacle_interior,
            d: if d.is_finite() { d } else { 0.0 },
            n,
            n_fallback,
        }
    }
}

/// Parameters (s, t) in [0, 1]^2 of the closest points a + s e and c + t f of two segments, for any
/// lengths (a zero-length segment is a point) and directions (parallel ones: one point at an end of its
/// segment, so that the two never slide together where their Hessian is singular). Ericson,
/// Real-Time Collision Detection (2005), 5.1.9: the unconstrained minimiser, clamped, and the other
/// parameter recomputed for the clamped one, which is the constrained minimiser (the problem is convex).
pub fn segment_parameters(a: &Vector3<f64>, e: &Vector3<f64>, c: &Vector3<f64>, f: &Vector3<f64>) -> (f64, f64) {
    let r = a - c;
    let (ee, ff, fr) = (e.norm_squared(), f.norm_squared(), f.dot(&r));
    let tiny = MIN_LENGTH * MIN_LENGTH;
    let unit = |x: f64| if x.is_finite() { x.clamp(0.0, 1.0) } else { 0.0 };
    if ee <= tiny && ff <= tiny {
        return (0.0, 0.0);
    }
    if ee <= tiny {
        return (0.0, unit(fr / ff));
    }
    let er = e.dot(&r);
    if ff <= tiny {
        return (unit(-er / ee), 0.0);
    }
    let ef = e.dot(f);
    let denom = ee * ff - ef * ef;
    let mut s = if denom > PARALLEL_SIN2 * ee * ff { unit((ef * fr - er * ff) / denom) } else { 0.0 };
    let t = (ef * s + fr) / ff;
    let t = if t < 0.0 {
        s = unit(-er / ee);
        0.0
    } else if t > 1.0 {
        s = unit((ef - er) / ee);
        1.0
    } else {
        t
    };
    (s, if t.is_finite() { t } else { 0.0 })
}

/// A unit vector perpendicular to both `e` and `f` where they span a plane, else to `e` (or `f`).
fn common_normal(e: &Vector3<f64>, f: &Vector3<f64>) -> Vector3<f64> {
    let c = e.cross(f);
    let cn = c.norm();
    if cn > PARALLEL_SIN2.sqrt() * e.norm() * f.norm() && cn.is_finite() && cn > 0.0 {
        c / cn
    } else if e.norm() >= MIN_LENGTH {
        segment_normal(e)
    } else {
        segment_normal(f)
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

/// The joint-space products every point of a body shares, formed once per tick: the body's motion for qd
/// and for M^-1 C qd, and K_b = M^-1 [S_0 .. S_b]^T ([`RobotModel::body_motions`],
/// [`RobotModel::body_inverse_inertia_jacobians`]). A pair's [`PointMotion`] then costs two cross
/// products and one 7 x 6 product instead of its 3 x 7 Jacobian and three products with it (with 32
/// obstacle points: 256 pairs on 8 capsules; docs/performance.md).
#[derive(Debug, Clone)]
pub struct BodyTerms {
    velocity: [Vector6<f64>; NV],
    minv_c_qd: [Vector6<f64>; NV],
    minv_jt: [Mat7x6; NV],
}

impl Default for BodyTerms {
    fn default() -> Self {
        Self { velocity: [Vector6::zeros(); NV], minv_c_qd: [Vector6::zeros(); NV], minv_jt: [Mat7x6::zeros(); NV] }
    }
}

impl BodyTerms {
    /// The products at the state in `data` (after `model.update`), M^-1 and M^-1 C qd.
    pub fn update(&mut self, model: &RobotModel, data: &RobotData, qd: &Vec7, mass_inv: &Mat7, minv_c_qd: &Vec7) {
        self.velocity = model.body_motions(data, qd);
        self.minv_c_qd = model.body_motions(data, minv_c_qd);
        model.body_inverse_inertia_jacobians(data, mass_inv, &mut self.minv_jt);
    }

    /// The angular velocity of `frame` (zero for a frame that does not move).
    pub fn angular_velocity(&self, model: &RobotModel, frame: usize) -> Vector3<f64> {
        model.frame_body(frame).filter(|&b| b < NV).map_or_else(Vector3::zeros, |b| self.velocity[b].fixed_rows::<3>(0).into_owned())
    }

    /// The row's products for the world point `rho` held on `frame` and the direction `n`: those of
    /// [`PointMotion::from_jacobian`] (zero on a frame that does not move).
    pub fn point(&self, model: &RobotModel, data: &RobotData, frame: usize, rho: &Vector3<f64>, n: &Vector3<f64>) -> PointMotion {
        let jdot_qd = model.point_jdot_qd(data, frame, rho);
        match model.frame_body(frame).filter(|&b| b < NV) {
            Some(b) => PointMotion {
                velocity: point_motion(&self.velocity[b], rho),
                j_minv_c_qd: point_motion(&self.minv_c_qd[b], rho),
                jdot_qd,
                minv_jt_n: self.minv_jt[b] * point_force(rho, n),
            },
            None => PointMotion { velocity: Vector3::zeros(), j_minv_c_qd: Vector3::zeros(), jdot_qd, minv_jt_n: Vec7::zeros() },
        }
    }
}
