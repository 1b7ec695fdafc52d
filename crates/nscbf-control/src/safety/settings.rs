//! `[controller.safety]`: every parameter of the safety layer, defaulted, validated in one place.

// `!(x > 0.0)` on purpose: a NaN must fail the check.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use serde::{Deserialize, Serialize};

use super::alpha::PANDA_K_C;
use super::qp::QpSolverSettings;
use crate::error::SettingsError;

/// Which obstacle velocity enters d/dt d_i.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ObstacleMotion {
    /// d_dot = n^T (J qd - v_o): the relative velocity of Fig. 1 (default).
    #[default]
    Relative,
    /// d_dot = n^T J qd: the paper's (31)/(33) as printed, for reproduction.
    Still,
}

/// What to do when the QP (45) has no accepted solution.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InfeasiblePolicy {
    /// The least worst barrier violation (default): a slack s on the barrier rows, tank, box and speed
    /// rows hard, min s first, then the usual objective at that s (docs/safety.md "Infeasibility"); if no
    /// such z is found, last tick's z is held.
    #[default]
    LeastViolation,
    /// The paper's safety shutdown: z = [-k_n, max(dd_prev, 0)], the null-space spring off, the damping
    /// kept at the larger of the nominal and the last applied one. For reproduction: it brakes every
    /// null-space motion, also one that carries a link away from the head.
    Shutdown,
}

/// Which spring potential the tank's stiffness power P_K = k_dot dV/dk uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TankPotential {
    /// V = k phi(Z dq), phi the potential of the saturated spring that (15) actually applies along Z
    /// (default): x^2/2 for |x| <= x_s, x_s |x| - x_s^2/2 beyond.
    #[default]
    Spring,
    /// V = k/2 |dq|^2 as in the paper's (18), (40), (42): it also charges the components of dq the
    /// null-space spring never acts on, so restoring k after a far self-motion costs several times more.
    Paper,
}

/// The energy tank of (38)-(43) (`[controller.safety.tank]`). Energy above `max` is not stored, except
/// what restoring the stiffness the QP lowered would cost at the current |dq| (1/2 |dq|^2 max(-dk_n, 0)):
/// that energy came out of the spring and is kept for giving it back (docs/safety.md "Recovery").
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct TankSettings {
    /// T at reset (J), in [delta, max].
    pub initial: f64,
    /// delta, the least energy the tank may hold (J), > 0.
    pub delta: f64,
    /// Cap (J): energy dissipated beyond it is not stored.
    pub max: f64,
    /// `"spring"` (default) or `"paper"`.
    pub potential: TankPotential,
}

impl Default for TankSettings {
    fn default() -> Self {
        // Sized for recovery: restoring k_n = 10 from eps_k costs phi(Z dq) 9.9 <= x_s |Z dq| 9.9 with the
        // spring's saturation x_s and |Z dq| <= 3 rad in the workspace: about 5 J at x_s = 0.175 rad
        // (nullspace_velocity_limit 0.5 rad/s), 2 J at the default 0.07 rad (0.2 rad/s). The tank starts
        // with 5 J and may hold 10 (docs/safety.md "Energy tank").
        Self { initial: 5.0, delta: 0.01, max: 10.0, potential: TankPotential::Spring }
    }
}

