//! [`EpisodeStepper`]: everything a closed-loop episode does in one control tick except MuJoCo's own
//! integration, so that the harness crosses from Python into Rust once per tick: read the state MuJoCo
//! computed in `mj_step1` (in place), run the controller, compute the ground truth ([`crate::truth`]),
//! keep the per-tick series the metrics are computed from, write `/joint_states`, `/controller`,
//! `/safety`, `/truth` (and `/tf`, `/scene` at the visual rate) and the `/log` events, check the torque
//! and write it into MuJoCo's `ctrl`, and move the body parts' mocap bodies for the next tick.
//!
//! The metrics stay MuJoCo's: q, qd, the tip pose and every distance are read from MuJoCo's arrays,
//! never from the controller's model.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use nscbf_control::{ControlInput, Controller, Obstacle, TaskReference};

use crate::truth::{PartSegments, SimState, Truth, TruthLayout};
use crate::{EpisodeRecorder, LogLevel, RecordError, TruthSample};

/// `name` of the /log entries the stepper writes.
const LOG_NAME: &str = "nscbf";

/// What stays fixed over an episode: where the robot's joints, tip and the mocap bodies are in MuJoCo's
/// arrays, the limits, the truth's layout and how often the visuals are written.
#[derive(Debug, Clone)]
pub struct StepperLayout {
    /// qpos address of each joint.
    pub qpos_adr: [usize; 7],
    /// qvel address of each joint.
    pub dof_adr: [usize; 7],
    /// |ctrl| limit of each joint's motor (Nm): a torque beyond it is refused (the controller saturates).
    pub ctrl_max: [f64; 7],
    /// The Panda's joint speed limits (rad/s), for the reflex on the true speeds.
    pub qd_max: [f64; 7],
    /// The joints' lower position limits (rad, MuJoCo's ranges), for the reflex on the true positions.
    pub q_min: [f64; 7],
    /// The joints' upper position limits (rad).
    pub q_max: [f64; 7],
    /// Joint names, for the reflex's message.
    pub joint_names: Vec<String>,
    /// End the episode when a true joint speed or position exceeds its limit (plant.reflex = "stop").
    pub stop_on_reflex: bool,
    /// Body index of the tip frame (its xpos, xquat are the true tip pose).
    pub tip_body: usize,
    /// Mocap index of each body part.
    pub part_mocaps: Vec<usize>,
    /// Mocap index of the task reference marker.
    pub ref_mocap: usize,
    /// "person/part" of each body part (/truth names the part of each link's values).
    pub part_names: Vec<String>,
    /// /tf and /scene every this many ticks.
    pub visual_every: usize,
    /// Control period (s): tick k is at t = k dt.
    pub dt: f64,
    /// The ground truth's geoms, radii and barrier.
    pub truth: TruthLayout,
}

/// MuJoCo's state after `mj_step1` of the tick, read in place.
#[derive(Debug, Clone, Copy)]
pub struct PlantState<'a> {
    /// data.qpos.
    pub qpos: &'a [f64],
    /// data.qvel.
    pub qvel: &'a [f64],
    /// data.xpos (nbody x 3).
    pub xpos: &'a [f64],
    /// data.xquat (nbody x 4).
    pub xquat: &'a [f64],
    /// The arrays of the truth.
    pub sim: SimState<'a>,
}

/// The tick's scripted inputs: the task reference, the obstacle points the controller sees (the
/// sensor's estimate), the encoders' noise and the parts' true segments.
#[derive(Debug, Clone, Copy)]
pub struct TickInput<'a> {
    /// Task reference position (m).
    pub ref_position: [f64; 3],
    /// Task reference orientation [w, x, y, z] (normalised for the controller).
    pub ref_quat: [f64; 4],
    /// Reference linear velocity (m/s).
    pub ref_linear_velocity: [f64; 3],
    /// Reference angular velocity (rad/s).
    pub ref_angular_velocity: [f64; 3],
    /// Reference linear acceleration (m/s^2), fed forward by the controller's `task_feedforward`.
    pub ref_linear_acceleration: [f64; 3],
    /// Reference angular acceleration (rad/s^2).
    pub ref_angular_acceleration: [f64; 3],
    /// Obstacle points.
    pub obstacles: &'a [Obstacle],
    /// Noise added to q and qd before the controller sees them (None: exact encoders).
    pub encoder_noise: Option<([f64; 7], [f64; 7])>,
    /// The body parts' true segments and velocities.
    pub parts: PartSegments<'a>,
}

