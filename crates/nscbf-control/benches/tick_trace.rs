//! The tick timer: replays recorded controller traces (`python -m nscbf.trace`, one `Controller.step` call
//! per tick with its inputs and the torque the episode commanded) through `nscbf_control::Controller`,
//! with nothing else running in the process (no Python, MuJoCo or recorder), and reports percentiles of
//! the tick's wall-clock time from a histogram (hdrhistogram, 3 significant digits).
//!
//!     cargo bench -p nscbf-control --bench tick_trace [-- [--repeats N] [--once [--points N]] [--no-sweep]
//!         [--set KEY=JSON ...] [TRACE ...]]
//!
//! Without TRACE it replays every `target/traces/*.trace` (`make bench` writes them). Per trace:
//! - every tick, and the ticks where Clarabel is called (the QP binds: neither skipped nor z = 0
//!   feasible), as p50 / p90 / p99 / p99.9 / max: the median over repeats, and the spread (min-max)
//!   of the repeats' values;
//! - every tick's fastest repeat (p50 .. max of the per-tick minimum over repeats): the tick's own cost,
//!   without what other processes add to one repeat but not to all (preemption, cache misses);
//! - Clarabel's statuses: how many ticks end in each, with their median tick time and iterations;
//! - a check that the replay commands the recorded torque bit for bit (the trace is the episode's).
//!
//! For the first trace with a single obstacle point, the sweep over 1..32 points: the point of the trace
//! plus points on a 0.15 m sphere around it (radius 0.05 m, its velocity), as a person's sphere cover.
//!
//! `--set safety.solver.tol_gap=1e-6` overrides a controller setting (dotted path, JSON value) for every
//! replay, to measure a tuning: the torque check then reports how far the answer moved.
//! `--once` (with `--points N`: the sweep's cover of N points) replays each trace once, printing one
//! line with a digest of every commanded torque (equal digests: the same torques bit for bit): for `valgrind --tool=callgrind`, whose instruction counts do not depend on the machine's load
//! (benches/callgrind_tick.sh, docs/performance.md).
//! Measured numbers go to docs/performance.md, never into assertions: nothing here passes or fails.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use hdrhistogram::Histogram;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use nscbf_control::{ControlInput, Controller, ControllerSettings, Obstacle, TaskReference};
use nscbf_model::{RobotModel, Vec7};

/// Floats of a trace record before its obstacles (python/nscbf/trace.py).
const FIXED: usize = 41;
/// Obstacle counts of the many-points sweep.
const SWEEP: [usize; 6] = [1, 2, 4, 8, 16, 32];

struct Tick {
    t: f64,
    q: Vec7,
    qd: Vec7,
    reference: TaskReference,
    tau: Vec7,
    obstacles: Vec<Obstacle>,
}

struct Trace {
    name: String,
    model: Arc<RobotModel>,
    settings: serde_json::Value,
    dt: f64,
    q0: Vec7,
    ticks: Vec<Tick>,
}

/// Settings overrides from `--set` (dotted path, JSON value).
static OVERRIDES: std::sync::OnceLock<Vec<(String, serde_json::Value)>> = std::sync::OnceLock::new();

fn fail(msg: String) -> ! {
    eprintln!("tick_trace: {msg}");
    std::process::exit(2)
}

fn vec7(r: &[f64]) -> Vec7 {
    Vec7::from_column_slice(&r[..7])
}

