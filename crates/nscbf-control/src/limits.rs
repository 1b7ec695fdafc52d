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

use nscbf_model::{Mat7, Vec7};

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

    /// Record `tau` as the torque sent this tick.
    pub fn commit(&mut self, tau: &Vec7) {
        self.last = *tau;
    }

    /// The last commanded torque.
    pub fn last(&self) -> &Vec7 {
        &self.last
    }
}

/// Joint speed guard: a barrier on each joint's speed, enforced on the commanded acceleration. With the
/// model's acceleration a = M^-1 (tau - C qd) (tau without gravity, which the command cancels), each joint
/// keeps min(-rate (limit_i + qd_i), 0) <= a_i <= max(rate (limit_i - qd_i), 0), so that no command drives
/// |qd_i| toward limit_i faster than exponentially. The bounds stop at 0: a joint that is beyond the limit
/// got there by an external force (in the simulation, a person's push), and the guard then only keeps the
/// command from accelerating it further; braking it would make the arm resist the push, which raised the
/// contact's severity in campaigns. The torque is corrected by M (clamp(a) - a): the clamped joints get
/// exactly their bound, every other joint keeps its acceleration, and a torque whose accelerations are
/// inside the bounds passes unchanged.
#[derive(Debug, Clone, Copy)]
pub struct JointSpeedGuard {
    limit: Vec7,
    rate: f64,
}

/// What one application of the guard did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Guarded {
    /// The torque correction M (clamp(a) - a) to add (zero when nothing binds).
    pub correction: Vec7,
    /// Joints whose acceleration was clamped.
    pub guarded: u32,
}

impl JointSpeedGuard {
    /// `limit`: per-joint speed limit (rad/s, > 0); `rate`: how fast a speed may close its gap to it (1/s).
    pub fn new(limit: Vec7, rate: f64) -> Self {
        Self { limit, rate }
    }

    /// The correction of `tau` (gravity excluded, the estimated external torque included) at speed `qd`,
    /// with the mass matrix, its inverse and the Coriolis and centrifugal torque C qd at that state.
    pub fn apply(&self, tau: &Vec7, qd: &Vec7, mass: &Mat7, mass_inv: &Mat7, coriolis_qd: &Vec7) -> Guarded {
        let a = mass_inv * (tau - coriolis_qd);
        let mut delta = Vec7::zeros();
        let mut guarded = 0;
        for i in 0..7 {
            let hi = (self.rate * (self.limit[i] - qd[i])).max(0.0);
            let lo = (-self.rate * (self.limit[i] + qd[i])).min(0.0);
            let clamped = a[i].clamp(lo, hi);
            if clamped != a[i] {
                delta[i] = clamped - a[i];
                guarded += 1;
            }
        }
        let correction = if guarded > 0 { mass * delta } else { Vec7::zeros() };
        Guarded { correction, guarded }
    }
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

    #[test]
    fn speed_guard_bounds_the_model_acceleration_and_leaves_the_rest() {
        use crate::controller::test_support::{panda, random_q};
        use nscbf_model::RobotData;
        let model = panda();
        let mut data = RobotData::new(&model);
        let limit = model.qd_max() * 0.95;
        let rate = 20.0;
        let guard = JointSpeedGuard::new(limit, rate);
        let mut rng = StdRng::seed_from_u64(21);
        let (mut bound, mut passed) = (0, 0);
        for _ in 0..2000 {
            let q = random_q(&model, &mut rng);
            // speeds up to 1.1 x the guard's limit, so that some joints start beyond it
            let qd = Vec7::from_fn(|i, _| rng.random_range(-1.1..1.1) * limit[i]);
            model.update(&mut data, &q, &qd);
            let m_inv = data.mass.cholesky().unwrap().inverse();
            let c_qd = data.coriolis * qd;
            // torques asking for accelerations of up to 30 rad/s^2, against bounds of ~4 .. 90 rad/s^2
            let tau = data.mass * Vec7::from_fn(|_, _| rng.random_range(-30.0..30.0)) + c_qd;
            let g = guard.apply(&tau, &qd, &data.mass, &m_inv, &c_qd);
            let a = m_inv * (tau - c_qd);
            let a_new = m_inv * (tau + g.correction - c_qd);
            let mut clamped = 0;
            for i in 0..7 {
                let (lo, hi) = ((-rate * (limit[i] + qd[i])).min(0.0), (rate * (limit[i] - qd[i])).max(0.0));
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
}
