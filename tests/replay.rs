//! Black-box tests of learning from stored runs. Replays (`POST /api/v1/runs/{id}/replays`):
//! the real server replays a stored run under its own configuration bit for bit (a moving
//! bank and a resumed run included), under another bank as a derived run, and refuses what
//! it cannot replay with a precise problem+json, leaving nothing half stored. Then compare,
//! the tuning report and drive health (`GET /api/v1/robots/{id}/health`).

use std::time::Duration;

use flexstate::grpc::proto::client_frame::Frame as In;
use serde_json::{Value, json};
use tonic::Code;

mod common;
use common::*;

fn with_bank(
    mut f: flexstate::grpc::proto::ClientFrame,
    bank: &str,
) -> flexstate::grpc::proto::ClientFrame {
    if let Some(In::Start(x)) = &mut f.frame {
        x.bank_id = bank.into();
    }
    f
}

/// Streams `n` samples of the simulated cell (open loop, the cell's own PI drive) after
/// `start` (the layout's start frame, changed by the caller) and finishes; the run id.
async fn stream_cell(
    s: &Server,
    n: u64,
    batch: usize,
    start: impl FnOnce(Vec<String>) -> flexstate::grpc::proto::ClientFrame,
) -> String {
    let cell = flexstate::demo::SimulatedCell::new(1000.0, 7).unwrap();
    stream_cell_of(s, cell, n, batch, start).await
}

/// [`stream_cell`] of a given cell.
async fn stream_cell_of(
    s: &Server,
    cell: flexstate::demo::SimulatedCell,
    n: u64,
    batch: usize,
    start: impl FnOnce(Vec<String>) -> flexstate::grpc::proto::ClientFrame,
) -> String {
    let (frames, layout) = cell_frames_of(cell, n, batch);
    let mut all = vec![start(layout)];
    all.extend(frames);
    all.push(finish_frame());
    let r = exchange(s, all).await;
    assert!(r.error.is_none(), "{:?}", r.error);
    r.run_id
}

