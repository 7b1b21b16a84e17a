//! Black-box tests of the service: the real `flexstate serve` binary on random ports with a
//! temporary database, driven by a real tonic client (gRPC) and reqwest (REST), as a cell
//! and an engineer would.

use std::path::Path;
use std::process::Command;

use flexstate::demo::DEMO_ROBOT_TOML;
use flexstate::grpc::proto;
use flexstate::grpc::proto::client_frame::Frame as In;
use flexstate::grpc::proto::estimation_service_client::EstimationServiceClient;
use flexstate::grpc::proto::server_frame::Frame as Out;
use serde_json::{Value, json};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;

mod common;
use common::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_streamed_run_is_stored_analysed_and_survives_a_restart() {
    let db = temp_db("roundtrip");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    // 10 s of the Table 13 cycle: three moves, the pick at 3.4 s.
    let (mut frames, layout) = cell_frames(10_000, 25);
    let mut all = vec![start_frame(layout.clone())];
    all.append(&mut frames);
    all.push(proto::ClientFrame {
        frame: Some(In::Event(proto::Event {
            seq: 9_999,
            kind: Some(proto::event::Kind::Marker(proto::Marker {
                text: "end of test".into(),
            })),
        })),
    });
    all.push(finish_frame());
    let got = exchange(&s, all).await;
    assert!(got.error.is_none(), "{:?}", got.error);
    // A client that reads more slowly than it sends gets the latest estimates (the oldest
    // unsent ones coalesce away); the store has them all (checked below).
    assert!(got.estimates.len() <= 10_000 && got.estimates.len() >= 2_000);
    assert!(got.estimates.windows(2).all(|w| w[1].seq > w[0].seq));
    assert_eq!(got.estimates.last().map(|e| e.seq), Some(9_999));
    assert_eq!(
        got.acks.last(),
        Some(&9_999),
        "final ack covers every sample"
    );
    assert!(got.acks.windows(2).all(|w| w[1] >= w[0]));
    let summary = got.summary.expect("Finished");
    assert_eq!(summary.samples, 10_000);
    // Moves start at 0, 3.16, 6.33 and 9.49 s; the fourth is cut off by the end.
    assert_eq!(summary.moves, 4);
    // The bank identifies the gripper (0.35 kg candidate) before the pick and the
    // gripper + part (0.50 kg) after it (thesis Table 13 sequence).
    let (_, stored) = get(&s, &format!("/api/v1/runs/{}/estimates", got.run_id)).await;
    let stored = stored["estimates"].as_array().unwrap().clone();
    assert_eq!(stored.len(), 10_000);
    let at = |seq: usize| stored[seq]["payload_kg"].as_f64().unwrap();
    assert!((at(3_000) - 0.35).abs() < 1e-9, "{}", at(3_000));
    assert!((at(9_999) - 0.50).abs() < 1e-9, "{}", at(9_999));
    for e in &got.estimates {
        assert_eq!(
            Some(e.payload_kg),
            stored[e.seq as usize]["payload_kg"].as_f64()
        );
    }
    for e in &got.estimates {
        assert!(e.state.iter().all(|v| v.is_finite()) && e.command_m.is_finite());
        assert_eq!(e.state.len(), 6);
    }

    // Read it back over REST.
    let run = format!("/api/v1/runs/{}", got.run_id);
    let (st, r) = get(&s, &run).await;
    assert_eq!(st, 200);
    assert_eq!(r["status"], "finished");
    assert_eq!(r["samples"], 10_000);
    assert_eq!(r["durable_seq"], 9_999);
    assert_eq!(r["robot_revision"], 1);
    let (_, smp) = get(&s, &format!("{run}/samples?from_seq=100&to_seq=199")).await;
    let smp = smp["samples"].as_array().unwrap();
    assert_eq!(smp.len(), 100);
    assert_eq!(smp[0]["seq"], 100);
    assert_eq!(smp[0]["accelerations_m_s2"].as_array().unwrap().len(), 3);
    let (_, est) = get(&s, &format!("{run}/estimates?every=1000")).await;
    let est = est["estimates"].as_array().unwrap();
    assert_eq!(est.len(), 10);
    assert_eq!(est[3]["seq"], 3_000);
    assert_eq!(est[3]["payload_kg"].as_f64(), Some(at(3_000)));
    let (_, ev) = get(&s, &format!("{run}/events")).await;
    let kinds: Vec<&str> = ev
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["kind"].as_str().unwrap())
        .collect();
    assert_eq!(kinds, ["pick", "marker"]);
    let (_, cy) = get(&s, &format!("{run}/cycles")).await;
    let moves = cy["moves"].as_array().unwrap();
    assert_eq!(moves.len(), 4);
    assert!((moves[0]["to_m"].as_f64().unwrap() - 0.2).abs() < 1e-9);
    assert!((moves[1]["to_m"].as_f64().unwrap() - 0.4).abs() < 1e-9);
    // 0.2 m at 3 m/s and 30 m/s²: 2·√(0.2/30) = 0.163 s of motion (to a sample).
    assert!((moves[0]["motion_time_s"].as_f64().unwrap() - 0.163).abs() < 0.003);
    assert!((moves[1]["payload_at_end_kg"].as_f64().unwrap() - 0.50).abs() < 1e-9);
    let csv = reqwest::get(s.url(&format!("{run}/export.csv")))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert_eq!(csv.lines().count(), 10_001);
    let every = reqwest::get(s.url(&format!("{run}/export.csv?every=1000&from_seq=5")))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let seqs: Vec<&str> = every
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap())
        .collect();
    assert_eq!(
        seqs,
        [
            "5", "1005", "2005", "3005", "4005", "5005", "6005", "7005", "8005", "9005"
        ]
    );
    assert!(csv.starts_with("seq,t_ns,drive_position_m,setpoint_m,acc_cart_m_s2"));
    // By time on the client's clock (t_ns = seq ms here): bounds are inclusive, a bound
    // between samples rounds inwards, and a range past the end is empty, not an error.
    let (st, smp) = get(
        &s,
        &format!("{run}/samples?from_t_ns=2500000000&to_t_ns=2600000000"),
    )
    .await;
    assert_eq!(st, 200);
    let smp = smp["samples"].as_array().unwrap();
    assert_eq!(smp.len(), 101);
    assert_eq!(
        (smp[0]["seq"].as_u64(), smp[100]["seq"].as_u64()),
        (Some(2500), Some(2600))
    );
    let (_, est) = get(
        &s,
        &format!("{run}/estimates?from_t_ns=2500500000&to_t_ns=2600999999&every=50"),
    )
    .await;
    let seqs: Vec<u64> = est["estimates"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["seq"].as_u64().unwrap())
        .collect();
    assert_eq!(seqs, [2501, 2551]);
    let (_, est) = get(&s, &format!("{run}/estimates?from_t_ns=20000000000")).await;
    assert_eq!(est["estimates"].as_array().unwrap().len(), 0);
    let tail = reqwest::get(s.url(&format!("{run}/export.csv?from_t_ns=9998000000")))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert_eq!(tail.lines().count(), 3);
    let (st, p) = get(&s, &format!("{run}/samples?from_seq=3&to_t_ns=9")).await;
    assert_eq!(st, 422);
    assert!(p["detail"].as_str().unwrap().contains("not both"), "{p}");
    let (st, _) = get(&s, &format!("{run}/samples?from_t_ns=9&to_t_ns=8")).await;
    assert_eq!(st, 422);
    // Seqs past i64::MAX (what the store holds, and what /openapi.json documents) are refused.
    let (st, p) = get(&s, &format!("{run}/samples?to_seq=9223372036854775808")).await;
    assert_eq!((st, p["field"].as_str()), (422, Some("to_seq")), "{p}");
    let (st, list) = get(&s, "/api/v1/runs?robot_id=flashman&status=finished").await;
    assert_eq!(st, 200);
    assert_eq!(list["items"].as_array().unwrap().len(), 1);

    // Restart on the same database: everything acknowledged is still there.
    s.stop();
    let s = Server::start(&db, &[]);
    let (_, r2) = get(&s, &run).await;
    assert_eq!(r2["samples"], 10_000);
    assert_eq!(r2["status"], "finished");
    let (_, smp2) = get(&s, &format!("{run}/samples?from_seq=9990")).await;
    assert_eq!(smp2["samples"].as_array().unwrap().len(), 10);
    s.stop();
}

