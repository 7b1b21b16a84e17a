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
    Robot::new(RobotSpec {
        name: "FLASHMan (Table 3)".into(),
        link: LinkSpec {
            length_m: 0.42,
            section: Section::Rectangular {
                width_m: 0.0381,
                thickness_m: 0.00317,
            },
            youngs_modulus_pa: 7e10,
            density_kg_m3: 2700.0,
            structural_damping_s: 0.0005,
        },
        tip: TipSpec {
            mass_kg: 0.291,
            rotary_inertia_kg_m2: 0.0,
        },
        drive: DriveSpec::Gantry {
            cart_mass_kg: 10.0,
            cart_damping_n_s_m: 100.0,
            belt: BeltSpec::Cables {
                count: 7,
                diameter_m: 3.81e-4,
                modulus_pa: 2.05e11,
                free_length_m: 0.75,
            },
        },
        beam_modes: 2,
        basis: BasisSpec::Tmm {
            sweep_limit_hz: 1000.0,
        },
        sensors: vec![],
    })
    .expect("valid robot")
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
