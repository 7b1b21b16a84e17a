//! The estimator-bank configuration (REST `/api/v1/banks`, and a scenario's bank estimator's
//! `bank` table): the parameter grid, the observer design, scoring, weighting,
//! selection and the optional gain-scheduled LQR. Converted into the core's `BankSpec`,
//! with every error naming its key.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use flexstate_core::analysis::placement::{PayloadSet, evenly_spaced};
use flexstate_core::estimate::NoiseModel;
use flexstate_core::estimate::bank::{
    Axis, BankSpec, Engine, INTERPOLATING_SHARPNESS, MAX_MODELS, Parameter, PosePlan, Scheduling,
    Scoring, Selection, StateDifference,
};
use flexstate_core::estimate::fault::FaultDetection;
use flexstate_core::model::chain_lpv::MAX_MODES_PER_LINK;

use super::ConfigError;

/// A bank configuration. Every key but `candidates` has a default.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct BankConfig {
    /// The identified parameter (default `tip_mass_kg`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parameter: Option<ParameterKey>,
    /// Candidate values: `LO..HI:COUNT` (COUNT ≥ 2) or `A,B,C`.
    pub candidates: String,
    /// How candidates combine (default `switching`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selection: Option<SelectionKind>,
    /// Switching hysteresis (default 0.05).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hysteresis: Option<f64>,
    /// How candidates are scored (default `output_residual`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scoring: Option<ScoringKind>,
    /// Score low-pass time constant, s (default 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weight_time_constant_s: Option<f64>,
    /// ρ of the weights: with `output_residual` the posterior's standard deviation is 1/√ρ
    /// grid steps (default 2.78: 0.6 steps, which interpolates between candidates; larger
    /// tends to switching); with `state_difference` eq. 292's (default 10; near 1e-4 suits
    /// FLASHMan).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weight_sharpness: Option<f64>,
    /// Low-gain filter's noise inflation (default 100: its slowest pole then converges in
    /// about 0.8 s on FLASHMan; at 1e4 it takes 3.5 s, longer than a dwell, and the scores
    /// follow each filter's unsynchronised first mode instead of the model error, §6.5.2.1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub low_gain_noise_factor: Option<f64>,
    /// Excitation threshold on J_max/J_min − 1 (default 0.05).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub excitation_threshold: Option<f64>,
    /// Kalman design: input disturbance per sample (default 1e-4).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub input_std: Option<f64>,
    /// Kalman design: extra state noise variance (default 1e-12).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state_variance: Option<f64>,
    /// `state_difference`: the two sensors' indices (default first and last).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(min_items = 2, max_items = 2)]
    pub difference_sensors: Option<[usize; 2]>,
    /// `state_difference`: W's diagonal, one weight per mode (default all 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mode_weights: Option<Vec<f64>>,
    /// `state_difference`: p of eq. 292 (default 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weight_exponent: Option<f64>,
    /// Sensor-fault detection over leave-one-out subsets (§6.9; three or more sensors,
    /// `output_residual` scoring).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub fault_detection: bool,
    /// Fault detection: the inconsistency ratio (default 10).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fault_ratio: Option<f64>,
    /// Moving bank: re-centre the grid when the best candidate has sat on its edge this
    /// long with the plant excited, s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub moving_dwell_s: Option<f64>,
    /// Gain-scheduled LQR (§6.7–6.8): the bank also computes the drive command.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scheduling: Option<SchedulingConfig>,
    /// The observer kernel (default `vectorised`, double precision); `compact` keeps every
    /// candidate in its modal coordinates in single precision, a third of the bytes, for
    /// banks of tens of thousands of candidates (`output_residual` scoring only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub engine: Option<EngineKind>,
    /// Send the candidate weights with every estimate (default false: they are N numbers).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub report_weights: bool,
    /// A chain robot's pose schedule: the joint angles, deg, at which every candidate (and
    /// its scheduled LQR) is designed — for one joint `LO..HI:COUNT` or `A,B,C`, for
    /// several a list of such strings, one per joint from the base outward (the grid is
    /// their product); a run's bank then moves its models to each sample's
    /// `joint_angles_rad` (each held at its grid's ends). Without it a chain's bank is
    /// fixed at the robot file's pose.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub poses_deg: Option<PosesDeg>,
    /// Pose schedule: assumed modes per link of the pose-independent coordinates (default
    /// 3; 1 to 6).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub modes_per_link: Option<usize>,
}

