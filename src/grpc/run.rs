//! `EstimationService.Run`: one task per stream reads the client's frames, opens (or
//! resumes) the run, feeds its session (`service::session`, on a bank worker) through a
//! bounded channel
//! and, when the run ends, waits for the store, sends the final `Ack` and `Finished` (or
//! the error). A second small task forwards the store's durable seq as `Ack`s.
//!
//! tonic's timeouts do not bound a stream, so the idle timeout and the maximum run
//! duration are enforced here; on shutdown every stream commits, acknowledges and ends
//! with UNAVAILABLE naming the run to resume.

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use super::convert;
use super::proto;
use super::proto::client_frame::Frame as In;
use super::proto::server_frame::Frame as Out;
use super::stream::{
    Driver, DriverParts, FINAL_SEND, ReplyLimits, Tx, forward_acks, next_frame, read_frames,
    store_gave_up,
};
use crate::error::ServiceError;
use crate::service::finalize::{analyse_stored, tip_sensor};
use crate::service::machine::{MAX_RESEND_WINDOW, MachineSettings, RunMachine};
use crate::service::workers::OnBlockingPool;
use crate::service::{ActiveRun, AppState};
use crate::store::writer::Durable;
use crate::store::{NewRun, RunRow};

/// Outbound frames buffered per stream.
const OUTBOUND: usize = 64;
/// Longest wait for the store when a run ends, beyond its failure timeout.
const COMMIT_WAIT: Duration = Duration::from_secs(5);

/// The tonic service.
#[derive(Debug, Clone)]
pub struct EstimationService {
    state: AppState,
}

impl EstimationService {
    /// A service over the shared state.
    pub fn new(state: AppState) -> Self {
        Self { state }
    }
}

use convert::frame;

#[tonic::async_trait]
impl proto::estimation_service_server::EstimationService for EstimationService {
    type RunStream = ReceiverStream<Result<proto::ServerFrame, Status>>;

