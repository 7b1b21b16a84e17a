//! `RunMachine`: one run as a synchronous state machine. It takes one client frame at a
//! time and says what follows from it: the estimates to send, the chunks to store, or the
//! precise error. Validation, the resend and duplicate rules, time gaps, the bank step, the
//! command, the flags and the record encoding all live here; the async driver
//! (`crate::grpc::stream`) owns the channels, the timers, flushing and coalescing, and
//! nothing else.
//!
//! What it does not do: it knows no transport (frames come in through [`WireSample`] and
//! [`Event`], estimates go out as [`Replies`]), starts no task and waits for nothing, so a
//! test drives it directly, without a runtime or a store. It reads the clock only to time
//! the bank step for the metrics and for the driver's choice of where a bank steps.

use std::sync::Arc;
use std::time::Instant;

use flexstate_core::estimate::bank::{Bank, BankBuilder};
use prometheus_client::metrics::counter::Counter;

use crate::error::ServiceError;
use crate::metrics::Metrics;
use crate::store::EventRow;
use crate::store::codec::{self, EstimateHead, SampleRecord};
use crate::store::writer::{Chunk, ShadowEstimates};
use lane::{BankLane, SampleContext, ShadowLane};
use validate::{ResendLog, sample_digest};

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

/// Longest marker text, bytes.
pub const MAX_MARKER_BYTES: usize = 1024;

/// One sample as the client sent it (the gRPC message implements this, so a frame is
/// validated and stepped where it was decoded, without a copy).
pub trait WireSample {
    /// The sample's seq.
    fn seq(&self) -> u64;
    /// The client's clock, ns.
    fn t_ns(&self) -> i64;
    /// Drive (encoder) position, m.
    fn drive_position_m(&self) -> f64;
    /// The drive's set point, m, if the client sends one.
    fn setpoint_m(&self) -> Option<f64>;
    /// One acceleration per sensor of the run's layout, m/s².
    fn accelerations_m_s2(&self) -> &[f64];
    /// One angle per joint of a chain robot, rad (empty for other robots).
    fn joint_angles_rad(&self) -> &[f64];
}

/// Implements [`WireSample`] for a struct whose fields are named as its methods
/// (`seq`, `t_ns`, `drive_position_m`, `setpoint_m`, `accelerations_m_s2`,
/// `joint_angles_rad`): the proto
/// message, a stored sample a replay sends through again, a test's sample.
#[macro_export]
macro_rules! wire_sample_by_fields {
    ($t:ty) => {
        impl $crate::service::machine::WireSample for $t {
            fn seq(&self) -> u64 {
                self.seq
            }
            fn t_ns(&self) -> i64 {
                self.t_ns
            }
            fn drive_position_m(&self) -> f64 {
                self.drive_position_m
            }
            fn setpoint_m(&self) -> Option<f64> {
                self.setpoint_m
            }
            fn accelerations_m_s2(&self) -> &[f64] {
                &self.accelerations_m_s2
            }
            fn joint_angles_rad(&self) -> &[f64] {
                &self.joint_angles_rad
            }
        }
    };
}

/// What an event says.
#[derive(Debug, Clone, PartialEq)]
pub enum EventKind {
    /// The gripper took a payload (its mass if the cell knows it).
    Pick {
        /// kg.
        mass_kg: Option<f64>,
    },
    /// The gripper let the payload go.
    Drop,
    /// Free text, such as `move:A` (the cycle analysis segments at `move` markers).
    Marker {
        /// At most [`MAX_MARKER_BYTES`].
        text: String,
    },
}

/// An event at a seq.
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    /// The sample it belongs to.
    pub seq: u64,
    /// What happened.
    pub kind: EventKind,
}

