//! Closing a run: the cycle analysis of its stored samples and estimates
//! (`flexstate_core::analysis::cycle`) and its summary. The same code answers
//! `GET /runs/{id}/cycles` for runs that are still open or were interrupted.
//!
//! A cell that knows where its moves start says so with a `marker` event whose text is
//! `move` or begins with `move:` (`move:station-2`); when a run has any, its moves are
//! segmented at those marks, otherwise from the setpoint or drive position.

use flexstate_core::analysis::cycle::{CycleRule, CycleSignals, analyse_cycle};
use flexstate_core::model::SensorKind;
use serde::Serialize;

use crate::error::ServiceError;
use crate::store::codec::CycleColumns;
use crate::store::{EventRow, MoveRow, RunRow, Store};
use flexstate_core::model::Description;

/// A run's summary as stored and sent in `Finished`.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Summary {
    /// Samples stored.
    pub samples: u64,
    /// Duration at the sample rate, s.
    pub duration_s: f64,
    /// Moves found.
    pub moves: u32,
    /// `marks` when the moves start at the cell's move marks, `motion` when they were
    /// found from the setpoint or drive position.
    pub segmented_by: String,
    /// Payload estimate at the end, kg (null for a bank over another parameter).
    pub final_payload_kg: Option<f64>,
    /// Mean motion + settle time over the moves that settled, s.
    pub cycle_time_s: Option<f64>,
    /// Longest settle time of a move that settled, s.
    #[serde(default)]
    pub worst_settle_time_s: Option<f64>,
    /// Moves that had not settled when the next began (or the run ended).
    #[serde(default)]
    pub unsettled_moves: u32,
    /// RMS tip acceleration over all dwells, m/s².
    pub residual_vibration_rms_m_s2: f64,
    /// Sensor used as the tip accelerometer.
    pub tip_sensor: String,
    /// Samples with a reading the bank could not use (non-finite, or at or past the
    /// sensor's `range_m_s2`), stepped without it.
    #[serde(default)]
    pub unusable_samples: u64,
}

/// Each sensor of the run's layout that the robot configures: its index in the samples and
/// its configuration.
pub fn layout_sensors<'a>(
    run: &'a RunRow,
    robot: &'a flexstate_core::model::ModelSource,
) -> impl Iterator<Item = (usize, &'a flexstate_core::model::SensorSpec)> {
    run.sensor_layout
        .iter()
        .enumerate()
        .filter_map(|(i, id)| robot.sensors().iter().find(|s| &s.id == id).map(|s| (i, s)))
}

/// Index of the accelerometer farthest along the link in the run's layout (the tip one).
pub fn tip_sensor(run: &RunRow, robot: &flexstate_core::model::ModelSource) -> Option<usize> {
    layout_sensors(run, robot)
        .filter(|(_, s)| matches!(s.kind, SensorKind::Accelerometer))
        .map(|(i, s)| (i, s.location_m))
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(i, _)| i)
}

/// The stored move whose motion or dwell holds `seq`: the last one starting at or before
/// it (`moves` in order, as `Store::moves` gives them).
pub fn move_at(moves: &[MoveRow], seq: u64) -> Option<usize> {
    moves.partition_point(|m| m.start_seq <= seq).checked_sub(1)
}

/// Whether `e` marks the start of a move (see the module doc).
fn is_move_mark(e: &EventRow) -> bool {
    e.kind == "marker"
        && e.text
            .as_deref()
            .is_some_and(|t| t == "move" || t.starts_with("move:"))
}

