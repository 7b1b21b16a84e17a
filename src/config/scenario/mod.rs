//! The scenario file of `flexstate simulate` (TOML or JSON) and the run report.
//!
//! A scenario names a robot file (the truth plant, path relative to the scenario), the truth
//! payload, the sensors used, the motion cycle, the controller, the estimators (each with its
//! own modelled payload and observer design), payload events and the settle rule. It is
//! parsed into the core's `RunSpec`; the report's field names are a contract (README,
//! "Simulation JSON"). This file holds the file's tables; `spec` turns them into the core's
//! `RunSpec` (every key checked, refusals naming it), `report` the run's JSON and CSV.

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

mod report;
mod spec;

pub use report::{EstimatorReport, MoveReport, SimulationReport, trace_csv};
pub use spec::{parse_scenario, scenario_spec};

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
