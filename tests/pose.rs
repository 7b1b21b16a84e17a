//! Black-box tests of a pose-scheduled run (issue 21 §3): the two-link arm of
//! `examples/chain/two-link.toml` stored over REST, a bank scheduled over its elbow angle
//! (`poses_deg`), and a simulated cell streaming its accelerometers with the measured
//! elbow angle in every sample (`Sample.joint_angles_rad`). The server's estimates are the
//! core bank's on the same samples bit for bit (also for the same arm on a hub), the angles
//! are stored (samples JSON, CSV) and a resumed run and a replay move the bank through the
//! same poses; samples without their angle, or a pose schedule on a robot without joints,
//! are refused naming the key.

use flexstate::config::{AnyRobot, Format, parse_any_robot};
use flexstate::grpc::proto;
use flexstate_core::estimate::bank::Bank;
use flexstate_core::model::ModelSource;
use flexstate_core::sim::{ChainPlant, JointMotion, SensorNoise};
use serde_json::{Value, json};
use tonic::Code;

mod common;
use common::*;

const ARM: &str = "examples/chain/two-link.toml";
/// The core pose-bank test's bank: seven payloads 0.10–0.40 kg on a 15° grid.
const SCHEDULED: &str = r#"{"candidates": "0.1..0.4:7", "poses_deg": "0..150:11",
    "low_gain_noise_factor": 1e4, "weight_sharpness": 10}"#;
/// The same bank fixed at one pose of that grid.
fn fixed(pose_deg: f64) -> String {
    SCHEDULED.replace("0..150:11", &pose_deg.to_string())
}
const SECONDS: f64 = 8.0;
const PICK_S: f64 = 3.0;

/// The same arm on a hub (`examples/chain/two-link-hub.toml`).
const HUB_ARM: &str = "examples/chain/two-link-hub.toml";

fn arm() -> flexstate_core::model::ChainRobot {
    chain_in(ARM)
}

fn chain_in(file: &str) -> flexstate_core::model::ChainRobot {
    let text = std::fs::read_to_string(file).unwrap();
    match parse_any_robot(&text, Format::Toml).unwrap() {
        AnyRobot::Chain(r) => r,
        _ => panic!("{file} is a chain"),
    }
}

/// The elbow 0° → 150° → 0° over the run (a cosine profile).
const ELBOW: JointMotion = JointMotion {
    from_rad: 0.0,
    to_rad: 150.0 * std::f64::consts::PI / 180.0,
    period_s: Some(SECONDS),
};

/// The cart between 0 and 0.1 m every 2 s (a 1 − cos ramp over 0.5 s, then a dwell).
fn belt_m(t: f64) -> f64 {
    let k = (t / 2.0).floor();
    let s = (t - 2.0 * k).min(0.5) / 0.5;
    let from = if k as i64 % 2 == 0 { 0.0 } else { 0.1 };
    from + (0.1 - 2.0 * from) * 0.5 * (1.0 - (std::f64::consts::PI * s).cos())
}

/// The cell: the arm simulated with four modes per link (the bank's models have three),
/// ADXL325 noise, 0.15 kg until the pick and 0.35 kg after. Its samples, and the true
/// forearm tip displacement at each.
fn cell() -> (Vec<proto::Sample>, Vec<f64>) {
    cell_of(&arm(), belt_m, &[ELBOW], SECONDS)
}

/// [`cell`] for `robot` over `seconds`, its drive's input following `drive(t)` and its
/// joints `joints`.
fn cell_of(
    robot: &flexstate_core::model::ChainRobot,
    drive: fn(f64) -> f64,
    joints: &[JointMotion],
    seconds: f64,
) -> (Vec<proto::Sample>, Vec<f64>) {
    let noise = SensorNoise {
        enabled: true,
        encoder_resolution: None,
        seed: 3,
    };
    let mut plant = ChainPlant::new(robot, 4, 1000.0, noise).unwrap();
    let (mut samples, mut tips) = (Vec::new(), Vec::new());
    let mut y = Vec::new();
    for k in 0..(seconds * 1000.0) as u64 {
        let t = k as f64 * 1e-3;
        let (pose, u): (Vec<f64>, f64) = (joints.iter().map(|j| j.at(t)).collect(), drive(t));
        let payload = if t < PICK_S { 0.15 } else { 0.35 };
        plant.set(&pose, payload).unwrap();
        plant.measure(u, &mut y);
        tips.push(plant.tip_position_m());
        samples.push(proto::Sample {
            seq: k,
            t_ns: k as i64 * 1_000_000,
            drive_position_m: u,
            accelerations_m_s2: y.clone(),
            setpoint_m: None,
            joint_angles_rad: pose,
        });
        plant.step(u);
    }
    (samples, tips)
}

