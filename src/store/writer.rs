//! The one writer task: every run stream hands it chunks (samples, estimates, events and
//! counters) through one bounded channel; it commits whatever has queued up in one
//! transaction (group commit), then publishes each run's new durable seq on that run's
//! watch channel. A stream sends `Ack` only for a published seq. While a commit runs, the
//! next chunks queue, so the batch grows with the load and latency stays one commit.
//!
//! A failing commit (a full or read-only disk) is retried with the same chunks, so a short
//! failure loses nothing. Once the store has failed for longer than the failure timeout, the
//! writer gives the batch up: the runs in it are told (`Durable::failed`; their streams end
//! UNAVAILABLE and may resume), their later chunks are dropped unwritten (a run's stored
//! samples never have a hole below its durable seq), and [`StoreHealth`] says so, for
//! `/readyz` and for refusing new runs and writes. It probes the database every second
//! until a commit succeeds again, and then reports healthy by itself.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use sqlx::QueryBuilder;
use tokio::sync::{mpsc, watch};

use super::{EventRow, Store, StoreError, seq_i64};
use crate::metrics::Metrics;

/// Most chunks in one transaction.
const MAX_BATCH: usize = 1024;
/// Wait before committing a failed batch again.
const RETRY_AFTER: Duration = Duration::from_millis(200);
/// How often a failed store is probed when nothing else is written.
const PROBE_EVERY: Duration = Duration::from_secs(1);

/// How far a run is durable.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Durable {
    /// Highest committed seq.
    pub seq: Option<u64>,
    /// The store failed for longer than its timeout while this run's chunks waited; nothing
    /// after `seq` is stored, and nothing more will be (the run must be resumed). The cause
    /// is in the server's log.
    pub failed: bool,
}

/// Whether the store takes commits (the database's error is logged when it starts failing).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum StoreHealth {
    /// The last commit succeeded.
    #[default]
    Ok,
    /// Commits fail, since the first failed one, and are retried; nothing is lost yet.
    Failing {
        /// First failed commit.
        since: Instant,
    },
    /// Commits have failed for longer than the failure timeout: runs are ended, new runs
    /// and writes are refused until a probe commits.
    Failed {
        /// First failed commit.
        since: Instant,
    },
}

impl StoreHealth {
    /// Whether new runs and writes are refused.
    pub fn is_failed(&self) -> bool {
        matches!(self, StoreHealth::Failed { .. })
    }
}

/// One run's chunk as its run produced it: consecutive samples with their estimates, the
/// events received with them and the counters since the previous chunk.
#[derive(Debug, Default)]
pub struct Chunk {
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
    /// The chunk's samples with unusable readings (`codec::put_unusable`).
    pub unusable: Vec<u8>,
    /// Each plotted signal's extremes over the chunk (`codec::overview`; empty: none).
    pub overview: Vec<u8>,
}

/// A chunk on its way to the store: which run, and where its durable seq is published.
#[derive(Debug)]
pub struct ChunkWrite {
    /// Run id.
    pub run_id: Arc<str>,
    /// The chunk.
    pub chunk: Chunk,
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
/// committing what was queued. `failure_timeout` bounds how long commits may fail before
/// the runs waiting on them are ended.
pub fn spawn(
    store: Store,
    capacity: usize,
    failure_timeout: Duration,
    metrics: Arc<Metrics>,
) -> (
    WriterHandle,
    watch::Receiver<StoreHealth>,
    tokio::task::JoinHandle<()>,
) {
    let (tx, rx) = mpsc::channel::<ChunkWrite>(capacity);
    let (health_tx, health_rx) = watch::channel(StoreHealth::Ok);
    let writer = Writer {
        store,
        metrics,
        health: health_tx,
        failure_timeout,
    };
    let task = tokio::spawn(writer.run(rx));
    (WriterHandle { tx }, health_rx, task)
}

struct Writer {
    store: Store,
    metrics: Arc<Metrics>,
    health: watch::Sender<StoreHealth>,
    failure_timeout: Duration,
}

impl Writer {
    async fn run(self, mut rx: mpsc::Receiver<ChunkWrite>) {
        let mut batch = Vec::with_capacity(MAX_BATCH);
        loop {
            if self.health.borrow().is_failed() {
                // Probe while nothing comes in; a chunk that comes in is a probe too.
                match tokio::time::timeout(PROBE_EVERY, rx.recv_many(&mut batch, MAX_BATCH)).await {
                    Ok(0) => return,
                    Ok(_) => {}
                    Err(_) => {
                        if probe(&self.store).await.is_ok() {
                            self.healthy();
                        }
                        continue;
                    }
                }
            } else if rx.recv_many(&mut batch, MAX_BATCH).await == 0 {
                return;
            }
            // A run whose chunks were given up writes nothing more: its stored samples end
            // at its durable seq.
            batch.retain(|c| !c.durable.borrow().failed);
            if !batch.is_empty() {
                self.commit_or_give_up(&mut batch).await;
            }
            batch.clear();
        }
    }

