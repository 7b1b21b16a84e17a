//! The running service's shared state and the pieces of a run: [`machine`] (one run's
//! samples, bank and records, synchronous), [`runs`] (its lifecycle), [`workers`] (the
//! threads heavy banks step on) and [`finalize`] (cycle analysis and summary when a run
//! ends). Nothing here knows the transport: the stream is `crate::grpc`, REST
//! `crate::rest`.

pub mod compare;
pub mod finalize;
pub mod health;
pub mod machine;
pub mod replay;
pub mod replay_jobs;
pub mod runs;
pub mod series;
pub mod setup;
pub mod shadows;
pub mod tuning;
pub mod workers;

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use flexstate_core::model::{Description, ModelSource};
use tokio::sync::watch;

use crate::config::bank::BankConfig;
use crate::config::{AnyRobot, Format, parse_any_robot};
use crate::error::ServiceError;
use crate::metrics::Metrics;
use crate::store::writer::{StoreHealth, WriterHandle};
use crate::store::{ConfigKind, ConfigRevision, RunRow, RunStatus, Store};

/// Limits of one server.
#[derive(Debug, Clone)]
pub struct Limits {
    /// Open runs at once.
    pub max_runs: usize,
    /// Candidates in one bank.
    pub max_models: usize,
    /// A stream with no frame for this long is ended (and the run interrupted).
    pub idle_timeout: Duration,
    /// Longest run.
    pub max_run_duration: Duration,
    /// Commit what a paused client sent after this long.
    pub flush_after: Duration,
    /// Samples per stored chunk (at most).
    pub chunk_samples: usize,
    /// Unsent estimates kept for a slow client before the oldest are dropped.
    pub coalesce_limit: usize,
    /// Estimates dropped in a row before the stream ends with RESOURCE_EXHAUSTED.
    pub drop_limit: u64,
    /// Largest REST body, bytes.
    pub max_body_bytes: usize,
    /// Commits may fail (and are retried) for this long before the runs waiting on them
    /// end UNAVAILABLE and new runs and writes are refused.
    pub store_failure_timeout: Duration,
    /// Simulations, placements, replay comparisons and tuning reports computed at once; one more is refused with 503.
    pub max_expensive_requests: usize,
    /// Replays computed at once (`replay_jobs`).
    pub max_replays: usize,
    /// A run's drive health warns when its belt stiffness is more than this share below
    /// the configured value (`health`).
    pub health_warning_share: f64,
    /// Most model-steps (simulated samples × observer models) one simulation may cost.
    pub max_simulation_work: f64,
    /// Most gramian evaluations one placement may cost.
    pub max_placement_work: f64,
    /// A bank whose step costs more than this, ns, steps on the bank workers instead of
    /// in its stream's task (`grpc::stream`).
    pub heavy_step_ns: f64,
    /// Open runs one identity (token or client certificate) may hold.
    pub max_runs_per_token: usize,
    /// REST requests per second one token, and one client address, may make on average.
    pub rate_limit_per_s: f64,
    /// REST requests above the average rate one token or address may make in a burst.
    pub rate_limit_burst: usize,
    /// Concurrent streams on one HTTP/2 connection.
    pub max_streams_per_connection: usize,
}

impl Limits {
    /// Refuses a bank of `count` candidates over the server's model cap (`field` names
    /// where the bank was given): the same for a run's Start and a simulation.
    pub fn check_models(&self, field: &str, count: usize) -> Result<(), ServiceError> {
        if count > self.max_models {
            return Err(ServiceError::exhausted(
                field,
                format!(
                    "{count} candidates; this server runs banks of at most {}",
                    self.max_models
                ),
            ));
        }
        Ok(())
    }
}

/// Longest wait to mark a run interrupted when its stream ends (else a task does it later).
const INTERRUPT_WAIT: Duration = Duration::from_secs(1);

