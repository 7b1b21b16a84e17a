//! One run: validates every frame against the run's layout and sequence,
//! steps the bank per sample, computes the drive command, answers with estimates (every
//! k-th sample) and hands the samples and estimates to the store writer in chunks.
//!
//! A session is a task on one of the bank workers (`service::workers`: threads of their
//! own, each a single-threaded runtime without I/O, never the network runtime) between two
//! bounded channels: the stream's reader task feeds it, and it pushes estimates into the
//! stream's outbound channel with `try_send`. A slow reader never makes it wait or buffer
//! without limit: unsent estimates coalesce (the oldest go first) up to a bound, past which
//! the run ends with RESOURCE_EXHAUSTED. The bank step allocates nothing; building the
//! reply does (prost).

use std::sync::Arc;
use std::time::Instant;

use flexstate_core::estimate::bank::RecentrePlan;
use flexstate_core::estimate::bank::{Bank, BankEstimate};
use flexstate_core::estimate::moving::{BankBuilder, PendingBank, Recentring};
use flexstate_core::model::ModelError;
use tokio::sync::{mpsc, watch};

use super::workers::{Load, SESSION_OVERHEAD_NS};
use crate::error::ServiceError;
use crate::grpc::proto;
use crate::metrics::Metrics;
use crate::store::EventRow;
use crate::store::codec::{self, EstimateHead, SampleRecord};
use crate::store::writer::{ChunkWrite, Durable, WriterHandle};

/// Longest wait for a slow reader to take a stream's last frames (estimates, final Ack,
/// Finished, the error) when a run ends.
pub const FINAL_SEND: std::time::Duration = std::time::Duration::from_secs(2);

/// Most samples in one `Samples` frame.
pub const MAX_BATCH_SAMPLES: usize = 10_000;

/// Most samples a resend may reach back (1 MiB of resend log per run).
pub const MAX_RESEND_WINDOW: u64 = 65_536;

/// Highest seq a sample or event may carry: 2⁶². The store keys chunks and events by
/// signed 64-bit seqs and adds chunk lengths to them in its queries, so a seq must stay
/// well inside `i64`; 2⁶² samples at 1 MHz last 146 000 years. A seq past it is refused,
/// never clamped (a clamped key would collide with the previous chunk's and the store
/// would drop acknowledged samples).
pub const MAX_SEQ: u64 = 1 << 62;

/// What the reader task hands the run thread.
#[derive(Debug)]
pub enum Inbound {
    /// A batch of samples, and when the stream received it.
    Samples(proto::Samples, Instant),
    /// An event.
    Event(proto::Event),
    /// The client paused: commit what is pending.
    Flush,
}

/// The fixed settings of a run.
#[derive(Debug, Clone)]
pub struct SessionSettings {
    /// Run id.
    pub run_id: Arc<str>,
    /// Hz.
    pub sample_rate_hz: f64,
    /// Sensor ids, in sample order.
    pub sensor_ids: Vec<String>,
    /// Send every k-th estimate (≥ 1).
    pub reply_every: u64,
    /// Include the candidate weights.
    pub report_weights: bool,
    /// Samples per stored chunk.
    pub chunk_samples: usize,
    /// Unsent estimates kept before the oldest are dropped.
    pub coalesce_limit: usize,
    /// Estimates dropped in a row before the run ends with RESOURCE_EXHAUSTED.
    pub drop_limit: u64,
    /// Samples before the weights mean anything (one score time constant).
    pub warmup_samples: u64,
    /// A sample at most this many seqs behind the last accepted one is a resend, checked
    /// against the copy accepted first; farther back the frame is refused (seq going
    /// backwards). The session keeps 16 bytes per seq of it.
    pub resend_window: u64,
}

/// Where a run stands when its thread ends.
#[derive(Debug, Default)]
pub struct SessionEnd {
    /// Highest seq accepted (and handed to the writer).
    pub last_seq: Option<u64>,
    /// The error that ended it, if any.
    pub error: Option<ServiceError>,
}

/// One run's state.
pub struct Session {
    s: SessionSettings,
    bank: Bank,
    est: BankEstimate,
    scheduled: bool,
    payload_axis: Option<usize>,
    last_seq: Option<u64>,
    last_t_ns: Option<i64>,
    stepped: u64,
    recentring: Recentring,
    gap_pending: bool,
    // Chunk being filled.
    chunk_first: u64,
    chunk_count: u32,
    chunk_samples: Vec<u8>,
    chunk_estimates: Vec<u8>,
    chunk_events: Vec<EventRow>,
    duplicates: u64,
    time_gaps: u64,
    resent: ResendLog,
    // Estimates not sent yet.
    pending: Vec<proto::Estimate>,
    /// Most estimates in one outbound frame (about 1 MiB: a client's default decode limit
    /// is 4 MiB).
    frame_limit: usize,
    /// Most unsent estimates kept for a slow reader (at most about 8 MiB).
    keep_limit: usize,
    dropped_in_a_row: u64,
    // Bank step time since the last chunk, for the worker's load.
    step_ns: u64,
    step_count: u64,
    load: Option<Load>,
    outbound: mpsc::Sender<Result<proto::ServerFrame, tonic::Status>>,
    writer: WriterHandle,
    durable: Arc<watch::Sender<Durable>>,
    metrics: Arc<Metrics>,
}

