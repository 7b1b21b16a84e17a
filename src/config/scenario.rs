//! The scenario file of `flexstate simulate` (TOML or JSON) and the run report.
//!
//! A scenario names a robot file (the truth plant, path relative to the scenario), the truth
//! payload, the sensors used, the motion cycle, the controller, the estimators (each with its
//! own modelled payload and observer design), payload events and the settle rule. It is
//! parsed into the core's `RunSpec`; the report's field names are a contract (README,
//! "Simulation JSON").

use std::path::Path;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use flexstate_core::analysis::cycle::THESIS_SETTLE_TOLERANCE_M_S2;
use flexstate_core::control::{Cycle, InputShaper, Leg, ShaperKind};
use flexstate_core::estimate::ObserverForm;
use flexstate_core::estimate::bank::MAX_MODELS;
use flexstate_core::model::{
    ChainRobot, Description, ModalRobot, ModeLabel, ModelSource, Robot, SensorSpec,
};
use flexstate_core::sim::scenario::{
    Controller, EstimatorSpec, ObserverDesign, PayloadEvent, RunResult, RunSpec, SensorFault,
    SensorFaultKind,
};
use flexstate_core::sim::{JointMotion, SensorNoise, Truth};

use super::bank::{BankConfig, SchedulingConfig};
use super::{AnyRobot, ConfigError, Format, parse_any_robot, parse_document};

/// A scenario file.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ScenarioConfig {
    /// Name in reports.
    pub name: String,
    /// Robot of the truth plant: a robot file relative to the scenario file, or over REST the
    /// id of a stored robot.
    pub robot: String,
    /// Sample rate, Hz (default 1000).
    #[serde(default = "default_rate")]
    pub sample_rate_hz: f64,
    /// Plant sub-steps per sample (default 2).
    #[serde(default = "default_substeps")]
    pub substeps: usize,
    /// Ids of the robot's sensors to use, in order (default: all).
    pub sensors: Option<Vec<String>>,
    /// Truth overrides.
    #[serde(default)]
    pub truth: TruthConfig,
    /// Noise.
    #[serde(default)]
    pub noise: NoiseConfig,
    /// Motion.
    pub motion: MotionConfig,
    /// Controller (default open loop).
    #[serde(default)]
    pub controller: ControllerConfig,
    /// Estimators.
    pub estimators: Vec<EstimatorConfig>,
    /// Payload events of the truth plant.
    #[serde(default)]
    pub events: Vec<EventConfig>,
    /// Sensor faults of the measurements.
    #[serde(default)]
    pub sensor_faults: Vec<SensorFaultConfig>,
    /// Settle rule.
    #[serde(default)]
    pub settle: SettleConfig,
}

fn default_rate() -> f64 {
    1000.0
}
fn default_substeps() -> usize {
    2
}

/// `[truth]`.
#[derive(Debug, Clone, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TruthConfig {
    /// True payload, kg (link and chain robots; default: the robot file's).
    pub tip_mass_kg: Option<f64>,
    /// True cart damping, N·s/m (gantry and chain; default: the robot file's).
    pub cart_damping_n_s_m: Option<f64>,
    /// An imported modal robot's true value of its parameter (default: its lowest set's).
    pub value: Option<f64>,
    /// A chain's elbow (its first joint) angle at the start, deg (default: the robot
    /// file's).
    pub elbow_deg: Option<f64>,
    /// A chain's elbow swings from `elbow_deg` to this and back every `elbow_period_s`
    /// (a 1 − cos profile); without it the elbow holds still.
    pub elbow_to_deg: Option<f64>,
    /// The swing's period, s (required with `elbow_to_deg`).
    pub elbow_period_s: Option<f64>,
    /// A chain's every joint, base outward (`[[truth.joints]]`, one table per joint), in
    /// place of the `elbow_*` keys (which move the first joint and hold the others at the
    /// robot file's pose).
    pub joints: Option<Vec<JointMotionConfig>>,
    /// A chain truth's modes per link (default 4: one more than a bank's default, so the
    /// truth is not the estimators' model).
    pub modes_per_link: Option<usize>,
}

/// `[[truth.joints]]`: one joint's motion, as the `elbow_*` keys give the first's.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct JointMotionConfig {
    /// Its angle at the start, deg (default: the robot file's).
    pub deg: Option<f64>,
    /// It swings from `deg` to this and back every `period_s` (a 1 − cos profile);
    /// without it the joint holds still.
    pub to_deg: Option<f64>,
    /// The swing's period, s (required with `to_deg`).
    pub period_s: Option<f64>,
}

/// `[noise]`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NoiseConfig {
    /// Add sensor noise (default true).
    #[serde(default = "yes")]
    pub enabled: bool,
    /// Seed (default 1).
    #[serde(default = "one")]
    pub seed: u64,
    /// Encoder resolution for the measured input and position sensors.
    pub encoder_resolution: Option<f64>,
}

fn yes() -> bool {
    true
}
fn one() -> u64 {
    1
}

impl Default for NoiseConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            seed: 1,
            encoder_resolution: None,
        }
    }
}

