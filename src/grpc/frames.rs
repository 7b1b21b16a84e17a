//! Reading one run stream's frames: the first frame within the idle timeout, then every
//! frame until Finish, a disconnect, a timeout, shutdown or an error, each handed to the
//! run's [`Driver`]; the flush timer (commit what a paused client sent); frames that cannot
//! be read (oversized, not a `ClientFrame`) told apart from a broken transport; and the
//! task that forwards the store's durable seq as `Ack`s.
//!
//! What it does not do: look inside a frame's samples (the machine does, through the
//! driver).

use std::time::Instant;

use futures_util::FutureExt;
use tokio::sync::watch;
use tonic::{Status, Streaming};

use super::convert;
use super::proto;
use super::proto::client_frame::Frame as In;
use super::proto::server_frame::Frame as Out;
use super::stream::{Driver, Tx};
use crate::error::ServiceError;
use crate::service::AppState;
use crate::service::runs::stream_ended;
use crate::store::writer::Durable;

/// The first frame of a stream (or `None` when the client went away), within the idle
/// timeout.
pub async fn next_frame(
    state: &AppState,
    inbound: &mut Streaming<proto::ClientFrame>,
) -> Result<Option<In>, ServiceError> {
    match tokio::time::timeout(state.limits.idle_timeout, inbound.message()).await {
        Err(_) => Err(ServiceError::IdleTimeout(
            state.limits.idle_timeout.as_secs_f64(),
        )),
        Ok(r) => match received(r)? {
            Received::Frame(f) => Ok(Some(f)),
            Received::Closed => Ok(None),
            Received::Broken(status) => {
                tracing::debug!(%status, "client stream failed");
                Ok(None)
            }
        },
    }
}

/// What one read of the client's stream gave.
enum Received {
    /// A frame.
    Frame(In),
    /// The client closed its half of the stream.
    Closed,
    /// The transport broke: nobody is left to tell.
    Broken(Status),
}

/// One read of the client's stream, with the frames that cannot be read (oversized, not a
/// `ClientFrame`, empty) as the error to end the stream with.
fn received(r: Result<Option<proto::ClientFrame>, Status>) -> Result<Received, ServiceError> {
    match r {
        Err(status) => match undecodable(&status) {
            Some(e) => Err(e),
            None => Ok(Received::Broken(status)),
        },
        Ok(None) => Ok(Received::Closed),
        Ok(Some(proto::ClientFrame { frame: Some(f) })) => Ok(Received::Frame(f)),
        Ok(Some(proto::ClientFrame { frame: None })) => {
            Err(ServiceError::invalid("frame", "an empty ClientFrame"))
        }
    }
}

/// Largest client frame, bytes (tonic's default decoding limit).
pub const MAX_FRAME_BYTES: usize = 4 << 20;

/// The error to end the stream with when the client's frame could not be read: one over
/// the size limit (RESOURCE_EXHAUSTED) or not a `ClientFrame` (INVALID_ARGUMENT). `None`
/// for a broken transport (the client reset the stream or the connection is gone), where
/// nobody is left to tell. tonic reports the first as OUT_OF_RANGE and the second as
/// INTERNAL without an HTTP/2 cause; a transport failure carries "h2 protocol error".
pub fn undecodable(status: &Status) -> Option<ServiceError> {
    let msg = status.message();
    match status.code() {
        tonic::Code::OutOfRange if msg.contains("message length too large") => {
            Some(ServiceError::exhausted(
                "frame",
                format!(
                    "{msg}: a client frame is at most {MAX_FRAME_BYTES} bytes (4 MiB); send samples in smaller batches"
                ),
            ))
        }
        tonic::Code::Internal if !msg.starts_with("h2 protocol error") => Some(
            ServiceError::invalid("frame", format!("cannot be read as a ClientFrame: {msg}")),
        ),
        _ => None,
    }
}

/// Forwards every durable seq the writer publishes for the run as an `Ack`.
pub async fn forward_acks(mut durable: watch::Receiver<Durable>, tx: Tx) {
    let mut sent = None;
    while durable.changed().await.is_ok() {
        let seq = durable.borrow_and_update().seq;
        if let Some(s) = seq
            && sent.is_none_or(|p| s > p)
        {
            sent = Some(s);
            let ack = convert::frame(Out::Ack(proto::Ack {
                durable_up_to_seq: s,
            }));
            if tx.send(Ok(ack)).await.is_err() {
                break;
            }
        }
    }
}

/// What a stream was let in with.
#[derive(Debug, Clone, Copy)]
pub enum Credential<'a> {
    /// Authentication was off: nothing.
    Anonymous,
    /// A token (re-checked while the stream is open).
    Token(&'a str),
    /// A client certificate of the settings' `tls_clients` (good until a restart).
    Certificate,
}

/// Which run a stream feeds, and what it was let in with.
pub struct StreamOf<'a> {
    /// The run.
    pub run_id: &'a str,
    /// The lease epoch the stream holds it at.
    pub epoch: u64,
    /// Its durable-seq watch (the writer marks it failed when it gives the run up).
    pub durable: &'a watch::Sender<Durable>,
    /// The stream's credential.
    pub credential: Credential<'a>,
}

