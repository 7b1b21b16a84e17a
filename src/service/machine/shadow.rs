//! A shadow bank of a run (`Start.shadow_banks`, issue 20 §2): another bank stepped on the
//! same samples as the run's own, right after it, with the same unusable readings and the
//! same gap flags, so that its estimates are those a replay of the run under that bank
//! gives (`service::replay`), bit for bit. Its command is computed and stored, never sent:
//! only the run's own bank commands the drive.
//!
//! Not here: where its estimates are stored (the driver writes them as chunks of the
//! shadow's own run) or whether a shadow fits the run's budget (`service::shadows`).

use flexstate_core::estimate::bank::{Bank, BankBuilder, BankEstimate, Recentring};

use crate::error::ServiceError;
use crate::store::codec::{self, EstimateHead};

/// One shadow bank and the estimates of the chunk being filled.
pub struct ShadowLane {
    bank: Bank,
    est: BankEstimate,
    scheduled: bool,
    payload_axis: Option<usize>,
    recentring: Recentring,
    warmup_samples: u64,
    estimates: Vec<u8>,
    capacity: usize,
}

/// What the run's own step decided about one sample, for its shadows.
#[derive(Debug, Clone, Copy)]
pub(super) struct SampleContext<'a> {
    pub seq: u64,
    pub u: f64,
    pub y: &'a [f64],
    /// The reference the command follows (set point, or the drive position).
    pub r: f64,
    /// Per sensor: unusable reading; `any` if one is.
    pub unusable: &'a [bool],
    pub any: bool,
    /// The sample's time-gap and sensor-invalid flags (the same for every bank).
    pub sample_flags: u32,
    /// Samples stepped so far, this one included; whether seqs were missing before it.
    pub stepped: u64,
    pub gap_pending: bool,
}

impl ShadowLane {
    /// A lane over a built bank with its own warm-up (its configuration's score time
    /// constant), room for chunks of `chunk_samples`; a moving bank's re-centred grids
    /// are built by `builder`.
    pub fn new(
        bank: Bank,
        warmup_samples: u64,
        sample_rate_hz: f64,
        builder: Box<dyn BankBuilder>,
        chunk_samples: usize,
    ) -> Self {
        let est = bank.new_estimate();
        let capacity = chunk_samples * codec::estimate_stride(est.state.len());
        Self {
            scheduled: bank.closed_loop_radius().is_some(),
            payload_axis: bank.payload_axis(),
            est,
            bank,
            recentring: Recentring::new(sample_rate_hz, builder),
            warmup_samples,
            estimates: Vec::with_capacity(capacity),
            capacity,
        }
    }

    /// Models in the bank.
    pub fn models(&self) -> usize {
        self.bank.len()
    }

    /// Steps the bank on the sample and appends its estimate.
    pub(super) fn step(&mut self, s: &SampleContext) -> Result<(), ServiceError> {
        step_bank(
            &mut self.bank,
            &mut self.est,
            &mut self.recentring,
            s.u,
            s.y,
            s.unusable,
            s.any,
        )?;
        let command = if self.scheduled {
            self.bank.command(s.r, &self.est.weights).unwrap_or(s.r)
        } else {
            s.r
        };
        let flags = s.sample_flags
            | super::estimate_flags(&self.est, s.stepped, self.warmup_samples, s.gap_pending);
        let head = estimate_head(s.seq, &self.est, self.payload_axis, command, flags);
        codec::put_estimate(&mut self.estimates, &head, self.est.state.as_slice());
        Ok(())
    }

    /// The estimates of the chunk just sealed; the lane starts a fresh buffer.
    pub(super) fn take(&mut self) -> Vec<u8> {
        std::mem::replace(&mut self.estimates, Vec::with_capacity(self.capacity))
    }
}

/// The stored head of a bank's estimate `est` of sample `seq` (payload and spread from its
/// payload axis, NaN for a bank over another parameter).
pub(super) fn estimate_head(
    seq: u64,
    est: &BankEstimate,
    payload_axis: Option<usize>,
    command_m: f64,
    flags: u32,
) -> EstimateHead {
    let (payload, spread) = match payload_axis {
        Some(a) => (est.parameters[a], est.spread[a]),
        None => (f64::NAN, f64::NAN),
    };
    EstimateHead {
        seq,
        tip_position_m: est.tip_position_m,
        tip_velocity_m_s: est.tip_velocity_m_s,
        payload_kg: payload,
        payload_spread_kg: spread,
        command_m,
        selected: est.selected as u32,
        flags,
    }
}

/// Steps `bank` on one sample, without the unusable readings when there are any, then lets
/// a moving bank re-centre (the same for the run's bank and its shadows).
pub(super) fn step_bank(
    bank: &mut Bank,
    est: &mut BankEstimate,
    recentring: &mut Recentring,
    u: f64,
    y: &[f64],
    unusable: &[bool],
    any: bool,
) -> Result<(), ServiceError> {
    let stepped = if !any {
        bank.step(u, y, est)
    } else {
        bank.step_without(u, y, unusable, est)
    };
    stepped.map_err(|e| ServiceError::invalid("samples", e.to_string()))?;
    // A moving bank: the re-centred grid is built elsewhere (the builder's choice) and
    // takes over a fixed number of samples later, so a replay (resume) re-centres at the
    // same samples wherever the build ran.
    recentring
        .after_step(bank, est)
        .map(|_| ())
        .map_err(|e| ServiceError::Internal(format!("re-centring the bank: {e}")))
}
