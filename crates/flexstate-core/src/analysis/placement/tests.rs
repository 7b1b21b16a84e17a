//! Tests of sensor placement.

use super::*;
use crate::model::robot::tests::flashman_spec;

fn accel_spec(fitness: Fitness, seed: u64, dense_points: usize) -> PlacementSpec {
    PlacementSpec {
        fitness,
        sensors: 1,
        probe: Probe {
            measurement: Measurement::Acceleration,
            noise_density: crate::model::ADXL325_NOISE_DENSITY,
        },
        fixed: vec![],
        gramian: GramianKind::Continuous,
        noise_weighted: false,
        payloads: None,
        ga: GaSettings::table4(seed),
        dense_points,
    }
}

#[test]
fn payload_sets_expand_and_validate() {
    let r = PayloadSet::Range {
        lo_kg: 0.131,
        hi_kg: 0.431,
        count: 4,
    };
    let m = r.masses(0.291).unwrap();
    assert_eq!(m.len(), 4);
    assert!((m[3] - 0.431).abs() < 1e-15 && (m[1] - 0.231).abs() < 1e-12);
    let g = PayloadSet::Gaussian {
        std_kg: 0.15,
        count: 10,
        seed: 7,
    };
    assert_eq!(g.masses(0.281).unwrap(), g.masses(0.281).unwrap());
    assert!(g.masses(0.281).unwrap().iter().all(|&x| x >= 0.0));
    assert!(PayloadSet::List(vec![]).masses(0.2).is_err());
    assert!(PayloadSet::List(vec![f64::NAN]).masses(0.2).is_err());
}

#[test]
fn genetic_search_is_reproducible_and_monotone() {
    let robot = Robot::new(flashman_spec()).unwrap();
    let spec = accel_spec(Fitness::Quality, 3, 201);
    let p = PlacementProblem::new(&robot, &spec).unwrap();
    let a = genetic_search(&p, &spec.ga).unwrap();
    let b = genetic_search(&p, &spec.ga).unwrap();
    assert_eq!(a, b);
    assert!(a.best_per_generation.windows(2).all(|w| w[1] >= w[0]));
    assert!(a.generations_run <= 100);
    let (_, f) = refine(&p, &a.best_positions_m, 0.004);
    assert!(f >= a.best_fitness);
}

#[test]
fn residual_node_placement_hides_the_unmodelled_mode() {
    // FLASHMan with two beam modes; the third is the residual. The best place sees the
    // design modes well and sits where the third mode's shape is small.
    let robot = Robot::new(flashman_spec()).unwrap();
    let spec = accel_spec(Fitness::ResidualNode, 2, 2101);
    let (p, r) = place(&robot, &spec).unwrap();
    let y = r.refined_positions_m[0];
    let (model, index, max) = p.residual.as_ref().unwrap();
    let seen = residual_shape(model, *index, Measurement::Acceleration, y).abs() / max;
    assert!(
        seen < 0.1,
        "residual mode seen at {seen} of its peak at {y} m"
    );
    let q_best = quality_of(p.nominal(), &[y]);
    let q_max = dense_search(
        &PlacementProblem::new(
            &robot,
            &PlacementSpec {
                fitness: Fitness::Quality,
                ..spec
            },
        )
        .unwrap(),
        2101,
    )
    .unwrap()
    .1;
    assert!(q_best > 0.5 * q_max, "{q_best:e} vs {q_max:e}");
}

#[test]
fn bad_settings_are_named() {
    let mut s = GaSettings::table4(1);
    s.elites = 20;
    assert!(s.validate().unwrap_err().to_string().contains("ga.elites"));
    let robot = Robot::new(flashman_spec()).unwrap();
    let spec = accel_spec(Fitness::RobustQuality, 1, 101);
    assert!(
        PlacementProblem::new(&robot, &spec)
            .unwrap_err()
            .to_string()
            .contains("payloads")
    );
    let spec = PlacementSpec {
        fitness: Fitness::State {
            index: 6,
            rule: StateRule::Physical,
        },
        ..spec
    };
    assert!(
        PlacementProblem::new(&robot, &spec)
            .unwrap_err()
            .to_string()
            .contains("state 7")
    );
}
