//! Extended Kalman filter estimating the payload jointly with the state (thesis §5.3.2,
//! eq. 259–266): the classic single-filter alternative to a multiple-model bank.
//!
//! The state is ξ = [q, q̇, m] — the assumed-modes coordinates of `model::amm` (with the
//! basis of the filter's own robot description), their rates and the tip mass. The model is
//! nonlinear in m through M(m) = M₀ + m·β(L)β(L)ᵀ:
//!
//! ```text
//! q̈ = M(m)⁻¹·(Q·u − C·q̇ − K·q),   ṁ = 0 (+ a random walk of σ_m per √s)
//! ```
//!
//! Each sample the estimate is propagated by fourth-order Runge–Kutta with the previous
//! input held, the covariance by Φ = I + F·T + (F·T)²/2 with F the Jacobian at the last
//! estimate (∂q̈/∂m = −M⁻¹·β(L)β(L)ᵀ·q̈), then corrected with the measurements
//! (accelerometers y = β(y_s)ᵀq̈ with feedthrough, positions β(y_s)ᵀq, strain −v·β″(y_s)ᵀq)
//! and their Jacobian H. The mass estimate is kept in [0, 10·(link mass + nominal payload)].
//! `step` allocates nothing: every product runs on preallocated buffers.

use nalgebra::{DMatrix, DVector};

use super::kalman::{
    cholesky_in_place, cholesky_solve_in_place, covariance_update_in_place, gain_from_factor,
};
use super::observer::{ObserverError, StateObserver, check_sample};
use crate::linalg::dense::mul_into;
use crate::model::amm::{MechanicalModel, influence};
use crate::model::basis::ShapeFunctions;
use crate::model::{Measurement, ModelError, Robot};

/// Noise assumptions of the payload EKF.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EkfNoise {
    /// Input disturbance per sample (input unit).
    pub input_std: f64,
    /// Random walk of the tip mass, kg/√s.
    pub mass_std_per_sqrt_s: f64,
    /// Initial standard deviation of the tip mass, kg.
    pub initial_mass_std_kg: f64,
}

enum Row {
    Acceleration(DVector<f64>),
    Position(DVector<f64>),
    Strain(DVector<f64>),
}

/// The fixed parts of the model.
struct EkfModel {
    dof: usize,
    m0: DMatrix<f64>,
    b_tip: DVector<f64>,
    c: DMatrix<f64>,
    k: DMatrix<f64>,
    q_in: DVector<f64>,
    mass_max: f64,
}

/// Scratch for one evaluation of q̈.
struct Accel {
    mm: DMatrix<f64>,
    rhs: DVector<f64>,
    acc: DVector<f64>,
}

impl EkfModel {
    /// Factorises M(m) into `w.mm`; false if it is not positive definite.
    fn factor(&self, m: f64, w: &mut Accel) -> bool {
        let d = self.dof;
        for i in 0..d {
            for j in 0..d {
                w.mm[(i, j)] = self.m0[(i, j)] + m * self.b_tip[i] * self.b_tip[j];
            }
        }
        cholesky_in_place(&mut w.mm)
    }

    /// q̈ for state x and input u into `w.acc` (M(m) already factored in `w.mm`).
    fn accel(&self, x: &DVector<f64>, u: f64, w: &mut Accel) {
        let d = self.dof;
        for i in 0..d {
            let mut v = self.q_in[i] * u;
            for j in 0..d {
                v -= self.c[(i, j)] * x[d + j] + self.k[(i, j)] * x[j];
            }
            w.rhs[i] = v;
        }
        w.acc.copy_from(&w.rhs);
        cholesky_solve_in_place(&w.mm, &mut w.acc);
    }

    /// ξ̇ = [q̇, q̈, 0] into `out`.
    fn deriv(&self, x: &DVector<f64>, u: f64, w: &mut Accel, out: &mut DVector<f64>) {
        let d = self.dof;
        if self.factor(x[2 * d].clamp(0.0, self.mass_max), w) {
            self.accel(x, u, w);
        } else {
            w.acc.fill(0.0);
        }
        for i in 0..d {
            out[i] = x[d + i];
            out[d + i] = w.acc[i];
        }
        out[2 * d] = 0.0;
    }
}

