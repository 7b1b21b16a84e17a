//! The time-varying Kalman filter (thesis eq. 236–249): the covariance is propagated and the
//! gain recomputed every sample, so the filter converges from an initial covariance P₀ and
//! reaches the steady-state gain of `design::KalmanDesign` (a test checks that).
//!
//! ```text
//! z̄ = Ad·ẑ + Bd·u_prev,  M = Ad·P·Adᵀ + Q                  (eq. 237, 241)
//! S = C·M·Cᵀ + R,  L = M·Cᵀ·S⁻¹                            (eq. 249 with P = (M⁻¹ + CᵀR⁻¹C)⁻¹)
//! ẑ = z̄ + L·(y − C·z̄ − D·u),  P = M − L·S·Lᵀ              (eq. 242, 248)
//! ```
//!
//! Every matrix is preallocated; `step` allocates nothing (products by plain loops, S solved
//! by an in-place Cholesky factorisation) and refuses non-finite samples (keeping ẑ and P).

use nalgebra::{DMatrix, DVector};

use super::observer::{ObserverError, StateObserver};
use crate::linalg::dense::mul_into;
use crate::model::DiscreteModel;

/// A time-varying Kalman filter (current form).
#[derive(Debug, Clone)]
pub struct KalmanFilter {
    ad: DMatrix<f64>,
    adt: DMatrix<f64>,
    bd: DVector<f64>,
    c: DMatrix<f64>,
    ct: DMatrix<f64>,
    d: DVector<f64>,
    q: DMatrix<f64>,
    r: DMatrix<f64>,
    z: DVector<f64>,
    p: DMatrix<f64>,
    last_u: f64,
    // buffers
    zbar: DVector<f64>,
    m: DMatrix<f64>,
    tmp: DMatrix<f64>,
    mct: DMatrix<f64>,
    s: DMatrix<f64>,
    gain: DMatrix<f64>,
    y_hat: DVector<f64>,
    residual: DVector<f64>,
    col: DVector<f64>,
}

impl KalmanFilter {
    /// A filter for `model` with process noise Q (n × n), measurement noise R (p × p) and
    /// initial estimate ẑ₀ with covariance P₀.
    pub fn new(
        model: &DiscreteModel,
        q: DMatrix<f64>,
        r: DMatrix<f64>,
        z0: DVector<f64>,
        p0: DMatrix<f64>,
    ) -> Result<Self, ObserverError> {
        let n = model.ad.nrows();
        let p = model.outputs.c.nrows();
        if model.bd.ncols() != 1 {
            return Err(ObserverError::Dimension("one input is supported".into()));
        }
        if q.shape() != (n, n) || r.shape() != (p, p) || z0.len() != n || p0.shape() != (n, n) {
            return Err(ObserverError::Dimension(format!(
                "Q, P₀ must be {n}×{n}, R {p}×{p}, ẑ₀ {n}"
            )));
        }
        if r.clone().cholesky().is_none() {
            return Err(ObserverError::Dimension(
                "R must be symmetric positive definite".into(),
            ));
        }
        if [&q, &r, &p0]
            .iter()
            .any(|m| m.iter().any(|x| !x.is_finite()))
            || z0.iter().any(|x| !x.is_finite())
        {
            return Err(ObserverError::Dimension(
                "non-finite noise or initial values".into(),
            ));
        }
        Ok(Self {
            adt: model.ad.transpose(),
            ad: model.ad.clone(),
            bd: model.bd.column(0).into_owned(),
            ct: model.outputs.c.transpose(),
            c: model.outputs.c.clone(),
            d: model.outputs.d.column(0).into_owned(),
            q,
            r,
            z: z0,
            p: p0,
            last_u: 0.0,
            zbar: DVector::zeros(n),
            m: DMatrix::zeros(n, n),
            tmp: DMatrix::zeros(n, n),
            mct: DMatrix::zeros(n, p),
            s: DMatrix::zeros(p, p),
            gain: DMatrix::zeros(n, p),
            y_hat: DVector::zeros(p),
            residual: DVector::zeros(p),
            col: DVector::zeros(p),
        })
    }

    /// Error covariance P after the last measurement.
    pub fn covariance(&self) -> &DMatrix<f64> {
        &self.p
    }

    /// The gain used at the last step.
    pub fn gain(&self) -> &DMatrix<f64> {
        &self.gain
    }
}

