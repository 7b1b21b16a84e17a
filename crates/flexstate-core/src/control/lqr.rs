//! Discrete linear-quadratic regulators.
//!
//! State-weighted: minimise Σ zᵀQz + uᵀRu for z(k+1) = Ad·z(k) + Bd·u(k); K from the DARE,
//! u = −K·z.
//!
//! Output-weighted (§5.6, §6.8): penalise measured or computed outputs y = C·z + D·u (tip
//! acceleration, cart position) with weights W, plus an input weight R:
//! J = Σ yᵀWy + uᵀRu = zᵀ(CᵀWC)z + 2zᵀ(CᵀWD)u + uᵀ(R + DᵀWD)u. The cross term N = CᵀWD is
//! removed by the usual change of variables (Â = A − B·R̃⁻¹Nᵀ, Q̂ = Q − N·R̃⁻¹Nᵀ, with
//! R̃ = R + DᵀWD), and K = R̃⁻¹(BᵀXA + Nᵀ) … computed as K̂ + R̃⁻¹Nᵀ. An accelerometer's D ≠ 0
//! makes that cross term real, which is why it matters here.
//!
//! Every design reports the Riccati residual and the closed-loop eigenvalues of A − BK.

use nalgebra::{Complex, DMatrix};
use thiserror::Error;

use crate::linalg::{DareSolution, RiccatiError, dare};
use crate::model::{DiscreteModel, OutputRow};

/// Why a controller could not be designed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ControlError {
    /// The Riccati equation has no stabilising solution (the reason names which condition).
    #[error("LQR design failed: {0}")]
    Riccati(#[from] RiccatiError),
    /// Weights are negative, non-finite or of the wrong size.
    #[error("{field}: {reason}")]
    Invalid {
        /// Setting name.
        field: String,
        /// What is wrong.
        reason: String,
    },
}

/// One penalised output: y = c·z + d·u with weight `weight` on y².
#[derive(Debug, Clone, PartialEq)]
pub struct OutputPenalty {
    /// The output row.
    pub row: OutputRow,
    /// Weight on y² (≥ 0).
    pub weight: f64,
}

/// A designed regulator u = −K·z.
#[derive(Debug, Clone, PartialEq)]
pub struct Lqr {
    /// Gain K (inputs × states).
    pub gain: DMatrix<f64>,
    /// The Riccati solution (X, residual, iterations).
    pub riccati: DareSolution,
    /// Eigenvalues of Ad − Bd·K.
    pub closed_loop_eigenvalues: Vec<Complex<f64>>,
}

impl Lqr {
    /// State-weighted design: Q (n × n, PSD) on z, R (m × m, PD) on u.
    pub fn design(
        model: &DiscreteModel,
        q: &DMatrix<f64>,
        r: &DMatrix<f64>,
    ) -> Result<Self, ControlError> {
        let riccati = dare(&model.ad, &model.bd, q, r)?;
        Ok(Self::finish(model, riccati.gain.clone(), riccati))
    }

    /// Output-weighted design (see the module docs); `input_weight` > 0 on u².
    pub fn output_weighted(
        model: &DiscreteModel,
        penalties: &[OutputPenalty],
        input_weight: f64,
    ) -> Result<Self, ControlError> {
        let n = model.ad.nrows();
        if !(input_weight.is_finite() && input_weight > 0.0) {
            return Err(ControlError::Invalid {
                field: "lqr.input_weight".into(),
                reason: format!("{input_weight} must be a positive number"),
            });
        }
        let mut q = DMatrix::zeros(n, n);
        let mut nvec = DMatrix::zeros(n, 1);
        let mut r = input_weight;
        for (i, p) in penalties.iter().enumerate() {
            if !(p.weight.is_finite() && p.weight >= 0.0)
                || p.row.c.len() != n
                || !p.row.d.is_finite()
            {
                return Err(ControlError::Invalid {
                    field: format!("lqr.outputs[{i}]"),
                    reason: "weight must be ≥ 0 and the row must match the model".into(),
                });
            }
            let c = p.row.c.transpose();
            q += &c * c.transpose() * p.weight;
            nvec += &c * (p.weight * p.row.d);
            r += p.weight * p.row.d * p.row.d;
        }
        q = (&q + q.transpose()) * 0.5;
        // Remove the cross term: Â = A − B·Nᵀ/r, Q̂ = Q − N·Nᵀ/r.
        let a_hat = &model.ad - &model.bd * nvec.transpose() / r;
        let mut q_hat = &q - &nvec * nvec.transpose() / r;
        q_hat = (&q_hat + q_hat.transpose()) * 0.5;
        // Round-off can leave Q̂ a hair indefinite; it is PSD in exact arithmetic.
        let eig = q_hat.clone().symmetric_eigen();
        let floor = -1e-12 * q_hat.norm();
        if eig.eigenvalues.iter().any(|&l| l < floor) {
            return Err(ControlError::Invalid {
                field: "lqr.outputs".into(),
                reason: "the output penalty is not positive semidefinite".into(),
            });
        }
        let clipped = &eig.eigenvectors
            * DMatrix::from_diagonal(&eig.eigenvalues.map(|l| l.max(0.0)))
            * eig.eigenvectors.transpose();
        let rm = DMatrix::from_element(1, 1, r);
        let riccati = dare(&a_hat, &model.bd, &clipped, &rm)?;
        let gain = &riccati.gain + nvec.transpose() / r;
        Ok(Self::finish(model, gain, riccati))
    }

