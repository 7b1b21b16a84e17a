//! The multiple-model adaptive estimator (thesis Chapter VI, §6.2–6.9): a bank of
//! sub-estimators over a grid of parameter candidates (1 to 3 axes), switching (MMSAE) or
//! weighted averaging (MMWAAE) of states and parameters.
//!
//! Sub-estimators ([`Scoring`]):
//! - high/low-gain output residual (§6.5.2.1, §6.6.1): a high-gain Kalman filter supplies
//!   the state, a low-gain one (the same design with the measurement noise inflated, so it
//!   follows the measurements only loosely and its residual reflects the model) scores the
//!   model by the low-passed, noise-normalised residual energy J_i = LPF_τ(Σ_s r_s²/σ_s²);
//!   weights w_i ∝ exp(−ρ·(J_i/J_min − 1));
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
//! [`super::moving::Recentring`] off the sample path).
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
//! [`Engine::ScalarReference`], one [`LinearObserver`] pair per model — the plain reference
//! the kernel is tested against (the state-difference sub-estimator always runs there).
//! Not here: refining (rather than shifting) a moving grid, and fault detection together
//! with Bayesian or state-difference scoring.

use std::sync::Arc;

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

use super::design::{KalmanDesign, NoiseModel};
use super::fault::{FaultDetection, FaultMonitor, SubsetObservers, widen_gain};
use super::observer::{LinearObserver, ObserverError, ObserverForm};
use super::packed::{self, PackedBank, PackedModel, PackedScoring};
use crate::control::{Lqr, OutputPenalty};
use crate::model::{
    BeltSpec, DiscreteModel, DriveSpec, Measurement, ModalModel, ModelError, Robot,
};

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
    /// One [`LinearObserver`] pair per model: the plain reference, slower.
    ScalarReference,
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
    fn apply(self, robot: &Robot, value: f64) -> Result<Robot, ModelError> {
        let mut s = robot.spec().clone();
        match self {
            Parameter::TipMassKg => s.tip.mass_kg = value,
            Parameter::StructuralDampingS => s.link.structural_damping_s = value,
            Parameter::CartDampingNsM | Parameter::BeltStiffnessNM => match &mut s.drive {
                DriveSpec::Gantry {
                    cart_damping_n_s_m,
                    belt,
                    ..
                } => {
                    if self == Parameter::CartDampingNsM {
                        *cart_damping_n_s_m = value;
                    } else {
                        *belt = BeltSpec::Stiffness {
                            stiffness_n_m: value,
                        };
                    }
                }
                DriveSpec::Rotary { .. } => {
                    return Err(ModelError::Inconsistent {
                        field: "bank.axes".into(),
                        reason: "cart damping and belt stiffness exist only on a gantry".into(),
                    });
                }
            },
        }
        Robot::new(s)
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
    /// ρ of the weights w ∝ exp(−ρ(J/J_min − 1)).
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
    /// (`BankEstimate::regrid_suggested`) and [`Bank::recentred`] builds the bank again
    /// with that axis's grid centred on it, same spacing.
    pub moving_dwell_s: Option<f64>,
}

impl BankSpec {
    /// Everything about the spec that holds whatever the robot: the grid (1 to 3 axes of
    /// finite candidates, each within its parameter's range, at most `MAX_MODELS` in all),
    /// the filter, score and selection settings, scheduling weights, moving and fault
    /// settings, for a robot with `sensors` sensors (`usize::MAX` before one is known).
    /// `Bank::new` runs it first; the service runs it when a bank is configured, so a stored
    /// bank fails a run only on what depends on the robot.
    pub fn check(&self, sensors: usize) -> Result<(), ModelError> {
        if self.axes.is_empty() || self.axes.len() > 3 {
            return Err(ModelError::inconsistent(
                "bank.axes",
                format!("{} axes given: allowed 1..=3", self.axes.len()),
            ));
        }
        let mut total: usize = 1;
        for (i, a) in self.axes.iter().enumerate() {
            if a.values.is_empty() || a.values.iter().any(|v| !v.is_finite()) {
                return Err(ModelError::inconsistent(
                    &format!("bank.axes[{i}].values"),
                    "needs finite candidate values",
                ));
            }
            for v in &a.values {
                a.parameter.check_value(*v)?;
            }
            total = total
                .checked_mul(a.values.len())
                .filter(|t| *t <= MAX_MODELS)
                .ok_or_else(|| {
                    ModelError::inconsistent(
                        "bank.axes",
                        format!("the grid exceeds {MAX_MODELS} models"),
                    )
                })?;
        }
        // Magnitudes far past any real setting would overflow the Riccati and LQR designs
        // of every candidate (a noise of 1e308): the ranges keep them well inside f64.
        use crate::model::error::{Bound::Closed, Bound::Open, check_range};
        let hg = &self.high_gain;
        check_range(
            "bank.input_std",
            hg.input_std,
            Closed(0.0),
            Closed(1.0),
            "m",
        )?;
        check_range(
            "bank.state_variance",
            hg.state_variance,
            Closed(0.0),
            Closed(1.0),
            "",
        )?;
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
            check_range(
                "bank.scheduling.margin",
                sch.margin,
                Closed(0.0),
                Open(0.5),
                "",
            )?;
            let w = sch.tip_acceleration_weight;
            check_range(
                "bank.scheduling.tip_acceleration_weight",
                w,
                Closed(0.0),
                Closed(1e9),
                "(m/s²)⁻²",
            )?;
            let w = sch.drive_position_weight;
            check_range(
                "bank.scheduling.drive_position_weight",
                w,
                Closed(0.0),
                Closed(1e12),
                "m⁻²",
            )?;
            let w = sch.input_weight;
            check_range(
                "bank.scheduling.input_weight",
                w,
                Closed(1e-9),
                Closed(1e12),
                "m⁻²",
            )?;
        }
        if let Scoring::StateDifference(sd) = &self.scoring {
            let [a, b] = sd.sensors;
            if a >= sensors || b >= sensors || a == b {
                return Err(ModelError::inconsistent(
                    "bank.state_difference.sensors",
                    format!("[{a}, {b}]: two different sensor indices below {sensors} are needed"),
                ));
            }
            let p = sd.exponent;
            check_range(
                "bank.state_difference.exponent",
                p,
                Open(0.0),
                Closed(10.0),
                "",
            )?;
            for w in &sd.mode_weights {
                check_range(
                    "bank.state_difference.mode_weights",
                    *w,
                    Closed(0.0),
                    Closed(1e9),
                    "",
                )?;
            }
        }
        if let Some(d) = self.moving_dwell_s {
            check_range("bank.moving_dwell_s", d, Open(0.0), Closed(3600.0), "s")?;
        }
        if let Some(fd) = self.fault_detection {
            fd.check(sensors)?;
            if self.scoring != Scoring::OutputResidual {
                return Err(ModelError::inconsistent(
                    "bank.fault_detection",
                    "fault detection works with output_residual scoring only",
                ));
            }
        }
        Ok(())
    }
}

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
}

/// A high- and a low-gain observer gain.
type GainPair = (DMatrix<f64>, DMatrix<f64>);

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

