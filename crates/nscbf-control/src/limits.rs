//! Torque saturation and torque-rate limiting of the commanded torque (gravity included), and the joint
//! speed guard that acts before them. The torque is first saturated to +-tau_max * scale, then its change
//! from the last commanded torque is limited to +-rate * dt on every joint; since the last command is
//! itself within the saturation box, the result satisfies both limits.
//!
//! Unlike libfranka's `limitRate`, which clamps each joint's change on its own, the change is scaled by one
//! factor for all joints, so that it keeps its direction: a joint-by-joint clamp turns a torque change into
//! another one, whose component along a light inertial mode (joints 1 and 3 counter-rotating when their
//! axes nearly align) can accelerate that mode far beyond what either torque asked for, and it undoes the
//! speed guard's correction where that correction is a coupled torque M (clamp(a) - a).
//!
//! After `reset` the first command is limited against the gravity torque at the initial state (the
//! controller passes G(q0)): the episode starts as if the robot had been holding itself in gravity
//! compensation, as it does on the real arm before a torque controller takes over.

use nalgebra::Vector3;
use nscbf_model::{Mat3x7, Mat7, RobotData, Vec7};

/// Saturation box and rate limit, with the last commanded torque.
#[derive(Debug, Clone, Copy)]
pub struct TorqueLimiter {
    tau_limit: Vec7,
    max_step: f64,
    last: Vec7,
}

/// What one application of the limits did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limited {
    /// The limited torque.
    pub tau: Vec7,
    /// Joints whose request exceeded the saturation limit.
    pub saturated: u32,
    /// Joints whose change was clamped by the rate limit.
    pub rate_limited: u32,
}

impl TorqueLimiter {
    /// `tau_limit`: per-joint saturation (Nm, > 0); `max_step`: largest change per tick (Nm) = rate * dt.
    pub fn new(tau_limit: Vec7, max_step: f64) -> Self {
        Self { tau_limit, max_step, last: Vec7::zeros() }
    }

    /// Start of an episode: the next command is rate-limited against `tau_initial` (saturated first).
    pub fn reset(&mut self, tau_initial: &Vec7) {
        self.last = tau_initial.zip_map(&self.tau_limit, |t, l| t.clamp(-l, l));
    }

    /// The limited version of `tau` (does not change the limiter; `commit` it once it is sent).
    pub fn apply(&self, tau: &Vec7) -> Limited {
        let mut out = *tau;
        let mut saturated = 0;
        for i in 0..out.len() {
            let l = self.tau_limit[i];
            if out[i].abs() > l {
                out[i] = out[i].clamp(-l, l);
                saturated += 1;
            }
        }
        let change = out - self.last;
        let rate_limited = change.iter().filter(|d| d.abs() > self.max_step).count() as u32;
        if rate_limited > 0 {
            // One scale for every joint: the change keeps its direction (see the module doc).
            out = self.last + change * (self.max_step / change.amax());
        }
        Limited { tau: out, saturated, rate_limited }
    }

    /// [`TorqueLimiter::apply`] with the rate limit's budget spent on `hold` first: the change from the
    /// last command toward `hold` (a torque the caller needs this tick, here the last command corrected
    /// so that the speed guard's bounds hold at the new state), then as much of the change from `hold`
    /// toward `tau` as the rate limit leaves, scaled by one factor. With `scale_saturation` the saturation
    /// too is met by that factor instead of clipping `tau` joint by joint, so that the result is a convex
    /// combination of `hold` and `tau`: a property linear in the torque that both have (the guard's bounds
    /// on the acceleration) it has too. Where `hold` is the last command and `scale_saturation` is false this
    /// is `apply(tau)` exactly. Where `hold` itself needs more than the rate limit, the change toward it is
    /// scaled down and `tau` gets nothing this tick.
    pub fn apply_holding(&self, tau: &Vec7, hold: &Vec7, scale_saturation: bool) -> Limited {
        if hold == &self.last && !scale_saturation {
            return self.apply(tau);
        }
        let saturate = |t: &Vec7| t.zip_map(&self.tau_limit, |x, l| x.clamp(-l, l));
        let saturated = (0..7).filter(|&i| tau[i].abs() > self.tau_limit[i]).count() as u32;
        let hold = saturate(hold);
        let to_hold = hold - self.last;
        let need = to_hold.amax();
        if need > self.max_step {
            let rate_limited = to_hold.iter().filter(|d| d.abs() > self.max_step).count() as u32;
            return Limited { tau: self.last + to_hold * (self.max_step / need), saturated, rate_limited };
        }
        let target = if scale_saturation { *tau } else { saturate(tau) };
        let change = target - hold;
        // Largest s in [0, 1] with |hold + s change - last| <= max_step (and |hold + s change| <= tau_limit)
        // on every joint; s = 0 satisfies both.
        let mut scale = 1.0f64;
        let mut rate_limited = 0;
        for i in 0..7 {
            if change[i] == 0.0 {
                continue;
            }
            let room = if change[i] > 0.0 { self.max_step - to_hold[i] } else { self.max_step + to_hold[i] };
            if room < change[i].abs() {
                scale = scale.min(room / change[i].abs());
                rate_limited += 1;
            }
            if scale_saturation {
                let room = if change[i] > 0.0 { self.tau_limit[i] - hold[i] } else { self.tau_limit[i] + hold[i] };
                if room < change[i].abs() {
                    scale = scale.min(room / change[i].abs());
                }
            }
        }
        Limited { tau: hold + change * scale, saturated, rate_limited }
    }

    /// Record `tau` as the torque sent this tick.
    pub fn commit(&mut self, tau: &Vec7) {
        self.last = *tau;
    }

    /// The last commanded torque.
    pub fn last(&self) -> &Vec7 {
        &self.last
    }
}

/// Speed guard: a barrier on each joint's speed and on the tip's linear and angular speed, enforced on the
/// commanded acceleration. With the model's acceleration a = M^-1 (tau - C qd) (tau without gravity, which
/// the command cancels), each joint keeps min(-rate (limit_i + qd_i), B) <= a_i <= max(rate (limit_i - qd_i), -B)
/// (B = [`OVERSPEED_BRAKE`]),
/// so that no command drives |qd_i| toward limit_i faster than exponentially, and the tip, at linear
/// velocity v = J_v qd, keeps d|v|/dt = v^.(J_v a + Jdot_v qd) <= max(rate (tip_limit - |v|), 0), and likewise
/// its angular velocity w = J_w qd against `tip_rotation_limit`. Beyond its limit a joint got there by
/// a force the model does not know (a person's push, an unknown payload): the guard keeps the command from
/// accelerating it further and brakes it back at no more than [`OVERSPEED_BRAKE`]. Braking it at the
/// bound's rate made the arm resist a push, which raised the contact's severity in campaigns; not braking
/// it at all let an unknown payload's drift creep past qd_max (operator_faults, no_ns). The tip's bounds
/// stop at 0.
///
/// The corrected acceleration is the point of the joint box and the tip's half-spaces nearest to a
/// (Euclidean in a, [`project_box_halfspace`], [`project_box_two_halfspaces`]) and the torque is corrected
/// by M (a* - a). Where the tip's bounds do not bind this is the joint-wise clamp: the clamped joints get
/// exactly their bound, every other joint keeps its acceleration, and a torque whose accelerations are
/// inside the bounds passes unchanged. Where one binds, every joint that is not at a bound gives up
/// acceleration in proportion to how much it moves the tip along v (or w).
#[derive(Debug, Clone, Copy)]
pub struct JointSpeedGuard {
    limit: Vec7,
    rate: f64,
    tip_limit: f64,
    tip_rotation_limit: f64,
    position: Option<PositionLimits>,
    /// Torque change per second the guard may count on for braking (Nm/s), if it anticipates the rate limit.
    torque_rate: Option<f64>,
}