/// `poses_deg`: one joint's grid angles, or one list per joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(untagged)]
pub enum PosesDeg {
    /// One joint's angles, deg: `LO..HI:COUNT` or `A,B,C`.
    One(String),
    /// One such string per joint, base outward.
    PerJoint(Vec<String>),
}

/// Default modes per link of a pose-scheduled bank: three per link reproduce the two-link
/// arm's first three modes within 4e-5 of the FE model at every pose (`model::chain_lpv`).
pub const DEFAULT_MODES_PER_LINK: usize = 3;

/// A parameter a bank can identify.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ParameterKey {
    /// Tip payload, kg.
    TipMassKg,
    /// Cart damping, N·s/m (gantry).
    #[serde(rename = "cart_damping_n_s_m")]
    CartDampingNsM,
    /// Belt stiffness, N/m (gantry).
    #[serde(rename = "belt_stiffness_n_m")]
    BeltStiffnessNM,
    /// Structural damping γ, s.
    StructuralDampingS,
}

impl From<ParameterKey> for Parameter {
    fn from(p: ParameterKey) -> Self {
        match p {
            ParameterKey::TipMassKg => Parameter::TipMassKg,
            ParameterKey::CartDampingNsM => Parameter::CartDampingNsM,
            ParameterKey::BeltStiffnessNM => Parameter::BeltStiffnessNM,
            ParameterKey::StructuralDampingS => Parameter::StructuralDampingS,
        }
    }
}

/// How a bank combines its candidates (thesis §6.5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum SelectionKind {
    /// The best candidate, with hysteresis (MMSAE).
    Switching,
    /// Weighted averages (MMWAAE).
    WeightedAverage,
}

/// How a bank scores its candidates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ScoringKind {
    /// High/low-gain output residuals (§6.5.2.1, §6.6.1).
    OutputResidual,
    /// The classic MMAE's residual likelihood.
    Bayesian,
    /// Two single-sensor observers per candidate (§6.2, eq. 286–292).
    StateDifference,
}

/// The kernel that steps a bank's observers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum EngineKind {
    /// Eight models per SIMD instruction, double precision.
    Vectorised,
    /// The same observers in modal coordinates and single precision (about 3× fewer bytes
    /// per model).
    Compact,
}

/// Output-weighted LQR weights of the scheduled controller.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SchedulingConfig {
    /// Weight on tip acceleration² (default 1).
    pub tip_acceleration_weight: Option<f64>,
    /// Weight on drive position² (default 1e4).
    pub drive_position_weight: Option<f64>,
    /// Weight on u² (default 1e2).
    pub input_weight: Option<f64>,
}

impl SchedulingConfig {
    /// The core's scheduling with the defaults filled in.
    pub fn to_scheduling(self) -> Scheduling {
        Scheduling {
            tip_acceleration_weight: self.tip_acceleration_weight.unwrap_or(1.0),
            drive_position_weight: self.drive_position_weight.unwrap_or(1e4),
            input_weight: self.input_weight.unwrap_or(1e2),
            margin: 0.0005,
        }
    }
}

fn invalid(field: String, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field,
        reason: reason.into(),
    }
}

