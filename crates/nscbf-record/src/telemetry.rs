//! Controller telemetry and ground truth -> the protobuf messages of `/joint_states`, `/controller`,
//! `/safety` and `/truth`: the one place that maps fields (a new telemetry field is added here and in
//! its .proto file, with a new field number). Each function rewrites a message in place, so that a
//! steady-state tick allocates nothing once the repeated fields have their size.

use foxglove::messages::{JointState, JointStates};
use nscbf_control::safety::SafetyTelemetry;
use nscbf_control::{NominalTelemetry, Obstacle};

use crate::proto;

/// Mantissa bits a plot-only signal keeps (of f32's 23): a relative error below 2^-8 = 3.9e-3 (at most
/// four pixels of a 1000-pixel plot whose axis reaches the value), and zero low bits that zstd stores
/// almost for free: what brings join_boxes under 0.5 MB per simulated second (docs/recording.md, Size).
/// Metric inputs are never rounded: they are doubles, written exactly.
pub const PLOT_MANTISSA_BITS: u32 = 7;

/// `x` as a plot-only single: rounded to nearest with [`PLOT_MANTISSA_BITS`] mantissa bits (ties away
/// from zero); NaN, infinities and values whose rounding would overflow f32 keep their f32 value.
pub fn plot_f32(x: f64) -> f32 {
    round_mantissa(x as f32, PLOT_MANTISSA_BITS)
}

/// `v` rounded to nearest with `bits` (1..=23) of its 23 mantissa bits, ties away from zero; NaN,
/// infinities and values whose rounding would overflow f32 are returned as they are.
pub fn round_mantissa(v: f32, bits: u32) -> f32 {
    let drop = 23 - bits.clamp(1, 23);
    if !v.is_finite() || drop == 0 {
        return v;
    }
    let rounded = f32::from_bits((v.to_bits() + (1 << (drop - 1))) & !((1 << drop) - 1));
    if rounded.is_finite() { rounded } else { v }
}

/// MuJoCo's ground truth of one tick (per link in the model's capsule order), and the task reference.
#[derive(Debug, Clone, Copy)]
pub struct TruthSample<'a> {
    /// The link capsule's radius (m), per link.
    pub link_radius: &'a [f64],
    /// The radius of the part each link's values belong to (m), per link: the signed surface distance
    /// is (centre - part_radius) - link_radius, derived when read (docs/recording.md).
    pub part_radius: &'a [f64],
    /// Head centre to the closest point of the link segment, D_i (m), per link.
    pub centre: &'a [f64],
    /// dD_i/dt (m/s), per link.
    pub closing: &'a [f64],
    /// Barrier (31) on the true state (m/s), per link.
    pub h: &'a [f64],
    /// The body part ("person/part") each link's values belong to; empty: none named.
    pub part: &'a [String],
    /// D_s of that part and link (m), per link; empty: NaN.
    pub safety_distance: &'a [f64],
    /// Head-robot contacts.
    pub contacts: u32,
    /// True tip position (world, m).
    pub tip_position: [f64; 3],
    /// True tip orientation [w, x, y, z].
    pub tip_quat: [f64; 4],
    /// Task reference position (world, m).
    pub ref_position: [f64; 3],
    /// Task reference orientation [w, x, y, z].
    pub ref_quat: [f64; 4],
}

/// Overwrites `out` with `values` at plotting precision ([`plot_f32`]), keeping its buffer.
fn set_f32(out: &mut Vec<f32>, values: &[f64]) {
    out.clear();
    out.extend(values.iter().map(|&v| plot_f32(v)));
}

fn set_f64(out: &mut Vec<f64>, values: &[f64]) {
    out.clear();
    out.extend_from_slice(values);
}

fn set_string(out: &mut String, s: &str) {
    out.clear();
    out.push_str(s);
}

fn vector3f(v: &nalgebra::Vector3<f64>) -> Option<proto::Vector3f> {
    Some(proto::Vector3f { x: plot_f32(v.x), y: plot_f32(v.y), z: plot_f32(v.z) })
}