/// All settings of the safety layer (`[controller.safety]`).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetySettings {
    /// a_br of (31): the braking acceleration (m/s^2), > 0.
    pub a_br: f64,
    /// gamma of dh/dt >= -gamma sign(h)|h|^omega (1/s for omega = 1), > 0. Default 2: see docs/safety.md.
    pub gamma: f64,
    /// omega of the class-K term, > 0 (fractional allowed).
    pub omega: f64,
    /// Extra distance added to D_s,i = r_r,i + r_o (m), >= 0.
    pub margin: f64,
    /// `"relative"` (default) or `"still"` (the paper's J qd only).
    pub obstacle_motion: ObstacleMotion,
    /// Bound on the obstacle's acceleration (m/s^2), >= 0; 0 assumes constant velocity. Tightens b_BF,i by
    /// d_i times the bound.
    pub obstacle_accel_bound: f64,
    /// Include the closest point's sliding along the segment in d''(docs/safety.md); false = the paper.
    pub sliding_correction: bool,
    /// Floor of sqrt|2 a_br (d_i - D_s,i)| in the a_br d_dot / sqrt term (m/s), > 0.
    pub sqrt_floor: f64,
    /// Rows with h_i above this are relaxed to `0 <= 1` (m/s); infinity keeps all rows.
    #[serde(with = "crate::settings::infinity_as_null")]
    pub activation_h: f64,
    /// Rows with d_i above this are relaxed (m); infinity keeps all rows.
    #[serde(with = "crate::settings::infinity_as_null")]
    pub activation_distance: f64,
    /// alpha as this fraction of the bound (19), in (0, 1).
    pub alpha_fraction: f64,
    /// k_C of (19)-(20), >= 0; default the Panda estimate [`PANDA_K_C`].
    pub k_c: f64,
    /// The energy tank.
    pub tank: TankSettings,
    /// Positivity margin: k_n + dk_n >= eps_k (Nm/rad), > 0.
    pub eps_k: f64,
    /// Positivity margin: d_n + dd_n >= eps_d (Nms/rad), > 0.
    pub eps_d: f64,
    /// Upper bound on k_n + dk_n (Nm/rad), > eps_k; also keeps the QP bounded.
    pub k_max: f64,
    /// Upper bound on d_n + dd_n (Nms/rad), > eps_d; also keeps the QP bounded.
    pub d_max: f64,
    /// Discrete-time stability of the null-space damper: (d_n + dd_n) dt / M_N <= this, per tick, > 0.
    /// The damper acts on v_N through M_N v_N' = -d v_N, explicit at 1 kHz with one tick of delay; above
    /// ~1 it rings and grows (seen at M_N = 0.02 kg m^2 with d = 190). Bounds the QP and the fallback.
    pub damping_step_limit: f64,
    /// Share of the per-tick torque budget (torque rate limit x dt) that the change of z from one tick to
    /// the next may use, > 0: |N^T_i Z dq| |dk_n - dk_n,prev| and |N^T_i v_N| |dd_n - dd_n,prev| each stay
    /// within it, in the QP and in the fallback, so the rate-limited actuators can follow the variation.
    /// Large values switch it off (the paper's instantaneous variation and shutdown).
    pub z_rate_share: f64,
    /// Largest change of k_n + dk_n per second (Nm/rad/s), > 0: bounds k_applied's per-tick change where
    /// the torque-based bound of `z_rate_share` does not (Z dq -> 0 gives the QP's dk no torque lever).
    pub k_rate_limit: f64,
    /// Largest change of d_n + dd_n per second (Nms/rad/s), > 0 (likewise for v_N -> 0).
    pub d_rate_limit: f64,
    /// Joint speed rows in z: the QP may not drive |qd_i| above this fraction of the Panda's qd_max,i
    /// (the rest is the braking margin for what z cannot act on), in (0, 1].
    pub speed_limit_fraction: f64,
    /// The null-space speed |v_N| the QP's variation may drive (rad/s), > 0: two more speed rows. A fast
    /// self-motion perturbs the task through the Coriolis cross terms (tens of mm at 1.5 rad/s).
    pub nullspace_speed_limit: f64,
    /// Rate of the joint speed rows (1/s), > 0: d|qd_i|/dt <= speed_gamma (limit - |qd_i|), so the limit
    /// is approached exponentially, never crossed by the QP's variation.
    pub speed_gamma: f64,
    /// beta of W_z = diag(1, beta) (28): cost 1/2 (dk^2 + beta^2 dd^2), > 0.
    pub beta: f64,
    /// `"least_violation"` (default) or `"shutdown"` (the paper's).
    pub infeasible: InfeasiblePolicy,
    /// Weight w of the slack cost w s^2 in the first stage of `least_violation` (s in m/s^2 of dh/dt), > 0;
    /// large, so that the first stage minimises s before |z|. Lower values weigh the violation against the
    /// change of k and d (at 100 a violation of 0.1 m/s^2 costs what a change of 1.4 Nm/rad does): fewer
    /// assembly_cell episodes end worse than no_qp, but stress_forearm loses its h_min >= 0 (docs/soundness.md).
    pub slack_weight: f64,
    /// The share of the worst barrier violation that the null-space DoF must be able to remove this tick
    /// for `least_violation` to spend it in full, in [0, 1]. With s_0 the worst violation at the nominal z
    /// (z = 0 inside this tick's box) and s* the least, the share is r = (s_0 - s*) / s_0; the second stage
    /// then accepts a violation up to s* + (s_0 - s*) max(0, 1 - r / fallback_min_gain) and takes the z
    /// nearest nominal among those. Where one DoF buys little (a shoulder row, a deep lean-in), k and d so
    /// stay near nominal instead of being driven to their bounds for a sliver of dh/dt, which one tick at a
    /// time can leave a worse state later; where it buys much, the fallback is the plain least violation.
    /// 0 (the default): always the plain least violation. 0.2 halves the assembly_cell episodes where ns_qp
    /// ends worse than no_qp but lowers ns_qp's h_min in a third of the others (docs/soundness.md).
    pub fallback_min_gain: f64,
    /// Look-ahead of `least_violation` (s), in [0, 1]: on each fallback tick, following the least
    /// violation and heading back to nominal (z toward 0 at the rate limits) are each predicted over this
    /// horizon on the arm's own geometry, and the tick's z is the nominal one where heading back keeps the
    /// worst predicted h higher (`safety/horizon.rs`, docs/safety.md "Infeasibility"). 0: the one-tick
    /// least violation. Default [`FALLBACK_HORIZON`].
    pub fallback_horizon: f64,
    /// Clarabel's limits and tolerances.
    pub solver: QpSolverSettings,
}

