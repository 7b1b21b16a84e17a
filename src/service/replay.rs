//! Replay: a stored run's samples and events run through another configuration (a bank,
//! stored or inline, and optionally another robot revision), off the live path. The result
//! is a derived run, an ordinary run whose `source_run_id` names its source, with its own
//! estimates, commands, flags, moves and summary.
//!
//! It goes through the same [`RunMachine`] as a streamed run, with the settings the run
//! had (`setup::machine_settings`), page by page in seq order; a seq jump starts a new frame,
//! as it started a new chunk when the run was streamed. The bank is deterministic and a
//! moving grid re-centres at fixed samples whoever builds it ([`BuildWhenDue`] here), so
//! a replay under the configuration the run ran with reproduces every stored estimate bit
//! for bit, a resumed run included (its resume replayed the same samples).
//!
//! Chunks are committed straight through the writer's commit (`writer::commit`), not its
//! queue, so a replay's volume never waits in front of a live stream's chunks; on SQLite
//! the two still take turns at the database's one write lock, one transaction at a time.
//!
//! What it does not do: schedule replays, report their progress or cancel them
//! (`super::replay_jobs`); apply the replayed command to anything (the plant ran under the
//! source's command: what the replayed command would have done is a prediction,
//! `super::compare`).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use flexstate_core::estimate::bank::{Bank, BuildWhenDue};
use tokio::sync::watch;

use super::finalize::finish;
use super::machine::{Event, EventKind, MAX_BATCH_SAMPLES, Output, RunMachine};
use super::setup::{build_bank, machine_settings};
use super::{Limits, load_bank, load_stored_robot};
use crate::config::bank::BankConfig;
use crate::error::ServiceError;
use crate::metrics::Metrics;
use crate::store::RunStatus;
use crate::store::codec::SampleRecord;
use crate::store::writer::{ChunkWrite, Durable, commit};
use crate::store::{EventRow, NewRun, RunRow, Store};
use flexstate_core::model::Description;

/// Seqs read and stepped at a time (one machine frame at most).
const PAGE_SEQS: u64 = MAX_BATCH_SAMPLES as u64;

/// The `bank_id` of a derived run whose bank was given inline (its revision is 0 and its
/// JSON is kept with the run).
pub const INLINE_BANK_ID: &str = "inline";

/// Which bank a replay runs.
#[derive(Debug, Clone)]
pub enum BankChoice {
    /// A stored bank configuration (`None`: its latest revision).
    Stored {
        /// Its id.
        id: String,
        /// Its revision.
        revision: Option<u64>,
    },
    /// A bank given with the request, not stored as a configuration.
    Inline(Box<BankConfig>),
}

/// What to replay a run under.
#[derive(Debug, Clone)]
pub struct ReplayRequest {
    /// The bank.
    pub bank: BankChoice,
    /// The robot revision (`None`: the one the run ran with); its sensors must be the
    /// run's layout.
    pub robot_revision: Option<u64>,
    /// The derived run's label (`None`: "replay of RUN").
    pub label: Option<String>,
}

/// What a replay needs of its server (or of the command line): the store and the limits
/// the bank is built within.
#[derive(Debug, Clone)]
pub struct ReplayContext {
    /// The store, holding the source and receiving the derived run.
    pub store: Store,
    /// The model cap and chunk size.
    pub limits: Arc<Limits>,
    /// The replays' own metrics (a replay's samples are not the live service's).
    pub metrics: Arc<Metrics>,
}

/// How far a replay is, shared with whoever reports it.
#[derive(Debug, Default)]
pub struct Progress {
    done: AtomicU64,
    total: AtomicU64,
    cancel: AtomicBool,
}

impl Progress {
    /// Samples stepped so far.
    pub fn done(&self) -> u64 {
        self.done.load(Ordering::Relaxed)
    }

    /// Samples the source has.
    pub fn total(&self) -> u64 {
        self.total.load(Ordering::Relaxed)
    }

    /// Asks the replay to stop at its next page.
    pub fn cancel(&self) {
        self.cancel.store(true, Ordering::Relaxed);
    }

    /// Whether it was asked to stop.
    pub fn is_cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }
}

/// A replay ready to run: its source, configuration, built bank and the derived run, which
/// is stored already (open, leased by this node) so that it has an id to report.
#[derive(Debug)]
pub struct Prepared {
    /// The run replayed.
    pub source: RunRow,
    /// The derived run as created.
    pub derived: RunRow,
    robot: Description,
    bank: BankConfig,
    built: Bank,
}

