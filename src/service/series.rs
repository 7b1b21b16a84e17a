//! The decimated series of a stored run, for the dashboard's plots: every signal a run
//! page draws, reduced to at most one bucket per pixel with the minimum and the maximum of
//! each bucket (so a spike is never hidden), fed page by page from the stored chunks.
//! Its predicted-output signals are the accelerometers' output as the estimate predicts
//! it, ŷ = C z + D u, computed by the core's `estimate::bank::OutputPredictor` (the selected
//! candidate's output rows at the stored modal state z, u the drive position the bank
//! stepped on).
//!
//! Not here: reading the store (the caller feeds [`Decimator::push`] one page at a time,
//! so no request holds a whole run), the prediction's numerics (the core) or any JSON.

use crate::store::codec::{self, EstimateRecord, SampleRecord};

/// What a plotted signal is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Signal {
    /// Stable key (`drive_position_m`, `acc:tip`, `acc_est:tip` …).
    pub key: String,
    /// Legend text.
    pub label: String,
    /// SI unit.
    pub unit: &'static str,
}

/// Fixed signals before the per-sensor ones, in column order (`codec::signal_values`'s).
const FIXED: [(&str, &str, &str); codec::FIXED_SIGNALS] = [
    ("drive_position_m", "drive position", "m"),
    ("setpoint_m", "setpoint", "m"),
    ("command_m", "command", "m"),
    ("tip_position_m", "tip position (estimate)", "m"),
    ("tip_velocity_m_s", "tip velocity (estimate)", "m/s"),
    ("payload_kg", "payload", "kg"),
    ("payload_low_kg", "payload − spread", "kg"),
    ("payload_high_kg", "payload + spread", "kg"),
    ("selected", "selected candidate", "1"),
];

/// The signals of a run with sensors `layout`, in column order: the fixed ones, then each
/// accelerometer as measured, then as the estimate predicts it.
pub fn signals(layout: &[String]) -> Vec<Signal> {
    let fixed = FIXED.iter().map(|(k, l, u)| Signal {
        key: (*k).to_owned(),
        label: (*l).to_owned(),
        unit: u,
    });
    let measured = layout.iter().map(|id| Signal {
        key: format!("acc:{id}"),
        label: format!("{id} measured"),
        unit: "m/s²",
    });
    let predicted = layout.iter().map(|id| Signal {
        key: format!("acc_est:{id}"),
        label: format!("{id} estimated"),
        unit: "m/s²",
    });
    fixed.chain(measured).chain(predicted).collect()
}

/// The buckets' columns.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Buckets {
    /// First seq of each bucket.
    pub seq: Vec<u64>,
    /// Samples in each bucket.
    pub count: Vec<u32>,
    /// Per signal (the order of [`signals`]), the bucket minima; NaN where a bucket had no
    /// finite value (no setpoint sent, a glitch, no prediction).
    pub min: Vec<Vec<f64>>,
    /// Per signal, the bucket maxima.
    pub max: Vec<Vec<f64>>,
    /// The union of the estimates' flags in each bucket (`codec::FLAG_*`, low 16 bits).
    pub flags: Vec<u32>,
}

/// Reduces the samples of seqs `from..=to` to at most `buckets` buckets of equal seq span
/// (one bucket per sample when they are fewer).
#[derive(Debug)]
pub struct Decimator {
    from: u64,
    span: u128,
    buckets: u128,
    current: Option<u64>,
    lo: Vec<f64>,
    hi: Vec<f64>,
    values: Vec<f64>,
    out: Buckets,
}

impl Decimator {
    /// `signals` columns over seqs `from..=to` in at most `buckets` (≥ 1) buckets.
    pub fn new(signals: usize, from: u64, to: u64, buckets: usize) -> Self {
        let span = u128::from(to.saturating_sub(from)) + 1;
        Self {
            from,
            span,
            buckets: (buckets.max(1) as u128).min(span),
            current: None,
            lo: vec![f64::INFINITY; signals],
            hi: vec![f64::NEG_INFINITY; signals],
            values: vec![f64::NAN; signals],
            out: Buckets {
                min: vec![Vec::new(); signals],
                max: vec![Vec::new(); signals],
                ..Buckets::default()
            },
        }
    }

