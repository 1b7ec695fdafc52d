//! The two-variable QP (45) with Clarabel, built once and updated in place every tick.
//!
//! Problem in z = [dk_n, dd_n] (and an optional slack s >= 0):
//!
//! ```text
//! min 1/2 (dk^2 + beta^2 dd^2) + w s^2   s.t.  a_i . z - c_i s <= b_i,  lo <= z <= hi,  0 <= s <= S_CAP
//! ```
//!
//! Internally the variables are scaled to y = [dk, beta dd, sqrt(2 w) s] so that the cost is 1/2 |y|^2
//! (P = I, fixed for the episode), and every row is normalised to unit length in y. Equilibration is then
//! unnecessary and is switched off: Clarabel computes its scaling once at setup, and a scaling computed
//! from the first tick's data would be stale for every later tick. A row whose right-hand side lies
//! beyond the box's circumscribed sphere is replaced by a constant row of the same verdict (`0 <= 1` if it
//! is redundant inside the box, `0 <= -1` if it excludes the whole box); so is a zero row. This keeps the
//! data small and the verdict exact.

// `!(x > 0.0)` on purpose: a NaN must fail the check.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::time::Instant;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
};
use serde::{Deserialize, Serialize};

use crate::error::SettingsError;

/// Upper bound on the slack s (units of d/dt h, m/s^2): a bounded box keeps the row replacement exact.
pub const S_CAP: f64 = 1e3;

/// Clarabel settings exposed to scenarios (`[controller.safety.solver]`); everything else is fixed.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct QpSolverSettings {
    /// Interior-point iterations at most (Clarabel's `max_iter`).
    pub max_iter: u32,
    /// Wall-clock limit of one solve (s); past it the status is MaxTime and the fallback runs. Default
    /// infinity: a simulation must not depend on the machine's load (set it for real-time use).
    #[serde(with = "crate::settings::infinity_as_null")]
    pub time_limit: f64,
    /// Absolute and relative duality-gap tolerance.
    pub tol_gap: f64,
    /// Primal/dual feasibility tolerance.
    pub tol_feas: f64,
    /// Infeasibility certificate tolerance (absolute and relative).
    pub tol_infeas: f64,
}

impl Default for QpSolverSettings {
    fn default() -> Self {
        // Clarabel's own defaults; the exact polish (see `polish`) brings accepted answers to ~1e-14.
        Self { max_iter: 100, time_limit: f64::INFINITY, tol_gap: 1e-8, tol_feas: 1e-8, tol_infeas: 1e-8 }
    }
}

impl QpSolverSettings {
    /// Checks ranges; keys are relative to `[controller.safety]`.
    pub fn validate(&self) -> Result<(), SettingsError> {
        if self.max_iter == 0 {
            return Err(SettingsError::new("solver.max_iter", "must be >= 1"));
        }
        for (key, v) in [
            ("solver.time_limit", self.time_limit),
            ("solver.tol_gap", self.tol_gap),
            ("solver.tol_feas", self.tol_feas),
            ("solver.tol_infeas", self.tol_infeas),
        ] {
            if !(v > 0.0) {
                return Err(SettingsError::new(key, format!("must be > 0, got {v}")));
            }
        }
        Ok(())
    }

    /// Clarabel settings: these tolerances, presolve off and zeros kept (both needed by `update_A`,
    /// `update_b`), no equilibration (see the module doc), quiet, and no iterative refinement of the KKT
    /// solves: with unit rows and P = I the system is well conditioned, the polish makes an accepted
    /// answer exact, and refinement was 35 % of Clarabel's instructions per solve with the same torques
    /// bit for bit on the join_boxes trace (docs/performance.md).
    pub fn clarabel(&self) -> Result<DefaultSettings<f64>, String> {
        DefaultSettingsBuilder::default()
            .max_iter(self.max_iter)
            .time_limit(self.time_limit)
            .verbose(false)
            .tol_gap_abs(self.tol_gap)
            .tol_gap_rel(self.tol_gap)
            .tol_feas(self.tol_feas)
            .tol_infeas_abs(self.tol_infeas)
            .tol_infeas_rel(self.tol_infeas)
            .presolve_enable(false)
            .input_sparse_dropzeros(false)
            .equilibrate_enable(false)
            .iterative_refinement_enable(false)
            .build()
            .map_err(|e| e.to_string())
    }
}

/// One general row `a . z - slack * s <= b` (slack >= 0 is only used by the slack instance).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct QpRow {
    /// Coefficients of dk_n and dd_n.
    pub a: [f64; 2],
    /// Right-hand side.
    pub b: f64,
    /// Coefficient of -s (0 for rows that must hold exactly, e.g. the tank row).
    pub slack: f64,
}

