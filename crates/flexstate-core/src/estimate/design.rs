//! Observer gains.
//!
//! - `pole_placement_gain`: Ackermann for one output, Kautsky–Nichols–Van Dooren for several;
//! - `ackermann_discrete`: L for one output so that Ad − L·C has the requested eigenvalues
//!   (eq. 165 with the discrete pair; the prediction form's error dynamics). For the current
//!   form use L_c = Ad⁻¹·L_p only when Ad is invertible — or design the current gain directly
//!   by placing the eigenvalues of Ad − L_c·C·Ad, which `ackermann_discrete` does when given
//!   `C·Ad` as the output row.
//! - `KalmanDesign`: steady-state Kalman filter. Measurement noise from each sensor's density
//!   σ (unit/√Hz) over the Nyquist bandwidth: R = diag(σ²·fs/2); process noise as an input
//!   disturbance of standard deviation σ_u per sample: Q = Bd·σ_u²·Bdᵀ (plus an optional
//!   small state noise so every mode is "excited"). The a-priori covariance P solves the
//!   dual DARE (Adᵀ, Cᵀ, Q, R); the current-form gain is L = P·Cᵀ(C·P·Cᵀ + R)⁻¹ and the
//!   prediction-form gain Ad·L.
//! - `sliding_mode_gain`: Walcott–Zak K_s = ρ·P⁻¹·Cᵀ (eq. 268) with P from the Lyapunov
//!   equation of the linear error dynamics. Math note: the thesis states it in continuous
//!   time (A₀ᵀP + PA₀ = −Q with A₀ = A − LC); on the sampled model we use the Stein equation
//!   of A₀ = Ad − L·C·(Ad for the current form), the discrete counterpart.

use nalgebra::{Complex, DMatrix};

use crate::analysis::{AnalysisError, ackermann_observer_gain};
use crate::linalg::{DareSolution, LinalgError, RiccatiError, dare, stein};
use crate::model::DiscreteModel;

/// Ackermann gain for a single-output discrete pair (Ad, C) and `poles` inside the unit disc
/// (conjugate pairs for complex poles).
pub fn ackermann_discrete(
    ad: &DMatrix<f64>,
    c: &DMatrix<f64>,
    poles: &[Complex<f64>],
) -> Result<DMatrix<f64>, AnalysisError> {
    if let Some(p) = poles.iter().find(|p| p.norm() >= 1.0) {
        return Err(AnalysisError::Invalid {
            field: "observer_poles".into(),
            reason: format!("{p} is not inside the unit circle"),
        });
    }
    let l = ackermann_observer_gain(ad, c, poles)?;
    Ok(DMatrix::from_column_slice(l.len(), 1, l.as_slice()))
}

/// Noise assumptions of a Kalman design.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseModel {
    /// Standard deviation of the input disturbance per sample (input unit).
    pub input_std: f64,
    /// Added white state noise variance per sample (0 for none).
    pub state_variance: f64,
}

/// The gains of a steady-state Kalman filter.
#[derive(Debug, Clone, PartialEq)]
pub struct KalmanGains {
    /// Current-form gain L = P·Cᵀ(C·P·Cᵀ + R)⁻¹.
    pub current: DMatrix<f64>,
    /// Prediction-form gain Ad·L.
    pub prediction: DMatrix<f64>,
    /// The dual Riccati solution (X = a-priori covariance P).
    pub riccati: DareSolution,
    /// Measurement noise covariance used.
    pub r: DMatrix<f64>,
    /// Process noise covariance used.
    pub q: DMatrix<f64>,
}

/// Steady-state Kalman design from physical noise.
#[derive(Debug, Clone, PartialEq)]
pub struct KalmanDesign {
    /// Noise assumptions.
    pub noise: NoiseModel,
}

