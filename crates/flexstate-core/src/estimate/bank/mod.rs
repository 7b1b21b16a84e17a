//! The multiple-model adaptive estimator (thesis Chapter VI, §6.2–6.9): a bank of
//! sub-estimators over a grid of parameter candidates (1 to 3 axes), switching (MMSAE) or
//! weighted averaging (MMWAAE) of states and parameters.
//!
//! Sub-estimators ([`Scoring`]):
//! - high/low-gain output residual (§6.5.2.1, §6.6.1): a high-gain Kalman filter supplies
//!   the state, a low-gain one (the same design with the measurement noise inflated, so it
//!   follows the measurements only loosely and its residual reflects the model) scores the
//!   model by the low-passed, noise-normalised residual energy J_i = LPF_τ(Σ_s r_s²/σ_s²);
//!   weights: a local posterior over the best candidate and its grid neighbours, its
//!   temperature from the scores' curvature (`select::output_residual_posterior`);
//! - Bayesian residual likelihood (the classic MMAE), floored so a model can recover;
//! - state-estimate difference (§6.2, eq. 286–292): two single-sensor observers per model,
//!   γ = (ΛᵀΛ)⁻¹Λᵀδ_z, w = exp(−ρ·γᵀWγ)^p (see `state_difference_design` for Λ).
//!
//! The selected model is argmin J (switching, with hysteresis so near-equal models do not
//! chatter). The parameter estimate comes with its weighted spread, a coverage flag when the
//! best candidate sits on the edge of the grid, and an excitation flag when the residuals
//! are at the noise floor (J_max/J_min close to 1: nothing distinguishes the models, so the
//! parameter estimate is held — the persistence-of-excitation problem of §6.8.1 reported,
//! not hidden). A moving bank (`moving_dwell_s`) asks to be re-centred when the best
//! candidate stays on the edge ([`Bank::recentred`] builds the shifted bank inline,
//! [`Recentring`] off the sample path).
//!
//! With [`Scheduling`], each candidate also carries an output-weighted LQR gain designed on
//! its own model, every local closed loop checked at build time against |λ| ≤ 1 − 2ε
//! (Appendix A, eq. 306), and [`Bank::command`] applies the selected (or blended) gain; the
//! bank reports the slow-variation bound δ (eq. 307) between neighbouring candidates. With
//! [`FaultDetection`] (§6.9), a sensor found faulty by [`super::fault`] is excluded and every
//! candidate continues on gains designed without it.
//!
//! `Bank::new` builds every model and gain and allocates every buffer; `step` and `command`
//! allocate nothing. The observers run on the vectorised kernel of [`super::packed`] (eight
//! models per instruction, optionally over a caller's rayon pool) or, with
//! [`Engine::ScalarReference`], one [`LinearObserver`](crate::estimate::LinearObserver) pair per model — the plain reference
//! the kernel is tested against (the state-difference sub-estimator always runs there).
//! Not here: refining (rather than shifting) a moving grid, and fault detection together
//! with Bayesian or state-difference scoring.
//!
//! Layout: [`spec`] (the settings and their one check), [`BankError`], `candidate` (one
//! candidate's designs), `build` (the grid into an engine), `engines` (the packed kernel
//! and the scalar reference), `select` (selection and weights over the scores), `step`
//! (one sample), `scheduling` (the per-candidate LQR and the command), [`recentre`] (the
//! moving grid).

use std::sync::Arc;

use nalgebra::DVector;

mod build;
mod candidate;
mod engines;
mod error;
mod linear;
mod outputs;
mod pose;
pub mod recentre;
mod scheduling;
mod select;
pub mod spec;
mod step;

pub use crate::estimate::fault::FaultDetection;
use crate::estimate::fault::FaultMonitor;
use crate::model::{ModelSource, Robot};
use candidate::GainPair;
use engines::Observers;
pub use error::BankError;
pub use outputs::OutputPredictor;
pub use pose::PosePlan;
pub use recentre::{BankBuilder, BuildWhenDue, PendingBank, RecentrePlan, Recentring};
pub use select::INTERPOLATING_SHARPNESS;
pub use spec::{
    Axis, BankSpec, Engine, MAX_BANK_BYTES, MAX_MODELS, Parameter, Scheduling, Scoring, Selection,
    StateDifference,
};

