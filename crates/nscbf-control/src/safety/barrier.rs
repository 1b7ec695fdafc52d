//! One SCBF (31) per (link capsule, obstacle) pair and its constraint row (32)-(33), mapped onto
//! z = [dk_n, dd_n] by (34). The derivation, the relative-velocity form and every edge case are in
//! docs/safety.md; the code follows it term by term.

use nalgebra::Vector3;
use nscbf_model::{Mat3x7, Mat7, Vec7};

use super::capsule::{ClosestPoint, WorldSegment};
use super::settings::{ObstacleMotion, SafetySettings};
use super::Obstacle;

/// The per-tick quantities every row shares.
pub struct RowContext<'a> {
    /// N^T as a column.
    pub n_t: &'a Vec7,
    /// The null-space spring's displacement as the controller applies it: Z dq, saturated (scalar, r = 1).
    pub z_dq: f64,
    /// v_N.
    pub v_n: f64,
    /// k^d, the nominal input (gravity excluded).
    pub u_nominal: &'a Vec7,
}

/// Everything about one barrier row at the last tick (recorded, and returned to Python).
#[derive(Debug, Clone, Copy, Default)]
pub struct BarrierRow {
    /// Capsule index (model.capsules() order).
    pub capsule: usize,
    /// Obstacle point index.
    pub obstacle: usize,
    /// h_i (31), signed-root form (m/s).
    pub h: f64,
    /// d_i = |rho_i - rho_o| (m).
    pub d: f64,
    /// d_i - D_s,i (m), D_s,i = r_r,i + r_o + margin.
    pub gap: f64,
    /// d/dt d_i = n_i . v_rel (m/s).
    pub d_dot: f64,
    /// rho_i (world, m).
    pub rho: Vector3<f64>,
    /// n_i (unit).
    pub n: Vector3<f64>,
    /// A_BF,i (32) as a row over u (1x7).
    pub a_bf: [f64; 7],
    /// b_BF,i (33).
    pub b_bf: f64,
    /// d_i gamma sign(h_i)|h_i|^omega, the class-K term inside b_BF,i.
    pub kappa: f64,
    /// A'_BF,i (34) over z = [dk_n, dd_n].
    pub a_z: [f64; 2],
    /// b'_BF,i (34).
    pub b_z: f64,
    /// True when the row was relaxed to `0 <= 1` (beyond activation_h / activation_distance).
    pub relaxed: bool,
    /// True when d_i <= D_s,i (outside the safe distance: the signed root is used).
    pub inside: bool,
    /// True when the sqrt_floor bounded the a/sqrt term (|2 a (d - D_s)| < sqrt_floor^2).
    pub floored: bool,
    /// True when n_i came from the fallback direction (d_i below MIN_DISTANCE).
    pub n_fallback: bool,
    /// True when rho_i is strictly inside the segment (it slides as the link moves).
    pub interior: bool,
    /// True when the obstacle's closest point is strictly inside its segment (a capsule obstacle).
    pub obstacle_interior: bool,
}

/// What a row needs from the kinematics of rho_i held fixed on its link: the products of its Jacobian J_i.
#[derive(Debug, Clone, Copy)]
pub struct PointMotion {
    /// J_i qd, the point's velocity.
    pub velocity: Vector3<f64>,
    /// J_i M^-1 C qd.
    pub j_minv_c_qd: Vector3<f64>,
    /// Jdot_i qd.
    pub jdot_qd: Vector3<f64>,
    /// M^-1 J_i^T n_i.
    pub minv_jt_n: Vec7,
}

impl PointMotion {
    /// The products formed from J_i itself (3 x 7), the definition; the safety layer forms the same ones
    /// per body ([`super::capsule::BodyTerms`]), equal up to rounding.
    pub fn from_jacobian(jac: &Mat3x7, jdot_qd: &Vector3<f64>, n: &Vector3<f64>, qd: &Vec7, mass_inv: &Mat7, minv_c_qd: &Vec7) -> Self {
        Self { velocity: jac * qd, j_minv_c_qd: jac * minv_c_qd, jdot_qd: *jdot_qd, minv_jt_n: mass_inv * (jac.transpose() * n) }
    }
}

/// sign(h) |h|^omega: the class-K term for any sign of h and any omega > 0, never NaN for finite h.
pub fn class_k(h: f64, omega: f64) -> f64 {
    if h == 0.0 {
        return 0.0;
    }
    let m = h.abs();
    // powf costs ~120 instructions, a quarter of a row; the exponents scenes use need none of it (exact
    // for 1 and 2, within an ulp of powf for 1.5).
    let power = if omega == 1.0 {
        m
    } else if omega == 1.5 {
        m * m.sqrt()
    } else if omega == 2.0 {
        m * m
    } else {
        m.powf(omega)
    };
    h.signum() * power
}

/// The signed root of (31), sroot(2 a_br gap), gap = d_i - D_s,i: continuous through d = D_s and
/// increasing in d, so h = sroot + d_dot keeps its meaning outside the safe distance.
pub fn braking_root(a_br: f64, gap: f64) -> f64 {
    let theta = 2.0 * a_br * gap;
    let root_abs = theta.abs().sqrt();
    if theta >= 0.0 {
        root_abs
    } else {
        -root_abs
    }
}

