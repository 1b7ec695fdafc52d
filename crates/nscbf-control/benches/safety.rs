//! Safety-layer timing: `cargo bench -p nscbf-control --bench safety`.
//! One tick of `SafetyLayer::filter` with 1 and 32 obstacle points near the elbow (the QP solves), and
//! the bare Clarabel solve of a 2-variable instance.

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::{SymmetricEigen, Vector3};
use nscbf_control::safety::{BarrierInput, QpRow, QpSolverSettings, SafetyInput, SafetyLayer, SafetySettings, TwoVarQp};
use nscbf_control::{Obstacle, ObstacleShape};
use nscbf_model::{RobotData, RobotModel, Vec7};

fn bench(c: &mut Criterion) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/panda.urdf");
    let Ok(model) = RobotModel::from_urdf_file(&path, "panda_link8") else {
        eprintln!("cannot load {}", path.display());
        return;
    };
    let q = model.q_mid() + Vec7::from_element(0.1);
    let qd = Vec7::from_fn(|i, _| 0.2 * (i as f64 - 3.0));
    let mut data = RobotData::new(&model);
    model.update(&mut data, &q, &qd);
    let mass_inv = data.mass.try_inverse().unwrap_or_else(nscbf_model::Mat7::identity);
    let eig = SymmetricEigen::new(data.jacobian.transpose() * data.jacobian);
    let k = (0..7).min_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b])).unwrap_or(0);
    let z: Vec7 = eig.eigenvectors.column(k).into_owned();
    let m_n = z.dot(&(data.mass * z));
    let n_t = data.mass * z / m_n;
    let dq = Vec7::from_fn(|i, _| if i % 2 == 0 { 0.3 } else { -0.2 });
    let u = Vec7::from_element(1.0);
    let elbow = data.frame_poses[4].translation.vector;
    for n in [1usize, 32] {
        let obstacles: Vec<Obstacle> = (0..n)
            .map(|i| Obstacle {
                position: elbow + Vector3::new(0.0, 0.25 + 0.005 * i as f64, 0.0),
                velocity: Vector3::new(0.0, -0.8, 0.0),
                radius: 0.1,
                shape: ObstacleShape::Sphere,
            })
            .collect();
        let Ok(mut layer) = SafetyLayer::new(&SafetySettings::default(), &model, 32) else { return };
        let input = SafetyInput {
            barrier: BarrierInput {
                model: &model,
                data: &data,
                qd: &qd,
                mass_inv: &mass_inv,
                n_t: &n_t,
                z_dq: z.dot(&dq),
                v_n: n_t.dot(&qd),
                u_nominal: &u,
                obstacles: &obstacles,
            },
            z: &z,
            dq: &dq,
            q: &q,
            spring_saturation: f64::INFINITY,
            spring_potential: 0.5 * z.dot(&dq).powi(2),
            m_n,
            k_n: 20.0,
            d_n: 4.0,
            dt: 1e-3,
            t: 0.0,
            apply_qp: true,
            torque_step: 1.0,
        };
        layer.filter(&input);
        let t = layer.telemetry();
        eprintln!("{n} obstacle points: status {}, {} rows, {} iterations, {:.0} us", t.qp_status.as_str(), t.rows, t.iterations, t.solve_time_us);
        c.bench_function(&format!("filter_{n}_obstacles"), |b| b.iter(|| layer.filter(&input)));
    }
    let Ok(mut qp) = TwoVarQp::new(9, 1.0, None, &QpSolverSettings::default()) else { return };
    let rows = [QpRow { a: [1.0, 0.5], b: -1.0, slack: 0.0 }, QpRow { a: [0.2, -1.0], b: 0.5, slack: 0.0 }];
    c.bench_function("clarabel_2var_9rows", |b| b.iter(|| qp.solve(&rows, [-20.0, -4.0], [100.0, 100.0])));
}

criterion_group!(benches, bench);
criterion_main!(benches);
