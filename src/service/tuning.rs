//! The tuning report of a stored run (`GET /api/v1/runs/{id}/tuning`, `flexstate tune`):
//! are the run's noise settings honest? Each sample's selected candidate is rebuilt with
//! its bank's high-gain Kalman design (§6.5.2.1: the filter whose state the bank reports)
//! and the filter run over the stored samples, switching candidates where the bank did;
//! its innovations are judged by
//! `flexstate_core::analysis::consistency` per sensor (NIS against its χ² bounds over the
//! run and per window, whiteness), the measurement noise is measured from fourth
//! differences of the open-loop model's residual where the robot is still (before the
//! first move and after each settle), and
//! each move's excitation is read from the bank's own low-excitation flag (§7.2.1). The
//! report ends with what to change, with the figures it comes from, or says the run is
//! consistent.
//!
//! What it does not do: change any configuration, or judge a moving grid (whose candidate
//! indices name different grid points as it moves: refused, replay the run under a fixed
//! grid first).

use flexstate_core::analysis::consistency::{
    InnovationStats, NisBounds, StillNoise, binomial_allowance, normal_quantile,
};
use flexstate_core::estimate::bank::BankSpec;
use flexstate_core::estimate::design::KalmanDesign;
use std::collections::HashMap;

use flexstate_core::model::{DiscreteModel, ModelSource, SensorKind};
use flexstate_core::nalgebra::{DMatrix, DVector};
use serde::Serialize;

use super::finalize::move_at;
use super::{Limits, load_robot, run_bank};
use crate::error::ServiceError;
use crate::store::codec::{EstimateRecord, FLAG_LOW_EXCITATION, SampleRecord};
use crate::store::{MoveRow, RunRow, Store};

/// Seqs read at a time.
const PAGE_SEQS: u64 = 20_000;

/// Standard gravity, for accelerometer noise in µg/√Hz.
const G_M_S2: f64 = 9.806_65;

/// A measured noise density this far from the configured one (either way) is reported.
const NOISE_RATIO_LIMIT: f64 = 1.25;

/// Samples judged (after the warm-up) a report needs.
const MIN_JUDGED_SAMPLES: u64 = 100;

/// Still samples a noise figure needs before it is judged.
const MIN_STILL_SAMPLES: u64 = 1_000;

/// A move whose samples were flagged low-excitation more than this share of the time did
/// not identify the payload.
const MAX_LOW_EXCITATION_SHARE: f64 = 0.5;

/// The highest confidence asked for (the quantiles' approximations hold to it).
pub const MAX_CONFIDENCE: f64 = 0.9999;

/// What the report is computed with.
#[derive(Debug, Clone, Copy)]
pub struct TuningRequest {
    /// Confidence of the χ² bounds and the whiteness band, in (0.5, 0.9999].
    pub confidence: f64,
    /// NIS window, s.
    pub window_s: f64,
    /// Autocorrelation lags tested, 1..=lags.
    pub lags: usize,
}

impl Default for TuningRequest {
    fn default() -> Self {
        Self {
            confidence: 0.95,
            window_s: 1.0,
            lags: 20,
        }
    }
}

impl TuningRequest {
    /// Refuses values out of range, naming the parameter.
    pub fn check(&self) -> Result<(), ServiceError> {
        if !(self.confidence > 0.5 && self.confidence <= MAX_CONFIDENCE) {
            return Err(ServiceError::invalid(
                "confidence",
                format!("allowed (0.5, {MAX_CONFIDENCE}]"),
            ));
        }
        if !(self.window_s.is_finite() && (0.01..=3600.0).contains(&self.window_s)) {
            return Err(ServiceError::invalid("window_s", "allowed [0.01, 3600] s"));
        }
        if !(1..=1000).contains(&self.lags) {
            return Err(ServiceError::invalid("lags", "allowed 1..=1000"));
        }
        Ok(())
    }
}

/// The run's most selected candidate.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct TunedCandidate {
    /// Its flat index in the bank.
    pub index: u32,
    /// Its value on each axis, in the bank's axis order.
    pub values: Vec<f64>,
    /// The axes' parameters (`tip_mass_kg`, …).
    pub parameters: Vec<String>,
    /// Share of the run's samples it was selected for.
    pub selected_share: f64,
    /// Candidates the bank selected over the run: each sample is judged with the one
    /// selected for it.
    pub candidates_used: usize,
}

