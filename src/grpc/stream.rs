//! The async driver of one run stream: it hands each client frame to the run's
//! [`RunMachine`], sends the estimates that follow (coalescing them for a slow reader),
//! queues the chunks for the store writer and commits what is pending when the client
//! pauses. It owns the channels and the flushing; every rule about samples is the
//! machine's.
//!
//! Where the bank steps: a light bank steps inline, in the stream's own task on the shard
//! that owns the connection (no thread hop between the frame and its estimate). A bank
//! whose step costs more than `heavy_step_us` (default
//! [`HEAVY_STEP_NS`](crate::service::workers::HEAVY_STEP_NS), from its size before the first sample,
//! then as measured) steps on the bank workers (`service::workers`), so it never stalls the
//! light runs on its shard; the driver then trades frames and outputs with it over two
//! channels that are bounded by construction (at most [`INBOUND`] frames in flight).

use std::sync::Arc;
use std::time::Instant;

use tokio::sync::{mpsc, watch};
use tonic::Status;

use super::convert;
use super::proto;
use super::proto::server_frame::Frame as Out;
use crate::error::ServiceError;
use crate::metrics::Metrics;
use crate::service::machine::{Event, Output, RunMachine};
use crate::service::workers::{BankWorkers, Load, PRIOR_NS_PER_MODEL, SESSION_OVERHEAD_NS};
use crate::store::writer::{ChunkWrite, Durable, WriterHandle};

/// Longest wait for a slow reader to take a stream's last frames (estimates, final Ack,
/// Finished, the error) when a run ends.
pub const FINAL_SEND: std::time::Duration = std::time::Duration::from_secs(2);

/// Frames in flight to a bank on the workers; past it the stream stops reading, and
/// HTTP/2 flow control slows the client (a pause's Flush may still be queued).
pub const INBOUND: usize = 32;

/// Steps measured inline before the driver decides whether the bank is heavy.
const MEASURE_STEPS: u64 = 256;

/// The stream's outbound half.
pub type Tx = mpsc::Sender<Result<proto::ServerFrame, Status>>;

/// A frame for a bank on the workers.
enum Work {
    Samples(proto::Samples, Instant),
    Event(Event),
    Flush,
}

/// What a bank on the workers produced from `frames` frames.
struct Stepped {
    out: Output,
    frames: usize,
    error: Option<ServiceError>,
    last_seq: Option<u64>,
}

enum Stepper {
    Inline(Box<RunMachine>),
    Pooled {
        work: mpsc::Sender<Work>,
        done: mpsc::Receiver<Stepped>,
        in_flight: usize,
    },
    /// While the machine moves to the workers.
    Moving,
}

/// The fixed limits of a stream's replies.
#[derive(Debug, Clone, Copy)]
pub struct ReplyLimits {
    /// Unsent estimates kept before the oldest are dropped.
    pub coalesce_limit: usize,
    /// Estimates dropped in a row before the run ends with RESOURCE_EXHAUSTED.
    pub drop_limit: u64,
}

/// Where a run stands when its stream ends.
#[derive(Debug, Default)]
pub struct StreamEnd {
    /// Highest seq accepted (and handed to the writer).
    pub last_seq: Option<u64>,
    /// The error that ended it, if any.
    pub error: Option<ServiceError>,
}

/// One run's driver.
pub struct Driver {
    run_id: Arc<str>,
    epoch: u64,
    stepper: Stepper,
    /// The inline machine's output, reused.
    out: Output,
    sensor_ids: Vec<String>,
    sample_rate_hz: f64,
    /// Estimates not sent yet.
    pending: Vec<proto::Estimate>,
    /// Most estimates in one outbound frame (about 1 MiB: a client's default decode limit
    /// is 4 MiB).
    frame_limit: usize,
    /// Most unsent estimates kept for a slow reader (at most about 8 MiB).
    keep_limit: usize,
    drop_limit: u64,
    dropped_in_a_row: u64,
    last_seq: Option<u64>,
    heavy_step_ns: f64,
    tx: Tx,
    writer: WriterHandle,
    durable: Arc<watch::Sender<Durable>>,
    metrics: Arc<Metrics>,
    workers: Arc<BankWorkers>,
    shadows: Vec<ShadowTarget>,
}

/// Where a shadow bank's chunks go (`service::shadows`): its own run, held at `epoch`.
#[derive(Debug, Clone)]
pub struct ShadowTarget {
    /// The shadow's run id.
    pub run_id: Arc<str>,
    /// The lease epoch its run is held at.
    pub epoch: u64,
    /// Its durable seq.
    pub durable: Arc<watch::Sender<Durable>>,
}

