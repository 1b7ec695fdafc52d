//! q_D of (16): argmin 1/2 |q_D - q_mid|^2 subject to pose(q_D) = xi_D.
//!
//! With r = 1 the optimality conditions are the pose equations e(q) = 0 (6) and stationarity
//! phi(q) = Z(q) (q - q_mid) = 0 (1): q - q_mid must lie in the row space of J. Each iteration takes the
//! minimum-norm Gauss-Newton step for the pose, J^+ e, plus a Newton step s Z along the null direction with
//! s = -phi / (d phi / ds), d phi / ds by a forward difference along Z (kept while steps are small). The
//! plain projected-gradient step (s = -phi) converges only linearly, with the rate Z'.(q_mid - q) set by
//! the curvature of the self-motion manifold, which on the Panda is not small; the Newton step restores
//! fast convergence.
//! Where d phi / ds <= 0 (a maximum of the distance along the manifold) the gradient step is used, so only
//! minima are fixed points. The result is a local minimiser, continued from the previous tick.
//!
//! Joint limits: q_D is not clamped. Clamping would break pose(q_D) = xi_D, which Lemma III.1 relies on,
//! and the spring acts only along Z anyway. Instead (`within_limits`, default) the objective gains a stiff
//! quadratic penalty beyond `limit_margin` inside each limit, 1/2 LIMIT_PENALTY excess^2: where (16)'s
//! minimiser lies beyond a limit (a wrist flipped near its stop, docs/soundness.md) q_D stops at the
//! margin (past it by |Z grad| / (LIMIT_PENALTY Z_i^2), a few mrad) on the same self-motion manifold, so
//! the pose is kept and the spring no longer pushes the arm into the stop. Inside the margins the penalty
//! and its gradient are exactly zero: q_D is (16)'s (bit for bit where no iterate on the way entered the
//! penalty). q_D outside the limits is counted in the telemetry.

use nalgebra::{Isometry3, Matrix6, Vector6};
use nscbf_model::{Mat6x7, RobotData, RobotModel, Vec7};

use crate::impedance::pose_error;
use crate::nullspace::{minors_null_vector, minors_null_vector_near, RANK_EPS};
use crate::settings::QDesiredSettings;

/// Step of the forward difference of phi along Z (rad): phi is smooth, the derivative only sets the
/// convergence rate, not the solution.
const FD_STEP: f64 = 1e-6;
/// Steps (rad, infinity norm) below which the last iteration's d phi / ds is reused.
const SLOPE_REUSE_STEP: f64 = 1e-3;
/// Smallest d phi / ds used in the Newton step (caps it at 10 gradient steps on a flat manifold).
const MIN_SLOPE: f64 = 0.1;
/// Damping of J J^T in the pose step (J J^T has eigenvalues ~1e-2..1 on the Panda): keeps the step
/// defined at a singular J and changes a converged solution by nothing measurable.
const POSE_STEP_DAMPING: f64 = 1e-14;
/// Stiffness of the joint-limit penalty (per rad^2, against the unit weight of |q - q_mid|^2).
const LIMIT_PENALTY: f64 = 1e4;

/// The band inside the joint limits that q_D keeps to (`within_limits`), or none.
#[derive(Debug, Clone, Copy)]
struct Band {
    lo: Vec7,
    hi: Vec7,
}

impl Band {
    fn of(model: &RobotModel, settings: &QDesiredSettings) -> Option<Self> {
        let m = settings.limit_margin;
        // a range narrower than twice the margin: its middle
        let mid = model.q_mid();
        settings.within_limits.then(|| Band {
            lo: Vec7::from_fn(|i, _| (model.q_min()[i] + m).min(mid[i])),
            hi: Vec7::from_fn(|i, _| (model.q_max()[i] - m).max(mid[i])),
        })
    }

