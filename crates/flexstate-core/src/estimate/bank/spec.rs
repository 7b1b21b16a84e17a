//! What defines a bank (thesis §6.2–6.8): the uncertain parameters and their candidate
//! grid, the Kalman designs, how candidates are scored and combined, gain scheduling,
//! fault detection and the moving grid, with [`BankSpec::check`], the one validation of
//! everything that holds whatever the robot.
//!
//! Not here: what depends on the robot (a candidate's model, the mode count), checked when
//! the bank is built (in `candidate`).

use super::BankError;
use crate::estimate::design::NoiseModel;
use crate::estimate::fault::FaultDetection;
use crate::model::error::{Bound::Closed, Bound::Open, check_range};
use crate::model::{DriveSpec, ModalModel, ModelError, ModelSource, Robot};

/// Largest number of candidate models.
pub const MAX_MODELS: usize = 100_000;
/// Largest memory the bank's observers may take, bytes.
pub const MAX_BANK_BYTES: usize = 1 << 30;

/// Which implementation steps the observers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Engine {
    /// Structure-of-arrays kernel, eight models per SIMD instruction (AVX-512, AVX2 or SSE2
    /// chosen at run time); several threads when a pool is attached.
    #[default]
    Vectorised,
    /// One [`LinearObserver`](crate::estimate::LinearObserver) pair per model: the plain
    /// reference, slower.
    ScalarReference,
    /// The vectorised kernel's observers in each model's modal coordinates and single
    /// precision ([`crate::estimate::compact`]): about a third of the bytes per model, for
    /// banks too large for the cache. Output-residual scoring, models with a static
    /// equilibrium.
    Compact,
}

/// A parameter the bank is uncertain about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Parameter {
    /// Tip payload, kg.
    TipMassKg,
    /// Cart damping, N·s/m (gantry).
    CartDampingNsM,
    /// Belt stiffness, N/m (gantry).
    BeltStiffnessNM,
    /// Structural damping γ, s.
    StructuralDampingS,
}

impl Parameter {
    /// Stable machine name, as in scenario files.
    pub fn key(self) -> &'static str {
        match self {
            Parameter::TipMassKg => "tip_mass_kg",
            Parameter::CartDampingNsM => "cart_damping_n_s_m",
            Parameter::BeltStiffnessNM => "belt_stiffness_n_m",
            Parameter::StructuralDampingS => "structural_damping_s",
        }
    }

    /// Checks a candidate value against the range the robot's own value must lie in
    /// (`Robot::new` checks the same ranges), so that a bank no robot could take is
    /// refused before a robot is known.
    pub fn check_value(self, value: f64) -> Result<(), ModelError> {
        use crate::model::robot::{
            BELT_STIFFNESS_N_M, CART_DAMPING_N_S_M, STRUCTURAL_DAMPING_S, TIP_MASS_KG,
        };
        let (lo, hi, unit) = match self {
            Parameter::TipMassKg => TIP_MASS_KG,
            Parameter::CartDampingNsM => CART_DAMPING_N_S_M,
            Parameter::BeltStiffnessNM => BELT_STIFFNESS_N_M,
            Parameter::StructuralDampingS => STRUCTURAL_DAMPING_S,
        };
        crate::model::error::check_range("bank.candidates", value, lo, hi, unit)
    }

    /// Applies the value to a copy of the robot's description.
    pub(super) fn apply(self, robot: &Robot, value: f64) -> Result<Robot, BankError> {
        let mut s = robot.spec().clone();
        match self {
            Parameter::TipMassKg => s.tip.mass_kg = value,
            Parameter::StructuralDampingS => s.link.structural_damping_s = value,
            Parameter::BeltStiffnessNM if matches!(s.drive, DriveSpec::Gantry { .. }) => {
                return Ok(robot.with_belt_stiffness(value)?);
            }
            Parameter::CartDampingNsM | Parameter::BeltStiffnessNM => match &mut s.drive {
                DriveSpec::Gantry {
                    cart_damping_n_s_m, ..
                } => {
                    *cart_damping_n_s_m = value;
                }
                DriveSpec::Rotary { .. } => {
                    return Err(BankError::Unsupported {
                        key: "bank.axes",
                        reason: "cart damping and belt stiffness exist only on a gantry",
                    });
                }
            },
        }
        Ok(Robot::new(s)?)
    }
}

