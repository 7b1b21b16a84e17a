//! Sampled-data model at a fixed rate: zero-order hold on the input (thesis §5.1; the
//! observers and banks of later chapters run on this).
//!
//! Outputs are sampled, so C and D carry over unchanged. This module does not discretise
//! noise; the Kalman design does that.

use nalgebra::DMatrix;

use super::error::{Bound, Result, check_range};
use super::modal::ModalModel;
use super::output::OutputModel;
use crate::linalg::zoh;

/// The one check of a sample rate (1 Hz … 1 MHz), shared by every sampled object.
pub fn check_sample_rate(sample_rate_hz: f64) -> Result<()> {
    check_range(
        "sample_rate_hz",
        sample_rate_hz,
        Bound::Closed(1.0),
        Bound::Closed(1e6),
        "Hz",
    )
}

/// `x[k+1] = Ad·x[k] + Bd·u[k]`, `y[k] = C·x[k] + D·u[k]`.
#[derive(Debug, Clone, PartialEq)]
pub struct DiscreteModel {
    /// Sample rate, Hz.
    pub sample_rate_hz: f64,
    /// Ad = e^{A·T}.
    pub ad: DMatrix<f64>,
    /// Bd = ∫₀ᵀ e^{Aτ}dτ·B.
    pub bd: DMatrix<f64>,
    /// Stacked sensor outputs.
    pub outputs: OutputModel,
}

impl DiscreteModel {
    /// Discretises `model` at `sample_rate_hz` (1 Hz … 1 MHz) with output group `outputs`.
    pub fn new(model: &ModalModel, sample_rate_hz: f64, outputs: OutputModel) -> Result<Self> {
        Self::from_continuous(model.a(), model.b(), sample_rate_hz, outputs)
    }

    /// Discretises ż = A·z + B·u (any continuous model: a modal one, an imported one) at
    /// `sample_rate_hz` (1 Hz … 1 MHz) with output group `outputs`.
    pub fn from_continuous(
        a: &DMatrix<f64>,
        b: &DMatrix<f64>,
        sample_rate_hz: f64,
        outputs: OutputModel,
    ) -> Result<Self> {
        check_sample_rate(sample_rate_hz)?;
        let (ad, bd) = zoh(a, b, 1.0 / sample_rate_hz);
        Ok(Self {
            sample_rate_hz,
            ad,
            bd,
            outputs,
        })
    }

    /// The same sampled dynamics observed through `outputs` (a sensor subset, say): Ad and
    /// Bd do not depend on the outputs, so the hold is not computed again.
    pub fn with_outputs(&self, outputs: OutputModel) -> Self {
        Self {
            sample_rate_hz: self.sample_rate_hz,
            ad: self.ad.clone(),
            bd: self.bd.clone(),
            outputs,
        }
    }

    /// The same model with every output's noise density multiplied by `factor` (a low-gain
    /// filter's design model).
    pub fn with_noise_scaled(&self, factor: f64) -> Self {
        let mut m = self.clone();
        m.outputs
            .noise_density
            .iter_mut()
            .for_each(|d| *d *= factor);
        m
    }
}
