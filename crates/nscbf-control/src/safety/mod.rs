//! The safety layer of Sec. IV: capsule distances, one SCBF (31) per (link capsule, obstacle point),
//! rows (32)-(34) in z = [dk_n, dd_n], alpha (19), the energy tank (38)-(43), positivity (44) and the
//! QP (45) solved with Clarabel, plus the infeasibility fallback. docs/safety.md has the derivations.
//!
//! INTERFACE (agreed with controller.rs; keep these shapes): `SafetySettings` (serde, nested under
//! `[controller.safety]`), `SafetyInput`, `SafetyDecision`, `SafetyTelemetry` (serde::Serialize, recorded
//! on /safety), `SafetyLayer::{new, reset, filter, telemetry}`.

pub mod alpha;
pub mod barrier;
pub mod capsule;
pub mod qp;
mod settings;
pub mod tank;
mod telemetry;
#[cfg(test)]
mod tests;

use nalgebra::Vector3;
use nscbf_model::{Mat3x7, Mat6x7, Mat7, RobotData, RobotModel, Vec7};

use crate::controller::Obstacle;
use crate::error::ControlError;

pub use alpha::PANDA_K_C;
pub use barrier::BarrierRow;
pub use qp::{QpRow, QpSolution, QpSolverSettings, TieredQp, TwoVarQp};
pub use settings::{InfeasiblePolicy, ObstacleMotion, SafetySettings, TankSettings};
pub use telemetry::{PerCapsule, SafetyTelemetry, MAX_CAPSULES, SAFETY_TELEMETRY_SCHEMA};

use barrier::{barrier_row, ObstaclePoint, RowContext};
use capsule::{point_kinematics, ClosestPoint, WorldSegment};
use tank::TankTick;

/// Everything the safety layer needs from the nominal controller at one tick.
pub struct SafetyInput<'a> {
    /// What the barrier rows need: model, workspace at (q, qd), qd, M^-1, N^T, Z dq, v_N, k^d, obstacles.
    pub barrier: BarrierInput<'a>,
    /// Null-space basis Z^T (unit norm, sign-continuous), as a column.
    pub z: &'a Vec7,
    /// dq = q_D - q.
    pub dq: &'a Vec7,
    /// Null-space inertia M_N = Z M Z^T.
    pub m_n: f64,
    /// Nominal null-space stiffness k_n.
    pub k_n: f64,
    /// Nominal null-space damping d_n.
    pub d_n: f64,
    /// Control period (s).
    pub dt: f64,
    /// Simulation time (s).
    pub t: f64,
    /// false for the `no_qp` / `no_ns` variants: barriers are evaluated and recorded but z = 0.
    pub apply_qp: bool,
    /// The largest change of a joint torque from one tick to the next (Nm): torque rate limit times dt.
    pub torque_step: f64,
}

/// What the safety layer decided: the stiffness/damping variation to apply this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyDecision {
    /// z = [dk_n, dd_n]; the torque added is N^T [Z dq, -v_N] z.
    pub z: [f64; 2],
}

/// What the barrier rows need, without the tank/QP part (used by `filter` and by the Python bindings to
/// evaluate rows at an arbitrary state).
pub struct BarrierInput<'a> {
    /// The robot model.
    pub model: &'a RobotModel,
    /// Workspace updated by `model.update(data, q, qd)`.
    pub data: &'a RobotData,
    /// Joint velocities.
    pub qd: &'a Vec7,
    /// M^-1.
    pub mass_inv: &'a Mat7,
    /// N^T as a column (zeros give A' = 0).
    pub n_t: &'a Vec7,
    /// Z dq.
    pub z_dq: f64,
    /// v_N.
    pub v_n: f64,
    /// k^d (gravity excluded).
    pub u_nominal: &'a Vec7,
    /// Obstacle points.
    pub obstacles: &'a [Obstacle],
}

/// One capsule as the layer keeps it (copied from the model once).
#[derive(Debug, Clone, Copy)]
struct CapsuleSpec {
    frame: usize,
    a: Vector3<f64>,
    b: Vector3<f64>,
    radius: f64,
}

