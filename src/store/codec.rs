//! The chunk layouts of `sample_chunks.data` and `estimate_chunks.data`: fixed-stride
//! little-endian records, so a chunk of 50 samples of a 3-accelerometer robot is 2.8 kB.
//!
//! - sample: seq u64, t_ns i64, drive_position_m f64, setpoint_m f64 (NaN: none), then one
//!   f64 per sensor, then one f64 per joint angle of a chain robot's run (`runs.joint_count`;
//!   none for other robots): 32 + 8(p + j) bytes ([`SampleShape`]); which readings were unusable is a separate list per
//!   chunk (`put_unusable`), empty for almost every chunk;
//! - estimate: seq u64, tip_position_m, tip_velocity_m_s, payload_kg, payload_spread_kg,
//!   command_m (f64 each), selected u32, flags u32 (`FLAG_*`, excluded sensor index + 1 in
//!   bits 16–31), then the n state entries (56 + 8n bytes).
//! - overview (`chunk_overviews.overview`): the union of the chunk's flags (u32), then the
//!   minimum and maximum of each plotted signal over the chunk (`signal_values`' order).

/// One stored sample (its JSON is `rest::views::SampleJson`).
#[derive(Debug, Clone, PartialEq)]
pub struct SampleRecord {
    /// Sequence number.
    pub seq: u64,
    /// Client timestamp, ns.
    pub t_ns: i64,
    /// Drive displacement, m.
    pub drive_position_m: f64,
    /// Commanded drive position, m, if sent.
    pub setpoint_m: Option<f64>,
    /// Sensor readings in the run's layout order, as they came (a glitch stays NaN).
    pub accelerations_m_s2: Vec<f64>,
    /// Joint angles, rad, from the base outward (a chain robot's run; empty otherwise).
    pub joint_angles_rad: Vec<f64>,
    /// The readings the bank could not use (bit k: sensor k; non-finite or saturated).
    pub unusable: u64,
}

/// One stored estimate: the fixed part and the modal state.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimateRecord {
    /// seq, tip, payload, command, selected candidate, flags.
    pub head: EstimateHead,
    /// Modal state.
    pub state: Vec<f64>,
}

/// The bank was still warming up.
pub const FLAG_WARMING_UP: u32 = 1;
/// Residuals at the noise floor.
pub const FLAG_LOW_EXCITATION: u32 = 2;
/// Best candidate on the grid edge.
pub const FLAG_AT_GRID_EDGE: u32 = 4;
/// Degraded estimate.
pub const FLAG_DEGRADED: u32 = 8;
/// A time gap or clock jump before the sample.
pub const FLAG_TIME_GAP: u32 = 16;
/// A reading of the sample was unusable (non-finite or saturated); which ones is in the
/// sample chunk's `unusable` list.
pub const FLAG_SENSOR_INVALID: u32 = 32;

/// Bytes per entry of a sample chunk's `unusable` list: the sample's index in the chunk
/// (u32) and its unusable sensors (u64, bit k: sensor k), little-endian.
const UNUSABLE_ENTRY: usize = 12;

/// Appends an entry to a chunk's `unusable` list.
pub fn put_unusable(buf: &mut Vec<u8>, index: u32, sensors: u64) {
    buf.extend_from_slice(&index.to_le_bytes());
    buf.extend_from_slice(&sensors.to_le_bytes());
}

/// Samples in a chunk's `unusable` list (one entry each).
pub fn unusable_entries(list: &[u8]) -> usize {
    list.len() / UNUSABLE_ENTRY
}

/// The sensors (layout indices below `p`) whose bits `mask` sets.
pub fn sensors_of(mask: u64, p: usize) -> impl Iterator<Item = usize> {
    (0..p.min(64)).filter(move |k| mask & (1 << k) != 0)
}

/// Marks `records` (one chunk's, in order) with the chunk's `unusable` list; `None` if the
/// list is corrupt (not whole entries, or an index past the chunk).
pub fn apply_unusable(records: &mut [SampleRecord], list: &[u8]) -> Option<()> {
    if !list.len().is_multiple_of(UNUSABLE_ENTRY) {
        return None;
    }
    for e in list.chunks_exact(UNUSABLE_ENTRY) {
        let index = u32::from_le_bytes(e[..4].try_into().ok()?) as usize;
        records.get_mut(index)?.unusable = u64_at(e, 4);
    }
    Some(())
}

