//! Tests of the chain on a cart or a hub: against the single-link gantry and rotary link,
//! the clamped modes' orthogonality, and an independent frame FE model of the whole system.

use super::*;
use crate::model::chain_fe::chain_on_drive;
use crate::model::presets::{flashman_link as link, flashman_table10, two_link_arm};
use crate::model::{BasisSpec, Robot};

/// The example's arm (`presets::two_link_arm`) at `elbow_rad` with `modes` chain modes.
fn two_link(elbow_rad: f64, modes: usize) -> ChainRobot {
    ChainRobot::new(ChainSpec {
        modes,
        ..two_link_arm(elbow_rad)
    })
    .unwrap()
}

#[test]
fn a_straight_locked_chain_on_the_cart_is_flashman() {
    // Two 0.21 m links, a locked straight elbow and no motor: Table 10's gantry with its
    // 0.42 m link and two TMM beam modes, to 1e-8 (the same assumed modes; only the
    // quadratures differ).
    let straight = |angle: f64, l: f64| ChainLink {
        link: link(l),
        rigid: false,
        joint_angle_rad: angle,
        joint_stiffness_n_m_rad: f64::INFINITY,
        joint_mass_kg: 0.0,
    };
    let spec = flashman_table10();
    let chain = ChainRobot::new(ChainSpec {
        name: "straight".into(),
        drive: DriveSpec::Gantry {
            cart_mass_kg: 10.0,
            cart_damping_n_s_m: 100.0,
            belt: *match spec.drive {
                DriveSpec::Gantry { ref belt, .. } => belt,
                _ => unreachable!("FLASHMan is a gantry"),
            },
        },
        links: vec![straight(0.0, 0.21), straight(0.0, 0.21)],
        tip: spec.tip,
        modes: 2,
        sweep_limit_hz: 1000.0,
        sensors: vec![],
    })
    .unwrap();
    assert!(matches!(spec.basis, BasisSpec::Tmm { .. }));
    let gantry = ModalModel::new(&Robot::new(spec).unwrap()).unwrap();
    let m = chain.model_at(0.281).unwrap();
    for (a, b) in m.frequencies().iter().zip(gantry.frequencies()) {
        assert_eq!(a.label, b.label);
        assert!(
            (a.undamped_hz / b.undamped_hz - 1.0).abs() < 1e-8,
            "{a:?} {b:?}"
        );
        assert!(
            (a.damped_hz / b.damped_hz - 1.0).abs() < 1e-8,
            "{a:?} {b:?}"
        );
    }
    // The tip and middle rows: the same up to the modes' signs (both signed by the cart).
    for y in [0.0, 0.2, 0.42] {
        let (p, q) = (m.displacement_row(y), gantry.displacement_row(y));
        assert!((&p - &q).amax() < 1e-8 * q.amax(), "{y}: {p} vs {q}");
    }
}

#[test]
fn clamped_modes_are_orthogonal_in_the_chains_mass_and_stiffness() {
    // K_ij = ω_i²·M_ij on the chain alone: the quadrature's accuracy. Measured: M_ii = 1 to
    // 1e-12, K within 6e-9 of the largest ω² of the pair; tolerance 1e-7.
    for elbow in [0.0, 0.8, 1.6, 2.6] {
        let robot = two_link(elbow, 4);
        let (_, gammas) = robot.clamped_chain().unwrap();
        let (_, shapes) = robot.assumed_modes().unwrap();
        let (mass, stiff, _) = integrals(&shapes, &gammas);
        let w2: Vec<f64> = shapes.omegas.iter().map(|w| w * w).collect();
        for i in 0..4 {
            assert!((mass[(i + 1, i + 1)] - 1.0).abs() < 1e-9, "unit modal mass");
            for k in 0..4 {
                let want = if i == k { w2[i] } else { 0.0 };
                assert!(
                    (stiff[(i + 1, k + 1)] - want).abs() < 1e-7 * w2[i.max(k)],
                    "{elbow}: K[{i}][{k}] = {} vs {want}",
                    stiff[(i + 1, k + 1)]
                );
            }
        }
    }
}

