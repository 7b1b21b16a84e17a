//! Why a bank could not be built: each error names the setting (`bank.<key>`, the core's
//! names, which the configuration layer maps to its file's keys) and, for a number, the
//! range allowed; a design that failed on one candidate names the candidate's parameter
//! values and keeps the numerical cause as its source.
//!
//! Not here: errors of a step (a refused sample is an [`ObserverError`]).

use thiserror::Error;

use crate::control::ControlError;
use crate::estimate::observer::ObserverError;
use crate::linalg::RiccatiError;
use crate::model::ModelError;

/// Everything that can go wrong while checking a [`super::BankSpec`] or building a bank.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum BankError {
    /// A setting is not finite or outside its range (the message names the key and the
    /// allowed range, as a robot's do).
    #[error(transparent)]
    Setting(#[from] ModelError),
    /// A count outside its range: axes, candidates per axis, models in the grid.
    #[error("{key} = {value} is out of range: allowed {min}..={max}")]
    Count {
        /// Setting.
        key: &'static str,
        /// The count given (or reached).
        value: usize,
        /// Smallest allowed.
        min: usize,
        /// Largest allowed.
        max: usize,
    },
    /// The state-difference sensors are not two different sensors of the robot.
    #[error(
        "bank.state_difference.sensors = [{a}, {b}]: two different sensor indices below {sensors} are needed"
    )]
    DifferenceSensors {
        /// First sensor index.
        a: usize,
        /// Second sensor index.
        b: usize,
        /// Sensors the robot has.
        sensors: usize,
    },
    /// W's diagonal does not have one weight per mode.
    #[error(
        "bank.state_difference.mode_weights: {given} weights for {modes} modes: one per mode, or none"
    )]
    ModeWeights {
        /// Weights given.
        given: usize,
        /// Modes of the model.
        modes: usize,
    },
    /// Two settings that do not go together, or a setting the robot cannot take.
    #[error("{key}: {reason}")]
    Unsupported {
        /// Setting.
        key: &'static str,
        /// Why.
        reason: &'static str,
    },
    /// The model is larger than the observer kernel takes.
    #[error("{key}: the model has {value} {what}: a bank takes at most {max}")]
    TooLarge {
        /// Setting the size comes from (`bank` for states, `sensors` for outputs).
        key: &'static str,
        /// States or outputs.
        what: &'static str,
        /// The model's count.
        value: usize,
        /// The kernel's cap.
        max: usize,
    },
    /// The grid's observers would take more memory than a bank may.
    #[error(
        "bank.axes: {models} models of {bytes_per_model} bytes exceed the bank memory cap of {cap_mib} MiB"
    )]
    Memory {
        /// Models in the grid.
        models: usize,
        /// Bytes one model's observers take.
        bytes_per_model: usize,
        /// The cap, MiB.
        cap_mib: usize,
    },
    /// A candidate's robot or model could not be built.
    #[error("bank.axes: candidate {values:?}: {source}")]
    Candidate {
        /// The candidate's parameter values.
        values: Vec<f64>,
        /// Why.
        source: ModelError,
    },
    /// A Kalman design (the high- or low-gain filter, or one without a sensor) has no
    /// stabilising solution for a candidate.
    #[error("{key}: candidate {values:?}: {source}")]
    Riccati {
        /// Which design.
        key: &'static str,
        /// The candidate's parameter values.
        values: Vec<f64>,
        /// Why.
        source: RiccatiError,
    },
    /// A candidate's innovation covariance is not positive definite, or its gains are not
    /// finite.
    #[error("bank: candidate {values:?}: {what}")]
    Degenerate {
        /// The candidate's parameter values.
        values: Vec<f64>,
        /// What failed.
        what: &'static str,
    },
    /// A candidate's scheduled LQR could not be designed.
    #[error("bank.scheduling: candidate {values:?}: {source}")]
    Lqr {
        /// The candidate's parameter values.
        values: Vec<f64>,
        /// Why.
        source: ControlError,
    },
    /// A candidate's local closed loop misses the stability margin (eq. 306).
    #[error(
        "bank.scheduling: the local closed loop of candidate {values:?} has |λ| = {radius:.6} > 1 − 2ε = {bound:.6}"
    )]
    Unstable {
        /// The candidate's parameter values.
        values: Vec<f64>,
        /// Its closed-loop spectral radius.
        radius: f64,
        /// 1 − 2ε.
        bound: f64,
    },
    /// The compact engine cannot take a candidate's model: its Ad has no well-conditioned
    /// 2×2 block-diagonal form, or it has no static equilibrium (a rigid-body mode).
    #[error(
        "bank.engine = compact: candidate {values:?}: {reason}; the vectorised engine takes any model"
    )]
    Compact {
        /// The candidate's parameter values.
        values: Vec<f64>,
        /// Why.
        reason: String,
    },
    /// A reference observer could not be built (shapes that cannot disagree by
    /// construction).
    #[error("bank: {0}")]
    Observer(#[from] ObserverError),
    /// The caller's [`super::BankBuilder`] lost a re-centred bank's build (its thread or
    /// task ended without a result).
    #[error("bank: the re-centred bank's build was lost")]
    BuildLost,
}

impl BankError {
    /// The setting the error is about (`bank.…`, or `sensors`), when it names one.
    pub fn key(&self) -> Option<&str> {
        match self {
            BankError::Setting(e) => e.field(),
            BankError::Count { key, .. }
            | BankError::Unsupported { key, .. }
            | BankError::TooLarge { key, .. }
            | BankError::Riccati { key, .. } => Some(key),
            BankError::Compact { .. } => Some("bank.engine"),
            BankError::DifferenceSensors { .. } => Some("bank.state_difference.sensors"),
            BankError::ModeWeights { .. } => Some("bank.state_difference.mode_weights"),
            BankError::Memory { .. } | BankError::Candidate { .. } => Some("bank.axes"),
            BankError::Lqr { .. } | BankError::Unstable { .. } => Some("bank.scheduling"),
            BankError::Degenerate { .. } | BankError::Observer(_) | BankError::BuildLost => None,
        }
    }
}
