//! The JSON the REST API answers with for stored runs: a run, its events, moves and
//! samples, each with its OpenAPI schema. The store's rows are plain data; these are the
//! published contract, so a column can change without changing the API (and the other
//! way round). Estimates have theirs in `runs` (`EstimateJson`).

use serde::Serialize;
use utoipa::ToSchema;

use crate::store::codec::{self, SampleRecord};
use crate::store::{EventRow, MoveRow, RunRow, RunStatus};

/// Where a run stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum RunStatusJson {
    /// A stream is attached (or was, until a crash: a restart marks those interrupted).
    Open,
    /// Ended without Finish, or by an error: resumable.
    Interrupted,
    /// Finished and analysed; final.
    Finished,
}

impl From<RunStatus> for RunStatusJson {
    fn from(s: RunStatus) -> Self {
        match s {
            RunStatus::Open => Self::Open,
            RunStatus::Interrupted => Self::Interrupted,
            RunStatus::Finished => Self::Finished,
        }
    }
}

/// A run as listed.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct RunJson {
    /// Run id.
    pub id: String,
    /// Robot configuration and the revision used.
    pub robot_id: String,
    /// See `robot_id`.
    pub robot_revision: u64,
    /// Bank configuration and the revision used.
    pub bank_id: String,
    /// See `bank_id`.
    pub bank_revision: u64,
    /// Free text.
    pub label: String,
    /// Hz.
    pub sample_rate_hz: f64,
    /// Sensor ids in sample order.
    pub sensor_layout: Vec<String>,
    /// Joint angles per sample: a chain robot's joints, from the base outward (absent: 0).
    #[serde(skip_serializing_if = "is_zero")]
    pub joint_count: usize,
    /// State entries per estimate.
    pub state_dim: usize,
    /// Estimates go out for every k-th sample.
    pub reply_every: u64,
    /// Where the run stands.
    pub status: RunStatusJson,
    /// ms since the Unix epoch.
    pub started_at_ms: i64,
    /// ms since the Unix epoch, once ended.
    pub ended_at_ms: Option<i64>,
    /// Highest seq committed.
    pub durable_seq: Option<u64>,
    /// Samples stored.
    pub samples: u64,
    /// Resent samples ignored as duplicates.
    pub duplicates: u64,
    /// Samples after a timestamp gap or clock jump.
    pub time_gaps: u64,
    /// Samples with a reading the bank could not use (not finite, or saturated).
    pub unusable_samples: u64,
    /// The summary once finalized (JSON).
    #[schema(value_type = Option<Object>)]
    pub summary: Option<serde_json::Value>,
    /// For a replay: the run it replays (`POST /api/v1/runs/{id}/replays`); absent for a
    /// streamed run.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub source_run_id: Option<String>,
    /// The identity (token or client-certificate name) that started it: only it or an
    /// admin may resume it. `null`: started with authentication off, or a replay.
    pub owner: Option<String>,
}

impl From<RunRow> for RunJson {
    fn from(r: RunRow) -> Self {
        Self {
            id: r.id,
            robot_id: r.robot_id,
            robot_revision: r.robot_revision,
            bank_id: r.bank_id,
            bank_revision: r.bank_revision,
            label: r.label,
            sample_rate_hz: r.sample_rate_hz,
            sensor_layout: r.sensor_layout,
            joint_count: r.joint_count,
            state_dim: r.state_dim,
            reply_every: r.reply_every,
            status: r.status.into(),
            started_at_ms: r.started_at_ms,
            ended_at_ms: r.ended_at_ms,
            durable_seq: r.durable_seq,
            samples: r.samples,
            duplicates: r.duplicates,
            time_gaps: r.time_gaps,
            unusable_samples: r.unusable_samples,
            summary: r.summary,
            source_run_id: r.source_run_id,
            owner: r.owner,
        }
    }
}

/// A stored event.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct EventJson {
    /// Sample it applies from.
    pub seq: u64,
    /// `pick`, `drop` or `marker`.
    pub kind: String,
    /// Pick: the payload mass if known, kg.
    pub mass_kg: Option<f64>,
    /// Marker text.
    pub text: Option<String>,
}

impl From<EventRow> for EventJson {
    fn from(e: EventRow) -> Self {
        Self {
            seq: e.seq,
            kind: e.kind,
            mass_kg: e.mass_kg,
            text: e.text,
        }
    }
}

/// A move of the cycle analysis, as REST answers it: `store::MoveRow`'s fields with their
/// serde and OpenAPI derives (the names are the API's contract; the store's rows carry
/// none, the core's `MoveAnalysis` is in sample indices).
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct MoveJson {
    /// 0-based index in the run.
    pub index: usize,
    /// seq of the first sample of the motion and of the first sample of the dwell.
    pub start_seq: u64,
    /// See `start_seq`.
    pub end_seq: u64,
    /// Motion signal at start and end, m.
    pub from_m: f64,
    /// See `from_m`.
    pub to_m: f64,
    /// Motion time, s.
    pub motion_time_s: f64,
    /// Settle time after the motion (§6.6.1 RMS tip-acceleration rule), s; null if it did
    /// not settle before the next move.
    pub settle_time_s: Option<f64>,
    /// Peak |tip acceleration| over the dwell, m/s².
    pub residual_peak_m_s2: f64,
    /// RMS tip acceleration over the dwell, m/s².
    pub residual_rms_m_s2: f64,
    /// Payload estimate at the end of the dwell, kg.
    pub payload_at_end_kg: f64,
}

impl From<MoveRow> for MoveJson {
    fn from(m: MoveRow) -> Self {
        Self {
            index: m.index,
            start_seq: m.start_seq,
            end_seq: m.end_seq,
            from_m: m.from_m,
            to_m: m.to_m,
            motion_time_s: m.motion_time_s,
            settle_time_s: m.settle_time_s,
            residual_peak_m_s2: m.residual_peak_m_s2,
            residual_rms_m_s2: m.residual_rms_m_s2,
            payload_at_end_kg: m.payload_at_end_kg,
        }
    }
}

/// One stored sample.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct SampleJson {
    /// Sequence number.
    pub seq: u64,
    /// Client timestamp, ns.
    pub t_ns: i64,
    /// Drive displacement, m.
    pub drive_position_m: f64,
    /// Commanded drive position, m, if sent.
    pub setpoint_m: Option<f64>,
    /// Sensor readings in the run's layout order, as they came; null for a reading that
    /// was not a finite number (JSON has no NaN; the CSV export writes it as it came).
    pub accelerations_m_s2: Vec<Option<f64>>,
    /// The readings the bank could not use (not finite, or at or past the sensor's
    /// `range_m_s2`), as indices into the run's `sensor_layout`; empty for almost every
    /// sample.
    pub unusable: Vec<usize>,
    /// Joint angles, rad, from the base outward (a chain robot's run; absent otherwise).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub joint_angles_rad: Vec<f64>,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

impl From<SampleRecord> for SampleJson {
    fn from(s: SampleRecord) -> Self {
        Self {
            joint_angles_rad: s.joint_angles_rad,
            seq: s.seq,
            t_ns: s.t_ns,
            drive_position_m: s.drive_position_m,
            setpoint_m: s.setpoint_m,
            unusable: codec::sensors_of(s.unusable, s.accelerations_m_s2.len()).collect(),
            accelerations_m_s2: s
                .accelerations_m_s2
                .into_iter()
                .map(|a| a.is_finite().then_some(a))
                .collect(),
        }
    }
}

/// Converts every row.
pub fn all<R, J: From<R>>(rows: Vec<R>) -> Vec<J> {
    rows.into_iter().map(J::from).collect()
}
