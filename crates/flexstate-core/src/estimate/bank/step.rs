//! One sample through the bank (thesis §6.5–6.9): the fault monitor, every candidate's
//! observers and scores, selection and weights, the blended or selected state and
//! parameters, the excitation and grid-edge flags. Allocation-free: every buffer was
//! sized by the build.
//!
//! A sample with readings that cannot be used (non-finite, saturated: the caller says
//! which) goes through [`Bank::step_without`]: every candidate's observers advance on
//! their open-loop prediction, scores and weights held; with fault detection and one
//! unusable reading, the estimate is the blend of each candidate's leave-one-out observer
//! that never reads it (stepped on the other readings).
//!
//! Not here: what the scores mean ([`super::select`]) or how the engines step
//! ([`super::engines`]).

use super::engines::StepInputs;
use super::select::{self, Extremes};
use super::spec::{Scoring, Selection};
use super::{Bank, BankEstimate, MeasurementUse};
use crate::estimate::observer::{ObserverError, check_sample};

impl Bank {
    /// Processes one sample; writes the result into `out` without allocating.
    pub fn step(&mut self, u: f64, y: &[f64], out: &mut BankEstimate) -> Result<(), ObserverError> {
        check_sample(u, y, self.inv_noise_var.len())?;
        if let Some(k) = match self.monitor.as_mut() {
            Some(m) => m.step(u, y)?,
            None => None,
        } {
            self.exclude_sensor(k);
        }
        out.excluded_sensor = self.monitor.as_ref().and_then(|m| m.excluded());
        let scoring = &self.spec.scoring;
        self.observers.step(
            u,
            y,
            &StepInputs {
                scoring,
                u_prev: self.last_u,
                inv_noise_var: &self.inv_noise_var,
                alpha: self.alpha,
                pool: self.pool.as_deref(),
            },
        )?;
        self.last_u = u;
        out.measurement = MeasurementUse::AllSensors;
        self.estimate_from_scores(out);
        Ok(())
    }

    /// Processes a sample whose readings flagged in `unusable` cannot be used (their values
    /// are never read): the observers advance without a measurement, the scores, weights and
    /// parameters are held; with fault detection and exactly one unusable reading, the state
    /// is the blend of the candidates' observers that leave it out. Allocation-free.
    pub fn step_without(
        &mut self,
        u: f64,
        y: &[f64],
        unusable: &[bool],
        out: &mut BankEstimate,
    ) -> Result<(), ObserverError> {
        let p = self.inv_noise_var.len();
        if y.len() != p || unusable.len() != p {
            return Err(ObserverError::OutputCount {
                expected: p,
                got: y.len().min(unusable.len()),
            });
        }
        if !unusable.iter().any(|&b| b) {
            return self.step(u, y, out);
        }
        if !u.is_finite() {
            return Err(ObserverError::NotFinite {
                what: "input",
                index: 0,
            });
        }
        if let Some(index) = (0..p).find(|&k| !unusable[k] && !y[k].is_finite()) {
            return Err(ObserverError::NotFinite {
                what: "output",
                index,
            });
        }
        let mut one = unusable
            .iter()
            .enumerate()
            .filter(|(_, b)| **b)
            .map(|(k, _)| k);
        let single = match (one.next(), one.next()) {
            (Some(k), None) => Some(k),
            _ => None,
        };
        if let Some(m) = self.monitor.as_mut() {
            m.step_without(u, y, unusable)?;
        }
        self.observers.coast(u, self.last_u);
        self.last_u = u;
        out.excluded_sensor = self.monitor.as_ref().and_then(|m| m.excluded());
        out.measurement = match (single, &self.monitor) {
            (Some(k), Some(_)) if p > 1 => MeasurementUse::WithoutSensor(k),
            _ => MeasurementUse::PredictOnly,
        };
        self.estimate_from_scores(out);
        Ok(())
    }