/// What every request handler shares.
#[derive(Debug, Clone)]
pub struct AppState {
    /// The store.
    pub store: Store,
    /// The store writer.
    pub writer: WriterHandle,
    /// Metrics.
    pub metrics: Arc<Metrics>,
    /// Limits.
    pub limits: Arc<Limits>,
    /// Runs with a stream attached, the identity each runs under and its units.
    pub active: Arc<Mutex<ActiveRuns>>,
    /// Becomes true when the server starts shutting down.
    pub shutdown: watch::Receiver<bool>,
    /// Where the sessions run.
    pub workers: Arc<workers::BankWorkers>,
    /// Whether the store takes commits (the writer's).
    pub health: watch::Receiver<StoreHealth>,
    /// Permits for simulations and placements (`Limits::max_expensive_requests`).
    pub expensive: Arc<tokio::sync::Semaphore>,
    /// The one permit of the drive-health identification of finished runs (`health`): one
    /// run at a time, after its `Finished` went out.
    pub health_identifier: Arc<tokio::sync::Semaphore>,
    /// The replays of stored runs (`Limits::max_replays` at once).
    pub replays: Arc<replay_jobs::ReplayJobs>,
    /// Whether requests must carry a token, and the client-certificate identities.
    pub auth: crate::auth::Auth,
    /// REST request-rate buckets per token and per client address.
    pub rate: Arc<crate::auth::limits::RateLimits>,
    /// `/metrics` without a token.
    pub open_metrics: bool,
}

/// The runs with a stream attached: run id → what it holds.
pub type ActiveRuns = HashMap<String, Held>;

/// What one attached run holds of the run limits.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Held {
    /// The identity it runs under (`None`: no authentication).
    pub owner: Option<String>,
    /// Units of `max_runs` and `max_runs_per_token` it takes: one for the run and one per
    /// shadow bank, each of which costs a bank's work (issue 34).
    pub units: usize,
}

/// A run's claim on its id; released on drop.
#[derive(Debug)]
pub struct ActiveRun {
    id: String,
    set: Arc<Mutex<ActiveRuns>>,
    metrics: Arc<Metrics>,
}

impl Drop for ActiveRun {
    fn drop(&mut self) {
        if let Ok(mut s) = self.set.lock() {
            s.remove(&self.id);
        }
        self.metrics.active_runs.dec();
    }
}

impl AppState {
    /// Claims run `id` for a stream running under `owner` (a token or certificate
    /// identity's name) with `shadows` shadow banks: RESOURCE_EXHAUSTED when its units (one
    /// plus one per shadow) do not fit the server's run limit or the owner's,
    /// FAILED_PRECONDITION if another stream has it.
    pub fn claim(
        &self,
        id: &str,
        owner: Option<&str>,
        shadows: usize,
    ) -> Result<ActiveRun, ServiceError> {
        let mut s = self
            .active
            .lock()
            .map_err(|_| ServiceError::Internal("run registry poisoned".into()))?;
        if s.contains_key(id) {
            return Err(ServiceError::precondition(
                format!("run {id}"),
                "another stream is attached to it; resume after that stream ends (its idle timeout)",
            ));
        }
        let units = 1 + shadows;
        let open: usize = s.values().map(|h| h.units).sum();
        if open + units > self.limits.max_runs {
            return Err(ServiceError::exhausted(
                "runs",
                format!(
                    "{open} run units are open and this one takes {units} (one, and one per shadow bank); this server takes at most {}",
                    self.limits.max_runs
                ),
            ));
        }
        if let Some(owner) = owner {
            let held: usize = s
                .values()
                .filter(|h| h.owner.as_deref() == Some(owner))
                .map(|h| h.units)
                .sum();
            if held + units > self.limits.max_runs_per_token {
                self.metrics.reject("runs_per_token");
                return Err(ServiceError::exhausted(
                    "runs_per_token",
                    format!(
                        "'{owner}' holds {held} run units and this one takes {units} (one, and one per shadow bank); one token may hold at most {} (max_runs_per_token): finish one first",
                        self.limits.max_runs_per_token
                    ),
                ));
            }
        }
        s.insert(
            id.to_owned(),
            Held {
                owner: owner.map(str::to_owned),
                units,
            },
        );
        self.metrics.active_runs.inc();
        Ok(ActiveRun {
            id: id.to_owned(),
            set: self.active.clone(),
            metrics: self.metrics.clone(),
        })
    }