    /// Commits the batch, retrying while the store has failed for less than the timeout;
    /// past it, tells the batch's runs that their chunks are given up.
    async fn commit_or_give_up(&self, batch: &mut [ChunkWrite]) {
        loop {
            let start = Instant::now();
            let result = commit(&self.store, batch).await;
            self.metrics
                .commit_seconds
                .observe(start.elapsed().as_secs_f64());
            match result {
                Ok(()) => {
                    self.metrics.commit_chunks.observe(batch.len() as f64);
                    publish(batch);
                    self.healthy();
                    return;
                }
                Err(e) => {
                    if self.failing(&e) {
                        for c in batch.iter() {
                            c.durable.send_modify(|d| d.failed = true);
                        }
                        return;
                    }
                    tokio::time::sleep(RETRY_AFTER).await;
                }
            }
        }
    }

    /// Notes a failed commit; true once the store has failed for longer than the timeout.
    fn failing(&self, e: &StoreError) -> bool {
        self.metrics.commit_failures.inc();
        let now = Instant::now();
        let next = match *self.health.borrow() {
            StoreHealth::Ok => {
                tracing::error!(error = %e, "store commit failed; retrying");
                StoreHealth::Failing { since: now }
            }
            StoreHealth::Failing { since } if now.duration_since(since) >= self.failure_timeout => {
                tracing::error!(error = %e, after_s = now.duration_since(since).as_secs_f64(),
                    "store has not committed within its failure timeout: ending the runs waiting on it, refusing new runs and writes");
                StoreHealth::Failed { since }
            }
            h => h,
        };
        self.health
            .send_if_modified(|h| std::mem::replace(h, next) != next);
        next.is_failed()
    }

