//! Several `flexstate serve` nodes on one PostgreSQL store (a throwaway cluster this test
//! starts, `initdb` into a temporary directory): failover when a node is killed, fencing
//! of a node that was paused past its lease, and conditional updates racing across nodes;
//! and a node whose PostgreSQL server is restarted or frozen (SIGSTOP) mid-run (issue 34).

mod common;

use std::sync::Arc;
use std::time::{Duration, Instant};

use common::*;
use flexstate::grpc::proto;
use flexstate::grpc::proto::client_frame::Frame as In;
use flexstate::store::pg_cluster::PgCluster;
use serde_json::Value;
use tonic::Code;
use tonic_types::StatusExt;

/// Samples per robot: 10 s of the Table 13 cycle (four moves).
const N: u64 = 10_000;
/// The nodes' lease, s.
const LEASE_S: &str = "1";

/// A fresh database on the shared cluster, and the cluster (kept while the test runs).
async fn database() -> (String, Arc<PgCluster>) {
    let cluster = PgCluster::shared().unwrap_or_else(|e| panic!("{e}"));
    let url = cluster.database().await.unwrap_or_else(|e| panic!("{e}"));
    let flexstate::store::DatabaseUrl::Postgres(url) = url else {
        unreachable!()
    };
    (url, cluster)
}

fn node(url: &str, id: &str) -> Server {
    Server::start(url, &["--node-id", id, "--lease-s", LEASE_S])
}

/// The frames from the one holding seq `from` on (a cell resends from its last Ack).
fn frames_from(frames: &[proto::ClientFrame], from: u64) -> Vec<proto::ClientFrame> {
    let k = frames
        .iter()
        .position(|f| match &f.frame {
            Some(In::Samples(b)) => b.first_seq + b.samples.len() as u64 > from,
            _ => false,
        })
        .unwrap_or(frames.len());
    frames[k..].to_vec()
}