/// The flag bits that name sensor `k` (index in the run's layout, far below 2¹⁶) as
/// excluded.
pub fn excluded_sensor_flag(k: usize) -> u32 {
    ((k as u32) + 1) << 16
}

/// The excluded sensor's index that `flags` names, if any.
pub fn excluded_sensor(flags: u32) -> Option<usize> {
    ((flags >> 16) as usize).checked_sub(1)
}

/// What a run's sample records hold past their fixed part: its sensors' readings and its
/// joints' angles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleShape {
    /// Sensors in the run's layout.
    pub sensors: usize,
    /// Joint angles per sample (a chain robot's joints; 0 otherwise).
    pub joints: usize,
}

impl SampleShape {
    /// Bytes per sample record.
    pub fn stride(self) -> usize {
        32 + 8 * (self.sensors + self.joints)
    }
}

/// Bytes per estimate record for `n` states.
pub fn estimate_stride(n: usize) -> usize {
    56 + 8 * n
}

/// Appends one sample record.
pub fn put_sample(
    buf: &mut Vec<u8>,
    seq: u64,
    t_ns: i64,
    drive_m: f64,
    setpoint_m: Option<f64>,
    acc: &[f64],
    joints_rad: &[f64],
) {
    buf.extend_from_slice(&seq.to_le_bytes());
    buf.extend_from_slice(&t_ns.to_le_bytes());
    buf.extend_from_slice(&drive_m.to_le_bytes());
    buf.extend_from_slice(&setpoint_m.unwrap_or(f64::NAN).to_le_bytes());
    for a in acc.iter().chain(joints_rad) {
        buf.extend_from_slice(&a.to_le_bytes());
    }
}

/// Earliest and latest `t_ns` of a chunk of samples; `None` if empty or corrupt.
pub fn t_range_ns(data: &[u8], shape: SampleShape) -> Option<(i64, i64)> {
    let stride = shape.stride();
    if data.is_empty() || !data.len().is_multiple_of(stride) {
        return None;
    }
    let times = data.chunks_exact(stride).map(|r| u64_at(r, 8) as i64);
    Some(times.fold((i64::MAX, i64::MIN), |(lo, hi), t| (lo.min(t), hi.max(t))))
}

/// The fixed part of an estimate record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimateHead {
    /// Sequence number.
    pub seq: u64,
    /// Tip position, m.
    pub tip_position_m: f64,
    /// Tip velocity, m/s.
    pub tip_velocity_m_s: f64,
    /// Payload, kg.
    pub payload_kg: f64,
    /// Spread, kg.
    pub payload_spread_kg: f64,
    /// Command, m.
    pub command_m: f64,
    /// Selected candidate.
    pub selected: u32,
    /// Flags.
    pub flags: u32,
}

/// Appends one estimate record.
pub fn put_estimate(buf: &mut Vec<u8>, h: &EstimateHead, state: &[f64]) {
    buf.extend_from_slice(&h.seq.to_le_bytes());
    for v in [
        h.tip_position_m,
        h.tip_velocity_m_s,
        h.payload_kg,
        h.payload_spread_kg,
        h.command_m,
    ] {
        buf.extend_from_slice(&v.to_le_bytes());
    }
    buf.extend_from_slice(&h.selected.to_le_bytes());
    buf.extend_from_slice(&h.flags.to_le_bytes());
    for v in state {
        buf.extend_from_slice(&v.to_le_bytes());
    }
}

fn f64_at(b: &[u8], at: usize) -> f64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    f64::from_le_bytes(a)
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(a)
}

