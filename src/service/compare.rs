//! A run compared with its replays (`GET /api/v1/runs/{id}/compare`): per move, the
//! payload each bank had identified at its end and the residual vibration under each
//! bank's command; per replay, where its payload estimate diverged from the source's.
//!
//! The plant ran under the source's command only, so a replay's residual vibration is a
//! prediction, by superposition through the linear model (the core's
//! `analysis::superposition`, where the equations are): the drive position is the model's
//! input, and the command answered for sample k is the drive position for sample k + 1
//! (the protocol's `command_m`), so `Δu[k] = c′[k − 1] − u[k]` with c′ the replay's commands.
//! The model of each move is the source bank's candidate selected at its end (the nominal
//! robot for a moving grid, whose indices name different points as it moves), seen through
//! the tip accelerometer; Δz carries over from one move's model to the next. The source's
//! figures are measured.
//!
//! What it does not do: apply any command to anything, or compare runs of different
//! samples (`GET /api/v1/runs/compare` compares two runs' summaries).

use std::collections::HashMap;

use flexstate_core::analysis::superposition::{CommandEffect, EffectModel};
use flexstate_core::model::{ModalModel, ModelSource};
use serde::Serialize;

use super::finalize::{move_at, tip_sensor};
use super::{Limits, load_robot, run_bank};
use crate::error::ServiceError;
use crate::store::codec::EstimateRecord;
use crate::store::{MoveRow, RunFilter, RunRow, RunStatus, Store};

/// Seqs read at a time.
const PAGE_SEQS: u64 = 20_000;

/// Divergent stretches listed per replay at most (all are counted).
pub const MAX_SPANS: usize = 100;

/// A stretch of seqs, inclusive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
pub struct SeqSpan {
    /// First seq.
    pub from_seq: u64,
    /// Last seq.
    pub to_seq: u64,
}

/// One bank's side of a move.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct MoveSide {
    /// The run.
    pub run_id: String,
    /// The payload it had identified at the end of the move's dwell, kg (null for a bank
    /// over another parameter).
    pub payload_at_end_kg: Option<f64>,
    /// RMS tip acceleration over the dwell, m/s².
    pub residual_rms_m_s2: f64,
    /// Peak |tip acceleration| over the dwell, m/s².
    pub residual_peak_m_s2: f64,
    /// Whether the residual figures are predicted (a replay: its command never drove the
    /// plant) rather than measured (the source).
    pub predicted: bool,
    /// Samples of the move (motion and dwell) where its payload estimate diverged from the
    /// source's (0 for the source).
    pub diverged_samples: u64,
}

/// One move, every bank's side of it.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct MoveComparison {
    /// 0-based, the source's move index.
    pub index: usize,
    /// First seq of the motion.
    pub start_seq: u64,
    /// First seq of the dwell.
    pub dwell_seq: u64,
    /// The source first, then each replay in the order of `replays`.
    pub sides: Vec<MoveSide>,
}

/// One replay over the whole run.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct ReplaySummary {
    /// The derived run.
    pub run_id: String,
    /// Its label.
    pub label: String,
    /// Its bank (`inline` with revision 0 for a bank given with the replay).
    pub bank_id: String,
    /// See `bank_id`.
    pub bank_revision: u64,
    /// Samples where its payload estimate differs from the source's by more than the
    /// tolerance (or, for a bank over another parameter, its selection does).
    pub diverged_samples: u64,
    /// `diverged_samples` over the samples compared.
    pub diverged_share: f64,
    /// The divergent stretches, the first [`MAX_SPANS`].
    pub divergences: Vec<SeqSpan>,
    /// Predicted RMS tip acceleration over all dwells under its command, m/s².
    pub residual_vibration_rms_predicted_m_s2: f64,
}

/// A run and its replays.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct ReplayComparison {
    /// The source run.
    pub source_run_id: String,
    /// Its measured RMS tip acceleration over all dwells, m/s².
    pub residual_vibration_rms_m_s2: f64,
    /// Payload estimates this far apart count as diverged, kg.
    pub payload_tolerance_kg: f64,
    /// How the predicted figures are made.
    pub prediction: String,
    /// Each replay compared.
    pub replays: Vec<ReplaySummary>,
    /// Each of the source's moves.
    pub moves: Vec<MoveComparison>,
}

