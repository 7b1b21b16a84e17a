//! The server's replays (`POST /api/v1/runs/{id}/replays`): a bounded pool of them
//! (`max_replays` at once, each stepping on one blocking thread; up to [`MAX_QUEUED`]
//! more wait their turn), their progress with an ETA, and cancelling one. A replay's id
//! is its derived run's id, so a finished replay is found in the store after the server
//! restarted; the ones that failed or were cancelled are remembered here (the last
//! [`MAX_REMEMBERED`]), since they left nothing in the store.
//!
//! What it does not do: replay anything itself (`super::replay`).

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use tokio::sync::Semaphore;

use super::replay::{Prepared, Progress, ReplayContext, ReplayRequest, prepare, run};
use crate::error::ServiceError;
use crate::store::{RunRow, RunStatus};

/// Replays waiting for the pool at most; one more is refused (RESOURCE_EXHAUSTED).
pub const MAX_QUEUED: usize = 32;

/// Ended replays remembered for their status.
pub const MAX_REMEMBERED: usize = 256;

/// Where a replay stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ReplayStatus {
    /// Waiting for the pool.
    Queued,
    /// Stepping.
    Running,
    /// Its derived run is finished, with its moves and summary.
    Finished,
    /// It failed; its derived run was removed.
    Failed,
    /// Cancelled; its derived run was removed.
    Cancelled,
}

impl ReplayStatus {
    /// Its JSON spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Queued => "queued",
            Self::Running => "running",
            Self::Finished => "finished",
            Self::Failed => "failed",
            Self::Cancelled => "cancelled",
        }
    }

    /// Whether it has ended.
    pub fn ended(self) -> bool {
        matches!(self, Self::Finished | Self::Failed | Self::Cancelled)
    }
}

/// One replay.
#[derive(Debug)]
pub struct Job {
    /// Its id: the derived run's.
    pub id: String,
    /// The run replayed.
    pub source_run_id: String,
    /// How far it is.
    pub progress: Progress,
    state: Mutex<JobState>,
}

#[derive(Debug, Clone)]
struct JobState {
    status: ReplayStatus,
    started: Option<Instant>,
    elapsed_s: Option<f64>,
    error: Option<String>,
}

/// A replay and how far it is (the JSON of `/api/v1/runs/{id}/replays/{replay_id}`).
#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct ReplayView {
    /// The replay's id, which is also its derived run's (`/api/v1/runs/{id}`).
    pub id: String,
    /// The run replayed.
    pub source_run_id: String,
    /// `queued`, `running`, `finished`, `failed` or `cancelled`.
    pub status: ReplayStatus,
    /// Samples stepped.
    pub samples_done: u64,
    /// Samples the source has.
    pub samples_total: u64,
    /// Since it started stepping, s.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub elapsed_s: Option<f64>,
    /// The time left at the rate so far, s (running, once a page is done).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub eta_s: Option<f64>,
    /// Why it failed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

impl ReplayView {
    /// A replay this server does not run (another node's, or one from before a restart),
    /// from its derived run: finished, or still open on the node that runs it, or
    /// interrupted there (its node stopped mid-replay; the node removes it when it starts
    /// again).
    pub fn of_stored(r: &RunRow) -> Self {
        let (status, error) = match r.status {
            RunStatus::Finished => (ReplayStatus::Finished, None),
            RunStatus::Open => (ReplayStatus::Running, None),
            RunStatus::Interrupted => (
                ReplayStatus::Failed,
                Some("its node stopped before it finished".to_owned()),
            ),
        };
        Self {
            id: r.id.clone(),
            source_run_id: r.source_run_id.clone().unwrap_or_default(),
            status,
            samples_done: r.samples,
            samples_total: r.samples,
            elapsed_s: r
                .ended_at_ms
                .map(|e| (e - r.started_at_ms).max(0) as f64 / 1000.0),
            eta_s: None,
            error,
        }
    }
}

impl Job {
    fn set(&self, f: impl FnOnce(&mut JobState)) {
        if let Ok(mut s) = self.state.lock() {
            f(&mut s);
        }
    }

