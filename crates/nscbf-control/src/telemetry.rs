//! Per-tick signals. `NominalTelemetry` is recorded as JSON on the `/controller` channel with the schema
//! [`NOMINAL_TELEMETRY_SCHEMA`]; the safety layer's telemetry goes to `/safety`.

use serde::Serialize;

use crate::safety::SafetyTelemetry;

/// The nominal controller's signals of the last tick (SI units; arrays are per joint unless stated).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct NominalTelemetry {
    /// Simulation time of the tick (s).
    pub t: f64,
    /// Commanded torque sent to the robot, gravity included, after the limits (Nm).
    pub tau: [f64; 7],
    /// Cartesian impedance torque (14) (Nm).
    pub tau_task: [f64; 7],
    /// Nominal null-space torque (15) with k_n, d_n (Nm); zero for `no_ns`.
    pub tau_ns: [f64; 7],
    /// The safety layer's added torque N^T [Z dq, -v_N] z (Nm).
    pub tau_qp: [f64; 7],
    /// Gravity compensation G(q) (Nm).
    pub tau_gravity: [f64; 7],
    /// [p_D - p (m); log(R_D R^T) (rad)], world frame.
    pub task_error: [f64; 6],
    /// |p_D - p| (m).
    pub task_error_norm_m: f64,
    /// |log(R_D R^T)| (rad).
    pub task_error_norm_rad: f64,
    /// Z, the unit null-space vector of the tip Jacobian.
    pub z: [f64; 7],
    /// Z (q_D - q) (rad).
    pub z_dq: f64,
    /// |Z dq| beyond the spring's saturation (nullspace_velocity_limit d_n / k_n): the spring pulls with
    /// its saturated force.
    pub spring_saturated: bool,
    /// The task spring's position or rotation error beyond its saturation (task_velocity_limit and
    /// task_angular_velocity_limit times D / K): it pulls with its saturated force.
    pub task_spring_saturated: bool,
    /// v_N = N qd (rad/s).
    pub v_n: f64,
    /// M_N = Z M Z^T (kg m^2).
    pub m_n: f64,
    /// sqrt(det(J J^T)) of the tip Jacobian.
    pub manipulability: f64,
    /// Nominal null-space stiffness (Nm/rad).
    pub k_n: f64,
    /// Nominal null-space damping (Nms/rad).
    pub d_n: f64,
    /// k_n + dk_n actually applied (Nm/rad); 0 for `no_ns`.
    pub k_n_applied: f64,
    /// d_n + dd_n actually applied (Nms/rad); 0 for `no_ns`.
    pub d_n_applied: f64,
    /// q_D of (16) (rad).
    pub q_d: [f64; 7],
    /// |q - q_mid| (rad).
    pub q_mid_dist: f64,
    /// Pose residual of q_D (m and rad together).
    pub q_d_residual: f64,
    /// |Z(q_D) (q_D - q_mid)| (rad), the stationarity of (16).
    pub q_d_stationarity: f64,
    /// Iterations the q_D solve took this tick.
    pub q_d_iterations: u32,
    /// Whether the q_D solve met its tolerance.
    pub q_d_converged: bool,
    /// Joints of q_D outside [q_min, q_max] (q_D is not clamped).
    pub q_d_outside_limits: u32,
    /// Joints saturated at the torque limit this tick.
    pub torque_saturated: u32,
    /// Joints clamped by the torque-rate limit this tick.
    pub rate_limited: u32,
    /// Joints whose acceleration the joint speed guard clamped this tick.
    pub speed_guarded: u32,
    /// J lost rank this tick; Z is the previous one projected.
    pub rank_deficient: bool,
}

impl NominalTelemetry {
    /// The JSON Schema of the serialised struct (same as [`NOMINAL_TELEMETRY_SCHEMA`]).
    pub const SCHEMA: &'static str = NOMINAL_TELEMETRY_SCHEMA;
}

/// The last tick's signals: a view on the nominal controller's and the safety layer's telemetry (borrowed,
/// so that reading it copies nothing and the tick allocates nothing).
#[derive(Clone, Copy, Serialize)]
pub struct Telemetry<'a> {
    /// Nominal controller signals (`/controller`).
    pub nominal: &'a NominalTelemetry,
    /// Safety layer signals (`/safety`).
    pub safety: &'a SafetyTelemetry,
}