/// What the driver needs besides the machine.
pub struct DriverParts {
    /// Run id.
    pub run_id: Arc<str>,
    /// The lease epoch the stream holds the run at.
    pub epoch: u64,
    /// The stream's outbound half.
    pub tx: Tx,
    /// The store writer.
    pub writer: WriterHandle,
    /// The run's durable seq.
    pub durable: Arc<watch::Sender<Durable>>,
    /// Metrics.
    pub metrics: Arc<Metrics>,
    /// Where heavy banks step.
    pub workers: Arc<BankWorkers>,
    /// Reply limits.
    pub limits: ReplyLimits,
    /// A step above this, ns, moves the bank to the workers.
    pub heavy_step_ns: f64,
    /// The machine's shadow banks' runs, in its order.
    pub shadows: Vec<ShadowTarget>,
}

impl Driver {
    /// A driver over `machine`: inline unless its bank's size says it is heavy.
    pub fn new(machine: RunMachine, p: DriverParts) -> Self {
        let s = machine.settings();
        // Wire size of one estimate: state, weights if sent, and ~80 bytes of the rest.
        let weights = if s.report_weights {
            machine.models()
        } else {
            0
        };
        let bytes = 8 * (machine.state_len() + weights) + 80;
        let mut d = Self {
            run_id: p.run_id,
            epoch: p.epoch,
            out: machine.new_output(),
            sensor_ids: s.sensor_ids.clone(),
            sample_rate_hz: s.sample_rate_hz,
            pending: Vec::new(),
            frame_limit: ((1 << 20) / bytes).max(1),
            keep_limit: p.limits.coalesce_limit.min(((8 << 20) / bytes).max(1)),
            drop_limit: p.limits.drop_limit,
            dropped_in_a_row: 0,
            last_seq: machine.last_seq(),
            heavy_step_ns: p.heavy_step_ns,
            tx: p.tx,
            writer: p.writer,
            durable: p.durable,
            metrics: p.metrics,
            workers: p.workers,
            shadows: p.shadows,
            stepper: Stepper::Moving,
        };
        let prior_ns = PRIOR_NS_PER_MODEL * (machine.models() + machine.shadow_models()) as f64;
        d.stepper = Stepper::Inline(Box::new(machine));
        if prior_ns > d.heavy_step_ns {
            d.move_to_workers(prior_ns);
        }
        d
    }

    /// Whether the driver may take another frame now (a bank on the workers has room).
    pub fn ready(&self) -> bool {
        match &self.stepper {
            Stepper::Pooled { in_flight, .. } => *in_flight < INBOUND,
            _ => true,
        }
    }

    /// The next output of a bank on the workers (never resolves for an inline bank).
    pub async fn stepped(&mut self) -> Result<(), ServiceError> {
        let next = match &mut self.stepper {
            Stepper::Pooled { done, .. } => done.recv().await,
            _ => std::future::pending().await,
        };
        match next {
            Some(st) => self.take_stepped(st).await,
            None => Err(ServiceError::Internal(
                "the run's bank worker ended without a result".into(),
            )),
        }
    }

    async fn take_stepped(&mut self, st: Stepped) -> Result<(), ServiceError> {
        if let Stepper::Pooled { in_flight, .. } = &mut self.stepper {
            *in_flight = in_flight.saturating_sub(st.frames);
        }
        self.last_seq = st.last_seq;
        let mut out = st.out;
        self.deliver(&mut out).await?;
        self.send_pending()?;
        st.error.map_or(Ok(()), Err)
    }

    /// Takes a `Samples` frame the stream received at `received`. Inline, its estimates
    /// wait in `pending` for [`Driver::send_pending`], so that the frames already queued
    /// share one reply.
    pub async fn samples(
        &mut self,
        s: proto::Samples,
        received: Instant,
    ) -> Result<(), ServiceError> {
        let Stepper::Inline(m) = &mut self.stepper else {
            return self.send_to_worker(Work::Samples(s, received));
        };
        let r = m.samples(s.first_seq, &s.samples, &mut self.out);
        self.last_seq = m.last_seq();
        let delivered = self.deliver_inline().await;
        r?;
        delivered?;
        self.maybe_move();
        Ok(())
    }

    /// Takes an event.
    pub fn event(&mut self, e: Event) -> Result<(), ServiceError> {
        if let Stepper::Inline(m) = &mut self.stepper {
            return m.event(e);
        }
        self.send_to_worker(Work::Event(e))
    }

