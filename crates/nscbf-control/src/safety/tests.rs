//! Tests of the safety layer against independent oracles: exact active-set enumeration for the QP,
//! finite differences for Jacobians and for dh/dt along integrated trajectories, and invariants (tank,
//! finiteness, schema). Allocation: the workspace forbids unsafe code, so no counting allocator here.

use nalgebra::{SymmetricEigen, Vector3};
use nscbf_model::{Mat3x7, Mat7, RobotData, RobotModel, Vec7};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::barrier::{barrier_row, class_k, PointMotion, RowContext};
use super::capsule::{ClosestPoint, WorldSegment};
use super::qp::{QpRow, QpSolverSettings, TwoVarQp};
use super::tank::TankTick;
use super::*;

// ---------------------------------------------------------------------------------------------------
// Shared fixtures.

const URDF: &str = include_str!("../../../../models/panda.urdf");

fn panda() -> RobotModel {
    match RobotModel::from_urdf_str(URDF, "panda_link8") {
        Ok(m) => m,
        Err(e) => panic!("models/panda.urdf must load: {e}"),
    }
}

fn random_q(model: &RobotModel, rng: &mut StdRng) -> Vec7 {
    Vec7::from_fn(|i, _| rng.random_range(model.q_min()[i]..model.q_max()[i]))
}

fn random_vec7(rng: &mut StdRng, scale: f64) -> Vec7 {
    Vec7::from_fn(|_, _| rng.random_range(-scale..scale))
}

fn random_vec3(rng: &mut StdRng, scale: f64) -> Vector3<f64> {
    Vector3::from_fn(|_, _| rng.random_range(-scale..scale))
}

/// Everything a SafetyInput borrows, computed from (q, qd) with an SVD-free null space (eigenvector of
/// J^T J) so that the test does not depend on the controller's code.
struct State {
    data: RobotData,
    q: Vec7,
    qd: Vec7,
    mass_inv: Mat7,
    z: Vec7,
    n_t: Vec7,
    dq: Vec7,
    v_n: f64,
    m_n: f64,
    u: Vec7,
}

fn state(model: &RobotModel, q: Vec7, qd: Vec7, dq: Vec7, u: Vec7) -> State {
    let mut data = RobotData::new(model);
    model.update(&mut data, &q, &qd);
    let mass_inv = data.mass.try_inverse().unwrap_or_else(Mat7::identity);
    let jtj = data.jacobian.transpose() * data.jacobian;
    let eig = SymmetricEigen::new(jtj);
    let mut k = 0;
    for i in 1..7 {
        if eig.eigenvalues[i] < eig.eigenvalues[k] {
            k = i;
        }
    }
    let z: Vec7 = eig.eigenvectors.column(k).into_owned();
    let m_n = (z.transpose() * data.mass * z)[0];
    let n_t = data.mass * z / m_n;
    let v_n = n_t.dot(&qd);
    State { data, q, qd, mass_inv, z, n_t, dq, v_n, m_n, u }
}

fn input<'a>(model: &'a RobotModel, s: &'a State, obstacles: &'a [Obstacle], k_n: f64, d_n: f64, apply: bool) -> SafetyInput<'a> {
    SafetyInput {
        barrier: BarrierInput {
            model,
            data: &s.data,
            qd: &s.qd,
            mass_inv: &s.mass_inv,
            n_t: &s.n_t,
            z_dq: s.z.dot(&s.dq),
            v_n: s.v_n,
            u_nominal: &s.u,
            obstacles,
        },
        z: &s.z,
        dq: &s.dq,
        q: &s.q,
        spring_saturation: f64::INFINITY,
        spring_potential: 0.5 * s.z.dot(&s.dq).powi(2),
        m_n: s.m_n,
        k_n,
        d_n,
        dt: 1e-3,
        t: 0.0,
        apply_qp: apply,
        torque_step: 1.0,
    }
}

// ---------------------------------------------------------------------------------------------------
// QP against exact enumeration.

/// Exact minimiser of 1/2 (z0^2 + beta^2 z1^2) over {a_i . z <= b_i} by enumeration: the unconstrained
/// optimum, the projection onto every single row, the vertex of every pair of rows. Rows are normalised
/// first; a candidate is feasible when every normalised violation is <= tol. None: infeasible.
fn enumerate(rows: &[([f64; 2], f64)], beta: f64, tol: f64) -> Option<([f64; 2], f64)> {
    let unit: Vec<([f64; 2], f64)> = rows
        .iter()
        .map(|&(a, b)| {
            let n = a[0].hypot(a[1]);
            if n > 0.0 {
                ([a[0] / n, a[1] / n], b / n)
            } else {
                ([0.0, 0.0], if b >= 0.0 { 1.0 } else { -1.0 })
            }
        })
        .collect();
    let obj = |z: [f64; 2]| 0.5 * (z[0] * z[0] + beta * beta * z[1] * z[1]);
    let feasible = |z: [f64; 2]| unit.iter().all(|&(a, b)| a[0] * z[0] + a[1] * z[1] - b <= tol);
    let mut cands = vec![[0.0, 0.0]];
    let qi = [1.0, 1.0 / (beta * beta)];
    for &(a, b) in &unit {
        let denom = a[0] * a[0] * qi[0] + a[1] * a[1] * qi[1];
        if denom > 0.0 {
            cands.push([qi[0] * a[0] * b / denom, qi[1] * a[1] * b / denom]);
        }
    }
    for i in 0..unit.len() {
        for j in i + 1..unit.len() {
            let (ai, bi) = unit[i];
            let (aj, bj) = unit[j];
            let det = ai[0] * aj[1] - ai[1] * aj[0];
            if det.abs() > 1e-12 {
                cands.push([(bi * aj[1] - bj * ai[1]) / det, (ai[0] * bj - aj[0] * bi) / det]);
            }
        }
    }
    cands.into_iter().filter(|z| feasible(*z)).map(|z| (z, obj(z))).min_by(|x, y| x.1.total_cmp(&y.1))
}

fn max_violation(rows: &[([f64; 2], f64)], z: [f64; 2]) -> f64 {
    rows.iter()
        .map(|&(a, b)| {
            let n = a[0].hypot(a[1]);
            if n > 0.0 {
                (a[0] * z[0] + a[1] * z[1] - b) / n
            } else {
                -b
            }
        })
        .fold(f64::NEG_INFINITY, f64::max)
}

/// A random instance: a box like the positivity/upper bounds and up to 12 rows of mixed kinds
/// (generic, near-parallel to an earlier row, duplicated, zero, tank-like), random beta.
fn random_instance(rng: &mut StdRng) -> (Vec<QpRow>, [f64; 2], [f64; 2], f64) {
    let beta = 10f64.powf(rng.random_range(-1.5..1.5));
    let k_n = rng.random_range(1.0..100.0);
    let d_n = rng.random_range(0.5..40.0);
    let lo = [0.1 - k_n, 0.1 - d_n];
    let hi = [rng.random_range(1.0..1000.0), rng.random_range(1.0..200.0)];
    let m = rng.random_range(0..=12);
    let mut rows: Vec<QpRow> = Vec::new();
    for _ in 0..m {
        let kind = rng.random_range(0..10);
        let row = match kind {
            0 if !rows.is_empty() => {
                // Near-parallel to an earlier row.
                let r = rows[rng.random_range(0..rows.len())];
                let eps = 10f64.powf(rng.random_range(-9.0..-3.0));
                let (c, s) = (eps.cos(), eps.sin());
                QpRow { a: [c * r.a[0] - s * r.a[1], s * r.a[0] + c * r.a[1]], b: r.b + rng.random_range(-1.0..1.0) * eps, slack: 0.0 }
            }
            1 if !rows.is_empty() => rows[rng.random_range(0..rows.len())],
            2 => QpRow { a: [0.0, 0.0], b: rng.random_range(-1.0..1.0), slack: 0.0 },
            3 => QpRow { a: [rng.random_range(0.0..1.0), -rng.random_range(0.0..1e-2)], b: rng.random_range(-0.5..2.0), slack: 0.0 },
            _ => {
                let ang: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                let mag = 10f64.powf(rng.random_range(-3.0..3.0));
                QpRow { a: [mag * ang.cos(), mag * ang.sin()], b: mag * rng.random_range(-30.0..10.0), slack: 0.0 }
            }
        };
        rows.push(row);
    }
    (rows, lo, hi, beta)
}