/// The fixed settings of a run.
#[derive(Debug, Clone)]
pub struct MachineSettings {
    /// Hz.
    pub sample_rate_hz: f64,
    /// Sensor ids, in sample order.
    pub sensor_ids: Vec<String>,
    /// Joint angles per sample (a chain robot's joints, from the base outward; 0 for other
    /// robots).
    pub joint_count: usize,
    /// Answer every k-th seq (≥ 1).
    pub reply_every: u64,
    /// Include the candidate weights in the answers.
    pub report_weights: bool,
    /// Samples per stored chunk.
    pub chunk_samples: usize,
    /// Samples before the weights mean anything (one score time constant).
    pub warmup_samples: u64,
    /// A sample at most this many seqs behind the last accepted one is a resend, checked
    /// against the copy accepted first; farther back the frame is refused (seq going
    /// backwards). The machine keeps 16 bytes per seq of it.
    pub resend_window: u64,
    /// Per sensor, in sample order: its full scale (a reading at or past ± it is
    /// saturated, unusable); `f64::INFINITY` when the robot gives none.
    pub ranges: Vec<f64>,
}

impl MachineSettings {
    /// What the run's sample records hold.
    pub fn sample_shape(&self) -> codec::SampleShape {
        codec::SampleShape {
            sensors: self.sensor_ids.len(),
            joints: self.joint_count,
        }
    }
}

/// The estimates a frame produced, in seq order, kept flat (one buffer of heads, one of
/// values) so that producing them allocates nothing once the buffers have grown.
#[derive(Debug, Default)]
pub struct Replies {
    heads: Vec<EstimateHead>,
    /// Per estimate, the sensors whose reading was unusable (bit k: sensor k).
    unusable: Vec<u64>,
    values: Vec<f64>,
    state_len: usize,
    weights_len: usize,
}

impl Replies {
    /// Estimates held.
    pub fn len(&self) -> usize {
        self.heads.len()
    }

    /// Whether none is held.
    pub fn is_empty(&self) -> bool {
        self.heads.is_empty()
    }

    /// Each estimate: its head, its state and its weights (empty when not reported).
    pub fn iter(&self) -> impl Iterator<Item = (&EstimateHead, &[f64], &[f64])> {
        let stride = self.state_len + self.weights_len;
        self.heads
            .iter()
            .zip(self.values.chunks_exact(stride.max(1)))
            .map(|(h, v)| (h, &v[..self.state_len], &v[self.state_len..]))
    }

    /// Each estimate's unusable sensors (bit k: sensor k of the layout), in the order of
    /// [`Replies::iter`].
    pub fn unusable(&self) -> &[u64] {
        &self.unusable
    }

    /// Forgets them (keeping the buffers).
    pub fn clear(&mut self) {
        self.heads.clear();
        self.unusable.clear();
        self.values.clear();
    }

    fn push(&mut self, head: EstimateHead, unusable: u64, state: &[f64], weights: &[f64]) {
        debug_assert_eq!(
            (state.len(), weights.len()),
            (self.state_len, self.weights_len)
        );
        self.heads.push(head);
        self.unusable.push(unusable);
        self.values.extend_from_slice(state);
        self.values.extend_from_slice(weights);
    }
}

/// What frames produced since the driver last took it.
#[derive(Debug, Default)]
pub struct Output {
    /// Estimates to send.
    pub replies: Replies,
    /// Chunks to store, in order.
    pub chunks: Vec<Chunk>,
}

impl Output {
    /// Whether there is nothing to send or store.
    pub fn is_empty(&self) -> bool {
        self.replies.is_empty() && self.chunks.is_empty()
    }
}

/// The bank step's cost since it was last taken.
#[derive(Debug, Clone, Copy, Default)]
pub struct StepCost {
    /// Summed over the steps, ns.
    pub total_ns: u64,
    /// Steps.
    pub steps: u64,
}

impl StepCost {
    /// Mean per step, ns (`None` before the first step).
    pub fn mean_ns(&self) -> Option<f64> {
        (self.steps > 0).then(|| self.total_ns as f64 / self.steps as f64)
    }
}

/// One run's state.
pub struct RunMachine {
    s: MachineSettings,
    /// The run's own bank: its estimates are answered and its command drives the robot.
    own: BankLane,
    last_seq: Option<u64>,
    last_t_ns: Option<i64>,
    stepped: u64,
    gap_pending: bool,
    /// Per sensor: whether the sample being stepped has an unusable reading.
    unusable: Vec<bool>,
    /// The chunk being filled.
    chunk: Chunk,
    resent: ResendLog,
    cost: StepCost,
    metrics: Arc<Metrics>,
    /// `metrics.rejected` for a flagged time gap, resolved once (it is counted per sample).
    time_gap_counter: Counter,
    /// The run's shadow banks, stepped after its own on every sample.
    shadows: Vec<ShadowLane>,
}

