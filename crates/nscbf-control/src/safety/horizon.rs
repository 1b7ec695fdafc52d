//! The fallback's look-ahead (`fallback_horizon`). Where the QP is infeasible the least violation is one
//! tick's answer: it spends the null-space DoF on the worst row now, and can leave a worse state a moment
//! later (docs/soundness.md, episode 962: it dropped k_n to 0.1, stopping the self-motion that was carrying
//! another link away). Here two plans of z are followed over a short horizon: following the least
//! violation, and heading back to nominal at the rate limits. Under each the null-space mode is
//! integrated, the arm's configuration predicted, and every (capsule, obstacle) pair's barrier h evaluated
//! on the arm's own geometry at those configurations, with the obstacle at constant velocity. The least
//! violation is kept unless heading back is predicted to keep the worst h higher.
//!
//! Prediction: q(t) = q + qd t + a t^2 / 2 + Z^T (theta_z(t) - theta_0(t)), with a = M^-1 (u_nom - C qd)
//! the nominal acceleration and theta the null-space coordinate of
//! M_N theta'' = (k_n + dk) sat(x - theta) - (d_n + dd) theta' + f (f the rest of the null-space force,
//! held), integrated under the plan of z and under z = 0: only their difference moves the arm off the
//! nominal extrapolation. h of a pair at a sample is sroot(2 a_br (d - D_s)) plus the rate of d from the
//! previous sample.
//!
//! The plans compared are two ways on from the least violation's z, not candidates inside this tick's box:
//! those differ by one tick's rate-limited step, which moves the arm by nothing the horizon can see.

use nalgebra::Vector3;
use nscbf_model::{RobotData, RobotModel, Vec7};

use super::barrier::{braking_root, BarrierRow};
use super::capsule::{ClosestPoint, WorldSegment};
use super::{CapsuleSpec, Obstacle, ObstacleShape, MAX_CAPSULES};

/// Samples of the horizon at which the geometry is evaluated.
pub const SAMPLES: usize = 5;
/// Integration steps of the null-space mode per sample (1 ms each at the default 0.1 s horizon).
const SUBSTEPS: usize = 20;
/// Heading back to nominal replaces the least violation only where it keeps the predicted worst h higher
/// by this much (m/s): ties go to the least violation.
pub const PREFER_MARGIN: f64 = 1e-3;

/// The null-space mode at this tick.
#[derive(Debug, Clone, Copy)]
pub struct NullMode {
    /// M_N (kg m^2).
    pub m_n: f64,
    /// Nominal k_n (Nm/rad).
    pub k_n: f64,
    /// Nominal d_n (Nms/rad).
    pub d_n: f64,
    /// Z (q_D - q), unsaturated (rad).
    pub x: f64,
    /// The spring's saturation (rad).
    pub x_s: f64,
    /// v_N (rad/s).
    pub v_n: f64,
    /// The nominal null-space acceleration N a (rad/s^2): with the spring and damper's share taken out,
    /// the rest of the null-space force (the task's coupling, Coriolis), held over the horizon.
    pub a_n: f64,
}

/// How z moves over the horizon: from `from` toward `target`, each component at most `rate` per second
/// (the per-tick bounds of this tick, as the QP's box would let it).
#[derive(Debug, Clone, Copy)]
pub struct Plan {
    /// z at the start (last tick's).
    pub from: [f64; 2],
    /// Where z heads.
    pub target: [f64; 2],
    /// Largest change per second of each component (infinite: at once).
    pub rate: [f64; 2],
}

impl Plan {
    fn at(&self, t: f64) -> [f64; 2] {
        let step = |i: usize| {
            // an infinite rate reaches the target at once (inf x 0 would be NaN)
            let r = if self.rate[i].is_finite() { (self.rate[i] * t).max(0.0) } else { f64::INFINITY };
            let change = self.target[i] - self.from[i];
            self.from[i] + if change.is_finite() { change.clamp(-r, r) } else { 0.0 }
        };
        [step(0), step(1)]
    }
}

