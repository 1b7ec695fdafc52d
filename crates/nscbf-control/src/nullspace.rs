//! Null space of the tip Jacobian for r = n - m = 1, eqs. (5)-(6) with W = M.
//!
//! Z is the 1x7 row with J Z^T = 0 built from the signed 6x6 minors of J (the generalised cross product of
//! J's six rows): Z_j = (-1)^j det(J without column j). It is a polynomial in J, hence smooth, with a sign
//! fixed by the configuration, and its norm is sqrt(det(J J^T)), Yoshikawa's manipulability. We normalise
//! it to |Z| = 1 because the meaning of d_n depends on the scale: v_N = N qd is then the joint speed along
//! the unit null direction (rad/s) and d_n is in Nms/rad; M_N = Z M Z^T is in kg m^2.

use nalgebra::{Matrix6, Vector6};
use nscbf_model::{Mat6x7, Mat7, Vec7, NV};

/// Below this manipulability sqrt(det(J J^T)) the minors no longer define the null direction reliably
/// (the Panda's is 1e-3 .. 0.12 over its workspace); the tracker then keeps the previous Z projected.
pub const RANK_EPS: f64 = 1e-6;

/// Damping (squared) of the projection used at rank loss, in units of J J^T's eigenvalues.
const PROJECTION_DAMPING: f64 = 1e-8;

/// Z, N and M_N at one configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NullSpace {
    /// Z^T: unit null vector of the tip Jacobian, J z = 0.
    pub z: Vec7,
    /// N^T = M Z^T / (Z M Z^T): the column whose dot with qd is v_N and which maps a null-space force to torque.
    pub n_t: Vec7,
    /// M_N = Z M Z^T (kg m^2).
    pub m_n: f64,
    /// sqrt(det(J J^T)), the norm of the unnormalised minors vector.
    pub manipulability: f64,
    /// The minors vanished (J lost rank); z is the previous one projected onto J's null space.
    pub rank_deficient: bool,
}

impl NullSpace {
    /// v_N = N qd.
    pub fn velocity(&self, qd: &Vec7) -> f64 {
        self.n_t.dot(qd)
    }
}

/// The signed minors vector c with c_j = (-1)^j det(J without column j); J c = 0 and |c| = sqrt(det(J J^T)).
pub fn minors_null_vector(j: &Mat6x7) -> Vec7 {
    let mut c = Vec7::zeros();
    for col in 0..NV {
        let mut minor = Matrix6::<f64>::zeros();
        for (k, src) in (0..NV).filter(|&k| k != col).enumerate() {
            minor.set_column(k, &j.column(src));
        }
        let sign = if col % 2 == 0 { 1.0 } else { -1.0 };
        c[col] = sign * minor.determinant();
    }
    c
}

/// The same vector as [`minors_null_vector`] from one 7x7 LU instead of seven 6x6 ones, given a vector
/// `near` roughly along it (the previous Z): with B = [J; near^T], the cofactors of B's last row are the
/// minors, i.e. c = det(B) B^-1 e_7. Falls back to the seven minors when `near` is more than ~84 degrees
/// off (B^-1 e_7 = x has near . x = 1, so |x| |near| = 1 / cos(angle)).
pub fn minors_null_vector_near(j: &Mat6x7, near: &Vec7) -> Vec7 {
    let mut b = Mat7::zeros();
    b.fixed_rows_mut::<6>(0).copy_from(j);
    b.set_row(6, &near.transpose());
    let lu = b.lu();
    let det = lu.determinant();
    match lu.solve(&Vec7::from_fn(|i, _| if i == NV - 1 { 1.0 } else { 0.0 })) {
        Some(x) if x.norm() * near.norm() < 10.0 && det != 0.0 && x.iter().all(|v| v.is_finite()) => x * det,
        _ => minors_null_vector(j),
    }
}

/// Z, N, M_N from J and M with Z's sign as the minors give it (no history). `None` if M is not positive
/// along Z or a value is not finite.
pub fn null_space(j: &Mat6x7, m: &Mat7) -> Option<NullSpace> {
    NullSpaceTracker::default().update(j, m)
}

/// Keeps Z sign-continuous from tick to tick and defines Z at rank loss.
#[derive(Debug, Clone, Copy, Default)]
pub struct NullSpaceTracker {
    prev: Option<Vec7>,
}

impl NullSpaceTracker {
    /// Forget the previous Z (start of an episode).
    pub fn reset(&mut self) {
        self.prev = None;
    }

