//! The control tick (docs/architecture.md): model update -> Z, N, v_N, M_N -> q_D (16) -> tau_task (14),
//! tau_ns (15) (+ the optional Coriolis decoupling, folded into tau_task) -> u_nom -> safety layer z = [dk_n, dd_n] -> tau = u_nom + N^T [Z dq, -v_N] z + G -> limits.

use std::sync::Arc;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3, Vector6};
use nscbf_model::{Mat7, RobotData, RobotModel, Vec7};

use crate::error::ControlError;
use crate::impedance::{decoupling_torque, nullspace_torque, pose_error, saturate_task_error, task_feedforward_torque, task_torque, TaskSpace};
use crate::limits::{Guarded, JointSpeedGuard, PositionLimits, TipMotion, TorqueLimiter};
use crate::nullspace::{null_space, NullSpace, NullSpaceTracker};
use crate::observer::{MomentumObserver, OBSERVER_GAIN};
use crate::q_desired::{solve_q_desired, solve_q_desired_reusing, QDesiredEvaluation, QDesiredSolution};
use crate::safety::{BarrierInput, SafetyInput, SafetyLayer};
use crate::settings::{ControllerSettings, QDesiredSettings, Variant};
use crate::telemetry::{NominalTelemetry, Telemetry};

pub use crate::safety::{Obstacle, ObstacleShape};

/// The Cartesian reference xi_D(t) of the end effector (tip frame), world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TaskReference {
    /// Reference position (m).
    pub position: Vector3<f64>,
    /// Reference orientation.
    pub orientation: UnitQuaternion<f64>,
    /// Reference linear velocity (m/s), fed forward in the damping term of (14).
    pub linear_velocity: Vector3<f64>,
    /// Reference angular velocity (rad/s, world frame).
    pub angular_velocity: Vector3<f64>,
    /// Reference linear acceleration (m/s^2), fed forward when `task_feedforward` is on.
    pub linear_acceleration: Vector3<f64>,
    /// Reference angular acceleration (rad/s^2, world frame), fed forward likewise.
    pub angular_acceleration: Vector3<f64>,
}

/// [a; b] as one 6-vector (a twist's or an acceleration's linear and angular parts).
fn stack(a: &Vector3<f64>, b: &Vector3<f64>) -> Vector6<f64> {
    Vector6::new(a.x, a.y, a.z, b.x, b.y, b.z)
}

impl TaskReference {
    /// [linear; angular] velocity, in the order of J's rows.
    pub fn twist(&self) -> Vector6<f64> {
        stack(&self.linear_velocity, &self.angular_velocity)
    }

    /// [linear; angular] acceleration, in the order of J's rows.
    pub fn acceleration(&self) -> Vector6<f64> {
        stack(&self.linear_acceleration, &self.angular_acceleration)
    }

    /// A still reference at `pose`.
    pub fn fixed(pose: &Isometry3<f64>) -> Self {
        Self {
            position: pose.translation.vector,
            orientation: pose.rotation,
            linear_velocity: Vector3::zeros(),
            angular_velocity: Vector3::zeros(),
            linear_acceleration: Vector3::zeros(),
            angular_acceleration: Vector3::zeros(),
        }
    }

    /// The reference pose as an isometry.
    pub fn pose(&self) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::from(self.position), self.orientation)
    }
}

/// One tick's measurements and reference.
#[derive(Debug, Clone, Copy)]
pub struct ControlInput<'a> {
    /// Simulation time (s).
    pub t: f64,
    /// Joint positions (rad).
    pub q: Vec7,
    /// Joint velocities (rad/s).
    pub qd: Vec7,
    /// Cartesian reference.
    pub reference: TaskReference,
    /// Obstacle points (at most `max_obstacles` of the settings).
    pub obstacles: &'a [Obstacle],
}

/// The paper's controller: nominal k^d of Sec. III and the safety layer of Sec. IV. Settings and model
/// are fixed; the state is the q_D warm start, the previous Z, the last torque and the safety layer's.
pub struct Controller {
    model: Arc<RobotModel>,
    settings: ControllerSettings,
    dt: f64,
    data: RobotData,
    /// Scratch for the q_D solver, whose iterations must not overwrite `data`.
    solver_data: RobotData,
    tracker: NullSpaceTracker,
    q_d: Vec7,
    /// The q_D solver's final evaluation (at `q_d` once a tick commits), the next solve's first iterate.
    q_d_evaluation: Option<QDesiredEvaluation>,
    limiter: TorqueLimiter,
    /// None when `speed_guard` is off.
    speed_guard: Option<JointSpeedGuard>,
    /// The external torque the speed guard's prediction includes.
    observer: MomentumObserver,
    safety: SafetyLayer,
    tau: Vec7,
    nominal: NominalTelemetry,
}

