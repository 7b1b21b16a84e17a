//! Drive health (issue 20 §4): the drive (belt/cart) mode's frequency and damping and each
//! beam mode's frequency identified from a run's settle windows, and the belt stiffness
//! they imply.
//!
//! Each window is fitted by `analysis::modal_fit`, starting from the model's poles at the
//! payload the bank had identified for it; the drive mode's frequency is searched widely,
//! since that is the one a wearing belt moves. The stiffness is the model inverted: the
//! K_belt of eq. 105–106 (the spring of eq. 107–110) at which the model's drive-mode pole
//! has the identified natural frequency, by Brent's method over K (the drive mode's
//! frequency rises with K). The model keeps everything else as configured, so a drift in
//! the cart mass or the link would read as a drift in the belt.
//!
//! A window whose fit leaves more than [`MAX_RESIDUAL_SCALE`] times the configured noise is
//! refused: the model does not describe it (a loop that diverged, a sensor far noisier than
//! configured).
//!
//! A run's figure is the inverse-variance mean of its windows, its standard error scaled by
//! the Birge ratio when the windows disagree more than their own errors say; a trend is an
//! ordinary least-squares line over the runs in order.
//!
//! Not here: reading runs, choosing windows (the service), or any verdict beyond the
//! figures and the line.

use nalgebra::DVector;

use super::AnalysisError;
use super::modal_fit::{FitWindow, ModeFit, ModeGuess, fit_modes};
use crate::linalg::roots::brent;
use crate::model::basis::ShapeFunctions;
use crate::model::{DriveSpec, ModalModel, ModeLabel, Robot};

/// z of a two-sided 95 % interval.
pub const Z95: f64 = 1.959_963_984_540_054;
/// An identified mode is kept only within this factor of the model's frequency, either way.
const PLAUSIBLE_FACTOR: f64 = 2.0;
/// A window whose fit leaves more than this many times the configured noise is refused:
/// the model does not describe it (FLASHMan's fits leave 0.99–1.01).
pub const MAX_RESIDUAL_SCALE: f64 = 10.0;
/// Bracket of the stiffness inversion, as factors of the configured stiffness.
const STIFFNESS_BRACKET: (f64, f64) = (0.1, 4.0);

/// One mode of one window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowMode {
    /// Which mode (the model's label).
    pub label: ModeLabel,
    /// What the window gave.
    pub fit: ModeFit,
    /// The model's pole at the window's payload and the configured drive.
    pub model: ModeGuess,
}

/// A value and its standard error.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// The value.
    pub value: f64,
    /// Its standard error (same unit).
    pub se: f64,
}

impl Estimate {
    /// Half-width of the 95 % interval.
    pub fn ci95(&self) -> f64 {
        Z95 * self.se
    }
}

/// What one settle window gave.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowHealth {
    /// The modes that were identified plausibly, in the model's order.
    pub modes: Vec<WindowMode>,
    /// The belt stiffness the drive mode implies, N/m (gantry only).
    pub belt_stiffness_n_m: Option<Estimate>,
    /// RMS of the weighted fit residual (≈ 1 when the noise is as configured).
    pub residual_scale: f64,
}

/// The model's poles of `robot`, mode by mode.
fn model_poles(model: &ModalModel) -> Result<Vec<ModeGuess>, AnalysisError> {
    model
        .frequencies()
        .iter()
        .map(|f| match f.damping_ratio {
            Some(z) if z > 0.0 && z < 1.0 && f.damped_hz > 0.0 => Ok(ModeGuess {
                natural_hz: f.damped_hz / (1.0 - z * z).sqrt(),
                damping_ratio: z,
            }),
            _ => Err(AnalysisError::invalid(
                "robot",
                format!(
                    "the model's {} is rigid or overdamped: drive health needs every mode underdamped (a position-driven robot)",
                    f.label.key()
                ),
            )),
        })
        .collect()
}

