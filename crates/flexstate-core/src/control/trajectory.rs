//! Reference motions (thesis Table 8, §6.6, Table 13): trapezoidal-velocity moves, cycles of
//! moves with dwells, and the settle rule of §6.6.1.
//!
//! A [`Trapezoid`] moves a distance with limited velocity and acceleration (triangular when
//! the distance is too short to reach full speed). A [`Cycle`] chains moves to waypoints,
//! each followed by a dwell, and evaluates position, velocity and acceleration of the
//! reference at any time. [`settle_time`] applies the rule "RMS of the tip acceleration over a
//! sliding window below a tolerance" (§6.6.1) to a sampled signal.
//!
//! Times are seconds from the start of the cycle; positions in metres (or radians for a
//! hub) of the drive input.

use super::ControlError;

/// One point-to-point move with a trapezoidal velocity profile.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trapezoid {
    /// Start position.
    pub from: f64,
    /// End position.
    pub to: f64,
    /// Peak velocity reached (≤ the limit; lower for a triangular profile).
    peak_velocity: f64,
    /// Acceleration magnitude.
    accel: f64,
    /// Acceleration (and deceleration) time, s.
    t_accel: f64,
    /// Constant-velocity time, s.
    t_cruise: f64,
}

fn positive(field: &str, v: f64) -> Result<(), ControlError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ControlError::Invalid {
            field: field.into(),
            reason: format!("{v} must be a positive number"),
        })
    }
}

impl Trapezoid {
    /// A move from `from` to `to` with velocity limit `v_max` and acceleration `a_max` (> 0).
    pub fn new(from: f64, to: f64, v_max: f64, a_max: f64) -> Result<Self, ControlError> {
        positive("motion.max_velocity", v_max)?;
        positive("motion.acceleration", a_max)?;
        if !(from.is_finite() && to.is_finite()) {
            return Err(ControlError::Invalid {
                field: "motion.waypoints".into(),
                reason: "positions must be finite".into(),
            });
        }
        let d = (to - from).abs();
        let (peak_velocity, t_accel, t_cruise) = if d >= v_max * v_max / a_max {
            (v_max, v_max / a_max, (d - v_max * v_max / a_max) / v_max)
        } else {
            let v = (d * a_max).sqrt();
            (v, v / a_max, 0.0)
        };
        Ok(Self {
            from,
            to,
            peak_velocity,
            accel: a_max,
            t_accel,
            t_cruise,
        })
    }

    /// Duration of the motion, s.
    pub fn duration_s(&self) -> f64 {
        2.0 * self.t_accel + self.t_cruise
    }

    /// (position, velocity, acceleration) at time `t` after the start (clamped to the move).
    pub fn at(&self, t: f64) -> (f64, f64, f64) {
        let s = (self.to - self.from).signum();
        let (ta, tc, v, a) = (self.t_accel, self.t_cruise, self.peak_velocity, self.accel);
        let (p, vel, acc) = if t <= 0.0 {
            (0.0, 0.0, 0.0)
        } else if t < ta {
            (0.5 * a * t * t, a * t, a)
        } else if t < ta + tc {
            (0.5 * a * ta * ta + v * (t - ta), v, 0.0)
        } else if t < 2.0 * ta + tc {
            let td = 2.0 * ta + tc - t;
            ((self.to - self.from).abs() - 0.5 * a * td * td, a * td, -a)
        } else {
            ((self.to - self.from).abs(), 0.0, 0.0)
        };
        (self.from + s * p, s * vel, s * acc)
    }
}

/// A cycle: moves to each waypoint in turn, each followed by its dwell.
#[derive(Debug, Clone, PartialEq)]
pub struct Cycle {
    moves: Vec<(f64, Trapezoid, f64)>, // (start time, move, dwell)
    start: f64,
}

/// One leg of a cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Leg {
    /// Target position.
    pub target: f64,
    /// Dwell after arriving, s (≥ 0).
    pub dwell_s: f64,
}

/// Largest number of legs in a cycle.
pub const MAX_LEGS: usize = 1000;

impl Cycle {
    /// Builds a cycle from `start` through `legs` with common limits.
    pub fn new(start: f64, legs: &[Leg], v_max: f64, a_max: f64) -> Result<Self, ControlError> {
        if legs.is_empty() || legs.len() > MAX_LEGS {
            return Err(ControlError::Invalid {
                field: "motion.waypoints".into(),
                reason: format!("{} legs given: allowed 1..={MAX_LEGS}", legs.len()),
            });
        }
        let mut t = 0.0;
        let mut from = start;
        let mut moves = Vec::with_capacity(legs.len());
        for (i, leg) in legs.iter().enumerate() {
            if !(leg.dwell_s.is_finite() && leg.dwell_s >= 0.0 && leg.dwell_s <= 3600.0) {
                return Err(ControlError::Invalid {
                    field: format!("motion.waypoints[{i}].dwell_s"),
                    reason: "allowed [0, 3600] s".into(),
                });
            }
            let m = Trapezoid::new(from, leg.target, v_max, a_max)?;
            moves.push((t, m, leg.dwell_s));
            t += m.duration_s() + leg.dwell_s;
            from = leg.target;
        }
        Ok(Self { moves, start })
    }

    /// Total duration including the last dwell, s.
    pub fn duration_s(&self) -> f64 {
        self.moves
            .last()
            .map_or(0.0, |(t0, m, d)| t0 + m.duration_s() + d)
    }

