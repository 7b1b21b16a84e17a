//! The bank workers: a fixed set of threads, one per core by default, each running a
//! single-threaded tokio runtime with timers but no I/O, for the banks too heavy to step on
//! the gRPC shard that owns their stream (a step above `heavy_step_us`; `grpc::stream`
//! decides). The workers run whatever future they are given and know nothing of runs.
//!
//! Work is packed, not spread: a new task goes to the first worker with room for its
//! expected load (`FILL_NS_PER_S`: half a core), and only to the least-loaded one when none
//! has room. A task starts with a prior from its bank's size and then reports its measured
//! step cost through its [`Load`], so heavy banks get a worker each. Also here: the
//! [`BankBuilder`] that builds a moving bank's re-centred grid on tokio's blocking pool.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use flexstate_core::estimate::bank::{BankBuilder, BankError, PendingBank, RecentrePlan};
use tokio::sync::oneshot;

/// A bank step that costs more than this, ns, moves to the bank workers by default
/// (`heavy_step_us`). A light run's whole turn (decode, machine, reply) is about 10 µs on a
/// 2-core VM; a step of 50 µs would hold every other run on its shard for five of those.
pub const HEAVY_STEP_NS: f64 = 50_000.0;

/// Load a worker takes before the next one gets work, ns of work per s.
const FILL_NS_PER_S: u64 = 500_000_000;
/// A run's cost per sample besides its bank step (validation, stored records, reply),
/// ns: about 2 µs measured on a 2-core VM.
pub const SESSION_OVERHEAD_NS: f64 = 2_000.0;
/// Prior bank step cost per model until the run has measured its own, ns (the packed
/// kernel at 10 000 models, `benches/bank.rs`).
pub const PRIOR_NS_PER_MODEL: f64 = 35.0;

struct Worker {
    handle: tokio::runtime::Handle,
    load_ns_per_s: Arc<AtomicU64>,
    _stop: oneshot::Sender<()>,
}

/// A task's share of its worker's load; given back when dropped.
#[derive(Debug)]
pub struct Load {
    worker: Arc<AtomicU64>,
    mine: u64,
}

impl Load {
    /// Adds a share of `ns_per_s` to `worker`.
    fn claim(worker: &Arc<AtomicU64>, ns_per_s: u64) -> Self {
        worker.fetch_add(ns_per_s, Ordering::Relaxed);
        Self {
            worker: worker.clone(),
            mine: ns_per_s,
        }
    }

    /// Replaces this task's share with `ns_per_s`.
    pub fn set(&mut self, ns_per_s: u64) {
        if ns_per_s >= self.mine {
            self.worker
                .fetch_add(ns_per_s - self.mine, Ordering::Relaxed);
        } else {
            self.worker
                .fetch_sub(self.mine - ns_per_s, Ordering::Relaxed);
        }
        self.mine = ns_per_s;
    }
}

impl Drop for Load {
    fn drop(&mut self) {
        self.worker.fetch_sub(self.mine, Ordering::Relaxed);
    }
}

/// The workers. Dropping this stops them once their tasks have ended.
pub struct BankWorkers {
    workers: Vec<Worker>,
}

impl std::fmt::Debug for BankWorkers {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "BankWorkers({})", self.workers.len())
    }
}

impl BankWorkers {
    /// Starts `count` workers (at least one).
    pub fn start(count: usize) -> std::io::Result<Self> {
        let mut workers = Vec::with_capacity(count.max(1));
        for i in 0..count.max(1) {
            let runtime = tokio::runtime::Builder::new_current_thread()
                .enable_time()
                .build()?;
            let handle = runtime.handle().clone();
            let (stop, stopped) = oneshot::channel::<()>();
            std::thread::Builder::new()
                .name(format!("bank-worker-{i}"))
                .spawn(move || {
                    // Runs the tasks until the pool is dropped.
                    let _ = runtime.block_on(stopped);
                })?;
            workers.push(Worker {
                handle,
                load_ns_per_s: Arc::new(AtomicU64::new(0)),
                _stop: stop,
            });
        }
        Ok(Self { workers })
    }

    /// Runs the future `run` makes on the first worker with room for `prior_ns_per_s` of
    /// load (or else the least-loaded one); `run` gets the share it should keep up to date.
    pub fn spawn<F, Fut>(&self, prior_ns_per_s: u64, run: F)
    where
        F: FnOnce(Load) -> Fut,
        Fut: std::future::Future<Output = ()> + Send + 'static,
    {
        let loads: Vec<u64> = self
            .workers
            .iter()
            .map(|w| w.load_ns_per_s.load(Ordering::Relaxed))
            .collect();
        let w = &self.workers[choose(&loads, prior_ns_per_s)];
        w.handle
            .spawn(run(Load::claim(&w.load_ns_per_s, prior_ns_per_s)));
    }
}

/// Builds a moving bank's re-centred grid on tokio's blocking pool, so neither the shard
/// or bank worker stepping the run (and the other runs there) nor a resumed run's replay
/// waits for it unless it is late; outside a runtime it builds when due.
pub struct OnBlockingPool;

impl BankBuilder for OnBlockingPool {
    fn start(&mut self, plan: RecentrePlan) -> PendingBank {
        let Ok(runtime) = tokio::runtime::Handle::try_current() else {
            return PendingBank::new(move || plan.build());
        };
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        runtime.spawn_blocking(move || {
            let _ = tx.send(plan.build());
        });
        PendingBank::new(move || rx.recv().map_err(|_| BankError::BuildLost)?)
    }
}

/// The first worker with room for `prior` more load, or else the least loaded.
fn choose(loads: &[u64], prior: u64) -> usize {
    loads
        .iter()
        .position(|l| l.saturating_add(prior) <= FILL_NS_PER_S)
        .or_else(|| (0..loads.len()).min_by_key(|&i| loads[i]))
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn light_sessions_pack_and_heavy_ones_spread() {
        // 1 kHz sessions of 5 models: ~2.2 µs per sample, 2.2 ms of work per s.
        let light = (1000.0 * (SESSION_OVERHEAD_NS + 5.0 * PRIOR_NS_PER_MODEL)) as u64;
        let mut loads = [0u64; 2];
        for _ in 0..200 {
            let i = choose(&loads, light);
            loads[i] += light;
        }
        assert_eq!(loads, [200 * light, 0]);
        // 20 000 models: 0.7 ms per step, 0.7 s of work per s: one per worker, then the
        // least loaded.
        let heavy = (1000.0 * (SESSION_OVERHEAD_NS + 20_000.0 * PRIOR_NS_PER_MODEL)) as u64;
        let mut loads = [0u64; 2];
        let picks: Vec<usize> = (0..4)
            .map(|_| {
                let i = choose(&loads, heavy);
                loads[i] += heavy;
                i
            })
            .collect();
        assert_eq!(picks, [0, 1, 0, 1]);
    }

    #[test]
    fn a_load_share_is_given_back() {
        let worker = Arc::new(AtomicU64::new(10));
        let mut share = Load::claim(&worker, 500);
        assert_eq!(worker.load(Ordering::Relaxed), 510);
        share.set(200);
        assert_eq!(worker.load(Ordering::Relaxed), 210);
        drop(share);
        assert_eq!(worker.load(Ordering::Relaxed), 10);
    }
}