/// Identifies the modes of one settle window of `robot` carrying `payload_kg`.
pub fn identify_window(
    robot: &Robot,
    payload_kg: f64,
    window: &FitWindow,
) -> Result<WindowHealth, AnalysisError> {
    let at_payload = robot.with_tip_mass(payload_kg)?;
    let (basis, clamped) = ShapeFunctions::for_robot(&at_payload)?;
    let model = ModalModel::with_basis(&at_payload, basis.clone(), clamped.clone())?;
    let poles = model_poles(&model)?;
    let drive = model.labels().iter().position(|l| *l == ModeLabel::Drive);
    let fit = fit_modes(window, &poles, drive)?;
    if fit.residual_scale > MAX_RESIDUAL_SCALE {
        return Err(AnalysisError::invalid(
            "window",
            format!(
                "the fit leaves {:.3e} times the configured noise (a loop that diverged, or sensors far noisier than configured)",
                fit.residual_scale
            ),
        ));
    }
    let plausible = |f: &ModeFit, m: &ModeGuess| {
        let ratio = f.natural_hz / m.natural_hz;
        (1.0 / PLAUSIBLE_FACTOR..PLAUSIBLE_FACTOR).contains(&ratio)
            && f.damping_ratio < 0.95
            && f.natural_hz_se.is_finite()
            && f.natural_hz_se < f.natural_hz
    };
    let modes: Vec<WindowMode> = model
        .labels()
        .iter()
        .zip(fit.modes.iter().zip(&poles))
        .filter(|(_, (f, m))| plausible(f, m))
        .map(|(&label, (&fit, &model))| WindowMode { label, fit, model })
        .collect();
    let belt_stiffness_n_m = match (
        robot.drive(),
        modes.iter().find(|m| m.label == ModeLabel::Drive),
    ) {
        (DriveSpec::Gantry { .. }, Some(d)) => {
            Some(belt_stiffness_for(&at_payload, &basis, &clamped, d.fit)?)
        }
        _ => None,
    };
    Ok(WindowHealth {
        modes,
        belt_stiffness_n_m,
        residual_scale: fit.residual_scale,
    })
}

/// The model's drive-mode natural frequency, Hz, of `robot` with belt stiffness `k_n_m`.
fn drive_hz_at(
    robot: &Robot,
    basis: &ShapeFunctions,
    clamped: &[f64],
    k_n_m: f64,
) -> Result<f64, AnalysisError> {
    let with_k = robot.with_belt_stiffness(k_n_m)?;
    let model = ModalModel::with_basis(&with_k, basis.clone(), clamped.to_vec())?;
    let i = model
        .labels()
        .iter()
        .position(|l| *l == ModeLabel::Drive)
        .ok_or_else(|| AnalysisError::invalid("robot", "the model has no drive mode"))?;
    Ok(model_poles(&model)?[i].natural_hz)
}

/// Inverts the model: the belt stiffness at which its drive mode has `drive`'s natural
/// frequency, with the standard error carried through the slope df/dK.
fn belt_stiffness_for(
    robot: &Robot,
    basis: &ShapeFunctions,
    clamped: &[f64],
    drive: ModeFit,
) -> Result<Estimate, AnalysisError> {
    let k0 = robot
        .drive()
        .drive_stiffness()
        .ok_or_else(|| AnalysisError::invalid("robot", "the drive has no stiffness"))?;
    let (lo, hi) = (STIFFNESS_BRACKET.0 * k0, STIFFNESS_BRACKET.1 * k0);
    let mut failure = None;
    let mut f = |k: f64| match drive_hz_at(robot, basis, clamped, k) {
        Ok(hz) => hz - drive.natural_hz,
        Err(e) => {
            failure.get_or_insert(e);
            f64::NAN
        }
    };
    let found = brent(&mut f, lo, hi, 1e-10, 0.0);
    let h = 1e-4 * found.as_ref().map_or(k0, |k| *k);
    let slope = match &found {
        Ok(k) => (f(k + h) - f(k - h)) / (2.0 * h),
        Err(_) => f64::NAN,
    };
    if let Some(e) = failure {
        return Err(e);
    }
    let k = found.map_err(|e| {
        AnalysisError::invalid(
            "belt_stiffness_n_m",
            format!(
                "no stiffness in [{lo:.4e}, {hi:.4e}] N/m gives the identified drive mode at {:.4} Hz ({e})",
                drive.natural_hz
            ),
        )
    })?;
    Ok(Estimate {
        value: k,
        se: drive.natural_hz_se / slope.abs(),
    })
}