/// The joint state-and-payload EKF.
pub struct PayloadEkf {
    model: EkfModel,
    w: Accel,
    dt: f64,
    rows: Vec<Row>,
    r: DMatrix<f64>,
    noise: EkfNoise,
    xi: DVector<f64>,
    p: DMatrix<f64>,
    last_u: f64,
    k1: DVector<f64>,
    k2: DVector<f64>,
    k3: DVector<f64>,
    k4: DVector<f64>,
    tmp_x: DVector<f64>,
    col: DVector<f64>,
    minv_k: DMatrix<f64>,
    minv_c: DMatrix<f64>,
    dadm: DVector<f64>,
    g: DVector<f64>,
    f: DMatrix<f64>,
    phi: DMatrix<f64>,
    phit: DMatrix<f64>,
    tmp_nn: DMatrix<f64>,
    h: DMatrix<f64>,
    ht: DMatrix<f64>,
    pht: DMatrix<f64>,
    s: DMatrix<f64>,
    gain: DMatrix<f64>,
    pcol: DVector<f64>,
    y_hat: DVector<f64>,
    residual: DVector<f64>,
}

impl std::fmt::Debug for PayloadEkf {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PayloadEkf")
            .field("payload_kg", &self.payload_kg())
            .field("payload_std_kg", &self.payload_std_kg())
            .finish_non_exhaustive()
    }
}

impl PayloadEkf {
    /// Builds the filter for `robot` (its payload is the initial guess, its sensors the
    /// outputs) sampled at `sample_rate_hz`, starting at rest at the static equilibrium of
    /// input `u0`.
    pub fn new(
        robot: &Robot,
        sample_rate_hz: f64,
        noise: EkfNoise,
        u0: f64,
    ) -> Result<Self, ModelError> {
        crate::model::discrete::check_sample_rate(sample_rate_hz)?;
        for (name, v) in [
            ("ekf.input_std", noise.input_std),
            ("ekf.mass_std_per_sqrt_s", noise.mass_std_per_sqrt_s),
            ("ekf.initial_mass_std_kg", noise.initial_mass_std_kg),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(ModelError::OutOfRange {
                    field: name.into(),
                    value: v,
                    allowed: "a finite value ≥ 0".into(),
                });
            }
        }
        if robot.sensors().is_empty() {
            return Err(ModelError::Inconsistent {
                field: "sensors".into(),
                reason: "the EKF needs at least one sensor".into(),
            });
        }
        let (basis, _) = ShapeFunctions::for_robot(robot)?;
        let mech = MechanicalModel::assemble(robot, &basis);
        let dof = mech.dof();
        let (b_tip, _, _) = influence(mech.rigid, &basis, robot.link().length_m);
        let m_nominal = robot.tip().mass_kg;
        let m0 = &mech.mass - &b_tip * b_tip.transpose() * m_nominal;
        let rows: Vec<Row> = robot
            .sensors()
            .iter()
            .map(|s| {
                let (v, _, curv) = influence(mech.rigid, &basis, s.location_m);
                match Measurement::from(s.kind) {
                    Measurement::Acceleration => Row::Acceleration(v),
                    Measurement::Position | Measurement::Velocity => Row::Position(v),
                    Measurement::Strain {
                        distance_from_neutral_axis_m,
                    } => Row::Strain(curv * -distance_from_neutral_axis_m),
                }
            })
            .collect();
        let p_out = rows.len();
        let r = DMatrix::from_diagonal(&DVector::from_iterator(
            p_out,
            robot
                .sensors()
                .iter()
                .map(|s| s.noise_density * s.noise_density * sample_rate_hz / 2.0),
        ));
        let q0 = mech
            .stiffness
            .clone()
            .lu()
            .solve(&(&mech.input * u0))
            .ok_or_else(|| {
                ModelError::Numerical("the EKF needs a drive stiffness (no rigid-body mode)".into())
            })?;
        let nx = 2 * dof + 1;
        let mut xi = DVector::zeros(nx);
        xi.rows_mut(0, dof).copy_from(&q0);
        xi[2 * dof] = m_nominal;
        let mut p = DMatrix::zeros(nx, nx);
        for i in 0..2 * dof {
            p[(i, i)] = 1e-12;
        }
        p[(2 * dof, 2 * dof)] = noise.initial_mass_std_kg.powi(2);
        Ok(Self {
            model: EkfModel {
                dof,
                m0,
                b_tip,
                c: mech.damping.clone(),
                k: mech.stiffness.clone(),
                q_in: mech.input.clone(),
                mass_max: 10.0 * (robot.link().mass_kg() + m_nominal),
            },
            w: Accel {
                mm: DMatrix::zeros(dof, dof),
                rhs: DVector::zeros(dof),
                acc: DVector::zeros(dof),
            },
            dt: 1.0 / sample_rate_hz,
            rows,
            r,
            noise,
            xi,
            p,
            last_u: u0,
            k1: DVector::zeros(nx),
            k2: DVector::zeros(nx),
            k3: DVector::zeros(nx),
            k4: DVector::zeros(nx),
            tmp_x: DVector::zeros(nx),
            col: DVector::zeros(dof),
            minv_k: DMatrix::zeros(dof, dof),
            minv_c: DMatrix::zeros(dof, dof),
            dadm: DVector::zeros(dof),
            g: DVector::zeros(dof),
            f: DMatrix::zeros(nx, nx),
            phi: DMatrix::zeros(nx, nx),
            phit: DMatrix::zeros(nx, nx),
            tmp_nn: DMatrix::zeros(nx, nx),
            h: DMatrix::zeros(p_out, nx),
            ht: DMatrix::zeros(nx, p_out),
            pht: DMatrix::zeros(nx, p_out),
            s: DMatrix::zeros(p_out, p_out),
            gain: DMatrix::zeros(nx, p_out),
            pcol: DVector::zeros(p_out),
            y_hat: DVector::zeros(p_out),
            residual: DVector::zeros(p_out),
        })
    }

    /// Current payload estimate, kg.
    pub fn payload_kg(&self) -> f64 {
        self.xi[2 * self.model.dof]
    }

    /// Standard deviation of the payload estimate, kg.
    pub fn payload_std_kg(&self) -> f64 {
        self.p[(2 * self.model.dof, 2 * self.model.dof)]
            .max(0.0)
            .sqrt()
    }

    /// Tip position of the estimate, m.
    pub fn tip_position_m(&self) -> f64 {
        self.model.b_tip.dot(&self.xi.rows(0, self.model.dof))
    }

    /// Linearisation at the current estimate: M⁻¹K, M⁻¹C, ∂q̈/∂m = −M⁻¹ββᵀq̈ and
    /// g = M⁻¹Q, for input u. Leaves q̈ in `w.acc`.
    fn linearise(&mut self, u: f64) {
        let d = self.model.dof;
        let m = self.xi[2 * d];
        if !self.model.factor(m, &mut self.w) {
            self.minv_k.fill(0.0);
            self.minv_c.fill(0.0);
            self.dadm.fill(0.0);
            self.g.fill(0.0);
            return;
        }
        for (target, source) in [
            (&mut self.minv_k, &self.model.k),
            (&mut self.minv_c, &self.model.c),
        ] {
            for j in 0..d {
                for i in 0..d {
                    self.col[i] = source[(i, j)];
                }
                cholesky_solve_in_place(&self.w.mm, &mut self.col);
                for i in 0..d {
                    target[(i, j)] = self.col[i];
                }
            }
        }
        self.g.copy_from(&self.model.q_in);
        cholesky_solve_in_place(&self.w.mm, &mut self.g);
        self.model.accel(&self.xi, u, &mut self.w);
        let bt_acc = self.model.b_tip.dot(&self.w.acc);
        self.dadm.copy_from(&self.model.b_tip);
        cholesky_solve_in_place(&self.w.mm, &mut self.dadm);
        self.dadm *= -bt_acc;
    }
}

