//! Black-box tests of the faults a demanding user (or an attacker) finds: seqs at the edge
//! of what the store keys, seq jumps, configs only a run would trip over, undecodable and
//! oversized frames, a failing disk, a client that stops reading at shutdown, connection
//! floods, expensive requests and oversized identifiers. Each starts the real server.

use std::time::Duration;

use flexstate::demo::DEMO_ROBOT_TOML;
use flexstate::grpc::proto;
use flexstate::grpc::proto::client_frame::Frame as In;
use serde_json::Value;
use tonic::Code;

mod common;
use common::*;

/// The highest seq the service accepts (2⁶²).
const MAX_SEQ: u64 = 1 << 62;

/// A sample at rest: `seq`, its time `k` ms into the run, three sensors.
fn rest_sample(seq: u64, k: i64) -> proto::Sample {
    proto::Sample {
        seq,
        t_ns: k * 1_000_000,
        drive_position_m: 0.0,
        accelerations_m_s2: vec![0.0; 3],
        setpoint_m: None,
        joint_angles_rad: Vec::new(),
    }
}

/// One frame of `n` samples at rest from `first_seq`, the first of them `k0` ms into the run.
fn rest_frame(first_seq: u64, k0: i64, n: u64) -> proto::ClientFrame {
    samples_frame(
        first_seq,
        (0..n)
            .map(|i| rest_sample(first_seq + i, k0 + i as i64))
            .collect(),
    )
}

fn layout() -> Vec<String> {
    ["cart", "mid", "tip"].map(String::from).to_vec()
}

/// Item 1: a seq the store cannot key is refused, naming the field and the bound; every
/// seq up to the bound is stored and acknowledged exactly.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn seqs_past_what_the_store_keys_are_refused_not_clamped() {
    let db = temp_db("faults-seq-bound");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    assert_eq!(cell_layout(), layout());

    // Across 2⁶³ − 1: refused before anything of the frame is used.
    let r = exchange(
        &s,
        vec![start_frame(layout()), rest_frame((1 << 63) - 50, 0, 150)],
    )
    .await;
    let e = r.error.expect("refused");
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert_eq!(field_of(&e), "samples.first_seq");
    assert!(
        e.message().contains(&MAX_SEQ.to_string()),
        "{}",
        e.message()
    );
    assert!(
        r.acks.iter().all(|a| *a == 0) || r.acks.is_empty(),
        "{:?}",
        r.acks
    );

    // Up to the bound: all 150 stored, acknowledged, and readable.
    let r = exchange(
        &s,
        vec![
            start_frame(layout()),
            rest_frame(MAX_SEQ - 149, 0, 100),
            rest_frame(MAX_SEQ - 49, 100, 50),
            finish_frame(),
        ],
    )
    .await;
    assert!(r.error.is_none(), "{:?}", r.error);
    assert_eq!(r.acks.last(), Some(&MAX_SEQ));
    let (_, run) = get(&s, &format!("/api/v1/runs/{}", r.run_id)).await;
    assert_eq!(run["samples"], 150);
    assert_eq!(run["durable_seq"].as_u64(), Some(MAX_SEQ));
    let (st, page) = get(&s, &format!("/api/v1/runs/{}/samples", r.run_id)).await;
    assert_eq!(st, 200, "{page}");
    assert_eq!(page["samples"].as_array().unwrap().len(), 150);

    // One past it, on an open run: refused, the run keeps what it had.
    let r = exchange(
        &s,
        vec![
            start_frame(layout()),
            rest_frame(MAX_SEQ - 9, 0, 10),
            rest_frame(MAX_SEQ + 1, 10, 1),
        ],
    )
    .await;
    let e = r.error.expect("refused");
    assert_eq!(field_of(&e), "samples.first_seq");
    assert_eq!(r.acks.last(), Some(&MAX_SEQ));
    s.stop();
}

fn cell_layout() -> Vec<String> {
    cell_frames(1, 1).1
}

fn count(v: &Value, key: &str) -> usize {
    v[key].as_array().map_or(0, Vec::len)
}