    /// Selection, weights, state and parameters from the observers' current scores.
    fn estimate_from_scores(&mut self, out: &mut BankEstimate) {
        let scoring = &self.spec.scoring;
        let mut scores = std::mem::take(&mut self.scores);
        self.observers.scores_into(&mut scores);
        if let Scoring::Bayesian { log_floor } = scoring {
            select::floor_log_probabilities(&mut scores, *log_floor);
            self.observers.set_scores(&scores);
        }
        self.samples += 1;
        let extremes = Extremes::of(&scores);
        let selection = self.spec.selection;
        self.selected = select::select(
            scoring,
            selection,
            &scores,
            extremes.best,
            self.selected,
            self.samples == 1,
        );
        select::weights(
            self.arch,
            &self.spec,
            &scores,
            extremes,
            &select::Grid {
                index: &self.grid_index,
                axis_len: &self.axis_len,
            },
            out.weights.as_mut_slice(),
        );
        out.low_excitation =
            select::low_excitation(scoring, extremes, self.spec.excitation_threshold);
        self.scores = scores;
        out.selected = self.selected;
        self.blend_state(out);
        for a in 0..self.spec.axes.len() {
            let (mean, var) = select::parameter_moments(
                selection,
                out.weights.as_slice(),
                &self.grid,
                self.selected,
                a,
            );
            if !out.low_excitation {
                self.held_parameters[a] = mean;
            }
            out.parameters[a] = self.held_parameters[a];
            out.spread[a] = var.sqrt();
        }
        out.at_grid_edge = select::on_grid_edge(&self.grid_index[extremes.best], &self.axis_len);
        if let Some(dwell) = self.spec.moving_dwell_s {
            self.edge_samples = if out.at_grid_edge && !out.low_excitation {
                self.edge_samples + 1
            } else {
                0
            };
            out.regrid_suggested = self.edge_samples as f64 >= dwell * self.sample_rate_hz;
        }
    }

    /// The estimate's state and tip motion: the selected candidate's when switching, the
    /// weighted sum over candidates when averaging (weights below f64 resolution of the
    /// blend, Σ w = 1, skipped).
    fn blend_state(&mut self, out: &mut BankEstimate) {
        out.state.fill(0.0);
        out.tip_position_m = 0.0;
        out.tip_velocity_m_s = 0.0;
        let without = match out.measurement {
            MeasurementUse::WithoutSensor(k) => self.monitor.as_ref().map(|m| (m, k)),
            _ => None,
        };
        let mut add = |i: usize, w: f64| {
            match without {
                Some((m, k)) => self.zbuf.copy_from(m.candidate(i).state_without(k)),
                None => self.observers.high_state_into(i, self.zbuf.as_mut_slice()),
            }
            let c = &self.candidates[i];
            out.state.axpy(w, &self.zbuf, 1.0);
            out.tip_position_m += w * c.tip_row.dot(&self.zbuf);
            out.tip_velocity_m_s += w * c.tip_velocity_row.dot(&self.zbuf);
        };
        match self.spec.selection {
            Selection::WeightedAverage => {
                for (i, &w) in out.weights.iter().enumerate() {
                    if w >= 1e-18 {
                        add(i, w);
                    }
                }
            }
            Selection::Switching { .. } => add(self.selected, 1.0),
        }
    }