fn load(path: &Path) -> Trace {
    let bytes = std::fs::read(path).unwrap_or_else(|e| fail(format!("{}: {e}", path.display())));
    let nl = bytes.iter().position(|&b| b == b'\n').unwrap_or_else(|| fail(format!("{}: no header line", path.display())));
    let header: serde_json::Value =
        serde_json::from_slice(&bytes[..nl]).unwrap_or_else(|e| fail(format!("{}: header: {e}", path.display())));
    let get = |k: &str| header.get(k).unwrap_or_else(|| fail(format!("{}: header lacks {k}", path.display())));
    let num = |k: &str| get(k).as_f64().unwrap_or_else(|| fail(format!("{}: header {k} is not a number", path.display())));
    let version = num("version");
    if version != 3.0 {
        fail(format!("{}: trace version {version} (this timer reads 3; `make traces` rewrites them)", path.display()));
    }
    // Obstacle rows of 7 (spheres) or 13 (capsules) floats.
    let cols = num("obstacle_columns") as usize;
    if cols != 7 && cols != 13 {
        fail(format!("{}: obstacle_columns {cols} (7 or 13)", path.display()));
    }
    let (n, m, width) = (num("ticks") as usize, num("obstacles") as usize, num("record") as usize);
    if width != FIXED + cols * m {
        fail(format!("{}: record of {width} floats, expected {}", path.display(), FIXED + cols * m));
    }
    let body = &bytes[nl + 1..];
    if body.len() != n * width * 8 {
        fail(format!("{}: {} bytes of records, expected {}", path.display(), body.len(), n * width * 8));
    }
    let floats: Vec<f64> = body.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8]))).collect();
    let urdf = get("urdf").as_str().unwrap_or_else(|| fail(format!("{}: header urdf", path.display())));
    let tip = get("tip").as_str().unwrap_or_else(|| fail(format!("{}: header tip", path.display())));
    let model = RobotModel::from_urdf_file(Path::new(urdf), tip).unwrap_or_else(|e| fail(format!("{urdf}: {e}")));
    let q0: Vec<f64> = get("q0").as_array().map(|a| a.iter().filter_map(|x| x.as_f64()).collect()).unwrap_or_default();
    if q0.len() != 7 {
        fail(format!("{}: header q0 must have 7 numbers", path.display()));
    }
    let ticks = floats
        .chunks_exact(width)
        .map(|r| {
            let v3 = |i: usize| Vector3::new(r[i], r[i + 1], r[i + 2]);
            Tick {
                t: r[0],
                q: vec7(&r[1..]),
                qd: vec7(&r[8..]),
                reference: TaskReference {
                    position: v3(15),
                    orientation: UnitQuaternion::from_quaternion(Quaternion::new(r[18], r[19], r[20], r[21])),
                    linear_velocity: v3(22),
                    angular_velocity: v3(25),
                    linear_acceleration: v3(35),
                    angular_acceleration: v3(38),
                },
                tau: vec7(&r[28..]),
                obstacles: r[FIXED..].chunks_exact(cols).filter_map(Obstacle::from_row).collect(),
            }
        })
        .collect();
    let name = path.file_stem().map_or_else(|| path.display().to_string(), |s| s.to_string_lossy().into_owned());
    Trace { name, model: Arc::new(model), settings: get("settings").clone(), dt: num("dt"), q0: vec7(&q0), ticks }
}

fn controller(trace: &Trace, max_obstacles: usize) -> Controller {
    let mut settings = trace.settings.clone();
    let have = settings.get("max_obstacles").and_then(|v| v.as_u64()).unwrap_or(0) as usize;
    if have < max_obstacles {
        settings["max_obstacles"] = max_obstacles.into();
    }
    for (path, value) in OVERRIDES.get().into_iter().flatten() {
        let mut at = &mut settings;
        for key in path.split('.') {
            at = at.as_object_mut().unwrap_or_else(|| fail(format!("--set {path}: not a table above {key}"))).entry(key).or_insert(serde_json::Value::Null);
        }
        *at = value.clone();
    }
    let settings = ControllerSettings::from_json(&settings.to_string()).unwrap_or_else(|e| fail(format!("{}: settings: {e}", trace.name)));
    let mut c = Controller::new(trace.model.clone(), settings, trace.dt).unwrap_or_else(|e| fail(format!("{}: {e}", trace.name)));
    c.reset(&trace.q0).unwrap_or_else(|e| fail(format!("{}: reset: {e}", trace.name)));
    c
}

/// What one tick did, from the telemetry (read outside the timed call).
#[derive(Clone)]
struct TickInfo {
    status: String,
    iterations: u64,
    /// Clarabel solves behind the tick's verdict (0 where the layer decided alone).
    solves: u64,
    rows: u64,
}

impl TickInfo {
    fn clarabel(&self) -> bool {
        !matches!(self.status.as_str(), "Skipped" | "ZeroFeasible" | "Unsolved")
    }
}

