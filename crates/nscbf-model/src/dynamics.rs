//! Kinematics and dynamics over a [`RobotData`] workspace; nothing here allocates.
//!
//! Everything is in world coordinates (spatial vectors about the world origin), so a Jacobian column is
//! just the joint's motion subspace `S_j = [z_j; o_j x z_j]` and no frame changes are needed between
//! bodies. A `RobotData` from another model is not an error: loops run over the shorter of the two.

use nalgebra::{Isometry3, Matrix6, Vector3, Vector6};

use crate::spatial::{self, ang, cross_force, cross_motion, join, lin};
use crate::{Mat3x7, Mat6x7, Mat7, Mat7x6, RobotData, RobotModel, Vec7, NV};

impl RobotModel {
    /// Forward kinematics at `q`: every frame pose, the tip pose and the tip Jacobian.
    pub fn update_kinematics(&self, data: &mut RobotData, q: &Vec7) {
        let mut pose = Isometry3::identity();
        for (frame, out) in self.frames.iter().zip(data.frame_poses.iter_mut()) {
            pose *= frame.origin;
            if let Some(j) = frame.joint {
                if let (Some(axis), Some(qj), Some(s)) =
                    (self.axes.get(j), q.get(j), data.motion.get_mut(j))
                {
                    pose *= nalgebra::UnitQuaternion::from_axis_angle(axis, *qj);
                    let z = pose.rotation * axis.into_inner();
                    *s = join(&z, &pose.translation.vector.cross(&z));
                }
            }
            *out = pose;
        }
        data.tip_pose = data
            .frame_poses
            .get(self.tip)
            .copied()
            .unwrap_or_else(Isometry3::identity);
        let mut jac = Mat6x7::zeros();
        self.frame_jacobian(data, self.tip, &mut jac);
        data.jacobian = jac;
    }

    /// Kinematics, then the tip's Jdot*qd, M (CRBA), C (Christoffel form) and G (RNEA at qd = 0).
    pub fn update(&self, data: &mut RobotData, q: &Vec7, qd: &Vec7) {
        self.update_kinematics(data, q);
        self.update_velocities(data, qd);
        self.update_inertias(data);
        let d = &mut *data;

        // Composites over the subtree of each body (serial chain: bodies b..NV), backwards:
        // Ic_b = sum I_k (CRBA), Bc_b = sum B_k with B_k = 1/2 (V x* I - I V x + (I V) xbar*), the
        // Coriolis "variation" whose use with Jdot gives C of the Christoffel symbols (Echeverria/
        // Featherstone; Pinocchio's computeCoriolisMatrix).
        let mut composite = [Matrix6::zeros(); NV];
        let mut coriolis_composite = [Matrix6::zeros(); NV];
        let (mut ic, mut bc) = (Matrix6::zeros(), Matrix6::zeros());
        for b in (0..NV).rev() {
            let (inr, v) = (&d.inertia[b], &d.velocity[b]);
            ic += inr;
            // I symmetric and v x* = -(v x)^T make I (v x) the transpose of -(v x*) I: one product.
            let force_side = spatial::cross_force_matrix(v) * inr;
            bc += (force_side + force_side.transpose() + spatial::force_cross_bar_matrix(&(inr * v))) * 0.5;
            composite[b] = ic;
            coriolis_composite[b] = bc;
        }
        // M_ij = S_i . Ic_m S_j and C_ij = S_i . (Ic_m Sdot_j + Bc_m S_j), m = max(i, j): body m is the
        // first one moved by both joints. Body j's products serve column j above the diagonal and, with Ic_j
        // symmetric, row j left of it: M_jk = (Ic_j S_j) . S_k, C_jk = (Ic_j S_j) . Sdot_k + (Bc_j^T S_j) . S_k
        // (so M comes out exactly symmetric).
        let g0 = join(&Vector3::zeros(), &-self.gravity);
        for j in 0..NV {
            let (ic, bc) = (&composite[j], &coriolis_composite[j]);
            let (mass_col, coriolis_col) = (ic * d.motion[j], ic * d.motion_dot[j] + bc * d.motion[j]);
            let coriolis_row = bc.tr_mul(&d.motion[j]);
            for i in 0..=j {
                d.mass[(i, j)] = d.motion[i].dot(&mass_col);
                d.coriolis[(i, j)] = d.motion[i].dot(&coriolis_col);
            }
            for k in 0..j {
                d.mass[(j, k)] = mass_col.dot(&d.motion[k]);
                d.coriolis[(j, k)] = mass_col.dot(&d.motion_dot[k]) + coriolis_row.dot(&d.motion[k]);
            }
            // RNEA at qd = qdd = 0: every body accelerates with -g, the backward pass sums Ic_j (-g).
            d.gravity[j] = d.motion[j].dot(&(composite[j] * g0));
        }
        d.coriolis_qd = d.coriolis * qd;
        d.jdot_qd = self.frame_jdot_qd(d, self.tip);
    }

