//! Fuzzing the control tick (proptest, stable toolchain): on arbitrary floats (state, reference, obstacles,
//! settings) the controller never panics and every torque it returns is finite, within the saturation
//! limits and within the torque-rate limit of the previous command; bad input is an error instead.
//! `make test` runs the default 256 cases per property; `make fuzz` sets PROPTEST_CASES for a long run.

use std::path::Path;
use std::sync::{Arc, OnceLock};

use nalgebra::{UnitQuaternion, Vector3};
use nscbf_control::{ControlInput, Controller, ControllerSettings, Obstacle, TaskReference, Variant};
use nscbf_model::{RobotData, RobotModel, Vec7};
use proptest::prelude::*;

fn panda() -> Arc<RobotModel> {
    static MODEL: OnceLock<Arc<RobotModel>> = OnceLock::new();
    MODEL
        .get_or_init(|| {
            let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/panda.urdf");
            match RobotModel::from_urdf_file(&path, "panda_hand_tcp") {
                Ok(m) => Arc::new(m),
                Err(e) => panic!("models/panda.urdf must load: {e}"),
            }
        })
        .clone()
}

const DT: f64 = 1e-3;

/// A float that is mostly plausible (uniform in `range`) and sometimes anything at all: huge, tiny,
/// subnormal, infinite or NaN.
fn float(lo: f64, hi: f64) -> impl Strategy<Value = f64> {
    prop_oneof![8 => lo..hi, 1 => any::<f64>(), 1 => prop_oneof![Just(f64::NAN), Just(f64::INFINITY), Just(-1e308), Just(5e-324), Just(1e154)]]
}

fn vec3(lo: f64, hi: f64) -> impl Strategy<Value = Vector3<f64>> {
    [float(lo, hi), float(lo, hi), float(lo, hi)].prop_map(Vector3::from)
}

fn vec7(lo: f64, hi: f64) -> impl Strategy<Value = Vec7> {
    prop::array::uniform7(float(lo, hi)).prop_map(Vec7::from)
}

/// One tick's inputs: q around the joint range, qd up to a few rad/s, a reference around the workspace,
/// 0..3 obstacle points around the arm.
#[derive(Debug, Clone)]
struct Tick {
    q: Vec7,
    qd: Vec7,
    position: Vector3<f64>,
    rpy: Vector3<f64>,
    linear_velocity: Vector3<f64>,
    angular_velocity: Vector3<f64>,
    obstacles: Vec<(Vector3<f64>, Vector3<f64>, f64)>,
}

fn tick() -> impl Strategy<Value = Tick> {
    (
        vec7(-3.2, 3.9),
        vec7(-3.0, 3.0),
        vec3(-1.0, 1.0),
        vec3(-4.0, 4.0),
        vec3(-2.0, 2.0),
        vec3(-4.0, 4.0),
        prop::collection::vec((vec3(-1.0, 1.5), vec3(-2.0, 2.0), float(0.0, 0.3)), 0..3),
    )
        .prop_map(|(q, qd, position, rpy, linear_velocity, angular_velocity, obstacles)| Tick {
            q,
            qd,
            position,
            rpy,
            linear_velocity,
            angular_velocity,
            obstacles,
        })
}

fn variant() -> impl Strategy<Value = Variant> {
    prop_oneof![Just(Variant::NsQp), Just(Variant::NoQp), Just(Variant::NoNs)]
}

/// Steps `c` through `ticks` and checks every torque it returns against the limits.
fn run_ticks(c: &mut Controller, ticks: &[Tick]) -> Result<(), TestCaseError> {
    let model = c.model().clone();
    let limit = model.tau_max() * c.settings().torque_limit_scale();
    let max_step = c.settings().torque_rate_limit() * c.dt();
    let mut obstacles = Vec::with_capacity(4);
    for (k, tk) in ticks.iter().enumerate() {
        let previous = *c.torque();
        obstacles.clear();
        obstacles.extend(tk.obstacles.iter().map(|&(position, velocity, radius)| Obstacle::sphere(position, velocity, radius)));
        let reference = TaskReference {
            position: tk.position,
            orientation: UnitQuaternion::from_euler_angles(tk.rpy.x, tk.rpy.y, tk.rpy.z),
            linear_velocity: tk.linear_velocity,
            angular_velocity: tk.angular_velocity,
            linear_acceleration: tk.linear_velocity * 10.0,
            angular_acceleration: tk.angular_velocity * 10.0,
        };
        let input = ControlInput { t: k as f64 * DT, q: tk.q, qd: tk.qd, reference, obstacles: &obstacles };
        if let Ok(tau) = c.step(&input) {
            for j in 0..7 {
                prop_assert!(tau[j].is_finite(), "tick {k}: tau[{j}] = {}", tau[j]);
                prop_assert!(tau[j].abs() <= limit[j] * (1.0 + 1e-12), "tick {k}: tau[{j}] = {} over {}", tau[j], limit[j]);
                prop_assert!((tau[j] - previous[j]).abs() <= max_step * (1.0 + 1e-9) + 1e-12,
                    "tick {k}: tau[{j}] jumps {} -> {} (rate limit {max_step} per tick)", previous[j], tau[j]);
            }
        }
    }
    Ok(())
}