    /// Refuses a write while the store cannot commit (503 / UNAVAILABLE).
    pub fn check_writable(&self) -> Result<(), ServiceError> {
        if self.health.borrow().is_failed() {
            return Err(ServiceError::Unavailable(
                "the store cannot commit (see /readyz); retry when the server is ready".into(),
            ));
        }
        Ok(())
    }

    /// Marks run `id` interrupted (resumable). If the store cannot take that now (it has
    /// failed, or does not answer within a second), a task does it once the store
    /// commits again, unless a stream has claimed the run by then: a stream's end never
    /// waits on a database that hangs.
    pub async fn mark_interrupted(&self, id: &str, epoch: u64) {
        if !self.health.borrow().is_failed()
            && let Ok(Ok(_)) =
                tokio::time::timeout(INTERRUPT_WAIT, self.store.interrupt_run(id, epoch)).await
        {
            return;
        }
        let state = self.clone();
        let id = id.to_owned();
        tokio::spawn(async move {
            let mut health = state.health.clone();
            loop {
                if health.wait_for(|h| *h == StoreHealth::Ok).await.is_err() {
                    return;
                }
                // A stream that resumed the run since sets its status itself when it ends.
                match state.store.get_run(&id).await {
                    Ok(r) if r.status == RunStatus::Open => {}
                    Ok(_) => return,
                    Err(_) => {}
                }
                // Claimed: no stream has the run, and none can take it meanwhile.
                if let Ok(_claim) = state.claim(&id, None, 0) {
                    match state.store.interrupt_run(&id, epoch).await {
                        // Done, or not this stream's to do any more (taken over, finished).
                        Ok(_) => return,
                        Err(e) => {
                            tracing::warn!(run = %id, error = %e, "cannot mark the run interrupted yet");
                        }
                    }
                }
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        });
    }

    /// One of the `max_expensive_requests` permits, for a request that computes a lot from
    /// the store (a comparison, a tuning report) and holds it while it does; 503 when none
    /// is free.
    pub fn expensive_permit(&self) -> Result<tokio::sync::OwnedSemaphorePermit, ServiceError> {
        self.expensive.clone().try_acquire_owned().map_err(|_| {
            ServiceError::Unavailable(format!(
                "{} simulations, placements, comparisons or tuning reports are running, the most this server computes at once; retry later",
                self.limits.max_expensive_requests
            ))
        })
    }

    /// Runs `work` on the blocking pool under one of the `max_expensive_requests` permits
    /// (503 when none is free), with a flag that is set when the returned future is
    /// dropped — axum drops a handler whose client went away — for the core to stop at its
    /// next check. The permit is held until the work itself has ended.
    pub async fn expensive<T: Send + 'static>(
        &self,
        work: impl FnOnce(&AtomicBool) -> T + Send + 'static,
    ) -> Result<T, ServiceError> {
        let permit = self.expensive_permit()?;
        struct CancelOnDrop(Arc<AtomicBool>);
        impl Drop for CancelOnDrop {
            fn drop(&mut self) {
                self.0.store(true, Ordering::Relaxed);
            }
        }
        let cancel = Arc::new(AtomicBool::new(false));
        let _guard = CancelOnDrop(cancel.clone());
        tokio::task::spawn_blocking(move || {
            let _permit = permit;
            work(&cancel)
        })
        .await
        .map_err(|e| ServiceError::Internal(e.to_string()))
    }

    /// Refuses a request whose estimated `cost` (in `unit`) is over `budget`, with `hint`
    /// on how to make it smaller.
    pub fn check_budget(
        subject: &str,
        cost: f64,
        budget: f64,
        unit: &str,
        hint: &str,
    ) -> Result<(), ServiceError> {
        if cost > budget {
            return Err(ServiceError::exhausted(
                subject,
                format!("{cost:.3e} {unit}; a request may cost at most {budget:.3e}: {hint}"),
            ));
        }
        Ok(())
    }