    /// Geometric Jacobian (world frame, `[linear; angular]`) of frame `frame`'s origin; needs
    /// update_kinematics. Zero for frames that do not move or indices out of range.
    pub fn frame_jacobian(&self, data: &RobotData, frame: usize, out: &mut Mat6x7) {
        out.fill(0.0);
        let Some(p) = data.frame_poses.get(frame).map(|f| f.translation.vector) else {
            return;
        };
        for (j, s) in data.motion.iter().enumerate().take(self.moved_by(frame)) {
            let (z, lin_col) = (ang(s), lin(s) + ang(s).cross(&p));
            out.fixed_view_mut::<3, 1>(0, j).copy_from(&lin_col);
            out.fixed_view_mut::<3, 1>(3, j).copy_from(&z);
        }
    }

    /// 3 x NV Jacobian of the world point `p_world` held fixed on frame `frame`; needs update_kinematics.
    pub fn point_jacobian(
        &self,
        data: &RobotData,
        frame: usize,
        p_world: &Vector3<f64>,
        out: &mut Mat3x7,
    ) {
        out.fill(0.0);
        for (j, s) in data.motion.iter().enumerate().take(self.moved_by(frame)) {
            out.fixed_view_mut::<3, 1>(0, j)
                .copy_from(&(lin(s) + ang(s).cross(p_world)));
        }
    }

    /// Jdot*qd of the world point `p_world` fixed on `frame`: its classical acceleration at qdd = 0.
    /// Needs update (velocities at the last qd).
    pub fn point_jdot_qd(
        &self,
        data: &RobotData,
        frame: usize,
        p_world: &Vector3<f64>,
    ) -> Vector3<f64> {
        let Some(b) = self.moved_by(frame).checked_sub(1) else {
            return Vector3::zeros();
        };
        let (Some(v), Some(a)) = (data.velocity.get(b), data.bias_acc.get(b)) else {
            return Vector3::zeros();
        };
        // Spatial to classical: a_p = a_O + alpha x p + w x (v_O + w x p).
        let (w, p_dot) = (ang(v), lin(v) + ang(v).cross(p_world));
        lin(a) + ang(a).cross(p_world) + w.cross(&p_dot)
    }

    /// The body that carries `frame` (the last joint moving it): the index into [`Self::body_motions`] and
    /// [`Self::body_inverse_inertia_jacobians`]; None for frames that do not move.
    pub fn frame_body(&self, frame: usize) -> Option<usize> {
        self.moved_by(frame).checked_sub(1)
    }

    /// For joint rates `w`, every body's spatial motion `[omega; v_O]` (world, about the origin): the
    /// prefix sums of S_j w_j over the joints that move it. A point p fixed on the body then moves at
    /// J_p w = v_O + omega x p ([`point_motion`]); with w = qd these are the body velocities. Computing
    /// them once per tick makes J_p w of every point of every body a cross product. Needs
    /// update_kinematics.
    pub fn body_motions(&self, data: &RobotData, w: &Vec7) -> [Vector6<f64>; NV] {
        let mut out = [Vector6::zeros(); NV];
        let mut v = Vector6::zeros();
        for (j, o) in out.iter_mut().enumerate() {
            v += data.motion[j] * w[j];
            *o = v;
        }
        out
    }

    /// Per body b, K_b = M^-1 [S_0 .. S_b 0 ..]^T (NV x 6), written into `out`: for a force n at a point p
    /// fixed on body b, M^-1 J_p^T n = K_b [p x n; n] (n's spatial force about the origin), so that the
    /// seven matrices (prefix sums of outer products, 294 multiply-adds) serve every point. `mass_inv` is
    /// M^-1 at `data`'s q. Needs update_kinematics.
    pub fn body_inverse_inertia_jacobians(&self, data: &RobotData, mass_inv: &Mat7, out: &mut [Mat7x6; NV]) {
        let mut k = Mat7x6::zeros();
        for (j, o) in out.iter_mut().enumerate() {
            k += mass_inv.column(j) * data.motion[j].transpose();
            *o = k;
        }
    }