/// `[motion]`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct MotionConfig {
    /// Start position (default 0).
    #[serde(default)]
    pub start: f64,
    /// Velocity limit.
    pub max_velocity: f64,
    /// Acceleration limit.
    pub acceleration: f64,
    /// Legs.
    pub waypoints: Vec<WaypointConfig>,
    /// Repeat the legs this many times (default 1).
    #[serde(default = "one_usize")]
    pub repeat: usize,
    /// Optional input shaper.
    pub shaper: Option<ShaperConfig>,
}

fn one_usize() -> usize {
    1
}

/// One leg.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct WaypointConfig {
    /// Target.
    pub target: f64,
    /// Dwell after arriving, s.
    #[serde(default)]
    pub dwell_s: f64,
}

/// An input shaper designed for a mode of the first estimator's model.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ShaperConfig {
    /// The shaper.
    pub kind: ShaperName,
    /// Mode label, e.g. `beam_1` (default).
    #[serde(default = "beam_1")]
    pub mode: String,
}

fn beam_1() -> String {
    "beam_1".into()
}

/// An input shaper (§5.6).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ShaperName {
    /// Zero vibration.
    Zv,
    /// Zero vibration and derivative.
    Zvd,
    /// Extra insensitive.
    Ei,
}

/// A scenario's controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ControllerKind {
    /// The reference drives the plant directly.
    #[default]
    OpenLoop,
    /// One output-weighted LQR on an estimator's model (§5.5).
    Lqr,
    /// The LQR scheduled on a bank's candidates (§6.7–6.8).
    ScheduledLqr,
    /// A PID loop on the cart position only (the thesis's identification experiment).
    Pid,
}

impl std::fmt::Display for ControllerKind {
    /// The file's spelling.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(match self {
            ControllerKind::OpenLoop => "open_loop",
            ControllerKind::Lqr => "lqr",
            ControllerKind::ScheduledLqr => "scheduled_lqr",
            ControllerKind::Pid => "pid",
        })
    }
}

/// `[controller]`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ControllerConfig {
    /// The controller (default `open_loop`).
    #[serde(default)]
    pub kind: ControllerKind,
    /// LQR: weight on tip acceleration² (default 1).
    pub tip_acceleration_weight: Option<f64>,
    /// LQR: weight on cart position² (default 1e4).
    pub drive_position_weight: Option<f64>,
    /// LQR: weight on u² (default 1e2).
    pub input_weight: Option<f64>,
    /// LQR: name of the estimator feeding it (default the first).
    pub estimator: Option<String>,
    /// PID gains.
    pub kp: Option<f64>,
    /// PID integral gain.
    pub ki: Option<f64>,
    /// PID derivative gain.
    pub kd: Option<f64>,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            kind: ControllerKind::OpenLoop,
            tip_acceleration_weight: None,
            drive_position_weight: None,
            input_weight: None,
            estimator: None,
            kp: None,
            ki: None,
            kd: None,
        }
    }
}

/// `[[estimators]]`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EstimatorConfig {
    /// Name.
    pub name: String,
    /// Modelled payload, kg (link and chain robots; default: the truth payload).
    pub model_tip_mass_kg: Option<f64>,
    /// An imported modal robot's modelled value of its parameter (default: the truth's).
    pub model_value: Option<f64>,
    /// The observer (default `kalman`).
    #[serde(default)]
    pub observer: ObserverKind,
    /// The observer's form (default `current`).
    #[serde(default)]
    pub form: FormKind,
    /// Kalman: input disturbance per sample (default 1e-4).
    pub input_std: Option<f64>,
    /// Kalman: extra state noise variance (default 1e-12).
    pub state_variance: Option<f64>,
    /// Poles: discrete poles, one per state.
    pub poles: Option<Vec<f64>>,
    /// Sliding mode: ρ (default: scaled so one noise σ of residual acts like the linear gain).
    pub rho: Option<f64>,
    /// Sliding mode: Lyapunov weight q (default 1).
    pub q_weight: Option<f64>,
    /// Boundary layer width in noise standard deviations (default 3).
    pub boundary_layer_sigmas: Option<f64>,
    /// Bank (`observer = "bank"`): the bank, with the keys of a REST bank
    /// (`POST /api/v1/banks`). Its `input_std` and `state_variance` are the bank's own; its
    /// scheduling comes from `[controller] kind = "scheduled_lqr"`.
    pub bank: Option<BankConfig>,
    /// Payload EKF: payload random walk, kg/√s (default 1e-3).
    pub mass_std_per_sqrt_s: Option<f64>,
    /// Payload EKF: initial payload standard deviation, kg (default 0.1).
    pub initial_mass_std_kg: Option<f64>,
}

/// An estimator's observer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ObserverKind {
    /// The steady-state Kalman filter (§5.3).
    #[default]
    Kalman,
    /// Pole placement (`poles`, one per state).
    Poles,
    /// The Walcott–Zak sliding-mode observer (§5.4).
    SlidingMode,
    /// Sliding mode with a boundary layer.
    BoundaryLayerSlidingMode,
    /// The extended Kalman filter estimating the payload with the state (§5.3.2).
    PayloadEkf,
    /// A multiple-model bank (Chapter VI, the `bank` table).
    Bank,
}