/// Sums over one dwell.
#[derive(Debug, Clone, Copy, Default)]
struct Dwell {
    n: u64,
    sq: f64,
    peak: f64,
    diverged: u64,
}

impl Dwell {
    /// Adds a tip acceleration (an unusable, non-finite reading is left out, as the bank
    /// left it out).
    fn add(&mut self, y: f64) {
        if !y.is_finite() {
            return;
        }
        self.n += 1;
        self.sq += y * y;
        self.peak = self.peak.max(y.abs());
    }

    fn rms(&self) -> f64 {
        if self.n == 0 {
            0.0
        } else {
            (self.sq / self.n as f64).sqrt()
        }
    }
}

/// A replay's walk through the run.
struct Walk {
    run: RunRow,
    effect: CommandEffect,
    /// The replay's command for the sample being walked (answered for the one before).
    command_m: Option<f64>,
    dwells: Vec<Dwell>,
    diverged: u64,
    compared: u64,
    spans: Vec<SeqSpan>,
    open_span: Option<SeqSpan>,
}

impl Walk {
    fn diverge(&mut self, seq: u64) {
        self.diverged += 1;
        match &mut self.open_span {
            Some(s) if s.to_seq + 1 == seq => s.to_seq = seq,
            open => {
                if let Some(done) = open.take()
                    && self.spans.len() < MAX_SPANS
                {
                    self.spans.push(done);
                }
                *open = Some(SeqSpan {
                    from_seq: seq,
                    to_seq: seq,
                });
            }
        }
    }
}

/// Whether two estimates of one sample diverge: payloads more than `tol_kg` apart, or,
/// where either has none (a bank over another parameter), different selections.
fn diverged(a: &EstimateRecord, b: &EstimateRecord, tol_kg: f64) -> bool {
    let (pa, pb) = (a.head.payload_kg, b.head.payload_kg);
    if pa.is_finite() && pb.is_finite() {
        (pa - pb).abs() > tol_kg
    } else {
        a.head.selected != b.head.selected
    }
}

/// Compares run `source_id` with its finished replays (`only`: just these), payloads
/// `tol_kg` apart counting as diverged.
pub async fn compare(
    store: &Store,
    limits: &Limits,
    source_id: &str,
    only: Option<&[String]>,
    tol_kg: f64,
) -> Result<ReplayComparison, ServiceError> {
    let source = store.get_run(source_id).await?;
    let mut replays = store
        .list_runs(&RunFilter {
            source_run_id: Some(source.id.clone()),
            status: Some(RunStatus::Finished),
            limit: 500,
            ..RunFilter::default()
        })
        .await?;
    replays.reverse();
    if let Some(ids) = only {
        for id in ids {
            if !replays.iter().any(|r| &r.id == id) {
                return Err(ServiceError::invalid(
                    "replays",
                    format!("'{id}' is not a finished replay of run {}", source.id),
                ));
            }
        }
        replays.retain(|r| ids.contains(&r.id));
    }
    let (_, robot) = load_robot(store, &source.robot_id, Some(source.robot_revision)).await?;
    let moves = store.moves(&source.id).await?;
    let models = effect_models(store, limits, &source, &robot, &moves).await?;
    let states = models.models[0].states();
    let mut walks: Vec<Walk> = replays
        .into_iter()
        .map(|run| Walk {
            run,
            effect: CommandEffect::new(states),
            command_m: None,
            dwells: vec![Dwell::default(); moves.len()],
            diverged: 0,
            compared: 0,
            spans: Vec::new(),
            open_span: None,
        })
        .collect();
    let tip = tip_sensor(&source, &robot);
    let mut measured = vec![Dwell::default(); moves.len()];
    let end = source.durable_seq.unwrap_or(0);
    let mut next = source.durable_seq.map(|_| 0);
    while let Some(from) = next {
        let page = store.page(&source, from, end, PAGE_SEQS).await?;
        next = page.next;
        let Some(last) = page.samples.last().map(|s| s.seq) else {
            continue;
        };
        for w in &mut walks {
            let theirs = store.estimates(&w.run, from, last).await?;
            let mut j = 0;
            for (smp, est) in page.samples.iter().zip(&page.estimates) {
                while j < theirs.len() && theirs[j].head.seq < smp.seq {
                    j += 1;
                }
                let Some(e) = theirs.get(j).filter(|e| e.head.seq == smp.seq) else {
                    continue;
                };
                let m = move_at(&moves, smp.seq);
                let du = w.command_m.map_or(0.0, |c| c - smp.drive_position_m);
                w.command_m = Some(e.head.command_m);
                let dy = w.effect.step(models.at(m), du);
                w.compared += 1;
                let split = diverged(est, e, tol_kg);
                if split {
                    w.diverge(smp.seq);
                }
                if let Some(k) = m {
                    w.dwells[k].diverged += u64::from(split);
                    if smp.seq >= moves[k].end_seq {
                        let y = tip.map_or(f64::NAN, |t| smp.accelerations_m_s2[t]);
                        w.dwells[k].add(y + dy);
                    }
                }
            }
        }
        for smp in &page.samples {
            if let (Some(k), Some(t)) = (move_at(&moves, smp.seq), tip)
                && smp.seq >= moves[k].end_seq
            {
                measured[k].add(smp.accelerations_m_s2[t]);
            }
        }
    }
    report(&source, &moves, &measured, walks, tol_kg, store).await
}

