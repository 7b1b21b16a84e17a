//! Bank step cost for N = 5 … 20 000 payload candidates on FLASHMan (6 states,
//! 3 accelerometers); each candidate runs a high- and a low-gain observer, so a step is 2N
//! observer-steps. The vectorised engine on one thread and on a two-thread pool, the
//! compact engine (modal coordinates, f32) on one and two threads, and the scalar reference engine;
//! then the time to build a bank.

use std::sync::Arc;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use std::hint::black_box;

use flexstate_core::estimate::NoiseModel;
use flexstate_core::estimate::bank::{
    Axis, Bank, BankSpec, Engine, Parameter, Scheduling, Scoring, Selection,
};
use flexstate_core::model::*;

fn robot() -> Robot {
    Robot::new(presets::with_accelerometers(
        presets::flashman_table10(),
        &presets::TABLE12_ACCELEROMETERS,
    ))
    .expect("robot")
}

fn spec(n: usize, engine: Engine) -> BankSpec {
    BankSpec {
        axes: vec![Axis {
            parameter: Parameter::TipMassKg,
            values: (0..n)
                .map(|k| 0.1 + 0.5 * k as f64 / (n.max(2) - 1) as f64)
                .collect(),
        }],
        high_gain: NoiseModel {
            input_std: 1e-4,
            state_variance: 1e-12,
        },
        low_gain_noise_factor: 1e4,
        weight_time_constant_s: 1.0,
        weight_sharpness: 10.0,
        selection: Selection::Switching { hysteresis: 0.05 },
        excitation_threshold: 0.05,
        scheduling: None,
        scoring: Scoring::OutputResidual,
        engine,
        fault_detection: None,
        moving_dwell_s: None,
    }
}

fn benches(c: &mut Criterion) {
    let r = robot();
    let pool = Arc::new(
        rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .expect("pool"),
    );
    for n in [5usize, 100, 1000, 10_000, 20_000, 50_000] {
        // One template bank per size; the variants are clones of its data.
        let template = Bank::new(&r, spec(n, Engine::Vectorised), 1000.0, 0.0).expect("bank");
        let mut group = c.benchmark_group(format!("bank step N = {n}"));
        // Throughput in observer-steps (two per model).
        group.throughput(Throughput::Elements(2 * n as u64));
        if n >= 1000 {
            group.sample_size(20);
        }
        let mut variants: Vec<(&str, Bank)> = vec![("vectorised, 1 thread", template.clone())];
        if n >= 1000 {
            let mut threaded = template.clone();
            threaded.set_thread_pool(Some(pool.clone()));
            variants.push(("vectorised, 2 threads", threaded));
        }
        if n >= 1000 {
            let compact = Bank::new(&r, spec(n, Engine::Compact), 1000.0, 0.0).expect("bank");
            let mut threaded = compact.clone();
            threaded.set_thread_pool(Some(pool.clone()));
            variants.push(("compact, 1 thread", compact));
            variants.push(("compact, 2 threads", threaded));
        }
        if n <= 1000 {
            let reference =
                Bank::new(&r, spec(n, Engine::ScalarReference), 1000.0, 0.0).expect("bank");
            variants.push(("scalar reference", reference));
        }
        for (name, mut bank) in variants {
            let mut est = bank.new_estimate();
            let y = [0.1, -0.2, 0.3];
            let mut k = 0u64;
            group.bench_function(name, |b| {
                b.iter(|| {
                    k += 1;
                    bank.step(black_box(1e-7 * k as f64), black_box(&y), &mut est)
                        .expect("step");
                })
            });
        }
        group.finish();
    }
    // Build: per model a modal model, ZOH, two Kalman gains (two DAREs) and, scheduled,
    // an output-weighted LQR (a third DARE) with its closed-loop check.
    let mut group = c.benchmark_group("bank build N = 1000");
    group.sample_size(10);
    let scheduled = |n| {
        let mut s = spec(n, Engine::Vectorised);
        s.scheduling = Some(Scheduling {
            tip_acceleration_weight: 1.0,
            drive_position_weight: 1e4,
            input_weight: 1e2,
            margin: 0.0005,
        });
        s
    };
    group.bench_function("observers, 1 thread", |b| {
        b.iter(|| Bank::new(&r, spec(1000, Engine::Vectorised), 1000.0, 0.0).expect("bank"))
    });
    group.bench_function("observers + scheduled LQR, 1 thread", |b| {
        b.iter(|| Bank::new(&r, scheduled(1000), 1000.0, 0.0).expect("bank"))
    });
    group.bench_function("observers + scheduled LQR, 2 threads", |b| {
        b.iter(|| Bank::with_pool(&r, scheduled(1000), 1000.0, 0.0, pool.clone()).expect("bank"))
    });
    group.finish();
}

criterion_group!(bank, benches);
criterion_main!(bank);
