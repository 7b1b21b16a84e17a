//! Replay throughput: a stored run of the simulated Table 13 cell at 1 kHz (`--seconds`,
//! default 600; `--seconds 14400` is a 4-hour run) replayed under a bank of `--models`
//! candidates (default 1 000) on a SQLite file, through the code `flexstate replay` and
//! the server run (`service::replay`). Prints the bank's build time, samples per second,
//! the factor over real time and ns per model-step.
//!
//!     taskset -c 0 cargo bench --bench replay [-- --seconds 14400 --models 1000]
//!
//! Pinned to one core, the stepping, the reads and the commits all share it. A benchmark,
//! not a test: the figures depend on the machine.

use std::sync::Arc;
use std::time::Instant;

use flexstate::demo::{DEMO_ROBOT_TOML, SimulatedCell};
use flexstate::grpc::proto;
use flexstate::metrics::Metrics;
use flexstate::service::replay::{
    BankChoice, Progress, ReplayContext, ReplayRequest, prepare, run,
};
use flexstate::settings::ServeSettings;
use flexstate::store::audit::Actor;
use flexstate::store::codec;
use flexstate::store::writer::{self, Chunk, ChunkWrite, Durable};
use flexstate::store::{ConfigKind, DatabaseUrl, Durability, EventRow, NewRun, NodeLease, Store};
use tokio::sync::watch;

mod common;
use common::arg;
const CHUNK: usize = 100;

/// Stores `samples` samples of the simulated cell as run `id` (samples only, as a
/// replay reads them), then marks it finished.
async fn store_source(store: &Store, id: &str, samples: u64) {
    let mut cell = SimulatedCell::new(1000.0, 7).expect("the cell");
    let layout = cell.sensor_layout();
    store
        .create_run(&NewRun {
            id: id.into(),
            robot_id: "flashman".into(),
            robot_revision: 1,
            bank_id: "wide".into(),
            bank_revision: 1,
            label: "replay bench source".into(),
            sample_rate_hz: 1000.0,
            sensor_layout: layout.clone(),
            joint_count: 0,
            state_dim: 6,
            reply_every: 1,
            source_run_id: None,
            bank_body: None,
            owner: None,
        })
        .await
        .expect("create the source");
    let durable = Arc::new(watch::Sender::new(Durable::default()));
    let mut batch = Vec::new();
    let mut k = 0;
    while k < samples {
        let mut c = Chunk {
            first_seq: k,
            ..Chunk::default()
        };
        let (mut lo, mut hi) = (i64::MAX, i64::MIN);
        while (c.count as usize) < CHUNK && k < samples {
            let s = cell.next_sample().expect("a sample");
            let m = &s.sample;
            codec::put_sample(
                &mut c.samples,
                m.seq,
                m.t_ns,
                m.drive_position_m,
                m.setpoint_m,
                &m.accelerations_m_s2,
                &m.joint_angles_rad,
            );
            (lo, hi) = (lo.min(m.t_ns), hi.max(m.t_ns));
            if let Some(e) = s.event {
                c.events.push(EventRow {
                    seq: e.seq,
                    kind: match e.kind {
                        Some(proto::event::Kind::Pick(_)) => "pick".into(),
                        _ => "drop".into(),
                    },
                    mass_kg: None,
                    text: None,
                });
            }
            c.count += 1;
            k += 1;
        }
        c.t_range_ns = (lo, hi);
        c.last_seq = Some(k - 1);
        batch.push(ChunkWrite {
            run_id: id.into(),
            epoch: 1,
            chunk: c,
            durable: durable.clone(),
        });
        if batch.len() == 500 || k == samples {
            writer::commit(store, &batch).await.expect("commit");
            batch.clear();
        }
    }
    store
        .finalize_run(id, 1, &serde_json::json!({}), &[])
        .await
        .expect("finish the source");
}

fn main() {
    let seconds: f64 = arg("--seconds", "600").parse().expect("--seconds");
    let models: usize = arg("--models", "1000").parse().expect("--models");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(async move {
        let dir = std::env::temp_dir().join(format!("flexstate-replay-bench-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("temp dir");
        let url = DatabaseUrl::Sqlite(dir.join("bench.db"));
        let (store, _) = Store::open(&url, Durability::Full, NodeLease::default())
            .await
            .expect("open the store");
        let robot: toml::Value = toml::from_str(DEMO_ROBOT_TOML).expect("robot");
        for (kind, id, body) in [
            (ConfigKind::Robot, "flashman", serde_json::to_string(&robot).expect("json")),
            (
                ConfigKind::Bank,
                "wide",
                format!(r#"{{"candidates": "0.2..0.8:{models}", "selection": "switching", "scheduling": {{}}}}"#),
            ),
        ] {
            store
                .create_config(kind, id, &body, &Actor::cli())
                .await
                .expect("store a configuration");
        }
        let samples = (seconds * 1000.0) as u64;
        let t = Instant::now();
        store_source(&store, "source", samples).await;
        println!("stored {samples} samples in {:.1} s", t.elapsed().as_secs_f64());
        let settings = ServeSettings {
            max_models: models.max(1),
            ..ServeSettings::default()
        };
        let ctx = ReplayContext {
            store,
            limits: Arc::new(settings.limits().expect("limits")),
            metrics: Arc::new(Metrics::new()),
        };
        let t = Instant::now();
        let prepared = prepare(
            &ctx,
            "source",
            ReplayRequest {
                bank: BankChoice::Stored {
                    id: "wide".into(),
                    revision: None,
                },
                robot_revision: None,
                label: None,
            },
        )
        .await
        .expect("prepare");
        let built_s = t.elapsed().as_secs_f64();
        let progress = Progress::default();
        let t = Instant::now();
        let done = run(&ctx, prepared, &progress).await.expect("replay");
        let took = t.elapsed().as_secs_f64();
        let per_s = done.samples as f64 / took;
        println!(
            "replay of {seconds} s at 1 kHz under {models} models: bank built in {built_s:.1} s; \
             {} samples in {took:.1} s = {per_s:.0} samples/s = {:.1}× real time, {:.1} ns per model-step",
            done.samples,
            per_s / 1000.0,
            took * 1e9 / (done.samples as f64 * models as f64)
        );
        let _ = std::fs::remove_dir_all(&dir);
    });
}
