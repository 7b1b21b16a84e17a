//! `flexstate demo`: starts the server and drives it with a simulated FLASHMan cell acting
//! as a real gRPC client, through the Table 13 pick-and-place cycle (thesis §6.6): nine
//! moves, a 0.143 kg part picked at station 2 and dropped at station 6, three
//! accelerometers, 1 kHz. By default in closed loop: the service's bank identifies the
//! payload and its gain-scheduled LQR (§6.7–6.8) commands the drive, which the cell
//! applies to the next sample; `--open-loop` runs the thesis's identification experiment
//! (a PI loop on the cart in the cell). It prints progress, then the summary (payload
//! identified per station, cycle time, residual vibration) and where to look over REST.
//!
//! [`SimulatedCell`] is also the sample source of `flexstate loadgen`.

use std::time::{Duration, Instant};

use flexstate_core::control::{Cycle, Leg};
use flexstate_core::model::Robot;
use flexstate_core::sim::SensorNoise;
use flexstate_core::sim::plant::Plant;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use crate::client::Access;
use crate::config::{Format, parse_robot};
use crate::grpc::proto;

/// The demo robot: FLASHMan with the Table 10 parameters.
pub const DEMO_ROBOT_TOML: &str = include_str!("../examples/flashman-table10.toml");
/// Robot id the demo stores.
pub const DEMO_ROBOT_ID: &str = "flashman-table10";
/// Bank id the demo stores.
pub const DEMO_BANK_ID: &str = "table13-payload";
/// The identification bank: the §6.2–6.4 state-difference bank over 0.35–0.55 kg (Table 13),
/// for a cell that runs its own PI loop (`demo --open-loop`, the Python example, tests).
pub const DEMO_BANK_JSON: &str = r#"{"candidates": "0.35..0.55:5", "selection": "switching", "scoring": "state_difference", "weight_sharpness": 1e-4}"#;
/// Bank id of the demo's closed loop.
pub const DEMO_SCHEDULED_BANK_ID: &str = "table13-scheduled";
/// The closed-loop bank (§6.7–6.8): the output-residual bank over the same payloads with a
/// gain-scheduled LQR per candidate; the cell applies the service's command.
pub const DEMO_SCHEDULED_BANK_JSON: &str =
    r#"{"candidates": "0.35..0.55:5", "selection": "switching", "scheduling": {}}"#;
/// Gripper mass, kg, and the part it picks (Table 13).
const GRIPPER_KG: f64 = 0.36;
const PART_KG: f64 = 0.143;
/// Sample seq of the pick (just after arriving at station 2) and of the drop (station 6).
const PICK_T_S: f64 = 3.4;
const DROP_T_S: f64 = 19.4;

/// A simulated robot cell: the truth plant under a cart PID loop following the Table 13
/// cycle, with sensor noise.
pub struct SimulatedCell {
    plant: Plant,
    robot: Robot,
    cycle: Cycle,
    fs: f64,
    k: u64,
    integral: f64,
    y: Vec<f64>,
    picked: bool,
    dropped: bool,
}

/// One sample the cell produced, with an event if one happened at it.
pub struct CellSample {
    /// The sample.
    pub sample: proto::Sample,
    /// A pick or drop at this sample.
    pub event: Option<proto::Event>,
}

impl SimulatedCell {
    /// The FLASHMan cell at `sample_rate_hz`, noise from `seed`.
    pub fn new(sample_rate_hz: f64, seed: u64) -> anyhow::Result<Self> {
        let robot = Self::configured()?;
        Self::with_truth(sample_rate_hz, seed, robot.clone(), robot)
    }

    /// The cell whose truth plant's belt is `share` of the configured FLASHMan's stiffness
    /// (a worn belt); the model the service is configured with, and the sensors, stay.
    pub fn with_belt_share(sample_rate_hz: f64, seed: u64, share: f64) -> anyhow::Result<Self> {
        let robot = Self::configured()?;
        let k = robot
            .drive()
            .drive_stiffness()
            .ok_or_else(|| anyhow::anyhow!("the demo robot has no belt"))?;
        let truth = robot.with_belt_stiffness(share * k)?;
        Self::with_truth(sample_rate_hz, seed, robot, truth)
    }

    /// FLASHMan with the gripper, as configured.
    fn configured() -> anyhow::Result<Robot> {
        let base = parse_robot(DEMO_ROBOT_TOML, Format::Toml)?;
        Ok(base.with_tip_mass(GRIPPER_KG)?)
    }