impl std::fmt::Display for ObserverKind {
    /// The file's spelling.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(match self {
            ObserverKind::Kalman => "kalman",
            ObserverKind::Poles => "poles",
            ObserverKind::SlidingMode => "sliding_mode",
            ObserverKind::BoundaryLayerSlidingMode => "boundary_layer_sliding_mode",
            ObserverKind::PayloadEkf => "payload_ekf",
            ObserverKind::Bank => "bank",
        })
    }
}

/// A linear observer's form (Figure 45).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum FormKind {
    /// The estimate of sample k uses y(k).
    #[default]
    Current,
    /// The estimate of sample k is predicted from y(k − 1).
    Prediction,
}

/// `[[events]]`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EventConfig {
    /// When, s.
    pub t_s: f64,
    /// New truth payload, kg.
    pub tip_mass_kg: f64,
}

/// `[[sensor_faults]]`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SensorFaultConfig {
    /// Sensor id (one of the run's sensors).
    pub sensor: String,
    /// From when, s.
    pub from_s: f64,
    /// What the sensor does from then on.
    pub kind: FaultName,
    /// `stuck`: the value read; `bias`: the offset added (sensor units).
    pub value: Option<f64>,
}

/// A simulated sensor fault (§6.9).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum FaultName {
    /// Reads 0.
    Dead,
    /// Reads `value`.
    Stuck,
    /// Reads the truth plus `value`.
    Bias,
}

/// `[settle]`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SettleConfig {
    /// Window, s (default 0.1).
    #[serde(default = "window")]
    pub window_s: f64,
    /// RMS tip-acceleration tolerance, m/s² (default 0.5, §6.6.1).
    #[serde(default = "tolerance")]
    pub tolerance_m_s2: f64,
}

fn window() -> f64 {
    0.1
}
fn tolerance() -> f64 {
    THESIS_SETTLE_TOLERANCE_M_S2
}

impl Default for SettleConfig {
    fn default() -> Self {
        Self {
            window_s: window(),
            tolerance_m_s2: tolerance(),
        }
    }
}

fn invalid(field: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field: field.to_owned(),
        reason: reason.into(),
    }
}

fn robot_with(
    base: &Robot,
    tip_mass_kg: Option<f64>,
    sensors: &[String],
) -> Result<Robot, ConfigError> {
    let mut spec = base.spec().clone();
    if let Some(m) = tip_mass_kg {
        spec.tip.mass_kg = m;
    }
    if !sensors.is_empty() {
        let mut chosen = Vec::with_capacity(sensors.len());
        for id in sensors {
            let s = base.sensors().iter().find(|s| &s.id == id).ok_or_else(|| {
                let known: Vec<&str> = base.sensors().iter().map(|s| s.id.as_str()).collect();
                invalid(
                    "sensors",
                    format!(
                        "no sensor '{id}' on the robot (known: {})",
                        known.join(", ")
                    ),
                )
            })?;
            chosen.push(s.clone());
        }
        spec.sensors = chosen;
    }
    Ok(Robot::new(spec)?)
}

/// Parses a scenario document; robot paths resolve against `base_dir`.
pub fn parse_scenario(
    text: &str,
    format: Format,
    base_dir: &Path,
) -> Result<(ScenarioConfig, RunSpec), ConfigError> {
    let c: ScenarioConfig = parse_document(text, format)?;
    let path = base_dir.join(&c.robot);
    let robot_text = std::fs::read_to_string(&path)
        .map_err(|e| invalid("robot", format!("cannot read {}: {e}", path.display())))?;
    let base = parse_any_robot(&robot_text, Format::from_path(&path))?;
    let spec = scenario_spec(&c, &base)?;
    Ok((c, spec))
}

/// `sensors` of the robot's, by id, in the scenario's order (all when none are named).
fn chosen_sensors(known: &[SensorSpec], ids: &[String]) -> Result<Vec<SensorSpec>, ConfigError> {
    if ids.is_empty() {
        return Ok(known.to_vec());
    }
    ids.iter()
        .map(|id| {
            known.iter().find(|s| &s.id == id).cloned().ok_or_else(|| {
                let names: Vec<&str> = known.iter().map(|s| s.id.as_str()).collect();
                invalid(
                    "sensors",
                    format!(
                        "no sensor '{id}' on the robot (known: {})",
                        names.join(", ")
                    ),
                )
            })
        })
        .collect()
}

