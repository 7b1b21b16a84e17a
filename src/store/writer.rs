//! The one writer task: every run stream hands it chunks (samples, estimates, events and
//! counters) through one bounded channel; it commits whatever has queued up in one
//! transaction (group commit), then publishes each run's new durable seq on that run's
//! watch channel. A stream sends `Ack` only for a published seq. While a commit runs, the
//! next chunks queue, so the batch grows with the load and latency stays one commit.

use std::sync::Arc;
use std::time::Instant;

use tokio::sync::{mpsc, watch};

use super::{EventRow, Store, StoreError, seq_i64};
use crate::metrics::Metrics;

/// Most chunks in one transaction.
const MAX_BATCH: usize = 1024;

/// How far a run is durable.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Durable {
    /// Highest committed seq.
    pub seq: Option<u64>,
    /// A commit of this run failed (the message); nothing after `seq` is stored.
    pub failed: Option<String>,
}

/// One run's chunk.
#[derive(Debug)]
pub struct ChunkWrite {
    /// Run id.
    pub run_id: Arc<str>,
    /// seq of the first sample and number of samples (0: events or counters only).
    pub first_seq: u64,
    /// See `first_seq`.
    pub count: u32,
    /// Earliest and latest sample time in the chunk (t_ns; 0 when `count` is 0).
    pub t_range_ns: (i64, i64),
    /// Highest seq the run has received once this chunk is stored.
    pub last_seq: Option<u64>,
    /// Encoded samples (`codec`).
    pub samples: Vec<u8>,
    /// Encoded estimates (`codec`).
    pub estimates: Vec<u8>,
    /// Events received with these samples.
    pub events: Vec<EventRow>,
    /// Duplicates and time gaps counted since the previous chunk.
    pub duplicates: u64,
    /// See `duplicates`.
    pub time_gaps: u64,
    /// Where the run's durable seq is published.
    pub durable: Arc<watch::Sender<Durable>>,
}

/// The writer's inbox.
#[derive(Debug, Clone)]
pub struct WriterHandle {
    tx: mpsc::Sender<ChunkWrite>,
}

impl WriterHandle {
    /// Queues a chunk, waiting while the writer is `capacity` chunks behind.
    pub async fn write(&self, chunk: ChunkWrite) -> Result<(), StoreError> {
        self.tx
            .send(chunk)
            .await
            .map_err(|_| StoreError::WriterGone)
    }
}

/// Starts the writer on the current runtime. It stops when every handle is dropped, after
/// committing what was queued.
pub fn spawn(
    store: Store,
    capacity: usize,
    metrics: Arc<Metrics>,
) -> (WriterHandle, tokio::task::JoinHandle<()>) {
    let (tx, mut rx) = mpsc::channel::<ChunkWrite>(capacity);
    let task = tokio::spawn(async move {
        let mut batch = Vec::with_capacity(MAX_BATCH);
        while rx.recv_many(&mut batch, MAX_BATCH).await > 0 {
            let start = Instant::now();
            let result = commit(&store, &batch).await;
            metrics
                .commit_seconds
                .observe(start.elapsed().as_secs_f64());
            metrics.commit_chunks.observe(batch.len() as f64);
            for c in batch.drain(..) {
                match &result {
                    Ok(()) => {
                        if let Some(seq) = c.last_seq {
                            c.durable.send_modify(|d| {
                                d.seq = Some(d.seq.map_or(seq, |s| s.max(seq)));
                            });
                        }
                    }
                    Err(e) => {
                        tracing::error!(run = %c.run_id, error = %e, "commit failed");
                        let msg = e.to_string();
                        c.durable.send_modify(|d| d.failed = Some(msg));
                    }
                }
            }
        }
    });
    (WriterHandle { tx }, task)
}

async fn commit(store: &Store, batch: &[ChunkWrite]) -> Result<(), StoreError> {
    let mut tx = store.pool().begin().await?;
    for c in batch {
        if c.count > 0 {
            // OR IGNORE: a chunk replayed after a resume is the same data.
            sqlx::query(
                "INSERT OR IGNORE INTO sample_chunks (run_id, first_seq, count, data, t_min_ns, t_max_ns) \
                 VALUES (?, ?, ?, ?, ?, ?)",
            )
            .bind(&*c.run_id)
            .bind(seq_i64(c.first_seq))
            .bind(i64::from(c.count))
            .bind(&c.samples)
            .bind(c.t_range_ns.0)
            .bind(c.t_range_ns.1)
            .execute(&mut *tx)
            .await?;
            sqlx::query(
                "INSERT OR IGNORE INTO estimate_chunks (run_id, first_seq, count, data) VALUES (?, ?, ?, ?)",
            )
            .bind(&*c.run_id)
            .bind(seq_i64(c.first_seq))
            .bind(i64::from(c.count))
            .bind(&c.estimates)
            .execute(&mut *tx)
            .await?;
        }
        for e in &c.events {
            sqlx::query(
                "INSERT OR IGNORE INTO events (run_id, seq, kind, mass_kg, text) VALUES (?, ?, ?, ?, ?)",
            )
            .bind(&*c.run_id)
            .bind(seq_i64(e.seq))
            .bind(&e.kind)
            .bind(e.mass_kg)
            .bind(&e.text)
            .execute(&mut *tx)
            .await?;
        }
        sqlx::query(
            "UPDATE runs SET samples = samples + ?, duplicates = duplicates + ?, time_gaps = time_gaps + ?, \
             durable_seq = CASE WHEN ? IS NULL THEN durable_seq ELSE max(coalesce(durable_seq, 0), ?) END WHERE id = ?",
        )
        .bind(i64::from(c.count))
        .bind(seq_i64(c.duplicates))
        .bind(seq_i64(c.time_gaps))
        .bind(c.last_seq.map(seq_i64))
        .bind(c.last_seq.map(seq_i64))
        .bind(&*c.run_id)
        .execute(&mut *tx)
        .await?;
    }
    tx.commit().await?;
    Ok(())
}