    /// Loads and validates a stored robot revision of any kind ([`load_stored_robot`]).
    pub async fn stored_robot(
        &self,
        id: &str,
        revision: Option<u64>,
    ) -> Result<(ConfigRevision, Description), ServiceError> {
        load_stored_robot(&self.store, id, revision).await
    }

    /// Loads and validates a stored robot revision ([`load_robot`]).
    pub async fn robot(
        &self,
        id: &str,
        revision: Option<u64>,
    ) -> Result<(ConfigRevision, ModelSource), ServiceError> {
        load_robot(&self.store, id, revision).await
    }

    /// Loads a stored bank revision ([`load_bank`]).
    pub async fn bank(
        &self,
        id: &str,
        revision: Option<u64>,
    ) -> Result<(ConfigRevision, BankConfig), ServiceError> {
        load_bank(&self.store, id, revision).await
    }
}

/// Loads and validates a stored robot revision of any kind (`None`: the latest): a
/// state-space robot's runs stream with a bank over its sets (`Bank::state_space`); what
/// needs modal models loads through [`load_robot`].
pub async fn load_stored_robot(
    store: &Store,
    id: &str,
    revision: Option<u64>,
) -> Result<(ConfigRevision, Description), ServiceError> {
    let rev = store.get_config(ConfigKind::Robot, id, revision).await?;
    let robot = match parse_any_robot(&rev.body, Format::Json)
        .map_err(|e| ServiceError::Internal(format!("stored robot {id}: {e}")))?
    {
        AnyRobot::StateSpace(r) => Description::StateSpace(r),
        AnyRobot::Link(r) => Description::Modal(ModelSource::Link(r)),
        AnyRobot::Modal(r) => Description::Modal(ModelSource::Imported(r)),
        AnyRobot::Chain(r) => Description::Modal(ModelSource::Chain(r)),
    };
    Ok((rev, robot))
}

/// Loads and validates a stored robot revision (`None`: the latest) that has modal models:
/// a link, an imported modal robot or a chain; a state-space robot is FAILED_PRECONDITION
/// naming it (only its streamed runs take it).
pub async fn load_robot(
    store: &Store,
    id: &str,
    revision: Option<u64>,
) -> Result<(ConfigRevision, ModelSource), ServiceError> {
    match load_stored_robot(store, id, revision).await? {
        (rev, Description::Modal(m)) => Ok((rev, m)),
        (_, Description::StateSpace(_)) => Err(ServiceError::precondition(
            format!("robot '{id}'"),
            "is a state_space robot: this takes a robot with modal models (gantry, rotary, modal or chain); a state-space robot streams runs, and `flexstate model`, `design`, `placement` and `simulate` take it",
        )),
    }
}

/// Loads a stored bank revision (`None`: the latest).
pub async fn load_bank(
    store: &Store,
    id: &str,
    revision: Option<u64>,
) -> Result<(ConfigRevision, BankConfig), ServiceError> {
    let rev = store.get_config(ConfigKind::Bank, id, revision).await?;
    let bank: BankConfig = serde_json::from_str(&rev.body)
        .map_err(|e| ServiceError::Internal(format!("stored bank {id}: {e}")))?;
    Ok((rev, bank))
}

/// The bank a stored run ran with: the replay's inline bank kept with it, or the stored
/// revision it names.
pub async fn run_bank(store: &Store, run: &RunRow) -> Result<BankConfig, ServiceError> {
    match &run.bank_body {
        Some(body) => serde_json::from_str(body)
            .map_err(|e| ServiceError::Internal(format!("run {}'s inline bank: {e}", run.id))),
        None => Ok(load_bank(store, &run.bank_id, Some(run.bank_revision))
            .await?
            .1),
    }
}