fn info(c: &Controller) -> TickInfo {
    let v = serde_json::to_value(c.telemetry().safety).unwrap_or_default();
    TickInfo {
        status: v.get("qp_status").and_then(|s| s.as_str()).unwrap_or("?").to_owned(),
        iterations: v.get("iterations").and_then(|s| s.as_u64()).unwrap_or(0),
        solves: v.get("solves").and_then(|s| s.as_u64()).unwrap_or(0),
        rows: v.get("rows").and_then(|s| s.as_u64()).unwrap_or(0),
    }
}

/// One replay's results.
struct Replay {
    /// Each tick's time (ns).
    times: Vec<u64>,
    /// What each tick did (when asked).
    infos: Vec<TickInfo>,
    /// The largest difference from the recorded torque (Nm; when asked).
    tau_diff: f64,
    /// FNV-1a over the bits of every commanded torque (when asked): equal digests mean the same torques bit
    /// for bit, also where the trace records none (the sweep's covers).
    digest: u64,
}

/// Folds `tau`'s bits into an FNV-1a digest.
fn digest_torque(digest: u64, tau: &Vec7) -> u64 {
    tau.iter().flat_map(|x| x.to_bits().to_le_bytes()).fold(digest, |h, b| (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3))
}

/// One replay: each tick's time (ns) and, when asked, what it did and how its torques compare.
fn replay(trace: &Trace, obstacles: &dyn Fn(&Tick) -> Vec<Obstacle>, max_obstacles: usize, want_info: bool) -> Replay {
    let mut c = controller(trace, max_obstacles);
    let inputs: Vec<Vec<Obstacle>> = trace.ticks.iter().map(obstacles).collect();
    let mut times = Vec::with_capacity(trace.ticks.len());
    let mut infos = Vec::new();
    let mut tau_diff = 0.0f64;
    let mut digest = 0xcbf2_9ce4_8422_2325;
    for (tick, obs) in trace.ticks.iter().zip(&inputs) {
        let input = ControlInput { t: tick.t, q: tick.q, qd: tick.qd, reference: tick.reference, obstacles: obs };
        let start = Instant::now();
        let tau = match c.step(std::hint::black_box(&input)) {
            Ok(tau) => *tau,
            Err(e) => fail(format!("{} t = {}: {e}", trace.name, tick.t)),
        };
        times.push(start.elapsed().as_nanos() as u64);
        if want_info {
            infos.push(info(&c));
            tau_diff = tau_diff.max((tau - tick.tau).amax());
            digest = digest_torque(digest, &tau);
        }
    }
    Replay { times, infos, tau_diff, digest }
}

fn histogram(times: impl Iterator<Item = u64>) -> Histogram<u64> {
    let mut h = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3).unwrap_or_else(|e| fail(format!("histogram: {e}")));
    for t in times {
        h.saturating_record(t.max(1));
    }
    h
}

const QUANTILES: [(&str, f64); 5] = [("p50", 0.5), ("p90", 0.9), ("p99", 0.99), ("p99.9", 0.999), ("max", 1.0)];

/// Median and range over repeats of each quantile (us).
fn summary(hists: &[Histogram<u64>]) -> Vec<(f64, f64, f64)> {
    QUANTILES
        .iter()
        .map(|&(_, q)| {
            let mut v: Vec<f64> = hists.iter().filter(|h| !h.is_empty()).map(|h| h.value_at_quantile(q) as f64 / 1e3).collect();
            v.sort_by(f64::total_cmp);
            if v.is_empty() {
                return (f64::NAN, f64::NAN, f64::NAN);
            }
            (v[v.len() / 2], v[0], v[v.len() - 1])
        })
        .collect()
}

fn print_row(what: &str, count: usize, s: &[(f64, f64, f64)]) {
    let cells: Vec<String> = s.iter().map(|(m, lo, hi)| format!("{m:7.1} [{lo:.1}-{hi:.1}]")).collect();
    println!("  {what:<28} {count:>6}  {}", cells.join("  "));
}

fn header() {
    let names: Vec<String> = QUANTILES.iter().map(|(n, _)| format!("{n:>7} [range]")).collect();
    println!("  {:<28} {:>6}  {}   (us: median over repeats [min-max])", "ticks", "count", names.join("  "));
}

/// Issue 10's targets for the tick (us): what `main` compares the first trace and the sweep with.
struct Targets {
    lines: Vec<String>,
}