/// The truth of scenario `c` on robot `base`: its sensors, payload or value, damping and,
/// for a chain, its elbow. The `[truth]` keys a kind lacks are refused by name: a link and a
/// chain take `tip_mass_kg` (and `cart_damping_n_s_m`), an imported or state-space robot
/// `value` of its parameter, a chain alone its elbow keys and `modes_per_link`.
fn truth_of(c: &ScenarioConfig, base: &AnyRobot) -> Result<Truth, ConfigError> {
    let t = &c.truth;
    let sensor_ids = c.sensors.clone().unwrap_or_default();
    let (kind, by_value) = match base {
        AnyRobot::Link(_) => ("link", false),
        AnyRobot::Modal(_) => ("modal", true),
        AnyRobot::Chain(_) => ("chain", false),
        AnyRobot::StateSpace(_) => ("state_space", true),
    };
    let chain = matches!(base, AnyRobot::Chain(_));
    let lacking = [
        (by_value && t.tip_mass_kg.is_some(), "tip_mass_kg"),
        (
            by_value && t.cart_damping_n_s_m.is_some(),
            "cart_damping_n_s_m",
        ),
        (!by_value && t.value.is_some(), "value"),
        (!chain && t.elbow_deg.is_some(), "elbow_deg"),
        (!chain && t.elbow_to_deg.is_some(), "elbow_to_deg"),
        (!chain && t.elbow_period_s.is_some(), "elbow_period_s"),
        (!chain && t.joints.is_some(), "joints"),
        (!chain && t.modes_per_link.is_some(), "modes_per_link"),
    ];
    if let Some((_, key)) = lacking.iter().find(|(given, _)| *given) {
        let truth = if by_value {
            "`value` of its parameter"
        } else {
            "tip_mass_kg"
        };
        return Err(invalid(
            &format!("truth.{key}"),
            format!("not for a {kind} robot (its truth is {truth})"),
        ));
    }
    if by_value && !c.events.is_empty() {
        return Err(invalid(
            "events",
            match base {
                AnyRobot::Modal(_) => {
                    "an imported modal robot's sets have their own modal coordinates, so a payload change cannot carry its state over"
                }
                _ => "a state-space robot's parameter stays at [truth] value for the run",
            },
        ));
    }
    match base {
        AnyRobot::Link(robot) => link_truth(t, robot, &sensor_ids),
        AnyRobot::Modal(robot) => {
            let mut spec = robot.spec().clone();
            spec.sensors = chosen_sensors(robot.sensors(), &sensor_ids)?;
            let robot = ModalRobot::new(spec)?;
            let value = t
                .value
                .unwrap_or_else(|| ModelSource::Imported(robot.clone()).reference_value());
            robot
                .model_at(value)
                .map_err(|e| invalid("truth.value", e.to_string()))?;
            Ok(Truth::Imported { robot, value })
        }
        AnyRobot::Chain(robot) => chain_truth(t, robot, &sensor_ids),
        AnyRobot::StateSpace(robot) => {
            let robot = if sensor_ids.is_empty() {
                robot.clone()
            } else {
                robot
                    .with_outputs(&sensor_ids)
                    .map_err(|e| invalid("sensors", e.to_string()))?
            };
            if robot.spec().tip_position.is_none() {
                return Err(invalid(
                    "robot",
                    "a state-space robot needs its tip_position (a row over the states) to be simulated",
                ));
            }
            let value = t.value.unwrap_or(robot.values()[0]);
            robot
                .at(value)
                .map_err(|e| invalid("truth.value", e.to_string()))?;
            Ok(Truth::StateSpace { robot, value })
        }
    }
}

/// A link robot's truth: its payload, sensors and (a gantry's) cart damping.
fn link_truth(t: &TruthConfig, robot: &Robot, sensor_ids: &[String]) -> Result<Truth, ConfigError> {
    let mut truth = robot_with(robot, t.tip_mass_kg, sensor_ids)?;
    if let Some(d) = t.cart_damping_n_s_m {
        let mut s = truth.spec().clone();
        set_cart_damping(&mut s.drive, d)?;
        truth = Robot::new(s)?;
    }
    Ok(Truth::Link(truth))
}

/// `truth.cart_damping_n_s_m` on a drive: a cart's, refused for a hub.
fn set_cart_damping(
    drive: &mut flexstate_core::model::DriveSpec,
    value: f64,
) -> Result<(), ConfigError> {
    match drive {
        flexstate_core::model::DriveSpec::Gantry {
            cart_damping_n_s_m, ..
        } => {
            *cart_damping_n_s_m = value;
            Ok(())
        }
        flexstate_core::model::DriveSpec::Rotary { .. } => Err(invalid(
            "truth.cart_damping_n_s_m",
            "only a robot on a cart has a cart damper",
        )),
    }
}