/// The inverse-variance mean of `xs` with its standard error, scaled by the Birge ratio
/// √(χ²/(n − 1)) when that exceeds 1. `None` for no finite entry with a positive error.
pub fn combine(xs: impl IntoIterator<Item = Estimate>) -> Option<Estimate> {
    let xs: Vec<Estimate> = xs
        .into_iter()
        .filter(|e| e.value.is_finite() && e.se.is_finite() && e.se > 0.0)
        .collect();
    if xs.is_empty() {
        return None;
    }
    let w: Vec<f64> = xs.iter().map(|e| 1.0 / (e.se * e.se)).collect();
    let sw: f64 = w.iter().sum();
    let mean = xs.iter().zip(&w).map(|(e, w)| w * e.value).sum::<f64>() / sw;
    let mut se = (1.0 / sw).sqrt();
    if xs.len() > 1 {
        let chi2: f64 = xs
            .iter()
            .zip(&w)
            .map(|(e, w)| w * (e.value - mean).powi(2))
            .sum();
        se *= (chi2 / (xs.len() - 1) as f64).sqrt().max(1.0);
    }
    Some(Estimate { value: mean, se })
}

/// An ordinary least-squares line y = a + b·i over equally spaced points i = 0, 1, …: the
/// slope per point and its standard error. `None` for fewer than three points.
pub fn trend(ys: &[f64]) -> Option<Estimate> {
    let n = ys.len();
    if n < 3 || !ys.iter().all(|y| y.is_finite()) {
        return None;
    }
    let x = DVector::from_iterator(n, (0..n).map(|i| i as f64));
    let y = DVector::from_column_slice(ys);
    let (xm, ym) = (x.mean(), y.mean());
    let sxx: f64 = x.iter().map(|v| (v - xm).powi(2)).sum();
    let b = x
        .iter()
        .zip(y.iter())
        .map(|(a, c)| (a - xm) * (c - ym))
        .sum::<f64>()
        / sxx;
    let a = ym - b * xm;
    let sse: f64 = x
        .iter()
        .zip(y.iter())
        .map(|(xi, yi)| (yi - a - b * xi).powi(2))
        .sum();
    let s2 = sse / (n - 2) as f64;
    Some(Estimate {
        value: b,
        se: (s2 / sxx).sqrt(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::BeltSpec;
    use crate::model::robot::tests::flashman_spec;

    fn with_belt(share: f64) -> Robot {
        let mut spec = flashman_spec();
        if let DriveSpec::Gantry { belt, .. } = &mut spec.drive {
            *belt = BeltSpec::Stiffness {
                stiffness_n_m: share * belt.stiffness_n_m(),
            };
        }
        Robot::new(spec).unwrap()
    }

    #[test]
    fn the_inversion_returns_the_stiffness_that_made_the_frequency() {
        let robot = with_belt(1.0);
        let k0 = robot.drive().drive_stiffness().unwrap();
        let (basis, clamped) = ShapeFunctions::for_robot(&robot).unwrap();
        for share in [0.5, 0.8, 0.93, 1.0, 1.7] {
            let hz = drive_hz_at(&robot, &basis, &clamped, share * k0).unwrap();
            let fit = ModeFit {
                natural_hz: hz,
                natural_hz_se: 1e-3 * hz,
                damping_ratio: 0.03,
                damping_ratio_se: 0.0,
            };
            let k = belt_stiffness_for(&robot, &basis, &clamped, fit).unwrap();
            assert!(
                (k.value / (share * k0) - 1.0).abs() < 1e-8,
                "{share}: {k:?}"
            );
            // The drive mode goes about as √K: 0.1 % in f is about 0.2 % in K.
            assert!((k.se / k.value / 2e-3 - 1.0).abs() < 0.25, "{k:?}");
        }
        // A frequency no stiffness in the bracket gives is refused, naming the key.
        let fit = ModeFit {
            natural_hz: 500.0,
            natural_hz_se: 1.0,
            damping_ratio: 0.03,
            damping_ratio_se: 0.0,
        };
        let e = belt_stiffness_for(&robot, &basis, &clamped, fit).unwrap_err();
        assert!(e.to_string().contains("belt_stiffness_n_m"), "{e}");
    }

    #[test]
    fn a_worn_belts_window_gives_its_stiffness() {
        let nominal = with_belt(1.0);
        let k0 = nominal.drive().drive_stiffness().unwrap();
        let payload = nominal.spec().tip.mass_kg;
        for share in [0.9, 0.75] {
            let (u, ys, sigma) =
                crate::analysis::modal_fit::tests::record(&with_belt(share), true, 3);
            let w = FitWindow {
                sample_rate_hz: 1000.0,
                input: &u,
                outputs: &ys,
                noise_std: &sigma,
            };
            let h = identify_window(&nominal, payload, &w).unwrap();
            let labels: Vec<ModeLabel> = h.modes.iter().map(|m| m.label).collect();
            assert_eq!(
                labels,
                [ModeLabel::Beam(1), ModeLabel::Drive, ModeLabel::Beam(2)]
            );
            // The truth differs from the model in the belt only: within 0.5 % and 3 σ.
            let k = h.belt_stiffness_n_m.unwrap();
            let err = k.value - share * k0;
            assert!(
                err.abs() < 5e-3 * share * k0 && err.abs() < 3.0 * k.se,
                "{share}: {k:?}"
            );
        }
    }

    #[test]
    fn combine_weights_by_variance_and_widens_on_disagreement() {
        let e = |value, se| Estimate { value, se };
        let c = combine([e(1.0, 1.0), e(3.0, 1.0)]).unwrap();
        // Mean 2; χ² = 2 over 1 degree of freedom: se = √½·√2 = 1.
        assert!(
            (c.value - 2.0).abs() < 1e-12 && (c.se - 1.0).abs() < 1e-12,
            "{c:?}"
        );
        let c = combine([e(1.0, 1.0), e(1.1, 1.0)]).unwrap();
        assert!((c.se - 0.5f64.sqrt()).abs() < 1e-12, "agreeing: {c:?}");
        let c = combine([e(0.0, 1.0), e(10.0, 0.1)]).unwrap();
        assert!((c.value - 1000.0 / 101.0).abs() < 1e-9, "{c:?}");
        assert!(combine([e(f64::NAN, 1.0), e(1.0, 0.0)]).is_none());
    }

    #[test]
    fn trend_is_the_least_squares_slope() {
        let ys: Vec<f64> = (0..10).map(|i| 5.0 - 0.25 * i as f64).collect();
        let t = trend(&ys).unwrap();
        assert!((t.value + 0.25).abs() < 1e-12 && t.se < 1e-12, "{t:?}");
        // y = i + (−1)^i: slope 1 + tiny, se from the residuals.
        let ys: Vec<f64> = (0..6)
            .map(|i| i as f64 + if i % 2 == 0 { 1.0 } else { -1.0 })
            .collect();
        let t = trend(&ys).unwrap();
        assert!((t.value - (1.0 - 3.0 / 17.5)).abs() < 1e-12, "{t:?}");
        assert!(trend(&[1.0, 2.0]).is_none());
    }
}
