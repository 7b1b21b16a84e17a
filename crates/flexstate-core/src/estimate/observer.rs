//! The linear observer in its two discrete forms (thesis Figure 45, eq. 166, 194–196):
//!
//! - prediction: ẑ(k+1) = Ad·ẑ(k) + Bd·u(k) + L·(y(k) − C·ẑ(k) − D·u(k));
//! - current: z̄(k) = Ad·ẑ(k−1) + Bd·u(k−1), then ẑ(k) = z̄(k) + L·(y(k) − C·z̄(k) − D·u(k)),
//!   which uses the newest measurement in the estimate it returns.
//!
//! A sliding-mode observer (Walcott & Zak, eq. 267–268) is the same observer with a switching
//! term K_s·sgn(y − ŷ) added to the correction (or K_s·sat((y − ŷ)/φ) with a boundary layer
//! φ); see [`Switching`] and `estimate::design::sliding_mode_gain`.
//!
//! `LinearObserver::new` checks every dimension and allocates every buffer; `step` then works
//! in place without allocating (a test counts allocations) and refuses a sample with
//! non-finite values or the wrong output count, leaving the state as it was.

use nalgebra::{DMatrix, DVector};
use thiserror::Error;

use crate::model::DiscreteModel;

/// Which discrete form.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObserverForm {
    /// Estimate of z(k+1) from data up to k.
    Prediction,
    /// Estimate of z(k) from data up to k.
    Current,
}

/// Why an observer could not be built or a sample was refused.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ObserverError {
    /// A gain or model of the wrong shape.
    #[error("observer dimensions: {0}")]
    Dimension(String),
    /// The sample has the wrong number of outputs.
    #[error("expected {expected} outputs, got {got}")]
    OutputCount {
        /// Configured outputs.
        expected: usize,
        /// Given outputs.
        got: usize,
    },
    /// The sample contains NaN or ±∞ (the state is kept).
    #[error(
        "non-finite {what} in the sample (index {index}); the sample was rejected and the estimate kept"
    )]
    NotFinite {
        /// `input` or `output`.
        what: &'static str,
        /// Index of the bad value.
        index: usize,
    },
}

/// What every observer offers: construct once, then `step` in place per sample.
pub trait StateObserver {
    /// Processes input u(k) and measurement y(k) in place; refuses bad samples and keeps the
    /// estimate.
    fn step(&mut self, u: f64, y: &[f64]) -> Result<(), ObserverError>;
    /// The current estimate.
    fn state(&self) -> &DVector<f64>;
    /// The output predicted for the last sample.
    fn predicted_output(&self) -> &DVector<f64>;
    /// y − ŷ of the last sample.
    fn residual(&self) -> &DVector<f64>;
    /// The estimate of the next sample's state before its measurement, into `out`.
    fn predict(&self, out: &mut DVector<f64>);
}

/// Checks a sample's shape and values (shared by every observer).
pub(crate) fn check_sample(u: f64, y: &[f64], outputs: usize) -> Result<(), ObserverError> {
    if y.len() != outputs {
        return Err(ObserverError::OutputCount {
            expected: outputs,
            got: y.len(),
        });
    }
    if !u.is_finite() {
        return Err(ObserverError::NotFinite {
            what: "input",
            index: 0,
        });
    }
    if let Some(index) = y.iter().position(|v| !v.is_finite()) {
        return Err(ObserverError::NotFinite {
            what: "output",
            index,
        });
    }
    Ok(())
}

/// The switching term of a sliding-mode observer.
#[derive(Debug, Clone, PartialEq)]
pub struct Switching {
    /// K_s (states × outputs), applied per sample.
    pub gain: DMatrix<f64>,
    /// Boundary-layer width per output (same unit as the output): inside it sgn is replaced
    /// by the linear ramp r/φ; `None` for the pure discontinuous observer.
    pub boundary_layer: Option<Vec<f64>>,
}

/// A linear observer with preallocated buffers.
#[derive(Debug, Clone)]
pub struct LinearObserver {
    form: ObserverForm,
    ad: DMatrix<f64>,
    bd: DVector<f64>,
    c: DMatrix<f64>,
    d: DVector<f64>,
    l: DMatrix<f64>,
    z: DVector<f64>,
    y_hat: DVector<f64>,
    residual: DVector<f64>,
    scratch: DVector<f64>,
    last_u: f64,
    switching: Option<Switching>,
    switch_buf: DVector<f64>,
}