/// The outcome of one solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QpSolution {
    /// Clarabel's status.
    pub status: SolverStatus,
    /// z = [dk_n, dd_n] (meaningful when the status is Solved or AlmostSolved).
    pub z: [f64; 2],
    /// Slack s (0 without a slack variable).
    pub s: f64,
    /// Interior-point iterations.
    pub iterations: u32,
    /// Wall-clock time of update + solve (microseconds).
    pub solve_time_us: f64,
    /// z = 0 satisfied every row: the optimum without calling Clarabel.
    pub trivial: bool,
    /// Clarabel solves behind this answer (0 or 1).
    pub calls: u32,
}

impl QpSolution {
    /// A verdict reached without calling Clarabel: z = 0, no iterations, no time.
    pub fn without_solve(status: SolverStatus, trivial: bool) -> Self {
        QpSolution { status, z: [0.0; 2], s: 0.0, iterations: 0, solve_time_us: 0.0, trivial, calls: 0 }
    }

    /// Solved, or AlmostSolved (accepted, reduced accuracy).
    pub fn accepted(&self) -> bool {
        matches!(self.status, SolverStatus::Solved | SolverStatus::AlmostSolved)
    }
}

/// A QP's outcome as recorded: Clarabel's status, or what the layer decided without calling it.
/// Serialized as the variant's name (the strings /safety has always carried).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub enum QpStatus {
    /// Not solved (before the first tick, or the second stage of a fallback that did not run).
    #[default]
    Unsolved,
    /// The QP was not applied (no_qp, no_ns).
    Skipped,
    /// z = 0 satisfied every row: the optimum, Clarabel not called.
    ZeroFeasible,
    /// Clarabel: solved.
    Solved,
    /// Clarabel: solved to reduced accuracy (accepted).
    AlmostSolved,
    /// Clarabel: no z satisfies the rows.
    PrimalInfeasible,
    /// Clarabel: unbounded (cannot happen with the box).
    DualInfeasible,
    /// Clarabel: infeasible to reduced accuracy.
    AlmostPrimalInfeasible,
    /// Clarabel: unbounded to reduced accuracy.
    AlmostDualInfeasible,
    /// Clarabel: iteration limit.
    MaxIterations,
    /// Clarabel: time limit.
    MaxTime,
    /// Clarabel: numerical error (or more rows than the instance holds).
    NumericalError,
    /// Clarabel: stalled.
    InsufficientProgress,
    /// Clarabel: stopped by a callback (unused).
    CallbackTerminated,
}

impl QpStatus {
    /// The name as recorded (the variant's name).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Unsolved => "Unsolved",
            Self::Skipped => "Skipped",
            Self::ZeroFeasible => "ZeroFeasible",
            Self::Solved => "Solved",
            Self::AlmostSolved => "AlmostSolved",
            Self::PrimalInfeasible => "PrimalInfeasible",
            Self::DualInfeasible => "DualInfeasible",
            Self::AlmostPrimalInfeasible => "AlmostPrimalInfeasible",
            Self::AlmostDualInfeasible => "AlmostDualInfeasible",
            Self::MaxIterations => "MaxIterations",
            Self::MaxTime => "MaxTime",
            Self::NumericalError => "NumericalError",
            Self::InsufficientProgress => "InsufficientProgress",
            Self::CallbackTerminated => "CallbackTerminated",
        }
    }

    /// The status of a solution (ZeroFeasible when no solve was needed).
    pub fn of(sol: &QpSolution) -> Self {
        if sol.trivial {
            return Self::ZeroFeasible;
        }
        match sol.status {
            SolverStatus::Unsolved => Self::Unsolved,
            SolverStatus::Solved => Self::Solved,
            SolverStatus::PrimalInfeasible => Self::PrimalInfeasible,
            SolverStatus::DualInfeasible => Self::DualInfeasible,
            SolverStatus::AlmostSolved => Self::AlmostSolved,
            SolverStatus::AlmostPrimalInfeasible => Self::AlmostPrimalInfeasible,
            SolverStatus::AlmostDualInfeasible => Self::AlmostDualInfeasible,
            SolverStatus::MaxIterations => Self::MaxIterations,
            SolverStatus::MaxTime => Self::MaxTime,
            SolverStatus::NumericalError => Self::NumericalError,
            SolverStatus::InsufficientProgress => Self::InsufficientProgress,
            SolverStatus::CallbackTerminated => Self::CallbackTerminated,
        }
    }
}

