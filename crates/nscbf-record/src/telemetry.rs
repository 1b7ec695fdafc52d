//! Controller telemetry and ground truth -> the protobuf messages of `/joint_states`, `/controller`,
//! `/safety` and `/truth`: the one place that maps fields (a new telemetry field is added here and in
//! its .proto file, with a new field number). Each function rewrites a message in place, so that a
//! steady-state tick allocates nothing once the repeated fields have their size.

use foxglove::messages::{JointState, JointStates};
use nscbf_control::safety::SafetyTelemetry;
use nscbf_control::{NominalTelemetry, Obstacle};
use prost_types::Timestamp;

use crate::proto;

/// MuJoCo's ground truth of one tick (per link in the model's capsule order), and the task reference.
#[derive(Debug, Clone, Copy)]
pub struct TruthSample<'a> {
    /// Signed head-to-capsule surface distance (m), per link.
    pub surface: &'a [f64],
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

pub(crate) fn proto_timestamp(ns: u64) -> Option<Timestamp> {
    Some(Timestamp {
        seconds: i64::try_from(ns / 1_000_000_000).unwrap_or(i64::MAX),
        nanos: (ns % 1_000_000_000) as i32, // < 1e9 fits
    })
}

/// Overwrites `out` with `values` as f32 (plotting precision), keeping its buffer.
fn set_f32(out: &mut Vec<f32>, values: &[f64]) {
    out.clear();
    out.extend(values.iter().map(|&v| v as f32));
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
    Some(proto::Vector3f { x: v.x as f32, y: v.y as f32, z: v.z as f32 })
}

/// `/joint_states` (foxglove.JointStates): one entry per joint; effort is the commanded torque.
pub(crate) fn joint_states(
    out: &mut JointStates,
    ns: u64,
    names: &[String],
    q: &[f64],
    qd: &[f64],
    effort: &[f64],
) {
    out.timestamp = Some(foxglove::messages::Timestamp::new(
        u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX),
        (ns % 1_000_000_000) as u32,
    ));
    out.joints.resize_with(names.len(), JointState::default);
    for (i, j) in out.joints.iter_mut().enumerate() {
        if j.name != names[i] {
            set_string(&mut j.name, &names[i]);
        }
        j.position = q.get(i).copied();
        j.velocity = qd.get(i).copied();
        j.acceleration = None;
        j.effort = effort.get(i).copied();
    }
}

/// `/controller` (nscbf.NominalTelemetry).
pub(crate) fn nominal(out: &mut proto::NominalTelemetry, ns: u64, tel: &NominalTelemetry) {
    out.timestamp = proto_timestamp(ns);
    set_f32(&mut out.tau_task, &tel.tau_task);
    set_f32(&mut out.tau_ns, &tel.tau_ns);
    set_f32(&mut out.tau_qp, &tel.tau_qp);
    set_f32(&mut out.tau_gravity, &tel.tau_gravity);
    set_f32(&mut out.task_error, &tel.task_error);
    out.task_error_norm_m = tel.task_error_norm_m as f32;
    out.task_error_norm_rad = tel.task_error_norm_rad as f32;
    set_f32(&mut out.z, &tel.z);
    out.z_dq = tel.z_dq as f32;
    out.v_n = tel.v_n as f32;
    out.m_n = tel.m_n as f32;
    out.manipulability = tel.manipulability;
    out.k_n = tel.k_n as f32;
    out.d_n = tel.d_n as f32;
    out.k_n_applied = tel.k_n_applied as f32;
    out.d_n_applied = tel.d_n_applied as f32;
    set_f32(&mut out.q_d, &tel.q_d);
    out.q_mid_dist = tel.q_mid_dist as f32;
    out.q_d_residual = tel.q_d_residual as f32;
    out.q_d_stationarity = tel.q_d_stationarity as f32;
    out.q_d_iterations = tel.q_d_iterations;
    out.q_d_converged = tel.q_d_converged;
    out.q_d_outside_limits = tel.q_d_outside_limits;
    out.torque_saturated = tel.torque_saturated;
    out.rate_limited = tel.rate_limited;
    out.rank_deficient = tel.rank_deficient;
    out.spring_saturated = tel.spring_saturated;
}