    /// The previous tick's Z, if any.
    #[cfg(test)]
    pub fn previous(&self) -> Option<&Vec7> {
        self.prev.as_ref()
    }

    /// Z, N, M_N at (J, M) without changing the tracker; `commit` the result once the tick succeeded.
    /// Z is flipped when it points against the previous one (the minors change sign when the arm passes
    /// through a singularity). Returns `None` if no finite Z with Z M Z^T > 0 exists.
    pub fn update(&self, j: &Mat6x7, m: &Mat7) -> Option<NullSpace> {
        let c = match &self.prev {
            Some(p) => minors_null_vector_near(j, p),
            None => minors_null_vector(j),
        };
        let manipulability = c.norm();
        let (mut z, rank_deficient) = if manipulability >= RANK_EPS && manipulability.is_finite() {
            (c / manipulability, false)
        } else {
            (project_onto_null_space(j, self.prev.as_ref()?)?, true)
        };
        if self.prev.is_some_and(|p| p.dot(&z) < 0.0) {
            z = -z;
        }
        let mz = m * z;
        let m_n = z.dot(&mz);
        if !(m_n > 0.0 && m_n.is_finite() && z.iter().all(|x| x.is_finite())) {
            return None;
        }
        Some(NullSpace { z, n_t: mz / m_n, m_n, manipulability, rank_deficient })
    }

    /// Accept `ns` as this tick's Z.
    pub fn commit(&mut self, ns: &NullSpace) {
        self.prev = Some(ns.z);
    }
}