/// A mean NIS and where it should lie.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct NisFigure {
    /// Mean normalised innovation squared (1 for a consistent filter).
    pub mean: f64,
    /// Its bound at the report's confidence, below.
    pub lo: f64,
    /// Above.
    pub hi: f64,
    /// Whether it lies within.
    pub consistent: bool,
    /// Windows of `window_s` whose own mean lies outside its bounds.
    pub windows_outside: usize,
    /// Windows in all.
    pub windows: usize,
}

/// The innovation's whiteness.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Whiteness {
    /// ±band of a white sequence's autocorrelation at the report's confidence.
    pub band: f64,
    /// Lags tested (1..=lags).
    pub lags: usize,
    /// Lags whose autocorrelation lies outside the band.
    pub lags_outside: usize,
    /// The lag with the largest |autocorrelation|, and it.
    pub largest_lag: usize,
    /// See `largest_lag`.
    pub largest_rho: f64,
    /// Whether no more lags lie outside than a white sequence's would at the report's
    /// confidence (the binomial quantile: 3 of 20 at 95 %).
    pub white: bool,
}

/// Measured against configured measurement noise.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct NoiseFigure {
    /// Configured density, in the sensor's unit per √Hz (m/s²/√Hz for an accelerometer).
    pub configured_density: f64,
    /// Measured where the robot is still (null before enough still samples).
    pub measured_density: Option<f64>,
    /// measured / configured.
    pub ratio: Option<f64>,
    /// Still samples it is measured from.
    pub still_samples: u64,
}

/// One sensor's figures.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct SensorTuning {
    /// Sensor id.
    pub id: String,
    /// NIS over the run (after the warm-up).
    pub nis: NisFigure,
    /// Whiteness of its normalised innovation.
    pub whiteness: Whiteness,
    /// Its measurement noise.
    pub noise: NoiseFigure,
}

/// One move's excitation.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct MoveExcitation {
    /// 0-based move index.
    pub index: usize,
    /// First seq of the motion.
    pub start_seq: u64,
    /// Share of the move's samples the bank flagged low-excitation.
    pub low_excitation_share: f64,
    /// Whether the bank was excited enough to identify the parameter in it.
    pub identified: bool,
    /// The bank's payload estimate at the move's end, and its spread, kg.
    pub payload_at_end_kg: Option<f64>,
    /// See `payload_at_end_kg`.
    pub payload_spread_kg: Option<f64>,
}

/// A change the figures call for.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Suggestion {
    /// The sensor it concerns, if one.
    pub sensor: Option<String>,
    /// What to change, with the figures.
    pub text: String,
}

/// The tuning report.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct TuningReport {
    /// The run.
    pub run_id: String,
    /// The most selected candidate (each sample is judged with the one selected for it).
    pub candidate: TunedCandidate,
    /// Confidence of every bound.
    pub confidence: f64,
    /// Samples judged (after the warm-up, with every reading usable).
    pub samples: u64,
    /// Samples skipped at the start while the filter converges.
    pub warmup_samples: u64,
    /// Per sensor.
    pub sensors: Vec<SensorTuning>,
    /// Per move.
    pub moves: Vec<MoveExcitation>,
    /// Whether every sensor's NIS and whiteness and noise are consistent and every move
    /// identified.
    pub consistent: bool,
    /// What to change (or that nothing needs to).
    pub suggestions: Vec<Suggestion>,
}

/// One candidate's filter: its discrete model, high-gain Kalman gain and innovation
/// deviations √S_ii (S = C·P·Cᵀ + R).
struct CandidateFilter {
    ad: DMatrix<f64>,
    bd: DVector<f64>,
    c: DMatrix<f64>,
    d: DVector<f64>,
    l: DMatrix<f64>,
    s_sqrt: Vec<f64>,
}