fn count(n: usize) -> u32 {
    u32::try_from(n).unwrap_or(u32::MAX)
}

/// `/safety` (nscbf.SafetyTelemetry); `links` names the capsules in the model's order, `obstacle_names`
/// the obstacle points (at least as many as `obstacles`).
pub(crate) fn safety(
    out: &mut proto::SafetyTelemetry,
    ns: u64,
    tel: &SafetyTelemetry,
    links: &[String],
    obstacles: &[Obstacle],
    obstacle_names: &[String],
) {
    out.timestamp = proto_timestamp(ns);
    let n = tel.h.len.min(links.len());
    out.links.resize_with(n, proto::LinkSafety::default);
    for (i, l) in out.links.iter_mut().enumerate() {
        if l.name != links[i] {
            set_string(&mut l.name, &links[i]);
        }
        l.h = tel.h.values[i] as f32;
        l.d = tel.d.values[i] as f32;
        l.gap = tel.gap.values[i] as f32;
        l.rho = vector3f(&nalgebra::Vector3::from(tel.rho.values[i]));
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
        o.radius = obstacles[i].radius as f32;
    }
    out.obstacles_dropped = count(tel.obstacles_dropped);
    out.h_min = tel.h_min;
    let h_min_link = usize::try_from(tel.h_min_capsule).ok().and_then(|i| links.get(i));
    set_string(&mut out.h_min_link, h_min_link.map_or("", String::as_str));
    out.dk_n = tel.dk_n;
    out.dd_n = tel.dd_n;
    out.k_applied = tel.k_applied;
    out.d_applied = tel.d_applied;
    out.tank = tel.tank;
    out.alpha = tel.alpha as f32;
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
    out.solve_time_us = tel.solve_time_us as f32;
    out.iterations = tel.iterations;
    out.slack = tel.slack as f32;
    out.demanding_rows = count(tel.demanding_rows);
    out.speed_rows = count(tel.speed_rows);
    out.speed_rows_active = count(tel.speed_rows_active);
    out.tank_cannot_restore = tel.tank_cannot_restore;
    out.fallback_ticks = tel.fallback_ticks;
    out.solves = tel.solves;
}

/// `/truth` (nscbf.Truth); per-link slices shorter than `links` leave the missing values NaN.
pub(crate) fn truth(out: &mut proto::Truth, ns: u64, sample: &TruthSample<'_>, links: &[String]) {
    out.timestamp = proto_timestamp(ns);
    out.links.resize_with(links.len(), proto::LinkTruth::default);
    let at = |s: &[f64], i: usize| s.get(i).copied().unwrap_or(f64::NAN);
    let mut h_min = f64::INFINITY;
    for (i, l) in out.links.iter_mut().enumerate() {
        if l.name != links[i] {
            set_string(&mut l.name, &links[i]);
        }
        l.surface = at(sample.surface, i);
        l.centre = at(sample.centre, i);
        l.closing = at(sample.closing, i);
        let h = at(sample.h, i);
        l.h = h as f32;
        l.safety_distance = at(sample.safety_distance, i);
        match sample.part.get(i) {
            Some(p) if *p != l.part => set_string(&mut l.part, p),
            None if !l.part.is_empty() => l.part.clear(),
            _ => {}
        }
        h_min = h_min.min(h);
    }
    out.h_min = h_min as f32;
    out.contacts = sample.contacts;
    set_f64(&mut out.tip_position, &sample.tip_position);
    set_f64(&mut out.tip_quat, &sample.tip_quat);
    set_f64(&mut out.ref_position, &sample.ref_position);
    set_f64(&mut out.ref_quat, &sample.ref_quat);
}
