//! Observability gramians (thesis §4.3, §4.7).
//!
//! - continuous: AᵀW + WA = −CᵀC (what Appendix C's `gram(sys, 'o')` computes);
//! - steady-state discrete: AdᵀWAd − W = −CᵀC (eq. 155) at a sample rate;
//! - finite-horizon discrete: W_N = Σ_{i=0}^{N−1} Ad^{iT}CᵀCAd^i (eq. 153), which exists for
//!   any model, including rigid-body (torque-driven) and unstable ones; summed by doubling;
//! - stochastic weighting: CᵀR⁻¹C in place of CᵀC (eq. 170), R = diag of the sensors' noise
//!   variance. Math note: eq. (170) sums *inverse* powers of Ad because it runs the Kalman
//!   recursion backwards in time; that sum diverges for a stable plant as N → ∞. We weight
//!   the forward gramian by R⁻¹ instead — the noise-weighted information the thesis's
//!   argument is about, and the same for a single sensor up to scale.
//!
//! The infinite-horizon gramians exist only for strictly stable models; asked for one of a
//! model with a rigid-body or unstable pole, `GramianSolver::new` says so.
//! `GramianSolver` keeps the Schur form of A so that a sweep over sensor positions solves
//! one small triangular system per candidate.

use nalgebra::{DMatrix, DVector};

use super::error::{AnalysisError, Result};
use crate::linalg::{LyapunovKind, LyapunovSolver, zoh};
use crate::model::ModalModel;

/// Which gramian.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GramianKind {
    /// Continuous infinite-horizon gramian.
    Continuous,
    /// Steady-state discrete gramian at a sample rate (Hz).
    Discrete {
        /// Sample rate, Hz.
        sample_rate_hz: f64,
    },
    /// Discrete gramian over `samples` samples at a sample rate (Hz).
    FiniteHorizon {
        /// Sample rate, Hz.
        sample_rate_hz: f64,
        /// Number of samples N (terms of the sum).
        samples: usize,
    },
}

impl GramianKind {
    /// Short description for reports, e.g. `continuous` or `discrete at 1000 Hz`.
    pub fn describe(&self) -> String {
        match *self {
            GramianKind::Continuous => "continuous (AᵀW + WA = −CᵀC)".into(),
            GramianKind::Discrete { sample_rate_hz } => {
                format!("steady-state discrete at {sample_rate_hz} Hz (AdᵀWAd − W = −CᵀC)")
            }
            GramianKind::FiniteHorizon {
                sample_rate_hz,
                samples,
            } => format!("finite-horizon discrete, {samples} samples at {sample_rate_hz} Hz"),
        }
    }
}

/// A gramian and how well it satisfies its equation.
#[derive(Debug, Clone, PartialEq)]
pub struct Gramian {
    /// W (n × n, symmetric positive semidefinite).
    pub w: DMatrix<f64>,
    /// Relative residual of the Lyapunov/Stein equation (0 for the finite sum).
    pub residual: f64,
}

/// Solves gramians of one model for many output matrices.
#[derive(Debug, Clone)]
pub struct GramianSolver {
    kind: GramianKind,
    a: DMatrix<f64>,
    method: Method,
}

/// How the gramian is computed.
#[derive(Debug, Clone)]
enum Method {
    /// Solve the Lyapunov or Stein equation (infinite horizon).
    Equation(LyapunovSolver),
    /// Sum `samples` terms by doubling (finite horizon).
    FiniteSum {
        /// Number of terms.
        samples: usize,
    },
}

/// Largest finite horizon, samples.
pub const MAX_HORIZON_SAMPLES: usize = 100_000_000;

fn check_rate(sample_rate_hz: f64) -> Result<()> {
    if sample_rate_hz.is_finite() && (1.0..=1e6).contains(&sample_rate_hz) {
        Ok(())
    } else {
        Err(AnalysisError::invalid(
            "gramian.sample_rate_hz",
            format!("{sample_rate_hz} is out of range: allowed [1, 1e6] Hz"),
        ))
    }
}