/// How a tick ended, besides an error of the recording (returned as `Err`).
#[derive(Debug, Clone, PartialEq)]
pub enum TickOutcome {
    /// The torque is in `ctrl`: integrate.
    Continue,
    /// The controller refused its input or failed; nothing of the tick was kept.
    ControllerFailed(String),
    /// The tick is kept and recorded; its torque was refused (non-finite or beyond the motor's limit).
    TorqueRefused(String),
    /// The tick is kept and recorded; a true joint speed exceeded its limit with `stop_on_reflex`.
    ReflexStop(String),
}

/// The per-tick series the metrics are computed from (row k: tick k), column by column, in the units
/// and order of `nscbf.metrics` (P parts x L links per pair).
#[derive(Debug, Clone, Default)]
pub struct EpisodeSeries {
    /// Rows kept.
    pub rows: usize,
    /// True q (7 per row).
    pub q: Vec<f64>,
    /// True qd (7 per row).
    pub qd: Vec<f64>,
    /// Commanded torque (7 per row).
    pub tau: Vec<f64>,
    /// True tip position (3 per row).
    pub tip_position: Vec<f64>,
    /// True tip orientation [w, x, y, z] (4 per row).
    pub tip_quat: Vec<f64>,
    /// The parts' centres as MuJoCo has them (P x 3 per row).
    pub part_position: Vec<f64>,
    /// Per pair (P x L per row).
    pub surface: Vec<f64>,
    /// Per pair.
    pub centre: Vec<f64>,
    /// Per pair.
    pub closing: Vec<f64>,
    /// Per pair.
    pub rel_speed: Vec<f64>,
    /// Per pair.
    pub h: Vec<f64>,
    /// MuJoCo contacts per pair.
    pub contact_pairs: Vec<u32>,
    /// Contacts of the tick over all pairs.
    pub contacts: Vec<u32>,
    /// The controller's own h_min.
    pub ctrl_h_min: Vec<f64>,
    /// Safety layer flags and values, one per row.
    pub qp_active: Vec<bool>,
    /// The plain QP had no accepted solution.
    pub qp_infeasible: Vec<bool>,
    /// Tank energy (J).
    pub tank: Vec<f64>,
    /// Some joint at its torque limit.
    pub torque_saturated: Vec<bool>,
    /// Some joint clamped by the rate limit.
    pub rate_limited: Vec<bool>,
    /// Some joint's acceleration clamped by the joint speed guard.
    pub speed_guarded: Vec<bool>,
    /// Nominal null-space stiffness.
    pub k_n: Vec<f64>,
    /// Nominal null-space damping.
    pub d_n: Vec<f64>,
    /// The QP's variation of k_n.
    pub dk_n: Vec<f64>,
    /// The QP's variation of d_n.
    pub dd_n: Vec<f64>,
    /// q_D (7 per row).
    pub q_d: Vec<f64>,
    /// Some barrier row demanded action.
    pub demanding: Vec<bool>,
    /// Fallback ticks since reset.
    pub fallback_ticks: Vec<u64>,
    /// sqrt(det(J J^T)) of the tip Jacobian.
    pub manipulability: Vec<f64>,
}

impl EpisodeSeries {
    fn with_capacity(n: usize, parts: usize, pairs: usize) -> Self {
        Self {
            rows: 0,
            q: Vec::with_capacity(7 * n),
            qd: Vec::with_capacity(7 * n),
            tau: Vec::with_capacity(7 * n),
            tip_position: Vec::with_capacity(3 * n),
            tip_quat: Vec::with_capacity(4 * n),
            part_position: Vec::with_capacity(3 * parts * n),
            surface: Vec::with_capacity(pairs * n),
            centre: Vec::with_capacity(pairs * n),
            closing: Vec::with_capacity(pairs * n),
            rel_speed: Vec::with_capacity(pairs * n),
            h: Vec::with_capacity(pairs * n),
            contact_pairs: Vec::with_capacity(pairs * n),
            contacts: Vec::with_capacity(n),
            ctrl_h_min: Vec::with_capacity(n),
            qp_active: Vec::with_capacity(n),
            qp_infeasible: Vec::with_capacity(n),
            tank: Vec::with_capacity(n),
            torque_saturated: Vec::with_capacity(n),
            rate_limited: Vec::with_capacity(n),
            speed_guarded: Vec::with_capacity(n),
            k_n: Vec::with_capacity(n),
            d_n: Vec::with_capacity(n),
            dk_n: Vec::with_capacity(n),
            dd_n: Vec::with_capacity(n),
            q_d: Vec::with_capacity(7 * n),
            demanding: Vec::with_capacity(n),
            fallback_ticks: Vec::with_capacity(n),
            manipulability: Vec::with_capacity(n),
        }
    }
}

