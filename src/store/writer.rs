//! The one writer task: every run stream hands it chunks (samples, estimates, events and
//! counters) through one bounded channel; it commits whatever has queued up in one
//! transaction (group commit), then publishes each run's new durable seq on that run's
//! watch channel. A stream sends `Ack` only for a published seq. While a commit runs, the
//! next chunks queue, so the batch grows with the load and latency stays one commit.
//!
//! A failing commit (a full or read-only disk) is retried with the same chunks, so a short
//! failure loses nothing. A commit that hangs (a frozen or unreachable database) is bounded
//! by what is left of the failure timeout and then given up, never retried: a retry could
//! count the same chunks twice if the hung one still commits when the database wakes (the
//! chunks themselves are idempotent, the run's counters are not). Once the store has
//! failed for longer than the failure timeout, the
//! writer gives the batch up: the runs in it are told (`Durable::failed`; their streams end
//! UNAVAILABLE and may resume), their later chunks are dropped unwritten (a run's stored
//! samples never have a hole below its durable seq), and [`StoreHealth`] says so, for
//! `/readyz` and for refusing new runs and writes. It probes the database every second
//! until a commit succeeds again, and then reports healthy by itself.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;
use std::time::{Duration, Instant};

use sqlx::AssertSqlSafe;
use tokio::sync::{mpsc, watch};

use super::{EventRow, Store, StoreError, seq_i64, to_u64};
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
    /// Another node took the run over (its lease epoch is past this stream's): nothing after
    /// `seq` was stored from this stream, and nothing more will be.
    pub lease_lost: bool,
}

impl Durable {
    /// Whether nothing more of this stream is stored (the store gave up, or the lease went).
    pub fn ended(&self) -> bool {
        self.failed || self.lease_lost
    }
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
    /// Each shadow bank's estimates of these samples (`service::machine::lane`), in the
    /// run's order; the stream's driver writes them as chunks of the shadows' own runs
    /// ([`Chunk::for_shadow`]), never through this one.
    pub shadows: Vec<ShadowEstimates>,
}

/// A shadow bank's estimates of one chunk's samples.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ShadowEstimates {
    /// Encoded estimates (`codec`).
    pub estimates: Vec<u8>,
    /// Their overview with the chunk's samples (`codec::overview`).
    pub overview: Vec<u8>,
}

impl Chunk {
    /// The chunk of a shadow's own run: these samples, events and counters with the
    /// shadow's estimates, so that the shadow's run reads as a replay's derived run would.
    pub fn for_shadow(&self, s: ShadowEstimates) -> Chunk {
        Chunk {
            first_seq: self.first_seq,
            count: self.count,
            t_range_ns: self.t_range_ns,
            last_seq: self.last_seq,
            samples: self.samples.clone(),
            estimates: s.estimates,
            events: self.events.clone(),
            duplicates: self.duplicates,
            time_gaps: self.time_gaps,
            unusable: self.unusable.clone(),
            overview: s.overview,
            shadows: Vec::new(),
        }
    }
}