fn marker(seq: u64, text: &str) -> proto::ClientFrame {
    proto::ClientFrame {
        frame: Some(In::Event(proto::Event {
            seq,
            kind: Some(proto::event::Kind::Marker(proto::Marker {
                text: text.into(),
            })),
        })),
    }
}

/// The same cycle streamed twice: on the motion alone it has four moves; with `move` marks
/// at the first and third, two moves of two motions each, and other markers change nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn move_marks_segment_the_cycle_analysis() {
    let db = temp_db("marks");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    let stream = |events: Vec<proto::ClientFrame>| {
        let (mut frames, layout) = cell_frames(10_000, 25);
        let mut all = vec![start_frame(layout)];
        all.extend(events);
        all.append(&mut frames);
        all.push(finish_frame());
        all
    };
    let plain = exchange(&s, stream(vec![marker(0, "moved the fixture")])).await;
    assert!(plain.error.is_none(), "{:?}", plain.error);
    let (_, a) = get(&s, &format!("/api/v1/runs/{}/cycles", plain.run_id)).await;
    assert_eq!(a["summary"]["segmented_by"], "motion");
    let a = a["moves"].as_array().unwrap().clone();
    assert_eq!(a.len(), 4);
    let seq = |m: &Value, k: &str| m[k].as_u64().unwrap();
    let marks = vec![
        marker(seq(&a[0], "start_seq"), "move"),
        marker(seq(&a[2], "start_seq"), "move:station-2"),
        marker(seq(&a[1], "start_seq"), "movement"),
    ];
    let marked = exchange(&s, stream(marks)).await;
    assert!(marked.error.is_none(), "{:?}", marked.error);
    let (_, b) = get(&s, &format!("/api/v1/runs/{}/cycles", marked.run_id)).await;
    assert_eq!(b["summary"]["segmented_by"], "marks");
    assert_eq!(b["summary"]["moves"], 2);
    let b = b["moves"].as_array().unwrap();
    assert_eq!(b.len(), 2);
    for (mv, (first, last)) in b.iter().zip([(&a[0], &a[1]), (&a[2], &a[3])]) {
        assert_eq!(seq(mv, "start_seq"), seq(first, "start_seq"));
        assert_eq!(seq(mv, "end_seq"), seq(last, "end_seq"));
        assert_eq!(mv["to_m"], last["to_m"]);
        assert_eq!(mv["settle_time_s"], last["settle_time_s"]);
        assert_eq!(mv["payload_at_end_kg"], last["payload_at_end_kg"]);
    }
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_frames_get_the_documented_status_and_keep_earlier_data() {
    let db = temp_db("bad-frames");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    let (frames, layout) = cell_frames(300, 100);
    let good = |i: usize| frames[i].clone();
    let sample_at = |seq: u64, acc: Vec<f64>| proto::Sample {
        seq,
        t_ns: seq as i64 * 1_000_000,
        drive_position_m: 0.0,
        accelerations_m_s2: acc,
        setpoint_m: None,
        joint_angles_rad: Vec::new(),
    };

    // Samples before Start.
    let r = exchange(&s, vec![good(0)]).await;
    assert_eq!(r.error.as_ref().unwrap().code(), Code::FailedPrecondition);

    // Unknown robot.
    let mut st = start_frame(layout.clone());
    if let Some(In::Start(x)) = &mut st.frame {
        x.robot_id = "nope".into();
    }
    let r = exchange(&s, vec![st]).await;
    assert_eq!(r.error.as_ref().unwrap().code(), Code::NotFound);

    // Wrong sensor layout.
    let r = exchange(&s, vec![start_frame(vec!["tip".into(), "cart".into()])]).await;
    let e = r.error.unwrap();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert_eq!(field_of(&e), "start.sensor_layout");

    // A NaN drive position after 200 good samples (a NaN reading is a sensor glitch,
    // stepped without, not a refusal): the error names the field, and the 200 are stored.
    let mut nan = vec![start_frame(layout.clone()), good(0), good(1)];
    let mut bad = sample_at(200, vec![0.0; 3]);
    bad.drive_position_m = f64::NAN;
    nan.push(samples_frame(200, vec![bad]));
    let r = exchange(&s, nan).await;
    let e = r.error.expect("an error");
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert_eq!(field_of(&e), "samples.samples[0].drive_position_m");
    assert_eq!(
        r.acks.last(),
        Some(&199),
        "the good samples are acknowledged"
    );
    let (_, run) = get(&s, &format!("/api/v1/runs/{}", r.run_id)).await;
    assert_eq!(run["samples"], 200);
    assert_eq!(run["status"], "interrupted");

    // Wrong sensor count.
    let r = exchange(
        &s,
        vec![
            start_frame(layout.clone()),
            samples_frame(0, vec![sample_at(0, vec![0.0, 0.0])]),
        ],
    )
    .await;
    let e = r.error.unwrap();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert_eq!(field_of(&e), "samples.samples[0].accelerations_m_s2");

    // Non-consecutive seq inside a batch.
    let r = exchange(
        &s,
        vec![
            start_frame(layout.clone()),
            samples_frame(
                0,
                vec![sample_at(0, vec![0.0; 3]), sample_at(5, vec![0.0; 3])],
            ),
        ],
    )
    .await;
    assert_eq!(field_of(&r.error.unwrap()), "samples.samples[1].seq");

    // A resent batch is an idempotent duplicate; far backwards is an error.
    let r = exchange(
        &s,
        vec![
            start_frame(layout.clone()),
            good(0),
            good(1),
            good(1),
            finish_frame(),
        ],
    )
    .await;
    assert!(r.error.is_none(), "{:?}", r.error);
    assert_eq!(r.summary.unwrap().samples, 200);
    let (_, run) = get(&s, &format!("/api/v1/runs/{}", r.run_id)).await;
    assert_eq!(run["duplicates"], 100);
    let mut far = vec![start_frame(layout.clone())];
    far.push(samples_frame(50_000, vec![sample_at(50_000, vec![0.0; 3])]));
    far.push(samples_frame(0, vec![sample_at(0, vec![0.0; 3])]));
    let r = exchange(&s, far).await;
    assert_eq!(field_of(&r.error.unwrap()), "samples.first_seq");

    // A resend with other values is refused, naming the sample; the first copy stays.
    let mut altered = good(1);
    if let Some(In::Samples(b)) = &mut altered.frame {
        b.samples[7].accelerations_m_s2[2] += 0.5;
    }
    let r = exchange(
        &s,
        vec![start_frame(layout.clone()), good(0), good(1), altered],
    )
    .await;
    let e = r.error.expect("an error");
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert_eq!(field_of(&e), "samples.samples[7]");
    assert_eq!(
        r.acks.last(),
        Some(&199),
        "the first copies are acknowledged"
    );
    let (_, stored) = get(
        &s,
        &format!("/api/v1/runs/{}/samples?from_seq=107&to_seq=107", r.run_id),
    )
    .await;
    let Some(In::Samples(b)) = &good(1).frame else {
        unreachable!()
    };
    assert_eq!(
        stored["samples"][0]["accelerations_m_s2"][2], b.samples[7].accelerations_m_s2[2],
        "{stored}"
    );
    // A skipped seq arriving late is refused too: a gap is flagged, never filled in.
    let r = exchange(
        &s,
        vec![
            start_frame(layout.clone()),
            samples_frame(0, vec![sample_at(0, vec![0.0; 3])]),
            samples_frame(2, vec![sample_at(2, vec![0.0; 3])]),
            samples_frame(1, vec![sample_at(1, vec![0.0; 3])]),
        ],
    )
    .await;
    assert_eq!(field_of(&r.error.unwrap()), "samples.samples[0].seq");

    // A second Start on an open run.
    let r = exchange(
        &s,
        vec![start_frame(layout.clone()), start_frame(layout.clone())],
    )
    .await;
    assert_eq!(r.error.unwrap().code(), Code::FailedPrecondition);

    // The server is still fine.
    let (st, _) = get(&s, "/readyz").await;
    assert_eq!(st, 200);
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_interrupted_run_resumes_gap_free() {
    let db = temp_db("resume");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    let (frames, layout) = cell_frames(2_000, 100);
    // First connection: 1000 samples, then the client vanishes (no Finish).
    let run_id = stream_then_vanish(&s, start_frame(layout.clone()), &frames[..10], 999).await;
    // A client claiming an Ack past the stored seqs is refused, and the run stays resumable.
    let r = exchange(&s, vec![resume_frame(&run_id, 1_500)]).await;
    let e = r.error.expect("an error");
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    assert_eq!(field_of(&e), "resume.last_acked_seq", "{e:?}");
    let (_, durable) = get(&s, &format!("/api/v1/runs/{run_id}")).await;
    let durable = durable["durable_seq"].as_u64().unwrap();
    assert!(durable >= 999, "{durable}");
    // Resume: resend from 900 (overlap: duplicates) to the end.
    let mut second = vec![resume_frame(&run_id, 899)];
    second.extend(frames[9..].iter().cloned());
    second.push(finish_frame());
    let r = exchange(&s, second).await;
    assert!(r.error.is_none(), "{:?}", r.error);
    assert_eq!(r.run_id, run_id);
    assert_eq!(r.summary.unwrap().samples, 2_000);
    // The client gets an estimate for every seq after its last Ack: from the store for
    // the samples it resent as duplicates (900 up to the durable seq), then new ones.
    let got: Vec<u64> = r.estimates.iter().map(|e| e.seq).collect();
    assert_eq!(got, (900..2_000).collect::<Vec<_>>());
    let (_, stored) = get(
        &s,
        &format!("/api/v1/runs/{run_id}/estimates?from_seq=900&to_seq=900"),
    )
    .await;
    assert_eq!(
        r.estimates[0].payload_kg,
        stored["estimates"][0]["payload_kg"].as_f64().unwrap()
    );
    assert_eq!(
        r.estimates[0].state,
        serde_json::from_value::<Vec<f64>>(stored["estimates"][0]["state"].clone()).unwrap()
    );
    let (_, smp) = get(&s, &format!("/api/v1/runs/{run_id}/samples")).await;
    let seqs: Vec<u64> = smp["samples"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x["seq"].as_u64().unwrap())
        .collect();
    assert_eq!(seqs, (0..2_000).collect::<Vec<_>>(), "gap-free");
    // The resumed bank continues from the replayed state: the estimate after the resume
    // equals the one an uninterrupted run gives.
    let (frames_b, _) = cell_frames(2_000, 100);
    let mut whole = vec![start_frame(layout)];
    whole.extend(frames_b);
    whole.push(finish_frame());
    let w = exchange(&s, whole).await;
    assert!(w.error.is_none(), "{:?}", w.error);
    let (_, est) = get(&s, &format!("/api/v1/runs/{run_id}/estimates")).await;
    let est = est["estimates"].as_array().unwrap();
    let (_, whole) = get(&s, &format!("/api/v1/runs/{}/estimates", w.run_id)).await;
    let whole = whole["estimates"].as_array().unwrap();
    assert_eq!(whole.len(), 2_000);
    // Every estimate of the resumed run equals the uninterrupted run's to 1e-12 relative
    // (the state propagates bit for bit; the output dot product may round differently by
    // an ulp between two bank instances, as nalgebra picks its kernel by alignment).
    assert_eq!(est.len(), 2_000);
    for (k, e) in est.iter().enumerate() {
        let (a, b) = (
            e["tip_position_m"].as_f64().unwrap(),
            whole[k]["tip_position_m"].as_f64().unwrap(),
        );
        assert!(
            (a - b).abs() <= 1e-12 * b.abs().max(1e-3),
            "seq {k}: {a} vs {b}"
        );
        assert_eq!(e["payload_kg"], whole[k]["payload_kg"], "seq {k}");
    }
    s.stop();
}

/// Where a bank steps changes nothing a client can see: the same frames through a bank
/// that steps inline (in its stream's task), one on the bank workers from the first sample,
/// and one that moves there mid-run once its measured step passes the threshold, give the
/// same estimates bit for bit, and the same stored run.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bank_steps_the_same_inline_on_the_workers_and_moving_between() {
    let (frames, layout) = cell_frames(2_000, 10);
    // The bank's prior (35 ns per model, 5 models: 0.175 µs) against the threshold: far
    // above it (inline throughout), far below (the workers from the start), and just above
    // it, so that it starts inline and moves once 256 measured steps (well over 0.19 µs,
    // in a debug build) say it is heavy.
    let mut runs = Vec::new();
    for (name, heavy_step_us) in [("inline", 1e9), ("workers", 1e-3), ("moving", 0.19)] {
        let config = config_file(
            &format!("heavy-{name}"),
            &format!("heavy_step_us = {heavy_step_us}\n"),
        );
        let db = temp_db(&format!("heavy-{name}"));
        let s = Server::start(&db, &["--config", &config]);
        provision(&s).await;
        let mut all = vec![start_frame(layout.clone())];
        all.extend(frames.iter().cloned());
        all.push(finish_frame());
        let r = exchange(&s, all).await;
        assert!(r.error.is_none(), "{name}: {:?}", r.error);
        assert!(r.summary.is_some(), "{name}: not finished");
        let (_, est) = get(&s, &format!("/api/v1/runs/{}/estimates", r.run_id)).await;
        let metrics = reqwest::get(s.url("/metrics"))
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        // The workers observe each frame's hand-off; inline there is none.
        let handoffs: f64 = metrics
            .lines()
            .find_map(|l| l.strip_prefix("flexstate_handoff_seconds_count "))
            .and_then(|v| v.trim().parse().ok())
            .unwrap_or(0.0);
        s.stop();
        runs.push((name, r.estimates, est["estimates"].clone(), handoffs));
    }
    let (_, inline, inline_stored, inline_handoffs) = &runs[0];
    assert_eq!(inline.len(), 2_000);
    assert_eq!(*inline_handoffs, 0.0, "the inline bank went to the workers");
    for (name, estimates, stored, handoffs) in &runs[1..] {
        assert_eq!(
            estimates, inline,
            "{name}: estimates differ from the inline bank's"
        );
        assert_eq!(stored, inline_stored, "{name}: stored estimates differ");
        assert!(
            *handoffs > 0.0,
            "{name}: the bank never stepped on the workers"
        );
    }
    // The moving bank started inline: fewer hand-offs than frames.
    assert!(
        runs[2].3 < runs[1].3,
        "moving {} vs workers {}",
        runs[2].3,
        runs[1].3
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_moving_bank_resumes_exactly() {
    let db = temp_db("resume-moving");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    // A grid below the gripper's 0.36 kg: the bank re-centres while the cell moves.
    let (st, _) = post(
        &s,
        "/api/v1/banks?id=moving",
        r#"{"candidates": "0.15..0.25:5", "moving_dwell_s": 0.2}"#,
    )
    .await;
    assert_eq!(st, 201);
    let (frames, layout) = cell_frames(3_000, 100);
    let start = || {
        let mut f = start_frame(layout.clone());
        if let Some(In::Start(x)) = &mut f.frame {
            x.bank_id = "moving".into();
        }
        f
    };
    let run_id = stream_then_vanish(&s, start(), &frames[..15], 1_499).await;
    let mut second = vec![resume_frame(&run_id, 1_499)];
    second.extend(frames[15..].iter().cloned());
    second.push(finish_frame());
    let r = exchange(&s, second).await;
    assert!(r.error.is_none(), "{:?}", r.error);
    let mut whole = vec![start()];
    whole.extend(frames);
    whole.push(finish_frame());
    let w = exchange(&s, whole).await;
    assert!(w.error.is_none(), "{:?}", w.error);
    let (_, est) = get(&s, &format!("/api/v1/runs/{run_id}/estimates")).await;
    let (_, whole) = get(&s, &format!("/api/v1/runs/{}/estimates", w.run_id)).await;
    let payload = |v: &Value| -> Vec<f64> {
        v["estimates"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["payload_kg"].as_f64().unwrap())
            .collect()
    };
    let (resumed, uninterrupted) = (payload(&est), payload(&whole));
    assert_eq!(resumed.len(), 3_000);
    // The grid moved before the interruption (a value off the first grid), so the replay
    // re-centred too, at the same samples: the payloads agree to 1e-12 kg (an output dot
    // product may round differently by an ulp between two bank instances).
    assert!(
        resumed[..1_500].iter().any(|p| *p > 0.25 + 1e-9),
        "no re-centring before seq 1500: {:?}",
        &resumed[1_400..1_500]
    );
    for (k, (a, b)) in resumed.iter().zip(&uninterrupted).enumerate() {
        assert!((a - b).abs() <= 1e-12, "seq {k}: {a} vs {b}");
    }
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rest_configs_are_revisions_guarded_by_etags() {
    let db = temp_db("rest");
    let s = Server::start(&db, &[]);
    let c = reqwest::Client::new();
    let (st, r) = post(&s, "/api/v1/robots?id=arm", &robot_json()).await;
    assert_eq!(st, 201);
    assert_eq!(r["revision"], 1);
    let (st, _) = post(&s, "/api/v1/robots?id=arm", &robot_json()).await;
    assert_eq!(st, 409);
    // Update without If-Match: 428; with a stale one: 412; with the right one: revision 2.
    let put = |etag: Option<&str>| {
        let mut b = c
            .put(s.url("/api/v1/robots/arm"))
            .header("content-type", "application/json")
            .body(robot_json());
        if let Some(e) = etag {
            b = b.header("if-match", e);
        }
        b.send()
    };
    assert_eq!(put(None).await.unwrap().status().as_u16(), 428);
    let ok = put(Some("\"r1\"")).await.unwrap();
    assert_eq!(ok.status().as_u16(), 200);
    assert_eq!(ok.headers()["etag"], "\"r2\"");
    let stale = put(Some("\"r1\"")).await.unwrap();
    assert_eq!(stale.status().as_u16(), 412);
    assert_eq!(stale.headers()["content-type"], "application/problem+json");
    // A list naming the latest, and `*`, match; a weak tag never does (strong comparison,
    // RFC 9110 §13.1.1); a header that is no entity tag is a 422 naming it.
    let listed = put(Some("\"r1\", \"r2\"")).await.unwrap();
    assert_eq!(listed.headers()["etag"], "\"r3\"");
    let any = put(Some("*")).await.unwrap();
    assert_eq!(any.headers()["etag"], "\"r4\"");
    assert_eq!(put(Some("W/\"r4\"")).await.unwrap().status().as_u16(), 412);
    // A malformed body is a 422 even under a stale If-Match.
    let malformed = c
        .put(s.url("/api/v1/robots/arm"))
        .header("if-match", "\"r1\"")
        .body("{\"name\":")
        .send()
        .await
        .unwrap();
    assert_eq!(malformed.status().as_u16(), 422);
    let garbage = put(Some("r4")).await.unwrap();
    assert_eq!(garbage.status().as_u16(), 422);
    let p: Value = garbage.json().await.unwrap();
    assert_eq!(p["field"], "If-Match", "{p}");
    let (_, r1) = get(&s, "/api/v1/robots/arm?revision=1").await;
    assert_eq!(r1["revision"], 1);
    assert_eq!(r1["latest_revision"], 4);
    // The robot's TOML file, as the CLI reads it, is the same robot; other formats are a
    // 415.
    let as_toml = post_as(
        &s,
        "/api/v1/robots?id=arm-toml",
        "application/toml; charset=utf-8",
        DEMO_ROBOT_TOML,
    )
    .await;
    assert_eq!(as_toml.status().as_u16(), 201);
    let from_toml: Value = as_toml.json().await.unwrap();
    assert_eq!(from_toml["config"], r1["config"]);
    let xml = post_as(
        &s,
        "/api/v1/robots?id=arm-xml",
        "application/xml",
        "<robot/>",
    )
    .await;
    assert_eq!(xml.status().as_u16(), 415);
    assert_eq!(xml.headers()["content-type"], "application/problem+json");
    // The model view takes the core's sample rates, [1, 1e6] Hz, and names the field.
    let (st, p) = get(&s, "/api/v1/robots/arm/model?sample_rate_hz=0.5").await;
    assert_eq!(
        (st, p["field"].as_str()),
        (422, Some("sample_rate_hz")),
        "{p}"
    );
    // The derived model equals `flexstate model --json`.
    let (st, model) = get(&s, "/api/v1/robots/arm/model").await;
    assert_eq!(st, 200);
    let dir = std::env::temp_dir().join(format!("flexstate-model-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("robot.toml");
    std::fs::write(&file, DEMO_ROBOT_TOML).unwrap();
    let cli = Command::new(env!("CARGO_BIN_EXE_flexstate"))
        .args(["model", "--json"])
        .arg(&file)
        .output()
        .unwrap();
    let cli: Value = serde_json::from_slice(&cli.stdout).unwrap();
    assert_eq!(model, cli);
    // Malformed and absurd configurations.
    let (st, p) = post(&s, "/api/v1/robots", "{\"name\": 1").await;
    assert_eq!(st, 422);
    assert_eq!(p["status"], 422);
    let mut bad: Value = serde_json::from_str(&robot_json()).unwrap();
    bad["link"]["length_m"] = json!(-1.0);
    let (st, p) = post(&s, "/api/v1/robots", &bad.to_string()).await;
    assert_eq!(st, 422, "{p}");
    let (st, p) = post(
        &s,
        "/api/v1/banks",
        r#"{"candidates": "0.1..0.5:99999999999"}"#,
    )
    .await;
    assert_eq!(st, 422);
    assert_eq!(p["field"], "candidates", "{p}");
    let (st, _) = post(
        &s,
        "/api/v1/banks",
        r#"{"candidates": "0.1,0.2", "rho": 3}"#,
    )
    .await;
    assert_eq!(st, 422);
    let huge = "x".repeat(3 << 20);
    let (st, p) = post(&s, "/api/v1/robots", &huge).await;
    assert_eq!(st, 413, "{p}");
    assert_eq!(p["status"], 413);
    let (st, p) = get(&s, "/api/v1/nothing").await;
    assert_eq!(st, 404);
    assert_eq!(p["status"], 404);
    let (st, _) = get(&s, "/api/v1/runs?limit=0").await;
    assert_eq!(st, 422);
    // OpenAPI and metrics.
    let (st, api) = get(&s, "/openapi.json").await;
    assert_eq!(st, 200);
    assert!(api["openapi"].as_str().unwrap().starts_with("3.1"));
    assert!(api["paths"]["/api/v1/runs/{id}/cycles"].is_object());
    // Query parameters are documented in the query, optional, with their bounds; request
    // bodies with their schemas; every error as problem+json.
    let runs = &api["paths"]["/api/v1/runs"]["get"];
    let limit = runs["parameters"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["name"] == "limit")
        .unwrap();
    assert_eq!(limit["in"], "query", "{limit}");
    assert_eq!(limit["required"], false, "{limit}");
    assert_eq!(limit["schema"]["maximum"], 500, "{limit}");
    let create = &api["paths"]["/api/v1/robots"]["post"];
    assert_eq!(
        create["requestBody"]["content"]["application/json"]["schema"]["$ref"],
        "#/components/schemas/RobotConfig"
    );
    for status in ["404", "412", "413", "422", "428"] {
        let put = &api["paths"]["/api/v1/robots/{id}"]["put"]["responses"][status];
        assert!(
            put["content"]["application/problem+json"].is_object(),
            "PUT /robots/{{id}} {status}: {put}"
        );
    }
    assert!(
        api["paths"]["/api/v1/robots/{id}"]["put"]["parameters"]
            .as_array()
            .unwrap()
            .iter()
            .any(|p| p["name"] == "If-Match" && p["in"] == "header" && p["required"] == true)
    );
    let m = reqwest::get(s.url("/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(m.contains("flexstate_active_runs"), "{m}");
    // Delete needs If-Match too; a deleted robot is gone but its revisions stay for runs.
    let del = c
        .delete(s.url("/api/v1/robots/arm"))
        .header("if-match", "\"r4\"")
        .send()
        .await
        .unwrap();
    assert_eq!(del.status().as_u16(), 204);
    let (st, _) = get(&s, "/api/v1/robots/arm").await;
    assert_eq!(st, 404);
    let (st, _) = get(&s, "/api/v1/robots/arm?revision=4").await;
    assert_eq!(st, 200);
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bank_too_large_for_the_server_is_refused_at_start() {
    let db = temp_db("huge-bank");
    let s = Server::start(&db, &["--max-models", "50"]);
    let (st, _) = post(&s, "/api/v1/robots?id=flashman", &robot_json()).await;
    assert_eq!(st, 201);
    let (st, p) = post(
        &s,
        "/api/v1/banks?id=payload",
        r#"{"candidates": "0.2..0.5:51"}"#,
    )
    .await;
    assert_eq!(st, 422, "{p}");
    let (st, _) = post(
        &s,
        "/api/v1/banks?id=payload",
        r#"{"candidates": "0.2..0.5:5", "scoring": "state_difference", "difference_sensors": [0, 9]}"#,
    )
    .await;
    assert_eq!(st, 201);
    let layout = vec!["cart".into(), "mid".into(), "tip".into()];
    let r = exchange(&s, vec![start_frame(layout)]).await;
    let e = r.error.unwrap();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    assert!(
        e.message().contains("difference_sensors"),
        "{}",
        e.message()
    );
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_acknowledges_and_ends_streams_with_unavailable() {
    let db = temp_db("shutdown");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    let (frames, layout) = cell_frames(500, 100);
    let mut client = EstimationServiceClient::connect(s.grpc.clone())
        .await
        .unwrap();
    let (tx, rx) = mpsc::channel(32);
    tx.send(start_frame(layout)).await.unwrap();
    for f in frames {
        tx.send(f).await.unwrap();
    }
    let mut stream = client
        .run(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let mut estimates = 0;
    while estimates < 500 {
        if let Some(Out::Estimates(e)) = stream.message().await.unwrap().unwrap().frame {
            estimates += e.estimates.len();
        }
    }
    let pid = s.child.id().to_string();
    Command::new("kill").args(["-TERM", &pid]).status().unwrap();
    let mut last_ack = None;
    let end = loop {
        match stream.message().await {
            Ok(Some(f)) => {
                if let Some(Out::Ack(a)) = f.frame {
                    last_ack = Some(a.durable_up_to_seq);
                }
            }
            Ok(None) => break None,
            Err(e) => break Some(e),
        }
    };
    let e = end.expect("the stream ends with an error");
    assert_eq!(e.code(), Code::Unavailable, "{e:?}");
    assert_eq!(last_ack, Some(499));
    drop(tx);
    let mut s = s;
    assert!(s.child.wait().unwrap().success());
    // After a restart the run is there, interrupted, with all 500 samples.
    let s2 = Server::start(&db, &[]);
    let (_, list) = get(&s2, "/api/v1/runs").await;
    let run = &list["items"][0];
    assert_eq!(run["samples"], 500);
    assert_eq!(run["status"], "interrupted");
    s2.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn five_minutes_at_1_khz_persist_every_sample() {
    let db = temp_db("five-minutes");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    const N: u64 = 300_000;
    let (frames, layout) = cell_frames(N, 100);
    let mut all = vec![start_frame(layout)];
    all.extend(frames);
    all.push(finish_frame());
    let got = exchange(&s, all).await;
    assert!(got.error.is_none(), "{:?}", got.error);
    assert_eq!(got.acks.last(), Some(&(N - 1)));
    assert_eq!(got.summary.unwrap().samples, N);
    let (_, run) = get(&s, &format!("/api/v1/runs/{}", got.run_id)).await;
    assert_eq!(run["samples"], N);
    assert_eq!(run["duplicates"], 0);
    // Every seq is stored once, in order (read back in pages of 100 000).
    let mut next = 0u64;
    for page in 0..3 {
        let (from, to) = (page * 100_000, page * 100_000 + 99_999);
        let (_, smp) = get(
            &s,
            &format!(
                "/api/v1/runs/{}/samples?from_seq={from}&to_seq={to}",
                got.run_id
            ),
        )
        .await;
        for x in smp["samples"].as_array().unwrap() {
            assert_eq!(x["seq"].as_u64(), Some(next));
            next += 1;
        }
    }
    assert_eq!(next, N);
    // The whole run in one JSON response is too much: refused before anything is read.
    let (st, p) = get(&s, &format!("/api/v1/runs/{}/samples", got.run_id)).await;
    assert_eq!(st, 413, "{}", p["detail"]);
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_stream_times_out_and_health_is_served() {
    let db = temp_db("idle");
    let s = Server::start(&db, &["--idle-timeout-s", "0.5"]);
    provision(&s).await;
    let channel = tonic::transport::Channel::from_shared(s.grpc.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let h = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "flexstate.v1.EstimationService".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        h.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    let (frames, layout) = cell_frames(100, 100);
    // Start and one batch, then silence: the stream ends with DEADLINE_EXCEEDED after the
    // idle timeout, the batch acknowledged and the run interrupted.
    let r = exchange(&s, vec![start_frame(layout), frames[0].clone()]).await;
    assert_eq!(
        r.error.as_ref().unwrap().code(),
        Code::DeadlineExceeded,
        "{:?}",
        r.error
    );
    assert_eq!(r.acks.last(), Some(&99));
    let (_, run) = get(&s, &format!("/api/v1/runs/{}", r.run_id)).await;
    assert_eq!(run["status"], "interrupted");
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reflection_v1_and_v1alpha_list_the_service() {
    let db = temp_db("reflection");
    let s = Server::start(&db, &[]);
    let channel = tonic::transport::Channel::from_shared(s.grpc.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    use tonic_reflection::pb::{v1, v1alpha};
    let mut c1 = v1::server_reflection_client::ServerReflectionClient::new(channel.clone());
    let req = v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(v1::server_reflection_request::MessageRequest::ListServices(
            String::new(),
        )),
    };
    let mut r = c1
        .server_reflection_info(tokio_stream::iter([req]))
        .await
        .unwrap()
        .into_inner();
    let msg = r.message().await.unwrap().unwrap();
    let Some(v1::server_reflection_response::MessageResponse::ListServicesResponse(list)) =
        msg.message_response
    else {
        panic!("{msg:?}")
    };
    let names: Vec<String> = list.service.into_iter().map(|x| x.name).collect();
    assert!(
        names.contains(&"flexstate.v1.EstimationService".to_string()),
        "{names:?}"
    );
    assert!(
        names.contains(&"grpc.health.v1.Health".to_string()),
        "{names:?}"
    );
    let mut c0 = v1alpha::server_reflection_client::ServerReflectionClient::new(channel);
    let req = v1alpha::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(
            v1alpha::server_reflection_request::MessageRequest::FileContainingSymbol(
                "flexstate.v1.EstimationService".into(),
            ),
        ),
    };
    let mut r = c0
        .server_reflection_info(tokio_stream::iter([req]))
        .await
        .unwrap()
        .into_inner();
    let msg = r.message().await.unwrap().unwrap();
    assert!(matches!(
        msg.message_response,
        Some(v1alpha::server_reflection_response::MessageResponse::FileDescriptorResponse(_))
    ));
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scenario_runs_server_side_like_the_cli() {
    let db = temp_db("simulations");
    let s = Server::start(&db, &[]);
    let (st, _) = post(&s, "/api/v1/robots?id=flashman-table10", &robot_json()).await;
    assert_eq!(st, 201);
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    // A link, an imported modal and a chain robot (on its cart and on a hub) stored over
    // REST, each with its scenario.
    for (id, file) in [
        ("modal", "examples/modal/flashman-table10-modal.toml"),
        ("arm", "examples/chain/two-link.toml"),
        ("arm-hub", "examples/chain/two-link-hub.toml"),
    ] {
        let text = std::fs::read_to_string(root.join(file)).unwrap();
        let r = post_as(
            &s,
            &format!("/api/v1/robots?id={id}"),
            "application/toml",
            &text,
        )
        .await;
        assert_eq!(r.status().as_u16(), 201, "{}", r.text().await.unwrap());
    }
    for (robot, scenario) in [
        ("flashman-table10", "bank-payload.toml"),
        ("modal", "modal-bank-payload.toml"),
        ("arm", "chain-pose-bank.toml"),
        ("arm-hub", "chain-hub-pose-bank.toml"),
    ] {
        let path = root.join("examples/scenarios").join(scenario);
        let text = std::fs::read_to_string(&path).unwrap();
        let mut v: Value = toml::from_str::<toml::Value>(&text)
            .map(|t| serde_json::to_value(t).unwrap())
            .unwrap();
        v["robot"] = json!(robot);
        let (st, report) = post(&s, "/api/v1/simulations", &v.to_string()).await;
        assert_eq!(st, 200, "{scenario}: {}", report["detail"]);
        let cli = Command::new(env!("CARGO_BIN_EXE_flexstate"))
            .args(["simulate", "--json"])
            .arg(&path)
            .output()
            .unwrap();
        let cli: Value = serde_json::from_slice(&cli.stdout).unwrap();
        // A stored robot is parsed from its stored document: the same numbers up to the
        // last bits of a modal robot's normalised sets.
        assert_close(&report["estimators"], &cli["estimators"], 1e-12, scenario);
        assert_eq!(report["samples"], cli["samples"], "{scenario}");
    }
    let mut v: Value = toml::from_str::<toml::Value>(
        &std::fs::read_to_string(root.join("examples/scenarios/bank-payload.toml")).unwrap(),
    )
    .map(|t| serde_json::to_value(t).unwrap())
    .unwrap();
    // Unknown robot and too long a run.
    v["robot"] = json!("nope");
    let (st, _) = post(&s, "/api/v1/simulations", &v.to_string()).await;
    assert_eq!(st, 404);
    v["robot"] = json!("flashman-table10");
    v["motion"]["repeat"] = json!(100);
    v["sample_rate_hz"] = json!(5000.0);
    let (st, p) = post(&s, "/api/v1/simulations", &v.to_string()).await;
    assert_eq!(st, 413, "{}", p["detail"]);
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scheduled_bank_commands_the_drive_and_reports_weights() {
    let db = temp_db("scheduled");
    let s = Server::start(&db, &[]);
    let (st, _) = post(&s, "/api/v1/robots?id=flashman", &robot_json()).await;
    assert_eq!(st, 201);
    let bank = r#"{"candidates": "0.35..0.55:5", "scheduling": {}, "report_weights": true}"#;
    let (st, p) = post(&s, "/api/v1/banks?id=payload", bank).await;
    assert_eq!(st, 201, "{}", p["detail"]);
    let (frames, layout) = cell_frames(2_000, 50);
    let mut all = vec![start_frame(layout)];
    all.extend(frames);
    all.push(finish_frame());
    let got = exchange(&s, all).await;
    assert!(got.error.is_none(), "{:?}", got.error);
    let moving: Vec<&proto::Estimate> = got.estimates.iter().filter(|e| e.seq > 200).collect();
    assert!(!moving.is_empty());
    for e in &moving {
        assert_eq!(e.weights.len(), 5);
        let sum: f64 = e.weights.iter().sum();
        assert!((sum - 1.0).abs() < 1e-9, "weights sum to {sum}");
        assert!(e.command_m.is_finite());
    }
    // The scheduled LQR moves the command off the setpoint (it damps the vibration).
    let (_, smp) = get(
        &s,
        &format!(
            "/api/v1/runs/{}/samples?from_seq=200&to_seq=1999",
            got.run_id
        ),
    )
    .await;
    let setpoints: Vec<f64> = smp["samples"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x["setpoint_m"].as_f64().unwrap())
        .collect();
    let (_, est) = get(
        &s,
        &format!(
            "/api/v1/runs/{}/estimates?from_seq=200&to_seq=1999",
            got.run_id
        ),
    )
    .await;
    let differ = est["estimates"]
        .as_array()
        .unwrap()
        .iter()
        .zip(&setpoints)
        .filter(|(e, r)| (e["command_m"].as_f64().unwrap() - **r).abs() > 1e-6)
        .count();
    assert!(
        differ > 1_000,
        "{differ} of 1800 commands differ from the setpoint"
    );
    s.stop();
}

#[test]
fn the_demo_runs_its_closed_loop_and_exits() {
    let dir = std::env::temp_dir().join(format!("flexstate-demo-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_flexstate"))
        .args([
            "demo",
            "--fast",
            "--exit",
            "--grpc-addr",
            "127.0.0.1:0",
            "--http-addr",
            "127.0.0.1:0",
        ])
        .current_dir(&dir)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("every sample acknowledged up to seq 28614"),
        "{text}"
    );
    // Nine moves, each settled (the scheduled LQR damps the link: the thesis's open-loop
    // identification cycle never settles), and the database where the README says.
    let moves: Vec<&str> = text
        .lines()
        .filter(|l| {
            l.split_whitespace()
                .next()
                .is_some_and(|w| w.parse::<u32>().is_ok())
        })
        .collect();
    assert_eq!(moves.len(), 9, "{text}");
    for m in &moves {
        let settle: f64 = m
            .split_whitespace()
            .nth(4)
            .unwrap()
            .parse()
            .unwrap_or(f64::NAN);
        assert!(settle > 0.0 && settle < 1.0, "{m}");
    }
    assert!(dir.join("data/demo.db").exists());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn time_gaps_and_missing_seqs_are_flagged_not_integrated() {
    let db = temp_db("gaps");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    let (mut samples, layout) = cell_samples(300);
    // A clock jump of 50 ms before seq 150, and seqs 200..=209 never sent.
    for smp in samples.iter_mut().skip(150) {
        smp.t_ns += 50_000_000;
    }
    let first: Vec<proto::Sample> = samples[..200].to_vec();
    let rest: Vec<proto::Sample> = samples[210..].to_vec();
    let got = exchange(
        &s,
        vec![
            start_frame(layout),
            samples_frame(0, first),
            samples_frame(210, rest),
            finish_frame(),
        ],
    )
    .await;
    assert!(got.error.is_none(), "{:?}", got.error);
    let by_seq = |seq: u64| got.estimates.iter().find(|e| e.seq == seq).unwrap();
    let flags = |seq: u64| by_seq(seq).flags.clone().unwrap();
    assert!(flags(150).time_gap && !flags(151).time_gap && !flags(149).time_gap);
    assert!(flags(210).degraded && !flags(211).degraded);
    // The 10 missing samples' timestamps agree with the seq jump: not a clock fault, but
    // the estimate after them is degraded (the bank steps once, it does not integrate
    // 11 periods).
    assert!(!flags(210).time_gap);
    assert!(by_seq(210).tip_position_m.is_finite());
    let (_, run) = get(&s, &format!("/api/v1/runs/{}", got.run_id)).await;
    assert_eq!(run["samples"], 290);
    assert_eq!(run["time_gaps"], 1);
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_glitching_accelerometer_is_stepped_without_and_the_run_goes_on() {
    let db = temp_db("glitch");
    let s = Server::start(&db, &[]);
    // The tip accelerometer saturates at 60 m/s² (the simulated cell's tip peaks near 100).
    let mut robot: Value = serde_json::from_str(&robot_json()).unwrap();
    robot["sensors"][2]["range_m_s2"] = 60.0.into();
    let (st, p) = post(&s, "/api/v1/robots?id=flashman", &robot.to_string()).await;
    assert_eq!(st, 201, "{p}");
    let (st, _) = post(
        &s,
        "/api/v1/banks?id=payload",
        flexstate::demo::DEMO_BANK_JSON,
    )
    .await;
    assert_eq!(st, 201);
    let mut wrong = robot.clone();
    wrong["sensors"][2]["range_m_s2"] = (-1.0).into();
    let (st, p) = post(&s, "/api/v1/robots?id=bad", &wrong.to_string()).await;
    assert_eq!(
        (st, p["field"].as_str()),
        (422, Some("sensors[2].range_m_s2")),
        "{p}"
    );

    let (mut samples, layout) = cell_samples(3000);
    // The middle accelerometer glitches: NaN, +inf, and both at once with the tip's NaN.
    for (seq, mid, tip) in [
        (500, f64::NAN, None),
        (1200, f64::INFINITY, None),
        (2000, f64::NAN, Some(f64::NAN)),
    ] {
        samples[seq].accelerations_m_s2[1] = mid;
        if let Some(t) = tip {
            samples[seq].accelerations_m_s2[2] = t;
        }
    }
    let unusable = |a: &[f64]| -> Vec<usize> {
        (0..3)
            .filter(|&k| !a[k].is_finite() || (k == 2 && a[k].abs() >= 60.0))
            .collect()
    };
    let expected: Vec<Vec<usize>> = samples
        .iter()
        .map(|s| unusable(&s.accelerations_m_s2))
        .collect();
    let glitched = expected.iter().filter(|u| !u.is_empty()).count() as u64;
    let saturated = samples
        .iter()
        .filter(|s| s.accelerations_m_s2[2].abs() >= 60.0)
        .count();

    assert!(saturated > 0, "the cell never passed 60 m/s² at the tip");

    let mut all = vec![start_frame(layout.clone())];
    all.extend(
        samples
            .chunks(50)
            .enumerate()
            .map(|(i, c)| samples_frame(50 * i as u64, c.to_vec())),
    );
    all.push(finish_frame());
    let got = exchange(&s, all).await;
    assert!(got.error.is_none(), "{:?}", got.error);
    assert_eq!(got.estimates.len(), 3000);
    for e in &got.estimates {
        let f = e.flags.clone().unwrap();
        let want: Vec<String> = expected[e.seq as usize]
            .iter()
            .map(|&k| layout[k].clone())
            .collect();
        assert_eq!(
            (f.sensor_invalid, &f.invalid_sensors),
            (!want.is_empty(), &want),
            "seq {}",
            e.seq
        );
        assert!(
            e.state.iter().all(|x| x.is_finite()) && e.tip_position_m.is_finite(),
            "seq {}",
            e.seq
        );
    }
    let summary = got.summary.unwrap();
    assert_eq!(
        (summary.samples, summary.unusable_samples),
        (3000, glitched)
    );

    // Stored as they came, with the status; counted on the run and in /metrics.
    let run = format!("/api/v1/runs/{}", got.run_id);
    let (_, r) = get(&s, &run).await;
    assert_eq!(r["unusable_samples"], glitched);
    assert_eq!(r["summary"]["unusable_samples"], glitched);
    let (_, page) = get(&s, &format!("{run}/samples?from_seq=2000&to_seq=2001")).await;
    assert_eq!(
        page["samples"][0]["accelerations_m_s2"][1],
        Value::Null,
        "{page}"
    );
    assert_eq!(
        page["samples"][0]["unusable"],
        serde_json::json!([1, 2]),
        "{page}"
    );
    assert_eq!(
        page["samples"][1]["unusable"],
        serde_json::json!(unusable(&samples[2001].accelerations_m_s2))
    );
    let metrics = reqwest::get(s.url("/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let readings: usize = expected.iter().map(Vec::len).sum();
    assert!(
        metrics.contains(&format!("unusable_readings_total {readings}")),
        "{}",
        metrics
            .lines()
            .filter(|l| l.contains("unusable"))
            .collect::<Vec<_>>()
            .join("\n")
    );

    // A broken contract still ends the run: a non-finite drive position.
    let (mut bad, layout) = cell_samples(10);
    bad[3].drive_position_m = f64::NAN;
    let got = exchange(&s, vec![start_frame(layout), samples_frame(0, bad)]).await;
    let e = got.error.expect("a NaN drive position was accepted");
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert_eq!(field_of(&e), "samples.samples[3].drive_position_m");
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_imported_modal_robot_runs_like_the_link_it_was_exported_from() {
    // The demo robot exported at the scheduled bank's payloads (`model --export-modal`),
    // stored as a `kind = "modal"` robot over REST (TOML), and the same cell stream run under
    // each: the same selections at every sample, payloads, tips and commands within 1e-9.
    let export = flexstate(&[
        "model",
        "examples/flashman-table10.toml",
        "--export-modal",
        "0.35..0.55:5",
    ]);
    assert!(
        export.status.success(),
        "{}",
        String::from_utf8_lossy(&export.stderr)
    );
    let modal_toml = String::from_utf8(export.stdout).unwrap();
    let db = temp_db("imported-modal");
    let s = Server::start(&db, &[]);
    let (st, _) = post(&s, "/api/v1/robots?id=link", &robot_json()).await;
    assert_eq!(st, 201);
    let r = post_as(
        &s,
        "/api/v1/robots?id=imported",
        "application/toml",
        &modal_toml,
    )
    .await;
    assert_eq!(r.status().as_u16(), 201, "{}", r.text().await.unwrap());
    let (st, _) = post(
        &s,
        "/api/v1/banks?id=scheduled",
        flexstate::demo::DEMO_SCHEDULED_BANK_JSON,
    )
    .await;
    assert_eq!(st, 201);
    // Its model over REST: modal, at a listed payload.
    let (st, m) = get(&s, "/api/v1/robots/imported/model?at=0.45").await;
    assert_eq!(st, 200, "{m}");
    assert_eq!(m["kind"], "modal");
    let (frames, layout) = cell_frames(3_000, 10);
    let mut runs = Vec::new();
    for robot in ["link", "imported"] {
        let mut start = start_frame(layout.clone());
        if let Some(In::Start(st)) = &mut start.frame {
            st.robot_id = robot.into();
            st.bank_id = "scheduled".into();
        }
        let mut all = vec![start];
        all.extend(frames.iter().cloned());
        all.push(finish_frame());
        let r = exchange(&s, all).await;
        assert!(r.error.is_none(), "{robot}: {:?}", r.error);
        assert_eq!(r.estimates.len(), 3_000, "{robot}");
        runs.push(r.estimates);
    }
    let mut worst = [0.0f64; 3];
    for (a, b) in runs[0].iter().zip(&runs[1]) {
        assert_eq!(a.selected, b.selected, "seq {}", a.seq);
        worst[0] = worst[0].max((a.payload_kg - b.payload_kg).abs());
        worst[1] = worst[1].max((a.tip_position_m - b.tip_position_m).abs());
        worst[2] = worst[2].max((a.command_m - b.command_m).abs());
    }
    assert!(
        worst.iter().all(|w| *w < 1e-9),
        "payload, tip, command gaps {worst:?}"
    );
    // A state-space robot is stored too (its runs stream with a bank over its sets; see
    // a_state_space_robot_streams_a_run_with_a_bank_over_its_sets), and a ragged one is
    // refused naming the row.
    let ss = std::fs::read_to_string("examples/state-space/thesis-mass-spring.toml").unwrap();
    let r = post_as(&s, "/api/v1/robots?id=ss", "application/toml", &ss).await;
    assert_eq!(r.status().as_u16(), 201);
    let ragged = ss.replace("a = [[0.0, 1.0], [-1.0, 0.0]]", "a = [[0.0, 1.0], [-1.0]]");
    let r = post_as(&s, "/api/v1/robots?id=ss2", "application/toml", &ragged).await;
    assert_eq!(r.status().as_u16(), 422);
    assert!(r.text().await.unwrap().contains("sets[0].a[1]"));
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_chain_robot_is_stored_modelled_and_gets_a_scheduled_bank_over_rest() {
    // The two-link example over REST: stored as TOML, its model (kind chain), its placement
    // sweep along the arc, and the scheduled bank designed on it, every candidate's closed
    // loop inside the bound (Appendix A).
    let db = temp_db("chain-rest");
    let s = Server::start(&db, &[]);
    let text = std::fs::read_to_string("examples/chain/two-link.toml").unwrap();
    let r = post_as(&s, "/api/v1/robots?id=arm", "application/toml", &text).await;
    assert_eq!(r.status().as_u16(), 201, "{}", r.text().await.unwrap());
    let (st, m) = get(&s, "/api/v1/robots/arm/model").await;
    assert_eq!(st, 200, "{m}");
    assert_eq!(m["kind"], "chain");
    assert_eq!(m["natural_frequencies_hz"].as_array().unwrap().len(), 4);
    let (st, _) = post(
        &s,
        "/api/v1/banks?id=scheduled",
        r#"{"candidates": "0.1..0.3:5", "selection": "switching", "scheduling": {}}"#,
    )
    .await;
    assert_eq!(st, 201);
    let (st, d) = get(&s, "/api/v1/banks/scheduled/design?robot=arm").await;
    assert_eq!(st, 200, "{d}");
    let bound = d["radius_bound"].as_f64().unwrap();
    let candidates = d["candidates"].as_array().unwrap();
    assert_eq!(candidates.len(), 5);
    for c in candidates {
        let r = c["closed_loop_radius"].as_f64().unwrap();
        assert!(r < bound, "{c}");
    }
    // A bad chain is refused with the key named.
    let bad = text.replace("stiffness_n_m_rad = 40.0", "stiffness_n_m_rad = 0.0");
    let r = post_as(&s, "/api/v1/robots?id=bad", "application/toml", &bad).await;
    assert_eq!(r.status().as_u16(), 422);
    assert!(
        r.text()
            .await
            .unwrap()
            .contains("links[1].joint.stiffness_n_m_rad")
    );
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_state_space_robot_streams_a_run_with_a_bank_over_its_sets() {
    // The two-mass gantry (a user's own A, B, C, D at three payloads) stored over REST, a
    // bank over 0.2–0.4 kg, and 6 s of the model itself at 0.3 kg (belt moves, no noise)
    // streamed: the server's estimates are the core's state-space bank's on the same
    // samples bit for bit, it selects 0.3 kg, its state is named as the file names it, and
    // a replay under the same bank gives the same estimates. What needs modal models (the
    // model endpoint, placement, tuning) refuses it, naming the robot.
    use flexstate::config::{AnyRobot, Format, parse_any_robot};
    use flexstate_core::estimate::bank::Bank;
    let db = temp_db("state-space-run");
    let s = Server::start(&db, &[]);
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/state-space/two-mass.toml");
    let text = std::fs::read_to_string(&file).unwrap();
    let r = post_as(&s, "/api/v1/robots?id=two-mass", "application/toml", &text).await;
    assert_eq!(r.status().as_u16(), 201, "{}", r.text().await.unwrap());
    let bank_json = r#"{"candidates": "0.2..0.4:5"}"#;
    let (st, v) = post(&s, "/api/v1/banks?id=sets", bank_json).await;
    assert_eq!(st, 201, "{v}");
    let AnyRobot::StateSpace(robot) = parse_any_robot(&text, Format::Toml).unwrap() else {
        panic!("a state-space file");
    };
    // The truth: the 0.3 kg set sampled exactly, moved 0.1 m and back every 3 s.
    let truth = robot.at(0.3).unwrap().discretise(1000.0).unwrap();
    let mut z = flexstate_core::nalgebra::DVector::zeros(4);
    let mut samples = Vec::new();
    for k in 0..6000u64 {
        let t = k as f64 * 1e-3;
        let phase = (t % 3.0) / 1.5;
        let ramp = |p: f64| 0.05 * (1.0 - (std::f64::consts::PI * (p / 0.2).min(1.0)).cos());
        let u = if phase < 1.0 {
            ramp(phase)
        } else {
            0.1 - ramp(phase - 1.0)
        };
        let y = &truth.outputs.c * &z + &truth.outputs.d * u;
        samples.push(proto::Sample {
            seq: k,
            t_ns: k as i64 * 1_000_000,
            drive_position_m: u,
            accelerations_m_s2: y.iter().copied().collect(),
            setpoint_m: None,
            joint_angles_rad: Vec::new(),
        });
        z = &truth.ad * &z + truth.bd.column(0) * u;
    }
    let mut start = start_frame(vec!["cart_acc".into(), "tip_acc".into(), "cart_pos".into()]);
    if let Some(In::Start(x)) = &mut start.frame {
        x.robot_id = "two-mass".into();
        x.bank_id = "sets".into();
    }
    let mut frames = vec![start];
    frames.extend(
        samples
            .chunks(100)
            .map(|c| samples_frame(c[0].seq, c.to_vec())),
    );
    frames.push(finish_frame());
    let run = exchange(&s, frames).await;
    assert!(run.error.is_none(), "{:?}", run.error);
    assert_eq!(run.state_names, ["cart_m", "tip_m", "cart_m_s", "tip_m_s"]);
    let config: flexstate::config::bank::BankConfig = serde_json::from_str(bank_json).unwrap();
    let spec = config.checked_spec(3, 1000).unwrap();
    let mut bank = Bank::state_space(&robot, spec, 1000.0, 0.0).unwrap();
    let mut est = bank.new_estimate();
    for (smp, got) in samples.iter().zip(&run.estimates) {
        bank.step(smp.drive_position_m, &smp.accelerations_m_s2, &mut est)
            .unwrap();
        assert_eq!(got.state, est.state.as_slice(), "seq {}", smp.seq);
        assert_eq!(got.tip_position_m, est.tip_position_m, "seq {}", smp.seq);
    }
    assert_eq!(run.estimates.len(), samples.len());
    // The third of 0.2..0.4:5 (evenly spaced: 0.30000000000000004).
    assert!((run.estimates.last().unwrap().payload_kg - 0.3).abs() < 1e-12);
    // A replay under its own bank: the same estimates.
    let id = &run.run_id;
    let replay = replay(&s, id, json!({"bank_id": "sets", "bank_revision": 1})).await;
    let (_, a) = get(&s, &format!("/api/v1/runs/{id}/estimates")).await;
    let (_, b) = get(&s, &format!("/api/v1/runs/{replay}/estimates")).await;
    assert_eq!(a["estimates"], b["estimates"]);
    // What takes modal models refuses it by name; a pose schedule or scheduling too.
    let (st, p) = get(&s, "/api/v1/robots/two-mass/model").await;
    assert_eq!(st, 409, "{p}");
    assert!(p["detail"].as_str().unwrap().contains("state_space"), "{p}");
    for (i, (body, key)) in [
        (
            r#"{"candidates": "0.2,0.3", "scheduling": {}}"#,
            "bank.scheduling",
        ),
        (
            r#"{"candidates": "0.2,0.3", "poses_deg": "0,10"}"#,
            "bank.poses_deg",
        ),
    ]
    .into_iter()
    .enumerate()
    {
        let (st, v) = post(&s, &format!("/api/v1/banks?id=other-{i}"), body).await;
        assert_eq!(st, 201, "{body}: {v}");
        let mut f = start_frame(vec!["cart_acc".into(), "tip_acc".into(), "cart_pos".into()]);
        if let Some(In::Start(x)) = &mut f.frame {
            x.robot_id = "two-mass".into();
            x.bank_id = format!("other-{i}");
        }
        let r = exchange(&s, vec![f]).await;
        let e = r.error.expect("refused");
        assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
        assert!(
            field_of(&e).contains(key) || e.message().contains(key),
            "{key}: {e:?}"
        );
    }
    s.stop();
}