/// The transitions the episode logs on /log (QP active, infeasible, tank blocked, speed and position limit).
#[derive(Debug, Clone, Copy, Default)]
struct Flags {
    active: bool,
    infeasible: bool,
    tank_blocked: bool,
    over_speed: bool,
    beyond_position: bool,
}

/// One episode's per-tick work (see the module documentation).
#[derive(Debug)]
pub struct EpisodeStepper {
    layout: StepperLayout,
    truth: Truth,
    series: EpisodeSeries,
    flags: Flags,
    /// q and qd as the controller was given them at the last tick (after the encoders' noise).
    q_seen: [f64; 7],
    qd_seen: [f64; 7],
    // per-link /truth values of the worst part, reused
    worst: [Vec<f64>; 5],
    worst_part: Vec<String>,
    message: String,
}

fn read7(s: &[f64], adr: &[usize; 7], what: &str) -> Result<[f64; 7], String> {
    let mut out = [0.0; 7];
    for (i, &a) in adr.iter().enumerate() {
        let x = *s.get(a).ok_or_else(|| format!("{what}: address {a} outside the array"))?;
        if !x.is_finite() {
            return Err(format!("{what}: element {i} is {x}, must be finite"));
        }
        out[i] = x;
    }
    Ok(out)
}

/// The unit quaternion [w, x, y, z] that turns the z axis onto `e` (identity for e = 0: a sphere), as
/// `nscbf.plant._z_to` (MuJoCo's capsule axis is its frame's z).
pub fn z_to(e: [f64; 3]) -> [f64; 4] {
    let norm = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt();
    let u = if norm > 0.0 { [e[0] / norm, e[1] / norm, e[2] / norm] } else { [0.0, 0.0, 1.0] };
    let mut q = [1.0 + u[2], -u[1], u[0], 0.0];
    if q[0] < 1e-9 {
        q = [0.0, 1.0, 0.0, 0.0]; // u = -z: a half turn about x
    }
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    q.map(|x| x / n)
}

impl EpisodeStepper {
    /// A stepper for `ticks` ticks (the series' capacity).
    pub fn new(layout: StepperLayout, ticks: usize) -> Self {
        let truth = Truth::new(&layout.truth);
        let (p, l) = (layout.truth.parts(), layout.truth.links());
        Self {
            series: EpisodeSeries::with_capacity(ticks, p, p * l),
            truth,
            flags: Flags::default(),
            q_seen: [0.0; 7],
            qd_seen: [0.0; 7],
            worst: Default::default(),
            worst_part: vec![String::new(); l],
            message: String::new(),
            layout,
        }
    }

    /// The fixed layout.
    pub fn layout(&self) -> &StepperLayout {
        &self.layout
    }

    /// The series kept since the last take (the runner takes them in chunks and computes the metrics
    /// online, so an episode's memory does not grow with its length).
    pub fn series(&self) -> &EpisodeSeries {
        &self.series
    }

    /// Takes the series kept so far, leaving room for `capacity` more rows.
    pub fn take_series(&mut self, capacity: usize) -> EpisodeSeries {
        let (p, l) = (self.truth.parts, self.truth.links);
        std::mem::replace(&mut self.series, EpisodeSeries::with_capacity(capacity, p, p * l))
    }

    /// The last tick's truth.
    pub fn truth(&self) -> &Truth {
        &self.truth
    }

    /// q and qd the controller was given at the last tick.
    pub fn seen(&self) -> (&[f64; 7], &[f64; 7]) {
        (&self.q_seen, &self.qd_seen)
    }