#[test]
fn qp_matches_exact_enumeration_on_random_instances() {
    let mut rng = StdRng::seed_from_u64(7);
    let settings = QpSolverSettings::default();
    let n = 12_000;
    let (mut feasible, mut infeasible, mut ambiguous, mut almost, mut certified) = (0, 0, 0, 0, 0);
    let (mut worst_obj, mut worst_viol): (f64, f64) = (0.0, f64::NEG_INFINITY);
    // One instance per beta (P is fixed per episode); the row capacity exceeds every instance.
    for case in 0..n {
        let (rows, lo, hi, beta) = random_instance(&mut rng);
        let mut qp = match TwoVarQp::new(16, beta, None, &settings) {
            Ok(q) => q,
            Err(e) => panic!("setup: {e}"),
        };
        let sol = qp.solve(&rows, lo, hi);
        // The tiered wrapper (redundant rows dropped, smallest instance) must give the same answer.
        let mut tiered = match TieredQp::new(16, beta, None, &settings) {
            Ok(q) => q,
            Err(e) => panic!("setup: {e}"),
        };
        let t = tiered.solve(&rows, lo, hi);
        let mut all: Vec<([f64; 2], f64)> = rows.iter().map(|r| (r.a, r.b)).collect();
        all.extend([([1.0, 0.0], hi[0]), ([-1.0, 0.0], -lo[0]), ([0.0, 1.0], hi[1]), ([0.0, -1.0], -lo[1])]);
        let strict = enumerate(&all, beta, 1e-9);
        let loose = enumerate(&all, beta, 1e-6);
        if strict.is_some() != loose.is_some() {
            ambiguous += 1; // within 1e-6 of the feasibility boundary: either verdict is right
            continue;
        }
        match strict {
            Some((z_star, f_star)) => {
                feasible += 1;
                assert!(sol.accepted(), "case {case}: feasible instance, Clarabel says {:?}; rows {rows:?} lo {lo:?} hi {hi:?} beta {beta}", sol.status);
                assert!(t.accepted(), "case {case}: tiered says {:?} ({} it) vs {:?} ({} it); rows {rows:?} lo {lo:?} hi {hi:?} beta {beta}", t.status, t.iterations, sol.status, sol.iterations);
                almost += usize::from(sol.status == clarabel::solver::SolverStatus::AlmostSolved);
                let ft = 0.5 * (t.z[0] * t.z[0] + beta * beta * t.z[1] * t.z[1]);
                assert!((ft - f_star).abs() / f_star.max(1.0) <= 1e-7 && max_violation(&all, t.z) <= 1e-9, "case {case}: tiered {:?}", t.z);
                let f = 0.5 * (sol.z[0] * sol.z[0] + beta * beta * sol.z[1] * sol.z[1]);
                let err = (f - f_star).abs() / f_star.max(1.0);
                let viol = max_violation(&all, sol.z);
                worst_obj = worst_obj.max(err);
                worst_viol = worst_viol.max(viol);
                assert!(err <= 1e-7, "case {case}: objective {f} vs exact {f_star} (z {:?} vs {z_star:?})", sol.z);
                assert!(viol <= 1e-9, "case {case}: violation {viol:e}; z {:?} exact {z_star:?} rows {rows:?} lo {lo:?} hi {hi:?} beta {beta} status {:?}", sol.z, sol.status);
            }
            None => {
                infeasible += 1;
                // the tiered QP's polygon certifies it without Clarabel, unless within its margin
                certified += usize::from(t.calls == 0 && t.status == clarabel::solver::SolverStatus::PrimalInfeasible);
                assert!(
                    matches!(
                        sol.status,
                        clarabel::solver::SolverStatus::PrimalInfeasible | clarabel::solver::SolverStatus::AlmostPrimalInfeasible
                    ) && !t.accepted(),
                    "case {case}: infeasible instance, Clarabel says {:?} z {:?}",
                    sol.status,
                    sol.z
                );
            }
        }
    }
    println!(
        "QP oracle: {n} instances, {feasible} feasible, {infeasible} infeasible ({certified} certified by the polygon), \
         {ambiguous} within 1e-6 of the boundary, {almost} AlmostSolved; worst relative objective error {worst_obj:.2e}, \
         worst violation {worst_viol:.2e}"
    );
    assert!(certified * 100 >= 99 * infeasible, "the polygon certifies {certified} of {infeasible} infeasible instances");
    assert!(feasible > 3000 && infeasible > 3000, "both verdicts must be well represented");
    assert!(ambiguous * 100 < n, "boundary cases must be rare ({ambiguous})");
}

#[test]
fn qp_update_in_place_equals_fresh_solve() {
    let mut rng = StdRng::seed_from_u64(11);
    let settings = QpSolverSettings::default();
    for slack in [None, Some(50.0)] {
        let mut reused = match TwoVarQp::new(16, 0.7, slack, &settings) {
            Ok(q) => q,
            Err(e) => panic!("{e}"),
        };
        for _ in 0..300 {
            let (mut rows, lo, hi, _) = random_instance(&mut rng);
            for r in rows.iter_mut() {
                r.slack = rng.random_range(0.0..1.0);
            }
            let a = reused.solve(&rows, lo, hi);
            let mut fresh = match TwoVarQp::new(16, 0.7, slack, &settings) {
                Ok(q) => q,
                Err(e) => panic!("{e}"),
            };
            let b = fresh.solve(&rows, lo, hi);
            assert_eq!(a.status, b.status);
            assert_eq!(a.iterations, b.iterations);
            for k in 0..2 {
                assert!((a.z[k] - b.z[k]).abs() <= 1e-12 * (1.0 + b.z[k].abs()), "{:?} vs {:?}", a.z, b.z);
            }
            assert!((a.s - b.s).abs() <= 1e-12 * (1.0 + b.s.abs()));
        }
    }
}

#[test]
fn slack_qp_is_feasible_where_rows_carry_a_slack() {
    // Barrier rows that contradict each other are satisfiable with a slack; the slack is the least one.
    let settings = QpSolverSettings::default();
    let mut qp = match TwoVarQp::new(4, 1.0, Some(1.0), &settings) {
        Ok(q) => q,
        Err(e) => panic!("{e}"),
    };
    // dk <= -2 and -dk <= -2 (dk >= 2), both with slack coefficient 1: optimum dk = 0, s = 2 would cost
    // 4; with cost 1/2 dk^2 + s^2 the optimum is dk = 0, s = 2 (symmetric), objective 4.
    let rows = [QpRow { a: [1.0, 0.0], b: -2.0, slack: 1.0 }, QpRow { a: [-1.0, 0.0], b: -2.0, slack: 1.0 }];
    let sol = qp.solve(&rows, [-10.0, -10.0], [10.0, 10.0]);
    assert!(sol.accepted(), "{:?}", sol.status);
    assert!(sol.z[0].abs() < 1e-7 && (sol.s - 2.0).abs() < 1e-7, "{sol:?}");
    // Rows without a slack stay hard: an infeasible hard pair is reported infeasible.
    let hard = [QpRow { a: [1.0, 0.0], b: -2.0, slack: 0.0 }, QpRow { a: [-1.0, 0.0], b: -2.0, slack: 0.0 }];
    let sol = qp.solve(&hard, [-10.0, -10.0], [10.0, 10.0]);
    assert!(!sol.accepted(), "{:?}", sol.status);
}

// ---------------------------------------------------------------------------------------------------
// Tank.

#[test]
fn tank_repair_keeps_energy_at_or_above_delta_for_any_proposal() {
    let mut rng = StdRng::seed_from_u64(3);
    let delta = 0.01;
    let mut energy: f64 = 0.02;
    let mut dk_prev = 0.0;
    let mut min_seen = f64::INFINITY;
    for _ in 0..200_000 {
        let d_n = rng.random_range(0.1..20.0);
        let tick = TankTick::new(energy, dk_prev, rng.random_range(0.0..4.0), rng.random_range(-2.0..2.0), 1e-3, d_n, delta);
        // Arbitrary proposals, including ones far outside the tank row (as an AlmostSolved answer or a
        // bug could give); damping kept non-negative as the box guarantees.
        let proposal = [rng.random_range(-50.0..200.0), rng.random_range(0.1 - d_n..50.0)];
        let z = tick.repair(proposal);
        assert!(z[0] <= proposal[0] && z[1] == proposal[1], "repair only lowers dk");
        energy = tick.energy_after(z).min(2.0);
        assert!(energy >= delta, "T = {energy} < delta");
        min_seen = min_seen.min(energy);
        dk_prev = z[0];
    }
    println!("tank: min T over 200k random ticks {min_seen:.3e} (delta {delta})");
}

#[test]
fn tank_row_is_the_energy_balance() {
    let tick = TankTick::new(0.5, 0.3, 2.0, 0.4, 1e-3, 5.0, 0.01);
    let row = tick.row();
    for z in [[0.0, 0.0], [1.0, -2.0], [-3.0, 7.0]] {
        // A_T z <= b_T  <=>  T_f >= delta, with equal slack.
        let lhs = row.b - (row.a[0] * z[0] + row.a[1] * z[1]);
        assert!((lhs - (tick.energy_after(z) - 0.01)).abs() < 1e-14);
    }
    // Shutdown (dk = -k_n <= dk_prev, dd = 0) only adds energy.
    assert!(tick.energy_after([-10.0, 0.0]) >= 0.5);
}

// ---------------------------------------------------------------------------------------------------
// Barrier rows: edge cases.

fn synthetic_row(settings: &SafetySettings, d: f64, d_s_extra: f64, jac: Mat3x7, v_o: Vector3<f64>) -> super::BarrierRow {
    let qd = Vec7::from_fn(|i, _| 0.3 * (i as f64 - 3.0));
    let minv = Mat7::identity() * 2.0;
    let mcq = Vec7::from_element(0.1);
    let n_t = Vec7::from_element(0.2);
    let u = Vec7::from_element(1.0);
    let ctx = RowContext { n_t: &n_t, z_dq: 0.3, v_n: -0.2, u_nominal: &u };
    let seg = WorldSegment { a: Vector3::new(-0.1, 0.0, 0.0), e: Vector3::new(0.2, 0.0, 0.0), e_dot: Vector3::new(0.0, 0.1, 0.0) };
    let p = Vector3::new(0.0, d, 0.0);
    let cp = ClosestPoint::compute(&seg, &p, None);
    let ob = Obstacle::sphere(p, v_o, 0.1);
    let motion = PointMotion::from_jacobian(&jac, &Vector3::new(0.01, -0.02, 0.03), &cp.n, &qd, &minv, &mcq);
    barrier_row(settings, &ctx, &seg, &cp, &motion, 0.05 + d_s_extra, &ob)
}

#[test]
fn class_k_is_odd_and_finite_for_fractional_omega() {
    for omega in [0.3, 0.5, 1.0, 1.5, 2.0, 2.7] {
        for h in [-5.0, -1e-300, -0.0, 0.0, 1e-300, 0.37, 3.0] {
            let v = class_k(h, omega);
            assert!(v.is_finite());
            assert_eq!(v, -class_k(-h, omega));
            assert!(v * h >= 0.0);
            // The shortcuts for omega = 1, 1.5, 2 agree with powf to an ulp.
            let pow = h.signum() * h.abs().powf(omega);
            assert!((v - pow).abs() <= 2.0 * f64::EPSILON * pow.abs(), "omega {omega}, h {h}: {v} vs {pow}");
        }
    }
    assert!((class_k(-4.0, 0.5) + 2.0).abs() < 1e-15);
}

