//! The machine's contract, driven directly (no runtime, no store): a property test that
//! streams arbitrary frames and checks the chunks hold exactly what the contract accepts,
//! with its oracle `expected`.

use super::*;
use crate::config::bank::BankConfig;
use crate::config::{Format, parse_robot};
use proptest::prelude::*;

/// A resend covers this many seqs in these tests, so that far-backwards frames occur.
const WINDOW: u64 = 6;

/// A sample as a client sends it.
#[derive(Debug, Clone)]
struct Sent {
    seq: u64,
    t_ns: i64,
    drive_position_m: f64,
    accelerations_m_s2: Vec<f64>,
    setpoint_m: Option<f64>,
    joint_angles_rad: Vec<f64>,
}

/// The same sample, bit for bit (a resent NaN reading is the same NaN), as the machine's
/// resend check compares.
impl PartialEq for Sent {
    fn eq(&self, o: &Self) -> bool {
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        (self.seq, self.t_ns, self.drive_position_m.to_bits())
            == (o.seq, o.t_ns, o.drive_position_m.to_bits())
            && self.setpoint_m.map(f64::to_bits) == o.setpoint_m.map(f64::to_bits)
            && bits(&self.accelerations_m_s2) == bits(&o.accelerations_m_s2)
            && bits(&self.joint_angles_rad) == bits(&o.joint_angles_rad)
    }
}

crate::wire_sample_by_fields!(Sent);

/// One frame: its first seq and samples.
type SentFrame = (u64, Vec<Sent>);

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
fn build(frames: &[Frame], sensors: usize) -> Vec<SentFrame> {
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
            let mut samples: Vec<Sent> = (first..first + f.len as u64)
                .map(|seq| Sent {
                    seq,
                    t_ns: clock_ns + seq as i64 * 1_000_000,
                    drive_position_m: seq as f64 * 1e-4,
                    accelerations_m_s2: (0..sensors).map(|k| acceleration(seq, k)).collect(),
                    setpoint_m: seq.is_multiple_of(2).then_some(seq as f64 * 1e-4),
                    joint_angles_rad: Vec::new(),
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
            (first, samples)
        })
        .collect()
}

/// The contract: a frame is refused whole when its drive position is not finite, the
/// sensor count or the seq run is wrong, it starts `WINDOW` or more behind the last accepted seq, or
/// it resends a seq that was never accepted (skipped) or with other values; the refusal
/// ends the run. Otherwise its new seqs are accepted and its resent ones ignored.
/// A reading that is not finite or saturated is no refusal: it is stored as it came
/// and stepped without. Returns the accepted samples and whether a frame was refused.
fn expected(frames: &[SentFrame], sensors: usize) -> (Vec<Sent>, bool) {
    let mut accepted: Vec<Sent> = Vec::new();
    for (first_seq, samples) in frames {
        let last = accepted.last().map(|a| a.seq);
        let far_back = last.is_some_and(|l| *first_seq <= l && l - first_seq >= WINDOW);
        let bad = samples.iter().enumerate().any(|(i, s)| {
            s.seq != first_seq + i as u64
                || s.accelerations_m_s2.len() != sensors
                || !s.drive_position_m.is_finite()
                || last.is_some_and(|l| s.seq <= l && !accepted.iter().any(|a| a == s))
        });
        if far_back || bad {
            return (accepted, true);
        }
        for s in samples {
            if accepted.last().is_none_or(|a| s.seq > a.seq) {
                accepted.push(s.clone());
            }
        }
    }
    (accepted, false)
}

/// The sensors' ranges: the middle one's is inside the readings' ±0.1 (`acceleration`),
/// so about a quarter of its readings are saturated.
const RANGES: [f64; 3] = [f64::INFINITY, 0.09, f64::INFINITY];

/// The readings of `s` the bank cannot use: bit k when sensor k's is not finite or at or
/// past its range.
fn unusable_of(s: &Sent) -> u64 {
    s.accelerations_m_s2
        .iter()
        .zip(RANGES)
        .enumerate()
        .filter(|(_, (a, r))| !a.is_finite() || a.abs() >= *r)
        .fold(0, |m, (k, _)| m | 1 << k)
}