    /// Moves the parts' mocap bodies onto their segments (centre and the z axis along the segment) and
    /// the reference marker onto the reference, as `Plant.set_parts` and `Plant.set_reference` do.
    pub fn place(
        &self,
        parts: &PartSegments<'_>,
        ref_position: [f64; 3],
        ref_quat: [f64; 4],
        mocap_pos: &mut [f64],
        mocap_quat: &mut [f64],
    ) -> Result<(), String> {
        let mut put = |m: usize, pos: [f64; 3], quat: [f64; 4]| -> Result<(), String> {
            let p = mocap_pos.get_mut(3 * m..3 * m + 3).ok_or_else(|| format!("mocap {m} outside mocap_pos"))?;
            p.copy_from_slice(&pos);
            let q = mocap_quat.get_mut(4 * m..4 * m + 4).ok_or_else(|| format!("mocap {m} outside mocap_quat"))?;
            q.copy_from_slice(&quat);
            Ok(())
        };
        for (j, &m) in self.layout.part_mocaps.iter().enumerate() {
            let (a, b) = (&parts.a[3 * j..3 * j + 3], &parts.b[3 * j..3 * j + 3]);
            if a.iter().chain(b).chain(&parts.va[3 * j..3 * j + 3]).chain(&parts.vb[3 * j..3 * j + 3]).any(|x| !x.is_finite()) {
                return Err(format!("non-finite state of body part {}", self.layout.part_names[j]));
            }
            let centre = [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0, (a[2] + b[2]) / 2.0];
            put(m, centre, z_to([b[0] - a[0], b[1] - a[1], b[2] - a[2]]))?;
        }
        put(self.layout.ref_mocap, ref_position, ref_quat)
    }

