//! `EstimationService.Run`: one task per stream (on the shard that owns its connection)
//! takes the first frame, opens or resumes the run (`service::runs`), answers `Started`,
//! hands the frames to the run's driver (`grpc::stream`) and, when the stream ends,
//! settles the run with the store, sends the final `Ack` and `Finished` (or the error). A
//! second small task forwards the store's durable seq as `Ack`s.
//!
//! tonic's timeouts do not bound a stream, so the idle timeout and the maximum run
//! duration are enforced here; on shutdown every stream commits, acknowledges and ends
//! with UNAVAILABLE naming the run to resume.

use std::sync::Arc;

use futures_util::FutureExt;

use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use super::convert::{self, frame};
use super::frames::Credential;
use super::frames::{forward_acks, next_frame, read_frames};
use super::proto;
use super::proto::client_frame::Frame as In;
use super::proto::server_frame::Frame as Out;
use super::stream::{Driver, DriverParts, FINAL_SEND, ReplyLimits, ShadowTarget, Tx};
use crate::auth::{Caller, Credentials, Role, bearer};
use crate::error::ServiceError;
use crate::listen::Peer;
use crate::service::AppState;
use crate::service::runs::{self, OpenRun};
use crate::service::shadows::{self, ShadowRun};
use crate::store::RunRow;
use crate::store::writer::Durable;

/// Outbound frames buffered per stream.
const OUTBOUND: usize = 64;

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

#[tonic::async_trait]
impl proto::estimation_service_server::EstimationService for EstimationService {
    type RunStream = ReceiverStream<Result<proto::ServerFrame, Status>>;