    async fn run(
        &self,
        request: Request<Streaming<proto::ClientFrame>>,
    ) -> Result<Response<Self::RunStream>, Status> {
        let (tx, rx) = mpsc::channel(OUTBOUND);
        let state = self.state.clone();
        let inbound = request.into_inner();
        tokio::spawn(async move {
            if let Err(e) = drive(state, inbound, tx.clone()).await {
                let _ = tokio::time::timeout(FINAL_SEND, tx.send(Err(e.to_status()))).await;
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }
}

/// A run opened by Start or Resume, ready to take samples.
struct Opened {
    run: RunRow,
    robot: flexstate_core::model::Robot,
    driver: Driver,
    _claim: ActiveRun,
    durable: Arc<watch::Sender<Durable>>,
}

async fn drive(
    state: AppState,
    mut inbound: Streaming<proto::ClientFrame>,
    tx: Tx,
) -> Result<(), ServiceError> {
    let mut shutdown = state.shutdown.clone();
    let first = tokio::select! {
        f = next_frame(&state, &mut inbound) => f?,
        _ = async { shutdown.wait_for(|s| *s).await.map(|_| ()) } => None,
    };
    if *state.shutdown.borrow() {
        return Err(ServiceError::Unavailable(
            "the server is shutting down".into(),
        ));
    }
    let Some(first) = first else {
        return Ok(());
    };
    state.check_writable()?;
    let opened = match first {
        In::Start(s) => start(&state, s, &tx).await?,
        In::Resume(r) => resume(&state, r, &tx).await?,
        In::Samples(_) | In::Event(_) | In::Finish(_) => {
            state.metrics.reject("before_start");
            return Err(ServiceError::precondition(
                "stream",
                "the first frame must be start or resume",
            ));
        }
    };
    let Opened {
        run,
        robot,
        mut driver,
        _claim,
        durable,
    } = opened;
    // Acks: forward every durable seq the writer publishes.
    let acks = tokio::spawn(forward_acks(durable.subscribe(), tx.clone()));
    let outcome = read_frames(&state, &mut inbound, &mut driver, &run.id, &durable).await;
    let (finished, outcome) = match outcome {
        Ok(finished) => (finished, None),
        Err(e) => (false, Some(e)),
    };
    let end = driver.finish(outcome).await;
    let error = end.error;
    // Wait until the store has everything the run thread accepted (or gave it up).
    let mut drx = durable.subscribe();
    let target = end.last_seq;
    let committed = tokio::time::timeout(state.limits.store_failure_timeout + COMMIT_WAIT, async {
        drx.wait_for(|d| d.failed || target.is_none_or(|t| d.seq >= Some(t)))
            .await
            .map(|_| ())
    })
    .await;
    acks.abort();
    let d = durable.borrow().clone();
    // The run's status is settled before anything more is sent: a client that stopped
    // reading can hold the final frames back, never the store.
    let error = if d.failed {
        Some(store_gave_up(&run.id, d.seq))
    } else if committed.is_err() {
        Some(ServiceError::Unavailable(format!(
            "the store did not commit in time; everything up to the last Ack is stored: resume run {}",
            run.id
        )))
    } else {
        error
    };
    if error.is_some() || !finished {
        state.mark_interrupted(&run.id).await;
    }
    if let Some(seq) = d.seq.filter(|_| !d.failed && committed.is_ok()) {
        send_final(
            &tx,
            Out::Ack(proto::Ack {
                durable_up_to_seq: seq,
            }),
        )
        .await;
    }
    if let Some(e) = error {
        return Err(e);
    }
    if !finished {
        return Ok(());
    }
    let run = state.store.get_run(&run.id).await?;
    let (summary, moves) = analyse_stored(&state.store, &run, tip_sensor(&run, &robot)).await?;
    let json = serde_json::to_value(&summary).map_err(|e| ServiceError::Internal(e.to_string()))?;
    state
        .store
        .finalize_run(&run.id, "finished", &json, &moves)
        .await?;
    send_final(
        &tx,
        Out::Finished(proto::Finished {
            summary: Some(summary.to_proto(&run.id)),
        }),
    )
    .await;
    Ok(())
}

/// Sends one of a stream's last frames (final Ack, Finished), waiting at most
/// [`FINAL_SEND`] for room: a client that does not read gets them only if it starts again.
async fn send_final(tx: &Tx, f: Out) {
    let _ = tokio::time::timeout(FINAL_SEND, tx.send(Ok(frame(f)))).await;
}

/// The machine of `run`: its settings from the run row, the bank configuration and the
/// server's limits, over the built bank.
fn new_machine(
    state: &AppState,
    run: &RunRow,
    bank: &crate::api::bank::BankConfig,
    built: flexstate_core::estimate::bank::Bank,
) -> RunMachine {
    let fs = run.sample_rate_hz;
    let settings = MachineSettings {
        sample_rate_hz: fs,
        sensor_ids: run.sensor_layout.clone(),
        reply_every: run.reply_every.max(1),
        report_weights: bank.report_weights,
        // At most 100 ms of samples per chunk.
        chunk_samples: state
            .limits
            .chunk_samples
            .min(((fs * 0.1) as usize).max(1))
            .min(crate::store::MAX_CHUNK_SAMPLES),
        warmup_samples: (bank.weight_time_constant_s.unwrap_or(1.0) * fs) as u64,
        // 10 s of samples.
        resend_window: ((fs * 10.0) as u64).clamp(1000, MAX_RESEND_WINDOW),
    };
    RunMachine::new(
        settings,
        built,
        Box::new(OnBlockingPool),
        state.metrics.clone(),
    )
}

/// What a driver over a machine of `run` needs.
fn driver_parts(
    state: &AppState,
    run: &RunRow,
    tx: &Tx,
    durable: &Arc<watch::Sender<Durable>>,
) -> DriverParts {
    DriverParts {
        run_id: Arc::from(run.id.as_str()),
        tx: tx.clone(),
        writer: state.writer.clone(),
        durable: durable.clone(),
        metrics: state.metrics.clone(),
        workers: state.workers.clone(),
        limits: ReplyLimits {
            coalesce_limit: state.limits.coalesce_limit,
            drop_limit: state.limits.drop_limit,
        },
        heavy_step_ns: state.limits.heavy_step_ns,
    }
}

async fn build_bank(
    state: &AppState,
    robot: &flexstate_core::model::Robot,
    bank: &crate::api::bank::BankConfig,
    fs: f64,
) -> Result<flexstate_core::estimate::bank::Bank, ServiceError> {
    let spec = bank
        .to_spec(
            robot.sensors().len(),
            flexstate_core::estimate::bank::MAX_MODELS,
            &|f| format!("bank.{f}"),
        )
        .map_err(|e| match e {
            crate::api::ConfigError::Invalid { field, reason } => {
                ServiceError::precondition(field, reason)
            }
            other => ServiceError::precondition("bank", other.to_string()),
        })?;
    let count: usize = spec.axes.iter().map(|a| a.values.len()).product();
    state.check_models("bank.candidates", count)?;
    let robot = robot.clone();
    tokio::task::spawn_blocking(move || {
        flexstate_core::estimate::bank::Bank::new(&robot, spec, fs, 0.0)
    })
    .await
    .map_err(|e| ServiceError::Internal(e.to_string()))?
    .map_err(|e| ServiceError::precondition("bank", format!("does not fit the robot: {e}")))
}

fn state_names(n: usize) -> Vec<String> {
    let modes = n / 2;
    (0..n)
        .map(|i| {
            if i < modes {
                format!("eta_{}", i + 1)
            } else {
                format!("eta_dot_{}", i - modes + 1)
            }
        })
        .collect()
}

async fn start(state: &AppState, s: proto::Start, tx: &Tx) -> Result<Opened, ServiceError> {
    check_id("start.robot_id", &s.robot_id)?;
    check_id("start.bank_id", &s.bank_id)?;
    if !(s.sample_rate_hz.is_finite() && s.sample_rate_hz > 0.0 && s.sample_rate_hz <= 100_000.0) {
        return Err(ServiceError::invalid(
            "start.sample_rate_hz",
            format!("{} Hz: allowed (0, 100000]", s.sample_rate_hz),
        ));
    }
    if s.label.len() > 256 {
        return Err(ServiceError::invalid("start.label", "at most 256 bytes"));
    }
    let rev = |r: u64| (r != 0).then_some(r);
    let (robot_rev, robot) = state.robot(&s.robot_id, rev(s.robot_revision)).await?;
    let (bank_rev, bank) = state.bank(&s.bank_id, rev(s.bank_revision)).await?;
    let configured: Vec<&str> = robot.sensors().iter().map(|x| x.id.as_str()).collect();
    if s.sensor_layout
        .iter()
        .map(String::as_str)
        .ne(configured.iter().copied())
    {
        state.metrics.reject("sensor_layout");
        // The client's layout is echoed only when it is no longer than the robot's.
        let given = if s.sensor_layout.len() <= configured.len() {
            format!("[{}]", s.sensor_layout.join(", "))
        } else {
            format!("{} sensors", s.sensor_layout.len())
        };
        return Err(ServiceError::invalid(
            "start.sensor_layout",
            format!(
                "{} does not match robot '{}' revision {}: its sensors are [{}], in that order",
                crate::error::truncated(&given, crate::error::MAX_ECHO_BYTES),
                s.robot_id,
                robot_rev.revision,
                configured.join(", ")
            ),
        ));
    }
    let run_id = uuid::Uuid::new_v4().simple().to_string();
    let claim = state.claim(&run_id)?;
    let built = build_bank(state, &robot, &bank, s.sample_rate_hz).await?;
    let n = built.new_estimate().state.len();
    let new = NewRun {
        id: run_id.clone(),
        robot_id: s.robot_id.clone(),
        robot_revision: robot_rev.revision,
        bank_id: s.bank_id.clone(),
        bank_revision: bank_rev.revision,
        label: s.label.clone(),
        sample_rate_hz: s.sample_rate_hz,
        sensor_layout: s.sensor_layout.clone(),
        state_dim: n,
        reply_every: u64::from(s.reply_every).max(1),
    };
    state.store.create_run(&new).await?;
    let run = state.store.get_run(&run_id).await?;
    let durable = Arc::new(watch::channel(Durable::default()).0);
    let models = built.len() as u32;
    let machine = new_machine(state, &run, &bank, built);
    let driver = Driver::new(machine, driver_parts(state, &run, tx, &durable));
    tracing::info!(run = %run_id, robot = %s.robot_id, bank = %s.bank_id, models, "run started");
    tx.send(Ok(frame(Out::Started(proto::Started {
        run_id,
        robot_revision: robot_rev.revision,
        bank_revision: bank_rev.revision,
        models,
        state_names: state_names(n),
    }))))
    .await
    .map_err(|_| ServiceError::Unavailable("client gone".into()))?;
    Ok(Opened {
        run,
        robot,
        driver,
        _claim: claim,
        durable,
    })
}

/// Longest robot, bank or run id a frame may name, bytes (REST ids are at most 64, run ids
/// 32): a longer one is refused before it is looked up or echoed.
const MAX_ID_BYTES: usize = 128;

fn check_id(field: &str, id: &str) -> Result<(), ServiceError> {
    if id.is_empty() {
        return Err(ServiceError::invalid(field, "is required"));
    }
    if id.len() > MAX_ID_BYTES {
        return Err(ServiceError::invalid(
            field,
            format!("{} bytes; an id has at most {MAX_ID_BYTES}", id.len()),
        ));
    }
    Ok(())
}

async fn resume(state: &AppState, r: proto::Resume, tx: &Tx) -> Result<Opened, ServiceError> {
    check_id("resume.run_id", &r.run_id)?;
    let run = state.store.get_run(&r.run_id).await?;
    if run.status == "finished" {
        return Err(ServiceError::precondition(
            format!("run {}", run.id),
            "is finished; start a new run",
        ));
    }
    // An Ack never went past the durable seq: a client that says otherwise would resend
    // from past a gap.
    if r.last_acked_seq > run.durable_seq.unwrap_or(0) {
        return Err(ServiceError::precondition(
            "resume.last_acked_seq",
            format!(
                "is {}, but run {} is stored only up to {}; resend from the last Ack this run sent",
                r.last_acked_seq,
                run.id,
                run.durable_seq
                    .map_or_else(|| "no sample".to_owned(), |d| format!("seq {d}"))
            ),
        ));
    }
    let claim = state.claim(&run.id)?;
    let (_, robot) = state.robot(&run.robot_id, Some(run.robot_revision)).await?;
    let (_, bank) = state.bank(&run.bank_id, Some(run.bank_revision)).await?;
    let built = build_bank(state, &robot, &bank, run.sample_rate_hz).await?;
    let models = built.len() as u32;
    let durable = Arc::new(
        watch::channel(Durable {
            seq: run.durable_seq,
            failed: false,
        })
        .0,
    );
    // The bank's state is rebuilt by replaying the stored samples: deterministic, so the
    // resumed run continues exactly where the acknowledged part ended.
    let stored = state.store.samples(&run, 0, u64::MAX).await?;
    let mut machine = new_machine(state, &run, &bank, built);
    // The estimates of what the client resends as duplicates (after its last Ack, within
    // the resend window) come from the store.
    let mut missed = Vec::new();
    if let Some(d) = run.durable_seq {
        let (from, to) = machine.missed_seqs(r.last_acked_seq, d);
        let every = machine.settings().reply_every;
        missed = state
            .store
            .estimates(&run, from, to)
            .await?
            .iter()
            .filter(|e| e.head.seq.is_multiple_of(every))
            .map(|e| convert::estimate(&e.head, &e.state, &[], &run.sensor_layout))
            .collect();
    }
    let machine = tokio::task::spawn_blocking(move || machine.replay(&stored).map(|()| machine))
        .await
        .map_err(|e| ServiceError::Internal(e.to_string()))??;
    let mut driver = Driver::new(machine, driver_parts(state, &run, tx, &durable));
    driver.resend(missed);
    state.store.set_run_status(&run.id, "open").await?;
    let n = run.state_dim;
    tracing::info!(run = %run.id, durable = ?run.durable_seq, client_acked = r.last_acked_seq, "run resumed");
    tx.send(Ok(frame(Out::Started(proto::Started {
        run_id: run.id.clone(),
        robot_revision: run.robot_revision,
        bank_revision: run.bank_revision,
        models,
        state_names: state_names(n),
    }))))
    .await
    .map_err(|_| ServiceError::Unavailable("client gone".into()))?;
    if let Some(seq) = run.durable_seq {
        let _ = tx
            .send(Ok(frame(Out::Ack(proto::Ack {
                durable_up_to_seq: seq,
            }))))
            .await;
    }
    Ok(Opened {
        run,
        robot,
        driver,
        _claim: claim,
        durable,
    })
}