fn start(bank: &str) -> proto::ClientFrame {
    start_on("arm", &["cart", "elbow", "tip"], bank)
}

fn start_on(robot: &str, sensors: &[&str], bank: &str) -> proto::ClientFrame {
    let mut f = start_frame(sensors.iter().map(|s| s.to_string()).collect());
    if let Some(proto::client_frame::Frame::Start(s)) = &mut f.frame {
        s.robot_id = robot.into();
        s.bank_id = bank.into();
    }
    f
}

fn frames(samples: &[proto::Sample]) -> Vec<proto::ClientFrame> {
    samples
        .chunks(100)
        .map(|c| samples_frame(c[0].seq, c.to_vec()))
        .collect()
}

async fn stream(s: &Server, bank: &str, samples: &[proto::Sample]) -> Received {
    stream_from(s, start(bank), samples).await
}

async fn stream_from(s: &Server, start: proto::ClientFrame, samples: &[proto::Sample]) -> Received {
    let mut all = vec![start];
    all.extend(frames(samples));
    all.push(finish_frame());
    let r = exchange(s, all).await;
    assert!(r.error.is_none(), "{:?}", r.error);
    r
}

async fn stored_estimates(s: &Server, run: &str) -> Vec<Value> {
    let (st, v) = get(s, &format!("/api/v1/runs/{run}/estimates")).await;
    assert_eq!(st, 200, "{v}");
    v["estimates"].as_array().unwrap().clone()
}

/// The RMS error of a run's tip estimate, mm: its state read at the measured pose with
/// the bank's coordinates (the same at every pose, so a bank fixed at one pose is judged
/// on its model, not on projecting the tip along the wrong normal).
fn tip_rms_mm(r: &Received, samples: &[proto::Sample], tips: &[f64]) -> f64 {
    tip_rms_mm_on(&arm(), r, samples, tips)
}

fn tip_rms_mm_on(
    robot: &flexstate_core::model::ChainRobot,
    r: &Received,
    samples: &[proto::Sample],
    tips: &[f64],
) -> f64 {
    let coords = flexstate_core::model::chain_lpv::ChainLpv::new(robot, 3).unwrap();
    let sum: f64 = r
        .estimates
        .iter()
        .map(|e| {
            let k = e.seq as usize;
            let row = coords.position_row(&samples[k].joint_angles_rad, coords.length_m());
            let tip: f64 = row.iter().zip(&e.state).map(|(a, b)| a * b).sum();
            (tip - tips[k]).powi(2)
        })
        .sum();
    1e3 * (sum / r.estimates.len() as f64).sqrt()
}

/// Asserts that `run`'s estimates are, bit for bit, those of the core bank `bank_json`
/// builds for `robot` stepped on `samples` at their joint angles (one code path,
/// deterministic).
fn assert_core_bank_gives(
    run: &Received,
    robot: &flexstate_core::model::ChainRobot,
    bank_json: &str,
    samples: &[proto::Sample],
) {
    let config: flexstate::config::bank::BankConfig = serde_json::from_str(bank_json).unwrap();
    let spec = config.checked_spec(robot.sensors().len(), 1000).unwrap();
    let plan = config.pose_plan(&|f| f.to_owned()).unwrap();
    let source = ModelSource::Chain(robot.clone());
    let mut bank = Bank::from_plan(&source, spec, plan.as_ref(), 1000.0, 0.0).unwrap();
    let mut est = bank.new_estimate();
    assert_eq!(run.estimates.len(), samples.len());
    for (smp, got) in samples.iter().zip(&run.estimates) {
        bank.set_pose(&smp.joint_angles_rad).unwrap();
        bank.step(smp.drive_position_m, &smp.accelerations_m_s2, &mut est)
            .unwrap();
        assert_eq!(got.seq, smp.seq);
        assert_eq!(got.state, est.state.as_slice(), "seq {}", smp.seq);
        assert_eq!(got.payload_kg, est.parameters[0], "seq {}", smp.seq);
    }
}