impl Targets {
    fn check(&mut self, what: &str, measured: f64, target: f64) {
        let verdict = if measured <= target { "met" } else { "NOT met" };
        self.lines.push(format!("  {what:<44} {measured:>8.2} us  (target <= {target} us)  {verdict}"));
    }
}

/// Each tick's fastest time over the repeats (ns).
fn fastest_per_tick(runs: &[Vec<u64>]) -> impl Iterator<Item = u64> + '_ {
    let ticks = runs.first().map_or(0, Vec::len);
    (0..ticks).map(move |k| runs.iter().map(|r| r[k]).min().unwrap_or(0))
}

/// The trace's figures that `main` compares with the targets (us).
struct TraceFigures {
    /// Medians over repeats: p50 of all ticks, of the ticks that call Clarabel, p99.9 of all ticks.
    p50: f64,
    p50_qp: f64,
    p999: f64,
    /// p99.9 of each tick's fastest repeat: the tick's own cost, without the preemptions and cache misses
    /// that other processes cause in one repeat but not in every one.
    p999_fastest: f64,
}

/// Prints the trace's tables and returns its figures.
fn report(trace: &Trace, repeats: usize) -> TraceFigures {
    let same = |t: &Tick| t.obstacles.clone();
    let max_obstacles = trace.ticks.first().map_or(1, |t| t.obstacles.len()).max(1);
    let Replay { times: first, infos, tau_diff, .. } = replay(trace, &same, max_obstacles, true);
    let mut runs = vec![first];
    for _ in 1..repeats {
        runs.push(replay(trace, &same, max_obstacles, false).times);
    }
    let clarabel: Vec<bool> = infos.iter().map(TickInfo::clarabel).collect();
    let all: Vec<_> = runs.iter().map(|r| histogram(r.iter().copied())).collect();
    let qp: Vec<_> = runs.iter().map(|r| histogram(r.iter().zip(&clarabel).filter(|(_, &c)| c).map(|(t, _)| *t))).collect();
    let other: Vec<_> = runs.iter().map(|r| histogram(r.iter().zip(&clarabel).filter(|(_, &c)| !c).map(|(t, _)| *t))).collect();
    println!("\n{}: {} ticks, {} obstacle point(s), {repeats} repeats", trace.name, trace.ticks.len(), max_obstacles);
    header();
    let (all_s, qp_s) = (summary(&all), summary(&qp));
    print_row("all", trace.ticks.len(), &all_s);
    print_row("Clarabel called (QP binds)", clarabel.iter().filter(|&&c| c).count(), &qp_s);
    print_row("no Clarabel call", clarabel.iter().filter(|&&c| !c).count(), &summary(&other));
    let fastest_s = summary(&[histogram(fastest_per_tick(&runs))]);
    print_row("all, each tick's fastest", trace.ticks.len(), &fastest_s);
    // Per status: count, median tick time (all repeats), median and max iterations.
    let mut by_status: BTreeMap<&str, (Vec<u64>, Vec<u64>)> = BTreeMap::new();
    for (k, i) in infos.iter().enumerate() {
        let e = by_status.entry(i.status.as_str()).or_default();
        e.1.push(i.iterations);
        e.0.extend(runs.iter().map(|r| r[k]));
    }
    println!("  QP status (plain QP)          ticks  tick p50 us  iterations p50/max");
    for (status, (mut times, mut iters)) in by_status {
        times.sort_unstable();
        iters.sort_unstable();
        let med = times.get(times.len() / 2).copied().unwrap_or(0) as f64 / 1e3;
        let (im, imax) = (iters.get(iters.len() / 2).copied().unwrap_or(0), iters.last().copied().unwrap_or(0));
        println!("    {status:<28} {:>6}  {med:>11.1}  {im:>5}/{imax}", iters.len());
    }
    if tau_diff == 0.0 {
        println!("  replay commands the recorded torque bit for bit");
    } else if OVERRIDES.get().is_some_and(|o| !o.is_empty()) {
        println!("  with the --set overrides the torque differs from the recorded one by up to {tau_diff:.3e} Nm");
    } else {
        println!("  WARNING: replay torque differs from the recorded one by up to {tau_diff:.3e} Nm (trace not from this build?)");
    }
    TraceFigures { p50: all_s[0].0, p50_qp: qp_s[0].0, p999: all_s[3].0, p999_fastest: fastest_s[3].0 }
}