#[test]
fn barrier_edge_cases_are_finite_and_defined() {
    let mut rng = StdRng::seed_from_u64(5);
    let jac = Mat3x7::from_fn(|_, _| rng.random_range(-1.0..1.0));
    let v_o = Vector3::new(0.0, -0.5, 0.1);
    let s = SafetySettings { omega: 0.5, ..SafetySettings::default() };
    // D_s = 0.15: outside, at, inside the safety distance, and on the segment (d = 0).
    for d in [0.5, 0.15 + 1e-6, 0.15, 0.15 - 1e-9, 0.1, 1e-12, 0.0] {
        let row = synthetic_row(&s, d, 0.0, jac, v_o);
        assert!(row.is_finite(), "d = {d}: {row:?}");
        let d_s = row.d - row.gap;
        assert!((d_s - 0.15).abs() < 1e-15);
        assert_eq!(row.inside, d < d_s);
        if d < d_s {
            // Signed root: h = -sqrt(2 a (D_s - d)) + d_dot.
            let expect = -(2.0 * s.a_br * (d_s - d)).sqrt() + row.d_dot;
            assert!((row.h - expect).abs() < 1e-12, "h {} vs {expect}", row.h);
        }
        if d == 0.0 || d == 1e-12 {
            assert!(row.n_fallback && (row.n.norm() - 1.0).abs() < 1e-12);
            // The paper's multiplication by d_i makes A_BF vanish with d_i.
            assert!(row.a_bf.iter().all(|x| x.abs() < 1e-9));
        }
    }
    // h < 0 with fractional omega: the class-K term is negative, finite.
    let row = synthetic_row(&s, 0.1, 0.0, jac, v_o);
    assert!(row.h < 0.0 && row.kappa < 0.0 && row.kappa.is_finite());
    // The sqrt floor bounds the a/sqrt term at d = D_s.
    let at = synthetic_row(&s, 0.15, 0.0, jac, v_o);
    assert!(at.floored);
    // Zero Jacobian (rank loss): A_BF = 0 and A' = 0, b stays finite.
    let zero = synthetic_row(&s, 0.4, 0.0, Mat3x7::zeros(), v_o);
    assert!(zero.is_finite() && zero.a_bf.iter().all(|x| *x == 0.0) && zero.a_z == [0.0, 0.0]);
    // Relaxed rows: beyond activation_distance the row is 0 <= 1.
    let far = SafetySettings { activation_distance: 0.3, ..s.clone() };
    let r = synthetic_row(&far, 0.5, 0.0, jac, v_o);
    assert!(r.relaxed && r.a_z == [0.0, 0.0] && r.b_z == 1.0);
    // Still-obstacle form ignores v_o.
    let still = SafetySettings { obstacle_motion: ObstacleMotion::Still, ..s.clone() };
    let a = synthetic_row(&still, 0.5, 0.0, jac, v_o);
    let b = synthetic_row(&still, 0.5, 0.0, jac, Vector3::zeros());
    assert_eq!(a.h, b.h);
    assert_eq!(a.b_bf, b.b_bf);
    // The acceleration bound tightens b by d * bound.
    let acc = SafetySettings { obstacle_accel_bound: 2.0, ..s.clone() };
    let r0 = synthetic_row(&s, 0.5, 0.0, jac, v_o);
    let r1 = synthetic_row(&acc, 0.5, 0.0, jac, v_o);
    assert!((r0.b_bf - r1.b_bf - 0.5 * 2.0).abs() < 1e-12);
}

#[test]
fn layer_on_degenerate_states_returns_finite_z_and_keeps_the_tank() {
    // At rest with q = q_D (Z dq = 0, v_N = 0) every row is 0 in z: an approaching head makes the QP
    // infeasible, the shutdown applies, and everything stays finite.
    let model = panda();
    let q = model.q_mid();
    let s = state(&model, q, Vec7::zeros(), Vec7::zeros(), Vec7::zeros());
    let mut layer = match SafetyLayer::new(&SafetySettings { infeasible: InfeasiblePolicy::Shutdown, ..SafetySettings::default() }, &model, 4) {
        Ok(l) => l,
        Err(e) => panic!("{e}"),
    };
    let elbow = s.data.frame_poses[4].translation.vector;
    let obstacles = [
        Obstacle::sphere(elbow + Vector3::new(0.0, 0.25, 0.0), Vector3::new(0.0, -1.0, 0.0), 0.1),
        Obstacle::sphere(elbow, Vector3::zeros(), 0.1), // d -> 0 on a segment
        Obstacle::sphere(Vector3::new(f64::NAN, 0.0, 0.0), Vector3::zeros(), 0.1),
    ];
    let dec = layer.filter(&input(&model, &s, &obstacles, 20.0, 5.0, true));
    let t = layer.telemetry();
    assert!(dec.z.iter().all(|x| x.is_finite()));
    assert_eq!(t.obstacles_dropped, 1);
    assert!(layer.rows().iter().all(|r| r.is_finite()));
    assert!(t.infeasible && t.fallback == Fallback::Shutdown && t.unsatisfiable_rows > 0, "{t:?}");
    // The spring goes off at the stiffness rate limit (k_rate_limit dt per tick), the damping is kept.
    let k_step = SafetySettings::default().k_rate_limit * 1e-3;
    assert!((dec.z[0] + k_step).abs() < 1e-12 && dec.z[1] == 0.0, "{:?}", dec.z);
    assert!(t.tank >= SafetySettings::default().tank.delta);
    assert_eq!(t.infeasible_ticks, 1);
    // Least-violation policy: same state, the slack QP absorbs the violation.
    let mut slack = match SafetyLayer::new(&SafetySettings { infeasible: InfeasiblePolicy::LeastViolation, ..SafetySettings::default() }, &model, 4) {
        Ok(l) => l,
        Err(e) => panic!("{e}"),
    };
    let dec = slack.filter(&input(&model, &s, &obstacles, 20.0, 5.0, true));
    let t = slack.telemetry();
    assert!(t.infeasible && t.fallback == Fallback::LeastViolation && t.slack > 0.0, "{t:?}");
    assert!(dec.z.iter().all(|x| x.is_finite()));
}

// ---------------------------------------------------------------------------------------------------
// Against finite differences on the Panda.

#[test]
fn point_jacobian_of_the_closest_point_matches_finite_differences() {
    let model = panda();
    let mut rng = StdRng::seed_from_u64(9);
    let mut data = RobotData::new(&model);
    let mut jac = Mat3x7::zeros();
    let mut worst: f64 = 0.0;
    for _ in 0..50 {
        let q = random_q(&model, &mut rng);
        let qd = random_vec7(&mut rng, 1.0);
        model.update(&mut data, &q, &qd);
        let p = Vector3::new(rng.random_range(-0.6..0.6), rng.random_range(-0.6..0.6), rng.random_range(0.0..1.2));
        for cap in model.capsules() {
            let seg = WorldSegment::compute(&data, cap.frame, &cap.a, &cap.b, &frame_angular_velocity(&model, &data, cap.frame, &qd));
            let cp = ClosestPoint::compute(&seg, &p, None);
            let jdot_qd = super::capsule::point_kinematics(&model, &data, cap.frame, &cp.rho, &mut jac);
            // rho held on the link: its coordinates in the link frame stay fixed.
            let local = data.frame_poses[cap.frame].inverse_transform_point(&cp.rho.into());
            let h = 1e-6;
            let mut d2 = RobotData::new(&model);
            let mut at = |q: &Vec7| {
                model.update_kinematics(&mut d2, q);
                (d2.frame_poses[cap.frame] * local).coords
            };
            for j in 0..7 {
                let mut qp = q;
                qp[j] += h;
                let mut qm = q;
                qm[j] -= h;
                let fd = (at(&qp) - at(&qm)) / (2.0 * h);
                worst = worst.max((fd - jac.column(j)).norm());
            }
            // Jdot qd: derivative of J(q(t)) qd along qd, for the same material point.
            let mut jp = Mat3x7::zeros();
            let mut jm = Mat3x7::zeros();
            let mut d3 = RobotData::new(&model);
            let world = |q: &Vec7, d3: &mut RobotData| {
                model.update_kinematics(d3, q);
                (d3.frame_poses[cap.frame] * local).coords
            };
            let wp = world(&(q + qd * h), &mut d3);
            model.point_jacobian(&d3, cap.frame, &wp, &mut jp);
            let wm = world(&(q - qd * h), &mut d3);
            model.point_jacobian(&d3, cap.frame, &wm, &mut jm);
            let fd = (jp - jm) * qd / (2.0 * h);
            worst = worst.max((fd - jdot_qd).norm() / (1.0 + qd.norm()));
        }
    }
    println!("J_i, Jdot_i qd vs central differences: worst error {worst:.2e}");
    assert!(worst < 1e-7, "{worst}");
}

/// omega = J_w qd from the frame's Jacobian (the definition).
fn frame_angular_velocity(model: &RobotModel, data: &RobotData, frame: usize, qd: &Vec7) -> Vector3<f64> {
    let mut jac = nscbf_model::Mat6x7::zeros();
    model.frame_jacobian(data, frame, &mut jac);
    jac.fixed_rows::<3>(3) * qd
}