impl CandidateFilter {
    fn build(
        robot: &ModelSource,
        spec: &BankSpec,
        index: u32,
        fs: f64,
    ) -> Result<Self, ServiceError> {
        let fail = |e: String| ServiceError::Internal(format!("candidate {index}: {e}"));
        let (_, _, modal) = spec
            .candidate_model(robot, index as usize)
            .map_err(|e| fail(e.to_string()))?;
        let dm = DiscreteModel::new(&modal, fs, modal.outputs(robot.sensors()))
            .map_err(|e| fail(e.to_string()))?;
        let gains = KalmanDesign {
            noise: spec.high_gain.clone(),
        }
        .gains(&dm)
        .map_err(|e| fail(format!("its Kalman design: {e}")))?;
        let c = dm.outputs.c.clone();
        let s = &c * &gains.riccati.x * c.transpose() + &gains.r;
        Ok(Self {
            bd: dm.bd.column(0).into_owned(),
            d: dm.outputs.d.column(0).into_owned(),
            s_sqrt: (0..c.nrows())
                .map(|i| s[(i, i)].max(f64::MIN_POSITIVE).sqrt())
                .collect(),
            ad: dm.ad,
            l: gains.current,
            c,
        })
    }
}

/// The filters over the stored samples and what they accumulate. Each sample is judged
/// with the candidate the bank selected for it (built once, the first time), the state
/// carried over when the selection switches, as the bank's own switching does.
struct Tuner {
    robot: ModelSource,
    spec: BankSpec,
    fs: f64,
    filters: HashMap<u32, CandidateFilter>,
    /// The filter's state (a posteriori once updated) and the open-loop model's.
    x: Option<(DVector<f64>, DVector<f64>)>,
    next: DVector<f64>,
    nu: DVector<f64>,
    residual: DVector<f64>,
    equilibrium: DVector<f64>,
    warmup: u64,
    seen: u64,
    judged: u64,
    last_seq: Option<u64>,
    stats: Vec<InnovationStats>,
    still: Vec<StillNoise>,
    /// Samples each candidate was selected for.
    selections: HashMap<u32, u64>,
    /// Per move, tallied from its estimates.
    per_move: Vec<MoveTally>,
    moves: Vec<MoveRow>,
    /// The still stretches, in seq order (`still_stretches`).
    still_from: Vec<(u64, u64)>,
}

/// One move's estimates: how many, how many flagged low-excitation, and the payload and
/// its spread at the last one (the move's end: the sample before the next move starts).
#[derive(Debug, Clone, Copy, Default)]
struct MoveTally {
    samples: u64,
    low_excitation: u64,
    payload_kg: f64,
    spread_kg: f64,
}

impl Tuner {
    /// Steps the filters over one page; accumulates.
    fn page(
        &mut self,
        samples: &[SampleRecord],
        estimates: &[EstimateRecord],
    ) -> Result<(), ServiceError> {
        for (smp, est) in samples.iter().zip(estimates) {
            let i = est.head.selected;
            if !self.filters.contains_key(&i) {
                let f = CandidateFilter::build(&self.robot, &self.spec, i, self.fs)?;
                self.filters.insert(i, f);
            }
            self.sample(smp, i);
            *self.selections.entry(i).or_default() += 1;
            if let Some(k) = move_at(&self.moves, smp.seq) {
                let t = &mut self.per_move[k];
                t.samples += 1;
                t.low_excitation += u64::from(est.head.flags & FLAG_LOW_EXCITATION != 0);
                (t.payload_kg, t.spread_kg) = (est.head.payload_kg, est.head.payload_spread_kg);
            }
        }
        Ok(())
    }

