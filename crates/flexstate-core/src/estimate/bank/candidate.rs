//! Building one candidate of the bank, independently of the others (so a pool can build
//! them in parallel): its robot and modal model at a grid point, the high/low-gain Kalman
//! pair (§6.5.2.1), the innovation statistics of the Bayesian score, the scheduled LQR
//! (`scheduling`), the gains without each sensor (§6.9) and the state-difference design
//! (§6.2, eq. 286–291).
//!
//! Not here: packing the built candidate into an engine ([`super::engines`]) or anything
//! that compares candidates.

use nalgebra::{DMatrix, DVector};

use super::BankError;
use super::spec::{BankSpec, Engine, Scoring, StateDifference};
use crate::estimate::design::{KalmanDesign, KalmanGains, NoiseModel};
use crate::estimate::fault::{FaultDetection, SubsetObservers, widen_gain};
use crate::linalg::{BlockDiagonal, block_diagonalize};
use crate::model::{DiscreteModel, ModalModel, ModelSource, SensorSpec};

/// A high- and a low-gain observer gain.
pub(super) type GainPair = (DMatrix<f64>, DMatrix<f64>);

/// What every candidate is built from.
pub(super) struct Recipe<'a> {
    pub source: &'a ModelSource,
    pub spec: &'a BankSpec,
    pub sample_rate_hz: f64,
    /// The input the observers start at rest at.
    pub u0: f64,
}

/// One candidate as built, before it is packed.
pub(super) struct Built {
    pub values: Vec<f64>,
    pub index: Vec<usize>,
    pub z0: DVector<f64>,
    pub tip_row: DVector<f64>,
    pub tip_velocity_row: DVector<f64>,
    pub dm: DiscreteModel,
    pub l_high: DMatrix<f64>,
    pub l_low: DMatrix<f64>,
    pub s_inv: DMatrix<f64>,
    pub log_det_s: f64,
    pub lqr: Option<super::scheduling::BuiltLqr>,
    /// Single-sensor models and gains, and (ΛᵀΛ)⁻¹Λᵀ (state-difference scoring).
    pub diff: Option<BuiltDiff>,
    /// Fault detection: the monitor's subset observers and the gains without each sensor.
    pub fault: Option<(SubsetObservers, Vec<GainPair>)>,
    /// The compact engine's modal form of Ad and the state at rest under a unit input.
    pub compact: Option<CompactForm>,
}

/// What the compact engine needs of a model besides its matrices.
pub(super) struct CompactForm {
    pub form: BlockDiagonal,
    /// e = (I − Ad)⁻¹Bd.
    pub equilibrium: DVector<f64>,
}

/// |det(I − B_k)| = |1 − λ|² of a 2×2 block below this is a pole at 1 (a rigid-body mode).
const RIGID_POLE: f64 = 1e-12;

/// Ad's block-diagonal form and e (the compact engine's), or why the model has none.
pub(super) fn compact_form(dm: &DiscreteModel, values: &[f64]) -> Result<CompactForm, BankError> {
    let refuse = |reason: String| BankError::Compact {
        values: values.to_vec(),
        reason,
    };
    let form = block_diagonalize(&dm.ad).map_err(|e| refuse(e.to_string()))?;
    if let Some(b) = form
        .blocks
        .iter()
        .find(|b| ((1.0 - b[0]) * (1.0 - b[3]) - b[1] * b[2]).abs() < RIGID_POLE)
    {
        return Err(refuse(format!(
            "Ad has a pole at 1 (block {b:?}): a rigid-body mode has no static equilibrium"
        )));
    }
    let n = dm.ad.nrows();
    let equilibrium = (DMatrix::identity(n, n) - &dm.ad)
        .lu()
        .solve(&dm.bd.column(0).into_owned())
        .filter(|e| e.iter().all(|v| v.is_finite()))
        .ok_or_else(|| refuse("I − Ad is singular".into()))?;
    Ok(CompactForm { form, equilibrium })
}

pub(super) struct BuiltDiff {
    pub models: [DiscreteModel; 2],
    pub gains: [DMatrix<f64>; 2],
    pub lambda_pinv: DMatrix<f64>,
}

