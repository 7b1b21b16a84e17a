//! The one writer task: every run stream hands it chunks (samples, estimates, events and
//! counters) through one bounded channel; it commits whatever has queued up in one
//! transaction (group commit), then publishes each run's new durable seq on that run's
//! watch channel. A stream sends `Ack` only for a published seq. While a commit runs, the
//! next chunks queue, so the batch grows with the load and latency stays one commit.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use sqlx::QueryBuilder;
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
            let result = commit(&store, &mut batch).await;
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

/// One transaction for the whole batch, in a fixed number of statements whatever its size
/// (each statement is a round trip to sqlx's SQLite thread): the sample chunks, the estimate
/// chunks, the events, and one update of the runs' counters. The chunks' data and events
/// move into the statements (no copy); the rest of each `ChunkWrite` stays for publishing.
async fn commit(store: &Store, batch: &mut [ChunkWrite]) -> Result<(), StoreError> {
    // The counters, summed per run over the batch.
    let mut runs: BTreeMap<Arc<str>, Counters> = BTreeMap::new();
    for c in batch.iter() {
        let k = runs.entry(c.run_id.clone()).or_default();
        k.samples += u64::from(c.count);
        k.duplicates += c.duplicates;
        k.time_gaps += c.time_gaps;
        k.last_seq = k.last_seq.max(c.last_seq);
    }
    let mut tx = store.pool().begin().await?;
    // At most MAX_BATCH rows × 6 binds per statement, well under SQLite's 32 766.
    let mut stored: Vec<&mut ChunkWrite> = batch.iter_mut().filter(|c| c.count > 0).collect();
    if !stored.is_empty() {
        // OR IGNORE: a chunk replayed after a resume is the same data.
        let mut q = QueryBuilder::new(
            "INSERT OR IGNORE INTO sample_chunks (run_id, first_seq, count, data, t_min_ns, t_max_ns) ",
        );
        q.push_values(stored.iter_mut(), |mut b, c| {
            b.push_bind(c.run_id.clone())
                .push_bind(seq_i64(c.first_seq))
                .push_bind(i64::from(c.count))
                .push_bind(std::mem::take(&mut c.samples))
                .push_bind(c.t_range_ns.0)
                .push_bind(c.t_range_ns.1);
        });
        q.build().execute(&mut *tx).await?;
        let mut q = QueryBuilder::new(
            "INSERT OR IGNORE INTO estimate_chunks (run_id, first_seq, count, data) ",
        );
        q.push_values(stored.iter_mut(), |mut b, c| {
            b.push_bind(c.run_id.clone())
                .push_bind(seq_i64(c.first_seq))
                .push_bind(i64::from(c.count))
                .push_bind(std::mem::take(&mut c.estimates));
        });
        q.build().execute(&mut *tx).await?;
    }
    // Collected first: an iterator with closures held across the awaits below would make
    // the writer's future not Send.
    let mut events: Vec<(Arc<str>, EventRow)> = Vec::new();
    for c in batch.iter_mut() {
        events.extend(
            std::mem::take(&mut c.events)
                .into_iter()
                .map(|e| (c.run_id.clone(), e)),
        );
    }
    let mut events = events.into_iter().peekable();
    while events.peek().is_some() {
        let mut q =
            QueryBuilder::new("INSERT OR IGNORE INTO events (run_id, seq, kind, mass_kg, text) ");
        q.push_values(events.by_ref().take(MAX_BATCH), |mut b, (run, e)| {
            b.push_bind(run)
                .push_bind(seq_i64(e.seq))
                .push_bind(e.kind)
                .push_bind(e.mass_kg)
                .push_bind(e.text);
        });
        q.build().execute(&mut *tx).await?;
    }
    let mut q = QueryBuilder::new(
        "UPDATE runs SET samples = samples + v.column2, duplicates = duplicates + v.column3, \
         time_gaps = time_gaps + v.column4, durable_seq = CASE WHEN v.column5 IS NULL THEN durable_seq \
         ELSE max(coalesce(durable_seq, 0), v.column5) END FROM (",
    );
    q.push_values(runs, |mut b, (id, k)| {
        b.push_bind(id)
            .push_bind(seq_i64(k.samples))
            .push_bind(seq_i64(k.duplicates))
            .push_bind(seq_i64(k.time_gaps))
            .push_bind(k.last_seq.map(seq_i64));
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
            let head = codec::EstimateHead {
                seq,
                tip_position_m: 0.0,
                tip_velocity_m_s: 0.0,
                payload_kg: 0.5,
                payload_spread_kg: 0.0,
                command_m: 0.0,
                selected: 0,
                flags: 0,
            };
            codec::put_estimate(&mut estimates, &head, &[0.0, 0.0]);
        }
        ChunkWrite {
            run_id: run.into(),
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
        let mut batch = [
            chunk("a", 0, 10, &d),
            chunk("b", 0, 5, &d),
            chunk("a", 10, 10, &d),
            chunk("b", 5, 5, &d),
            chunk("a", 20, 3, &d),
        ];
        commit(&store, &mut batch).await.unwrap();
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
        first.events = vec![
            event("marker", Some("move:A")),
            event("marker", Some("station 3")),
            event("pick", None),
        ];
        let mut resent = chunk("a", 0, 10, &d);
        resent.events = vec![event("pick", None), event("marker", Some("station 3"))];
        commit(&store, &mut [first]).await.unwrap();
        commit(&store, &mut [resent]).await.unwrap();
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
