//! The energy tank (38)-(43) over one control period, and its row in z.
//!
//! T_f = T_s + dt P_D - P_K dt with P_D = (d_n + dd_n)/2 w^2, w = v_N - alpha Z dq (scalar for r = 1),
//! P_K dt = dV/dk (dk_n(t_f) - dk_n(t_s)), dV/dk = 1/2 |dq|^2 as in (40) (`tank.potential = "paper"`) or the
//! saturated spring's own potential phi(Z dq) (default, docs/safety.md "Energy tank"). Lowering dk_n or raising dd_n never empties the tank,
//! which is what `repair` and the shutdown fallback rely on.

// `!(x > 0.0)` on purpose: a NaN must fail the check.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use super::qp::QpRow;

/// The tank's terms at one tick (everything but z).
#[derive(Debug, Clone, Copy)]
pub struct TankTick {
    /// T(t_s) (J).
    pub energy: f64,
    /// dk_n(t_s), the stiffness variation applied at the previous tick.
    pub dk_prev: f64,
    /// The spring energy a unit change of k moves, dV/dk (J per Nm/rad): 1/2 |dq|^2 in the paper's (42),
    /// phi(Z dq) for the saturated spring (`tank.potential`).
    pub energy_per_k: f64,
    /// dt/2 w^2.
    pub half_dt_w2: f64,
    /// Nominal d_n.
    pub d_n: f64,
    /// delta, the minimum energy (J).
    pub delta: f64,
}

impl TankTick {
    /// The terms for energy `energy`, previous dk `dk_prev`, dV/dk `energy_per_k`, w, dt.
    pub fn new(energy: f64, dk_prev: f64, energy_per_k: f64, w: f64, dt: f64, d_n: f64, delta: f64) -> Self {
        Self { energy, dk_prev, energy_per_k, half_dt_w2: 0.5 * dt * w * w, d_n, delta }
    }

    /// (41)-(43): A_T z <= b_T, i.e. T_f >= delta.
    pub fn row(&self) -> QpRow {
        QpRow {
            a: [self.energy_per_k, -self.half_dt_w2],
            b: self.d_n * self.half_dt_w2 + self.energy_per_k * self.dk_prev + self.energy - self.delta,
            slack: 0.0,
        }
    }

    /// T_f for the applied z (before the cap).
    pub fn energy_after(&self, z: [f64; 2]) -> f64 {
        self.energy + (self.d_n + z[1]) * self.half_dt_w2 - self.energy_per_k * (z[0] - self.dk_prev)
    }

    /// Lowers dk_n just enough that T_f >= delta holds exactly in floating point (the QP's answer is
    /// feasible only to its tolerance). Returns z unchanged when it already holds. Needs d_n + dd_n >= 0.
    pub fn repair(&self, z: [f64; 2]) -> [f64; 2] {
        if self.energy_after(z) >= self.delta || !(self.energy_per_k > 0.0) {
            return z;
        }
        let room = self.energy - self.delta + (self.d_n + z[1]) * self.half_dt_w2;
        let mut dk = (self.dk_prev + room / self.energy_per_k).min(z[0]);
        // Step down ulp by ulp-scaled amounts until the inequality holds as computed.
        let mut step = f64::EPSILON * dk.abs().max(1.0);
        for _ in 0..64 {
            if self.energy_after([dk, z[1]]) >= self.delta {
                return [dk, z[1]];
            }
            dk -= step;
            step *= 2.0;
        }
        // Unreachable for finite data (dk_prev alone keeps T_f >= T_s >= delta); stay safe anyway.
        [self.dk_prev.min(z[0]), z[1]]
    }
}
