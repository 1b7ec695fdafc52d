//! The two impedance laws of Sec. III: Cartesian (14) and null-space (15), and the optional compensation
//! of their Coriolis cross terms (the remark after (10)).

use nalgebra::{Cholesky, Isometry3, Vector6, U6};
use nscbf_model::{Mat6x7, Mat7, RobotData, RobotModel, Vec7};

use crate::nullspace::NullSpace;

/// Joint-space length (rad) of the central difference of J along qd in [`decoupling_torque`]: near
/// eps^(1/3), where truncation (~h^2 |d^3 J|) and rounding (~1e-16 |J| / h) errors are both ~1e-11 of J_dot.
const JDOT_STEP: f64 = 5e-6;

/// Below this joint speed (rad/s) the compensation, quadratic in qd, is < 1e-18 Nm and is skipped.
const MIN_SPEED: f64 = 1e-9;

/// Pose error dxi = [p_D - p; log(R_D R^T)]: position (m) and rotation vector (rad), both in the world
/// frame like J's rows. The rotation vector is the shortest one (angle in [0, pi]).
pub fn pose_error(target: &Isometry3<f64>, pose: &Isometry3<f64>) -> Vector6<f64> {
    let dp = target.translation.vector - pose.translation.vector;
    let dr = (target.rotation * pose.rotation.inverse()).scaled_axis();
    Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
}

/// The task spring's error: each block (position, rotation) scaled down to the norm `limits[b]` where it is
/// longer (direction kept), and whether either was. K times it is the gradient of a potential that is
/// quadratic within the limit and linear beyond (for equal gains on a block's axes), so the law stays
/// passive; it pulls with at most K times the limit.
pub fn saturate_task_error(error: &Vector6<f64>, limits: [f64; 2]) -> (Vector6<f64>, bool) {
    let mut out = *error;
    let mut saturated = false;
    for (b, &limit) in limits.iter().enumerate() {
        let mut block = out.fixed_rows_mut::<3>(3 * b);
        let norm = block.norm();
        if norm > limit {
            block *= limit / norm;
            saturated = true;
        }
    }
    (out, saturated)
}

/// (14): tau_task = J^T (K dxi - D (xi_dot - xi_dot_D)), K and D diagonal, xi_dot = J qd = [v; w].
///
/// The paper damps xi_dot, which is right for a fixed reference. We damp the velocity error instead
/// (our choice) so that tracking a moving reference is not dragged by the damper; for a still reference
/// (`ref_twist` = 0) the two coincide.
pub fn task_torque(
    j: &Mat6x7,
    error: &Vector6<f64>,
    twist: &Vector6<f64>,
    ref_twist: &Vector6<f64>,
    stiffness: &[f64; 6],
    damping: &[f64; 6],
) -> Vec7 {
    let wrench = Vector6::from_fn(|i, _| stiffness[i] * error[i] - damping[i] * (twist[i] - ref_twist[i]));
    j.transpose() * wrench
}

/// (15) with the gains given: N^T (k Z dq - d v_N). Called with (k_n, d_n) for the nominal null-space torque
/// and with (dk_n, dd_n) for the safety layer's variation, whose torque is N^T [Z dq, -v_N] z.
pub fn nullspace_torque(n_t: &Vec7, z_dq: f64, v_n: f64, k: f64, d: f64) -> Vec7 {
    n_t * (k * z_dq - d * v_n)
}