    fn sample(&mut self, smp: &SampleRecord, selected: u32) {
        let Some(f) = self.filters.get(&selected) else {
            return;
        };
        let u = smp.drive_position_m;
        let y = &smp.accelerations_m_s2;
        let jumped = self.last_seq.is_some_and(|l| smp.seq != l + 1);
        self.last_seq = Some(smp.seq);
        // At rest at the first sample's drive position (the equilibrium is linear in u).
        let eq = &self.equilibrium;
        let (x, z) = self.x.get_or_insert_with(|| (eq * u, eq * u));
        let usable = smp.unusable == 0 && y.iter().all(|v| v.is_finite()) && u.is_finite();
        self.seen += 1;
        let stretch = self
            .still_from
            .partition_point(|&(a, _)| a <= smp.seq)
            .checked_sub(1)
            .map(|k| self.still_from[k])
            .filter(|&(_, b)| smp.seq < b);
        let still = stretch.is_some();
        // Each still stretch starts the open-loop model from the filter's estimate, so a
        // payload the candidate only approximates does not carry the moves before into it.
        if stretch.is_some_and(|(a, _)| a == smp.seq) {
            z.copy_from(x);
        }
        // The open-loop model's residual r = y − (C z + D u): what the model, driven by the
        // drive positions alone, does not explain. Where the robot is still that is the
        // noise and a remainder the fourth differences take out; the filter's own
        // innovation would not do, its gain feeds each sample's noise into the next.
        self.residual.gemv(-1.0, &f.c, z, 0.0);
        for (i, v) in y.iter().enumerate() {
            self.residual[i] += v - f.d[i] * u;
        }
        for (i, n) in self.still.iter_mut().enumerate() {
            if still && usable && !jumped {
                n.push(self.residual[i]);
            } else {
                n.end_stretch();
            }
        }
        if usable {
            // ν = y − (C x⁻ + D u), x = x⁻ + L ν (current form), then x⁻ = Ad x + Bd u.
            self.nu.gemv(-1.0, &f.c, x, 0.0);
            for (i, v) in y.iter().enumerate() {
                self.nu[i] += v - f.d[i] * u;
            }
            x.gemv(1.0, &f.l, &self.nu, 1.0);
            if self.seen > self.warmup {
                self.judged += 1;
                for (i, st) in self.stats.iter_mut().enumerate() {
                    if jumped {
                        st.break_sequence();
                    }
                    st.push(self.nu[i] / f.s_sqrt[i]);
                }
            }
        } else {
            for st in &mut self.stats {
                st.break_sequence();
            }
        }
        for v in [x, z] {
            self.next.gemv(1.0, &f.ad, v, 0.0);
            self.next.axpy(u, &f.bd, 1.0);
            std::mem::swap(v, &mut self.next);
        }
    }
}

/// The still stretches: before the first move, and each dwell once settled (seqs, end
/// exclusive).
fn still_stretches(run: &RunRow, moves: &[MoveRow]) -> Vec<(u64, u64)> {
    let fs = run.sample_rate_hz;
    let end = run.durable_seq.map_or(0, |d| d + 1);
    let mut out = Vec::with_capacity(moves.len() + 1);
    out.push((0, moves.first().map_or(end, |m| m.start_seq)));
    for (k, m) in moves.iter().enumerate() {
        if let Some(settle) = m.settle_time_s {
            let from = m.end_seq + (settle * fs).ceil() as u64;
            let to = moves.get(k + 1).map_or(end, |n| n.start_seq);
            if from < to {
                out.push((from, to));
            }
        }
    }
    out
}

/// The tuning report of run `run_id`.
pub async fn tuning(
    store: &Store,
    limits: &Limits,
    run_id: &str,
    req: TuningRequest,
) -> Result<TuningReport, ServiceError> {
    req.check()?;
    let run = store.get_run(run_id).await?;
    let subject = || format!("run {}", run.id);
    if run.durable_seq.is_none() {
        return Err(ServiceError::precondition(
            subject(),
            "has no stored samples",
        ));
    }
    let (_, robot) = load_robot(store, &run.robot_id, Some(run.robot_revision)).await?;
    let bank = run_bank(store, &run).await?;
    let spec = bank
        .to_spec(robot.sensors().len(), limits.max_models, &|f| {
            format!("bank.{f}")
        })
        .map_err(|e| {
            ServiceError::precondition(subject(), format!("its bank no longer builds: {e}"))
        })?;
    if spec.moving_dwell_s.is_some() {
        return Err(ServiceError::precondition(
            subject(),
            "ran a moving grid, whose candidates change as it moves: replay it under a fixed grid around the payload it found, then ask for that replay's report",
        ));
    }
    if bank.poses_deg.is_some() {
        return Err(ServiceError::precondition(
            subject(),
            "ran a pose-scheduled bank, whose models move with the elbow: the report judges fixed candidate models (not yet scheduled over the stored angles)",
        ));
    }
    let moves = store.moves(&run.id).await?;
    let mut tuner = build_tuner(&run, &robot, &spec, &moves, &req)?;
    let end = run.durable_seq.unwrap_or(0);
    let mut next = Some(0);
    while let Some(from) = next {
        let page = store.page(&run, from, end, PAGE_SEQS).await?;
        next = page.next;
        tuner = tokio::task::spawn_blocking(move || {
            tuner.page(&page.samples, &page.estimates).map(|()| tuner)
        })
        .await
        .map_err(|e| ServiceError::Internal(e.to_string()))??;
    }
    let total: u64 = tuner.selections.values().sum();
    let (index, share) = tuner
        .selections
        .iter()
        .max_by_key(|&(i, n)| (*n, std::cmp::Reverse(*i)))
        .map(|(i, n)| (*i, *n as f64 / total.max(1) as f64))
        .ok_or_else(|| ServiceError::precondition(subject(), "has no stored estimates to judge"))?;
    let (values, _, _) = spec
        .candidate_model(&robot, index as usize)
        .map_err(|e| ServiceError::Internal(format!("candidate {index}: {e}")))?;
    let candidate = TunedCandidate {
        index,
        values,
        parameters: spec
            .axes
            .iter()
            .map(|a| a.parameter.key().to_owned())
            .collect(),
        selected_share: share,
        candidates_used: tuner.filters.len(),
    };
    if tuner.judged < MIN_JUDGED_SAMPLES {
        return Err(ServiceError::precondition(
            subject(),
            format!(
                "has {} samples with every reading usable after the filter's warm-up of {}; a report needs at least {MIN_JUDGED_SAMPLES}",
                tuner.judged, tuner.warmup
            ),
        ));
    }
    Ok(report(&run, &robot, candidate, tuner, &moves, &req))
}

