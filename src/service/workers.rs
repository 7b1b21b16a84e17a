//! The bank workers: a fixed set of threads, one per core by default, each running a
//! single-threaded tokio runtime with timers but no I/O. Every run's session is a task on
//! the least-loaded worker, so bank steps never run on the network runtime, and under load
//! a worker goes from one session's frame to the next without parking (a thread per run
//! would park and wake once per frame).

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use tokio::sync::{mpsc, oneshot};

use super::session::{Inbound, Session, SessionEnd};

struct Worker {
    handle: tokio::runtime::Handle,
    sessions: Arc<AtomicUsize>,
    _stop: oneshot::Sender<()>,
}

/// The workers. Dropping this stops them once their sessions have ended.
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
                    // Runs the sessions until the pool is dropped.
                    let _ = runtime.block_on(stopped);
                })?;
            workers.push(Worker {
                handle,
                sessions: Arc::new(AtomicUsize::new(0)),
                _stop: stop,
            });
        }
        Ok(Self { workers })
    }

    /// Runs `session` on the least-loaded worker until `rx` closes or a frame is refused.
    pub fn spawn(
        &self,
        session: Session,
        rx: mpsc::Receiver<Inbound>,
    ) -> oneshot::Receiver<SessionEnd> {
        let (tx, end) = oneshot::channel();
        let w = self
            .workers
            .iter()
            .min_by_key(|w| w.sessions.load(Ordering::Relaxed))
            .unwrap_or(&self.workers[0]);
        let count = w.sessions.clone();
        count.fetch_add(1, Ordering::Relaxed);
        w.handle.spawn(async move {
            let result = session.run(rx).await;
            count.fetch_sub(1, Ordering::Relaxed);
            let _ = tx.send(result);
        });
        end
    }
}