impl Default for SafetySettings {
    fn default() -> Self {
        Self {
            a_br: 1.0,
            gamma: 2.0,
            omega: 1.0,
            margin: 0.0,
            obstacle_motion: ObstacleMotion::Relative,
            obstacle_accel_bound: 0.0,
            sliding_correction: true,
            sqrt_floor: 1e-2,
            activation_h: f64::INFINITY,
            activation_distance: f64::INFINITY,
            alpha_fraction: 0.5,
            k_c: PANDA_K_C,
            tank: TankSettings::default(),
            eps_k: 0.1,
            eps_d: 0.1,
            k_max: 1000.0,
            d_max: 200.0,
            damping_step_limit: 0.5,
            z_rate_share: 0.5,
            k_rate_limit: 200.0,
            d_rate_limit: 2000.0,
            speed_limit_fraction: 0.9,
            speed_gamma: 20.0,
            nullspace_speed_limit: 1.0,
            beta: 1.0,
            infeasible: InfeasiblePolicy::LeastViolation,
            slack_weight: 1e4,
            fallback_min_gain: FALLBACK_MIN_GAIN,
            fallback_horizon: FALLBACK_HORIZON,
            solver: QpSolverSettings::default(),
        }
    }
}

/// The default `fallback_min_gain`: the plain least violation (docs/soundness.md, "Tried").
pub const FALLBACK_MIN_GAIN: f64 = 0.0;

/// The default `fallback_horizon` (s): long enough for a change of k and d at their rate limits to move
/// the arm (0.1 s at 200 Nm/rad/s is 20 Nm/rad), short enough for the constant-velocity obstacle and the
/// held nominal acceleration to hold; a longer one was worse on the assembly_cell family
/// (docs/soundness.md).
pub const FALLBACK_HORIZON: f64 = 0.1;

