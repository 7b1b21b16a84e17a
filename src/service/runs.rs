//! The run lifecycle, whatever the transport: open a run (Start: load the revisions, check
//! the layout, build the bank off the runtime, its shadow banks with it (`shadows`), claim
//! and create the run), resume one
//! (replay its stored samples into a new machine, find the estimates the client missed),
//! settle it when its stream ends (wait for the store, decide how it ended, mark it
//! interrupted when it did not finish) and finish it (cycle analysis, summary, moves).
//! Each run's durable seq is a watch channel made here and fed by the store writer.
//!
//! What it does not do: read or send frames (`crate::grpc`), touch a sample (the
//! [`RunMachine`]), build a bank (`setup`) or analyse a finished run (`finalize`).

use std::sync::Arc;
use std::time::Duration;

use flexstate_core::estimate::bank::Bank;
use tokio::sync::watch;

use super::machine::RunMachine;
use super::setup::{
    MAX_LABEL_BYTES, MAX_SAMPLE_RATE_HZ, StartRun, build_bank, check_id, machine_settings,
};
use super::shadows::{self, ShadowRun};
use super::workers::OnBlockingPool;
use super::{ActiveRun, AppState};
use crate::auth::Caller;
use crate::config::bank::BankConfig;
use crate::error::ServiceError;
use crate::store::audit::AuditAction;
use crate::store::codec::EstimateRecord;
use crate::store::writer::Durable;
use crate::store::{NewRun, RunRow};
use flexstate_core::model::Description;

pub use crate::store::RunStatus;

/// Longest wait for the store when a run ends, beyond its failure timeout.
const COMMIT_WAIT: Duration = Duration::from_secs(5);

/// A client's request to continue a run (the `resume.*` fields).
#[derive(Debug, Clone)]
pub struct ResumeRun {
    /// The run.
    pub run_id: String,
    /// The last seq an Ack told the client (0: none).
    pub last_acked_seq: u64,
}

/// A run open for samples.
pub struct OpenRun {
    /// Its row as stored when it opened.
    pub run: RunRow,
    /// Its robot revision.
    pub robot: Description,
    /// Its machine, ready for the next sample (a resumed one has replayed the stored ones).
    pub machine: RunMachine,
    /// No other stream can attach while this is held.
    pub claim: ActiveRun,
    /// The run's durable seq, as the writer publishes it.
    pub durable: Arc<watch::Sender<Durable>>,
    /// Models in the bank.
    pub models: u32,
    /// The names of the state entries, in estimate order.
    pub state_names: Vec<String>,
    /// The stored estimates a resumed client may have missed (after its last Ack, up to the
    /// durable seq, every `reply_every`-th): they go out first.
    pub missed: Vec<EstimateRecord>,
    /// The runs of its shadow banks, in `Start.shadow_banks` order (none on a resume).
    pub shadows: Vec<ShadowRun>,
}

/// The names of a run's `n` state entries: a state-space robot's own, or modal
/// coordinates and rates (`eta_i`, `eta_dot_i`), or for a pose-scheduled bank the chain's
/// pose-independent coordinates and rates (`q_i`, `q_dot_i`; `model::chain_lpv`: the base,
/// each link's modes, each joint's deflection).
fn state_names(robot: &Description, n: usize, bank: &BankConfig) -> Vec<String> {
    if let Description::StateSpace(r) = robot {
        return r.spec().states.clone();
    }
    let half = n / 2;
    let (q, rate) = if bank.poses_deg.is_some() {
        ("q", "q_dot")
    } else {
        ("eta", "eta_dot")
    };
    (0..n)
        .map(|i| {
            if i < half {
                format!("{q}_{}", i + 1)
            } else {
                format!("{rate}_{}", i - half + 1)
            }
        })
        .collect()
}

/// The machine of a streamed run over its built bank (a moving bank re-centres on the
/// blocking pool).
fn new_machine(
    state: &AppState,
    run: &RunRow,
    robot: &Description,
    bank: &BankConfig,
    built: Bank,
) -> RunMachine {
    RunMachine::new(
        machine_settings(run, robot, bank, state.limits.chunk_samples),
        built,
        Box::new(OnBlockingPool),
        state.metrics.clone(),
    )
}

fn check_start(s: &StartRun) -> Result<(), ServiceError> {
    check_id("start.robot_id", &s.robot_id)?;
    check_id("start.bank_id", &s.bank_id)?;
    if !(s.sample_rate_hz.is_finite()
        && s.sample_rate_hz > 0.0
        && s.sample_rate_hz <= MAX_SAMPLE_RATE_HZ)
    {
        return Err(ServiceError::invalid(
            "start.sample_rate_hz",
            format!("{} Hz: allowed (0, {MAX_SAMPLE_RATE_HZ}]", s.sample_rate_hz),
        ));
    }
    if s.label.len() > MAX_LABEL_BYTES {
        return Err(ServiceError::invalid(
            "start.label",
            format!("at most {MAX_LABEL_BYTES} bytes"),
        ));
    }
    Ok(())
}

