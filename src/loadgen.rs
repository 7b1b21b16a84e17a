//! `flexstate loadgen`: N simulated robots, each on its own connection and stream, sending
//! samples at a fixed rate in batches, measuring sample→estimate and sample→ack latency
//! and (with `--server-pid`) the server's CPU time per sample from /proc. And
//! `flexstate echo-server`: the naive baseline, a tonic stream that answers every sample
//! with an estimate of the same shape and does nothing else (no bank, no store), to compare
//! against in the same session.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::Serialize;
use tokio::sync::{Mutex, mpsc};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::demo::{DEMO_ROBOT_ID, SimulatedCell, ensure_config, provision};
use crate::grpc::proto;
use crate::grpc::proto::client_frame::Frame as In;
use crate::grpc::proto::server_frame::Frame as Out;

/// What the load generator measured.
#[derive(Debug, Serialize)]
pub struct LoadReport {
    /// Robots (streams).
    pub robots: usize,
    /// Samples per frame.
    pub batch: usize,
    /// Sample rate per robot, Hz.
    pub rate_hz: f64,
    /// Wall time of the measurement, s.
    pub seconds: f64,
    /// Samples sent, over all robots.
    pub samples: u64,
    /// Estimates received.
    pub estimates: u64,
    /// Streams that ended with an error.
    pub failed_streams: usize,
    /// Sample → estimate latency percentiles, µs (send of a frame to its last estimate).
    pub estimate_latency_us: Percentiles,
    /// Sample → ack latency percentiles, ms (send of a frame to the Ack covering it).
    pub ack_latency_ms: Percentiles,
    /// Server CPU time (user + system) over the measurement, s (with --server-pid).
    pub server_cpu_s: Option<f64>,
    /// Server CPU per sample, µs.
    pub server_cpu_us_per_sample: Option<f64>,
    /// Server CPU as a share of one core.
    pub server_cores_busy: Option<f64>,
    /// The one robot on `--heavy-bank`, measured apart (the fields above cover the
    /// others only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub heavy: Option<HeavyReport>,
}

/// What the robot on the heavy bank saw.
#[derive(Debug, Serialize)]
pub struct HeavyReport {
    /// Samples it sent.
    pub samples: u64,
    /// Whether its stream ended with an error.
    pub failed: bool,
    /// Its sample → estimate latency, µs.
    pub estimate_latency_us: Percentiles,
    /// Its sample → ack latency, ms.
    pub ack_latency_ms: Percentiles,
}

/// p50 / p90 / p99 / max.
#[derive(Debug, Default, Serialize)]
pub struct Percentiles {
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
    /// Observations.
    pub count: usize,
}

fn percentiles(mut v: Vec<f64>) -> Percentiles {
    if v.is_empty() {
        return Percentiles::default();
    }
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    Percentiles {
        p50: at(0.5),
        p90: at(0.9),
        p99: at(0.99),
        max: v[v.len() - 1],
        count: v.len(),
    }
}

/// CPU time of a process, s, from /proc (Linux; clock ticks at the usual 100 Hz).
fn cpu_seconds(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name (which is in parentheses and may hold spaces).
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = f.get(11)?.parse().ok()?;
    let stime: f64 = f.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0)
}

#[derive(Default)]
struct Stats {
    samples: u64,
    estimates: u64,
    failed: usize,
    est_us: Vec<f64>,
    ack_ms: Vec<f64>,
}

/// Options of a load run.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// gRPC endpoint, `http://host:port`.
    pub grpc: String,
    /// REST endpoint to provision the robot and bank (`None` against the echo server).
    pub http: Option<String>,
    /// Streams.
    pub robots: usize,
    /// Samples per frame.
    pub batch: usize,
    /// Samples per second per robot.
    pub rate_hz: f64,
    /// Measurement time, s.
    pub seconds: f64,
    /// Server process for CPU accounting.
    pub server_pid: Option<u32>,
    /// The bank configuration every robot runs (JSON, as `POST /api/v1/banks`).
    pub bank_json: String,
    /// One more robot on this bank (JSON), started with the others and measured apart: the
    /// mixed heavy/light case.
    pub heavy_bank_json: Option<String>,
    /// CA and token.
    pub access: crate::client::Access,
}

/// The id under which `loadgen` stores `bank_json` (a hash of it, so a changed
/// configuration gets its own id).
fn bank_id(bank_json: &str) -> String {
    // FNV-1a, 64 bit.
    let h = bank_json.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    });
    format!("loadgen-{h:016x}")
}

