//! A simulated run (thesis §5.5.2, §5.6, §6.6): a truth plant follows a reference cycle
//! under open-loop, LQR or PID control while several estimators, each built on its own
//! (possibly wrong) model, estimate it from the same noisy measurements.
//!
//! Per sample k, in the order a real-time loop runs: the controller computes u(k) from the
//! reference r(t_k) and the control estimator's prediction ẑ(k|k−1) (the only estimate
//! available before y(k), since an accelerometer's feedthrough D ties y(k) to u(k)); the
//! sensors are read at t_k with u(k) applied; every estimator steps with the encoder's
//! reading of u(k) and the measurements; then the plant advances with u(k) held. The LQR law is the state feedback around the displacement input of
//! Figures 43/64: u = r − K(ẑ − z_ref), z_ref the modal equilibrium of r. The PID baseline
//! closes a loop on the cart (drive) position only.
//!
//! Metrics: tip-position estimation error (RMS, peak) per estimator; per move the §6.6.1
//! settle time (windowed RMS of the true tip acceleration below a tolerance), the residual
//! vibration (RMS tip acceleration over the dwell), the 5 % settle time of the tip position
//! and the log-decrement damping ratio of §5.6; the cycle time (motion plus settling of every
//! move); and whether the run stayed stable.

use std::sync::atomic::{AtomicBool, Ordering};

use nalgebra::DVector;

use super::plant::SensorNoise;
use super::truth::{Truth, TruthPlant};
use crate::control::{ControlError, Cycle, InputShaper, Lqr, OutputPenalty};
use crate::estimate::ObserverForm;
use crate::estimate::bank::{BankSpec, PosePlan};
use crate::model::{Description, Measurement, ModelError};

mod estimators;
mod metrics;

use estimators::{Filter, build_estimator};
use metrics::move_metrics;

/// How an estimator's gain is designed.
#[derive(Debug, Clone, PartialEq)]
pub enum ObserverDesign {
    /// Steady-state Kalman gain from the sensors' noise and an input disturbance.
    Kalman {
        /// Input disturbance per sample (m of belt, rad, or N·m).
        input_std: f64,
        /// Extra white state noise variance per sample.
        state_variance: f64,
    },
    /// Discrete poles: Ackermann's formula for one sensor, robust (KNV) placement for several.
    Poles {
        /// Real discrete poles inside the unit circle, one per state.
        poles: Vec<f64>,
    },
    /// Extended Kalman filter estimating the payload with the state (§5.3.2); the
    /// estimator's modelled payload is its starting guess.
    PayloadEkf {
        /// Input disturbance per sample.
        input_std: f64,
        /// Payload random walk, kg/√s.
        mass_std_per_sqrt_s: f64,
        /// Initial payload standard deviation, kg.
        initial_mass_std_kg: f64,
    },
    /// A multiple-model bank (`estimate::bank`) over the estimator's model source; a chain's
    /// scheduled over its joint angles when `poses` is given (it then moves to the truth's
    /// angles before every sample).
    Bank {
        /// The bank.
        spec: Box<BankSpec>,
        /// A chain's pose schedule.
        poses: Option<PosePlan>,
    },
    /// The Kalman gain plus a Walcott–Zak switching term (eq. 267–268).
    SlidingMode {
        /// Input disturbance of the underlying Kalman design.
        input_std: f64,
        /// Extra state noise of the underlying Kalman design.
        state_variance: f64,
        /// ρ_s; `None` scales K_s so that a residual of one noise standard deviation moves
        /// the estimate as much through K_s as through L (the switching term is then visible
        /// but not dominant).
        rho: Option<f64>,
        /// Weight q of Q = q·I in the Lyapunov equation for P.
        q_weight: f64,
        /// Boundary-layer width as a multiple of each sensor's noise standard deviation
        /// (`None`: discontinuous sgn).
        boundary_layer_sigmas: Option<f64>,
    },
}