/// Tolerance of "row active at z": a'z >= b - ACTIVE_TOL |a|.
const ACTIVE_TOL: f64 = 1e-6;

/// The safety layer: settings and QP instances fixed at construction, state (tank, last z, last
/// directions) cleared by `reset`. `filter` allocates nothing (beyond what Clarabel's solve does).
pub struct SafetyLayer {
    settings: SafetySettings,
    capsules: Vec<CapsuleSpec>,
    max_obstacles: usize,
    segments: Vec<WorldSegment>,
    rows: Vec<BarrierRow>,
    qp_rows: Vec<QpRow>,
    /// Last direction n per (capsule, obstacle slot): the fallback when d -> 0.
    prev_n: Vec<Option<Vector3<f64>>>,
    qp: TieredQp,
    slack_qp: Option<TieredQp>,
    tank: f64,
    dk_prev: f64,
    dd_prev: f64,
    /// k_n + dk_n and d_n + dd_n applied at the previous tick (None right after reset).
    applied_prev: Option<(f64, f64)>,
    infeasible_ticks: u64,
    jac: Mat3x7,
    frame_jac: Mat6x7,
    telemetry: SafetyTelemetry,
}

impl SafetyLayer {
    /// Builds the layer for `model` and at most `max_obstacles` points per tick: validates the settings,
    /// sizes every buffer and builds the Clarabel instance(s) once.
    pub fn new(settings: &SafetySettings, model: &RobotModel, max_obstacles: usize) -> Result<Self, ControlError> {
        settings.validate()?;
        let caps = model.capsules();
        if caps.len() > MAX_CAPSULES {
            return Err(ControlError::QpSetup(format!(
                "the model has {} capsules, the safety layer supports at most {MAX_CAPSULES}",
                caps.len()
            )));
        }
        let capsules: Vec<CapsuleSpec> =
            caps.iter().map(|c| CapsuleSpec { frame: c.frame, a: c.a, b: c.b, radius: c.radius }).collect();
        let n_pairs = capsules.len() * max_obstacles;
        // Barrier rows plus the tank row.
        let qp = TieredQp::new(n_pairs + 1, settings.beta, None, &settings.solver).map_err(ControlError::QpSetup)?;
        let slack_qp = match settings.infeasible {
            InfeasiblePolicy::Slack => Some(
                TieredQp::new(n_pairs + 1, settings.beta, Some(settings.slack_weight), &settings.solver)
                    .map_err(ControlError::QpSetup)?,
            ),
            InfeasiblePolicy::Shutdown => None,
        };
        let mut layer = Self {
            settings: settings.clone(),
            segments: vec![WorldSegment::default(); capsules.len()],
            capsules,
            max_obstacles,
            rows: Vec::with_capacity(n_pairs),
            qp_rows: Vec::with_capacity(n_pairs + 1),
            prev_n: vec![None; n_pairs],
            qp,
            slack_qp,
            tank: settings.tank.initial,
            dk_prev: 0.0,
            dd_prev: 0.0,
            applied_prev: None,
            infeasible_ticks: 0,
            jac: Mat3x7::zeros(),
            frame_jac: Mat6x7::zeros(),
            telemetry: SafetyTelemetry::default(),
        };
        layer.reset();
        Ok(layer)
    }

    /// Start of an episode: full tank, no variation, no remembered directions, counters cleared.
    pub fn reset(&mut self) {
        self.tank = self.settings.tank.initial;
        self.dk_prev = 0.0;
        self.dd_prev = 0.0;
        self.applied_prev = None;
        self.infeasible_ticks = 0;
        self.rows.clear();
        self.prev_n.iter_mut().for_each(|n| *n = None);
        let mut t = SafetyTelemetry { tank: self.tank, ..SafetyTelemetry::default() };
        Self::clear_per_capsule(&mut t, self.capsules.len());
        t.qp_status = "Unsolved";
        t.fallback = "none";
        self.telemetry = t;
    }

    /// The last tick's signals.
    pub fn telemetry(&self) -> &SafetyTelemetry {
        &self.telemetry
    }