/// Decodes a sample chunk; `None` if its length is not a whole number of records (a
/// corrupt row).
pub fn decode_samples(data: &[u8], shape: SampleShape) -> Option<Vec<SampleRecord>> {
    let SampleShape { sensors: p, joints } = shape;
    let stride = shape.stride();
    if !data.len().is_multiple_of(stride) {
        return None;
    }
    Some(
        data.chunks_exact(stride)
            .map(|r| {
                let sp = f64_at(r, 24);
                SampleRecord {
                    seq: u64_at(r, 0),
                    t_ns: u64_at(r, 8) as i64,
                    drive_position_m: f64_at(r, 16),
                    setpoint_m: (!sp.is_nan()).then_some(sp),
                    accelerations_m_s2: (0..p).map(|i| f64_at(r, 32 + 8 * i)).collect(),
                    joint_angles_rad: (p..p + joints).map(|i| f64_at(r, 32 + 8 * i)).collect(),
                    unusable: 0,
                }
            })
            .collect(),
    )
}

/// The fixed part of the estimate record `r`.
fn head_at(r: &[u8]) -> EstimateHead {
    EstimateHead {
        seq: u64_at(r, 0),
        tip_position_m: f64_at(r, 8),
        tip_velocity_m_s: f64_at(r, 16),
        payload_kg: f64_at(r, 24),
        payload_spread_kg: f64_at(r, 32),
        command_m: f64_at(r, 40),
        selected: u32_at(r, 48),
        flags: u32_at(r, 52),
    }
}

/// Decodes an estimate chunk of `n` states; `None` if corrupt.
pub fn decode_estimates(data: &[u8], n: usize) -> Option<Vec<EstimateRecord>> {
    let stride = estimate_stride(n);
    if !data.len().is_multiple_of(stride) {
        return None;
    }
    Some(
        data.chunks_exact(stride)
            .map(|r| EstimateRecord {
                head: head_at(r),
                state: (0..n).map(|i| f64_at(r, 56 + 8 * i)).collect(),
            })
            .collect(),
    )
}

/// The signals a run's plots draw, per sample, before the per-sensor readings: drive
/// position, setpoint (NaN: none), command, tip position, tip velocity, payload, payload −
/// spread, payload + spread, selected candidate. `signal_values` fills them in this order,
/// then the readings; an overview holds their minima and maxima in the same order.
pub const FIXED_SIGNALS: usize = 9;

/// One sample's plotted values into `out` (`FIXED_SIGNALS` + p entries).
pub fn signal_values(
    drive_m: f64,
    setpoint_m: f64,
    head: &EstimateHead,
    acc: &[f64],
    out: &mut [f64],
) {
    let spread = head.payload_spread_kg;
    let fixed = [
        drive_m,
        setpoint_m,
        head.command_m,
        head.tip_position_m,
        head.tip_velocity_m_s,
        head.payload_kg,
        head.payload_kg - spread,
        head.payload_kg + spread,
        f64::from(head.selected),
    ];
    out[..FIXED_SIGNALS].copy_from_slice(&fixed);
    out[FIXED_SIGNALS..FIXED_SIGNALS + acc.len()].copy_from_slice(acc);
}

/// A chunk's overview (`chunk_overviews.overview`): the union of its estimates' flags (u32),
/// then for each signal of [`signal_values`] its minimum and maximum over the chunk (f64
/// each; NaN where no sample had a finite value), little-endian. Built from the chunk's
/// encoded samples (of `shape`; the joint angles are not plotted signals) and estimates;
/// `None` if they do not decode as `count` records each.
pub fn overview(
    samples: &[u8],
    estimates: &[u8],
    count: u32,
    shape: SampleShape,
) -> Option<Vec<u8>> {
    let count = count as usize;
    if count == 0 || !estimates.len().is_multiple_of(count) {
        return None;
    }
    let p = shape.sensors;
    let n = (estimates.len() / count).checked_sub(56)? / 8;
    if shape.stride() * count != samples.len() || estimate_stride(n) * count != estimates.len() {
        return None;
    }
    let k = FIXED_SIGNALS + p;
    let (mut lo, mut hi) = (vec![f64::INFINITY; k], vec![f64::NEG_INFINITY; k]);
    let mut values = vec![0.0; k];
    let mut acc = vec![0.0; p];
    let mut flags = 0u32;
    for (s, e) in samples
        .chunks_exact(shape.stride())
        .zip(estimates.chunks_exact(estimate_stride(n)))
    {
        let head = head_at(e);
        flags |= head.flags & 0xffff;
        for (i, a) in acc.iter_mut().enumerate() {
            *a = f64_at(s, 32 + 8 * i);
        }
        signal_values(f64_at(s, 16), f64_at(s, 24), &head, &acc, &mut values);
        // f64::min and max ignore a NaN operand.
        for ((l, h), v) in lo.iter_mut().zip(&mut hi).zip(&values) {
            *l = l.min(*v);
            *h = h.max(*v);
        }
    }
    let mut out = Vec::with_capacity(4 + 16 * k);
    out.extend_from_slice(&flags.to_le_bytes());
    for (l, h) in lo.iter().zip(&hi) {
        let finite = l.is_finite();
        out.extend_from_slice(&(if finite { *l } else { f64::NAN }).to_le_bytes());
        out.extend_from_slice(&(if finite { *h } else { f64::NAN }).to_le_bytes());
    }
    Some(out)
}