impl Controller {
    /// Builds the controller for control period `dt` (s). Call [`Controller::reset`] before the first step.
    pub fn new(model: Arc<RobotModel>, settings: ControllerSettings, dt: f64) -> Result<Self, ControlError> {
        settings.validate()?;
        if !(dt.is_finite() && dt > 0.0) {
            return Err(ControlError::Input { what: "dt", reason: format!("must be finite and > 0, got {dt}") });
        }
        let safety = SafetyLayer::new(settings.safety(), &model, settings.max_obstacles())?;
        let limiter = TorqueLimiter::new(model.tau_max() * settings.torque_limit_scale(), settings.torque_rate_limit() * dt);
        let speed_guard = settings
            .speed_guard()
            .then(|| {
                let fraction = settings.speed_guard_fraction();
                JointSpeedGuard::new(model.qd_max() * fraction, settings.tip_speed_max() * fraction, settings.speed_guard_rate())
                    .with_tip_rotation_limit(settings.tip_angular_speed_max() * fraction)
                    .with_position_limits(PositionLimits {
                        q_min: *model.q_min(),
                        q_max: *model.q_max(),
                        margin: settings.joint_limit_margin(),
                        deceleration: settings.joint_limit_deceleration(),
                        approach_gain: 0.5 / dt,
                    })
                    // half the rate limit: the other joints' corrections share it
                    .with_torque_rate(0.5 * settings.torque_rate_limit())
            });
        let nominal = NominalTelemetry {
            k_n: settings.nullspace_stiffness(),
            d_n: settings.nullspace_damping(),
            ..NominalTelemetry::default()
        };
        Ok(Self {
            data: RobotData::new(&model),
            solver_data: RobotData::new(&model),
            tracker: NullSpaceTracker::default(),
            q_d: model.q_mid(),
            q_d_evaluation: None,
            limiter,
            speed_guard,
            observer: MomentumObserver::new(OBSERVER_GAIN),
            safety,
            tau: Vec7::zeros(),
            nominal,
            model,
            settings,
            dt,
        })
    }

    /// Start of an episode at configuration `q` (robot at rest): q_D is warm-started from `q`, the previous
    /// Z and the safety layer's state are cleared, and the rate limiter starts from G(q).
    pub fn reset(&mut self, q: &Vec7) -> Result<(), ControlError> {
        finite("q", q.as_slice())?;
        self.model.update(&mut self.data, q, &Vec7::zeros());
        finite_computed("gravity torque", self.data.gravity.as_slice(), 0.0)?;
        // The first tick has no previous Z to fall back on: the tip Jacobian must have full rank at q.
        let manipulability = crate::nullspace::minors_null_vector(&self.data.jacobian).norm();
        if !(manipulability >= crate::nullspace::RANK_EPS) {
            return Err(ControlError::Input {
                what: "q",
                reason: format!(
                    "the tip Jacobian is singular here (manipulability {manipulability:.1e} < {:e}), so the null \
                     space is undefined; start away from the singularity",
                    crate::nullspace::RANK_EPS
                ),
            });
        }
        self.tracker.reset();
        self.q_d = *q;
        self.q_d_evaluation = None;
        self.limiter.reset(&self.data.gravity);
        self.observer.reset(&Vec7::zeros());
        self.tau = *self.limiter.last();
        self.safety.reset();
        Ok(())
    }