/// Candidates built per chunk (bounds the memory held between building and packing).
const BUILD_CHUNK: usize = 1024;

/// One candidate as built, before it is packed.
struct Built {
    values: Vec<f64>,
    index: Vec<usize>,
    z0: DVector<f64>,
    tip_row: DVector<f64>,
    tip_velocity_row: DVector<f64>,
    dm: DiscreteModel,
    l_high: DMatrix<f64>,
    l_low: DMatrix<f64>,
    s_inv: DMatrix<f64>,
    log_det_s: f64,
    lqr: Option<BuiltLqr>,
    /// Single-sensor models and gains, and (ΛᵀΛ)⁻¹Λᵀ (state-difference scoring).
    diff: Option<BuiltDiff>,
    /// Fault detection: the monitor's subset observers and the gains without each sensor.
    fault: Option<(SubsetObservers, Vec<GainPair>)>,
}

struct BuiltDiff {
    models: [DiscreteModel; 2],
    gains: [DMatrix<f64>; 2],
    lambda_pinv: DMatrix<f64>,
}

struct BuiltLqr {
    closed: DMatrix<f64>,
    radius: f64,
    gain: DVector<f64>,
    z_unit: DVector<f64>,
}

/// The two single-sensor observers of the state-difference sub-estimator and (ΛᵀΛ)⁻¹Λᵀ.
#[derive(Clone)]
struct DiffObservers {
    a: LinearObserver,
    b: LinearObserver,
    lambda_pinv: DMatrix<f64>,
}

/// One model's observers on the reference engine.
#[derive(Clone)]
struct ReferencePair {
    high: LinearObserver,
    low: LinearObserver,
    diff: Option<DiffObservers>,
    /// S⁻¹ and ln det S of the high-gain filter's innovations (Bayesian scoring).
    s_inv: DMatrix<f64>,
    log_det_s: f64,
    score: f64,
}

/// The observers of every candidate, on one engine.
#[derive(Clone)]
enum Observers {
    Packed(PackedBank),
    Reference(Vec<ReferencePair>),
}

impl Observers {
    fn scores_into(&self, out: &mut [f64]) {
        match self {
            Observers::Packed(p) => p.scores_into(out),
            Observers::Reference(r) => {
                for (o, c) in out.iter_mut().zip(r) {
                    *o = c.score;
                }
            }
        }
    }

    fn set_scores(&mut self, scores: &[f64]) {
        match self {
            Observers::Packed(p) => p.set_scores(scores),
            Observers::Reference(r) => {
                for (c, s) in r.iter_mut().zip(scores) {
                    c.score = *s;
                }
            }
        }
    }

    /// Restarts every observer of model `i` from `z` (input `u_prev` held) with score 0.
    fn reset_model(&mut self, i: usize, z: &DVector<f64>, u_prev: f64) {
        match self {
            Observers::Packed(p) => p.reset_model(i, z),
            Observers::Reference(pairs) => {
                // Shapes match by construction, so these cannot fail.
                let c = &mut pairs[i];
                let _ = c.high.reset(z, u_prev);
                let _ = c.low.reset(z, u_prev);
                if let Some(d) = c.diff.as_mut() {
                    let _ = d.a.reset(z, u_prev);
                    let _ = d.b.reset(z, u_prev);
                }
                c.score = 0.0;
            }
        }
    }

    /// Replaces model `i`'s high- and low-gain observer gains in place.
    fn set_gains(&mut self, i: usize, high: &DMatrix<f64>, low: &DMatrix<f64>) {
        match self {
            Observers::Packed(p) => p.set_gains(i, high, low),
            Observers::Reference(pairs) => {
                // Shapes match by construction.
                let _ = pairs[i].high.set_gain(high);
                let _ = pairs[i].low.set_gain(low);
            }
        }
    }