    /// How far q is past the band, per joint (0 inside), and which joints are past it.
    fn excess(band: Option<&Self>, q: &Vec7) -> (Vec7, u8) {
        let mut excess = Vec7::zeros();
        let mut mask = 0u8;
        if let Some(b) = band {
            for i in 0..7 {
                let e = (q[i] - b.hi[i]).max(0.0) + (q[i] - b.lo[i]).min(0.0);
                if e != 0.0 {
                    excess[i] = e;
                    mask |= 1 << i;
                }
            }
        }
        (excess, mask)
    }
}

/// The gradient of the objective 1/2 |q - q_mid|^2 (+ the band's penalty), and the active penalty's mask.
fn gradient(q: &Vec7, q_mid: &Vec7, band: Option<&Band>) -> (Vec7, u8) {
    let (excess, mask) = Band::excess(band, q);
    if mask == 0 {
        return (q - q_mid, 0);
    }
    (q - q_mid + excess * LIMIT_PENALTY, mask)
}

/// Result of one solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QDesiredSolution {
    /// The solution (or the last iterate if not converged; the initial guess if the iteration broke down).
    pub q: Vec7,
    /// |[p_D - p(q); log(R_D R(q)^T)]| at `q` (m and rad together).
    pub residual: f64,
    /// |Z(q) (q - q_mid)| at `q` (rad).
    pub stationarity: f64,
    /// Steps taken.
    pub iterations: usize,
    /// Both residuals are within the tolerance.
    pub converged: bool,
}

/// What the solver evaluated at its last iterate: the tip pose, the Jacobian and the minors vector at `q`.
/// The controller starts each tick's solve from the last tick's solution, i.e. at this very iterate, so
/// keeping it saves the first iteration's kinematics and its seven 6x6 minors (10 % of a tick;
/// docs/performance.md).
#[derive(Debug, Clone, Copy)]
pub struct QDesiredEvaluation {
    q: Vec7,
    tip_pose: Isometry3<f64>,
    jacobian: Mat6x7,
    minors: Vec7,
}

/// Solves (16) for the target pose starting from `q_init`. Uses `data` as scratch (its kinematics are
/// overwritten); allocates nothing.
pub fn solve_q_desired(
    model: &RobotModel,
    data: &mut RobotData,
    target: &Isometry3<f64>,
    q_init: &Vec7,
    settings: &QDesiredSettings,
) -> QDesiredSolution {
    solve_q_desired_reusing(model, data, target, q_init, settings, &mut None)
}