/// Runs the load and reports.
pub async fn run(o: &LoadOptions) -> anyhow::Result<LoadReport> {
    if let Some(http) = &o.http {
        let client = o.access.http()?;
        provision(&client, http).await?;
        for json in std::iter::once(&o.bank_json).chain(&o.heavy_bank_json) {
            ensure_config(&client, http, "banks", &bank_id(json), json).await?;
        }
    } else if o.heavy_bank_json.is_some() {
        anyhow::bail!("--heavy-bank needs --http (the echo server runs no bank)");
    }
    // 10 s of the simulated cell, looped.
    let mut cell = SimulatedCell::new(o.rate_hz, 3)?;
    let layout = cell.sensor_layout();
    let pattern: Arc<Vec<proto::Sample>> = Arc::new(
        (0..10_000)
            .map(|_| cell.next_sample().map(|s| s.sample))
            .collect::<anyhow::Result<_>>()?,
    );
    let stats = Arc::new(Mutex::new(Stats::default()));
    let heavy_stats = Arc::new(Mutex::new(Stats::default()));
    let cpu0 = o.server_pid.and_then(cpu_seconds);
    let t0 = Instant::now();
    let mut tasks = Vec::new();
    let heavy = o.heavy_bank_json.as_ref().map(|b| (o.robots, b.clone()));
    let robots = (0..o.robots)
        .map(|r| (r, o.bank_json.clone(), stats.clone()))
        .chain(heavy.map(|(r, b)| (r, b, heavy_stats.clone())));
    for (r, bank, stats) in robots {
        let o = o.clone();
        let layout = layout.clone();
        let pattern = pattern.clone();
        tasks.push(tokio::spawn(async move {
            // Spread the robots' ticks over one frame period.
            let period = Duration::from_secs_f64(o.batch as f64 / o.rate_hz);
            tokio::time::sleep(period.mul_f64(r as f64 / o.robots as f64)).await;
            let ok = robot(&o, &bank, layout, pattern, &stats).await;
            if let Err(e) = ok {
                eprintln!("robot {r}: {e:#}");
                stats.lock().await.failed += 1;
            }
        }));
    }
    for t in tasks {
        let _ = t.await;
    }
    let wall = t0.elapsed().as_secs_f64();
    let cpu = cpu0
        .zip(o.server_pid.and_then(cpu_seconds))
        .map(|(a, b)| b - a);
    let s = std::mem::take(&mut *stats.lock().await);
    let h = std::mem::take(&mut *heavy_stats.lock().await);
    let heavy = o.heavy_bank_json.as_ref().map(|_| HeavyReport {
        samples: h.samples,
        failed: h.failed > 0,
        estimate_latency_us: percentiles(h.est_us),
        ack_latency_ms: percentiles(h.ack_ms),
    });
    let all_samples = s.samples + h.samples;
    Ok(LoadReport {
        robots: o.robots,
        batch: o.batch,
        rate_hz: o.rate_hz,
        seconds: wall,
        samples: s.samples,
        estimates: s.estimates,
        failed_streams: s.failed,
        estimate_latency_us: percentiles(s.est_us),
        ack_latency_ms: percentiles(s.ack_ms),
        server_cpu_s: cpu,
        server_cpu_us_per_sample: cpu.map(|c| c * 1e6 / all_samples.max(1) as f64),
        server_cores_busy: cpu.map(|c| c / wall),
        heavy,
    })
}