/// The joints' position limits as the guard keeps them: each joint may approach `q_max - margin` (and
/// `q_min + margin`) no faster than it can still brake at `deceleration` before it: its speed toward the
/// limit is bounded by s(delta) = min(sqrt(2 deceleration delta), approach_gain delta), delta the distance
/// left, and that speed bound is a barrier like the joint's speed limit (with s's own rate of change fed
/// forward, so that a joint riding the bound brakes at exactly `deceleration`, and within the last
/// 2 deceleration / approach_gain^2 settles exponentially at `approach_gain`). The linear tail is there
/// because sqrt's slope, the feedforward's gain on the joint's speed, is unbounded at the margin: at a
/// gain beyond the control rate a joint held there (pushed into it by gravity or the task) rang from tick
/// to tick.
#[derive(Debug, Clone, Copy)]
pub struct PositionLimits {
    /// Lower position limits (rad).
    pub q_min: Vec7,
    /// Upper position limits (rad).
    pub q_max: Vec7,
    /// How far inside the limits a joint is stopped (rad).
    pub margin: f64,
    /// The braking deceleration planned with (rad/s^2).
    pub deceleration: f64,
    /// The braking curve's largest slope (1/s), at the margin: half the control rate keeps the discrete
    /// loop from ringing (at a slope g a joint riding the bound changes its speed by g dt of it per tick)
    /// and still brakes a joint that starts inside its braking distance in time.
    pub approach_gain: f64,
}

impl PositionLimits {
    /// The braking speed s(delta) and its slope ds/ddelta at a distance `delta` (rad) from the margin;
    /// 0 and the linear tail's slope at or past it.
    fn braking(&self, delta: f64) -> (f64, f64) {
        let (a, g) = (self.deceleration, self.approach_gain);
        let delta = delta.max(0.0);
        if delta * g * g <= 2.0 * a {
            (g * delta, g)
        } else {
            let s = (2.0 * a * delta).sqrt();
            (s, a / s)
        }
    }
}

/// A joint beyond its speed bound is braked back toward it at no more than this (rad/s^2): gently enough
/// that a person's push does not meet resistance (the torque M e_i x 1 rad/s^2 is at most 3.7 Nm on the
/// Panda: the largest entry of M over 20,000 random postures, Pinocchio's CRBA), firmly
/// enough that a drift the model cannot see (an unknown payload's inertia, the free self-motion of no_ns)
/// does not creep on past qd_max.
const OVERSPEED_BRAKE: f64 = 1.0;

/// The tip's bounds act only above this fraction of their limit. Below it the bound (rate x more than half
/// the limit: 16 m/s^2, 24 rad/s^2) is far from any speed the next ticks can reach, but a large request
/// can still exceed it, and the direction v^ it cuts along is then the encoders' noise: with 5 mrad/s of it
/// (fault_joint_noise) the rotational bound cut a reference step's wrist accelerations along a random
/// direction each tick and turned the tip at 0.29 rad/s instead of 0.05.
const TIP_BOUND_ACTIVATION: f64 = 0.5;

/// What one application of the guard did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Guarded {
    /// The torque correction M (a* - a) to add (zero when nothing binds).
    pub correction: Vec7,
    /// Bounds that bind: joints at a bound, plus one for each of the tip's bounds (linear, angular) that binds.
    pub guarded: u32,
}

/// The guard's bounds at one state ([`JointSpeedGuard::frame`]): every joint's acceleration in [lo, hi],
/// and where the tip moves (turns), its half-space w.a <= b (d|v|/dt, d|w|/dt within its bound).
#[derive(Debug, Clone, Copy)]
pub struct GuardFrame {
    lo: Vec7,
    hi: Vec7,
    linear: Option<(Vec7, f64)>,
    angular: Option<(Vec7, f64)>,
}

/// Three rows of the tip's motion: their Jacobian J_r, velocity J_r qd and bias acceleration Jdot_r qd.
#[derive(Debug, Clone, Copy)]
pub struct TipRows {
    /// J_r, three rows of the tip Jacobian.
    pub jacobian: Mat3x7,
    /// J_r qd (m/s or rad/s).
    pub velocity: Vector3<f64>,
    /// Jdot_r qd, the acceleration at qdd = 0 (m/s^2 or rad/s^2).
    pub bias_acceleration: Vector3<f64>,
}

impl TipRows {
    fn of(data: &RobotData, qd: &Vec7, first: usize) -> Self {
        let jacobian: Mat3x7 = data.jacobian.fixed_rows::<3>(first).into_owned();
        Self { jacobian, velocity: jacobian * qd, bias_acceleration: data.jdot_qd.fixed_rows::<3>(first).into_owned() }
    }

    /// d|v|/dt = v^.(J_r a + Jdot_r qd) <= max(rate (limit - |v|), 0) as the half-space w.a <= b, once the
    /// speed is above [`TIP_BOUND_ACTIVATION`] of the limit (None below, or for an infinite limit).
    fn speed_halfspace(&self, limit: f64, rate: f64) -> Option<(Vec7, f64)> {
        let speed = self.velocity.norm();
        (limit.is_finite() && speed > TIP_BOUND_ACTIVATION * limit).then(|| {
            let dir = self.velocity / speed;
            let b = (rate * (limit - speed)).max(0.0) - dir.dot(&self.bias_acceleration);
            (self.jacobian.transpose() * dir, b)
        })
    }
}

/// The tip's motion at the state the guard acts on: its translational rows (v = J_v qd) and its rotational
/// ones (w = J_w qd).
#[derive(Debug, Clone, Copy)]
pub struct TipMotion {
    /// J_v, v, Jdot_v qd.
    pub linear: TipRows,
    /// J_w, w, Jdot_w qd.
    pub angular: TipRows,
}

impl TipMotion {
    /// The tip's motion at (q, qd), from `data` updated there (`RobotModel::update`).
    pub fn of(data: &RobotData, qd: &Vec7) -> Self {
        Self { linear: TipRows::of(data, qd, 0), angular: TipRows::of(data, qd, 3) }
    }
}

impl JointSpeedGuard {
    /// `limit`: per-joint speed limit (rad/s, > 0); `tip_limit`: the tip's linear speed limit (m/s, > 0;
    /// infinity: none); `rate`: how fast a speed may close its gap to its limit (1/s).
    pub fn new(limit: Vec7, tip_limit: f64, rate: f64) -> Self {
        Self { limit, rate, tip_limit, tip_rotation_limit: f64::INFINITY, position: None, torque_rate: None }
    }

    /// The same guard bounding the tip's angular speed too (rad/s, > 0; infinity: none).
    pub fn with_tip_rotation_limit(self, tip_rotation_limit: f64) -> Self {
        Self { tip_rotation_limit, ..self }
    }

    /// The same guard anticipating a torque rate limit: each joint's acceleration toward its speed limit is
    /// also bounded by sqrt(J_i (limit_i - |qd_i|)), at the jerk J_i = `torque_rate` / max_k |M_ki| that
    /// changing its own acceleration alone costs (the torque M e_i per unit of it). A joint riding this
    /// bound, and the exponential bound rate (limit_i - |qd_i|) where that is the tighter one, never needs
    /// more jerk than J_i: along the square root it takes J_i / 2, and the exponential bound, which asks
    /// rate a_i, is the tighter only where rate a_i <= J_i. (sqrt(2 J_i ...), the stopping curve itself,
    /// let a joint reach the exponential bound at an acceleration whose tail needed 2 J_i: a sweep faster
    /// than the arm then starved the guard's correction, docs/soundness.md "Scenes nobody wrote".)
    pub fn with_torque_rate(self, torque_rate: f64) -> Self {
        Self { torque_rate: Some(torque_rate), ..self }
    }

    /// The same guard keeping the joints inside their position limits as well ([`PositionLimits`]).
    pub fn with_position_limits(self, position: PositionLimits) -> Self {
        Self { position: Some(position), ..self }
    }