/// The models a run's moves see: the source bank's candidate at each move's end (the
/// nominal robot for a moving grid, a run without moves, and where no estimate is), each
/// built once.
struct EffectModels {
    /// The nominal robot's first.
    models: Vec<EffectModel>,
    /// Per move, its model's index in `models`.
    per_move: Vec<usize>,
}

impl EffectModels {
    /// The model of move `m` (`None`, before the first move: the first move's).
    fn at(&self, m: Option<usize>) -> &EffectModel {
        let k = m.or((!self.per_move.is_empty()).then_some(0));
        &self.models[k.map_or(0, |k| self.per_move[k])]
    }
}

async fn effect_models(
    store: &Store,
    limits: &Limits,
    source: &RunRow,
    robot: &ModelSource,
    moves: &[MoveRow],
) -> Result<EffectModels, ServiceError> {
    let fs = source.sample_rate_hz;
    let tip = tip_sensor(source, robot)
        .and_then(|i| {
            robot
                .sensors()
                .iter()
                .find(|s| s.id == source.sensor_layout[i])
        })
        .cloned()
        .ok_or_else(|| {
            ServiceError::precondition(
                format!("run {}", source.id),
                "has no accelerometer to predict the residual vibration at",
            )
        })?;
    let bank = run_bank(store, source).await?;
    let spec = bank
        .to_spec(robot.sensors().len(), limits.max_models, &|f| {
            format!("bank.{f}")
        })
        .ok()
        .filter(|s| s.moving_dwell_s.is_none());
    // Each model once (the nominal robot first), and per move the index of its model.
    let reference = robot
        .reference_model()
        .map_err(|e| ServiceError::invalid("robot", e.to_string()))?;
    let effect_model = |m: &ModalModel| {
        EffectModel::new(m, &tip, fs)
            .map_err(|e| ServiceError::invalid("sample_rate_hz", e.to_string()))
    };
    let mut models = vec![effect_model(&reference)?];
    let mut index_of: HashMap<u32, usize> = HashMap::new();
    let mut per_move = Vec::with_capacity(moves.len());
    for m in moves {
        let at_end = store.estimates(source, m.end_seq, m.end_seq).await?;
        let k = match (&spec, at_end.first()) {
            (Some(spec), Some(e)) => {
                let i = e.head.selected;
                match index_of.get(&i) {
                    Some(&k) => k,
                    None => {
                        let m = spec
                            .candidate_model(robot, i as usize)
                            .map_err(|e| ServiceError::Internal(format!("candidate {i}: {e}")))?
                            .2;
                        models.push(effect_model(&m)?);
                        index_of.insert(i, models.len() - 1);
                        models.len() - 1
                    }
                }
            }
            _ => 0,
        };
        per_move.push(k);
    }
    Ok(EffectModels { models, per_move })
}