/// Every stored estimate of both runs, as the REST API gives them.
async fn estimates(s: &Server, run: &str) -> Vec<Value> {
    let (st, v) = get(s, &format!("/api/v1/runs/{run}/estimates")).await;
    assert_eq!(st, 200, "{v}");
    v["estimates"].as_array().unwrap().clone()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replay_under_the_runs_own_configuration_is_bit_exact() {
    let db = temp_db("replay-exact");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    for (id, body) in [
        // A grid below the gripper's 0.36 kg: the bank re-centres while the cell moves.
        (
            "moving",
            r#"{"candidates": "0.15..0.25:5", "moving_dwell_s": 0.2}"#,
        ),
        ("scheduled", flexstate::demo::DEMO_SCHEDULED_BANK_JSON),
    ] {
        let (st, v) = post(&s, &format!("/api/v1/banks?id={id}"), body).await;
        assert_eq!(st, 201, "{v}");
    }
    let (frames, layout) = cell_frames(4_000, 100);
    // A moving bank's run, interrupted after 1 500 samples and resumed.
    let start = with_bank(start_frame(layout.clone()), "moving");
    let resumed = stream_then_vanish(&s, start, &frames[..15], 1_499).await;
    let mut second = vec![resume_frame(&resumed, 1_499)];
    second.extend(frames[15..].iter().cloned());
    second.push(finish_frame());
    let r = exchange(&s, second).await;
    assert!(r.error.is_none(), "{:?}", r.error);
    // The scheduled bank's run in one go: its commands are estimates too.
    let mut whole = vec![with_bank(start_frame(layout.clone()), "scheduled")];
    whole.extend(frames.iter().cloned());
    whole.push(finish_frame());
    let w = exchange(&s, whole).await;
    assert!(w.error.is_none(), "{:?}", w.error);

    for (run, bank) in [
        (resumed.as_str(), "moving"),
        (w.run_id.as_str(), "scheduled"),
    ] {
        let id = replay(&s, run, json!({"bank_id": bank, "bank_revision": 1})).await;
        let (source, derived) = (estimates(&s, run).await, estimates(&s, &id).await);
        assert_eq!(source.len(), 4_000);
        // serde_json writes the shortest text that reads back as the same f64, so equal
        // JSON values are equal bits: every field, the state vector included.
        for (k, (a, b)) in source.iter().zip(&derived).enumerate() {
            assert_eq!(a, b, "run {run} seq {k}");
        }
        assert_eq!(source.len(), derived.len());
        let (_, d) = get(&s, &format!("/api/v1/runs/{id}")).await;
        assert_eq!(d["source_run_id"], run);
        assert_eq!(d["status"], "finished");
        let (_, src) = get(&s, &format!("/api/v1/runs/{run}")).await;
        assert_eq!(
            d["summary"], src["summary"],
            "the cycle analysis of the same estimates"
        );
        let (_, ev_a) = get(&s, &format!("/api/v1/runs/{run}/events")).await;
        let (_, ev_b) = get(&s, &format!("/api/v1/runs/{id}/events")).await;
        assert_eq!(ev_a, ev_b);
    }
    // The moving bank did move before the interruption (a payload off its first grid), so
    // the replay re-centred at the same samples as the resumed run did.
    let moved = estimates(&s, &resumed).await[..1_500]
        .iter()
        .any(|e| e["payload_kg"].as_f64().unwrap() > 0.25 + 1e-9);
    assert!(moved, "no re-centring before the interruption");
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replay_under_another_bank_is_a_derived_run() {
    let db = temp_db("replay-other");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    let run = stream_cell(&s, 3_000, 100, start_frame).await;
    // An inline bank: a coarser grid over a wider range, on the compact engine.
    let id = replay(
        &s,
        &run,
        json!({"bank": {"candidates": "0.2..0.8:4", "engine": "compact"}, "label": "coarse"}),
    )
    .await;
    let (_, d) = get(&s, &format!("/api/v1/runs/{id}")).await;
    assert_eq!(d["bank_id"], "inline");
    assert_eq!(d["bank_revision"], 0);
    assert_eq!(d["label"], "coarse");
    assert_eq!(d["samples"], 3_000);
    let (a, b) = (estimates(&s, &run).await, estimates(&s, &id).await);
    assert_eq!(a.len(), b.len());
    assert_ne!(a, b, "another bank gives other estimates");
    // Its samples are the source's.
    let (_, sa) = get(&s, &format!("/api/v1/runs/{run}/samples?to_seq=99")).await;
    let (_, sb) = get(&s, &format!("/api/v1/runs/{id}/samples?to_seq=99")).await;
    assert_eq!(sa["samples"], sb["samples"]);
    let (st, list) = get(&s, &format!("/api/v1/runs/{run}/replays")).await;
    assert_eq!(st, 200);
    let items = list["items"].as_array().unwrap();
    assert_eq!(items.len(), 1, "{list}");
    assert_eq!(items[0]["samples_done"], 3_000);
    let (_, only) = get(&s, &format!("/api/v1/runs?source_run_id={run}")).await;
    assert_eq!(only["items"].as_array().unwrap().len(), 1);
    // A replay is not streamed: Resume refuses it, and it is not replayed itself.
    let r = exchange(&s, vec![resume_frame(&id, 0)]).await;
    let e = r.error.expect("resume of a replay");
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    assert!(e.message().contains("is a replay of run"), "{e:?}");
    let (st, v) = post(
        &s,
        &format!("/api/v1/runs/{id}/replays"),
        r#"{"bank_id": "payload"}"#,
    )
    .await;
    assert_eq!(st, 409, "{v}");

    // Restarted, the server still knows the finished replay from the store.
    s.stop();
    let s = Server::start(&db, &[]);
    let (st, v) = get(&s, &format!("/api/v1/runs/{run}/replays/{id}")).await;
    assert_eq!((st, v["status"].as_str()), (200, Some("finished")), "{v}");
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_replays_are_refused_and_a_cancelled_one_leaves_nothing() {
    let db = temp_db("replay-bad");
    let s = Server::start(&db, &["--max-models", "50"]);
    provision(&s).await;
    let run = stream_cell(&s, 20_000, 500, start_frame).await;
    let layout = cell_frames(1, 1).1;
    let post_replay = |run: String, body: &'static str| {
        let s = &s;
        async move { post(s, &format!("/api/v1/runs/{run}/replays"), body).await }
    };
    let cases: [(&str, &str, u16, &str); 8] = [
        ("nosuchrun", r#"{"bank_id": "payload"}"#, 404, "not found"),
        (&run, r#"{"bank_id": "nosuchbank"}"#, 404, "nosuchbank"),
        (&run, r#"{}"#, 422, "bank_id"),
        (
            &run,
            r#"{"bank_id": "payload", "bank": {"candidates": "0.3,0.4"}}"#,
            422,
            "not both",
        ),
        (
            &run,
            r#"{"bank": {"candidates": "0.3,0.4", "scoring": "state_difference", "difference_sensors": [0, 7]}}"#,
            409,
            "difference_sensors",
        ),
        (
            &run,
            r#"{"bank": {"candidates": "0.3,0.4", "scoring": "bayesian", "engine": "compact"}}"#,
            409,
            "compact engine scores by output residual only",
        ),
        (
            &run,
            r#"{"bank": {"candidates": "0.1..0.9:60"}}"#,
            413,
            "at most 50",
        ),
        (
            &run,
            r#"{"bank_id": "payload", "robot_revision": 9}"#,
            404,
            "revision",
        ),
    ];
    for (id, body, status, says) in cases {
        let (st, v) = post_replay(id.to_owned(), body).await;
        assert_eq!(st, status, "{body}: {v}");
        assert!(
            v["detail"].as_str().unwrap_or("").contains(says),
            "{body}: {v}"
        );
    }
    // An open run is refused.
    let open = open_stream(&s).await;
    open.tx.send(start_frame(layout.clone())).await.unwrap();
    let started = eventually(Duration::from_secs(10), || {
        let r = open.received.clone();
        async move { !r.lock().unwrap().run_id.is_empty() }
    })
    .await;
    assert!(started);
    let open_id = open.received.lock().unwrap().run_id.clone();
    let (st, v) = post_replay(open_id, r#"{"bank_id": "payload"}"#).await;
    assert_eq!(st, 409, "{v}");
    assert!(v["detail"].as_str().unwrap().contains("is open"), "{v}");
    open.finish().await;

    // A robot revision whose sensors are not the run's layout.
    let mut robot: Value = serde_json::from_str(&robot_json()).unwrap();
    robot["sensors"].as_array_mut().unwrap().pop();
    let c = reqwest::Client::new();
    let put = c
        .put(s.url("/api/v1/robots/flashman"))
        .header("content-type", "application/json")
        .header("if-match", "\"r1\"")
        .body(robot.to_string())
        .send()
        .await
        .unwrap();
    assert_eq!(put.status().as_u16(), 200);
    let (st, v) = post_replay(
        run.clone(),
        r#"{"bank_id": "payload", "robot_revision": 2}"#,
    )
    .await;
    assert_eq!(st, 409, "{v}");
    assert!(
        v["detail"].as_str().unwrap().contains("was recorded with"),
        "{v}"
    );
    // Cancelled mid-way (a bank of 50 models over 20 000 samples takes a while in a debug
    // build): no derived run is left, finished or not.
    let (st, v) = post_replay(run.clone(), r#"{"bank": {"candidates": "0.1..0.9:50"}}"#).await;
    assert_eq!(st, 202, "{v}");
    let id = v["id"].as_str().unwrap().to_owned();
    let del = c
        .delete(s.url(&format!("/api/v1/runs/{run}/replays/{id}")))
        .send()
        .await
        .unwrap();
    assert_eq!(del.status().as_u16(), 202);
    let end = await_replay(&s, &run, &id).await;
    assert_eq!(end["status"], "cancelled", "{end}");
    let (st, _) = get(&s, &format!("/api/v1/runs/{id}")).await;
    assert_eq!(st, 404, "the cancelled replay's run is removed");
    let del = c
        .delete(s.url(&format!("/api/v1/runs/{run}/replays/{id}")))
        .send()
        .await
        .unwrap();
    assert_eq!(
        del.status().as_u16(),
        409,
        "an ended replay cannot be cancelled"
    );

    // Killed mid-replay: the restarted server removes the replay its previous process left.
    let (st, v) = post_replay(run.clone(), r#"{"bank": {"candidates": "0.1..0.9:50"}}"#).await;
    assert_eq!(st, 202, "{v}");
    let id = v["id"].as_str().unwrap().to_owned();
    let (_, d) = get(&s, &format!("/api/v1/runs/{id}")).await;
    assert_eq!(d["status"], "open", "{d}");
    s.signal("KILL");
    let mut s = s;
    let _ = s.child.wait();
    let s = Server::start(&db, &["--max-models", "50"]);
    let (st, v) = get(&s, &format!("/api/v1/runs/{id}")).await;
    assert_eq!(st, 404, "a half-done replay is gone after a crash: {v}");
    let (st, _) = get(&s, &format!("/api/v1/runs/{run}/replays/{id}")).await;
    assert_eq!(st, 404);
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_cli_replays_beside_a_running_server() {
    let db = temp_db("replay-cli");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    let run = stream_cell(&s, 2_000, 100, start_frame).await;
    let db_arg = db.display().to_string();
    let out = flexstate(&[
        "replay",
        &run,
        "--bank",
        "payload@1",
        "--database",
        &db_arg,
        "--quiet",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("× real time"), "{stderr}");
    let id = String::from_utf8(out.stdout).unwrap().trim().to_owned();
    let (_, d) = get(&s, &format!("/api/v1/runs/{id}")).await;
    assert_eq!(
        (d["status"].as_str(), d["source_run_id"].as_str()),
        (Some("finished"), Some(run.as_str())),
        "{d}"
    );
    assert_eq!(estimates(&s, &id).await, estimates(&s, &run).await);
    // Bad input is a clear error and stores nothing.
    for (args, says) in [
        (
            vec!["replay", "nosuchrun", "--bank", "payload"],
            "not found",
        ),
        (
            vec!["replay", &run, "--bank", "payload@x"],
            "revision after @",
        ),
        (vec!["replay", &run], "--bank"),
    ] {
        let mut args = args.clone();
        args.extend(["--database", &db_arg]);
        let out = flexstate(&args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?}");
        assert!(stderr.contains(says), "{args:?}: {stderr}");
    }
    let (_, only) = get(&s, &format!("/api/v1/runs?source_run_id={}", run)).await;
    assert_eq!(only["items"].as_array().unwrap().len(), 1);
    s.stop();
}

/// Streams `n` samples of the simulated cell in closed loop on bank `bank`: each sample
/// the cell makes is driven by the command the service answered for the one before, as
/// `demo` does. The run id.
async fn closed_loop_run(s: &Server, robot: &str, bank: &str, n: u64) -> String {
    use flexstate::demo::SimulatedCell;
    use flexstate::grpc::proto::estimation_service_client::EstimationServiceClient;
    use flexstate::grpc::proto::server_frame::Frame as Out;
    let mut cell = SimulatedCell::new(1000.0, 11).unwrap();
    let mut client = EstimationServiceClient::connect(s.grpc.clone())
        .await
        .unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    let mut start = with_bank(start_frame(cell.sensor_layout()), bank);
    if let Some(In::Start(x)) = &mut start.frame {
        x.robot_id = robot.into();
    }
    tx.send(start).await.unwrap();
    let mut stream = client
        .run(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let (mut run_id, mut command) = (String::new(), None);
    for k in 0..n {
        let smp = cell.next_sample_with(command).unwrap();
        tx.send(samples_frame(k, vec![smp.sample])).await.unwrap();
        if let Some(e) = smp.event {
            let frame = flexstate::grpc::proto::ClientFrame {
                frame: Some(In::Event(e)),
            };
            tx.send(frame).await.unwrap();
        }
        // Read until this sample's estimate: its command drives the next sample.
        command = loop {
            match stream
                .message()
                .await
                .unwrap()
                .expect("the stream goes on")
                .frame
            {
                Some(Out::Started(st)) => run_id = st.run_id,
                Some(Out::Estimates(e)) => {
                    if let Some(last) = e.estimates.iter().find(|x| x.seq == k) {
                        break Some(last.command_m);
                    }
                }
                _ => {}
            }
        };
    }
    tx.send(finish_frame()).await.unwrap();
    while let Some(m) = stream.message().await.unwrap() {
        if let Some(Out::Finished(_)) = m.frame {
            break;
        }
    }
    run_id
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn compare_predicts_the_residual_vibration_under_each_replays_command() {
    let db = temp_db("replay-compare");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    let (st, _) = post(
        &s,
        "/api/v1/banks?id=scheduled",
        flexstate::demo::DEMO_SCHEDULED_BANK_JSON,
    )
    .await;
    assert_eq!(st, 201);
    // 6 s of the Table 13 cycle with the pick, the scheduled LQR driving the cell.
    let run = closed_loop_run(&s, "flashman", "scheduled", 6_000).await;
    let same = replay(&s, &run, json!({"bank_id": "scheduled"})).await;
    // Another bank: a payload grid that misses the truth, and its own gains.
    let other = replay(
        &s,
        &run,
        json!({"bank": {"candidates": "0.15..0.3:4", "selection": "switching", "scheduling": {}}}),
    )
    .await;
    let (st, c) = get(&s, &format!("/api/v1/runs/{run}/compare")).await;
    assert_eq!(st, 200, "{c}");
    let (_, moves) = get(&s, &format!("/api/v1/runs/{run}/cycles")).await;
    let stored = moves["moves"].as_array().unwrap();
    let rows = c["moves"].as_array().unwrap();
    assert!(rows.len() >= 2, "{c}");
    assert_eq!(rows.len(), stored.len());
    let replays = c["replays"].as_array().unwrap();
    assert_eq!(replays.len(), 2);
    let at = |id: &str| replays.iter().position(|r| r["run_id"] == id).unwrap() + 1;
    let (i_same, i_other) = (at(&same), at(&other));
    assert_eq!(replays[i_same - 1]["diverged_samples"], 0, "{c}");
    assert!(
        replays[i_other - 1]["diverged_samples"].as_u64().unwrap() > 0,
        "{c}"
    );
    for (row, m) in rows.iter().zip(stored) {
        let sides = row["sides"].as_array().unwrap();
        let f = |k: usize, key: &str| sides[k][key].as_f64().unwrap();
        // The source's figures are the measured ones of its cycle analysis.
        assert_eq!(sides[0]["predicted"], false);
        assert!(
            (f(0, "residual_rms_m_s2") - m["residual_rms_m_s2"].as_f64().unwrap()).abs()
                <= 1e-9 * (1.0 + f(0, "residual_rms_m_s2")),
            "{row} vs {m}"
        );
        // Under the same configuration the replayed command is the one the cell applied,
        // so the prediction is the measurement (the encoder is exact in the simulated
        // cell): to 1e-9 relative.
        assert_eq!(sides[i_same]["predicted"], true);
        let (meas, pred) = (f(0, "residual_rms_m_s2"), f(i_same, "residual_rms_m_s2"));
        assert!(
            (meas - pred).abs() <= 1e-9 * (1.0 + meas),
            "move {}: {meas} vs {pred}",
            row["index"]
        );
        assert_eq!(
            sides[i_same]["payload_at_end_kg"],
            sides[0]["payload_at_end_kg"]
        );
    }
    // Drive health of the closed-loop run (the LQR damping the dwell): the truth's belt
    // is the configured one, within 2 %.
    let h = health_once_listed(&s, std::slice::from_ref(&run)).await;
    let mine = &h["runs"].as_array().unwrap()[0];
    assert_eq!(
        mine["run_id"],
        *run.as_str(),
        "replays have no health row: {h}"
    );
    assert!(
        (mine["stiffness_share"].as_f64().unwrap() - 1.0).abs() < 0.02,
        "{mine}"
    );
    // The other bank's command is a different command: a different prediction.
    let overall = |i: usize| {
        replays[i - 1]["residual_vibration_rms_predicted_m_s2"]
            .as_f64()
            .unwrap()
    };
    assert!((overall(i_other) - overall(i_same)).abs() > 1e-6, "{c}");
    // Bad input names its parameter.
    let (st, v) = get(&s, &format!("/api/v1/runs/{run}/compare?replays=nosuch")).await;
    assert_eq!(st, 422, "{v}");
    let (st, v) = get(
        &s,
        &format!("/api/v1/runs/{run}/compare?payload_tolerance_kg=-1"),
    )
    .await;
    assert_eq!(st, 422, "{v}");
    let (st, _) = get(&s, "/api/v1/runs/nosuchrun/compare").await;
    assert_eq!(st, 404);
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_tuning_report_measures_the_noise_and_judges_the_innovations() {
    let db = temp_db("tuning");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    // The cell's truth: 250 µg/√Hz (ADXL325) on every accelerometer and the gripper's
    // 0.36 kg until the pick at 3.4 s. A robot that says the tip's noise is 180 µg/√Hz.
    let g = 9.80665;
    let mut robot: Value = serde_json::from_str(&robot_json()).unwrap();
    robot["sensors"][2]["noise_density"] = json!(180e-6 * g);
    let (st, v) = post(&s, "/api/v1/robots?id=quiet-tip", &robot.to_string()).await;
    assert_eq!(st, 201, "{v}");
    let (st, v) = post(
        &s,
        "/api/v1/banks?id=on-grid",
        r#"{"candidates": "0.36,0.503", "selection": "switching", "scheduling": {}}"#,
    )
    .await;
    assert_eq!(st, 201, "{v}");
    // 3.3 s of the closed loop before the pick: the candidate is the truth, the first
    // move settles and the dwell after it is still.
    let honest = closed_loop_run(&s, "flashman", "on-grid", 3_300).await;
    let quiet = closed_loop_run(&s, "quiet-tip", "on-grid", 3_300).await;
    let report = |run: String| {
        let s = &s;
        async move {
            let (st, t) = get(s, &format!("/api/v1/runs/{run}/tuning")).await;
            assert_eq!(st, 200, "{t}");
            t
        }
    };
    let ratio = |t: &Value, k: usize| t["sensors"][k]["noise"]["ratio"].as_f64().unwrap();
    let t = report(honest).await;
    assert_eq!(t["candidate"]["values"], json!([0.36]), "{t}");
    assert!(
        t["sensors"][0]["noise"]["still_samples"].as_u64().unwrap() >= 1_000,
        "{t}"
    );
    // Measured where the model is the truth: every accelerometer's noise within 5 % of
    // the 250 µg/√Hz the cell adds, and no noise suggestion.
    for k in 0..3 {
        assert!((ratio(&t, k) - 1.0).abs() < 0.05, "sensor {k}: {t}");
    }
    let says = |t: &Value, what: &str| {
        t["suggestions"]
            .as_array()
            .unwrap()
            .iter()
            .any(|x| x["text"].as_str().unwrap().contains(what))
    };
    assert!(!says(&t, "noise density"), "{t}");
    // The quiet-tip robot: the tip's noise is 250/180 = 1.39 times what it says, named
    // with both figures; the other two sensors stay quiet.
    let t = report(quiet).await;
    assert!((ratio(&t, 2) - 250.0 / 180.0).abs() < 0.07, "{t}");
    assert!(says(&t, "tip accelerometer noise density"), "{t}");
    assert!(says(&t, "against 180 µg/√Hz configured"), "{t}");
    assert!(
        !says(&t, "cart accelerometer noise") && !says(&t, "mid accelerometer noise"),
        "{t}"
    );
    // A filter whose process noise is the truth's (none to speak of: the cell's drive is
    // exact) on the true model: its innovations are consistent, and the report says so.
    let (st, v) = post(
        &s,
        "/api/v1/banks?id=exact",
        r#"{"candidates": "0.36,0.503", "selection": "switching", "scheduling": {}, "input_std": 1e-7, "state_variance": 1e-16}"#,
    )
    .await;
    assert_eq!(st, 201, "{v}");
    let exact = closed_loop_run(&s, "flashman", "exact", 3_300).await;
    let t2 = report(exact).await;
    assert_eq!(t2["consistent"], true, "{t2}");
    assert!(says(&t2, "nothing to change"), "{t2}");
    for x in t2["sensors"].as_array().unwrap() {
        assert_eq!(x["nis"]["consistent"], true, "{x}");
    }
    // The default high-gain design on the same run: innovations smaller than it expects
    // (its process noise is deliberately large), said so per sensor.
    assert!(says(&t, "smaller than the filter expects"), "{t}");
    // Bad parameters name themselves; a moving grid is refused with the way out.
    let run = t["run_id"].as_str().unwrap().to_owned();
    let tune = |query: &str| {
        let (s, url) = (&s, format!("/api/v1/runs/{run}/tuning{query}"));
        async move { get(s, &url).await }
    };
    let (st, v) = get(&s, "/api/v1/runs/nosuchrun/tuning").await;
    assert_eq!(st, 404, "{v}");
    // 2, and past what the quantiles hold to (schemathesis found that 0.9999999999999999
    // put nulls in the report).
    for q in ["?confidence=2", "?confidence=0.9999999999999999"] {
        let (st, v) = tune(q).await;
        assert_eq!(
            (st, v["field"].as_str()),
            (422, Some("confidence")),
            "{q}: {v}"
        );
    }
    let (st, v) = tune("?confidence=0.9999&window_s=0.01&lags=1").await;
    assert_eq!(st, 200, "{v}");
    let nis = &v["sensors"][0]["nis"];
    assert!(
        nis["hi"].is_f64() && v["sensors"][0]["whiteness"]["band"].is_f64(),
        "{v}"
    );
    let (st, v) = post(
        &s,
        "/api/v1/banks?id=moving",
        r#"{"candidates": "0.15..0.25:5", "moving_dwell_s": 0.2}"#,
    )
    .await;
    assert_eq!(st, 201, "{v}");
    let moving = stream_cell(&s, 2_000, 100, |layout| {
        with_bank(start_frame(layout), "moving")
    })
    .await;
    let (st, v) = get(&s, &format!("/api/v1/runs/{moving}/tuning")).await;
    assert_eq!(st, 409, "{v}");
    assert!(
        v["detail"]
            .as_str()
            .unwrap()
            .contains("replay it under a fixed grid"),
        "{v}"
    );
    s.stop();
}

/// Robot `flashman`'s health once every run of `runs` is listed (each is identified in the
/// background after its `Finished`).
async fn health_once_listed(s: &Server, runs: &[String]) -> Value {
    for _ in 0..600 {
        let (st, h) = get(s, "/api/v1/robots/flashman/health").await;
        assert_eq!(st, 200, "{h}");
        let listed = h["runs"].as_array().unwrap();
        if runs
            .iter()
            .all(|r| listed.iter().any(|x| x["run_id"] == *r.as_str()))
        {
            return h;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("the runs' drive health was not stored within 30 s");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn drive_health_follows_a_wearing_belt_and_warns_past_the_share() {
    let db = temp_db("health");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    // Six runs of 7 s (three moves, the pick inside the first dwell), open loop, the truth
    // plant's belt 3 % softer each run; the model keeps the configured belt.
    let shares = [1.0, 0.97, 0.94, 0.91, 0.88, 0.85];
    let mut runs = Vec::new();
    for (i, share) in shares.iter().enumerate() {
        let cell =
            flexstate::demo::SimulatedCell::with_belt_share(1000.0, 20 + i as u64, *share).unwrap();
        runs.push(stream_cell_of(&s, cell, 7_000, 100, start_frame).await);
    }
    let h = health_once_listed(&s, &runs).await;
    let configured = h["configured_belt_stiffness_n_m"].as_f64().unwrap();
    assert!((configured - 2.1814e5).abs() < 1e2, "{h}");
    assert_eq!(h["warning_share"], 0.1);
    let listed = h["runs"].as_array().unwrap();
    assert_eq!(listed.len(), shares.len(), "{h}");
    for ((r, id), share) in listed.iter().zip(&runs).zip(shares) {
        assert_eq!(r["run_id"], *id.as_str(), "oldest first");
        assert!(r["windows"].as_u64().unwrap() >= 2, "{r}");
        // The identified stiffness follows the truth within 2 % (it does within 0.5 %).
        let got = r["stiffness_share"].as_f64().unwrap();
        assert!((got / share - 1.0).abs() < 0.02, "truth {share}: {r}");
        let k = &r["belt_stiffness_n_m"];
        assert!(
            k["ci95"].as_f64().unwrap() < 0.01 * k["value"].as_f64().unwrap(),
            "{r}"
        );
        // The beam modes are the model's: the belt does not move them (within 2 %).
        let beam1 = &r["beam_modes"][0];
        assert_eq!(beam1["mode"], "beam_1");
        assert!(
            (beam1["ratio_to_model"]["value"].as_f64().unwrap() - 1.0).abs() < 0.02,
            "{r}"
        );
        // The fit's residual is the sensors' noise: the plant is the model.
        assert!(
            (r["fit_residual_scale"].as_f64().unwrap() - 1.0).abs() < 0.1,
            "{r}"
        );
        // The warning fires on the run where the drop first passes 10 %: 0.88.
        assert_eq!(r["warning"], share < 0.9, "{r}");
    }
    let w = &h["warning"];
    assert_eq!(w["since_run_id"], *runs[4].as_str(), "{h}");
    assert!(
        w["message"]
            .as_str()
            .unwrap()
            .contains("below the configured"),
        "{w}"
    );
    // −3 % per run is −3000 % per 1 000 runs (within 5 %).
    let t = &h["trend"];
    assert_eq!(t["runs"], 6);
    let per_1000 = t["share_change_per_1000_runs"]["value"].as_f64().unwrap();
    assert!((per_1000 / -30.0 - 1.0).abs() < 0.05, "{t}");
    // Only the last run: no trend and the warning since it. A bad limit names itself.
    let (_, one) = get(&s, "/api/v1/robots/flashman/health?limit=1").await;
    assert_eq!(one["runs"].as_array().unwrap().len(), 1, "{one}");
    assert!(one["trend"].is_null() && one["warning"]["since_run_id"] == *runs[5].as_str());
    let (st, v) = get(&s, "/api/v1/robots/flashman/health?limit=0").await;
    assert_eq!((st, v["field"].as_str()), (422, Some("limit")), "{v}");
    let (st, _) = get(&s, "/api/v1/robots/nosuch/health").await;
    assert_eq!(st, 404);
    // The CLI against the same database: the same runs; bad input refused.
    let db_arg = db.display().to_string();
    let out = flexstate(&["health", "flashman", "--json", "--database", &db_arg]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let cli: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(cli["runs"], h["runs"]);
    let out = flexstate(&[
        "health",
        "flashman",
        "--warning-share",
        "1.5",
        "--database",
        &db_arg,
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--warning-share"));
    let out = flexstate(&["health", "nosuch", "--database", &db_arg]);
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("not found"),
        "{out:?}"
    );
    s.stop();
}

/// `start` naming `banks` (id, revision 0: the latest) as its shadow banks.
fn with_shadows(
    mut f: flexstate::grpc::proto::ClientFrame,
    banks: &[&str],
) -> flexstate::grpc::proto::ClientFrame {
    if let Some(In::Start(x)) = &mut f.frame {
        x.shadow_banks = banks
            .iter()
            .map(|b| flexstate::grpc::proto::ShadowBank {
                bank_id: (*b).into(),
                bank_revision: 0,
            })
            .collect();
    }
    f
}

/// The shadow runs of `run`, by bank id.
async fn shadows_of(s: &Server, run: &str) -> Vec<(String, String, String)> {
    let (st, v) = get(s, &format!("/api/v1/runs?source_run_id={run}")).await;
    assert_eq!(st, 200, "{v}");
    let mut out: Vec<(String, String, String)> = v["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            let f = |k: &str| r[k].as_str().unwrap_or_default().to_owned();
            (f("bank_id"), f("id"), f("status"))
        })
        .collect();
    out.sort();
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shadow_banks_step_beside_the_run_and_equal_a_replay_under_their_bank() {
    let db = temp_db("shadows");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    for (id, body) in [
        ("scheduled", flexstate::demo::DEMO_SCHEDULED_BANK_JSON),
        (
            "coarse",
            r#"{"candidates": "0.15..0.3:4", "selection": "switching", "scheduling": {}}"#,
        ),
        ("huge", r#"{"candidates": "0.05..1.0:3000"}"#),
    ] {
        let (st, v) = post(&s, &format!("/api/v1/banks?id={id}"), body).await;
        assert_eq!(st, 201, "{v}");
    }
    let (frames, layout) = cell_frames(3_000, 100);
    let mut all = vec![with_shadows(
        with_bank(start_frame(layout.clone()), "scheduled"),
        &["coarse", "payload"],
    )];
    all.extend(frames.iter().cloned());
    all.push(finish_frame());
    let r = exchange(&s, all).await;
    assert!(r.error.is_none(), "{:?}", r.error);
    let shadows = shadows_of(&s, &r.run_id).await;
    assert_eq!(shadows.len(), 2, "{shadows:?}");
    let own = estimates(&s, &r.run_id).await;
    // Only the run's own bank commands the drive: what the client got is the run's (to
    // the last bit but the one serde_json's default float parsing may lose).
    assert_eq!(r.estimates.len(), 3_000);
    for (sent, stored) in r.estimates.iter().zip(&own) {
        let stored = stored["command_m"].as_f64().unwrap();
        assert!(
            (sent.command_m - stored).abs() <= 1e-15 * stored.abs(),
            "{sent:?}"
        );
    }
    for (bank, id, status) in &shadows {
        assert_eq!(status, "finished", "{bank}");
        // A shadow's estimates are a replay's under its bank, bit for bit (equal JSON).
        let replayed = replay(&s, &r.run_id, json!({"bank_id": bank})).await;
        let (shadow, again) = (estimates(&s, id).await, estimates(&s, &replayed).await);
        assert_eq!(shadow.len(), 3_000, "{bank}");
        assert_eq!(shadow, again, "shadow {bank}");
        let (_, a) = get(&s, &format!("/api/v1/runs/{id}")).await;
        let (_, b) = get(&s, &format!("/api/v1/runs/{replayed}")).await;
        assert_eq!(a["summary"], b["summary"], "{bank}");
    }
    // Compare lists them beside the replays; the coarse grid's commands are its own.
    let (st, c) = get(&s, &format!("/api/v1/runs/{}/compare", r.run_id)).await;
    assert_eq!(st, 200, "{c}");
    let listed: Vec<&str> = c["replays"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|x| x["run_id"].as_str())
        .collect();
    for (_, id, _) in &shadows {
        assert!(listed.contains(&id.as_str()), "{c}");
    }
    let coarse = estimates(&s, &shadows.iter().find(|x| x.0 == "coarse").unwrap().1).await;
    assert!(
        coarse
            .iter()
            .zip(&own)
            .any(|(a, b)| a["command_m"] != b["command_m"])
    );

    // Refused at Start, leaving no run: five shadows, a missing bank, and one that would
    // make a 10 kHz run late (its measured cost named).
    let (_, before) = get(&s, "/api/v1/runs?limit=1000").await;
    let refused = |start: flexstate::grpc::proto::ClientFrame| {
        let s = &s;
        async move { exchange(s, vec![start]).await.error.expect("refused") }
    };
    let e = refused(with_shadows(start_frame(layout.clone()), &["payload"; 5])).await;
    assert_eq!(e.code(), Code::InvalidArgument, "{e}");
    assert_eq!(field_of(&e), "start.shadow_banks");
    let e = refused(with_shadows(start_frame(layout.clone()), &["nosuch"])).await;
    assert_eq!(e.code(), Code::NotFound, "{e}");
    let mut fast = with_shadows(start_frame(layout.clone()), &["payload", "huge"]);
    if let Some(In::Start(x)) = &mut fast.frame {
        x.sample_rate_hz = 10_000.0;
    }
    let e = refused(fast).await;
    assert_eq!(e.code(), Code::FailedPrecondition, "{e}");
    assert!(
        e.message().contains("start.shadow_banks[1]")
            && e.message().contains("'huge' steps in")
            && e.message().contains("make the run late"),
        "{e}"
    );
    let (_, after) = get(&s, "/api/v1/runs?limit=1000").await;
    assert_eq!(
        before["runs"], after["runs"],
        "a refused Start stores nothing"
    );

    // An interrupted run's shadows are removed; it resumes without them.
    let start = with_shadows(start_frame(layout.clone()), &["coarse"]);
    let cut = stream_then_vanish(&s, start, &frames[..10], 999).await;
    assert!(
        eventually(Duration::from_secs(10), || async {
            shadows_of(&s, &cut).await.is_empty()
        })
        .await,
        "{:?}",
        shadows_of(&s, &cut).await
    );
    s.stop();
}
