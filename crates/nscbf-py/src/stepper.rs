//! `nscbf._native.EpisodeStepper` over `nscbf_record::stepper::EpisodeStepper`: one call per control
//! tick, reading MuJoCo's arrays in place (numpy views on MjData, taken once) and writing `ctrl` and the
//! mocap poses in place. This wrapper only borrows arrays and converts the outcome.

use numpy::ndarray::Axis;
use numpy::{
    IntoPyArray, PyArray1, PyArrayDyn, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use nscbf_control::Obstacle;
use nscbf_record::stepper::{EpisodeStepper, PlantState, StepperLayout, TickInput, TickOutcome};
use nscbf_record::truth::{PartSegments, SimState, Truth, TruthLayout};

use crate::controller::PyController;
use crate::error::{guard, record_error, value_error};
use crate::recorder::PyRecorder;

type Array = Py<PyArrayDyn<f64>>;
/// Rows the series are first sized for (the runner takes them in chunks of about this many ticks).
const SERIES_CHUNK: usize = 4096;
/// A numpy float64 vector returned to Python.
type Vector<'py> = Bound<'py, PyArray1<f64>>;

/// MjData's arrays the tick reads and writes (views on MuJoCo's memory, valid while `data` lives).
struct MujocoArrays {
    data: Py<PyAny>,
    qpos: Array,
    qvel: Array,
    xpos: Array,
    xquat: Array,
    geom_xpos: Array,
    geom_xmat: Array,
    cvel: Array,
    subtree_com: Array,
    ctrl: Array,
    mocap_pos: Array,
    mocap_quat: Array,
}

/// A run of the episode's scripted per-tick inputs (row i: tick k0 + i).
struct Inputs {
    k0: usize,
    ref_position: Array,
    ref_quat: Array,
    ref_linear_velocity: Array,
    ref_angular_velocity: Array,
    ref_linear_acceleration: Array,
    ref_angular_acceleration: Array,
    part_a: Array,
    part_b: Array,
    part_va: Array,
    part_vb: Array,
    obstacles: Array,
    encoder_noise: Option<(Array, Array)>,
}

/// One episode's control ticks (see the stub python/nscbf/_native.pyi).
#[pyclass(name = "EpisodeStepper", module = "nscbf._native", unsendable)]
pub(crate) struct PyEpisodeStepper {
    core: EpisodeStepper,
    controller: Py<PyController>,
    recorder: Option<Py<PyRecorder>>,
    mujoco: MujocoArrays,
    /// The current run of per-tick inputs (set_inputs); None before the first.
    inputs: Option<Inputs>,
    ticks: usize,
    // reused per tick
    obstacles: Vec<Obstacle>,
    contacts: Vec<[i32; 2]>,
    /// The parts' segment ends and velocities of a tick (a, b, va, vb; 3 per part), reused every tick.
    part_buf: [Vec<f64>; 4],
}

fn array(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Array> {
    let a = obj
        .cast::<PyArrayDyn<f64>>()
        .map_err(|_| value_error(format!("{name}: expected a float64 array")))?;
    Ok(a.clone().unbind())
}

/// One of MjData's arrays, read and written in place as a flat slice: it must be C-contiguous.
fn attr(data: &Bound<'_, PyAny>, name: &str) -> PyResult<Array> {
    let a = array(&data.getattr(name)?, &format!("data.{name}"))?;
    if !a.bind(data.py()).is_c_contiguous() {
        return Err(value_error(format!("data.{name}: must be C-contiguous")));
    }
    Ok(a)
}

/// Row `k` of a per-tick array (N, ...) as a flat slice copy into `out`.
fn row_into(py: Python<'_>, a: &Array, k: usize, out: &mut [f64], name: &str) -> PyResult<()> {
    let r = a.bind(py).readonly();
    let view = r.as_array();
    if view.shape().first().is_none_or(|&n| k >= n) {
        return Err(value_error(format!("{name}: no row {k}")));
    }
    let row = view.index_axis(Axis(0), k);
    if row.len() != out.len() {
        return Err(value_error(format!("{name}: rows of {} values, expected {}", row.len(), out.len())));
    }
    for (o, x) in out.iter_mut().zip(row.iter()) {
        *o = *x;
    }
    Ok(())
}

fn fixed<const N: usize>(py: Python<'_>, a: &Array, k: usize, name: &str) -> PyResult<[f64; N]> {
    let mut out = [0.0; N];
    row_into(py, a, k, &mut out, name)?;
    Ok(out)
}

/// Borrows of the four arrays of the truth, for one tick.
struct SimViews<'py>([numpy::PyReadonlyArrayDyn<'py, f64>; 4]);