fn build_tuner(
    run: &RunRow,
    robot: &ModelSource,
    spec: &BankSpec,
    moves: &[MoveRow],
    req: &TuningRequest,
) -> Result<Tuner, ServiceError> {
    let fs = run.sample_rate_hz;
    let modal = robot
        .reference_model()
        .map_err(|e| ServiceError::Internal(e.to_string()))?;
    let (n, p) = (2 * modal.modes(), robot.sensors().len());
    let window = ((req.window_s * fs).round() as usize).max(1);
    Ok(Tuner {
        robot: robot.clone(),
        spec: spec.clone(),
        fs,
        filters: HashMap::new(),
        x: None,
        next: DVector::zeros(n),
        nu: DVector::zeros(p),
        residual: DVector::zeros(p),
        equilibrium: modal.equilibrium(1.0),
        // One second (at least 1 000 samples) for the filter to forget its start.
        warmup: (fs as u64).max(1_000),
        seen: 0,
        judged: 0,
        last_seq: None,
        stats: (0..p)
            .map(|_| InnovationStats::new(window, req.lags))
            .collect(),
        still: (0..p).map(|_| StillNoise::default()).collect(),
        selections: HashMap::new(),
        per_move: vec![MoveTally::default(); moves.len()],
        still_from: still_stretches(run, moves),
        moves: moves.to_vec(),
    })
}

/// A density in words: µg/√Hz for an accelerometer, the unit's own otherwise.
fn density_text(kind: SensorKind, v: f64) -> String {
    match kind {
        SensorKind::Accelerometer => format!("{:.0} µg/√Hz", v / G_M_S2 * 1e6),
        _ => format!("{v:.3e}/√Hz"),
    }
}

