//! The two impedance laws of Sec. III: Cartesian (14) and null-space (15).

use nalgebra::{Isometry3, Vector6};
use nscbf_model::{Mat6x7, Vec7};

/// Pose error dxi = [p_D - p; log(R_D R^T)]: position (m) and rotation vector (rad), both in the world
/// frame like J's rows. The rotation vector is the shortest one (angle in [0, pi]).
pub fn pose_error(target: &Isometry3<f64>, pose: &Isometry3<f64>) -> Vector6<f64> {
    let dp = target.translation.vector - pose.translation.vector;
    let dr = (target.rotation * pose.rotation.inverse()).scaled_axis();
    Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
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

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::controller::test_support::{panda, random_q};
    use crate::nullspace::null_space;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};
    use nscbf_model::{RobotData, RobotModel};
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
}
