//! What a run, its shadow banks and a replay are built from, shared by the lifecycle
//! (`runs`), the shadows (`shadows`) and replays (`replay`): the client's Start request and
//! its bounds, the bank built within the server's model cap, and the run machine's
//! settings.
//!
//! Not here: opening, resuming or settling a run (`runs`).

use flexstate_core::estimate::bank::{Bank, MAX_MODELS};
use flexstate_core::model::{Description, ModelSource};

use super::Limits;
use super::machine::{MAX_RESEND_WINDOW, MachineSettings};
use crate::config::bank::BankConfig;
use crate::error::ServiceError;
use crate::store::RunRow;

/// Longest robot, bank or run id a client may name, bytes (REST ids are at most 64, run
/// ids 32): a longer one is refused before it is looked up or echoed.
const MAX_ID_BYTES: usize = 128;

/// Highest sample rate a run may declare, Hz.
pub const MAX_SAMPLE_RATE_HZ: f64 = 100_000.0;

/// Longest run label, bytes.
pub const MAX_LABEL_BYTES: usize = 256;

/// A client's request to open a run (the `start.*` fields).
#[derive(Debug, Clone)]
pub struct StartRun {
    /// Robot configuration id.
    pub robot_id: String,
    /// Its revision (`None`: the latest).
    pub robot_revision: Option<u64>,
    /// Bank configuration id.
    pub bank_id: String,
    /// Its revision (`None`: the latest).
    pub bank_revision: Option<u64>,
    /// Hz.
    pub sample_rate_hz: f64,
    /// Sensor ids in sample order: must be the robot's.
    pub sensor_layout: Vec<String>,
    /// Free text.
    pub label: String,
    /// Answer every k-th seq (0 counts as 1).
    pub reply_every: u64,
    /// Shadow banks (`service::shadows`): id and revision (`None`: the latest).
    pub shadow_banks: Vec<(String, Option<u64>)>,
}

/// Refuses an id that is empty or longer than [`MAX_ID_BYTES`], naming `field`.
pub(super) fn check_id(field: &str, id: &str) -> Result<(), ServiceError> {
    if id.is_empty() {
        return Err(ServiceError::invalid(field, "is required"));
    }
    if id.len() > MAX_ID_BYTES {
        return Err(ServiceError::invalid(
            field,
            format!("{} bytes; an id has at most {MAX_ID_BYTES}", id.len()),
        ));
    }
    Ok(())
}

/// The settings of `run`'s machine: from the run row, the bank configuration and the
/// server's chunk size (`limits.chunk_samples`). A replay uses the same, so its chunks and
/// estimates are those of the run it replays.
pub fn machine_settings(
    run: &RunRow,
    robot: &Description,
    bank: &BankConfig,
    chunk_samples: usize,
) -> MachineSettings {
    let fs = run.sample_rate_hz;
    // Each layout sensor's range (`check_layout` found every id on the robot).
    let ranges = run.sensor_layout.iter().map(|id| robot.range(id)).collect();
    MachineSettings {
        sample_rate_hz: fs,
        sensor_ids: run.sensor_layout.clone(),
        joint_count: run.joint_count,
        reply_every: run.reply_every.max(1),
        report_weights: bank.report_weights,
        // At most 100 ms of samples per chunk.
        chunk_samples: chunk_samples
            .min(((fs * 0.1) as usize).max(1))
            .min(crate::store::MAX_CHUNK_SAMPLES),
        warmup_samples: (bank.weight_time_constant_s.unwrap_or(1.0) * fs) as u64,
        // 10 s of samples.
        resend_window: ((fs * 10.0) as u64).clamp(1000, MAX_RESEND_WINDOW),
        ranges,
    }
}

/// Builds the bank of a run on the blocking pool, within the server's model cap. A bank
/// that does not fit the robot (another sensor count, a parameter it lacks) is
/// FAILED_PRECONDITION naming the key.
pub async fn build_bank(
    limits: &Limits,
    robot: &Description,
    bank: &BankConfig,
    fs: f64,
) -> Result<Bank, ServiceError> {
    let field = |f: &str| format!("bank.{f}");
    let precondition = |e| match e {
        crate::config::ConfigError::Invalid { field, reason } => {
            ServiceError::precondition(field, reason)
        }
        other => ServiceError::precondition("bank", other.to_string()),
    };
    let sensors = robot.sensor_ids().len();
    let spec = bank
        .to_spec(sensors, MAX_MODELS, &field)
        .map_err(precondition)?;
    let plan = bank.pose_plan(&field).map_err(precondition)?;
    let count: usize = spec.axes.iter().map(|a| a.values.len()).product();
    limits.check_models("bank.candidates", count)?;
    if let Some(p) = &plan {
        let Description::Modal(ModelSource::Chain(chain)) = robot else {
            return Err(ServiceError::precondition(
                "bank.poses_deg",
                "the robot has no joints: a bank is scheduled over pose on a chain robot only",
            ));
        };
        let joints = chain.pose_rad().len();
        if p.joints_rad.len() != joints {
            return Err(ServiceError::precondition(
                "bank.poses_deg",
                format!(
                    "{} joint grid(s) for a robot with {joints} joint(s): one list of angles per joint",
                    p.joints_rad.len()
                ),
            ));
        }
        // Every grid point (pose × candidate) is designed: the server's model cap bounds
        // them.
        limits.check_models("bank.poses_deg", count.saturating_mul(p.grid_len()))?;
    }
    let robot = robot.clone();
    tokio::task::spawn_blocking(move || match &robot {
        Description::Modal(m) => Bank::from_plan(m, spec, plan.as_ref(), fs, 0.0),
        Description::StateSpace(r) => Bank::state_space(r, spec, fs, 0.0),
    })
    .await
    .map_err(|e| ServiceError::Internal(e.to_string()))?
    .map_err(|e| ServiceError::precondition("bank", format!("does not fit the robot: {e}")))
}