/// [`solve_q_desired`] with the last solve's final evaluation in `last`: used for the first iterate when
/// it was made at `q_init` (the minors computed there from the previous iterate's hint, equal to the
/// seven minors up to rounding); replaced by this solve's final one (None if the iteration broke down).
pub fn solve_q_desired_reusing(
    model: &RobotModel,
    data: &mut RobotData,
    target: &Isometry3<f64>,
    q_init: &Vec7,
    settings: &QDesiredSettings,
    last: &mut Option<QDesiredEvaluation>,
) -> QDesiredSolution {
    let q_mid = model.q_mid();
    let band = Band::of(model, settings);
    let mut q = *q_init;
    let mut iterations = 0;
    // The previous iterate's Z makes the minors one LU (see minors_null_vector_near).
    let mut hint: Option<Vec7> = None;
    // d phi / ds and the penalty's mask where it was measured (it jumps where a joint enters the penalty)
    let mut slope: Option<(f64, u8)> = None;
    let mut last_step = f64::INFINITY;
    let mut reusable = last.take().filter(|l| l.q == *q_init);
    loop {
        let here = match reusable.take() {
            Some(l) => l,
            None => {
                model.update_kinematics(data, &q);
                let minors = match &hint {
                    Some(h) => minors_null_vector_near(&data.jacobian, h),
                    None => minors_null_vector(&data.jacobian),
                };
                QDesiredEvaluation { q, tip_pose: data.tip_pose, jacobian: data.jacobian, minors }
            }
        };
        let e = pose_error(target, &here.tip_pose);
        let (j, c) = (here.jacobian, here.minors);
        let manipulability = c.norm();
        let z = c / manipulability;
        let (grad, mask) = gradient(&q, &q_mid, band.as_ref());
        let phi = if manipulability >= RANK_EPS { z.dot(&grad) } else { 0.0 };
        let residual = e.norm();
        let finite = residual.is_finite() && phi.is_finite();
        let converged = finite && residual <= settings.tolerance && phi.abs() <= settings.tolerance;
        if !finite {
            return broken_down(model, data, target, q_init, iterations);
        }
        if converged || iterations >= settings.max_iterations {
            *last = Some(here);
            return QDesiredSolution { q, residual, stationarity: phi.abs(), iterations, converged };
        }
        let Some(mut dq) = min_norm_step(&j, &e) else {
            return broken_down(model, data, target, q_init, iterations);
        };
        if manipulability >= RANK_EPS {
            hint = Some(z);
            // d phi / ds changes little over small steps: re-measure it only after a large one (chord Newton).
            let ds = match slope {
                Some((ds, at)) if last_step <= SLOPE_REUSE_STEP && at == mask => ds,
                _ => {
                    let q_h = q + z * FD_STEP;
                    model.update_kinematics(data, &q_h);
                    let c_h = minors_null_vector_near(&data.jacobian, &z);
                    // Same orientation as z (the minors keep their sign over 1e-6 rad unless J is singular there).
                    let z_h = c_h / (c_h.norm() * c_h.dot(&z).signum());
                    (z_h.dot(&gradient(&q_h, &q_mid, band.as_ref()).0) - phi) / FD_STEP
                }
            };
            slope = Some((ds, mask));
            let s = if ds > 0.0 { -phi / ds.max(MIN_SLOPE) } else { -phi };
            if s.is_finite() {
                dq += z * s;
            }
        }
        let largest = dq.amax();
        if largest > settings.step_limit {
            dq *= settings.step_limit / largest;
        }
        q += dq;
        last_step = dq.amax();
        iterations += 1;
    }
}

/// J^+ e = J^T (J J^T)^-1 e (slightly damped).
fn min_norm_step(j: &nscbf_model::Mat6x7, e: &Vector6<f64>) -> Option<Vec7> {
    let jjt = j * j.transpose() + Matrix6::identity() * POSE_STEP_DAMPING;
    Some(j.transpose() * jjt.cholesky()?.solve(e))
}