#[test]
fn the_two_link_arm_on_its_cart_matches_an_independent_fe_model_within_one_percent() {
    // The assumed-modes model with four clamped chain modes against the frame FE model of
    // cart, belt, links, elbow spring and masses (40 elements per link, real EA), elbow
    // from −90° to 150°: the lowest four system frequencies within 1 %. Measured: the first
    // three within 4e-5 and the fourth (≈ 190 Hz) within 4e-4 (the FE's finite EA); the
    // first runs from 4.45 Hz straight to 7.92 Hz folded at 150°, the drive mode stays near
    // 23.6 Hz, and ±90° agree.
    for deg in [-90.0f64, 0.0, 45.0, 90.0, 135.0, 150.0] {
        let elbow = deg.to_radians();
        let robot = two_link(elbow, 4);
        let model = robot.model_at(0.2).unwrap();
        let fe = chain_on_drive(robot.spec(), BASE_ANGLE_RAD, 4);
        let mut amm: Vec<f64> = model
            .frequencies()
            .iter()
            .map(|f| f.undamped_hz * std::f64::consts::TAU)
            .collect();
        amm.sort_by(f64::total_cmp);
        for (a, f) in amm.iter().zip(&fe) {
            assert!((a / f - 1.0).abs() < 1e-2, "{deg}°: AMM {amm:?} FE {fe:?}");
        }
    }
}

#[test]
fn a_straight_locked_chain_on_a_hub_is_the_rotary_link() {
    // Two 0.21 m links, a locked straight elbow, on a hub driven by its motor angle: the
    // rotary single link (§3.2.1, eq. 39–55) with Table 10's 0.42 m link and the same hub,
    // to 1e-8 (the hub's field e_z × p is the rotary link's r(y) = y).
    let hub = DriveSpec::Rotary {
        hub_inertia_kg_m2: 0.02,
        joint_damping_n_m_s_rad: 0.05,
        input: crate::model::RotaryInput::MotorAngle {
            joint_stiffness_n_m_rad: 150.0,
        },
    };
    let straight = |l: f64| ChainLink {
        link: link(l),
        rigid: false,
        joint_angle_rad: 0.0,
        joint_stiffness_n_m_rad: f64::INFINITY,
        joint_mass_kg: 0.0,
    };
    let mut spec = flashman_table10();
    spec.drive = hub;
    let chain = ChainRobot::new(ChainSpec {
        name: "straight on a hub".into(),
        drive: hub,
        links: vec![straight(0.21), straight(0.21)],
        tip: spec.tip,
        modes: 2,
        sweep_limit_hz: 1000.0,
        sensors: vec![],
    })
    .unwrap();
    let rotary = ModalModel::new(&Robot::new(spec).unwrap()).unwrap();
    let m = chain.model_at(0.281).unwrap();
    assert_eq!(m.frequencies().len(), rotary.frequencies().len());
    for (a, b) in m.frequencies().iter().zip(rotary.frequencies()) {
        assert_eq!(a.label, b.label);
        assert!(
            (a.undamped_hz / b.undamped_hz - 1.0).abs() < 1e-8,
            "{a:?} {b:?}"
        );
    }
    for y in [0.1, 0.2, 0.42] {
        let (p, q) = (m.displacement_row(y), rotary.displacement_row(y));
        assert!((&p - &q).amax() < 1e-8 * q.amax(), "{y}: {p} vs {q}");
    }
}