/// Refuses a layout that is not the robot's sensors in order.
fn check_layout(
    state: &AppState,
    s: &StartRun,
    robot: &Description,
    revision: u64,
) -> Result<(), ServiceError> {
    let configured = robot.sensor_ids();
    if s.sensor_layout
        .iter()
        .map(String::as_str)
        .eq(configured.iter().copied())
    {
        return Ok(());
    }
    state.metrics.reject("sensor_layout");
    // The client's layout is echoed only when it is no longer than the robot's.
    let given = if s.sensor_layout.len() <= configured.len() {
        format!("[{}]", s.sensor_layout.join(", "))
    } else {
        format!("{} sensors", s.sensor_layout.len())
    };
    Err(ServiceError::invalid(
        "start.sensor_layout",
        format!(
            "{} does not match robot '{}' revision {revision}: its sensors are [{}], in that order",
            crate::error::truncated(&given, crate::error::MAX_ECHO_BYTES),
            s.robot_id,
            configured.join(", ")
        ),
    ))
}

/// Opens a new run owned by `caller`'s identity (its per-token limit counts it, with its
/// shadows), recorded in the audit trail.
pub async fn start(
    state: &AppState,
    s: StartRun,
    caller: &Caller,
) -> Result<OpenRun, ServiceError> {
    let owner = caller.owner();
    check_start(&s)?;
    let (robot_rev, robot) = state.stored_robot(&s.robot_id, s.robot_revision).await?;
    let (bank_rev, bank) = state.bank(&s.bank_id, s.bank_revision).await?;
    check_layout(state, &s, &robot, robot_rev.revision)?;
    let run_id = uuid::Uuid::new_v4().simple().to_string();
    let claim = state.claim(&run_id, owner, s.shadow_banks.len())?;
    let built = build_bank(&state.limits, &robot, &bank, s.sample_rate_hz).await?;
    let prepared = shadows::prepare(state, &s, &robot, &built).await?;
    let n = built.new_estimate().state.len();
    let models = built.len() as u32;
    state
        .store
        .create_run(&NewRun {
            id: run_id.clone(),
            robot_id: s.robot_id.clone(),
            robot_revision: robot_rev.revision,
            bank_id: s.bank_id.clone(),
            bank_revision: bank_rev.revision,
            label: s.label,
            sample_rate_hz: s.sample_rate_hz,
            sensor_layout: s.sensor_layout,
            joint_count: robot.joints(),
            state_dim: n,
            reply_every: s.reply_every.max(1),
            source_run_id: None,
            bank_body: None,
            owner: owner.map(str::to_owned),
        })
        .await?;
    state
        .store
        .audit_run(&caller.audit_actor(), AuditAction::Start, &run_id)
        .await?;
    let run = state.store.get_run(&run_id).await?;
    let (lanes, shadow_runs) = shadows::create(state, &run, &robot, prepared).await?;
    let machine = new_machine(state, &run, &robot, &bank, built).with_shadows(lanes);
    tracing::info!(run = %run_id, robot = %s.robot_id, bank = %s.bank_id, owner = caller.actor(), models, shadows = shadow_runs.len(), "run started");
    Ok(OpenRun {
        state_names: state_names(&robot, n, &bank),
        run,
        robot,
        machine,
        claim,
        durable: Arc::new(watch::channel(Durable::default()).0),
        models,
        missed: Vec::new(),
        shadows: shadow_runs,
    })
}