impl NullMode {
    /// theta(t_k) - theta_0(t_k) at the samples t_k = k T / SAMPLES (k = 1..=SAMPLES): how far the plan of
    /// z moves the null-space coordinate from where z = 0 takes it.
    pub fn offsets(&self, plan: &Plan, horizon: f64) -> [f64; SAMPLES] {
        let h = horizon / (SAMPLES * SUBSTEPS) as f64;
        let spring = |theta: f64| (self.x - theta).clamp(-self.x_s, self.x_s);
        let rest = self.m_n * self.a_n - (self.k_n * spring(0.0) - self.d_n * self.v_n);
        // the damper implicitly (stable at any d h / M_N: the QP's box allows d up to 0.5 M_N / 1 ms per
        // tick, ten times what an explicit step of h = 5 ms could take), the spring explicitly
        let step = |k: f64, d: f64, theta: f64, rate: f64| {
            let rate = (rate + h * (k * spring(theta) + rest) / self.m_n) / (1.0 + h * d / self.m_n);
            (theta + h * rate, rate)
        };
        let (mut th, mut w) = (0.0, self.v_n);
        let (mut th0, mut w0) = (0.0, self.v_n);
        let mut out = [0.0; SAMPLES];
        let mut t = 0.0;
        for o in out.iter_mut() {
            for _ in 0..SUBSTEPS {
                let z = plan.at(t);
                (th, w) = step(self.k_n + z[0], self.d_n + z[1], th, w);
                (th0, w0) = step(self.k_n, self.d_n, th0, w0);
                t += h;
            }
            *o = th - th0;
        }
        out
    }
}

/// What the look-ahead needs of the tick.
pub struct Situation<'a> {
    /// For the forward kinematics at the predicted configurations.
    pub model: &'a RobotModel,
    /// The link capsules, in the rows' numbering.
    pub capsules: &'a [CapsuleSpec],
    /// This tick's barrier rows: which pairs to predict, their D_s (d - gap) and present distance.
    pub rows: &'a [BarrierRow],
    /// The obstacles, moved on at their velocity.
    pub obstacles: &'a [Obstacle],
    /// The present joint positions and velocities.
    pub q: &'a Vec7,
    pub qd: &'a Vec7,
    /// The nominal joint acceleration M^-1 (u_nom - C qd).
    pub accel: &'a Vec7,
    /// Z^T.
    pub z: &'a Vec7,
    /// The null-space mode the plans of z act on.
    pub mode: NullMode,
    /// a_br of (31), for h at the predicted distances.
    pub a_br: f64,
    /// The horizon (s).
    pub horizon: f64,
}

/// Scratch of the look-ahead, sized once.
pub struct Horizon {
    data: RobotData,
    /// Per row: the distance at the previous sample.
    previous: Vec<f64>,
}

impl Horizon {
    /// Workspace for `model` and up to `max_rows` (capsule, obstacle) pairs: allocated here, once.
    pub fn new(model: &RobotModel, max_rows: usize) -> Self {
        Self { data: RobotData::new(model), previous: Vec::with_capacity(max_rows) }
    }

    /// The predicted worst h over the horizon (m/s) with `z` held: min over the samples and the pairs.
    pub fn worst_h(&mut self, s: &Situation<'_>, plan: &Plan) -> f64 {
        let offsets = s.mode.offsets(plan, s.horizon);
        self.previous.clear();
        self.previous.extend(s.rows.iter().map(|r| r.d));
        let dt = s.horizon / SAMPLES as f64;
        let mut worst = f64::INFINITY;
        let mut segments = [WorldSegment::default(); MAX_CAPSULES];
        for (k, offset) in offsets.iter().enumerate() {
            let t = dt * (k + 1) as f64;
            let q = s.q + s.qd * t + s.accel * (0.5 * t * t) + s.z * *offset;
            s.model.update_kinematics(&mut self.data, &q);
            for (seg, cap) in segments.iter_mut().zip(s.capsules) {
                *seg = WorldSegment::compute(&self.data, cap.frame, &cap.a, &cap.b, &Vector3::zeros());
            }
            for (r, prev) in s.rows.iter().zip(self.previous.iter_mut()) {
                let (Some(seg), Some(ob)) = (segments.get(r.capsule), s.obstacles.get(r.obstacle)) else { continue };
                let d = ClosestPoint::to_obstacle(seg, &moved(ob, t), None).d;
                // (31) at the predicted distance, D_s = d - gap from the row
                let h = braking_root(s.a_br, d - (r.d - r.gap)) + (d - *prev) / dt;
                *prev = d;
                if h.is_finite() {
                    worst = worst.min(h);
                }
            }
        }
        worst
    }

