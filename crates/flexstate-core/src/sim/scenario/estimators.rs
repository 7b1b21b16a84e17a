//! The estimators of a simulated run: each scenario estimator's design built on its own
//! model (Kalman, pole placement, sliding mode, the payload EKF or a bank) and stepped on
//! the shared measurements.
//!
//! Not here: the run loop or its metrics.

use nalgebra::DVector;

use super::{EstimatorSpec, ObserverDesign, RunError, RunSpec, invalid};
use crate::estimate::bank::{Bank, BankError, BankEstimate, BuildWhenDue, Recentring};
use crate::estimate::{
    EkfNoise, KalmanDesign, LinearObserver, NoiseModel, ObserverError, ObserverForm, PayloadEkf,
    StateObserver, Switching, pole_placement_gain, sliding_mode_gain,
};
use crate::model::{Description, DiscreteModel, ModalModel, ModelSource};

/// The observer of one estimator.
pub(super) enum Filter {
    /// A linear (Luenberger, Kalman or sliding-mode) observer on the modal model, with the
    /// model's tip-position row.
    Linear(Box<LinearObserver>, DVector<f64>),
    /// The payload EKF.
    Ekf(Box<PayloadEkf>),
    /// A multiple-model bank, its latest estimate, and its re-centring (a moving bank).
    Bank(Box<Bank>, Box<BankEstimate>, Recentring),
}

pub(super) struct Estimator {
    pub(super) filter: Filter,
    /// Times a moving bank re-centred its grid.
    pub(super) regrids: usize,
    pub(super) rejected: usize,
    pub(super) sum2: f64,
    pub(super) peak: f64,
}

impl Estimator {
    /// Steps the estimator with one sample.
    pub(super) fn step(&mut self, u: f64, y: &[f64]) -> Result<(), ObserverError> {
        match &mut self.filter {
            Filter::Linear(o, _) => StateObserver::step(o.as_mut(), u, y),
            Filter::Ekf(e) => e.step(u, y),
            Filter::Bank(b, est, recentring) => {
                b.step(u, y, est)?;
                // The moving bank, re-centred at the same samples as the service's (built
                // here when the swap is due); a grid whose models cannot be built is not
                // taken.
                if let Ok(true) = recentring.after_step(b, est) {
                    self.regrids += 1;
                }
                Ok(())
            }
        }
    }

    /// Tip position of the estimate of the current sample (for a prediction-form observer
    /// that is the estimate held before the step: pass it as `before`).
    pub(super) fn tip(&self) -> f64 {
        match &self.filter {
            Filter::Linear(o, row) => row.dot(o.state()),
            Filter::Ekf(e) => e.tip_position_m(),
            Filter::Bank(_, est, _) => est.tip_position_m,
        }
    }

    /// Moves a pose-scheduled bank to the measured joint angles (every other estimator keeps
    /// its model).
    pub(super) fn set_pose(&mut self, pose_rad: &[f64]) -> Result<(), BankError> {
        match &mut self.filter {
            Filter::Bank(b, _, _) if b.scheduled_joints_rad().is_some() => b.set_pose(pose_rad),
            _ => Ok(()),
        }
    }

    pub(super) fn is_prediction_form(&self) -> bool {
        matches!(&self.filter, Filter::Linear(o, _) if o.form() == ObserverForm::Prediction)
    }

    pub(super) fn parameters(&self) -> Vec<(&'static str, f64)> {
        match &self.filter {
            Filter::Ekf(e) => vec![("tip_mass_kg", e.payload_kg())],
            Filter::Bank(b, est, _) => b
                .axes()
                .iter()
                .zip(&est.parameters)
                .map(|(a, v)| (a.parameter.key(), *v))
                .collect(),
            Filter::Linear(..) => Vec::new(),
        }
    }