    /// One control tick: the commanded joint torque (gravity included, saturated, rate-limited, finite).
    /// On an error nothing is sent and the nominal state (q_D warm start, Z, last torque) is not advanced.
    pub fn step(&mut self, input: &ControlInput) -> Result<&Vec7, ControlError> {
        self.check_input(input)?;
        let t = input.t;
        let (q, qd) = (&input.q, &input.qd);
        let settings = &self.settings;
        self.model.update(&mut self.data, q, qd);
        let data = &self.data;

        let ns = self.tracker.update(&data.jacobian, &data.mass).ok_or(ControlError::NonFinite { what: "null-space basis Z", t })?;
        let mass_inv: Mat7 = data
            .mass
            .cholesky()
            .ok_or(ControlError::NonFinite { what: "mass matrix inverse (M not positive definite)", t })?
            .inverse();
        let v_n = ns.velocity(qd);

        let target = input.reference.pose();
        let sol = solve_q_desired_reusing(&self.model, &mut self.solver_data, &target, &self.q_d, settings.q_desired(), &mut self.q_d_evaluation);
        let dq = sol.q - q;
        let z_dq = ns.z.dot(&dq);
        // The spring acts on the saturated displacement (nullspace_velocity_limit); so does the QP's dk_n.
        let saturation = settings.nullspace_spring_saturation();
        let spring = z_dq.clamp(-saturation, saturation);

        let error = pose_error(&target, &data.tip_pose);
        // The task spring pulls on the saturated error (task_velocity_limit); the telemetry keeps the true one.
        let (spring_error, task_spring_saturated) = saturate_task_error(&error, settings.task_spring_saturation());
        let twist = data.jacobian * qd;
        let r = &input.reference;
        let mut tau_task =
            task_torque(&data.jacobian, &spring_error, &twist, &r.twist(), settings.cartesian_stiffness(), settings.cartesian_damping());
        // J M^-1 and Lambda^-1's factor, once for both compensations (None at rank loss: both are then zero).
        let task_space = if settings.task_feedforward() || settings.coriolis_decoupling() {
            TaskSpace::new(&data.jacobian, &mass_inv)
        } else {
            None
        };
        if let (true, Some(ts)) = (settings.task_feedforward(), &task_space) {
            tau_task += task_feedforward_torque(data, ts, &r.acceleration(), ns.manipulability);
        }
        if let (true, Some(ts)) = (settings.coriolis_decoupling(), &task_space) {
            // solver_data is free again once q_D is solved.
            tau_task += decoupling_torque(&self.model, &mut self.solver_data, data, ts, &ns, q, qd, !settings.task_feedforward());
        }
        let (k_n, d_n) = (settings.nullspace_stiffness(), settings.nullspace_damping());
        let with_ns = settings.variant() != Variant::NoNs;
        let tau_ns = if with_ns { nullspace_torque(&ns.n_t, spring, v_n, k_n, d_n) } else { Vec7::zeros() };
        let u_nominal = tau_task + tau_ns;

        let apply_qp = settings.variant() == Variant::NsQp;
        let decision = self.safety.filter(&SafetyInput {
            barrier: BarrierInput {
                model: &self.model,
                data,
                qd,
                mass_inv: &mass_inv,
                n_t: &ns.n_t,
                z_dq: spring,
                v_n,
                u_nominal: &u_nominal,
                obstacles: input.obstacles,
            },
            z: &ns.z,
            dq: &dq,
            q,
            spring_saturation: saturation,
            spring_potential: saturated_spring_potential(z_dq, saturation),
            m_n: ns.m_n,
            k_n,
            d_n,
            dt: self.dt,
            t,
            apply_qp,
            torque_step: settings.torque_rate_limit() * self.dt,
        });
        // The variation only exists for ns_qp; for the other variants the layer only observes.
        let [dk_n, dd_n] = if apply_qp { decision.z } else { [0.0, 0.0] };
        finite_computed("safety variation z", &[dk_n, dd_n], t)?;
        let tau_qp = nullspace_torque(&ns.n_t, spring, v_n, dk_n, dd_n);

        // The speed guard acts last before the limits, on everything the laws above ask for. It predicts the
        // acceleration the arm will have, a person's push included (the observer's estimate): a push holding
        // the arm back is no reason to cut the torque.
        let tau_motion = u_nominal + tau_qp;
        let tau_ext = self.observer.estimate(&data.mass, qd);
        // The torque the arm keeps under the rate limit is last tick's, whose acceleration at this state may
        // already break the guard's bounds (they tighten as a joint speeds up): bring it inside them first,
        // so that the rate limit never starves the guard's correction in favour of the laws' request. Both
        // are checked against the same bounds, computed once.
        let last = *self.limiter.last();
        let (guarded, hold) = match &self.speed_guard {
            Some(g) => {
                let frame = g.frame(q, qd, &data.mass, &TipMotion::of(data, qd));
                let check = |tau: &Vec7| g.apply(&frame, &(tau + tau_ext), &data.mass, &mass_inv, &data.coriolis_qd);
                (check(&tau_motion), last + check(&(last - data.gravity)).correction)
            }
            None => (Guarded { correction: Vec7::zeros(), guarded: 0 }, last),
        };
        // Where the guard binds, the saturation scales the request too: clipping it joint by joint would undo
        // the guard's coupled correction.
        let binds = guarded.guarded > 0 || hold != last;
        let limited = self.limiter.apply_holding(&(tau_motion + guarded.correction + data.gravity), &hold, binds);
        finite_computed("commanded torque", limited.tau.as_slice(), t)?;

        // Commit the tick.
        self.safety.commit();
        self.tracker.commit(&ns);
        self.q_d = sol.q;
        self.limiter.commit(&limited.tau);
        self.observer.commit(&(limited.tau - data.gravity), &data.coriolis, qd, &tau_ext, self.dt);
        self.tau = limited.tau;
        let (k_applied, d_applied) = if with_ns { (k_n + dk_n, d_n + dd_n) } else { (0.0, 0.0) };
        let (q_min, q_max) = (self.model.q_min(), self.model.q_max());
        let n = &mut self.nominal;
        n.t = t;
        n.tau = limited.tau.into();
        n.tau_task = tau_task.into();
        n.tau_ns = tau_ns.into();
        n.tau_qp = tau_qp.into();
        n.tau_gravity = data.gravity.into();
        n.task_error = error.into();
        n.task_error_norm_m = error.fixed_rows::<3>(0).norm();
        n.task_error_norm_rad = error.fixed_rows::<3>(3).norm();
        n.z = ns.z.into();
        n.z_dq = z_dq;
        n.spring_saturated = z_dq.abs() > saturation;
        n.task_spring_saturated = task_spring_saturated;
        n.v_n = v_n;
        n.m_n = ns.m_n;
        n.manipulability = ns.manipulability;
        n.k_n = k_n;
        n.d_n = d_n;
        n.k_n_applied = k_applied;
        n.d_n_applied = d_applied;
        n.q_d = sol.q.into();
        n.q_mid_dist = (q - self.model.q_mid()).norm();
        n.q_d_residual = sol.residual;
        n.q_d_stationarity = sol.stationarity;
        n.q_d_iterations = u32::try_from(sol.iterations).unwrap_or(u32::MAX);
        n.q_d_converged = sol.converged;
        n.q_d_outside_limits = (0..q_min.len()).filter(|&i| sol.q[i] < q_min[i] || sol.q[i] > q_max[i]).count() as u32;
        n.torque_saturated = limited.saturated;
        n.rate_limited = limited.rate_limited;
        n.speed_guarded = guarded.guarded;
        n.rank_deficient = ns.rank_deficient;
        Ok(&self.tau)
    }

    fn check_input(&self, input: &ControlInput) -> Result<(), ControlError> {
        finite("t", &[input.t])?;
        finite("q", input.q.as_slice())?;
        finite("qd", input.qd.as_slice())?;
        let r = &input.reference;
        finite("reference.position", r.position.as_slice())?;
        finite("reference.orientation", r.orientation.coords.as_slice())?;
        finite("reference.linear_velocity", r.linear_velocity.as_slice())?;
        finite("reference.angular_velocity", r.angular_velocity.as_slice())?;
        let max = self.settings.max_obstacles();
        if input.obstacles.len() > max {
            return Err(ControlError::TooManyObstacles { given: input.obstacles.len(), max });
        }
        for (i, o) in input.obstacles.iter().enumerate() {
            if !o.is_valid() {
                return Err(ControlError::Input {
                    what: "obstacles",
                    reason: format!("obstacle {i} must have finite position and velocity and a finite radius >= 0, got {o:?}"),
                });
            }
        }
        Ok(())
    }