/// Builds the row for one pair; `motion` holds the products of J_i, rho_i's Jacobian on the link.
pub fn barrier_row(
    settings: &SafetySettings,
    ctx: &RowContext<'_>,
    seg: &WorldSegment,
    cp: &ClosestPoint,
    motion: &PointMotion,
    capsule_radius: f64,
    obstacle: &Obstacle,
) -> BarrierRow {
    let a_br = settings.a_br;
    let d = cp.d;
    let n = cp.n;
    let v_point = motion.velocity;
    // The obstacle's closest point is held on it like rho_i on the link: its velocity, and the rate of
    // its segment's direction (zero for a sphere, and for the paper's still obstacle).
    let (f, f_rate) = obstacle.axis();
    let (v_rel, f_dot) = match settings.obstacle_motion {
        ObstacleMotion::Relative => (v_point - obstacle.velocity_at(cp.t_o), f_rate),
        ObstacleMotion::Still => (v_point, Vector3::zeros()),
    };
    let d_dot = n.dot(&v_rel);
    let d_s = capsule_radius + obstacle.radius + settings.margin;
    let root = braking_root(a_br, d - d_s);
    let root_abs = root.abs();
    let h = root + d_dot;
    // d/dt of the signed root is a d_dot / sqrt|theta| on both sides; the floor keeps it finite at 0.
    let floored = root_abs < settings.sqrt_floor;
    let root_rate = a_br * d_dot / root_abs.max(settings.sqrt_floor);

    // (32): A_BF = -Delta^T J M^-1 = -d n^T J M^-1 (M^-1 symmetric).
    let a_bf_col = -motion.minv_jt_n * d;
    // (33), relative form: with the obstacle's acceleration taken as zero (bounded by
    // obstacle_accel_bound when set), d (dh/dt + gamma phi(h)) >= 0.
    let tangential = (v_rel.norm_squared() - d_dot * d_dot).max(0.0);
    let drift = d * n.dot(&(motion.jdot_qd - motion.j_minv_c_qd));
    let kappa = d * settings.gamma * class_k(h, settings.omega);
    // The closest points slide along the segments: d'' loses c^T M^-1 c over the sliding ones
    // (docs/safety.md "Time derivative").
    let slide = if settings.sliding_correction { sliding_term(seg, cp, &f, &f_dot, &v_rel) } else { 0.0 };
    let b_bf = d * root_rate + tangential + drift + kappa - d * settings.obstacle_accel_bound - slide;

    // (34): the added torque is N^T [Z dq, -v_N] z.
    let a_nt = a_bf_col.dot(ctx.n_t);
    let mut a_z = [a_nt * ctx.z_dq, -a_nt * ctx.v_n];
    let mut b_z = b_bf - a_bf_col.dot(ctx.u_nominal);
    let relaxed = h > settings.activation_h || d > settings.activation_distance;
    if relaxed {
        a_z = [0.0; 2];
        b_z = 1.0;
    }
    let mut a_bf = [0.0; 7];
    for (k, v) in a_bf.iter_mut().enumerate() {
        *v = a_bf_col[k];
    }
    BarrierRow {
        capsule: 0,
        obstacle: 0,
        h,
        d,
        gap: d - d_s,
        d_dot,
        rho: cp.rho,
        n,
        a_bf,
        b_bf,
        kappa,
        a_z,
        b_z,
        relaxed,
        inside: root < 0.0,
        floored,
        n_fallback: cp.n_fallback,
        interior: cp.interior,
        obstacle_interior: cp.obstacle_interior,
    }
}

/// d c^T M^-1 c: what the closest points' sliding takes from d d''. With D(s, t) = |a + s e - c - t f| and
/// the sliding parameters F (interior ones), d_x D = 0 on F (envelope theorem), so
/// d'' = d_tt D - g_F^T H_FF^-1 g_F with g = d_x d_t D = c / d and H = d_xx D = M / d:
/// c_s = d n . e_dot + e . v_rel, c_t = -(d n . f_dot + f . v_rel), M = [[e.e, -e.f], [-e.f, f.f]].
fn sliding_term(seg: &WorldSegment, cp: &ClosestPoint, f: &Vector3<f64>, f_dot: &Vector3<f64>, v_rel: &Vector3<f64>) -> f64 {
    let (d, n, e) = (cp.d, &cp.n, &seg.e);
    let c_s = d * n.dot(&seg.e_dot) + e.dot(v_rel);
    let c_t = -(d * n.dot(f_dot) + f.dot(v_rel));
    let (ee, ff, ef) = (e.norm_squared(), f.norm_squared(), e.dot(f));
    let term = match (cp.interior && ee > 0.0, cp.obstacle_interior && ff > 0.0) {
        (false, false) => 0.0,
        (true, false) => c_s * c_s / ee,
        (false, true) => c_t * c_t / ff,
        (true, true) => {
            // Both slide only where the segments are not parallel (capsule.rs), so det > 0.
            let det = ee * ff - ef * ef;
            (ff * c_s * c_s + 2.0 * ef * c_s * c_t + ee * c_t * c_t) / det
        }
    };
    if term.is_finite() {
        term
    } else {
        0.0
    }
}

impl BarrierRow {
    /// True when every number in the row is finite (asserted by the tests, checked every tick).
    pub fn is_finite(&self) -> bool {
        // x - x is +0 for a finite x and NaN otherwise, so the sum is 0 exactly when every number is
        // finite: no branch per number (the chained iterator cost 300 instructions per row, a third of
        // the row; 22 early-exit tests still 80).
        let scalars = [self.h, self.d, self.gap, self.d_dot, self.b_bf, self.kappa, self.b_z, self.a_z[0], self.a_z[1]];
        let vectors = [self.rho.x, self.rho.y, self.rho.z, self.n.x, self.n.y, self.n.z];
        #[allow(clippy::eq_op)] // x - x is the finiteness test itself (above)
        let zero_if_finite = |xs: &[f64]| xs.iter().fold(0.0, |acc, x| acc + (x - x));
        zero_if_finite(&scalars) + zero_if_finite(&self.a_bf) + zero_if_finite(&vectors) == 0.0
    }
}
