//! Controller settings: the scenario's `[controller]` table. Built in one of two ways, JSON
//! (`ControllerSettings::from_json`, what the Python harness sends) or the builder, and both end in the
//! one `validate()`, so an existing `ControllerSettings` is always a valid one.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::safety::SafetySettings;
use crate::error::SettingsError;

/// Which controller runs (paper Sec. V, Fig. 4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// The method: null-space impedance with the safety QP varying k_n and d_n (`"ns_qp"`).
    #[default]
    NsQp,
    /// Null-space impedance with constant k_n, d_n; barriers are evaluated but not applied (`"no_qp"`).
    NoQp,
    /// No null-space torque at all (`"no_ns"`).
    NoNs,
}

impl Variant {
    /// All variants, in the order the harness runs them for `--variant all`.
    pub const ALL: [Variant; 3] = [Variant::NsQp, Variant::NoQp, Variant::NoNs];

    /// The settings/CLI spelling: `"ns_qp"`, `"no_qp"` or `"no_ns"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Variant::NsQp => "ns_qp",
            Variant::NoQp => "no_qp",
            Variant::NoNs => "no_ns",
        }
    }
}

impl fmt::Display for Variant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Variant {
    type Err = SettingsError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Variant::ALL
            .into_iter()
            .find(|v| v.as_str() == s)
            .ok_or_else(|| SettingsError::new("variant", format!("unknown variant {s:?}, expected ns_qp, no_qp or no_ns")))
    }
}

/// Settings of the q_D solver for (16) (`[controller.q_desired]`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct QDesiredSettings {
    /// Newton iterations per tick at most (the solve is warm-started, 1-3 are typical).
    pub max_iterations: usize,
    /// Convergence tolerance on the pose residual (m and rad) and on the stationarity |Z (q_D - q_mid)| (rad).
    pub tolerance: f64,
    /// Largest joint step of one iteration, infinity norm (rad); longer steps are scaled down.
    pub step_limit: f64,
    /// Keep q_D at least `limit_margin` inside every joint limit (a bound (16) does not have; false: the
    /// paper's (16), whose minimiser can lie beyond a limit the spring then pushes the arm into).
    pub within_limits: bool,
    /// How far inside the joint limits q_D stays (rad), with `within_limits`.
    pub limit_margin: f64,
}

impl Default for QDesiredSettings {
    fn default() -> Self {
        Self { max_iterations: 10, tolerance: 1e-10, step_limit: 0.3, within_limits: true, limit_margin: 0.1 }
    }
}

/// All settings of the controller. Fields are private: construct with [`ControllerSettings::from_json`] or
/// [`ControllerSettings::builder`], both of which validate. Joint torque and velocity limits come from the
/// model, the control period `dt` is given to `Controller::new`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerSettings {
    variant: Variant,
    cartesian_stiffness: [f64; 6],
    cartesian_damping: [f64; 6],
    nullspace_stiffness: f64,
    nullspace_damping: f64,
    nullspace_velocity_limit: f64,
    task_velocity_limit: f64,
    task_angular_velocity_limit: f64,
    q_desired: QDesiredSettings,
    torque_limit_scale: f64,
    torque_rate_limit: f64,
    max_obstacles: usize,
    coriolis_decoupling: bool,
    task_feedforward: bool,
    speed_guard: bool,
    speed_guard_fraction: f64,
    speed_guard_rate: f64,
    tip_speed_max: f64,
    tip_angular_speed_max: f64,
    joint_limit_margin: f64,
    joint_limit_deceleration: f64,
    safety: SafetySettings,
}

/// Largest obstacle capacity accepted (the safety QP has one row per capsule and obstacle point).
const MAX_OBSTACLES_LIMIT: usize = 256;
/// Largest impedance gain accepted (N/m, Nm/rad, Ns/m, Nms/rad): far beyond any arm (the Panda's
/// Cartesian stiffness tops out at a few thousand), and far enough from f64's range that gain times error
/// stays finite before the torque saturation.
pub const MAX_GAIN: f64 = 1e6;
/// Largest torque rate limit accepted (Nm/s); 1e9 leaves the limit inactive at any control rate.
const MAX_TORQUE_RATE_LIMIT: f64 = 1e9;

/// Serde for a threshold where +infinity means "none": JSON has no infinity, so it is written as null and
/// null is read back as +infinity; `to_json` output then round-trips through `from_json`.
pub(crate) mod infinity_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub(crate) fn serialize<S: Serializer>(x: &f64, s: S) -> Result<S::Ok, S::Error> {
        if *x == f64::INFINITY {
            s.serialize_none()
        } else {
            s.serialize_f64(*x)
        }
    }

    pub(crate) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::INFINITY))
    }
}