/// Item 2: samples on both sides of a seq jump inside what would be one chunk are all
/// reachable by seq, by time, as the whole run and as CSV.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_sample_across_a_seq_jump_is_reachable() {
    let db = temp_db("faults-seq-jump");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    let far = 1u64 << 61;
    let r = exchange(
        &s,
        vec![
            start_frame(layout()),
            rest_frame(1, 0, 50),
            rest_frame(1_000_000, 50, 50),
            rest_frame(far, 100, 50),
            finish_frame(),
        ],
    )
    .await;
    assert!(r.error.is_none(), "{:?}", r.error);
    assert_eq!(r.acks.last(), Some(&(far + 49)));
    let id = r.run_id;
    let rows = |q: String| {
        let s = &s;
        let id = id.clone();
        async move {
            let (st, v) = get(s, &format!("/api/v1/runs/{id}/samples?{q}")).await;
            assert_eq!(st, 200, "{q}: {v}");
            count(&v, "samples")
        }
    };
    assert_eq!(rows(String::new()).await, 150);
    assert_eq!(rows("from_seq=0&to_seq=60".into()).await, 50);
    assert_eq!(rows("from_seq=20&to_seq=999999".into()).await, 31);
    assert_eq!(rows("from_seq=999990&to_seq=1000100".into()).await, 50);
    assert_eq!(rows("from_seq=1000040&to_seq=1000060".into()).await, 10);
    assert_eq!(rows(format!("from_seq=1000049&to_seq={far}")).await, 2);
    // Seconds 40–60 ms of the client's clock straddle the first jump.
    assert_eq!(rows("from_t_ns=40000000&to_t_ns=59000000".into()).await, 20);
    let (st, v) = get(
        &s,
        &format!("/api/v1/runs/{id}/estimates?from_seq=40&to_seq=1000009"),
    )
    .await;
    assert_eq!(st, 200);
    assert_eq!(count(&v, "estimates"), 21);
    let csv = reqwest::get(s.url(&format!("/api/v1/runs/{id}/export.csv")))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert_eq!(csv.lines().count(), 151, "a header and 150 rows");
    s.stop();
}

fn start_with(f: impl FnOnce(&mut proto::Start)) -> proto::ClientFrame {
    let mut st = start_frame(layout());
    if let Some(In::Start(x)) = &mut st.frame {
        f(x);
    }
    st
}

/// POSTs a TOML body.
async fn post_toml(s: &Server, path: &str, body: &str) -> (u16, Value) {
    let r = post_as(s, path, "application/toml", body).await;
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

/// Items 3 and 4: a configuration that no run could open is refused where it is
/// configured (422 naming the key), never stored; non-finite numbers anywhere in TOML
/// included. What is accepted opens a run.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn configs_a_run_would_refuse_are_refused_when_posted() {
    let db = temp_db("faults-configs");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    let bank = "candidates = \"0.35..0.55:5\"\n";
    for (body, field) in [
        (
            format!("{bank}mode_weights = [nan, 1.0, 1.0]\n"),
            "mode_weights[0]",
        ),
        (
            format!("{bank}mode_weights = [1.0, inf, 1.0]\n"),
            "mode_weights[1]",
        ),
        (
            format!("{bank}[scheduling]\ninput_weight = nan\n"),
            "scheduling.input_weight",
        ),
        (
            format!("{bank}[scheduling]\ntip_acceleration_weight = -inf\n"),
            "scheduling.tip_acceleration_weight",
        ),
        (format!("{bank}hysteresis = 1e308\n"), "hysteresis"),
        (
            format!("{bank}low_gain_noise_factor = 0.5\n"),
            "low_gain_noise_factor",
        ),
        ("candidates = \"-1..1:5\"\n".to_owned(), "candidates"),
        ("candidates = \"0.1,20000\"\n".to_owned(), "candidates"),
        (
            "candidates = \"0..1e11:3\"\nparameter = \"belt_stiffness_n_m\"\n".to_owned(),
            "candidates",
        ),
        (
            format!("{bank}[scheduling]\ninput_weight = 0.0\n"),
            "scheduling.input_weight",
        ),
        (format!("{bank}moving_dwell_s = -1.0\n"), "moving_dwell_s"),
        (format!("{bank}input_std = 1e308\n"), "input_std"),
        (
            format!("{bank}low_gain_noise_factor = 1e300\n"),
            "low_gain_noise_factor",
        ),
        (
            format!("{bank}weight_sharpness = 1e300\n"),
            "weight_sharpness",
        ),
        (
            format!("{bank}[scheduling]\ndrive_position_weight = 1e300\n"),
            "scheduling.drive_position_weight",
        ),
        (
            format!("{bank}scoring = \"state_difference\"\nweight_exponent = 1e300\n"),
            "weight_exponent",
        ),
        (
            format!("{bank}scoring = \"bayesian\"\nfault_detection = true\n"),
            "fault_detection",
        ),
    ] {
        let (st, p) = post_toml(&s, "/api/v1/banks", &body).await;
        assert_eq!(st, 422, "{body}: {p}");
        assert_eq!(p["field"], field, "{body}: {p}");
    }
    let robot = DEMO_ROBOT_TOML.replace("width_m = 0.0381", "width_m = 5e-324");
    assert_ne!(robot, DEMO_ROBOT_TOML);
    let (st, p) = post_toml(&s, "/api/v1/robots", &robot).await;
    assert_eq!(st, 422, "{p}");
    assert_eq!(p["field"], "link.width_m", "{p}");
    let robot = DEMO_ROBOT_TOML.replace("density_kg_m3 = 2700.0", "density_kg_m3 = nan");
    let (st, p) = post_toml(&s, "/api/v1/robots", &robot).await;
    assert_eq!(st, 422, "{p}");
    // A PUT is validated the same way and changes nothing.
    let r = reqwest::Client::new()
        .put(s.url("/api/v1/banks/payload"))
        .header("content-type", "application/toml")
        .header("if-match", "*")
        .body(format!("{bank}hysteresis = 1e308\n"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 422);
    let (_, b) = get(&s, "/api/v1/banks/payload").await;
    assert_eq!(b["revision"], 1);
    // Nothing refused was stored; the accepted bank opens a run.
    let (_, banks) = get(&s, "/api/v1/banks").await;
    assert_eq!(count(&banks, "items"), 1, "{banks}");
    let r = exchange(
        &s,
        vec![start_frame(layout()), rest_frame(0, 0, 10), finish_frame()],
    )
    .await;
    assert!(r.error.is_none(), "{:?}", r.error);
    s.stop();
}

/// A codec that sends raw bytes as gRPC messages (what a broken or hostile client sends)
/// and reads `ServerFrame`s.
#[derive(Clone, Copy, Default)]
struct RawCodec;

struct RawEncoder;
struct FrameDecoder;

impl tonic::codec::Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(
        &mut self,
        item: Vec<u8>,
        dst: &mut tonic::codec::EncodeBuf<'_>,
    ) -> Result<(), tonic::Status> {
        bytes::BufMut::put_slice(dst, &item);
        Ok(())
    }
}