impl GramianSolver {
    /// Prepares gramians of `kind` for the model; checks that the gramian exists.
    pub fn new(model: &ModalModel, kind: GramianKind) -> Result<Self> {
        Self::for_dynamics(model.a(), model.eigenvalues(), kind)
    }

    /// As [`GramianSolver::new`] for any continuous dynamics matrix `a_c` (a state-space
    /// robot's A), its eigenvalues computed here.
    pub fn for_matrix(a_c: &DMatrix<f64>, kind: GramianKind) -> Result<Self> {
        let eig: Vec<nalgebra::Complex<f64>> = a_c.complex_eigenvalues().iter().copied().collect();
        Self::for_dynamics(a_c, &eig, kind)
    }

    fn for_dynamics(
        a_c: &DMatrix<f64>,
        eig: &[nalgebra::Complex<f64>],
        kind: GramianKind,
    ) -> Result<Self> {
        let scale = eig.iter().map(|l| l.norm()).fold(0.0, f64::max).max(1.0);
        match kind {
            GramianKind::Continuous => {
                for l in eig {
                    if l.re >= -1e-12 * scale {
                        let what = if l.norm() <= 1e-9 * scale {
                            "rigid-body"
                        } else if l.re > 1e-12 * scale {
                            "unstable"
                        } else {
                            "marginally stable"
                        };
                        return Err(AnalysisError::no_gramian("continuous", what, *l));
                    }
                }
                Ok(Self {
                    kind,
                    a: a_c.clone(),
                    method: Method::Equation(LyapunovSolver::new(LyapunovKind::Continuous, a_c)?),
                })
            }
            GramianKind::Discrete { sample_rate_hz } => {
                check_rate(sample_rate_hz)?;
                let dt = 1.0 / sample_rate_hz;
                for l in eig {
                    // |e^{λT}| < 1 ⇔ Re λ < 0.
                    if l.re * dt >= -1e-12 {
                        let what = if l.norm() <= 1e-9 * scale {
                            "rigid-body"
                        } else if l.re * dt > 1e-12 {
                            "unstable"
                        } else {
                            "marginally stable"
                        };
                        return Err(AnalysisError::no_gramian("discrete", what, *l));
                    }
                }
                let ad = zoh(a_c, &DMatrix::zeros(a_c.nrows(), 1), dt).0;
                Ok(Self {
                    kind,
                    method: Method::Equation(LyapunovSolver::new(LyapunovKind::Discrete, &ad)?),
                    a: ad,
                })
            }
            GramianKind::FiniteHorizon {
                sample_rate_hz,
                samples,
            } => {
                check_rate(sample_rate_hz)?;
                if !(1..=MAX_HORIZON_SAMPLES).contains(&samples) {
                    return Err(AnalysisError::invalid(
                        "gramian.samples",
                        format!("{samples} is out of range: allowed 1..={MAX_HORIZON_SAMPLES}"),
                    ));
                }
                let ad = zoh(a_c, &DMatrix::zeros(a_c.nrows(), 1), 1.0 / sample_rate_hz).0;
                Ok(Self {
                    kind,
                    a: ad,
                    method: Method::FiniteSum { samples },
                })
            }
        }
    }

    /// The gramian kind.
    pub fn kind(&self) -> GramianKind {
        self.kind
    }