impl Session {
    /// A session over a built bank.
    pub fn new(
        s: SessionSettings,
        bank: Bank,
        outbound: mpsc::Sender<Result<proto::ServerFrame, tonic::Status>>,
        writer: WriterHandle,
        durable: Arc<watch::Sender<Durable>>,
        metrics: Arc<Metrics>,
    ) -> Self {
        let est = bank.new_estimate();
        let p = s.sensor_ids.len();
        let n = est.state.len();
        let cap = s.chunk_samples;
        // Wire size of one estimate: state, weights if sent, and ~80 bytes of the rest.
        let bytes = 8 * (n + if s.report_weights { bank.len() } else { 0 }) + 80;
        let frame_limit = ((1 << 20) / bytes).max(1);
        let keep_limit = s.coalesce_limit.min(((8 << 20) / bytes).max(1));
        Self {
            frame_limit,
            keep_limit,
            scheduled: bank.closed_loop_radius().is_some(),
            payload_axis: bank.payload_axis(),
            bank,
            est,
            last_seq: None,
            last_t_ns: None,
            stepped: 0,
            recentring: Recentring::new(s.sample_rate_hz, Box::new(OnBlockingPool)),
            gap_pending: false,
            chunk_first: 0,
            chunk_count: 0,
            chunk_samples: Vec::with_capacity(cap * codec::sample_stride(p)),
            chunk_estimates: Vec::with_capacity(cap * codec::estimate_stride(n)),
            chunk_events: Vec::new(),
            duplicates: 0,
            time_gaps: 0,
            resent: ResendLog::new(s.resend_window),
            pending: Vec::new(),
            dropped_in_a_row: 0,
            step_ns: 0,
            step_count: 0,
            load: None,
            outbound,
            writer,
            durable,
            metrics,
            s,
        }
    }

    /// Samples per second the run streams.
    pub fn sample_rate_hz(&self) -> f64 {
        self.s.sample_rate_hz
    }

    /// Models in the bank.
    pub fn models(&self) -> usize {
        self.bank.len()
    }

    /// The share of its worker's load this session reports to (see `service::workers`).
    pub fn set_load(&mut self, load: Load) {
        self.load = Some(load);
    }

    /// Steps the bank through stored samples (a resumed run) without answering or storing.
    pub fn replay(&mut self, samples: &[SampleRecord]) -> Result<(), ServiceError> {
        for r in samples {
            self.step(r.drive_position_m, &r.accelerations_m_s2)?;
            self.resent.record(
                r.seq,
                sample_digest(
                    r.t_ns,
                    r.drive_position_m,
                    r.setpoint_m,
                    &r.accelerations_m_s2,
                ),
            );
            self.last_seq = Some(r.seq);
            self.last_t_ns = Some(r.t_ns);
        }
        Ok(())
    }

    /// Runs the session until the reader closes the channel or a frame is refused, then
    /// commits what was accepted.
    pub async fn run(mut self, mut rx: mpsc::Receiver<Inbound>) -> SessionEnd {
        // Estimates queued by `resend_estimates` go out first.
        let mut error = self.send_pending().err();
        'frames: while error.is_none()
            && let Some(first) = rx.recv().await
        {
            // Take every frame already queued before replying, so that under load their
            // estimates share one outbound frame.
            let mut next = Some(first);
            while let Some(msg) = next {
                if let Err(e) = self.handle(msg).await {
                    error = Some(e);
                    break 'frames;
                }
                next = rx.try_recv().ok();
            }
            if let Err(e) = self.send_pending() {
                error = Some(e);
                break;
            }
        }
        if let Err(e) = self.flush().await {
            error.get_or_insert(e);
        }
        // The latest estimates matter most: wait (a bounded time) for room to send them.
        if !self.pending.is_empty() {
            let frame = proto::ServerFrame {
                frame: Some(proto::server_frame::Frame::Estimates(proto::Estimates {
                    estimates: std::mem::take(&mut self.pending),
                })),
            };
            let _ = tokio::time::timeout(FINAL_SEND, self.outbound.send(Ok(frame))).await;
        }
        SessionEnd {
            last_seq: self.last_seq,
            error,
        }
    }