/// A Clarabel instance of fixed shape: `capacity` general rows, 4 box rows on z and (with a slack)
/// 2 bound rows on s. The CSC pattern of A is dense (all `m * nvar` entries stored, zeros kept).
pub struct TwoVarQp {
    solver: DefaultSolver<f64>,
    capacity: usize,
    nvar: usize,
    m: usize,
    beta: f64,
    /// sqrt(2 w): y2 = sigma * s. 0 without a slack.
    sigma: f64,
    /// Column-major values of A (m x nvar), the order of the dense CSC pattern.
    a_nz: Vec<f64>,
    b: Vec<f64>,
}

impl TwoVarQp {
    /// Builds the solver once. `slack_weight`: Some(w > 0) adds the slack variable with cost w s^2.
    pub fn new(
        capacity: usize,
        beta: f64,
        slack_weight: Option<f64>,
        settings: &QpSolverSettings,
    ) -> Result<Self, String> {
        if !(beta > 0.0 && beta.is_finite()) {
            return Err(format!("beta must be finite and > 0, got {beta}"));
        }
        let (nvar, sigma) = match slack_weight {
            Some(w) if w > 0.0 && w.is_finite() => (3, (2.0 * w).sqrt()),
            Some(w) => return Err(format!("slack weight must be finite and > 0, got {w}")),
            None => (2, 0.0),
        };
        let m = capacity + 4 + if nvar == 3 { 2 } else { 0 };
        let p = CscMatrix::identity(nvar);
        let q = vec![0.0; nvar];
        let colptr: Vec<usize> = (0..=nvar).map(|j| j * m).collect();
        let rowval: Vec<usize> = (0..nvar).flat_map(|_| 0..m).collect();
        // Placeholder data: every row `0 <= 1`; real values arrive through update_A / update_b.
        let a_nz = vec![0.0; m * nvar];
        let b = vec![1.0; m];
        let a = CscMatrix::new(m, nvar, colptr, rowval, a_nz.clone());
        let cones = [SupportedConeT::NonnegativeConeT(m)];
        let solver = DefaultSolver::new(&p, &q, &a, &b, &cones, settings.clarabel()?).map_err(|e| e.to_string())?;
        if !solver.is_data_update_allowed() {
            return Err("Clarabel refuses in-place data updates with these settings".into());
        }
        Ok(Self { solver, capacity, nvar, m, beta, sigma, a_nz, b })
    }

    /// Number of general rows this instance holds.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Solves with `rows` (at most `capacity`; extra rows are ignored and reported as an error status)
    /// and the box `lo <= z <= hi`. Finite inputs are the caller's contract; a non-finite row is
    /// replaced by `0 <= -1` so that the verdict is infeasible rather than NaN.
    pub fn solve(&mut self, rows: &[QpRow], lo: [f64; 2], hi: [f64; 2]) -> QpSolution {
        let start = Instant::now();
        if rows.len() > self.capacity {
            return QpSolution::without_solve(SolverStatus::NumericalError, false);
        }
        // z = 0, the unconstrained minimiser, is the optimum whenever it satisfies every row; Clarabel is
        // not called then (its iterations can stall when the solution activates no constraint).
        if zero_is_feasible(rows, lo, hi) {
            return QpSolution::without_solve(SolverStatus::Solved, true);
        }
        let beta = self.beta;
        // y-space box: |y0| <= max(|lo0|,|hi0|), |y1| <= beta * max(..), 0 <= y2 <= sigma * S_CAP.
        let r0 = lo[0].abs().max(hi[0].abs());
        let r1 = beta * lo[1].abs().max(hi[1].abs());
        let r2 = self.sigma * S_CAP;
        let radius = (r0 * r0 + r1 * r1 + r2 * r2).sqrt();
        for i in 0..self.m {
            let (y, rhs) = if i < rows.len() {
                let r = &rows[i];
                let c = if self.nvar == 3 { r.slack / self.sigma } else { 0.0 };
                normalise([r.a[0], r.a[1] / beta, -c], r.b, radius)
            } else if i < self.capacity {
                ([0.0; 3], 1.0)
            } else {
                match i - self.capacity {
                    0 => ([1.0, 0.0, 0.0], hi[0]),
                    1 => ([-1.0, 0.0, 0.0], -lo[0]),
                    2 => ([0.0, 1.0, 0.0], beta * hi[1]),
                    3 => ([0.0, -1.0, 0.0], -beta * lo[1]),
                    4 => ([0.0, 0.0, -1.0], 0.0),
                    _ => ([0.0, 0.0, 1.0], r2),
                }
            };
            for (j, yj) in y.iter().enumerate().take(self.nvar) {
                self.a_nz[j * self.m + i] = *yj;
            }
            self.b[i] = rhs;
        }
        let updated = self.solver.update_A(&self.a_nz).and_then(|_| self.solver.update_b(&self.b));
        if updated.is_err() {
            return QpSolution {
                status: SolverStatus::NumericalError,
                z: [0.0; 2],
                s: 0.0,
                iterations: 0,
                solve_time_us: start.elapsed().as_secs_f64() * 1e6,
                trivial: false,
                calls: 0,
            };
        }
        self.solver.solve();
        let sol = &self.solver.solution;
        let x = |j: usize| sol.x.get(j).copied().unwrap_or(0.0);
        let mut y = [x(0), x(1)];
        if self.nvar == 2 && matches!(sol.status, SolverStatus::Solved | SolverStatus::AlmostSolved) {
            if let Some(p) = polish(&self.a_nz, &self.b, self.m, &sol.s, y) {
                y = p;
            }
        }
        let mut z = [y[0], y[1] / beta];
        let mut s = if self.nvar == 3 { x(2) / self.sigma } else { 0.0 };
        if !(z[0].is_finite() && z[1].is_finite() && s.is_finite()) {
            z = [0.0; 2];
            s = 0.0;
        }
        QpSolution {
            status: sol.status,
            z,
            s,
            iterations: sol.iterations,
            solve_time_us: start.elapsed().as_secs_f64() * 1e6,
            trivial: false,
            calls: 1,
        }
    }
}