/// JSON Schema (draft 2020-12) of the serialised [`NominalTelemetry`], registered with the `/controller`
/// channel. A test checks that its properties are exactly the struct's fields.
pub const NOMINAL_TELEMETRY_SCHEMA: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "nscbf.NominalTelemetry",
  "description": "Nominal controller signals of one control tick (SI units, per joint arrays of 7).",
  "type": "object",
  "$defs": {
    "joint": {"type": "array", "items": {"type": "number"}, "minItems": 7, "maxItems": 7},
    "task": {"type": "array", "items": {"type": "number"}, "minItems": 6, "maxItems": 6}
  },
  "properties": {
    "t": {"type": "number", "description": "simulation time (s)"},
    "tau": {"$ref": "#/$defs/joint", "description": "commanded torque incl. gravity, after limits (Nm)"},
    "tau_task": {"$ref": "#/$defs/joint", "description": "Cartesian impedance torque (14), plus the Coriolis cross-term compensation when coriolis_decoupling is on (Nm)"},
    "tau_ns": {"$ref": "#/$defs/joint", "description": "nominal null-space torque (15) (Nm)"},
    "tau_qp": {"$ref": "#/$defs/joint", "description": "safety layer torque N^T [Z dq, -v_N] z (Nm)"},
    "tau_gravity": {"$ref": "#/$defs/joint", "description": "gravity compensation G(q) (Nm)"},
    "task_error": {"$ref": "#/$defs/task", "description": "[p_D - p (m); log(R_D R^T) (rad)], world frame"},
    "task_error_norm_m": {"type": "number", "description": "|p_D - p| (m)"},
    "task_error_norm_rad": {"type": "number", "description": "|log(R_D R^T)| (rad)"},
    "z": {"$ref": "#/$defs/joint", "description": "unit null-space vector Z of the tip Jacobian"},
    "z_dq": {"type": "number", "description": "Z (q_D - q) (rad)"},
    "spring_saturated": {"type": "boolean", "description": "|Z dq| beyond the null-space spring's saturation"},
    "task_spring_saturated": {"type": "boolean", "description": "the task error beyond the task spring's saturation"},
    "v_n": {"type": "number", "description": "null-space velocity N qd (rad/s)"},
    "m_n": {"type": "number", "description": "null-space inertia Z M Z^T (kg m^2)"},
    "manipulability": {"type": "number", "description": "sqrt(det(J J^T))"},
    "k_n": {"type": "number", "description": "nominal null-space stiffness (Nm/rad)"},
    "d_n": {"type": "number", "description": "nominal null-space damping (Nms/rad)"},
    "k_n_applied": {"type": "number", "description": "k_n + dk_n applied (Nm/rad)"},
    "d_n_applied": {"type": "number", "description": "d_n + dd_n applied (Nms/rad)"},
    "q_d": {"$ref": "#/$defs/joint", "description": "desired configuration q_D of (16) (rad)"},
    "q_mid_dist": {"type": "number", "description": "|q - q_mid| (rad)"},
    "q_d_residual": {"type": "number", "description": "pose residual of q_D"},
    "q_d_stationarity": {"type": "number", "description": "|Z(q_D) (q_D - q_mid)| (rad)"},
    "q_d_iterations": {"type": "integer", "minimum": 0, "description": "q_D solver iterations this tick"},
    "q_d_converged": {"type": "boolean", "description": "q_D met its tolerance"},
    "q_d_outside_limits": {"type": "integer", "minimum": 0, "description": "joints of q_D outside the joint limits"},
    "torque_saturated": {"type": "integer", "minimum": 0, "description": "joints at the torque limit"},
    "rate_limited": {"type": "integer", "minimum": 0, "description": "joints clamped by the rate limit"},
    "speed_guarded": {"type": "integer", "minimum": 0, "description": "joints whose acceleration the speed guard clamped"},
    "rank_deficient": {"type": "boolean", "description": "J lost rank; Z kept from the previous tick"}
  },
  "required": ["t", "tau", "tau_task", "tau_ns", "tau_qp", "tau_gravity", "task_error", "task_error_norm_m",
    "task_error_norm_rad", "z", "z_dq", "spring_saturated", "task_spring_saturated", "v_n", "m_n", "manipulability", "k_n", "d_n", "k_n_applied",
    "d_n_applied", "q_d", "q_mid_dist", "q_d_residual", "q_d_stationarity", "q_d_iterations", "q_d_converged",
    "q_d_outside_limits", "torque_saturated", "rate_limited", "speed_guarded", "rank_deficient"],
  "additionalProperties": false
}"##;

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use serde_json::Value;
    use std::collections::BTreeSet;

    #[test]
    fn schema_matches_the_serialised_struct() {
        let schema: Value = serde_json::from_str(NOMINAL_TELEMETRY_SCHEMA).unwrap();
        let defs = &schema["$defs"];
        let props = schema["properties"].as_object().unwrap();
        let value = serde_json::to_value(NominalTelemetry::default()).unwrap();
        let obj = value.as_object().unwrap();
        let keys: BTreeSet<&String> = obj.keys().collect();
        assert_eq!(keys, props.keys().collect::<BTreeSet<_>>());
        let required: BTreeSet<&str> = schema["required"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
        assert_eq!(required, obj.keys().map(String::as_str).collect::<BTreeSet<_>>());
        for (key, v) in obj {
            let mut p = &props[key];
            if let Some(r) = p.get("$ref").and_then(Value::as_str) {
                p = &defs[r.trim_start_matches("#/$defs/")];
            }
            let ty = p["type"].as_str().unwrap();
            let ok = match v {
                Value::Number(n) => ty == "number" || (ty == "integer" && n.is_u64()),
                Value::Bool(_) => ty == "boolean",
                Value::Array(a) => ty == "array" && a.len() as u64 == p["minItems"].as_u64().unwrap() && a.len() as u64 == p["maxItems"].as_u64().unwrap(),
                _ => false,
            };
            assert!(ok, "{key}: value {v} does not fit schema type {ty}");
        }
    }
}
