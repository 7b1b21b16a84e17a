//! A bank over a state-space robot's sets (issue 21 §1): every candidate is the user's own
//! model at a value of its parameter (`StateSpaceRobot::at`: a listed set, or entrywise
//! between two, valid where the sets share their coordinates), sampled at the bank's rate,
//! with the same high- and low-gain filters, output-residual or Bayesian scores and
//! selection as any bank (§6.5). The tip is the robot's `tip_position` row c; its velocity
//! row is c·A (exact when c·B = 0, as for a position; checked).
//!
//! The bank's one axis is the robot's own parameter, whatever its name: a configuration
//! names no `parameter` (its default stands for it), and the values must lie inside the
//! robot's sets and the payload range a bank checks. Refused, naming the key: scheduling
//! (its LQR penalises a link's tip acceleration and drive), state-difference scoring and
//! fault detection (built on a link's sensor geometry), a moving grid (no models outside
//! the sets) and the compact engine (its modal form assumes the link's modes).

use nalgebra::DVector;

use super::candidate::{Built, filters};
use super::spec::{BankSpec, Engine, Parameter, Scoring};
use super::{Bank, BankError};
use crate::model::StateSpaceRobot;

fn unsupported(key: &'static str, reason: &'static str) -> BankError {
    BankError::Unsupported { key, reason }
}

/// Refuses what a state-space bank cannot be, naming the key.
fn check(robot: &StateSpaceRobot, spec: &BankSpec) -> Result<(), BankError> {
    spec.check(robot.spec().sensors.len())?;
    let [axis] = spec.axes.as_slice() else {
        return Err(unsupported(
            "bank.axes",
            "a state-space robot's bank has one axis, its parameter",
        ));
    };
    if axis.parameter != Parameter::TipMassKg {
        return Err(unsupported(
            "bank.parameter",
            "a state-space robot's bank identifies the robot's own parameter: name none",
        ));
    }
    let refusals = [
        (
            spec.scheduling.is_some(),
            "bank.scheduling",
            "the scheduled LQR penalises a link's tip acceleration and drive position",
        ),
        (
            matches!(spec.scoring, Scoring::StateDifference(_)),
            "bank.scoring",
            "state-difference scoring is designed on a link's modes",
        ),
        (
            spec.fault_detection.is_some(),
            "bank.fault_detection",
            "fault detection is designed on a link's sensor geometry",
        ),
        (
            spec.moving_dwell_s.is_some(),
            "bank.moving",
            "a state-space robot has models only between its listed sets",
        ),
        (
            spec.engine == Engine::Compact,
            "bank.engine",
            "the compact engine's modal form assumes a link's modes",
        ),
    ];
    match refusals.iter().find(|(refused, _, _)| *refused) {
        Some((_, key, reason)) => Err(unsupported(key, reason)),
        None => Ok(()),
    }
}