/// Rows whose slack is at most this (unit rows in y) are candidates for the active set.
const POLISH_CANDIDATE_SLACK: f64 = 1e-5;
/// Candidate rows examined (pairs among them): enough for every non-degenerate 2-D optimum.
const POLISH_CANDIDATES: usize = 8;
/// Primal and dual tolerance of the exact KKT check.
const POLISH_TOL: f64 = 1e-12;

/// Exact optimum from Clarabel's near-active rows (2 variables, cost 1/2 |y|^2): for y = 0, the projection onto
/// each candidate row and the vertex of each candidate pair, accept the first that satisfies the KKT
/// conditions to POLISH_TOL (primal feasible in every row, multipliers >= 0). Since the problem is
/// convex, such a point is the optimum; None keeps Clarabel's point. Allocates nothing.
fn polish(a_nz: &[f64], b: &[f64], m: usize, slack: &[f64], y_ipm: [f64; 2]) -> Option<[f64; 2]> {
    let row = |i: usize| ([a_nz[i], a_nz[m + i]], b[i]);
    // The POLISH_CANDIDATES rows of smallest slack, duplicates skipped (kept sorted by slack).
    let mut cand = [usize::MAX; POLISH_CANDIDATES];
    let mut n = 0;
    for (i, s) in slack.iter().enumerate().take(m) {
        let (a, bi) = row(i);
        if *s > POLISH_CANDIDATE_SLACK || (a[0] == 0.0 && a[1] == 0.0) {
            continue;
        }
        let duplicate = cand[..n].iter().any(|&c| {
            let (ac, bc) = row(c);
            (ac[0] - a[0]).abs() <= 1e-15 && (ac[1] - a[1]).abs() <= 1e-15 && (bc - bi).abs() <= 1e-15 * (1.0 + bi.abs())
        });
        if duplicate {
            continue;
        }
        let mut k = n.min(POLISH_CANDIDATES - 1);
        if n == POLISH_CANDIDATES && slack[cand[k]] <= *s {
            continue;
        }
        while k > 0 && slack[cand[k - 1]] > *s {
            cand[k] = cand[k - 1];
            k -= 1;
        }
        cand[k] = i;
        n = (n + 1).min(POLISH_CANDIDATES);
    }
    let feasible = |y: [f64; 2]| (0..m).all(|i| {
        let (a, bi) = row(i);
        a[0] * y[0] + a[1] * y[1] - bi <= POLISH_TOL * (1.0 + bi.abs())
    });
    let close = |y: [f64; 2]| (y[0] - y_ipm[0]).hypot(y[1] - y_ipm[1]) <= 1e-4 * (1.0 + y_ipm[0].hypot(y_ipm[1]));
    // No active row: the unconstrained optimum y = 0.
    if feasible([0.0, 0.0]) && close([0.0, 0.0]) {
        return Some([0.0, 0.0]);
    }
    if n == 0 {
        return None;
    }
    // One active row: y = a b (unit a), multiplier -b >= 0.
    for &i in &cand[..n] {
        let (a, bi) = row(i);
        let y = [a[0] * bi, a[1] * bi];
        if -bi >= -POLISH_TOL && feasible(y) && close(y) {
            return Some(y);
        }
    }
    // Two active rows: the vertex, multipliers from A^T lambda = -y.
    for p in 0..n {
        for q in p + 1..n {
            let (ai, bi) = row(cand[p]);
            let (aj, bj) = row(cand[q]);
            let det = ai[0] * aj[1] - ai[1] * aj[0];
            if det.abs() < 1e-9 {
                continue;
            }
            let y = [(bi * aj[1] - bj * ai[1]) / det, (ai[0] * bj - aj[0] * bi) / det];
            let li = (-y[0] * aj[1] + y[1] * aj[0]) / det;
            let lj = (-ai[0] * y[1] + ai[1] * y[0]) / det;
            if li >= -POLISH_TOL && lj >= -POLISH_TOL && feasible(y) && close(y) {
                return Some(y);
            }
        }
    }
    None
}