#[test]
fn per_body_point_motion_equals_the_one_from_the_point_jacobian() {
    // What the layer forms per body (BodyTerms) against the products of each closest point's own J_i.
    let model = panda();
    let mut rng = StdRng::seed_from_u64(12);
    let mut data = RobotData::new(&model);
    let (mut jac, mut bodies) = (Mat3x7::zeros(), super::capsule::BodyTerms::default());
    let mut worst: f64 = 0.0;
    for _ in 0..50 {
        let (q, qd) = (random_q(&model, &mut rng), random_vec7(&mut rng, 1.0));
        model.update(&mut data, &q, &qd);
        let minv = data.mass.cholesky().map(|c| c.inverse()).unwrap_or_else(Mat7::zeros);
        let mcq = minv * (data.coriolis * qd);
        bodies.update(&model, &data, &qd, &minv, &mcq);
        let p = Vector3::new(rng.random_range(-0.6..0.6), rng.random_range(-0.6..0.6), rng.random_range(0.0..1.2));
        for cap in model.capsules() {
            let seg = WorldSegment::compute(&data, cap.frame, &cap.a, &cap.b, &frame_angular_velocity(&model, &data, cap.frame, &qd));
            let cp = ClosestPoint::compute(&seg, &p, None);
            let jdot_qd = super::capsule::point_kinematics(&model, &data, cap.frame, &cp.rho, &mut jac);
            let omega = frame_angular_velocity(&model, &data, cap.frame, &qd);
            assert!((bodies.angular_velocity(&model, cap.frame) - omega).amax() < 1e-13 * (1.0 + omega.amax()));
            let want = PointMotion::from_jacobian(&jac, &jdot_qd, &cp.n, &qd, &minv, &mcq);
            let got = bodies.point(&model, &data, cap.frame, &cp.rho, &cp.n);
            let scale = 1.0 + want.minv_jt_n.amax() + want.velocity.amax() + want.j_minv_c_qd.amax();
            let err = [(got.velocity - want.velocity).amax(), (got.j_minv_c_qd - want.j_minv_c_qd).amax(), (got.minv_jt_n - want.minv_jt_n).amax()];
            assert_eq!(got.jdot_qd, want.jdot_qd);
            worst = worst.max(err.iter().fold(0.0, |a: f64, &b| a.max(b)) / scale);
        }
    }
    assert!(worst < 1e-13, "per-body products differ from J_i's by {worst} (relative)");
}

/// Rigid-body derivative M qdd = u - C qd (u: the gravity-compensated input of (21), no external force).
fn qdd(model: &RobotModel, data: &mut RobotData, q: &Vec7, qd: &Vec7, u: &Vec7) -> Vec7 {
    model.update(data, q, qd);
    let rhs = u - data.coriolis * qd;
    data.mass.cholesky().map(|c| c.solve(&rhs)).unwrap_or_else(Vec7::zeros)
}

fn rk4(model: &RobotModel, data: &mut RobotData, q: &Vec7, qd: &Vec7, u: &Vec7, dt: f64) -> (Vec7, Vec7) {
    let k1q = *qd;
    let k1v = qdd(model, data, q, qd, u);
    let k2q = qd + k1v * (dt / 2.0);
    let k2v = qdd(model, data, &(q + k1q * (dt / 2.0)), &k2q, u);
    let k3q = qd + k2v * (dt / 2.0);
    let k3v = qdd(model, data, &(q + k2q * (dt / 2.0)), &k3q, u);
    let k4q = qd + k3v * dt;
    let k4v = qdd(model, data, &(q + k3q * dt), &k4q, u);
    (q + (k1q + k2q * 2.0 + k3q * 2.0 + k4q) * (dt / 6.0), qd + (k1v + k2v * 2.0 + k3v * 2.0 + k4v) * (dt / 6.0))
}

/// Per pair: h, the closest points' regime (link point interior, obstacle point interior) and d - D_s.
type PairState = (f64, (bool, bool), f64);

/// h of every pair at (q, qd) with obstacle `ob`.
fn h_at(model: &RobotModel, layer: &mut SafetyLayer, q: &Vec7, qd: &Vec7, ob: &Obstacle) -> Vec<PairState> {
    let s = state(model, *q, *qd, Vec7::zeros(), Vec7::zeros());
    layer.evaluate_barriers(&BarrierInput {
        model,
        data: &s.data,
        qd,
        mass_inv: &s.mass_inv,
        n_t: &s.n_t,
        z_dq: 0.0,
        v_n: 0.0,
        u_nominal: &s.u,
        obstacles: std::slice::from_ref(ob),
    });
    layer.rows().iter().map(|r| (r.h, (r.interior, r.obstacle_interior), r.gap)).collect()
}

/// `ob` after `t` seconds at constant velocities (both ends of a capsule: its points move linearly).
fn advanced(ob: &Obstacle, t: f64) -> Obstacle {
    let shape = match ob.shape {
        ObstacleShape::Sphere => ObstacleShape::Sphere,
        ObstacleShape::Capsule { end, end_velocity } => ObstacleShape::Capsule { end: end + end_velocity * t, end_velocity },
    };
    Obstacle { position: ob.position + ob.velocity * t, shape, ..*ob }
}

/// h along the trajectory from (q, qd) under constant u, `t` seconds ahead (negative: back), the obstacle
/// moving at constant velocity; 10 RK4 substeps.
fn h_along(model: &RobotModel, layer: &mut SafetyLayer, q: &Vec7, qd: &Vec7, u: &Vec7, ob: &Obstacle, t: f64) -> Vec<PairState> {
    let mut data = RobotData::new(model);
    let (mut qt, mut vt) = (*q, *qd);
    for _ in 0..10 {
        (qt, vt) = rk4(model, &mut data, &qt, &vt, u, t / 10.0);
    }
    h_at(model, layer, &qt, &vt, &advanced(ob, t))
}

/// Finite differences of h along integrated trajectories against the row's prediction
/// d dh/dt = -A_BF u + b_BF - kappa. The derivative is Richardson-extrapolated from central differences at
/// `step` and 2 `step` (error O(step^4)). Returns the worst error relative to 1 + |prediction| over pairs
/// whose closest points keep their regime (interior/endpoint, on the link and on the obstacle) and the
/// sign of d - D_s over the stencil, and that are clear of the sqrt floor (|2 a (d - D_s)| >= (3
/// sqrt_floor)^2). `capsule`: the obstacle is a moving, turning capsule (random length up to 0.4 m, its
/// ends at independent velocities) instead of a sphere.
fn fd_barrier_error(settings: &SafetySettings, seed: u64, step: f64, capsule: bool) -> (f64, usize, usize) {
    let model = panda();
    let mut rng = StdRng::seed_from_u64(seed);
    let mut layer = match SafetyLayer::new(settings, &model, 1) {
        Ok(l) => l,
        Err(e) => panic!("{e}"),
    };
    let mut worst: f64 = 0.0;
    let (mut checked, mut both_slide) = (0, 0);
    let clear = (3.0 * settings.sqrt_floor).powi(2) / (2.0 * settings.a_br);
    // Capsules: more samples, so that enough pairs have both closest points sliding (the 2x2 term).
    for _ in 0..if capsule { 150 } else { 40 } {
        let q = random_q(&model, &mut rng);
        let qd = random_vec7(&mut rng, 1.0);
        let u = random_vec7(&mut rng, 5.0);
        let position = Vector3::new(rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5), rng.random_range(0.1..1.0));
        let velocity = random_vec3(&mut rng, 0.5);
        let ob = if capsule {
            let end = position + random_vec3(&mut rng, 0.4);
            Obstacle::capsule(position, velocity, end, velocity + random_vec3(&mut rng, 0.5), 0.1)
        } else {
            Obstacle::sphere(position, velocity, 0.1)
        };
        let s0 = state(&model, q, qd, Vec7::zeros(), u);
        layer.evaluate_barriers(&BarrierInput {
            model: &model,
            data: &s0.data,
            qd: &qd,
            mass_inv: &s0.mass_inv,
            n_t: &s0.n_t,
            z_dq: 0.0,
            v_n: 0.0,
            u_nominal: &s0.u,
            obstacles: std::slice::from_ref(&ob),
        });
        let pred: Vec<(f64, f64)> = layer
            .rows()
            .iter()
            .map(|r| {
                let au: f64 = (0..7).map(|k| r.a_bf[k] * u[k]).sum();
                ((-au + r.b_bf - r.kappa) / r.d, r.d)
            })
            .collect();
        let h0 = h_at(&model, &mut layer, &q, &qd, &ob);
        let stencil: Vec<Vec<PairState>> =
            [-2.0, -1.0, 1.0, 2.0].iter().map(|k| h_along(&model, &mut layer, &q, &qd, &u, &ob, k * step)).collect();
        for i in 0..pred.len() {
            let regular = stencil.iter().all(|h| h[i].1 == h0[i].1 && (h[i].2 > 0.0) == (h0[i].2 > 0.0) && h[i].2.abs() >= clear);
            if !regular || pred[i].1 < 1e-3 {
                continue;
            }
            let c1 = (stencil[2][i].0 - stencil[1][i].0) / (2.0 * step);
            let c2 = (stencil[3][i].0 - stencil[0][i].0) / (4.0 * step);
            let fd = (4.0 * c1 - c2) / 3.0;
            worst = worst.max((fd - pred[i].0).abs() / (1.0 + pred[i].0.abs()));
            checked += 1;
            both_slide += usize::from(h0[i].1 == (true, true));
        }
    }
    (worst, checked, both_slide)
}

#[test]
fn barrier_row_predicts_dh_dt_along_trajectories() {
    let s = SafetySettings { omega: 0.7, ..SafetySettings::default() };
    let (e1, n1, _) = fd_barrier_error(&s, 21, 1e-4, false);
    let (e2, ..) = fd_barrier_error(&s, 21, 2e-4, false);
    println!("dh/dt: row vs extrapolated differences over {n1} pairs: worst rel. error {e1:.2e} (step 1e-4), {e2:.2e} (step 2e-4)");
    assert!(n1 > 200, "{n1}");
    // What remains is the O(step^4) truncation of the extrapolated difference: small, and shrinking
    // ~16x when the step halves (a modelling error would not shrink).
    assert!(e1 < 1e-5, "{e1}");
    assert!(e1 < 1e-8 || e2 > 8.0 * e1, "{e1} vs {e2}: not truncation");
    // Inside the safety distance (signed root), same agreement.
    let inside = SafetySettings { margin: 0.3, ..s.clone() };
    let (e4, n4, _) = fd_barrier_error(&inside, 22, 1e-4, false);
    let (e5, ..) = fd_barrier_error(&inside, 22, 5e-5, false);
    println!("dh/dt inside D_s (margin 0.3): worst rel. error {e4:.2e} over {n4} pairs (step 1e-4), {e5:.2e} (5e-5)");
    assert!(n4 > 100 && e4 < 1e-5, "{e4} {n4}");
    assert!(e5 < 1e-8 || e4 > 8.0 * e5, "{e4} vs {e5}: not truncation");
    // Without the sliding correction the paper's row misses d'' of a sliding closest point.
    let paper = SafetySettings { sliding_correction: false, ..s };
    let (e3, ..) = fd_barrier_error(&paper, 21, 1e-4, false);
    println!("dh/dt without the sliding correction: worst rel. error {e3:.2e}");
    assert!(e3 > 1e-2, "the sliding term must matter: {e3}");
}