/// Reopens an unfinished run where its acknowledged part ended, for its owner or an admin
/// (an admin's resume of another's run is in the audit trail).
pub async fn resume(
    state: &AppState,
    r: ResumeRun,
    caller: &Caller,
) -> Result<OpenRun, ServiceError> {
    check_id("resume.run_id", &r.run_id)?;
    let run = state.store.get_run(&r.run_id).await?;
    caller.check_owns(&run.id, run.owner.as_deref())?;
    if let Some(source) = &run.source_run_id {
        return Err(ServiceError::precondition(
            format!("run {}", run.id),
            format!(
                "is a replay of run {source}: a replay is computed by the server, not streamed"
            ),
        ));
    }
    if run.status == RunStatus::Finished {
        return Err(ServiceError::precondition(
            format!("run {}", run.id),
            "is finished; start a new run",
        ));
    }
    // An Ack never went past the durable seq: a client that says otherwise would resend
    // from past a gap.
    if r.last_acked_seq > run.durable_seq.unwrap_or(0) {
        return Err(ServiceError::precondition(
            "resume.last_acked_seq",
            format!(
                "is {}, but run {} is stored only up to {}; resend from the last Ack this run sent",
                r.last_acked_seq,
                run.id,
                run.durable_seq
                    .map_or_else(|| "no sample".to_owned(), |d| format!("seq {d}"))
            ),
        ));
    }
    let claim = state.claim(&run.id, caller.owner(), 0)?;
    // The lease first: once this node holds the run at a new epoch, no other node can
    // store anything more into it, so what is read below is all there is.
    let run = state.store.acquire_run(&run.id).await?;
    if run.owner.is_some() && run.owner.as_deref() != caller.owner() {
        state
            .store
            .audit_run(&caller.audit_actor(), AuditAction::Resume, &run.id)
            .await?;
    }
    let (_, robot) = state
        .stored_robot(&run.robot_id, Some(run.robot_revision))
        .await?;
    let (_, bank) = state.bank(&run.bank_id, Some(run.bank_revision)).await?;
    let built = build_bank(&state.limits, &robot, &bank, run.sample_rate_hz).await?;
    let models = built.len() as u32;
    // The bank's state is rebuilt by replaying the stored samples: deterministic, so the
    // resumed run continues exactly where the acknowledged part ended.
    let stored = state.store.samples(&run, 0, u64::MAX).await?;
    let mut machine = new_machine(state, &run, &robot, &bank, built);
    // The estimates of what the client resends as duplicates (after its last Ack, within
    // the resend window) come from the store.
    let mut missed = Vec::new();
    if let Some(d) = run.durable_seq {
        let (from, to) = machine.missed_seqs(r.last_acked_seq, d);
        let every = machine.settings().reply_every;
        missed = state.store.estimates(&run, from, to).await?;
        missed.retain(|e| e.head.seq.is_multiple_of(every));
    }
    let machine = tokio::task::spawn_blocking(move || machine.replay(&stored).map(|()| machine))
        .await
        .map_err(|e| ServiceError::Internal(e.to_string()))??;
    tracing::info!(run = %run.id, durable = ?run.durable_seq, client_acked = r.last_acked_seq, epoch = run.lease_epoch, "run resumed");
    Ok(OpenRun {
        state_names: state_names(&robot, run.state_dim, &bank),
        durable: Arc::new(
            watch::channel(Durable {
                seq: run.durable_seq,
                ..Durable::default()
            })
            .0,
        ),
        run,
        robot,
        machine,
        claim,
        models,
        missed,
        shadows: Vec::new(),
    })
}

/// The error of a stream the store takes nothing more of (`d.ended()`): another node took
/// its run (at lease `epoch`) over, the client having resumed it there; or the store gave
/// its chunks up (it failed past its timeout), the database's own words being in the
/// server's log, not here.
pub fn stream_ended(run_id: &str, epoch: u64, d: &Durable) -> ServiceError {
    if d.lease_lost {
        return crate::store::LeaseError::Lost {
            run_id: run_id.to_owned(),
            epoch,
        }
        .into();
    }
    ServiceError::Unavailable(format!(
        "the store cannot commit (see /readyz): run {run_id} is stored up to {}; resume it once the server is ready",
        d.seq
            .map_or_else(|| "no sample".to_owned(), |s| format!("seq {s}"))
    ))
}

/// How a run's stream ended, once the store has what it accepted.
#[derive(Debug)]
pub struct Settled {
    /// The final Ack to send (everything up to it is stored), if any.
    pub ack: Option<u64>,
    /// The error to end the stream with; `None` and `finished`: finish the run.
    pub error: Option<ServiceError>,
}

/// Waits (a bounded time) until the store has everything up to `last_seq`, then settles how
/// the run ended: the store's failure or delay outranks the stream's `error`; a run that
/// did not finish cleanly is marked interrupted. The status is settled before anything
/// more is sent, so a client that stopped reading holds back its last frames, never the
/// store.
pub async fn settle(
    state: &AppState,
    run: &RunRow,
    durable: &watch::Sender<Durable>,
    last_seq: Option<u64>,
    error: Option<ServiceError>,
    finished: bool,
) -> Settled {
    let mut drx = durable.subscribe();
    let committed = tokio::time::timeout(state.limits.store_failure_timeout + COMMIT_WAIT, async {
        drx.wait_for(|d| d.ended() || last_seq.is_none_or(|t| d.seq >= Some(t)))
            .await
            .map(|_| ())
    })
    .await;
    let run_id = run.id.as_str();
    let d = durable.borrow().clone();
    let error = if d.ended() {
        Some(stream_ended(run_id, run.lease_epoch, &d))
    } else if committed.is_err() {
        Some(ServiceError::Unavailable(format!(
            "the store did not commit in time; everything up to the last Ack is stored: resume run {run_id}"
        )))
    } else {
        error
    };
    if (error.is_some() || !finished) && !d.lease_lost {
        state.mark_interrupted(run_id, run.lease_epoch).await;
    }
    Settled {
        ack: d.seq.filter(|_| !d.ended() && committed.is_ok()),
        error,
    }
}
