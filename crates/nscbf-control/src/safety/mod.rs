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
mod horizon;
pub mod qp;
mod settings;
pub mod tank;
mod telemetry;
#[cfg(test)]
mod tests;

use nalgebra::Vector3;
use nscbf_model::{Mat7, RobotData, RobotModel, Vec7};

use crate::error::ControlError;

pub use alpha::PANDA_K_C;
pub use barrier::BarrierRow;
pub use qp::{QpRow, QpSolution, QpSolverSettings, QpStatus, TieredQp, TwoVarQp};
pub use settings::{InfeasiblePolicy, ObstacleMotion, SafetySettings, TankPotential, TankSettings};
pub use telemetry::{Fallback, PerCapsule, SafetyTelemetry, MAX_CAPSULES, SAFETY_TELEMETRY_SCHEMA};

use barrier::{barrier_row, RowContext};
use qp::row_norm;
use capsule::{BodyTerms, ClosestPoint, WorldSegment};
use horizon::{Horizon, NullMode, Situation};
use tank::TankTick;

/// An obstacle as the controller sees it: a sphere (a head, a hand) or a capsule (a forearm, a torso),
/// i.e. the points within `radius` of a point or of a segment. Its rows are (31)-(34) with the closest
/// points of the link's segment and the obstacle's (docs/safety.md "Capsule distances").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Obstacle {
    /// The sphere's centre, or the capsule's end a (m, world).
    pub position: Vector3<f64>,
    /// Velocity of `position` (m/s, world).
    pub velocity: Vector3<f64>,
    /// Radius r_o (m), >= 0.
    pub radius: f64,
    /// Sphere or capsule.
    pub shape: ObstacleShape,
}

/// What an obstacle is beyond its first point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ObstacleShape {
    /// A sphere about `position`.
    Sphere,
    /// A capsule about the segment from `position` to `end`; its material points move linearly between
    /// the ends' velocities (a point at fraction t along it moves at (1 - t) velocity + t end_velocity).
    Capsule {
        /// End b (m, world).
        end: Vector3<f64>,
        /// Velocity of `end` (m/s, world).
        end_velocity: Vector3<f64>,
    },
}

impl Obstacle {
    /// A sphere of `radius` about `position`, moving at `velocity`.
    pub fn sphere(position: Vector3<f64>, velocity: Vector3<f64>, radius: f64) -> Self {
        Self { position, velocity, radius, shape: ObstacleShape::Sphere }
    }

    /// A capsule of `radius` about the segment a-b, whose ends move at va and vb.
    pub fn capsule(a: Vector3<f64>, va: Vector3<f64>, b: Vector3<f64>, vb: Vector3<f64>, radius: f64) -> Self {
        Self { position: a, velocity: va, radius, shape: ObstacleShape::Capsule { end: b, end_velocity: vb } }
    }

    /// From a flat row: 7 numbers [position, velocity, radius] for a sphere, or 13 [a, va, radius, b, vb]
    /// for a capsule (a row with b = a and vb = va is a sphere); None for any other length. The format
    /// of the Python bindings' obstacle arrays and of the tick timer's traces.
    pub fn from_row(row: &[f64]) -> Option<Self> {
        let v3 = |i: usize| Vector3::new(row[i], row[i + 1], row[i + 2]);
        match row.len() {
            7 => Some(Self::sphere(v3(0), v3(3), row[6])),
            13 if v3(7) == v3(0) && v3(10) == v3(3) => Some(Self::sphere(v3(0), v3(3), row[6])),
            13 => Some(Self::capsule(v3(0), v3(3), v3(7), v3(10), row[6])),
            _ => None,
        }
    }

    /// Finite position, velocity and radius (and end), radius >= 0.
    pub fn is_valid(&self) -> bool {
        let ends_finite = match &self.shape {
            ObstacleShape::Sphere => true,
            ObstacleShape::Capsule { end, end_velocity } => end.iter().chain(end_velocity.iter()).all(|x| x.is_finite()),
        };
        self.position.iter().chain(self.velocity.iter()).all(|x| x.is_finite())
            && ends_finite
            && self.radius.is_finite()
            && self.radius >= 0.0
    }

    /// The segment's direction f = b - a and its rate df/dt (zero for a sphere).
    pub fn axis(&self) -> (Vector3<f64>, Vector3<f64>) {
        match &self.shape {
            ObstacleShape::Sphere => (Vector3::zeros(), Vector3::zeros()),
            ObstacleShape::Capsule { end, end_velocity } => (end - self.position, end_velocity - self.velocity),
        }
    }