impl StateObserver for PayloadEkf {
    fn step(&mut self, u: f64, y: &[f64]) -> Result<(), ObserverError> {
        check_sample(u, y, self.rows.len())?;
        let d = self.model.dof;
        let nx = 2 * d + 1;
        let h = self.dt;
        let u_prev = self.last_u;
        // Jacobian F at the last estimate and Φ = I + F·T + (F·T)²/2.
        self.linearise(u_prev);
        self.f.fill(0.0);
        for i in 0..d {
            self.f[(i, d + i)] = h;
            for j in 0..d {
                self.f[(d + i, j)] = -self.minv_k[(i, j)] * h;
                self.f[(d + i, d + j)] = -self.minv_c[(i, j)] * h;
            }
            self.f[(d + i, 2 * d)] = self.dadm[i] * h;
        }
        mul_into(&mut self.tmp_nn, &self.f, &self.f, 0.0);
        for i in 0..nx {
            for j in 0..nx {
                self.phi[(i, j)] =
                    f64::from(u8::from(i == j)) + self.f[(i, j)] + 0.5 * self.tmp_nn[(i, j)];
                self.phit[(j, i)] = self.phi[(i, j)];
            }
        }
        // Process noise: input disturbance through g (positions ½T², rates T), mass walk.
        let su2 = self.noise.input_std.powi(2);
        // State propagation (RK4, previous input held).
        let model = &self.model;
        model.deriv(&self.xi, u_prev, &mut self.w, &mut self.k1);
        self.tmp_x.copy_from(&self.xi);
        self.tmp_x.axpy(h / 2.0, &self.k1, 1.0);
        model.deriv(&self.tmp_x, u_prev, &mut self.w, &mut self.k2);
        self.tmp_x.copy_from(&self.xi);
        self.tmp_x.axpy(h / 2.0, &self.k2, 1.0);
        model.deriv(&self.tmp_x, u_prev, &mut self.w, &mut self.k3);
        self.tmp_x.copy_from(&self.xi);
        self.tmp_x.axpy(h, &self.k3, 1.0);
        model.deriv(&self.tmp_x, u_prev, &mut self.w, &mut self.k4);
        self.xi.axpy(h / 6.0, &self.k1, 1.0);
        self.xi.axpy(h / 3.0, &self.k2, 1.0);
        self.xi.axpy(h / 3.0, &self.k3, 1.0);
        self.xi.axpy(h / 6.0, &self.k4, 1.0);
        self.xi[2 * d] = self.xi[2 * d].clamp(0.0, model.mass_max);
        // P⁻ = Φ P Φᵀ + G σ_u² Gᵀ + σ_m² T.
        mul_into(&mut self.tmp_nn, &self.phi, &self.p, 0.0);
        mul_into(&mut self.p, &self.tmp_nn, &self.phit, 0.0);
        for i in 0..2 * d {
            let gi = if i < d {
                0.5 * h * h * self.g[i]
            } else {
                h * self.g[i - d]
            };
            for j in 0..2 * d {
                let gj = if j < d {
                    0.5 * h * h * self.g[j]
                } else {
                    h * self.g[j - d]
                };
                self.p[(i, j)] += su2 * gi * gj;
            }
        }
        self.p[(2 * d, 2 * d)] += self.noise.mass_std_per_sqrt_s.powi(2) * h;
        // Measurement model and Jacobian at the prediction, with the current input u.
        self.linearise(u);
        for (row, r) in self.rows.iter().enumerate() {
            for j in 0..nx {
                self.h[(row, j)] = 0.0;
            }
            match r {
                Row::Acceleration(b) => {
                    self.y_hat[row] = b.dot(&self.w.acc);
                    for j in 0..d {
                        let mut dk = 0.0;
                        let mut dc = 0.0;
                        for i in 0..d {
                            dk -= b[i] * self.minv_k[(i, j)];
                            dc -= b[i] * self.minv_c[(i, j)];
                        }
                        self.h[(row, j)] = dk;
                        self.h[(row, d + j)] = dc;
                    }
                    self.h[(row, 2 * d)] = b.dot(&self.dadm);
                }
                Row::Position(b) | Row::Strain(b) => {
                    self.y_hat[row] = b.dot(&self.xi.rows(0, d));
                    for j in 0..d {
                        self.h[(row, j)] = b[j];
                    }
                }
            }
            self.residual[row] = y[row] - self.y_hat[row];
        }
        for i in 0..self.h.nrows() {
            for j in 0..nx {
                self.ht[(j, i)] = self.h[(i, j)];
            }
        }
        mul_into(&mut self.pht, &self.p, &self.ht, 0.0);
        self.s.copy_from(&self.r);
        mul_into(&mut self.s, &self.h, &self.pht, 1.0);
        if !cholesky_in_place(&mut self.s) {
            return Err(ObserverError::Dimension(
                "innovation covariance lost definiteness".into(),
            ));
        }
        gain_from_factor(&self.pht, &self.s, &mut self.gain, &mut self.pcol);
        self.xi.gemv(1.0, &self.gain, &self.residual, 1.0);
        self.xi[2 * d] = self.xi[2 * d].clamp(0.0, self.model.mass_max);
        // P = P⁻ − L·(P⁻Hᵀ)ᵀ, symmetrised.
        covariance_update_in_place(&mut self.p, &self.gain, &self.pht);
        self.last_u = u;
        Ok(())
    }

    fn state(&self) -> &DVector<f64> {
        &self.xi
    }

    fn predicted_output(&self) -> &DVector<f64> {
        &self.y_hat
    }

    fn residual(&self) -> &DVector<f64> {
        &self.residual
    }

    fn predict(&self, out: &mut DVector<f64>) {
        // First-order prediction ξ + T·ξ̇ (the EKF is not used to feed the LQR).
        out.copy_from(&self.xi);
        let d = self.model.dof;
        for i in 0..d {
            out[i] += self.dt * self.xi[d + i];
        }
    }
}