#[test]
fn capsule_obstacle_row_predicts_dh_dt_along_trajectories() {
    // The same check with a moving, turning capsule: both closest points slide (on the link and on the
    // obstacle), the obstacle's point moves at its own interpolated velocity.
    let s = SafetySettings { omega: 0.7, ..SafetySettings::default() };
    let (e1, n1, both) = fd_barrier_error(&s, 31, 1e-4, true);
    let (e2, ..) = fd_barrier_error(&s, 31, 2e-4, true);
    println!("capsule obstacle dh/dt: worst rel. error {e1:.2e} over {n1} pairs ({both} with both points sliding; step 1e-4), {e2:.2e} (step 2e-4)");
    assert!(n1 > 600 && both > 25, "{n1} {both}");
    assert!(e1 < 1e-5, "{e1}");
    assert!(e1 < 1e-8 || e2 > 8.0 * e1, "{e1} vs {e2}: not truncation");
    let inside = SafetySettings { margin: 0.3, ..s.clone() };
    let (e4, n4, _) = fd_barrier_error(&inside, 32, 1e-4, true);
    println!("capsule obstacle dh/dt inside D_s: worst rel. error {e4:.2e} over {n4} pairs");
    assert!(n4 > 300 && e4 < 1e-5, "{e4} {n4}");
    // Dropping the obstacle's sliding (treating it as a sphere at its closest point) is measurably wrong.
    let paper = SafetySettings { sliding_correction: false, ..s };
    let (e3, ..) = fd_barrier_error(&paper, 31, 1e-4, true);
    assert!(e3 > 1e-2, "the sliding terms must matter: {e3}");
}

/// Closest points of two segments by brute force: a grid over s, and for each s the exact t (a
/// point-segment projection), refined by golden-section search around the best s.
fn brute_segment_distance(a: &Vector3<f64>, e: &Vector3<f64>, c: &Vector3<f64>, f: &Vector3<f64>) -> f64 {
    let at = |s: f64| {
        let p = a + e * s;
        let ff = f.norm_squared();
        let t = if ff > 0.0 { ((p - c).dot(f) / ff).clamp(0.0, 1.0) } else { 0.0 };
        (p - c - f * t).norm()
    };
    let n = 400;
    let best = (0..=n).map(|i| i as f64 / n as f64).fold((0.0, f64::INFINITY), |b, s| if at(s) < b.1 { (s, at(s)) } else { b });
    let (mut lo, mut hi) = ((best.0 - 1.0 / n as f64).max(0.0), (best.0 + 1.0 / n as f64).min(1.0));
    let g = (5f64.sqrt() - 1.0) / 2.0;
    for _ in 0..100 {
        let (x1, x2) = (hi - g * (hi - lo), lo + g * (hi - lo));
        if at(x1) < at(x2) {
            hi = x2;
        } else {
            lo = x1;
        }
    }
    at(0.5 * (lo + hi)).min(best.1)
}

#[test]
fn segment_closest_points_match_brute_force_including_degenerate_and_parallel() {
    let mut rng = StdRng::seed_from_u64(41);
    let mut worst: f64 = 0.0;
    let mut cases = 0;
    for k in 0..3000 {
        let a = random_vec3(&mut rng, 0.5);
        let e = random_vec3(&mut rng, 0.4);
        let c = random_vec3(&mut rng, 0.5);
        // Every fifth case a special one: parallel, anti-parallel, nearly parallel, collinear, a point.
        let f = match k % 10 {
            0 => e * rng.random_range(-2.0..2.0),
            2 => e * 0.7 + random_vec3(&mut rng, 1e-7),
            4 => Vector3::zeros(),
            6 => e * 1.3,
            8 => random_vec3(&mut rng, 1e-12),
            _ => random_vec3(&mut rng, 0.4),
        };
        let c = if k % 10 == 6 { a + e * rng.random_range(-1.0..1.0) } else { c };
        let (s, t) = super::capsule::segment_parameters(&a, &e, &c, &f);
        assert!((0.0..=1.0).contains(&s) && (0.0..=1.0).contains(&t), "{s} {t}");
        let d = (a + e * s - c - f * t).norm();
        let brute = brute_segment_distance(&a, &e, &c, &f);
        // Ours is a feasible pair, so d >= the true minimum (the brute force is within 1e-12 of it).
        // Segments within 1e-6 rad of parallel are taken as parallel (one point at an end): that costs
        // at most their length times the sine of the angle.
        let sin = e.cross(&f).norm() / (e.norm() * f.norm()).max(1e-300);
        let parallel = e.norm() * f.norm() > 0.0 && sin * sin <= 1e-12;
        let allowed = if parallel { 1e-9 + 2.0 * e.norm().max(f.norm()) * sin } else { 1e-9 };
        assert!(d - brute <= allowed, "case {k}: {d} vs brute force {brute}");
        worst = worst.max((d - brute) / allowed);
        cases += 1;
    }
    println!("segment closest points vs brute force over {cases} cases: worst excess {worst:.2} of its bound");
}

#[test]
fn capsule_obstacle_rows_are_finite_on_touching_parallel_and_degenerate_segments() {
    let model = panda();
    let s = state(&model, model.q_mid(), Vec7::from_element(0.3), Vec7::zeros(), Vec7::zeros());
    let mut layer = match SafetyLayer::new(&SafetySettings::default(), &model, 8) {
        Ok(l) => l,
        Err(e) => panic!("{e}"),
    };
    // The capsule of link 4 in the world: obstacles through it, along it, crossing it, of zero length.
    let cap = &model.capsules()[3];
    let pose = s.data.frame_poses[cap.frame];
    let (a, b) = ((pose * nalgebra::Point3::from(cap.a)).coords, (pose * nalgebra::Point3::from(cap.b)).coords);
    let mid = (a + b) * 0.5;
    let across = (b - a).cross(&Vector3::z()).normalize() * 0.2;
    let v = Vector3::new(0.0, -0.3, 0.1);
    let obstacles = [
        Obstacle::capsule(a, v, b, v, 0.05),                       // on the link's own segment
        Obstacle::capsule(a + across, v, b + across, v, 0.05),     // parallel, 0.2 m off
        Obstacle::capsule(mid - across, v, mid + across, -v, 0.05), // crossing it through its middle
        Obstacle::capsule(mid + across, v, mid + across, v, 0.05),  // zero length: a sphere
        Obstacle::sphere(mid + across, v, 0.05),
    ];
    layer.evaluate_barriers(&BarrierInput {
        model: &model,
        data: &s.data,
        qd: &s.qd,
        mass_inv: &s.mass_inv,
        n_t: &s.n_t,
        z_dq: 0.1,
        v_n: 0.1,
        u_nominal: &s.u,
        obstacles: &obstacles,
    });
    let rows = layer.rows();
    assert!(rows.iter().all(|r| r.is_finite()), "{rows:?}");
    let on_link = |o: usize| rows.iter().find(|r| r.capsule == 3 && r.obstacle == o).copied();
    let (Some(touch), Some(par), Some(cross), Some(zero), Some(sphere)) = (on_link(0), on_link(1), on_link(2), on_link(3), on_link(4)) else {
        panic!("rows missing")
    };
    assert!(touch.d < 1e-9 && touch.n_fallback && (touch.n.norm() - 1.0).abs() < 1e-12);
    assert!((par.d - 0.2).abs() < 1e-9, "parallel: {}", par.d);
    assert!(!(par.interior && par.obstacle_interior), "parallel: one closest point at an end, not both sliding");
    assert!(cross.d < 1e-9 && cross.interior && cross.obstacle_interior && cross.n_fallback);
    // The fallback direction of crossing segments is normal to both.
    let (f, _) = obstacles[2].axis();
    assert!(cross.n.dot(&(b - a)).abs() < 1e-9 && cross.n.dot(&f).abs() < 1e-9);
    // A zero-length capsule is the sphere: the same row.
    assert_eq!((zero.h, zero.b_bf, zero.d), (sphere.h, sphere.b_bf, sphere.d));
}

// ---------------------------------------------------------------------------------------------------
// Layer invariants: tank, finiteness, allocation, schema, settings.