/// A chunk on its way to the store: which run, and where its durable seq is published.
#[derive(Debug)]
pub struct ChunkWrite {
    /// Run id.
    pub run_id: Arc<str>,
    /// The lease epoch the stream holds the run at: the chunk is stored only while it is
    /// still the run's ([`super::lease`]).
    pub epoch: u64,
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
                        // A probe that hangs is a failed one.
                        let probed = tokio::time::timeout(PROBE_EVERY, probe(&self.store)).await;
                        if matches!(probed, Ok(Ok(()))) {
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
            batch.retain(|c| !c.durable.borrow().ended());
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
            // What is left of the failure timeout bounds this attempt.
            let budget = match *self.health.borrow() {
                StoreHealth::Failing { since } => {
                    self.failure_timeout.saturating_sub(since.elapsed())
                }
                _ => self.failure_timeout,
            };
            let result = tokio::time::timeout(budget, commit(&self.store, batch)).await;
            self.metrics
                .commit_seconds
                .observe(start.elapsed().as_secs_f64());
            match result {
                Ok(Ok(lost)) => {
                    self.metrics.commit_chunks.observe(batch.len() as f64);
                    publish(batch, &lost);
                    self.healthy();
                    return;
                }
                Ok(Err(e)) => {
                    if self.failing(&e) {
                        give_up(batch);
                        return;
                    }
                    tokio::time::sleep(RETRY_AFTER).await;
                }
                Err(_) => {
                    self.hung(start);
                    give_up(batch);
                    return;
                }
            }
        }
    }

    /// Notes a commit that did not finish within the failure timeout (it started at
    /// `start`): the store has failed.
    fn hung(&self, start: Instant) {
        self.metrics.commit_failures.inc();
        let since = match *self.health.borrow() {
            StoreHealth::Failing { since } | StoreHealth::Failed { since } => since,
            StoreHealth::Ok => start,
        };
        tracing::error!(
            after_s = start.elapsed().as_secs_f64(),
            "store commit did not finish within the failure timeout (the database does not answer): ending the runs waiting on it, refusing new runs and writes"
        );
        self.health.send_replace(StoreHealth::Failed { since });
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

/// Tells each run in `batch` that its chunks are given up (its stream ends UNAVAILABLE).
fn give_up(batch: &[ChunkWrite]) {
    for c in batch {
        c.durable.send_modify(|d| d.failed = true);
    }
}

/// Publishes each committed chunk's seq on its run's watch; tells the streams whose lease
/// was `lost` that nothing of theirs was stored.
fn publish(batch: &[ChunkWrite], lost: &BTreeSet<(&str, u64)>) {
    for c in batch {
        if lost.contains(&(c.run_id.as_ref(), c.epoch)) {
            c.durable
                .send_if_modified(|d| !std::mem::replace(&mut d.lease_lost, true));
            continue;
        }
        if let Some(seq) = c.chunk.last_seq {
            c.durable.send_modify(|d| {
                d.seq = Some(d.seq.map_or(seq, |s| s.max(seq)));
            });
        }
    }
}

/// One small write, to learn whether the database commits again.
async fn probe(store: &Store) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT INTO store_probe (id, at_ms) VALUES (1, $1) \
         ON CONFLICT (id) DO UPDATE SET at_ms = excluded.at_ms",
    )
    .bind(super::now_ms())
    .execute(store.pool())
    .await?;
    Ok(())
}

/// `($k, $k+1, …), (…)`: `rows` tuples of `cols` parameters numbered from `first`, for a
/// multi-row `VALUES` (sqlx's query builder numbers for one dialect only).
fn tuples(rows: usize, cols: usize, first: usize) -> String {
    use std::fmt::Write;
    let mut s = String::with_capacity(rows * cols * 7);
    for r in 0..rows {
        s.push_str(if r == 0 { "(" } else { ", (" });
        for c in 0..cols {
            let sep = if c > 0 { ", " } else { "" };
            let _ = write!(s, "{sep}${}", first + r * cols + c);
        }
        s.push(')');
    }
    s
}

