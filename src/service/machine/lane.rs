//! One bank stepping on a run's samples (`BankLane`): the run's own, and each of its shadow
//! banks (`Start.shadow_banks`, issue 20 §2, [`ShadowLane`]). A shadow steps right after the
//! run's bank on the same sample, with the same unusable readings and gap flags, so that its
//! estimates are those a replay of the run under that bank gives (`service::replay`), bit
//! for bit. Its command is computed and stored, never sent: only the run's own bank
//! commands the drive.
//!
//! Not here: validation, gaps and the chunk (the machine), where a shadow's estimates are
//! stored (the driver writes them as chunks of the shadow's own run) or whether a shadow
//! fits the run's budget (`service::shadows`).

use flexstate_core::estimate::bank::{Bank, BankBuilder, BankEstimate, Recentring};

use crate::error::ServiceError;
use crate::store::codec::{self, EstimateHead};

/// A bank, its estimate, and what the run needs of it per sample.
pub struct BankLane {
    bank: Bank,
    est: BankEstimate,
    scheduled: bool,
    pose_scheduled: bool,
    payload_axis: Option<usize>,
    recentring: Recentring,
    warmup_samples: u64,
}

impl BankLane {
    /// A lane over a built bank: its estimates warm up for `warmup_samples` (its
    /// configuration's score time constant); a moving bank's re-centred grids are built by
    /// `builder`.
    pub fn new(
        bank: Bank,
        warmup_samples: u64,
        sample_rate_hz: f64,
        builder: Box<dyn BankBuilder>,
    ) -> Self {
        Self {
            scheduled: bank.closed_loop_radius().is_some(),
            pose_scheduled: bank.scheduled_joints_rad().is_some(),
            payload_axis: bank.payload_axis(),
            est: bank.new_estimate(),
            bank,
            recentring: Recentring::new(sample_rate_hz, builder),
            warmup_samples,
        }
    }

    /// Models in the bank.
    pub fn models(&self) -> usize {
        self.bank.len()
    }

    /// The estimate after the last step.
    pub(super) fn est(&self) -> &BankEstimate {
        &self.est
    }

    /// Steps the bank on one sample, without the unusable readings when there are any
    /// (`any`), then lets a moving bank re-centre. A pose-scheduled bank is first moved to
    /// the sample's joint angles (the machine checked the count and that they are finite).
    pub(super) fn advance(
        &mut self,
        u: f64,
        y: &[f64],
        joints_rad: &[f64],
        unusable: &[bool],
        any: bool,
    ) -> Result<(), ServiceError> {
        if self.pose_scheduled {
            self.bank
                .set_pose(joints_rad)
                .map_err(|e| ServiceError::invalid("samples", e.to_string()))?;
        }
        let stepped = if !any {
            self.bank.step(u, y, &mut self.est)
        } else {
            self.bank.step_without(u, y, unusable, &mut self.est)
        };
        stepped.map_err(|e| ServiceError::invalid("samples", e.to_string()))?;
        // A moving bank: the re-centred grid is built elsewhere (the builder's choice) and
        // takes over a fixed number of samples later, so a replay (resume) re-centres at
        // the same samples wherever the build ran.
        self.recentring
            .after_step(&mut self.bank, &self.est)
            .map(|_| ())
            .map_err(|e| ServiceError::Internal(format!("re-centring the bank: {e}")))
    }

    /// The drive command toward the reference `r`: the scheduled LQR's, or `r` itself.
    pub(super) fn command(&mut self, r: f64) -> f64 {
        if self.scheduled {
            self.bank.command(r, &self.est.weights).unwrap_or(r)
        } else {
            r
        }
    }

    /// The flags of the estimate just stepped (`stepped` samples so far): warming up, low
    /// excitation, at the grid's edge, degraded (a sensor left out, or seqs missing just
    /// before: `gap_pending`), and which sensor was left out.
    pub(super) fn flags(&self, stepped: u64, gap_pending: bool) -> u32 {
        let est = &self.est;
        let mut flags = 0;
        if stepped <= self.warmup_samples {
            flags |= codec::FLAG_WARMING_UP;
        }
        if est.low_excitation {
            flags |= codec::FLAG_LOW_EXCITATION;
        }
        if est.at_grid_edge {
            flags |= codec::FLAG_AT_GRID_EDGE;
        }
        if est.excluded_sensor.is_some() || gap_pending {
            flags |= codec::FLAG_DEGRADED;
        }
        if let Some(k) = est.excluded_sensor {
            flags |= codec::excluded_sensor_flag(k);
        }
        flags
    }

    /// The stored head of the estimate of sample `seq` (payload and spread from the
    /// payload axis, NaN for a bank over another parameter).
    pub(super) fn head(&self, seq: u64, command_m: f64, flags: u32) -> EstimateHead {
        let est = &self.est;
        let (payload, spread) = match self.payload_axis {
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
}

/// One shadow bank and its estimates of the chunk being filled.
pub struct ShadowLane {
    lane: BankLane,
    estimates: Vec<u8>,
    capacity: usize,
}

/// What the run's own step decided about one sample, for its shadows.
#[derive(Debug, Clone, Copy)]
pub(super) struct SampleContext<'a> {
    pub seq: u64,
    pub u: f64,
    pub y: &'a [f64],
    pub joints_rad: &'a [f64],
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
    /// A shadow over `lane`, with room for chunks of `chunk_samples`.
    pub fn new(lane: BankLane, chunk_samples: usize) -> Self {
        let capacity = chunk_samples * codec::estimate_stride(lane.est.state.len());
        Self {
            lane,
            estimates: Vec::with_capacity(capacity),
            capacity,
        }
    }

    /// Models in the bank.
    pub fn models(&self) -> usize {
        self.lane.models()
    }

    /// Steps the bank on the sample and appends its estimate.
    pub(super) fn step(&mut self, s: &SampleContext) -> Result<(), ServiceError> {
        self.lane
            .advance(s.u, s.y, s.joints_rad, s.unusable, s.any)?;
        let command = self.lane.command(s.r);
        let flags = s.sample_flags | self.lane.flags(s.stepped, s.gap_pending);
        let head = self.lane.head(s.seq, command, flags);
        codec::put_estimate(&mut self.estimates, &head, self.lane.est.state.as_slice());
        Ok(())
    }

    /// The estimates of the chunk just sealed; the lane starts a fresh buffer.
    pub(super) fn take(&mut self) -> Vec<u8> {
        std::mem::replace(&mut self.estimates, Vec::with_capacity(self.capacity))
    }
}