impl std::fmt::Debug for RunMachine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunMachine")
            .field("models", &self.own.models())
            .field("last_seq", &self.last_seq)
            .finish_non_exhaustive()
    }
}

impl RunMachine {
    /// A run over a built bank; a moving bank's re-centred grids are built by `builder`.
    pub fn new(
        s: MachineSettings,
        bank: Bank,
        builder: Box<dyn BankBuilder>,
        metrics: Arc<Metrics>,
    ) -> Self {
        let time_gap_counter = metrics
            .rejected
            .get_or_create(&[("reason", "time_gap_flagged")])
            .clone();
        let mut m = Self {
            own: BankLane::new(bank, s.warmup_samples, s.sample_rate_hz, builder),
            last_seq: None,
            last_t_ns: None,
            stepped: 0,
            gap_pending: false,
            unusable: vec![false; s.sensor_ids.len()],
            chunk: Chunk::default(),
            resent: ResendLog::new(s.resend_window),
            cost: StepCost::default(),
            metrics,
            time_gap_counter,
            shadows: Vec::new(),
            s,
        };
        m.chunk = m.empty_chunk();
        m
    }

    /// The machine with `shadows` stepping beside its bank (`Start.shadow_banks`), in
    /// order; their estimates go with each chunk (`Chunk::shadows`).
    pub fn with_shadows(mut self, shadows: Vec<ShadowLane>) -> Self {
        self.shadows = shadows;
        self
    }

    /// Models in the shadow banks.
    pub fn shadow_models(&self) -> usize {
        self.shadows.iter().map(ShadowLane::models).sum()
    }

    /// A fresh chunk with room for a full one.
    fn empty_chunk(&self) -> Chunk {
        let cap = self.s.chunk_samples;
        Chunk {
            samples: Vec::with_capacity(cap * self.s.sample_shape().stride()),
            estimates: Vec::with_capacity(cap * codec::estimate_stride(self.state_len())),
            ..Chunk::default()
        }
    }

    /// An empty output sized for this run's estimates.
    pub fn new_output(&self) -> Output {
        Output {
            replies: Replies {
                state_len: self.state_len(),
                weights_len: self.weights_len(),
                ..Replies::default()
            },
            chunks: Vec::new(),
        }
    }

    /// The run's settings.
    pub fn settings(&self) -> &MachineSettings {
        &self.s
    }

    /// Models in the bank.
    pub fn models(&self) -> usize {
        self.own.models()
    }

    /// Length of the estimated state.
    pub fn state_len(&self) -> usize {
        self.own.est().state.len()
    }

    fn weights_len(&self) -> usize {
        if self.s.report_weights {
            self.own.models()
        } else {
            0
        }
    }

    /// Highest seq accepted.
    pub fn last_seq(&self) -> Option<u64> {
        self.last_seq
    }

    /// The bank step's cost since it was last taken.
    pub fn step_cost(&self) -> StepCost {
        self.cost
    }

    /// The bank step's cost since the last call, and a fresh count.
    pub fn take_step_cost(&mut self) -> StepCost {
        std::mem::take(&mut self.cost)
    }