fn report(
    run: &RunRow,
    robot: &ModelSource,
    candidate: TunedCandidate,
    tuner: Tuner,
    moves: &[MoveRow],
    req: &TuningRequest,
) -> TuningReport {
    let fs = run.sample_rate_hz;
    let z = normal_quantile(0.5 + req.confidence / 2.0);
    let mut suggestions = Vec::new();
    let mut consistent = true;
    let sensors: Vec<SensorTuning> = robot
        .sensors()
        .iter()
        .zip(tuner.stats.iter().zip(&tuner.still))
        .map(|(spec, (st, still))| {
            let bounds = NisBounds::new(st.count(), req.confidence);
            let mean = st.mean_nis();
            let wb = NisBounds::new(st.window() as u64, req.confidence);
            let nis = NisFigure {
                mean,
                lo: bounds.lo,
                hi: bounds.hi,
                consistent: bounds.contains(mean),
                windows_outside: st.window_means().iter().filter(|m| !wb.contains(**m)).count(),
                windows: st.window_means().len(),
            };
            let rho = st.autocorrelation();
            let band = z / (st.count().max(1) as f64).sqrt();
            let lags_outside = rho.iter().filter(|r| r.abs() > band).count();
            let (largest_lag, largest_rho) = rho
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
                .map_or((0, 0.0), |(l, r)| (l + 1, *r));
            let allowed = binomial_allowance(rho.len(), 1.0 - req.confidence, req.confidence);
            let whiteness = Whiteness {
                band,
                lags: rho.len(),
                lags_outside,
                largest_lag,
                largest_rho,
                white: lags_outside <= allowed,
            };
            let measured = (still.count() >= MIN_STILL_SAMPLES).then(|| still.density(fs));
            let noise = NoiseFigure {
                configured_density: spec.noise_density,
                measured_density: measured,
                ratio: measured.map(|m| m / spec.noise_density),
                still_samples: still.count(),
            };
            let kind = spec.kind;
            let id = &spec.id;
            if let (Some(m), Some(r)) = (noise.measured_density, noise.ratio)
                && !(1.0 / NOISE_RATIO_LIMIT..=NOISE_RATIO_LIMIT).contains(&r)
            {
                consistent = false;
                suggestions.push(Suggestion {
                    sensor: Some(id.clone()),
                    text: format!(
                        "{id} {} noise density {} measured against {} configured ({} still samples): set its noise_density to {m:.3e}",
                        kind_word(kind),
                        density_text(kind, m),
                        density_text(kind, spec.noise_density),
                        noise.still_samples
                    ),
                });
            }
            if !nis.consistent {
                consistent = false;
                let why = if mean > nis.hi {
                    "larger than the filter expects: the model misses dynamics the sensor sees (a payload off the grid, a mode left out) or the process noise (bank input_std) is set too small"
                } else {
                    "smaller than the filter expects: the configured measurement noise or process noise is larger than what the run shows"
                };
                suggestions.push(Suggestion {
                    sensor: Some(id.clone()),
                    text: format!(
                        "{id}: normalised innovation squared {mean:.3} outside [{:.3}, {:.3}] at {:.0} %, innovations {why}",
                        nis.lo,
                        nis.hi,
                        req.confidence * 100.0
                    ),
                });
            }
            if !whiteness.white {
                consistent = false;
                suggestions.push(Suggestion {
                    sensor: Some(id.clone()),
                    text: format!(
                        "{id}: innovations are correlated ({lags_outside} of {} lags outside ±{band:.4}, the largest ρ({largest_lag}) = {largest_rho:.3}): the filter lags the plant (process noise too small) or the model misses a mode",
                        rho.len()
                    ),
                });
            }
            SensorTuning {
                id: id.clone(),
                nis,
                whiteness,
                noise,
            }
        })
        .collect();
    let moves: Vec<MoveExcitation> = moves
        .iter()
        .enumerate()
        .map(|(k, m)| {
            let t = tuner.per_move[k];
            let share = if t.samples == 0 {
                1.0
            } else {
                t.low_excitation as f64 / t.samples as f64
            };
            let finite = |v: f64| (t.samples > 0 && v.is_finite()).then_some(v);
            MoveExcitation {
                index: k,
                start_seq: m.start_seq,
                low_excitation_share: share,
                identified: share <= MAX_LOW_EXCITATION_SHARE,
                payload_at_end_kg: finite(t.payload_kg),
                payload_spread_kg: finite(t.spread_kg),
            }
        })
        .collect();
    let unexcited: Vec<String> = moves
        .iter()
        .filter(|m| !m.identified)
        .map(|m| {
            format!(
                "{} ({:.0} % low excitation)",
                m.index + 1,
                m.low_excitation_share * 100.0
            )
        })
        .collect();
    if !unexcited.is_empty() {
        consistent = false;
        suggestions.push(Suggestion {
            sensor: None,
            text: format!(
                "moves {} did not excite the bank enough to identify the parameter: faster moves, or a lower bank excitation_threshold if the sensors' noise allows",
                unexcited.join(", ")
            ),
        });
    }
    if suggestions.is_empty() {
        suggestions.push(Suggestion {
            sensor: None,
            text: format!(
                "the innovations are consistent with the configured noise at {:.0} % and white, the measured noise matches the configured, and every move identified the parameter: nothing to change",
                req.confidence * 100.0
            ),
        });
    }
    TuningReport {
        run_id: run.id.clone(),
        candidate,
        confidence: req.confidence,
        samples: tuner.judged,
        warmup_samples: tuner.warmup.min(tuner.seen),
        sensors,
        moves,
        consistent,
        suggestions,
    }
}

fn kind_word(kind: SensorKind) -> &'static str {
    match kind {
        SensorKind::Accelerometer => "accelerometer",
        SensorKind::Strain { .. } => "strain gauge",
        SensorKind::Position => "position sensor",
    }
}