    fn finish(model: &DiscreteModel, gain: DMatrix<f64>, riccati: DareSolution) -> Self {
        let closed = &model.ad - &model.bd * &gain;
        Self {
            closed_loop_eigenvalues: closed.complex_eigenvalues().iter().copied().collect(),
            gain,
            riccati,
        }
    }

    /// Largest |λ| of the closed loop.
    pub fn closed_loop_radius(&self) -> f64 {
        self.closed_loop_eigenvalues
            .iter()
            .map(|l| l.norm())
            .fold(0.0, f64::max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::robot::tests::flashman_spec;
    use crate::model::{Measurement, ModalModel, Robot};

    fn flashman_1khz() -> (ModalModel, DiscreteModel) {
        let r = Robot::new(flashman_spec()).unwrap();
        let m = ModalModel::new(&r).unwrap();
        let d = DiscreteModel::new(&m, 1000.0, m.outputs(r.sensors())).unwrap();
        (m, d)
    }

    #[test]
    fn state_lqr_stabilises_and_satisfies_the_riccati_equation() {
        let (_, d) = flashman_1khz();
        let lqr = Lqr::design(
            &d,
            &DMatrix::identity(6, 6),
            &DMatrix::from_element(1, 1, 1e-6),
        )
        .unwrap();
        assert!(lqr.riccati.residual < 1e-9, "{}", lqr.riccati.residual);
        assert!(lqr.closed_loop_radius() < 1.0);
    }

    #[test]
    fn output_weighted_lqr_equals_the_expanded_state_weighting() {
        // J with y = Cz + Du expanded by hand (cross term included) must give the same K as the
        // design through the change of variables: check the optimality condition
        // (R̃ + BᵀXB)K = BᵀXA + Nᵀ, with X from the Riccati solution of the transformed problem.
        let (m, d) = flashman_1khz();
        let tip = OutputPenalty {
            row: m.output_row(Measurement::Acceleration, 0.42),
            weight: 1.0,
        };
        let cart = OutputPenalty {
            row: m.output_row(Measurement::Position, 0.0),
            weight: 1e6,
        };
        let lqr = Lqr::output_weighted(&d, &[tip.clone(), cart.clone()], 1e-2).unwrap();
        assert!(
            lqr.closed_loop_radius() < 1.0,
            "{}",
            lqr.closed_loop_radius()
        );
        let x = &lqr.riccati.x;
        let mut n = DMatrix::zeros(6, 1);
        let mut rt = 1e-2;
        for p in [&tip, &cart] {
            n += p.row.c.transpose() * (p.weight * p.row.d);
            rt += p.weight * p.row.d * p.row.d;
        }
        let lhs = (DMatrix::from_element(1, 1, rt) + d.bd.transpose() * x * &d.bd) * &lqr.gain;
        let rhs = d.bd.transpose() * x * &d.ad + n.transpose();
        assert!(
            (&lhs - &rhs).norm() < 1e-8 * rhs.norm(),
            "{}",
            (&lhs - &rhs).norm() / rhs.norm()
        );
    }

    #[test]
    fn bad_weights_are_refused() {
        let (m, d) = flashman_1khz();
        let p = OutputPenalty {
            row: m.output_row(Measurement::Position, 0.42),
            weight: -1.0,
        };
        assert!(
            Lqr::output_weighted(&d, &[p], 1.0)
                .unwrap_err()
                .to_string()
                .contains("lqr.outputs[0]")
        );
        assert!(
            Lqr::output_weighted(&d, &[], 0.0)
                .unwrap_err()
                .to_string()
                .contains("input_weight")
        );
    }
}