    /// Commits what is pending (the client paused) and sends the estimates held.
    pub async fn flush(&mut self) -> Result<(), ServiceError> {
        let Stepper::Inline(m) = &mut self.stepper else {
            return self.send_to_worker(Work::Flush);
        };
        m.flush(&mut self.out);
        self.deliver_inline().await?;
        self.send_pending()
    }

    fn send_to_worker(&mut self, w: Work) -> Result<(), ServiceError> {
        let Stepper::Pooled {
            work, in_flight, ..
        } = &mut self.stepper
        else {
            return Err(ServiceError::Internal(
                "the run's bank is not on a worker".into(),
            ));
        };
        match work.try_send(w) {
            Ok(()) => {
                *in_flight += 1;
                Ok(())
            }
            // The worker refused an earlier frame and ended: its error is on its way
            // (`stepped`), and this later frame is not accepted.
            Err(mpsc::error::TrySendError::Closed(_)) => Ok(()),
            // Room by construction: the stream reads a frame only when `ready`, and flushes
            // once per pause.
            Err(mpsc::error::TrySendError::Full(_)) => Err(ServiceError::Internal(
                "the run's bank worker has no room for a frame".into(),
            )),
        }
    }

    /// Moves the bank to the workers once its step, measured over [`MEASURE_STEPS`], passes
    /// the threshold.
    fn maybe_move(&mut self) {
        let Stepper::Inline(m) = &mut self.stepper else {
            return;
        };
        if m.step_cost().steps < MEASURE_STEPS {
            return;
        }
        let mean = m.take_step_cost().mean_ns().unwrap_or(0.0);
        if mean > self.heavy_step_ns {
            tracing::info!(run = %self.run_id, step_us = mean / 1e3, "bank moves to the workers");
            self.move_to_workers(mean);
        }
    }

    fn move_to_workers(&mut self, step_ns: f64) {
        let Stepper::Inline(m) = std::mem::replace(&mut self.stepper, Stepper::Moving) else {
            return;
        };
        // Frames stop at INBOUND in flight (`ready`); the one more slot is for the Flush a
        // pause sends (once per pause: the stream reads a frame before the next one).
        let (work_tx, work_rx) = mpsc::channel(INBOUND + 1);
        // One output per queued item at most (frames and a Flush), plus the last.
        let (done_tx, done_rx) = mpsc::channel(INBOUND + 2);
        let metrics = self.metrics.clone();
        let fs = self.sample_rate_hz;
        let prior = ((SESSION_OVERHEAD_NS + step_ns) * fs) as u64;
        self.workers.spawn(prior, move |load| {
            step_on_worker(m, work_rx, done_tx, load, metrics, fs)
        });
        self.stepper = Stepper::Pooled {
            work: work_tx,
            done: done_rx,
            in_flight: 0,
        };
    }

    /// [`Driver::deliver`] of the inline machine's output buffer (kept for the next frame).
    async fn deliver_inline(&mut self) -> Result<(), ServiceError> {
        let mut out = std::mem::take(&mut self.out);
        let r = self.deliver(&mut out).await;
        self.out = out;
        r
    }

    /// Hands `out`'s chunks to the writer and its estimates to `pending`.
    async fn deliver(&mut self, out: &mut Output) -> Result<(), ServiceError> {
        if !out.replies.is_empty() {
            convert::push_replies(&out.replies, &self.sensor_ids, &mut self.pending);
            out.replies.clear();
            if self.pending.len() >= self.frame_limit {
                self.send_pending()?;
            }
        }
        for mut chunk in out.chunks.drain(..) {
            // A shadow's chunk follows the run's own into the writer (the same batch, as a
            // rule); the run's Ack never waits on it.
            let shadows: Vec<ChunkWrite> = std::mem::take(&mut chunk.shadows)
                .into_iter()
                .zip(&self.shadows)
                .map(|(estimates, to)| ChunkWrite {
                    run_id: to.run_id.clone(),
                    epoch: to.epoch,
                    chunk: chunk.for_shadow(estimates),
                    durable: to.durable.clone(),
                })
                .collect();
            self.writer
                .write(ChunkWrite {
                    run_id: self.run_id.clone(),
                    epoch: self.epoch,
                    chunk,
                    durable: self.durable.clone(),
                })
                .await
                .map_err(|e| ServiceError::Unavailable(e.to_string()))?;
            for w in shadows {
                self.writer
                    .write(w)
                    .await
                    .map_err(|e| ServiceError::Unavailable(e.to_string()))?;
            }
        }
        Ok(())
    }

    /// Queues stored estimates (a resumed client's missed ones) to go out first, at most
    /// as many as are kept for a slow reader.
    pub fn resend(&mut self, stored: Vec<proto::Estimate>) {
        let skip = stored.len().saturating_sub(self.keep_limit);
        self.pending.extend(stored.into_iter().skip(skip));
    }