impl Recipe<'_> {
    /// Builds candidate `flat` (the flat grid index, first axis fastest).
    pub fn build(&self, flat: usize) -> Result<Built, BankError> {
        let spec = self.spec;
        let (values, index, modal) = spec.candidate_model(self.source, flat)?;
        let sensors = self.source.sensors();
        let dm = DiscreteModel::new(&modal, self.sample_rate_hz, modal.outputs(sensors)).map_err(
            |source| BankError::Candidate {
                values: values.clone(),
                source,
            },
        )?;
        let filters = filters(spec, &dm, &values)?;
        let lqr = match spec.scheduling {
            Some(sch) => Some(super::scheduling::scheduled_lqr(
                &sch, &modal, &dm, &values,
            )?),
            None => None,
        };
        let diff = match &spec.scoring {
            Scoring::StateDifference(sd) => Some(state_difference_design(
                &modal,
                &dm,
                sensors,
                sd,
                &spec.high_gain,
                &values,
            )?),
            _ => None,
        };
        let fault = match spec.fault_detection {
            Some(fd) => Some(self.fault_subset_gains(&fd, &modal, &dm, sensors, &values)?),
            None => None,
        };
        let compact = match spec.engine {
            Engine::Compact => Some(compact_form(&dm, &values)?),
            _ => None,
        };
        Ok(Built {
            compact,
            fault,
            diff,
            z0: modal.equilibrium(self.u0),
            tip_row: modal.tip_position().c.transpose(),
            tip_velocity_row: modal.tip_velocity().c.transpose(),
            dm,
            l_high: filters.l_high,
            l_low: filters.l_low,
            s_inv: filters.s_inv,
            log_det_s: filters.log_det_s,
            lqr,
            values,
            index,
        })
    }

    /// The fault monitor's subset observers for this candidate and, per sensor k, the high-
    /// and low-gain L designed without it, widened with a zero column k (§6.9).
    fn fault_subset_gains(
        &self,
        fd: &FaultDetection,
        modal: &ModalModel,
        dm: &DiscreteModel,
        sensors: &[SensorSpec],
        values: &[f64],
    ) -> Result<(SubsetObservers, Vec<GainPair>), BankError> {
        let spec = self.spec;
        let monitor_noise = NoiseModel {
            input_std: spec.high_gain.input_std,
            state_variance: fd.state_variance,
        };
        let subsets = SubsetObservers::new(modal, dm, sensors, &monitor_noise, self.u0).map_err(
            |source| BankError::Candidate {
                values: values.to_vec(),
                source,
            },
        )?;
        let p = sensors.len();
        let mut without = Vec::with_capacity(p);
        for k in 0..p {
            let used: Vec<usize> = (0..p).filter(|s| *s != k).collect();
            let specs: Vec<_> = used.iter().map(|&s| sensors[s].clone()).collect();
            let reduced = dm.with_outputs(modal.outputs(&specs));
            let inflated = reduced.with_noise_scaled(spec.low_gain_noise_factor.sqrt());
            let design = |m: &DiscreteModel| {
                KalmanDesign {
                    noise: spec.high_gain.clone(),
                }
                .gains(m)
                .map(|g| widen_gain(&g.current, &used, p))
                .map_err(|source| BankError::Riccati {
                    key: "bank.fault_detection",
                    values: values.to_vec(),
                    source,
                })
            };
            without.push((design(&reduced)?, design(&inflated)?));
        }
        Ok((subsets, without))
    }
}

/// A candidate's two current-form gains and its innovation statistics.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Filters {
    pub l_high: DMatrix<f64>,
    pub l_low: DMatrix<f64>,
    pub s_inv: DMatrix<f64>,
    pub log_det_s: f64,
}

/// The high- and low-gain Kalman filters of `dm` and the high-gain filter's innovation
/// statistics, all finite.
pub(super) fn filters(
    spec: &BankSpec,
    dm: &DiscreteModel,
    values: &[f64],
) -> Result<Filters, BankError> {
    let (high, low) = kalman_pair(spec, dm, values)?;
    let (s_inv, log_det_s) = innovation_statistics(&high, dm, values)?;
    if ![&high.current, &low.current, &s_inv]
        .iter()
        .all(|m| m.iter().all(|x| x.is_finite()))
    {
        return Err(BankError::Degenerate {
            values: values.to_vec(),
            what: "non-finite observer gains",
        });
    }
    Ok(Filters {
        l_high: high.current,
        l_low: low.current,
        s_inv,
        log_det_s,
    })
}