/// Instances of growing capacity (built once), so that a tick with few relevant rows solves a small
/// problem: Clarabel's work per iteration grows linearly with the row count, placeholders included.
/// Rows that hold everywhere in the box (`b >= |a| R`, R the box's circumscribed radius, no slack
/// needed) are dropped before the solve; they cannot change the optimum or the verdict.
///
/// With more rows left than `REDUCED_ROWS` (many obstacle points), the QP is reduced: only the
/// `REDUCED_ROWS` rows nearest to binding (smallest right-hand side over the row's norm in the scaled
/// variables, i.e. closest to the unconstrained optimum z = 0) enter; every other row is checked at the
/// answer, and the violated ones are added and the reduced QP solved again, until none is violated.
/// The answer is then the full QP's: it is optimal over a superset of the full feasible set and lies in
/// that set (and an infeasible reduced QP means an infeasible full one). One solve in the usual case.
pub struct TieredQp {
    tiers: Vec<TwoVarQp>,
    scratch: Vec<QpRow>,
    /// Rows with their nearness key, for selecting the reduced QP's first rows.
    keyed: Vec<(f64, QpRow)>,
    beta: f64,
    /// The feasible polygon's two vertex buffers (plain instances only; see [`FeasiblePolygon`]).
    polygon: Option<FeasiblePolygon>,
}

/// Rows the reduced QP starts from: the smallest tier's capacity (one obstacle point's 8 capsule rows
/// and the tank row are solved as they are).
pub const REDUCED_ROWS: usize = 9;
/// Instances below REDUCED_ROWS: a binding tick often keeps fewer rows once the redundant ones are
/// dropped, and every placeholder row costs Clarabel work in every iteration (12 % fewer instructions
/// per solve on the join_boxes trace, docs/performance.md).
const SMALL_TIERS: [usize; 2] = [3, 5];
/// Normalised violation (scaled variables) above which a row left out of the reduced QP is added.
const REDUCED_VIOLATION_TOL: f64 = 1e-9;

impl TieredQp {
    /// Instances for up to `capacity` rows: capacities 3, 5, 9, 33, 129, ... (x4 + 1) and `capacity` itself.
    pub fn new(capacity: usize, beta: f64, slack_weight: Option<f64>, settings: &QpSolverSettings) -> Result<Self, String> {
        let mut tiers = Vec::new();
        for c in SMALL_TIERS.into_iter().take_while(|&c| c < capacity) {
            tiers.push(TwoVarQp::new(c, beta, slack_weight, settings)?);
        }
        let mut c = REDUCED_ROWS;
        while c < capacity {
            tiers.push(TwoVarQp::new(c, beta, slack_weight, settings)?);
            c = 4 * (c - 1) + 1;
        }
        tiers.push(TwoVarQp::new(capacity, beta, slack_weight, settings)?);
        // with a slack every instance is feasible: nothing to certify
        let polygon = slack_weight.is_none().then(|| FeasiblePolygon::new(capacity));
        Ok(Self { tiers, scratch: Vec::with_capacity(capacity), keyed: Vec::with_capacity(capacity), beta, polygon })
    }

    /// Largest row count accepted.
    pub fn capacity(&self) -> usize {
        self.tiers.last().map_or(0, TwoVarQp::capacity)
    }