/// Kalman gain L = PHᵀ·S⁻¹, row by row, from the Cholesky factor of S (`cholesky_in_place`);
/// `col` is scratch of the output count.
pub(crate) fn gain_from_factor(
    pht: &DMatrix<f64>,
    s_factor: &DMatrix<f64>,
    gain: &mut DMatrix<f64>,
    col: &mut DVector<f64>,
) {
    for i in 0..gain.nrows() {
        for j in 0..col.len() {
            col[j] = pht[(i, j)];
        }
        cholesky_solve_in_place(s_factor, col);
        for j in 0..col.len() {
            gain[(i, j)] = col[j];
        }
    }
}

/// P ← P − L·(PHᵀ)ᵀ (the a-priori P in `p` on entry), kept exactly symmetric.
pub(crate) fn covariance_update_in_place(
    p: &mut DMatrix<f64>,
    gain: &DMatrix<f64>,
    pht: &DMatrix<f64>,
) {
    let (n, m) = (p.nrows(), gain.ncols());
    for i in 0..n {
        for j in i..n {
            let mut a = p[(i, j)];
            let mut b = p[(j, i)];
            for k in 0..m {
                a -= gain[(i, k)] * pht[(j, k)];
                b -= gain[(j, k)] * pht[(i, k)];
            }
            let v = 0.5 * (a + b);
            p[(i, j)] = v;
            p[(j, i)] = v;
        }
    }
}

/// In-place Cholesky S = L·Lᵀ (lower triangle of `s` overwritten); false if not PD.
pub(crate) fn cholesky_in_place(s: &mut DMatrix<f64>) -> bool {
    let n = s.nrows();
    for j in 0..n {
        let mut d = s[(j, j)];
        for k in 0..j {
            d -= s[(j, k)] * s[(j, k)];
        }
        if !(d > 0.0 && d.is_finite()) {
            return false;
        }
        let d = d.sqrt();
        s[(j, j)] = d;
        for i in j + 1..n {
            let mut v = s[(i, j)];
            for k in 0..j {
                v -= s[(i, k)] * s[(j, k)];
            }
            s[(i, j)] = v / d;
        }
    }
    true
}

/// Solves L·Lᵀ·x = b in place (L from `cholesky_in_place`).
pub(crate) fn cholesky_solve_in_place(l: &DMatrix<f64>, b: &mut DVector<f64>) {
    let n = l.nrows();
    for i in 0..n {
        let mut v = b[i];
        for k in 0..i {
            v -= l[(i, k)] * b[k];
        }
        b[i] = v / l[(i, i)];
    }
    for i in (0..n).rev() {
        let mut v = b[i];
        for k in i + 1..n {
            v -= l[(k, i)] * b[k];
        }
        b[i] = v / l[(i, i)];
    }
}

impl StateObserver for KalmanFilter {
    fn step(&mut self, u: f64, y: &[f64]) -> Result<(), ObserverError> {
        super::observer::check_sample(u, y, self.y_hat.len())?;
        // Prediction.
        self.zbar.gemv(1.0, &self.ad, &self.z, 0.0);
        self.zbar.axpy(self.last_u, &self.bd, 1.0);
        mul_into(&mut self.tmp, &self.ad, &self.p, 0.0);
        self.m.copy_from(&self.q);
        mul_into(&mut self.m, &self.tmp, &self.adt, 1.0);
        // Innovation covariance and gain.
        mul_into(&mut self.mct, &self.m, &self.ct, 0.0);
        self.s.copy_from(&self.r);
        mul_into(&mut self.s, &self.c, &self.mct, 1.0);
        if !cholesky_in_place(&mut self.s) {
            return Err(ObserverError::Dimension(
                "innovation covariance lost definiteness".into(),
            ));
        }
        gain_from_factor(&self.mct, &self.s, &mut self.gain, &mut self.col);
        // Update.
        self.y_hat.gemv(1.0, &self.c, &self.zbar, 0.0);
        self.y_hat.axpy(u, &self.d, 1.0);
        for (r, (yv, yh)) in self
            .residual
            .iter_mut()
            .zip(y.iter().zip(self.y_hat.iter()))
        {
            *r = yv - yh;
        }
        self.z.copy_from(&self.zbar);
        self.z.gemv(1.0, &self.gain, &self.residual, 1.0);
        // P = M − L·(M·Cᵀ)ᵀ = M − L·S·Lᵀ, kept symmetric.
        self.p.copy_from(&self.m);
        covariance_update_in_place(&mut self.p, &self.gain, &self.mct);
        self.last_u = u;
        Ok(())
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
        out.gemv(1.0, &self.ad, &self.z, 0.0);
        out.axpy(self.last_u, &self.bd, 1.0);
    }
}