    /// (start, end of motion) of each move, s.
    pub fn move_windows(&self) -> Vec<(f64, f64)> {
        self.moves
            .iter()
            .map(|(t0, m, _)| (*t0, t0 + m.duration_s()))
            .collect()
    }

    /// (position, velocity, acceleration) of the reference at time `t`.
    pub fn at(&self, t: f64) -> (f64, f64, f64) {
        let mut current = (self.start, 0.0, 0.0);
        for (t0, m, _) in &self.moves {
            if t < *t0 {
                break;
            }
            current = m.at(t - t0);
        }
        current
    }
}

/// §6.6.1 settle rule: the first time (s, on the signal's clock) at or after `from_s` from
/// which the RMS of `signal` over every window of `window_s` stays below `tolerance`;
/// `None` if it never settles. `signal` is sampled at `sample_rate_hz` from t = 0.
pub fn settle_time(
    signal: &[f64],
    sample_rate_hz: f64,
    from_s: f64,
    window_s: f64,
    tolerance: f64,
) -> Option<f64> {
    let w = ((window_s * sample_rate_hz).round() as usize).max(1);
    let first = ((from_s * sample_rate_hz).ceil().max(0.0)) as usize;
    if signal.len() < first + w {
        return None;
    }
    // Windowed mean square by a running sum; find the last window above tolerance.
    let mut sum: f64 = signal[first..first + w].iter().map(|x| x * x).sum();
    let tol2 = tolerance * tolerance * w as f64;
    let mut last_bad: Option<usize> = if sum > tol2 { Some(first) } else { None };
    for start in first + 1..=signal.len() - w {
        sum += signal[start + w - 1].powi(2) - signal[start - 1].powi(2);
        if sum > tol2 {
            last_bad = Some(start);
        }
    }
    match last_bad {
        None => Some(first as f64 / sample_rate_hz),
        Some(s) if s < signal.len() - w => Some((s + 1) as f64 / sample_rate_hz),
        Some(_) => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table8_move_reaches_full_speed_and_ends_at_rest() {
        // 0.2 m, 2 m/s, 30 m/s²: 66.7 ms ramps and 33.3 ms at speed.
        let m = Trapezoid::new(0.0, 0.2, 2.0, 30.0).unwrap();
        assert!((m.duration_s() - (2.0 * 2.0 / 30.0 + (0.2 - 4.0 / 30.0) / 2.0)).abs() < 1e-15);
        let (p, v, a) = m.at(m.duration_s());
        assert!((p - 0.2).abs() < 1e-15 && v == 0.0 && a == 0.0);
        let (_, v, _) = m.at(0.08);
        assert!((v - 2.0).abs() < 1e-12);
        // Position is the integral of velocity (trapezoid rule, 1e-6 m).
        let dt = 1e-5;
        let integral: f64 = (0..(m.duration_s() / dt) as usize)
            .map(|k| m.at(k as f64 * dt + dt / 2.0).1 * dt)
            .sum();
        assert!((integral - 0.2).abs() < 1e-6, "{integral}");
    }

    #[test]
    fn short_moves_are_triangular_and_moves_can_go_backwards() {
        let m = Trapezoid::new(0.3, 0.29, 2.0, 30.0).unwrap();
        let peak = (0.01f64 * 30.0).sqrt();
        assert!((m.duration_s() - 2.0 * peak / 30.0).abs() < 1e-15);
        assert!(m.at(m.duration_s() / 2.0).1 < 0.0);
        assert!((m.at(10.0).0 - 0.29).abs() < 1e-15);
        assert!(Trapezoid::new(0.0, 1.0, 0.0, 1.0).is_err());
    }

    #[test]
    fn cycles_chain_moves_and_dwells() {
        let legs = [
            Leg {
                target: 0.2,
                dwell_s: 4.0,
            },
            Leg {
                target: 0.0,
                dwell_s: 4.0,
            },
        ];
        let c = Cycle::new(0.0, &legs, 2.0, 30.0).unwrap();
        let w = c.move_windows();
        assert_eq!(w.len(), 2);
        assert!((w[1].0 - (w[0].1 + 4.0)).abs() < 1e-12);
        assert!((c.at(w[0].1 + 1.0).0 - 0.2).abs() < 1e-15);
        assert!((c.at(c.duration_s()).0).abs() < 1e-15);
        assert!(Cycle::new(0.0, &[], 2.0, 30.0).is_err());
    }

    #[test]
    fn settle_rule_finds_where_a_decaying_oscillation_stays_below_tolerance() {
        // a(t) = e^{−t}·sin(2π·5t), RMS over 0.2 s windows falls below 0.05 near t ≈ 2.3 s.
        let fs = 1000.0;
        let s: Vec<f64> = (0..10_000)
            .map(|k| {
                let t = k as f64 / fs;
                (-t).exp() * (std::f64::consts::TAU * 5.0 * t).sin()
            })
            .collect();
        let t = settle_time(&s, fs, 0.0, 0.2, 0.05).unwrap();
        // The window starting at t has RMS ≈ e^{−(t+0.1)}/√2 = 0.05 → t ≈ 2.55 s.
        assert!((t - 2.55).abs() < 0.1, "{t}");
        assert_eq!(settle_time(&s, fs, 0.0, 0.2, 1e-9), None);
        assert_eq!(settle_time(&s, fs, 9.0, 0.2, 0.05), Some(9.0));
    }
}