    /// Whether heading back to nominal (z toward 0 at the rate limits) is predicted to keep the worst h
    /// higher, by [`PREFER_MARGIN`], than following the least violation (its z held, or its change this
    /// tick continued at the same pace, within the static box `lo`, `hi`). `prev` is last tick's z, `rate`
    /// the rate limits of z (per second).
    #[allow(clippy::too_many_arguments)]
    pub fn nominal_is_safer(&mut self, s: &Situation<'_>, prev: [f64; 2], least: [f64; 2], rate: [f64; 2], dt: f64, lo: [f64; 2], hi: [f64; 2]) -> bool {
        let ticks = s.horizon / dt;
        let trend = [0, 1].map(|i| (prev[i] + (least[i] - prev[i]) * ticks).clamp(lo[i], hi[i].max(lo[i])));
        let follow = [
            Plan { from: prev, target: least, rate: [f64::INFINITY; 2] },
            Plan { from: prev, target: trend, rate },
        ];
        let back = self.worst_h(s, &Plan { from: prev, target: [0.0; 2], rate });
        let kept = follow.iter().map(|p| self.worst_h(s, p)).fold(f64::NEG_INFINITY, f64::max);
        back.is_finite() && back > kept + PREFER_MARGIN
    }
}

/// The obstacle `t` seconds on at constant velocity.
fn moved(ob: &Obstacle, t: f64) -> Obstacle {
    let mut o = *ob;
    o.position += ob.velocity * t;
    if let ObstacleShape::Capsule { end, end_velocity } = &mut o.shape {
        *end += *end_velocity * t;
    }
    o
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mode(x: f64, v_n: f64) -> NullMode {
        NullMode { m_n: 0.06, k_n: 10.0, d_n: 3.5, x, x_s: f64::INFINITY, v_n, a_n: 0.0 }
    }

    /// theta(t) of M theta'' + d theta' + k theta = k x + rest, theta(0) = 0, theta'(0) = v: closed form.
    fn damped(m: f64, k: f64, d: f64, x: f64, rest: f64, v: f64, t: f64) -> f64 {
        let eq = x + rest / k; // equilibrium
        let (a, b) = (-d / (2.0 * m), (k / m - (d / (2.0 * m)).powi(2)));
        let c0 = -eq; // theta(0) - eq
        if b > 0.0 {
            // underdamped: theta - eq = e^{a t} (c0 cos w t + c1 sin w t), a c0 + w c1 = v
            let w = b.sqrt();
            let c1 = (v - a * c0) / w;
            eq + (a * t).exp() * (c0 * (w * t).cos() + c1 * (w * t).sin())
        } else {
            // overdamped: theta - eq = p e^{r1 t} + (c0 - p) e^{r2 t}, r1 p + r2 (c0 - p) = v
            let r = (-b).sqrt();
            let (r1, r2) = (a + r, a - r);
            let p = (v - r2 * c0) / (r1 - r2);
            eq + p * (r1 * t).exp() + (c0 - p) * (r2 * t).exp()
        }
    }

    #[test]
    fn offsets_follow_the_damped_null_space_mode() {
        let mut worst: f64 = 0.0;
        for (x, v, dk, dd) in [(0.1, 0.3, -5.0, 2.0), (-0.05, -0.2, 8.0, -2.0), (0.02, 0.0, -9.0, 20.0)] {
            let m = mode(x, v);
            let plan = Plan { from: [dk, dd], target: [dk, dd], rate: [f64::INFINITY; 2] };
            let horizon = 0.1;
            let got = m.offsets(&plan, horizon);
            // rest = M_N a_n - (k x - d v) with a_n = 0
            let rest = -(m.k_n * x - m.d_n * v);
            for (k, g) in got.iter().enumerate() {
                let t = horizon * (k + 1) as f64 / SAMPLES as f64;
                let want = damped(m.m_n, m.k_n + dk, m.d_n + dd, x, rest, v, t) - damped(m.m_n, m.k_n, m.d_n, x, rest, v, t);
                let scale = damped(m.m_n, m.k_n + dk, m.d_n + dd, x, rest, v, t).abs().max(1e-3);
                assert!((g - want).abs() <= 0.03 * scale, "t {t}: Euler {g}, closed form {want}");
                worst = worst.max((g - want).abs() / scale);
            }
            // no variation: no offset at all
            let zero = Plan { from: [0.0; 2], target: [0.0; 2], rate: [1.0; 2] };
            assert_eq!(m.offsets(&zero, horizon), [0.0; SAMPLES]);
        }
        println!("worst relative error of the integration: {worst:.4}");
    }

    #[test]
    fn a_plan_moves_at_its_rate_and_stops_at_its_target() {
        let p = Plan { from: [1.0, -1.0], target: [0.0, 3.0], rate: [2.0, 10.0] };
        assert_eq!(p.at(0.0), [1.0, -1.0]);
        assert_eq!(p.at(0.25), [0.5, 1.5]);
        assert_eq!(p.at(1.0), [0.0, 3.0]);
        let jump = Plan { from: [1.0, -1.0], target: [0.0, 3.0], rate: [f64::INFINITY; 2] };
        assert_eq!(jump.at(0.0), [0.0, 3.0]);
    }
}