/// A chunk overview decoded: the flags, and each signal's (min, max).
pub fn decode_overview(data: &[u8]) -> Option<(u32, Vec<(f64, f64)>)> {
    if data.len() < 4 || !(data.len() - 4).is_multiple_of(16) {
        return None;
    }
    let pairs = data[4..]
        .chunks_exact(16)
        .map(|r| (f64_at(r, 0), f64_at(r, 8)))
        .collect();
    Some((u32_at(data, 0), pairs))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// The estimate head of a bank at rest on 0.5 kg, for the store's tests.
    pub(crate) fn head_at_rest(seq: u64) -> EstimateHead {
        EstimateHead {
            seq,
            tip_position_m: 0.0,
            tip_velocity_m_s: 0.0,
            payload_kg: 0.5,
            payload_spread_kg: 0.0,
            command_m: 0.0,
            selected: 0,
            flags: 0,
        }
    }

    const ONE_SENSOR: SampleShape = SampleShape {
        sensors: 1,
        joints: 0,
    };

    #[test]
    fn a_chunks_time_range_is_its_min_and_max() {
        let mut b = Vec::new();
        for t in [5, -2, 9, 7] {
            put_sample(&mut b, 0, t, 0.0, None, &[0.0], &[]);
        }
        assert_eq!(t_range_ns(&b, ONE_SENSOR), Some((-2, 9)));
        assert_eq!(t_range_ns(&b[..10], ONE_SENSOR), None);
        assert_eq!(t_range_ns(&[], ONE_SENSOR), None);
    }

    #[test]
    fn records_round_trip() {
        let mut b = Vec::new();
        let shape = SampleShape {
            sensors: 3,
            joints: 1,
        };
        put_sample(&mut b, 7, -3, 0.25, None, &[1.0, -2.0, 3.5], &[0.5]);
        put_sample(
            &mut b,
            8,
            1_000_000,
            0.26,
            Some(0.3),
            &[0.0, 0.0, f64::MIN_POSITIVE],
            &[-1.25],
        );
        assert_eq!(b.len(), 2 * (32 + 8 * 4));
        let s = decode_samples(&b, shape).unwrap();
        assert_eq!(s[0].seq, 7);
        assert_eq!(s[0].t_ns, -3);
        assert_eq!(s[0].setpoint_m, None);
        assert_eq!(s[1].setpoint_m, Some(0.3));
        assert_eq!(s[1].accelerations_m_s2, [0.0, 0.0, f64::MIN_POSITIVE]);
        assert_eq!(s[0].joint_angles_rad, [0.5]);
        assert_eq!(s[1].joint_angles_rad, [-1.25]);
        assert!(decode_samples(&b[1..], shape).is_none());
        // Read without its joint the chunk is not whole records.
        assert!(decode_samples(&b, SampleShape { joints: 0, ..shape }).is_none());
        let mut e = Vec::new();
        let h = EstimateHead {
            seq: 9,
            tip_position_m: 0.1,
            tip_velocity_m_s: -0.2,
            payload_kg: 0.36,
            payload_spread_kg: 0.01,
            command_m: 0.11,
            selected: 3,
            flags: FLAG_TIME_GAP | excluded_sensor_flag(1),
        };
        put_estimate(&mut e, &h, &[1.0, 2.0]);
        let d = decode_estimates(&e, 2).unwrap();
        assert_eq!(d[0].head, h);
        assert_eq!(excluded_sensor(d[0].head.flags), Some(1));
        assert_eq!(excluded_sensor(FLAG_DEGRADED), None);
        assert_eq!(d[0].state, vec![1.0, 2.0]);
    }

    #[test]
    fn an_overview_holds_each_signals_extremes_and_the_flags() {
        let (mut samples, mut estimates) = (Vec::new(), Vec::new());
        for seq in 0..50u64 {
            let acc = [seq as f64, if seq == 17 { f64::NAN } else { -(seq as f64) }];
            let setpoint = (seq > 10).then_some(0.25);
            put_sample(
                &mut samples,
                seq,
                0,
                seq as f64 * 0.01,
                setpoint,
                &acc,
                &[0.3],
            );
            let mut h = head_at_rest(seq);
            h.flags = if seq == 30 { FLAG_LOW_EXCITATION } else { 0 };
            h.selected = (seq % 4) as u32;
            put_estimate(&mut estimates, &h, &[0.0, 0.0]);
        }
        let shape = SampleShape {
            sensors: 2,
            joints: 1,
        };
        let ov = overview(&samples, &estimates, 50, shape).unwrap();
        let (flags, pairs) = decode_overview(&ov).unwrap();
        assert_eq!(flags, FLAG_LOW_EXCITATION);
        assert_eq!(pairs.len(), FIXED_SIGNALS + 2);
        assert_eq!(pairs[0], (0.0, 49.0 * 0.01));
        assert_eq!(
            pairs[1],
            (0.25, 0.25),
            "samples without a setpoint are left out"
        );
        assert_eq!(pairs[8], (0.0, 3.0));
        assert_eq!(pairs[FIXED_SIGNALS], (0.0, 49.0));
        assert_eq!(
            pairs[FIXED_SIGNALS + 1],
            (-49.0, 0.0),
            "a NaN reading is left out"
        );
        assert!(overview(&samples, &estimates, 49, shape).is_none());
        assert!(overview(&samples[..10], &estimates, 50, shape).is_none());
        assert!(decode_overview(&ov[..ov.len() - 1]).is_none());
    }
}

