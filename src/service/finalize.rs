//! Closing a run: the cycle analysis of its stored samples and estimates
//! (`flexstate_core::analysis::cycle`) and its summary. The same code answers
//! `GET /runs/{id}/cycles` for runs that are still open or were interrupted.

use flexstate_core::analysis::cycle::{CycleRule, CycleSignals, analyse_cycle};
use flexstate_core::model::SensorKind;
use serde::Serialize;

use crate::error::ServiceError;
use crate::grpc::proto;
use crate::store::codec::{EstimateRecord, SampleRecord};
use crate::store::{MoveRow, RunRow, Store};

/// A run's summary as stored and sent in `Finished`.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Summary {
    /// Samples stored.
    pub samples: u64,
    /// Duration at the sample rate, s.
    pub duration_s: f64,
    /// Moves found.
    pub moves: u32,
    /// Payload estimate at the end, kg (null for a bank over another parameter).
    pub final_payload_kg: Option<f64>,
    /// Mean motion + settle time over the moves that settled, s.
    pub cycle_time_s: Option<f64>,
    /// RMS tip acceleration over all dwells, m/s².
    pub residual_vibration_rms_m_s2: f64,
    /// Sensor used as the tip accelerometer.
    pub tip_sensor: String,
}

impl Summary {
    /// The wire form.
    pub fn to_proto(&self, run_id: &str) -> proto::RunSummary {
        proto::RunSummary {
            run_id: run_id.to_owned(),
            samples: self.samples,
            duration_s: self.duration_s,
            moves: self.moves,
            final_payload_kg: self.final_payload_kg.unwrap_or(f64::NAN),
            cycle_time_s: self.cycle_time_s,
            residual_vibration_rms_m_s2: self.residual_vibration_rms_m_s2,
        }
    }
}

/// Index of the accelerometer farthest along the link in the run's layout (the tip one).
pub fn tip_sensor(run: &RunRow, robot: &flexstate_core::model::Robot) -> Option<usize> {
    run.sensor_layout
        .iter()
        .enumerate()
        .filter_map(|(i, id)| {
            robot
                .sensors()
                .iter()
                .find(|s| &s.id == id && matches!(s.kind, SensorKind::Accelerometer))
                .map(|s| (i, s.location_m))
        })
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(i, _)| i)
}

/// Moves and summary of the stored part of `run`.
pub fn analyse(
    run: &RunRow,
    tip: Option<usize>,
    samples: &[SampleRecord],
    estimates: &[EstimateRecord],
    rule: &CycleRule,
) -> Result<(Summary, Vec<MoveRow>), ServiceError> {
    let n = samples.len().min(estimates.len());
    let use_setpoint = n > 0 && samples.iter().all(|s| s.setpoint_m.is_some());
    let motion: Vec<f64> = samples[..n]
        .iter()
        .map(|s| {
            if use_setpoint {
                s.setpoint_m.unwrap_or(s.drive_position_m)
            } else {
                s.drive_position_m
            }
        })
        .collect();
    let acc: Vec<f64> = samples[..n]
        .iter()
        .map(|s| tip.map_or(0.0, |k| s.accelerations_m_s2[k]))
        .collect();
    let payload: Vec<f64> = estimates[..n].iter().map(|e| e.payload_kg).collect();
    let moves = analyse_cycle(
        &CycleSignals {
            sample_rate_hz: run.sample_rate_hz,
            motion_m: &motion,
            tip_acceleration_m_s2: &acc,
            payload_kg: &payload,
        },
        rule,
    )
    .map_err(|e| ServiceError::invalid("cycle", e.to_string()))?;
    let rows: Vec<MoveRow> = moves
        .iter()
        .enumerate()
        .map(|(i, m)| MoveRow {
            index: i,
            start_seq: samples[m.start_index].seq,
            end_seq: samples[m.end_index.min(n - 1)].seq,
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
    let (sum2, count) = moves.iter().fold((0.0, 0usize), |(s, c), m| {
        let len = m.next_index - m.end_index;
        (s + m.residual_rms_m_s2.powi(2) * len as f64, c + len)
    });
    let summary = Summary {
        samples: n as u64,
        duration_s: n as f64 / run.sample_rate_hz,
        moves: moves.len() as u32,
        final_payload_kg: estimates[..n]
            .last()
            .map(|e| e.payload_kg)
            .filter(|p| p.is_finite()),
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

/// Loads the whole stored run and analyses it (on a blocking thread).
pub async fn analyse_stored(
    store: &Store,
    run: &RunRow,
    tip: Option<usize>,
) -> Result<(Summary, Vec<MoveRow>), ServiceError> {
    let samples = store.samples(run, 0, u64::MAX).await?;
    let estimates = store.estimates(run, 0, u64::MAX).await?;
    let run = run.clone();
    tokio::task::spawn_blocking(move || {
        analyse(&run, tip, &samples, &estimates, &CycleRule::default())
    })
    .await
    .map_err(|e| ServiceError::Internal(e.to_string()))?
}