impl tonic::codec::Decoder for FrameDecoder {
    type Item = proto::ServerFrame;
    type Error = tonic::Status;
    fn decode(
        &mut self,
        buf: &mut tonic::codec::DecodeBuf<'_>,
    ) -> Result<Option<proto::ServerFrame>, tonic::Status> {
        prost::Message::decode(buf)
            .map(Some)
            .map_err(|e| tonic::Status::internal(e.to_string()))
    }
}

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = proto::ServerFrame;
    type Encoder = RawEncoder;
    type Decoder = FrameDecoder;
    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }
    fn decoder(&mut self) -> FrameDecoder {
        FrameDecoder
    }
}

/// Sends `messages` (raw bytes each) on one Run stream; the frames received and the status
/// the stream ended with (`None`: OK).
async fn raw_exchange(
    s: &Server,
    messages: Vec<Vec<u8>>,
) -> (Vec<proto::ServerFrame>, Option<tonic::Status>) {
    let channel = tonic::transport::Endpoint::from_shared(s.grpc.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut grpc = tonic::client::Grpc::new(channel).max_encoding_message_size(usize::MAX);
    grpc.ready().await.unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let sender = tokio::spawn(async move {
        for m in messages {
            if tx.send(m).await.is_err() {
                return;
            }
        }
        tx.closed().await;
    });
    let path =
        tonic::codegen::http::uri::PathAndQuery::from_static("/flexstate.v1.EstimationService/Run");
    let mut frames = Vec::new();
    let status = match grpc
        .streaming(
            tonic::Request::new(tokio_stream::wrappers::ReceiverStream::new(rx)),
            path,
            RawCodec,
        )
        .await
    {
        Err(e) => Some(e),
        Ok(resp) => {
            let mut stream = resp.into_inner();
            loop {
                match stream.message().await {
                    Ok(Some(f)) => frames.push(f),
                    Ok(None) => break None,
                    Err(e) => break Some(e),
                }
            }
        }
    };
    sender.abort();
    (frames, status)
}

fn encoded(f: &proto::ClientFrame) -> Vec<u8> {
    prost::Message::encode_to_vec(f)
}

/// Item 5: a frame that is not a `ClientFrame`, or one over the 4 MiB limit, ends the
/// stream with INVALID_ARGUMENT or RESOURCE_EXHAUSTED naming the frame, never with OK;
/// what came before it is stored and the run can be resumed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn undecodable_and_oversized_frames_end_the_stream_with_an_error() {
    let db = temp_db("faults-frames");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    let start = encoded(&start_frame(layout()));
    let good = encoded(&rest_frame(0, 0, 100));
    let mut flipped = encoded(&rest_frame(100, 100, 10));
    for b in flipped.iter_mut().step_by(7) {
        *b ^= 0xA5;
    }
    for (name, bad, code) in [
        ("garbage", vec![0xff; 64], Code::InvalidArgument),
        ("bit-flipped", flipped, Code::InvalidArgument),
        ("5 MB", vec![0u8; 5_000_000], Code::ResourceExhausted),
        ("100 MB", vec![0u8; 100_000_000], Code::ResourceExhausted),
    ] {
        let (frames, status) = raw_exchange(&s, vec![start.clone(), good.clone(), bad]).await;
        let e = status.unwrap_or_else(|| panic!("{name}: the stream ended OK"));
        assert_eq!(e.code(), code, "{name}: {e:?}");
        assert!(
            !frames
                .iter()
                .any(|f| matches!(f.frame, Some(proto::server_frame::Frame::Finished(_)))),
            "{name}"
        );
        let run_id = frames
            .iter()
            .find_map(|f| match &f.frame {
                Some(proto::server_frame::Frame::Started(st)) => Some(st.run_id.clone()),
                _ => None,
            })
            .expect("started");
        let (_, run) = get(&s, &format!("/api/v1/runs/{run_id}")).await;
        assert_eq!(run["samples"], 100, "{name}: {run}");
        assert_eq!(run["status"], "interrupted", "{name}: {run}");
    }
    // A stream the client closes without Finish is not OK either.
    let mut client =
        flexstate::grpc::proto::estimation_service_client::EstimationServiceClient::connect(
            s.grpc.clone(),
        )
        .await
        .unwrap();
    let frames = vec![start_frame(layout()), rest_frame(0, 0, 100)];
    let mut stream = client
        .run(tokio_stream::iter(frames))
        .await
        .unwrap()
        .into_inner();
    let end = loop {
        match stream.message().await {
            Ok(Some(_)) => {}
            Ok(None) => break None,
            Err(e) => break Some(e),
        }
    };
    assert_eq!(end.map(|e| e.code()), Some(Code::Cancelled));
    // Garbage as the very first frame, too.
    let (_, status) = raw_exchange(&s, vec![vec![0xff; 16]]).await;
    assert_eq!(status.map(|e| e.code()), Some(Code::InvalidArgument));
    s.stop();
}