/// The columns the cycle analysis reads, decoded without a record per sample (32 bytes per
/// sample, so a 4-hour run at 1 kHz needs about 460 MB at most).
#[derive(Debug, Clone, Default)]
pub struct CycleColumns {
    /// seq per sample.
    pub seq: Vec<u64>,
    /// Setpoint (NaN where the cell sent none).
    pub setpoint_m: Vec<f64>,
    /// Drive position.
    pub drive_position_m: Vec<f64>,
    /// The tip accelerometer's reading (0 without one).
    pub tip_acceleration_m_s2: Vec<f64>,
    /// Payload estimate (from the estimate chunks).
    pub payload_kg: Vec<f64>,
}

impl CycleColumns {
    /// Appends the samples of a chunk, taking sensor `tip`; `None` if corrupt.
    pub fn push_samples(
        &mut self,
        data: &[u8],
        shape: SampleShape,
        tip: Option<usize>,
    ) -> Option<()> {
        let stride = shape.stride();
        if !data.len().is_multiple_of(stride) {
            return None;
        }
        for r in data.chunks_exact(stride) {
            self.seq.push(u64_at(r, 0));
            self.drive_position_m.push(f64_at(r, 16));
            self.setpoint_m.push(f64_at(r, 24));
            // A glitch (a non-finite reading) holds the previous one: the analysis's RMS
            // windows stay finite.
            let a = tip.map_or(0.0, |k| f64_at(r, 32 + 8 * k));
            let held = self.tip_acceleration_m_s2.last().copied().unwrap_or(0.0);
            self.tip_acceleration_m_s2
                .push(if a.is_finite() { a } else { held });
        }
        Some(())
    }

    /// Appends the payloads of an estimate chunk of `n` states; `None` if corrupt.
    pub fn push_estimates(&mut self, data: &[u8], n: usize) -> Option<()> {
        let stride = estimate_stride(n);
        if !data.len().is_multiple_of(stride) {
            return None;
        }
        self.payload_kg
            .extend(data.chunks_exact(stride).map(|r| f64_at(r, 24)));
        Some(())
    }
}