    /// Velocity of the material point at fraction `t` along the segment.
    pub fn velocity_at(&self, t: f64) -> Vector3<f64> {
        self.velocity + self.axis().1 * t
    }

    /// The obstacle's point nearest to `p` (its centre for a sphere): with `p` a link's closest point,
    /// the obstacle's own closest point.
    pub fn closest_point_to(&self, p: &Vector3<f64>) -> Vector3<f64> {
        let (f, _) = self.axis();
        let f2 = f.norm_squared();
        let t = if f2 > 0.0 { ((p - self.position).dot(&f) / f2).clamp(0.0, 1.0) } else { 0.0 };
        self.position + f * if t.is_finite() { t } else { 0.0 }
    }
}

/// Everything the safety layer needs from the nominal controller at one tick.
pub struct SafetyInput<'a> {
    /// What the barrier rows need: model, workspace at (q, qd), qd, M^-1, N^T, Z dq, v_N, k^d, obstacles.
    pub barrier: BarrierInput<'a>,
    /// Null-space basis Z^T (unit norm, sign-continuous), as a column.
    pub z: &'a Vec7,
    /// dq = q_D - q.
    pub dq: &'a Vec7,
    /// Joint positions q.
    pub q: &'a Vec7,
    /// The null-space spring's saturation x_s (rad): it acts on clamp(Z dq, -x_s, x_s).
    pub spring_saturation: f64,
    /// phi(Z dq): the saturated null-space spring's potential per unit stiffness (J per Nm/rad).
    pub spring_potential: f64,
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
pub(crate) struct CapsuleSpec {
    frame: usize,
    a: Vector3<f64>,
    b: Vector3<f64>,
    radius: f64,
}

/// Tolerance of "row active at z": a'z >= b - ACTIVE_TOL |a|.
const ACTIVE_TOL: f64 = 1e-6;

/// What the layer carries from one tick to the next. `filter` proposes it, `commit` keeps it: a tick the
/// controller rejects (a non-finite torque) leaves the layer as it was.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LayerState {
    /// Tank energy T (J).
    tank: f64,
    /// z applied at the last tick.
    z: [f64; 2],
    /// k_n + dk_n and d_n + dd_n applied at the last tick (None right after reset).
    applied: Option<(f64, f64)>,
    infeasible_ticks: u64,
    fallback_ticks: u64,
}

impl LayerState {
    fn initial(settings: &SafetySettings) -> Self {
        Self { tank: settings.tank.initial, z: [0.0; 2], applied: None, infeasible_ticks: 0, fallback_ticks: 0 }
    }
}

/// The bounds stage's result: the box on z this tick and the tank's terms.
#[derive(Debug, Clone, Copy)]
struct Bounds {
    /// Positivity (44), the upper bounds and the damper's discrete-time stability.
    lo_static: [f64; 2],
    hi_static: [f64; 2],
    /// The static box intersected with the per-tick rate bounds around last tick's z.
    lo: [f64; 2],
    hi: [f64; 2],
    /// Last tick's z and the largest per-tick change of each component.
    prev: [f64; 2],
    step: [f64; 2],
    alpha: f64,
    tank: TankTick,
}

impl Bounds {
    /// `z` moved into this tick's box (lo wins where the box is empty).
    fn clamp(&self, z: [f64; 2]) -> [f64; 2] {
        [z[0].clamp(self.lo[0], self.hi[0].max(self.lo[0])), z[1].clamp(self.lo[1], self.hi[1].max(self.lo[1]))]
    }
}

/// The rows stage's counts (the rows themselves are in `qp_rows`).
#[derive(Debug, Clone, Copy, Default)]
struct RowCounts {
    relaxed: usize,
    unsatisfiable: usize,
    demanding: usize,
    speed: usize,
}

/// What the solve-or-fall-back stage found.
#[derive(Debug, Clone, Copy)]
struct Outcome {
    z: [f64; 2],
    status: QpStatus,
    slack_status: QpStatus,
    almost: bool,
    infeasible: bool,
    fallback: Fallback,
    iterations: u32,
    /// Clarabel solves this tick.
    solves: u32,
    solve_time_us: f64,
    slack: f64,
}