    fn healthy(&self) {
        self.health.send_if_modified(|h| {
            if *h == StoreHealth::Ok {
                return false;
            }
            tracing::info!("store commits again");
            *h = StoreHealth::Ok;
            true
        });
    }
}

/// Publishes each committed chunk's seq on its run's watch.
fn publish(batch: &[ChunkWrite]) {
    for c in batch {
        if let Some(seq) = c.chunk.last_seq {
            c.durable.send_modify(|d| {
                d.seq = Some(d.seq.map_or(seq, |s| s.max(seq)));
            });
        }
    }
}

/// One small write, to learn whether the database commits again.
async fn probe(store: &Store) -> Result<(), StoreError> {
    sqlx::query("INSERT OR REPLACE INTO store_probe (id, at_ms) VALUES (1, ?)")
        .bind(super::now_ms())
        .execute(store.pool())
        .await?;
    Ok(())
}

/// One transaction for the whole batch, in a fixed number of statements whatever its size
/// (each statement is a round trip to sqlx's SQLite thread): the sample chunks, the estimate
/// chunks, the events, and one update of the runs' counters. The statements borrow the
/// chunks' data (no copy), which stays for a retry if the commit fails.
async fn commit(store: &Store, batch: &[ChunkWrite]) -> Result<(), StoreError> {
    // The counters, summed per run over the batch.
    let mut runs: BTreeMap<&str, Counters> = BTreeMap::new();
    for c in batch {
        let k = runs.entry(c.run_id.as_ref()).or_default();
        k.samples += u64::from(c.chunk.count);
        k.duplicates += c.chunk.duplicates;
        k.time_gaps += c.chunk.time_gaps;
        k.unusable_samples += super::codec::unusable_entries(&c.chunk.unusable) as u64;
        k.last_seq = k.last_seq.max(c.chunk.last_seq);
    }
    let mut tx = store.pool().begin().await?;
    // At most MAX_BATCH rows × 7 binds per statement, well under SQLite's 32 766.
    let stored: Vec<&ChunkWrite> = batch.iter().filter(|c| c.chunk.count > 0).collect();
    if !stored.is_empty() {
        // OR IGNORE: a chunk replayed after a resume is the same data.
        let mut q = QueryBuilder::new(
            "INSERT OR IGNORE INTO sample_chunks (run_id, first_seq, count, data, t_min_ns, t_max_ns, unusable) ",
        );
        q.push_values(stored.iter(), |mut b, c| {
            b.push_bind(c.run_id.as_ref())
                .push_bind(seq_i64(c.chunk.first_seq))
                .push_bind(i64::from(c.chunk.count))
                .push_bind(c.chunk.samples.as_slice())
                .push_bind(c.chunk.t_range_ns.0)
                .push_bind(c.chunk.t_range_ns.1)
                .push_bind((!c.chunk.unusable.is_empty()).then_some(c.chunk.unusable.as_slice()));
        });
        q.build().execute(&mut *tx).await?;
        let summed: Vec<&&ChunkWrite> = stored
            .iter()
            .filter(|c| !c.chunk.overview.is_empty())
            .collect();
        if !summed.is_empty() {
            let mut q = QueryBuilder::new(
                "INSERT OR IGNORE INTO chunk_overviews (run_id, first_seq, count, overview) ",
            );
            q.push_values(summed.iter(), |mut b, c| {
                b.push_bind(c.run_id.as_ref())
                    .push_bind(seq_i64(c.chunk.first_seq))
                    .push_bind(i64::from(c.chunk.count))
                    .push_bind(c.chunk.overview.as_slice());
            });
            q.build().execute(&mut *tx).await?;
        }
        let mut q = QueryBuilder::new(
            "INSERT OR IGNORE INTO estimate_chunks (run_id, first_seq, count, data) ",
        );
        q.push_values(stored.iter(), |mut b, c| {
            b.push_bind(c.run_id.as_ref())
                .push_bind(seq_i64(c.chunk.first_seq))
                .push_bind(i64::from(c.chunk.count))
                .push_bind(c.chunk.estimates.as_slice());
        });
        q.build().execute(&mut *tx).await?;
    }
    // Collected first: an iterator with closures held across the awaits below would make
    // the writer's future not Send.
    let events: Vec<(&str, &EventRow)> = batch
        .iter()
        .flat_map(|c| c.chunk.events.iter().map(|e| (c.run_id.as_ref(), e)))
        .collect();
    for page in events.chunks(MAX_BATCH) {
        let mut q =
            QueryBuilder::new("INSERT OR IGNORE INTO events (run_id, seq, kind, mass_kg, text) ");
        q.push_values(page, |mut b, (run, e)| {
            b.push_bind(*run)
                .push_bind(seq_i64(e.seq))
                .push_bind(e.kind.as_str())
                .push_bind(e.mass_kg)
                .push_bind(e.text.as_deref());
        });
        q.build().execute(&mut *tx).await?;
    }
    let mut q = QueryBuilder::new(
        "UPDATE runs SET samples = samples + v.column2, duplicates = duplicates + v.column3, \
         time_gaps = time_gaps + v.column4, durable_seq = CASE WHEN v.column5 IS NULL THEN durable_seq \
         ELSE max(coalesce(durable_seq, 0), v.column5) END, \
         unusable_samples = unusable_samples + v.column6 FROM (",
    );
    q.push_values(runs, |mut b, (id, k)| {
        b.push_bind(id)
            .push_bind(seq_i64(k.samples))
            .push_bind(seq_i64(k.duplicates))
            .push_bind(seq_i64(k.time_gaps))
            .push_bind(k.last_seq.map(seq_i64))
            .push_bind(seq_i64(k.unusable_samples));
    });
    q.push(") AS v WHERE runs.id = v.column1");
    q.build().execute(&mut *tx).await?;
    tx.commit().await?;
    Ok(())
}

/// One run's counters in a batch.
#[derive(Debug, Default)]
struct Counters {
    samples: u64,
    duplicates: u64,
    unusable_samples: u64,
    time_gaps: u64,
    last_seq: Option<u64>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::codec;

