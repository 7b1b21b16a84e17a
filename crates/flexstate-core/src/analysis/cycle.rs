//! Cycle-time analysis of a recorded run (thesis §6.6.1): moves segmented from the motion
//! signal, or from the cell's own move marks when it sent them, and per move its motion
//! time, settle time by the RMS tip-acceleration rule, the peak and RMS residual vibration
//! over the dwell, and the payload estimate at its end.
//!
//! The signals are what a robot cell measured, not a simulator's truth: the settle rule runs
//! on the measured tip acceleration, sensor noise included (at FLASHMan's 250 µg/√Hz and
//! 1 kHz the noise is ≈ 0.055 m/s² RMS, well under the 0.5 m/s² tolerance). This module
//! does not read the store; the service hands it the decoded samples.

use crate::control::settle_time;

use super::AnalysisError;

/// The recorded signals of a run, one entry per sample, all the same length.
#[derive(Debug, Clone, Copy)]
pub struct CycleSignals<'a> {
    /// Sample rate, Hz.
    pub sample_rate_hz: f64,
    /// Motion signal the moves are segmented from, m: the commanded setpoint when the cell
    /// sent one, otherwise the drive position.
    pub motion_m: &'a [f64],
    /// Measured tip acceleration, m/s².
    pub tip_acceleration_m_s2: &'a [f64],
    /// Payload estimate after each sample, kg.
    pub payload_kg: &'a [f64],
    /// Samples at which the cell marked the start of a move, ascending. Empty: moves are
    /// found from the motion signal alone. Otherwise each mark starts a move that lasts
    /// to the next mark (samples before the first belong to none), and its motion ends
    /// where the motion signal last stops moving before the next mark, so a move with
    /// pauses inside it (lift, traverse, lower) stays one move.
    pub move_starts: &'a [usize],
}

/// How moves are found and when a move counts as settled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleRule {
    /// The motion signal moves faster than this while a move is under way, m/s.
    pub moving_speed_m_s: f64,
    /// Pauses in the motion shorter than this belong to the move, s.
    pub min_dwell_s: f64,
    /// Settle window, s (thesis 0.1 s).
    pub settle_window_s: f64,
    /// RMS tip-acceleration tolerance, m/s² (thesis 0.5 m/s²).
    pub settle_tolerance_m_s2: f64,
}

/// The FLASHMan tip-acceleration RMS tolerance of §6.6.1, m/s²: a move has settled once
/// the windowed RMS of the tip acceleration stays below it (the simulator's default too).
pub const THESIS_SETTLE_TOLERANCE_M_S2: f64 = 0.5;

impl Default for CycleRule {
    fn default() -> Self {
        Self {
            moving_speed_m_s: 1e-3,
            min_dwell_s: 0.05,
            settle_window_s: 0.1,
            settle_tolerance_m_s2: THESIS_SETTLE_TOLERANCE_M_S2,
        }
    }
}

/// One move of a recorded run.
///
/// One of three shapes of a move, each on purpose: this one is in sample indices into the
/// analysed signals (the core knows no seqs, no store and no wire); the service stores it
/// as `store::MoveRow` (seqs) and answers it as `rest::views::MoveJson`.
#[derive(Debug, Clone, PartialEq)]
pub struct MoveAnalysis {
    /// First sample of the motion.
    pub start_index: usize,
    /// First sample after the motion (start of the dwell).
    pub end_index: usize,
    /// First sample of the next move, or the run's length.
    pub next_index: usize,
    /// Motion signal at the start and at the end of the motion, m.
    pub from_m: f64,
    /// See `from_m`.
    pub to_m: f64,
    /// Motion time, s.
    pub motion_time_s: f64,
    /// Settle time after the motion, s (`None`: not settled before the next move).
    pub settle_time_s: Option<f64>,
    /// Peak |tip acceleration| over the dwell, m/s².
    pub residual_peak_m_s2: f64,
    /// RMS tip acceleration over the dwell, m/s².
    pub residual_rms_m_s2: f64,
    /// Payload estimate at the end of the dwell, kg.
    pub payload_at_end_kg: f64,
}

impl MoveAnalysis {
    /// Motion plus settle time, s (`None` if the move did not settle).
    pub fn cycle_time_s(&self) -> Option<f64> {
        self.settle_time_s.map(|s| self.motion_time_s + s)
    }
}