/// Resumes `run_id` through `s` after Ack `acked`, retrying while another node's lease
/// holds it (UNAVAILABLE with a RetryInfo delay). The stream, once Started.
async fn resume_when_free(s: &Server, run_id: &str, acked: u64) -> (OpenStream, u32) {
    let mut refusals = 0;
    loop {
        let st = open_stream(s).await;
        st.tx.send(resume_frame(run_id, acked)).await.unwrap();
        loop {
            if !st.received.lock().unwrap().run_id.is_empty() {
                return (st, refusals);
            }
            if st.ended() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let e = st.received.lock().unwrap().error.take().expect("an error");
        assert_eq!(e.code(), Code::Unavailable, "{e:?}");
        assert!(e.message().contains("lease"), "{}", e.message());
        let delay = e
            .get_details_retry_info()
            .and_then(|r| r.retry_delay)
            .expect("a retry delay");
        assert!(delay <= Duration::from_secs(1), "{delay:?}");
        refusals += 1;
        assert!(refusals < 50, "never free");
        tokio::time::sleep(delay).await;
    }
}

/// The run's stored samples: every seq of 0..N exactly once, in order.
async fn assert_stored_once(s: &Server, run_id: &str) {
    assert_n_stored_once(s, run_id, N).await;
}

/// The run's stored samples: every seq of 0..n exactly once, in order.
async fn assert_n_stored_once(s: &Server, run_id: &str, n: u64) {
    let (st, page) = get(s, &format!("/api/v1/runs/{run_id}/samples")).await;
    assert_eq!(st, 200, "{page}");
    let seqs: Vec<u64> = page["samples"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x["seq"].as_u64().unwrap())
        .collect();
    assert_eq!(seqs, (0..n).collect::<Vec<_>>(), "run {run_id}");
}

/// The cycle analysis without what depends on how the samples came (resends).
async fn cycles(s: &Server, run_id: &str) -> Value {
    let (st, mut c) = get(s, &format!("/api/v1/runs/{run_id}/cycles")).await;
    assert_eq!(st, 200, "{c}");
    if let Some(summary) = c["summary"].as_object_mut() {
        summary.remove("duplicates");
        summary.remove("run_id");
    }
    c
}

/// Eight robots stream through node A, which is killed (SIGKILL) mid-stream; each resumes
/// through node B once A's lease expired. Every sample either node acknowledged is stored
/// exactly once, every run finishes, and its cycle analysis equals that of an
/// uninterrupted run of the same samples.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_killed_nodes_runs_resume_on_another() {
    let (url, _cluster) = database().await;
    let a = node(&url, "node-a");
    let b = node(&url, "node-b");
    provision(&a).await;
    let (frames, layout) = cell_frames(N, 100);

    // The reference: the same samples, uninterrupted, through B.
    let mut all = vec![start_frame(layout.clone())];
    all.extend(frames.clone());
    all.push(finish_frame());
    let reference = exchange(&b, all).await;
    assert!(reference.error.is_none(), "{:?}", reference.error);
    let expected = cycles(&b, &reference.run_id).await;
    assert_eq!(expected["moves"].as_array().unwrap().len(), 4, "{expected}");

    // Eight robots through A, half their samples each.
    let half = frames_from(&frames, N / 2);
    let first_half = &frames[..frames.len() - half.len()];
    let mut streams = Vec::new();
    for _ in 0..8 {
        let st = open_stream(&a).await;
        st.tx.send(start_frame(layout.clone())).await.unwrap();
        for f in first_half {
            st.tx.send(f.clone()).await.unwrap();
        }
        streams.push(st);
    }
    for st in &streams {
        assert!(
            eventually(Duration::from_secs(60), || async {
                st.last_ack().is_some_and(|s| s >= N / 4)
            })
            .await,
            "acks from A"
        );
    }
    a.signal("KILL");
    let killed = Instant::now();
    let mut acked = Vec::new();
    for st in streams {
        let _ = st.done.await;
        let r = std::mem::take(&mut *st.received.lock().unwrap());
        acked.push((r.run_id, r.acks.iter().copied().max().unwrap()));
    }

    // All eight through B at once (the cells reconnect together), each from its last Ack.
    let resume = |run_id: String, last_ack: u64| {
        let (b, frames) = (&b, &frames);
        async move {
            let (st, refusals) = resume_when_free(b, &run_id, last_ack).await;
            for f in frames_from(frames, last_ack + 1) {
                st.tx.send(f).await.unwrap();
            }
            assert!(
                eventually(Duration::from_secs(30), || async {
                    !st.received.lock().unwrap().estimates.is_empty()
                })
                .await,
                "the first estimate from B"
            );
            let took = killed.elapsed();
            let r = st.finish().await;
            assert!(r.error.is_none(), "{run_id}: {:?}", r.error);
            assert!(r.summary.is_some());
            assert!(r.acks.iter().all(|s| *s >= last_ack));
            (took, refusals)
        }
    };
    let takeovers =
        futures_util::future::join_all(acked.iter().map(|(id, last)| resume(id.clone(), *last)))
            .await;
    eprintln!("takeover (kill → first estimate on B, refusals): {takeovers:?}");
    for (run_id, last_ack) in &acked {
        let (_, run) = get(&b, &format!("/api/v1/runs/{run_id}")).await;
        assert_eq!(run["status"], "finished", "{run}");
        assert_eq!(run["samples"].as_u64(), Some(N), "{run}");
        assert!(run["durable_seq"].as_u64().unwrap() >= *last_ack);
        assert_stored_once(&b, run_id).await;
        let mut got = cycles(&b, run_id).await;
        got["summary"]["run_id"] = Value::Null;
        let mut want = expected.clone();
        want["summary"]["run_id"] = Value::Null;
        assert_eq!(got, want, "run {run_id}");
    }
    b.stop();
}