    fn high_state_into(&self, i: usize, out: &mut [f64]) {
        match self {
            Observers::Packed(p) => p.high_state_into(i, out),
            Observers::Reference(r) => out.copy_from_slice(r[i].high.state().as_slice()),
        }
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
    /// State-difference scratch: δ_z, γ, and W's diagonal.
    delta: DVector<f64>,
    gamma: DVector<f64>,
    mode_weights: Vec<f64>,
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
    /// Largest closed-loop |λ| over the candidates.
    closed_loop_radius: Option<f64>,
    pred: DVector<f64>,
    /// What the bank was built from (the moving bank rebuilds from it).
    robot: Robot,
    sample_rate_hz: f64,
    /// Consecutive excited samples with the best candidate on the grid's edge.
    edge_samples: usize,
}

impl std::fmt::Debug for Bank {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bank")
            .field("models", &self.candidates.len())
            .field("selected", &self.selected)
            .finish_non_exhaustive()
    }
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
    sensors: &[crate::model::SensorSpec],
    sd: &StateDifference,
    noise: &NoiseModel,
) -> Result<BuiltDiff, ModelError> {
    let modes = modal.modes();
    let [a, b] = sd.sensors;
    if a >= sensors.len() || b >= sensors.len() || a == b {
        return Err(ModelError::inconsistent(
            "bank.state_difference.sensors",
            format!(
                "[{a}, {b}]: two different sensor indices below {} are needed",
                sensors.len()
            ),
        ));
    }
    if !(sd.exponent.is_finite() && sd.exponent > 0.0) {
        return Err(ModelError::inconsistent(
            "bank.state_difference.exponent",
            "must be positive",
        ));
    }
    if !(sd.mode_weights.is_empty() || sd.mode_weights.len() == modes)
        || sd
            .mode_weights
            .iter()
            .any(|w| !(w.is_finite() && *w >= 0.0))
    {
        return Err(ModelError::inconsistent(
            "bank.state_difference.mode_weights",
            format!("expected {modes} finite weights ≥ 0 (one per mode), or none"),
        ));
    }
    if modal.omega_sq().iter().any(|w2| *w2 <= 0.0) {
        return Err(ModelError::inconsistent(
            "bank.scoring",
            "the state-difference sub-estimator needs a model without rigid-body modes (Ω² > 0)",
        ));
    }
    let single = |k: usize| -> Result<(DiscreteModel, DMatrix<f64>), ModelError> {
        let model = dm.with_outputs(modal.outputs(std::slice::from_ref(&sensors[k])));
        let gain = KalmanDesign {
            noise: noise.clone(),
        }
        .gains(&model)
        .map_err(|e| ModelError::inconsistent("bank.high_gain", e.to_string()))?
        .current;
        Ok((model, gain))
    };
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

impl Bank {
    /// Builds every candidate model and its two filters for `robot` (its sensors are the
    /// bank's outputs) at `sample_rate_hz`, starting at rest at input `u0`.
    pub fn new(
        robot: &Robot,
        spec: BankSpec,
        sample_rate_hz: f64,
        u0: f64,
    ) -> Result<Self, ModelError> {
        Self::build(robot, spec, sample_rate_hz, u0, None)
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
    ) -> Result<Self, ModelError> {
        Self::build(robot, spec, sample_rate_hz, u0, Some(pool))
    }

    fn build(
        robot: &Robot,
        spec: BankSpec,
        sample_rate_hz: f64,
        u0: f64,
        pool: Option<Arc<rayon::ThreadPool>>,
    ) -> Result<Self, ModelError> {
        spec.check(robot.sensors().len())?;
        if robot.sensors().is_empty() {
            return Err(ModelError::inconsistent(
                "sensors",
                "a bank needs at least one sensor",
            ));
        }
        let axis_len: Vec<usize> = spec.axes.iter().map(|a| a.values.len()).collect();
        let total: usize = axis_len.iter().product();
        // Everything one candidate needs, built independently of the others.
        let build = |flat: usize| -> Result<Built, ModelError> {
            let mut rem = flat;
            let mut values = Vec::with_capacity(spec.axes.len());
            let mut index = Vec::with_capacity(spec.axes.len());
            let mut model_robot = robot.clone();
            for a in &spec.axes {
                let k = rem % a.values.len();
                rem /= a.values.len();
                model_robot = a.parameter.apply(&model_robot, a.values[k])?;
                values.push(a.values[k]);
                index.push(k);
            }
            let modal = ModalModel::new(&model_robot)?;
            let dm =
                DiscreteModel::new(&modal, sample_rate_hz, modal.outputs(model_robot.sensors()))?;
            let riccati = |e: crate::linalg::RiccatiError| {
                ModelError::inconsistent("bank.high_gain", e.to_string())
            };
            let high_gains = KalmanDesign {
                noise: spec.high_gain.clone(),
            }
            .gains(&dm)
            .map_err(riccati)?;
            let low_gains = KalmanDesign {
                noise: spec.high_gain.clone(),
            }
            .gains(&dm.with_noise_scaled(spec.low_gain_noise_factor.sqrt()))
            .map_err(riccati)?;
            let lqr = match spec.scheduling {
                Some(sch) => {
                    let l = modal.link_length_m();
                    let design = Lqr::output_weighted(
                        &dm,
                        &[
                            OutputPenalty {
                                row: modal.output_row(Measurement::Acceleration, l),
                                weight: sch.tip_acceleration_weight,
                            },
                            OutputPenalty {
                                row: modal.output_row(Measurement::Position, 0.0),
                                weight: sch.drive_position_weight,
                            },
                        ],
                        sch.input_weight,
                    )
                    .map_err(|e| ModelError::inconsistent("bank.scheduling", e.to_string()))?;
                    let radius = design.closed_loop_radius();
                    if radius > 1.0 - 2.0 * sch.margin {
                        return Err(ModelError::inconsistent(
                            "bank.scheduling",
                            format!(
                                "the local closed loop of candidate {:?} has |λ| = {radius:.6} > 1 − 2ε = {:.6}",
                                values,
                                1.0 - 2.0 * sch.margin
                            ),
                        ));
                    }
                    Some(BuiltLqr {
                        closed: &dm.ad - &dm.bd * &design.gain,
                        radius,
                        gain: design.gain.row(0).transpose(),
                        z_unit: modal.equilibrium(1.0),
                    })
                }
                None => None,
            };
            let c = &dm.outputs.c;
            let s_mat = c * &high_gains.riccati.x * c.transpose() + &high_gains.r;
            let chol = s_mat.cholesky().ok_or_else(|| {
                ModelError::inconsistent("bank", "innovation covariance is not positive definite")
            })?;
            let log_det_s = 2.0 * chol.l().diagonal().iter().map(|d| d.ln()).sum::<f64>();
            let s_inv = chol.inverse();
            if ![&high_gains.current, &low_gains.current, &s_inv]
                .iter()
                .all(|m| m.iter().all(|x| x.is_finite()))
            {
                return Err(ModelError::inconsistent(
                    "bank",
                    format!("candidate {values:?}: non-finite observer gains"),
                ));
            }
            let diff = match &spec.scoring {
                Scoring::StateDifference(sd) => Some(state_difference_design(
                    &modal,
                    &dm,
                    model_robot.sensors(),
                    sd,
                    &spec.high_gain,
                )?),
                _ => None,
            };
            let fault = match spec.fault_detection {
                Some(fd) => {
                    let sensors = model_robot.sensors();
                    let monitor_noise = NoiseModel {
                        input_std: spec.high_gain.input_std,
                        state_variance: fd.state_variance,
                    };
                    let subsets = SubsetObservers::new(&modal, &dm, sensors, &monitor_noise, u0)?;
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
                            .map_err(riccati)
                        };
                        without.push((design(&reduced)?, design(&inflated)?));
                    }
                    Some((subsets, without))
                }
                None => None,
            };
            Ok(Built {
                fault,
                diff,
                values,
                index,
                z0: modal.equilibrium(u0),
                tip_row: modal.tip_position().c.transpose(),
                tip_velocity_row: modal.tip_velocity().c.transpose(),
                dm,
                l_high: high_gains.current,
                l_low: low_gains.current,
                s_inv,
                log_det_s,
                lqr,
            })
        };
        let mut closed_loops = Vec::new();
        let mut worst_radius: f64 = 0.0;
        let mut candidates = Vec::with_capacity(total);
        let mut grid = Vec::with_capacity(total);
        let mut grid_index = Vec::with_capacity(total);
        // The first candidate fixes the dimensions, checked against the caps before the
        // rest is built; the rest is built in chunks (in parallel on a pool) and stored in
        // candidate order.
        let mut monitor_candidates = Vec::new();
        let first = build(0)?;
        let mut observers = Self::allocate(&spec, total, &first.dm)?;
        let mut pending = vec![Ok(first)];
        let mut next = 1;
        loop {
            for built in pending.drain(..) {
                let b = built?;
                match &mut observers {
                    Observers::Packed(p) => {
                        let second = match spec.scoring {
                            Scoring::Bayesian { .. } => &b.s_inv,
                            _ => &b.l_low,
                        };
                        let flat = candidates.len();
                        p.set_model(
                            flat,
                            &PackedModel {
                                ad: &b.dm.ad,
                                bd: &b.dm.bd.column(0).into_owned(),
                                c: &b.dm.outputs.c,
                                d: &b.dm.outputs.d.column(0).into_owned(),
                                l_high: &b.l_high,
                                second,
                                log_det_s: b.log_det_s,
                            },
                        );
                        p.reset_model(flat, &b.z0);
                    }
                    Observers::Reference(r) => {
                        let observer = |l| -> Result<LinearObserver, ModelError> {
                            let mut o = LinearObserver::new(&b.dm, l, ObserverForm::Current)
                                .map_err(|e: ObserverError| {
                                    ModelError::inconsistent("bank", e.to_string())
                                })?;
                            o.reset(&b.z0, u0)
                                .map_err(|e| ModelError::inconsistent("bank", e.to_string()))?;
                            Ok(o)
                        };
                        let diff = match &b.diff {
                            Some(d) => {
                                let single = |k: usize| -> Result<LinearObserver, ModelError> {
                                    let mut o = LinearObserver::new(
                                        &d.models[k],
                                        d.gains[k].clone(),
                                        ObserverForm::Current,
                                    )
                                    .map_err(|e| ModelError::inconsistent("bank", e.to_string()))?;
                                    o.reset(&b.z0, u0).map_err(|e| {
                                        ModelError::inconsistent("bank", e.to_string())
                                    })?;
                                    Ok(o)
                                };
                                Some(DiffObservers {
                                    a: single(0)?,
                                    b: single(1)?,
                                    lambda_pinv: d.lambda_pinv.clone(),
                                })
                            }
                            None => None,
                        };
                        r.push(ReferencePair {
                            diff,
                            high: observer(b.l_high.clone())?,
                            low: observer(b.l_low.clone())?,
                            s_inv: b.s_inv.clone(),
                            log_det_s: b.log_det_s,
                            score: 0.0,
                        });
                    }
                }
                let lqr = b.lqr.map(|l| {
                    closed_loops.push(l.closed);
                    worst_radius = worst_radius.max(l.radius);
                    (l.gain, l.z_unit)
                });
                let without_sensor = match b.fault {
                    Some((subsets, without)) => {
                        monitor_candidates.push(subsets);
                        without
                    }
                    None => Vec::new(),
                };
                candidates.push(Candidate {
                    tip_row: b.tip_row,
                    tip_velocity_row: b.tip_velocity_row,
                    lqr,
                    without_sensor,
                });
                grid.push(b.values);
                grid_index.push(b.index);
            }
            if next == total {
                break;
            }
            let range = next..(next + BUILD_CHUNK).min(total);
            next = range.end;
            pending = match pool.as_deref() {
                Some(p) => p.install(|| range.into_par_iter().map(&build).collect()),
                None => range.map(&build).collect(),
            };
        }
        let inv_noise_var = robot
            .sensors()
            .iter()
            .map(|s| 2.0 / (s.noise_density * s.noise_density * sample_rate_hz))
            .collect();
        let alpha = 1.0 - (-1.0 / (spec.weight_time_constant_s * sample_rate_hz)).exp();
        let held_parameters = (0..spec.axes.len()).map(|a| grid[0][a]).collect();
        // Appendix A: the scheduled loop is exponentially stable if the closed-loop matrices
        // vary slowly; report the largest jump between neighbouring candidates (flat index
        // neighbours along the first axis, and across axes).
        let closed_loop_variation = (!closed_loops.is_empty()).then(|| {
            let mut worst: f64 = 0.0;
            for i in 0..closed_loops.len() {
                let mut stride = 1;
                for &len in &axis_len {
                    let k = (i / stride) % len;
                    if k + 1 < len {
                        worst = worst.max((&closed_loops[i] - &closed_loops[i + stride]).norm());
                    }
                    stride *= len;
                }
            }
            worst
        });
        let n_states = candidates[0].tip_row.len();
        let monitor = match spec.fault_detection {
            Some(fd) => Some(FaultMonitor::new(
                monitor_candidates,
                robot.sensors(),
                fd,
                sample_rate_hz,
            )?),
            None => None,
        };
        Ok(Self {
            monitor,
            candidates,
            observers,
            scores: vec![0.0; total],
            n_states,
            last_u: u0,
            pool,
            arch: pulp::Arch::new(),
            zbuf: DVector::zeros(n_states),
            delta: DVector::zeros(n_states),
            gamma: DVector::zeros(n_states / 2),
            mode_weights: match &spec.scoring {
                Scoring::StateDifference(sd) if !sd.mode_weights.is_empty() => {
                    sd.mode_weights.clone()
                }
                _ => vec![1.0; n_states / 2],
            },
            grid,
            grid_index,
            axis_len,
            inv_noise_var,
            alpha,
            spec,
            selected: 0,
            held_parameters,
            samples: 0,
            closed_loop_radius: closed_loop_variation.map(|_| worst_radius),
            closed_loop_variation,
            pred: DVector::zeros(n_states),
            robot: robot.clone(),
            sample_rate_hz,
            edge_samples: 0,
        })
    }

    /// Checks the model's size against the kernel's caps and the memory cap, then allocates
    /// the observers' storage for `total` models.
    fn allocate(
        spec: &BankSpec,
        total: usize,
        dm: &DiscreteModel,
    ) -> Result<Observers, ModelError> {
        let (n, p) = (dm.ad.nrows(), dm.outputs.c.nrows());
        if n > packed::MAX_STATES {
            return Err(ModelError::inconsistent(
                "bank",
                format!(
                    "the model has {n} states: a bank takes at most {}",
                    packed::MAX_STATES
                ),
            ));
        }
        if p > packed::MAX_OUTPUTS {
            return Err(ModelError::inconsistent(
                "sensors",
                format!("{p} outputs: a bank takes at most {}", packed::MAX_OUTPUTS),
            ));
        }
        let scoring = match spec.scoring {
            Scoring::Bayesian { .. } => PackedScoring::Likelihood,
            _ => PackedScoring::LowGainResidual,
        };
        // Both engines hold about the same: matrices, gains and states per model.
        let per_model = PackedBank::bytes_per_model_for(n, p, scoring);
        if total
            .checked_mul(per_model)
            .is_none_or(|b| b > MAX_BANK_BYTES)
        {
            return Err(ModelError::inconsistent(
                "bank.axes",
                format!(
                    "{total} models of {per_model} bytes exceed the bank memory cap of {} MiB",
                    MAX_BANK_BYTES >> 20
                ),
            ));
        }
        // The state-difference sub-estimator (three observers per model) has no packed
        // kernel: it always runs on the scalar engine.
        let scalar = matches!(spec.scoring, Scoring::StateDifference(_));
        Ok(match spec.engine {
            Engine::Vectorised if !scalar => {
                Observers::Packed(PackedBank::new(total, n, p, scoring))
            }
            _ => Observers::Reference(Vec::with_capacity(total)),
        })
    }

    /// Spreads large banks' steps over `pool`'s threads (the core starts none of its own).
    /// Results do not depend on the pool or its size; banks under a few hundred models
    /// step on the calling thread regardless.
    pub fn set_thread_pool(&mut self, pool: Option<Arc<rayon::ThreadPool>>) {
        self.pool = pool;
    }

    /// The engine stepping the observers.
    pub fn engine(&self) -> Engine {
        match self.observers {
            Observers::Packed(_) => Engine::Vectorised,
            Observers::Reference(_) => Engine::ScalarReference,
        }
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
        self.closed_loop_radius
    }

    /// Largest ‖(A − BK)_i − (A − BK)_j‖ between neighbouring candidates: the slow-variation
    /// bound δ of Appendix A (eq. 307) the scheduled loop relies on (scheduling only).
    pub fn closed_loop_variation(&self) -> Option<f64> {
        self.closed_loop_variation
    }

    /// Scheduled command for reference r (Figures 43/64): u = r − K_sel·(ẑ_sel − z_ref,sel)
    /// when switching, or the weight-blended sum over candidates when averaging, from each
    /// candidate's prediction ẑ(k|k−1). `None` without scheduling. Allocation-free.
    pub fn command(&mut self, r: f64, weights: &DVector<f64>) -> Option<f64> {
        let mut u = r;
        let blend = matches!(self.spec.selection, Selection::WeightedAverage);
        for (i, c) in self.candidates.iter().enumerate() {
            let w = if blend {
                weights[i]
            } else {
                f64::from(u8::from(i == self.selected))
            };
            if w == 0.0 {
                continue;
            }
            let (k, z_unit) = c.lqr.as_ref()?;
            let mut kdz = 0.0;
            match &self.observers {
                Observers::Packed(p) => p.predict_high(i, self.last_u, |j, z| {
                    kdz += k[j] * (z - z_unit[j] * r);
                }),
                Observers::Reference(pairs) => {
                    pairs[i].high.predict(&mut self.pred);
                    for j in 0..k.len() {
                        kdz += k[j] * (self.pred[j] - z_unit[j] * r);
                    }
                }
            }
            u -= w * kdz;
        }
        Some(u)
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
        }
    }

    /// Processes one sample; writes the result into `out` without allocating.
    pub fn step(&mut self, u: f64, y: &[f64], out: &mut BankEstimate) -> Result<(), ObserverError> {
        super::observer::check_sample(u, y, self.inv_noise_var.len())?;
        if let Some(k) = match self.monitor.as_mut() {
            Some(m) => m.step(u, y)?,
            None => None,
        } {
            self.exclude_sensor(k);
        }
        out.excluded_sensor = self.monitor.as_ref().and_then(|m| m.excluded());
        let scoring = &self.spec.scoring;
        match &mut self.observers {
            Observers::Packed(p) => p.step(
                self.last_u,
                u,
                y,
                &self.inv_noise_var,
                self.alpha,
                self.pool.as_deref(),
            ),
            Observers::Reference(pairs) => {
                for c in pairs.iter_mut() {
                    c.high.step(u, y)?;
                    match scoring {
                        Scoring::OutputResidual => {
                            c.low.step(u, y)?;
                            let e: f64 = c
                                .low
                                .residual()
                                .iter()
                                .zip(&self.inv_noise_var)
                                .map(|(r, w)| r * r * w)
                                .sum();
                            c.score += self.alpha * (e - c.score);
                        }
                        Scoring::StateDifference(sd) => {
                            let d = c.diff.as_mut().expect("built with the scoring");
                            let [a, b] = sd.sensors;
                            d.a.step(u, &y[a..=a])?;
                            d.b.step(u, &y[b..=b])?;
                            // δ_z = ẑ_a − ẑ_b; γ = (ΛᵀΛ)⁻¹Λᵀδ_z (eq. 291); q = γᵀWγ.
                            self.delta.copy_from(d.a.state());
                            self.delta -= d.b.state();
                            self.gamma.gemv(1.0, &d.lambda_pinv, &self.delta, 0.0);
                            let q: f64 = self
                                .gamma
                                .iter()
                                .zip(&self.mode_weights)
                                .map(|(g, w)| w * g * g)
                                .sum();
                            c.score += self.alpha * (q - c.score);
                        }
                        Scoring::Bayesian { .. } => {
                            // score = −ln p (up to a constant): += ½(rᵀS⁻¹r + ln det S).
                            let r = c.high.residual();
                            let mut q = 0.0;
                            for i in 0..r.len() {
                                for j in 0..r.len() {
                                    q += r[i] * c.s_inv[(i, j)] * r[j];
                                }
                            }
                            c.score += 0.5 * (q + c.log_det_s);
                        }
                    }
                }
            }
        }
        self.last_u = u;
        let mut scores = std::mem::take(&mut self.scores);
        self.observers.scores_into(&mut scores);
        if let Scoring::Bayesian { log_floor } = scoring {
            // Renormalise (best model at 0) and floor so no model is ever ruled out for good.
            let best = scores.iter().copied().fold(f64::INFINITY, f64::min);
            for s in scores.iter_mut() {
                *s = (*s - best).min(-log_floor);
            }
            self.observers.set_scores(&scores);
        }
        self.samples += 1;
        let (best, j_min, j_max) = packed::min_max(&scores);
        let j_min = j_min.max(f64::MIN_POSITIVE);
        // Switching with hysteresis.
        if let Selection::Switching { hysteresis } = self.spec.selection {
            let better = match scoring {
                Scoring::OutputResidual | Scoring::StateDifference(_) => {
                    scores[best] < (1.0 - hysteresis) * scores[self.selected]
                }
                // Log-probabilities: switch when the best is ahead by more than −ln(1 − h).
                Scoring::Bayesian { .. } => scores[self.selected] > -(1.0 - hysteresis).ln(),
            };
            if better || self.samples == 1 {
                self.selected = best;
            }
        } else {
            self.selected = best;
        }
        // Weights: w ∝ exp(−ρ(J/J_min − 1)), or the probabilities exp(−score).
        let (rho, s, c) = match scoring {
            Scoring::OutputResidual => (self.spec.weight_sharpness, 1.0 / j_min, 1.0),
            Scoring::Bayesian { .. } => (1.0, 1.0, 0.0),
            // exp(−ρ·J)^p, relative to the best: exp(−ρp(J − J_min)) (eq. 292).
            Scoring::StateDifference(sd) => (self.spec.weight_sharpness * sd.exponent, 1.0, j_min),
        };
        packed::normalised_weights(self.arch, &scores, rho, s, c, out.weights.as_mut_slice());
        self.scores = scores;
        out.selected = self.selected;
        out.state.fill(0.0);
        out.tip_position_m = 0.0;
        out.tip_velocity_m_s = 0.0;
        let blend = matches!(self.spec.selection, Selection::WeightedAverage);
        let mut add = |i: usize, w: f64| {
            self.observers.high_state_into(i, self.zbuf.as_mut_slice());
            let c = &self.candidates[i];
            out.state.axpy(w, &self.zbuf, 1.0);
            out.tip_position_m += w * c.tip_row.dot(&self.zbuf);
            out.tip_velocity_m_s += w * c.tip_velocity_row.dot(&self.zbuf);
        };
        if blend {
            for (i, &w) in out.weights.iter().enumerate() {
                // Terms this small are below f64 resolution of the blend (Σ w = 1).
                if w >= 1e-18 {
                    add(i, w);
                }
            }
        } else {
            add(self.selected, 1.0);
        }
        out.low_excitation = match scoring {
            Scoring::OutputResidual | Scoring::StateDifference(_) => {
                j_max / j_min - 1.0 < self.spec.excitation_threshold
            }
            // Every log-probability within the threshold of the best: nothing identified yet.
            Scoring::Bayesian { .. } => j_max < self.spec.excitation_threshold,
        };
        for a in 0..self.spec.axes.len() {
            let (mean, var) = match self.spec.selection {
                Selection::Switching { .. } => (self.grid[self.selected][a], 0.0),
                Selection::WeightedAverage => {
                    let mean: f64 = out
                        .weights
                        .iter()
                        .zip(&self.grid)
                        .map(|(w, g)| w * g[a])
                        .sum();
                    let var: f64 = out
                        .weights
                        .iter()
                        .zip(&self.grid)
                        .map(|(w, g)| w * (g[a] - mean).powi(2))
                        .sum();
                    (mean, var)
                }
            };
            if !out.low_excitation {
                self.held_parameters[a] = mean;
            }
            out.parameters[a] = self.held_parameters[a];
            out.spread[a] = var.sqrt();
        }
        out.at_grid_edge = self.grid_index[best]
            .iter()
            .zip(&self.axis_len)
            .any(|(&k, &n)| n > 1 && (k == 0 || k == n - 1));
        if let Some(dwell) = self.spec.moving_dwell_s {
            self.edge_samples = if out.at_grid_edge && !out.low_excitation {
                self.edge_samples + 1
            } else {
                0
            };
            out.regrid_suggested = self.edge_samples as f64 >= dwell * self.sample_rate_hz;
        }
        Ok(())
    }

    /// The moving bank's step (Lashlee & Maybeck, §2.4.3): a new bank whose grid is centred
    /// on the selected candidate along every axis where it sits on the edge, same count and
    /// spacing (shifted up if a value would not be positive: every bank parameter is a
    /// positive quantity), handed the running estimate ([`Bank::hand_over`]). Builds every
    /// model inline; [`super::moving::Recentring`] builds it off the sample path instead.
    pub fn recentred(&self, estimate: &BankEstimate) -> Result<Bank, ModelError> {
        let mut next = self.recentre_plan().build()?;
        self.hand_over(&mut next, estimate);
        Ok(next)
    }

    /// What the re-centred bank is built from (cheap: the shifted grid and what this bank
    /// was built from); [`RecentrePlan::build`] is the heavy part.
    pub fn recentre_plan(&self) -> RecentrePlan {
        let mut spec = self.spec.clone();
        let index = &self.grid_index[self.selected];
        for (a, axis) in spec.axes.iter_mut().enumerate() {
            let n = axis.values.len();
            if n < 2 || (index[a] != 0 && index[a] != n - 1) {
                continue;
            }
            let step = (axis.values[n - 1] - axis.values[0]) / (n - 1) as f64;
            let centre = self.grid[self.selected][a];
            let mut lo = centre - step * ((n - 1) / 2) as f64;
            if lo <= 0.0 {
                lo = step.min(centre);
            }
            axis.values = (0..n).map(|k| lo + step * k as f64).collect();
        }
        RecentrePlan {
            robot: self.robot.clone(),
            spec,
            sample_rate_hz: self.sample_rate_hz,
            u0: self.last_u,
            pool: self.pool.clone(),
        }
    }

    /// Hands this bank's running estimate to `next`, a bank built from its
    /// [`Bank::recentre_plan`] (same robot, so same state size): every candidate starts
    /// from `estimate` and the last input, the selection from the candidate nearest this
    /// bank's, the parameters held until the residuals separate the models again.
    pub fn hand_over(&self, next: &mut Bank, estimate: &BankEstimate) {
        next.last_u = self.last_u;
        for i in 0..next.candidates.len() {
            next.observers.reset_model(i, &estimate.state, self.last_u);
        }
        let old = &self.grid[self.selected];
        next.selected = (0..next.grid.len())
            .min_by(|&i, &j| {
                let d = |k: usize| -> f64 {
                    next.grid[k]
                        .iter()
                        .zip(old)
                        .map(|(a, b)| (a - b).powi(2))
                        .sum()
                };
                d(i).total_cmp(&d(j))
            })
            .unwrap_or(0);
        next.held_parameters.clone_from(&self.held_parameters);
    }
}