/// `/joint_states` (foxglove.JointStates): one entry per joint; position and velocity exact (metric
/// inputs), effort the commanded torque at plotting precision. No timestamp: the log time is the tick's.
pub(crate) fn joint_states(
    out: &mut JointStates,
    names: &[String],
    q: &[f64],
    qd: &[f64],
    effort: &[f64],
) {
    out.timestamp = None;
    out.joints.resize_with(names.len(), JointState::default);
    for (i, j) in out.joints.iter_mut().enumerate() {
        if j.name != names[i] {
            set_string(&mut j.name, &names[i]);
        }
        j.position = q.get(i).copied();
        j.velocity = qd.get(i).copied();
        j.acceleration = None;
        j.effort = effort.get(i).map(|&e| f64::from(plot_f32(e)));
    }
}

/// `/controller` (nscbf.NominalTelemetry).
pub(crate) fn nominal(out: &mut proto::NominalTelemetry, tel: &NominalTelemetry) {
    out.timestamp = None; // the log time is the tick's
    set_f32(&mut out.tau_task, &tel.tau_task);
    set_f32(&mut out.tau_ns, &tel.tau_ns);
    set_f32(&mut out.tau_qp, &tel.tau_qp);
    set_f32(&mut out.tau_gravity, &tel.tau_gravity);
    set_f32(&mut out.task_error, &tel.task_error);
    out.task_error_norm_m = plot_f32(tel.task_error_norm_m);
    out.task_error_norm_rad = plot_f32(tel.task_error_norm_rad);
    set_f32(&mut out.z, &tel.z);
    out.z_dq = plot_f32(tel.z_dq);
    out.v_n = plot_f32(tel.v_n);
    out.m_n = plot_f32(tel.m_n);
    out.manipulability = tel.manipulability;
    out.k_n = tel.k_n;
    out.d_n = tel.d_n;
    set_f32(&mut out.q_d, &tel.q_d);
    out.q_mid_dist = plot_f32(tel.q_mid_dist);
    out.q_d_residual = plot_f32(tel.q_d_residual);
    out.q_d_stationarity = plot_f32(tel.q_d_stationarity);
    out.q_d_iterations = tel.q_d_iterations;
    out.q_d_converged = tel.q_d_converged;
    out.q_d_outside_limits = tel.q_d_outside_limits;
    out.torque_saturated = tel.torque_saturated;
    out.rate_limited = tel.rate_limited;
    out.speed_guarded = tel.speed_guarded;
    out.rank_deficient = tel.rank_deficient;
    out.spring_saturated = tel.spring_saturated;
    out.task_spring_saturated = tel.task_spring_saturated;
}

fn count(n: usize) -> u32 {
    u32::try_from(n).unwrap_or(u32::MAX)
}

/// `/safety` (nscbf.SafetyTelemetry); `links` names the capsules in the model's order, `obstacle_names`
/// the obstacle points (at least as many as `obstacles`).
pub(crate) fn safety(
    out: &mut proto::SafetyTelemetry,
    tel: &SafetyTelemetry,
    links: &[String],
    obstacles: &[Obstacle],
    obstacle_names: &[String],
) {
    out.timestamp = None; // the log time is the tick's
    let n = tel.h.len.min(links.len());
    out.links.resize_with(n, proto::LinkSafety::default);
    for (i, l) in out.links.iter_mut().enumerate() {
        if l.name != links[i] {
            set_string(&mut l.name, &links[i]);
        }
        l.h = plot_f32(tel.h.values[i]);
        l.d = plot_f32(tel.d.values[i]);
        l.obstacle = tel.obstacle.values[i];
    }
    let m = obstacles.len().min(obstacle_names.len());
    out.obstacles.resize_with(m, proto::ObstacleState::default);
    for (i, o) in out.obstacles.iter_mut().enumerate() {
        if o.name != obstacle_names[i] {
            set_string(&mut o.name, &obstacle_names[i]);
        }
        o.position = vector3f(&obstacles[i].position);
        o.velocity = vector3f(&obstacles[i].velocity);
        o.radius = plot_f32(obstacles[i].radius);
    }
    out.obstacles_dropped = count(tel.obstacles_dropped);
    out.h_min = tel.h_min;
    let h_min_link = usize::try_from(tel.h_min_capsule).ok().and_then(|i| links.get(i));
    set_string(&mut out.h_min_link, h_min_link.map_or("", String::as_str));
    out.dk_n = tel.dk_n;
    out.dd_n = tel.dd_n;
    out.k_applied = plot_f32(tel.k_applied);
    out.d_applied = plot_f32(tel.d_applied);
    out.tank = tel.tank;
    out.alpha = plot_f32(tel.alpha);
    set_string(&mut out.qp_status, tel.qp_status.as_str());
    set_string(&mut out.slack_status, tel.slack_status.as_str());
    out.almost_solved = tel.almost_solved;
    out.qp_active = tel.qp_active;
    out.active_rows = count(tel.active_rows);
    out.rows = count(tel.rows);
    out.relaxed_rows = count(tel.relaxed_rows);
    out.unsatisfiable_rows = count(tel.unsatisfiable_rows);
    out.infeasible = tel.infeasible;
    out.infeasible_ticks = tel.infeasible_ticks;
    set_string(&mut out.fallback, tel.fallback.as_str());
    out.repaired = tel.repaired;
    out.solve_time_us = plot_f32(tel.solve_time_us);
    out.iterations = tel.iterations;
    out.slack = plot_f32(tel.slack);
    out.demanding_rows = count(tel.demanding_rows);
    out.speed_rows = count(tel.speed_rows);
    out.speed_rows_active = count(tel.speed_rows_active);
    out.tank_cannot_restore = tel.tank_cannot_restore;
    out.fallback_ticks = tel.fallback_ticks;
    out.solves = tel.solves;
}