fn machine(chunk_samples: usize) -> RunMachine {
    let robot = parse_robot(crate::demo::DEMO_ROBOT_TOML, Format::Toml).unwrap();
    let sensor_ids: Vec<String> = robot.sensors().iter().map(|s| s.id.clone()).collect();
    let spec = BankConfig {
        candidates: "0.1,0.3".into(),
        ..Default::default()
    }
    .to_spec(sensor_ids.len(), 100, &|f| f.to_owned())
    .unwrap();
    let bank = Bank::new(&robot, spec, 1000.0, 0.0).unwrap();
    let settings = MachineSettings {
        sample_rate_hz: 1000.0,
        sensor_ids,
        joint_count: 0,
        reply_every: 1,
        report_weights: true,
        chunk_samples,
        warmup_samples: 3,
        resend_window: WINDOW,
        ranges: RANGES.to_vec(),
    };
    RunMachine::new(
        settings,
        bank,
        Box::new(flexstate_core::estimate::bank::BuildWhenDue),
        Arc::new(Metrics::new()),
    )
}

/// Feeds `frames` until one is refused, then flushes: what the driver does.
fn drive(m: &mut RunMachine, frames: &[SentFrame]) -> (Output, Option<ServiceError>) {
    let mut out = m.new_output();
    let mut error = None;
    for (first_seq, samples) in frames {
        if let Err(e) = m.samples(*first_seq, samples, &mut out) {
            error = Some(e);
            break;
        }
    }
    m.flush(&mut out);
    (out, error)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    /// Any stream of frames (faithful and altered resends, gaps and late samples,
    /// far-backwards starts, clock jumps, NaN and infinite values, wrong sensor counts,
    /// broken seq runs): the machine never panics, its chunks hold exactly the samples the
    /// contract accepts (in order, each with its estimate, every chunk consecutive seqs),
    /// it answers each accepted seq once, and a refused stream ends with INVALID_ARGUMENT
    /// naming a sample field, keeping everything before it.
    #[test]
    fn the_machine_stores_exactly_what_it_accepts(frames in proptest::collection::vec(frame(), 1..24)) {
        let mut m = machine(5);
        let p = m.settings().sensor_ids.len();
        let n = m.state_len();
        let sent = build(&frames, p);
        let (accepted, refused) = expected(&sent, p);
        let (out, error) = drive(&mut m, &sent);

        prop_assert_eq!(m.last_seq(), accepted.last().map(|a| a.seq));
        match (&error, refused) {
            (None, false) => {}
            (Some(ServiceError::InvalidArgument { field, .. }), true) => {
                prop_assert!(field.starts_with("samples."), "{}", field);
            }
            (e, r) => prop_assert!(false, "error {:?}, refusal expected: {}", e, r),
        }
        let mut samples = Vec::new();
        let mut estimates = Vec::new();
        for c in &out.chunks {
            let mut s = codec::decode_samples(&c.samples, m.settings().sample_shape()).unwrap();
            codec::apply_unusable(&mut s, &c.unusable).unwrap();
            prop_assert_eq!(codec::unusable_entries(&c.unusable), s.iter().filter(|r| r.unusable != 0).count());
            let e = codec::decode_estimates(&c.estimates, n).unwrap();
            prop_assert_eq!(s.len(), c.count as usize);
            prop_assert_eq!(e.len(), c.count as usize);
            let consecutive: Vec<u64> = (c.first_seq..c.first_seq + u64::from(c.count)).collect();
            prop_assert_eq!(s.iter().map(|r| r.seq).collect::<Vec<_>>(), consecutive);
            prop_assert!(c.count as usize <= 5);
            samples.extend(s);
            estimates.extend(e);
        }
        let want: Vec<u64> = accepted.iter().map(|a| a.seq).collect();
        prop_assert_eq!(samples.iter().map(|s| s.seq).collect::<Vec<_>>(), want.clone());
        // Stored as it came (bit for bit: a NaN stays that NaN), with its unusable readings.
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for (s, a) in samples.iter().zip(&accepted) {
            prop_assert_eq!(
                (s.t_ns, s.drive_position_m, s.setpoint_m, bits(&s.accelerations_m_s2), s.unusable),
                (a.t_ns, a.drive_position_m, a.setpoint_m, bits(&a.accelerations_m_s2), unusable_of(a)),
                "seq {}", a.seq
            );
        }
        for (e, a) in estimates.iter().zip(&accepted) {
            prop_assert_eq!(e.head.flags & codec::FLAG_SENSOR_INVALID != 0, unusable_of(a) != 0);
        }
        prop_assert_eq!(
            out.replies.unusable().to_vec(),
            accepted.iter().map(unusable_of).collect::<Vec<_>>()
        );
        prop_assert_eq!(estimates.iter().map(|e| e.head.seq).collect::<Vec<_>>(), want.clone());
        prop_assert!(estimates.iter().all(|e| e.state.iter().all(|x| x.is_finite())));
        // Every accepted seq answered once, with the stored estimate.
        let replies: Vec<(u64, Vec<f64>)> =
            out.replies.iter().map(|(h, s, _)| (h.seq, s.to_vec())).collect();
        let stored: Vec<(u64, Vec<f64>)> =
            estimates.iter().map(|e| (e.head.seq, e.state.clone())).collect();
        prop_assert_eq!(replies, stored);
        prop_assert!(out.replies.iter().all(|(_, _, w)| w.len() == 2));
        // The last chunk says how far the run got; duplicates are counted, not stored.
        prop_assert_eq!(out.chunks.last().and_then(|c| c.last_seq), m.last_seq());
    }
}

