//! Per-move metrics of a simulated run (thesis §5.6, §6.6.1): motion and settle times,
//! residual vibration, the 5 % settle time and the log-decrement damping ratio.
//!
//! Not here: the run loop.

use super::{MoveMetrics, RunSpec, Trace};
use crate::control::settle_time;

pub(super) fn move_metrics(spec: &RunSpec, trace: &Trace, shaper_time: f64) -> Vec<MoveMetrics> {
    let fs = spec.sample_rate_hz;
    let windows = spec.motion.move_windows();
    let total = trace.t_s.len();
    windows
        .iter()
        .enumerate()
        .map(|(i, &(start_s, end_motion))| {
            let end_s = end_motion + shaper_time;
            let next = windows.get(i + 1).map_or(total as f64 / fs, |w| w.0);
            let target = spec.motion.at(end_motion).0;
            let from = spec.motion.at(start_s).0;
            let (a, b) = ((end_s * fs) as usize, ((next * fs) as usize).min(total));
            let acc = if a < b {
                &trace.tip_acceleration_m_s2[a..b]
            } else {
                &[][..]
            };
            // A dwell the run did not reach the end of (it stopped unstable) has no residual.
            let residual = if acc.is_empty() || ((next * fs) as usize) > total {
                f64::NAN
            } else {
                (acc.iter().map(|x| x * x).sum::<f64>() / acc.len() as f64).sqrt()
            };
            let settle = settle_time(
                acc,
                fs,
                0.0,
                spec.settle_window_s,
                spec.settle_tolerance_m_s2,
            );
            let tip = if a < b {
                &trace.tip_true_m[a..b]
            } else {
                &[][..]
            };
            let band = 0.05 * (target - from).abs();
            let settle_5pct =
                tip.iter()
                    .rposition(|x| (x - target).abs() > band)
                    .map_or(Some(0.0), |last| {
                        if last + 1 < tip.len() {
                            Some((last + 1) as f64 / fs)
                        } else {
                            None
                        }
                    });
            MoveMetrics {
                start_s,
                end_s,
                target,
                settle_time_s: settle,
                residual_vibration_rms_m_s2: residual,
                settle_5pct_s: settle_5pct,
                damping_ratio: log_decrement(tip, target, band),
                payload_at_end_kg: trace
                    .payload_estimate_kg
                    .iter()
                    .map(|p| {
                        if b > 0 && p.len() >= b {
                            Some(p[b - 1])
                        } else {
                            None
                        }
                    })
                    .collect(),
            }
        })
        .collect()
}

/// §5.6: equivalent damping ratio from the half-period peaks of |x − target| between the
/// largest peak and the first peak within `band` of the target.
fn log_decrement(x: &[f64], target: f64, band: f64) -> Option<f64> {
    let d: Vec<f64> = x.iter().map(|v| (v - target).abs()).collect();
    let peaks: Vec<f64> = (1..d.len().saturating_sub(1))
        .filter(|&i| d[i] > d[i - 1] && d[i] >= d[i + 1] && d[i] > 0.0)
        .map(|i| d[i])
        .collect();
    let first = peaks
        .iter()
        .enumerate()
        .fold((0, 0.0), |a, (i, &p)| if p > a.1 { (i, p) } else { a })
        .0;
    let last = peaks
        .iter()
        .enumerate()
        .skip(first + 1)
        .find(|(_, p)| **p <= band)
        .map(|(i, _)| i)?;
    let n = (last - first) as f64;
    let delta = (peaks[first] / peaks[last]).ln() / n;
    Some(delta / (std::f64::consts::PI.powi(2) + delta * delta).sqrt())
}