    /// Solves with the smallest instance that holds the rows not redundant in the box, reduced as in the
    /// type's doc when there are more than `REDUCED_ROWS` of them.
    pub fn solve(&mut self, rows: &[QpRow], lo: [f64; 2], hi: [f64; 2]) -> QpSolution {
        let radius = lo[0].abs().max(hi[0].abs()).hypot(lo[1].abs().max(hi[1].abs()));
        self.scratch.clear();
        for r in rows.iter().take(self.scratch.capacity()) {
            let redundant = r.b.is_finite() && r.b >= row_norm(r.a[0], r.a[1]) * radius;
            if !redundant {
                self.scratch.push(*r);
            }
        }
        let n = self.scratch.len();
        if let Some(polygon) = self.polygon.as_mut().filter(|_| !zero_is_feasible(&self.scratch, lo, hi)) {
            // the fallback needs only the verdict, and in two variables an empty feasible set is a
            // clipped-away polygon: certified without a solve (docs/performance.md); not where z = 0
            // is feasible, which the instance answers without a solve anyway
            if polygon.is_clearly_empty(&self.scratch, lo, hi, self.beta) {
                return QpSolution::without_solve(SolverStatus::PrimalInfeasible, false);
            }
        }
        if n <= REDUCED_ROWS {
            return Self::solve_in(&mut self.tiers, &self.scratch, lo, hi);
        }
        let beta = self.beta;
        let norm = |r: &QpRow| row_norm(r.a[0], r.a[1] / beta);
        // Nearest to binding first (rows without a finite key, zero or non-finite, first of all): the
        // REDUCED_ROWS smallest keys by selection, each key computed once.
        self.keyed.clear();
        self.keyed.extend(self.scratch.iter().map(|r| {
            let k = r.b / (r.a[0] * r.a[0] + (r.a[1] / beta) * (r.a[1] / beta)).sqrt();
            (if k.is_finite() { k } else { f64::NEG_INFINITY }, *r)
        }));
        self.keyed.select_nth_unstable_by(REDUCED_ROWS - 1, |x, y| x.0.total_cmp(&y.0));
        self.scratch.clear();
        self.scratch.extend(self.keyed.iter().map(|(_, r)| *r));
        let mut used = REDUCED_ROWS;
        let (mut iterations, mut solve_time_us, mut calls) = (0, 0.0, 0);
        loop {
            let mut sol = Self::solve_in(&mut self.tiers, &self.scratch[..used], lo, hi);
            iterations += sol.iterations;
            solve_time_us += sol.solve_time_us;
            calls += sol.calls;
            sol.iterations = iterations;
            sol.solve_time_us = solve_time_us;
            sol.calls = calls;
            if !sol.accepted() || used == n {
                return sol;
            }
            let before = used;
            for j in before..n {
                let r = self.scratch[j];
                let violation = (r.a[0] * sol.z[0] + r.a[1] * sol.z[1] - r.slack * sol.s - r.b) / norm(&r);
                if !(violation <= REDUCED_VIOLATION_TOL) {
                    self.scratch.swap(used, j);
                    used += 1;
                }
            }
            if used == before {
                return sol;
            }
        }
    }

    fn solve_in(tiers: &mut [TwoVarQp], rows: &[QpRow], lo: [f64; 2], hi: [f64; 2]) -> QpSolution {
        match tiers.iter_mut().find(|t| t.capacity() >= rows.len()) {
            Some(t) => t.solve(rows, lo, hi),
            None => QpSolution::without_solve(SolverStatus::NumericalError, false),
        }
    }
}

/// z = 0, the unconstrained minimiser, satisfies every row and the box: then it is the optimum.
fn zero_is_feasible(rows: &[QpRow], lo: [f64; 2], hi: [f64; 2]) -> bool {
    rows.iter().all(|r| r.b >= 0.0) && lo[0] <= 0.0 && lo[1] <= 0.0 && hi[0] >= 0.0 && hi[1] >= 0.0
}

/// Relaxation (scaled variables, relative to 1 + the box's radius) by which every row is loosened before
/// the polygon is clipped: only an instance infeasible by more than this is certified without Clarabel, so
/// that near the boundary, where a tolerance decides, Clarabel's verdict stands (its tolerances are 1e-8).
const EMPTY_MARGIN: f64 = 1e-7;

/// The feasible set of the plain QP, {lo <= z <= hi, a_i . z <= b_i}, as a convex polygon: the box clipped
/// by each row in turn (Sutherland-Hodgman on a convex polygon: each clip adds at most one vertex, so
/// 4 + rows vertices suffice, allocated once). Used only to certify emptiness.
pub struct FeasiblePolygon {
    vertices: Vec<[f64; 2]>,
    clipped: Vec<[f64; 2]>,
}