    async fn run(
        &self,
        request: Request<Streaming<proto::ClientFrame>>,
    ) -> Result<Response<Self::RunStream>, Status> {
        // A run stream needs an operator's token (or client certificate) once
        // authentication is on.
        let secret = request
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(bearer)
            .map(str::to_owned);
        let peer = request
            .extensions()
            .get::<Peer>()
            .cloned()
            .unwrap_or_default();
        let creds = Credentials {
            secret: secret.as_deref(),
            subject: peer.subject.as_ref(),
        };
        let identity = self
            .state
            .auth
            .check(&self.state.store, creds, Role::Operator)
            .await
            .map_err(|e| e.to_status())?;
        // The token the stream runs under is re-checked every second while it is open; a
        // certificate identity lasts as long as the server's settings.
        let caller = StreamCaller {
            token: identity
                .as_ref()
                .filter(|i| i.subject.is_none())
                .and(secret),
            certificate: identity.as_ref().is_some_and(|i| i.subject.is_some()),
            who: Caller { identity, peer },
        };
        let (tx, rx) = mpsc::channel(OUTBOUND);
        let state = self.state.clone();
        let inbound = request.into_inner();
        tokio::spawn(async move {
            // A panic (a bug) in the run's machine or driver ends the stream INTERNAL, not
            // silently: what was acknowledged is stored and the run stays resumable.
            let driven = std::panic::AssertUnwindSafe(drive(state, inbound, tx.clone(), caller))
                .catch_unwind()
                .await
                .unwrap_or_else(|_| {
                    Err(ServiceError::Internal(
                        "the run's stream ended in a panic".into(),
                    ))
                });
            if let Err(e) = driven {
                let _ = tokio::time::timeout(FINAL_SEND, tx.send(Err(e.to_status()))).await;
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }
}

/// Who a stream runs for.
struct StreamCaller {
    /// The bearer secret, re-checked while the stream is open (`None`: no token, or a
    /// certificate identity).
    token: Option<String>,
    /// Let in by a client certificate.
    certificate: bool,
    /// The identity and its connection: the run's owner and the per-token run limit.
    who: Caller,
}

async fn drive(
    state: AppState,
    mut inbound: Streaming<proto::ClientFrame>,
    tx: Tx,
    caller: StreamCaller,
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
    let resumed = matches!(first, In::Resume(_));
    let open = match first {
        In::Start(s) => runs::start(&state, convert::start(s), &caller.who).await?,
        In::Resume(r) => runs::resume(&state, convert::resume(r), &caller.who).await?,
        In::Samples(_) | In::Event(_) | In::Finish(_) => {
            state.metrics.reject("before_start");
            return Err(ServiceError::precondition(
                "stream",
                "the first frame must be start or resume",
            ));
        }
    };
    let OpenRun {
        run,
        robot,
        machine,
        claim: _claim,
        durable,
        models,
        state_names,
        missed,
        shadows,
    } = open;
    tx.send(Ok(frame(Out::Started(proto::Started {
        run_id: run.id.clone(),
        robot_revision: run.robot_revision,
        bank_revision: run.bank_revision,
        models,
        state_names,
        shadow_run_ids: shadows.iter().map(|sh| sh.row.id.clone()).collect(),
    }))))
    .await
    .map_err(|_| ServiceError::Unavailable("client gone".into()))?;
    if resumed && let Some(seq) = run.durable_seq {
        let _ = tx
            .send(Ok(frame(Out::Ack(proto::Ack {
                durable_up_to_seq: seq,
            }))))
            .await;
    }
    let mut driver = Driver::new(machine, driver_parts(&state, &run, &tx, &durable, &shadows));
    // The estimates a resumed client missed go out first.
    driver.resend(
        missed
            .iter()
            .map(|e| convert::estimate(&e.head, &e.state, &[], 0, &run.sensor_layout))
            .collect(),
    );
    // Acks: forward every durable seq the writer publishes.
    let acks = tokio::spawn(forward_acks(durable.subscribe(), tx.clone()));
    let outcome = match driver.send_pending() {
        Ok(()) => {
            let stream = super::frames::StreamOf {
                run_id: &run.id,
                epoch: run.lease_epoch,
                durable: &durable,
                credential: match (&caller.token, caller.certificate) {
                    (Some(t), _) => Credential::Token(t),
                    (None, true) => Credential::Certificate,
                    (None, false) => Credential::Anonymous,
                },
            };
            read_frames(&state, &mut inbound, &mut driver, stream).await
        }
        Err(e) => Err(e),
    };
    let (finished, outcome) = match outcome {
        Ok(finished) => (finished, None),
        Err(e) => (false, Some(e)),
    };
    let end = driver.finish(outcome).await;
    let settled = runs::settle(&state, &run, &durable, end.last_seq, end.error, finished).await;
    acks.abort();
    let finished = finished && settled.error.is_none();
    shadows::end(&state.store, &shadows, &robot, finished, end.last_seq).await;
    if let Some(seq) = settled.ack {
        send_final(
            &tx,
            Out::Ack(proto::Ack {
                durable_up_to_seq: seq,
            }),
        )
        .await;
    }
    if let Some(e) = settled.error {
        return Err(e);
    }
    if !finished {
        return Ok(());
    }
    let (run, summary) = crate::service::finalize::finish(&state.store, &run, &robot).await?;
    send_final(
        &tx,
        Out::Finished(proto::Finished {
            summary: Some(convert::summary(&summary, &run.id)),
        }),
    )
    .await;
    // Drive health identifies a link's modes and belt; a state-space robot has neither.
    if let flexstate_core::model::Description::Modal(robot) = robot {
        crate::service::health::record_later(&state, run, robot);
    }
    Ok(())
}

/// Sends one of a stream's last frames (final Ack, Finished), waiting at most
/// [`FINAL_SEND`] for room: a client that does not read gets them only if it starts again.
async fn send_final(tx: &Tx, f: Out) {
    let _ = tokio::time::timeout(FINAL_SEND, tx.send(Ok(frame(f)))).await;
}

/// What a driver over a machine of `run` needs.
fn driver_parts(
    state: &AppState,
    run: &RunRow,
    tx: &Tx,
    durable: &Arc<watch::Sender<Durable>>,
    shadows: &[ShadowRun],
) -> DriverParts {
    DriverParts {
        run_id: Arc::from(run.id.as_str()),
        epoch: run.lease_epoch,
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
        shadows: shadows
            .iter()
            .map(|sh| ShadowTarget {
                run_id: Arc::from(sh.row.id.as_str()),
                epoch: sh.row.lease_epoch,
                durable: sh.durable.clone(),
            })
            .collect(),
    }
}