/// `/truth` (nscbf.Truth); per-link slices shorter than `links` leave the missing values NaN.
pub(crate) fn truth(out: &mut proto::Truth, sample: &TruthSample<'_>, links: &[String]) {
    out.timestamp = None; // the log time is the tick's
    out.links.resize_with(links.len(), proto::LinkTruth::default);
    let at = |s: &[f64], i: usize| s.get(i).copied().unwrap_or(f64::NAN);
    let mut h_min = f64::INFINITY;
    for (i, l) in out.links.iter_mut().enumerate() {
        if l.name != links[i] {
            set_string(&mut l.name, &links[i]);
        }
        l.link_radius = at(sample.link_radius, i);
        l.part_radius = at(sample.part_radius, i);
        l.centre = at(sample.centre, i);
        l.closing = at(sample.closing, i);
        let h = at(sample.h, i);
        l.h = plot_f32(h);
        l.safety_distance = at(sample.safety_distance, i);
        match sample.part.get(i) {
            Some(p) if *p != l.part => set_string(&mut l.part, p),
            None if !l.part.is_empty() => l.part.clear(),
            _ => {}
        }
        h_min = h_min.min(h);
    }
    out.h_min = plot_f32(h_min);
    out.contacts = sample.contacts;
    set_f64(&mut out.tip_position, &sample.tip_position);
    set_f64(&mut out.tip_quat, &sample.tip_quat);
    set_f64(&mut out.ref_position, &sample.ref_position);
    set_f64(&mut out.ref_quat, &sample.ref_quat);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plot_values_keep_their_mantissa_bits_within_the_documented_error() {
        let low_bits = (1u32 << (23 - PLOT_MANTISSA_BITS)) - 1;
        let bound = 2f64.powi(-(PLOT_MANTISSA_BITS as i32) - 1) * (1.0 + 1e-6);
        for k in -2000..2000 {
            let x = f64::from(k) * 0.0137 + 1e-3 * f64::from(k).sin();
            let y = plot_f32(x);
            assert_eq!(y.to_bits() & low_bits, 0, "{x}: low bits zero");
            assert!((f64::from(y) - x).abs() <= bound * x.abs() + 1e-300, "{x} -> {y}");
        }
        assert!(plot_f32(f64::NAN).is_nan());
        assert_eq!(plot_f32(f64::INFINITY), f32::INFINITY);
        assert_eq!(plot_f32(f64::from(f32::MAX)), f32::MAX, "no overflow to infinity");
        assert_eq!(plot_f32(-0.5), -0.5);
        assert_eq!(round_mantissa(1.0 + 2f32.powi(-13), 12), 1.0 + 2f32.powi(-12), "a tie rounds away from zero");
        assert_eq!(round_mantissa(1.0 + 2f32.powi(-14), 12), 1.0);
        assert_eq!(round_mantissa(0.1, 23), 0.1, "all 23 bits: unchanged");
    }
}