    /// Inverse dynamics by RNEA: tau = M qdd + C qd + G at (q, qd, qdd). Leaves the kinematics and
    /// velocities of `data` at (q, qd) but does not touch `mass`, `coriolis`, `gravity`, `jdot_qd`.
    pub fn inverse_dynamics(&self, data: &mut RobotData, q: &Vec7, qd: &Vec7, qdd: &Vec7) -> Vec7 {
        self.update_kinematics(data, q);
        self.update_velocities(data, qd);
        self.update_inertias(data);
        // Gravity enters as an upward acceleration of the base.
        let mut acc = join(&Vector3::zeros(), &-self.gravity);
        let mut forces = [Vector6::zeros(); NV];
        for b in 0..NV {
            acc += data.motion_dot[b] * qd[b] + data.motion[b] * qdd[b];
            let (inr, v) = (&data.inertia[b], &data.velocity[b]);
            forces[b] = inr * acc + cross_force(v, &(inr * v));
        }
        let mut tau = Vec7::zeros();
        let mut f = Vector6::zeros();
        for b in (0..NV).rev() {
            f += forces[b];
            tau[b] = data.motion[b].dot(&f);
        }
        tau
    }

    /// Number of joints that move `frame` (0 for base frames and indices out of range).
    fn moved_by(&self, frame: usize) -> usize {
        self.frames
            .get(frame)
            .and_then(|f| f.body)
            .map_or(0, |b| b + 1)
    }

    /// `[classical linear; angular]` Jdot*qd of a frame's origin.
    fn frame_jdot_qd(&self, data: &RobotData, frame: usize) -> Vector6<f64> {
        let Some(p) = data.frame_poses.get(frame).map(|f| f.translation.vector) else {
            return Vector6::zeros();
        };
        let alpha = self
            .moved_by(frame)
            .checked_sub(1)
            .and_then(|b| data.bias_acc.get(b))
            .map_or(Vector3::zeros(), ang);
        join(&self.point_jdot_qd(data, frame, &p), &alpha)
    }

    /// Body velocities V_b = V_{b-1} + S_b qd_b, Sdot_j = V_j x S_j and the bias accelerations
    /// A_b = A_{b-1} + Sdot_b qd_b (spatial acceleration at qdd = 0, no gravity).
    fn update_velocities(&self, data: &mut RobotData, qd: &Vec7) {
        let (mut v, mut a) = (Vector6::zeros(), Vector6::zeros());
        for j in 0..NV {
            v += data.motion[j] * qd[j];
            data.motion_dot[j] = cross_motion(&v, &data.motion[j]);
            a += data.motion_dot[j] * qd[j];
            data.velocity[j] = v;
            data.bias_acc[j] = a;
        }
    }

    /// Spatial inertia of every body about the world origin.
    fn update_inertias(&self, data: &mut RobotData) {
        for (j, (body, out)) in self.bodies.iter().zip(data.inertia.iter_mut()).enumerate() {
            let pose = self
                .joint_frame
                .get(j)
                .and_then(|&f| data.frame_poses.get(f))
                .copied()
                .unwrap_or_default();
            let r = pose.rotation.to_rotation_matrix();
            let ic = r.matrix() * body.inertia * r.matrix().transpose();
            *out = spatial::inertia(
                body.mass,
                &(pose * nalgebra::Point3::from(body.com)).coords,
                &ic,
            );
        }
    }
}

/// Velocity of the point `p` (world) of a body whose spatial motion is `motion` ([`RobotModel::body_motions`]):
/// v_O + omega x p.
pub fn point_motion(motion: &Vector6<f64>, p: &Vector3<f64>) -> Vector3<f64> {
    lin(motion) + ang(motion).cross(p)
}

/// `[p x n; n]`: the spatial force (about the world origin) of the force `n` applied at the point `p`.
pub fn point_force(p: &Vector3<f64>, n: &Vector3<f64>) -> Vector6<f64> {
    join(&p.cross(n), n)
}