impl Default for ControllerSettings {
    /// The defaults (see each builder method for the reason of its value).
    fn default() -> Self {
        Self {
            variant: Variant::NsQp,
            cartesian_stiffness: [600.0, 600.0, 600.0, 50.0, 50.0, 50.0],
            cartesian_damping: [100.0, 100.0, 100.0, 6.0, 6.0, 6.0],
            nullspace_stiffness: 10.0,
            nullspace_damping: 3.5,
            nullspace_velocity_limit: 0.2,
            task_velocity_limit: 0.5,
            task_angular_velocity_limit: 1.0,
            q_desired: QDesiredSettings::default(),
            torque_limit_scale: 1.0,
            torque_rate_limit: 1000.0,
            max_obstacles: 32,
            coriolis_decoupling: false,
            task_feedforward: true,
            speed_guard: true,
            speed_guard_fraction: 0.95,
            speed_guard_rate: 20.0,
            tip_speed_max: 1.7,
            tip_angular_speed_max: 2.5,
            joint_limit_margin: 0.03,
            joint_limit_deceleration: 5.0,
            safety: SafetySettings::default(),
        }
    }
}

impl ControllerSettings {
    /// The effective settings (defaults filled in) as JSON, in the same shape `from_json` reads.
    /// Non-finite values (an infinite solver time limit) appear as null.
    pub fn to_json(&self) -> String {
        // Serialising plain numbers, strings and arrays cannot fail.
        serde_json::to_string(self).unwrap_or_default()
    }

    /// A builder starting from the defaults.
    pub fn builder() -> ControllerSettingsBuilder {
        ControllerSettingsBuilder { inner: Self::default() }
    }

    /// Parses the `[controller]` table as JSON (missing keys take their defaults) and validates it.
    /// Unknown keys, wrong types and impossible values give a [`SettingsError`] whose key is the dotted
    /// path below `[controller]`, e.g. `q_desired.tolerance` or `cartesian_stiffness[3]`.
    pub fn from_json(json: &str) -> Result<Self, SettingsError> {
        let de = &mut serde_json::Deserializer::from_str(json);
        let settings: Self = serde_path_to_error::deserialize(de).map_err(|e| {
            let key = e.path().to_string();
            // The path of a root-level error prints as "."; report it as the table itself.
            let key = if key == "." { String::new() } else { key };
            SettingsError::new(key, e.into_inner().to_string())
        })?;
        settings.validate()?;
        Ok(settings)
    }