    /// The last tick's signals (nominal and safety).
    pub fn telemetry(&self) -> Telemetry<'_> {
        Telemetry { nominal: &self.nominal, safety: self.safety.telemetry() }
    }

    /// The safety layer (its last tick's barrier rows, tank, settings).
    pub fn safety(&self) -> &SafetyLayer {
        &self.safety
    }

    /// The model workspace at the last step's (q, qd) (or the reset configuration).
    pub fn data(&self) -> &RobotData {
        &self.data
    }

    /// The settings.
    pub fn settings(&self) -> &ControllerSettings {
        &self.settings
    }

    /// The running variant.
    pub fn variant(&self) -> Variant {
        self.settings.variant()
    }

    /// The model.
    pub fn model(&self) -> &Arc<RobotModel> {
        &self.model
    }

    /// Control period (s).
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// The last commanded torque.
    pub fn torque(&self) -> &Vec7 {
        &self.tau
    }

    /// Standalone null space at `q` (Z with the minors' sign, no history): for tests and the Python API.
    /// Allocates a workspace; not for the control tick.
    pub fn null_space(model: &RobotModel, q: &Vec7) -> Result<NullSpace, ControlError> {
        finite("q", q.as_slice())?;
        let mut data = RobotData::new(model);
        model.update(&mut data, q, &Vec7::zeros());
        null_space(&data.jacobian, &data.mass)
            .ok_or(ControlError::Input { what: "q", reason: "the tip Jacobian is rank-deficient here, Z is undefined".into() })
    }

    /// Standalone q_D of (16) for a target pose from `q_init` (up to `max_iterations`, default tolerance and
    /// step): for tests and the Python API. Allocates a workspace; not for the control tick.
    pub fn solve_q_desired(
        model: &RobotModel,
        target: &Isometry3<f64>,
        q_init: &Vec7,
        max_iterations: usize,
    ) -> Result<QDesiredSolution, ControlError> {
        finite("q_init", q_init.as_slice())?;
        finite("pose", target.translation.vector.as_slice())?;
        finite("pose", target.rotation.coords.as_slice())?;
        let mut data = RobotData::new(model);
        // the paper's (16), without the controller's band inside the limits: what a pose's reachability
        // check (the campaign families' task generator) has always asked
        let settings = QDesiredSettings { max_iterations, within_limits: false, ..QDesiredSettings::default() };
        Ok(solve_q_desired(model, &mut data, target, q_init, &settings))
    }
}

/// Potential per unit stiffness of the spring whose force is k clamp(x, -x_s, x_s): x^2/2 inside the
/// saturation, x_s |x| - x_s^2/2 beyond (its derivative is the saturated displacement).
pub(crate) fn saturated_spring_potential(x: f64, x_s: f64) -> f64 {
    if x.abs() <= x_s {
        0.5 * x * x
    } else {
        x_s * x.abs() - 0.5 * x_s * x_s
    }
}

fn finite(what: &'static str, xs: &[f64]) -> Result<(), ControlError> {
    match xs.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(ControlError::Input { what, reason: format!("element {i} is {}, must be finite", xs[i]) }),
    }
}

fn finite_computed(what: &'static str, xs: &[f64], t: f64) -> Result<(), ControlError> {
    if xs.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(ControlError::NonFinite { what, t })
    }
}

/// Shared by the unit tests of this crate: the project's Panda model and random states.
#[cfg(test)]
pub(crate) mod test_support {
    use std::sync::{Arc, OnceLock};

    use nscbf_model::{RobotModel, Vec7};
    use rand::Rng;

    /// models/panda.urdf with tip panda_link8, loaded once.
    pub(crate) fn panda() -> Arc<RobotModel> {
        static MODEL: OnceLock<Arc<RobotModel>> = OnceLock::new();
        MODEL
            .get_or_init(|| {
                let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/panda.urdf");
                Arc::new(RobotModel::from_urdf_file(&path, "panda_link8").expect("models/panda.urdf loads"))
            })
            .clone()
    }