/// One estimator of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimatorSpec {
    /// Name in reports.
    pub name: String,
    /// The robot it believes (e.g. the truth's description); its sensors must be the run's
    /// sensors.
    pub model: Description,
    /// The parameter value it believes (a payload, kg, or an imported robot's parameter):
    /// its model is `model.model_at(value)` (a bank's candidates are its own).
    pub value: f64,
    /// Gain design.
    pub design: ObserverDesign,
    /// Observer form.
    pub form: ObserverForm,
}

/// Feedback around the displacement input.
#[derive(Debug, Clone, PartialEq)]
pub enum Controller {
    /// u = r.
    OpenLoop,
    /// Output-weighted LQR on the `estimator`-th estimator's state (§5.6, §6.8).
    Lqr {
        /// Weight on the tip acceleration², (m/s²)⁻².
        tip_acceleration_weight: f64,
        /// Weight on the cart (drive) position², m⁻².
        drive_position_weight: f64,
        /// Weight on u².
        input_weight: f64,
        /// Which estimator feeds the controller (index into the run's estimators).
        estimator: usize,
    },
    /// The `estimator`-th estimator's bank computes a gain-scheduled command (its
    /// `BankSpec::scheduling` must be set).
    ScheduledLqr {
        /// Index of a bank estimator.
        estimator: usize,
    },
    /// PID on the drive position: u = r + kp·e + ki·∫e + kd·ė, e = r − x_drive.
    Pid {
        /// Proportional gain.
        kp: f64,
        /// Integral gain, 1/s.
        ki: f64,
        /// Derivative gain, s.
        kd: f64,
    },
}

/// A payload change of the truth plant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PayloadEvent {
    /// When, s.
    pub t_s: f64,
    /// New tip mass, kg.
    pub tip_mass_kg: f64,
}

/// A sensor fault of the truth plant's measurements.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorFault {
    /// Index of the sensor (in the run's sensor order).
    pub sensor: usize,
    /// From when, s.
    pub from_s: f64,
    /// What goes wrong.
    pub kind: SensorFaultKind,
}

/// How a sensor fails.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SensorFaultKind {
    /// Reads zero.
    Dead,
    /// Reads a constant.
    Stuck(f64),
    /// Reads the truth plus a constant offset.
    Bias(f64),
}

impl SensorFault {
    fn apply(&self, t_s: f64, y: &mut [f64]) {
        if t_s < self.from_s {
            return;
        }
        let v = &mut y[self.sensor];
        *v = match self.kind {
            SensorFaultKind::Dead => 0.0,
            SensorFaultKind::Stuck(c) => c,
            SensorFaultKind::Bias(b) => *v + b,
        };
    }
}

/// Everything a run needs.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSpec {
    /// The truth plant (its sensors are what is measured).
    pub truth: Truth,
    /// Sample rate, Hz.
    pub sample_rate_hz: f64,
    /// Internal plant sub-steps per sample.
    pub substeps: usize,
    /// Sensor noise and quantisation.
    pub noise: SensorNoise,
    /// Reference motion of the drive input.
    pub motion: Cycle,
    /// Optional input shaper applied to the reference.
    pub shaper: Option<InputShaper>,
    /// Feedback.
    pub controller: Controller,
    /// Estimators, compared side by side.
    pub estimators: Vec<EstimatorSpec>,
    /// Payload changes of the plant.
    pub events: Vec<PayloadEvent>,
    /// Sensor faults of the measurements.
    pub sensor_faults: Vec<SensorFault>,
    /// Settle rule: window, s.
    pub settle_window_s: f64,
    /// Settle rule: RMS tip-acceleration tolerance, m/s².
    pub settle_tolerance_m_s2: f64,
}

/// Why a run could not be set up.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RunError {
    /// A model could not be built.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A controller could not be designed.
    #[error(transparent)]
    Control(#[from] ControlError),
    /// A setting is out of range or inconsistent.
    #[error("{field}: {reason}")]
    Invalid {
        /// Setting.
        field: String,
        /// Why.
        reason: String,
    },
    /// The caller's cancellation flag was set (its client went away); no result.
    #[error("cancelled after {samples} samples")]
    Cancelled {
        /// Samples simulated before the flag was seen.
        samples: usize,
    },
}