/// Expands `LO..HI:COUNT` or `A,B,C` into candidate values, refusing more than `max`.
pub fn parse_candidates(text: &str, field: &str, max: usize) -> Result<Vec<f64>, ConfigError> {
    let parsed = super::placement::parse_payloads(text, 0)
        .map_err(|_| invalid(field.to_owned(), "expected LO..HI:COUNT or A,B,C"))?;
    let values = match parsed {
        PayloadSet::List(v) => v,
        PayloadSet::Range { count, .. } if count > max => {
            return Err(invalid(
                field.to_owned(),
                format!("{count} candidates: a bank takes at most {max}"),
            ));
        }
        PayloadSet::Range {
            lo_kg,
            hi_kg,
            count,
        } if count >= 2 => evenly_spaced(lo_kg, hi_kg, count),
        _ => {
            return Err(invalid(
                field.to_owned(),
                "expected LO..HI:COUNT (COUNT ≥ 2) or A,B,C",
            ));
        }
    };
    if values.len() > max {
        return Err(invalid(
            field.to_owned(),
            format!("{} candidates: a bank takes at most {max}", values.len()),
        ));
    }
    Ok(values)
}

impl BankConfig {
    /// The pose schedule `poses_deg` and `modes_per_link` name, if any; errors name those
    /// keys through `field`.
    pub fn pose_plan(
        &self,
        field: &dyn Fn(&str) -> String,
    ) -> Result<Option<PosePlan>, ConfigError> {
        let Some(text) = &self.poses_deg else {
            if self.modes_per_link.is_some() {
                return Err(invalid(
                    field("modes_per_link"),
                    "applies to a pose schedule only: set poses_deg too",
                ));
            }
            return Ok(None);
        };
        let axes: Vec<&str> = match text {
            PosesDeg::One(axis) => vec![axis.as_str()],
            PosesDeg::PerJoint(axes) => axes.iter().map(String::as_str).collect(),
        };
        if !(1..=MAX_JOINTS).contains(&axes.len()) {
            return Err(invalid(
                field("poses_deg"),
                format!(
                    "{} joint grids: one per joint, 1 to {MAX_JOINTS}",
                    axes.len()
                ),
            ));
        }
        let joints_rad = axes
            .iter()
            .map(|axis| joint_axis(axis, &|| field("poses_deg")))
            .collect::<Result<Vec<_>, _>>()?;
        let modes_per_link = self.modes_per_link.unwrap_or(DEFAULT_MODES_PER_LINK);
        if !(1..=MAX_MODES_PER_LINK).contains(&modes_per_link) {
            return Err(invalid(
                field("modes_per_link"),
                format!("{modes_per_link}: allowed 1 to {MAX_MODES_PER_LINK}"),
            ));
        }
        Ok(Some(PosePlan {
            joints_rad,
            modes_per_link,
        }))
    }
}

/// Most joints a pose schedule spans (a chain's most links, less one).
const MAX_JOINTS: usize = flexstate_core::model::chain_amm::MAX_LINKS - 1;

/// One joint's grid angles, rad, from `LO..HI:COUNT` or `A,B,C` (deg), strictly
/// ascending; errors name `field()`.
fn joint_axis(text: &str, field: &dyn Fn() -> String) -> Result<Vec<f64>, ConfigError> {
    let poses = super::placement::parse_poses(text).map_err(|e| match e {
        ConfigError::Invalid { reason, .. } => invalid(field(), reason),
        other => other,
    })?;
    let angles = poses
        .iter()
        .map(|p| match p.as_slice() {
            [a] => Ok(*a),
            _ => Err(invalid(
                field(),
                "one angle per grid point (several joints: one string per joint)",
            )),
        })
        .collect::<Result<Vec<_>, _>>()?;
    if !angles.windows(2).all(|w| w[1] > w[0]) {
        return Err(invalid(field(), "the angles must be strictly ascending"));
    }
    Ok(angles)
}

/// The default measurement-noise inflation of the low-gain (scoring) filter. Thesis
/// §6.5.2.1: a gain too low "prevents phase synchronization of the oscillatory estimates
/// and true system", so the weights follow the estimator's state and not the parametric
/// error. On the Table 10 gantry with 0.36 kg the low-gain observer's slowest pole (the
/// 4.3 Hz mode) decays at 0.29 s⁻¹ with 1e4, 1.24 s⁻¹ with 100 (the plant's own: 0.18 s⁻¹);
/// with 1e4 the Table 13 cycle under PID read 0.40 kg for 0.36 and 0.45 for 0.419, with
/// 100 the nearest candidate at the end of every move.
pub const LOW_GAIN_NOISE_FACTOR: f64 = 100.0;