impl KalmanDesign {
    /// The gains for `model` (its output group's noise densities and sample rate).
    pub fn gains(&self, model: &DiscreteModel) -> Result<KalmanGains, RiccatiError> {
        let n = model.ad.nrows();
        let fs = model.sample_rate_hz;
        let ok = |x: f64| x.is_finite() && x >= 0.0;
        if !(ok(self.noise.input_std) && ok(self.noise.state_variance)) {
            return Err(RiccatiError::Invalid(
                "noise levels must be finite and ≥ 0".into(),
            ));
        }
        let r = DMatrix::from_diagonal(&nalgebra::DVector::from_iterator(
            model.outputs.noise_density.len(),
            model.outputs.noise_density.iter().map(|s| s * s * fs / 2.0),
        ));
        let q = &model.bd * model.bd.transpose() * self.noise.input_std.powi(2)
            + DMatrix::identity(n, n) * self.noise.state_variance;
        let c = &model.outputs.c;
        let riccati = dare(&model.ad.transpose(), &c.transpose(), &q, &r)?;
        let p = &riccati.x;
        let s = c * p * c.transpose() + &r;
        let current = s
            .clone()
            .cholesky()
            .map(|ch| (ch.solve(&(c * p))).transpose())
            .ok_or_else(|| RiccatiError::Invalid("C·P·Cᵀ + R is not positive definite".into()))?;
        let prediction = &model.ad * &current;
        Ok(KalmanGains {
            current,
            prediction,
            riccati,
            r,
            q,
        })
    }
}

/// Walcott–Zak switching gain K_s = ρ·P⁻¹·Cᵀ (eq. 268), P solving A₀ᵀPA₀ − P = −q·I for the
/// observer's linear error dynamics A₀ (prediction form: Ad − L·C; current form: Ad − L·C·Ad).
pub fn sliding_mode_gain(
    model: &DiscreteModel,
    l: &DMatrix<f64>,
    current_form: bool,
    rho: f64,
    q_weight: f64,
) -> Result<DMatrix<f64>, LinalgError> {
    if !(rho.is_finite() && rho >= 0.0 && q_weight.is_finite() && q_weight > 0.0) {
        return Err(LinalgError::Dimension(
            "sliding mode needs ρ ≥ 0 and q > 0".into(),
        ));
    }
    let n = model.ad.nrows();
    let c = &model.outputs.c;
    let a0 = if current_form {
        &model.ad - l * c * &model.ad
    } else {
        &model.ad - l * c
    };
    let p = stein(&a0, &(DMatrix::identity(n, n) * q_weight))?.x;
    let pinv_ct = p
        .cholesky()
        .ok_or_else(|| LinalgError::Singular {
            equation: "sliding-mode Lyapunov",
            reason: "P is not positive definite (the linear observer is not stable)".into(),
        })?
        .solve(&c.transpose());
    Ok(pinv_ct * rho)
}

/// Observer gain placing the error-dynamics eigenvalues at `poles` (inside the unit circle):
/// Ackermann for one output, robust Kautsky–Nichols–Van Dooren placement for several.
/// For the current form the error dynamics are Ad − L·C·Ad, so the placement runs on the
/// pair (Ad, C·Ad). Returns the gain and the achieved eigenvalues.
pub fn pole_placement_gain(
    model: &DiscreteModel,
    poles: &[Complex<f64>],
    current_form: bool,
) -> Result<(DMatrix<f64>, Vec<Complex<f64>>), AnalysisError> {
    if let Some(p) = poles
        .iter()
        .find(|p| p.norm() >= 1.0 || !p.norm().is_finite())
    {
        return Err(AnalysisError::Invalid {
            field: "observer_poles".into(),
            reason: format!("{p} is not inside the unit circle"),
        });
    }
    let c = if current_form {
        &model.outputs.c * &model.ad
    } else {
        model.outputs.c.clone()
    };
    let l = if c.nrows() == 1 {
        ackermann_discrete(&model.ad, &c, poles)?
    } else {
        crate::control::place_observer(&model.ad, &c, poles)
            .map_err(|e| AnalysisError::Invalid {
                field: "observer_poles".into(),
                reason: e.to_string(),
            })?
            .gain
    };
    let achieved = (&model.ad - &l * &c)
        .complex_eigenvalues()
        .iter()
        .copied()
        .collect();
    Ok((l, achieved))
}