impl<'py> SimViews<'py> {
    fn new(py: Python<'py>, geom_xpos: &Array, geom_xmat: &Array, cvel: &Array, subtree_com: &Array) -> Self {
        Self([geom_xpos, geom_xmat, cvel, subtree_com].map(|a| a.bind(py).readonly()))
    }

    fn state(&self) -> PyResult<SimState<'_>> {
        let [gx, gm, cv, sc] = &self.0;
        Ok(SimState { geom_xpos: gx.as_slice()?, geom_xmat: gm.as_slice()?, cvel: cv.as_slice()?, subtree_com: sc.as_slice()? })
    }
}

/// MuJoCo's contact list of the current step as geom pairs, into `out`.
fn contacts_into(data: &Bound<'_, PyAny>, out: &mut Vec<[i32; 2]>) -> PyResult<()> {
    out.clear();
    let ncon: usize = data.getattr("ncon")?.extract()?;
    if ncon > 0 {
        let geoms = data.getattr("contact")?.getattr("geom")?;
        let geoms: PyReadonlyArray2<'_, i32> = geoms.extract()?;
        for r in geoms.as_array().outer_iter() {
            out.push([r[0], r[1]]);
        }
    }
    Ok(())
}

impl Inputs {
    fn new(
        k0: usize,
        reference: [&Bound<'_, PyAny>; 6],
        parts: [&Bound<'_, PyAny>; 4],
        obstacles: &Bound<'_, PyAny>,
        encoder_noise: Option<(Bound<'_, PyAny>, Bound<'_, PyAny>)>,
    ) -> PyResult<Self> {
        let [rp, rq, rl, ra, rla, raa] = reference;
        let [pa, pb, pva, pvb] = parts;
        Ok(Self {
            k0,
            ref_position: array(rp, "ref_position")?,
            ref_quat: array(rq, "ref_quat")?,
            ref_linear_velocity: array(rl, "ref_linear_velocity")?,
            ref_angular_velocity: array(ra, "ref_angular_velocity")?,
            ref_linear_acceleration: array(rla, "ref_linear_acceleration")?,
            ref_angular_acceleration: array(raa, "ref_angular_acceleration")?,
            part_a: array(pa, "part_a")?,
            part_b: array(pb, "part_b")?,
            part_va: array(pva, "part_va")?,
            part_vb: array(pvb, "part_vb")?,
            obstacles: array(obstacles, "obstacles")?,
            encoder_noise: match encoder_noise {
                Some((q, qd)) => Some((array(&q, "encoder_noise[0]")?, array(&qd, "encoder_noise[1]")?)),
                None => None,
            },
        })
    }

    /// The row of tick k, or an error naming the tick when the run does not hold it.
    fn row(&self, k: usize) -> PyResult<usize> {
        k.checked_sub(self.k0).ok_or_else(|| value_error(format!("tick {k} is before this run of inputs (k0 = {})", self.k0)))
    }
}

fn usize7(v: Vec<usize>, name: &str) -> PyResult<[usize; 7]> {
    v.try_into().map_err(|v: Vec<usize>| value_error(format!("{name}: expected 7 entries, got {}", v.len())))
}

fn f64x7(v: Vec<f64>, name: &str) -> PyResult<[f64; 7]> {
    v.try_into().map_err(|v: Vec<f64>| value_error(format!("{name}: expected 7 entries, got {}", v.len())))
}

fn outcome(o: TickOutcome) -> Option<(&'static str, String)> {
    match o {
        TickOutcome::Continue => None,
        TickOutcome::ControllerFailed(m) => Some(("controller", m)),
        TickOutcome::TorqueRefused(m) => Some(("torque", m)),
        TickOutcome::ReflexStop(m) => Some(("reflex", m)),
    }
}

impl PyEpisodeStepper {
    fn inputs(&self) -> PyResult<&Inputs> {
        self.inputs.as_ref().ok_or_else(|| value_error("EpisodeStepper: set_inputs first"))
    }

    /// The parts' segments of tick k into `buf` (a, b, va, vb, each P x 3).
    fn parts_into(&self, py: Python<'_>, k: usize, buf: &mut [Vec<f64>; 4]) -> PyResult<()> {
        let i = self.inputs()?;
        let k = i.row(k)?;
        for (a, (out, name)) in [&i.part_a, &i.part_b, &i.part_va, &i.part_vb]
            .into_iter()
            .zip(buf.iter_mut().zip(["part_a", "part_b", "part_va", "part_vb"]))
        {
            row_into(py, a, k, out, name)?;
        }
        Ok(())
    }

    fn place(&self, py: Python<'_>, k: usize, buf: &mut [Vec<f64>; 4]) -> PyResult<Option<String>> {
        self.parts_into(py, k, buf)?;
        let segments = PartSegments { a: &buf[0], b: &buf[1], va: &buf[2], vb: &buf[3] };
        let inputs = self.inputs()?;
        let row = inputs.row(k)?;
        let ref_position = fixed::<3>(py, &inputs.ref_position, row, "ref_position")?;
        let ref_quat = fixed::<4>(py, &inputs.ref_quat, row, "ref_quat")?;
        let mut pos = self.mujoco.mocap_pos.bind(py).readwrite();
        let mut quat = self.mujoco.mocap_quat.bind(py).readwrite();
        let (pos, quat) = (pos.as_slice_mut()?, quat.as_slice_mut()?);
        let t = k as f64 * self.core.layout().dt;
        Ok(self.core.place(&segments, ref_position, ref_quat, pos, quat).err().map(|e| format!("t = {t:.3} s: {e}")))
    }
}

#[pymethods]
impl PyEpisodeStepper {
    #[new]
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (controller, recorder, data, *, ticks, dt, qpos_adr, dof_adr, ctrl_max, qd_max, q_min, q_max, joint_names,
                        stop_on_reflex, tip_body, part_mocaps, ref_mocap, part_names, visual_every, truth,
                        safety_distance, a_br))]
    fn new(
        py: Python<'_>,
        controller: Py<PyController>,
        recorder: Option<Py<PyRecorder>>,
        data: Bound<'_, PyAny>,
        ticks: usize,
        dt: f64,
        qpos_adr: Vec<usize>,
        dof_adr: Vec<usize>,
        ctrl_max: Vec<f64>,
        qd_max: Vec<f64>,
        q_min: Vec<f64>,
        q_max: Vec<f64>,
        joint_names: Vec<String>,
        stop_on_reflex: bool,
        tip_body: usize,
        part_mocaps: Vec<usize>,
        ref_mocap: usize,
        part_names: Vec<String>,
        visual_every: usize,
        truth: PyRef<'_, PyGroundTruth>,
        safety_distance: Vec<f64>,
        a_br: f64,
    ) -> PyResult<Self> {
        if joint_names.len() != 7 || part_names.len() != part_mocaps.len() {
            return Err(value_error("joint_names: 7 names; part_names: one per part mocap"));
        }
        let mujoco = MujocoArrays {
            qpos: attr(&data, "qpos")?,
            qvel: attr(&data, "qvel")?,
            xpos: attr(&data, "xpos")?,
            xquat: attr(&data, "xquat")?,
            geom_xpos: attr(&data, "geom_xpos")?,
            geom_xmat: attr(&data, "geom_xmat")?,
            cvel: attr(&data, "cvel")?,
            subtree_com: attr(&data, "subtree_com")?,
            ctrl: attr(&data, "ctrl")?,
            mocap_pos: attr(&data, "mocap_pos")?,
            mocap_quat: attr(&data, "mocap_quat")?,
            data: data.unbind(),
        };
        let layout = StepperLayout {
            qpos_adr: usize7(qpos_adr, "qpos_adr")?,
            dof_adr: usize7(dof_adr, "dof_adr")?,
            ctrl_max: f64x7(ctrl_max, "ctrl_max")?,
            qd_max: f64x7(qd_max, "qd_max")?,
            q_min: f64x7(q_min, "q_min")?,
            q_max: f64x7(q_max, "q_max")?,
            joint_names,
            stop_on_reflex,
            tip_body,
            part_mocaps,
            ref_mocap,
            part_names,
            visual_every,
            dt,
            truth: TruthLayout { safety_distance, a_br, ..truth.layout.clone() },
        };
        {
            let ro = |a: &Array| a.bind(py).readonly();
            let views = SimViews::new(py, &mujoco.geom_xpos, &mujoco.geom_xmat, &mujoco.cvel, &mujoco.subtree_com);
            let sim = views.state()?;
            check_truth_layout(&layout.truth, &sim)?;
            let nbody = sim.cvel.len() / 6;
            let (xp, xq) = (ro(&mujoco.xpos), ro(&mujoco.xquat));
            if tip_body >= nbody || xp.len() != 3 * nbody || xq.len() != 4 * nbody {
                return Err(value_error(format!("tip_body: {tip_body} is not a body of the model")));
            }
        }
        Ok(Self {
            core: EpisodeStepper::new(layout, ticks.min(SERIES_CHUNK)),
            controller,
            recorder,
            mujoco,
            inputs: None,
            ticks,
            obstacles: Vec::new(),
            contacts: Vec::new(),
            part_buf: Default::default(),
        })
    }

