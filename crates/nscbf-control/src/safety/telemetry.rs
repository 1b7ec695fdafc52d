//! `SafetyTelemetry`: the /safety channel, one JSON message per tick, and its JSON Schema.

use serde::ser::{Serialize, SerializeSeq, Serializer};

use super::qp::QpStatus;

/// What replaced the QP's answer on a tick where it had none (docs/safety.md "Infeasibility").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Fallback {
    /// The QP's own answer was applied.
    #[default]
    None,
    /// The least worst barrier violation (slack QP, then the objective at that slack).
    LeastViolation,
    /// z toward 0 as far as this tick's box allows: the least violation's look-ahead predicted heading back
    /// to nominal safer (`fallback_horizon`), or its first stage found no z meeting the hard rows
    /// (docs/safety.md "Infeasibility").
    Nominal,
    /// The paper's shutdown of the null-space spring (policy `shutdown`, or the last resort when the
    /// tank could not be kept otherwise).
    Shutdown,
}

impl Fallback {
    /// The name as recorded (snake_case, as serialized).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::LeastViolation => "least_violation",
            Self::Nominal => "nominal",
            Self::Shutdown => "shutdown",
        }
    }
}

/// Most capsules a model may carry (the Panda has 8: link1..link7 and the hand).
pub const MAX_CAPSULES: usize = 8;

/// A fixed-size per-capsule array that serializes as a list of its first `len` entries (no allocation
/// in the tick; the unused tail is never written).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PerCapsule<T: Copy> {
    /// Number of valid entries (the model's capsule count).
    pub len: usize,
    /// Values; entries at `len..` are unused.
    pub values: [T; MAX_CAPSULES],
}

impl<T: Copy + Default> Default for PerCapsule<T> {
    fn default() -> Self {
        Self { len: 0, values: [T::default(); MAX_CAPSULES] }
    }
}

impl<T: Copy + Serialize> Serialize for PerCapsule<T> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let n = self.len.min(MAX_CAPSULES);
        let mut seq = s.serialize_seq(Some(n))?;
        for v in &self.values[..n] {
            seq.serialize_element(v)?;
        }
        seq.end()
    }
}

/// The safety layer's signals at the last tick. Per-capsule arrays hold, for each capsule, the pair with
/// the smallest h over the obstacle points; with no obstacle point they hold `null` (non-finite values are
/// written as null by serde_json) and index -1.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct SafetyTelemetry {
    /// Simulation time of the tick (s).
    pub t: f64,
    /// Number of capsules (length of the per-capsule arrays).
    pub n_capsules: usize,
    /// Obstacle points used this tick.
    pub n_obstacles: usize,
    /// Obstacle points ignored this tick (non-finite, or beyond the capacity).
    pub obstacles_dropped: usize,
    /// h_i per capsule: min over obstacle points (m/s).
    pub h: PerCapsule<f64>,
    /// d_i per capsule: centre distance |rho_i - rho_o| of that pair (m).
    pub d: PerCapsule<f64>,
    /// d_i - D_s,i per capsule (m): clearance between the capsule and obstacle surfaces less the margin.
    pub gap: PerCapsule<f64>,
    /// rho_i per capsule (world, m).
    pub rho: PerCapsule<[f64; 3]>,
    /// Index of the obstacle point of that pair (-1: none).
    pub obstacle: PerCapsule<i32>,
    /// min over all pairs of h_i (m/s; null with no obstacle).
    pub h_min: f64,
    /// Capsule of h_min (-1: none).
    pub h_min_capsule: i32,
    /// Applied dk_n.
    pub dk_n: f64,
    /// Applied dd_n.
    pub dd_n: f64,
    /// k_n + dk_n applied.
    pub k_applied: f64,
    /// d_n + dd_n applied.
    pub d_applied: f64,
    /// Tank energy T after this tick (J).
    pub tank: f64,
    /// alpha used in the tank row (19).
    pub alpha: f64,
    /// Clarabel's status of the first (plain) QP; "Skipped" when the QP is not applied (no_qp, no_ns),
    /// "ZeroFeasible" when z = 0 satisfies every row (the optimum, no solve needed).
    pub qp_status: QpStatus,
    /// Status of the fallback's slack QP when it ran, else "Unsolved".
    pub slack_status: QpStatus,
    /// The plain QP's answer was AlmostSolved (accepted, reduced accuracy).
    pub almost_solved: bool,
    /// Some barrier row is active at the applied z, or z != 0.
    pub qp_active: bool,
    /// Barrier rows active at the applied z (A'z >= b' - 1e-6 |A'|).
    pub active_rows: usize,
    /// Barrier rows this tick (pairs).
    pub rows: usize,
    /// Rows relaxed by activation_h / activation_distance.
    pub relaxed_rows: usize,
    /// Rows whose A' is zero (no null-space authority) and whose b' < 0: they cannot be satisfied.
    pub unsatisfiable_rows: usize,
    /// Barrier rows that z = 0 violates (b' < 0): the QP has to act. None means no row is near activation.
    pub demanding_rows: usize,
    /// Joint speed rows (two per joint) the QP kept this tick, and how many are active at z.
    pub speed_rows: usize,
    /// Joint speed rows active at the applied z.
    pub speed_rows_active: usize,
    /// No barrier row demands anything, the stiffness is below nominal, and the tank cannot pay for
    /// raising it further this tick (its row is active): the recovery waits for the tank.
    pub tank_cannot_restore: bool,
    /// The plain QP had no accepted solution this tick.
    pub infeasible: bool,
    /// Ticks with `infeasible` since reset.
    pub infeasible_ticks: u64,
    /// "none", "least_violation", "nominal" or "shutdown" (recordings before 2026-12-25 may say "hold").
    pub fallback: Fallback,
    /// Ticks with a fallback since reset.
    pub fallback_ticks: u64,
    /// The applied z was moved onto the hard constraints (box, tank) after the solve by more than 1e-9.
    pub repaired: bool,
    /// Wall-clock time of the QP solves this tick (microseconds).
    pub solve_time_us: f64,
    /// Interior-point iterations this tick (every solve).
    pub iterations: u32,
    /// Clarabel solves this tick (0 when z = 0 was feasible; 3 for a least-violation fallback).
    pub solves: u32,
    /// Slack s of the slack QP (m/s^2), 0 otherwise.
    pub slack: f64,
}