    fn chunk(
        run: &str,
        first: u64,
        count: u32,
        durable: &Arc<watch::Sender<Durable>>,
    ) -> ChunkWrite {
        let mut samples = Vec::new();
        let mut estimates = Vec::new();
        for seq in first..first + u64::from(count) {
            codec::put_sample(&mut samples, seq, seq as i64, 0.0, None, &[0.0]);
            codec::put_estimate(
                &mut estimates,
                &codec::tests::head_at_rest(seq),
                &[0.0, 0.0],
            );
        }
        ChunkWrite {
            run_id: run.into(),
            chunk: Chunk {
                first_seq: first,
                count,
                t_range_ns: (first as i64, (first + u64::from(count)) as i64 - 1),
                last_seq: Some(first + u64::from(count) - 1),
                samples,
                estimates,
                events: vec![EventRow {
                    seq: first,
                    kind: "marker".into(),
                    mass_kg: None,
                    text: Some(format!("{run}@{first}")),
                }],
                duplicates: 1,
                time_gaps: 2,
                ..Chunk::default()
            },
            durable: durable.clone(),
        }
    }

    /// One transaction of interleaved chunks from two runs: every chunk and event stored,
    /// the counters summed per run, the durable seq the highest of each run's chunks.
    #[tokio::test]
    async fn a_batch_of_several_runs_commits_in_one_go() {
        let (store, dir) = crate::store::tests::temp_store("writer").await;
        for id in ["a", "b"] {
            store
                .create_run(&crate::store::tests::new_run(id))
                .await
                .unwrap();
        }
        let d = Arc::new(watch::Sender::new(Durable::default()));
        let batch = [
            chunk("a", 0, 10, &d),
            chunk("b", 0, 5, &d),
            chunk("a", 10, 10, &d),
            chunk("b", 5, 5, &d),
            chunk("a", 20, 3, &d),
        ];
        commit(&store, &batch).await.unwrap();
        let a = store.get_run("a").await.unwrap();
        let b = store.get_run("b").await.unwrap();
        assert_eq!(
            (a.samples, a.durable_seq, a.duplicates, a.time_gaps),
            (23, Some(22), 3, 6)
        );
        assert_eq!(
            (b.samples, b.durable_seq, b.duplicates, b.time_gaps),
            (10, Some(9), 2, 4)
        );
        let seqs: Vec<u64> = store
            .samples(&a, 0, 100)
            .await
            .unwrap()
            .iter()
            .map(|s| s.seq)
            .collect();
        assert_eq!(seqs, (0..23).collect::<Vec<_>>());
        assert_eq!(store.estimates(&b, 0, 100).await.unwrap().len(), 10);
        assert_eq!(store.events("a").await.unwrap().len(), 3);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A resent event is stored once; a different marker at the same seq is kept too, in
    /// the order it came.
    #[tokio::test]
    async fn events_are_kept_once_each() {
        let (store, dir) = crate::store::tests::temp_store("events").await;
        store
            .create_run(&crate::store::tests::new_run("a"))
            .await
            .unwrap();
        let d = Arc::new(watch::Sender::new(Durable::default()));
        let event = |kind: &str, text: Option<&str>| EventRow {
            seq: 7,
            kind: kind.into(),
            mass_kg: (kind == "pick").then_some(0.25),
            text: text.map(str::to_owned),
        };
        let mut first = chunk("a", 0, 10, &d);
        first.chunk.events = vec![
            event("marker", Some("move:A")),
            event("marker", Some("station 3")),
            event("pick", None),
        ];
        let mut resent = chunk("a", 0, 10, &d);
        resent.chunk.events = vec![event("pick", None), event("marker", Some("station 3"))];
        commit(&store, &[first]).await.unwrap();
        commit(&store, &[resent]).await.unwrap();
        let texts: Vec<(String, Option<String>)> = store
            .events("a")
            .await
            .unwrap()
            .into_iter()
            .map(|e| (e.kind, e.text))
            .collect();
        assert_eq!(
            texts,
            [
                ("marker".to_owned(), Some("move:A".to_owned())),
                ("marker".to_owned(), Some("station 3".to_owned())),
                ("pick".to_owned(), None),
            ]
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