/// Checks a replay of run `source_id` under `req`, builds its bank and creates the derived
/// run. Refused: a run that does not exist (NOT_FOUND), one still open, a replay itself, a
/// robot revision whose sensors are not the run's layout, a bank that does not fit the
/// robot or is over the model cap.
pub async fn prepare(
    ctx: &ReplayContext,
    source_id: &str,
    req: ReplayRequest,
) -> Result<Prepared, ServiceError> {
    let source = ctx.store.get_run(source_id).await?;
    let subject = || format!("run {}", source.id);
    if source.status == RunStatus::Open {
        return Err(ServiceError::precondition(
            subject(),
            "is open (a stream is writing it): replay it once it has finished or was interrupted",
        ));
    }
    if let Some(of) = &source.source_run_id {
        return Err(ServiceError::precondition(
            subject(),
            format!("is a replay of run {of}: replay run {of} itself"),
        ));
    }
    let robot_revision = req.robot_revision.unwrap_or(source.robot_revision);
    let (_, robot) = load_stored_robot(&ctx.store, &source.robot_id, Some(robot_revision)).await?;
    check_layout(&source, &robot, robot_revision)?;
    let (bank_id, bank_revision, bank, bank_body) = match req.bank {
        BankChoice::Stored { id, revision } => {
            let (rev, bank) = load_bank(&ctx.store, &id, revision).await?;
            (id, rev.revision, bank, None)
        }
        BankChoice::Inline(bank) => {
            let body = serde_json::to_string(&bank)
                .map_err(|e| ServiceError::Internal(format!("inline bank: {e}")))?;
            (INLINE_BANK_ID.to_owned(), 0, *bank, Some(body))
        }
    };
    let built = build_bank(&ctx.limits, &robot, &bank, source.sample_rate_hz).await?;
    let derived = NewRun {
        id: uuid::Uuid::new_v4().simple().to_string(),
        robot_id: source.robot_id.clone(),
        robot_revision,
        bank_id,
        bank_revision,
        label: req
            .label
            .unwrap_or_else(|| format!("replay of {}", source.id)),
        sample_rate_hz: source.sample_rate_hz,
        sensor_layout: source.sensor_layout.clone(),
        joint_count: source.joint_count,
        state_dim: built.new_estimate().state.len(),
        reply_every: source.reply_every,
        source_run_id: Some(source.id.clone()),
        bank_body,
        // Computed by the server, never streamed: no one resumes it.
        owner: None,
    };
    ctx.store.create_run(&derived).await?;
    let derived = ctx.store.get_run(&derived.id).await?;
    Ok(Prepared {
        source,
        derived,
        robot,
        bank,
        built,
    })
}

/// Refuses a robot revision whose sensors are not the run's layout, in order.
fn check_layout(source: &RunRow, robot: &Description, revision: u64) -> Result<(), ServiceError> {
    let ids = robot.sensor_ids();
    if ids
        .iter()
        .copied()
        .eq(source.sensor_layout.iter().map(String::as_str))
    {
        return Ok(());
    }
    Err(ServiceError::precondition(
        "robot_revision",
        format!(
            "robot '{}' revision {revision} has sensors [{}]; run {} was recorded with [{}], in that order",
            source.robot_id,
            ids.join(", "),
            source.id,
            source.sensor_layout.join(", ")
        ),
    ))
}

/// Runs a prepared replay to its end: the derived run finished, with its moves and summary.
/// A replay that fails or is cancelled (`progress.cancel`) removes the derived run whole,
/// so none is left half stored.
pub async fn run(
    ctx: &ReplayContext,
    prepared: Prepared,
    progress: &Progress,
) -> Result<RunRow, ServiceError> {
    let derived = prepared.derived.clone();
    let result = drive(ctx, prepared, progress).await;
    if result.is_err()
        && let Err(e) = ctx
            .store
            .discard_replay(&derived.id, derived.lease_epoch)
            .await
    {
        tracing::warn!(run = %derived.id, error = %e, "could not remove a failed replay");
    }
    result
}