    /// Steps the bank through stored samples (a resumed run) without answering or storing.
    pub fn replay(&mut self, samples: &[SampleRecord]) -> Result<(), ServiceError> {
        for r in samples {
            self.step(
                r.drive_position_m,
                &r.accelerations_m_s2,
                &r.joint_angles_rad,
            )?;
            self.resent.record(r.seq, sample_digest(r));
            self.last_seq = Some(r.seq);
            self.last_t_ns = Some(r.t_ns);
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

    /// Steps the bank on one sample (a pose-scheduled bank first moved to its joint angles);
    /// returns the sensors whose readings it could not use (non-finite, or at or past the
    /// sensor's range), bit k for sensor k.
    fn step(&mut self, u: f64, y: &[f64], joints_rad: &[f64]) -> Result<u64, ServiceError> {
        let (mut mask, mut any) = (0u64, false);
        for (k, ((bad, v), range)) in self
            .unusable
            .iter_mut()
            .zip(y)
            .zip(&self.s.ranges)
            .enumerate()
        {
            *bad = !v.is_finite() || v.abs() >= *range;
            any |= *bad;
            if *bad {
                mask |= 1u64.checked_shl(k as u32).unwrap_or(0);
            }
        }
        self.own.advance(u, y, joints_rad, &self.unusable, any)?;
        self.stepped += 1;
        Ok(mask)
    }

    /// Takes one `Samples` frame (`first_seq` and its samples). The whole frame is checked
    /// before any of it is used, so a refused frame changes nothing; a bank that fails
    /// mid-frame keeps the samples before the failing one. Estimates and full chunks go
    /// into `out`.
    pub fn samples<S: WireSample>(
        &mut self,
        first_seq: u64,
        samples: &[S],
        out: &mut Output,
    ) -> Result<(), ServiceError> {
        self.validate(first_seq, samples)?;
        for smp in samples {
            self.sample(smp, out)?;
        }
        Ok(())
    }

    fn sample<S: WireSample>(&mut self, smp: &S, out: &mut Output) -> Result<(), ServiceError> {
        let seq = smp.seq();
        if let Some(l) = self.last_seq
            && seq <= l
        {
            // A resent sample (after a reconnect), the same as the copy stored
            // (`validate`).
            self.chunk.duplicates += 1;
            self.metrics.duplicates.inc();
            return Ok(());
        }
        // A chunk holds consecutive seqs only (the store finds samples by a chunk's first
        // seq and count): a jump starts a new one.
        if self.chunk.count > 0 && seq != self.chunk.first_seq + u64::from(self.chunk.count) {
            self.flush(out);
        }
        let t_ns = smp.t_ns();
        let drive_m = smp.drive_position_m();
        let setpoint_m = smp.setpoint_m();
        let acc = smp.accelerations_m_s2();
        let joints = smp.joint_angles_rad();
        let mut flags = self.gap_flags(seq, t_ns);
        let started = Instant::now();
        let unusable = self.step(drive_m, acc, joints)?;
        let r = setpoint_m.unwrap_or(drive_m);
        let command = self.own.command(r);
        if !self.shadows.is_empty() {
            let sample_flags = flags
                | if unusable != 0 {
                    codec::FLAG_SENSOR_INVALID
                } else {
                    0
                };
            let ctx = SampleContext {
                seq,
                u: drive_m,
                y: acc,
                joints_rad: joints,
                r,
                unusable: &self.unusable,
                any: unusable != 0,
                sample_flags,
                stepped: self.stepped,
                gap_pending: self.gap_pending,
            };
            for lane in &mut self.shadows {
                lane.step(&ctx)?;
            }
        }
        let took = started.elapsed();
        self.metrics.step_seconds.observe(took.as_secs_f64());
        self.cost.total_ns += u64::try_from(took.as_nanos()).unwrap_or(u64::MAX);
        self.cost.steps += 1;
        self.metrics.samples.inc();
        flags |= self.estimate_flags();
        if unusable != 0 {
            flags |= codec::FLAG_SENSOR_INVALID;
            codec::put_unusable(&mut self.chunk.unusable, self.chunk.count, unusable);
            self.metrics
                .unusable_readings
                .inc_by(u64::from(unusable.count_ones()));
        }
        let head = self.own.head(seq, command, flags);
        if self.chunk.count == 0 {
            self.chunk.first_seq = seq;
        }
        codec::put_sample(
            &mut self.chunk.samples,
            seq,
            t_ns,
            drive_m,
            setpoint_m,
            acc,
            joints,
        );
        let est = self.own.est();
        codec::put_estimate(&mut self.chunk.estimates, &head, est.state.as_slice());
        self.chunk.count += 1;
        self.resent.record(seq, sample_digest(smp));
        self.last_seq = Some(seq);
        self.last_t_ns = Some(t_ns);
        if seq.is_multiple_of(self.s.reply_every) {
            let weights = if self.s.report_weights {
                est.weights.as_slice()
            } else {
                &[]
            };
            out.replies
                .push(head, unusable, est.state.as_slice(), weights);
        }
        if self.chunk.count as usize >= self.s.chunk_samples {
            self.flush(out);
        }
        Ok(())
    }

    /// The time-gap flag of a new sample, and a pending degraded flag when seqs are missing
    /// (the bank steps once; it never integrates the gap).
    fn gap_flags(&mut self, seq: u64, t_ns: i64) -> u32 {
        let (Some(l), Some(t)) = (self.last_seq, self.last_t_ns) else {
            return 0;
        };
        let period_ns = 1e9 / self.s.sample_rate_hz;
        let steps = (seq - l) as f64;
        let dt = t_ns.saturating_sub(t) as f64;
        if seq > l + 1 {
            self.gap_pending = true;
        }
        if dt <= 0.0 || (dt - steps * period_ns).abs() > 0.5 * period_ns {
            self.chunk.time_gaps += 1;
            self.time_gap_counter.inc();
            return codec::FLAG_TIME_GAP;
        }
        0
    }

    /// The flags of the estimate just stepped; a pending gap is flagged once.
    fn estimate_flags(&mut self) -> u32 {
        let flags = self.own.flags(self.stepped, self.gap_pending);
        self.gap_pending = false;
        flags
    }

    fn reject(&self, reason: &'static str, e: ServiceError) -> ServiceError {
        self.metrics.reject(reason);
        e
    }

    /// Takes an event; it is stored with the next chunk.
    pub fn event(&mut self, e: Event) -> Result<(), ServiceError> {
        if e.seq > MAX_SEQ {
            return Err(self.reject(
                "bad_event",
                ServiceError::invalid(
                    "event.seq",
                    format!("{}: allowed [0, {MAX_SEQ}] (2^62)", e.seq),
                ),
            ));
        }
        let row = match e.kind {
            EventKind::Pick { mass_kg } => {
                if mass_kg.is_some_and(|m| !(m.is_finite() && m >= 0.0)) {
                    return Err(self.reject(
                        "bad_event",
                        ServiceError::invalid("event.pick.mass_kg", "must be finite and ≥ 0"),
                    ));
                }
                EventRow {
                    seq: e.seq,
                    kind: "pick".into(),
                    mass_kg,
                    text: None,
                }
            }
            EventKind::Drop => EventRow {
                seq: e.seq,
                kind: "drop".into(),
                mass_kg: None,
                text: None,
            },
            EventKind::Marker { text } => {
                if text.len() > MAX_MARKER_BYTES {
                    return Err(self.reject(
                        "bad_event",
                        ServiceError::invalid(
                            "event.marker.text",
                            format!("{} bytes; at most {MAX_MARKER_BYTES}", text.len()),
                        ),
                    ));
                }
                EventRow {
                    seq: e.seq,
                    kind: "marker".into(),
                    mass_kg: None,
                    text: Some(text),
                }
            }
        };
        self.chunk.events.push(row);
        Ok(())
    }

    /// Seals the chunk being filled (samples, estimates, events, counters) into `out`, if
    /// it holds anything.
    pub fn flush(&mut self, out: &mut Output) {
        let c = &self.chunk;
        if c.count == 0 && c.events.is_empty() && c.duplicates == 0 && c.time_gaps == 0 {
            return;
        }
        let fresh = self.empty_chunk();
        let mut chunk = std::mem::replace(&mut self.chunk, fresh);
        chunk.last_seq = self.last_seq;
        let shape = self.s.sample_shape();
        chunk.t_range_ns = codec::t_range_ns(&chunk.samples, shape).unwrap_or((0, 0));
        chunk.overview = codec::overview(&chunk.samples, &chunk.estimates, chunk.count, shape)
            .unwrap_or_default();
        for lane in &mut self.shadows {
            let estimates = lane.take();
            let overview =
                codec::overview(&chunk.samples, &estimates, chunk.count, shape).unwrap_or_default();
            chunk.shadows.push(ShadowEstimates {
                estimates,
                overview,
            });
        }
        out.chunks.push(chunk);
    }
}

pub mod lane;
mod validate;

#[cfg(test)]
mod tests;