/// Stores the robot file `file` as `id` over REST.
async fn store_robot(s: &Server, id: &str, file: &str) {
    let text = std::fs::read_to_string(file).unwrap();
    let r = post_as(
        s,
        &format!("/api/v1/robots?id={id}"),
        "application/toml",
        &text,
    )
    .await;
    assert_eq!(r.status().as_u16(), 201, "{}", r.text().await.unwrap());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pose_scheduled_run_follows_the_elbow_through_the_service() {
    let db = temp_db("pose-run");
    let s = Server::start(&db, &[]);
    store_robot(&s, "arm", ARM).await;
    let grid: Vec<f64> = (0..=10).map(|k| 15.0 * k as f64).collect();
    let (st, v) = post(&s, "/api/v1/banks?id=scheduled", SCHEDULED).await;
    assert_eq!(st, 201, "{v}");
    for p in &grid {
        let (st, v) = post(&s, &format!("/api/v1/banks?id=fixed-{p}"), &fixed(*p)).await;
        assert_eq!(st, 201, "{v}");
    }
    let (samples, tips) = cell();
    let n = samples.len();

    // The run through the service, against the core bank on the same samples: every
    // estimate equal bit for bit (one code path, deterministic).
    let run = stream(&s, "scheduled", &samples).await;
    assert_eq!(run.estimates.len(), n);
    // The state is the chain's pose-independent coordinates and rates.
    assert_eq!(run.state_names.len(), run.estimates[0].state.len());
    assert_eq!(run.state_names[0], "q_1");
    assert!(run.state_names.last().unwrap().starts_with("q_dot_"));
    assert_core_bank_gives(&run, &arm(), SCHEDULED, &samples);
    // The payload within one candidate step (0.05 kg) before and after the pick, and the
    // tip error at most half the best bank fixed at one grid pose (figures in the README).
    let before = run.estimates[(PICK_S * 1000.0) as usize - 1].payload_kg;
    let after = run.estimates[n - 1].payload_kg;
    assert!((before - 0.15).abs() <= 0.05, "before the pick {before} kg");
    assert!((after - 0.35).abs() <= 0.05, "after the pick {after} kg");
    let sched_mm = tip_rms_mm(&run, &samples, &tips);
    let mut best = (f64::INFINITY, 0.0, 0.0);
    for p in &grid {
        let r = stream(&s, &format!("fixed-{p}"), &samples).await;
        let mm = tip_rms_mm(&r, &samples, &tips);
        println!(
            "fixed at {p}°: tip RMS {mm:.3} mm, ends at {} kg",
            r.estimates[n - 1].payload_kg
        );
        if mm < best.0 {
            best = (mm, *p, r.estimates[n - 1].payload_kg);
        }
    }
    println!(
        "pose-scheduled run: {before} kg before the pick, {after} kg after; tip RMS {sched_mm:.3} mm against {:.3} mm for the best fixed bank ({}°, ending at {} kg)",
        best.0, best.1, best.2
    );
    assert!(sched_mm <= 0.5 * best.0, "{sched_mm} mm against {best:?}");

    // The angles are stored with the samples: JSON and CSV.
    let id = &run.run_id;
    let (st, v) = get(&s, &format!("/api/v1/runs/{id}")).await;
    assert_eq!((st, &v["joint_count"]), (200, &json!(1)), "{v}");
    let (st, page) = get(
        &s,
        &format!("/api/v1/runs/{id}/samples?from_seq=4000&to_seq=4001"),
    )
    .await;
    assert_eq!(st, 200, "{page}");
    assert_eq!(
        page["samples"][1]["joint_angles_rad"],
        json!(samples[4001].joint_angles_rad)
    );
    let csv = reqwest::get(format!(
        "{}/api/v1/runs/{id}/export.csv?from_seq=10&to_seq=10",
        s.http
    ))
    .await
    .unwrap()
    .text()
    .await
    .unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let row: Vec<&str> = lines.next().unwrap().split(',').collect();
    let k = header
        .iter()
        .position(|h| *h == "joint_1_angle_rad")
        .expect("{header:?}");
    assert_eq!(
        row[k].parse::<f64>().unwrap(),
        samples[10].joint_angles_rad[0]
    );

    // The run's plots draw (no fixed model predicts a pose-scheduled state, so no
    // predicted outputs); the tuning report, which judges fixed candidate models, refuses.
    let (st, series) = get(&s, &format!("/api/v1/runs/{id}/series?width=100")).await;
    assert_eq!(st, 200, "{series}");
    let (st, p) = get(&s, &format!("/api/v1/runs/{id}/tuning")).await;
    assert_eq!(st, 409, "{p}");
    assert!(
        p["detail"].as_str().unwrap().contains("pose-scheduled"),
        "{p}"
    );

    // A replay under the run's own bank moves it through the stored poses: the same
    // estimates, bit for bit (equal JSON values are equal f64s).
    let replay = replay(&s, id, json!({"bank_id": "scheduled", "bank_revision": 1})).await;
    assert_eq!(
        stored_estimates(&s, id).await,
        stored_estimates(&s, &replay).await
    );

    // A run cut after 2 500 samples and resumed continues exactly: the bank is rebuilt by
    // replaying the stored samples, angles included.
    let all = frames(&samples);
    let cut = stream_then_vanish(&s, start("scheduled"), &all[..25], 2_499).await;
    let mut rest = vec![resume_frame(&cut, 2_499)];
    rest.extend(all[25..].iter().cloned());
    rest.push(finish_frame());
    let r = exchange(&s, rest).await;
    assert!(r.error.is_none(), "{:?}", r.error);
    assert_eq!(
        stored_estimates(&s, &cut).await,
        stored_estimates(&s, id).await
    );
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_arm_on_a_hub_streams_a_pose_scheduled_run_like_the_core_bank() {
    // The same arm turned by a hub (its motor angle 0 → 0.3 rad and back every 2 s): the
    // server's estimates equal the core bank's bit for bit, the payload within one
    // candidate step before and after the pick, and the tip at most half the error of the
    // bank fixed at the file's 45°. Measured: 0.15 then 0.35 kg, tip 0.534 mm against
    // 2.657 mm.
    let db = temp_db("pose-hub");
    let s = Server::start(&db, &[]);
    store_robot(&s, "arm-hub", HUB_ARM).await;
    for (id, bank) in [
        ("scheduled", SCHEDULED.to_owned()),
        ("fixed-45", fixed(45.0)),
    ] {
        let (st, v) = post(&s, &format!("/api/v1/banks?id={id}"), &bank).await;
        assert_eq!(st, 201, "{v}");
    }
    let robot = chain_in(HUB_ARM);
    let (samples, tips) = cell_of(&robot, |t| 3.0 * belt_m(t), &[ELBOW], SECONDS);
    let sensors = ["upper", "elbow", "tip"];
    let run = stream_from(&s, start_on("arm-hub", &sensors, "scheduled"), &samples).await;
    assert_core_bank_gives(&run, &robot, SCHEDULED, &samples);
    let n = samples.len();
    let before = run.estimates[(PICK_S * 1000.0) as usize - 1].payload_kg;
    let after = run.estimates[n - 1].payload_kg;
    assert!((before - 0.15).abs() <= 0.05, "before the pick {before} kg");
    assert!((after - 0.35).abs() <= 0.05, "after the pick {after} kg");
    let fixed = stream_from(&s, start_on("arm-hub", &sensors, "fixed-45"), &samples).await;
    let (sched_mm, fixed_mm) = (
        tip_rms_mm_on(&robot, &run, &samples, &tips),
        tip_rms_mm_on(&robot, &fixed, &samples, &tips),
    );
    println!(
        "hub: {before} then {after} kg, tip {sched_mm:.3} mm against {fixed_mm:.3} mm fixed at 45°"
    );
    assert!(
        sched_mm <= 0.5 * fixed_mm,
        "{sched_mm} mm against {fixed_mm} mm"
    );
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_three_link_run_is_scheduled_over_both_joints() {
    // examples/chain/three-link.toml with a bank over elbow × wrist (`poses_deg` one string
    // per joint): 4 s of the cell with both joints swinging, each sample carrying its two
    // angles. The server's estimates equal the core bank's bit for bit; one grid for the
    // two joints is refused at the start naming `bank.poses_deg`, and a sample with one
    // angle naming the sample's `joint_angles_rad`.
    let db = temp_db("pose-three");
    let s = Server::start(&db, &[]);
    let file = "examples/chain/three-link.toml";
    store_robot(&s, "three", file).await;
    let both = r#"{"candidates": "0.1..0.4:7", "poses_deg": ["0..150:6", "-60..60:5"],
        "modes_per_link": 2, "low_gain_noise_factor": 1e4, "weight_sharpness": 10}"#;
    let one = both.replace(r#"["0..150:6", "-60..60:5"]"#, r#""0..150:6""#);
    for (id, bank) in [("both", both), ("one", one.as_str())] {
        let (st, v) = post(&s, &format!("/api/v1/banks?id={id}"), bank).await;
        assert_eq!(st, 201, "{v}");
    }
    let robot = chain_in(file);
    let wrist = JointMotion {
        from_rad: -std::f64::consts::FRAC_PI_3,
        to_rad: std::f64::consts::FRAC_PI_3,
        period_s: Some(7.0),
    };
    let (samples, _) = cell_of(&robot, belt_m, &[ELBOW, wrist], 4.0);
    let sensors = ["cart", "elbow", "wrist", "tip"];
    let run = stream_from(&s, start_on("three", &sensors, "both"), &samples).await;
    let config: flexstate::config::bank::BankConfig = serde_json::from_str(both).unwrap();
    let plan = config.pose_plan(&|f| f.to_owned()).unwrap();
    assert_eq!(plan.as_ref().map(|p| p.grid_len()), Some(30));
    assert_core_bank_gives(&run, &robot, both, &samples);
    let refused = exchange(&s, vec![start_on("three", &sensors, "one")]).await;
    let e = refused.error.expect("one grid for two joints");
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    assert_eq!(field_of(&e), "bank.poses_deg", "{e:?}");
    let mut short = samples[..10].to_vec();
    short[5].joint_angles_rad.pop();
    let mut all = vec![start_on("three", &sensors, "both")];
    all.extend(frames(&short));
    let r = exchange(&s, all).await;
    let e = r.error.expect("a sample with one angle");
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(e.message().contains("joint_angles_rad"), "{e:?}");
    s.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn joint_angles_are_required_where_the_robot_has_joints_and_refused_elsewhere() {
    let db = temp_db("pose-refusals");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    store_robot(&s, "arm", ARM).await;
    let (st, _) = post(&s, "/api/v1/banks?id=scheduled", SCHEDULED).await;
    assert_eq!(st, 201);
    let (samples, _) = cell();

    // A chain's sample without its angle, with two, with a NaN: INVALID_ARGUMENT naming it.
    for (angles, field) in [
        (vec![], "samples.samples[1].joint_angles_rad"),
        (vec![0.1, 0.2], "samples.samples[1].joint_angles_rad"),
        (vec![f64::NAN], "samples.samples[1].joint_angles_rad[0]"),
    ] {
        let mut bad = samples[..2].to_vec();
        bad[1].joint_angles_rad = angles;
        let r = exchange(&s, vec![start("scheduled"), samples_frame(0, bad)]).await;
        let e = r.error.expect("refused");
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        assert_eq!(field_of(&e), field, "{e:?}");
    }
    // A link robot's sample with an angle.
    let (mut link, layout) = cell_samples(2);
    link[0].joint_angles_rad = vec![0.5];
    let r = exchange(
        &s,
        vec![start_frame(layout.clone()), samples_frame(0, link)],
    )
    .await;
    let e = r.error.expect("refused");
    assert_eq!(field_of(&e), "samples.samples[0].joint_angles_rad", "{e:?}");
    assert!(e.message().contains("no joints"), "{e:?}");

    // A pose schedule on the link robot: FAILED_PRECONDITION naming the key.
    let mut f = start_frame(layout);
    if let Some(proto::client_frame::Frame::Start(x)) = &mut f.frame {
        x.bank_id = "scheduled".into();
    }
    let r = exchange(&s, vec![f]).await;
    let e = r.error.expect("refused");
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    assert_eq!(field_of(&e), "bank.poses_deg", "{e:?}");

    // Absurd schedules are refused when stored, naming the key.
    for (body, key) in [
        (
            r#"{"candidates": "0.1,0.2", "poses_deg": "90,45"}"#,
            "poses_deg",
        ),
        (
            r#"{"candidates": "0.1,0.2", "poses_deg": "0..90:500"}"#,
            "poses_deg",
        ),
        (
            r#"{"candidates": "0.1,0.2", "poses_deg": "0;10"}"#,
            "poses_deg",
        ),
        (
            r#"{"candidates": "0.1,0.2", "poses_deg": "0,90", "modes_per_link": 9}"#,
            "modes_per_link",
        ),
        (
            r#"{"candidates": "0.1,0.2", "modes_per_link": 2}"#,
            "modes_per_link",
        ),
    ] {
        let (st, v) = post(&s, "/api/v1/banks?id=absurd", body).await;
        assert_eq!(st, 422, "{body}: {v}");
        assert!(v.to_string().contains(key), "{body}: {v}");
    }
    s.stop();
}