    /// [`JointSpeedGuard::bounds`] tightened by the rate limit's anticipation where the guard has it
    /// ([`JointSpeedGuard::with_torque_rate`]; M the mass matrix at q). lo <= hi.
    pub fn acceleration_bounds(&self, q: &Vec7, qd: &Vec7, mass: &Mat7) -> (Vec7, Vec7) {
        let (mut lo, mut hi) = self.bounds(q, qd);
        if let Some(rate) = self.torque_rate {
            for i in 0..7 {
                let jerk = rate / mass.column(i).amax();
                let up = (jerk * (self.limit[i] - qd[i]).max(0.0)).sqrt();
                let down = (jerk * (self.limit[i] + qd[i]).max(0.0)).sqrt();
                // only ever tightening (up, down >= 0: the anticipation itself never asks for braking), keeping lo <= hi
                hi[i] = hi[i].min(up).max(lo[i]);
                lo[i] = lo[i].max(-down).min(hi[i]);
            }
        }
        (lo, hi)
    }

    /// The acceleration bounds [lo, hi] of every joint at (q, qd); lo <= hi. Beyond its speed limit a joint
    /// is braked at no more than [`OVERSPEED_BRAKE`] (see the type's doc); the position bounds brake (a joint
    /// heading into its limit must stop before it, pushed or not), and win where the two disagree.
    pub fn bounds(&self, q: &Vec7, qd: &Vec7) -> (Vec7, Vec7) {
        let mut lo = Vec7::from_fn(|i, _| (-self.rate * (self.limit[i] + qd[i])).min(OVERSPEED_BRAKE));
        let mut hi = Vec7::from_fn(|i, _| (self.rate * (self.limit[i] - qd[i])).max(-OVERSPEED_BRAKE));
        if let Some(p) = &self.position {
            for i in 0..7 {
                let (s_up, slope_up) = p.braking(p.q_max[i] - p.margin - q[i]);
                let (s_lo, slope_lo) = p.braking(q[i] - p.q_min[i] - p.margin);
                if s_up < self.limit[i] {
                    // b = s_up(q) - qd >= 0 with db/dt >= -rate b, ds_up/dt = -slope_up qd
                    hi[i] = hi[i].min(self.rate * (s_up - qd[i]) - slope_up * qd[i]);
                }
                if s_lo < self.limit[i] {
                    // b = s_lo(q) + qd >= 0 with db/dt >= -rate b, ds_lo/dt = slope_lo qd
                    lo[i] = lo[i].max(-self.rate * (s_lo + qd[i]) - slope_lo * qd[i]);
                }
                if lo[i] > hi[i] {
                    // only where both limits are within reach at once, or a speed bound disagrees: brake
                    // toward the nearer limit's bound
                    if s_up <= s_lo {
                        lo[i] = hi[i];
                    } else {
                        hi[i] = lo[i];
                    }
                }
            }
        }
        (lo, hi)
    }

    /// The guard's bounds at one state (q, qd), with the mass matrix and the tip's motion there: computed
    /// once per tick, then applied to every torque the tick checks ([`JointSpeedGuard::apply`]).
    pub fn frame(&self, q: &Vec7, qd: &Vec7, mass: &Mat7, tip: &TipMotion) -> GuardFrame {
        let (lo, hi) = self.acceleration_bounds(q, qd, mass);
        GuardFrame {
            lo,
            hi,
            linear: tip.linear.speed_halfspace(self.tip_limit, self.rate),
            angular: tip.angular.speed_halfspace(self.tip_rotation_limit, self.rate),
        }
    }

    /// The correction of `tau` (gravity excluded, the estimated external torque included) at the state of
    /// `frame`, with the mass matrix, its inverse and the Coriolis and centrifugal torque C qd there.
    pub fn apply(&self, frame: &GuardFrame, tau: &Vec7, mass: &Mat7, mass_inv: &Mat7, coriolis_qd: &Vec7) -> Guarded {
        let a = mass_inv * (tau - coriolis_qd);
        let (lo, hi) = (&frame.lo, &frame.hi);
        let projected = match (&frame.linear, &frame.angular) {
            (Some(first), Some(second)) => project_box_two_halfspaces(&a, lo, hi, first, second),
            (Some((w, b)), None) | (None, Some((w, b))) => project_box_halfspace(&a, lo, hi, w, *b),
            (None, None) => Projected { a: a.zip_zip_map(lo, hi, |x, l, h| x.clamp(l, h)), halfspace_binds: 0 },
        };
        let mut guarded = projected.halfspace_binds;
        for i in 0..7 {
            if projected.a[i] != a[i] {
                guarded += u32::from(projected.a[i] <= lo[i] || projected.a[i] >= hi[i]);
            }
        }
        let correction = if projected.a != a { mass * (projected.a - a) } else { Vec7::zeros() };
        Guarded { correction, guarded }
    }
}

/// The result of [`project_box_halfspace`] and [`project_box_two_halfspaces`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projected {
    /// The nearest point.
    pub a: Vec7,
    /// How many of the half-spaces' bounds were needed (0: the box's nearest point satisfies them).
    pub halfspace_binds: u32,
}

/// The point of {lo <= x <= hi, w.x <= b} nearest to `a` (Euclidean), lo <= hi. By the KKT conditions it is
/// x(l) = clamp(a - l w, lo, hi) for the l >= 0 at which w.x(l) = b (or l = 0 if x(0) satisfies the bound);
/// w.x(l) is continuous, piecewise linear and nonincreasing in l, so l is found exactly by walking its
/// breakpoints in order. If even l -> infinity (every joint that moves along w at the bound against it)
/// exceeds b, the half-space misses the box and that limit, the box's point with the least w.x nearest to
/// `a`, is returned. Allocates nothing.
pub fn project_box_halfspace(a: &Vec7, lo: &Vec7, hi: &Vec7, w: &Vec7, b: f64) -> Projected {
    let at = |l: f64| (a - w * l).zip_zip_map(lo, hi, |x, lo, hi| x.clamp(lo, hi));
    let x0 = at(0.0);
    if w.dot(&x0) <= b {
        return Projected { a: x0, halfspace_binds: 0 };
    }
    // Breakpoints: where a_i - l w_i crosses hi_i or lo_i (l > 0 only for the bound it moves toward).
    let mut breaks = [f64::INFINITY; 14];
    let mut n = 0;
    for i in 0..7 {
        if w[i] != 0.0 {
            for bound in [hi[i], lo[i]] {
                let l = (a[i] - bound) / w[i];
                if l > 0.0 && l.is_finite() {
                    breaks[n] = l;
                    n += 1;
                }
            }
        }
    }
    let breaks = &mut breaks[..n];
    breaks.sort_unstable_by(f64::total_cmp);
    let (mut l0, mut f0) = (0.0, w.dot(&x0));
    for &l1 in breaks.iter() {
        let f1 = w.dot(&at(l1));
        if f1 <= b {
            // f is linear on [l0, l1]: interpolate its root.
            let l = if f0 > f1 { l0 + (l1 - l0) * (f0 - b) / (f0 - f1) } else { l1 };
            return Projected { a: at(l), halfspace_binds: 1 };
        }
        (l0, f0) = (l1, f1);
    }
    // Past the last breakpoint f is constant: the half-space misses the box.
    let corner = Vec7::from_fn(|i, _| if w[i] > 0.0 { lo[i] } else if w[i] < 0.0 { hi[i] } else { x0[i] });
    Projected { a: corner, halfspace_binds: 1 }
}

/// Most regula-falsi steps of [`project_box_two_halfspaces`]' outer search, and of its doublings to
/// bracket the root: bounded cost per tick (each step is one [`project_box_halfspace`]).
const OUTER_STEPS: usize = 60;

/// The second half-space's relative excess accepted as its root (rounding).
const ROOT_TOLERANCE: f64 = 1e-12;