/// One uncertain parameter and its candidate values.
#[derive(Debug, Clone, PartialEq)]
pub struct Axis {
    /// Which parameter.
    pub parameter: Parameter,
    /// Candidate values (ascending).
    pub values: Vec<f64>,
}

/// How states and parameters are combined.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Selection {
    /// The best model's state and parameters (MMSAE); switch only when another model's score
    /// is below `(1 − hysteresis)` of the current one.
    Switching {
        /// Relative hysteresis, 0 ≤ h < 1.
        hysteresis: f64,
    },
    /// Weighted averages (MMWAAE).
    WeightedAverage,
}

/// How each candidate is scored.
#[derive(Debug, Clone, PartialEq)]
pub enum Scoring {
    /// High/low-gain output residual energy, low-passed (§6.5.2.1, §6.6.1).
    OutputResidual,
    /// Bayesian residual likelihood of the classic MMAE (Magill 1965; Athans & Chang): the
    /// log-probability of each model accumulates −½(rᵀS⁻¹r + ln det S) from its high-gain
    /// Kalman residual r with innovation covariance S, renormalised every sample and floored
    /// at `log_floor` below the best so a model can recover after the plant changes.
    Bayesian {
        /// ln of the smallest probability ratio kept (e.g. ln 1e-6 = −13.8).
        log_floor: f64,
    },
    /// State-estimate difference (§6.2, eq. 286–292): two single-sensor observers per model;
    /// their estimate difference δ_z = Λγ maps to the effective modal error γ by the least
    /// squares of eq. 291, precomputed; the score is γᵀWγ low-passed and the weight
    /// w = exp(−ρ·γᵀWγ)^p (eq. 292, ρ = `weight_sharpness`). The state comes from the
    /// all-sensor high-gain observer. Runs on the scalar engine.
    StateDifference(StateDifference),
}

/// Settings of the state-estimate-difference sub-estimator.
#[derive(Debug, Clone, PartialEq)]
pub struct StateDifference {
    /// The two sensors (indices into the robot's sensors) of the single-sensor observers.
    pub sensors: [usize; 2],
    /// Diagonal of W, one weight per mode (empty: all 1).
    pub mode_weights: Vec<f64>,
    /// p of eq. 292 (> 0).
    pub exponent: f64,
}

/// Everything that defines a bank.
#[derive(Debug, Clone, PartialEq)]
pub struct BankSpec {
    /// 1 to 3 axes; the candidates are their grid.
    pub axes: Vec<Axis>,
    /// High-gain (state) Kalman design.
    pub high_gain: NoiseModel,
    /// Measurement-noise inflation of the low-gain (scoring) filter (≥ 1).
    pub low_gain_noise_factor: f64,
    /// Low-pass time constant of the scores, s (thesis: 1 s).
    pub weight_time_constant_s: f64,
    /// ρ of the weights: for output residuals the local posterior's (its standard deviation
    /// is 1/√ρ grid steps; [`INTERPOLATING_SHARPNESS`](super::INTERPOLATING_SHARPNESS)
    /// interpolates between candidates), for state differences eq. 292's.
    pub weight_sharpness: f64,
    /// Selection rule.
    pub selection: Selection,
    /// Below this J_max/J_min − 1 the residuals are noise: parameters are held.
    pub excitation_threshold: f64,
    /// Gain-scheduled LQR, if the bank also computes the command.
    pub scheduling: Option<Scheduling>,
    /// How candidates are scored.
    pub scoring: Scoring,
    /// Which implementation steps the observers.
    pub engine: Engine,
    /// Sensor-fault detection over leave-one-out sensor subsets (§6.9), if wanted: a
    /// sensor found faulty is excluded and every candidate's observers switch to gains
    /// designed without it (output-residual scoring only).
    pub fault_detection: Option<FaultDetection>,
    /// Moving bank (Lashlee & Maybeck; §2.4.3), if wanted: when the best candidate has sat
    /// on the edge of the grid for this long with the plant excited, the estimate says so
    /// (`BankEstimate::regrid_suggested`) and [`Bank::recentred`](super::Bank::recentred) builds the bank again
    /// with that axis's grid centred on it, same spacing.
    pub moving_dwell_s: Option<f64>,
}