#[test]
fn the_two_link_arm_on_a_hub_matches_an_independent_fe_model_within_one_percent() {
    // `presets::two_link_arm_on_hub` with four clamped chain modes against the frame FE
    // model with the hub's inertia and joint spring (a torque drive: no spring, a zero
    // frequency on both sides), elbow from −90° to 150°: the lowest four nonzero
    // frequencies within 1 %. Measured: within 7.1e-4 (the fifth, ≈ 215–237 Hz, is the
    // FE's finite EA); on the motor-angle hub the lowest runs from 4.03 Hz straight to
    // 7.93 Hz folded at 150° (less inertia about the hub), and ±90° agree.
    let mut worst = 0.0f64;
    for torque in [false, true] {
        for deg in [-90.0f64, 0.0, 45.0, 90.0, 135.0, 150.0] {
            let mut spec = crate::model::presets::two_link_arm_on_hub(deg.to_radians());
            spec.modes = 4;
            if torque {
                spec.drive = DriveSpec::Rotary {
                    hub_inertia_kg_m2: 0.01,
                    joint_damping_n_m_s_rad: 0.0,
                    input: crate::model::RotaryInput::Torque,
                };
            }
            let robot = ChainRobot::new(spec).unwrap();
            let model = robot.model_at(0.2).unwrap();
            let nonzero = |w: &[f64]| -> Vec<f64> {
                let mut w: Vec<f64> = w.iter().copied().filter(|w| *w > 1.0).collect();
                w.sort_by(f64::total_cmp);
                w
            };
            let amm = nonzero(
                &model
                    .frequencies()
                    .iter()
                    .map(|f| f.undamped_hz * std::f64::consts::TAU)
                    .collect::<Vec<_>>(),
            );
            let fe = nonzero(&chain_on_drive(robot.spec(), BASE_ANGLE_RAD, 5));
            let count = if torque { 4 } else { 5 };
            assert_eq!(amm.len(), count, "{deg}°: {amm:?}");
            for (a, f) in amm.iter().zip(&fe).take(4) {
                assert!(
                    (a / f - 1.0).abs() < 1e-2,
                    "torque {torque} {deg}°: AMM {amm:?} FE {fe:?}"
                );
                worst = worst.max((a / f - 1.0).abs());
            }
        }
    }
    assert!(worst < 1e-2);
}

#[test]
fn the_three_link_arm_matches_the_fe_model_within_one_percent_at_every_pose() {
    // `presets::three_link_arm` with five clamped chain modes at elbow × wrist poses across
    // its workspace, against the frame FE model: the lowest four within 1 %, and the same
    // from its pose-independent coordinates (three modes per link, fixed once).
    // Measured: within 8.3e-5 (clamped modes) and 8.4e-5 (pose-independent).
    let lpv = crate::model::chain_lpv::ChainLpv::new(
        &ChainRobot::new(crate::model::presets::three_link_arm(0.0, 0.0)).unwrap(),
        3,
    )
    .unwrap();
    let (mut worst, mut worst_lpv) = (0.0f64, 0.0f64);
    for (elbow, wrist) in [
        (0.0, 0.0),
        (45.0, -30.0),
        (90.0, 60.0),
        (150.0, -60.0),
        (120.0, 45.0),
    ] {
        let (e, w) = (f64::to_radians(elbow), f64::to_radians(wrist));
        let mut spec = crate::model::presets::three_link_arm(e, w);
        spec.modes = 5;
        let robot = ChainRobot::new(spec).unwrap();
        let mut amm: Vec<f64> = robot
            .model_at(0.2)
            .unwrap()
            .frequencies()
            .iter()
            .map(|f| f.undamped_hz * std::f64::consts::TAU)
            .collect();
        amm.sort_by(f64::total_cmp);
        let (w2, _) = crate::model::modal::generalized_eigen(
            &lpv.mechanical(&[e, w], 0.2).unwrap().mass,
            &lpv.mechanical(&[e, w], 0.2).unwrap().stiffness,
        )
        .unwrap();
        let fe = chain_on_drive(robot.spec(), BASE_ANGLE_RAD, 4);
        for ((a, f), l) in amm.iter().zip(&fe).zip(&w2) {
            let l = l.max(0.0).sqrt();
            assert!(
                (a / f - 1.0).abs() < 1e-2 && (l / f - 1.0).abs() < 1e-2,
                "{elbow}°, {wrist}°: AMM {amm:?} LPV {w2:?} FE {fe:?}"
            );
            worst = worst.max((a / f - 1.0).abs());
            worst_lpv = worst_lpv.max((l / f - 1.0).abs());
        }
    }
    assert!(worst < 1e-2 && worst_lpv < 1e-2, "{worst:e} {worst_lpv:e}");
}