    /// Adds one sample and its estimate; `predicted` holds the estimated accelerometer
    /// outputs in layout order (NaN where there is none). Samples come in seq order.
    pub fn push(&mut self, s: &SampleRecord, e: &EstimateRecord, predicted: &[f64]) {
        self.enter(s.seq, 1, e.head.flags);
        let p = s.accelerations_m_s2.len();
        let v = &mut self.values;
        v.fill(f64::NAN);
        if codec::FIXED_SIGNALS + 2 * p == v.len() {
            codec::signal_values(
                s.drive_position_m,
                s.setpoint_m.unwrap_or(f64::NAN),
                &e.head,
                &s.accelerations_m_s2,
                v,
            );
            for (k, y) in predicted.iter().take(p).enumerate() {
                v[codec::FIXED_SIGNALS + p + k] = *y;
            }
        }
        // f64::min and max ignore a NaN operand: a missing value leaves the bucket as is.
        for ((lo, hi), x) in self.lo.iter_mut().zip(&mut self.hi).zip(v.iter()) {
            *lo = lo.min(*x);
            *hi = hi.max(*x);
        }
    }

    /// Adds a stored chunk's overview (`codec::overview`: `flags` and each measured signal's
    /// extremes) as a whole, to the bucket of its first seq in the range: for buckets many
    /// chunks wide, where a chunk's samples may spill into the next bucket by less than a
    /// chunk. Its predicted outputs are not in it.
    pub fn push_overview(&mut self, first_seq: u64, count: u32, flags: u32, pairs: &[(f64, f64)]) {
        self.enter(first_seq.max(self.from), count, flags);
        for ((lo, hi), (l, h)) in self.lo.iter_mut().zip(&mut self.hi).zip(pairs) {
            *lo = lo.min(*l);
            *hi = hi.max(*h);
        }
    }

    /// Opens the bucket of `seq` if it is not the current one, and counts `count` samples
    /// with `flags` into it.
    fn enter(&mut self, seq: u64, count: u32, flags: u32) {
        let bucket = (u128::from(seq.saturating_sub(self.from)) * self.buckets / self.span) as u64;
        if self.current != Some(bucket) {
            self.close();
            self.current = Some(bucket);
            self.out.seq.push(seq);
            self.out.count.push(0);
            self.out.flags.push(0);
        }
        if let (Some(c), Some(f)) = (self.out.count.last_mut(), self.out.flags.last_mut()) {
            *c += count;
            *f |= flags & 0xffff;
        }
    }

    fn close(&mut self) {
        if self.current.is_none() {
            return;
        }
        for (k, (lo, hi)) in self.lo.iter_mut().zip(&mut self.hi).enumerate() {
            let finite = lo.is_finite();
            self.out.min[k].push(if finite { *lo } else { f64::NAN });
            self.out.max[k].push(if finite { *hi } else { f64::NAN });
            *lo = f64::INFINITY;
            *hi = f64::NEG_INFINITY;
        }
    }