/// Replaying stored samples leaves the machine where streaming them left it: the next
/// sample gets the same estimate either way, and a resend of a replayed sample is a
/// duplicate.
#[test]
fn a_replayed_machine_continues_exactly() {
    let frames = build(
        &(0..6)
            .map(|_| Frame {
                start_step: 0,
                len: 4,
                fault: 9,
                clock_jump: false,
            })
            .collect::<Vec<_>>(),
        3,
    );
    let (head, tail) = frames.split_at(5);
    let mut live = machine(100);
    let (stored, _) = drive(&mut live, head);
    let records: Vec<SampleRecord> = stored
        .chunks
        .iter()
        .flat_map(|c| codec::decode_samples(&c.samples, live.settings().sample_shape()).unwrap())
        .collect();
    let mut resumed = machine(100);
    resumed.replay(&records).unwrap();
    assert_eq!(resumed.last_seq(), live.last_seq());
    let (a, _) = drive(&mut live, tail);
    // The resumed client resends the last two stored samples before the new ones.
    let mut resent = head[4].1[2..].to_vec();
    resent.extend(tail[0].1.iter().cloned());
    let (b, e) = drive(&mut resumed, &[(resent[0].seq, resent)]);
    assert!(e.is_none(), "{e:?}");
    let state = |o: &Output| -> Vec<(u64, Vec<f64>)> {
        o.replies
            .iter()
            .map(|(h, s, _)| (h.seq, s.to_vec()))
            .collect()
    };
    assert_eq!(state(&a), state(&b));
    assert_eq!(b.chunks[0].duplicates, 2);
}

/// Events are checked and go out with the next chunk; a bad one is refused naming its
/// field.
#[test]
fn events_are_checked_and_stored_with_the_next_chunk() {
    let mut m = machine(100);
    let mut out = m.new_output();
    m.event(Event {
        seq: 3,
        kind: EventKind::Pick { mass_kg: Some(0.2) },
    })
    .unwrap();
    for (kind, field) in [
        (
            EventKind::Pick {
                mass_kg: Some(-1.0),
            },
            "event.pick.mass_kg",
        ),
        (
            EventKind::Marker {
                text: "x".repeat(MAX_MARKER_BYTES + 1),
            },
            "event.marker.text",
        ),
    ] {
        match m.event(Event { seq: 4, kind }) {
            Err(ServiceError::InvalidArgument { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{other:?}"),
        }
    }
    assert!(matches!(
        m.event(Event {
            seq: MAX_SEQ + 1,
            kind: EventKind::Drop
        }),
        Err(ServiceError::InvalidArgument { .. })
    ));
    m.flush(&mut out);
    assert_eq!(out.chunks.len(), 1);
    assert_eq!(out.chunks[0].count, 0);
    assert_eq!(out.chunks[0].events.len(), 1);
    assert_eq!(out.chunks[0].events[0].mass_kg, Some(0.2));
}