    /// Tick `k` (t = k dt) on the state MuJoCo computed in mj_step1; `contacts` are MuJoCo's contact
    /// geom pairs. On `Continue` and `ReflexStop` the torque is in `ctrl`. `Err` is a recording failure.
    #[allow(clippy::too_many_arguments)] // the tick's inputs, each of its own kind
    pub fn tick(
        &mut self,
        k: usize,
        controller: &mut Controller,
        mut recorder: Option<&mut EpisodeRecorder>,
        state: &PlantState<'_>,
        contacts: &[[i32; 2]],
        input: &TickInput<'_>,
        ctrl: &mut [f64],
    ) -> Result<TickOutcome, RecordError> {
        let lay = &self.layout;
        let t = k as f64 * lay.dt;
        let (q_true, qd_true) = match (read7(state.qpos, &lay.qpos_adr, "q"), read7(state.qvel, &lay.dof_adr, "qd")) {
            (Ok(q), Ok(qd)) => (q, qd),
            (Err(e), _) | (_, Err(e)) => return Ok(TickOutcome::ControllerFailed(e)),
        };
        let (mut q, mut qd) = (q_true, qd_true);
        if let Some((nq, nqd)) = &input.encoder_noise {
            for i in 0..7 {
                q[i] += nq[i];
                qd[i] += nqd[i];
            }
        }
        let [w, x, y, z] = input.ref_quat;
        let reference = TaskReference {
            position: Vector3::from(input.ref_position),
            orientation: UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
            linear_velocity: Vector3::from(input.ref_linear_velocity),
            angular_velocity: Vector3::from(input.ref_angular_velocity),
            linear_acceleration: Vector3::from(input.ref_linear_acceleration),
            angular_acceleration: Vector3::from(input.ref_angular_acceleration),
        };
        let control = ControlInput { t, q: q.into(), qd: qd.into(), reference, obstacles: input.obstacles };
        let tau = match controller.step(&control) {
            Ok(tau) => <[f64; 7]>::from(*tau),
            Err(e) => return Ok(TickOutcome::ControllerFailed(e.to_string())),
        };
        self.q_seen = q;
        self.qd_seen = qd;

        self.truth.update(&lay.truth, &state.sim, &input.parts, contacts.iter().copied());
        let tip = lay.tip_body;
        let tip_position = [state.xpos[3 * tip], state.xpos[3 * tip + 1], state.xpos[3 * tip + 2]];
        let tip_quat = [state.xquat[4 * tip], state.xquat[4 * tip + 1], state.xquat[4 * tip + 2], state.xquat[4 * tip + 3]];
        self.keep(controller, &q_true, &qd_true, &tau, tip_position, tip_quat, &input.parts);

        if let Some(rec) = recorder.as_deref_mut() {
            let visuals = k.is_multiple_of(self.layout.visual_every.max(1));
            let iso = Isometry3::from_parts(Translation3::from(reference.position), reference.orientation);
            rec.record_tick(t, controller, &q, &qd, input.obstacles, &iso, visuals)?;
            self.record_truth(rec, t, tip_position, tip_quat, input)?;
            self.log_events(rec, t, controller)?;
        }

        // the Panda's reflexes, on the true joint speeds and positions (the first joint with the largest
        // ratio, or the furthest beyond its limit, is named); each logged where it starts
        let lay = &self.layout;
        let (mut worst, mut ratio) = (0, f64::NEG_INFINITY);
        for (j, v) in qd_true.iter().enumerate() {
            let r = v.abs() / lay.qd_max[j];
            if r > ratio {
                (worst, ratio) = (j, r);
            }
        }
        let over = ratio > 1.0;
        let speed_starts = over && !self.flags.over_speed;
        self.flags.over_speed = over;
        let (mut deepest, mut depth) = (0, 0.0);
        for (j, x) in q_true.iter().enumerate() {
            let d = (lay.q_min[j] - x).max(x - lay.q_max[j]);
            if d > depth {
                (deepest, depth) = (j, d);
            }
        }
        let beyond = depth > 0.0;
        let position_starts = beyond && !self.flags.beyond_position;
        self.flags.beyond_position = beyond;
        let mut reflexes = [None, None];
        if speed_starts {
            reflexes[0] = Some(format!(
                "joint speed limit: {} at {:.3} rad/s exceeds {:.3} rad/s (the Panda's reflex would stop the robot)",
                lay.joint_names[worst],
                qd_true[worst].abs(),
                lay.qd_max[worst]
            ));
        }
        if position_starts {
            reflexes[1] = Some(format!(
                "joint position limit: {} at {:.4} rad is {:.4} rad beyond [{:.4}, {:.4}] (in the mechanical stop; the \
                 Panda's reflex would stop the robot)",
                lay.joint_names[deepest], q_true[deepest], depth, lay.q_min[deepest], lay.q_max[deepest]
            ));
        }
        for msg in reflexes.iter().flatten() {
            let level = if lay.stop_on_reflex { LogLevel::Error } else { LogLevel::Warning };
            if let Some(rec) = recorder.as_deref_mut() {
                rec.recorder().log(t, level, LOG_NAME, msg)?;
            }
            if lay.stop_on_reflex {
                return Ok(TickOutcome::ReflexStop(format!(
                    "t = {t:.3} s: {msg}; plant.reflex = \"stop\" ends the episode"
                )));
            }
        }
        for (j, &x) in tau.iter().enumerate() {
            if !x.is_finite() {
                return Ok(TickOutcome::TorqueRefused(format!("t = {t:.3} s: non-finite torque {tau:?}")));
            }
            if x.abs() > lay.ctrl_max[j] * (1.0 + 1e-12) {
                return Ok(TickOutcome::TorqueRefused(format!(
                    "t = {t:.3} s: torque {x} Nm on {} exceeds its limit {} Nm (the controller must saturate)",
                    lay.joint_names[j], lay.ctrl_max[j]
                )));
            }
        }
        match ctrl.get_mut(..7) {
            Some(c) => c.copy_from_slice(&tau),
            None => return Ok(TickOutcome::TorqueRefused("ctrl: fewer than 7 actuators".into())),
        }
        Ok(TickOutcome::Continue)
    }