/// A chain's truth: its payload, sensors, cart damping, modes per link and elbow motion.
fn chain_truth(
    t: &TruthConfig,
    robot: &ChainRobot,
    sensor_ids: &[String],
) -> Result<Truth, ConfigError> {
    let mut spec = robot.spec().clone();
    spec.sensors = chosen_sensors(robot.sensors(), sensor_ids)?;
    if let Some(m) = t.tip_mass_kg {
        spec.tip.mass_kg = m;
    }
    if let Some(d) = t.cart_damping_n_s_m {
        set_cart_damping(&mut spec.drive, d)?;
    }
    let robot = ChainRobot::new(spec)?;
    let file_pose = robot.pose_rad();
    let elbow_keys =
        t.elbow_deg.is_some() || t.elbow_to_deg.is_some() || t.elbow_period_s.is_some();
    let joints = match &t.joints {
        Some(_) if elbow_keys => {
            return Err(invalid(
                "truth.joints",
                "give the elbow_* keys (the first joint) or [[truth.joints]] (every joint), not both",
            ));
        }
        Some(js) if js.len() != file_pose.len() => {
            return Err(invalid(
                "truth.joints",
                format!(
                    "{} tables for a chain with {} joint(s): one per joint, base outward",
                    js.len(),
                    file_pose.len()
                ),
            ));
        }
        Some(js) => js
            .iter()
            .zip(&file_pose)
            .enumerate()
            .map(|(i, (j, &file))| {
                joint_motion(file, j, &|k: &str| format!("truth.joints[{i}].{k}"))
            })
            .collect::<Result<Vec<_>, _>>()?,
        None => {
            let elbow = JointMotionConfig {
                deg: t.elbow_deg,
                to_deg: t.elbow_to_deg,
                period_s: t.elbow_period_s,
            };
            let mut joints: Vec<JointMotion> = file_pose
                .iter()
                .map(|&a| JointMotion {
                    from_rad: a,
                    to_rad: a,
                    period_s: None,
                })
                .collect();
            if let (Some(first), Some(&file)) = (joints.first_mut(), file_pose.first()) {
                *first = joint_motion(file, &elbow, &|k: &str| format!("truth.elbow_{k}"))?;
            }
            joints
        }
    };
    Ok(Truth::Chain {
        robot,
        modes_per_link: t.modes_per_link.unwrap_or(4),
        joints,
    })
}

/// One joint's motion over a run from its keys (named through `key`), starting at the
/// robot file's angle `file_rad` unless given.
fn joint_motion(
    file_rad: f64,
    j: &JointMotionConfig,
    key: &dyn Fn(&str) -> String,
) -> Result<JointMotion, ConfigError> {
    let from_rad = j.deg.map_or(file_rad, f64::to_radians);
    let period_s = match (j.to_deg, j.period_s) {
        (None, None) => None,
        (Some(_), Some(p)) if p.is_finite() && p > 0.0 => Some(p),
        (Some(_), Some(_)) => return Err(invalid(&key("period_s"), "must be positive")),
        (Some(_), None) => {
            return Err(invalid(&key("period_s"), "required with to_deg"));
        }
        (None, Some(_)) => {
            return Err(invalid(&key("to_deg"), "required with period_s"));
        }
    };
    let to_rad = j.to_deg.map_or(from_rad, f64::to_radians);
    if !(from_rad.is_finite() && to_rad.is_finite()) {
        return Err(invalid(&key("deg"), "must be finite"));
    }
    Ok(JointMotion {
        from_rad,
        to_rad,
        period_s,
    })
}

/// The parameter value estimator `e` believes: a payload for a link or chain, an imported
/// robot's `model_value`; the truth's by default.
fn model_value(e: &EstimatorConfig, truth: &Truth, field: &str) -> Result<f64, ConfigError> {
    let by_value = matches!(truth, Truth::Imported { .. } | Truth::StateSpace { .. });
    let (given, other, other_key) = if by_value {
        (e.model_value, e.model_tip_mass_kg, "model_tip_mass_kg")
    } else {
        (e.model_tip_mass_kg, e.model_value, "model_value")
    };
    if other.is_some() {
        return Err(invalid(
            &format!("{field}.{other_key}"),
            if by_value {
                "an imported or state-space robot's estimator believes model_value of its parameter"
            } else {
                "a link or chain robot's estimator believes model_tip_mass_kg"
            },
        ));
    }
    Ok(given.unwrap_or_else(|| truth.value()))
}