/// (I - J^T (J J^T + eps I)^-1 J) v, normalised: the null direction of a rank-deficient J closest to v.
fn project_onto_null_space(j: &Mat6x7, v: &Vec7) -> Option<Vec7> {
    let jjt = j * j.transpose();
    let damping = PROJECTION_DAMPING * (1.0 + jjt.trace());
    let chol = (jjt + Matrix6::identity() * damping).cholesky()?;
    let y: Vector6<f64> = chol.solve(&(j * v));
    let p = v - j.transpose() * y;
    let n = p.norm();
    (n > 1e-3 && n.is_finite()).then(|| p / n)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
pub(crate) mod tests {
    use super::*;
    use crate::controller::test_support::{panda, random_q};
    use nscbf_model::RobotData;
    use rand::{rngs::StdRng, Rng, SeedableRng};

    #[test]
    fn minors_vector_is_null_and_has_manipulability_norm() {
        let model = panda();
        let mut data = RobotData::new(&model);
        let mut rng = StdRng::seed_from_u64(1);
        for _ in 0..500 {
            let q = random_q(&model, &mut rng);
            model.update_kinematics(&mut data, &q);
            let j = data.jacobian;
            let c = minors_null_vector(&j);
            assert!((j * c).norm() <= 1e-12 * (1.0 + c.norm()), "J c = {}", (j * c).norm());
            let det = (j * j.transpose()).determinant();
            assert!((c.norm_squared() - det).abs() <= 1e-10 * det.abs().max(1e-12));
        }
    }

    #[test]
    fn one_lu_gives_the_same_minors() {
        let mut rng = StdRng::seed_from_u64(10);
        for _ in 0..1000 {
            let j = Mat6x7::from_fn(|_, _| rng.random_range(-1.0..1.0));
            let c = minors_null_vector(&j);
            // A hint up to ~60 degrees off, of any length.
            let noise = Vec7::from_fn(|_, _| rng.random_range(-0.5..0.5)) * c.norm();
            let near = (c + noise) * rng.random_range(0.1..10.0);
            let fast = minors_null_vector_near(&j, &near);
            assert!((fast - c).norm() <= 1e-12 * c.norm(), "{fast} vs {c}");
            // A hint orthogonal to c falls back to the seven minors.
            let mut orth = Vec7::from_fn(|_, _| rng.random_range(-1.0..1.0));
            orth -= c * (orth.dot(&c) / c.norm_squared());
            assert!((minors_null_vector_near(&j, &orth) - c).norm() <= 1e-12 * c.norm());
        }
    }

    #[test]
    fn z_n_and_dynamic_consistency_on_random_states() {
        let model = panda();
        let mut data = RobotData::new(&model);
        let mut rng = StdRng::seed_from_u64(2);
        let mut worst = [0.0f64; 3];
        for _ in 0..1000 {
            let q = random_q(&model, &mut rng);
            model.update(&mut data, &q, &Vec7::zeros());
            let ns = null_space(&data.jacobian, &data.mass).unwrap();
            let m_inv = data.mass.cholesky().unwrap().inverse();
            assert!((ns.z.norm() - 1.0).abs() < 1e-12);
            worst[0] = worst[0].max((data.jacobian * ns.z).norm());
            worst[1] = worst[1].max((ns.n_t.dot(&ns.z) - 1.0).abs());
            // J M^-1 N^T = 0: a null-space torque produces no task acceleration.
            worst[2] = worst[2].max((data.jacobian * m_inv * ns.n_t).norm() / ns.n_t.norm());
            assert!((ns.m_n - ns.z.dot(&(data.mass * ns.z))).abs() < 1e-14);
        }
        assert!(worst[0] < 1e-12, "|J Z^T| up to {}", worst[0]);
        assert!(worst[1] < 1e-12, "|N Z^T - 1| up to {}", worst[1]);
        assert!(worst[2] < 1e-10, "|J M^-1 N^T| up to {}", worst[2]);
    }

    #[test]
    fn sign_is_continuous_along_a_smooth_trajectory() {
        let model = panda();
        let mut data = RobotData::new(&model);
        let mut rng = StdRng::seed_from_u64(3);
        let (lo, hi) = (model.q_min(), model.q_max());
        // A smooth random sinusoidal path over 10 s at 1 kHz covering a good part of the joint ranges.
        let amp: Vec7 = Vec7::from_fn(|i, _| 0.4 * (hi[i] - lo[i]) * rng.random_range(0.3..1.0));
        let freq: Vec7 = Vec7::from_fn(|_, _| rng.random_range(0.05..0.4));
        let phase: Vec7 = Vec7::from_fn(|_, _| rng.random_range(0.0..std::f64::consts::TAU));
        let mid = model.q_mid();
        let mut tracker = NullSpaceTracker::default();
        let mut flips_raw = 0;
        let mut prev_raw: Option<Vec7> = None;
        for k in 0..10_000 {
            let t = k as f64 * 1e-3;
            let q = Vec7::from_fn(|i, _| mid[i] + amp[i] * (std::f64::consts::TAU * freq[i] * t + phase[i]).sin());
            model.update(&mut data, &q, &Vec7::zeros());
            let ns = tracker.update(&data.jacobian, &data.mass).unwrap();
            if let Some(p) = tracker.previous() {
                // One tick moves q by at most ~0.01 rad: consecutive unit Z are nearly equal.
                assert!(p.dot(&ns.z) > 0.99, "t = {t}: Z jumped, dot = {}", p.dot(&ns.z));
            }
            let raw = minors_null_vector(&data.jacobian);
            if prev_raw.is_some_and(|p| p.dot(&raw) < 0.0) {
                flips_raw += 1;
            }
            prev_raw = Some(raw);
            tracker.commit(&ns);
        }
        // Away from singularities the minors themselves keep their sign; a crossing flips both.
        assert!(flips_raw <= 2, "raw minors flipped {flips_raw} times");
    }

    #[test]
    fn rank_loss_keeps_previous_z_projected() {
        let mut rng = StdRng::seed_from_u64(4);
        // A rank-5 Jacobian: columns 5 and 6 repeat columns 0 and 1, so every 6x6 minor vanishes and the
        // null space is two-dimensional. The tracker has seen a full-rank J close to it the tick before.
        let mut j1 = Mat6x7::from_fn(|_, _| rng.random_range(-1.0..1.0));
        j1.set_column(5, &j1.column(0).clone_owned());
        j1.set_column(6, &j1.column(1).clone_owned());
        let a = Mat7::from_fn(|_, _| rng.random_range(-1.0..1.0));
        let m = a * a.transpose() + Mat7::identity();
        let j0 = j1 + Mat6x7::from_fn(|_, _| rng.random_range(-1e-2..1e-2));
        let mut tracker = NullSpaceTracker::default();
        let ns0 = tracker.update(&j0, &m).unwrap();
        assert!(!ns0.rank_deficient);
        tracker.commit(&ns0);
        assert!(minors_null_vector(&j1).norm() < 1e-14);
        let ns = tracker.update(&j1, &m).unwrap();
        assert!(ns.rank_deficient);
        assert!((ns.z.norm() - 1.0).abs() < 1e-12);
        assert!((j1 * ns.z).norm() < 1e-6, "J z = {}", (j1 * ns.z).norm());
        assert!(ns.z.dot(&ns0.z) > 0.9, "z moved away from the previous one: {}", ns.z.dot(&ns0.z));
        assert!((ns.n_t.dot(&ns.z) - 1.0).abs() < 1e-12);
        // Without history there is no defined Z at a singular J.
        assert!(null_space(&j1, &m).is_none());
    }
}