#[test]
fn layer_random_sequences_keep_tank_and_finiteness() {
    let model = panda();
    let mut rng = StdRng::seed_from_u64(13);
    for policy in [InfeasiblePolicy::Shutdown, InfeasiblePolicy::LeastViolation] {
        let settings = SafetySettings {
            infeasible: policy,
            tank: TankSettings { initial: 0.05, delta: 0.01, max: 0.2, ..TankSettings::default() },
            omega: 0.6,
            // Random states tick after tick: without rate limits, so that Clarabel sees unrelated problems.
            k_rate_limit: 1e9,
            d_rate_limit: 1e9,
            z_rate_share: 1e9,
            ..SafetySettings::default()
        };
        let mut layer = match SafetyLayer::new(&settings, &model, 3) {
            Ok(l) => l,
            Err(e) => panic!("{e}"),
        };
        let mut solved = 0;
        let mut min_tank = f64::INFINITY;
        for tick in 0..1500 {
            let q = random_q(&model, &mut rng);
            let s = state(&model, q, random_vec7(&mut rng, 1.5), random_vec7(&mut rng, 0.5), random_vec7(&mut rng, 10.0));
            let obstacles: Vec<Obstacle> = (0..rng.random_range(0..=3))
                .map(|_| Obstacle {
                    position: Vector3::new(rng.random_range(-0.7..0.7), rng.random_range(-0.7..0.7), rng.random_range(0.0..1.2)),
                    velocity: random_vec3(&mut rng, 1.0),
                    radius: 0.1,
                    shape: ObstacleShape::Sphere,
                })
                .collect();
            let dec = layer.filter(&input(&model, &s, &obstacles, 20.0, 4.0, true));
            layer.commit();
            let t = layer.telemetry();
            assert!(dec.z.iter().all(|x| x.is_finite()), "tick {tick}");
            assert!(t.tank >= settings.tank.delta, "tick {tick}: T = {}", t.tank);
            if t.fallback != Fallback::Shutdown {
                assert!(t.k_applied >= settings.eps_k - 1e-12 && t.d_applied >= settings.eps_d - 1e-12, "{t:?}");
                assert!(t.k_applied <= settings.k_max + 1e-9 && t.d_applied <= settings.d_max + 1e-9);
            }
            solved += usize::from(t.qp_status == QpStatus::Solved || t.slack_status == QpStatus::Solved);
            min_tank = min_tank.min(t.tank);
            let json = match serde_json::to_string(t) {
                Ok(j) => j,
                Err(e) => panic!("{e}"),
            };
            assert!(!json.contains("NaN"));
        }
        println!("{policy:?}: {solved} ticks solved by Clarabel, {} infeasible, min T {min_tank:.4}", layer.telemetry().infeasible_ticks);
        assert!(solved > 50);
    }
}

#[test]
fn telemetry_keys_equal_schema_properties() {
    let model = panda();
    let layer = match SafetyLayer::new(&SafetySettings::default(), &model, 2) {
        Ok(l) => l,
        Err(e) => panic!("{e}"),
    };
    let value = match serde_json::to_value(layer.telemetry()) {
        Ok(v) => v,
        Err(e) => panic!("{e}"),
    };
    let schema: serde_json::Value = match serde_json::from_str(SAFETY_TELEMETRY_SCHEMA) {
        Ok(v) => v,
        Err(e) => panic!("schema is not JSON: {e}"),
    };
    let mut keys: Vec<&String> = value.as_object().map(|o| o.keys().collect()).unwrap_or_default();
    let mut props: Vec<&String> = schema["properties"].as_object().map(|o| o.keys().collect()).unwrap_or_default();
    keys.sort();
    props.sort();
    assert_eq!(keys, props);
    for r in schema["required"].as_array().into_iter().flatten() {
        assert!(value.get(r.as_str().unwrap_or("")).is_some(), "required {r} missing");
    }
    assert_eq!(value["h"].as_array().map(|a| a.len()), Some(model.capsules().len()));
}