/// JSON Schema (draft 2020-12) of [`SafetyTelemetry`] as serialized on /safety.
pub const SAFETY_TELEMETRY_SCHEMA: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "nscbf.SafetyTelemetry",
  "type": "object",
  "properties": {
    "t": {"type": "number", "description": "simulation time (s)"},
    "n_capsules": {"type": "integer"},
    "n_obstacles": {"type": "integer"},
    "obstacles_dropped": {"type": "integer"},
    "h": {"type": "array", "items": {"type": ["number", "null"]}, "description": "per capsule min_o h_i (m/s)"},
    "d": {"type": "array", "items": {"type": ["number", "null"]}, "description": "per capsule centre distance d_i (m)"},
    "gap": {"type": "array", "items": {"type": ["number", "null"]}, "description": "per capsule d_i - D_s,i (m)"},
    "rho": {"type": "array", "items": {"type": "array", "items": {"type": ["number", "null"]}, "minItems": 3, "maxItems": 3}, "description": "per capsule closest point (world, m)"},
    "obstacle": {"type": "array", "items": {"type": "integer"}, "description": "per capsule obstacle point index, -1 none"},
    "h_min": {"type": ["number", "null"], "description": "min h_i (m/s)"},
    "h_min_capsule": {"type": "integer"},
    "dk_n": {"type": "number"},
    "dd_n": {"type": "number"},
    "k_applied": {"type": "number", "description": "k_n + dk_n (Nm/rad)"},
    "d_applied": {"type": "number", "description": "d_n + dd_n (Nms/rad)"},
    "tank": {"type": "number", "description": "tank energy T (J)"},
    "alpha": {"type": "number"},
    "qp_status": {"type": "string"},
    "slack_status": {"type": "string"},
    "almost_solved": {"type": "boolean"},
    "qp_active": {"type": "boolean"},
    "active_rows": {"type": "integer"},
    "rows": {"type": "integer"},
    "relaxed_rows": {"type": "integer"},
    "unsatisfiable_rows": {"type": "integer"},
    "demanding_rows": {"type": "integer", "description": "barrier rows z = 0 violates (the QP must act)"},
    "speed_rows": {"type": "integer", "description": "joint speed rows in the QP"},
    "speed_rows_active": {"type": "integer"},
    "tank_cannot_restore": {"type": "boolean", "description": "stiffness below nominal, no demanding row, tank row active"},
    "infeasible": {"type": "boolean"},
    "infeasible_ticks": {"type": "integer"},
    "fallback": {"type": "string", "enum": ["none", "least_violation", "nominal", "shutdown"]},
    "fallback_ticks": {"type": "integer"},
    "repaired": {"type": "boolean"},
    "solve_time_us": {"type": "number"},
    "iterations": {"type": "integer"},
    "solves": {"type": "integer", "description": "Clarabel solves this tick"},
    "slack": {"type": "number"}
  },
  "required": ["t", "h", "d", "gap", "rho", "h_min", "dk_n", "dd_n", "k_applied", "d_applied", "tank", "alpha",
               "qp_status", "qp_active", "active_rows", "infeasible", "fallback", "solve_time_us", "iterations", "slack"]
}"#;