    /// Checks every value; the error names the first impossible one.
    pub fn validate(&self) -> Result<(), SettingsError> {
        for (name, values, what) in [
            ("cartesian_stiffness", &self.cartesian_stiffness, "stiffness"),
            ("cartesian_damping", &self.cartesian_damping, "damping"),
        ] {
            for (i, &x) in values.iter().enumerate() {
                if !(x.is_finite() && (0.0..=MAX_GAIN).contains(&x)) {
                    return Err(SettingsError::new(format!("{name}[{i}]"), format!("{what} must be in [0, {MAX_GAIN:e}], got {x:?}")));
                }
            }
        }
        // Lemma III.1 and the positivity constraints (44) need k_n > 0 and d_n > 0.
        for (key, x) in [("nullspace_stiffness", self.nullspace_stiffness), ("nullspace_damping", self.nullspace_damping)] {
            positive(key, x)?;
            if x > MAX_GAIN {
                return Err(SettingsError::new(key, format!("must be <= {MAX_GAIN:e}, got {x:?}")));
            }
        }
        if !(self.nullspace_velocity_limit > 0.0) {
            return Err(SettingsError::new(
                "nullspace_velocity_limit",
                format!("must be > 0 (a very large value, e.g. 1e6, switches the saturation off), got {}", self.nullspace_velocity_limit),
            ));
        }
        for (key, x) in [("task_velocity_limit", self.task_velocity_limit), ("task_angular_velocity_limit", self.task_angular_velocity_limit)] {
            if !(x > 0.0) {
                return Err(SettingsError::new(key, format!("must be > 0 (a very large value, e.g. 1e6, switches the saturation off), got {x}")));
            }
        }
        let qd = &self.q_desired;
        if !(1..=1000).contains(&qd.max_iterations) {
            return Err(SettingsError::new("q_desired.max_iterations", format!("must be in 1..=1000, got {}", qd.max_iterations)));
        }
        positive("q_desired.tolerance", qd.tolerance)?;
        positive("q_desired.step_limit", qd.step_limit)?;
        if !(qd.limit_margin >= 0.0 && qd.limit_margin <= 0.5) {
            return Err(SettingsError::new("q_desired.limit_margin", format!("must be in [0, 0.5] rad, got {:?}", qd.limit_margin)));
        }
        let s = self.torque_limit_scale;
        if !(s.is_finite() && s > 0.0 && s <= 1.0) {
            return Err(SettingsError::new("torque_limit_scale", format!("must be in (0, 1], got {s:?}")));
        }
        positive("torque_rate_limit", self.torque_rate_limit)?;
        if self.torque_rate_limit > MAX_TORQUE_RATE_LIMIT {
            return Err(SettingsError::new(
                "torque_rate_limit",
                format!("must be <= {MAX_TORQUE_RATE_LIMIT:e} (which already never limits), got {:?}", self.torque_rate_limit),
            ));
        }
        // At least one: the scenario's head is always one obstacle point.
        if !(1..=MAX_OBSTACLES_LIMIT).contains(&self.max_obstacles) {
            return Err(SettingsError::new(
                "max_obstacles",
                format!("must be in [1, {MAX_OBSTACLES_LIMIT}], got {}", self.max_obstacles),
            ));
        }
        let f = self.speed_guard_fraction;
        if !(f.is_finite() && f > 0.0 && f <= 1.0) {
            return Err(SettingsError::new("speed_guard_fraction", format!("must be in (0, 1], got {f:?}")));
        }
        positive("speed_guard_rate", self.speed_guard_rate)?;
        positive("tip_speed_max", self.tip_speed_max)?;
        positive("tip_angular_speed_max", self.tip_angular_speed_max)?;
        let m = self.joint_limit_margin;
        if !(m.is_finite() && (0.0..=0.5).contains(&m)) {
            return Err(SettingsError::new("joint_limit_margin", format!("must be in [0, 0.5] rad, got {m:?}")));
        }
        positive("joint_limit_deceleration", self.joint_limit_deceleration)?;
        self.safety
            .validate()
            .map_err(|e| SettingsError::new(format!("safety.{}", e.key), e.reason))
    }