async fn drive(
    ctx: &ReplayContext,
    p: Prepared,
    progress: &Progress,
) -> Result<RunRow, ServiceError> {
    let Prepared {
        source,
        derived,
        robot,
        bank,
        built,
    } = p;
    progress.total.store(source.samples, Ordering::Relaxed);
    let settings = machine_settings(&derived, &robot, &bank, ctx.limits.chunk_samples);
    let mut machine = RunMachine::new(settings, built, Box::new(BuildWhenDue), ctx.metrics.clone());
    let events = ctx.store.events(&source.id).await?;
    let mut events = events.iter().filter_map(machine_event).peekable();
    let sink = Sink::new(&derived);
    let end = source.durable_seq.unwrap_or(0);
    let mut next = source.durable_seq.map(|_| 0);
    while let Some(from) = next {
        if progress.is_cancelled() {
            return Err(cancelled(&source));
        }
        let (samples, following) = ctx.store.sample_page(&source, from, end, PAGE_SEQS).await?;
        next = following;
        // The events up to this page's last sample go with it (with the rest at the end).
        let last = samples.last().map_or(from, |s| s.seq);
        let mut due = Vec::new();
        while let Some(e) = events.next_if(|e| e.seq <= last) {
            due.push(e);
        }
        let n = samples.len() as u64;
        let (m, out) = tokio::task::spawn_blocking(move || {
            let out = step_page(&mut machine, &samples, due);
            out.map(|out| (machine, out))
        })
        .await
        .map_err(|e| ServiceError::Internal(e.to_string()))??;
        machine = m;
        sink.commit(&ctx.store, out).await?;
        progress.done.fetch_add(n, Ordering::Relaxed);
    }
    if progress.is_cancelled() {
        return Err(cancelled(&source));
    }
    let mut out = machine.new_output();
    for e in events {
        machine.event(e)?;
    }
    machine.flush(&mut out);
    sink.commit(&ctx.store, out).await?;
    let (run, _) = finish(&ctx.store, &derived, &robot).await?;
    tracing::info!(run = %run.id, source = %source.id, samples = run.samples, "replay finished");
    Ok(ctx.store.get_run(&run.id).await?)
}

fn cancelled(source: &RunRow) -> ServiceError {
    ServiceError::Cancelled(format!(
        "the replay of run {} was cancelled; nothing of it is kept",
        source.id
    ))
}

/// Steps one page of stored samples through the machine, its due events first; a seq
/// jump starts a new frame, as the machine requires of a frame.
fn step_page(
    machine: &mut RunMachine,
    samples: &[SampleRecord],
    due: Vec<Event>,
) -> Result<Output, ServiceError> {
    let mut out = machine.new_output();
    for e in due {
        machine.event(e)?;
    }
    for frame in samples.chunk_by(|a, b| b.seq == a.seq + 1) {
        machine.samples(frame[0].seq, frame, &mut out)?;
        // Nobody reads the replies of a replay: the estimates are in the chunks.
        out.replies.clear();
    }
    Ok(out)
}

/// A stored event as the machine takes it (an event kind this build does not know is
/// skipped: it cannot have been stored by this build).
fn machine_event(e: &EventRow) -> Option<Event> {
    let kind = match e.kind.as_str() {
        "pick" => EventKind::Pick { mass_kg: e.mass_kg },
        "drop" => EventKind::Drop,
        "marker" => EventKind::Marker {
            text: e.text.clone().unwrap_or_default(),
        },
        _ => return None,
    };
    Some(Event { seq: e.seq, kind })
}

// A stored sample offered to the machine as the client sent it.
crate::wire_sample_by_fields!(SampleRecord);

/// Where a replay's chunks go: straight into one commit per page, under the derived run's
/// lease.
struct Sink {
    run_id: Arc<str>,
    epoch: u64,
    durable: Arc<watch::Sender<Durable>>,
}

impl Sink {
    fn new(run: &RunRow) -> Self {
        Self {
            run_id: run.id.as_str().into(),
            epoch: run.lease_epoch,
            durable: Arc::new(watch::channel(Durable::default()).0),
        }
    }

    async fn commit(&self, store: &Store, out: Output) -> Result<(), ServiceError> {
        if out.chunks.is_empty() {
            return Ok(());
        }
        let batch: Vec<ChunkWrite> = out
            .chunks
            .into_iter()
            .map(|chunk| ChunkWrite {
                run_id: self.run_id.clone(),
                epoch: self.epoch,
                chunk,
                durable: self.durable.clone(),
            })
            .collect();
        let lost = commit(store, &batch).await?;
        if !lost.is_empty() {
            return Err(crate::store::LeaseError::Lost {
                run_id: self.run_id.to_string(),
                epoch: self.epoch,
            }
            .into());
        }
        Ok(())
    }
}