    pub(super) fn payload_kg(&self) -> Option<f64> {
        match &self.filter {
            Filter::Ekf(e) => Some(e.payload_kg()),
            Filter::Bank(b, est, _) => b.payload_axis().map(|a| est.parameters[a]),
            Filter::Linear(..) => None,
        }
    }
}

/// The model an estimator believes.
struct Believed {
    /// Its modal model (a modal description's).
    modal: Option<ModalModel>,
    /// Sampled, with the run's outputs.
    dm: DiscreteModel,
    /// The tip's position row.
    tip: DVector<f64>,
    /// The static state under the start input.
    z0: DVector<f64>,
}

/// The model estimator `spec` believes, sampled at `fs`, at rest under `start`.
fn believed(
    spec: &EstimatorSpec,
    fs: f64,
    start: f64,
    field: &dyn Fn(&str) -> String,
) -> Result<Believed, RunError> {
    match &spec.model {
        Description::Modal(source) => {
            let modal = source.model_at(spec.value)?;
            let dm = DiscreteModel::new(&modal, fs, modal.outputs(source.sensors()))?;
            let tip = modal.tip_position().c.transpose();
            let z0 = modal.equilibrium(start);
            Ok(Believed {
                modal: Some(modal),
                dm,
                tip,
                z0,
            })
        }
        Description::StateSpace(robot) => {
            let m = robot.at(spec.value)?;
            let tip = robot.spec().tip_position.clone().ok_or_else(|| {
                invalid(
                    field("model"),
                    "a state-space robot needs its tip_position (a row over the states) to be simulated",
                )
            })?;
            let z0 = m
                .equilibrium(start)
                .ok_or_else(|| invalid(field("model"), "A is singular: no static equilibrium"))?;
            Ok(Believed {
                modal: None,
                dm: m.discretise(fs)?,
                tip: DVector::from_vec(tip),
                z0,
            })
        }
    }
}