impl BankSpec {
    /// Candidate `flat`'s parameter values (the flat grid index, first axis fastest), its
    /// index along each axis, and the robot carrying those values.
    pub fn grid_point(
        &self,
        robot: &Robot,
        flat: usize,
    ) -> Result<(Vec<f64>, Vec<usize>, Robot), BankError> {
        let mut rem = flat;
        let mut values = Vec::with_capacity(self.axes.len());
        let mut index = Vec::with_capacity(self.axes.len());
        let mut robot = robot.clone();
        for a in &self.axes {
            let k = rem % a.values.len();
            rem /= a.values.len();
            robot = a.parameter.apply(&robot, a.values[k])?;
            values.push(a.values[k]);
            index.push(k);
        }
        Ok((values, index, robot))
    }

    /// Candidate `flat`'s parameter values, its index along each axis and its modal model.
    /// An imported robot's bank has one axis, named as the robot's parameter, whose values
    /// lie within its listed sets.
    pub fn candidate_model(
        &self,
        source: &ModelSource,
        flat: usize,
    ) -> Result<(Vec<f64>, Vec<usize>, ModalModel), BankError> {
        match source {
            ModelSource::Link(robot) => {
                let (values, index, robot) = self.grid_point(robot, flat)?;
                let modal = ModalModel::new(&robot).map_err(|source| BankError::Candidate {
                    values: values.clone(),
                    source,
                })?;
                Ok((values, index, modal))
            }
            ModelSource::Chain(robot) => {
                let (value, k) = self.single_axis_point(source, flat)?;
                let modal = robot
                    .model_at(value)
                    .map_err(|source| BankError::Candidate {
                        values: vec![value],
                        source,
                    })?;
                Ok((vec![value], vec![k], modal))
            }
            ModelSource::Imported(robot) => {
                let (value, k) = self.single_axis_point(source, flat)?;
                Ok((vec![value], vec![k], robot.model_at(value)?))
            }
        }
    }

    /// An imported or chain robot's bank has one axis, the parameter its models are given
    /// over (`ModelSource::parameter`): candidate `flat`'s value there and its index.
    fn single_axis_point(
        &self,
        source: &ModelSource,
        flat: usize,
    ) -> Result<(f64, usize), BankError> {
        let [axis] = self.axes.as_slice() else {
            return Err(BankError::Unsupported {
                key: "bank.axes",
                reason: "an imported or chain robot's bank has one axis, its parameter",
            });
        };
        if axis.parameter.key() != source.parameter() {
            return Err(BankError::Unsupported {
                key: "bank.axes.parameter",
                reason: "an imported or chain robot's bank axis is the parameter its models are given over",
            });
        }
        let k = flat % axis.values.len();
        Ok((axis.values[k], k))
    }

