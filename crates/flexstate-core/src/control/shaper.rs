//! Input shapers (Singer & Seering 1990): ZV, ZVD and EI impulse sequences for a mode of
//! frequency ω (rad/s) and damping ratio ζ, applied to a command by convolution.
//!
//! With K = exp(−ζπ/√(1−ζ²)) and the damped half period T/2 = π/(ω√(1−ζ²)):
//! - ZV: amplitudes [1, K]/(1+K) at [0, T/2] — zero residual vibration at the design mode;
//! - ZVD: [1, 2K, K²]/(1+K)² at [0, T/2, T] — also zero slope, more robust, longer;
//! - EI (V = 5 %): [(1+V)/4, (1−V)/2·K, (1+V)/4·K²] normalised, at [0, T/2, T] — allows V of
//!   residual vibration at the design point to widen the insensitive band (exact for ζ = 0;
//!   the K-weighting is the usual small-damping approximation).

use super::ControlError;

/// Which shaper.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShaperKind {
    /// Zero vibration.
    Zv,
    /// Zero vibration and derivative.
    Zvd,
    /// Extra insensitive, 5 % tolerable vibration.
    Ei,
}

/// An impulse sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct InputShaper {
    /// (time s, amplitude), amplitudes summing to 1.
    pub impulses: Vec<(f64, f64)>,
}

/// EI tolerable residual vibration.
pub const EI_TOLERANCE: f64 = 0.05;

impl InputShaper {
    /// Designs `kind` for a mode at `omega_rad_s` with damping ratio `zeta` (0 ≤ ζ < 1).
    pub fn new(kind: ShaperKind, omega_rad_s: f64, zeta: f64) -> Result<Self, ControlError> {
        if !(omega_rad_s.is_finite() && omega_rad_s > 0.0 && (0.0..1.0).contains(&zeta)) {
            return Err(ControlError::Invalid {
                field: "shaper".into(),
                reason: format!("needs ω > 0 and 0 ≤ ζ < 1 (got ω = {omega_rad_s}, ζ = {zeta})"),
            });
        }
        let wd = omega_rad_s * (1.0 - zeta * zeta).sqrt();
        let half = std::f64::consts::PI / wd;
        let k = (-zeta * std::f64::consts::PI / (1.0 - zeta * zeta).sqrt()).exp();
        let raw: Vec<(f64, f64)> = match kind {
            ShaperKind::Zv => vec![(0.0, 1.0), (half, k)],
            ShaperKind::Zvd => vec![(0.0, 1.0), (half, 2.0 * k), (2.0 * half, k * k)],
            ShaperKind::Ei => {
                let v = EI_TOLERANCE;
                vec![
                    (0.0, (1.0 + v) / 4.0),
                    (half, (1.0 - v) / 2.0 * k),
                    (2.0 * half, (1.0 + v) / 4.0 * k * k),
                ]
            }
        };
        let total: f64 = raw.iter().map(|(_, a)| a).sum();
        Ok(Self {
            impulses: raw.into_iter().map(|(t, a)| (t, a / total)).collect(),
        })
    }

    /// Duration added to a move, s.
    pub fn duration_s(&self) -> f64 {
        self.impulses.last().map_or(0.0, |(t, _)| *t)
    }

    /// The shaped command at t: Σ A_i·r(t − t_i).
    pub fn apply(&self, reference: impl Fn(f64) -> f64, t: f64) -> f64 {
        self.impulses
            .iter()
            .map(|(ti, a)| a * reference(t - ti))
            .sum()
    }

    /// Residual vibration ratio of the sequence for a mode (ω, ζ) (1 = unshaped step).
    pub fn residual_vibration(&self, omega_rad_s: f64, zeta: f64) -> f64 {
        let wd = omega_rad_s * (1.0 - zeta * zeta).sqrt();
        let tn = self.duration_s();
        let (mut c, mut s) = (0.0, 0.0);
        for (t, a) in &self.impulses {
            let e = a * (zeta * omega_rad_s * (t - tn)).exp();
            c += e * (wd * t).cos();
            s += e * (wd * t).sin();
        }
        (c * c + s * s).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zv_and_zvd_cancel_the_design_mode_and_zvd_is_more_robust() {
        let (w, z) = (std::f64::consts::TAU * 4.81, 0.037);
        let zv = InputShaper::new(ShaperKind::Zv, w, z).unwrap();
        let zvd = InputShaper::new(ShaperKind::Zvd, w, z).unwrap();
        assert!(zv.residual_vibration(w, z) < 1e-12);
        assert!(zvd.residual_vibration(w, z) < 1e-12);
        // 10 % frequency error: ZVD leaves much less vibration than ZV.
        assert!(zvd.residual_vibration(1.1 * w, z) < 0.5 * zv.residual_vibration(1.1 * w, z));
        assert!((zv.impulses.iter().map(|i| i.1).sum::<f64>() - 1.0).abs() < 1e-15);
    }

    #[test]
    fn ei_tolerates_five_percent_at_the_design_point_and_stays_low_around_it() {
        let w = 30.0;
        let ei = InputShaper::new(ShaperKind::Ei, w, 0.0).unwrap();
        assert!((ei.residual_vibration(w, 0.0) - EI_TOLERANCE).abs() < 1e-12);
        for f in [0.85, 0.9, 1.1, 1.15] {
            assert!(
                ei.residual_vibration(f * w, 0.0) <= EI_TOLERANCE + 1e-9,
                "at {f}·ω"
            );
        }
    }

    #[test]
    fn shaping_a_step_spreads_it_over_the_impulses() {
        let zv = InputShaper::new(ShaperKind::Zv, 10.0, 0.0).unwrap();
        let step = |t: f64| if t >= 0.0 { 1.0 } else { 0.0 };
        assert!((zv.apply(step, 0.1) - 0.5).abs() < 1e-15);
        assert!((zv.apply(step, 1.0) - 1.0).abs() < 1e-15);
        assert!(InputShaper::new(ShaperKind::Zv, -1.0, 0.0).is_err());
    }
}