/// One transaction for the whole batch, in a fixed number of statements whatever its size
/// (each statement is a round trip): first one update of the runs' counters and leases,
/// which also says which runs this node still holds at the chunks' epochs (and locks
/// their rows until the commit, so no takeover can come between), then the sample chunks,
/// their overviews, the estimate chunks and the events of those runs only. The chunks stay
/// in the batch for a retry if the commit fails (the `Any` driver copies what it binds).
/// Returns the
/// (run, epoch) pairs whose lease was lost: none of their chunks was stored. A replay
/// (`service::replay`) commits its pages through this directly, not the writer's queue.
pub async fn commit<'b>(
    store: &Store,
    batch: &'b [ChunkWrite],
) -> Result<BTreeSet<(&'b str, u64)>, StoreError> {
    // The counters, summed per run and epoch over the batch.
    let mut runs: BTreeMap<(&str, u64), Counters> = BTreeMap::new();
    for c in batch {
        let k = runs.entry((c.run_id.as_ref(), c.epoch)).or_default();
        k.samples += u64::from(c.chunk.count);
        k.duplicates += c.chunk.duplicates;
        k.time_gaps += c.chunk.time_gaps;
        k.unusable_samples += super::codec::unusable_entries(&c.chunk.unusable) as u64;
        k.last_seq = k.last_seq.max(c.chunk.last_seq);
    }
    let b = store.backend();
    let node = store.node();
    let mut tx = store.pool().begin().await?;
    let sql = format!(
        "UPDATE runs SET samples = samples + v.column2, duplicates = duplicates + v.column3, \
         time_gaps = time_gaps + v.column4, durable_seq = CASE WHEN v.column5 IS NULL THEN durable_seq \
         ELSE {} END, unusable_samples = unusable_samples + v.column6, lease_expires_ms = {} + $2 \
         FROM (VALUES {}) AS v WHERE runs.id = v.column1 AND runs.lease_node = $1 \
         AND runs.lease_epoch = v.column7 RETURNING runs.id, runs.lease_epoch",
        b.greatest("coalesce(durable_seq, 0)", "v.column5"),
        b.now_ms(),
        tuples(runs.len(), 7, 3)
    );
    let mut q = sqlx::query_as::<_, (String, i64)>(AssertSqlSafe(sql))
        .bind(node.node_id.as_ref())
        .bind(node.period_ms());
    for ((id, epoch), k) in &runs {
        q = q
            .bind(*id)
            .bind(seq_i64(k.samples))
            .bind(seq_i64(k.duplicates))
            .bind(seq_i64(k.time_gaps))
            .bind(k.last_seq.map(seq_i64))
            .bind(seq_i64(k.unusable_samples))
            .bind(seq_i64(*epoch));
    }
    let returned = q.fetch_all(&mut *tx).await?;
    let held: BTreeSet<(&str, u64)> = returned
        .iter()
        .filter_map(|(id, e)| runs.get_key_value(&(id.as_str(), to_u64(*e))))
        .map(|(key, _)| *key)
        .collect();
    let lost: BTreeSet<(&str, u64)> = runs.keys().filter(|k| !held.contains(k)).copied().collect();
    let kept = |c: &&ChunkWrite| !lost.contains(&(c.run_id.as_ref(), c.epoch));
    // At most MAX_BATCH rows × 7 binds per statement, well under SQLite's 32 766.
    let stored: Vec<&ChunkWrite> = batch
        .iter()
        .filter(|c| c.chunk.count > 0)
        .filter(kept)
        .collect();
    if !stored.is_empty() {
        // ON CONFLICT DO NOTHING: a chunk replayed after a resume is the same data.
        let sql = format!(
            "INSERT INTO sample_chunks (run_id, first_seq, count, data, t_min_ns, t_max_ns, unusable) \
             VALUES {} ON CONFLICT DO NOTHING",
            tuples(stored.len(), 7, 1)
        );
        let mut q = sqlx::query(AssertSqlSafe(sql));
        for c in &stored {
            q = q
                .bind(c.run_id.as_ref())
                .bind(seq_i64(c.chunk.first_seq))
                .bind(i64::from(c.chunk.count))
                .bind(c.chunk.samples.as_slice())
                .bind(c.chunk.t_range_ns.0)
                .bind(c.chunk.t_range_ns.1)
                .bind((!c.chunk.unusable.is_empty()).then_some(c.chunk.unusable.as_slice()));
        }
        q.execute(&mut *tx).await?;
        let summed: Vec<&ChunkWrite> = stored
            .iter()
            .copied()
            .filter(|c| !c.chunk.overview.is_empty())
            .collect();
        insert_keyed_blobs(&mut tx, "chunk_overviews", "overview", &summed, |c| {
            c.overview.as_slice()
        })
        .await?;
        insert_keyed_blobs(&mut tx, "estimate_chunks", "data", &stored, |c| {
            c.estimates.as_slice()
        })
        .await?;
    }
    // Collected first: an iterator with closures held across the awaits below would make
    // the writer's future not Send.
    let events: Vec<(&str, &EventRow)> = batch
        .iter()
        .filter(kept)
        .flat_map(|c| c.chunk.events.iter().map(|e| (c.run_id.as_ref(), e)))
        .collect();
    for page in events.chunks(MAX_BATCH) {
        let sql = format!(
            "INSERT INTO events (run_id, seq, kind, mass_kg, text) VALUES {} ON CONFLICT DO NOTHING",
            tuples(page.len(), 5, 1)
        );
        let mut q = sqlx::query(AssertSqlSafe(sql));
        for (run, e) in page {
            q = q
                .bind(*run)
                .bind(seq_i64(e.seq))
                .bind(e.kind.as_str())
                .bind(e.mass_kg)
                .bind(e.text.as_deref());
        }
        q.execute(&mut *tx).await?;
    }
    tx.commit().await?;
    if !lost.is_empty() {
        tracing::warn!(runs = ?lost, node = %node.node_id, "lease lost: another node took these runs over; their chunks were not stored");
    }
    Ok(lost)
}