/// Node A is paused (SIGSTOP) while it holds a run's lease; B takes the run over; A is
/// continued with samples and an event still unread in its socket. A's late writes are
/// refused (its stream ends FAILED_PRECONDITION) and nothing it sent after losing the
/// lease is stored: the run holds B's samples only.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_paused_node_cannot_write_after_losing_its_lease() {
    let (url, _cluster) = database().await;
    let a = node(&url, "node-a");
    let b = node(&url, "node-b");
    provision(&a).await;
    let (frames, layout) = cell_frames(N, 100);
    let cut = N / 2;
    let head = &frames[..frames.len() - frames_from(&frames, cut).len()];
    let st = open_stream(&a).await;
    st.tx.send(start_frame(layout.clone())).await.unwrap();
    for f in head {
        st.tx.send(f.clone()).await.unwrap();
    }
    assert!(
        eventually(Duration::from_secs(60), || async {
            st.last_ack() == Some(cut - 1)
        })
        .await,
        "A acknowledges the first half"
    );
    let run_id = st.received.lock().unwrap().run_id.clone();
    a.signal("STOP");
    // What A gets while paused: samples unlike the cell's, and a marker.
    let late = |seq: u64| proto::Sample {
        seq,
        t_ns: seq as i64 * 1_000_000,
        drive_position_m: 0.5,
        accelerations_m_s2: vec![42.0; layout.len()],
        ..Default::default()
    };
    st.tx
        .send(samples_frame(cut, (cut..cut + 300).map(late).collect()))
        .await
        .unwrap();
    st.tx
        .send(proto::ClientFrame {
            frame: Some(In::Event(proto::Event {
                seq: cut + 10,
                kind: Some(proto::event::Kind::Marker(proto::Marker {
                    text: "late from A".into(),
                })),
            })),
        })
        .await
        .unwrap();

    let (resumed, refusals) = resume_when_free(&b, &run_id, cut - 1).await;
    assert!(refusals >= 1, "B took the run before A's lease expired");
    let tail = frames_from(&frames, cut);
    let (first, rest) = tail.split_at(tail.len() / 2);
    for f in first {
        resumed.tx.send(f.clone()).await.unwrap();
    }
    let mid = match &first.last().unwrap().frame {
        Some(In::Samples(b)) => b.first_seq + b.samples.len() as u64 - 1,
        _ => first
            .iter()
            .rev()
            .find_map(|f| match &f.frame {
                Some(In::Samples(b)) => Some(b.first_seq + b.samples.len() as u64 - 1),
                _ => None,
            })
            .unwrap(),
    };
    assert!(
        eventually(Duration::from_secs(60), || async {
            resumed.last_ack() >= Some(mid)
        })
        .await,
        "B acknowledges"
    );

    // A wakes up, reads what it was sent, and tries to store it.
    a.signal("CONT");
    let _ = tokio::time::timeout(Duration::from_secs(20), st.done).await;
    let old = std::mem::take(&mut *st.received.lock().unwrap());
    let e = old.error.expect("A's stream ends with an error");
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    assert!(e.message().contains("taken over"), "{}", e.message());
    assert!(
        old.acks.iter().all(|s| *s < cut),
        "A acknowledged {:?}",
        old.acks
    );

    for f in rest {
        resumed.tx.send(f.clone()).await.unwrap();
    }
    let r = resumed.finish().await;
    assert!(r.error.is_none(), "{:?}", r.error);
    let (_, run) = get(&b, &format!("/api/v1/runs/{run_id}")).await;
    assert_eq!(run["status"], "finished", "{run}");
    assert_eq!(run["samples"].as_u64(), Some(N), "{run}");
    assert_stored_once(&b, &run_id).await;
    let (_, page) = get(
        &b,
        &format!(
            "/api/v1/runs/{run_id}/samples?from_seq={cut}&to_seq={}",
            cut + 299
        ),
    )
    .await;
    for x in page["samples"].as_array().unwrap() {
        assert!(
            x["accelerations_m_s2"]
                .as_array()
                .unwrap()
                .iter()
                .all(|v| v.as_f64() != Some(42.0)),
            "A's late sample stored: {x}"
        );
    }
    let (_, events) = get(&b, &format!("/api/v1/runs/{run_id}/events")).await;
    assert!(
        !events.to_string().contains("late from A"),
        "A's late event stored: {events}"
    );
    // A still serves (its other runs would go on); it holds nothing of this run.
    let (st, ready) = get(&a, "/readyz").await;
    assert_eq!(st, 200, "{ready}");
    assert_eq!(ready["node"], "node-a");
    assert_eq!(ready["database"], "postgres");
    a.stop();
    b.stop();
}

/// Two nodes race 100 conditional updates of one robot, both from the same revision each
/// round: exactly one wins (200), the other gets 412, and the revisions have no gaps.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn racing_updates_on_two_nodes_have_one_winner() {
    let (url, _cluster) = database().await;
    let a = node(&url, "node-a");
    let b = node(&url, "node-b");
    provision(&a).await;
    let client = reqwest::Client::new();
    let body = robot_json();
    for round in 1..=100u64 {
        let put = |s: &Server| {
            client
                .put(s.url("/api/v1/robots/flashman"))
                .header("if-match", format!("\"r{round}\""))
                .header("content-type", "application/json")
                .body(body.clone())
                .send()
        };
        let (ra, rb) = tokio::join!(put(&a), put(&b));
        let mut codes = [ra.unwrap().status().as_u16(), rb.unwrap().status().as_u16()];
        codes.sort();
        assert_eq!(codes, [200, 412], "round {round}");
    }
    let (_, robot) = get(&b, "/api/v1/robots/flashman").await;
    assert_eq!(robot["revision"], 101, "{robot}");
    for rev in 1..=101 {
        let (st, _) = get(&a, &format!("/api/v1/robots/flashman?revision={rev}")).await;
        assert_eq!(st, 200, "revision {rev}");
    }
    a.stop();
    b.stop();
}

/// What happens to the database mid-run.
#[derive(Debug, Clone, Copy)]
enum Outage {
    /// Stopped (every connection cut) for a while, then started again.
    Restart,
    /// Frozen (SIGSTOP) for 30 s: connections stay open and nothing answers.
    Freeze,
}

