//! Tests of the simulated run.

use super::*;
use crate::analysis::cycle::THESIS_SETTLE_TOLERANCE_M_S2;
use crate::control::Leg;
use crate::model::presets::flashman_table10;
use crate::model::{ModalModel, Robot};

fn robot(payload: f64) -> Robot {
    let mut s = flashman_table10();
    s.tip.mass_kg = payload;
    Robot::new(s).unwrap()
}

fn kalman() -> ObserverDesign {
    ObserverDesign::Kalman {
        input_std: 1e-4,
        state_variance: 1e-12,
    }
}

pub(crate) fn table8_run(
    truth: f64,
    models: &[(String, f64, ObserverDesign)],
    noise: bool,
    controller: Controller,
) -> RunSpec {
    let legs = [
        Leg {
            target: 0.2,
            dwell_s: 4.0,
        },
        Leg {
            target: 0.0,
            dwell_s: 4.0,
        },
    ];
    RunSpec {
        truth: Truth::Link(robot(truth)),
        sample_rate_hz: 1000.0,
        substeps: 2,
        noise: SensorNoise {
            enabled: noise,
            encoder_resolution: None,
            seed: 3,
        },
        motion: Cycle::new(0.0, &legs, 2.0, 30.0).unwrap(),
        shaper: None,
        controller,
        estimators: models
            .iter()
            .map(|(name, m, d)| EstimatorSpec {
                name: name.clone(),
                model: Description::Modal(crate::model::ModelSource::Link(robot(*m))),
                value: *m,
                design: d.clone(),
                form: ObserverForm::Current,
            })
            .collect(),
        events: vec![],
        sensor_faults: vec![],
        settle_window_s: 0.1,
        settle_tolerance_m_s2: THESIS_SETTLE_TOLERANCE_M_S2,
    }
}

#[test]
fn a_zvd_shaper_on_the_first_beam_mode_cuts_residual_vibration() {
    use crate::control::ShaperKind;
    let plain = table8_run(
        0.281,
        &[("k".into(), 0.281, kalman())],
        false,
        Controller::OpenLoop,
    );
    let m = ModalModel::new(&robot(0.281)).unwrap();
    let beam1 = m.frequencies()[0];
    let mut shaped = plain.clone();
    shaped.shaper = Some(
        InputShaper::new(
            ShaperKind::Zvd,
            std::f64::consts::TAU * beam1.undamped_hz,
            beam1.damping_ratio.unwrap(),
        )
        .unwrap(),
    );
    let a = run(&plain).unwrap();
    let b = run(&shaped).unwrap();
    let resid = |r: &RunResult| r.moves[0].residual_vibration_rms_m_s2;
    assert!(
        resid(&b) < 0.2 * resid(&a),
        "{} vs {}",
        resid(&b),
        resid(&a)
    );
}

#[test]
fn wrong_payload_models_track_the_tip_worse() {
    let spec = table8_run(
        0.281,
        &[
            ("exact".into(), 0.281, kalman()),
            ("heavy".into(), 0.45, kalman()),
            ("light".into(), 0.1, kalman()),
        ],
        false,
        Controller::OpenLoop,
    );
    let r = run(&spec).unwrap();
    assert!(r.stable);
    let e: Vec<f64> = r.estimators.iter().map(|m| m.tip_rms_error_m).collect();
    assert!(e[0] < 0.2 * e[1] && e[0] < 0.2 * e[2], "{e:?}");
    assert_eq!(r.moves.len(), 2);
}