/// Item 6: with the disk full, the streaming run ends UNAVAILABLE within the failure
/// timeout (acknowledged samples stored, nothing acknowledged that is not), `/readyz` is
/// 503 with the reason, new runs and writes are refused with UNAVAILABLE / 503 and
/// Retry-After; with space again the server recovers by itself and the run resumes
/// gap-free.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_ends_runs_unavailable_and_the_server_recovers() {
    let Some(disk) = SmallDisk::mount("full", 8) else {
        return;
    };
    let config = config_file("full-disk", "store_failure_timeout_s = 1.5\n");
    let s = Server::start(disk.dir.join("db.sqlite"), &["--config", &config]);
    provision(&s).await;
    let stream = open_stream(&s).await;
    stream.tx.send(start_frame(layout())).await.unwrap();
    let mut next = 0u64;
    let mut send = |n: u64| {
        let f = rest_frame(next, next as i64, n);
        next += n;
        f
    };
    for _ in 0..50 {
        stream.tx.send(send(10)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert!(
        eventually(Duration::from_secs(5), || async {
            stream.last_ack() == Some(499)
        })
        .await,
        "acks before the disk fills: {:?}",
        stream.last_ack()
    );
    disk.fill();
    let filled = tokio::time::Instant::now();
    // The client keeps streaming; the server must end the stream, not swallow samples.
    while !stream.ended() && filled.elapsed() < Duration::from_secs(15) {
        let _ = stream.tx.send(send(10)).await;
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert!(stream.ended(), "the stream kept going on a full disk");
    assert!(
        filled.elapsed() < Duration::from_secs(8),
        "{:?}",
        filled.elapsed()
    );
    let (run_id, last_ack, error) = {
        let r = stream.received.lock().unwrap();
        (
            r.run_id.clone(),
            r.acks.iter().copied().max(),
            r.error.clone(),
        )
    };
    let e = error.expect("ended with an error");
    assert_eq!(e.code(), Code::Unavailable, "{e:?}");
    assert!(
        !e.message().contains("disk is full"),
        "no database text: {}",
        e.message()
    );

    // Refused while failing, with the reason and when to retry.
    let r = reqwest::get(s.url("/readyz")).await.unwrap();
    assert_eq!(r.status().as_u16(), 503);
    assert!(r.headers().contains_key("retry-after"));
    let body: Value = r.json().await.unwrap();
    assert!(body["detail"].as_str().unwrap().contains("store"), "{body}");
    let r = post_as(
        &s,
        "/api/v1/robots?id=another",
        "application/json",
        &robot_json(),
    )
    .await;
    assert_eq!(r.status().as_u16(), 503);
    assert!(r.headers().contains_key("retry-after"));
    let r = exchange(&s, vec![start_frame(layout())]).await;
    assert_eq!(r.error.map(|e| e.code()), Some(Code::Unavailable));

    // Space again: ready by itself, the run marked interrupted, stored up to its last Ack.
    disk.free();
    assert!(
        eventually(Duration::from_secs(10), || async {
            get(&s, "/readyz").await.0 == 200
        })
        .await,
        "not ready again"
    );
    assert!(
        eventually(Duration::from_secs(5), || async {
            get(&s, &format!("/api/v1/runs/{run_id}")).await.1["status"] == "interrupted"
        })
        .await
    );
    let (_, run) = get(&s, &format!("/api/v1/runs/{run_id}")).await;
    assert_eq!(run["durable_seq"].as_u64(), last_ack, "{run}");
    assert_eq!(run["samples"].as_u64(), last_ack.map(|a| a + 1), "{run}");
    // Resume and resend everything after the last Ack: gap-free to the end.
    let acked = last_ack.unwrap();
    let mut frames = vec![resume_frame(&run_id, acked)];
    frames.push(rest_frame(acked + 1, (acked + 1) as i64, next - acked - 1));
    frames.push(finish_frame());
    let r = exchange(&s, frames).await;
    assert!(r.error.is_none(), "{:?}", r.error);
    let (_, run) = get(&s, &format!("/api/v1/runs/{run_id}")).await;
    assert_eq!(run["samples"].as_u64(), Some(next), "{run}");
    assert_eq!(run["status"], "finished");
    s.stop();
}

/// Item 7: SIGTERM with one client that stopped reading: past the shutdown deadline the
/// process exits 0, every run is marked interrupted (none left open for the next start to
/// recover) and each holds exactly what it acknowledged.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_does_not_wait_forever_on_a_client_that_stopped_reading() {
    let db = temp_db("faults-stalled-shutdown");
    let config = config_file("stalled-shutdown", "shutdown_deadline_s = 2.0\n");
    let mut s = Server::start(&db, &["--config", &config]);
    provision(&s).await;
    // A client that reads.
    let reading = open_stream(&s).await;
    reading.tx.send(start_frame(layout())).await.unwrap();
    reading.tx.send(rest_frame(0, 0, 100)).await.unwrap();
    // A client that sends and never reads its stream.
    let mut client =
        flexstate::grpc::proto::estimation_service_client::EstimationServiceClient::connect(
            s.grpc.clone(),
        )
        .await
        .unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    let stalled = start_with(|st| st.label = "stalled".into());
    tx.send(stalled).await.unwrap();
    let feeder = tokio::spawn(async move {
        for k in 0..1000u64 {
            if tx
                .send(rest_frame(k * 100, (k * 100) as i64, 100))
                .await
                .is_err()
            {
                return;
            }
        }
        tx.closed().await;
    });
    let _unread = client
        .run(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap();
    assert!(
        eventually(Duration::from_secs(10), || async {
            get(&s, "/api/v1/runs?label=stalled").await.1["items"][0]["durable_seq"]
                .as_u64()
                .is_some_and(|d| d >= 60_000)
        })
        .await,
        "the stalled client's samples are not being stored"
    );
    let pid = s.child.id().to_string();
    let t = std::time::Instant::now();
    std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap();
    // Until the streams are closed, HTTP still answers: not ready.
    let mut saw_not_ready = false;
    let status = loop {
        if let Some(st) = s.child.try_wait().unwrap() {
            break st;
        }
        if !saw_not_ready && let Ok(r) = reqwest::get(s.url("/readyz")).await {
            saw_not_ready = r.status().as_u16() == 503;
        }
        assert!(t.elapsed() < Duration::from_secs(12), "serve did not exit");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert!(status.success(), "serve exited with {status}");
    assert!(t.elapsed() < Duration::from_secs(7), "{:?}", t.elapsed());
    assert!(
        saw_not_ready,
        "/readyz was never seen answering 503 during the shutdown"
    );
    feeder.abort();
    drop(reading);
    let s = Server::start(&db, &[]);
    assert!(s.line.contains("recovered_runs=0"), "{}", s.line);
    let (_, runs) = get(&s, "/api/v1/runs").await;
    let runs = runs["items"].as_array().unwrap().clone();
    assert_eq!(runs.len(), 2);
    for run in runs {
        assert_eq!(run["status"], "interrupted", "{run}");
        assert_eq!(
            run["samples"].as_u64(),
            run["durable_seq"].as_u64().map(|d| d + 1),
            "{run}"
        );
    }
    s.stop();
}

/// The §6.4.1 scenario on the stored robot, with one bank of `candidates` and its moves
/// repeated `repeat` times.
fn long_scenario(candidates: usize, repeat: u32) -> String {
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("examples/scenarios/bank-payload.toml"),
    )
    .unwrap();
    let mut v: Value = serde_json::to_value(toml::from_str::<toml::Value>(&text).unwrap()).unwrap();
    v["robot"] = "flashman".into();
    v["motion"]["repeat"] = repeat.into();
    v["estimators"] = serde_json::json!([{
        "name": "bank",
        "observer": "bank",
        "bank": {"candidates": format!("0.2..0.3:{candidates}")},
    }]);
    v.to_string()
}

/// CPU seconds the process has used (utime + stime).
fn cpu_s(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    let fields: Vec<&str> = stat
        .rsplit(')')
        .next()
        .unwrap()
        .split_whitespace()
        .collect();
    // After the command: state is field 3; utime and stime are fields 14 and 15.
    let ticks: f64 = fields[11].parse::<f64>().unwrap() + fields[12].parse::<f64>().unwrap();
    ticks / 100.0
}

/// Item 9: a simulation honours the server's model cap and a work budget, at most the
/// configured number run at once (503 with Retry-After past it), and one whose client went
/// away stops computing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn expensive_requests_are_bounded_and_cancelled_with_their_client() {
    let db = temp_db("faults-expensive");
    let config = config_file(
        "expensive",
        "max_expensive_requests = 1\nmax_simulation_work = 2e8\n",
    );
    let s = Server::start(&db, &["--config", &config, "--max-models", "3000"]);
    provision(&s).await;
    // Over the model cap, and over the work budget.
    let (st, p) = post(&s, "/api/v1/simulations", &long_scenario(5000, 1)).await;
    assert_eq!(st, 413, "{p}");
    assert_eq!(
        p["detail"].as_str().unwrap().split(':').next(),
        Some("estimators[0].bank.candidates"),
        "{p}"
    );
    let (st, p) = post(&s, "/api/v1/simulations", &long_scenario(2500, 30)).await;
    assert_eq!(st, 413, "{p}");
    assert!(p["detail"].as_str().unwrap().starts_with("scenario"), "{p}");
    // A long one (about 1.8e8 model-steps, several seconds) whose client gives up after
    // one and a half.
    let body = long_scenario(1500, 28);
    let impatient = reqwest::Client::builder()
        .timeout(Duration::from_millis(1500))
        .build()
        .unwrap();
    let url = s.url("/api/v1/simulations");
    let first = {
        let (c, u, b) = (impatient.clone(), url.clone(), body.clone());
        tokio::spawn(async move {
            c.post(u)
                .header("content-type", "application/json")
                .body(b)
                .send()
                .await
        })
    };
    tokio::time::sleep(Duration::from_millis(500)).await;
    let r = post_as(&s, "/api/v1/simulations", "application/json", &body).await;
    assert_eq!(r.status().as_u16(), 503, "a second one at once is refused");
    assert!(r.headers().contains_key("retry-after"));
    assert!(first.await.unwrap().is_err(), "the first client timed out");
    // Its work stops: the server is idle within a second or so.
    let pid = s.child.id();
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let before = cpu_s(pid);
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let used = cpu_s(pid) - before;
    assert!(
        used < 0.3,
        "the server kept computing: {used:.2} CPU s in 1 s"
    );
    // And its permit is back.
    let (st, p) = post(&s, "/api/v1/simulations", &long_scenario(5, 1)).await;
    assert_eq!(st, 200, "{p}");
    s.stop();
}

/// Resident memory of the process, MB.
fn rss_mb(pid: u32) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kb: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap();
    kb / 1024.0
}