impl BankConfig {
    /// Builds the spec ([`BankConfig::to_spec`]) and checks it the way `Bank::new` does in
    /// everything that does not depend on the robot (`BankSpec::check` for `sensors`
    /// sensors, `usize::MAX` before a robot is known), errors naming this file's keys.
    pub fn checked_spec(&self, sensors: usize, max_models: usize) -> Result<BankSpec, ConfigError> {
        let spec = self.to_spec(sensors, max_models, &|f| f.to_owned())?;
        self.pose_plan(&|f| f.to_owned())?;
        spec.check(sensors).map_err(|e| {
            let core = e.key().unwrap_or("bank");
            let core = core.strip_prefix("bank.").unwrap_or(core);
            // The core names a few settings by what they are; the file by its keys.
            let key = match core {
                "state_difference.sensors" => "difference_sensors",
                "state_difference.exponent" => "weight_exponent",
                "state_difference.mode_weights" => "mode_weights",
                "fault_detection.ratio" => "fault_ratio",
                k if k.starts_with("axes") => "candidates",
                k => k,
            };
            invalid(key.to_owned(), e.to_string())
        })?;
        Ok(spec)
    }

    /// The core's bank specification for a robot with `sensors` sensors. `field` turns a
    /// key into the name errors report (e.g. `estimators[1].bank.candidates` in a
    /// scenario). `max_models` caps the grid.
    pub fn to_spec(
        &self,
        sensors: usize,
        max_models: usize,
        field: &dyn Fn(&str) -> String,
    ) -> Result<BankSpec, ConfigError> {
        let parameter = Parameter::from(self.parameter.unwrap_or(ParameterKey::TipMassKg));
        let values = parse_candidates(
            &self.candidates,
            &field("candidates"),
            max_models.min(MAX_MODELS),
        )?;
        let positive = |name: &str, v: Option<f64>, default: f64| -> Result<f64, ConfigError> {
            let v = v.unwrap_or(default);
            if v.is_finite() && v > 0.0 {
                Ok(v)
            } else {
                Err(invalid(field(name), "must be positive and finite"))
            }
        };
        let selection = match self.selection.unwrap_or(SelectionKind::Switching) {
            SelectionKind::Switching => Selection::Switching {
                hysteresis: {
                    let h = self.hysteresis.unwrap_or(0.05);
                    if !(h.is_finite() && h >= 0.0) {
                        return Err(invalid(field("hysteresis"), "must be ≥ 0 and finite"));
                    }
                    h
                },
            },
            SelectionKind::WeightedAverage => Selection::WeightedAverage,
        };
        let scoring = match self.scoring.unwrap_or(ScoringKind::OutputResidual) {
            ScoringKind::OutputResidual => Scoring::OutputResidual,
            ScoringKind::Bayesian => Scoring::Bayesian {
                log_floor: (1e-6f64).ln(),
            },
            ScoringKind::StateDifference => {
                let pair = self
                    .difference_sensors
                    .unwrap_or([0, sensors.saturating_sub(1)]);
                if pair.iter().any(|&s| s >= sensors) || pair[0] == pair[1] {
                    return Err(invalid(
                        field("difference_sensors"),
                        format!("needs two different sensor indices below {sensors}"),
                    ));
                }
                Scoring::StateDifference(StateDifference {
                    sensors: pair,
                    mode_weights: self.mode_weights.clone().unwrap_or_default(),
                    exponent: positive("weight_exponent", self.weight_exponent, 1.0)?,
                })
            }
        };
        if let Some(d) = self.moving_dwell_s {
            positive("moving_dwell_s", Some(d), 1.0)?;
        }
        Ok(BankSpec {
            axes: vec![Axis { parameter, values }],
            high_gain: NoiseModel {
                input_std: positive("input_std", self.input_std, 1e-4)?,
                state_variance: match self.state_variance.unwrap_or(1e-12) {
                    v if v.is_finite() && v >= 0.0 => v,
                    _ => return Err(invalid(field("state_variance"), "must be ≥ 0 and finite")),
                },
            },
            low_gain_noise_factor: positive(
                "low_gain_noise_factor",
                self.low_gain_noise_factor,
                LOW_GAIN_NOISE_FACTOR,
            )?,
            weight_time_constant_s: positive(
                "weight_time_constant_s",
                self.weight_time_constant_s,
                1.0,
            )?,
            weight_sharpness: positive(
                "weight_sharpness",
                self.weight_sharpness,
                match scoring {
                    Scoring::OutputResidual => INTERPOLATING_SHARPNESS,
                    _ => 10.0,
                },
            )?,
            selection,
            excitation_threshold: positive(
                "excitation_threshold",
                self.excitation_threshold,
                0.05,
            )?,
            scheduling: self.scheduling.map(SchedulingConfig::to_scheduling),
            scoring,
            engine: match self.engine.unwrap_or(EngineKind::Vectorised) {
                EngineKind::Vectorised => Engine::Vectorised,
                EngineKind::Compact => Engine::Compact,
            },
            fault_detection: if self.fault_detection {
                Some(FaultDetection {
                    ratio: positive("fault_ratio", self.fault_ratio, 10.0)?,
                    time_constant_s: 0.2,
                    state_variance: 1e-8,
                })
            } else {
                None
            },
            moving_dwell_s: self.moving_dwell_s,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plain(f: &str) -> String {
        f.to_owned()
    }

    #[test]
    fn defaults_and_errors_name_the_key() {
        let c: BankConfig = serde_json::from_str(r#"{"candidates": "0.2..0.3:5"}"#).unwrap();
        let spec = c.to_spec(3, 1000, &plain).unwrap();
        assert_eq!(spec.axes[0].values.len(), 5);
        assert!(matches!(spec.selection, Selection::Switching { .. }));
        let huge = BankConfig {
            candidates: "0.1..0.5:99999999999".into(),
            ..BankConfig::default()
        };
        let e = huge.to_spec(3, 1000, &plain).unwrap_err().to_string();
        assert!(
            e.starts_with("candidates:") && e.contains("at most 1000"),
            "{e}"
        );
        let bad = BankConfig {
            candidates: "0.2,0.3".into(),
            scoring: Some(ScoringKind::StateDifference),
            difference_sensors: Some([0, 7]),
            ..BankConfig::default()
        };
        let e = bad
            .to_spec(3, 1000, &|f| format!("bank.{f}"))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("bank.difference_sensors:"), "{e}");
        let unknown = serde_json::from_str::<BankConfig>(r#"{"candidates":"1,2","rho":1}"#);
        assert!(unknown.is_err());
    }

    #[test]
    fn the_engine_key_chooses_the_kernel_and_the_compact_one_refuses_other_scorings() {
        let compact: BankConfig =
            serde_json::from_str(r#"{"candidates": "0.2..0.3:5", "engine": "compact"}"#).unwrap();
        assert_eq!(
            compact.checked_spec(3, 1000).unwrap().engine,
            Engine::Compact
        );
        let plain_spec: BankConfig = serde_json::from_str(r#"{"candidates": "0.2,0.3"}"#).unwrap();
        assert_eq!(
            plain_spec.checked_spec(3, 1000).unwrap().engine,
            Engine::Vectorised
        );
        let bayesian = BankConfig {
            scoring: Some(ScoringKind::Bayesian),
            ..compact
        };
        let e = bayesian.checked_spec(3, 1000).unwrap_err().to_string();
        assert!(
            e.starts_with("engine:") && e.contains("output residual"),
            "{e}"
        );
        let unknown = serde_json::from_str::<BankConfig>(r#"{"candidates":"1,2","engine":"gpu"}"#);
        assert!(unknown.is_err());
    }
}