/// A run streams while the database goes away for longer than the failure timeout: the
/// stream ends UNAVAILABLE after that timeout naming the seq it is stored up to, `/readyz`
/// is 503 with the reason, the node is ready again by itself once the database is back,
/// nothing acknowledged is lost and the run resumes gap-free.
async fn a_store_outage_mid_run_loses_nothing_acknowledged(outage: Outage) {
    const SAMPLES: u64 = 6_000;
    let cluster = PgCluster::start(false).unwrap_or_else(|e| panic!("{e}"));
    let flexstate::store::DatabaseUrl::Postgres(url) = cluster.database().await.unwrap() else {
        unreachable!()
    };
    let name = format!("pg-{outage:?}").to_lowercase();
    let config = config_file(&name, "store_failure_timeout_s = 1.5\n");
    let s = Server::start(&url, &["--config", &config]);
    provision(&s).await;
    let (frames, layout) = cell_frames(SAMPLES, 20);
    let stream = open_stream(&s).await;
    stream.tx.send(start_frame(layout)).await.unwrap();
    for f in &frames[..100] {
        stream.tx.send(f.clone()).await.unwrap();
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    assert!(
        eventually(Duration::from_secs(5), || async {
            stream.last_ack() == Some(1_999)
        })
        .await
    );
    match outage {
        Outage::Restart => cluster.stop_server().unwrap(),
        Outage::Freeze => cluster.signal_server("STOP").unwrap(),
    }
    let down = Instant::now();
    // The cell keeps streaming until the server ends the stream.
    let mut sent = 100;
    while !stream.ended() && down.elapsed() < Duration::from_secs(20) {
        if sent < frames.len() {
            let _ = stream.tx.send(frames[sent].clone()).await;
            sent += 1;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert!(stream.ended(), "{outage:?}: the stream kept going");
    let ended_after = down.elapsed();
    assert!(
        ended_after < Duration::from_secs(9),
        "{outage:?}: ended after {ended_after:?}"
    );
    let (run_id, acked, error) = {
        let r = stream.received.lock().unwrap();
        (
            r.run_id.clone(),
            r.acks.iter().copied().max().unwrap(),
            r.error.clone(),
        )
    };
    let e = error.expect("ended with an error");
    assert_eq!(e.code(), Code::Unavailable, "{outage:?}: {e:?}");
    let named: u64 = e
        .message()
        .split("stored up to seq ")
        .nth(1)
        .and_then(|t| t.split(|c: char| !c.is_ascii_digit()).next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no durable seq named: {}", e.message()));
    assert!(named >= acked, "{named} < {acked}");
    // Not ready while the database is away, with the reason.
    let r = reqwest::get(s.url("/readyz")).await.unwrap();
    assert_eq!(r.status().as_u16(), 503);
    let body: Value = r.json().await.unwrap();
    let detail = body["detail"].as_str().unwrap().to_owned();
    assert!(
        detail.contains("store") || detail.contains("database"),
        "{body}"
    );

    match outage {
        Outage::Restart => {
            tokio::time::sleep(Duration::from_secs(1)).await;
            cluster.start_server().unwrap();
        }
        Outage::Freeze => {
            tokio::time::sleep(Duration::from_secs(30).saturating_sub(down.elapsed())).await;
            cluster.signal_server("CONT").unwrap();
        }
    }
    assert!(
        eventually(Duration::from_secs(20), || async {
            get(&s, "/readyz").await.0 == 200
        })
        .await,
        "{outage:?}: not ready again"
    );
    let path = format!("/api/v1/runs/{run_id}");
    assert!(
        eventually(Duration::from_secs(10), || async {
            get(&s, &path).await.1["status"] == "interrupted"
        })
        .await,
        "{:?}",
        get(&s, &path).await
    );
    // Everything acknowledged is stored, with no hole (a commit the frozen database held
    // may have landed when it woke, past the last Ack).
    let (_, run) = get(&s, &path).await;
    let durable = run["durable_seq"].as_u64().unwrap();
    assert!(durable >= acked, "{run}");
    assert_eq!(run["samples"].as_u64(), Some(durable + 1), "{run}");
    // The cell resumes from its last Ack and resends the rest: gap-free to the end.
    let mut rest = vec![resume_frame(&run_id, acked)];
    rest.extend(frames_from(&frames, acked + 1));
    rest.push(finish_frame());
    let r = exchange(&s, rest).await;
    assert!(r.error.is_none(), "{outage:?}: {:?}", r.error);
    assert_n_stored_once(&s, &run_id, SAMPLES).await;
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_restarted_mid_run_loses_nothing_acknowledged() {
    a_store_outage_mid_run_loses_nothing_acknowledged(Outage::Restart).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_frozen_mid_run_loses_nothing_acknowledged() {
    a_store_outage_mid_run_loses_nothing_acknowledged(Outage::Freeze).await;
}