    /// Everything about the spec that holds whatever the robot: the grid (1 to 3 axes of
    /// finite candidates, each within its parameter's range, at most `MAX_MODELS` in all),
    /// the filter, score and selection settings, scheduling weights, moving and fault
    /// settings, for a robot with `sensors` sensors (`usize::MAX` before one is known).
    /// `Bank::new` runs it first; the service runs it when a bank is configured, so a stored
    /// bank fails a run only on what depends on the robot.
    pub fn check(&self, sensors: usize) -> Result<(), BankError> {
        let axes = self.axes.len();
        if !(1..=3).contains(&axes) {
            return Err(BankError::Count {
                key: "bank.axes",
                value: axes,
                min: 1,
                max: 3,
            });
        }
        let mut total: usize = 1;
        for a in &self.axes {
            if a.values.is_empty() {
                return Err(BankError::Count {
                    key: "bank.axes.values",
                    value: 0,
                    min: 1,
                    max: MAX_MODELS,
                });
            }
            for v in &a.values {
                a.parameter.check_value(*v)?;
            }
            total = total.saturating_mul(a.values.len());
        }
        if total > MAX_MODELS {
            return Err(BankError::Count {
                key: "bank.axes",
                value: total,
                min: 1,
                max: MAX_MODELS,
            });
        }
        // Magnitudes far past any real setting would overflow the Riccati and LQR designs
        // of every candidate (a noise of 1e308): the ranges keep them well inside f64.
        let hg = &self.high_gain;
        check_range(
            "bank.input_std",
            hg.input_std,
            Closed(0.0),
            Closed(1.0),
            "m",
        )?;
        let v = hg.state_variance;
        check_range("bank.state_variance", v, Closed(0.0), Closed(1.0), "")?;
        let f = self.low_gain_noise_factor;
        check_range(
            "bank.low_gain_noise_factor",
            f,
            Closed(1.0),
            Closed(1e6),
            "",
        )?;
        let tc = self.weight_time_constant_s;
        check_range(
            "bank.weight_time_constant_s",
            tc,
            Open(0.0),
            Closed(3600.0),
            "s",
        )?;
        let rho = self.weight_sharpness;
        check_range("bank.weight_sharpness", rho, Open(0.0), Closed(1e9), "")?;
        let e = self.excitation_threshold;
        check_range("bank.excitation_threshold", e, Closed(0.0), Closed(1e9), "")?;
        if let Selection::Switching { hysteresis } = self.selection {
            check_range("bank.hysteresis", hysteresis, Closed(0.0), Open(1.0), "")?;
        }
        if let Some(sch) = self.scheduling {
            sch.check()?;
        }
        if let Scoring::StateDifference(sd) = &self.scoring {
            sd.check(sensors)?;
        }
        if self.engine == Engine::Compact && !matches!(self.scoring, Scoring::OutputResidual) {
            return Err(BankError::Unsupported {
                key: "bank.engine",
                reason: "the compact engine scores by output residual only: use the \
                         vectorised engine for bayesian or state_difference scoring",
            });
        }
        if let Some(d) = self.moving_dwell_s {
            check_range("bank.moving_dwell_s", d, Open(0.0), Closed(3600.0), "s")?;
        }
        if let Some(fd) = self.fault_detection {
            fd.check(sensors)?;
            if self.scoring != Scoring::OutputResidual {
                return Err(BankError::Unsupported {
                    key: "bank.fault_detection",
                    reason: "fault detection works with output_residual scoring only",
                });
            }
        }
        Ok(())
    }
}

impl StateDifference {
    /// Two different sensors of the robot's `sensors`, p in (0, 10], weights in [0, 1e9]
    /// (their count against the modes is checked with the model).
    fn check(&self, sensors: usize) -> Result<(), BankError> {
        let [a, b] = self.sensors;
        if a >= sensors || b >= sensors || a == b {
            return Err(BankError::DifferenceSensors { a, b, sensors });
        }
        let p = self.exponent;
        check_range(
            "bank.state_difference.exponent",
            p,
            Open(0.0),
            Closed(10.0),
            "",
        )?;
        for w in &self.mode_weights {
            let key = "bank.state_difference.mode_weights";
            check_range(key, *w, Closed(0.0), Closed(1e9), "")?;
        }
        Ok(())
    }
}

impl Scheduling {
    /// ε in [0, 0.5), the weights within what the LQR design keeps finite.
    fn check(&self) -> Result<(), ModelError> {
        let key = "bank.scheduling.margin";
        check_range(key, self.margin, Closed(0.0), Open(0.5), "")?;
        let w = self.tip_acceleration_weight;
        let key = "bank.scheduling.tip_acceleration_weight";
        check_range(key, w, Closed(0.0), Closed(1e9), "(m/s²)⁻²")?;
        let w = self.drive_position_weight;
        let key = "bank.scheduling.drive_position_weight";
        check_range(key, w, Closed(0.0), Closed(1e12), "m⁻²")?;
        let w = self.input_weight;
        let key = "bank.scheduling.input_weight";
        check_range(key, w, Closed(1e-9), Closed(1e12), "m⁻²")
    }
}

/// Output-weighted LQR weights for gain scheduling (§6.7–6.8): one design per candidate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scheduling {
    /// Weight on tip acceleration².
    pub tip_acceleration_weight: f64,
    /// Weight on drive (cart) position².
    pub drive_position_weight: f64,
    /// Weight on u².
    pub input_weight: f64,
    /// Required stability margin ε: every local closed loop has |λ| ≤ 1 − 2ε (eq. 306).
    pub margin: f64,
}