impl EstimatorSpec {
    /// Observer models it steps per sample: a bank's candidates, or one.
    pub fn models(&self) -> usize {
        match &self.design {
            ObserverDesign::Bank { spec, poses } => {
                let candidates: usize = spec.axes.iter().map(|a| a.values.len()).product();
                candidates * poses.as_ref().map_or(1, PosePlan::grid_len)
            }
            _ => 1,
        }
    }
}

/// How often (in samples) [`run_cancellable`] looks at its flag.
const CANCEL_EVERY: usize = 100;

fn invalid(field: impl Into<String>, reason: impl Into<String>) -> RunError {
    RunError::Invalid {
        field: field.into(),
        reason: reason.into(),
    }
}

/// Tip estimation quality of one estimator.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimatorMetrics {
    /// Name.
    pub name: String,
    /// RMS of (estimated − true) tip position, m.
    pub tip_rms_error_m: f64,
    /// Largest |estimated − true| tip position, m.
    pub tip_peak_error_m: f64,
    /// Samples the estimator refused.
    pub rejected_samples: usize,
    /// Final payload estimate, kg (payload-estimating filters only).
    pub final_payload_kg: Option<f64>,
    /// Final estimate of every identified parameter (banks: one per axis), by key.
    pub final_parameters: Vec<(&'static str, f64)>,
    /// The sensor a bank excluded as faulty, if any.
    pub excluded_sensor: Option<usize>,
    /// Times a moving bank re-centred its grid.
    pub regrids: usize,
}

/// What happened in one move.
#[derive(Debug, Clone, PartialEq)]
pub struct MoveMetrics {
    /// Start of the commanded motion, s.
    pub start_s: f64,
    /// End of the commanded motion, s.
    pub end_s: f64,
    /// Target of the move.
    pub target: f64,
    /// §6.6.1 settle time after the end of motion, s (`None`: not settled before the next move).
    pub settle_time_s: Option<f64>,
    /// RMS tip acceleration over the dwell after the move, m/s²; NaN for a dwell the run did
    /// not complete (it stopped unstable).
    pub residual_vibration_rms_m_s2: f64,
    /// Time after the end of motion until the tip stays within 5 % of the move distance, s.
    pub settle_5pct_s: Option<f64>,
    /// Log-decrement damping ratio of the tip oscillation (§5.6), if there are peaks.
    pub damping_ratio: Option<f64>,
    /// Per estimator: its payload estimate at the end of the dwell (`None` if it has none).
    pub payload_at_end_kg: Vec<Option<f64>>,
}

/// The recorded signals.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Trace {
    /// Time, s.
    pub t_s: Vec<f64>,
    /// Reference.
    pub reference: Vec<f64>,
    /// Command u.
    pub command: Vec<f64>,
    /// True tip position, m.
    pub tip_true_m: Vec<f64>,
    /// True tip acceleration, m/s².
    pub tip_acceleration_m_s2: Vec<f64>,
    /// `[estimator][sample]` estimated tip position, m.
    pub tip_estimate_m: Vec<Vec<f64>>,
    /// `[estimator][sample]` payload estimate, kg (empty for estimators without one).
    pub payload_estimate_kg: Vec<Vec<f64>>,
    /// Truth payload, kg.
    pub payload_kg: Vec<f64>,
}

/// Outcome of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct RunResult {
    /// Per estimator.
    pub estimators: Vec<EstimatorMetrics>,
    /// Per move.
    pub moves: Vec<MoveMetrics>,
    /// Longest settle time over the moves, s (`None` if a move never settled).
    pub settle_time_s: Option<f64>,
    /// Σ (motion + settle time) over the moves, s (`None` if a move never settled).
    pub cycle_time_s: Option<f64>,
    /// True when every signal stayed finite and bounded.
    pub stable: bool,
    /// Largest |λ| of Ad − Bd·K on the controller's own model(s) (LQR and scheduled LQR).
    pub design_closed_loop_radius: Option<f64>,
    /// Scheduled LQR: Appendix A's slow-variation bound between neighbouring candidates.
    pub scheduling_variation: Option<f64>,
    /// The signals.
    pub trace: Trace,
}

