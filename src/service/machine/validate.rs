//! The checks a `Samples` frame passes before any of it is used (sizes, seq bounds and
//! order, sensor and joint counts, finite values, resends against the accepted copies), and the
//! resend log they check against: a ring of sample digests over the resend window.
//!
//! What it does not do: change the machine. A refused frame leaves it as it was.

use super::{MAX_BATCH_SAMPLES, MAX_SEQ, RunMachine, WireSample};
use crate::error::ServiceError;

impl RunMachine {
    pub(super) fn validate<S: WireSample>(
        &self,
        first_seq: u64,
        samples: &[S],
    ) -> Result<(), ServiceError> {
        let n = samples.len();
        if n > MAX_BATCH_SAMPLES {
            return Err(self.reject(
                "batch_too_large",
                ServiceError::exhausted(
                    "samples.samples",
                    format!("{n} samples in one frame; at most {MAX_BATCH_SAMPLES}"),
                ),
            ));
        }
        if n > 0 && first_seq > MAX_SEQ - n as u64 + 1 {
            return Err(self.reject(
                "seq_too_large",
                ServiceError::invalid(
                    "samples.first_seq",
                    format!(
                        "{first_seq}: with {n} samples the batch would pass the highest seq the store keys, {MAX_SEQ} (2^62); allowed seqs [0, {MAX_SEQ}]"
                    ),
                ),
            ));
        }
        if let Some(l) = self.last_seq
            && n > 0
            && first_seq <= l
            && l - first_seq >= self.s.resend_window
        {
            return Err(self.reject(
                "seq_backwards",
                ServiceError::invalid(
                    "samples.first_seq",
                    format!(
                        "{first_seq} is {} behind the last accepted seq {l}; a resend covers at most the last {} samples",
                        l - first_seq,
                        self.s.resend_window
                    ),
                ),
            ));
        }
        for (i, s) in samples.iter().enumerate() {
            self.validate_sample(first_seq, i, s)?;
        }
        Ok(())
    }

    fn validate_sample<S: WireSample>(
        &self,
        first_seq: u64,
        i: usize,
        s: &S,
    ) -> Result<(), ServiceError> {
        let p = self.s.sensor_ids.len();
        let f = |name: &str| format!("samples.samples[{i}].{name}");
        let seq = s.seq();
        let want = first_seq.wrapping_add(i as u64);
        if seq != want {
            return Err(self.reject(
                "seq_not_consecutive",
                ServiceError::invalid(
                    f("seq"),
                    format!(
                        "is {seq}; the batch starts at first_seq {first_seq} so this sample must be {want}"
                    ),
                ),
            ));
        }
        let acc = s.accelerations_m_s2();
        if acc.len() != p {
            return Err(self.reject(
                "sensor_count",
                ServiceError::invalid(
                    f("accelerations_m_s2"),
                    format!(
                        "{} values; the run's layout has {p} sensors ({})",
                        acc.len(),
                        self.s.sensor_ids.join(", ")
                    ),
                ),
            ));
        }
        let joints = s.joint_angles_rad();
        if joints.len() != self.s.joint_count {
            return Err(self.reject(
                "joint_count",
                ServiceError::invalid(
                    f("joint_angles_rad"),
                    match self.s.joint_count {
                        0 => format!(
                            "{} values; the run's robot has no joints (only a chain robot's samples carry joint angles)",
                            joints.len()
                        ),
                        j => format!(
                            "{} values; the run's robot is a chain with {j} joint(s): one angle per joint, rad, from the base outward",
                            joints.len()
                        ),
                    },
                ),
            ));
        }
        if let Some(k) = joints.iter().position(|a| !a.is_finite()) {
            return Err(self.reject(
                "not_finite",
                ServiceError::invalid(format!("{}[{k}]", f("joint_angles_rad")), "must be finite"),
            ));
        }
        if !s.drive_position_m().is_finite() {
            return Err(self.reject(
                "not_finite",
                ServiceError::invalid(f("drive_position_m"), "must be finite"),
            ));
        }
        // A non-finite reading is a glitch of that sensor, not a broken contract: it is
        // stored as it came and stepped without (`RunMachine::step`).
        if s.setpoint_m().is_some_and(|v| !v.is_finite()) {
            return Err(self.reject(
                "not_finite",
                ServiceError::invalid(f("setpoint_m"), "must be finite"),
            ));
        }
        // A resend must repeat what was accepted (the window check keeps it in the log's
        // reach).
        let Some(l) = self.last_seq.filter(|&l| seq <= l) else {
            return Ok(());
        };
        match self.resent.get(seq) {
            Some(d) if d == sample_digest(s) => Ok(()),
            Some(_) => Err(self.reject(
                "resend_differs",
                ServiceError::invalid(
                    format!("samples.samples[{i}]"),
                    format!(
                        "seq {seq} was accepted before with other values; a resend must repeat the sample exactly (t_ns, drive_position_m, setpoint_m, accelerations_m_s2, joint_angles_rad)"
                    ),
                ),
            )),
            None => Err(self.reject(
                "seq_out_of_order",
                ServiceError::invalid(
                    f("seq"),
                    format!(
                        "{seq} is behind the last accepted seq {l} but was never received: samples must arrive in seq order (missing seqs are flagged, not filled in later)"
                    ),
                ),
            )),
        }
    }
}

/// The samples accepted within the resend window, by seq, so that a resent sample is
/// recognised as the one stored (an idempotent duplicate) or refused: changed values, or a
/// seq that was skipped and arrives late. A ring of (seq, digest) slots, allocated once.
pub(super) struct ResendLog {
    slots: Vec<(u64, u64)>,
}

impl ResendLog {
    pub(super) fn new(window: u64) -> Self {
        Self {
            slots: vec![(u64::MAX, 0); usize::try_from(window.max(1)).unwrap_or(usize::MAX)],
        }
    }

    fn slot(&self, seq: u64) -> usize {
        (seq % self.slots.len() as u64) as usize
    }

    pub(super) fn record(&mut self, seq: u64, digest: u64) {
        let i = self.slot(seq);
        self.slots[i] = (seq, digest);
    }

    /// The digest of the accepted sample `seq`, if it is still in the window.
    pub(super) fn get(&self, seq: u64) -> Option<u64> {
        let (s, d) = self.slots[self.slot(seq)];
        (s == seq).then_some(d)
    }
}

/// A digest of a sample's values but its seq, bit for bit (a stored sample decodes to the
/// same bits as the one received).
pub(super) fn sample_digest<S: WireSample>(s: &S) -> u64 {
    use std::hash::Hasher;
    let mut h = std::hash::DefaultHasher::new();
    h.write_i64(s.t_ns());
    h.write_u64(s.drive_position_m().to_bits());
    h.write_u64(s.setpoint_m().map_or(u64::MAX, f64::to_bits));
    for a in s.accelerations_m_s2().iter().chain(s.joint_angles_rad()) {
        h.write_u64(a.to_bits());
    }
    h.finish()
}