    /// The last tick's barrier rows, one per (capsule, obstacle point) pair, capsule-major.
    pub fn rows(&self) -> &[BarrierRow] {
        &self.rows
    }

    /// The settings in force.
    pub fn settings(&self) -> &SafetySettings {
        &self.settings
    }

    /// Tank energy T (J) after the last tick.
    pub fn tank_energy(&self) -> f64 {
        self.tank
    }

    fn clear_per_capsule(t: &mut SafetyTelemetry, n: usize) {
        t.n_capsules = n;
        t.h = PerCapsule { len: n, values: [f64::INFINITY; MAX_CAPSULES] };
        t.d = PerCapsule { len: n, values: [f64::INFINITY; MAX_CAPSULES] };
        t.gap = PerCapsule { len: n, values: [f64::INFINITY; MAX_CAPSULES] };
        t.rho = PerCapsule { len: n, values: [[f64::INFINITY; 3]; MAX_CAPSULES] };
        t.obstacle = PerCapsule { len: n, values: [-1; MAX_CAPSULES] };
        t.h_min = f64::INFINITY;
        t.h_min_capsule = -1;
    }

    /// Evaluates every (capsule, obstacle point) row at the state in `input.data` into `self.rows()`.
    /// Points that are not finite (or have a negative radius) and points beyond the capacity are skipped;
    /// returns how many were skipped.
    pub fn evaluate_barriers(&mut self, input: &BarrierInput<'_>) -> usize {
        self.rows.clear();
        let minv_c_qd = input.mass_inv * (input.data.coriolis * input.qd);
        let ctx = RowContext {
            qd: input.qd,
            mass_inv: input.mass_inv,
            minv_c_qd: &minv_c_qd,
            n_t: input.n_t,
            z_dq: input.z_dq,
            v_n: input.v_n,
            u_nominal: input.u_nominal,
        };
        for (ci, cap) in self.capsules.iter().enumerate() {
            let seg = WorldSegment::compute(input.model, input.data, cap.frame, &cap.a, &cap.b, input.qd, &mut self.frame_jac);
            if let Some(s) = self.segments.get_mut(ci) {
                *s = seg;
            }
        }
        let mut dropped = 0;
        for (oi, ob) in input.obstacles.iter().enumerate() {
            let ok = ob.position.iter().chain(ob.velocity.iter()).all(|x| x.is_finite())
                && ob.radius.is_finite()
                && ob.radius >= 0.0;
            if oi >= self.max_obstacles || !ok {
                dropped += 1;
                continue;
            }
            let point = ObstaclePoint { position: ob.position, velocity: ob.velocity, radius: ob.radius };
            for (ci, cap) in self.capsules.iter().enumerate() {
                let (Some(seg), slot) = (self.segments.get(ci), ci * self.max_obstacles + oi) else { continue };
                let prev = self.prev_n.get(slot).and_then(|p| p.as_ref());
                let cp = ClosestPoint::compute(seg, &point.position, prev);
                let jdot_qd = point_kinematics(input.model, input.data, cap.frame, &cp.rho, &mut self.jac);
                let mut row = barrier_row(&self.settings, &ctx, seg, &cp, &self.jac, &jdot_qd, cap.radius, &point);
                row.capsule = ci;
                row.obstacle = oi;
                if let Some(p) = self.prev_n.get_mut(slot) {
                    *p = Some(cp.n);
                }
                self.rows.push(row);
            }
        }
        dropped
    }

    /// The largest per-tick change of dk_n and dd_n whose torque change N^T [Z dq, -v_N] dz stays within
    /// `z_rate_share` of the per-tick torque budget on every joint.
    fn z_step(&self, input: &SafetyInput<'_>, z_dq: f64) -> [f64; 2] {
        let budget = self.settings.z_rate_share * input.torque_step;
        let nt = input.barrier.n_t.amax();
        let per = |lever: f64| if nt * lever > 1e-12 { budget / (nt * lever) } else { f64::INFINITY };
        [per(z_dq.abs()), per(input.barrier.v_n.abs())]
    }