/// What the bank reports per sample.
#[derive(Debug, Clone, PartialEq)]
pub struct BankEstimate {
    /// State estimate (of the selected model, or weighted).
    pub state: DVector<f64>,
    /// Parameter estimate per axis.
    pub parameters: Vec<f64>,
    /// Weighted standard deviation of each parameter over the candidates.
    pub spread: Vec<f64>,
    /// Normalised weights per candidate.
    pub weights: DVector<f64>,
    /// Index of the selected (best) candidate.
    pub selected: usize,
    /// The best candidate is on the edge of the grid along some axis.
    pub at_grid_edge: bool,
    /// Residuals are at the noise floor: the parameter estimate is held.
    pub low_excitation: bool,
    /// Tip position of the estimate, m.
    pub tip_position_m: f64,
    /// Tip velocity of the estimate, m/s.
    pub tip_velocity_m_s: f64,
    /// The sensor excluded as faulty, if any (fault detection only).
    pub excluded_sensor: Option<usize>,
    /// Moving bank: the truth looks outside the grid; call [`Bank::recentred`].
    pub regrid_suggested: bool,
    /// How the sample's readings were used.
    pub measurement: MeasurementUse,
}

/// How a step used the sample's readings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MeasurementUse {
    /// Every reading ([`Bank::step`]).
    #[default]
    AllSensors,
    /// All but this one: the state is the candidates' leave-one-out observers' (fault
    /// detection configured, one unusable reading).
    WithoutSensor(usize),
    /// None: the observers' open-loop prediction (no fault detection, or more than one
    /// unusable reading).
    PredictOnly,
}

#[derive(Clone)]
struct Candidate {
    tip_row: DVector<f64>,
    tip_velocity_row: DVector<f64>,
    /// Scheduled LQR gain (1 × n) and the model's equilibrium per unit input.
    lqr: Option<(DVector<f64>, DVector<f64>)>,
    /// Per excluded sensor k: the high- and low-gain L designed without it, widened with a
    /// zero column k (fault detection only).
    without_sensor: Vec<GainPair>,
}

/// The estimator bank. A clone is an independent bank in the same state (sharing the
/// thread pool, if any).
#[derive(Clone)]
pub struct Bank {
    candidates: Vec<Candidate>,
    observers: Observers,
    /// Every model's score, refreshed each step.
    scores: Vec<f64>,
    n_states: usize,
    /// The input of the previous sample (the observers' z̄ uses it).
    last_u: f64,
    pool: Option<Arc<rayon::ThreadPool>>,
    /// Sensor-fault monitor (fault detection only).
    monitor: Option<FaultMonitor>,
    arch: pulp::Arch,
    zbuf: DVector<f64>,
    grid: Vec<Vec<f64>>,
    /// `[candidate][axis]` index along each axis.
    grid_index: Vec<Vec<usize>>,
    axis_len: Vec<usize>,
    inv_noise_var: Vec<f64>,
    alpha: f64,
    spec: BankSpec,
    selected: usize,
    held_parameters: Vec<f64>,
    samples: u64,
    /// Largest ‖Ã_i − Ã_j‖ between neighbouring candidates' closed loops (Appendix A's δ).
    closed_loop_variation: Option<f64>,
    /// Each candidate's closed-loop |λ|max, in candidate order (empty without scheduling).
    closed_loop_radii: Vec<f64>,
    pred: DVector<f64>,
    /// Where the candidates' models come from (a moving bank rebuilds from it); `None` for
    /// a state-space robot's bank, which cannot move.
    source: Option<ModelSource>,
    sample_rate_hz: f64,
    /// Consecutive excited samples with the best candidate on the grid's edge.
    edge_samples: usize,
    /// A pose-scheduled bank's grid of models over the joint angles ([`Bank::set_pose`]).
    schedule: Option<Box<pose::PoseSchedule>>,
}

impl std::fmt::Debug for Bank {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bank")
            .field("models", &self.candidates.len())
            .field("selected", &self.selected)
            .finish_non_exhaustive()
    }
}