/// The point of {lo <= x <= hi, w1.x <= b1, w2.x <= b2} nearest to `a` (Euclidean), lo <= hi. With l2 the
/// second bound's multiplier, x(l2) = [`project_box_halfspace`](a - l2 w2) onto the box and the first
/// half-space, and g(l2) = w2.x(l2) is continuous and nonincreasing (a projection is monotone:
/// (x(l) - x(l')).(l' - l) w2 >= 0), so the l2 >= 0 with g(l2) = b2 is bracketed by doubling and found by
/// regula falsi (Illinois), at most [`OUTER_STEPS`] each; the point returned is the bracket's feasible end
/// (or the other one where its excess is rounding), so w2.x <= b2 holds to rounding, and the projection is
/// exact to the bracket's width (checked against Dykstra's algorithm in the tests). If the
/// second half-space misses the box and the first, x(l2) at l2 |w2| a million times the box's and a's size
/// is returned: the least w2.x over them, to rounding (doubling on to infinity would lose the first bound
/// to the shifted point's magnitude). Allocates nothing.
pub fn project_box_two_halfspaces(a: &Vec7, lo: &Vec7, hi: &Vec7, first: &(Vec7, f64), second: &(Vec7, f64)) -> Projected {
    let ((w1, b1), (w2, b2)) = (first, *second);
    let inner = |l2: f64| project_box_halfspace(&(a - w2 * l2), lo, hi, w1, *b1);
    let excess = |p: &Projected| w2.dot(&p.a) - b2;
    let p0 = inner(0.0);
    let g0 = excess(&p0);
    if g0 <= 0.0 {
        return p0;
    }
    let binds = |p: Projected| Projected { halfspace_binds: p.halfspace_binds + 1, ..p };
    // Bracket: g(0) > 0; double l2 from the step that would meet the bound if x moved freely along w2.
    let (mut l_lo, mut g_lo, mut p_lo) = (0.0, g0, p0);
    let mut l_hi = g0 / w2.norm_squared().max(f64::MIN_POSITIVE);
    let mut p_hi = inner(l_hi);
    let mut g_hi = excess(&p_hi);
    // Past this l2 |w2| the shifted point a - l2 w2 is a million times the box and a away: x(l2) is the
    // least w2.x over the box and the first half-space to rounding, and doubling on would lose precision.
    let scale = 1.0 + a.amax().max(lo.amax()).max(hi.amax());
    let l_far = 1e6 * scale / w2.amax().max(f64::MIN_POSITIVE);
    let mut doublings = 0;
    while g_hi > 0.0 {
        if doublings == OUTER_STEPS || l_hi > l_far {
            return binds(p_hi);
        }
        (l_lo, g_lo, p_lo) = (l_hi, g_hi, p_hi);
        l_hi *= 2.0;
        p_hi = inner(l_hi);
        g_hi = excess(&p_hi);
        doublings += 1;
    }
    // Regula falsi on g(l2) - b2 between l_lo (> 0) and l_hi (<= 0), halving a stale end's weight
    // (Illinois); f_lo, f_hi are the weights, g_lo, g_hi the true values.
    let (mut f_lo, mut f_hi) = (g_lo, g_hi);
    let mut stale = 0i8;
    for _ in 0..OUTER_STEPS {
        let l = l_hi - f_hi * (l_hi - l_lo) / (f_hi - f_lo);
        if g_hi == 0.0 || !(l > l_lo && l < l_hi) {
            break; // converged to rounding
        }
        let p = inner(l);
        let g = excess(&p);
        if g <= 0.0 {
            (l_hi, g_hi, f_hi, p_hi) = (l, g, g, p);
            if stale == 1 {
                f_lo *= 0.5;
            }
            stale = 1;
        } else {
            (l_lo, g_lo, f_lo, p_lo) = (l, g, g, p);
            if stale == -1 {
                f_hi *= 0.5;
            }
            stale = -1;
        }
    }
    // The infeasible end may be the root to rounding (its excess a few ulps of b2).
    if g_lo <= ROOT_TOLERANCE * (1.0 + b2.abs()) && g_lo < -g_hi {
        return binds(p_lo);
    }
    binds(p_hi)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use rand::{rngs::StdRng, Rng, SeedableRng};

    fn panda_limiter() -> TorqueLimiter {
        TorqueLimiter::new(Vec7::from_column_slice(&[87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]), 1000.0 * 1e-3)
    }

    #[test]
    fn saturates_and_counts() {
        let mut l = panda_limiter();
        let start = Vec7::from_column_slice(&[86.5, 0.0, 0.0, 0.0, -11.5, 0.0, 0.0]);
        l.reset(&start);
        let r = l.apply(&Vec7::from_column_slice(&[200.0, 0.5, 0.0, 0.0, -20.0, 0.0, 0.0]));
        assert_eq!(r.saturated, 2);
        assert_eq!(r.rate_limited, 0);
        assert_eq!(r.tau[0], 87.0);
        assert_eq!(r.tau[4], -12.0);
        assert_eq!(r.tau[1], 0.5);
    }

    #[test]
    fn rate_limits_against_the_last_command() {
        let mut l = panda_limiter();
        l.reset(&Vec7::zeros());
        let r = l.apply(&Vec7::from_element(5.0));
        assert_eq!(r.rate_limited, 7);
        assert_eq!(r.saturated, 0);
        assert!(r.tau.iter().all(|&t| (t - 1.0).abs() < 1e-15));
        // apply does not advance; commit does.
        assert_eq!(l.apply(&Vec7::from_element(5.0)).tau, r.tau);
        l.commit(&r.tau);
        assert!(l.apply(&Vec7::from_element(5.0)).tau.iter().all(|&t| (t - 2.0).abs() < 1e-15));
    }

    #[test]
    fn random_requests_respect_both_limits() {
        let mut l = panda_limiter();
        let mut rng = StdRng::seed_from_u64(9);
        l.reset(&Vec7::from_element(300.0)); // an impossible start is saturated first
        assert!(l.last().iter().zip(l.tau_limit.iter()).all(|(t, m)| t.abs() <= *m));
        for _ in 0..10_000 {
            let want = Vec7::from_fn(|_, _| rng.random_range(-150.0..150.0));
            let r = l.apply(&want);
            for i in 0..7 {
                assert!(r.tau[i].abs() <= l.tau_limit[i]);
                assert!((r.tau[i] - l.last()[i]).abs() <= l.max_step * (1.0 + 1e-12));
            }
            // A request that is within both limits passes unchanged.
            let inside = l.last() + Vec7::from_fn(|_, _| rng.random_range(-0.5..0.5));
            let inside = inside.zip_map(&l.tau_limit, |t, m| t.clamp(-m, m));
            let r2 = l.apply(&inside);
            assert_eq!(r2.tau, inside);
            assert_eq!((r2.saturated, r2.rate_limited), (0, 0));
            l.commit(&r.tau);
        }
    }

    /// A random state of the Panda with joint speeds up to `speed` x `limit` (uniform per joint), the model
    /// updated there: (q, qd, M^-1, C qd, the tip's motion).
    fn random_state(model: &nscbf_model::RobotModel, data: &mut nscbf_model::RobotData, limit: &Vec7, speed: f64, rng: &mut StdRng) -> (Vec7, Vec7, Mat7, Vec7, TipMotion) {
        let q = crate::controller::test_support::random_q(model, rng);
        let qd = Vec7::from_fn(|i, _| rng.random_range(-speed..speed) * limit[i]);
        model.update(data, &q, &qd);
        let m_inv = data.mass.cholesky().unwrap().inverse();
        (q, qd, m_inv, data.coriolis * qd, TipMotion::of(data, &qd))
    }

    #[test]
    fn position_bounds_brake_in_time_and_never_cross() {
        // A single joint driven at its bound toward the limit (a_i = hi_i every tick, the worst command the
        // guard lets through) from every speed up to qd_max and every distance: it stops inside the
        // margin, and braking never needs more than the planned deceleration once on the curve (beyond a
        // start already inside the braking distance). lo <= hi everywhere.
        use crate::controller::test_support::panda;
        let model = panda();
        let dt = 1e-3;
        let p = PositionLimits { q_min: *model.q_min(), q_max: *model.q_max(), margin: 0.03, deceleration: 5.0, approach_gain: 0.5 / dt };
        let guard = JointSpeedGuard::new(model.qd_max() * 0.95, f64::INFINITY, 20.0).with_position_limits(p);
        for start in [0.05, 0.2, 0.5, 1.0] {
            for v0 in [0.0, 0.5, 1.0, 2.0] {
                let mut q = model.q_mid();
                q[3] = model.q_max()[3] - start; // the elbow, whose upper limit is the stretched arm
                let mut qd = Vec7::zeros();
                qd[3] = v0;
                let mut reversals = 0;
                for _ in 0..5000 {
                    let (lo, hi) = guard.bounds(&q, &qd);
                    assert!((0..7).all(|i| lo[i] <= hi[i]), "lo > hi at q4 = {}, qd4 = {}", q[3], qd[3]);
                    let before = qd[3];
                    qd[3] += hi[3] * dt;
                    q[3] += qd[3] * dt;
                    reversals += usize::from(before * qd[3] < 0.0);
                }
                // held at the margin by the push, the joint settles: it does not ring from tick to tick (a
                // braking curve whose slope exceeds the control rate reverses the speed every tick)
                assert!(reversals <= 1, "start {start} rad away at {v0} rad/s: the speed reversed {reversals} times");
                let overshoot = q[3] - (model.q_max()[3] - 0.03);
                // a start inside its braking distance v0^2 / 2A brakes harder than A, still in time
                assert!(overshoot < 2e-3, "start {start} rad away at {v0} rad/s: {overshoot} rad past the margin");
                assert!(qd[3].abs() < 1e-2, "not at rest: {} rad/s", qd[3]);
            }
        }
        // a joint inside the margin may not move on toward the limit, and a joint far from its limits is left alone
        let mut q = model.q_mid();
        q[3] = model.q_max()[3] - 0.01;
        let (_, hi) = guard.bounds(&q, &Vec7::zeros());
        assert!(hi[3] <= 0.0, "{}", hi[3]);
        let free = JointSpeedGuard::new(model.qd_max() * 0.95, f64::INFINITY, 20.0);
        let qd = Vec7::from_element(0.3);
        assert_eq!(guard.bounds(&model.q_mid(), &qd), free.bounds(&model.q_mid(), &qd));
    }

    #[test]
    fn the_rate_anticipation_caps_what_cannot_be_taken_back_in_time() {
        // With J_i = rate / max_k |M_ki|: the upper bound never exceeds sqrt(J_i (limit - qd)), the lower
        // never falls below -sqrt(J_i (limit + qd)), both keep 0 inside where the plain bounds do, and they
        // are the plain bounds wherever those are tighter.
        use crate::controller::test_support::panda;
        let model = panda();
        let mut data = RobotData::new(&model);
        let limit = model.qd_max() * 0.95;
        let plain = JointSpeedGuard::new(limit, f64::INFINITY, 20.0);
        let rate = 500.0;
        let guard = plain.with_torque_rate(rate);
        let mut rng = StdRng::seed_from_u64(24);
        let (mut tightened, mut kept) = (0, 0);
        for _ in 0..2000 {
            let (q, qd, _, _, _) = random_state(&model, &mut data, &limit, 1.0, &mut rng);
            let (lo0, hi0) = plain.bounds(&q, &qd);
            let (lo, hi) = guard.acceleration_bounds(&q, &qd, &data.mass);
            for i in 0..7 {
                let jerk = rate / (0..7).map(|k| data.mass[(k, i)].abs()).fold(0.0, f64::max);
                let up = (jerk * (limit[i] - qd[i]).max(0.0)).sqrt();
                assert!(lo[i] <= hi[i] && lo[i] <= 0.0 && hi[i] >= 0.0);
                assert!(hi[i] <= hi0[i] && lo[i] >= lo0[i], "the anticipation only tightens");
                assert!((hi[i] - hi0[i].min(up)).abs() <= 1e-12 * (1.0 + up), "joint {i}: {} vs {}", hi[i], hi0[i].min(up));
                if up < hi0[i] {
                    tightened += 1;
                } else {
                    kept += 1;
                }
            }
        }
        assert!(tightened > 1000 && kept > 1000, "{tightened} tightened, {kept} kept: the sample tests little");
    }

    #[test]
    fn a_joint_whose_jerk_is_limited_can_follow_the_anticipated_bound_to_its_speed_limit() {
        // A joint at its largest allowed acceleration toward its limit, whose acceleration may change by at
        // most J_i dt per tick (the torque rate that the anticipation counts on), follows the upper bound
        // down: it never lags it by more than one tick's jerk, and never passes its speed limit. From every
        // start speed, for every joint, at random postures; the exponential bound's rate varied too, since
        // the tail it asks for (rate a) is what the square root must leave room for.
        use crate::controller::test_support::panda;
        let model = panda();
        let mut data = RobotData::new(&model);
        let limit = model.qd_max() * 0.95;
        let torque_rate = 500.0;
        let dt = 1e-3;
        let mut rng = StdRng::seed_from_u64(25);
        let (mut runs, mut worst_lag, mut exp_bound_reached) = (0, 0.0f64, 0);
        for _ in 0..8 {
            let q = crate::controller::test_support::random_q(&model, &mut rng);
            model.update(&mut data, &q, &Vec7::zeros());
            for rate in [5.0, 20.0, 80.0] {
                let guard = JointSpeedGuard::new(limit, f64::INFINITY, rate).with_torque_rate(torque_rate);
                for i in 0..7 {
                    let jerk = torque_rate / (0..7).map(|k| data.mass[(k, i)].abs()).fold(0.0, f64::max);
                    for start in [0.0, 0.5, 0.9] {
                        let mut qd = Vec7::zeros();
                        qd[i] = start * limit[i];
                        let mut a = guard.acceleration_bounds(&q, &qd, &data.mass).1[i];
                        for _ in 0..3_000 {
                            qd[i] += a * dt;
                            let hi = guard.acceleration_bounds(&q, &qd, &data.mass).1[i];
                            if (hi - rate * (limit[i] - qd[i])).abs() < 1e-12 * (1.0 + hi.abs()) && hi > 0.0 {
                                exp_bound_reached += 1;
                            }
                            // as near the bound as one tick's jerk allows
                            a = hi.max(a - jerk * dt);
                            worst_lag = worst_lag.max((a - hi) / (jerk * dt));
                            assert!(qd[i] <= limit[i] * (1.0 + 1e-9), "joint {i} rate {rate}: qd {} past {}", qd[i], limit[i]);
                        }
                        runs += 1;
                    }
                }
            }
        }
        println!("{runs} runs, worst lag behind the bound: {worst_lag:.3} ticks of jerk");
        assert!(worst_lag <= 1.0 + 1e-9, "the bound fell faster than the jerk limit can follow: {worst_lag:.3}");
        assert!(exp_bound_reached > 1000, "the runs must ride the exponential bound's tail too: {exp_bound_reached}");
    }

    #[test]
    fn holding_spends_the_rate_budget_on_the_guard_first() {
        use crate::controller::test_support::panda;
        use nscbf_model::RobotData;
        let model = panda();
        let mut data = RobotData::new(&model);
        let limit = model.qd_max() * 0.95;
        let guard = JointSpeedGuard::new(limit, 0.95 * 1.7, 20.0);
        let mut l = panda_limiter();
        let mut rng = StdRng::seed_from_u64(23);
        let (mut held, mut starved) = (0, 0);
        for _ in 0..3000 {
            let (q, qd, m_inv, c_qd, tip) = random_state(&model, &mut data, &limit, 1.0, &mut rng);
            let in_joint_bounds = |tau: &Vec7, tol: f64| {
                let a = m_inv * (tau - data.gravity - c_qd);
                (0..7).all(|i| {
                    let (lo, hi) = ((-20.0 * (limit[i] + qd[i])).min(0.0), (20.0 * (limit[i] - qd[i])).max(0.0));
                    a[i] >= lo - tol * (1.0 + a[i].abs()) && a[i] <= hi + tol * (1.0 + a[i].abs())
                })
            };
            // a last command near what the laws asked a tick ago, and a request far from it (a stiff task)
            let last = data.gravity + data.mass * Vec7::from_fn(|_, _| rng.random_range(-10.0..10.0)) + c_qd;
            l.reset(&last);
            let last = *l.last();
            let request = last + Vec7::from_fn(|_, _| rng.random_range(-40.0..40.0));
            // apply_holding with hold = last is apply, bit for bit
            assert_eq!(l.apply_holding(&request, &last, false), l.apply(&request));
            let frame = guard.frame(&q, &qd, &data.mass, &tip);
            let g_req = guard.apply(&frame, &(request - data.gravity), &data.mass, &m_inv, &c_qd);
            let target = request + g_req.correction;
            let hold = last + guard.apply(&frame, &(last - data.gravity), &data.mass, &m_inv, &c_qd).correction;
            let r = l.apply_holding(&target, &hold, true);
            for i in 0..7 {
                assert!(r.tau[i].abs() <= l.tau_limit[i] * (1.0 + 1e-12));
                assert!((r.tau[i] - last[i]).abs() <= l.max_step * (1.0 + 1e-9), "joint {i} changed by {}", r.tau[i] - last[i]);
            }
            let saturated = |t: &Vec7| (0..7).any(|i| t[i].abs() > l.tau_limit[i]);
            if (hold - last).amax() <= l.max_step && !saturated(&hold) {
                held += 1;
                // both ends inside the guard's bounds, so is the result (up to the projection's rounding)
                assert!(in_joint_bounds(&r.tau, 1e-6), "the held command leaves the joint bounds");
                // the plain limiter applied to the guarded request alone does not keep them in general
                if !in_joint_bounds(&l.apply(&target).tau, 1e-2) {
                    starved += 1;
                }
            }
        }
        assert!(held > 1000 && starved > 100, "{held} held, {starved} where apply alone starved the guard: the sample tests little");
    }

    #[test]
    fn a_drift_the_guard_cannot_see_does_not_creep_past_qd_max() {
        // A joint asked for far more acceleration than its bound, plus a drift the model does not have (an
        // unknown payload, a lagging observer) of up to OVERSPEED_BRAKE / 2: the guard's brake beyond the
        // bound takes it back, so the joint settles within its bound's margin and never reaches qd_max.
        // Without the brake (the bound stopping at 0, as before) the same drift carries it past qd_max.
        use crate::controller::test_support::panda;
        let model = panda();
        let qd_max = *model.qd_max();
        let limit = qd_max * 0.95;
        let guard = JointSpeedGuard::new(limit, f64::INFINITY, 20.0);
        let q = model.q_mid();
        let dt = 1e-3;
        for i in 0..7 {
            for drift in [0.1, 0.25, 0.5 * OVERSPEED_BRAKE] {
                let (mut qd, mut qd_old) = (Vec7::zeros(), Vec7::zeros());
                let mut peak: f64 = 0.0;
                for _ in 0..20_000 {
                    let a = guard.bounds(&q, &qd).1[i];
                    qd[i] += (a + drift) * dt;
                    peak = peak.max(qd[i]);
                    let a_old = (20.0 * (limit[i] - qd_old[i])).max(0.0);
                    qd_old[i] += (a_old + drift) * dt;
                }
                assert!(peak < qd_max[i], "joint {i}, drift {drift}: {peak} reached qd_max {}", qd_max[i]);
                assert!(qd_old[i] > qd_max[i], "joint {i}: without the brake the drift should pass qd_max ({})", qd_old[i]);
            }
        }
    }

    #[test]
    fn speed_guard_bounds_the_model_acceleration_and_leaves_the_rest() {
        use crate::controller::test_support::panda;
        use nscbf_model::RobotData;
        let model = panda();
        let mut data = RobotData::new(&model);
        let limit = model.qd_max() * 0.95;
        let rate = 20.0;
        // Without a tip limit the guard is the joint-wise clamp; so it is with the Panda's 1.7 m/s wherever the
        // tip stays below 0.95 of it, which is checked on the same sample.
        let guard = JointSpeedGuard::new(limit, f64::INFINITY, rate);
        let with_tip = JointSpeedGuard::new(limit, 0.95 * 1.7, rate);
        let mut rng = StdRng::seed_from_u64(21);
        let (mut bound, mut passed) = (0, 0);
        for _ in 0..2000 {
            // speeds up to 1.1 x the guard's limit, so that some joints start beyond it
            let (q, qd, m_inv, c_qd, tip) = random_state(&model, &mut data, &limit, 1.1, &mut rng);
            // torques asking for accelerations of up to 30 rad/s^2, against bounds of ~4 .. 90 rad/s^2
            let tau = data.mass * Vec7::from_fn(|_, _| rng.random_range(-30.0..30.0)) + c_qd;
            let g = guard.apply(&guard.frame(&q, &qd, &data.mass, &tip), &tau, &data.mass, &m_inv, &c_qd);
            let v = tip.linear.velocity.norm();
            let a_tip = |tau: &Vec7| tip.linear.velocity.dot(&(tip.linear.jacobian * (m_inv * (tau - c_qd)) + tip.linear.bias_acceleration)) / v;
            if a_tip(&(tau + g.correction)) <= rate * (0.95 * 1.7 - v) {
                assert_eq!(with_tip.apply(&with_tip.frame(&q, &qd, &data.mass, &tip), &tau, &data.mass, &m_inv, &c_qd), g);
            }
            let a = m_inv * (tau - c_qd);
            let a_new = m_inv * (tau + g.correction - c_qd);
            let mut clamped = 0;
            for i in 0..7 {
                // beyond its bound a joint is braked back at OVERSPEED_BRAKE at most
                let (lo, hi) = ((-rate * (limit[i] + qd[i])).min(OVERSPEED_BRAKE), (rate * (limit[i] - qd[i])).max(-OVERSPEED_BRAKE));
                let scale = 1e-9 * (1.0 + a[i].abs());
                assert!(a_new[i] <= hi + scale && a_new[i] >= lo - scale, "joint {i}: {} not in [{lo}, {hi}]", a_new[i]);
                if a[i] > hi || a[i] < lo {
                    clamped += 1;
                    // a clamped joint gets exactly its bound
                    assert!((a_new[i] - a[i].clamp(lo, hi)).abs() <= scale);
                } else {
                    // every other joint keeps its acceleration
                    assert!((a_new[i] - a[i]).abs() <= scale, "joint {i} moved from {} to {}", a[i], a_new[i]);
                }
            }
            assert_eq!(g.guarded, clamped);
            if clamped == 0 {
                assert_eq!(g.correction, Vec7::zeros());
                passed += 1;
            } else {
                bound += 1;
            }
        }
        assert!(bound > 200 && passed > 200, "{bound} bound, {passed} passed: the sample tests little");
    }

    /// A random box lo <= 0 <= hi (the guard's bounds always contain 0), a point a and a half-space w.x <= b.
    fn random_instance(rng: &mut StdRng) -> (Vec7, Vec7, Vec7, Vec7, f64) {
        let lo = Vec7::from_fn(|_, _| -rng.random_range(0.0..5.0));
        let hi = Vec7::from_fn(|_, _| rng.random_range(0.0..5.0));
        let a = Vec7::from_fn(|_, _| rng.random_range(-8.0..8.0));
        // some w with zero entries (joints that do not move the tip)
        let w = Vec7::from_fn(|_, _| if rng.random_range(0.0..1.0) < 0.2 { 0.0 } else { rng.random_range(-1.0..1.0) });
        let b = rng.random_range(-6.0..6.0);
        (a, lo, hi, w, b)
    }

    /// Dykstra's alternating projections onto the box and each half-space (each a closed-form projection):
    /// an algorithm independent of the breakpoint walk and the multiplier search, converging to the
    /// projection onto their intersection when it is not empty.
    fn dykstra(a: &Vec7, lo: &Vec7, hi: &Vec7, halfspaces: &[(Vec7, f64)], sweeps: usize) -> Vec7 {
        let mut x = *a;
        let mut corrections = vec![Vec7::zeros(); 1 + halfspaces.len()];
        for _ in 0..sweeps {
            for (k, c) in corrections.iter_mut().enumerate() {
                let y = x + *c;
                let p = if k == 0 {
                    y.zip_zip_map(lo, hi, |v, l, h| v.clamp(l, h))
                } else {
                    let (w, b) = &halfspaces[k - 1];
                    y - w * ((w.dot(&y) - b).max(0.0) / w.norm_squared())
                };
                *c = y - p;
                x = p;
            }
        }
        x
    }

    #[test]
    fn box_two_halfspaces_projection_matches_dykstra() {
        // Against Dykstra's algorithm where the three sets meet (a box corner-to-corner, two half-spaces that
        // both cut it); where the second half-space is slack it is the one-half-space projection exactly.
        let mut rng = StdRng::seed_from_u64(9);
        let (mut both, mut slack, mut tried) = (0, 0, 0);
        while both < 300 {
            tried += 1;
            let (a, lo, hi, w1, b1) = random_instance(&mut rng);
            let w2 = Vec7::from_fn(|_, _| if rng.random_range(0.0..1.0) < 0.2 { 0.0 } else { rng.random_range(-1.0..1.0) });
            // both half-spaces contain the box's centre with room, so the intersection has an interior
            let centre = (lo + hi) * 0.5;
            let (b1, b2) = (b1.max(w1.dot(&centre) + 0.5), w2.dot(&centre) + rng.random_range(0.5..3.0));
            let p = project_box_two_halfspaces(&a, &lo, &hi, &(w1, b1), &(w2, b2));
            let x = p.a;
            assert!((0..7).all(|i| x[i] >= lo[i] && x[i] <= hi[i]), "{x} outside the box");
            assert!(
                w1.dot(&x) <= b1 + 1e-9 && w2.dot(&x) <= b2 + 1e-12 * (1.0 + b2.abs()),
                "a half-space violated: {} > {b1} or {} > {b2}",
                w1.dot(&x),
                w2.dot(&x)
            );
            let one = project_box_halfspace(&a, &lo, &hi, &w1, b1);
            if w2.dot(&one.a) <= b2 {
                slack += 1;
                assert_eq!(p, one);
                continue;
            }
            both += 1;
            // the second bound binds, the first where it is tight at the solution
            let first_tight = (w1.dot(&x) - b1).abs() <= 1e-9 * (1.0 + b1.abs());
            assert_eq!(p.halfspace_binds, 1 + u32::from(first_tight), "w1.x - b1 = {}", w1.dot(&x) - b1);
            let reference = dykstra(&a, &lo, &hi, &[(w1, b1), (w2, b2)], 20_000);
            assert!(
                (x - reference).amax() < 1e-6 * (1.0 + a.amax()),
                "{:?} against Dykstra {:?}: distances {} {}, ref w1 {} <= {b1}, w2 {} <= {b2}; x w1 {} w2 {}",
                x.as_slice(),
                reference.as_slice(),
                (x - a).norm(),
                (reference - a).norm(),
                w1.dot(&reference),
                w2.dot(&reference),
                w1.dot(&x),
                w2.dot(&x)
            );
        }
        assert!(slack > 50 && tried < 10 * both, "{slack} slack, {both} binding of {tried}");
    }

    #[test]
    fn box_two_halfspaces_projection_where_the_second_misses_keeps_the_first() {
        // b2 below the least w2.x over the box and the first half-space (found by enumerating that
        // polytope's vertices: the box's vertices inside w1.x <= b1 and the edges' crossings of w1.x = b1):
        // the point returned is in the box, meets the first bound, and reaches that least w2.x.
        let mut rng = StdRng::seed_from_u64(17);
        for _ in 0..200 {
            let (a, lo, hi, w1, b1) = random_instance(&mut rng);
            let w2 = Vec7::from_fn(|_, _| rng.random_range(-1.0..1.0));
            let centre = (lo + hi) * 0.5;
            let b1 = b1.max(w1.dot(&centre) + 0.5);
            let vertex = |bits: u32| Vec7::from_fn(|i, _| if bits >> i & 1 == 1 { hi[i] } else { lo[i] });
            let mut least = f64::INFINITY;
            for bits in 0..128u32 {
                let v = vertex(bits);
                if w1.dot(&v) <= b1 {
                    least = least.min(w2.dot(&v));
                }
                for i in 0..7 {
                    // the edge from v along joint i (lo_i to hi_i) where it crosses w1.x = b1
                    if bits >> i & 1 == 0 && w1[i] != 0.0 {
                        let t = (b1 - w1.dot(&v)) / (w1[i] * (hi[i] - lo[i]));
                        if (0.0..=1.0).contains(&t) {
                            let mut x = v;
                            x[i] += t * (hi[i] - lo[i]);
                            least = least.min(w2.dot(&x));
                        }
                    }
                }
            }
            let b2 = least - 1.0;
            let p = project_box_two_halfspaces(&a, &lo, &hi, &(w1, b1), &(w2, b2));
            let x = p.a;
            assert!((0..7).all(|i| x[i] >= lo[i] && x[i] <= hi[i]), "{x} outside the box");
            assert!(w1.dot(&x) <= b1 + 1e-9, "the first bound lost: {} > {b1}", w1.dot(&x));
            assert!(p.halfspace_binds >= 1);
            assert!((w2.dot(&x) - least).abs() <= 1e-6 * (1.0 + least.abs()), "w2.x = {} against the least {least}", w2.dot(&x));
        }
    }

    #[test]
    fn box_halfspace_projection_is_the_nearest_feasible_point() {
        // The projection x of a onto a convex set C is characterised by (a - x).(y - x) <= 0 for every y in C.
        // Checked against feasible points that do not come from the algorithm: the box's vertices inside the
        // half-space, and random box points inside it; where the half-space misses the box (no such point), x
        // must be the box's minimiser of w.x.
        let mut rng = StdRng::seed_from_u64(5);
        let (mut binds, mut misses, mut free) = (0, 0, 0);
        for _ in 0..3000 {
            let (a, lo, hi, w, b) = random_instance(&mut rng);
            let p = project_box_halfspace(&a, &lo, &hi, &w, b);
            let x = p.a;
            let tol = 1e-9;
            assert!((0..7).all(|i| x[i] >= lo[i] - tol && x[i] <= hi[i] + tol), "{x} outside the box");
            let min_wx: f64 = (0..7).map(|i| (w[i] * lo[i]).min(w[i] * hi[i])).sum();
            if min_wx > b {
                misses += 1;
                assert!(p.halfspace_binds == 1 && (w.dot(&x) - min_wx).abs() <= tol, "not the box's least w.x");
                continue;
            }
            assert!(w.dot(&x) <= b + tol, "w.x = {} > b = {b}", w.dot(&x));
            let clamped = a.zip_zip_map(&lo, &hi, |v, l, h| v.clamp(l, h));
            if w.dot(&clamped) <= b {
                free += 1;
                assert!(p.halfspace_binds == 0 && x == clamped);
            } else {
                binds += 1;
                assert!(p.halfspace_binds == 1 && (w.dot(&x) - b).abs() <= tol, "the bound binds but w.x - b = {}", w.dot(&x) - b);
            }
            let mut feasible = Vec::new();
            for mask in 0..128u32 {
                let v = Vec7::from_fn(|i, _| if mask >> i & 1 == 1 { hi[i] } else { lo[i] });
                if w.dot(&v) <= b {
                    feasible.push(v);
                }
            }
            for _ in 0..300 {
                let y = Vec7::from_fn(|i, _| rng.random_range(lo[i]..=hi[i]));
                if w.dot(&y) <= b {
                    feasible.push(y);
                }
            }
            for y in &feasible {
                assert!((a - x).dot(&(y - x)) <= 1e-8 * (1.0 + (a - x).norm() * (y - x).norm()), "{y} is nearer to {a} than {x}");
            }
        }
        assert!(binds > 500 && misses > 50 && free > 500, "{binds} bind, {misses} miss, {free} free: the sample tests little");
    }

    #[test]
    fn speed_guard_bounds_the_tip_rotation_rate_with_the_linear_one() {
        // Both tip bounds on, at states turning the tip near 2.5 rad/s: d|w|/dt and d|v|/dt by finite
        // differences of the tip twist along the corrected acceleration (independent of the Jdot qd terms
        // the guard uses) within their bounds wherever the guard found a point meeting them, every joint in
        // its box, and both half-spaces binding together in a good share of the states.
        use crate::controller::test_support::panda;
        use nscbf_model::RobotData;
        let model = panda();
        let mut data = RobotData::new(&model);
        let (limit, rate, v_lim, w_lim) = (model.qd_max() * 0.95, 20.0, 0.95 * 1.7, 0.95 * 2.5);
        let guard = JointSpeedGuard::new(limit, v_lim, rate).with_tip_rotation_limit(w_lim);
        let mut rng = StdRng::seed_from_u64(23);
        let mut scratch = RobotData::new(&model);
        let (mut tried, mut rotation_bound, mut both_bound, mut met) = (0, 0, 0, 0);
        for _ in 0..200_000 {
            let (q, qd, m_inv, c_qd, tip) = random_state(&model, &mut data, &limit, 0.9, &mut rng);
            let (v, w) = (tip.linear.velocity.norm(), tip.angular.velocity.norm());
            if !(2.0..3.0).contains(&w) {
                continue;
            }
            tried += 1;
            let tau = data.mass * Vec7::from_fn(|_, _| rng.random_range(-30.0..30.0)) + c_qd;
            let frame = guard.frame(&q, &qd, &data.mass, &tip);
            let g = guard.apply(&frame, &tau, &data.mass, &m_inv, &c_qd);
            let a_new = m_inv * (tau + g.correction - c_qd);
            let scale = |x: f64| 1e-9 * (1.0 + x.abs());
            assert!((0..7).all(|i| a_new[i] >= frame.lo[i] - scale(a_new[i]) && a_new[i] <= frame.hi[i] + scale(a_new[i])));
            // the rotational bound acts (|w| above half its limit), the linear one where |v| is
            let (ww, bw) = frame.angular.unwrap();
            let linear_excess = |a: &Vec7| frame.linear.map_or(f64::NEG_INFINITY, |(wv, bv)| wv.dot(a) - bv);
            let a0 = m_inv * (tau - c_qd);
            rotation_bound += usize::from(ww.dot(&a0) > bw);
            both_bound += usize::from(ww.dot(&a0) > bw && linear_excess(&a0) > 0.0);
            if ww.dot(&a_new) > bw + 1e-9 * (1.0 + bw.abs()) || linear_excess(&a_new) > 1e-9 * (1.0 + bw.abs()) {
                continue; // the half-spaces miss the box: no command meets them
            }
            met += 1;
            let h = 1e-7;
            let mut twist_at = |q: &Vec7, qd: &Vec7| {
                model.update_kinematics(&mut scratch, q);
                let t = scratch.jacobian * qd;
                (t.fixed_rows::<3>(0).norm(), t.fixed_rows::<3>(3).norm())
            };
            let (v1, w1) = twist_at(&(q + qd * h), &(qd + a_new * h));
            let (v0, w0) = twist_at(&(q - qd * h), &(qd - a_new * h));
            let (dv, dw) = ((v1 - v0) / (2.0 * h), (w1 - w0) / (2.0 * h));
            let (bound_v, bound_w) = ((rate * (v_lim - v)).max(0.0), (rate * (w_lim - w)).max(0.0));
            assert!(dw <= bound_w + 1e-4 * (1.0 + dw.abs()), "d|w|/dt = {dw} > {bound_w} at |w| = {w}");
            if frame.linear.is_some() {
                assert!(dv <= bound_v + 1e-4 * (1.0 + dv.abs()), "d|v|/dt = {dv} > {bound_v} at |v| = {v}");
            }
        }
        assert!(
            tried > 1000 && rotation_bound > 300 && both_bound > 30 && met > tried / 2,
            "{tried} tried, {rotation_bound} needed the rotational bound, {both_bound} both, {met} met"
        );
    }

    #[test]
    fn speed_guard_bounds_the_tip_speed_rate() {
        use crate::controller::test_support::panda;
        use nscbf_model::RobotData;
        let model = panda();
        let mut data = RobotData::new(&model);
        let (limit, rate, tip_limit) = (model.qd_max() * 0.95, 20.0, 0.95 * 1.7);
        let guard = JointSpeedGuard::new(limit, tip_limit, rate);
        let mut rng = StdRng::seed_from_u64(22);
        let (mut tip_bound, mut tried) = (0, 0);
        for _ in 0..100_000 {
            let (q, qd, m_inv, c_qd, tip) = random_state(&model, &mut data, &limit, 0.9, &mut rng);
            let v = tip.linear.velocity.norm();
            if !(1.2..2.0).contains(&v) {
                continue; // tip speeds around the limit only
            }
            tried += 1;
            let tau = data.mass * Vec7::from_fn(|_, _| rng.random_range(-30.0..30.0)) + c_qd;
            let g = guard.apply(&guard.frame(&q, &qd, &data.mass, &tip), &tau, &data.mass, &m_inv, &c_qd);
            let a_new = m_inv * (tau + g.correction - c_qd);
            // d|v|/dt by a finite difference of the tip velocity along the corrected acceleration (qd + h a,
            // q + h qd): independent of the Jacobian-rate term the guard uses.
            let h = 1e-7;
            let vel_at = |q: &Vec7, qd: &Vec7, data: &mut RobotData| {
                model.update_kinematics(data, q);
                (data.jacobian.fixed_rows::<3>(0) * qd).norm()
            };
            let mut scratch = RobotData::new(&model);
            let dv = (vel_at(&(q + qd * h), &(qd + a_new * h), &mut scratch) - vel_at(&(q - qd * h), &(qd - a_new * h), &mut scratch)) / (2.0 * h);
            let bound = (rate * (tip_limit - v)).max(0.0);
            let joints_ok = (0..7).all(|i| {
                let (lo, hi) = ((-rate * (limit[i] + qd[i])).min(0.0), (rate * (limit[i] - qd[i])).max(0.0));
                a_new[i] >= lo - 1e-9 * (1.0 + a_new[i].abs()) && a_new[i] <= hi + 1e-9 * (1.0 + a_new[i].abs())
            });
            assert!(joints_ok, "a joint left its bound: {a_new}");
            let a0 = m_inv * (tau - c_qd);
            let dv0 = tip.linear.velocity.dot(&(tip.linear.jacobian * a0 + tip.linear.bias_acceleration)) / v;
            if dv0 > bound + 1e-9 {
                tip_bound += 1;
            }
            let min_wx: f64 = {
                let w = tip.linear.jacobian.transpose() * (tip.linear.velocity / v);
                (0..7)
                    .map(|i| {
                        let (lo, hi) = ((-rate * (limit[i] + qd[i])).min(0.0), (rate * (limit[i] - qd[i])).max(0.0));
                        (w[i] * lo).min(w[i] * hi)
                    })
                    .sum::<f64>()
                    + tip.linear.velocity.dot(&tip.linear.bias_acceleration) / v
            };
            if min_wx <= bound {
                assert!(dv <= bound + 1e-4 * (1.0 + dv.abs()), "d|v|/dt = {dv} > {bound} at |v| = {v}");
            }
        }
        assert!(tried > 1000 && tip_bound > 300, "only {tip_bound} of {tried} states needed the tip's bound");
    }
}