    /// Appends the tick's row to the series.
    #[allow(clippy::too_many_arguments)]
    fn keep(
        &mut self,
        controller: &Controller,
        q: &[f64; 7],
        qd: &[f64; 7],
        tau: &[f64; 7],
        tip_position: [f64; 3],
        tip_quat: [f64; 4],
        parts: &PartSegments<'_>,
    ) {
        let tel = controller.telemetry();
        let (nom, saf) = (tel.nominal, tel.safety);
        let s = &mut self.series;
        let tr = &self.truth;
        s.rows += 1;
        s.q.extend_from_slice(q);
        s.qd.extend_from_slice(qd);
        s.tau.extend_from_slice(tau);
        s.tip_position.extend_from_slice(&tip_position);
        s.tip_quat.extend_from_slice(&tip_quat);
        for j in 0..tr.parts {
            for i in 0..3 {
                s.part_position.push((parts.a[3 * j + i] + parts.b[3 * j + i]) / 2.0);
            }
        }
        s.surface.extend_from_slice(&tr.surface);
        s.centre.extend_from_slice(&tr.centre);
        s.closing.extend_from_slice(&tr.closing);
        s.rel_speed.extend_from_slice(&tr.rel_speed);
        s.h.extend_from_slice(&tr.h);
        s.contact_pairs.extend_from_slice(&tr.contacts);
        s.contacts.push(tr.contact_total());
        s.ctrl_h_min.push(saf.h_min);
        s.qp_active.push(saf.qp_active);
        s.qp_infeasible.push(saf.infeasible);
        s.tank.push(saf.tank);
        s.torque_saturated.push(nom.torque_saturated > 0);
        s.rate_limited.push(nom.rate_limited > 0);
        s.speed_guarded.push(nom.speed_guarded > 0);
        s.k_n.push(nom.k_n);
        s.d_n.push(nom.d_n);
        s.dk_n.push(saf.dk_n);
        s.dd_n.push(saf.dd_n);
        s.q_d.extend_from_slice(&nom.q_d);
        s.demanding.push(saf.demanding_rows > 0);
        s.fallback_ticks.push(saf.fallback_ticks);
        s.manipulability.push(nom.manipulability);
    }

    /// /truth: per link, the values of the part with the smallest h there.
    fn record_truth(
        &mut self,
        rec: &mut EpisodeRecorder,
        t: f64,
        tip_position: [f64; 3],
        tip_quat: [f64; 4],
        input: &TickInput<'_>,
    ) -> Result<(), RecordError> {
        let tr = &self.truth;
        let [part_radius, centre, closing, h, sd] = &mut self.worst;
        for v in [&mut *part_radius, &mut *centre, &mut *closing, &mut *h, &mut *sd] {
            v.clear();
        }
        for l in 0..tr.links {
            let p = tr.worst_part(l);
            let i = p * tr.links + l;
            part_radius.push(self.layout.truth.part_radius[p]);
            centre.push(tr.centre[i]);
            closing.push(tr.closing[i]);
            h.push(tr.h[i]);
            sd.push(self.layout.truth.safety_distance[i]);
            if self.worst_part[l] != self.layout.part_names[p] {
                self.worst_part[l].clone_from(&self.layout.part_names[p]);
            }
        }
        let sample = TruthSample {
            link_radius: &self.layout.truth.link_radius,
            part_radius,
            centre,
            closing,
            h,
            part: &self.worst_part,
            safety_distance: sd,
            contacts: tr.contact_total(),
            tip_position,
            tip_quat,
            ref_position: input.ref_position,
            ref_quat: input.ref_quat,
        };
        rec.record_truth(t, &sample)
    }

    /// /log on the QP's activation and infeasibility and on the tank's blocking of the restoration.
    fn log_events(&mut self, rec: &mut EpisodeRecorder, t: f64, controller: &Controller) -> Result<(), RecordError> {
        let tel = controller.telemetry();
        let (nom, saf) = (tel.nominal, tel.safety);
        let log = |rec: &mut EpisodeRecorder, level, msg: &str| rec.recorder().log(t, level, LOG_NAME, msg);
        if saf.qp_active != self.flags.active {
            self.flags.active = saf.qp_active;
            let msg = if saf.qp_active { "QP constraint active" } else { "QP constraint inactive" };
            log(rec, LogLevel::Info, msg)?;
        }
        if saf.infeasible != self.flags.infeasible {
            self.flags.infeasible = saf.infeasible;
            self.message.clear();
            if saf.infeasible {
                self.message.push_str("QP infeasible: fallback ");
                self.message.push_str(saf.fallback.as_str());
            } else {
                self.message.push_str("QP feasible again");
            }
            log(rec, LogLevel::Warning, &self.message)?;
        }
        if saf.tank_cannot_restore != self.flags.tank_blocked {
            self.flags.tank_blocked = saf.tank_cannot_restore;
            if saf.tank_cannot_restore {
                let msg = format!(
                    "the energy tank ({:.3} J) cannot pay for restoring the null-space stiffness (k = {:.3} of {:.3} Nm/rad)",
                    saf.tank, saf.k_applied, nom.k_n
                );
                log(rec, LogLevel::Warning, &msg)?;
            } else {
                log(rec, LogLevel::Info, "the tank pays for the stiffness restoration again")?;
            }
        }
        Ok(())
    }
}
