//! `RobotModel::update` (FK, tip J, Jdot*qd, M, C, G) at a fixed state: the model's cost per control tick.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use nscbf_model::{RobotData, RobotModel, Vec7};

fn bench_update(c: &mut Criterion) {
    let urdf = include_str!("../../../models/panda.urdf");
    let Ok(model) = RobotModel::from_urdf_str(urdf, "panda_link8") else {
        panic!("models/panda.urdf must load")
    };
    let mut data = RobotData::new(&model);
    let q = model.q_mid() + Vec7::from_element(0.1);
    let qd = Vec7::from_fn(|i, _| 0.3 - 0.1 * i as f64);
    c.bench_function("update", |b| {
        b.iter(|| model.update(&mut data, black_box(&q), black_box(&qd)))
    });
    c.bench_function("update_kinematics", |b| {
        b.iter(|| model.update_kinematics(&mut data, black_box(&q)))
    });
}

criterion_group!(benches, bench_update);
criterion_main!(benches);