    /// Excludes sensor `k`: every candidate's observers switch to the gains designed without
    /// it and restart from the estimate of the candidate's monitor observer that never read
    /// it (the bank's own were fed the fault until it was confirmed); the sensor no longer
    /// counts in the scores, and the scores restart; the parameter estimate is held until
    /// the residuals separate the models again. Allocation-free.
    fn exclude_sensor(&mut self, k: usize) {
        let Some(monitor) = self.monitor.as_ref() else {
            return;
        };
        for (i, c) in self.candidates.iter().enumerate() {
            let (high, low) = &c.without_sensor[k];
            self.observers.set_gains(i, high, low);
            // Also restarts the score.
            self.observers
                .reset_model(i, monitor.candidate(i).state_without(k), self.last_u);
        }
        self.inv_noise_var[k] = 0.0;
        self.samples = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimate::bank::{BankSpec, Engine, FaultDetection};
    use crate::estimate::fixtures::{
        moves_641, plant_at_rest, robot_with_three_accelerometers, run_641_with, state_difference,
        step_through, table11_bank,
    };
    use crate::model::Robot;
    use crate::sim::Plant;

    /// The §6.4.1 truth (`truth_kg`), its plant at rest, and the Table 11 switching bank
    /// (candidates 0.200–0.300) on `engine`, with fault detection if `detect`.
    fn switching_641(truth_kg: f64, detect: bool, engine: Engine) -> (Robot, Plant, Bank) {
        let truth = robot_with_three_accelerometers(truth_kg);
        let model = robot_with_three_accelerometers(0.25);
        let plant = plant_at_rest(&truth, true, 3);
        let mut spec = table11_bank(Selection::Switching { hysteresis: 0.05 });
        spec.engine = engine;
        spec.fault_detection = detect.then_some(FaultDetection {
            ratio: 10.0,
            time_constant_s: 0.2,
            state_variance: 1e-8,
        });
        let bank = Bank::new(&model, spec, 1000.0, 0.0).unwrap();
        (truth, plant, bank)
    }

    /// §6.4.1 setup, truth `truth_kg`, candidates 0.200–0.300; the tip accelerometer goes
    /// dead at 2.5 s (during the return move). Returns the last estimate and the tip RMS
    /// estimation error after the fault, m.
    fn run_dead_tip(truth_kg: f64, detect: bool, engine: Engine) -> (BankEstimate, f64) {
        let (truth, mut plant, mut bank) = switching_641(truth_kg, detect, engine);
        let (mut sq, mut count) = (0.0, 0);
        let est = step_through(
            &mut bank,
            &mut plant,
            &truth,
            &moves_641(&[0.2, 0.0, 0.2]),
            |k, y| {
                if k >= 2500 {
                    y[2] = 0.0;
                }
            },
            |k, est, plant| {
                if k >= 3000 {
                    sq += (est.tip_position_m - plant.tip_position()).powi(2);
                    count += 1;
                }
            },
        );
        (est, (sq / count as f64).sqrt())
    }

    #[test]
    fn a_dead_accelerometer_is_excluded_and_the_estimate_continues() {
        for engine in [Engine::Vectorised, Engine::Compact, Engine::ScalarReference] {
            let (est, rms) = run_dead_tip(0.275, true, engine);
            assert_eq!(est.excluded_sensor, Some(2), "{engine:?}");
            assert!(
                (est.parameters[0] - 0.275).abs() < 1e-12,
                "{:?}",
                est.parameters
            );
            let (blind, blind_rms) = run_dead_tip(0.275, false, engine);
            assert_eq!(blind.excluded_sensor, None);
            // Measured: 1.2 mm with exclusion, 115 mm without (the blind bank also drifts
            // to the 0.25 kg candidate).
            assert!(
                rms < 5e-3 && rms < 0.05 * blind_rms,
                "{engine:?}: tip RMS error {rms:e} m with exclusion, {blind_rms:e} m without"
            );
        }
        // No fault, fault detection on: nothing excluded, same answer as §6.4.1.
        let est = run_641_with(
            BankSpec {
                fault_detection: Some(FaultDetection {
                    ratio: 10.0,
                    time_constant_s: 0.2,
                    state_variance: 1e-8,
                }),
                ..table11_bank(Selection::Switching { hysteresis: 0.05 })
            },
            true,
        );
        assert_eq!(est.excluded_sensor, None);
        assert!((est.parameters[0] - 0.275).abs() < 1e-12);
    }

    /// Allocations in 100 steps of `bank` with `est` (must be 0).
    fn allocations_in_100_steps(bank: &mut Bank, est: &mut BankEstimate) -> u64 {
        allocation_counter::measure(|| {
            for k in 0..100 {
                bank.step(1e-4 * k as f64, &[0.01, 0.02, 0.03], est)
                    .unwrap();
            }
        })
        .count_total
    }

    #[test]
    fn bank_steps_allocate_nothing_and_refuse_bad_samples() {
        let model = robot_with_three_accelerometers(0.25);
        let mut bank = Bank::new(
            &model,
            table11_bank(Selection::WeightedAverage),
            1000.0,
            0.0,
        )
        .unwrap();
        let mut est = bank.new_estimate();
        assert!(bank.step(0.0, &[0.0, 0.0], &mut est).is_err());
        assert!(bank.step(0.0, &[0.0, f64::NAN, 0.0], &mut est).is_err());
        assert_eq!(bank.len(), 5);
        bank.step(0.0, &[0.0, 0.0, 0.0], &mut est).unwrap();
        assert_eq!(
            allocations_in_100_steps(&mut bank, &mut est),
            0,
            "allocations in 100 bank steps"
        );
        let mut spec = table11_bank(Selection::WeightedAverage);
        spec.engine = Engine::Compact;
        let mut compact = Bank::new(&model, spec, 1000.0, 0.0).unwrap();
        let mut est = compact.new_estimate();
        assert_eq!(
            allocations_in_100_steps(&mut compact, &mut est),
            0,
            "allocations in 100 compact steps"
        );
        let mut sd = Bank::new(
            &model,
            state_difference(Selection::WeightedAverage, 1e-4),
            1000.0,
            0.0,
        )
        .unwrap();
        assert_eq!(sd.engine(), Engine::ScalarReference);
        let mut est = sd.new_estimate();
        assert_eq!(
            allocations_in_100_steps(&mut sd, &mut est),
            0,
            "allocations in 100 state-difference steps"
        );
        let mut spec = table11_bank(Selection::WeightedAverage);
        spec.fault_detection = Some(FaultDetection {
            ratio: 10.0,
            time_constant_s: 0.2,
            state_variance: 1e-8,
        });
        let mut fd = Bank::new(&model, spec, 1000.0, 0.0).unwrap();
        let mut est = fd.new_estimate();
        assert_eq!(
            allocations_in_100_steps(&mut fd, &mut est),
            0,
            "allocations in 100 fault-monitored steps"
        );
        let mut spec = table11_bank(Selection::WeightedAverage);
        spec.axes[0].values = vec![];
        assert!(Bank::new(&model, spec, 1000.0, 0.0).is_err());
    }

    /// §6.4.1 with the tip accelerometer's reading lost (NaN) at every 97th sample, and
    /// every 389th both the tip's and the middle one's: the tip RMS estimation error over
    /// the run and the measurement uses seen.
    fn run_glitching(
        detect: bool,
        engine: Engine,
        glitch: bool,
    ) -> (BankEstimate, f64, [usize; 3]) {
        let (truth, mut plant, mut bank) = switching_641(0.275, detect, engine);
        let (mut sq, mut count, mut uses) = (0.0, 0, [0; 3]);
        let est = step_through(
            &mut bank,
            &mut plant,
            &truth,
            &moves_641(&[0.2, 0.0, 0.2]),
            |k, y| {
                if glitch && k % 97 == 50 {
                    y[2] = f64::NAN;
                }
                if glitch && k % 389 == 70 {
                    y[1] = f64::INFINITY;
                    y[2] = f64::NAN;
                }
            },
            |_, est, plant| {
                assert!(est.state.iter().all(|x| x.is_finite()));
                sq += (est.tip_position_m - plant.tip_position()).powi(2);
                count += 1;
                uses[match est.measurement {
                    MeasurementUse::AllSensors => 0,
                    MeasurementUse::WithoutSensor(2) => 1,
                    MeasurementUse::WithoutSensor(_) => panic!("wrong sensor left out"),
                    MeasurementUse::PredictOnly => 2,
                }] += 1;
            },
        );
        (est, (sq / count as f64).sqrt(), uses)
    }

    #[test]
    fn unusable_readings_are_stepped_without_and_the_estimate_barely_notices() {
        for engine in [Engine::Vectorised, Engine::Compact, Engine::ScalarReference] {
            let (_, clean_rms, clean_uses) = run_glitching(false, engine, false);
            assert_eq!(clean_uses[1] + clean_uses[2], 0);
            for detect in [false, true] {
                let (est, rms, uses) = run_glitching(detect, engine, true);
                let samples = uses.iter().sum::<usize>();
                let singles = (0..samples)
                    .filter(|k| k % 97 == 50 && k % 389 != 70)
                    .count();
                let doubles = (0..samples).filter(|k| k % 389 == 70).count();
                if detect {
                    assert_eq!(uses[1..], [singles, doubles], "{engine:?}");
                } else {
                    assert_eq!(uses[1..], [0, singles + doubles], "{engine:?}");
                }
                assert_eq!(est.excluded_sensor, None, "a glitch is not a fault");
                assert!(
                    (est.parameters[0] - 0.275).abs() < 1e-12,
                    "{engine:?} detect={detect}: {:?}",
                    est.parameters
                );
                // Measured over 6 500 samples: tip RMS 7.21 µm clean, 7.25 µm predicting
                // through the 84 glitches (+0.6 %), 7.23 µm with the leave-one-out
                // observers for the 67 single ones (+0.3 %).
                assert!(
                    rms < 1.05 * clean_rms,
                    "{engine:?} detect={detect}: tip RMS {rms:e} m against {clean_rms:e} m clean"
                );
            }
        }
        // The engines coast the same way (the compact one to single precision).
        let (b, _, _) = run_glitching(false, Engine::ScalarReference, true);
        for (engine, tol) in [(Engine::Vectorised, 1e-9), (Engine::Compact, 1e-4)] {
            let (a, _, _) = run_glitching(false, engine, true);
            let gap = (&a.state - &b.state).norm() / b.state.norm();
            assert!(gap < tol, "{engine:?} differs by {gap:e}");
        }
    }

    #[test]
    fn stepping_without_readings_allocates_nothing_and_checks_the_rest() {
        let model = robot_with_three_accelerometers(0.25);
        let mut spec = table11_bank(Selection::WeightedAverage);
        spec.fault_detection = Some(FaultDetection {
            ratio: 10.0,
            time_constant_s: 0.2,
            state_variance: 1e-8,
        });
        let mut bank = Bank::new(&model, spec, 1000.0, 0.0).unwrap();
        let mut est = bank.new_estimate();
        let unusable = [false, true, false];
        // An unusable reading's value is never read; a usable one must be finite.
        bank.step_without(0.0, &[0.0, f64::NAN, 0.0], &unusable, &mut est)
            .unwrap();
        assert_eq!(est.measurement, MeasurementUse::WithoutSensor(1));
        assert!(
            bank.step_without(0.0, &[f64::NAN, 0.0, 0.0], &unusable, &mut est)
                .is_err()
        );
        assert!(
            bank.step_without(0.0, &[0.0, 0.0], &unusable, &mut est)
                .is_err()
        );
        let n = allocation_counter::measure(|| {
            for k in 0..100 {
                let y = [0.01, 1e300 * k as f64, 0.03];
                bank.step_without(1e-4 * k as f64, &y, &unusable, &mut est)
                    .unwrap();
            }
        })
        .count_total;
        assert_eq!(n, 0, "allocations in 100 steps without a reading");
    }
}