    /// The cell of configured `robot` (its sensors) whose plant is `truth`.
    fn with_truth(
        sample_rate_hz: f64,
        seed: u64,
        robot: Robot,
        truth: Robot,
    ) -> anyhow::Result<Self> {
        let legs: Vec<Leg> = [0.2, 0.4, 0.2, -0.15, 0.15, -0.2, -0.4, -0.2, 0.0]
            .iter()
            .map(|&target| Leg {
                target,
                dwell_s: 3.0,
            })
            .collect();
        let cycle = Cycle::new(0.0, &legs, 3.0, 30.0)?;
        let mut plant = Plant::new(
            &truth,
            sample_rate_hz,
            2,
            SensorNoise {
                enabled: true,
                encoder_resolution: None,
                seed,
            },
        )?;
        plant.settle_at(0.0)?;
        Ok(Self {
            y: Vec::with_capacity(robot.sensors().len()),
            plant,
            robot,
            cycle,
            fs: sample_rate_hz,
            k: 0,
            integral: 0.0,
            picked: false,
            dropped: false,
        })
    }

    /// Sensor ids in sample order.
    pub fn sensor_layout(&self) -> Vec<String> {
        self.robot.sensors().iter().map(|s| s.id.clone()).collect()
    }

    /// Samples in one cycle.
    pub fn cycle_samples(&self) -> u64 {
        (self.cycle.duration_s() * self.fs).ceil() as u64 + 1
    }

    /// The next sample.
    pub fn next_sample(&mut self) -> anyhow::Result<CellSample> {
        self.next_sample_with(None)
    }

    /// The next sample, the drive commanded to `command_m` (the service's command for this
    /// sample) instead of by the cell's own PI loop when it is given.
    pub fn next_sample_with(&mut self, command_m: Option<f64>) -> anyhow::Result<CellSample> {
        let t = self.k as f64 / self.fs;
        let mut event = None;
        if !self.picked && t >= PICK_T_S {
            self.picked = true;
            self.plant.set_tip_mass(GRIPPER_KG + PART_KG)?;
            event = Some(proto::Event {
                seq: self.k,
                kind: Some(proto::event::Kind::Pick(proto::Pick {
                    mass_kg: Some(PART_KG),
                })),
            });
        }
        if !self.dropped && t >= DROP_T_S {
            self.dropped = true;
            self.plant.set_tip_mass(GRIPPER_KG)?;
            event = Some(proto::Event {
                seq: self.k,
                kind: Some(proto::event::Kind::Drop(proto::Drop {})),
            });
        }
        let r = self.cycle.at(t).0;
        let u = match command_m {
            Some(u) if u.is_finite() => u,
            _ => {
                // The thesis's identification loop: PI on the cart position (kp 0.2, ki 1).
                let e = r - self.plant.measured_input(self.plant.drive_position());
                self.integral += e / self.fs;
                r + 0.2 * e + self.integral
            }
        };
        let sensors = self.robot.sensors().to_vec();
        self.plant.measure(&sensors, u, &mut self.y);
        let sample = proto::Sample {
            seq: self.k,
            t_ns: (t * 1e9) as i64,
            drive_position_m: self.plant.measured_input(u),
            accelerations_m_s2: self.y.clone(),
            setpoint_m: Some(r),
            joint_angles_rad: Vec::new(),
        };
        self.plant.step(u);
        self.k += 1;
        Ok(CellSample { sample, event })
    }
}