/// Power-conserving compensation of the task/null-space cross terms of the Coriolis matrix (Ott et al.,
/// null-space compliance with W = M), so that the closed loop decouples as in (9)-(10).
///
/// With x = [xi_dot; v_N] = J_ext qd, J_ext = [J; N] and J_ext^-1 = [J_M^+, Z^T] (J_M^+ = M^-1 J^T Lambda,
/// Lambda = (J M^-1 J^T)^-1), the dynamics are Lambda_ext x_dot + mu x = J_ext^-T tau with Lambda_ext =
/// diag(Lambda, M_N) and mu = J_ext^-T (C - M J_ext^-1 J_ext_dot) J_ext^-1. Its cross block from v_N to the
/// task is mu_xiN = J_M^+T (C - M J_ext^-1 J_ext_dot) Z^T = Lambda (J M^-1 C Z^T - J_dot Z^T) (the N_dot
/// term drops because J_M^+T M Z^T = 0). Mdot - 2C skew (C in Christoffel form) and Lambda_ext block-diagonal
/// give mu_Nxi = -mu_xiN^T, so the torque cancelling both cross blocks is
///
///   tau_c = J^T mu_xiN v_N - N^T (mu_xiN . xi_dot),  with qd . tau_c = 0 exactly.
///
/// J_dot Z^T is a central difference of J along qd, (J(q + h u) - J(q - h u)) Z^T |qd| / 2h with u = qd/|qd|
/// (relative error ~1e-10, see [`JDOT_STEP`]); `scratch` receives those kinematics. Zero when qd ~ 0, when
/// J has lost rank (Lambda undefined) or if anything is not finite. `task` is J M^-1 and Lambda^-1 at `data`'s q.
#[allow(clippy::too_many_arguments)]
pub fn decoupling_torque(
    model: &RobotModel,
    scratch: &mut RobotData,
    data: &RobotData,
    task: &TaskSpace,
    ns: &NullSpace,
    q: &Vec7,
    qd: &Vec7,
    with_task_half: bool,
) -> Vec7 {
    let speed = qd.norm();
    if !(speed > MIN_SPEED && speed.is_finite()) || ns.rank_deficient {
        return Vec7::zeros();
    }
    let step = qd * (JDOT_STEP / speed);
    model.update_kinematics(scratch, &(q + step));
    let j_plus = scratch.jacobian;
    model.update_kinematics(scratch, &(q - step));
    let jdot_z = (j_plus - scratch.jacobian) * ns.z * (speed / (2.0 * JDOT_STEP));
    let j = &data.jacobian;
    let mu_xi_n: Vector6<f64> = task.lambda_inv.solve(&(task.j_minv * (data.coriolis * ns.z) - jdot_z));
    let null_half = -ns.n_t * mu_xi_n.dot(&(j * qd));
    // With the task feedforward the task half is already in its J M^-1 C qd - J_dot qd term.
    let tau = if with_task_half { j.transpose() * mu_xi_n * ns.velocity(qd) + null_half } else { null_half };
    if tau.iter().all(|x| x.is_finite()) {
        tau
    } else {
        Vec7::zeros()
    }
}

/// The task-space terms both compensations use, computed once per tick: J M^-1 and the Cholesky factor of
/// Lambda^-1 = J M^-1 J^T (so that Lambda x is one solve).
pub struct TaskSpace {
    /// J M^-1 (6 x 7).
    pub j_minv: Mat6x7,
    /// Cholesky factor of J M^-1 J^T.
    pub lambda_inv: Cholesky<f64, U6>,
}

impl TaskSpace {
    /// None at rank loss (J M^-1 J^T not positive definite).
    pub fn new(j: &Mat6x7, mass_inv: &Mat7) -> Option<Self> {
        let j_minv = j * mass_inv;
        let lambda_inv = (j_minv * j.transpose()).cholesky()?;
        Some(Self { j_minv, lambda_inv })
    }
}

/// Manipulability sqrt(det J J^T) below which the feedforward is off, and above which it is whole. Low:
/// the joint speed guard bounds what the cancellation may demand near a singularity, so the feedforward
/// stays on wherever tracking is possible, and only the last stretch before rank loss (where Lambda ~
/// 1/sigma_min^2 grows without bound and the task space ceases to exist) falls back to (14) alone.
pub const FEEDFORWARD_FADE: (f64, f64) = (0.001, 0.003);