/// The high-gain (state) Kalman design and the low-gain (scoring) one: the same design
/// with the measurement noise inflated by `low_gain_noise_factor` (§6.5.2.1).
fn kalman_pair(
    spec: &BankSpec,
    dm: &DiscreteModel,
    values: &[f64],
) -> Result<(KalmanGains, KalmanGains), BankError> {
    let design = KalmanDesign {
        noise: spec.high_gain.clone(),
    };
    let riccati = |source| BankError::Riccati {
        key: "bank.high_gain",
        values: values.to_vec(),
        source,
    };
    let high = design.gains(dm).map_err(riccati)?;
    let low = design
        .gains(&dm.with_noise_scaled(spec.low_gain_noise_factor.sqrt()))
        .map_err(riccati)?;
    Ok((high, low))
}

/// S⁻¹ and ln det S of the high-gain filter's innovations, S = C·P·Cᵀ + R (the Bayesian
/// likelihood's covariance).
fn innovation_statistics(
    high: &KalmanGains,
    dm: &DiscreteModel,
    values: &[f64],
) -> Result<(DMatrix<f64>, f64), BankError> {
    let c = &dm.outputs.c;
    let s = c * &high.riccati.x * c.transpose() + &high.r;
    let chol = s.cholesky().ok_or_else(|| BankError::Degenerate {
        values: values.to_vec(),
        what: "the innovation covariance is not positive definite",
    })?;
    let log_det_s = 2.0 * chol.l().diagonal().iter().map(|d| d.ln()).sum::<f64>();
    Ok((chol.inverse(), log_det_s))
}