#[test]
fn settings_deserialize_validate_and_name_keys() {
    let s: SafetySettings = match serde_json::from_str(r#"{"a_br": 2.0, "tank": {"initial": 0.5}, "infeasible": "shutdown", "obstacle_motion": "still"}"#) {
        Ok(s) => s,
        Err(e) => panic!("{e}"),
    };
    assert_eq!(s.a_br, 2.0);
    assert_eq!(s.tank.initial, 0.5);
    assert_eq!(s.tank.delta, TankSettings::default().delta);
    assert_eq!(s.infeasible, InfeasiblePolicy::Shutdown);
    assert!(s.validate().is_ok());
    assert!(serde_json::from_str::<SafetySettings>(r#"{"a_brr": 1.0}"#).is_err());
    assert!(serde_json::from_str::<SafetySettings>(r#"{"tank": {"min": 1.0}}"#).is_err());
    let bad = |s: SafetySettings| s.validate().err().map(|e| e.key);
    assert_eq!(bad(SafetySettings { a_br: 0.0, ..SafetySettings::default() }), Some("a_br".into()));
    assert_eq!(
        bad(SafetySettings { tank: TankSettings { initial: 0.001, ..TankSettings::default() }, ..SafetySettings::default() }),
        Some("tank.initial".into())
    );
    assert_eq!(bad(SafetySettings { beta: -1.0, ..SafetySettings::default() }), Some("beta".into()));
    assert_eq!(bad(SafetySettings { alpha_fraction: 1.0, ..SafetySettings::default() }), Some("alpha_fraction".into()));
    assert_eq!(
        bad(SafetySettings { solver: QpSolverSettings { max_iter: 0, ..QpSolverSettings::default() }, ..SafetySettings::default() }),
        Some("solver.max_iter".into())
    );
}

#[test]
fn alpha_follows_bound_19() {
    // lambda = M_N |Z|^2 = 2; k = 8, d = 4, k_C |Z dq| = 0.5 * 2 = 1: min(2, 4, 4 / 6) = 2/3.
    let a = super::alpha::alpha(0.5, 8.0, 4.0, 2.0, 1.0, 0.5, 2.0);
    assert!((a - 0.5 * 4.0 / 6.0).abs() < 1e-15);
    assert_eq!(super::alpha::alpha(0.5, 0.0, 4.0, 2.0, 1.0, 0.5, 2.0), 0.0);
    assert_eq!(super::alpha::alpha(0.5, 8.0, 0.0, 2.0, 1.0, 0.5, 2.0), 0.0);
}

#[test]
fn qp_with_a_zero_optimum_is_solved_exactly_at_any_capacity() {
    // Found by the oracle test: Clarabel stalled (MaxIterations) on this instance at some capacities.
    // z = 0 satisfies every row, so it is the optimum and no solve is needed.
    let rows = [QpRow { a: [0.039187570181181526, -0.8177352319694567], b: 2.115549191687678, slack: 0.0 }; 2];
    let (lo, hi) = ([-33.852981710088564, -16.882074572497142], [689.8023684760672, 4.795744209462048]);
    for cap in [2usize, 3, 5, 9, 16] {
        let mut qp = match TwoVarQp::new(cap, 0.12146559360343924, None, &QpSolverSettings::default()) {
            Ok(q) => q,
            Err(e) => panic!("{e}"),
        };
        let s = qp.solve(&rows, lo, hi);
        assert!(s.trivial && s.z == [0.0, 0.0] && s.accepted());
    }
}

#[test]
fn reduced_qp_gives_the_full_qps_z_on_random_instances_with_many_rows() {
    // 40 rows (the scale of several people's sphere covers): TieredQp starts from the REDUCED_ROWS rows
    // nearest to binding and adds violated ones; the full instance sees every row at once. Same verdict,
    // same z (both polished to the exact vertex, or within Clarabel's tolerance when not).
    let mut rng = StdRng::seed_from_u64(10);
    let settings = QpSolverSettings::default();
    let (mut compared, mut reduced_more_than_once) = (0, 0);
    for case in 0..600 {
        let beta = 10f64.powf(rng.random_range(-1.0..1.0));
        let lo = [-rng.random_range(1.0..100.0), -rng.random_range(0.5..40.0)];
        let hi = [rng.random_range(1.0..1000.0), rng.random_range(1.0..200.0)];
        // Rows of nearby obstacle points: directions spread around a common one, most far from binding.
        let centre: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        let rows: Vec<QpRow> = (0..40)
            .map(|_| {
                let ang = centre + rng.random_range(-1.2..1.2);
                let mag = 10f64.powf(rng.random_range(-1.0..1.0));
                QpRow { a: [mag * ang.cos(), mag * ang.sin()], b: mag * rng.random_range(-8.0..6.0), slack: 0.0 }
            })
            .collect();
        let mut full = TwoVarQp::new(40, beta, None, &settings).unwrap_or_else(|e| panic!("{e}"));
        let mut tiered = TieredQp::new(40, beta, None, &settings).unwrap_or_else(|e| panic!("{e}"));
        let f = full.solve(&rows, lo, hi);
        let r = tiered.solve(&rows, lo, hi);
        assert_eq!(f.accepted(), r.accepted(), "case {case}: full {:?}, reduced {:?}", f.status, r.status);
        if f.accepted() {
            compared += 1;
            let scale = 1.0 + f.z[0].hypot(f.z[1]);
            let dz = (f.z[0] - r.z[0]).hypot(f.z[1] - r.z[1]);
            assert!(dz <= 1e-6 * scale, "case {case}: full z {:?}, reduced z {:?}", f.z, r.z);
            reduced_more_than_once += usize::from(r.iterations > f.iterations + 3);
        }
    }
    assert!(compared > 200, "only {compared} feasible instances");
    eprintln!("reduced vs full QP: {compared} feasible instances agree; {reduced_more_than_once} needed more reduced solves");
}

// ---------------------------------------------------------------------------------------------------
// The least-violation fallback and the speed rows against exact enumeration; the tank against (38)-(43).

/// Solves the 3x3 system [a0 a1 a2; ...] x = b by Cramer's rule; None when singular.
fn solve3(m: [[f64; 3]; 3], b: [f64; 3]) -> Option<[f64; 3]> {
    let det = |m: [[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(m);
    if d.abs() < 1e-12 {
        return None;
    }
    let mut x = [0.0; 3];
    for (k, xk) in x.iter_mut().enumerate() {
        let mut mk = m;
        for r in 0..3 {
            mk[r][k] = b[r];
        }
        *xk = det(mk) / d;
    }
    Some(x)
}

/// Exact min s over {a_i z - c_i s <= b_i, lo <= z <= hi, s >= 0} by enumerating every vertex of the
/// 3-D polyhedron (triples of active planes). None: infeasible.
/// The fallback's first-stage polyhedron in (z0, z1, s) as planes a x <= b: the rows (a z - c s <= b), the
/// box and s >= 0.
fn slack_polyhedron(rows: &[QpRow], lo: [f64; 2], hi: [f64; 2]) -> Vec<([f64; 3], f64)> {
    let mut planes: Vec<([f64; 3], f64)> = rows.iter().map(|r| ([r.a[0], r.a[1], -r.slack], r.b)).collect();
    planes.extend([
        ([1.0, 0.0, 0.0], hi[0]),
        ([-1.0, 0.0, 0.0], -lo[0]),
        ([0.0, 1.0, 0.0], hi[1]),
        ([0.0, -1.0, 0.0], -lo[1]),
        ([0.0, 0.0, -1.0], 0.0),
    ]);
    planes
}

fn exact_min_slack(rows: &[QpRow], lo: [f64; 2], hi: [f64; 2]) -> Option<f64> {
    let planes = slack_polyhedron(rows, lo, hi);
    let feasible = |x: [f64; 3]| {
        planes.iter().all(|(a, b)| {
            let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt().max(1e-300);
            (a[0] * x[0] + a[1] * x[1] + a[2] * x[2] - b) / n <= 1e-9 * (1.0 + b.abs() / n)
        })
    };
    let mut best: Option<f64> = None;
    let n = planes.len();
    for i in 0..n {
        for j in i + 1..n {
            for k in j + 1..n {
                let (pi, pj, pk) = (planes[i], planes[j], planes[k]);
                if let Some(x) = solve3([pi.0, pj.0, pk.0], [pi.1, pj.1, pk.1]) {
                    if feasible(x) && best.is_none_or(|b| x[2] < b) {
                        best = Some(x[2]);
                    }
                }
            }
        }
    }
    best
}

#[test]
fn least_violation_matches_exact_enumeration() {
    // The two stages at the default weight, where s comes first (the least violation itself); a lower
    // weight trades s against |z| (weighted_first_stage_is_the_exact_minimum_of_its_objective). The second
    // stage at fallback_min_gain 0 (the default) and 0.2 (docs/soundness.md): the least-cost z among those
    // within the accepted violation, which lies between s and the nominal z's worst violation.
    let settings = SafetySettings::default();
    for min_gain in [settings.fallback_min_gain, 0.2] {
        let mut rng = StdRng::seed_from_u64(21);
        let (mut cases, mut worst_s, mut worst_obj, mut nearer) = (0, 0.0f64, 0.0f64, 0);
        for case in 0..1500 {
            // 2-5 barrier-like rows with a slack coefficient (d_i in 0.15..0.6 m), 0-2 hard rows through the
            // box (tank-like or speed-like), a box like the layer's.
            let beta = 1.0;
            let (rows, lo, hi) = random_fallback_instance(&mut rng);
            let cap = rows.len();
            let mut plain = TieredQp::new(cap, beta, None, &settings.solver).unwrap_or_else(|e| panic!("{e}"));
            let mut slack =
                TieredQp::new(cap, beta, Some(settings.slack_weight), &settings.solver).unwrap_or_else(|e| panic!("{e}"));
            let mut scratch = Vec::with_capacity(cap);
            let Some(s_exact) = exact_min_slack(&rows, lo, hi) else { continue };
            let z_nominal = [0.0_f64.clamp(lo[0], hi[0]), 0.0_f64.clamp(lo[1], hi[1])];
            let lv = least_violation(&mut plain, &mut slack, &rows, &mut scratch, lo, hi, z_nominal, min_gain);
            let z = lv.z.unwrap_or_else(|| panic!("case {case}: first stage failed: {:?}", lv.first.status));
            cases += 1;
            // s is the least worst violation up to the weighting's trade-off, never below it.
            let s = lv.first.s;
            assert!(s >= s_exact - 1e-6, "case {case}: s {s} below the exact minimum {s_exact}");
            worst_s = worst_s.max((s - s_exact) / (1.0 + s_exact));
            // z violates no slack row by more than the accepted violation (beyond solver tolerance), which is
            // s where the DoF removes at least min_gain of the nominal worst violation s_0 (computed here from
            // the rows), at most s_0 otherwise; no hard row, no box edge.
            assert!(lv.second.accepted(), "case {case}: the relaxed plain QP must be feasible: {:?}", lv.second.status);
            let s_0 = rows.iter().filter(|r| r.slack > 0.0).map(|r| (r.a[0] * z_nominal[0] + r.a[1] * z_nominal[1] - r.b) / r.slack).fold(f64::NEG_INFINITY, f64::max);
            let accepted = accepted_violation(s, s_0, min_gain);
            assert!(accepted >= s && (accepted <= s_0.max(s)), "case {case}: accepted {accepted} outside [{s}, {s_0}]");
            if min_gain == 0.0 || s_0 <= 0.0 || (s_0 - s) >= min_gain * s_0 {
                assert_eq!(accepted, s, "case {case}: the DoF's gain is large enough for the plain least violation");
            }
            let s_relaxed = relaxed_slack(accepted);
            for r in &rows {
                let v = r.a[0] * z[0] + r.a[1] * z[1] - r.b - r.slack * s_relaxed;
                assert!(v <= 1e-6 * (1.0 + r.b.abs()), "case {case}: row {r:?} violated by {v} at z {z:?}");
            }
            assert!(z[0] >= lo[0] - 1e-9 && z[0] <= hi[0] + 1e-9 && z[1] >= lo[1] - 1e-9 && z[1] <= hi[1] + 1e-9);
            // And it is the least-cost z at that violation: the enumeration of the relaxed plain problem.
            let mut relaxed: Vec<([f64; 2], f64)> = rows.iter().map(|r| (r.a, r.b + r.slack * s_relaxed)).collect();
            relaxed.extend([([1.0, 0.0], hi[0]), ([-1.0, 0.0], -lo[0]), ([0.0, 1.0], hi[1]), ([0.0, -1.0], -lo[1])]);
            if let Some((_, f_star)) = enumerate(&relaxed, beta, 1e-7) {
                let f = 0.5 * (z[0] * z[0] + beta * beta * z[1] * z[1]);
                worst_obj = worst_obj.max((f - f_star) / f_star.max(1.0));
                assert!(f <= f_star + 1e-6 * f_star.max(1.0), "case {case}: objective {f} above the exact {f_star}");
                // the tolerance is used: z nearer nominal than the tight optimum, where the band allows it
                let tight: Vec<([f64; 2], f64)> = rows
                    .iter()
                    .map(|r| (r.a, r.b + r.slack * relaxed_slack(s)))
                    .chain([([1.0, 0.0], hi[0]), ([-1.0, 0.0], -lo[0]), ([0.0, 1.0], hi[1]), ([0.0, -1.0], -lo[1])])
                    .collect();
                if let Some((_, f_tight)) = enumerate(&tight, beta, 1e-7) {
                    assert!(f <= f_tight + 1e-6 * f_tight.max(1.0), "case {case}: a wider band cannot cost more");
                    nearer += usize::from(f < f_tight - 1e-6 * f_tight.max(1.0));
                }
            }
        }
        println!(
            "least violation, min_gain {min_gain}: {cases} instances, worst (s - s*)/(1 + s*) {worst_s:.2e}, worst \
             objective excess {worst_obj:.2e}, {nearer} nearer nominal than at min_gain 0"
        );
        assert!(cases > 1000);
        assert!(worst_s < 1e-2, "the first stage's weighting trades s for |z| too much: {worst_s}");
        if min_gain > 0.0 {
            assert!(nearer > 50, "the wider band changed z in only {nearer} instances");
        } else {
            assert_eq!(nearer, 0);
        }
    }
}

#[test]
fn speed_rows_bound_what_z_adds_to_joint_and_null_space_speeds() {
    // Independent of the rows' shortcut M^-1 N^T = Z^T / M_N: the full qdd = M^-1 (u + N^T [Z dq, -v_N] z
    // - C qd) at the applied z. Every joint and v_N must keep qdd <= max(gamma (limit - qd), qdd at z = 0)
    // (and the mirror image), and z must be the exact optimum of all the tick's rows (enumeration).
    let model = panda();
    let settings = SafetySettings { k_rate_limit: 1e9, d_rate_limit: 1e9, z_rate_share: 1e9, ..SafetySettings::default() };
    let mut layer = SafetyLayer::new(&settings, &model, 1).unwrap_or_else(|e| panic!("{e}"));
    let mut rng = StdRng::seed_from_u64(23);
    let (mut checked, mut binding) = (0, 0);
    for tick in 0..1500 {
        let q = random_q(&model, &mut rng);
        let s = state(&model, q, random_vec7(&mut rng, 2.0), random_vec7(&mut rng, 1.0), random_vec7(&mut rng, 20.0));
        let elbow = s.data.frame_poses[4].translation.vector;
        let head = [Obstacle::sphere(elbow + random_vec3(&mut rng, 0.4), random_vec3(&mut rng, 1.0), 0.1)];
        let inp = input(&model, &s, &head, rng.random_range(1.0..50.0), rng.random_range(0.5..10.0), true);
        let dec = layer.filter(&inp);
        if layer.telemetry().fallback != Fallback::None {
            continue;
        }
        let z = dec.z;
        let lever = s.z.dot(&s.dq);
        let qdd_at = |z: [f64; 2]| s.mass_inv * (s.u + s.n_t * (lever * z[0] - s.v_n * z[1]) - s.data.coriolis * s.qd);
        let (a0, a) = (qdd_at([0.0; 2]), qdd_at(z));
        let (g, f) = (settings.speed_gamma, settings.speed_limit_fraction);
        for i in 0..8 {
            let (speed, acc0, acc, limit) = if i < 7 {
                (s.qd[i], a0[i], a[i], f * model.qd_max()[i])
            } else {
                (s.v_n, s.n_t.dot(&a0), s.n_t.dot(&a), settings.nullspace_speed_limit)
            };
            let tol = 1e-6 * (1.0 + acc.abs());
            assert!(acc <= (g * (limit - speed)).max(acc0) + tol, "tick {tick} row {i}: qdd {acc} > max({}, {acc0})", g * (limit - speed));
            assert!(-acc <= (g * (limit + speed)).max(-acc0) + tol, "tick {tick} row {i}: -qdd {} > max({}, {})", -acc, g * (limit + speed), -acc0);
            binding += usize::from((acc - (g * (limit - speed)).max(acc0)).abs() < 1e-6 || (acc + (g * (limit + speed)).max(-acc0)).abs() < 1e-6);
        }
        let (lo, hi) = layer.last_box();
        let mut all: Vec<([f64; 2], f64)> = layer.qp_rows().iter().map(|r| (r.a, r.b)).collect();
        all.extend([([1.0, 0.0], hi[0]), ([-1.0, 0.0], -lo[0]), ([0.0, 1.0], hi[1]), ([0.0, -1.0], -lo[1])]);
        if let Some((_, f_star)) = enumerate(&all, settings.beta, 1e-9) {
            let f = 0.5 * (z[0] * z[0] + settings.beta * settings.beta * z[1] * z[1]);
            assert!((f - f_star).abs() <= 1e-7 * f_star.max(1.0), "tick {tick}: objective {f} vs exact {f_star}");
        }
        checked += 1;
    }
    println!("speed rows: {checked} ticks checked, {binding} rows binding");
    assert!(checked > 100 && binding > 10, "{checked} checked, {binding} binding");
}

#[test]
fn tank_follows_38_to_43_over_a_sequence() {
    // (38): T(t_f) = T(t_s) + int P_D - int P_K, with (39) P_D = (d_n + dd_n)/2 |v_N - alpha Z dq|^2 and
    // (40) P_K = k_dot/2 |dq|^2, integrated tick by tick (k_dot dt = dk(t_f) - dk(t_s)); and the row
    // (41)-(43) equals T(t_f) >= delta. Written from the paper, not from tank.rs.
    let mut rng = StdRng::seed_from_u64(29);
    let dt = 1e-3;
    let delta = 0.01;
    let (mut t_paper, mut dk_prev) = (3.0, 0.0);
    for _ in 0..5000 {
        let (d_n, alpha): (f64, f64) = (rng.random_range(0.5..10.0), rng.random_range(0.0..2.0));
        let dq = random_vec7(&mut rng, 1.0);
        let (v_n, z_dq) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
        let w = v_n - alpha * z_dq;
        let z = [rng.random_range(-d_n.min(3.0)..3.0), rng.random_range(-0.5 * d_n..5.0)];
        let tick = TankTick::new(t_paper, dk_prev, 0.5 * dq.dot(&dq), w, dt, d_n, delta);
        let p_d = (d_n + z[1]) / 2.0 * w * w;
        let p_k_dt = (z[0] - dk_prev) / 2.0 * dq.dot(&dq);
        let t_next = t_paper + p_d * dt - p_k_dt;
        assert!((tick.energy_after(z) - t_next).abs() <= 1e-12 * (1.0 + t_next.abs()));
        // (42), (43) literally.
        let a_t = [0.5 * dq.dot(&dq), -dt / 2.0 * w * w];
        let b_t = d_n * dt / 2.0 * w * w + dk_prev / 2.0 * dq.dot(&dq) + t_paper - delta;
        let row = tick.row();
        assert!((row.a[0] - a_t[0]).abs() < 1e-15 && (row.a[1] - a_t[1]).abs() < 1e-15 && (row.b - b_t).abs() < 1e-12);
        if (t_next - delta).abs() > 1e-9 {
            assert_eq!(a_t[0] * z[0] + a_t[1] * z[1] <= b_t, t_next >= delta, "the row must say T(t_f) >= delta");
        }
        if t_next >= delta {
            t_paper = t_next;
            dk_prev = z[0];
        }
    }
}

#[test]
fn recorded_names_equal_the_serialized_ones() {
    use QpStatus::*;
    for st in [Unsolved, Skipped, ZeroFeasible, Solved, AlmostSolved, PrimalInfeasible, DualInfeasible, AlmostPrimalInfeasible,
               AlmostDualInfeasible, MaxIterations, MaxTime, NumericalError, InsufficientProgress, CallbackTerminated] {
        assert_eq!(serde_json::to_value(st).ok(), Some(serde_json::Value::from(st.as_str())));
    }
    for f in [Fallback::None, Fallback::LeastViolation, Fallback::Nominal, Fallback::Shutdown] {
        assert_eq!(serde_json::to_value(f).ok(), Some(serde_json::Value::from(f.as_str())));
    }
}

/// Random instances like least_violation_matches_exact_enumeration's: barrier-like rows with a slack
/// coefficient, hard rows satisfied at z = 0, a box like the layer's.
fn random_fallback_instance(rng: &mut StdRng) -> (Vec<QpRow>, [f64; 2], [f64; 2]) {
    let lo = [rng.random_range(-10.0..-0.1), rng.random_range(-3.4..-0.1)];
    let hi = [rng.random_range(0.1..20.0), rng.random_range(0.1..50.0)];
    let mut rows: Vec<QpRow> = (0..rng.random_range(2..=5))
        .map(|_| QpRow { a: [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0)], b: rng.random_range(-3.0..1.0), slack: rng.random_range(0.15..0.6) })
        .collect();
    for _ in 0..rng.random_range(0..=2) {
        rows.push(QpRow { a: [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0)], b: rng.random_range(0.0..5.0), slack: 0.0 });
    }
    (rows, lo, hi)
}

/// min 1/2 (z0^2 + beta^2 z1^2) + w s^2 over the rows (a z - c s <= b), the box and 0 <= s, by enumerating
/// every set of at most three active constraints (the optimum of a convex QP solves one of these
/// equality-constrained problems): the least objective among the feasible solutions.
fn exact_weighted_first_stage(rows: &[QpRow], lo: [f64; 2], hi: [f64; 2], beta: f64, w: f64) -> Option<([f64; 3], f64)> {
    use nalgebra::{DMatrix, DVector};
    let planes = slack_polyhedron(rows, lo, hi);
    let p = [1.0, beta * beta, 2.0 * w];
    let f = |x: &[f64; 3]| 0.5 * (p[0] * x[0] * x[0] + p[1] * x[1] * x[1] + p[2] * x[2] * x[2]);
    let feasible = |x: &[f64; 3]| planes.iter().all(|(a, b)| a[0] * x[0] + a[1] * x[1] + a[2] * x[2] - b <= 1e-9 * (1.0 + b.abs()));
    let n = planes.len();
    let mut subsets: Vec<Vec<usize>> = vec![vec![]];
    for i in 0..n {
        subsets.push(vec![i]);
        for j in i + 1..n {
            subsets.push(vec![i, j]);
            for k in j + 1..n {
                subsets.push(vec![i, j, k]);
            }
        }
    }
    let mut best: Option<([f64; 3], f64)> = None;
    for set in subsets {
        let m = set.len();
        let mut kkt = DMatrix::<f64>::zeros(3 + m, 3 + m);
        let mut rhs = DVector::<f64>::zeros(3 + m);
        for d in 0..3 {
            kkt[(d, d)] = p[d];
        }
        for (r, &c) in set.iter().enumerate() {
            for d in 0..3 {
                kkt[(3 + r, d)] = planes[c].0[d];
                kkt[(d, 3 + r)] = planes[c].0[d];
            }
            rhs[3 + r] = planes[c].1;
        }
        let Some(sol) = kkt.lu().solve(&rhs) else { continue };
        let x = [sol[0], sol[1], sol[2]];
        if x.iter().all(|v| v.is_finite()) && feasible(&x) && best.is_none_or(|(_, fb)| f(&x) < fb) {
            best = Some((x, f(&x)));
        }
    }
    best
}

#[test]
fn weighted_first_stage_is_the_exact_minimum_of_its_objective() {
    // A low slack_weight (100, docs/soundness.md) is a trade-off, not "s first": the first stage must be the
    // exact minimiser of 1/2 |W_z z|^2 + w s^2 over its polyhedron, checked by active-set enumeration.
    let settings = SafetySettings { slack_weight: 100.0, ..SafetySettings::default() };
    let (beta, w) = (1.0, settings.slack_weight);
    let mut rng = StdRng::seed_from_u64(22);
    let (mut cases, mut worst, mut traded) = (0, 0.0f64, 0);
    for case in 0..1500 {
        let (rows, lo, hi) = random_fallback_instance(&mut rng);
        let cap = rows.len();
        let mut plain = TieredQp::new(cap, beta, None, &settings.solver).unwrap_or_else(|e| panic!("{e}"));
        let mut slack = TieredQp::new(cap, beta, Some(w), &settings.solver).unwrap_or_else(|e| panic!("{e}"));
        let mut scratch = Vec::with_capacity(cap);
        let Some((x_star, f_star)) = exact_weighted_first_stage(&rows, lo, hi, beta, w) else { continue };
        let lv = least_violation(&mut plain, &mut slack, &rows, &mut scratch, lo, hi, [0.0; 2], 0.0);
        assert!(lv.first.accepted(), "case {case}: {:?}", lv.first.status);
        let (z, s) = (lv.first.z, lv.first.s);
        let f = 0.5 * (z[0] * z[0] + beta * beta * z[1] * z[1]) + w * s * s;
        worst = worst.max((f - f_star) / f_star.max(1.0));
        assert!(f <= f_star + 1e-6 * f_star.max(1.0), "case {case}: objective {f} above the exact {f_star} at {x_star:?}");
        if let Some(s_min) = exact_min_slack(&rows, lo, hi) {
            traded += usize::from(s > s_min + 1e-3);
        }
        cases += 1;
    }
    println!("weighted first stage: {cases} instances, worst objective excess {worst:.2e}, {traded} trade s for |z|");
    assert!(cases > 1000);
    assert!(traded > 100, "the weight trades nothing: the test says little ({traded})");
}