    /// Uniform in the joint limits shrunk by 5 % at each end.
    pub(crate) fn random_q(model: &RobotModel, rng: &mut impl Rng) -> Vec7 {
        let (lo, hi) = (model.q_min(), model.q_max());
        Vec7::from_fn(|i, _| {
            let m = 0.05 * (hi[i] - lo[i]);
            rng.random_range(lo[i] + m..hi[i] - m)
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::test_support::panda;
    use super::*;

    fn controller(variant: Variant) -> Controller {
        let settings = ControllerSettings::builder().variant(variant).build().unwrap();
        Controller::new(panda(), settings, 1e-3).unwrap()
    }

    fn q0() -> Vec7 {
        Vec7::from_column_slice(&[0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
    }

    #[test]
    fn reset_at_a_singular_configuration_is_an_error_naming_q() {
        let mut c = controller(Variant::NsQp);
        // q = 0: joints 1 and 3 are coaxial, the tip Jacobian has rank 5.
        match c.reset(&Vec7::zeros()) {
            Err(ControlError::Input { what: "q", reason }) => assert!(reason.contains("singular"), "{reason}"),
            other => panic!("expected a singular-q error, got {other:?}"),
        }
        assert!(c.reset(&q0()).is_ok());
    }

    fn input_at<'a>(c: &Controller, q: Vec7, t: f64, obstacles: &'a [Obstacle]) -> ControlInput<'a> {
        let mut data = RobotData::new(c.model());
        c.model().update_kinematics(&mut data, &q0());
        ControlInput { t, q, qd: Vec7::zeros(), reference: TaskReference::fixed(&data.tip_pose), obstacles }
    }

    #[test]
    fn at_rest_on_the_reference_with_q_d_there_it_commands_gravity() {
        let mut c = controller(Variant::NoQp);
        let q = q0();
        c.reset(&q).unwrap();
        // Make q itself the q_D of its pose: then dq = 0 and every term but G vanishes.
        let mut data = RobotData::new(c.model());
        c.model().update_kinematics(&mut data, &q);
        let q_d = Controller::solve_q_desired(c.model(), &data.tip_pose, &q, 200).unwrap().q;
        c.reset(&q_d).unwrap();
        c.model().update_kinematics(&mut data, &q_d);
        let reference = TaskReference::fixed(&data.tip_pose);
        let input = ControlInput { t: 0.0, q: q_d, qd: Vec7::zeros(), reference, obstacles: &[] };
        let tau = *c.step(&input).unwrap();
        let g = c.data().gravity;
        assert!((tau - g).norm() < 1e-6, "tau - G = {}", tau - g);
        let tel = c.telemetry().nominal;
        assert!(tel.q_d_converged && tel.task_error_norm_m < 1e-12 && tel.z_dq.abs() < 1e-8);
    }

    #[test]
    fn variants_differ_only_in_the_null_space_torque() {
        // q away from q_D: the null-space spring acts for no_qp, not for no_ns; the task torque is shared.
        let q = q0() + Vec7::from_column_slice(&[0.2, 0.0, -0.2, 0.0, 0.1, 0.0, 0.0]);
        let mut taus = Vec::new();
        for v in [Variant::NoQp, Variant::NoNs] {
            let mut c = controller(v);
            c.reset(&q).unwrap();
            let inp = input_at(&c, q, 0.0, &[]);
            c.step(&inp).unwrap();
            let n = *c.telemetry().nominal;
            taus.push(n);
        }
        assert_eq!(taus[0].tau_task, taus[1].tau_task);
        assert!(taus[1].tau_ns.iter().all(|&x| x == 0.0));
        assert!(taus[0].tau_ns.iter().any(|&x| x.abs() > 1e-3));
        assert!(taus[0].z_dq.abs() > 1e-3);
        assert_eq!(taus[1].k_n_applied, 0.0);
    }

    #[test]
    fn bad_inputs_are_named_and_never_produce_nan() {
        let mut c = controller(Variant::NsQp);
        c.reset(&q0()).unwrap();
        let good = input_at(&c, q0(), 0.0, &[]);
        let mut bad = good;
        bad.qd[3] = f64::NAN;
        assert!(matches!(c.step(&bad), Err(ControlError::Input { what: "qd", .. })));
        let mut bad = good;
        bad.reference.position.y = f64::INFINITY;
        assert!(matches!(c.step(&bad), Err(ControlError::Input { what: "reference.position", .. })));
        let obstacle = Obstacle::sphere(Vector3::new(0.5, 0.0, 0.5), Vector3::zeros(), -0.1);
        let obstacles = [obstacle];
        let bad = ControlInput { obstacles: &obstacles, ..good };
        assert!(matches!(c.step(&bad), Err(ControlError::Input { what: "obstacles", .. })));
        let many = vec![Obstacle { radius: 0.1, ..obstacle }; 33];
        let bad = ControlInput { obstacles: &many, ..good };
        assert!(matches!(c.step(&bad), Err(ControlError::TooManyObstacles { given: 33, max: 32 })));
        assert!(c.reset(&Vec7::from_element(f64::NAN)).is_err());
        assert!(matches!(
            Controller::new(panda(), ControllerSettings::default(), 0.0),
            Err(ControlError::Input { what: "dt", .. })
        ));
        // After the rejected ticks a good one works and is finite.
        assert!(c.step(&good).unwrap().iter().all(|x| x.is_finite()));
    }

    #[test]
    fn commanded_torque_respects_limits_and_rate_from_gravity() {
        // Without the speed guard, which would otherwise bound the accelerations that saturate the torque.
        // And with the paper's linear task spring: the saturated one would pull with at most 50 N.
        let settings =
            ControllerSettings::builder().variant(Variant::NoQp).speed_guard(false).task_velocity_limit(1e6).build().unwrap();
        let mut c = Controller::new(panda(), settings, 1e-3).unwrap();
        let q = q0();
        c.reset(&q).unwrap();
        let g0 = c.data().gravity;
        // A reference 0.5 m away: the impedance asks for far more than 1 Nm per tick.
        let mut inp = input_at(&c, q, 0.0, &[]);
        inp.reference.position.x += 0.5;
        let tau_max = *c.model().tau_max();
        let mut last = g0;
        for k in 0..300 {
            inp.t = k as f64 * 1e-3;
            let tau = *c.step(&inp).unwrap();
            for i in 0..7 {
                assert!(tau[i].abs() <= tau_max[i] + 1e-12);
                assert!((tau[i] - last[i]).abs() <= 1.0 + 1e-9, "joint {i} changed by {}", tau[i] - last[i]);
            }
            if k == 0 {
                assert!(c.telemetry().nominal.rate_limited > 0);
            }
            last = tau;
        }
        let tel = c.telemetry().nominal;
        assert!(tel.torque_saturated > 0, "with a 0.5 m error some joint should saturate: {:?}", tel.tau);
    }

    #[test]
    fn default_dampers_are_stable_at_1khz() {
        // An explicit damper B at period dt is stable (and does not ring) when dt eig(M^-1 B) < 1 (< 2 for
        // stability); B = J^T D J + d_n N^T N. eig(M^-1 B) = eig(L^-1 B L^-T) with M = L L^T.
        use crate::controller::test_support::random_q;
        use rand::{rngs::StdRng, SeedableRng};
        let model = panda();
        let s = ControllerSettings::default();
        let mut data = RobotData::new(&model);
        let mut rng = StdRng::seed_from_u64(16);
        let d = nalgebra::Matrix6::from_diagonal(&Vector6::from_column_slice(s.cartesian_damping()));
        let mut worst = 0.0f64;
        for _ in 0..500 {
            model.update(&mut data, &random_q(&model, &mut rng), &Vec7::zeros());
            let ns = null_space(&data.jacobian, &data.mass).unwrap();
            let b = data.jacobian.transpose() * d * data.jacobian + ns.n_t * ns.n_t.transpose() * s.nullspace_damping();
            let l_inv = data.mass.cholesky().unwrap().l().try_inverse().unwrap();
            let eig = (l_inv * b * l_inv.transpose()).symmetric_eigenvalues();
            worst = worst.max(eig.max() * 1e-3);
        }
        assert!(worst < 1.0, "dt * eig(M^-1 B) up to {worst}");
    }

    /// Semi-implicit Euler on the model's own dynamics, M qdd = tau - C qd - G, at 1 kHz.
    fn simulate(c: &mut Controller, q0: Vec7, reference: TaskReference, seconds: f64) -> Vec<NominalTelemetry> {
        let model = c.model().clone();
        let mut data = RobotData::new(&model);
        let (mut q, mut qd) = (q0, Vec7::zeros());
        c.reset(&q).unwrap();
        let mut out = Vec::new();
        for k in 0..(seconds * 1e3) as usize {
            let input = ControlInput { t: k as f64 * 1e-3, q, qd, reference, obstacles: &[] };
            let tau = *c.step(&input).unwrap();
            model.update(&mut data, &q, &qd);
            let qdd = data.mass.cholesky().unwrap().solve(&(tau - data.coriolis * qd - data.gravity));
            qd += qdd * 1e-3;
            q += qd * 1e-3;
            out.push(*c.telemetry().nominal);
        }
        out
    }

    #[test]
    fn null_space_motion_approaches_q_mid_while_the_tip_holds() {
        let q0 = Vec7::from_column_slice(&[0.6, -0.5, -0.7, -2.0, 0.5, 2.4, 0.3]);
        let mut c = controller(Variant::NoQp);
        let mut data = RobotData::new(c.model());
        c.model().update_kinematics(&mut data, &q0);
        let reference = TaskReference::fixed(&data.tip_pose);
        let log = simulate(&mut c, q0, reference, 6.0); // at the spring's 0.2 rad/s
        let first = log.first().unwrap();
        let last = log.last().unwrap();
        let worst_tip = log.iter().map(|n| n.task_error_norm_m).fold(0.0, f64::max);
        // The minimum of |q - q_mid| on the self-motion manifold of this pose is q_D's distance.
        let q_d_dist = (Vec7::from(last.q_d) - c.model().q_mid()).norm();
        assert!(first.q_mid_dist - q_d_dist > 0.2, "{} -> {q_d_dist}", first.q_mid_dist);
        assert!(last.q_mid_dist - q_d_dist < 1e-2, "not converged: {} vs {q_d_dist}", last.q_mid_dist);
        assert!(worst_tip < 2e-3, "tip moved {worst_tip} m");
        // Monotone approach (no ringing) of the null-space error after the first 50 ms.
        let sign_changes = log.windows(2).skip(50).filter(|w| w[0].z_dq.signum() != w[1].z_dq.signum() && w[1].z_dq.abs() > 1e-4).count();
        assert_eq!(sign_changes, 0);
        // The rate limiter only acts in the first ticks (from G(q0)), not in steady state.
        let late_rate_limited: u32 = log.iter().skip(200).map(|n| n.rate_limited).sum();
        assert_eq!(late_rate_limited, 0);
        eprintln!(
            "closed loop (own model): |q - q_mid| {:.3} -> {:.4} (q_D at {q_d_dist:.4}), tip error <= {:.3} mm",
            first.q_mid_dist,
            last.q_mid_dist,
            worst_tip * 1e3
        );
    }

    #[test]
    fn coriolis_decoupling_keeps_the_tip_still_during_the_null_space_swing() {
        // The swing of null_space_motion_approaches_q_mid_while_the_tip_holds from rest at a fixed reference.
        // The rate limiter is lifted: from G(q0) it clips the step of the null-space spring joint by joint,
        // which is no null-space torque and alone moves the tip ~0.4 mm in the first ticks (with the default
        // 1000 Nm/s: 0.62 mm off, 0.49 mm on). Without it the tip moves through the C cross terms and the
        // 1 kHz Euler steps only. Measured: 0.281 mm with (14) alone, 0.030 mm with the decoupling; the task
        // feedforward (default) cancels every velocity term acting on the task, the cross terms included.
        let q0 = Vec7::from_column_slice(&[0.6, -0.5, -0.7, -2.0, 0.5, 2.4, 0.3]);
        let mut worst = [0.0; 3];
        for (i, (decoupling, feedforward)) in [(false, false), (true, false), (false, true)].into_iter().enumerate() {
            let settings = ControllerSettings::builder()
                .variant(Variant::NoQp)
                .coriolis_decoupling(decoupling)
                .task_feedforward(feedforward)
                .torque_rate_limit(1e9)
                .build()
                .unwrap();
            let mut c = Controller::new(panda(), settings, 1e-3).unwrap();
            let mut data = RobotData::new(c.model());
            c.model().update_kinematics(&mut data, &q0);
            let log = simulate(&mut c, q0, TaskReference::fixed(&data.tip_pose), 3.0);
            worst[i] = log.iter().map(|n| n.task_error_norm_m).fold(0.0, f64::max);
            // The swing itself still happens: |q - q_mid| falls by more than 0.2 rad either way.
            let (first, last) = (log.first().unwrap(), log.last().unwrap());
            assert!(first.q_mid_dist - last.q_mid_dist > 0.2, "case {i}: {} -> {}", first.q_mid_dist, last.q_mid_dist);
        }
        eprintln!(
            "tip error during the swing: {:.4} mm with (14) alone, {:.4} mm with decoupling, {:.4} mm with the feedforward",
            worst[0] * 1e3,
            worst[1] * 1e3,
            worst[2] * 1e3
        );
        assert!(worst[0] > 3.0 * worst[1], "tip error {} m without, {} m with decoupling", worst[0], worst[1]);
        assert!(worst[0] > 3.0 * worst[2], "tip error {} m without, {} m with the feedforward", worst[0], worst[2]);
    }

    /// Runs `settings` from rest at `q0` toward the start pose moved by `to_reference`, for `ticks` ticks of
    /// the model's own rigid-body dynamics (semi-implicit Euler at 1 kHz, no contacts, no mechanical stops),
    /// calling `each` with the model, a scratch workspace and the state after every tick.
    fn rigid_body_run(
        settings: ControllerSettings,
        q0: Vec7,
        to_reference: impl FnOnce(&mut TaskReference),
        ticks: usize,
        mut each: impl FnMut(&RobotModel, &mut RobotData, &Vec7, &Vec7),
    ) -> Controller {
        let mut c = Controller::new(panda(), settings, 1e-3).unwrap();
        let model = c.model().clone();
        let mut data = RobotData::new(&model);
        model.update_kinematics(&mut data, &q0);
        let mut reference = TaskReference::fixed(&data.tip_pose);
        to_reference(&mut reference);
        let (mut q, mut qd) = (q0, Vec7::zeros());
        c.reset(&q).unwrap();
        for i in 0..ticks {
            let tau = *c.step(&ControlInput { t: i as f64 * 1e-3, q, qd, reference, obstacles: &[] }).unwrap();
            model.update(&mut data, &q, &qd);
            let qdd = data.mass.cholesky().unwrap().solve(&(tau - data.coriolis * qd - data.gravity));
            qd += qdd * 1e-3;
            q += qd * 1e-3;
            each(&model, &mut data, &q, &qd);
        }
        c
    }

    fn speed_ratio(model: &RobotModel, qd: &Vec7) -> f64 {
        (0..7).map(|j| qd[j].abs() / model.qd_max()[j]).fold(0.0, f64::max)
    }

    const Q_TOOL_DOWN: [f64; 7] = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8];

    #[test]
    fn speed_guard_holds_the_joint_speeds_where_the_impedance_demands_more() {
        // A stiff task stepped 0.2 m sideways: (14) alone drives the joints past qd_max; with the guard every
        // joint stays within the guard's limit (to the 1 kHz steps) and the tip still arrives.
        let mut peak = [0.0f64; 2];
        for (k, guard) in [false, true].into_iter().enumerate() {
            let settings = ControllerSettings::builder()
                .variant(Variant::NoQp)
                .cartesian_stiffness([1000.0, 1000.0, 1000.0, 50.0, 50.0, 50.0])
                .speed_guard(guard)
                .task_velocity_limit(1e6) // the linear spring (14): the step's whole error pulls
                .build()
                .unwrap();
            let shift = |r: &mut TaskReference| r.position += Vector3::new(0.0, 0.2, 0.0);
            let c = rigid_body_run(settings, Vec7::from_column_slice(&Q_TOOL_DOWN), shift, 2000, |model, _, _, qd| {
                peak[k] = peak[k].max(speed_ratio(model, qd));
            });
            if guard {
                assert!(c.telemetry().nominal.task_error_norm_m < 0.01, "the tip did not arrive: {}", c.telemetry().nominal.task_error_norm_m);
            }
        }
        eprintln!("peak |qd_i| / qd_max,i: {:.2} without the guard, {:.3} with it", peak[0], peak[1]);
        assert!(peak[0] > 1.0, "the case does not exceed qd_max without the guard ({})", peak[0]);
        assert!(peak[1] <= 0.95 * 1.01, "with the guard: {} x qd_max", peak[1]);
    }

    #[test]
    fn speed_guard_holds_the_tip_speed_where_the_impedance_demands_more() {
        // The default task stepped 0.57 m (a scenario waypoint far from the last, or a jump of the reference;
        // 0.46 m until the anticipation of the rate limit left room for the guard's exponential tail, which
        // slowed the joints enough that the smaller step no longer passed 1.7 m/s without the tip's bound):
        // with every joint within its limit the joints' speeds add up to a tip speed past the Panda's 1.7
        // m/s; with the tip's bound (the default) the tip stays within 0.95 of 1.7 m/s, every joint within
        // 0.95 qd_max (to the 1 kHz steps), and the tip still arrives.
        let (mut peak, mut joint_peak) = ([0.0f64; 2], [0.0f64; 2]);
        for (k, tip_speed_max) in [1e3, 1.7].into_iter().enumerate() {
            // without the tip's bounds: the rotational one off too (it slows this step as well)
            let settings = ControllerSettings::builder()
                .variant(Variant::NoQp)
                .tip_speed_max(tip_speed_max)
                .tip_angular_speed_max(if k == 0 { 1e3 } else { 2.5 })
                .task_velocity_limit(1e6) // the linear spring (14): the step's whole error pulls
                .build()
                .unwrap();
            let shift = |r: &mut TaskReference| r.position += Vector3::new(0.1, 0.5, -0.25);
            let c = rigid_body_run(settings, Vec7::from_column_slice(&Q_TOOL_DOWN), shift, 2000, |model, data, q, qd| {
                model.update_kinematics(data, q);
                peak[k] = peak[k].max((data.jacobian.fixed_rows::<3>(0) * qd).norm());
                joint_peak[k] = joint_peak[k].max(speed_ratio(model, qd));
            });
            if k == 1 {
                assert!(c.telemetry().nominal.task_error_norm_m < 0.01, "the tip did not arrive: {}", c.telemetry().nominal.task_error_norm_m);
            }
        }
        eprintln!(
            "peak tip speed: {:.2} m/s without the tip's bound, {:.3} m/s with it (joints: {:.3}, {:.3} x qd_max)",
            peak[0], peak[1], joint_peak[0], joint_peak[1]
        );
        assert!(joint_peak[1] <= 0.95 * 1.01, "with the tip's bound a joint reached {} x qd_max", joint_peak[1]);
        assert!(peak[0] > 1.7, "the case does not exceed 1.7 m/s without the tip's bound ({})", peak[0]);
        assert!(peak[1] <= 0.95 * 1.7 * 1.01, "with the tip's bound: {} m/s", peak[1]);
    }

    #[test]
    fn speed_guard_holds_the_tip_rotation_where_the_impedance_demands_more() {
        // The hand turned 1.2 rad about its axis (within joint 7's range): the Cartesian impedance turns the
        // tip past the Panda's 2.5 rad/s with every joint within its limit; with the rotational bound (the
        // default) it stays within 0.95 of 2.5 rad/s and the hand still arrives.
        let (mut peak, mut joint_peak) = ([0.0f64; 2], [0.0f64; 2]);
        for (k, limit) in [1e3, 2.5].into_iter().enumerate() {
            // with the linear spring (14): the turn's whole error pulls
            let settings = ControllerSettings::builder()
                .variant(Variant::NoQp)
                .tip_angular_speed_max(limit)
                .task_angular_velocity_limit(1e6)
                .build()
                .unwrap();
            let turn = |r: &mut TaskReference| r.orientation *= nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 1.2);
            let c = rigid_body_run(settings, Vec7::from_column_slice(&Q_TOOL_DOWN), turn, 2000, |model, data, q, qd| {
                model.update_kinematics(data, q);
                peak[k] = peak[k].max((data.jacobian.fixed_rows::<3>(3) * qd).norm());
                joint_peak[k] = joint_peak[k].max(speed_ratio(model, qd));
            });
            if k == 1 {
                let err = c.telemetry().nominal.task_error_norm_rad;
                assert!(err < 0.01, "the hand did not arrive: {err} rad");
            }
        }
        eprintln!(
            "peak tip rotation: {:.2} rad/s without the bound, {:.3} rad/s with it (joints: {:.3}, {:.3} x qd_max)",
            peak[0], peak[1], joint_peak[0], joint_peak[1]
        );
        assert!(peak[0] > 2.5, "the case does not exceed 2.5 rad/s without the bound ({})", peak[0]);
        assert!(peak[1] <= 0.95 * 2.5 * 1.01, "with the bound: {} rad/s", peak[1]);
        assert!(joint_peak[1] <= 0.95 * 1.01, "with the bound a joint reached {} x qd_max", joint_peak[1]);
    }

    #[test]
    fn speed_guard_stops_every_joint_before_its_position_limit() {
        // The hand turned 2.4 rad about its axis: joint 7 (at 0.8 rad, limit 2.8973) would have to pass its
        // limit. The rigid-body simulation here has no mechanical stop; with the guard (the default) every
        // joint stays inside its limits by the margin (to a few mrad) and within 0.95 qd_max, without it
        // joint 7 passes the limit.
        let mut worst = [f64::INFINITY; 2]; // smallest distance to a limit (negative: beyond)
        let mut fastest = [0.0f64; 2];
        for (k, guard) in [false, true].into_iter().enumerate() {
            let settings = ControllerSettings::builder().variant(Variant::NoQp).speed_guard(guard).build().unwrap();
            let turn = |r: &mut TaskReference| r.orientation *= nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 2.4);
            rigid_body_run(settings, Vec7::from_column_slice(&Q_TOOL_DOWN), turn, 3000, |model, _, q, qd| {
                let margin = (0..7).map(|j| (q[j] - model.q_min()[j]).min(model.q_max()[j] - q[j])).fold(f64::INFINITY, f64::min);
                worst[k] = worst[k].min(margin);
                fastest[k] = fastest[k].max(speed_ratio(model, qd));
            });
        }
        eprintln!(
            "closest approach to a joint limit: {:.4} rad without the guard, {:.4} rad with it (|qd| / qd_max {:.2}, {:.3})",
            worst[0], worst[1], fastest[0], fastest[1]
        );
        assert!(worst[0] < 0.0, "the case does not reach a limit without the guard ({})", worst[0]);
        assert!(worst[1] > 0.03 - 0.005, "with the guard a joint came within {} rad of its limit", worst[1]);
        assert!(fastest[1] <= 0.95 * 1.01, "with the guard a joint reached {} x qd_max", fastest[1]);
    }

    #[test]
    fn telemetry_serialises_with_the_safety_part() {
        let mut c = controller(Variant::NsQp);
        c.reset(&q0()).unwrap();
        let inp = input_at(&c, q0(), 0.5, &[]);
        c.step(&inp).unwrap();
        let v = serde_json::to_value(c.telemetry()).unwrap();
        assert_eq!(v["nominal"]["t"], 0.5);
        assert!(v.get("safety").is_some());
    }
}