/// Segments `signals` into moves and measures each.
pub fn analyse_cycle(
    signals: &CycleSignals<'_>,
    rule: &CycleRule,
) -> Result<Vec<MoveAnalysis>, AnalysisError> {
    let fs = signals.sample_rate_hz;
    let n = signals.motion_m.len();
    if !(fs.is_finite() && fs > 0.0) {
        return Err(AnalysisError::invalid(
            "sample_rate_hz",
            "must be positive and finite",
        ));
    }
    if signals.tip_acceleration_m_s2.len() != n || signals.payload_kg.len() != n {
        return Err(AnalysisError::invalid(
            "signals",
            "motion, tip acceleration and payload must have one entry per sample",
        ));
    }
    if signals.move_starts.windows(2).any(|w| w[1] <= w[0])
        || signals.move_starts.last().is_some_and(|&k| k >= n)
    {
        return Err(AnalysisError::invalid(
            "move_starts",
            "must be strictly ascending sample indices within the run",
        ));
    }
    for (name, v) in [
        ("moving_speed_m_s", rule.moving_speed_m_s),
        ("min_dwell_s", rule.min_dwell_s),
        ("settle_window_s", rule.settle_window_s),
        ("settle_tolerance_m_s2", rule.settle_tolerance_m_s2),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(AnalysisError::invalid(name, "must be positive and finite"));
        }
    }
    // Runs of samples where the motion signal changes faster than the threshold.
    let step = rule.moving_speed_m_s / fs;
    let mut runs: Vec<(usize, usize)> = Vec::new();
    let mut k = 1;
    while k < n {
        if (signals.motion_m[k] - signals.motion_m[k - 1]).abs() > step {
            let start = k - 1;
            while k < n && (signals.motion_m[k] - signals.motion_m[k - 1]).abs() > step {
                k += 1;
            }
            runs.push((start, k));
        }
        k += 1;
    }
    // (start, end of motion, next move's start) per move.
    let mut segments: Vec<(usize, usize, usize)> = Vec::new();
    if signals.move_starts.is_empty() {
        // Merge pauses shorter than the minimum dwell into the move.
        let min_gap = (rule.min_dwell_s * fs).ceil() as usize;
        let mut merged: Vec<(usize, usize)> = Vec::with_capacity(runs.len());
        for r in runs {
            match merged.last_mut() {
                Some(last) if r.0 < last.1 + min_gap => last.1 = r.1,
                _ => merged.push(r),
            }
        }
        for (i, &(start, end)) in merged.iter().enumerate() {
            segments.push((start, end, merged.get(i + 1).map_or(n, |m| m.0)));
        }
    } else {
        for (i, &start) in signals.move_starts.iter().enumerate() {
            let next = signals.move_starts.get(i + 1).copied().unwrap_or(n);
            // The last motion that begins inside this move (runs are in order), cut at
            // the next mark.
            let last = runs.partition_point(|r| r.0 < next).checked_sub(1);
            let end = match last.map(|k| runs[k]) {
                Some((from, to)) if from >= start => to.min(next),
                _ => start,
            };
            segments.push((start, end, next));
        }
    }
    let moves = segments
        .iter()
        .map(|&(start, end, next)| {
            let dwell = &signals.tip_acceleration_m_s2[end.min(next)..next];
            let (peak, rms) = if dwell.is_empty() {
                (0.0, 0.0)
            } else {
                let peak = dwell.iter().fold(0.0f64, |m, a| m.max(a.abs()));
                let rms = (dwell.iter().map(|a| a * a).sum::<f64>() / dwell.len() as f64).sqrt();
                (peak, rms)
            };
            MoveAnalysis {
                start_index: start,
                end_index: end,
                next_index: next,
                from_m: signals.motion_m[start],
                to_m: signals.motion_m[end.min(n - 1)],
                motion_time_s: (end - start) as f64 / fs,
                settle_time_s: settle_time(
                    dwell,
                    fs,
                    0.0,
                    rule.settle_window_s,
                    rule.settle_tolerance_m_s2,
                ),
                residual_peak_m_s2: peak,
                residual_rms_m_s2: rms,
                payload_at_end_kg: signals.payload_kg[next - 1],
            }
        })
        .collect();
    Ok(moves)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two trapezoid moves with a decaying 10 Hz ring after each.
    fn signals(fs: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let n = (6.0 * fs) as usize;
        let mut x = vec![0.0; n];
        let mut a = vec![0.0; n];
        let mut m = vec![0.3; n];
        for k in 0..n {
            let t = k as f64 / fs;
            x[k] = if t < 0.5 {
                0.0
            } else if t < 1.0 {
                0.2 * (t - 0.5) / 0.5
            } else if t < 3.0 {
                0.2
            } else if t < 3.4 {
                0.2 - 0.1 * (t - 3.0) / 0.4
            } else {
                0.1
            };
            let ring = |t0: f64| {
                if t >= t0 {
                    5.0 * (-(t - t0) * 4.0).exp() * (std::f64::consts::TAU * 10.0 * (t - t0)).sin()
                } else {
                    0.0
                }
            };
            a[k] = if t < 3.0 { ring(1.0) } else { ring(3.4) };
            if t >= 3.0 {
                m[k] = 0.45;
            }
        }
        (x, a, m)
    }

    #[test]
    fn finds_both_moves_and_their_settle_times() {
        let fs = 1000.0;
        let (x, a, m) = signals(fs);
        let s = CycleSignals {
            sample_rate_hz: fs,
            motion_m: &x,
            tip_acceleration_m_s2: &a,
            payload_kg: &m,
            move_starts: &[],
        };
        let moves = analyse_cycle(&s, &CycleRule::default()).unwrap();
        assert_eq!(moves.len(), 2);
        // Motion times to one sample.
        assert!((moves[0].motion_time_s - 0.5).abs() <= 1.5e-3, "{moves:?}");
        assert!((moves[1].motion_time_s - 0.4).abs() <= 1.5e-3, "{moves:?}");
        assert!((moves[0].to_m - 0.2).abs() < 1e-9 && (moves[1].to_m - 0.1).abs() < 1e-9);
        // Envelope 5·e^(−4t); a sine's RMS over whole periods is amplitude/√2, so the
        // 0.1 s window's RMS reaches 0.5 m/s² near 5/√2·e^(−4t) = 0.5 → t ≈ 0.49 s (the
        // window trails it by up to 0.1 s). State it to 0.1 s.
        for mv in &moves {
            let ts = mv.settle_time_s.unwrap();
            assert!((0.3..0.6).contains(&ts), "settle {ts}");
            assert!(mv.residual_peak_m_s2 > 4.0 && mv.residual_peak_m_s2 <= 5.0);
        }
        assert_eq!(moves[0].payload_at_end_kg, 0.3);
        assert_eq!(moves[1].payload_at_end_kg, 0.45);
    }

    #[test]
    fn refuses_mismatched_lengths() {
        let s = CycleSignals {
            sample_rate_hz: 1000.0,
            motion_m: &[0.0; 10],
            tip_acceleration_m_s2: &[0.0; 9],
            payload_kg: &[0.0; 10],
            move_starts: &[],
        };
        assert!(analyse_cycle(&s, &CycleRule::default()).is_err());
    }

    #[test]
    fn a_still_run_has_no_moves() {
        let z = vec![0.0; 100];
        let s = CycleSignals {
            sample_rate_hz: 1000.0,
            motion_m: &z,
            tip_acceleration_m_s2: &z,
            payload_kg: &z,
            move_starts: &[],
        };
        assert!(analyse_cycle(&s, &CycleRule::default()).unwrap().is_empty());
    }

    /// Marked moves: the two trapezoids marked as one move (its pause of 2 s would split
    /// it on the motion signal alone), then marks that are out of order are refused.
    #[test]
    fn marked_moves_follow_the_marks() {
        let fs = 1000.0;
        let (x, a, m) = signals(fs);
        let marks = [400, 5000];
        let s = CycleSignals {
            sample_rate_hz: fs,
            motion_m: &x,
            tip_acceleration_m_s2: &a,
            payload_kg: &m,
            move_starts: &marks,
        };
        let moves = analyse_cycle(&s, &CycleRule::default()).unwrap();
        assert_eq!(moves.len(), 2);
        // Mark at 0.4 s to the end of the second motion at 3.4 s (to one sample).
        assert!((moves[0].motion_time_s - 3.0).abs() <= 1.5e-3, "{moves:?}");
        assert_eq!((moves[0].from_m, moves[0].next_index), (0.0, 5000));
        assert!((moves[0].to_m - 0.1).abs() < 1e-9);
        let settle = moves[0].settle_time_s.unwrap();
        assert!((0.3..0.6).contains(&settle), "settle {settle}");
        // The second mark has no motion after it: no motion time, settled at once.
        assert_eq!(moves[1].motion_time_s, 0.0);
        assert_eq!(moves[1].settle_time_s, Some(0.0));
        for bad in [&[5000, 400][..], &[400, 400], &[6000]] {
            let s = CycleSignals {
                move_starts: bad,
                ..s
            };
            assert!(analyse_cycle(&s, &CycleRule::default()).is_err(), "{bad:?}");
        }
    }
}