impl LinearObserver {
    /// Builds an observer of `model` (single input, all its outputs) with gain `l`
    /// (states × outputs), starting at ẑ = 0.
    pub fn new(
        model: &DiscreteModel,
        l: DMatrix<f64>,
        form: ObserverForm,
    ) -> Result<Self, ObserverError> {
        let n = model.ad.nrows();
        let p = model.outputs.c.nrows();
        if model.bd.ncols() != 1 {
            return Err(ObserverError::Dimension(format!(
                "{} inputs; one is supported",
                model.bd.ncols()
            )));
        }
        if l.shape() != (n, p) {
            return Err(ObserverError::Dimension(format!(
                "L is {}×{}, expected {n}×{p}",
                l.nrows(),
                l.ncols()
            )));
        }
        if l.iter().any(|x| !x.is_finite()) {
            return Err(ObserverError::Dimension("L has non-finite entries".into()));
        }
        Ok(Self {
            form,
            ad: model.ad.clone(),
            bd: model.bd.column(0).into_owned(),
            c: model.outputs.c.clone(),
            d: model.outputs.d.column(0).into_owned(),
            l,
            z: DVector::zeros(n),
            y_hat: DVector::zeros(p),
            residual: DVector::zeros(p),
            scratch: DVector::zeros(n),
            last_u: 0.0,
            switching: None,
            switch_buf: DVector::zeros(p),
        })
    }

    /// Adds the sliding-mode switching term (gain states × outputs).
    pub fn with_switching(mut self, switching: Switching) -> Result<Self, ObserverError> {
        let (n, p) = (self.z.len(), self.y_hat.len());
        if switching.gain.shape() != (n, p) || switching.gain.iter().any(|x| !x.is_finite()) {
            return Err(ObserverError::Dimension(format!(
                "K_s is {}×{}, expected a finite {n}×{p}",
                switching.gain.nrows(),
                switching.gain.ncols()
            )));
        }
        if let Some(b) = &switching.boundary_layer
            && (b.len() != p || b.iter().any(|w| !(w.is_finite() && *w > 0.0)))
        {
            return Err(ObserverError::Dimension(format!(
                "boundary layer needs {p} positive widths"
            )));
        }
        self.switching = Some(switching);
        Ok(self)
    }

    /// The form.
    pub fn form(&self) -> ObserverForm {
        self.form
    }

    /// The gain L.
    pub fn gain(&self) -> &DMatrix<f64> {
        &self.l
    }

    /// Replaces the gain L in place (same shape, finite), keeping the estimate; e.g. a gain
    /// with a zero column when a sensor is excluded. Allocation-free.
    pub fn set_gain(&mut self, l: &DMatrix<f64>) -> Result<(), ObserverError> {
        if l.shape() != self.l.shape() || l.iter().any(|x| !x.is_finite()) {
            return Err(ObserverError::Dimension(format!(
                "L is {}×{}, expected a finite {}×{}",
                l.nrows(),
                l.ncols(),
                self.l.nrows(),
                self.l.ncols()
            )));
        }
        self.l.copy_from(l);
        Ok(())
    }

    /// Replaces the model and gain in place (same shapes, finite), keeping the estimate: a
    /// model scheduled on a measured parameter (`estimate::scheduled`). Allocation-free.
    pub fn set_model(
        &mut self,
        model: &DiscreteModel,
        l: &DMatrix<f64>,
    ) -> Result<(), ObserverError> {
        let (c, d) = (&model.outputs.c, &model.outputs.d);
        let same = model.ad.shape() == self.ad.shape()
            && model.bd.shape() == (self.bd.len(), 1)
            && c.shape() == self.c.shape()
            && d.shape() == (self.d.len(), 1)
            && l.shape() == self.l.shape();
        let finite = [&model.ad, &model.bd, c, d, l]
            .iter()
            .all(|m| m.iter().all(|x| x.is_finite()));
        if !(same && finite) {
            return Err(ObserverError::Dimension(
                "a scheduled model must keep the observer's shapes and be finite".into(),
            ));
        }
        self.ad.copy_from(&model.ad);
        self.bd.copy_from(&model.bd.column(0));
        self.c.copy_from(c);
        self.d.copy_from(&d.column(0));
        self.l.copy_from(l);
        Ok(())
    }

    /// Current state estimate.
    pub fn state(&self) -> &DVector<f64> {
        &self.z
    }

    /// Output predicted for the last sample (C·z̄ + D·u).
    pub fn predicted_output(&self) -> &DVector<f64> {
        &self.y_hat
    }

    /// Residual y − ŷ of the last sample.
    pub fn residual(&self) -> &DVector<f64> {
        &self.residual
    }