/// A start configuration: q_mid plus up to 1 rad, clamped into the limits (reset may still refuse a
/// singular one, which the properties accept).
fn start(model: &RobotModel, offset: &[f64; 7]) -> Vec7 {
    let (lo, hi) = (model.q_min(), model.q_max());
    Vec7::from_fn(|i, _| (model.q_mid()[i] + offset[i]).clamp(lo[i], hi[i]))
}

/// Settings keys a scenario can set, with a float each (arbitrary: most are refused, the rest must run).
const FLOAT_KEYS: &[&str] = &[
    "nullspace_stiffness", "nullspace_damping", "torque_limit_scale", "torque_rate_limit",
    "safety.a_br", "safety.gamma", "safety.omega", "safety.margin", "safety.obstacle_accel_bound",
    "safety.sqrt_floor", "safety.activation_h", "safety.activation_distance", "safety.alpha_fraction",
    "safety.k_c", "safety.eps_k", "safety.eps_d", "safety.k_max", "safety.d_max", "safety.damping_step_limit",
    "safety.z_rate_share", "safety.beta", "safety.slack_weight", "safety.fallback_min_gain", "safety.tank.initial", "safety.tank.delta",
    "safety.tank.max", "q_desired.tolerance", "q_desired.step_limit", "q_desired.limit_margin",
];

fn settings_json(values: &[(usize, f64)], variant: Variant) -> String {
    let mut root = serde_json::json!({ "variant": variant.as_str() });
    for &(k, x) in values {
        let key = FLOAT_KEYS[k % FLOAT_KEYS.len()];
        let parts: Vec<&str> = key.split('.').collect();
        let mut node = &mut root;
        for p in &parts[..parts.len() - 1] {
            node = &mut node[*p]; // creates the sub-table
        }
        // JSON has no NaN/inf: those go as null, like the recorded settings do
        node[parts[parts.len() - 1]] = serde_json::Number::from_f64(x).map_or(serde_json::Value::Null, Into::into);
    }
    root.to_string()
}

proptest! {
    #[test]
    fn tick_on_arbitrary_floats_gives_limited_finite_torque(
        variant in variant(),
        offset in prop::array::uniform7(-1.0..1.0f64),
        ticks in prop::collection::vec(tick(), 1..12),
    ) {
        let settings = ControllerSettings::builder().variant(variant).build().map_err(|e| TestCaseError::fail(e.to_string()))?;
        let mut c = Controller::new(panda(), settings, DT).map_err(|e| TestCaseError::fail(e.to_string()))?;
        if c.reset(&start(&panda(), &offset)).is_ok() {
            run_ticks(&mut c, &ticks)?;
        }
    }

    #[test]
    fn tick_near_a_steady_state_succeeds_and_stays_limited(
        variant in variant(),
        offset in prop::array::uniform7(-0.8..0.8f64),
        head in prop::array::uniform3(-0.6..0.6f64),
        steps in 1usize..30,
    ) {
        // Plausible, finite inputs everywhere: the tick must succeed, not only stay finite.
        let settings = ControllerSettings::builder().variant(variant).build().map_err(|e| TestCaseError::fail(e.to_string()))?;
        let model = panda();
        let mut c = Controller::new(model.clone(), settings, DT).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let q = start(&model, &offset);
        prop_assume!(c.reset(&q).is_ok());
        let mut data = RobotData::new(&model);
        model.update_kinematics(&mut data, &q);
        let reference = TaskReference::fixed(&data.tip_pose);
        let obstacles = [Obstacle::sphere(Vector3::from(head) + Vector3::new(0.3, 0.0, 0.5), Vector3::new(0.0, 0.0, -0.3), 0.15)];
        for k in 0..steps {
            let input = ControlInput { t: k as f64 * DT, q, qd: Vec7::zeros(), reference, obstacles: &obstacles };
            let tau = c.step(&input).map_err(|e| TestCaseError::fail(format!("tick {k}: {e}")))?;
            prop_assert!(tau.iter().zip(model.tau_max().iter()).all(|(t, m)| t.is_finite() && t.abs() <= *m));
        }
    }

    #[test]
    fn arbitrary_settings_are_refused_or_run_within_limits(
        variant in variant(),
        values in prop::collection::vec((any::<usize>(), float(-10.0, 2000.0)), 1..5),
        ticks in prop::collection::vec(tick(), 1..6),
    ) {
        let Ok(settings) = ControllerSettings::from_json(&settings_json(&values, variant)) else { return Ok(()) };
        // What is accepted round-trips through the recorded JSON and builds a controller that ticks within limits.
        let again = ControllerSettings::from_json(&settings.to_json()).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(again.to_json(), settings.to_json());
        let Ok(mut c) = Controller::new(panda(), settings, DT) else { return Ok(()) };
        if c.reset(&panda().q_mid()).is_ok() {
            run_ticks(&mut c, &ticks)?;
        }
    }
}