/// The safety layer: settings and QP instances fixed at construction, state (tank, last z, last
/// directions) cleared by `reset`. `filter` allocates nothing (beyond what Clarabel's solve does).
pub struct SafetyLayer {
    settings: SafetySettings,
    capsules: Vec<CapsuleSpec>,
    max_obstacles: usize,
    segments: Vec<WorldSegment>,
    rows: Vec<BarrierRow>,
    /// Barrier rows, then the joint speed rows, then the tank row.
    qp_rows: Vec<QpRow>,
    /// The same rows with the barrier rows relaxed by the fallback's slack.
    relaxed_rows: Vec<QpRow>,
    /// Last direction n per (capsule, obstacle slot): the fallback when d -> 0 (committed, proposed).
    prev_n: Vec<Option<Vector3<f64>>>,
    next_n: Vec<Option<Vector3<f64>>>,
    qp: TieredQp,
    slack_qp: TieredQp,
    state: LayerState,
    proposed: LayerState,
    /// lo, hi of the last tick's box.
    last_box: ([f64; 2], [f64; 2]),
    bodies: BodyTerms,
    /// This tick's nominal joint acceleration M^-1 (k^d - C qd): the speed rows' and the look-ahead's.
    nominal_accel: Vec7,
    /// The fallback's look-ahead (`fallback_horizon`).
    horizon: Horizon,
    telemetry: SafetyTelemetry,
}

/// Two rows per joint and two on v_N: |qd_i| and |v_N| bounded (docs/safety.md "Joint speed rows").
const SPEED_ROWS: usize = 16;