/// The iteration produced a non-finite value or a singular J: report the initial guess, evaluated.
fn broken_down(
    model: &RobotModel,
    data: &mut RobotData,
    target: &Isometry3<f64>,
    q_init: &Vec7,
    iterations: usize,
) -> QDesiredSolution {
    model.update_kinematics(data, q_init);
    let residual = pose_error(target, &data.tip_pose).norm();
    let residual = if residual.is_finite() { residual } else { f64::INFINITY };
    QDesiredSolution { q: *q_init, residual, stationarity: f64::INFINITY, iterations, converged: false }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::controller::test_support::{panda, random_q};
    use nalgebra::{Translation3, UnitQuaternion, Vector3};
    use rand::{rngs::StdRng, Rng, SeedableRng};

    fn cold() -> QDesiredSettings {
        QDesiredSettings { max_iterations: 200, ..QDesiredSettings::default() }
    }

    /// Moves `q` back onto pose(q) = target with minimum-norm steps only (no pull toward q_mid).
    fn project_to_pose(model: &RobotModel, data: &mut RobotData, target: &Isometry3<f64>, mut q: Vec7) -> Vec7 {
        for _ in 0..50 {
            model.update_kinematics(data, &q);
            let e = pose_error(target, &data.tip_pose);
            if e.norm() < 1e-14 {
                break;
            }
            q += min_norm_step(&data.jacobian, &e).unwrap();
        }
        q
    }

    #[test]
    fn solution_is_optimal_on_random_targets() {
        let model = panda();
        let mut data = RobotData::new(&model);
        let mut rng = StdRng::seed_from_u64(7);
        let q_mid = model.q_mid();
        let (mut worst_res, mut worst_stat, mut max_iter) = (0.0f64, 0.0f64, 0);
        let mut solved = 0;
        for _ in 0..300 {
            // Targets reachable near the middle of the ranges (the kind a scenario uses).
            let q_true = q_mid + Vec7::from_fn(|_, _| rng.random_range(-0.6..0.6));
            model.update_kinematics(&mut data, &q_true);
            let target = data.tip_pose;
            let sol = solve_q_desired(&model, &mut data, &target, &q_true, &cold());
            assert!(sol.converged, "no convergence from {q_true}: {sol:?}");
            solved += 1;
            worst_res = worst_res.max(sol.residual);
            worst_stat = worst_stat.max(sol.stationarity);
            max_iter = max_iter.max(sol.iterations);
            // Independent check of the pose constraint.
            model.update_kinematics(&mut data, &sol.q);
            assert!(pose_error(&target, &data.tip_pose).norm() <= 1e-9);
            // Feasible neighbours along the self-motion manifold are not closer to q_mid.
            let z = minors_null_vector(&data.jacobian).normalize();
            let best = (sol.q - q_mid).norm();
            for delta in [-0.05, -0.01, 0.01, 0.05] {
                let q_n = project_to_pose(&model, &mut data, &target, sol.q + z * delta);
                model.update_kinematics(&mut data, &q_n);
                assert!(pose_error(&target, &data.tip_pose).norm() < 1e-12);
                let dist = (q_n - q_mid).norm();
                assert!(dist >= best - 1e-12, "neighbour at {delta} is closer: {dist} < {best}");
            }
        }
        assert_eq!(solved, 300);
        assert!(worst_res <= 1e-10 && worst_stat <= 1e-10, "residual {worst_res}, stationarity {worst_stat}");
        eprintln!("q_D cold solves: residual <= {worst_res:e}, stationarity <= {worst_stat:e}, iterations <= {max_iter}");
    }

    #[test]
    fn warm_started_tracking_converges_every_tick() {
        let model = panda();
        let mut data = RobotData::new(&model);
        let q0 = Vec7::from_column_slice(&[0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8]);
        model.update_kinematics(&mut data, &q0);
        let start = data.tip_pose;
        let settings = QDesiredSettings::default();
        let mut q_d = solve_q_desired(&model, &mut data, &start, &q0, &cold()).q;
        let mut iterations = Vec::new();
        let (mut last, mut q_reused) = (None, q_d);
        // A 0.2 m circle in 4 s with a turning wrist, solved at 1 kHz with the default 10 iterations.
        for k in 0..4000 {
            let t = k as f64 * 1e-3;
            let a = std::f64::consts::TAU * t / 4.0;
            let target = Isometry3::from_parts(
                Translation3::from(start.translation.vector + Vector3::new(0.1 * (a.cos() - 1.0), 0.1 * a.sin(), 0.05 * a.sin())),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.3 * a.sin()) * start.rotation,
            );
            let sol = solve_q_desired(&model, &mut data, &target, &q_d, &settings);
            assert!(sol.converged, "t = {t}: {sol:?}");
            // The controller's chain, each solve starting from the last one's final evaluation: the same
            // q_D to within the tolerance (the reused minors differ from the seven by rounding).
            let reused = solve_q_desired_reusing(&model, &mut data, &target, &q_reused, &settings, &mut last);
            assert!(reused.converged && last.is_some(), "t = {t}: {reused:?}");
            assert!((reused.q - sol.q).amax() < 10.0 * settings.tolerance, "t = {t}: {reused:?} vs {sol:?}");
            iterations.push(sol.iterations);
            q_d = sol.q;
            q_reused = reused.q;
        }
        let mean = iterations.iter().sum::<usize>() as f64 / iterations.len() as f64;
        let max = iterations.iter().copied().max().unwrap_or(0);
        assert!(max <= 4, "warm start needs up to {max} iterations");
        eprintln!("q_D tracking: mean {mean:.2} iterations, max {max}");
    }

    /// With `within_limits`, q_D minimises the penalised objective along the self-motion manifold and stays
    /// within a few mrad of the band; where (16)'s minimiser is inside the band it is the same, bit for bit.
    #[test]
    fn q_d_stays_inside_the_joint_limits_on_the_same_pose() {
        let model = panda();
        let mut data = RobotData::new(&model);
        let mut rng = StdRng::seed_from_u64(270);
        let paper = QDesiredSettings { within_limits: false, ..cold() };
        let band = Band::of(&model, &cold()).unwrap();
        let objective = |q: &Vec7| {
            let (e, _) = Band::excess(Some(&band), q);
            0.5 * (q - model.q_mid()).norm_squared() + 0.5 * LIMIT_PENALTY * e.norm_squared()
        };
        let (mut outside, mut inside, mut worst_excess) = (0, 0, 0.0f64);
        // the start of the any-start family's episode 270: (16) puts joint 6 at 3.94 rad, past its 3.75 limit
        let mut starts = vec![Vec7::from_column_slice(&[-0.49, -0.95, 1.42, -2.39, 1.22, 3.63, 2.49])];
        let (lo, hi) = (model.q_min(), model.q_max());
        starts.extend((0..800).map(|_| Vec7::from_fn(|i, _| rng.random_range(lo[i] + 0.1..hi[i] - 0.1))));
        for q0 in starts {
            model.update_kinematics(&mut data, &q0);
            let target = data.tip_pose;
            let free = solve_q_desired(&model, &mut data, &target, &q0, &paper);
            let sol = solve_q_desired(&model, &mut data, &target, &q0, &cold());
            if !(free.converged && sol.converged) {
                continue; // near a singular posture: the tests above cover convergence
            }
            let (e_free, _) = Band::excess(Some(&band), &free.q);
            if e_free.amax() == 0.0 {
                inside += 1;
                // (16)'s minimiser is the band's too: a warm start there (as every tick's solve is) stays
                let again = solve_q_desired(&model, &mut data, &target, &free.q, &cold());
                assert!(again.converged && again.q == free.q, "inside the band q_D is (16)'s: {} vs {}", again.q, free.q);
                continue;
            }
            outside += 1;
            model.update_kinematics(&mut data, &sol.q);
            assert!(pose_error(&target, &data.tip_pose).norm() <= 1e-9, "the pose is kept");
            let (e, _) = Band::excess(Some(&band), &sol.q);
            worst_excess = worst_excess.max(e.amax());
            // past it by |Z grad| / (LIMIT_PENALTY Z_i^2): a few mrad against the 0.1 rad margin
            assert!(e.amax() <= 1e-2, "q_D {} past the band by {}", sol.q, e.amax());
            // a minimum of the penalised objective along the manifold
            let z = minors_null_vector(&data.jacobian).normalize();
            for delta in [-0.05, -0.01, -0.001, 0.001, 0.01, 0.05] {
                let q_n = project_to_pose(&model, &mut data, &target, sol.q + z * delta);
                assert!(objective(&q_n) >= objective(&sol.q) - 1e-12, "neighbour at {delta} is lower");
            }
        }
        assert!(outside >= 50 && inside >= 20, "{outside} starts with (16)'s q_D past the band, {inside} inside");
        eprintln!("q_D within limits: {outside} starts past the band (worst excess {worst_excess:.1e} rad), {inside} inside");
    }

    #[test]
    fn unreachable_target_reports_not_converged_and_stays_finite() {
        let model = panda();
        let mut data = RobotData::new(&model);
        let q = random_q(&model, &mut StdRng::seed_from_u64(8));
        let target = Isometry3::translation(3.0, 0.0, 0.5);
        let sol = solve_q_desired(&model, &mut data, &target, &q, &QDesiredSettings::default());
        assert!(!sol.converged);
        assert!(sol.q.iter().all(|x| x.is_finite()) && sol.residual.is_finite());
        assert!(sol.residual > 1.0);
    }
}