impl Bank {
    /// A bank over `robot`'s parameter (`spec`'s one axis), sampled at `sample_rate_hz`,
    /// at rest under the input `u0`. The robot must name its `tip_position`.
    pub fn state_space(
        robot: &StateSpaceRobot,
        spec: BankSpec,
        sample_rate_hz: f64,
        u0: f64,
    ) -> Result<Self, BankError> {
        check(robot, &spec)?;
        let Some(tip) = robot.spec().tip_position.clone() else {
            return Err(unsupported(
                "robot.tip_position",
                "a state-space robot's bank reports its tip: give tip_position (a row over the states)",
            ));
        };
        let tip = nalgebra::RowDVector::from_vec(tip);
        let values = spec.axes[0].values.clone();
        let build = |i: usize| -> Result<Built, BankError> {
            let value = values[i];
            let candidate = |source| BankError::Candidate {
                values: vec![value],
                source,
            };
            let m = robot.at(value).map_err(candidate)?;
            if (&tip * &m.b)[0].abs() > 1e-12 * (&tip * &m.b).norm().max(m.b.norm()) {
                return Err(unsupported(
                    "robot.tip_position",
                    "the tip must be a position (c·B = 0): its velocity row is then c·A",
                ));
            }
            let z0 = if u0 == 0.0 {
                DVector::zeros(m.a.nrows())
            } else {
                m.equilibrium(u0).ok_or_else(|| {
                    unsupported(
                        "u0",
                        "A is singular: the model has no rest under a held input",
                    )
                })?
            };
            let dm = m.discretise(sample_rate_hz).map_err(candidate)?;
            let f = filters(&spec, &dm, &[value])?;
            Ok(Built {
                values: vec![value],
                index: vec![i],
                z0,
                tip_row: tip.transpose(),
                tip_velocity_row: (&tip * &m.a).transpose(),
                dm,
                l_high: f.l_high,
                l_low: f.l_low,
                s_inv: f.s_inv,
                log_det_s: f.log_det_s,
                lqr: None,
                diff: None,
                fault: None,
                compact: None,
            })
        };
        let noise: Vec<f64> = robot
            .spec()
            .sensors
            .iter()
            .map(|s| s.noise_density)
            .collect();
        Self::from_candidates(None, &noise, &spec, sample_rate_hz, u0, None, build)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimate::bank::{Axis, Selection};
    use crate::estimate::fixtures::table11_bank;
    use crate::model::state_space::tests::two_mass;

    fn spec(values: &[f64]) -> BankSpec {
        BankSpec {
            axes: vec![Axis {
                parameter: Parameter::TipMassKg,
                values: values.to_vec(),
            }],
            ..table11_bank(Selection::Switching { hysteresis: 0.05 })
        }
    }

    #[test]
    fn the_bank_picks_the_set_the_truth_runs_at() {
        // The two-mass gantry simulated at 0.3 kg (its own matrices, ADXL325 and encoder
        // noise, sampled exactly) through belt moves: a bank over 0.2–0.4 kg selects 0.3 kg
        // once the moves have excited it, and its tip estimate follows the payload's
        // displacement within 0.05 mm RMS over the last second (measured 0.005 mm).
        use rand::SeedableRng;
        let robot = two_mass(&[0.2, 0.3, 0.4]);
        let fs = 1000.0;
        let mut bank =
            Bank::state_space(&robot, spec(&[0.2, 0.25, 0.3, 0.35, 0.4]), fs, 0.0).unwrap();
        let mut est = bank.new_estimate();
        let truth = robot.at(0.3).unwrap().discretise(fs).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let mut z = DVector::zeros(4);
        let mut y = vec![0.0; 3];
        let (mut err, mut count) = (0.0, 0);
        for k in 0..6000 {
            let t = k as f64 / fs;
            // 0.1 m there and back every 1.5 s, 1 − cos over 0.3 s.
            let phase = (t % 3.0) / 1.5;
            let s = (phase.min(1.0) / 0.2).min(1.0);
            let u = if phase < 1.0 {
                0.05 * (1.0 - (std::f64::consts::PI * s).cos())
            } else {
                let s = ((phase - 1.0) / 0.2).min(1.0);
                0.1 - 0.05 * (1.0 - (std::f64::consts::PI * s).cos())
            };
            let o = &truth.outputs;
            for (i, v) in y.iter_mut().enumerate() {
                let sigma = o.noise_density[i] * (fs / 2.0).sqrt();
                *v = (o.c.row(i) * &z)[0]
                    + o.d[(i, 0)] * u
                    + sigma * crate::sim::plant::standard_normal(&mut rng);
            }
            bank.step(u, &y, &mut est).unwrap();
            if k >= 5000 {
                err += (est.tip_position_m - z[1]).powi(2);
                count += 1;
            }
            z = &truth.ad * &z + truth.bd.column(0) * u;
        }
        assert_eq!(est.parameters[0], 0.3, "selected {}", est.parameters[0]);
        let rms = (err / count as f64).sqrt();
        assert!(rms < 5e-5, "tip RMS {rms:e} m");
    }

    #[test]
    fn what_a_state_space_bank_cannot_be_is_refused_by_key() {
        let robot = two_mass(&[0.2, 0.3, 0.4]);
        let key = |s: BankSpec| {
            let e = Bank::state_space(&robot, s, 1000.0, 0.0).unwrap_err();
            e.key().map(str::to_owned)
        };
        let mut s = spec(&[0.2, 0.3]);
        s.axes[0].parameter = Parameter::BeltStiffnessNM;
        s.axes[0].values = vec![1e5, 2e5];
        assert_eq!(key(s).as_deref(), Some("bank.parameter"));
        let mut s = spec(&[0.2, 0.3]);
        s.moving_dwell_s = Some(0.5);
        assert_eq!(key(s).as_deref(), Some("bank.moving"));
        let mut s = spec(&[0.2, 0.3]);
        s.engine = Engine::Compact;
        assert_eq!(key(s).as_deref(), Some("bank.engine"));
        // A value outside the sets names the candidate.
        let e = Bank::state_space(&robot, spec(&[0.2, 0.5]), 1000.0, 0.0).unwrap_err();
        assert!(e.to_string().contains("0.5"), "{e}");
        let mut spec_robot = robot.spec().clone();
        spec_robot.tip_position = None;
        let no_tip = StateSpaceRobot::new(spec_robot).unwrap();
        let e = Bank::state_space(&no_tip, spec(&[0.2, 0.3]), 1000.0, 0.0).unwrap_err();
        assert_eq!(e.key(), Some("robot.tip_position"));
    }
}