/// Resolves, with why, once the stream's credential no longer lets it in, checked every
/// second: its token is no longer known to the store (revoked), or it had none and
/// authentication has been turned on since (the first token made); never for a
/// certificate.
async fn lost_authorisation(state: &AppState, credential: Credential<'_>) -> &'static str {
    if let Credential::Certificate = credential {
        return std::future::pending().await;
    }
    let mut tick = tokio::time::interval(std::time::Duration::from_secs(1));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        match credential {
            // A store that cannot answer is not a revocation: the stream goes on.
            Credential::Token(token) => {
                if let Ok(None) = state.store.authenticate(token).await {
                    return "the stream's token was revoked";
                }
            }
            Credential::Anonymous => {
                if state.auth.enforced() {
                    return "authentication was turned on since the stream opened without a token";
                }
            }
            Credential::Certificate => {}
        }
    }
}

/// Reads an open run's frames until Finish (`Ok(true)`), a disconnect (`Ok(false)`), a
/// timeout, shutdown or an error, feeding them to `driver`. One timer per stream: it fires
/// every `flush_after` of silence (commit what is pending) and counts the idle time; a
/// frame only notes the time it came.
pub async fn read_frames(
    state: &AppState,
    inbound: &mut Streaming<proto::ClientFrame>,
    driver: &mut Driver,
    stream: StreamOf<'_>,
) -> Result<bool, ServiceError> {
    let StreamOf {
        run_id,
        epoch,
        durable,
        credential,
    } = stream;
    let mut shutdown = state.shutdown.clone();
    let stop = async move { shutdown.wait_for(|s| *s).await.map(|_| ()) };
    tokio::pin!(stop);
    let deadline = tokio::time::sleep(state.limits.max_run_duration);
    tokio::pin!(deadline);
    let flush_after = state.limits.flush_after;
    let timer = tokio::time::sleep(flush_after);
    tokio::pin!(timer);
    // Resolves once the writer stores nothing more of this stream: the store failed for
    // too long, or another node took the run over.
    let mut gave_up_rx = durable.subscribe();
    let gave_up = async move { gave_up_rx.wait_for(|d| d.ended()).await.map(|_| ()) };
    tokio::pin!(gave_up);
    let revoked = lost_authorisation(state, credential);
    tokio::pin!(revoked);
    let mut last_frame = tokio::time::Instant::now();
    let mut flushed = true;
    loop {
        let ready = driver.ready();
        let frame = tokio::select! {
            biased;
            why = &mut revoked => {
                return Err(ServiceError::Unauthenticated(format!(
                    "{why}; everything acknowledged is stored: resume run {run_id} with a valid token"
                )));
            }
            _ = &mut stop => {
                return Err(ServiceError::Unavailable(format!(
                    "the server is shutting down; everything acknowledged is stored: resume run {run_id} on another server or after restart"
                )));
            }
            _ = &mut gave_up => return Err(stream_ended(run_id, epoch, &durable.borrow())),
            _ = &mut deadline => {
                return Err(ServiceError::exhausted(
                    "run duration",
                    format!("a run may last at most {} s; finish it and start a new one", state.limits.max_run_duration.as_secs()),
                ));
            }
            r = driver.stepped() => {
                r?;
                continue;
            }
            _ = &mut timer => {
                let now = tokio::time::Instant::now();
                let quiet = now - last_frame;
                if quiet < flush_after {
                    timer.as_mut().reset(last_frame + flush_after);
                    continue;
                }
                if !flushed {
                    flushed = true;
                    driver.flush().await?;
                }
                if quiet >= state.limits.idle_timeout {
                    return Err(ServiceError::IdleTimeout(state.limits.idle_timeout.as_secs_f64()));
                }
                timer.as_mut().reset(now + flush_after);
                continue;
            }
            r = inbound.message(), if ready => r,
        };
        last_frame = tokio::time::Instant::now();
        flushed = false;
        // Take every frame already received before replying, so that under load their
        // estimates share one outbound frame.
        let mut next = Some(frame);
        while let Some(r) = next {
            match take_frame(state, driver, run_id, r).await? {
                Taken::More => {}
                Taken::Finish => return Ok(true),
                Taken::Gone => return Ok(false),
            }
            next = if driver.ready() {
                inbound.message().now_or_never()
            } else {
                None
            };
        }
        driver.send_pending()?;
    }
}

/// What follows from one received frame.
enum Taken {
    /// Read the next.
    More,
    /// The client finished the run.
    Finish,
    /// The transport broke: nobody is left to tell.
    Gone,
}

/// Hands one received frame to the driver.
async fn take_frame(
    state: &AppState,
    driver: &mut Driver,
    run_id: &str,
    r: Result<Option<proto::ClientFrame>, Status>,
) -> Result<Taken, ServiceError> {
    let f = match received(r)? {
        Received::Frame(f) => f,
        Received::Broken(status) => {
            tracing::info!(run = %run_id, %status, "client stream ended without finish");
            return Ok(Taken::Gone);
        }
        // Closed without Finish: said so, for a client still reading, so that it can tell
        // the run was not finished (a stream ends OK only after Finished).
        Received::Closed => {
            return Err(ServiceError::Cancelled(format!(
                "the client closed its stream without finish: run {run_id} is interrupted; resume it, or resume and finish it"
            )));
        }
    };
    match f {
        In::Samples(s) => driver.samples(s, Instant::now()).await?,
        In::Event(e) => driver.event(convert::event(e, &state.metrics)?)?,
        In::Finish(_) => return Ok(Taken::Finish),
        In::Start(_) | In::Resume(_) => {
            state.metrics.reject("second_start");
            return Err(ServiceError::precondition(
                "stream",
                "the run is already open; send samples, events or finish",
            ));
        }
    }
    Ok(Taken::More)
}