impl FeasiblePolygon {
    /// Buffers for up to `rows` rows.
    pub fn new(rows: usize) -> Self {
        Self { vertices: Vec::with_capacity(rows + 4), clipped: Vec::with_capacity(rows + 4) }
    }

    /// Whether no z in the box satisfies every row even with the rows loosened by [`EMPTY_MARGIN`] (in
    /// the QP's scaled variables, y = [dk, beta dd]). False whenever in doubt: a row or bound that is not
    /// finite, an empty box, or more vertices than the buffers hold (which convex clipping cannot make).
    pub fn is_clearly_empty(&mut self, rows: &[QpRow], lo: [f64; 2], hi: [f64; 2], beta: f64) -> bool {
        if !(lo[0] <= hi[0] && lo[1] <= hi[1]) || ![lo[0], lo[1], hi[0], hi[1]].iter().all(|v| v.is_finite()) {
            return false;
        }
        let radius = lo[0].abs().max(hi[0].abs()).hypot(beta * lo[1].abs().max(hi[1].abs()));
        let margin = EMPTY_MARGIN * (1.0 + radius);
        self.vertices.clear();
        self.vertices.extend([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]);
        for r in rows {
            let norm = row_norm(r.a[0], r.a[1] / beta);
            if !(norm.is_finite() && r.b.is_finite()) {
                return false;
            }
            let b = r.b + margin * norm;
            let side = |v: &[f64; 2]| r.a[0] * v[0] + r.a[1] * v[1] - b;
            self.clipped.clear();
            let n = self.vertices.len();
            for i in 0..n {
                let (v, w) = (self.vertices[i], self.vertices[(i + 1) % n]);
                let (sv, sw) = (side(&v), side(&w));
                let crossing = (sv <= 0.0) != (sw <= 0.0);
                if self.clipped.len() + usize::from(sv <= 0.0) + usize::from(crossing) > self.clipped.capacity() {
                    return false; // never pushes past the capacity (no allocation)
                }
                if sv <= 0.0 {
                    self.clipped.push(v);
                }
                if crossing {
                    let t = sv / (sv - sw);
                    self.clipped.push([v[0] + t * (w[0] - v[0]), v[1] + t * (w[1] - v[1])]);
                }
            }
            if self.clipped.is_empty() {
                return true;
            }
            std::mem::swap(&mut self.vertices, &mut self.clipped);
        }
        false
    }
}

/// |(x, y)| for a row's coefficients, which the layer compares with their norm several times per row and
/// tick: sqrt(x^2 + y^2) where the squares keep their range, else `f64::hypot` (whose scaling costs ~45
/// instructions in glibc, 8 % of a tick with 32 obstacle points; docs/performance.md). Within an ulp of
/// hypot.
pub(crate) fn row_norm(x: f64, y: f64) -> f64 {
    let sq = x * x + y * y;
    if sq > 1e-290 && sq < 1e290 {
        sq.sqrt()
    } else {
        x.hypot(y)
    }
}

/// Unit row in y with its right-hand side; zero, non-finite and out-of-box rows become constant rows of
/// the same verdict within a box of circumscribed radius `radius`.
fn normalise(y: [f64; 3], b: f64, radius: f64) -> ([f64; 3], f64) {
    // Scaled by the largest entry first, so that rows beyond 1e154 do not overflow when squared.
    let scale = y[0].abs().max(y[1].abs()).max(y[2].abs());
    let norm = if scale > 0.0 && scale.is_finite() {
        let [u, v, w] = [y[0] / scale, y[1] / scale, y[2] / scale];
        scale * (u * u + v * v + w * w).sqrt()
    } else {
        scale
    };
    if !(norm.is_finite() && b.is_finite()) {
        return ([0.0; 3], -1.0);
    }
    let rhs = if norm > 0.0 { b / norm } else { f64::INFINITY.copysign(if b >= 0.0 { 1.0 } else { -1.0 }) };
    if !rhs.is_finite() || rhs.abs() > radius {
        return ([0.0; 3], if rhs >= 0.0 { 1.0 } else { -1.0 });
    }
    ([y[0] / norm, y[1] / norm, y[2] / norm], rhs)
}

#[cfg(test)]
mod normalise_tests {
    use super::normalise;