/// The single-sensor observers of the state-difference sub-estimator and Λ's least-squares
/// inverse (eq. 286–291), for one candidate model.
///
/// Math note: the thesis derives Λ in continuous time from the observers' quasi-static
/// errors (eq. 277–286). Redone for an observer of this model's accelerometers: with model
/// error the plant's modal acceleration is off by g = [−Δω², −ΔĈ]z + ΔQ̂u (eq. 284) and
/// an accelerometer at x sees Δy = βΦ(x)·g (eq. 285). The error e = [Ω⁻²g; 0] then gives
/// the residual C·e + Δy = −βΦΩ²Ω⁻²g + βΦg = 0, so it is the equilibrium of every such
/// observer, whatever its sensor or gain: e* = Λg with Λ = [Ω⁻²; 0], in discrete time as
/// well. The two single-sensor estimates therefore differ only in transients, and the
/// least squares of eq. 291 with this common Λ is γ = (ΛᵀΛ)⁻¹Λᵀδ_z = Ω²·δ_η: the modal
/// acceleration by which the estimates disagree. (The difference M_b − M_a of the two
/// observers' maps, eq. 280, vanishes identically here, so it cannot be inverted.)
fn state_difference_design(
    modal: &ModalModel,
    dm: &DiscreteModel,
    sensors: &[SensorSpec],
    sd: &StateDifference,
    noise: &NoiseModel,
    values: &[f64],
) -> Result<BuiltDiff, BankError> {
    let modes = modal.modes();
    if !(sd.mode_weights.is_empty() || sd.mode_weights.len() == modes) {
        return Err(BankError::ModeWeights {
            given: sd.mode_weights.len(),
            modes,
        });
    }
    if modal.omega_sq().iter().any(|w2| *w2 <= 0.0) {
        return Err(BankError::Unsupported {
            key: "bank.scoring",
            reason: "the state-difference sub-estimator needs a model without rigid-body modes (Ω² > 0)",
        });
    }
    let single = |k: usize| -> Result<(DiscreteModel, DMatrix<f64>), BankError> {
        let model = dm.with_outputs(modal.outputs(std::slice::from_ref(&sensors[k])));
        let gain = KalmanDesign {
            noise: noise.clone(),
        }
        .gains(&model)
        .map_err(|source| BankError::Riccati {
            key: "bank.high_gain",
            values: values.to_vec(),
            source,
        })?
        .current;
        Ok((model, gain))
    };
    let [a, b] = sd.sensors;
    let (model_a, gain_a) = single(a)?;
    let (model_b, gain_b) = single(b)?;
    // Λ = [Ω⁻²; 0] (2n × n); (ΛᵀΛ)⁻¹Λᵀ = [Ω², 0] (eq. 291).
    let mut lambda_pinv = DMatrix::zeros(modes, 2 * modes);
    for (i, w2) in modal.omega_sq().iter().enumerate() {
        lambda_pinv[(i, i)] = *w2;
    }
    Ok(BuiltDiff {
        models: [model_a, model_b],
        gains: [gain_a, gain_b],
        lambda_pinv,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimate::bank::{Bank, Selection};
    use crate::estimate::fixtures::{
        robot_with_three_accelerometers, run_641_with, state_difference, table11_bank,
    };

    #[test]
    fn accelerometer_observers_share_the_quasi_static_error_of_the_math_note() {
        // The claim behind Λ = [Ω⁻²; 0]: for a constant modal acceleration error g, the
        // equilibrium error of a current-form observer on any accelerometer is [Ω⁻²g; 0]:
        // e* = (I − (I − LC)A_d)⁻¹[(I − LC)Γ − L·βΦ]g with Γ the hold of [0; I].
        let robot = robot_with_three_accelerometers(0.25);
        let modal = ModalModel::new(&robot).unwrap();
        let dm = DiscreteModel::new(&modal, 1000.0, modal.outputs(robot.sensors())).unwrap();
        let (n, m) = (modal.state_dim(), modal.modes());
        let mut lift = DMatrix::zeros(n, m);
        lift.view_mut((m, 0), (m, m)).fill_with_identity();
        let (_, hold) = crate::linalg::zoh(modal.a(), &lift, 1e-3);
        let mut expected = DMatrix::zeros(n, m);
        for i in 0..m {
            expected[(i, i)] = 1.0 / modal.omega_sq()[i];
        }
        let id = DMatrix::<f64>::identity(n, n);
        for sensor in robot.sensors() {
            let single = dm.with_outputs(modal.outputs(std::slice::from_ref(sensor)));
            let l = KalmanDesign {
                noise: NoiseModel {
                    input_std: 1e-4,
                    state_variance: 1e-12,
                },
            }
            .gains(&single)
            .unwrap()
            .current;
            let i_lc = &id - &l * &single.outputs.c;
            let rhs = &i_lc * &hold - &l * modal.displacement_row(sensor.location_m);
            let e = (&id - &i_lc * &dm.ad).lu().solve(&rhs).unwrap();
            let gap = (&e - &expected).norm() / expected.norm();
            assert!(gap < 1e-8, "sensor {}: relative gap {gap:e}", sensor.id);
        }
    }

    #[test]
    fn state_difference_bank_selects_0_275_kg_for_a_true_0_281_kg() {
        // Single-sensor observers on the cart and tip accelerometers (§6.2–6.4).
        for noise in [false, true] {
            let est = run_641_with(
                state_difference(Selection::Switching { hysteresis: 0.05 }, 1e-4),
                noise,
            );
            assert!(
                (est.parameters[0] - 0.275).abs() < 1e-12,
                "noise {noise}: {:?}",
                est.parameters
            );
        }
    }

    #[test]
    fn state_difference_weighted_average_lands_between_the_two_best_candidates() {
        // MMWAAE (§6.5) on eq. 292's weights, ρ = 1e-4 (m/s²)⁻² so the runner-up keeps a
        // weight of order 0.1–0.5 while the plant moves: the estimate lies between 0.275 and
        // 0.300 kg and nearer the true 0.281 kg than either.
        for noise in [false, true] {
            let est = run_641_with(state_difference(Selection::WeightedAverage, 1e-4), noise);
            let m = est.parameters[0];
            assert!(m > 0.275 && m < 0.300, "noise {noise}: {m}");
            assert!((m - 0.281).abs() < 0.006, "noise {noise}: {m}");
            assert!(
                est.spread[0] > 0.0 && est.spread[0] < 0.025,
                "{:?}",
                est.spread
            );
        }
    }

    #[test]
    fn state_difference_settings_are_validated() {
        let model = robot_with_three_accelerometers(0.25);
        for (sensors, weights, exponent) in [
            ([0, 0], vec![], 1.0),
            ([0, 3], vec![], 1.0),
            ([0, 2], vec![1.0, 1.0], 1.0),
            ([0, 2], vec![1.0, f64::NAN, 1.0], 1.0),
            ([0, 2], vec![], 0.0),
        ] {
            let mut spec = table11_bank(Selection::WeightedAverage);
            spec.scoring = Scoring::StateDifference(StateDifference {
                sensors,
                mode_weights: weights.clone(),
                exponent,
            });
            let err = Bank::new(&model, spec, 1000.0, 0.0)
                .unwrap_err()
                .to_string();
            assert!(
                err.contains("state_difference"),
                "{sensors:?} {weights:?}: {err}"
            );
        }
    }

    #[test]
    fn an_exported_and_imported_flashman_bank_selects_and_estimates_the_same() {
        // §6.4.1 (true 0.281 kg, Table 11 candidates, three accelerometers) on the link's
        // own bank and on a bank over the same robot exported at the candidates and read
        // back: the same selection at every sample, payloads and states within 1e-9.
        use crate::estimate::fixtures::{moves_641, plant_at_rest, step_through};
        use crate::model::ModelSource;
        use crate::model::imported::{ModalRobot, export_link, link_stations};
        let truth = robot_with_three_accelerometers(0.281);
        let model = robot_with_three_accelerometers(0.25);
        for selection in [
            Selection::Switching { hysteresis: 0.05 },
            Selection::WeightedAverage,
        ] {
            let spec = table11_bank(selection);
            let payloads = spec.axes[0].values.clone();
            let imported =
                ModalRobot::new(export_link(&model, &payloads, &link_stations(&model, 4)).unwrap())
                    .unwrap();
            let sources = [
                ModelSource::Link(model.clone()),
                ModelSource::Imported(imported),
            ];
            let mut runs: Vec<Vec<(usize, f64, Vec<f64>)>> = Vec::new();
            for source in &sources {
                let mut bank = Bank::from_source(source, spec.clone(), 1000.0, 0.0).unwrap();
                let mut plant = plant_at_rest(&truth, true, 2);
                let mut run = Vec::new();
                step_through(
                    &mut bank,
                    &mut plant,
                    &truth,
                    &moves_641(&[0.2, 0.0]),
                    |_, _| {},
                    |_, e, _| {
                        run.push((
                            e.selected,
                            e.parameters[0],
                            e.state.iter().copied().collect(),
                        ))
                    },
                );
                runs.push(run);
            }
            assert!(runs[0].len() > 4000 && runs[0].len() == runs[1].len());
            let mut worst = (0.0f64, 0.0f64);
            for (a, b) in runs[0].iter().zip(&runs[1]) {
                assert_eq!(a.0, b.0, "{selection:?}");
                worst.0 = worst.0.max((a.1 - b.1).abs());
                worst.1 = worst
                    .1
                    .max(crate::estimate::fixtures::relative_gap(&a.2, &b.2));
            }
            assert!(worst.0 < 1e-9 && worst.1 < 1e-9, "{selection:?}: {worst:?}");
        }
    }

    #[test]
    fn an_imported_bank_names_its_one_axis_and_does_not_move() {
        use crate::estimate::bank::{Axis, Parameter};
        use crate::model::ModelSource;
        use crate::model::imported::{ModalRobot, export_link, link_stations};
        let model = robot_with_three_accelerometers(0.25);
        let source = ModelSource::Imported(
            ModalRobot::new(export_link(&model, &[0.2, 0.3], &link_stations(&model, 2)).unwrap())
                .unwrap(),
        );
        let mut spec = table11_bank(Selection::WeightedAverage);
        spec.axes = vec![Axis {
            parameter: Parameter::BeltStiffnessNM,
            values: vec![2e5],
        }];
        let e = Bank::from_source(&source, spec.clone(), 1000.0, 0.0).unwrap_err();
        assert!(e.to_string().contains("bank.axes.parameter"), "{e}");
        spec = table11_bank(Selection::WeightedAverage);
        spec.axes[0].values.push(0.35);
        let e = Bank::from_source(&source, spec.clone(), 1000.0, 0.0).unwrap_err();
        assert!(e.to_string().contains("tip_mass_kg"), "{e}");
        spec = table11_bank(Selection::WeightedAverage);
        spec.moving_dwell_s = Some(1.0);
        let e = Bank::from_source(&source, spec, 1000.0, 0.0).unwrap_err();
        assert!(e.to_string().contains("bank.moving"), "{e}");
    }
}