    /// The estimate of the next sample's state before its measurement, ẑ(k+1|k), into `out`
    /// (allocation-free): Ad·ẑ + Bd·u for the current form, the state itself for the
    /// prediction form.
    pub fn predict(&self, out: &mut DVector<f64>) {
        match self.form {
            ObserverForm::Current => {
                out.gemv(1.0, &self.ad, &self.z, 0.0);
                out.axpy(self.last_u, &self.bd, 1.0);
            }
            ObserverForm::Prediction => out.copy_from(&self.z),
        }
    }

    /// Sets the estimate (and the input held before the next sample).
    pub fn reset(&mut self, z0: &DVector<f64>, u_prev: f64) -> Result<(), ObserverError> {
        if z0.len() != self.z.len() {
            return Err(ObserverError::Dimension(format!(
                "state has {} entries, expected {}",
                z0.len(),
                self.z.len()
            )));
        }
        self.z.copy_from(z0);
        self.last_u = u_prev;
        Ok(())
    }

    /// Advances one sample on input u(k) without a measurement (a reading that could not be
    /// used): ẑ(k) = z̄(k), the open-loop prediction; the residual is zero (nothing was
    /// compared) and the switching term off. Allocation-free.
    pub fn coast(&mut self, u: f64) {
        let held = match self.form {
            ObserverForm::Current => self.last_u,
            ObserverForm::Prediction => u,
        };
        self.scratch.gemv(1.0, &self.ad, &self.z, 0.0);
        self.scratch.axpy(held, &self.bd, 1.0);
        self.z.copy_from(&self.scratch);
        self.y_hat.gemv(1.0, &self.c, &self.z, 0.0);
        self.y_hat.axpy(u, &self.d, 1.0);
        self.residual.fill(0.0);
        self.last_u = u;
    }

    /// Processes input u(k) and measurement y(k) in place; allocation-free.
    pub fn step(&mut self, u: f64, y: &[f64]) -> Result<(), ObserverError> {
        check_sample(u, y, self.y_hat.len())?;
        if self.form == ObserverForm::Current {
            // z̄[k] = Ad·ẑ[k−1] + Bd·u[k−1]
            self.scratch.gemv(1.0, &self.ad, &self.z, 0.0);
            self.scratch.axpy(self.last_u, &self.bd, 1.0);
            self.z.copy_from(&self.scratch);
        }
        // ŷ = C·z̄ + D·u; r = y − ŷ
        self.y_hat.gemv(1.0, &self.c, &self.z, 0.0);
        self.y_hat.axpy(u, &self.d, 1.0);
        for (r, (yv, yh)) in self
            .residual
            .iter_mut()
            .zip(y.iter().zip(self.y_hat.iter()))
        {
            *r = yv - yh;
        }
        match self.form {
            ObserverForm::Current => {
                // ẑ[k] = z̄[k] + L·r
                self.z.gemv(1.0, &self.l, &self.residual, 1.0);
            }
            ObserverForm::Prediction => {
                // ẑ[k+1] = Ad·ẑ[k] + Bd·u[k] + L·r
                self.scratch.gemv(1.0, &self.ad, &self.z, 0.0);
                self.scratch.axpy(u, &self.bd, 1.0);
                self.scratch.gemv(1.0, &self.l, &self.residual, 1.0);
                self.z.copy_from(&self.scratch);
            }
        }
        if let Some(sw) = &self.switching {
            // + K_s·sgn(r), or K_s·sat(r/φ) inside the boundary layer (eq. 267).
            for (i, (s, r)) in self
                .switch_buf
                .iter_mut()
                .zip(self.residual.iter())
                .enumerate()
            {
                *s = match &sw.boundary_layer {
                    Some(phi) => (r / phi[i]).clamp(-1.0, 1.0),
                    None => r.signum() * f64::from(u8::from(*r != 0.0)),
                };
            }
            self.z.gemv(1.0, &sw.gain, &self.switch_buf, 1.0);
        }
        self.last_u = u;
        Ok(())
    }
}

impl StateObserver for LinearObserver {
    fn step(&mut self, u: f64, y: &[f64]) -> Result<(), ObserverError> {
        LinearObserver::step(self, u, y)
    }

    fn state(&self) -> &DVector<f64> {
        &self.z
    }

    fn predicted_output(&self) -> &DVector<f64> {
        &self.y_hat
    }

    fn residual(&self) -> &DVector<f64> {
        &self.residual
    }

    fn predict(&self, out: &mut DVector<f64>) {
        LinearObserver::predict(self, out)
    }
}