/// Moves and summary of the stored part of `run`, from its cycle columns and events.
pub fn analyse(
    run: &RunRow,
    tip: Option<usize>,
    c: &CycleColumns,
    events: &[EventRow],
    rule: &CycleRule,
) -> Result<(Summary, Vec<MoveRow>), ServiceError> {
    let n = c.seq.len().min(c.payload_kg.len());
    // Each move mark at the first stored sample at or after its seq (events come in seq
    // order, so these ascend; two marks on one sample are one).
    let mut move_starts: Vec<usize> = events
        .iter()
        .filter(|e| is_move_mark(e))
        .map(|e| c.seq[..n].partition_point(|&s| s < e.seq))
        .filter(|&k| k < n)
        .collect();
    move_starts.dedup();
    // Segment on the setpoint when the cell sent one with every sample.
    let motion: &[f64] = if n > 0 && c.setpoint_m[..n].iter().all(|v| !v.is_nan()) {
        &c.setpoint_m[..n]
    } else {
        &c.drive_position_m[..n]
    };
    let moves = analyse_cycle(
        &CycleSignals {
            sample_rate_hz: run.sample_rate_hz,
            motion_m: motion,
            tip_acceleration_m_s2: &c.tip_acceleration_m_s2[..n],
            payload_kg: &c.payload_kg[..n],
            move_starts: &move_starts,
        },
        rule,
    )
    .map_err(|e| ServiceError::invalid("cycle", e.to_string()))?;
    let rows: Vec<MoveRow> = moves
        .iter()
        .enumerate()
        .map(|(i, m)| MoveRow {
            index: i,
            start_seq: c.seq[m.start_index],
            end_seq: c.seq[m.end_index.min(n - 1)],
            from_m: m.from_m,
            to_m: m.to_m,
            motion_time_s: m.motion_time_s,
            settle_time_s: m.settle_time_s,
            residual_peak_m_s2: m.residual_peak_m_s2,
            residual_rms_m_s2: m.residual_rms_m_s2,
            payload_at_end_kg: m.payload_at_end_kg,
        })
        .collect();
    let settled: Vec<f64> = moves.iter().filter_map(|m| m.cycle_time_s()).collect();
    let (sum2, count) = moves.iter().fold((0.0, 0usize), |(s, k), m| {
        let len = m.next_index - m.end_index;
        (s + m.residual_rms_m_s2.powi(2) * len as f64, k + len)
    });
    let summary = Summary {
        unusable_samples: run.unusable_samples,
        samples: n as u64,
        duration_s: n as f64 / run.sample_rate_hz,
        moves: moves.len() as u32,
        segmented_by: if move_starts.is_empty() {
            "motion"
        } else {
            "marks"
        }
        .into(),
        final_payload_kg: c.payload_kg[..n].last().copied().filter(|p| p.is_finite()),
        worst_settle_time_s: moves
            .iter()
            .filter_map(|m| m.settle_time_s)
            .reduce(f64::max),
        unsettled_moves: moves.iter().filter(|m| m.settle_time_s.is_none()).count() as u32,
        cycle_time_s: (!settled.is_empty())
            .then(|| settled.iter().sum::<f64>() / settled.len() as f64),
        residual_vibration_rms_m_s2: if count > 0 {
            (sum2 / count as f64).sqrt()
        } else {
            0.0
        },
        tip_sensor: tip
            .map(|k| run.sensor_layout[k].clone())
            .unwrap_or_default(),
    };
    Ok((summary, rows))
}

/// Reads the stored run's cycle columns and analyses them (on a blocking thread).
pub async fn analyse_stored(
    store: &Store,
    run: &RunRow,
    tip: Option<usize>,
) -> Result<(Summary, Vec<MoveRow>), ServiceError> {
    let columns = store.cycle_columns(run, tip).await?;
    let events = store.events(&run.id).await?;
    let run = run.clone();
    tokio::task::spawn_blocking(move || {
        analyse(&run, tip, &columns, &events, &CycleRule::default())
    })
    .await
    .map_err(|e| ServiceError::Internal(e.to_string()))?
}

/// Finishes a settled run (a streamed one, or a replay's derived run): the cycle analysis
/// of its stored samples, then its summary and moves stored and the status `finished`,
/// under the lease `open` holds.
pub async fn finish(
    store: &Store,
    open: &RunRow,
    robot: &Description,
) -> Result<(RunRow, Summary), ServiceError> {
    let run = store.get_run(&open.id).await?;
    // A state-space robot has no accelerometer geometry: its summary has no tip signal.
    let tip = robot.modal().and_then(|m| tip_sensor(&run, m));
    let (summary, moves) = analyse_stored(store, &run, tip).await?;
    let json = serde_json::to_value(&summary).map_err(|e| ServiceError::Internal(e.to_string()))?;
    store
        .finalize_run(&run.id, open.lease_epoch, &json, &moves)
        .await?;
    Ok((run, summary))
}