impl SafetyLayer {
    /// Builds the layer for `model` and at most `max_obstacles` points per tick: validates the settings,
    /// sizes every buffer and builds the Clarabel instances once.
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
        let n_rows = n_pairs + SPEED_ROWS + 1;
        let qp = TieredQp::new(n_rows, settings.beta, None, &settings.solver).map_err(ControlError::QpSetup)?;
        let slack_qp =
            TieredQp::new(n_rows, settings.beta, Some(settings.slack_weight), &settings.solver).map_err(ControlError::QpSetup)?;
        let mut layer = Self {
            settings: settings.clone(),
            segments: vec![WorldSegment::default(); capsules.len()],
            capsules,
            max_obstacles,
            rows: Vec::with_capacity(n_pairs),
            qp_rows: Vec::with_capacity(n_rows),
            relaxed_rows: Vec::with_capacity(n_rows),
            prev_n: vec![None; n_pairs],
            next_n: vec![None; n_pairs],
            qp,
            slack_qp,
            state: LayerState::initial(settings),
            proposed: LayerState::initial(settings),
            last_box: ([0.0; 2], [0.0; 2]),
            bodies: BodyTerms::default(),
            nominal_accel: Vec7::zeros(),
            horizon: Horizon::new(model, n_pairs),
            telemetry: SafetyTelemetry::default(),
        };
        layer.reset();
        Ok(layer)
    }

    /// Start of an episode: full tank, no variation, no remembered directions, counters cleared.
    pub fn reset(&mut self) {
        self.state = LayerState::initial(&self.settings);
        self.proposed = self.state;
        self.rows.clear();
        self.prev_n.iter_mut().for_each(|n| *n = None);
        self.next_n.iter_mut().for_each(|n| *n = None);
        let mut t = SafetyTelemetry { tank: self.state.tank, ..SafetyTelemetry::default() };
        Self::clear_per_capsule(&mut t, self.capsules.len());
        self.telemetry = t;
    }

    /// Keeps the state `filter` proposed: call once the tick's torque is accepted. Without it the next
    /// `filter` starts again from the last committed state.
    pub fn commit(&mut self) {
        self.state = self.proposed;
        self.prev_n.copy_from_slice(&self.next_n);
    }

    /// The last tick's signals.
    pub fn telemetry(&self) -> &SafetyTelemetry {
        &self.telemetry
    }

    /// The last tick's barrier rows, one per (capsule, obstacle) pair, obstacle-major (row = obstacle x
    /// n_capsules + capsule).
    pub fn rows(&self) -> &[BarrierRow] {
        &self.rows
    }

    /// The last tick's QP rows: the barrier rows, then the joint and null-space speed rows, then the tank
    /// row (for tests and tools; empty before the first tick).
    pub fn qp_rows(&self) -> &[QpRow] {
        &self.qp_rows
    }

    /// The box on z of the last tick (positivity, bounds, rates).
    pub fn last_box(&self) -> ([f64; 2], [f64; 2]) {
        (self.last_box.0, self.last_box.1)
    }

    /// The settings in force.
    pub fn settings(&self) -> &SafetySettings {
        &self.settings
    }

    /// Tank energy T (J) after the last committed tick.
    pub fn tank_energy(&self) -> f64 {
        self.state.tank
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
    /// returns how many were skipped. The directions it remembers are kept only by `commit`.
    pub fn evaluate_barriers(&mut self, input: &BarrierInput<'_>) -> usize {
        self.rows.clear();
        let minv_c_qd = input.mass_inv * input.data.coriolis_qd;
        self.bodies.update(input.model, input.data, input.qd, input.mass_inv, &minv_c_qd);
        let ctx = RowContext {
            n_t: input.n_t,
            z_dq: input.z_dq,
            v_n: input.v_n,
            u_nominal: input.u_nominal,
        };
        for (ci, cap) in self.capsules.iter().enumerate() {
            let omega = self.bodies.angular_velocity(input.model, cap.frame);
            let seg = WorldSegment::compute(input.data, cap.frame, &cap.a, &cap.b, &omega);
            if let Some(s) = self.segments.get_mut(ci) {
                *s = seg;
            }
        }
        self.next_n.copy_from_slice(&self.prev_n);
        let mut dropped = 0;
        for (oi, ob) in input.obstacles.iter().enumerate() {
            if oi >= self.max_obstacles || !ob.is_valid() {
                dropped += 1;
                continue;
            }
            for (ci, cap) in self.capsules.iter().enumerate() {
                let (Some(seg), slot) = (self.segments.get(ci), ci * self.max_obstacles + oi) else { continue };
                let prev = self.prev_n.get(slot).and_then(|p| p.as_ref());
                let cp = ClosestPoint::to_obstacle(seg, ob, prev);
                let motion = self.bodies.point(input.model, input.data, cap.frame, &cp.rho, &cp.n);
                let mut row = barrier_row(&self.settings, &ctx, seg, &cp, &motion, cap.radius, ob);
                row.capsule = ci;
                row.obstacle = oi;
                if let Some(p) = self.next_n.get_mut(slot) {
                    *p = Some(cp.n);
                }
                self.rows.push(row);
            }
        }
        dropped
    }

    /// One tick, in stages: barrier rows, bounds, QP rows, solve or fall back, repair, telemetry. Always
    /// returns a finite z that keeps the tank at or above delta; the state it implies is kept by `commit`.
    pub fn filter(&mut self, input: &SafetyInput<'_>) -> SafetyDecision {
        let dropped = self.evaluate_barriers(&input.barrier);
        let bounds = self.bounds(input);
        self.last_box = (bounds.lo, bounds.hi);
        let counts = self.build_rows(input, &bounds);
        let outcome = if input.apply_qp { self.solve_or_fall_back(input, &bounds) } else { Self::skipped() };
        let (z, repaired, fallback) = self.repair(input, &bounds, &outcome);
        let energy = bounds.tank.energy_after(z);
        // Energy above the cap is dropped, but what restoring the lowered stiffness would cost is kept.
        let cap = self.settings.tank.max + bounds.tank.energy_per_k * (-z[0]).max(0.0);
        let st = &self.state;
        let infeasible_ticks = st.infeasible_ticks + u64::from(outcome.infeasible);
        let fallback_ticks = st.fallback_ticks + u64::from(fallback != Fallback::None);
        self.proposed = LayerState {
            tank: if energy.is_finite() { energy.min(cap) } else { st.tank },
            z,
            applied: Some((input.k_n + z[0], input.d_n + z[1])),
            infeasible_ticks,
            fallback_ticks,
        };
        self.write_telemetry(input, &bounds, &counts, &outcome, z, repaired, fallback, dropped);
        SafetyDecision { z }
    }

    /// Bounds stage: alpha (19), the tank's terms (38)-(43), and the box on z: positivity (44) with its
    /// margins, the upper bounds, the damper's stability at this M_N, and the per-tick rate bounds.
    fn bounds(&self, input: &SafetyInput<'_>) -> Bounds {
        let s = &self.settings;
        let (z_dq, v_n) = (input.barrier.z_dq, input.barrier.v_n);
        let (k_n, d_n) = (input.k_n, input.d_n);
        let (k_in, d_in) = self.state.applied.unwrap_or((k_n, d_n));
        let alpha = alpha::alpha(s.alpha_fraction, k_in, d_in, input.m_n, input.z.norm_squared(), s.k_c, z_dq.abs());
        let w = v_n - alpha * z_dq;
        let prev = [finite_or_zero(self.state.z[0]), finite_or_zero(self.state.z[1])];
        let energy_per_k = match s.tank.potential {
            TankPotential::Spring => input.spring_potential,
            TankPotential::Paper => 0.5 * input.dq.norm_squared(),
        };
        let tank = TankTick::new(self.state.tank, prev[0], energy_per_k, w, input.dt, d_n, s.tank.delta);
        let lo_static = [s.eps_k - k_n, s.eps_d - d_n];
        let d_stable = (s.damping_step_limit * input.m_n / input.dt).max(s.eps_d);
        let hi_static = [s.k_max - k_n, s.d_max.min(d_stable) - d_n];
        // z moves from last tick's only as fast as the rate-limited torques can follow, and k, d only
        // as fast as their own rate limits allow (the torque bound alone vanishes with its lever).
        let torque = self.z_step(input, z_dq);
        let step = [torque[0].min(s.k_rate_limit * input.dt), torque[1].min(s.d_rate_limit * input.dt)];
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
        Bounds { lo_static, hi_static, lo, hi, prev, step, alpha, tank }
    }

    /// The largest per-tick change of dk_n and dd_n whose torque change N^T [Z dq, -v_N] dz stays within
    /// `z_rate_share` of the per-tick torque budget on every joint.
    fn z_step(&self, input: &SafetyInput<'_>, z_dq: f64) -> [f64; 2] {
        let budget = self.settings.z_rate_share * input.torque_step;
        let nt = input.barrier.n_t.amax();
        let per = |lever: f64| if nt * lever > 1e-12 { budget / (nt * lever) } else { f64::INFINITY };
        [per(z_dq.abs()), per(input.barrier.v_n.abs())]
    }

    /// Rows stage: the barrier rows (34) (non-finite ones become unsatisfiable), the joint speed rows, then
    /// the tank row (41). The barrier rows carry the fallback's slack coefficient d_i.
    fn build_rows(&mut self, input: &SafetyInput<'_>, bounds: &Bounds) -> RowCounts {
        let (lo, hi) = (bounds.lo, bounds.hi);
        let box_radius = lo[0].abs().max(hi[0].abs()).hypot(lo[1].abs().max(hi[1].abs()));
        self.qp_rows.clear();
        let mut counts = RowCounts::default();
        for r in &self.rows {
            counts.relaxed += usize::from(r.relaxed);
            let row = if r.is_finite() {
                QpRow { a: r.a_z, b: r.b_z, slack: if r.relaxed { 0.0 } else { r.d } }
            } else {
                QpRow { a: [0.0; 2], b: -1.0, slack: 0.0 }
            };
            let an = row_norm(row.a[0], row.a[1]);
            if row.b < 0.0 && an * box_radius < -row.b {
                counts.unsatisfiable += 1;
            }
            counts.demanding += usize::from(row.b < 0.0);
            self.qp_rows.push(row);
        }
        let b = &input.barrier;
        self.nominal_accel = b.mass_inv * (b.u_nominal - b.data.coriolis_qd);
        counts.speed = self.push_speed_rows(input);
        self.qp_rows.push(bounds.tank.row());
        counts
    }

    /// Joint speed rows. One tick ahead qdd = a_nom + M^-1 N^T [Z dq, -v_N] z with M^-1 N^T = Z^T / M_N,
    /// a_nom = M^-1 (k^d - C qd); each joint gets +-qdd_i <= speed_gamma (limit_i -+ qd_i), limit_i =
    /// speed_limit_fraction qd_max,i. The right-hand side is floored at 0: the rows bound what z adds,
    /// never demand that z repair what the nominal torque does (so z = 0 always satisfies them, and
    /// they never make the QP infeasible on their own). Returns how many were kept.
    fn push_speed_rows(&mut self, input: &SafetyInput<'_>) -> usize {
        let b = &input.barrier;
        let s = &self.settings;
        if !(input.m_n > 0.0) {
            return 0;
        }
        let a_nom = self.nominal_accel;
        let qd_max = b.model.qd_max();
        let mut kept = 0;
        // Rows 0..7: joint i, speed qd_i, its nominal acceleration a_nom_i, gain Z_i / M_N. Row 7: the
        // null-space speed v_N = N qd, nominal N a_nom, gain N M^-1 N^T = 1 / M_N.
        for i in 0..8 {
            let (gain, speed, accel, limit) = if i < 7 {
                (input.z[i] / input.m_n, b.qd[i], a_nom[i], s.speed_limit_fraction * qd_max[i])
            } else {
                (1.0 / input.m_n, b.v_n, b.n_t.dot(&a_nom), s.nullspace_speed_limit)
            };
            let a = [gain * b.z_dq, -gain * b.v_n];
            if !(a[0].is_finite() && a[1].is_finite()) || (a[0] == 0.0 && a[1] == 0.0) {
                continue;
            }
            let up = s.speed_gamma * (limit - speed) - accel;
            let down = s.speed_gamma * (limit + speed) + accel;
            if up.is_finite() && down.is_finite() {
                self.qp_rows.push(QpRow { a, b: up.max(0.0), slack: 0.0 });
                self.qp_rows.push(QpRow { a: [-a[0], -a[1]], b: down.max(0.0), slack: 0.0 });
                kept += 2;
            }
        }
        kept
    }

    fn skipped() -> Outcome {
        Outcome {
            z: [0.0; 2],
            status: QpStatus::Skipped,
            slack_status: QpStatus::Unsolved,
            almost: false,
            infeasible: false,
            fallback: Fallback::None,
            iterations: 0,
            solves: 0,
            solve_time_us: 0.0,
            slack: 0.0,
        }
    }

    /// Solve stage: the QP (45); without an accepted answer, the policy's fallback.
    fn solve_or_fall_back(&mut self, input: &SafetyInput<'_>, bounds: &Bounds) -> Outcome {
        let (lo, hi) = (bounds.lo, bounds.hi);
        let sol = self.qp.solve(&self.qp_rows, lo, hi);
        let mut out = Outcome {
            z: sol.z,
            status: QpStatus::of(&sol),
            slack_status: QpStatus::Unsolved,
            almost: sol.status == clarabel::solver::SolverStatus::AlmostSolved,
            infeasible: false,
            fallback: Fallback::None,
            iterations: sol.iterations,
            solves: sol.calls,
            solve_time_us: sol.solve_time_us,
            slack: 0.0,
        };
        if sol.accepted() {
            return out;
        }
        out.infeasible = true;
        match self.settings.infeasible {
            InfeasiblePolicy::Shutdown => {
                out.z = Self::shutdown(input, bounds);
                out.fallback = Fallback::Shutdown;
            }
            InfeasiblePolicy::LeastViolation => self.least_violation(input, bounds, &mut out),
        }
        out
    }

    /// The least worst barrier violation (see [`least_violation`]); if its first stage fails, z heads back
    /// to nominal as far as this tick's box allows (`repair` keeps the tank).
    fn least_violation(&mut self, input: &SafetyInput<'_>, bounds: &Bounds, out: &mut Outcome) {
        let (lo, hi) = (bounds.lo, bounds.hi);
        // nominal: no variation, as far as this tick's box allows
        let z_nominal = bounds.clamp([0.0; 2]);
        let (qp_rows, min_gain) = (&self.qp_rows, self.settings.fallback_min_gain);
        let lv = least_violation(&mut self.qp, &mut self.slack_qp, qp_rows, &mut self.relaxed_rows, lo, hi, z_nominal, min_gain);
        out.slack_status = QpStatus::of(&lv.first);
        for sol in [&lv.first, &lv.second] {
            out.iterations += sol.iterations;
            out.solves += sol.calls;
            out.solve_time_us += sol.solve_time_us;
        }
        match lv.z {
            Some(z) => {
                let back = self.settings.fallback_horizon > 0.0 && self.nominal_is_safer(input, bounds, z);
                out.z = if back { z_nominal } else { z };
                out.slack = lv.first.s;
                out.fallback = if back { Fallback::Nominal } else { Fallback::LeastViolation };
            }
            // No z in this tick's box meets the hard rows (numerically, or because the rate limits keep
            // z near last tick's, whose torque breaks a speed row by more than one tick can undo): head
            // back to nominal, where every speed row holds by construction. Holding last tick's z instead
            // kept it there for good once that happened (k and d never restored).
            None => {
                out.z = z_nominal;
                out.fallback = Fallback::Nominal;
            }
        }
    }

    /// Whether heading back to nominal is predicted safer over the horizon than following the least
    /// violation `least` (`safety/horizon.rs`).
    fn nominal_is_safer(&mut self, input: &SafetyInput<'_>, bounds: &Bounds, least: [f64; 2]) -> bool {
        let b = &input.barrier;
        let accel = &self.nominal_accel;
        let situation = Situation {
            model: b.model,
            capsules: &self.capsules,
            rows: &self.rows,
            obstacles: b.obstacles,
            q: input.q,
            qd: b.qd,
            accel,
            z: input.z,
            mode: NullMode {
                m_n: input.m_n,
                k_n: input.k_n,
                d_n: input.d_n,
                x: input.z.dot(input.dq),
                x_s: input.spring_saturation,
                v_n: b.v_n,
                a_n: b.n_t.dot(accel),
            },
            a_br: self.settings.a_br,
            horizon: self.settings.fallback_horizon,
        };
        let rate = [bounds.step[0] / input.dt, bounds.step[1] / input.dt];
        self.horizon.nominal_is_safer(&situation, bounds.prev, least, rate, input.dt, bounds.lo_static, bounds.hi_static)
    }

    /// The paper's safety shutdown of the null-space motion: spring off; the damper stays at least nominal
    /// and keeps any increase the QP applied last tick (braking harder never drains the tank). Reached at
    /// the rate the torques can follow, like every other change of z.
    fn shutdown(input: &SafetyInput<'_>, b: &Bounds) -> [f64; 2] {
        let dd_keep = b.prev[1].max(0.0).min(b.hi_static[1].max(b.lo_static[1]));
        [(-input.k_n).max(b.prev[0] - b.step[0]), dd_keep.clamp(b.prev[1] - b.step[1], b.prev[1] + b.step[1])]
    }

    /// Repair stage: the hard constraints hold exactly for what is applied, the box (positivity, bounds,
    /// rates) first, then the tank (dk_n lowered just enough). A z the tank cannot take even then is
    /// replaced by the shutdown, which never drains it.
    fn repair(&self, input: &SafetyInput<'_>, bounds: &Bounds, out: &Outcome) -> ([f64; 2], bool, Fallback) {
        let mut z = out.z;
        let mut fallback = out.fallback;
        let mut repaired = false;
        if fallback != Fallback::Shutdown {
            let clamped = bounds.clamp(z);
            let fixed = bounds.tank.repair(clamped);
            repaired = (fixed[0] - z[0]).abs() > 1e-9 || (fixed[1] - z[1]).abs() > 1e-9;
            z = fixed;
        }
        if !(z[0].is_finite() && z[1].is_finite()) || bounds.tank.energy_after(z) < self.settings.tank.delta {
            let shutdown = Self::shutdown(input, bounds);
            z = if shutdown[0].is_finite() && shutdown[1].is_finite() { shutdown } else { [0.0; 2] };
            fallback = Fallback::Shutdown;
        }
        (z, repaired, fallback)
    }

    /// Telemetry stage: the /safety message of this tick.
    #[allow(clippy::too_many_arguments)]
    fn write_telemetry(
        &mut self,
        input: &SafetyInput<'_>,
        bounds: &Bounds,
        counts: &RowCounts,
        out: &Outcome,
        z: [f64; 2],
        repaired: bool,
        fallback: Fallback,
        dropped: usize,
    ) {
        let (k_n, d_n) = (input.k_n, input.d_n);
        let mut active = 0;
        let n_caps = self.capsules.len();
        let mut t = SafetyTelemetry { t: input.t, ..SafetyTelemetry::default() };
        Self::clear_per_capsule(&mut t, n_caps);
        let is_active = |a: [f64; 2], b: f64| {
            let an = row_norm(a[0], a[1]);
            an > 0.0 && a[0] * z[0] + a[1] * z[1] >= b - ACTIVE_TOL * an
        };
        for r in &self.rows {
            if !r.relaxed && is_active(r.a_z, r.b_z) {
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
        let n_barrier = self.rows.len();
        let speed = self.qp_rows.get(n_barrier..n_barrier + counts.speed).unwrap_or(&[]);
        t.speed_rows = counts.speed;
        t.speed_rows_active = if input.apply_qp { speed.iter().filter(|r| is_active(r.a, r.b)).count() } else { 0 };
        let tank_row = bounds.tank.row();
        t.tank_cannot_restore = input.apply_qp && counts.demanding == 0 && z[0] < -1e-9 && is_active(tank_row.a, tank_row.b);
        t.n_obstacles = input.barrier.obstacles.len().saturating_sub(dropped);
        t.obstacles_dropped = dropped;
        t.dk_n = z[0];
        t.dd_n = z[1];
        t.k_applied = k_n + z[0];
        t.d_applied = d_n + z[1];
        t.tank = self.proposed.tank;
        t.alpha = bounds.alpha;
        t.qp_status = out.status;
        t.slack_status = out.slack_status;
        t.almost_solved = out.almost;
        t.active_rows = active;
        t.qp_active = active > 0 || z[0].abs() > 1e-9 || z[1].abs() > 1e-9;
        t.rows = n_barrier;
        t.relaxed_rows = counts.relaxed;
        t.unsatisfiable_rows = counts.unsatisfiable;
        t.demanding_rows = counts.demanding;
        t.infeasible = out.infeasible;
        t.infeasible_ticks = self.proposed.infeasible_ticks;
        t.fallback = fallback;
        t.fallback_ticks = self.proposed.fallback_ticks;
        t.repaired = repaired;
        t.solve_time_us = out.solve_time_us;
        t.iterations = out.iterations;
        t.solves = out.solves;
        t.slack = out.slack;
        self.telemetry = t;
    }
}

/// The slack the second stage relaxes the rows by: a hair above `s`, so that the relaxed problem is
/// feasible although the first stage's s is exact only to the solver's tolerance.
pub fn relaxed_slack(s: f64) -> f64 {
    s.max(0.0) * (1.0 + 1e-4) + 1e-6
}

/// The violation the second stage accepts: s* where the DoF can remove at least `min_gain` of the nominal
/// z's worst violation s_0, s_0 where it can remove nothing, linear in the share between (see
/// `SafetySettings::fallback_min_gain`).
pub fn accepted_violation(s_star: f64, s_nominal: f64, min_gain: f64) -> f64 {
    if !(min_gain > 0.0 && s_nominal > s_star && s_nominal > 0.0) {
        return s_star;
    }
    let share = (s_nominal - s_star) / s_nominal;
    s_star + (s_nominal - s_star) * (1.0 - share / min_gain).clamp(0.0, 1.0)
}

/// The worst violation max_i (a_i z - b_i) / c_i of the rows with a slack coefficient c_i > 0 at `z`
/// (-inf when there are none).
pub fn worst_violation(rows: &[QpRow], z: [f64; 2]) -> f64 {
    rows.iter()
        .filter(|r| r.slack > 0.0)
        .map(|r| (r.a[0] * z[0] + r.a[1] * z[1] - r.b) / r.slack)
        .fold(f64::NEG_INFINITY, f64::max)
}

/// The two stages of the least-violation fallback and the z they give (None: the first stage failed).
#[derive(Debug, Clone, Copy)]
pub struct LeastViolation {
    /// min w s^2 + 1/2 |W_z z|^2 with the rows' slack coefficients (w large: s first).
    pub first: QpSolution,
    /// The plain QP with every row relaxed by its slack coefficient times the first stage's s.
    pub second: QpSolution,
    /// The second stage's z, else the first's; None when the first stage has no accepted answer.
    pub z: Option<[f64; 2]>,
}

/// The least worst violation of the rows that carry a slack coefficient c_i (the barrier rows, c_i = d_i:
/// s is in m/s^2 of dh/dt), every other row and the box hard: first min s (the slack instance, its weight
/// large), then the usual objective among the z that violate no row by more than that s, or, where the
/// DoF can remove less than `min_gain` of the worst violation at the nominal `z_nominal`, by more than
/// [`accepted_violation`]. The plain least violation never brakes a null-space motion that raises h:
/// braking would only lower dh/dt, i.e. raise s; the wider band only moves z toward nominal. `scratch`
/// holds the relaxed rows (capacity >= rows.len(), so nothing allocates).
#[allow(clippy::too_many_arguments)]
pub fn least_violation(
    plain: &mut TieredQp,
    slack: &mut TieredQp,
    rows: &[QpRow],
    scratch: &mut Vec<QpRow>,
    lo: [f64; 2],
    hi: [f64; 2],
    z_nominal: [f64; 2],
    min_gain: f64,
) -> LeastViolation {
    let first = slack.solve(rows, lo, hi);
    let unsolved = QpSolution::without_solve(clarabel::solver::SolverStatus::Unsolved, false);
    if !first.accepted() {
        return LeastViolation { first, second: unsolved, z: None };
    }
    // s_0 is only needed where the band can widen (never at the default 0)
    let accepted = if min_gain > 0.0 { accepted_violation(first.s, worst_violation(rows, z_nominal), min_gain) } else { first.s };
    let s = relaxed_slack(accepted);
    scratch.clear();
    scratch.extend(rows.iter().map(|r| QpRow { a: r.a, b: r.b + r.slack * s, slack: 0.0 }));
    let second = plain.solve(scratch, lo, hi);
    let z = if second.accepted() { second.z } else { first.z };
    LeastViolation { first, second, z: Some(z) }
}

fn finite_or_zero(x: f64) -> f64 {
    if x.is_finite() {
        x
    } else {
        0.0
    }
}