/// A moving bank's next grid ([`Bank::recentre_plan`]), to be built anywhere (it owns what
/// it needs) and then handed the running estimate ([`Bank::hand_over`]).
pub struct RecentrePlan {
    robot: Robot,
    spec: BankSpec,
    sample_rate_hz: f64,
    u0: f64,
    pool: Option<Arc<rayon::ThreadPool>>,
}

impl std::fmt::Debug for RecentrePlan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecentrePlan")
            .field("axes", &self.spec.axes)
            .finish_non_exhaustive()
    }
}

impl RecentrePlan {
    /// Models the bank will have.
    pub fn models(&self) -> usize {
        self.spec.axes.iter().map(|a| a.values.len()).product()
    }

    /// Builds every model of the re-centred bank (allocates: off the sample path).
    pub fn build(self) -> Result<Bank, ModelError> {
        Bank::build(
            &self.robot,
            self.spec,
            self.sample_rate_hz,
            self.u0,
            self.pool,
        )
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::control::{Cycle, Leg};
    use crate::model::presets::{self, flashman_table10};
    use crate::sim::{Plant, SensorNoise};

    pub(crate) fn robot_with_three_accelerometers(payload: f64) -> Robot {
        let mut s =
            presets::with_accelerometers(flashman_table10(), &presets::TABLE12_ACCELEROMETERS);
        s.tip.mass_kg = payload;
        Robot::new(s).unwrap()
    }

    /// `truth` sampled at 1 kHz, at rest at 0 m, with sensor noise (seeded) if `noise`.
    pub(crate) fn plant_at_rest(truth: &Robot, noise: bool, seed: u64) -> Plant {
        let mut plant = Plant::new(
            truth,
            1000.0,
            1,
            SensorNoise {
                enabled: noise,
                encoder_resolution: None,
                seed,
            },
        )
        .unwrap();
        plant.settle_at(0.0).unwrap();
        plant
    }

    /// Two open-loop round trips 0 → 0.2 → 0 m (2 m/s, 30 m/s²), 1.5 s dwells: 6.7 s.
    pub(crate) fn round_trips() -> Cycle {
        let there = Leg {
            target: 0.2,
            dwell_s: 1.5,
        };
        let back = Leg {
            target: 0.0,
            dwell_s: 1.5,
        };
        Cycle::new(0.0, &[there, back, there, back], 2.0, 30.0).unwrap()
    }

    /// The Table 11 bank: 0.200–0.300 kg in five candidates, output-residual scoring.
    pub(crate) fn table11_bank(selection: Selection) -> BankSpec {
        BankSpec {
            axes: vec![Axis {
                parameter: Parameter::TipMassKg,
                values: vec![0.200, 0.225, 0.250, 0.275, 0.300],
            }],
            high_gain: NoiseModel {
                input_std: 1e-4,
                state_variance: 1e-12,
            },
            low_gain_noise_factor: 1e4,
            weight_time_constant_s: 1.0,
            weight_sharpness: 10.0,
            selection,
            excitation_threshold: 0.05,
            scheduling: None,
            scoring: Scoring::OutputResidual,
            engine: Engine::Vectorised,
            fault_detection: None,
            moving_dwell_s: None,
        }
    }

    /// §6.4.1: true 0.281 kg, candidates of Table 11, accelerometers at the cart, 0.239 m and
    /// the tip, open-loop trapezoidal moves. Returns the last estimate.
    fn run_641(selection: Selection, noise: bool) -> BankEstimate {
        run_641_with(table11_bank(selection), noise)
    }

    fn run_641_with(spec: BankSpec, noise: bool) -> BankEstimate {
        run_641_truth(spec, 0.281, noise)
    }

    fn run_641_truth(spec: BankSpec, truth_kg: f64, noise: bool) -> BankEstimate {
        let truth = robot_with_three_accelerometers(truth_kg);
        let model = robot_with_three_accelerometers(0.25);
        let mut plant = plant_at_rest(&truth, noise, 2);
        let mut bank = Bank::new(&model, spec, 1000.0, 0.0).unwrap();
        let mut est = bank.new_estimate();
        let cycle = Cycle::new(
            0.0,
            &[
                Leg {
                    target: 0.2,
                    dwell_s: 2.0,
                },
                Leg {
                    target: 0.0,
                    dwell_s: 2.0,
                },
            ],
            2.0,
            30.0,
        )
        .unwrap();
        let sensors = truth.sensors().to_vec();
        let mut y = Vec::new();
        for k in 0..(cycle.duration_s() * 1000.0) as usize {
            let u = cycle.at(k as f64 / 1000.0).0;
            plant.measure(&sensors, u, &mut y);
            bank.step(u, &y, &mut est).unwrap();
            plant.step(u);
        }
        est
    }

    #[test]
    fn switching_bank_selects_0_275_kg_for_a_true_0_281_kg() {
        for noise in [false, true] {
            let est = run_641(Selection::Switching { hysteresis: 0.05 }, noise);
            assert!(
                (est.parameters[0] - 0.275).abs() < 1e-12,
                "noise {noise}: {:?}",
                est.parameters
            );
        }
    }

    fn state_difference(selection: Selection, sharpness: f64) -> BankSpec {
        let mut spec = table11_bank(selection);
        spec.scoring = Scoring::StateDifference(StateDifference {
            sensors: [0, 2],
            mode_weights: vec![],
            exponent: 1.0,
        });
        spec.weight_sharpness = sharpness;
        spec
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

    /// §6.4.1 setup, truth `truth_kg`, candidates 0.200–0.300; the tip accelerometer goes
    /// dead at 2.5 s (during the return move). Returns the last estimate and the tip RMS
    /// estimation error after the fault, m.
    fn run_dead_tip(truth_kg: f64, detect: bool, engine: Engine) -> (BankEstimate, f64) {
        let truth = robot_with_three_accelerometers(truth_kg);
        let model = robot_with_three_accelerometers(0.25);
        let mut plant = plant_at_rest(&truth, true, 3);
        let mut spec = table11_bank(Selection::Switching { hysteresis: 0.05 });
        spec.engine = engine;
        spec.fault_detection = detect.then_some(FaultDetection {
            ratio: 10.0,
            time_constant_s: 0.2,
            state_variance: 1e-8,
        });
        let mut bank = Bank::new(&model, spec, 1000.0, 0.0).unwrap();
        let mut est = bank.new_estimate();
        let legs = [
            Leg {
                target: 0.2,
                dwell_s: 2.0,
            },
            Leg {
                target: 0.0,
                dwell_s: 2.0,
            },
            Leg {
                target: 0.2,
                dwell_s: 2.0,
            },
        ];
        let cycle = Cycle::new(0.0, &legs, 2.0, 30.0).unwrap();
        let sensors = truth.sensors().to_vec();
        let (mut y, mut sq, mut count) = (Vec::new(), 0.0, 0);
        for k in 0..(cycle.duration_s() * 1000.0) as usize {
            let u = cycle.at(k as f64 / 1000.0).0;
            plant.measure(&sensors, u, &mut y);
            if k >= 2500 {
                y[2] = 0.0;
            }
            bank.step(u, &y, &mut est).unwrap();
            if k >= 3000 {
                sq += (est.tip_position_m - plant.tip_position()).powi(2);
                count += 1;
            }
            plant.step(u);
        }
        (est, (sq / count as f64).sqrt())
    }

    #[test]
    fn a_dead_accelerometer_is_excluded_and_the_estimate_continues() {
        for engine in [Engine::Vectorised, Engine::ScalarReference] {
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

    #[test]
    fn recentring_shifts_an_edge_axis_and_keeps_values_positive() {
        let model = robot_with_three_accelerometers(0.25);
        let mut spec = table11_bank(Selection::Switching { hysteresis: 0.05 });
        spec.moving_dwell_s = Some(0.3);
        let mut bank = Bank::new(&model, spec.clone(), 1000.0, 0.0).unwrap();
        let est = bank.new_estimate();
        // Selected: the last candidate (0.300 kg) → grid 0.250–0.350 kg, same spacing.
        bank.selected = 4;
        let next = bank.recentred(&est).unwrap();
        let values = &next.axes()[0].values;
        let want = [0.25, 0.275, 0.3, 0.325, 0.35];
        assert!(
            values.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12),
            "{values:?}"
        );
        assert_eq!(next.candidate(next.selected), &[0.3]);
        // Selected the first (0.200 kg) on a grid that would cross zero: starts at one step.
        spec.axes[0].values = vec![0.02, 0.04, 0.06, 0.08, 0.1];
        let mut bank = Bank::new(&model, spec.clone(), 1000.0, 0.0).unwrap();
        bank.selected = 0;
        let next = bank.recentred(&est).unwrap();
        assert!(
            next.axes()[0].values.iter().all(|v| *v > 0.0),
            "{:?}",
            next.axes()[0].values
        );
        // An interior selection leaves the grid alone.
        bank.selected = 2;
        assert_eq!(
            bank.recentred(&est).unwrap().axes()[0].values,
            spec.axes[0].values
        );
        spec.moving_dwell_s = Some(0.0);
        assert!(Bank::new(&model, spec, 1000.0, 0.0).is_err());
    }

    #[test]
    fn true_payloads_on_a_candidate_are_recovered_exactly() {
        // §6.4.1 setup with the truth on each Table 11 candidate in turn, with noise, for
        // the output-residual and the state-difference sub-estimators.
        for truth_kg in [0.2, 0.225, 0.25, 0.275, 0.3] {
            for spec in [
                table11_bank(Selection::Switching { hysteresis: 0.05 }),
                state_difference(Selection::Switching { hysteresis: 0.05 }, 1e-4),
            ] {
                let scoring = spec.scoring.clone();
                let est = run_641_truth(spec, truth_kg, true);
                assert!(
                    (est.parameters[0] - truth_kg).abs() < 1e-12,
                    "truth {truth_kg} kg, {scoring:?}: {:?}",
                    est.parameters
                );
            }
        }
    }

    #[test]
    fn bayesian_bank_identifies_the_payload_and_recovers_after_a_change() {
        // The classic MMAE on the §6.4.1 setup selects 0.275 kg; after the plant's payload
        // changes the floored log-probabilities let another model take over.
        let truth = robot_with_three_accelerometers(0.281);
        let model = robot_with_three_accelerometers(0.25);
        let mut spec = table11_bank(Selection::Switching { hysteresis: 0.05 });
        spec.scoring = Scoring::Bayesian {
            log_floor: (1e-6f64).ln(),
        };
        let mut plant = plant_at_rest(&truth, true, 4);
        let mut bank = Bank::new(&model, spec, 1000.0, 0.0).unwrap();
        let mut est = bank.new_estimate();
        let cycle = round_trips();
        let sensors = truth.sensors().to_vec();
        let mut y = Vec::new();
        let mut before_change = 0.0;
        for k in 0..(cycle.duration_s() * 1000.0) as usize {
            if k == 3300 {
                before_change = est.parameters[0];
                plant.set_tip_mass(0.205).unwrap();
            }
            let u = cycle.at(k as f64 / 1000.0).0;
            plant.measure(&sensors, u, &mut y);
            bank.step(u, &y, &mut est).unwrap();
            plant.step(u);
        }
        assert!(
            (before_change - 0.275).abs() < 1e-12,
            "before the change: {before_change}"
        );
        assert!(
            (est.parameters[0] - 0.2).abs() < 1e-12,
            "after the change: {:?}",
            est.parameters
        );
    }

    #[test]
    fn weighted_averaging_lands_between_the_two_best_candidates() {
        let est = run_641(Selection::WeightedAverage, false);
        let m = est.parameters[0];
        assert!(m > 0.25 && m < 0.30, "{m}");
        assert!((m - 0.281).abs() < (0.25f64 - 0.281).abs(), "{m}");
        assert!((est.weights.sum() - 1.0).abs() < 1e-12);
    }

    /// Drives a bank with a seeded excitation through a plant with another payload and
    /// returns every estimate.
    fn drive(bank: &mut Bank, truth: &Robot, steps: usize) -> Vec<BankEstimate> {
        let mut plant = plant_at_rest(truth, true, 9);
        let sensors = truth.sensors().to_vec();
        let (mut y, mut est, mut all) = (Vec::new(), bank.new_estimate(), Vec::new());
        for k in 0..steps {
            let t = k as f64 / 1000.0;
            let u = 0.05 * (1.0 - (-3.0 * t).exp()) * (7.0 * t).sin();
            plant.measure(&sensors, u, &mut y);
            bank.step(u, &y, &mut est).unwrap();
            plant.step(u);
            all.push(est.clone());
        }
        all
    }

    fn relative_gap(a: &[f64], b: &[f64]) -> f64 {
        let scale = a.iter().chain(b).fold(0.0f64, |m, x| m.max(x.abs()));
        let gap = a
            .iter()
            .zip(b)
            .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
        if scale == 0.0 { gap } else { gap / scale }
    }

    #[test]
    fn vectorised_engine_agrees_with_the_scalar_reference() {
        // 13 candidates (a partial last block of eight), both scorings, both selections:
        // states and weights agree to 1e-12 relative to each sample's largest entry, the tip
        // position to 1e-12 of its largest excursion, over 1500 samples.
        let truth = robot_with_three_accelerometers(0.262);
        let model = robot_with_three_accelerometers(0.25);
        let scorings = [
            Scoring::OutputResidual,
            Scoring::Bayesian {
                log_floor: (1e-6f64).ln(),
            },
        ];
        for scoring in scorings {
            for selection in [
                Selection::Switching { hysteresis: 0.05 },
                Selection::WeightedAverage,
            ] {
                let mut spec = table11_bank(selection);
                spec.scoring = scoring.clone();
                spec.axes = vec![Axis {
                    parameter: Parameter::TipMassKg,
                    values: vec![
                        0.2, 0.23, 0.26, 0.29, 0.32, 0.35, 0.38, 0.41, 0.44, 0.47, 0.5, 0.53, 0.56,
                    ],
                }];
                let mut runs = Vec::new();
                for engine in [Engine::ScalarReference, Engine::Vectorised] {
                    spec.engine = engine;
                    let mut bank = Bank::new(&model, spec.clone(), 1000.0, 0.01).unwrap();
                    assert_eq!(bank.engine(), engine);
                    runs.push(drive(&mut bank, &truth, 1500));
                }
                let mut worst = [0.0f64; 3];
                for (a, b) in runs[0].iter().zip(&runs[1]) {
                    assert_eq!(a.selected, b.selected, "{scoring:?} {selection:?}");
                    assert!(
                        b.weights
                            .iter()
                            .chain(b.state.iter())
                            .all(|x| x.is_finite()),
                        "{scoring:?} {selection:?}: non-finite weights or state"
                    );
                    worst[0] = worst[0].max(relative_gap(a.state.as_slice(), b.state.as_slice()));
                    worst[1] =
                        worst[1].max(relative_gap(a.weights.as_slice(), b.weights.as_slice()));
                    worst[2] = worst[2].max((a.tip_position_m - b.tip_position_m).abs());
                }
                // The tip against its largest excursion over the run (it passes through 0).
                let tip_scale = runs[0]
                    .iter()
                    .fold(0.0f64, |m, e| m.max(e.tip_position_m.abs()));
                worst[2] /= tip_scale;
                // Bayesian weights are exp(−Σ log-likelihood increments) over every sample so
                // far: rounding in the sum (≈1e-14 per sample, increments of order 10) moves
                // them by Δw/w = Δ(ln p), measured 2e-11 after 1500 samples; their tolerance
                // is 1e-10. Everything else: 1e-12.
                let weight_tol = match scoring {
                    Scoring::Bayesian { .. } => 1e-10,
                    _ => 1e-12,
                };
                assert!(
                    worst[0] < 1e-12 && worst[1] < weight_tol && worst[2] < 1e-12,
                    "{scoring:?} {selection:?}: state/weights/tip gaps {worst:?}"
                );
            }
        }
    }

    #[test]
    fn general_size_kernel_agrees_with_the_scalar_reference() {
        // Four accelerometers: not one of the kernel's fixed sizes, so the general copy runs.
        let four = |payload: f64| {
            let mut s = presets::with_accelerometers(
                flashman_table10(),
                &[("cart", 0.0), ("a1", 0.15), ("a2", 0.3), ("tip", 0.42)],
            );
            s.tip.mass_kg = payload;
            Robot::new(s).unwrap()
        };
        let mut spec = table11_bank(Selection::WeightedAverage);
        spec.axes[0].values = (0..11).map(|k| 0.2 + 0.03 * k as f64).collect();
        let mut runs = Vec::new();
        for engine in [Engine::ScalarReference, Engine::Vectorised] {
            spec.engine = engine;
            let mut bank = Bank::new(&four(0.25), spec.clone(), 1000.0, 0.0).unwrap();
            runs.push(drive(&mut bank, &four(0.31), 1000));
        }
        for (a, b) in runs[0].iter().zip(&runs[1]) {
            assert!(relative_gap(a.state.as_slice(), b.state.as_slice()) < 1e-12);
            assert!(relative_gap(a.weights.as_slice(), b.weights.as_slice()) < 1e-12);
        }
        assert_eq!(runs[1].last().unwrap().weights.len(), 11);
    }

    #[test]
    fn results_do_not_depend_on_the_thread_pool() {
        let truth = robot_with_three_accelerometers(0.3);
        let model = robot_with_three_accelerometers(0.25);
        let mut spec = table11_bank(Selection::WeightedAverage);
        // Enough models for the pool to take over (4096 and up).
        spec.axes[0].values = (0..4200).map(|k| 0.1 + 0.4 * k as f64 / 4199.0).collect();
        let mut single = Bank::new(&model, spec.clone(), 1000.0, 0.0).unwrap();
        // Built on the pool too (chunks of candidates in parallel, stored in order).
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        let mut threaded = Bank::with_pool(&model, spec, 1000.0, 0.0, Arc::new(pool)).unwrap();
        let a = drive(&mut single, &truth, 100);
        let b = drive(&mut threaded, &truth, 100);
        assert!(
            a == b,
            "estimates differ between one thread and a pool of three"
        );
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
}