    /// One tick: rows, alpha, tank row, QP (45), fallback, tank update. Always returns a finite z that
    /// keeps the tank at or above delta.
    pub fn filter(&mut self, input: &SafetyInput<'_>) -> SafetyDecision {
        let dropped = self.evaluate_barriers(&input.barrier);
        let s = &self.settings;
        let (z_dq, v_n) = (input.barrier.z_dq, input.barrier.v_n);
        let (k_n, d_n) = (input.k_n, input.d_n);
        let (k_in, d_in) = self.applied_prev.unwrap_or((k_n, d_n));
        let alpha = alpha::alpha(s.alpha_fraction, k_in, d_in, input.m_n, input.z.norm_squared(), s.k_c, z_dq.abs());
        let w = v_n - alpha * z_dq;
        let tank = TankTick::new(self.tank, self.dk_prev, input.dq.norm_squared(), w, input.dt, d_n, s.tank.delta);
        let lo_static = [s.eps_k - k_n, s.eps_d - d_n];
        // The damping the QP may apply is also bounded by the damper's discrete-time stability at this M_N.
        let d_stable = (s.damping_step_limit * input.m_n / input.dt).max(s.eps_d);
        let hi_static = [s.k_max - k_n, s.d_max.min(d_stable) - d_n];
        // ... and z may move from last tick's only as fast as the rate-limited torques can follow.
        let prev = [finite_or_zero(self.dk_prev), finite_or_zero(self.dd_prev)];
        let step = self.z_step(input, z_dq);
        let (mut lo, mut hi) = ([0.0; 2], [0.0; 2]);
        for i in 0..2 {
            lo[i] = lo_static[i].max(prev[i] - step[i]);
            hi[i] = hi_static[i].min(prev[i] + step[i]);
            if lo[i] > hi[i] {
                // last tick's z is farther outside this tick's static box than one step (M_N changed):
                // positivity and stability come first, so go to the box's nearest point
                let edge = prev[i].clamp(lo_static[i], hi_static[i].max(lo_static[i]));
                (lo[i], hi[i]) = (edge, edge);
            }
        }
        let box_radius = lo[0].abs().max(hi[0].abs()).hypot(lo[1].abs().max(hi[1].abs()));

        // QP rows: barrier rows (non-finite ones become unsatisfiable), then the tank row.
        self.qp_rows.clear();
        let mut unsatisfiable = 0;
        let mut relaxed = 0;
        for r in &self.rows {
            relaxed += usize::from(r.relaxed);
            let row = if r.is_finite() { QpRow { a: r.a_z, b: r.b_z, slack: if r.relaxed { 0.0 } else { r.d } } } else { QpRow { a: [0.0; 2], b: -1.0, slack: 0.0 } };
            let an = row.a[0].hypot(row.a[1]);
            if row.b < 0.0 && an * box_radius < -row.b {
                unsatisfiable += 1;
            }
            self.qp_rows.push(row);
        }
        self.qp_rows.push(tank.row());

        let mut status = "Skipped";
        let mut slack_status = "";
        let mut almost = false;
        let mut infeasible = false;
        let mut fallback = "none";
        let mut iterations = 0;
        let mut solve_time_us = 0.0;
        let mut slack = 0.0;
        // Safety shutdown of the null-space motion: spring off; the damper stays at least nominal and keeps
        // any increase the QP applied last tick (braking harder never drains the tank).
        // Reached at the rate the torques can follow (z_rate_share), like every other change of z.
        let dd_keep = prev[1].max(0.0).min(hi_static[1].max(lo_static[1]));
        let shutdown = [
            (-k_n).max(prev[0] - step[0]),
            dd_keep.clamp(prev[1] - step[1], prev[1] + step[1]),
        ];
        let mut z = [0.0; 2];
        if input.apply_qp {
            let sol = self.qp.solve(&self.qp_rows, lo, hi);
            status = if sol.trivial { "ZeroFeasible" } else { qp::status_name(sol.status) };
            iterations += sol.iterations;
            solve_time_us += sol.solve_time_us;
            almost = sol.status == clarabel::solver::SolverStatus::AlmostSolved;
            if sol.accepted() {
                z = sol.z;
            } else {
                infeasible = true;
                z = shutdown;
                fallback = "shutdown";
                if let Some(sq) = self.slack_qp.as_mut() {
                    let ss = sq.solve(&self.qp_rows, lo, hi);
                    slack_status = qp::status_name(ss.status);
                    iterations += ss.iterations;
                    solve_time_us += ss.solve_time_us;
                    if ss.accepted() {
                        z = ss.z;
                        slack = ss.s;
                        fallback = "slack";
                    }
                }
            }
        }
        // Hard constraints hold exactly for what is applied: box (positivity, bounds), then the tank.
        let mut repaired = false;
        if fallback != "shutdown" {
            let clamped = [z[0].clamp(lo[0], hi[0].max(lo[0])), z[1].clamp(lo[1], hi[1].max(lo[1]))];
            let fixed = tank.repair(clamped);
            repaired = (fixed[0] - z[0]).abs() > 1e-9 || (fixed[1] - z[1]).abs() > 1e-9;
            z = fixed;
        }
        if !(z[0].is_finite() && z[1].is_finite()) || tank.energy_after(z) < s.tank.delta {
            // Shutdown only lowers dk_n and keeps d_n: it never empties the tank.
            z = if shutdown[0].is_finite() { shutdown } else { [0.0; 2] };
            fallback = "shutdown";
        }
        let energy = tank.energy_after(z);
        self.tank = if energy.is_finite() { energy.min(s.tank.max) } else { self.tank };
        self.dk_prev = z[0];
        self.dd_prev = z[1];
        self.applied_prev = Some((k_n + z[0], d_n + z[1]));
        self.infeasible_ticks += u64::from(infeasible);

        // Telemetry.
        let mut active = 0;
        let n_caps = self.capsules.len();
        let mut t = SafetyTelemetry { t: input.t, ..SafetyTelemetry::default() };
        Self::clear_per_capsule(&mut t, n_caps);
        for r in &self.rows {
            let an = r.a_z[0].hypot(r.a_z[1]);
            if !r.relaxed && an > 0.0 && r.a_z[0] * z[0] + r.a_z[1] * z[1] >= r.b_z - ACTIVE_TOL * an {
                active += 1;
            }
            if r.capsule < n_caps && r.h < t.h.values[r.capsule] {
                t.h.values[r.capsule] = r.h;
                t.d.values[r.capsule] = r.d;
                t.gap.values[r.capsule] = r.gap;
                t.rho.values[r.capsule] = [r.rho.x, r.rho.y, r.rho.z];
                t.obstacle.values[r.capsule] = r.obstacle as i32;
            }
            if r.h < t.h_min {
                t.h_min = r.h;
                t.h_min_capsule = r.capsule as i32;
            }
        }
        t.n_obstacles = input.barrier.obstacles.len().saturating_sub(dropped);
        t.obstacles_dropped = dropped;
        t.dk_n = z[0];
        t.dd_n = z[1];
        t.k_applied = k_n + z[0];
        t.d_applied = d_n + z[1];
        t.tank = self.tank;
        t.alpha = alpha;
        t.qp_status = status;
        t.slack_status = slack_status;
        t.almost_solved = almost;
        t.active_rows = active;
        t.qp_active = active > 0 || z[0].abs() > 1e-9 || z[1].abs() > 1e-9;
        t.rows = self.rows.len();
        t.relaxed_rows = relaxed;
        t.unsatisfiable_rows = unsatisfiable;
        t.infeasible = infeasible;
        t.infeasible_ticks = self.infeasible_ticks;
        t.fallback = fallback;
        t.repaired = repaired;
        t.solve_time_us = solve_time_us;
        t.iterations = iterations;
        t.slack = slack;
        self.telemetry = t;
        SafetyDecision { z }
    }
}

fn finite_or_zero(x: f64) -> f64 {
    if x.is_finite() {
        x
    } else {
        0.0
    }
}
