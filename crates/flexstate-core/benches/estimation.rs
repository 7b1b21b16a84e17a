//! Observer step cost on FLASHMan (6 states) with one and three accelerometers, and the
//! design costs (Kalman gain via DARE, output-weighted LQR).

use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;

use flexstate_core::control::{Lqr, OutputPenalty};
use flexstate_core::estimate::{KalmanDesign, LinearObserver, NoiseModel, ObserverForm};
use flexstate_core::model::*;

fn model(sensors: &[(&str, f64)]) -> DiscreteModel {
    let robot = Robot::new(presets::with_accelerometers(
        presets::flashman_table10(),
        sensors,
    ))
    .expect("robot");
    let m = ModalModel::new(&robot).expect("model");
    DiscreteModel::new(&m, 1000.0, m.outputs(robot.sensors())).expect("discrete")
}

fn kalman() -> KalmanDesign {
    KalmanDesign {
        noise: NoiseModel {
            input_std: 1e-4,
            state_variance: 1e-12,
        },
    }
}

fn benches(c: &mut Criterion) {
    for (name, sensors) in [
        ("1 accelerometer", vec![("tip", 0.42)]),
        (
            "3 accelerometers",
            vec![("cart", 0.0), ("mid", 0.239), ("tip", 0.42)],
        ),
    ] {
        let d = model(&sensors);
        let gains = kalman().gains(&d).expect("gains");
        let mut obs =
            LinearObserver::new(&d, gains.current, ObserverForm::Current).expect("observer");
        let y: Vec<f64> = (0..sensors.len()).map(|i| 0.1 * i as f64).collect();
        let mut k = 0u64;
        c.bench_function(&format!("observer step, 6 states, {name}"), |b| {
            b.iter(|| {
                k += 1;
                obs.step(black_box(1e-6 * k as f64), black_box(&y))
                    .expect("step");
            })
        });
        c.bench_function(&format!("Kalman design (DARE), 6 states, {name}"), |b| {
            b.iter(|| kalman().gains(black_box(&d)).expect("gains"))
        });
    }
    let robot = Robot::new(presets::flashman_table10()).expect("robot");
    let m = ModalModel::new(&robot).expect("model");
    let d = DiscreteModel::new(&m, 1000.0, m.outputs(robot.sensors())).expect("discrete");
    let penalties = [
        OutputPenalty {
            row: m.output_row(Measurement::Acceleration, 0.42),
            weight: 1.0,
        },
        OutputPenalty {
            row: m.output_row(Measurement::Position, 0.0),
            weight: 1e4,
        },
    ];
    c.bench_function("output-weighted LQR design, 6 states", |b| {
        b.iter(|| Lqr::output_weighted(black_box(&d), &penalties, 1e2).expect("lqr"))
    });
}

criterion_group!(estimation, benches);
criterion_main!(estimation);
