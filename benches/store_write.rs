//! Write throughput of the store, in samples per second stored with their estimates, on
//! SQLite (a file, `synchronous = FULL`) and on a throwaway PostgreSQL cluster (fsync on,
//! `synchronous_commit` on, over loopback TCP): `--runs` streams hand the one writer
//! 100-sample chunks (three accelerometers, six states, an overview each, as a FLASHMan
//! run stores them) as fast as it commits them, for `--seconds`; every committed chunk is
//! counted once its durable seq is published, as a stream's Ack would be.
//!
//!     cargo bench --bench store_write [-- --runs 200 --seconds 10 --backend both]
//!
//! A benchmark, not a test: the figures depend on the machine and its disk.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use flexstate::metrics::Metrics;
use flexstate::store::codec::{self, EstimateHead};
use flexstate::store::pg_cluster::PgCluster;
use flexstate::store::writer::{self, Chunk, ChunkWrite, Durable};
use flexstate::store::{DatabaseUrl, Durability, NewRun, NodeLease, Store};
use tokio::sync::watch;

mod common;
use common::arg;
const CHUNK: u64 = 100;
const SENSORS: usize = 3;
const STATES: usize = 6;

/// One chunk of run `run` from `first`.
fn chunk(first: u64) -> Chunk {
    let (mut samples, mut estimates) = (Vec::new(), Vec::new());
    for seq in first..first + CHUNK {
        let x = seq as f64 * 1e-3;
        codec::put_sample(
            &mut samples,
            seq,
            seq as i64 * 1_000_000,
            x.sin(),
            Some(x.sin()),
            &[x.cos(); SENSORS],
            &[],
        );
        let head = EstimateHead {
            seq,
            tip_position_m: x.sin(),
            tip_velocity_m_s: x.cos(),
            payload_kg: 0.143,
            payload_spread_kg: 0.01,
            command_m: x.sin(),
            selected: 3,
            flags: 0,
        };
        codec::put_estimate(&mut estimates, &head, &[x; STATES]);
    }
    let overview = codec::overview(
        &samples,
        &estimates,
        CHUNK as u32,
        codec::SampleShape {
            sensors: SENSORS,
            joints: 0,
        },
    )
    .unwrap_or_default();
    Chunk {
        first_seq: first,
        count: CHUNK as u32,
        t_range_ns: (
            first as i64 * 1_000_000,
            (first + CHUNK - 1) as i64 * 1_000_000,
        ),
        last_seq: Some(first + CHUNK - 1),
        samples,
        estimates,
        overview,
        ..Chunk::default()
    }
}

async fn measure(url: &DatabaseUrl, runs: usize, seconds: f64) -> (f64, f64) {
    let (store, _) = Store::open(url, Durability::Full, NodeLease::default())
        .await
        .expect("open the store");
    let mut durables = Vec::new();
    for r in 0..runs {
        store
            .create_run(&NewRun {
                id: format!("bench-{r}"),
                robot_id: "flashman".into(),
                robot_revision: 1,
                bank_id: "payload".into(),
                bank_revision: 1,
                label: "store_write".into(),
                sample_rate_hz: 1000.0,
                sensor_layout: (0..SENSORS).map(|k| format!("s{k}")).collect(),
                joint_count: 0,
                state_dim: STATES,
                reply_every: 1,
                source_run_id: None,
                bank_body: None,
                owner: None,
            })
            .await
            .expect("create a run");
        durables.push(Arc::new(watch::Sender::new(Durable::default())));
    }
    let metrics = Arc::new(Metrics::new());
    let (handle, _health, task) = writer::spawn(
        store.clone(),
        4096,
        Duration::from_secs(30),
        metrics.clone(),
    );
    let stop = Arc::new(AtomicBool::new(false));
    let start = Instant::now();
    let mut producers = Vec::new();
    for (r, durable) in durables.iter().enumerate() {
        let (handle, durable, stop) = (handle.clone(), durable.clone(), stop.clone());
        let run_id: Arc<str> = format!("bench-{r}").into();
        producers.push(tokio::spawn(async move {
            let mut first = 0;
            while !stop.load(Ordering::Relaxed) {
                let write = ChunkWrite {
                    run_id: run_id.clone(),
                    epoch: 1,
                    chunk: chunk(first),
                    durable: durable.clone(),
                };
                if handle.write(write).await.is_err() {
                    return;
                }
                first += CHUNK;
            }
        }));
    }
    drop(handle);
    tokio::time::sleep(Duration::from_secs_f64(seconds)).await;
    let committed: u64 = durables
        .iter()
        .map(|d| d.borrow().seq.map_or(0, |s| s + 1))
        .sum();
    let elapsed = start.elapsed().as_secs_f64();
    stop.store(true, Ordering::Relaxed);
    for p in producers {
        let _ = p.await;
    }
    let _ = task.await;
    let commit_s = metrics_mean_commit_s(&metrics);
    (committed as f64 / elapsed, commit_s)
}

/// The writer's mean commit time, s, from its histogram in the metrics text.
fn metrics_mean_commit_s(m: &Metrics) -> f64 {
    let text = m.render();
    let find = |key: &str| {
        text.lines()
            .find(|l| l.starts_with(key))
            .and_then(|l| l.split_whitespace().last())
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    find("flexstate_commit_seconds_sum") / find("flexstate_commit_seconds_count")
}

fn main() {
    let runs: usize = arg("--runs", "200").parse().expect("--runs");
    let seconds: f64 = arg("--seconds", "10").parse().expect("--seconds");
    let backend = arg("--backend", "both");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("a runtime");
    rt.block_on(async {
        if backend != "postgres" {
            let dir = std::env::temp_dir().join(format!("flexstate-bench-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&dir);
            let (rate, commit) = measure(&dir.join("bench.db").into(), runs, seconds).await;
            println!(
                "{{\"backend\": \"sqlite\", \"runs\": {runs}, \"samples_per_s\": {rate:.0}, \"mean_commit_ms\": {:.2}}}",
                commit * 1e3
            );
            let _ = std::fs::remove_dir_all(&dir);
        }
        if backend != "sqlite" {
            let cluster = PgCluster::start(true).unwrap_or_else(|e| panic!("{e}"));
            let url = cluster.database().await.unwrap_or_else(|e| panic!("{e}"));
            let (rate, commit) = measure(&url, runs, seconds).await;
            println!(
                "{{\"backend\": \"postgres\", \"runs\": {runs}, \"samples_per_s\": {rate:.0}, \"mean_commit_ms\": {:.2}}}",
                commit * 1e3
            );
        }
    });
}