async fn robot(
    o: &LoadOptions,
    bank_json: &str,
    layout: Vec<String>,
    pattern: Arc<Vec<proto::Sample>>,
    stats: &Mutex<Stats>,
) -> anyhow::Result<()> {
    let mut client = o.access.grpc(&o.grpc).await?;
    let (tx, rx) = mpsc::channel::<proto::ClientFrame>(64);
    tx.send(proto::ClientFrame {
        frame: Some(In::Start(proto::Start {
            robot_id: DEMO_ROBOT_ID.into(),
            robot_revision: 0,
            bank_id: bank_id(bank_json),
            bank_revision: 0,
            sample_rate_hz: o.rate_hz,
            sensor_layout: layout,
            label: "loadgen".into(),
            reply_every: 1,
            shadow_banks: Vec::new(),
        })),
    })
    .await?;
    let mut inbound = client
        .run(o.access.request(ReceiverStream::new(rx))?)
        .await?
        .into_inner();
    // Stream once the run is open, as a cell does: latency is measured in steady state,
    // not behind a hundred Starts that arrive at once.
    match inbound.message().await?.and_then(|f| f.frame) {
        Some(Out::Started(_)) => {}
        other => anyhow::bail!("expected Started, got {other:?}"),
    }
    let total = (o.seconds * o.rate_hz).round() as u64;
    let batch = o.batch.max(1) as u64;
    let period = Duration::from_secs_f64(batch as f64 / o.rate_hz);
    // (last seq of the frame, send time), oldest first; read by the receiver.
    let sent: Arc<std::sync::Mutex<VecDeque<(u64, Instant)>>> = Arc::default();
    let sent_rx = sent.clone();
    let receiver = tokio::spawn(async move {
        let mut est_us = Vec::new();
        let mut ack_ms = Vec::new();
        let mut estimates = 0u64;
        let mut acked_upto: Option<u64> = None;
        let mut ack_queue: VecDeque<(u64, Instant)> = VecDeque::new();
        while let Some(f) = inbound.message().await? {
            let now = Instant::now();
            match f.frame {
                Some(Out::Estimates(e)) => {
                    estimates += e.estimates.len() as u64;
                    if let Some(last) = e.estimates.last() {
                        let mut q = sent_rx.lock().map_err(|_| anyhow::anyhow!("poisoned"))?;
                        while let Some(&(seq, t)) = q.front() {
                            if seq > last.seq {
                                break;
                            }
                            q.pop_front();
                            // Every frame up to this estimate is answered now (several
                            // frames' estimates may share one reply).
                            est_us.push((now - t).as_secs_f64() * 1e6);
                            ack_queue.push_back((seq, t));
                        }
                    }
                }
                Some(Out::Ack(a)) => {
                    acked_upto = Some(a.durable_up_to_seq);
                    while let Some(&(seq, t)) = ack_queue.front() {
                        if seq > a.durable_up_to_seq {
                            break;
                        }
                        ack_queue.pop_front();
                        ack_ms.push((now - t).as_secs_f64() * 1e3);
                    }
                }
                _ => {}
            }
        }
        anyhow::Ok((estimates, est_us, ack_ms, acked_upto))
    });
    let mut ticker = tokio::time::interval(period);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
    let mut seq = 0u64;
    while seq < total {
        ticker.tick().await;
        let n = batch.min(total - seq);
        let samples: Vec<proto::Sample> = (seq..seq + n)
            .map(|k| {
                let mut s = pattern[(k % pattern.len() as u64) as usize].clone();
                s.seq = k;
                s.t_ns = (k as f64 * 1e9 / o.rate_hz) as i64;
                s
            })
            .collect();
        let last = seq + n - 1;
        if let Ok(mut q) = sent.lock() {
            q.push_back((last, Instant::now()));
        }
        tx.send(proto::ClientFrame {
            frame: Some(In::Samples(proto::Samples {
                first_seq: seq,
                samples,
            })),
        })
        .await?;
        seq += n;
    }
    tx.send(proto::ClientFrame {
        frame: Some(In::Finish(proto::Finish {})),
    })
    .await?;
    let (estimates, est_us, ack_ms, _) = receiver.await??;
    drop(tx);
    let mut s = stats.lock().await;
    s.samples += total;
    s.estimates += estimates;
    s.est_us.extend(est_us);
    s.ack_ms.extend(ack_ms);
    Ok(())
}

/// The naive baseline: answers every sample with an estimate of the same shape.
#[derive(Debug, Clone, Default)]
pub struct EchoService;

#[tonic::async_trait]
impl proto::estimation_service_server::EstimationService for EchoService {
    type RunStream = ReceiverStream<Result<proto::ServerFrame, Status>>;

    async fn run(
        &self,
        request: Request<Streaming<proto::ClientFrame>>,
    ) -> Result<Response<Self::RunStream>, Status> {
        let mut inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(64);
        tokio::spawn(async move {
            while let Ok(Some(f)) = inbound.message().await {
                let out = match f.frame {
                    Some(In::Start(_)) => Out::Started(proto::Started {
                        run_id: "echo".into(),
                        ..Default::default()
                    }),
                    Some(In::Samples(b)) => Out::Estimates(proto::Estimates {
                        estimates: b
                            .samples
                            .iter()
                            .map(|s| proto::Estimate {
                                seq: s.seq,
                                state: vec![0.0; 6],
                                tip_position_m: s.drive_position_m,
                                command_m: s.drive_position_m,
                                flags: Some(proto::EstimateFlags::default()),
                                ..Default::default()
                            })
                            .collect(),
                    }),
                    Some(In::Finish(_)) => Out::Finished(proto::Finished::default()),
                    _ => continue,
                };
                let done = matches!(out, Out::Finished(_));
                if tx
                    .send(Ok(proto::ServerFrame { frame: Some(out) }))
                    .await
                    .is_err()
                    || done
                {
                    break;
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }
}

/// Serves the echo baseline on `addr` until Ctrl-C, printing the bound address.
pub async fn echo_server(addr: std::net::SocketAddr) -> anyhow::Result<()> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    println!(
        "flexstate echo-server listening grpc={}",
        listener.local_addr()?
    );
    tonic::transport::Server::builder()
        .add_service(proto::estimation_service_server::EstimationServiceServer::new(EchoService))
        .serve_with_incoming_shutdown(
            tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true)),
            crate::app::shutdown_signal()?,
        )
        .await?;
    Ok(())
}
