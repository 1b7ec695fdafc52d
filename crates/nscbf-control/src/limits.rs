//! Torque saturation and torque-rate limiting of the commanded torque (gravity included), the way
//! libfranka's `limitRate` treats a torque command: each joint's change from the last commanded torque is
//! clamped to +-rate * dt. The torque is first saturated to +-tau_max * scale, then rate-limited; since the
//! last command is itself within the saturation box, the result satisfies both limits.
//!
//! After `reset` the first command is limited against the gravity torque at the initial state (the
//! controller passes G(q0)): the episode starts as if the robot had been holding itself in gravity
//! compensation, as it does on the real arm before a torque controller takes over.

use nscbf_model::Vec7;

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
        let (mut saturated, mut rate_limited) = (0, 0);
        for i in 0..out.len() {
            let l = self.tau_limit[i];
            if out[i].abs() > l {
                out[i] = out[i].clamp(-l, l);
                saturated += 1;
            }
            let delta = out[i] - self.last[i];
            if delta.abs() > self.max_step {
                out[i] = self.last[i] + delta.clamp(-self.max_step, self.max_step);
                rate_limited += 1;
            }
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
}