    /// Its status and progress now.
    pub fn view(&self) -> ReplayView {
        let s = self
            .state
            .lock()
            .map(|s| s.clone())
            .unwrap_or_else(|p| p.into_inner().clone());
        let (done, total) = (self.progress.done(), self.progress.total());
        let elapsed_s = s
            .elapsed_s
            .or_else(|| s.started.map(|t| t.elapsed().as_secs_f64()));
        let eta_s = match (s.status, elapsed_s) {
            (ReplayStatus::Running, Some(e)) if done > 0 => {
                Some(e / done as f64 * total.saturating_sub(done) as f64)
            }
            _ => None,
        };
        ReplayView {
            id: self.id.clone(),
            source_run_id: self.source_run_id.clone(),
            status: s.status,
            samples_done: done,
            samples_total: total,
            elapsed_s,
            eta_s,
            error: s.error,
        }
    }
}

/// The server's replays.
#[derive(Debug)]
pub struct ReplayJobs {
    ctx: ReplayContext,
    pool: Arc<Semaphore>,
    jobs: Mutex<VecDeque<Arc<Job>>>,
}

impl ReplayJobs {
    /// A pool of `ctx.limits.max_replays`.
    pub fn new(ctx: ReplayContext) -> Self {
        Self {
            pool: Arc::new(Semaphore::new(ctx.limits.max_replays)),
            ctx,
            jobs: Mutex::new(VecDeque::new()),
        }
    }

    fn jobs(&self) -> std::sync::MutexGuard<'_, VecDeque<Arc<Job>>> {
        self.jobs.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Checks and queues a replay of run `source_id`; the precise error of a request that
    /// cannot run comes back here, before anything is queued.
    pub async fn submit(
        self: &Arc<Self>,
        source_id: &str,
        req: ReplayRequest,
    ) -> Result<Arc<Job>, ServiceError> {
        let waiting = self
            .jobs()
            .iter()
            .filter(|j| j.view().status == ReplayStatus::Queued)
            .count();
        if waiting >= MAX_QUEUED {
            return Err(ServiceError::exhausted(
                "replays",
                format!(
                    "{waiting} replays are waiting, the most this server queues; retry when one has ended"
                ),
            ));
        }
        let prepared = prepare(&self.ctx, source_id, req).await?;
        let job = Arc::new(Job {
            id: prepared.derived.id.clone(),
            source_run_id: prepared.source.id.clone(),
            progress: Progress::default(),
            state: Mutex::new(JobState {
                status: ReplayStatus::Queued,
                started: None,
                elapsed_s: None,
                error: None,
            }),
        });
        {
            let mut jobs = self.jobs();
            jobs.push_back(job.clone());
            // Forget the oldest ended ones past the bound.
            while jobs.iter().filter(|j| j.view().status.ended()).count() > MAX_REMEMBERED {
                match jobs.iter().position(|j| j.view().status.ended()) {
                    Some(i) => {
                        jobs.remove(i);
                    }
                    None => break,
                }
            }
        }
        tokio::spawn(self.clone().execute(job.clone(), prepared));
        Ok(job)
    }

    async fn execute(self: Arc<Self>, job: Arc<Job>, prepared: Prepared) {
        let Ok(_permit) = self.pool.clone().acquire_owned().await else {
            return;
        };
        let started = Instant::now();
        job.set(|s| {
            s.status = ReplayStatus::Running;
            s.started = Some(started);
        });
        let result = run(&self.ctx, prepared, &job.progress).await;
        let elapsed = started.elapsed().as_secs_f64();
        job.set(|s| {
            s.elapsed_s = Some(elapsed);
            match result {
                Ok(_) => s.status = ReplayStatus::Finished,
                Err(ServiceError::Cancelled(_)) => s.status = ReplayStatus::Cancelled,
                Err(e) => {
                    s.status = ReplayStatus::Failed;
                    s.error = Some(e.client_message());
                }
            }
        });
    }

    /// The replay `id` of run `source_id`, if this server knows it.
    pub fn get(&self, source_id: &str, id: &str) -> Option<Arc<Job>> {
        self.jobs()
            .iter()
            .find(|j| j.id == id && j.source_run_id == source_id)
            .cloned()
    }

    /// The replays of run `source_id` this server knows, oldest first.
    pub fn of_source(&self, source_id: &str) -> Vec<Arc<Job>> {
        self.jobs()
            .iter()
            .filter(|j| j.source_run_id == source_id)
            .cloned()
            .collect()
    }

    /// Asks every replay to stop (the server is shutting down): each removes its derived
    /// run at its next page.
    pub fn cancel_all(&self) {
        for j in self.jobs().iter() {
            j.progress.cancel();
        }
    }

    /// Whether a replay is still queued or running.
    pub fn busy(&self) -> bool {
        self.jobs().iter().any(|j| !j.view().status.ended())
    }
}