/// The trace's point plus `n - 1` points on a sphere of 0.15 m around it (Fibonacci lattice), 0.05 m radius.
fn cover(tick: &Tick, n: usize) -> Vec<Obstacle> {
    let Some(o) = tick.obstacles.first().copied() else { return Vec::new() };
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    let extra = n.saturating_sub(1);
    let mut out = vec![o];
    for j in 0..extra {
        let z = 1.0 - 2.0 * (j as f64 + 0.5) / extra as f64;
        let r = (1.0 - z * z).sqrt();
        let a = golden * j as f64;
        let offset = Vector3::new(r * a.cos(), r * a.sin(), z) * 0.15;
        out.push(Obstacle::sphere(o.position + offset, o.velocity, 0.05));
    }
    out
}

/// The sweep's figures (us): the all-tick p50 at 32 points and the cost per extra point, from the medians
/// over repeats and from each tick's fastest repeat.
struct SweepFigures {
    p50_32: f64,
    per_point: f64,
    p50_32_fastest: f64,
    per_point_fastest: f64,
}

/// Prints the sweep and returns its figures.
fn sweep(trace: &Trace, repeats: usize) -> SweepFigures {
    println!("\n{}: obstacle points sweep (the trace's point + a 0.15 m sphere cover), {repeats} repeats", trace.name);
    println!(
        "  {:>6}  {:>6}  {:>16}  {:>16}  {:>10}  {:>8}  {:>12}",
        "points", "rows", "all p50 us", "Clarabel p50 us", "p99.9 us", "Clarabel", "fastest p50"
    );
    let (mut p50, mut p50_fastest) = (Vec::new(), Vec::new());
    for n in SWEEP {
        let f = |t: &Tick| cover(t, n);
        let Replay { times: first, infos, .. } = replay(trace, &f, n, true);
        let mut runs = vec![first];
        for _ in 1..repeats {
            runs.push(replay(trace, &f, n, false).times);
        }
        let clarabel: Vec<bool> = infos.iter().map(TickInfo::clarabel).collect();
        let all = summary(&runs.iter().map(|r| histogram(r.iter().copied())).collect::<Vec<_>>());
        let qp = summary(&runs.iter().map(|r| histogram(r.iter().zip(&clarabel).filter(|(_, &c)| c).map(|(t, _)| *t))).collect::<Vec<_>>());
        let fastest = summary(&[histogram(fastest_per_tick(&runs))]);
        let mut rows: Vec<u64> = infos.iter().map(|i| i.rows).collect();
        rows.sort_unstable();
        println!(
            "  {n:>6}  {:>6}  {:>7.1} [{:.1}-{:.1}]  {:>7.1} [{:.1}-{:.1}]  {:>10.1}  {:>8}  {:>12.1}",
            rows.get(rows.len() / 2).copied().unwrap_or(0),
            all[0].0, all[0].1, all[0].2, qp[0].0, qp[0].1, qp[0].2, all[3].0,
            clarabel.iter().filter(|&&c| c).count(),
            fastest[0].0
        );
        p50.push((n, all[0].0));
        p50_fastest.push((n, fastest[0].0));
    }
    // (p50 at the last count, its growth per point from the first count)
    let ends = |v: &[(usize, f64)]| match (v.first(), v.last()) {
        (Some(&(n0, a)), Some(&(n1, b))) => (b, (b - a) / (n1 - n0) as f64),
        _ => (f64::NAN, f64::NAN),
    };
    let ((p50_32, per_point), (p50_32_fastest, per_point_fastest)) = (ends(&p50), ends(&p50_fastest));
    println!("  cost per extra point (all-tick p50): {per_point:.2} us (each tick's fastest repeat: {per_point_fastest:.2} us)");
    SweepFigures { p50_32, per_point, p50_32_fastest, per_point_fastest }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut repeats = 5usize;
    let mut once = false;
    let mut no_sweep = false;
    let mut points = 0usize;
    let mut overrides = Vec::new();
    let mut paths: Vec<PathBuf> = Vec::new();
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--repeats" => repeats = it.next().and_then(|v| v.parse().ok()).filter(|&r| r > 0).unwrap_or_else(|| fail("--repeats needs a count > 0".into())),
            "--once" => once = true,
            "--no-sweep" => no_sweep = true,
            "--points" => points = it.next().and_then(|v| v.parse().ok()).filter(|&p| p > 0).unwrap_or_else(|| fail("--points needs a count > 0".into())),
            "--set" => {
                let kv = it.next().unwrap_or_else(|| fail("--set needs KEY=JSON".into()));
                let (k, v) = kv.split_once('=').unwrap_or_else(|| fail(format!("--set {kv}: expected KEY=JSON")));
                let v = serde_json::from_str(v).unwrap_or_else(|e| fail(format!("--set {kv}: {e}")));
                overrides.push((k.to_owned(), v));
            }
            "--bench" => {} // what cargo bench passes
            s if s.starts_with("--") => fail(format!("unknown option {s} (options: --repeats N, --once, --points N, --no-sweep, --set KEY=JSON)")),
            s => paths.push(PathBuf::from(s)),
        }
    }
    if paths.is_empty() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../target/traces");
        let mut found: Vec<PathBuf> = std::fs::read_dir(&dir)
            .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.extension().is_some_and(|x| x == "trace")).collect())
            .unwrap_or_default();
        found.sort();
        if found.is_empty() {
            fail(format!("no traces in {} (write them with `python -m nscbf.trace SCENARIO OUT.trace`, as `make bench` does)", dir.display()));
        }
        paths = found;
    }
    let _ = OVERRIDES.set(overrides);
    let traces: Vec<Trace> = paths.iter().map(|p| load(p)).collect();
    if once {
        for t in &traces {
            let obstacles = |x: &Tick| if points > 0 { cover(x, points) } else { x.obstacles.clone() };
            let Replay { times, infos, tau_diff, digest } = replay(t, &obstacles, points.max(1), true);
            let calls: Vec<&TickInfo> = infos.iter().filter(|i| i.clarabel()).collect();
            let iterations: u64 = calls.iter().map(|i| i.iterations).sum();
            let not_solved = calls.iter().filter(|i| i.status != "Solved").count();
            let solves: u64 = infos.iter().map(|i| i.solves).sum();
            println!(
                "{}: {} ticks replayed once; {} QP ticks, {solves} Clarabel calls, {iterations} iterations, {not_solved} not Solved; torque vs recorded {tau_diff:.3e} Nm; torque digest {digest:016x}",
                t.name,
                times.len(),
                calls.len()
            );
        }
        return;
    }
    println!("tick timer (benches/tick_trace.rs): Controller::step per tick, wall clock");
    let mut targets = Targets { lines: Vec::new() };
    for (i, t) in traces.iter().enumerate() {
        let f = report(t, repeats);
        if i == 0 || t.name == "join_boxes" {
            targets.lines.clear();
            targets.check(&format!("{}: p50, all ticks", t.name), f.p50, 10.0);
            targets.check(&format!("{}: p50, ticks where the QP binds", t.name), f.p50_qp, 25.0);
            targets.check(&format!("{}: p99.9, all ticks (load-sensitive)", t.name), f.p999, 60.0);
            targets.check(&format!("{}: p99.9, each tick's fastest repeat", t.name), f.p999_fastest, 60.0);
        }
    }
    let sweep_trace = traces.iter().find(|t| t.ticks.first().is_some_and(|x| x.obstacles.len() == 1)).filter(|_| !no_sweep);
    if let Some(t) = sweep_trace {
        let f = sweep(t, repeats);
        targets.check(&format!("{}: p50 with 32 obstacle points", t.name), f.p50_32, 40.0);
        targets.check(&format!("{}: cost per extra point", t.name), f.per_point, 1.0);
        targets.check(&format!("{}: 32 points, each tick's fastest repeat", t.name), f.p50_32_fastest, 40.0);
        targets.check(&format!("{}: per extra point, each tick's fastest", t.name), f.per_point_fastest, 1.0);
    }
    println!("\nissue 10 targets (wall clock on this machine, medians over repeats; docs/performance.md):");
    for line in &targets.lines {
        println!("{line}");
    }
}