impl Bank {
    /// Builds every candidate model and its two filters for `robot` (its sensors are the
    /// bank's outputs) at `sample_rate_hz`, starting at rest at input `u0`.
    pub fn new(
        robot: &Robot,
        spec: BankSpec,
        sample_rate_hz: f64,
        u0: f64,
    ) -> Result<Self, BankError> {
        Self::build(
            &ModelSource::Link(robot.clone()),
            spec,
            sample_rate_hz,
            u0,
            None,
        )
    }

    /// As [`Bank::new`] for any model source: an imported modal robot's candidates are
    /// its models at the axis values (`ModalRobot::model_at`: listed sets exactly,
    /// interpolated between them).
    pub fn from_source(
        source: &ModelSource,
        spec: BankSpec,
        sample_rate_hz: f64,
        u0: f64,
    ) -> Result<Self, BankError> {
        Self::build(source, spec, sample_rate_hz, u0, None)
    }

    /// As [`Bank::new`], building the candidates on `pool`'s threads and attaching the pool
    /// for the steps ([`Bank::set_thread_pool`]). The bank is the same as one built by
    /// `new`, bit for bit.
    pub fn with_pool(
        robot: &Robot,
        spec: BankSpec,
        sample_rate_hz: f64,
        u0: f64,
        pool: Arc<rayon::ThreadPool>,
    ) -> Result<Self, BankError> {
        Self::build(
            &ModelSource::Link(robot.clone()),
            spec,
            sample_rate_hz,
            u0,
            Some(pool),
        )
    }

    /// Spreads large banks' steps over `pool`'s threads (the core starts none of its own).
    /// Results do not depend on the pool or its size; banks under a few hundred models
    /// step on the calling thread regardless.
    pub fn set_thread_pool(&mut self, pool: Option<Arc<rayon::ThreadPool>>) {
        self.pool = pool;
    }

    /// The engine stepping the observers.
    pub fn engine(&self) -> Engine {
        self.observers.engine()
    }

    /// The bank's axes.
    pub fn axes(&self) -> &[Axis] {
        &self.spec.axes
    }

    /// Index of the tip-mass axis, if the bank has one.
    pub fn payload_axis(&self) -> Option<usize> {
        self.spec
            .axes
            .iter()
            .position(|a| a.parameter == Parameter::TipMassKg)
    }

    /// Number of candidate models.
    pub fn len(&self) -> usize {
        self.candidates.len()
    }

    /// True if the bank has no models (never after `new`).
    pub fn is_empty(&self) -> bool {
        self.candidates.is_empty()
    }

    /// Parameter values of candidate `i`.
    pub fn candidate(&self, i: usize) -> &[f64] {
        &self.grid[i]
    }

    /// Largest closed-loop spectral radius over the candidates (scheduling only).
    pub fn closed_loop_radius(&self) -> Option<f64> {
        self.closed_loop_radii.iter().copied().reduce(f64::max)
    }

    /// Each candidate's closed-loop spectral radius |λ(A − BK)|max, in candidate order
    /// (each checked against 1 − 2ε, eq. 306; empty without scheduling).
    pub fn closed_loop_radii(&self) -> &[f64] {
        &self.closed_loop_radii
    }

    /// Largest ‖(A − BK)_i − (A − BK)_j‖ between neighbouring candidates: the slow-variation
    /// bound δ of Appendix A (eq. 307) the scheduled loop relies on (scheduling only).
    pub fn closed_loop_variation(&self) -> Option<f64> {
        self.closed_loop_variation
    }

    /// An estimate with buffers sized for this bank (allocate once, reuse every step).
    pub fn new_estimate(&self) -> BankEstimate {
        let n = self.n_states;
        let axes = self.spec.axes.len();
        BankEstimate {
            state: DVector::zeros(n),
            parameters: vec![0.0; axes],
            spread: vec![0.0; axes],
            weights: DVector::zeros(self.len()),
            selected: 0,
            at_grid_edge: false,
            low_excitation: true,
            tip_position_m: 0.0,
            tip_velocity_m_s: 0.0,
            excluded_sensor: None,
            regrid_suggested: false,
            measurement: MeasurementUse::AllSensors,
        }
    }
}