/// Whether the server closed `c` (EOF or a reset, after whatever it wrote), rather than
/// leaving it open.
fn closed_by_server(mut c: &std::net::TcpStream) -> bool {
    use std::io::Read;
    c.set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let mut b = [0u8; 1024];
    loop {
        match c.read(&mut b) {
            Ok(0) => return true,
            Ok(_) => continue,
            Err(e) => {
                return !matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                );
            }
        }
    }
}

fn open_fds(pid: u32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/fd"))
        .unwrap()
        .count()
}

async fn grpc_serving(s: &Server) -> bool {
    let Ok(channel) = tonic::transport::Endpoint::from_shared(s.grpc.clone())
        .unwrap()
        .connect_timeout(Duration::from_secs(2))
        .connect()
        .await
    else {
        return false;
    };
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .is_ok_and(|r| {
            r.into_inner().status
                == tonic_health::pb::health_check_response::ServingStatus::Serving as i32
        })
}

/// Item 8: a flood of half-open HTTP connections takes at most the listener's connection
/// limit (the rest are closed at once), never the descriptors the gRPC listener needs; the
/// server closes each one whose request head does not arrive within the header-read
/// timeout (and an idle keep-alive connection likewise); afterwards `/healthz` answers
/// and the memory the connections held is returned.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_connection_flood_is_bounded_timed_out_and_forgotten() {
    use std::io::{Read, Write};
    let _ = rlimit::increase_nofile_limit(u64::MAX);
    let db = temp_db("faults-flood");
    let config = config_file(
        "flood",
        // One address may take every slot here (the per-address cap is tested in
        // tests/hardening.rs).
        "max_http_connections = 1000\nmax_connections_per_address = 2000\nheader_read_timeout_s = 4.0\n",
    );
    let s = Server::start(&db, &["--config", &config]);
    provision(&s).await;
    let pid = s.child.id();
    let addr = s.http.trim_start_matches("http://").to_owned();
    for _ in 0..20 {
        assert_eq!(get(&s, "/healthz").await.0, 200);
    }
    let (rss0, fds0) = (rss_mb(pid), open_fds(pid));
    // 1 500 sockets that start a request head and never finish it.
    let flood: Vec<std::net::TcpStream> = (0..1500)
        .filter_map(|_| {
            let mut c = std::net::TcpStream::connect(&addr).ok()?;
            let _ = c.write_all(b"GET /healthz HTTP/1.1\r\nHost: flood\r\n");
            Some(c)
        })
        .collect();
    assert!(flood.len() > 1000, "{} connected", flood.len());
    let flooded = tokio::time::Instant::now();
    // Measured once the server has accepted what its limit takes (or a second passed).
    eventually(Duration::from_secs(1), || async {
        open_fds(pid) >= fds0 + 990
    })
    .await;
    let (rss1, fds1) = (rss_mb(pid), open_fds(pid));
    assert!(fds1 <= fds0 + 1000 + 20, "{fds0} → {fds1} descriptors");
    assert!(grpc_serving(&s).await, "gRPC refused during an HTTP flood");
    // Sockets on the gRPC port that never send their preface.
    let grpc_addr = s.grpc.trim_start_matches("http://").to_owned();
    let muted = tokio::time::Instant::now();
    let mute: Vec<std::net::TcpStream> = (0..50)
        .map(|_| std::net::TcpStream::connect(&grpc_addr).unwrap())
        .collect();
    // The server closes them once their head is overdue.
    tokio::time::sleep(Duration::from_millis(4500).saturating_sub(flooded.elapsed())).await;
    let closed = flood
        .iter()
        .take(50)
        .filter(|c| closed_by_server(c))
        .count();
    assert_eq!(
        closed, 50,
        "connections left open past the header-read timeout"
    );
    // Timed from their own start: on a loaded machine they open a second or more after the
    // flood.
    tokio::time::sleep(Duration::from_millis(4500).saturating_sub(muted.elapsed())).await;
    let closed = mute.iter().filter(|c| closed_by_server(c)).count();
    assert_eq!(closed, 50, "silent gRPC connections left open");
    drop(mute);
    drop(flood);
    assert!(
        eventually(Duration::from_secs(5), || async {
            get(&s, "/healthz").await.0 == 200
        })
        .await
    );
    // A keep-alive connection left idle is closed after the same timeout.
    let mut idle = std::net::TcpStream::connect(&addr).unwrap();
    idle.write_all(b"GET /healthz HTTP/1.1\r\nHost: idle\r\n\r\n")
        .unwrap();
    idle.set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let mut b = [0u8; 1024];
    assert!(idle.read(&mut b).unwrap() > 0);
    let t = std::time::Instant::now();
    let closed = match idle.read(&mut b) {
        Ok(n) => n == 0,
        Err(e) => !matches!(
            e.kind(),
            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
        ),
    };
    assert!(closed, "the idle connection was not closed by the server");
    assert!(t.elapsed() < Duration::from_secs(6), "{:?}", t.elapsed());
    // The allocator gives pages back after a delay, on its next activity.
    for _ in 0..20 {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let _ = get(&s, "/healthz").await;
    }
    let (rss2, fds2) = (rss_mb(pid), open_fds(pid));
    eprintln!(
        "flood: RSS {rss0:.1} → {rss1:.1} → {rss2:.1} MB, descriptors {fds0} → {fds1} → {fds2}"
    );
    assert!(
        fds2 <= fds0 + 5,
        "{fds0} → {fds2} descriptors after the flood"
    );
    assert!(
        rss2 <= rss0 + 0.25 * (rss1 - rss0).max(0.0) + 2.0,
        "RSS {rss0:.1} → {rss1:.1} → {rss2:.1} MB: the flood's memory was not returned"
    );
    s.stop();
}

