//! Placement cost: one fitness evaluation (gramian + quality) and a full Table 4 genetic
//! search, on FLASHMan (Table 3, 6 states, one accelerometer).

use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;

use flexstate_core::analysis::GramianKind;
use flexstate_core::analysis::placement::{
    Fitness, GaSettings, PayloadSet, PlacementProblem, PlacementSpec, genetic_search,
};
use flexstate_core::analysis::sweep::Probe;
use flexstate_core::model::*;

fn table3() -> Robot {
    Robot::new(presets::flashman_table3()).expect("valid robot")
}

fn spec(fitness: Fitness, payloads: Option<PayloadSet>) -> PlacementSpec {
    PlacementSpec {
        fitness,
        sensors: 1,
        probe: Probe {
            measurement: Measurement::Acceleration,
            noise_density: ADXL325_NOISE_DENSITY,
        },
        fixed: vec![],
        gramian: GramianKind::Continuous,
        noise_weighted: false,
        payloads,
        poses_rad: vec![],
        ga: GaSettings::table4(1),
        dense_points: 2101,
    }
}

fn benches(c: &mut Criterion) {
    let robot = table3();
    let quality = PlacementProblem::new(&robot, &spec(Fitness::Quality, None)).expect("problem");
    c.bench_function("fitness: Q at one position", |b| {
        b.iter(|| quality.fitness(black_box(&[0.4122])))
    });
    let robust = PlacementProblem::new(
        &robot,
        &spec(
            Fitness::RobustQuality,
            Some(PayloadSet::Range {
                lo_kg: 0.131,
                hi_kg: 0.431,
                count: 31,
            }),
        ),
    )
    .expect("problem");
    c.bench_function("fitness: robust Q over 31 payloads", |b| {
        b.iter(|| robust.fitness(black_box(&[0.4122])))
    });
    let mut ga = GaSettings::table4(1);
    ga.stall_generations = None; // all 100 generations: 2000 evaluations
    c.bench_function("GA: Table 4, 100 generations, Q", |b| {
        b.iter(|| genetic_search(&quality, black_box(&ga)).expect("ga"))
    });
    c.bench_function("model: FLASHMan modal model from its description", |b| {
        b.iter(|| ModalModel::new(black_box(&robot)).expect("model"))
    });
}

criterion_group!(placement, benches);
criterion_main!(placement);