    #[test]
    fn rows_scaled_beyond_1e154_keep_their_direction_and_bound() {
        // y . [3, 4, 0] / 5 <= 1 scaled by 1e154 and 1e300: squaring the entries would overflow to inf.
        for scale in [1.0, 1e154, 1e300, 1e-300] {
            let (y, rhs) = normalise([3.0 * scale, 4.0 * scale, 0.0], 5.0 * scale, 10.0);
            assert!((y[0] - 0.6).abs() < 1e-15 && (y[1] - 0.8).abs() < 1e-15 && y[2] == 0.0, "{scale}: {y:?}");
            assert!((rhs - 1.0).abs() < 1e-15, "{scale}: {rhs}");
        }
        assert_eq!(normalise([f64::NAN, 1.0, 0.0], 1.0, 10.0), ([0.0; 3], -1.0));
        assert_eq!(normalise([f64::INFINITY, 1.0, 0.0], 1.0, 10.0), ([0.0; 3], -1.0));
    }
}

#[cfg(test)]
mod polygon_tests {
    use super::{FeasiblePolygon, QpRow};

    fn row(a: [f64; 2], b: f64) -> QpRow {
        QpRow { a, b, slack: 0.0 }
    }

    #[test]
    fn an_empty_feasible_set_is_certified_and_a_nonempty_or_doubtful_one_is_not() {
        let mut p = FeasiblePolygon::new(8);
        let (lo, hi) = ([-1.0, -1.0], [1.0, 1.0]);
        assert!(p.is_clearly_empty(&[row([1.0, 0.0], -2.0)], lo, hi, 1.0), "x <= -2 excludes the box");
        // a strip 0.4 <= x <= 0.5 inside the box, then cut off by y >= 0.5 and x + y <= 0.8
        let strip = [row([1.0, 0.0], 0.5), row([-1.0, 0.0], -0.4)];
        assert!(!p.is_clearly_empty(&strip, lo, hi, 1.0));
        let cut = [strip[0], strip[1], row([0.0, -1.0], -0.5), row([1.0, 1.0], 0.8)];
        assert!(p.is_clearly_empty(&cut, lo, hi, 1.0), "x >= 0.4, y >= 0.5 and x + y <= 0.8 meet nowhere");
        let touching = [strip[0], strip[1], row([0.0, -1.0], -0.5), row([1.0, 1.0], 0.9)];
        assert!(!p.is_clearly_empty(&touching, lo, hi, 1.0), "they meet in the single point (0.4, 0.5)");
        // infeasible by less than the margin: Clarabel's tolerances decide, so no certificate
        let gap = |g: f64| [row([1.0, 0.0], 0.3), row([-1.0, 0.0], -0.3 - g)];
        assert!(!p.is_clearly_empty(&gap(1e-9), lo, hi, 1.0));
        assert!(p.is_clearly_empty(&gap(1e-3), lo, hi, 1.0));
        // the margin is measured in the scaled variables y = [dk, beta dd]: a gap of 1e-4 in dd is 1e-7
        // in y1 at beta = 1e-3, under the two rows' margins of 2e-7 each
        let dd_gap = [row([0.0, 1.0], 0.3), row([0.0, -1.0], -0.3001)];
        assert!(p.is_clearly_empty(&dd_gap, lo, hi, 1.0));
        assert!(!p.is_clearly_empty(&dd_gap, lo, hi, 1e-3));
        // whatever is not finite, and an empty box, are left to Clarabel
        assert!(!p.is_clearly_empty(&[row([f64::NAN, 0.0], -2.0)], lo, hi, 1.0));
        assert!(!p.is_clearly_empty(&[row([1.0, 0.0], f64::NEG_INFINITY)], lo, hi, 1.0));
        assert!(!p.is_clearly_empty(&[], [1.0, 0.0], [0.0, 1.0], 1.0));
    }

    #[test]
    fn many_rows_clip_within_the_buffers_allocated_once() {
        // 200 tangents of the circle of radius 0.5: a 200-gon; then one row that misses it by 0.01
        let n = 200;
        let mut rows: Vec<QpRow> = (0..n)
            .map(|k| {
                let t = std::f64::consts::TAU * k as f64 / n as f64;
                row([t.cos(), t.sin()], 0.5)
            })
            .collect();
        let mut p = FeasiblePolygon::new(n + 1);
        let caps = (p.vertices.capacity(), p.clipped.capacity());
        assert!(!p.is_clearly_empty(&rows, [-1.0; 2], [1.0; 2], 1.0));
        assert!(p.vertices.len() > 100, "{} vertices", p.vertices.len());
        rows.push(row([-1.0, 0.0], -0.51));
        assert!(p.is_clearly_empty(&rows, [-1.0; 2], [1.0; 2], 1.0));
        assert_eq!((p.vertices.capacity(), p.clipped.capacity()), caps, "no buffer grew");
    }
}