/// Item 10: identifiers and layouts are bounded where they come in, and an error never
/// echoes more than a bounded part of what the client sent, so it always reaches the
/// client as the precise status.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_identifiers_get_precise_bounded_errors() {
    let db = temp_db("faults-echo");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    let huge = "r".repeat(100_000);
    for (frame, field) in [
        (
            start_with(|st| st.robot_id = huge.clone()),
            "start.robot_id",
        ),
        (start_with(|st| st.bank_id = huge.clone()), "start.bank_id"),
        (resume_frame(&"x".repeat(1 << 20), 0), "resume.run_id"),
        (
            start_with(|st| st.sensor_layout = vec!["tip".into(); 100_000]),
            "start.sensor_layout",
        ),
        (
            start_with(|st| st.sensor_layout = vec![huge.clone(), "mid".into(), "tip".into()]),
            "start.sensor_layout",
        ),
    ] {
        let r = exchange(&s, vec![frame]).await;
        let e = r.error.expect("refused");
        assert_eq!(e.code(), Code::InvalidArgument, "{field}: {e:?}");
        assert_eq!(field_of(&e), field);
        assert!(
            e.message().len() < 4096,
            "{field}: {} bytes echoed",
            e.message().len()
        );
    }
    // Within the bound but unknown: NOT_FOUND.
    let r = exchange(&s, vec![start_with(|st| st.robot_id = "q".repeat(128))]).await;
    assert_eq!(r.error.map(|e| e.code()), Some(Code::NotFound));
    // REST: a long path is a bounded 404, a URI past 8 KiB a 414, both problem+json.
    let r = reqwest::get(s.url(&format!("/api/v1/robots/{}", "r".repeat(4000))))
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 404);
    let p: Value = r.json().await.unwrap();
    assert!(p["detail"].as_str().unwrap().len() < 2100, "{p}");
    let r = reqwest::get(s.url(&format!("/api/v1/robots/{}", "r".repeat(20_000))))
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 414);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let p: Value = r.json().await.unwrap();
    assert_eq!(p["status"], 414, "{p}");
    s.stop();
}

