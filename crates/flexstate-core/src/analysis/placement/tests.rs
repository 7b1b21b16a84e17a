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
        poses_rad: vec![],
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

#[test]
fn an_imported_robot_places_at_its_stations_near_the_links_optimum() {
    // FLASHMan exported with stations every 1 cm (41 between base and tip): the single
    // accelerometer's best station is within a station spacing of the link's dense optimum;
    // every position reported is a station.
    use crate::model::imported::{ModalRobot, export_link, link_stations};
    let robot = Robot::new(flashman_spec()).unwrap();
    let spec = accel_spec(Fitness::Quality, 3, 2001);
    let (_, link) = place(&robot, &spec).unwrap();
    let stations = link_stations(&robot, 41);
    let source = ModelSource::Imported(
        ModalRobot::new(export_link(&robot, &[robot.tip().mass_kg], &stations).unwrap()).unwrap(),
    );
    let (problem, imported) = place_source(&source, None, &spec, &AtomicBool::new(false)).unwrap();
    let (y_link, q_link) = link.dense.unwrap();
    let (y_imp, q_imp) = imported.dense.unwrap();
    assert!((y_imp - y_link).abs() <= 0.0101, "{y_imp} vs {y_link}");
    // At the stations the imported fitness is the link's (1e-9), so the best station is
    // the link's best station. Q is sharply peaked (1.2e-6 at the link's 0.4123 m against
    // 4.3e-7 at the 0.41 m station): 1 cm stations are coarse for it, by design of this test.
    let link_problem = PlacementProblem::new(&robot, &spec).unwrap();
    let link_best = stations
        .iter()
        .map(|&y| (y, link_problem.fitness(&[y])))
        .fold(
            (0.0, f64::NEG_INFINITY),
            |a, b| if b.1 > a.1 { b } else { a },
        );
    assert_eq!(y_imp, link_best.0);
    assert!(
        (q_imp / link_best.1 - 1.0).abs() < 1e-9,
        "{q_imp} vs {link_best:?}"
    );
    assert!(q_imp <= q_link);
    let on_station = |y: &f64| stations.iter().any(|s| (s - y).abs() < 1e-12);
    assert!(imported.refined_positions_m.iter().all(on_station));
    assert!(imported.per_state.physical_m.iter().all(on_station));
    assert_eq!(problem.stations().unwrap().len(), stations.len());
    // Two probes: the coordinate search ends on stations, no worse than the GA snapped.
    let mut two = spec.clone();
    two.sensors = 2;
    let (p2, r2) = place_source(&source, None, &two, &AtomicBool::new(false)).unwrap();
    assert!(r2.refined_positions_m.iter().all(on_station));
    let snapped: Vec<f64> = r2
        .ga
        .best_positions_m
        .iter()
        .map(|&y| {
            *stations
                .iter()
                .min_by(|a, b| (*a - y).abs().total_cmp(&(*b - y).abs()))
                .unwrap()
        })
        .collect();
    assert!(r2.refined_fitness >= p2.fitness(&snapped));
    // Residual-node needs the link.
    let residual = accel_spec(Fitness::ResidualNode, 3, 201);
    let e = PlacementProblem::for_source(&source, None, &residual).unwrap_err();
    assert!(e.to_string().contains("residual-node"), "{e}");
}