/// The run of scenario `c` on robot `base` (the scenario's `robot` already resolved: a file
/// for the CLI, a stored robot for `POST /api/v1/simulations`).
pub fn scenario_spec(c: &ScenarioConfig, base: &AnyRobot) -> Result<RunSpec, ConfigError> {
    let truth = truth_of(c, base)?;
    if truth.sensor_ids().is_empty() {
        return Err(invalid("sensors", "the run needs at least one sensor"));
    }
    if !(1..=100).contains(&c.motion.repeat) {
        return Err(invalid("motion.repeat", "allowed 1..=100"));
    }
    let legs: Vec<Leg> = (0..c.motion.repeat)
        .flat_map(|_| {
            c.motion.waypoints.iter().map(|w| Leg {
                target: w.target,
                dwell_s: w.dwell_s,
            })
        })
        .collect();
    let motion = Cycle::new(
        c.motion.start,
        &legs,
        c.motion.max_velocity,
        c.motion.acceleration,
    )
    .map_err(|e| invalid("motion", e.to_string()))?;
    let mut estimators = Vec::with_capacity(c.estimators.len());
    for (i, e) in c.estimators.iter().enumerate() {
        let field = |f: &str| format!("estimators[{i}].{f}");
        let value = model_value(e, &truth, &format!("estimators[{i}]"))?;
        let input_std = e.input_std.unwrap_or(1e-4);
        let state_variance = e.state_variance.unwrap_or(1e-12);
        if e.bank.is_some() != (e.observer == ObserverKind::Bank) {
            return Err(invalid(
                &field("bank"),
                "a bank table is required with observer = \"bank\" and taken by no other",
            ));
        }
        let design = match e.observer {
            ObserverKind::Kalman => ObserverDesign::Kalman {
                input_std,
                state_variance,
            },
            ObserverKind::Poles => ObserverDesign::Poles {
                poles: e
                    .poles
                    .clone()
                    .ok_or_else(|| invalid(&field("poles"), "required for observer = \"poles\""))?,
            },
            ObserverKind::SlidingMode | ObserverKind::BoundaryLayerSlidingMode => {
                ObserverDesign::SlidingMode {
                    input_std,
                    state_variance,
                    rho: e.rho,
                    q_weight: e.q_weight.unwrap_or(1.0),
                    boundary_layer_sigmas: (e.observer == ObserverKind::BoundaryLayerSlidingMode)
                        .then(|| e.boundary_layer_sigmas.unwrap_or(3.0)),
                }
            }
            ObserverKind::Bank => {
                let mut bank = e.bank.clone().unwrap_or_default();
                for (given, key) in [
                    (e.input_std.is_some(), "input_std"),
                    (e.state_variance.is_some(), "state_variance"),
                    (bank.scheduling.is_some(), "bank.scheduling"),
                    (bank.report_weights, "bank.report_weights"),
                ] {
                    if given {
                        return Err(invalid(
                            &field(key),
                            "not for a scenario's bank: its noise is bank.input_std and bank.state_variance, its scheduling the [controller]'s, and weights are not reported",
                        ));
                    }
                }
                bank.scheduling = (c.controller.kind == ControllerKind::ScheduledLqr
                    && c.controller
                        .estimator
                        .as_deref()
                        .is_none_or(|name| name == e.name))
                .then_some(SchedulingConfig {
                    tip_acceleration_weight: c.controller.tip_acceleration_weight,
                    drive_position_weight: c.controller.drive_position_weight,
                    input_weight: c.controller.input_weight,
                });
                let bank_field = |f: &str| field(&format!("bank.{f}"));
                let spec = bank.to_spec(truth.sensor_ids().len(), MAX_MODELS, &bank_field)?;
                let poses = bank.pose_plan(&bank_field)?;
                match (&poses, &truth) {
                    (Some(_), t) if !matches!(t, Truth::Chain { .. }) => {
                        return Err(invalid(
                            &bank_field("poses_deg"),
                            "a bank is scheduled over pose on a chain robot only",
                        ));
                    }
                    (Some(p), Truth::Chain { joints, .. })
                        if p.joints_rad.len() != joints.len() =>
                    {
                        return Err(invalid(
                            &bank_field("poses_deg"),
                            format!(
                                "{} joint grid(s) for a chain with {} joint(s): one list of angles per joint",
                                p.joints_rad.len(),
                                joints.len()
                            ),
                        ));
                    }
                    _ => {}
                }
                ObserverDesign::Bank {
                    spec: Box::new(spec),
                    poses,
                }
            }
            ObserverKind::PayloadEkf => ObserverDesign::PayloadEkf {
                input_std: e.input_std.unwrap_or(1e-5),
                mass_std_per_sqrt_s: e.mass_std_per_sqrt_s.unwrap_or(1e-3),
                initial_mass_std_kg: e.initial_mass_std_kg.unwrap_or(0.1),
            },
        };
        let form = match e.form {
            FormKind::Current => ObserverForm::Current,
            FormKind::Prediction => ObserverForm::Prediction,
        };
        estimators.push(EstimatorSpec {
            name: e.name.clone(),
            model: truth.description(),
            value,
            design,
            form,
        });
    }
    // The estimator an LQR reads: the one named, or the first.
    let control_estimator = || match &c.controller.estimator {
        Some(name) => c
            .estimators
            .iter()
            .position(|e| &e.name == name)
            .ok_or_else(|| {
                invalid(
                    "controller.estimator",
                    format!("no estimator named '{name}'"),
                )
            }),
        None => Ok(0),
    };
    let controller = match c.controller.kind {
        ControllerKind::OpenLoop => Controller::OpenLoop,
        ControllerKind::Lqr => Controller::Lqr {
            tip_acceleration_weight: c.controller.tip_acceleration_weight.unwrap_or(1.0),
            drive_position_weight: c.controller.drive_position_weight.unwrap_or(1e4),
            input_weight: c.controller.input_weight.unwrap_or(1e2),
            estimator: control_estimator()?,
        },
        ControllerKind::ScheduledLqr => Controller::ScheduledLqr {
            estimator: control_estimator()?,
        },
        ControllerKind::Pid => Controller::Pid {
            kp: c.controller.kp.unwrap_or(0.0),
            ki: c.controller.ki.unwrap_or(0.0),
            kd: c.controller.kd.unwrap_or(0.0),
        },
    };
    let shaper = match &c.motion.shaper {
        Some(s) => {
            let kind = match s.kind {
                ShaperName::Zv => ShaperKind::Zv,
                ShaperName::Zvd => ShaperKind::Zvd,
                ShaperName::Ei => ShaperKind::Ei,
            };
            let (Some(first), Description::Modal(source)) =
                (estimators.first(), truth.description())
            else {
                return Err(invalid(
                    "motion.shaper",
                    "shapes the reference for a modal model's mode: a state-space robot has no labelled modes",
                ));
            };
            let modal = source.model_at(first.value)?;
            let mode = modal
                .frequencies()
                .iter()
                .find(|f| f.label.key() == s.mode)
                .copied()
                .ok_or_else(|| {
                    let known: Vec<String> = modal.labels().iter().map(ModeLabel::key).collect();
                    invalid(
                        "motion.shaper.mode",
                        format!("no mode '{}' (known: {})", s.mode, known.join(", ")),
                    )
                })?;
            let zeta = mode.damping_ratio.unwrap_or(0.0).clamp(0.0, 0.99);
            Some(
                InputShaper::new(kind, std::f64::consts::TAU * mode.undamped_hz, zeta)
                    .map_err(|e| invalid("motion.shaper", e.to_string()))?,
            )
        }
        None => None,
    };
    let mut sensor_faults = Vec::with_capacity(c.sensor_faults.len());
    for (i, f) in c.sensor_faults.iter().enumerate() {
        let field = |name: &str| format!("sensor_faults[{i}].{name}");
        let sensor = truth
            .sensor_ids()
            .iter()
            .position(|s| *s == f.sensor)
            .ok_or_else(|| {
                invalid(
                    &field("sensor"),
                    format!("'{}' is not one of the run's sensors", f.sensor),
                )
            })?;
        let value = || {
            f.value.ok_or_else(|| {
                invalid(
                    &field("value"),
                    "required for kind = \"stuck\" and \"bias\"",
                )
            })
        };
        let kind = match f.kind {
            FaultName::Dead => SensorFaultKind::Dead,
            FaultName::Stuck => SensorFaultKind::Stuck(value()?),
            FaultName::Bias => SensorFaultKind::Bias(value()?),
        };
        sensor_faults.push(SensorFault {
            sensor,
            from_s: f.from_s,
            kind,
        });
    }
    let spec = RunSpec {
        truth,
        sample_rate_hz: c.sample_rate_hz,
        substeps: c.substeps,
        noise: SensorNoise {
            enabled: c.noise.enabled,
            encoder_resolution: c.noise.encoder_resolution,
            seed: c.noise.seed,
        },
        motion,
        shaper,
        controller,
        estimators,
        events: c
            .events
            .iter()
            .map(|e| PayloadEvent {
                t_s: e.t_s,
                tip_mass_kg: e.tip_mass_kg,
            })
            .collect(),
        sensor_faults,
        settle_window_s: c.settle.window_s,
        settle_tolerance_m_s2: c.settle.tolerance_m_s2,
    };
    Ok(spec)
}