    /// Sends the estimates held, without waiting: if the client is not reading, they stay
    /// (the oldest dropped past the keep limit), and too many dropped in a row end the run.
    pub fn send_pending(&mut self) -> Result<(), ServiceError> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let frame = convert::frame(Out::Estimates(proto::Estimates {
            estimates: std::mem::take(&mut self.pending),
        }));
        match self.tx.try_send(Ok(frame)) {
            Ok(()) => {
                self.dropped_in_a_row = 0;
                Ok(())
            }
            Err(mpsc::error::TrySendError::Full(Ok(proto::ServerFrame {
                frame: Some(Out::Estimates(e)),
            }))) => {
                self.pending = e.estimates;
                if self.pending.len() > self.keep_limit {
                    let drop = self.pending.len() - self.keep_limit;
                    self.pending.drain(..drop);
                    self.dropped_in_a_row += drop as u64;
                    self.metrics.estimates_coalesced.inc_by(drop as u64);
                }
                if self.dropped_in_a_row > self.drop_limit {
                    self.metrics.reject("slow_client");
                    return Err(ServiceError::exhausted(
                        "estimates",
                        format!(
                            "the client read no estimate while {} were produced; it must read its stream",
                            self.dropped_in_a_row
                        ),
                    ));
                }
                Ok(())
            }
            // The client is gone; the stream's reader ends the run.
            Err(_) => {
                self.pending.clear();
                Ok(())
            }
        }
    }

    /// Ends the run: commits what was accepted and sends the last estimates (waiting a
    /// bounded time for a slow reader).
    pub async fn finish(mut self, mut error: Option<ServiceError>) -> StreamEnd {
        let flushed = match std::mem::replace(&mut self.stepper, Stepper::Moving) {
            Stepper::Inline(mut m) => {
                m.flush(&mut self.out);
                self.deliver_inline().await
            }
            Stepper::Pooled { work, mut done, .. } => {
                // The worker flushes once its inbox closes, then ends.
                drop(work);
                let mut r = Ok(());
                while let Some(st) = done.recv().await {
                    if let Err(e) = self.take_stepped(st).await {
                        r = r.and(Err(e));
                    }
                }
                r
            }
            Stepper::Moving => Ok(()),
        };
        if let Err(e) = flushed {
            error.get_or_insert(e);
        }
        // The latest estimates matter most: wait (a bounded time) for room to send them.
        if !self.pending.is_empty() {
            let frame = convert::frame(Out::Estimates(proto::Estimates {
                estimates: std::mem::take(&mut self.pending),
            }));
            let _ = tokio::time::timeout(FINAL_SEND, self.tx.send(Ok(frame))).await;
        }
        StreamEnd {
            last_seq: self.last_seq,
            error,
        }
    }
}

/// A heavy bank's loop on a bank worker: takes every frame already queued, steps them,
/// and sends what followed back to the driver; flushes and ends when the driver lets go.
async fn step_on_worker(
    mut m: Box<RunMachine>,
    mut work: mpsc::Receiver<Work>,
    done: mpsc::Sender<Stepped>,
    mut load: Load,
    metrics: Arc<Metrics>,
    sample_rate_hz: f64,
) {
    while let Some(first) = work.recv().await {
        let mut out = m.new_output();
        let mut frames = 0;
        let mut error = None;
        let mut next = Some(first);
        while let Some(w) = next {
            frames += 1;
            let r = match w {
                Work::Samples(s, received) => {
                    metrics
                        .handoff_seconds
                        .observe(received.elapsed().as_secs_f64());
                    m.samples(s.first_seq, &s.samples, &mut out)
                }
                Work::Event(e) => m.event(e),
                Work::Flush => {
                    m.flush(&mut out);
                    Ok(())
                }
            };
            if let Err(e) = r {
                error = Some(e);
                break;
            }
            next = work.try_recv().ok();
        }
        if let Some(mean) = m.take_step_cost().mean_ns() {
            load.set(((SESSION_OVERHEAD_NS + mean) * sample_rate_hz) as u64);
        }
        let refused = error.is_some();
        if refused {
            m.flush(&mut out);
        }
        let st = Stepped {
            out,
            frames,
            error,
            last_seq: m.last_seq(),
        };
        if done.send(st).await.is_err() || refused {
            return;
        }
    }
    let mut out = m.new_output();
    m.flush(&mut out);
    let _ = done
        .send(Stepped {
            out,
            frames: 0,
            error: None,
            last_seq: m.last_seq(),
        })
        .await;
}
