//! Offline estimate of k_C in (20) for the Panda: `cargo run -p nscbf-control --release --example estimate_k_c`.
//!
//! With W = M and r = 1, the null-space Coriolis term of Ott's decoupled dynamics (10)/(17) is
//! C_N(q, qd) = Z (C(q, qd) Z^T + M dZ^T/dt) (docs/safety.md), linear in qd; (20) asks for
//! |C_N(q, Z^T w2) w3| <= k_C |w2| |w3|, i.e. k_C >= |C_N(q, Z^T)| for every q. Z is the unit null vector of
//! the 6x7 tip Jacobian from its signed 6x6 minors (smooth in q), dZ/dt by central differences along qd.
//! C_N grows without bound near singular J (Z is undefined there), so the maximum is taken over samples
//! with sigma_min(J) >= SIGMA_MIN, the full-rank domain the paper assumes; the quantiles over all samples
//! are printed too. The printed k_C (max times SAFETY_FACTOR) is `PANDA_K_C` in src/safety/alpha.rs.

use nalgebra::SMatrix;
use nscbf_model::{Mat6x7, RobotData, RobotModel, Vec7};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

const SAMPLES: usize = 200_000;
const SIGMA_MIN: f64 = 0.05;
const SAFETY_FACTOR: f64 = 1.5;

/// Unit null vector of J from the signed 6x6 minors (Cramer): J z = 0 for z_j = (-1)^j det(J without j).
fn null_vector(j: &Mat6x7) -> Vec7 {
    let mut z = Vec7::zeros();
    for col in 0..7 {
        let mut m = SMatrix::<f64, 6, 6>::zeros();
        let mut k = 0;
        for c in 0..7 {
            if c != col {
                m.set_column(k, &j.column(c));
                k += 1;
            }
        }
        z[col] = if col % 2 == 0 { 1.0 } else { -1.0 } * m.determinant();
    }
    z / z.norm()
}

fn z_at(model: &RobotModel, data: &mut RobotData, q: &Vec7) -> Vec7 {
    model.update_kinematics(data, q);
    null_vector(&data.jacobian)
}

fn main() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/panda.urdf");
    let model = match RobotModel::from_urdf_file(&path, "panda_link8") {
        Ok(m) => m,
        Err(e) => {
            eprintln!("cannot load {}: {e}", path.display());
            std::process::exit(1);
        }
    };
    let mut rng = StdRng::seed_from_u64(2024);
    let mut data = RobotData::new(&model);
    let mut scratch = RobotData::new(&model);
    let mut all = Vec::with_capacity(SAMPLES);
    let (mut max_ok, mut n_ok, mut max_general) = (0.0f64, 0usize, 0.0f64);
    let mut worst_skew: f64 = 0.0;
    let eps = 1e-6;
    for i in 0..SAMPLES {
        let q = Vec7::from_fn(|k, _| rng.random_range(model.q_min()[k]..model.q_max()[k]));
        let z = z_at(&model, &mut scratch, &q);
        let sigma_min = data_sigma_min(&model, &mut scratch, &q);
        // C_N(q, qd) for a given qd.
        let c_n = |qd: &Vec7, data: &mut RobotData, scratch: &mut RobotData| -> f64 {
            model.update(data, &q, qd);
            let zp = z_at(&model, scratch, &(q + qd * eps));
            let zm = z_at(&model, scratch, &(q - qd * eps));
            let z_dot = (zp - zm) / (2.0 * eps);
            z.dot(&(data.coriolis * z + data.mass * z_dot))
        };
        let ratio = c_n(&z, &mut data, &mut scratch).abs();
        all.push(ratio);
        if sigma_min >= SIGMA_MIN {
            n_ok += 1;
            max_ok = max_ok.max(ratio);
            // Informational: C_N along a general unit joint velocity (task motion included).
            let v = Vec7::from_fn(|_, _| rng.random_range(-1.0..1.0));
            let v = v / v.norm();
            max_general = max_general.max(c_n(&v, &mut data, &mut scratch).abs());
        }
        if i < 200 {
            // Consistency: dM_N/dt = 2 C_N along the null-space velocity (Christoffel C).
            let mn = |qq: &Vec7, d: &mut RobotData, s: &mut RobotData| {
                model.update(d, qq, &Vec7::zeros());
                let zz = z_at(&model, s, qq);
                let zz = if zz.dot(&z) < 0.0 { -zz } else { zz };
                zz.dot(&(d.mass * zz))
            };
            let dmn = (mn(&(q + z * eps), &mut data, &mut scratch) - mn(&(q - z * eps), &mut data, &mut scratch)) / (2.0 * eps);
            let cn = c_n(&z, &mut data, &mut scratch);
            worst_skew = worst_skew.max((dmn - 2.0 * cn).abs() / (1.0 + cn.abs()));
        }
    }
    all.sort_by(|a, b| a.total_cmp(b));
    let quantile = |p: f64| all[((all.len() - 1) as f64 * p) as usize];
    println!("k_C estimate for the Panda (C_N = Z (C Z^T + M dZ^T/dt), unit null-space velocity)");
    println!("samples: {SAMPLES} uniform in the joint limits; {n_ok} with sigma_min(J) >= {SIGMA_MIN}");
    println!("check dM_N/dt = 2 C_N on 200 samples: worst relative mismatch {worst_skew:.1e}");
    println!(
        "|C_N| over all samples: median {:.4}, 99% {:.4}, 99.9% {:.4}, max {:.4}",
        quantile(0.5),
        quantile(0.99),
        quantile(0.999),
        quantile(1.0)
    );
    println!("max |C_N| with sigma_min(J) >= {SIGMA_MIN}: {max_ok:.4}");
    println!("(informational) max |C_N(q, v)| over general unit joint velocities there: {max_general:.4}");
    println!("k_C = {SAFETY_FACTOR} x {max_ok:.4} = {:.3}", SAFETY_FACTOR * max_ok);
}

/// Smallest singular value of the tip Jacobian at q.
fn data_sigma_min(model: &RobotModel, data: &mut RobotData, q: &Vec7) -> f64 {
    model.update_kinematics(data, q);
    let s = data.jacobian.transpose().svd(false, false).singular_values;
    s.iter().copied().fold(f64::INFINITY, f64::min)
}