/// The JSON report of a run.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct SimulationReport {
    /// Scenario name.
    pub scenario: String,
    /// Truth payload at the start, kg.
    pub truth_payload_kg: f64,
    /// Controller kind.
    pub controller: ControllerKind,
    /// Per estimator: name, modelled payload, observer, tip errors.
    pub estimators: Vec<EstimatorReport>,
    /// Longest §6.6.1 settle time over the moves, s (`null` if a move never settled).
    pub settle_time_s: Option<f64>,
    /// Σ (motion + settle time) over the moves, s (`null` if a move never settled).
    pub cycle_time_s: Option<f64>,
    /// Whether every signal stayed finite and bounded.
    pub stable: bool,
    /// LQR only: spectral radius of Ad − Bd·K on the controller's model.
    pub design_closed_loop_radius: Option<f64>,
    /// Scheduled LQR: Appendix A's slow-variation bound between neighbouring candidates.
    pub scheduling_variation: Option<f64>,
    /// Per move.
    pub moves: Vec<MoveReport>,
    /// Residual vibration (RMS tip acceleration over each dwell), m/s², per move; null for a
    /// dwell the run did not complete (it went unstable).
    pub residual_vibration_rms_m_s2: Vec<Option<f64>>,
    /// Payload estimate of the first payload-estimating estimator, [t_s, kg] every 10 ms.
    pub payload_estimate_kg: Vec<[f64; 2]>,
    /// That estimator's payload at the end of each move's dwell, kg.
    pub selected_at_end_of_moves_kg: Vec<Option<f64>>,
    /// Samples simulated.
    pub samples: usize,
}

/// One estimator's result.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct EstimatorReport {
    /// Name.
    pub name: String,
    /// Modelled payload, kg.
    pub model_payload_kg: f64,
    /// Observer kind.
    pub observer: ObserverKind,
    /// RMS tip-position error, m.
    pub tip_rms_error_m: f64,
    /// Peak tip-position error, m.
    pub tip_peak_error_m: f64,
    /// Samples refused.
    pub rejected_samples: usize,
    /// Final payload estimate, kg (payload-estimating observers only).
    pub final_payload_kg: Option<f64>,
    /// Final estimate of every identified parameter, by key (e.g. `cart_damping_n_s_m`).
    pub final_parameters: std::collections::BTreeMap<String, f64>,
    /// Id of the sensor a bank excluded as faulty, if any.
    pub excluded_sensor: Option<String>,
    /// Times a moving bank re-centred its grid.
    pub regrids: usize,
}