/// One multi-row insert into `table` of each chunk's key (run, first seq, count) and the
/// bytes `blob` picks from it into `column`; a row already there (a resend) is kept.
async fn insert_keyed_blobs(
    tx: &mut sqlx::AnyConnection,
    table: &str,
    column: &str,
    chunks: &[&ChunkWrite],
    blob: fn(&Chunk) -> &[u8],
) -> Result<(), StoreError> {
    if chunks.is_empty() {
        return Ok(());
    }
    let sql = format!(
        "INSERT INTO {table} (run_id, first_seq, count, {column}) VALUES {} ON CONFLICT DO NOTHING",
        tuples(chunks.len(), 4, 1)
    );
    let mut q = sqlx::query(AssertSqlSafe(sql));
    for c in chunks {
        q = q
            .bind(c.run_id.as_ref())
            .bind(seq_i64(c.chunk.first_seq))
            .bind(i64::from(c.chunk.count))
            .bind(blob(&c.chunk));
    }
    q.execute(&mut *tx).await?;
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
            codec::put_sample(&mut samples, seq, seq as i64, 0.0, None, &[0.0], &[]);
            codec::put_estimate(
                &mut estimates,
                &codec::tests::head_at_rest(seq),
                &[0.0, 0.0],
            );
        }
        ChunkWrite {
            run_id: run.into(),
            epoch: 1,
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
    async fn batch(store: Store, _url: crate::store::DatabaseUrl) {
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
    }
    crate::store::tests::on_both_backends!(a_batch_of_several_runs_commits_in_one_go, batch);

    /// A node whose lease was taken over stores nothing more of that run (no chunk, no
    /// event, no counter) while the rest of its batch commits; the new holder's chunks are
    /// stored.
    async fn fenced(a: Store, url: crate::store::DatabaseUrl) {
        let b = crate::store::tests::node(&url, "node-b").await;
        for id in ["x", "y"] {
            a.create_run(&crate::store::tests::new_run(id))
                .await
                .unwrap();
        }
        let d = Arc::new(watch::Sender::new(Durable::default()));
        commit(&a, &[chunk("x", 0, 10, &d)]).await.unwrap();
        tokio::time::sleep(Duration::from_millis(350)).await;
        assert_eq!(b.acquire_run("x").await.unwrap().lease_epoch, 2);
        // y's lease expired too, but nobody took it: a's commit renews it.
        let late = [chunk("x", 10, 10, &d), chunk("y", 0, 5, &d)];
        let lost = commit(&a, &late).await.unwrap();
        assert_eq!(lost.into_iter().collect::<Vec<_>>(), [("x", 1)]);
        let x = b.get_run("x").await.unwrap();
        assert_eq!((x.samples, x.durable_seq), (10, Some(9)));
        assert_eq!(b.events("x").await.unwrap().len(), 1);
        assert_eq!(b.get_run("y").await.unwrap().samples, 5);
        let mut from_b = chunk("x", 10, 10, &d);
        from_b.epoch = 2;
        assert!(commit(&b, &[from_b]).await.unwrap().is_empty());
        let x = b.get_run("x").await.unwrap();
        assert_eq!((x.samples, x.durable_seq), (20, Some(19)));
        assert_eq!(b.samples(&x, 0, 100).await.unwrap().len(), 20);
    }
    crate::store::tests::on_both_backends!(a_lost_lease_stores_nothing_more, fenced);

    /// A resent event is stored once; a different marker at the same seq is kept too, in
    /// the order it came.
    async fn events_once(store: Store, _url: crate::store::DatabaseUrl) {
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
    }
    crate::store::tests::on_both_backends!(events_are_kept_once_each, events_once);
}