    /// Which controller runs.
    pub fn variant(&self) -> Variant {
        self.variant
    }
    /// Diagonal of K in (14): N/m for x, y, z, then Nm/rad about x, y, z (world frame).
    pub fn cartesian_stiffness(&self) -> &[f64; 6] {
        &self.cartesian_stiffness
    }
    /// Diagonal of D in (14): Ns/m x3, Nms/rad x3.
    pub fn cartesian_damping(&self) -> &[f64; 6] {
        &self.cartesian_damping
    }
    /// Nominal null-space stiffness k_n of (15), Nm/rad (with |Z| = 1).
    pub fn nullspace_stiffness(&self) -> f64 {
        self.nullspace_stiffness
    }
    /// Nominal null-space damping d_n of (15), Nms/rad, acting on v_N (with |Z| = 1).
    pub fn nullspace_damping(&self) -> f64 {
        self.nullspace_damping
    }
    /// Null-space velocity the nominal spring may drive against the nominal damper (rad/s): the spring's
    /// displacement Z dq is saturated at `nullspace_velocity_limit * d_n / k_n`, so its force never exceeds
    /// d_n times this limit (a very large value, e.g. 1e6: the paper's linear spring).
    pub fn nullspace_velocity_limit(&self) -> f64 {
        self.nullspace_velocity_limit
    }
    /// The saturation of the spring's displacement (rad): |Z dq| beyond it pulls no harder.
    pub fn nullspace_spring_saturation(&self) -> f64 {
        self.nullspace_velocity_limit * self.nullspace_damping / self.nullspace_stiffness
    }
    /// Tip speed (m/s) the task spring may drive against the task damper: see [`Self::task_spring_saturation`].
    pub fn task_velocity_limit(&self) -> f64 {
        self.task_velocity_limit
    }
    /// Tip turn rate (rad/s) the task spring may drive against the task damper.
    pub fn task_angular_velocity_limit(&self) -> f64 {
        self.task_angular_velocity_limit
    }
    /// The norms (m, rad) at which the task spring's position and rotation errors saturate: the limit
    /// velocity times the least D_i / K_i of the block's axes (those with K_i > 0), so that beyond it the
    /// spring pulls no harder than the damper brakes at that velocity (exactly so for equal gains on the
    /// three axes, the default). Infinite (no saturation) where a block has no stiffness, or has an axis
    /// with stiffness and no damping (no damper to set the speed against).
    pub fn task_spring_saturation(&self) -> [f64; 2] {
        let block = |first: usize, v: f64| {
            let ratio = (first..first + 3)
                .filter(|&i| self.cartesian_stiffness[i] > 0.0)
                .map(|i| self.cartesian_damping[i] / self.cartesian_stiffness[i])
                .fold(f64::INFINITY, f64::min);
            if ratio > 0.0 {
                v * ratio
            } else {
                f64::INFINITY
            }
        };
        [block(0, self.task_velocity_limit), block(3, self.task_angular_velocity_limit)]
    }
    /// The q_D solver's settings.
    pub fn q_desired(&self) -> &QDesiredSettings {
        &self.q_desired
    }
    /// Fraction of the model's tau_max used as the saturation limit, in (0, 1].
    pub fn torque_limit_scale(&self) -> f64 {
        self.torque_limit_scale
    }
    /// Largest change of the commanded torque per second on each joint (Nm/s).
    pub fn torque_rate_limit(&self) -> f64 {
        self.torque_rate_limit
    }
    /// Obstacle points per tick the controller is built for (storage is allocated once).
    pub fn max_obstacles(&self) -> usize {
        self.max_obstacles
    }
    /// Whether the nominal controller adds the power-conserving compensation of the task/null-space
    /// Coriolis cross terms ([`crate::impedance::decoupling_torque`]).
    pub fn coriolis_decoupling(&self) -> bool {
        self.coriolis_decoupling
    }
    /// Whether the task law feeds the reference acceleration forward through the task-space inertia and
    /// cancels the velocity terms acting on the task ([`crate::impedance::task_feedforward_torque`]).
    pub fn task_feedforward(&self) -> bool {
        self.task_feedforward
    }
    /// Whether the joint speed guard ([`crate::limits::JointSpeedGuard`]) acts on the commanded torque.
    pub fn speed_guard(&self) -> bool {
        self.speed_guard
    }
    /// The guard's speed limit as a fraction of the model's qd_max,i, in (0, 1].
    pub fn speed_guard_fraction(&self) -> f64 {
        self.speed_guard_fraction
    }
    /// The guard's rate (1/s): each joint's speed may approach the guard's limit no faster than
    /// exponentially at this rate.
    pub fn speed_guard_rate(&self) -> f64 {
        self.speed_guard_rate
    }
    /// The tip's linear speed limit (m/s); the guard holds the tip below `speed_guard_fraction` of it.
    pub fn tip_speed_max(&self) -> f64 {
        self.tip_speed_max
    }
    /// The tip's angular speed limit (rad/s); the guard holds the tip below `speed_guard_fraction` of it.
    pub fn tip_angular_speed_max(&self) -> f64 {
        self.tip_angular_speed_max
    }
    /// How far inside each joint's position limits the guard stops it (rad).
    pub fn joint_limit_margin(&self) -> f64 {
        self.joint_limit_margin
    }
    /// The deceleration (rad/s^2) the guard plans with to stop a joint before its position limit.
    pub fn joint_limit_deceleration(&self) -> f64 {
        self.joint_limit_deceleration
    }
    /// The safety layer's settings (`[controller.safety]`).
    pub fn safety(&self) -> &SafetySettings {
        &self.safety
    }
}

fn positive(key: &str, x: f64) -> Result<(), SettingsError> {
    if x.is_finite() && x > 0.0 {
        Ok(())
    } else {
        Err(SettingsError::new(key, format!("must be finite and > 0, got {x:?}")))
    }
}

/// Builder for [`ControllerSettings`]; every field starts at its default, `build()` validates.
#[derive(Debug, Clone)]
pub struct ControllerSettingsBuilder {
    inner: ControllerSettings,
}