/// One move's result.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct MoveReport {
    /// Start of motion, s.
    pub start_s: f64,
    /// End of motion (and shaping), s.
    pub end_s: f64,
    /// Target.
    pub target: f64,
    /// §6.6.1 settle time after the motion, s.
    pub settle_time_s: Option<f64>,
    /// RMS tip acceleration over the dwell, m/s² (null if the run stopped before its end).
    pub residual_vibration_rms_m_s2: Option<f64>,
    /// 5 % settle time of the tip position, s.
    pub settle_5pct_s: Option<f64>,
    /// Log-decrement damping ratio (§5.6).
    pub damping_ratio: Option<f64>,
}

impl SimulationReport {
    /// Builds the report of `result` for scenario `c` run as `spec`.
    pub fn new(c: &ScenarioConfig, spec: &RunSpec, result: &RunResult) -> Self {
        let first_payload = result
            .trace
            .payload_estimate_kg
            .iter()
            .position(|p| !p.is_empty());
        Self {
            scenario: c.name.clone(),
            truth_payload_kg: spec.truth.value(),
            controller: c.controller.kind,
            estimators: result
                .estimators
                .iter()
                .zip(&c.estimators)
                .zip(&spec.estimators)
                .map(|((m, ec), es)| EstimatorReport {
                    name: m.name.clone(),
                    model_payload_kg: es.value,
                    observer: ec.observer,
                    tip_rms_error_m: m.tip_rms_error_m,
                    tip_peak_error_m: m.tip_peak_error_m,
                    rejected_samples: m.rejected_samples,
                    final_payload_kg: m.final_payload_kg,
                    final_parameters: m
                        .final_parameters
                        .iter()
                        .map(|(k, v)| ((*k).to_string(), *v))
                        .collect(),
                    excluded_sensor: m
                        .excluded_sensor
                        .map(|k| spec.truth.sensor_ids()[k].to_owned()),
                    regrids: m.regrids,
                })
                .collect(),
            settle_time_s: result.settle_time_s,
            cycle_time_s: result.cycle_time_s,
            stable: result.stable,
            design_closed_loop_radius: result.design_closed_loop_radius,
            scheduling_variation: result.scheduling_variation,
            residual_vibration_rms_m_s2: result
                .moves
                .iter()
                .map(|m| Some(m.residual_vibration_rms_m_s2).filter(|v| v.is_finite()))
                .collect(),
            payload_estimate_kg: first_payload
                .map(|i| {
                    let p = &result.trace.payload_estimate_kg[i];
                    let step = ((spec.sample_rate_hz / 100.0).round() as usize).max(1);
                    (0..p.len())
                        .step_by(step)
                        .map(|k| [result.trace.t_s[k], p[k]])
                        .collect()
                })
                .unwrap_or_default(),
            selected_at_end_of_moves_kg: first_payload
                .map(|i| {
                    result
                        .moves
                        .iter()
                        .map(|m| m.payload_at_end_kg[i])
                        .collect()
                })
                .unwrap_or_default(),
            moves: result
                .moves
                .iter()
                .map(|m| MoveReport {
                    start_s: m.start_s,
                    end_s: m.end_s,
                    target: m.target,
                    settle_time_s: m.settle_time_s,
                    residual_vibration_rms_m_s2: Some(m.residual_vibration_rms_m_s2)
                        .filter(|v| v.is_finite()),
                    settle_5pct_s: m.settle_5pct_s,
                    damping_ratio: m.damping_ratio,
                })
                .collect(),
            samples: result.trace.t_s.len(),
        }
    }
}

/// The trace as CSV: t_s, reference, command, tip_true_m, tip_acceleration_m_s2, payload_kg,
/// then `tip_est_NAME` per estimator and `payload_est_NAME` per payload-estimating one.
pub fn trace_csv(spec: &RunSpec, result: &RunResult) -> String {
    let t = &result.trace;
    let mut s = String::from("t_s,reference,command,tip_true_m,tip_acceleration_m_s2,payload_kg");
    let clean = |n: &str| n.replace([',', '\n', '"'], "_");
    for e in &spec.estimators {
        s.push_str(",tip_est_");
        s.push_str(&clean(&e.name));
    }
    for (e, p) in spec.estimators.iter().zip(&t.payload_estimate_kg) {
        if !p.is_empty() {
            s.push_str(",payload_est_");
            s.push_str(&clean(&e.name));
        }
    }
    s.push('\n');
    for k in 0..t.t_s.len() {
        s.push_str(&format!(
            "{:.6},{:.9},{:.9},{:.9},{:.6},{:.6}",
            t.t_s[k],
            t.reference[k],
            t.command[k],
            t.tip_true_m[k],
            t.tip_acceleration_m_s2[k],
            t.payload_kg[k]
        ));
        for est in &t.tip_estimate_m {
            s.push_str(&format!(",{:.9}", est[k]));
        }
        for p in t.payload_estimate_kg.iter().filter(|p| !p.is_empty()) {
            s.push_str(&format!(",{:.6}", p[k]));
        }
        s.push('\n');
    }
    s
}