fn positive(key: &str, v: f64) -> Result<(), SettingsError> {
    if v > 0.0 && v.is_finite() {
        Ok(())
    } else {
        Err(SettingsError::new(key, format!("must be finite and > 0, got {v}")))
    }
}

fn non_negative(key: &str, v: f64) -> Result<(), SettingsError> {
    if v >= 0.0 && v.is_finite() {
        Ok(())
    } else {
        Err(SettingsError::new(key, format!("must be finite and >= 0, got {v}")))
    }
}

impl SafetySettings {
    /// Checks every range; the error's key is relative to `[controller.safety]` (e.g. `tank.initial`).
    pub fn validate(&self) -> Result<(), SettingsError> {
        positive("a_br", self.a_br)?;
        positive("gamma", self.gamma)?;
        positive("omega", self.omega)?;
        non_negative("margin", self.margin)?;
        non_negative("obstacle_accel_bound", self.obstacle_accel_bound)?;
        positive("sqrt_floor", self.sqrt_floor)?;
        if self.activation_h.is_nan() {
            return Err(SettingsError::new("activation_h", "must be a number (infinity keeps all rows)"));
        }
        if !(self.activation_distance > 0.0) {
            return Err(SettingsError::new("activation_distance", format!("must be > 0, got {}", self.activation_distance)));
        }
        if !(self.alpha_fraction > 0.0 && self.alpha_fraction < 1.0) {
            return Err(SettingsError::new("alpha_fraction", format!("must be in (0, 1), got {}", self.alpha_fraction)));
        }
        non_negative("k_c", self.k_c)?;
        positive("tank.delta", self.tank.delta)?;
        positive("tank.max", self.tank.max)?;
        if !(self.tank.max >= self.tank.delta) {
            return Err(SettingsError::new("tank.max", format!("must be >= tank.delta = {}, got {}", self.tank.delta, self.tank.max)));
        }
        if !(self.tank.initial >= self.tank.delta && self.tank.initial <= self.tank.max) {
            return Err(SettingsError::new(
                "tank.initial",
                format!("must be in [tank.delta, tank.max] = [{}, {}], got {}", self.tank.delta, self.tank.max, self.tank.initial),
            ));
        }
        positive("eps_k", self.eps_k)?;
        positive("eps_d", self.eps_d)?;
        positive("k_max", self.k_max)?;
        positive("d_max", self.d_max)?;
        if !(self.k_max > self.eps_k) {
            return Err(SettingsError::new("k_max", format!("must be > eps_k = {}, got {}", self.eps_k, self.k_max)));
        }
        if !(self.d_max > self.eps_d) {
            return Err(SettingsError::new("d_max", format!("must be > eps_d = {}, got {}", self.eps_d, self.d_max)));
        }
        positive("damping_step_limit", self.damping_step_limit)?;
        positive("z_rate_share", self.z_rate_share)?;
        positive("k_rate_limit", self.k_rate_limit)?;
        positive("d_rate_limit", self.d_rate_limit)?;
        if !(self.speed_limit_fraction > 0.0 && self.speed_limit_fraction <= 1.0) {
            return Err(SettingsError::new("speed_limit_fraction", format!("must be in (0, 1], got {}", self.speed_limit_fraction)));
        }
        positive("speed_gamma", self.speed_gamma)?;
        positive("nullspace_speed_limit", self.nullspace_speed_limit)?;
        positive("beta", self.beta)?;
        positive("slack_weight", self.slack_weight)?;
        if !(0.0..=1.0).contains(&self.fallback_min_gain) {
            return Err(SettingsError::new("fallback_min_gain", format!("must be in [0, 1], got {}", self.fallback_min_gain)));
        }
        if !(0.0..=1.0).contains(&self.fallback_horizon) {
            return Err(SettingsError::new("fallback_horizon", format!("must be in [0, 1] s, got {}", self.fallback_horizon)));
        }
        self.solver.validate()
    }
}