impl ControllerSettingsBuilder {
    /// Default `ns_qp`.
    pub fn variant(mut self, v: Variant) -> Self {
        self.inner.variant = v;
        self
    }
    /// Default [600, 600, 600, 50, 50, 50] (N/m, Nm/rad): the usual Panda Cartesian impedance gains.
    pub fn cartesian_stiffness(mut self, k: [f64; 6]) -> Self {
        self.inner.cartesian_stiffness = k;
        self
    }
    /// Default [100, 100, 100, 6, 6, 6] (Ns/m, Nms/rad), not 2 sqrt(K) of a unit mass ([49 x3, 14 x3]).
    /// The Panda's task-space inertia Lambda = (J M^-1 J^T)^-1 has translational eigenvalues of ~4 .. 12 kg
    /// (median min .. max near q_mid) and rotational ones from 0.0067 kg m^2 (the hand about the flange
    /// axis) to ~0.5 kg m^2. A damper is explicit at 1 kHz, so dt eig(M^-1 J^T D J) must stay < 2 for
    /// stability and < 1 not to ring: 14 Nms/rad gives 2.1 (chatter, held only by the rate limiter);
    /// 6 Nms/rad gives 0.91 everywhere. Damping ratios for K = [600 x3, 50 x3]: 0.6 .. 1.0 in translation,
    /// >= 0.6 in rotation (median heavy axis).
    pub fn cartesian_damping(mut self, d: [f64; 6]) -> Self {
        self.inner.cartesian_damping = d;
        self
    }
    /// Default 10 Nm/rad.
    pub fn nullspace_stiffness(mut self, k_n: f64) -> Self {
        self.inner.nullspace_stiffness = k_n;
        self
    }
    /// Default 3.5 Nms/rad: with k_n = 10 the null-space mode M_N s'' + d_n s' + k_n s = 0 is at least
    /// critically damped for M_N <= d_n^2 / (4 k_n) = 0.31 kg m^2, which covers the Panda's M_N = Z M Z^T
    /// (|Z| = 1) on more than 99 % of uniformly random configurations.
    pub fn nullspace_damping(mut self, d_n: f64) -> Self {
        self.inner.nullspace_damping = d_n;
        self
    }
    /// Default 0.2 rad/s: a self-motion from a far start posture settles at this null-space speed (each
    /// joint's share |Z_i| v_N <= v_N, |Z| = 1), far inside the Panda's 2.175-2.61 rad/s. A slower
    /// self-motion sweeps the links into fewer people's paths and passes the near-singular postures on its
    /// way at a smaller lag between variants; below about this speed the QP's dk_n, which scales the same
    /// saturated displacement, loses its authority to yield (the campaigns that chose it:
    /// docs/soundness.md, "The self-motion's speed"). Without a limit k_n = 10 at |Z dq| = 1.6 rad drives
    /// v_N to several rad/s.
    pub fn nullspace_velocity_limit(mut self, v: f64) -> Self {
        self.inner.nullspace_velocity_limit = v;
        self
    }
    /// Default 0.5 m/s: the task spring's pull saturates where K |p_D - p| would exceed D times this speed,
    /// so that after a large error (a shove by a person, a far reference) the tip comes back at about this
    /// speed rather than at whatever the stiffness times the error gives (an arm shoved far off its task
    /// otherwise swings back at the speed guard's limit; docs/nominal-controller.md). Collaborative robots
    /// move at 0.25-1 m/s; with the default gains the saturation starts at 83 mm of error, far above the
    /// tracking errors of normal work. A very large value (1e6) gives the paper's linear spring (14).
    pub fn task_velocity_limit(mut self, v: f64) -> Self {
        self.inner.task_velocity_limit = v;
        self
    }
    /// Default 1 rad/s: the same for the rotation error (saturating at 0.12 rad with the default gains).
    pub fn task_angular_velocity_limit(mut self, w: f64) -> Self {
        self.inner.task_angular_velocity_limit = w;
        self
    }
    /// Default 10.
    pub fn q_desired_max_iterations(mut self, n: usize) -> Self {
        self.inner.q_desired.max_iterations = n;
        self
    }
    /// Default 1e-10.
    pub fn q_desired_tolerance(mut self, tol: f64) -> Self {
        self.inner.q_desired.tolerance = tol;
        self
    }
    /// Default 0.3 rad.
    pub fn q_desired_step_limit(mut self, step: f64) -> Self {
        self.inner.q_desired.step_limit = step;
        self
    }
    /// Default true, with a margin of 0.1 rad.
    pub fn q_desired_within_limits(mut self, within: bool, margin: f64) -> Self {
        self.inner.q_desired.within_limits = within;
        self.inner.q_desired.limit_margin = margin;
        self
    }
    /// Default 1.0.
    pub fn torque_limit_scale(mut self, s: f64) -> Self {
        self.inner.torque_limit_scale = s;
        self
    }
    /// Default 1000 Nm/s (the Panda's limit).
    pub fn torque_rate_limit(mut self, r: f64) -> Self {
        self.inner.torque_rate_limit = r;
        self
    }
    /// Default 32.
    pub fn max_obstacles(mut self, n: usize) -> Self {
        self.inner.max_obstacles = n;
        self
    }
    /// Default false, so that runs without the key keep the paper's nominal law (14) + (15) exactly.
    /// True adds the compensation of the task/null-space cross terms of C (Ott et al.'s decoupling, the
    /// remark after the paper's (10)); it conserves power, so it neither adds nor removes energy.
    pub fn coriolis_decoupling(mut self, on: bool) -> Self {
        self.inner.coriolis_decoupling = on;
        self
    }
    /// Default true: tau_task gains J^T Lambda (xi_dd_D - J_dot qd + J M^-1 C qd), so that the task error
    /// obeys Lambda(q) e_dd + D e_d + K e = F_ext in every posture (the robot's own inertia stays, no
    /// inertia shaping). Without it the tracking lag of a moving reference depends on Lambda(q), i.e. on
    /// where the null-space motion has put the elbow, and the safety layer's yielding shows up at the tip
    /// (issue 8's main-task deviation). False is the paper's (14) exactly.
    pub fn task_feedforward(mut self, on: bool) -> Self {
        self.inner.task_feedforward = on;
        self
    }
    /// Default true: the commanded torque is corrected so that no joint's predicted acceleration (the
    /// momentum observer's external torque included) drives its speed past `speed_guard_fraction` qd_max
    /// ([`crate::limits::JointSpeedGuard`]), whatever the nominal law, the QP or the fallback ask for.
    /// Near a singular posture the Cartesian impedance (14) demands joint speed without bound
    /// (docs/soundness.md), and a real Panda answers a speed violation with a reflex stop. False leaves
    /// the torque as the laws give it.
    pub fn speed_guard(mut self, on: bool) -> Self {
        self.inner.speed_guard = on;
        self
    }
    /// Default 0.95: 5 % of qd_max is left for what the model does not know (the plant's contacts, the
    /// torque rate limit delaying the guard's correction by a tick or two).
    pub fn speed_guard_fraction(mut self, f: f64) -> Self {
        self.inner.speed_guard_fraction = f;
        self
    }
    /// Default 20 /s: the speed may close its gap to the limit at 20 /s, i.e. the guard starts braking a joint
    /// accelerating at a only within a / 20 rad/s of the limit (0.1 rad/s at 2 rad/s^2); at qd = 0 it allows
    /// 20 x 0.95 qd_max ~ 41 rad/s^2, which the task never asks for. Slower rates brake earlier.
    pub fn speed_guard_rate(mut self, r: f64) -> Self {
        self.inner.speed_guard_rate = r;
        self
    }
    /// Default 1.7 m/s, the Panda's translational Cartesian speed limit (docs/panda.md): with the guard on,
    /// the tip's predicted d|v|/dt is bounded like each joint's, so that no law drives the tip past
    /// `speed_guard_fraction` of it (a stiff task toward a far reference would, with every joint within its
    /// own limit). The rotational limit is `tip_angular_speed_max`.
    pub fn tip_speed_max(mut self, v: f64) -> Self {
        self.inner.tip_speed_max = v;
        self
    }
    /// Default 2.5 rad/s, the Panda's rotational Cartesian speed limit (docs/panda.md): with the guard on,
    /// the tip's predicted d|w|/dt is bounded like its linear speed's, so that no law turns the tip faster
    /// than `speed_guard_fraction` of it (a reference turning the hand 1.5 rad within 0.2 s turned it at
    /// 3.07 rad/s with every joint within its own limit).
    pub fn tip_angular_speed_max(mut self, w: f64) -> Self {
        self.inner.tip_angular_speed_max = w;
        self
    }
    /// Default 0.03 rad: with the guard on, every joint is stopped this far inside its position limits
    /// (the model's, from the URDF), so that no law drives it into the mechanical stop, which on the Panda
    /// is a reflex (libfranka's joint_position_limits_violation) and in MuJoCo an impulse.
    pub fn joint_limit_margin(mut self, m: f64) -> Self {
        self.inner.joint_limit_margin = m;
        self
    }
    /// Default 5 rad/s^2, two thirds of the Panda's smallest joint acceleration limit (7.5 rad/s^2, joint 2;
    /// docs/panda.md): the guard bounds each joint's speed toward a limit by sqrt(2 x this x the distance
    /// left), so a joint at full speed starts braking about v^2 / 10 ~ 0.5 rad before it.
    pub fn joint_limit_deceleration(mut self, a: f64) -> Self {
        self.inner.joint_limit_deceleration = a;
        self
    }
    /// Default: the safety layer's defaults.
    pub fn safety(mut self, s: SafetySettings) -> Self {
        self.inner.safety = s;
        self
    }
    /// Validates and returns the settings.
    pub fn build(self) -> Result<ControllerSettings, SettingsError> {
        self.inner.validate()?;
        Ok(self.inner)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn err(json: &str) -> SettingsError {
        match ControllerSettings::from_json(json) {
            Ok(_) => panic!("{json} was accepted"),
            Err(e) => e,
        }
    }

    #[test]
    fn defaults_are_valid_and_empty_json_gives_them() {
        let s = ControllerSettings::from_json("{}").unwrap();
        let d = ControllerSettings::builder().build().unwrap();
        assert_eq!(s.nullspace_damping(), d.nullspace_damping());
        assert_eq!(s.cartesian_stiffness(), d.cartesian_stiffness());
        assert_eq!(s.variant(), Variant::NsQp);
    }

    #[test]
    fn json_values_arrive() {
        let s = ControllerSettings::from_json(
            r#"{"variant": "no_ns", "nullspace_stiffness": 20, "q_desired": {"max_iterations": 5},
                "cartesian_damping": [1, 2, 3, 4, 5, 6]}"#,
        )
        .unwrap();
        assert_eq!(s.variant(), Variant::NoNs);
        assert_eq!(s.nullspace_stiffness(), 20.0);
        assert_eq!(s.q_desired().max_iterations, 5);
        assert_eq!(s.q_desired().tolerance, 1e-10);
        assert_eq!(s.cartesian_damping(), &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert!(!s.coriolis_decoupling());
        assert!(ControllerSettings::from_json(r#"{"coriolis_decoupling": true}"#).unwrap().coriolis_decoupling());
        assert!(ControllerSettings::builder().coriolis_decoupling(true).build().unwrap().coriolis_decoupling());
        assert_eq!(err(r#"{"coriolis_decoupling": 1}"#).key, "coriolis_decoupling");
        assert!(s.task_feedforward());
        assert!(!ControllerSettings::from_json(r#"{"task_feedforward": false}"#).unwrap().task_feedforward());
        assert_eq!(err(r#"{"task_feedforward": "yes"}"#).key, "task_feedforward");
    }

    #[test]
    fn unknown_keys_are_named() {
        assert_eq!(err(r#"{"nullspace_stifness": 1}"#).key, "nullspace_stifness");
        let e = err(r#"{"q_desired": {"tolerence": 1e-9}}"#);
        assert_eq!(e.key, "q_desired.tolerence");
        assert!(e.reason.contains("unknown field"), "{e}");
    }

    #[test]
    fn wrong_types_are_named() {
        assert_eq!(err(r#"{"nullspace_damping": "high"}"#).key, "nullspace_damping");
        assert_eq!(err(r#"{"q_desired": {"max_iterations": 2.5}}"#).key, "q_desired.max_iterations");
        assert_eq!(err(r#"{"cartesian_stiffness": [1, 2, 3]}"#).key, "cartesian_stiffness");
        assert_eq!(err(r#"{"cartesian_stiffness": [1, 2, 3, "x", 5, 6]}"#).key, "cartesian_stiffness[3]");
        assert_eq!(err(r#"{"variant": "fast"}"#).key, "variant");
        assert_eq!(err("3").key, "");
    }

    #[test]
    fn impossible_values_are_named() {
        assert_eq!(err(r#"{"nullspace_stiffness": -1}"#).key, "nullspace_stiffness");
        assert_eq!(err(r#"{"nullspace_damping": 0}"#).key, "nullspace_damping");
        assert_eq!(err(r#"{"cartesian_stiffness": [1, 2, 3, 4, -5, 6]}"#).key, "cartesian_stiffness[4]");
        assert_eq!(err(r#"{"torque_limit_scale": 1.5}"#).key, "torque_limit_scale");
        assert_eq!(err(r#"{"torque_rate_limit": 0}"#).key, "torque_rate_limit");
        assert_eq!(err(r#"{"q_desired": {"max_iterations": 0}}"#).key, "q_desired.max_iterations");
        assert_eq!(err(r#"{"q_desired": {"step_limit": -0.1}}"#).key, "q_desired.step_limit");
        assert_eq!(err(r#"{"q_desired": {"limit_margin": -0.01}}"#).key, "q_desired.limit_margin");
        assert_eq!(err(r#"{"q_desired": {"limit_margin": 0.6}}"#).key, "q_desired.limit_margin");
        assert_eq!(err(r#"{"max_obstacles": 100000}"#).key, "max_obstacles");
        assert_eq!(err(r#"{"max_obstacles": 0}"#).key, "max_obstacles");
        assert_eq!(err(r#"{"nullspace_stiffness": 1e308}"#).key, "nullspace_stiffness");
        assert_eq!(err(r#"{"cartesian_stiffness": [1e7, 1, 1, 1, 1, 1]}"#).key, "cartesian_stiffness[0]");
        assert_eq!(err(r#"{"torque_rate_limit": 1e300}"#).key, "torque_rate_limit");
        assert_eq!(err(r#"{"speed_guard_fraction": 1.2}"#).key, "speed_guard_fraction");
        assert_eq!(err(r#"{"speed_guard_fraction": 0}"#).key, "speed_guard_fraction");
        assert_eq!(err(r#"{"speed_guard_rate": -1}"#).key, "speed_guard_rate");
        assert_eq!(err(r#"{"tip_speed_max": 0}"#).key, "tip_speed_max");
        assert_eq!(err(r#"{"tip_angular_speed_max": -2.5}"#).key, "tip_angular_speed_max");
        assert_eq!(err(r#"{"joint_limit_margin": -0.1}"#).key, "joint_limit_margin");
        assert_eq!(err(r#"{"task_velocity_limit": 0}"#).key, "task_velocity_limit");
        assert_eq!(err(r#"{"task_angular_velocity_limit": -1}"#).key, "task_angular_velocity_limit");
        assert_eq!(err(r#"{"joint_limit_deceleration": 0}"#).key, "joint_limit_deceleration");
        assert_eq!(err(r#"{"safety": {"fallback_min_gain": 1.5}}"#).key, "safety.fallback_min_gain");
        assert_eq!(err(r#"{"safety": {"fallback_min_gain": -0.1}}"#).key, "safety.fallback_min_gain");
        assert_eq!(err(r#"{"safety": {"fallback_horizon": 2.0}}"#).key, "safety.fallback_horizon");
        assert_eq!(err(r#"{"safety": {"fallback_horizon": -0.1}}"#).key, "safety.fallback_horizon");
        assert_eq!(err(r#"{"speed_guard": "on"}"#).key, "speed_guard");
    }

    #[test]
    fn effective_settings_round_trip_through_json_with_infinite_thresholds_as_null() {
        let s = ControllerSettings::from_json(r#"{"safety": {"activation_distance": 0.5}}"#).unwrap();
        let json = s.to_json();
        let value: serde_json::Value = serde_json::from_str(&json).unwrap();
        assert!(value["safety"]["activation_h"].is_null(), "{json}");
        assert!(value["safety"]["solver"]["time_limit"].is_null(), "{json}");
        assert_eq!(value["safety"]["activation_distance"], 0.5);
        let back = ControllerSettings::from_json(&json).unwrap();
        assert_eq!(back.to_json(), json);
        assert_eq!(back.safety().activation_h, f64::INFINITY);
        assert_eq!(back.safety().activation_distance, 0.5);
    }

    #[test]
    fn task_spring_saturates_where_the_spring_would_outpull_the_damper_at_the_limit_speed() {
        // defaults: 0.5 m/s x 100 / 600 and 1 rad/s x 6 / 50
        let [xp, xr] = ControllerSettings::default().task_spring_saturation();
        assert!((xp - 0.5 * 100.0 / 600.0).abs() < 1e-15 && (xr - 6.0 / 50.0).abs() < 1e-15);
        // the stiffest axis (least D / K) sets it; an axis without stiffness does not count
        let s = ControllerSettings::builder()
            .cartesian_stiffness([600.0, 1200.0, 0.0, 50.0, 50.0, 50.0])
            .task_velocity_limit(0.3)
            .build()
            .unwrap();
        assert!((s.task_spring_saturation()[0] - 0.3 * 100.0 / 1200.0).abs() < 1e-15);
        // a stiff axis without damping: no speed to saturate at, so no saturation
        let s = ControllerSettings::builder().cartesian_damping([100.0, 0.0, 100.0, 6.0, 6.0, 6.0]).build().unwrap();
        assert_eq!(s.task_spring_saturation(), [f64::INFINITY, xr]);
    }

    #[test]
    fn builder_validates_like_json() {
        let e = ControllerSettings::builder().nullspace_stiffness(-3.0).build().unwrap_err();
        assert_eq!(e.key, "nullspace_stiffness");
        let e = ControllerSettings::builder().cartesian_damping([0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0]).build().unwrap_err();
        assert_eq!(e.key, "cartesian_damping[2]");
        let e = ControllerSettings::builder().q_desired_tolerance(0.0).build().unwrap_err();
        assert_eq!(e.key, "q_desired.tolerance");
    }

    #[test]
    fn variant_round_trips() {
        for v in Variant::ALL {
            assert_eq!(v.as_str().parse::<Variant>().unwrap(), v);
            let json = format!(r#"{{"variant": "{v}"}}"#);
            assert_eq!(ControllerSettings::from_json(&json).unwrap().variant(), v);
        }
        assert_eq!("NS_QP".parse::<Variant>().unwrap_err().key, "variant");
    }
}
