//! Generalized-momentum observer of the external joint torque (De Luca and Mattone, 2003), the estimate
//! the joint speed guard adds to its acceleration prediction. With p = M qd and M_dot = C + C^T (the
//! model's C is the Christoffel one), the dynamics M qdd + C qd + g = tau + tau_ext give
//! p_dot = tau - g + C^T qd + tau_ext, so
//!
//!   r = K (p - p(0) - integral of (tau - g + C^T qd + r) dt)
//!
//! follows tau_ext through a first-order lag of time constant 1/K, with no differentiation of qd (so
//! encoder noise is not amplified). Without it the guard predicts the accelerations of a torque that a
//! person's push holds back, clamps them, and so makes the arm yield deeper into the push.

use nscbf_model::{Mat7, Vec7};

/// K (1/s): a 20 ms lag, short against a push's rise, long against the 1 kHz tick's noise.
pub const OBSERVER_GAIN: f64 = 50.0;

/// The observer's state: the momentum at the start and the integral of the modelled momentum rate.
#[derive(Debug, Clone, Copy)]
pub struct MomentumObserver {
    gain: f64,
    p0: Vec7,
    integral: Vec7,
}

impl MomentumObserver {
    /// `gain` K (1/s, > 0).
    pub fn new(gain: f64) -> Self {
        Self { gain, p0: Vec7::zeros(), integral: Vec7::zeros() }
    }

    /// Start of an episode at momentum `p0` = M(q0) qd0 (zero at rest).
    pub fn reset(&mut self, p0: &Vec7) {
        self.p0 = *p0;
        self.integral = Vec7::zeros();
    }

    /// The estimate of tau_ext at this tick's state (mass matrix and speed).
    pub fn estimate(&self, mass: &Mat7, qd: &Vec7) -> Vec7 {
        (mass * qd - self.p0 - self.integral) * self.gain
    }

    /// Advances one tick of `dt` with the torque sent this tick without gravity (tau - g), this tick's
    /// C and qd, and the estimate `r` used; call once the tick is accepted.
    pub fn commit(&mut self, tau_minus_gravity: &Vec7, coriolis: &Mat7, qd: &Vec7, r: &Vec7, dt: f64) {
        self.integral += (tau_minus_gravity + coriolis.transpose() * qd + r) * dt;
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::controller::test_support::{panda, random_q};
    use nscbf_model::RobotData;
    use rand::{rngs::StdRng, Rng, SeedableRng};

    #[test]
    fn estimates_a_constant_external_torque_on_the_models_own_dynamics() {
        // Semi-implicit Euler at 1 kHz of M qdd = tau + tau_ext - C qd - g, with a damped motion commanded
        // and a constant tau_ext switched on at 0.2 s: the estimate converges to it (first-order lag 1/K).
        let model = panda();
        let mut data = RobotData::new(&model);
        let mut rng = StdRng::seed_from_u64(5);
        let dt = 1e-3;
        for _ in 0..5 {
            let mut q = random_q(&model, &mut rng);
            let mut qd = Vec7::zeros();
            let ext = Vec7::from_fn(|_, _| rng.random_range(-2.0..2.0));
            let mut obs = MomentumObserver::new(50.0);
            obs.reset(&Vec7::zeros());
            let mut last = Vec7::zeros();
            for k in 0..600 {
                model.update(&mut data, &q, &qd);
                let r = obs.estimate(&data.mass, &qd);
                // a damper and a slow swing of joint 4, gravity compensated
                let tau_motion = -qd * 2.0 + Vec7::from_fn(|i, _| if i == 3 { (k as f64 * 0.01).sin() } else { 0.0 });
                let tau_ext = if k >= 200 { ext } else { Vec7::zeros() };
                obs.commit(&tau_motion, &data.coriolis, &qd, &r, dt);
                let qdd = data.mass.cholesky().unwrap().solve(&(tau_motion + tau_ext - data.coriolis * qd));
                qd += qdd * dt;
                q += qd * dt;
                last = r;
                if k == 199 {
                    assert!(r.amax() < 1e-3, "no external torque yet, estimate {r:?}");
                }
            }
            // 0.4 s = 20 time constants after the switch; the Euler steps leave a small bias
            assert!((last - ext).amax() < 0.02 * (1.0 + ext.amax()), "estimate {last:?} against {ext:?}");
        }
    }
}