    /// Moves the parts' mocaps and the reference marker to tick k (before the first mj_step1; `tick`
    /// places the next tick itself). Returns an error message for a non-finite part state, else None.
    fn place_tick(&self, py: Python<'_>, k: usize) -> PyResult<Option<String>> {
        let mut buf: [Vec<f64>; 4] = Default::default();
        let n = 3 * self.core.layout().part_mocaps.len();
        for b in &mut buf {
            b.resize(n, 0.0);
        }
        self.place(py, k, &mut buf)
    }

    /// Tick k on the state of MuJoCo's mj_step1: controller, truth, series, recording, /log events, the
    /// torque into data.ctrl, and the next tick's mocaps. None to integrate, or (kind, message) with kind
    /// "controller" (nothing of the tick kept), "torque", "reflex" or "plant" (the tick is kept).
    fn tick(&mut self, py: Python<'_>, k: usize) -> PyResult<Option<(&'static str, String)>> {
        let n = 3 * self.core.layout().part_mocaps.len();
        let mut buf = std::mem::take(&mut self.part_buf); // reused: put back after the tick
        for b in &mut buf {
            b.resize(n, 0.0); // allocates at the first tick only (and after a tick that failed)
        }
        self.parts_into(py, k, &mut buf)?;
        let mut obstacles = std::mem::take(&mut self.obstacles); // reused: put back after the tick
        let inputs = self.inputs()?;
        let row = inputs.row(k)?;
        // obstacle rows of tick k
        {
            let o = inputs.obstacles.bind(py).readonly();
            let view = o.as_array();
            // spheres (N, M, 7) or capsules (N, M, 13): nscbf_control::Obstacle::from_row
            let cols = if view.ndim() == 3 { view.shape()[2] } else { 0 };
            if (cols != 7 && cols != 13) || row >= view.shape()[0] {
                return Err(value_error(format!("obstacles: expected (N, M, 7) or (N, M, 13) with a row for tick {k}")));
            }
            obstacles.clear();
            for (i, r) in view.index_axis(Axis(0), row).outer_iter().enumerate() {
                if r.iter().any(|x| !x.is_finite()) || r[6] < 0.0 {
                    return Err(value_error(format!("obstacles: tick {k}, row {i} is not finite or has a radius < 0")));
                }
                let mut values = [0.0; 13];
                values.iter_mut().zip(r.iter()).for_each(|(d, s)| *d = *s);
                obstacles.extend(Obstacle::from_row(&values[..cols]));
            }
        }
        let noise = match &inputs.encoder_noise {
            Some((nq, nqd)) => Some((fixed::<7>(py, nq, row, "encoder_noise")?, fixed::<7>(py, nqd, row, "encoder_noise")?)),
            None => None,
        };
        let input = TickInput {
            ref_position: fixed::<3>(py, &inputs.ref_position, row, "ref_position")?,
            ref_quat: fixed::<4>(py, &inputs.ref_quat, row, "ref_quat")?,
            ref_linear_velocity: fixed::<3>(py, &inputs.ref_linear_velocity, row, "ref_linear_velocity")?,
            ref_angular_velocity: fixed::<3>(py, &inputs.ref_angular_velocity, row, "ref_angular_velocity")?,
            ref_linear_acceleration: fixed::<3>(py, &inputs.ref_linear_acceleration, row, "ref_linear_acceleration")?,
            ref_angular_acceleration: fixed::<3>(py, &inputs.ref_angular_acceleration, row, "ref_angular_acceleration")?,
            obstacles: &obstacles,
            encoder_noise: noise,
            parts: PartSegments { a: &buf[0], b: &buf[1], va: &buf[2], vb: &buf[3] },
        };
        contacts_into(self.mujoco.data.bind(py), &mut self.contacts)?;
        let m = &self.mujoco;
        let ro = |a: &Array| a.bind(py).readonly();
        let (qpos, qvel, xpos, xquat) = (ro(&m.qpos), ro(&m.qvel), ro(&m.xpos), ro(&m.xquat));
        let sim = SimViews::new(py, &m.geom_xpos, &m.geom_xmat, &m.cvel, &m.subtree_com);
        let state = PlantState {
            qpos: qpos.as_slice()?,
            qvel: qvel.as_slice()?,
            xpos: xpos.as_slice()?,
            xquat: xquat.as_slice()?,
            sim: sim.state()?,
        };
        let mut ctrl = m.ctrl.bind(py).readwrite();
        let mut controller = self.controller.bind(py).borrow_mut();
        let mut recorder = self.recorder.as_ref().map(|r| r.bind(py).borrow_mut());
        let rec = match recorder.as_mut() {
            Some(r) => Some(r.open()?),
            None => None,
        };
        let Self { core, contacts, .. } = self;
        let result = guard(|| {
            core.tick(k, controller.inner_mut(), rec, &state, contacts, &input, ctrl.as_slice_mut()?).map_err(record_error)
        })?;
        drop((ctrl, controller, recorder, qpos, qvel, xpos, xquat, sim));
        self.obstacles = obstacles;
        let placed = if result == TickOutcome::Continue && k + 1 < self.ticks { self.place(py, k + 1, &mut buf) } else { Ok(None) };
        self.part_buf = buf;
        if let Some(e) = placed? {
            return Ok(Some(("plant", e)));
        }
        Ok(outcome(result))
    }