pub(super) fn build_estimator(
    spec: &EstimatorSpec,
    run: &RunSpec,
    index: usize,
) -> Result<(Estimator, Option<ModalModel>, DiscreteModel), RunError> {
    let field = |f: &str| format!("estimators[{index}].{f}");
    let truth_ids = run.truth.sensor_ids();
    let ids = spec.model.sensor_ids();
    if ids != truth_ids {
        return Err(invalid(
            field("model"),
            "the estimator's sensors must be the run's sensors, in order",
        ));
    }
    if ids.is_empty() {
        return Err(invalid("sensors", "a run needs at least one sensor"));
    }
    let start = run.motion.at(0.0).0;
    let Believed { modal, dm, tip, z0 } = believed(spec, run.sample_rate_hz, start, &field)?;
    let riccati = |e: crate::linalg::RiccatiError| invalid(field("design"), e.to_string());
    let current = spec.form == ObserverForm::Current;
    let kalman = |input_std: f64, state_variance: f64| {
        KalmanDesign {
            noise: NoiseModel {
                input_std,
                state_variance,
            },
        }
        .gains(&dm)
        .map(|g| if current { g.current } else { g.prediction })
        .map_err(riccati)
    };
    let mut observer = match &spec.design {
        ObserverDesign::PayloadEkf {
            input_std,
            mass_std_per_sqrt_s,
            initial_mass_std_kg,
        } => {
            let noise = EkfNoise {
                input_std: *input_std,
                mass_std_per_sqrt_s: *mass_std_per_sqrt_s,
                initial_mass_std_kg: *initial_mass_std_kg,
            };
            let Description::Modal(ModelSource::Link(robot)) = &spec.model else {
                return Err(invalid(
                    field("observer"),
                    "the payload EKF differentiates a link's model in its payload: a link robot only",
                ));
            };
            let robot = robot.with_tip_mass(spec.value)?;
            let ekf = PayloadEkf::new(&robot, run.sample_rate_hz, noise, start)
                .map_err(|e| invalid(field("design"), e.to_string()))?;
            return Ok((
                Estimator {
                    filter: Filter::Ekf(Box::new(ekf)),
                    regrids: 0,
                    rejected: 0,
                    sum2: 0.0,
                    peak: 0.0,
                },
                modal,
                dm,
            ));
        }
        ObserverDesign::Bank {
            spec: bank_spec,
            poses,
        } => {
            // The same builders as the service's runs (`Bank::from_plan`, `Bank::state_space`).
            let bank = match &spec.model {
                Description::Modal(source) => Bank::from_plan(
                    source,
                    (**bank_spec).clone(),
                    poses.as_ref(),
                    run.sample_rate_hz,
                    start,
                ),
                Description::StateSpace(robot) => {
                    if poses.is_some() {
                        return Err(invalid(
                            field("bank.poses_deg"),
                            "a state-space robot has no joints: a bank is scheduled over pose on a chain robot only",
                        ));
                    }
                    Bank::state_space(robot, (**bank_spec).clone(), run.sample_rate_hz, start)
                }
            }
            .map_err(|e| invalid(field("design"), e.to_string()))?;
            let est = bank.new_estimate();
            return Ok((
                Estimator {
                    filter: Filter::Bank(
                        Box::new(bank),
                        Box::new(est),
                        Recentring::new(run.sample_rate_hz, Box::new(BuildWhenDue)),
                    ),
                    regrids: 0,
                    rejected: 0,
                    sum2: 0.0,
                    peak: 0.0,
                },
                modal,
                dm,
            ));
        }
        ObserverDesign::Kalman {
            input_std,
            state_variance,
        } => LinearObserver::new(&dm, kalman(*input_std, *state_variance)?, spec.form),
        ObserverDesign::Poles { poles } => {
            let p: Vec<_> = poles
                .iter()
                .map(|&x| nalgebra::Complex::new(x, 0.0))
                .collect();
            let (l, _) = pole_placement_gain(&dm, &p, current)
                .map_err(|e| invalid(field("design.poles"), e.to_string()))?;
            LinearObserver::new(&dm, l, spec.form)
        }
        ObserverDesign::SlidingMode {
            input_std,
            state_variance,
            rho,
            q_weight,
            boundary_layer_sigmas,
        } => {
            let l = kalman(*input_std, *state_variance)?;
            let sigmas: Vec<f64> = dm
                .outputs
                .noise_density
                .iter()
                .map(|d| d * (run.sample_rate_hz / 2.0).sqrt())
                .collect();
            let unit = sliding_mode_gain(&dm, &l, current, 1.0, *q_weight)
                .map_err(|e| invalid(field("design"), e.to_string()))?;
            let rho = match rho {
                Some(r) => *r,
                None => {
                    let sigma = DVector::from_column_slice(&sigmas);
                    (&l * &sigma).norm() / unit.column_sum().norm().max(f64::MIN_POSITIVE)
                }
            };
            if !(rho.is_finite() && rho >= 0.0) {
                return Err(invalid(field("design.rho"), "must be ≥ 0"));
            }
            let ks = unit * rho;
            let boundary_layer = boundary_layer_sigmas.map(|k| {
                sigmas
                    .iter()
                    .map(|s| (k * s).max(f64::MIN_POSITIVE))
                    .collect()
            });
            LinearObserver::new(&dm, l, spec.form).and_then(|o| {
                o.with_switching(Switching {
                    gain: ks,
                    boundary_layer,
                })
            })
        }
    }
    .map_err(|e| invalid(field("design"), e.to_string()))?;
    // Start from the static equilibrium of the start position.
    observer
        .reset(&z0, start)
        .map_err(|e| invalid(field("model"), e.to_string()))?;
    Ok((
        Estimator {
            filter: Filter::Linear(Box::new(observer), tip),
            regrids: 0,
            rejected: 0,
            sum2: 0.0,
            peak: 0.0,
        },
        modal,
        dm,
    ))
}