    async fn handle(&mut self, msg: Inbound) -> Result<(), ServiceError> {
        match msg {
            Inbound::Samples(b, received) => {
                self.metrics
                    .handoff_seconds
                    .observe(received.elapsed().as_secs_f64());
                self.samples(b).await
            }
            Inbound::Event(e) => self.event(e),
            Inbound::Flush => self.flush().await,
        }
    }

    fn step(&mut self, u: f64, y: &[f64]) -> Result<(), ServiceError> {
        self.bank
            .step(u, y, &mut self.est)
            .map_err(|e| ServiceError::invalid("samples", e.to_string()))?;
        self.stepped += 1;
        // A moving bank: the re-centred grid is built on a thread of its own and takes over
        // a fixed number of samples later, so the worker's other runs never wait for the
        // build and a replay (resume) re-centres at the same samples.
        self.recentring
            .after_step(&mut self.bank, &self.est)
            .map_err(|e| ServiceError::Internal(format!("re-centring the bank: {e}")))?;
        Ok(())
    }

    fn validate(&self, b: &proto::Samples) -> Result<(), ServiceError> {
        let p = self.s.sensor_ids.len();
        if b.samples.len() > MAX_BATCH_SAMPLES {
            self.metrics.reject("batch_too_large");
            return Err(ServiceError::exhausted(
                "samples.samples",
                format!(
                    "{} samples in one frame; at most {MAX_BATCH_SAMPLES}",
                    b.samples.len()
                ),
            ));
        }
        if !b.samples.is_empty() && b.first_seq > MAX_SEQ - b.samples.len() as u64 + 1 {
            self.metrics.reject("seq_too_large");
            return Err(ServiceError::invalid(
                "samples.first_seq",
                format!(
                    "{}: with {} samples the batch would pass the highest seq the store keys, {MAX_SEQ} (2^62); allowed seqs [0, {MAX_SEQ}]",
                    b.first_seq,
                    b.samples.len()
                ),
            ));
        }
        if let Some(l) = self.last_seq
            && !b.samples.is_empty()
            && b.first_seq <= l
            && l - b.first_seq >= self.s.resend_window
        {
            self.metrics.reject("seq_backwards");
            return Err(ServiceError::invalid(
                "samples.first_seq",
                format!(
                    "{} is {} behind the last accepted seq {l}; a resend covers at most the last {} samples",
                    b.first_seq,
                    l - b.first_seq,
                    self.s.resend_window
                ),
            ));
        }
        for (i, s) in b.samples.iter().enumerate() {
            let f = |name: &str| format!("samples.samples[{i}].{name}");
            if s.seq != b.first_seq.wrapping_add(i as u64) {
                self.metrics.reject("seq_not_consecutive");
                return Err(ServiceError::invalid(
                    f("seq"),
                    format!(
                        "is {}; the batch starts at first_seq {} so this sample must be {}",
                        s.seq,
                        b.first_seq,
                        b.first_seq.wrapping_add(i as u64)
                    ),
                ));
            }
            if s.accelerations_m_s2.len() != p {
                self.metrics.reject("sensor_count");
                return Err(ServiceError::invalid(
                    f("accelerations_m_s2"),
                    format!(
                        "{} values; the run's layout has {p} sensors ({})",
                        s.accelerations_m_s2.len(),
                        self.s.sensor_ids.join(", ")
                    ),
                ));
            }
            if !s.drive_position_m.is_finite() {
                self.metrics.reject("not_finite");
                return Err(ServiceError::invalid(
                    f("drive_position_m"),
                    "must be finite",
                ));
            }
            if let Some(k) = s.accelerations_m_s2.iter().position(|a| !a.is_finite()) {
                self.metrics.reject("not_finite");
                return Err(ServiceError::invalid(
                    format!("samples.samples[{i}].accelerations_m_s2[{k}]"),
                    format!("sensor '{}' must be finite", self.s.sensor_ids[k]),
                ));
            }
            if s.setpoint_m.is_some_and(|v| !v.is_finite()) {
                self.metrics.reject("not_finite");
                return Err(ServiceError::invalid(f("setpoint_m"), "must be finite"));
            }
            // A resend must repeat what was accepted (the window check above keeps it in
            // the log's reach).
            if let Some(l) = self.last_seq
                && s.seq <= l
            {
                match self.resent.get(s.seq) {
                    Some(d) if d == wire_digest(s) => {}
                    Some(_) => {
                        self.metrics.reject("resend_differs");
                        return Err(ServiceError::invalid(
                            format!("samples.samples[{i}]"),
                            format!(
                                "seq {} was accepted before with other values; a resend must repeat the sample exactly (t_ns, drive_position_m, setpoint_m, accelerations_m_s2)",
                                s.seq
                            ),
                        ));
                    }
                    None => {
                        self.metrics.reject("seq_out_of_order");
                        return Err(ServiceError::invalid(
                            f("seq"),
                            format!(
                                "{} is behind the last accepted seq {l} but was never received: samples must arrive in seq order (missing seqs are flagged, not filled in later)",
                                s.seq
                            ),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    async fn samples(&mut self, b: proto::Samples) -> Result<(), ServiceError> {
        // The whole frame is checked before any of it is used: a refused frame changes
        // nothing.
        self.validate(&b)?;
        let period_ns = 1e9 / self.s.sample_rate_hz;
        for smp in &b.samples {
            if let Some(l) = self.last_seq
                && smp.seq <= l
            {
                // A resent sample (after a reconnect), the same as the copy stored
                // (`validate`).
                self.duplicates += 1;
                self.metrics.duplicates.inc();
                continue;
            }
            // A chunk holds consecutive seqs only (the store finds samples by a chunk's first
            // seq and count): a jump starts a new one.
            if self.chunk_count > 0 && smp.seq != self.chunk_first + u64::from(self.chunk_count) {
                self.flush().await?;
            }
            let mut flags = 0;
            if let (Some(l), Some(t)) = (self.last_seq, self.last_t_ns) {
                let steps = (smp.seq - l) as f64;
                let dt = smp.t_ns.saturating_sub(t) as f64;
                if smp.seq > l + 1 {
                    // Missing samples: the bank steps once, it never integrates the gap.
                    self.gap_pending = true;
                }
                if dt <= 0.0 || (dt - steps * period_ns).abs() > 0.5 * period_ns {
                    flags |= codec::FLAG_TIME_GAP;
                    self.time_gaps += 1;
                    self.metrics.reject("time_gap_flagged");
                }
            }
            let started = Instant::now();
            self.step(smp.drive_position_m, &smp.accelerations_m_s2)?;
            let r = smp.setpoint_m.unwrap_or(smp.drive_position_m);
            let command = if self.scheduled {
                self.bank.command(r, &self.est.weights).unwrap_or(r)
            } else {
                r
            };
            let took = started.elapsed();
            self.metrics.step_seconds.observe(took.as_secs_f64());
            self.step_ns += u64::try_from(took.as_nanos()).unwrap_or(u64::MAX);
            self.step_count += 1;
            self.metrics.samples.inc();
            if self.stepped <= self.s.warmup_samples {
                flags |= codec::FLAG_WARMING_UP;
            }
            if self.est.low_excitation {
                flags |= codec::FLAG_LOW_EXCITATION;
            }
            if self.est.at_grid_edge {
                flags |= codec::FLAG_AT_GRID_EDGE;
            }
            if self.est.excluded_sensor.is_some() || self.gap_pending {
                flags |= codec::FLAG_DEGRADED;
            }
            self.gap_pending = false;
            if let Some(k) = self.est.excluded_sensor {
                flags |= codec::excluded_sensor_flag(k);
            }
            let (payload, spread) = match self.payload_axis {
                Some(a) => (self.est.parameters[a], self.est.spread[a]),
                None => (f64::NAN, f64::NAN),
            };
            let head = EstimateHead {
                seq: smp.seq,
                tip_position_m: self.est.tip_position_m,
                tip_velocity_m_s: self.est.tip_velocity_m_s,
                payload_kg: payload,
                payload_spread_kg: spread,
                command_m: command,
                selected: self.est.selected as u32,
                flags,
            };
            if self.chunk_count == 0 {
                self.chunk_first = smp.seq;
            }
            codec::put_sample(
                &mut self.chunk_samples,
                smp.seq,
                smp.t_ns,
                smp.drive_position_m,
                smp.setpoint_m,
                &smp.accelerations_m_s2,
            );
            codec::put_estimate(&mut self.chunk_estimates, &head, self.est.state.as_slice());
            self.chunk_count += 1;
            self.resent.record(smp.seq, wire_digest(smp));
            self.last_seq = Some(smp.seq);
            self.last_t_ns = Some(smp.t_ns);
            if smp.seq.is_multiple_of(self.s.reply_every) {
                let weights = if self.s.report_weights {
                    self.est.weights.as_slice()
                } else {
                    &[]
                };
                self.pending.push(estimate_message(
                    &head,
                    self.est.state.as_slice(),
                    weights,
                    &self.s.sensor_ids,
                ));
                if self.pending.len() >= self.frame_limit {
                    self.send_pending()?;
                }
            }
            if self.chunk_count as usize >= self.s.chunk_samples {
                self.flush().await?;
            }
        }
        Ok(())
    }

    /// The seqs `from..=to` whose estimates a resumed client missed: after its last Ack
    /// (`last_acked_seq` 0: from the start) up to the durable seq `durable`, at most the
    /// resend window back (older resends are refused anyway).
    pub fn missed_seqs(&self, last_acked_seq: u64, durable: u64) -> (u64, u64) {
        let after_ack = if last_acked_seq == 0 {
            0
        } else {
            last_acked_seq.saturating_add(1)
        };
        let floor = durable
            .saturating_add(1)
            .saturating_sub(self.s.resend_window);
        (after_ack.max(floor), durable)
    }

    /// Queues the stored estimates a resumed client may have missed (those after its last
    /// Ack up to the durable seq; it resends those samples as duplicates, which get no new
    /// estimate) to go out first: every `reply_every`-th, at most as many as are kept for
    /// a slow reader. The store keeps no candidate weights, so these carry none.
    pub fn resend_estimates(&mut self, stored: &[codec::EstimateRecord]) {
        let replies = stored
            .iter()
            .filter(|e| e.head.seq.is_multiple_of(self.s.reply_every));
        let skip = replies.clone().count().saturating_sub(self.keep_limit);
        self.pending.extend(
            replies
                .skip(skip)
                .map(|e| estimate_message(&e.head, &e.state, &[], &self.s.sensor_ids)),
        );
    }

    fn send_pending(&mut self) -> Result<(), ServiceError> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let frame = proto::ServerFrame {
            frame: Some(proto::server_frame::Frame::Estimates(proto::Estimates {
                estimates: std::mem::take(&mut self.pending),
            })),
        };
        match self.outbound.try_send(Ok(frame)) {
            Ok(()) => {
                self.dropped_in_a_row = 0;
                Ok(())
            }
            Err(mpsc::error::TrySendError::Full(Ok(proto::ServerFrame {
                frame: Some(proto::server_frame::Frame::Estimates(e)),
            }))) => {
                self.pending = e.estimates;
                if self.pending.len() > self.keep_limit {
                    let drop = self.pending.len() - self.keep_limit;
                    self.pending.drain(..drop);
                    self.dropped_in_a_row += drop as u64;
                    self.metrics.estimates_coalesced.inc_by(drop as u64);
                }
                if self.dropped_in_a_row > self.s.drop_limit {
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
            // The client is gone; the reader task ends the run.
            Err(_) => {
                self.pending.clear();
                Ok(())
            }
        }
    }

    fn event(&mut self, e: proto::Event) -> Result<(), ServiceError> {
        use proto::event::Kind;
        if e.seq > MAX_SEQ {
            self.metrics.reject("bad_event");
            return Err(ServiceError::invalid(
                "event.seq",
                format!("{}: allowed [0, {MAX_SEQ}] (2^62)", e.seq),
            ));
        }
        let row = match e.kind {
            Some(Kind::Pick(p)) => {
                if p.mass_kg.is_some_and(|m| !(m.is_finite() && m >= 0.0)) {
                    self.metrics.reject("bad_event");
                    return Err(ServiceError::invalid(
                        "event.pick.mass_kg",
                        "must be finite and ≥ 0",
                    ));
                }
                EventRow {
                    seq: e.seq,
                    kind: "pick".into(),
                    mass_kg: p.mass_kg,
                    text: None,
                }
            }
            Some(Kind::Drop(_)) => EventRow {
                seq: e.seq,
                kind: "drop".into(),
                mass_kg: None,
                text: None,
            },
            Some(Kind::Marker(m)) => {
                if m.text.len() > 1024 {
                    self.metrics.reject("bad_event");
                    return Err(ServiceError::invalid(
                        "event.marker.text",
                        format!("{} bytes; at most 1024", m.text.len()),
                    ));
                }
                EventRow {
                    seq: e.seq,
                    kind: "marker".into(),
                    mass_kg: None,
                    text: Some(m.text),
                }
            }
            None => {
                self.metrics.reject("bad_event");
                return Err(ServiceError::invalid(
                    "event.kind",
                    "one of pick, drop or marker is required",
                ));
            }
        };
        self.chunk_events.push(row);
        Ok(())
    }

    /// Hands the pending chunk (samples, estimates, events, counters) to the writer.
    async fn flush(&mut self) -> Result<(), ServiceError> {
        let _ = self.send_pending();
        if self.chunk_count == 0
            && self.chunk_events.is_empty()
            && self.duplicates == 0
            && self.time_gaps == 0
        {
            return Ok(());
        }
        if let Some(load) = &mut self.load
            && self.step_count > 0
        {
            let per_sample = SESSION_OVERHEAD_NS + self.step_ns as f64 / self.step_count as f64;
            load.set((per_sample * self.s.sample_rate_hz) as u64);
            (self.step_ns, self.step_count) = (0, 0);
        }
        let p = self.s.sensor_ids.len();
        let n = self.est.state.len();
        let cap = self.s.chunk_samples;
        let chunk = ChunkWrite {
            run_id: self.s.run_id.clone(),
            first_seq: self.chunk_first,
            count: self.chunk_count,
            t_range_ns: codec::t_range_ns(&self.chunk_samples, p).unwrap_or((0, 0)),
            last_seq: self.last_seq,
            samples: std::mem::replace(
                &mut self.chunk_samples,
                Vec::with_capacity(cap * codec::sample_stride(p)),
            ),
            estimates: std::mem::replace(
                &mut self.chunk_estimates,
                Vec::with_capacity(cap * codec::estimate_stride(n)),
            ),
            events: std::mem::take(&mut self.chunk_events),
            duplicates: std::mem::take(&mut self.duplicates),
            time_gaps: std::mem::take(&mut self.time_gaps),
            durable: self.durable.clone(),
        };
        self.chunk_count = 0;
        self.writer
            .write(chunk)
            .await
            .map_err(|e| ServiceError::Unavailable(e.to_string()))
    }
}

/// Builds a moving bank's re-centred grid on tokio's blocking pool, so neither the bank
/// worker (and the other runs on it) nor a resumed run's replay waits for it unless it is
/// late; outside a runtime it builds when due.
struct OnBlockingPool;

impl BankBuilder for OnBlockingPool {
    fn start(&mut self, plan: RecentrePlan) -> PendingBank {
        let Ok(runtime) = tokio::runtime::Handle::try_current() else {
            return PendingBank::new(move || plan.build());
        };
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        runtime.spawn_blocking(move || {
            let _ = tx.send(plan.build());
        });
        PendingBank::new(move || {
            rx.recv().map_err(|_| {
                ModelError::inconsistent("bank", "the re-centred bank's build was lost")
            })?
        })
    }
}

/// The samples accepted within the resend window, by seq, so that a resent sample is
/// recognised as the one stored (an idempotent duplicate) or refused: changed values, or a
/// seq that was skipped and arrives late. A ring of (seq, digest) slots, allocated once.
struct ResendLog {
    slots: Vec<(u64, u64)>,
}

impl ResendLog {
    fn new(window: u64) -> Self {
        Self {
            slots: vec![(u64::MAX, 0); usize::try_from(window.max(1)).unwrap_or(usize::MAX)],
        }
    }

    fn slot(&self, seq: u64) -> usize {
        (seq % self.slots.len() as u64) as usize
    }

    fn record(&mut self, seq: u64, digest: u64) {
        let i = self.slot(seq);
        self.slots[i] = (seq, digest);
    }

    /// The digest of the accepted sample `seq`, if it is still in the window.
    fn get(&self, seq: u64) -> Option<u64> {
        let (s, d) = self.slots[self.slot(seq)];
        (s == seq).then_some(d)
    }
}

/// The wire form of an estimate: `weights` empty when not reported.
fn estimate_message(
    h: &EstimateHead,
    state: &[f64],
    weights: &[f64],
    sensor_ids: &[String],
) -> proto::Estimate {
    let f = h.flags;
    proto::Estimate {
        seq: h.seq,
        state: state.to_vec(),
        tip_position_m: h.tip_position_m,
        tip_velocity_m_s: h.tip_velocity_m_s,
        payload_kg: h.payload_kg,
        payload_spread_kg: h.payload_spread_kg,
        weights: weights.to_vec(),
        selected: h.selected,
        command_m: h.command_m,
        flags: Some(proto::EstimateFlags {
            warming_up: f & codec::FLAG_WARMING_UP != 0,
            low_excitation: f & codec::FLAG_LOW_EXCITATION != 0,
            at_grid_edge: f & codec::FLAG_AT_GRID_EDGE != 0,
            excluded_sensor: codec::excluded_sensor(f)
                .and_then(|k| sensor_ids.get(k).cloned())
                .unwrap_or_default(),
            degraded: f & codec::FLAG_DEGRADED != 0,
            time_gap: f & codec::FLAG_TIME_GAP != 0,
        }),
    }
}

/// [`sample_digest`] of a sample as received.
fn wire_digest(s: &proto::Sample) -> u64 {
    sample_digest(
        s.t_ns,
        s.drive_position_m,
        s.setpoint_m,
        &s.accelerations_m_s2,
    )
}

/// A digest of a sample's values, bit for bit (a stored sample decodes to the same bits).
fn sample_digest(t_ns: i64, drive_m: f64, setpoint_m: Option<f64>, acc: &[f64]) -> u64 {
    use std::hash::Hasher;
    let mut h = std::hash::DefaultHasher::new();
    h.write_i64(t_ns);
    h.write_u64(drive_m.to_bits());
    h.write_u64(setpoint_m.map_or(u64::MAX, f64::to_bits));
    for a in acc {
        h.write_u64(a.to_bits());
    }
    h.finish()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::bank::BankConfig;
    use crate::api::{Format, parse_robot};
    use crate::store::NewRun;
    use proptest::prelude::*;

    /// A resend covers this many seqs in these tests, so that far-backwards frames occur.
    const WINDOW: u64 = 6;

    /// One generated frame: where it starts relative to the end of the previous one, its
    /// length, what is wrong with it (`fault` ≥ 5: nothing), and whether the client's clock
    /// jumped back before it (so resent samples carry new times).
    #[derive(Debug, Clone)]
    struct Frame {
        start_step: i64,
        len: usize,
        fault: u8,
        clock_jump: bool,
    }

    fn frame() -> impl Strategy<Value = Frame> {
        (
            -9i64..=3,
            1usize..=4,
            0u8..48,
            proptest::bool::weighted(0.1),
        )
            .prop_map(|(start_step, len, fault, clock_jump)| Frame {
                start_step,
                len,
                fault,
                clock_jump,
            })
    }

    fn acceleration(seq: u64, k: usize) -> f64 {
        (seq as f64 * 0.37 + k as f64).sin() * 0.1
    }

    /// The frames as the client sends them: consecutive seqs from `first_seq`, values that
    /// are the same whenever a seq is sent again (a faithful resend) unless the clock jumped
    /// in between or the frame's fault changes them, and the fault injected into the last
    /// sample.
    fn build(frames: &[Frame], sensors: usize) -> Vec<proto::Samples> {
        let mut next = 0i64;
        let mut clock_ns = 0i64;
        frames
            .iter()
            .map(|f| {
                let first = (next + f.start_step).max(0) as u64;
                next = first as i64 + f.len as i64;
                if f.clock_jump {
                    clock_ns -= 5_000_000;
                }
                let mut samples: Vec<proto::Sample> = (first..first + f.len as u64)
                    .map(|seq| proto::Sample {
                        seq,
                        t_ns: clock_ns + seq as i64 * 1_000_000,
                        drive_position_m: seq as f64 * 1e-4,
                        accelerations_m_s2: (0..sensors).map(|k| acceleration(seq, k)).collect(),
                        setpoint_m: seq.is_multiple_of(2).then_some(seq as f64 * 1e-4),
                    })
                    .collect();
                let last = samples.last_mut().expect("len ≥ 1");
                match f.fault {
                    0 => last.accelerations_m_s2[sensors - 1] = f64::NAN,
                    1 => last.accelerations_m_s2.push(0.0),
                    2 => last.drive_position_m = f64::INFINITY,
                    3 => last.seq += 1,
                    // Refused only where it changes a resent sample.
                    4 => last.accelerations_m_s2[0] += 1e-3,
                    _ => {}
                }
                proto::Samples {
                    first_seq: first,
                    samples,
                }
            })
            .collect()
    }

    /// The contract: a frame is refused whole when a value is not finite, the sensor count
    /// or the seq run is wrong, it starts `WINDOW` or more behind the last accepted seq, or
    /// it resends a seq that was never accepted (skipped) or with other values; the refusal
    /// ends the run. Otherwise its new seqs are accepted and its resent ones ignored.
    /// Returns the accepted samples and whether a frame was refused.
    fn expected(frames: &[proto::Samples], sensors: usize) -> (Vec<proto::Sample>, bool) {
        let mut accepted: Vec<proto::Sample> = Vec::new();
        for b in frames {
            let last = accepted.last().map(|a| a.seq);
            let far_back = last.is_some_and(|l| b.first_seq <= l && l - b.first_seq >= WINDOW);
            let bad = b.samples.iter().enumerate().any(|(i, s)| {
                s.seq != b.first_seq + i as u64
                    || s.accelerations_m_s2.len() != sensors
                    || !s.drive_position_m.is_finite()
                    || s.accelerations_m_s2.iter().any(|a| !a.is_finite())
                    || last.is_some_and(|l| s.seq <= l && !accepted.iter().any(|a| a == s))
            });
            if far_back || bad {
                return (accepted, true);
            }
            for s in &b.samples {
                if accepted.last().is_none_or(|a| s.seq > a.seq) {
                    accepted.push(s.clone());
                }
            }
        }
        (accepted, false)
    }

    fn bank() -> (Bank, Vec<String>) {
        let robot = parse_robot(crate::demo::DEMO_ROBOT_TOML, Format::Toml).unwrap();
        let ids: Vec<String> = robot.sensors().iter().map(|s| s.id.clone()).collect();
        let spec = BankConfig {
            candidates: "0.1,0.3".into(),
            ..Default::default()
        }
        .to_spec(ids.len(), 100, &|f| f.to_owned())
        .unwrap();
        (Bank::new(&robot, spec, 1000.0, 0.0).unwrap(), ids)
    }

    /// Streams `frames` through a session onto a real store and reads the run back.
    async fn stream(
        bank: Bank,
        ids: Vec<String>,
        frames: Vec<proto::Samples>,
        case: u64,
    ) -> (SessionEnd, Vec<SampleRecord>, Vec<codec::EstimateRecord>) {
        let (store, dir) = crate::store::tests::temp_store(&format!("session-{case}")).await;
        let run_id = "prop";
        store
            .create_run(&NewRun {
                sensor_layout: ids.clone(),
                state_dim: bank.new_estimate().state.len(),
                ..crate::store::tests::new_run(run_id)
            })
            .await
            .unwrap();
        let metrics = Arc::new(Metrics::new());
        let (writer, _health, writer_task) = crate::store::writer::spawn(
            store.clone(),
            16,
            std::time::Duration::from_secs(5),
            metrics.clone(),
        );
        let (out_tx, mut out_rx) = mpsc::channel(8);
        let reader = tokio::spawn(async move { while out_rx.recv().await.is_some() {} });
        let durable = Arc::new(watch::channel(Durable::default()).0);
        let settings = SessionSettings {
            run_id: Arc::from(run_id),
            sample_rate_hz: 1000.0,
            sensor_ids: ids,
            reply_every: 1,
            report_weights: true,
            chunk_samples: 5,
            coalesce_limit: 100,
            drop_limit: 1000,
            warmup_samples: 3,
            resend_window: WINDOW,
        };
        let session = Session::new(settings, bank, out_tx, writer, durable.clone(), metrics);
        let (tx, rx) = mpsc::channel(2);
        let run = tokio::spawn(session.run(rx));
        for f in frames {
            if tx.send(Inbound::Samples(f, Instant::now())).await.is_err() {
                break;
            }
        }
        drop(tx);
        let end = run.await.unwrap();
        writer_task.await.unwrap();
        reader.await.unwrap();
        assert_eq!(
            durable.borrow().seq,
            end.last_seq,
            "everything accepted is durable"
        );
        let row = store.get_run(run_id).await.unwrap();
        let samples = store.samples(&row, 0, u64::MAX).await.unwrap();
        let estimates = store.estimates(&row, 0, u64::MAX).await.unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        (end, samples, estimates)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        /// Any stream of frames (faithful and altered resends, gaps and late samples,
        /// far-backwards starts, clock jumps, NaN and infinite values, wrong sensor counts,
        /// broken seq runs): the session never panics, stores exactly the samples the
        /// contract accepts (in order, each with its estimate), and ends a refused stream
        /// with INVALID_ARGUMENT naming a sample field, keeping everything before it.
        #[test]
        fn a_session_stores_exactly_what_it_accepts(frames in proptest::collection::vec(frame(), 1..24)) {
            static CASE: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
            let case = CASE.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let (bank, ids) = bank();
            let sent = build(&frames, ids.len());
            let (accepted, refused) = expected(&sent, ids.len());
            let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
            let (end, samples, estimates) = rt.block_on(stream(bank, ids, sent, case));

            prop_assert_eq!(end.last_seq, accepted.last().map(|a| a.seq));
            match (&end.error, refused) {
                (None, false) => {}
                (Some(ServiceError::InvalidArgument { field, .. }), true) => {
                    prop_assert!(field.starts_with("samples."), "{}", field);
                }
                (e, r) => prop_assert!(false, "error {:?}, refusal expected: {}", e, r),
            }
            let seqs: Vec<u64> = samples.iter().map(|s| s.seq).collect();
            let want: Vec<u64> = accepted.iter().map(|a| a.seq).collect();
            prop_assert_eq!(&seqs, &want);
            for (s, a) in samples.iter().zip(&accepted) {
                prop_assert_eq!(
                    (s.t_ns, s.drive_position_m, s.setpoint_m, &s.accelerations_m_s2),
                    (a.t_ns, a.drive_position_m, a.setpoint_m, &a.accelerations_m_s2),
                    "seq {}", a.seq
                );
            }
            let est_seqs: Vec<u64> = estimates.iter().map(|e| e.head.seq).collect();
            prop_assert_eq!(est_seqs, want);
            prop_assert!(estimates.iter().all(|e| e.state.iter().all(|x| x.is_finite())));
        }
    }
}