    /// The next run of inputs: rows for ticks k0, k0 + 1, ... (the arrays as the constructor's).
    #[pyo3(signature = (*, k0, ref_position, ref_quat, ref_linear_velocity, ref_angular_velocity,
                        ref_linear_acceleration, ref_angular_acceleration, part_a, part_b,
                        part_va, part_vb, obstacles, encoder_noise=None))]
    #[allow(clippy::too_many_arguments)]
    fn set_inputs(
        &mut self,
        k0: usize,
        ref_position: Bound<'_, PyAny>,
        ref_quat: Bound<'_, PyAny>,
        ref_linear_velocity: Bound<'_, PyAny>,
        ref_angular_velocity: Bound<'_, PyAny>,
        ref_linear_acceleration: Bound<'_, PyAny>,
        ref_angular_acceleration: Bound<'_, PyAny>,
        part_a: Bound<'_, PyAny>,
        part_b: Bound<'_, PyAny>,
        part_va: Bound<'_, PyAny>,
        part_vb: Bound<'_, PyAny>,
        obstacles: Bound<'_, PyAny>,
        encoder_noise: Option<(Bound<'_, PyAny>, Bound<'_, PyAny>)>,
    ) -> PyResult<()> {
        self.inputs = Some(Inputs::new(
            k0,
            [&ref_position, &ref_quat, &ref_linear_velocity, &ref_angular_velocity, &ref_linear_acceleration, &ref_angular_acceleration],
            [&part_a, &part_b, &part_va, &part_vb],
            &obstacles,
            encoder_noise,
        )?);
        Ok(())
    }

    /// Per body part, the smallest truth h over the links at the last tick.
    fn part_h_min(&self) -> Vec<f64> {
        let tr = self.core.truth();
        (0..tr.parts).map(|p| tr.h[p * tr.links..(p + 1) * tr.links].iter().copied().fold(f64::INFINITY, f64::min)).collect()
    }

    /// q, qd as the controller was given them at the last tick, and the torque it commanded.
    fn last_step<'py>(&self, py: Python<'py>) -> (Vector<'py>, Vector<'py>, Vector<'py>) {
        let (q, qd) = self.core.seen();
        let tau = self.controller.bind(py).borrow().inner().telemetry().nominal.tau;
        (PyArray1::from_slice(py, q), PyArray1::from_slice(py, qd), PyArray1::from_slice(py, &tau))
    }

    /// The series kept since the last call (moved out, not copied) as numpy arrays, keyed and shaped as
    /// `nscbf.metrics` reads them; room is left for `capacity` more rows.
    #[pyo3(signature = (capacity=0))]
    fn take_series<'py>(&mut self, py: Python<'py>, capacity: usize) -> PyResult<Bound<'py, PyDict>> {
        let (p, l) = (self.core.truth().parts, self.core.truth().links);
        let s = self.core.take_series(capacity);
        let n = s.rows;
        let out = PyDict::new(py);
        for (key, v, shape) in [
            ("q", s.q, vec![n, 7]),
            ("qd", s.qd, vec![n, 7]),
            ("tau", s.tau, vec![n, 7]),
            ("tip_position", s.tip_position, vec![n, 3]),
            ("tip_quat", s.tip_quat, vec![n, 4]),
            ("part_position", s.part_position, vec![n, p, 3]),
            ("surface", s.surface, vec![n, p, l]),
            ("centre", s.centre, vec![n, p, l]),
            ("closing", s.closing, vec![n, p, l]),
            ("rel_speed", s.rel_speed, vec![n, p, l]),
            ("h", s.h, vec![n, p, l]),
            ("ctrl_h_min", s.ctrl_h_min, vec![n]),
            ("tank", s.tank, vec![n]),
            ("k_n", s.k_n, vec![n]),
            ("d_n", s.d_n, vec![n]),
            ("dk_n", s.dk_n, vec![n]),
            ("dd_n", s.dd_n, vec![n]),
            ("q_d", s.q_d, vec![n, 7]),
            ("manipulability", s.manipulability, vec![n]),
        ] {
            out.set_item(key, v.into_pyarray(py).reshape(shape)?)?;
        }
        for (key, v) in [
            ("qp_active", s.qp_active),
            ("qp_infeasible", s.qp_infeasible),
            ("torque_saturated", s.torque_saturated),
            ("rate_limited", s.rate_limited),
            ("speed_guarded", s.speed_guarded),
            ("demanding", s.demanding),
        ] {
            out.set_item(key, v.into_pyarray(py))?;
        }
        let pairs: Vec<i16> = s.contact_pairs.iter().map(|&c| i16::try_from(c).unwrap_or(i16::MAX)).collect();
        out.set_item("contact_pairs", pairs.into_pyarray(py).reshape(vec![n, p, l])?)?;
        let contacts: Vec<i64> = s.contacts.iter().map(|&c| i64::from(c)).collect();
        out.set_item("contacts", contacts.into_pyarray(py))?;
        let fallback: Vec<i64> = s.fallback_ticks.iter().map(|&c| i64::try_from(c).unwrap_or(i64::MAX)).collect();
        out.set_item("fallback_ticks", fallback.into_pyarray(py))?;
        Ok(out)
    }
}