    /// The buckets.
    pub fn finish(mut self) -> Buckets {
        self.close();
        self.out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::codec::EstimateHead;
    const ONE_SENSOR: codec::SampleShape = codec::SampleShape {
        sensors: 1,
        joints: 0,
    };

    fn sample(seq: u64, acc: f64) -> SampleRecord {
        SampleRecord {
            seq,
            t_ns: seq as i64 * 1_000_000,
            drive_position_m: seq as f64,
            setpoint_m: None,
            accelerations_m_s2: vec![acc],
            joint_angles_rad: Vec::new(),
            unusable: 0,
        }
    }

    fn estimate(seq: u64, flags: u32) -> EstimateRecord {
        EstimateRecord {
            head: EstimateHead {
                seq,
                tip_position_m: 0.0,
                tip_velocity_m_s: 0.0,
                payload_kg: 0.4,
                payload_spread_kg: 0.1,
                command_m: 0.0,
                selected: 2,
                flags,
            },
            state: vec![],
        }
    }

    fn col(key: &str, layout: &[String]) -> usize {
        signals(layout).iter().position(|s| s.key == key).unwrap()
    }

    #[test]
    fn a_spike_survives_decimation_and_buckets_cover_the_range() {
        let layout = vec!["tip".to_owned()];
        let n = signals(&layout).len();
        let mut d = Decimator::new(n, 0, 9_999, 100);
        for seq in 0..10_000 {
            let acc = if seq == 5_017 {
                42.0
            } else {
                (seq % 7) as f64 * 0.1
            };
            d.push(
                &sample(seq, acc),
                &estimate(seq, u32::from(seq == 7_000) * 2),
                &[f64::NAN],
            );
        }
        let b = d.finish();
        assert_eq!(b.seq.len(), 100);
        assert_eq!(b.count.iter().map(|c| *c as usize).sum::<usize>(), 10_000);
        assert!(b.count.iter().all(|c| *c == 100), "equal buckets of 100");
        let acc = col("acc:tip", &layout);
        assert_eq!(
            b.max[acc][50], 42.0,
            "the spike is the maximum of its bucket"
        );
        assert_eq!(b.min[acc][50], 0.0);
        assert_eq!(b.max[acc].iter().filter(|v| **v == 42.0).count(), 1);
        // The drive position is the seq: each bucket's min and max are its ends.
        let drive = col("drive_position_m", &layout);
        assert_eq!((b.min[drive][3], b.max[drive][3]), (300.0, 399.0));
        // No setpoint was sent, no prediction made: NaN, not ±∞.
        assert!(b.min[col("setpoint_m", &layout)].iter().all(|v| v.is_nan()));
        assert!(
            b.max[col("acc_est:tip", &layout)]
                .iter()
                .all(|v| v.is_nan())
        );
        // The payload band.
        let (lo, hi) = (
            col("payload_low_kg", &layout),
            col("payload_high_kg", &layout),
        );
        assert!((b.min[lo][0] - 0.3).abs() < 1e-12 && (b.max[hi][0] - 0.5).abs() < 1e-12);
        // A flag marks only its bucket.
        assert_eq!(b.flags.iter().filter(|f| **f == 2).count(), 1);
        assert_eq!(b.flags[70], 2);
    }

    #[test]
    fn fewer_samples_than_buckets_are_returned_as_they_are() {
        let layout = vec!["tip".to_owned()];
        let n = signals(&layout).len();
        let mut d = Decimator::new(n, 10, 19, 1_000);
        // A seq jump inside the range: 10..=14 and 18..=19 stored.
        for seq in (10..15).chain(18..20) {
            d.push(
                &sample(seq, seq as f64),
                &estimate(seq, 0),
                &[seq as f64 + 0.5],
            );
        }
        let b = d.finish();
        assert_eq!(b.seq, vec![10, 11, 12, 13, 14, 18, 19]);
        let (acc, est) = (col("acc:tip", &layout), col("acc_est:tip", &layout));
        assert_eq!(b.min[acc], b.max[acc]);
        assert_eq!(b.min[acc][5], 18.0);
        assert_eq!(b.min[est][5], 18.5);
    }

    #[test]
    fn an_empty_range_has_no_buckets() {
        let d = Decimator::new(3, 5, 4, 10);
        assert!(d.finish().seq.is_empty());
    }

    #[test]
    fn overviews_fold_into_their_buckets_like_the_samples_they_sum_up() {
        let layout = vec!["tip".to_owned()];
        let n = signals(&layout).len();
        let (mut raw, mut ov) = (
            Decimator::new(n, 0, 9_999, 5),
            Decimator::new(n, 0, 9_999, 5),
        );
        for first in (0..10_000).step_by(100) {
            let (mut sb, mut eb) = (Vec::new(), Vec::new());
            for seq in first..first + 100 {
                let acc = if seq == 7_321 {
                    50.0
                } else {
                    (seq % 13) as f64
                };
                let s = sample(seq, acc);
                let e = estimate(seq, u32::from(seq == 4_000) * 4);
                codec::put_sample(
                    &mut sb,
                    seq,
                    s.t_ns,
                    s.drive_position_m,
                    None,
                    &s.accelerations_m_s2,
                    &[],
                );
                codec::put_estimate(&mut eb, &e.head, &e.state);
                raw.push(&s, &e, &[f64::NAN]);
            }
            let (flags, pairs) =
                codec::decode_overview(&codec::overview(&sb, &eb, 100, ONE_SENSOR).unwrap())
                    .unwrap();
            ov.push_overview(first, 100, flags, &pairs);
        }
        // Chunks align with the buckets here, so the two agree exactly (NaN, the missing
        // setpoint and predictions, compared as None).
        let opt = |b: &Buckets| -> Vec<Vec<Option<f64>>> {
            b.min
                .iter()
                .chain(&b.max)
                .map(|c| c.iter().map(|v| Some(*v).filter(|v| !v.is_nan())).collect())
                .collect()
        };
        let (r, o) = (raw.finish(), ov.finish());
        assert_eq!((&r.seq, &r.count, &r.flags), (&o.seq, &o.count, &o.flags));
        assert_eq!(opt(&r), opt(&o));
        assert_eq!(o.flags, vec![0, 0, 4, 0, 0]);
        assert_eq!(o.max[col("acc:tip", &layout)][3], 50.0);
    }
}