/// Largest run length, samples.
pub const MAX_SAMPLES: usize = 50_000_000;

/// Runs the scenario.
pub fn run(spec: &RunSpec) -> Result<RunResult, RunError> {
    run_cancellable(spec, &AtomicBool::new(false))
}

/// Runs the scenario, stopping with [`RunError::Cancelled`] soon after `cancel` is set
/// (between two estimators' builds, and every 100 samples): a caller on
/// another thread (a server whose client left) stops the work without a clock or a thread
/// here. The result, when there is one, is that of [`run`].
pub fn run_cancellable(spec: &RunSpec, cancel: &AtomicBool) -> Result<RunResult, RunError> {
    let cancelled = |samples| {
        if cancel.load(Ordering::Relaxed) {
            Err(RunError::Cancelled { samples })
        } else {
            Ok(())
        }
    };
    let fs = spec.sample_rate_hz;
    if !(spec.settle_window_s.is_finite() && spec.settle_window_s > 0.0) {
        return Err(invalid("settle.window_s", "must be positive"));
    }
    if !(spec.settle_tolerance_m_s2.is_finite() && spec.settle_tolerance_m_s2 > 0.0) {
        return Err(invalid("settle.tolerance_m_s2", "must be positive"));
    }
    if spec.estimators.is_empty() {
        return Err(invalid("estimators", "at least one estimator is needed"));
    }
    for (i, e) in spec.events.iter().enumerate() {
        if !(e.t_s.is_finite() && e.t_s >= 0.0) {
            return Err(invalid(format!("events[{i}].t_s"), "must be ≥ 0"));
        }
    }
    for (i, f) in spec.sensor_faults.iter().enumerate() {
        if f.sensor >= spec.truth.sensor_ids().len() {
            return Err(invalid(
                format!("sensor_faults[{i}].sensor"),
                format!(
                    "{} is not a sensor index (the run has {})",
                    f.sensor,
                    spec.truth.sensor_ids().len()
                ),
            ));
        }
        let value = match f.kind {
            SensorFaultKind::Dead => 0.0,
            SensorFaultKind::Stuck(v) | SensorFaultKind::Bias(v) => v,
        };
        if !(f.from_s.is_finite() && f.from_s >= 0.0 && value.is_finite()) {
            return Err(invalid(
                format!("sensor_faults[{i}]"),
                "needs from_s ≥ 0 and a finite value",
            ));
        }
    }
    let mut plant = TruthPlant::new(&spec.truth, fs, spec.substeps, spec.noise)?;
    if matches!(spec.controller, Controller::Pid { .. }) && plant.drive_position().is_none() {
        return Err(invalid(
            "controller.kind",
            "PID closes a loop on the drive's position: a state-space robot names none",
        ));
    }
    let start = spec.motion.at(0.0).0;
    plant.settle_at(start)?;
    let shaper_time = spec.shaper.as_ref().map_or(0.0, InputShaper::duration_s);
    let duration = spec.motion.duration_s() + shaper_time;
    let samples = (duration * fs).ceil() as usize + 1;
    if samples > MAX_SAMPLES {
        return Err(invalid(
            "motion",
            format!("{samples} samples: at most {MAX_SAMPLES}"),
        ));
    }
    let mut estimators = Vec::with_capacity(spec.estimators.len());
    let mut models = Vec::with_capacity(spec.estimators.len());
    for (i, e) in spec.estimators.iter().enumerate() {
        cancelled(0)?;
        let (est, modal, dm) = build_estimator(e, spec, i)?;
        estimators.push(est);
        models.push((modal, dm));
    }
    if let Controller::Lqr { estimator, .. } = &spec.controller
        && matches!(
            estimators.get(*estimator).map(|e| &e.filter),
            Some(Filter::Ekf(_))
        )
    {
        return Err(invalid(
            "controller.estimator",
            "the LQR needs a linear (modal) estimator, not the payload EKF",
        ));
    }
    if let Controller::ScheduledLqr { estimator } = &spec.controller {
        let ok = matches!(estimators.get(*estimator).map(|e| &e.filter), Some(Filter::Bank(b, _, _)) if b.closed_loop_radius().is_some());
        if !ok {
            return Err(invalid(
                "controller.estimator",
                "the scheduled LQR needs a bank estimator with scheduling",
            ));
        }
    }
    // Controller design on the control estimator's own model.
    let (lqr_gain, ctrl_index, design_radius) = match &spec.controller {
        Controller::Lqr {
            tip_acceleration_weight,
            drive_position_weight,
            input_weight,
            estimator,
        } => {
            let (modal, dm) = models.get(*estimator).ok_or_else(|| {
                invalid("controller.estimator", format!("no estimator {estimator}"))
            })?;
            let modal = modal.as_ref().ok_or_else(|| {
                invalid(
                    "controller.kind",
                    "the LQR penalises a link's tip acceleration and drive position: a state-space robot's estimator has neither",
                )
            })?;
            let l = modal.link_length_m();
            let penalties = [
                OutputPenalty {
                    row: modal.output_row(Measurement::Acceleration, l),
                    weight: *tip_acceleration_weight,
                },
                OutputPenalty {
                    row: modal.output_row(Measurement::Position, 0.0),
                    weight: *drive_position_weight,
                },
            ];
            let lqr = Lqr::output_weighted(dm, &penalties, *input_weight)?;
            let radius = lqr.closed_loop_radius();
            (Some(lqr.gain.row(0).transpose()), *estimator, Some(radius))
        }
        _ => (None, 0, None),
    };
    let reference = |t: f64| match &spec.shaper {
        Some(s) => s.apply(|tt| spec.motion.at(tt).0, t),
        None => spec.motion.at(t).0,
    };
    let mut y = Vec::with_capacity(spec.truth.sensor_ids().len());
    let mut trace = Trace {
        tip_estimate_m: vec![Vec::with_capacity(samples); estimators.len()],
        payload_estimate_kg: vec![Vec::new(); estimators.len()],
        ..Trace::default()
    };
    let mut events = spec.events.clone();
    events.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    let mut next_event = 0;
    let (mut integral, mut prev_err) = (0.0, 0.0);
    let scheduled = match &spec.controller {
        Controller::ScheduledLqr { estimator } => match &estimators[*estimator].filter {
            Filter::Bank(b, _, _) => b.closed_loop_radius().zip(b.closed_loop_variation()),
            _ => None,
        },
        _ => None,
    };
    let mut stable = true;
    let mut z_pred = DVector::zeros(models[ctrl_index].1.ad.nrows());
    let span = (0..samples)
        .step_by(10)
        .map(|k| (reference(k as f64 / fs) - start).abs())
        .fold(0.0, f64::max);
    let bound = 10.0 * span + 1.0;
    for k in 0..samples {
        if k % CANCEL_EVERY == 0 {
            cancelled(k)?;
        }
        let t = k as f64 / fs;
        while next_event < events.len() && events[next_event].t_s <= t {
            plant.set_tip_mass(events[next_event].tip_mass_kg)?;
            next_event += 1;
        }
        // A chain's joints move before the sample; their angles are measured with it, so the
        // pose-scheduled banks move to them before the command and the step.
        if let Some(pose) = plant.move_joints(t)? {
            for est in &mut estimators {
                est.set_pose(pose)
                    .map_err(|e| invalid("truth.elbow", e.to_string()))?;
            }
        }
        let r = reference(t);
        let u = match (&spec.controller, &lqr_gain) {
            (Controller::Lqr { .. }, Some(kvec)) => {
                // The LQR's estimator is modal (checked at its design).
                let z_ref = models[ctrl_index]
                    .0
                    .as_ref()
                    .map_or_else(|| DVector::zeros(0), |m| m.equilibrium(r));
                // `run` refused an EKF as the LQR's estimator before the loop.
                if let Filter::Linear(o, _) = &estimators[ctrl_index].filter {
                    o.predict(&mut z_pred);
                }
                r - kvec.dot(&(&z_pred - z_ref))
            }
            (Controller::ScheduledLqr { estimator }, _) => match &mut estimators[*estimator].filter
            {
                Filter::Bank(b, est, _) => b.command(r, &est.weights).unwrap_or(r),
                _ => r,
            },
            (Controller::Pid { kp, ki, kd }, _) => {
                // PID was refused above for a truth without a drive position.
                let x = plant.drive_position().unwrap_or(r);
                let e = r - plant.measured_input(x, &spec.noise);
                integral += e / fs;
                let de = if k == 0 { 0.0 } else { (e - prev_err) * fs };
                prev_err = e;
                r + kp * e + ki * integral + kd * de
            }
            _ => r,
        };
        let u = if u.is_finite() { u } else { 0.0 };
        plant.measure(u, &mut y);
        for f in &spec.sensor_faults {
            f.apply(t, &mut y);
        }
        let u_meas = plant.measured_input(u, &spec.noise);
        let tip_true = plant.tip_position();
        for (i, est) in estimators.iter_mut().enumerate() {
            let before = est.tip();
            let ok = est.step(u_meas, &y).is_ok();
            if !ok {
                est.rejected += 1;
            }
            let tip_est = if est.is_prediction_form() {
                before
            } else {
                est.tip()
            };
            let err = tip_est - tip_true;
            est.sum2 += err * err;
            est.peak = est.peak.max(err.abs());
            trace.tip_estimate_m[i].push(tip_est);
            if let Some(m) = est.payload_kg() {
                trace.payload_estimate_kg[i].push(m);
            }
        }
        let acc = plant.tip_acceleration(u);
        if !(tip_true.is_finite() && acc.is_finite() && u.is_finite())
            || (tip_true - r).abs() > bound
        {
            stable = false;
        }
        trace.t_s.push(t);
        trace.reference.push(r);
        trace.command.push(u);
        trace.tip_true_m.push(tip_true);
        trace.tip_acceleration_m_s2.push(acc);
        trace.payload_kg.push(plant.value());
        if !stable {
            break;
        }
        plant.step(u);
    }
    let n = trace.t_s.len().max(1) as f64;
    let estimator_metrics = spec
        .estimators
        .iter()
        .zip(&estimators)
        .map(|(s, e)| EstimatorMetrics {
            name: s.name.clone(),
            tip_rms_error_m: (e.sum2 / n).sqrt(),
            tip_peak_error_m: e.peak,
            rejected_samples: e.rejected,
            final_payload_kg: e.payload_kg(),
            final_parameters: e.parameters(),
            excluded_sensor: match &e.filter {
                Filter::Bank(_, est, _) => est.excluded_sensor,
                _ => None,
            },
            regrids: e.regrids,
        })
        .collect();
    let moves = move_metrics(spec, &trace, shaper_time);
    let settled: Option<Vec<f64>> = moves.iter().map(|m| m.settle_time_s).collect();
    let settle_time_s = settled
        .as_ref()
        .map(|v| v.iter().copied().fold(0.0, f64::max));
    let cycle_time_s = settled.map(|v| {
        moves
            .iter()
            .zip(v)
            .map(|(m, s)| m.end_s - m.start_s + s)
            .sum()
    });
    Ok(RunResult {
        estimators: estimator_metrics,
        moves,
        settle_time_s,
        cycle_time_s,
        stable,
        design_closed_loop_radius: design_radius.or(scheduled.map(|s| s.0)),
        scheduling_variation: scheduled.map(|s| s.1),
        trace,
    })
}

#[cfg(test)]
mod tests;