fn check_truth_layout(layout: &TruthLayout, sim: &SimState<'_>) -> PyResult<()> {
    let zeros = vec![0.0; 3 * layout.parts()];
    let parts = PartSegments { a: &zeros, b: &zeros, va: &zeros, vb: &zeros };
    layout.check(sim, &parts).map_err(|e| value_error(format!("truth layout: {e}")))
}

/// The ground truth alone at MuJoCo's current state (`Plant.truth`): the same computation as the
/// stepper's, for tests and tools.
#[pyclass(name = "GroundTruth", module = "nscbf._native", unsendable)]
pub(crate) struct PyGroundTruth {
    data: Py<PyAny>,
    sim: [Array; 4],
    layout: TruthLayout,
    truth: Truth,
    contacts: Vec<[i32; 2]>,
}

#[pymethods]
impl PyGroundTruth {
    #[new]
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (data, *, link_geoms, link_bodies, link_roots, link_half, link_radius, part_radius, geom_part,
                        geom_link))]
    fn new(
        py: Python<'_>,
        data: Bound<'_, PyAny>,
        link_geoms: Vec<usize>,
        link_bodies: Vec<usize>,
        link_roots: Vec<usize>,
        link_half: Vec<f64>,
        link_radius: Vec<f64>,
        part_radius: Vec<f64>,
        geom_part: Vec<i32>,
        geom_link: Vec<i32>,
    ) -> PyResult<Self> {
        let sim = [attr(&data, "geom_xpos")?, attr(&data, "geom_xmat")?, attr(&data, "cvel")?, attr(&data, "subtree_com")?];
        let pairs = part_radius.len() * link_geoms.len();
        // h is not asked of this one: D_s = 0, a_br = 1
        let layout = TruthLayout {
            link_geoms, link_bodies, link_roots, link_half, link_radius, part_radius,
            safety_distance: vec![0.0; pairs], geom_part, geom_link, a_br: 1.0,
        };
        let [gx, gm, cv, sc] = &sim;
        check_truth_layout(&layout, &SimViews::new(py, gx, gm, cv, sc).state()?)?;
        Ok(Self { truth: Truth::new(&layout), data: data.unbind(), sim, layout, contacts: Vec::new() })
    }

    /// Per (part, link) pair (P, L): centre, surface, closing, rel_speed, contacts; point (P, L, 3), at
    /// the parts' segments a, b (P, 3) moving with va, vb.
    fn compute<'py>(
        &mut self,
        py: Python<'py>,
        a: Bound<'py, PyAny>,
        b: Bound<'py, PyAny>,
        va: Bound<'py, PyAny>,
        vb: Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let (p, l) = (self.layout.parts(), self.layout.links());
        let mut seg: [Vec<f64>; 4] = Default::default();
        for ((out, obj), name) in seg.iter_mut().zip([&a, &b, &va, &vb]).zip(["a", "b", "va", "vb"]) {
            let arr = array(obj, name)?;
            let r = arr.bind(py).readonly();
            if r.len() != 3 * p {
                return Err(value_error(format!("{name}: expected ({p}, 3)")));
            }
            out.extend(r.as_array().iter());
        }
        contacts_into(self.data.bind(py), &mut self.contacts)?;
        let [gx, gm, cv, sc] = &self.sim;
        let views = SimViews::new(py, gx, gm, cv, sc);
        let parts = PartSegments { a: &seg[0], b: &seg[1], va: &seg[2], vb: &seg[3] };
        self.truth.update(&self.layout, &views.state()?, &parts, self.contacts.iter().copied());
        let out = PyDict::new(py);
        let tr = &self.truth;
        for (key, v) in [("centre", &tr.centre), ("surface", &tr.surface), ("closing", &tr.closing), ("rel_speed", &tr.rel_speed)] {
            out.set_item(key, v.clone().into_pyarray(py).reshape(vec![p, l])?)?;
        }
        out.set_item("point", tr.point.clone().into_pyarray(py).reshape(vec![p, l, 3])?)?;
        let contacts: Vec<i64> = tr.contacts.iter().map(|&c| i64::from(c)).collect();
        out.set_item("contacts", contacts.into_pyarray(py).reshape(vec![p, l])?)?;
        Ok(out)
    }
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyEpisodeStepper>()?;
    m.add_class::<PyGroundTruth>()
}