    /// The gramian for outputs C (p × n), optionally weighted by R⁻¹ = diag(`inv_noise_var`).
    pub fn gramian(
        &self,
        c: &DMatrix<f64>,
        inv_noise_var: Option<&DVector<f64>>,
    ) -> Result<Gramian> {
        let n = self.a.nrows();
        if c.ncols() != n {
            return Err(AnalysisError::invalid(
                "outputs",
                format!("C has {} columns, the model has {n} states", c.ncols()),
            ));
        }
        let q = match inv_noise_var {
            Some(r) => {
                if r.len() != c.nrows() {
                    return Err(AnalysisError::invalid(
                        "noise",
                        format!("{} noise weights for {} outputs", r.len(), c.nrows()),
                    ));
                }
                c.transpose() * DMatrix::from_diagonal(r) * c
            }
            None => c.transpose() * c,
        };
        match &self.method {
            Method::Equation(solver) => {
                let s = solver.solve(&q)?;
                Ok(Gramian {
                    w: s.x,
                    residual: s.residual,
                })
            }
            Method::FiniteSum { samples } => Ok(Gramian {
                w: finite_sum(&self.a, &q, *samples),
                residual: 0.0,
            }),
        }
    }
}

/// Σ_{i=0}^{count−1} (A^i)ᵀ Q A^i by binary doubling: O(log count) products.
fn finite_sum(a: &DMatrix<f64>, q: &DMatrix<f64>, count: usize) -> DMatrix<f64> {
    let n = a.nrows();
    let mut result = DMatrix::zeros(n, n);
    let mut offset = DMatrix::identity(n, n); // A^{terms already summed}
    let mut block = q.clone(); // Σ_{i<2^b} (A^i)ᵀ Q A^i
    let mut power = a.clone(); // A^{2^b}
    let mut remaining = count;
    while remaining > 0 {
        if remaining & 1 == 1 {
            result += offset.transpose() * &block * &offset;
            offset = &offset * &power;
        }
        remaining >>= 1;
        if remaining > 0 {
            block = &block + power.transpose() * &block * &power;
            power = &power * &power;
        }
    }
    (&result + result.transpose()) * 0.5
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::robot::tests::flashman_spec;
    use crate::model::{Measurement, Robot};

    fn flashman() -> ModalModel {
        let mut s = flashman_spec();
        s.link.structural_damping_s = 0.0005;
        ModalModel::new(&Robot::new(s).unwrap()).unwrap()
    }

    fn tip_accel(m: &ModalModel) -> DMatrix<f64> {
        let row = m.output_row(Measurement::Acceleration, 0.42);
        DMatrix::from_row_slice(1, m.state_dim(), row.c.as_slice())
    }

    #[test]
    fn continuous_and_discrete_gramians_satisfy_their_equations() {
        let m = flashman();
        let c = tip_accel(&m);
        let wc = GramianSolver::new(&m, GramianKind::Continuous)
            .unwrap()
            .gramian(&c, None)
            .unwrap();
        assert!(wc.residual < 1e-12, "{}", wc.residual);
        let wd = GramianSolver::new(
            &m,
            GramianKind::Discrete {
                sample_rate_hz: 1000.0,
            },
        )
        .unwrap()
        .gramian(&c, None)
        .unwrap();
        assert!(wd.residual < 1e-12, "{}", wd.residual);
        // Exact link between them: W_c = Σ_k Ad^{kT}·Q_d·Ad^k with Q_d = ∫₀ᵀ e^{Aᵀt}CᵀC e^{At}dt,
        // Q_d from Van Loan's block exponential exp([[−Aᵀ, CᵀC], [0, A]]·T).
        let n = 6;
        let t = 1e-3;
        let mut big = DMatrix::zeros(2 * n, 2 * n);
        big.view_mut((0, 0), (n, n))
            .copy_from(&(-m.a().transpose() * t));
        big.view_mut((0, n), (n, n))
            .copy_from(&(c.transpose() * &c * t));
        big.view_mut((n, n), (n, n)).copy_from(&(m.a() * t));
        let e = big.exp();
        let qd = e.view((n, n), (n, n)).transpose() * e.view((0, n), (n, n));
        let ad = e.view((n, n), (n, n)).into_owned();
        let via_stein = crate::linalg::stein(&ad, &((&qd + qd.transpose()) * 0.5))
            .unwrap()
            .x;
        assert!(
            (&via_stein - &wc.w).norm() < 1e-8 * wc.w.norm(),
            "{}",
            (&via_stein - &wc.w).norm() / wc.w.norm()
        );
        // And sampling fast, W_d ≈ fs·W_c on the slowly decaying states (1 %).
        for i in [0, 1, 3, 4] {
            let r = wd.w[(i, i)] / (1000.0 * wc.w[(i, i)]);
            assert!((r - 1.0).abs() < 0.01, "state {i}: ratio {r}");
        }
    }

    #[test]
    fn finite_horizon_converges_to_the_steady_state_gramian() {
        let m = flashman();
        let c = tip_accel(&m);
        let steady = GramianSolver::new(
            &m,
            GramianKind::Discrete {
                sample_rate_hz: 1000.0,
            },
        )
        .unwrap()
        .gramian(&c, None)
        .unwrap()
        .w;
        // Slowest decay: ζω ≈ 0.23 s⁻¹ → 200 s of samples leave e^{-92}.
        let long = GramianSolver::new(
            &m,
            GramianKind::FiniteHorizon {
                sample_rate_hz: 1000.0,
                samples: 200_000,
            },
        )
        .unwrap()
        .gramian(&c, None)
        .unwrap()
        .w;
        assert!((&long - &steady).norm() < 1e-9 * steady.norm());
        // And a short sum equals the explicit one.
        let ad = zoh(m.a(), &DMatrix::zeros(6, 1), 1e-3).0;
        let q = c.transpose() * &c;
        let mut explicit = DMatrix::zeros(6, 6);
        let mut p = DMatrix::identity(6, 6);
        for _ in 0..37 {
            explicit += p.transpose() * &q * &p;
            p = &p * &ad;
        }
        let fast = finite_sum(&ad, &q, 37);
        assert!((&fast - &explicit).norm() < 1e-12 * explicit.norm());
    }

    #[test]
    fn rigid_body_models_have_no_steady_state_gramian_but_a_finite_one() {
        let mut s = flashman_spec();
        s.drive = crate::model::DriveSpec::Rotary {
            hub_inertia_kg_m2: 0.05,
            joint_damping_n_m_s_rad: 0.1,
            input: crate::model::RotaryInput::Torque,
        };
        let m = ModalModel::new(&Robot::new(s).unwrap()).unwrap();
        let e = GramianSolver::new(&m, GramianKind::Continuous).unwrap_err();
        assert!(e.to_string().contains("rigid-body"), "{e}");
        let e = GramianSolver::new(
            &m,
            GramianKind::Discrete {
                sample_rate_hz: 1000.0,
            },
        )
        .unwrap_err();
        assert!(e.to_string().contains("finite-horizon"), "{e}");
        let fin = GramianSolver::new(
            &m,
            GramianKind::FiniteHorizon {
                sample_rate_hz: 1000.0,
                samples: 2000,
            },
        )
        .unwrap()
        .gramian(&tip_accel(&m), None)
        .unwrap();
        assert!(fin.w.iter().all(|x| x.is_finite()));
        assert!(
            fin.w
                .symmetric_eigenvalues()
                .iter()
                .all(|&l| l > -1e-9 * fin.w.norm())
        );
    }

    #[test]
    fn noise_weighting_scales_a_single_sensor_gramian() {
        let m = flashman();
        let c = tip_accel(&m);
        let s = GramianSolver::new(&m, GramianKind::Continuous).unwrap();
        let plain = s.gramian(&c, None).unwrap().w;
        let weighted = s
            .gramian(&c, Some(&DVector::from_element(1, 4.0)))
            .unwrap()
            .w;
        assert!(
            (weighted - plain * 4.0).norm() < 1e-9 * 4.0 * s.gramian(&c, None).unwrap().w.norm()
        );
        assert!(s.gramian(&c, Some(&DVector::from_element(2, 1.0))).is_err());
    }
}