/// 0 below FEEDFORWARD_FADE.0, 1 above FEEDFORWARD_FADE.1, a C1 smoothstep between: at a singularity the exact
/// cancellation asks Lambda ~ 1/sigma_min^2 of torque along the lost direction, where (14) alone is the safer law.
fn feedforward_fade(manipulability: f64) -> f64 {
    let (lo, hi) = FEEDFORWARD_FADE;
    let x = ((manipulability - lo) / (hi - lo)).clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

/// The task feedforward (setting `task_feedforward`, our addition to (14)):
///
///   tau_ff = J^T Lambda (xi_dd_D - J_dot qd + J M^-1 C qd),   Lambda = (J M^-1 J^T)^-1.
///
/// With tau = J^T F + N^T tau_N + g and J M^-1 N^T = 0, the task acceleration is
/// xi_dd = Lambda^-1 F - J M^-1 C qd + J_dot qd; F = (K e - D e_d) + Lambda (xi_dd_D - J_dot qd + J M^-1 C qd)
/// leaves Lambda(q) e_dd + D e_d + K e = F_ext: the same error dynamics in every posture, so that what the
/// null space does (the safety layer's yielding) no longer reaches the tip through Lambda(q) and the
/// velocity terms. Not inertia shaping: the error still has the robot's own inertia. At rank loss (no
/// [`TaskSpace`]) the controller does not call it; zero when anything is non-finite: (14) alone remains.
pub fn task_feedforward_torque(data: &RobotData, task: &TaskSpace, ref_accel: &Vector6<f64>, manipulability: f64) -> Vec7 {
    let fade = feedforward_fade(manipulability);
    if fade == 0.0 {
        return Vec7::zeros();
    }
    let accel = ref_accel - data.jdot_qd + task.j_minv * data.coriolis_qd;
    let tau = data.jacobian.transpose() * task.lambda_inv.solve(&accel) * fade;
    if tau.iter().all(|x| x.is_finite()) {
        tau
    } else {
        Vec7::zeros()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::controller::test_support::{panda, random_q};
    use crate::nullspace::{null_space, NullSpaceTracker};
    use nalgebra::{Translation3, UnitQuaternion, Vector3};
    use nscbf_model::{Mat7, RobotData, RobotModel};
    use rand::{rngs::StdRng, Rng, SeedableRng};

    #[test]
    fn rotation_error_is_in_the_world_frame() {
        let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 1.0);
        let pose = Isometry3::from_parts(Translation3::new(0.1, 0.2, 0.3), r);
        // A rotation of 0.3 rad about world x applied on top of R.
        let target = Isometry3::from_parts(
            Translation3::new(0.1, 0.25, 0.3),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.3) * r,
        );
        let e = pose_error(&target, &pose);
        assert!((e - Vector6::new(0.0, 0.05, 0.0, 0.3, 0.0, 0.0)).norm() < 1e-14, "{e}");
        // Near pi the shortest rotation vector is taken (angle 3.0, not 2 pi - 3.0 the other way).
        let target = Isometry3::from_parts(pose.translation, UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -3.0) * r);
        let e = pose_error(&target, &pose);
        assert!((e.fixed_rows::<3>(3) - Vector3::new(0.0, -3.0, 0.0)).norm() < 1e-12, "{e}");
    }

    /// U(q) = 1/2 dp^T K_p dp + 1/2 k_r theta^2 with an isotropic rotational stiffness k_r: its negative
    /// gradient is exactly J^T [K_p dp; k_r log(R_D R^T)] (d theta / d(world rotation) = -axis).
    fn potential(model: &RobotModel, data: &mut RobotData, q: &Vec7, target: &Isometry3<f64>, k: &[f64; 6]) -> f64 {
        model.update_kinematics(data, q);
        let e = pose_error(target, &data.tip_pose);
        0.5 * (0..3).map(|i| k[i] * e[i] * e[i]).sum::<f64>() + 0.5 * k[3] * e.fixed_rows::<3>(3).norm_squared()
    }

    #[test]
    fn task_stiffness_is_the_negative_gradient_of_a_potential() {
        let model = panda();
        let mut data = RobotData::new(&model);
        let mut rng = StdRng::seed_from_u64(5);
        let k = [600.0, 300.0, 900.0, 40.0, 40.0, 40.0];
        let d = [49.0; 6];
        for _ in 0..100 {
            let q = random_q(&model, &mut rng);
            let offset = Vec7::from_fn(|_, _| rng.random_range(-0.3..0.3));
            model.update_kinematics(&mut data, &(q + offset));
            let target = data.tip_pose;
            model.update_kinematics(&mut data, &q);
            let e = pose_error(&target, &data.tip_pose);
            let z6 = Vector6::zeros();
            let tau = task_torque(&data.jacobian, &e, &z6, &z6, &k, &d);
            let h = 1e-6;
            let grad = Vec7::from_fn(|i, _| {
                let mut qp = q;
                let mut qm = q;
                qp[i] += h;
                qm[i] -= h;
                (potential(&model, &mut data, &qp, &target, &k) - potential(&model, &mut data, &qm, &target, &k)) / (2.0 * h)
            });
            let err = (tau + grad).norm();
            assert!(err <= 1e-6 * (1.0 + tau.norm()), "tau {tau} vs -grad {}", -grad);
        }
    }

    /// The saturated spring's potential per block: 1/2 k |e|^2 within the limit x, k x (|e| - x / 2) beyond
    /// (C1 at |e| = x), with isotropic gains k_p (position) and k_r (rotation).
    fn saturated_potential(model: &RobotModel, data: &mut RobotData, q: &Vec7, target: &Isometry3<f64>, k: [f64; 2], x: [f64; 2]) -> f64 {
        model.update_kinematics(data, q);
        let e = pose_error(target, &data.tip_pose);
        (0..2)
            .map(|b| {
                let n = e.fixed_rows::<3>(3 * b).norm();
                if n <= x[b] {
                    0.5 * k[b] * n * n
                } else {
                    k[b] * x[b] * (n - 0.5 * x[b])
                }
            })
            .sum()
    }

    #[test]
    fn saturated_task_spring_is_the_negative_gradient_of_a_huber_potential() {
        let model = panda();
        let mut data = RobotData::new(&model);
        let mut rng = StdRng::seed_from_u64(11);
        let (kp, kr) = (600.0, 50.0);
        let k6 = [kp, kp, kp, kr, kr, kr];
        let x = [0.05, 0.1];
        let (mut beyond, mut within) = (0, 0);
        for i in 0..200 {
            let q = random_q(&model, &mut rng);
            // small and large errors alternately
            let scale = if i % 2 == 0 { 0.04 } else { 0.4 };
            let offset = Vec7::from_fn(|_, _| rng.random_range(-scale..scale));
            model.update_kinematics(&mut data, &(q + offset));
            let target = data.tip_pose;
            model.update_kinematics(&mut data, &q);
            let e = pose_error(&target, &data.tip_pose);
            let (es, saturated) = saturate_task_error(&e, x);
            for b in 0..2 {
                let (n, ns) = (e.fixed_rows::<3>(3 * b).norm(), es.fixed_rows::<3>(3 * b).norm());
                if n > x[b] {
                    beyond += 1;
                    // the limit's length, the error's direction
                    assert!((ns - x[b]).abs() < 1e-12 && (es.fixed_rows::<3>(3 * b) * n - e.fixed_rows::<3>(3 * b) * ns).norm() < 1e-12);
                } else {
                    within += 1;
                    assert_eq!(es.fixed_rows::<3>(3 * b), e.fixed_rows::<3>(3 * b));
                }
            }
            assert_eq!(saturated, e.fixed_rows::<3>(0).norm() > x[0] || e.fixed_rows::<3>(3).norm() > x[1]);
            let z6 = Vector6::zeros();
            let tau = task_torque(&data.jacobian, &es, &z6, &z6, &k6, &[1.0; 6]);
            let h = 1e-6;
            let grad = Vec7::from_fn(|i, _| {
                let (mut qp, mut qm) = (q, q);
                qp[i] += h;
                qm[i] -= h;
                (saturated_potential(&model, &mut data, &qp, &target, [kp, kr], x)
                    - saturated_potential(&model, &mut data, &qm, &target, [kp, kr], x))
                    / (2.0 * h)
            });
            assert!((tau + grad).norm() <= 1e-6 * (1.0 + tau.norm()), "tau {tau} vs -grad {}", -grad);
        }
        // both regimes of both blocks were exercised
        assert!(beyond > 50 && within > 50, "beyond {beyond}, within {within}");
    }

    #[test]
    fn dampers_only_dissipate() {
        let model = panda();
        let mut data = RobotData::new(&model);
        let mut rng = StdRng::seed_from_u64(6);
        for _ in 0..100 {
            let q = random_q(&model, &mut rng);
            let qd = Vec7::from_fn(|_, _| rng.random_range(-1.0..1.0));
            model.update(&mut data, &q, &qd);
            let twist = data.jacobian * qd;
            let tau = task_torque(&data.jacobian, &Vector6::zeros(), &twist, &Vector6::zeros(), &[0.0; 6], &[30.0; 6]);
            assert!((qd.dot(&tau) + 30.0 * twist.norm_squared()).abs() < 1e-9);
            let ns = null_space(&data.jacobian, &data.mass).unwrap();
            let v_n = ns.velocity(&qd);
            let tau = nullspace_torque(&ns.n_t, 0.0, v_n, 10.0, 2.0);
            // Power of the null-space damper: qd . N^T (-d v_N) = -d v_N^2.
            assert!((qd.dot(&tau) + 2.0 * v_n * v_n).abs() < 1e-9);
        }
    }

    /// J_ext^-1 = [J; N]^-1 at q, with Z's sign aligned to `tracker`'s.
    fn extended_jacobian_inverse(model: &RobotModel, data: &mut RobotData, tracker: &NullSpaceTracker, q: &Vec7) -> Mat7 {
        model.update(data, q, &Vec7::zeros());
        let ns = tracker.update(&data.jacobian, &data.mass).unwrap();
        let mut j_ext = Mat7::zeros();
        j_ext.fixed_rows_mut::<6>(0).copy_from(&data.jacobian);
        j_ext.set_row(6, &ns.n_t.transpose());
        j_ext.try_inverse().unwrap()
    }

    /// Oracle: the full mu = J_ext^-T (C J_ext^-1 + M d/dt(J_ext^-1)) with d/dt(J_ext^-1) a central difference
    /// of the inverted 7x7 matrix along qd (M, J and N all varying), blocks read off directly. Checks that its
    /// cross blocks are skew (mu_Nxi = -mu_xiN^T, the property the implementation relies on), that
    /// decoupling_torque equals J_ext^T [mu_xiN v_N; mu_Nxi xi_dot], and that it does no work.
    #[test]
    fn decoupling_cancels_the_cross_blocks_of_mu_and_conserves_power() {
        let model = panda();
        let (mut data, mut scratch, mut fd) = (RobotData::new(&model), RobotData::new(&model), RobotData::new(&model));
        let mut rng = StdRng::seed_from_u64(7);
        let (mut worst_skew, mut worst_tau, mut worst_power, mut smallest_cross) = (0.0f64, 0.0f64, 0.0f64, Vec::new());
        for _ in 0..200 {
            let q = random_q(&model, &mut rng);
            let qd = Vec7::from_fn(|_, _| rng.random_range(-1.0..1.0));
            model.update(&mut data, &q, &qd);
            let ns = null_space(&data.jacobian, &data.mass).unwrap();
            if ns.manipulability < 1e-2 {
                continue; // J_ext^-1 ~ 1 / manipulability: the finite difference loses digits there
            }
            let mut tracker = NullSpaceTracker::default();
            tracker.commit(&ns);
            let h = 1e-6;
            let inv = extended_jacobian_inverse(&model, &mut fd, &tracker, &q);
            let inv_dot = (extended_jacobian_inverse(&model, &mut fd, &tracker, &(q + qd * h))
                - extended_jacobian_inverse(&model, &mut fd, &tracker, &(q - qd * h)))
                / (2.0 * h);
            let mu = inv.transpose() * (data.coriolis * inv + data.mass * inv_dot);
            let mu_xi_n: Vector6<f64> = mu.fixed_view::<6, 1>(0, 6).into_owned();
            let mu_n_xi: Vector6<f64> = mu.fixed_view::<1, 6>(6, 0).transpose();
            worst_skew = worst_skew.max((mu_xi_n + mu_n_xi).norm() / mu.norm());
            smallest_cross.push(mu_xi_n.norm() / mu.norm());

            let twist = data.jacobian * qd;
            let v_n = ns.velocity(&qd);
            let expected = data.jacobian.transpose() * mu_xi_n * v_n + ns.n_t * mu_n_xi.dot(&twist);
            let m_inv = data.mass.cholesky().unwrap().inverse();
            let tau = decoupling_torque(&model, &mut scratch, &data, &TaskSpace::new(&data.jacobian, &m_inv).unwrap(), &ns, &q, &qd, true);
            worst_tau = worst_tau.max((tau - expected).norm() / expected.norm());
            worst_power = worst_power.max(qd.dot(&tau).abs() / (qd.norm() * tau.norm()));
        }
        eprintln!("decoupling: skew {worst_skew:.1e}, tau_c error {worst_tau:.1e}, power {worst_power:.1e}");
        // The cross blocks are not negligible in mu (median 3 % of its norm), else the comparison says little.
        smallest_cross.sort_by(f64::total_cmp);
        let median_cross = smallest_cross[smallest_cross.len() / 2];
        assert!(smallest_cross.len() > 150 && median_cross > 0.01, "median |mu_xiN| / |mu| {median_cross}");
        assert!(worst_skew < 1e-7, "|mu_xiN + mu_Nxi^T| / |mu| up to {worst_skew}");
        assert!(worst_tau < 1e-6, "tau_c vs the oracle: relative error up to {worst_tau}");
        assert!(worst_power < 1e-12, "qd . tau_c / (|qd| |tau_c|) up to {worst_power}");
        // At rest there is nothing to compensate, and nothing is NaN.
        let q = random_q(&model, &mut rng);
        model.update(&mut data, &q, &Vec7::zeros());
        let ns = null_space(&data.jacobian, &data.mass).unwrap();
        let m_inv = data.mass.cholesky().unwrap().inverse();
        assert_eq!(decoupling_torque(&model, &mut scratch, &data, &TaskSpace::new(&data.jacobian, &m_inv).unwrap(), &ns, &q, &Vec7::zeros(), true), Vec7::zeros());
    }

    /// The feedforward's defining property, against oracles independent of its own terms: with
    /// tau = tau_ff + g the task accelerates at exactly the reference acceleration. qdd comes from the
    /// recursive Newton-Euler inverse dynamics (C qd + g = ID(q, qd, 0), not the Christoffel C the
    /// feedforward uses) and J_dot qd from a central difference of the tip Jacobian along qd.
    #[test]
    fn task_feedforward_makes_the_tip_accelerate_as_the_reference() {
        let model = panda();
        let mut data = RobotData::new(&model);
        let mut scratch = RobotData::new(&model);
        let mut rng = StdRng::seed_from_u64(7);
        let (mut worst, mut faded) = (0.0_f64, 0);
        for _ in 0..200 {
            let q = random_q(&model, &mut rng);
            let qd = Vec7::from_fn(|_, _| rng.random_range(-1.5..1.5));
            let a_d = Vector6::from_fn(|_, _| rng.random_range(-3.0..3.0));
            model.update(&mut data, &q, &qd);
            let m_inv = data.mass.cholesky().unwrap().inverse();
            let manip = null_space(&data.jacobian, &data.mass).unwrap().manipulability;
            if manip < FEEDFORWARD_FADE.1 {
                faded += 1;
                // faded out near a singularity: nothing at all below the lower end
                let tau = task_feedforward_torque(&data, &TaskSpace::new(&data.jacobian, &m_inv).unwrap(), &a_d, manip);
                assert!(manip > FEEDFORWARD_FADE.0 || tau == Vec7::zeros());
                continue;
            }
            let tau_ff = task_feedforward_torque(&data, &TaskSpace::new(&data.jacobian, &m_inv).unwrap(), &a_d, manip);
            let bias = model.inverse_dynamics(&mut scratch, &q, &qd, &Vec7::zeros()); // C qd + g
            let g = model.inverse_dynamics(&mut scratch, &q, &Vec7::zeros(), &Vec7::zeros());
            let qdd = m_inv * (tau_ff + g - bias);
            let h = 1e-6;
            model.update_kinematics(&mut scratch, &(q + qd * h));
            let j_plus = scratch.jacobian;
            model.update_kinematics(&mut scratch, &(q - qd * h));
            let jdot_qd = (j_plus - scratch.jacobian) * qd / (2.0 * h);
            let xi_dd = data.jacobian * qdd + jdot_qd;
            worst = worst.max((xi_dd - a_d).norm() / a_d.norm());
        }
        eprintln!("task feedforward: tip acceleration vs reference, relative error up to {worst:.1e}");
        assert!(worst < 1e-6, "tip acceleration differs from the reference's by {worst} (relative)");
        assert!(faded < 100, "{faded} of 200 states near a singularity: the check says little");
    }
}