async fn report(
    source: &RunRow,
    moves: &[MoveRow],
    measured: &[Dwell],
    mut walks: Vec<Walk>,
    tol_kg: f64,
    store: &Store,
) -> Result<ReplayComparison, ServiceError> {
    let overall = |d: &[Dwell]| {
        let (n, sq) = d.iter().fold((0u64, 0.0), |(n, s), x| (n + x.n, s + x.sq));
        if n == 0 { 0.0 } else { (sq / n as f64).sqrt() }
    };
    let mut their_moves = Vec::with_capacity(walks.len());
    for w in &mut walks {
        if let Some(s) = w.open_span.take()
            && w.spans.len() < MAX_SPANS
        {
            w.spans.push(s);
        }
        their_moves.push(store.moves(&w.run.id).await?);
    }
    let payload = |p: f64| p.is_finite().then_some(p);
    let rows = moves
        .iter()
        .enumerate()
        .map(|(k, m)| {
            let mut sides = vec![MoveSide {
                run_id: source.id.clone(),
                payload_at_end_kg: payload(m.payload_at_end_kg),
                residual_rms_m_s2: measured[k].rms(),
                residual_peak_m_s2: measured[k].peak,
                predicted: false,
                diverged_samples: 0,
            }];
            for (w, theirs) in walks.iter().zip(&their_moves) {
                sides.push(MoveSide {
                    run_id: w.run.id.clone(),
                    payload_at_end_kg: theirs.get(k).and_then(|t| payload(t.payload_at_end_kg)),
                    residual_rms_m_s2: w.dwells[k].rms(),
                    residual_peak_m_s2: w.dwells[k].peak,
                    predicted: true,
                    diverged_samples: w.dwells[k].diverged,
                });
            }
            MoveComparison {
                index: k,
                start_seq: m.start_seq,
                dwell_seq: m.end_seq,
                sides,
            }
        })
        .collect();
    Ok(ReplayComparison {
        source_run_id: source.id.clone(),
        residual_vibration_rms_m_s2: overall(measured),
        payload_tolerance_kg: tol_kg,
        prediction: "a replay's residual vibration is predicted, not measured: the measured tip \
            acceleration plus the linear model's response (the source bank's candidate at each \
            move's end) to the replay's command minus the drive position the run had, as if an \
            ideal drive had followed the replay's command"
            .into(),
        replays: walks
            .into_iter()
            .map(|w| ReplaySummary {
                diverged_share: if w.compared == 0 {
                    0.0
                } else {
                    w.diverged as f64 / w.compared as f64
                },
                residual_vibration_rms_predicted_m_s2: overall(&w.dwells),
                run_id: w.run.id,
                label: w.run.label,
                bank_id: w.run.bank_id,
                bank_revision: w.run.bank_revision,
                diverged_samples: w.diverged,
                divergences: w.spans,
            })
            .collect(),
        moves: rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn divergent_seqs_merge_into_spans() {
        let mut w = Walk {
            run: crate::store::RunRow {
                id: "r".into(),
                robot_id: String::new(),
                robot_revision: 1,
                bank_id: String::new(),
                bank_revision: 1,
                label: String::new(),
                sample_rate_hz: 1000.0,
                sensor_layout: vec![],
                joint_count: 0,
                state_dim: 0,
                reply_every: 1,
                status: RunStatus::Finished,
                started_at_ms: 0,
                ended_at_ms: None,
                durable_seq: None,
                samples: 0,
                duplicates: 0,
                time_gaps: 0,
                unusable_samples: 0,
                summary: None,
                lease_node: None,
                lease_epoch: 1,
                source_run_id: None,
                bank_body: None,
                owner: None,
            },
            effect: CommandEffect::new(0),
            command_m: None,
            dwells: vec![],
            diverged: 0,
            compared: 0,
            spans: vec![],
            open_span: None,
        };
        for seq in [3, 4, 5, 9, 11, 12] {
            w.diverge(seq);
        }
        assert_eq!(w.diverged, 6);
        assert_eq!(
            w.spans,
            vec![
                SeqSpan {
                    from_seq: 3,
                    to_seq: 5
                },
                SeqSpan {
                    from_seq: 9,
                    to_seq: 9
                }
            ]
        );
        assert_eq!(
            w.open_span,
            Some(SeqSpan {
                from_seq: 11,
                to_seq: 12
            })
        );
    }
}