/// The small ones: a database that cannot be opened stops `serve` with an error that
/// names its path.
#[test]
fn start_up_errors_name_the_database() {
    let dir = std::env::temp_dir().join(format!("flexstate-startup-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let not_a_db = dir.join("notes.txt");
    std::fs::write(&not_a_db, "not the pages you are looking for\n".repeat(200)).unwrap();
    let blocked = dir.join("a-file").join("db.sqlite");
    std::fs::write(dir.join("a-file"), "").unwrap();
    for db in [not_a_db, blocked] {
        let out = serve_command(&db).output().unwrap();
        assert_eq!(out.status.code(), Some(1));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(&db.display().to_string()), "{err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Absurd settings stop `serve` at start with exit code 1 and a message naming the key,
/// before anything listens.
#[test]
fn absurd_settings_are_refused_at_start_naming_the_key() {
    let db = temp_db("absurd-settings");
    for (key, text) in [
        ("grpc_shards", "grpc_shards = 0\n"),
        ("heavy_step_us", "heavy_step_us = -1.0\n"),
        ("heavy_step_us", "heavy_step_us = nan\n"),
        ("idle_timeout_s", "idle_timeout_s = 0.0\n"),
        ("max_simulation_work", "max_simulation_work = 0.5\n"),
        ("max_grpc_connections", "max_grpc_connections = 0\n"),
    ] {
        let config = config_file(&format!("absurd-{key}"), text);
        let out = serve_command(&db)
            .args(["--config", &config])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{text}: {err}");
        assert!(err.contains(key), "{text}: {err}");
        assert!(
            !String::from_utf8_lossy(&out.stdout).contains("listening"),
            "{text}: serve started"
        );
        let _ = std::fs::remove_file(&config);
    }
    let _ = std::fs::remove_dir_all(db.parent().unwrap());
}