/// Prints the run's drive-health line (`GET /api/v1/robots/{id}/health`), once the server
/// has identified it (in the background after `Finished`; at most 30 s).
async fn print_health(client: &reqwest::Client, http: &str, run_id: &str) -> anyhow::Result<()> {
    use crate::service::health::{Figure, RunHealth};
    let mut found = None;
    for _ in 0..300 {
        let mut h: serde_json::Value = client
            .get(format!(
                "{http}/api/v1/robots/{DEMO_ROBOT_ID}/health?limit=10"
            ))
            .send()
            .await?
            .error_for_status()?
            .json()
            .await?;
        let runs: Vec<RunHealth> = serde_json::from_value(h["runs"].take())?;
        if let Some(r) = runs.into_iter().find(|r| r.run_id == run_id) {
            found = Some((r, h["warning"]["message"].take()));
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let Some((r, warning)) = found else {
        println!("drive health: not identified within 30 s (see the server's log)");
        return Ok(());
    };
    if r.belt_stiffness_n_m.is_none() {
        println!(
            "drive health: not identified: {}",
            r.note
                .as_deref()
                .unwrap_or("no window identified the drive mode")
        );
        return Ok(());
    }
    println!(
        "drive health ({} windows): drive mode {} Hz, ζ {}; belt stiffness {} N/m, {} of the configured{}",
        r.windows,
        Figure::show(r.drive_natural_hz, 3),
        Figure::show(r.drive_damping_ratio, 4),
        Figure::show(r.belt_stiffness_n_m, 0),
        r.stiffness_share
            .map_or("—".to_owned(), |s| format!("{s:.3}")),
        warning
            .as_str()
            .map_or(String::new(), |m| format!("\n  WARNING: {m}"))
    );
    Ok(())
}

/// Stores the demo robot and bank over REST unless they exist. Returns nothing on success.
pub async fn provision(client: &reqwest::Client, http: &str) -> anyhow::Result<()> {
    let robot: toml::Value = toml::from_str(DEMO_ROBOT_TOML)?;
    let robot_json = serde_json::to_string(&robot)?;
    for (path, id, body) in [
        ("robots", DEMO_ROBOT_ID, robot_json.as_str()),
        ("banks", DEMO_BANK_ID, DEMO_BANK_JSON),
        ("banks", DEMO_SCHEDULED_BANK_ID, DEMO_SCHEDULED_BANK_JSON),
    ] {
        ensure_config(client, http, path, id, body).await?;
    }
    Ok(())
}

/// Stores one configuration (`path`: `robots` or `banks`) as `id` over REST, unless that id
/// exists already.
pub async fn ensure_config(
    client: &reqwest::Client,
    http: &str,
    path: &str,
    id: &str,
    body: &str,
) -> anyhow::Result<()> {
    let url = format!("{http}/api/v1/{path}?id={id}");
    let resp = client
        .post(&url)
        .header("content-type", "application/json")
        .body(body.to_owned())
        .send()
        .await?;
    let status = resp.status().as_u16();
    if status != 201 && status != 409 {
        anyhow::bail!(
            "POST {url}: {status} {}",
            resp.text().await.unwrap_or_default()
        );
    }
    Ok(())
}

/// What a streamed run gave.
#[derive(Debug, Default)]
pub struct StreamOutcome {
    /// Run id.
    pub run_id: String,
    /// Estimates received.
    pub estimates: u64,
    /// Highest Ack.
    pub acked: Option<u64>,
    /// Finished summary.
    pub summary: Option<proto::RunSummary>,
    /// The runs of the shadow banks, in the order named.
    pub shadow_run_ids: Vec<String>,
}

/// How [`stream`] runs the cycle.
#[derive(Debug, Clone, Copy)]
pub struct StreamSetup<'a> {
    /// Unthrottled instead of in real time.
    pub fast: bool,
    /// Samples per frame in open loop.
    pub batch: usize,
    /// The dashboard's address: print progress and the run's live page.
    pub progress: Option<&'a str>,
    /// One sample per frame, the cell applying the service's command (the gain-scheduled
    /// LQR of `DEMO_SCHEDULED_BANK_JSON`) to the next sample, as a real cell's inner
    /// position loop would; otherwise the cell runs its own PI loop.
    pub closed_loop: bool,
    /// Shadow banks the Start names (stored bank ids).
    pub shadow_banks: &'a [String],
}

/// Streams the whole cycle to `grpc` as `how` says.
pub async fn stream(
    access: &Access,
    grpc: &str,
    mut cell: SimulatedCell,
    how: StreamSetup<'_>,
) -> anyhow::Result<StreamOutcome> {
    let StreamSetup {
        fast,
        batch,
        progress,
        closed_loop,
        shadow_banks,
    } = how;
    let fs = cell.fs;
    let mut client = access.grpc(grpc).await?;
    let (tx, rx) = mpsc::channel::<proto::ClientFrame>(64);
    let start = proto::ClientFrame {
        frame: Some(proto::client_frame::Frame::Start(proto::Start {
            robot_id: DEMO_ROBOT_ID.into(),
            robot_revision: 0,
            bank_id: if closed_loop {
                DEMO_SCHEDULED_BANK_ID
            } else {
                DEMO_BANK_ID
            }
            .into(),
            bank_revision: 0,
            sample_rate_hz: fs,
            sensor_layout: cell.sensor_layout(),
            label: if closed_loop {
                "demo: Table 13 pick and place, scheduled LQR through the service"
            } else {
                "demo: Table 13 pick and place, identification (PI loop in the cell)"
            }
            .into(),
            reply_every: if closed_loop { 1 } else { 10 },
            shadow_banks: shadow_banks
                .iter()
                .map(|b| proto::ShadowBank {
                    bank_id: b.clone(),
                    bank_revision: 0,
                })
                .collect(),
        })),
    };
    tx.send(start).await?;
    let mut responses = client
        .run(access.request(ReceiverStream::new(rx))?)
        .await?
        .into_inner();
    let total = cell.cycle_samples();
    let batch = batch.max(1);
    // Closed loop: the producer waits for each sample's command before the next.
    let (cmd_tx, mut cmd_rx) = mpsc::channel::<f64>(4);
    let producer = tokio::spawn(async move {
        let t0 = Instant::now();
        let mut k = 0;
        while k < total {
            let mut samples = Vec::with_capacity(batch);
            let first = k;
            let mut events = Vec::new();
            while samples.len() < batch && k < total {
                let command = if closed_loop && k > 0 {
                    match cmd_rx.recv().await {
                        Some(u) => Some(u),
                        None => return Ok(()),
                    }
                } else {
                    None
                };
                let s = cell.next_sample_with(command)?;
                if let Some(e) = s.event {
                    events.push(e);
                }
                samples.push(s.sample);
                k += 1;
            }
            if !fast {
                let due = t0 + Duration::from_secs_f64(k as f64 / fs);
                tokio::time::sleep_until(due.into()).await;
            }
            let frame = proto::ClientFrame {
                frame: Some(proto::client_frame::Frame::Samples(proto::Samples {
                    first_seq: first,
                    samples,
                })),
            };
            if tx.send(frame).await.is_err() {
                return Ok(());
            }
            for e in events {
                let f = proto::ClientFrame {
                    frame: Some(proto::client_frame::Frame::Event(e)),
                };
                if tx.send(f).await.is_err() {
                    return Ok(());
                }
            }
        }
        let finish = proto::ClientFrame {
            frame: Some(proto::client_frame::Frame::Finish(proto::Finish {})),
        };
        let _ = tx.send(finish).await;
        anyhow::Ok(())
    });
    let mut out = StreamOutcome::default();
    let mut last_print = 0u64;
    while let Some(frame) = responses.message().await? {
        match frame.frame {
            Some(proto::server_frame::Frame::Started(s)) => {
                out.run_id = s.run_id;
                out.shadow_run_ids = s.shadow_run_ids;
                if let Some(http) = progress {
                    println!(
                        "run {} started: {} candidate models, robot revision {}, bank revision {}\nWatch it live: {http}/runs/{}/live",
                        out.run_id, s.models, s.robot_revision, s.bank_revision, out.run_id
                    );
                }
            }
            Some(proto::server_frame::Frame::Estimates(e)) => {
                out.estimates += e.estimates.len() as u64;
                if closed_loop && let Some(last) = e.estimates.last() {
                    let _ = cmd_tx.send(last.command_m).await;
                }
                if let Some(last) = e.estimates.last()
                    && progress.is_some()
                    && last.seq >= last_print + 1000
                {
                    last_print = last.seq;
                    println!(
                        "  t = {:5.1} s  tip {:+.4} m  payload {:.3} kg  command {:+.4} m{}",
                        last.seq as f64 / fs,
                        last.tip_position_m,
                        last.payload_kg,
                        last.command_m,
                        if last.flags.as_ref().is_some_and(|f| f.low_excitation) {
                            "  (holding: low excitation)"
                        } else {
                            ""
                        }
                    );
                }
            }
            Some(proto::server_frame::Frame::Ack(a)) => out.acked = Some(a.durable_up_to_seq),
            Some(proto::server_frame::Frame::Finished(f)) => out.summary = f.summary,
            None => {}
        }
    }
    producer.await??;
    Ok(out)
}

/// `flexstate demo`: serve, provision, stream the cycle, print the summary.
pub async fn run(
    args: &crate::cli::DemoArgs,
    settings: &crate::settings::ServeSettings,
) -> anyhow::Result<()> {
    let signal = crate::app::shutdown_signal()?;
    let app = crate::app::App::start(settings).await?;
    // The demo's clients trust the certificates in the server's own chain file (so it must
    // hold the CA: WebPKI refuses a CA certificate as the server's own); a store with
    // tokens needs `FLEXSTATE_TOKEN`.
    let access = Access {
        ca: settings.tls_cert.clone(),
        token: std::env::var("FLEXSTATE_TOKEN").ok(),
    };
    let scheme = if access.ca.is_some() { "https" } else { "http" };
    let http = format!("{scheme}://{}", app.http_addr);
    let grpc = format!("{scheme}://{}", app.grpc_addr);
    let client = access.http()?;
    println!(
        "flexstate serving gRPC on {} and HTTP on {}",
        app.grpc_addr, app.http_addr
    );
    provision(&client, &http).await?;
    println!(
        "Table 13 pick-and-place cycle: FLASHMan, 0.36 kg gripper, 0.143 kg part picked at station 2 and dropped at station 6; 1 kHz{}",
        if args.fast {
            ", unthrottled (--fast)"
        } else {
            " in real time"
        }
    );
    if args.open_loop {
        println!(
            "identification: the cell runs a PI loop on the cart; bank {DEMO_BANK_ID} (state-difference scoring) estimates"
        );
    } else {
        println!(
            "closed loop: bank {DEMO_SCHEDULED_BANK_ID} identifies the payload and its gain-scheduled LQR commands the drive; the cell applies each command to the next sample"
        );
    }
    let share = args.truth_belt_share;
    if !(share > 0.0 && share <= 4.0) {
        anyhow::bail!("--truth-belt-share: {share} is outside (0, 4]");
    }
    let cell = SimulatedCell::with_belt_share(1000.0, 1, share)?;
    if share != 1.0 {
        println!("the cell's belt is at {share} of the configured stiffness (--truth-belt-share)");
    }
    let started = Instant::now();
    let how = StreamSetup {
        fast: args.fast,
        batch: if args.open_loop { args.batch } else { 1 },
        progress: Some(&http),
        closed_loop: !args.open_loop,
        shadow_banks: &args.shadow_bank,
    };
    let out = stream(&access, &grpc, cell, how).await?;
    let wall = started.elapsed().as_secs_f64();
    let summary = out
        .summary
        .ok_or_else(|| anyhow::anyhow!("the server sent no summary for run {}", out.run_id))?;
    let cycles: serde_json::Value = client
        .get(format!("{http}/api/v1/runs/{}/cycles", out.run_id))
        .send()
        .await?
        .error_for_status()?
        .json()
        .await?;
    println!(
        "\nrun {}: {} samples ({:.1} s of robot time in {:.1} s), every sample acknowledged up to seq {}",
        out.run_id,
        summary.samples,
        summary.duration_s,
        wall,
        out.acked.map_or_else(|| "-".into(), |a| a.to_string())
    );
    println!(
        "{:<6} {:>8} {:>8} {:>10} {:>10} {:>14} {:>12}",
        "move", "from m", "to m", "motion s", "settle s", "resid RMS m/s²", "payload kg"
    );
    if let Some(moves) = cycles["moves"].as_array() {
        for m in moves {
            let f = |k: &str| m[k].as_f64();
            println!(
                "{:<6} {:>8.3} {:>8.3} {:>10.3} {:>10} {:>14.3} {:>12.3}",
                m["index"].as_u64().unwrap_or(0) + 1,
                f("from_m").unwrap_or(f64::NAN),
                f("to_m").unwrap_or(f64::NAN),
                f("motion_time_s").unwrap_or(f64::NAN),
                f("settle_time_s").map_or_else(|| "—".into(), |v| format!("{v:.3}")),
                f("residual_rms_m_s2").unwrap_or(f64::NAN),
                f("payload_at_end_kg").unwrap_or(f64::NAN),
            );
        }
    }
    println!(
        "mean cycle time (motion + settle) {} s; residual vibration {:.3} m/s² RMS; final payload {:.3} kg (truth {GRIPPER_KG} kg; {:.3} kg with the part)",
        summary
            .cycle_time_s
            .map_or_else(|| "—".into(), |v| format!("{v:.3}")),
        summary.residual_vibration_rms_m_s2,
        summary.final_payload_kg,
        GRIPPER_KG + PART_KG
    );
    print_health(&client, &http, &out.run_id).await?;
    for (bank, id) in args.shadow_bank.iter().zip(&out.shadow_run_ids) {
        println!("shadow bank {bank}: run {id}");
    }
    if !out.shadow_run_ids.is_empty() {
        println!(
            "Per move, each bank's payload and residual vibration: {http}/api/v1/runs/{}/compare",
            out.run_id
        );
    }
    println!(
        "\nThe run's plots and cycle table: {http}/runs/{}   all runs: {http}/",
        out.run_id
    );
    println!("The stored run over REST:");
    for p in [
        "",
        "/cycles",
        "/estimates?every=100",
        "/events",
        "/export.csv",
    ] {
        println!("  {http}/api/v1/runs/{}{p}", out.run_id);
    }
    println!("  {http}/openapi.json   {http}/metrics");
    if args.exit {
        return app.shutdown().await;
    }
    println!("\nServing until Ctrl-C.");
    app.run_until(signal).await
}
