//! Lyapunov and Stein (discrete Lyapunov) equations by the Bartels–Stewart method.
//!
//! - continuous: AᵀX + XA + Q = 0 (the observability gramian with Q = CᵀC, thesis §4.3);
//! - discrete (Stein): AᵀXA − X + Q = 0 (eq. 155: the steady-state discrete gramian).
//!
//! A is reduced once to real Schur form A = U·T·Uᵀ (T quasi-upper-triangular, 1×1 and 2×2
//! diagonal blocks); the transformed equation is solved block by block, each block a
//! Sylvester equation of size ≤ 2×2 solved through its 4×4 Kronecker form (Bartels &
//! Stewart 1972; Kitagawa 1977 for the Stein case). `LyapunovSolver` keeps the Schur form,
//! so many right-hand sides (a sensor sweep, a genetic search) cost O(n³) each without
//! refactoring A. Every solution comes with its relative residual.
//!
//! The equations are singular when λ_i + λ_j = 0 (continuous) or λ_i·λ_j = 1 (discrete) for
//! eigenvalues of A; the solver reports that instead of returning garbage. Deciding whether
//! a gramian exists (stability) is the caller's job (`analysis::gramian`).

use nalgebra::{DMatrix, Matrix4, Vector4};
use thiserror::Error;

/// Why a matrix equation could not be solved.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum LinalgError {
    /// Shapes do not fit.
    #[error("dimension mismatch: {0}")]
    Dimension(String),
    /// The equation has no unique solution (eigenvalue condition violated).
    #[error("the {equation} equation is singular: {reason}")]
    Singular {
        /// Which equation.
        equation: &'static str,
        /// Which eigenvalue condition failed.
        reason: String,
    },
    /// An input or the result is not finite.
    #[error("non-finite values in {0}")]
    NotFinite(&'static str),
    /// An iterative decomposition did not converge.
    #[error("{0} did not converge")]
    NoConvergence(&'static str),
}

/// Which equation a solver handles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LyapunovKind {
    /// AᵀX + XA + Q = 0.
    Continuous,
    /// AᵀXA − X + Q = 0.
    Discrete,
}

/// A solution and its relative residual ‖R‖_F / (‖A‖²‖X‖ or 2‖A‖‖X‖, + ‖Q‖).
#[derive(Debug, Clone, PartialEq)]
pub struct LyapunovSolution {
    /// X (symmetric when Q is).
    pub x: DMatrix<f64>,
    /// Relative residual.
    pub residual: f64,
}

/// A = U·T·Uᵀ with T quasi-upper-triangular, and T's diagonal blocks.
pub(crate) struct RealSchur {
    pub u: DMatrix<f64>,
    pub t: DMatrix<f64>,
    /// (start, size) of each diagonal block of T: 1 for a real eigenvalue, 2 for a complex
    /// pair.
    pub blocks: Vec<(usize, usize)>,
}

impl RealSchur {
    /// The real Schur form of the square, finite `a`.
    pub fn new(a: &DMatrix<f64>) -> Result<Self, LinalgError> {
        if !a.is_square() {
            return Err(LinalgError::Dimension(format!(
                "A is {}×{}, not square",
                a.nrows(),
                a.ncols()
            )));
        }
        if a.iter().any(|x| !x.is_finite()) {
            return Err(LinalgError::NotFinite("A"));
        }
        let schur = nalgebra::Schur::try_new(a.clone(), f64::EPSILON, MAX_SCHUR_ITERATIONS)
            .ok_or(LinalgError::NoConvergence("real Schur decomposition"))?;
        let (u, t) = schur.unpack();
        let n = a.nrows();
        let mut blocks = Vec::new();
        let mut i = 0;
        while i < n {
            let two = i + 1 < n && {
                let sub = t[(i + 1, i)].abs();
                sub > f64::EPSILON
                    * (t[(i, i)].abs() + t[(i + 1, i + 1)].abs()).max(f64::MIN_POSITIVE)
            };
            let size = if two { 2 } else { 1 };
            blocks.push((i, size));
            i += size;
        }
        Ok(Self { u, t, blocks })
    }
}

/// A Lyapunov/Stein solver for a fixed A (Schur form computed once).
#[derive(Debug, Clone)]
pub struct LyapunovSolver {
    kind: LyapunovKind,
    a: DMatrix<f64>,
    u: DMatrix<f64>,
    t: DMatrix<f64>,
    /// (start, size) of each diagonal block of T.
    blocks: Vec<(usize, usize)>,
}

const MAX_SCHUR_ITERATIONS: usize = 10_000;

impl LyapunovSolver {
    /// Prepares to solve equations of `kind` for the square matrix `a`.
    pub fn new(kind: LyapunovKind, a: &DMatrix<f64>) -> Result<Self, LinalgError> {
        let RealSchur { u, t, blocks } = RealSchur::new(a)?;
        Ok(Self {
            kind,
            a: a.clone(),
            u,
            t,
            blocks,
        })
    }

    /// The equation kind.
    pub fn kind(&self) -> LyapunovKind {
        self.kind
    }

    /// Solves for X given Q (n × n).
    pub fn solve(&self, q: &DMatrix<f64>) -> Result<LyapunovSolution, LinalgError> {
        let n = self.a.nrows();
        if q.shape() != (n, n) {
            return Err(LinalgError::Dimension(format!(
                "Q is {}×{}, A is {n}×{n}",
                q.nrows(),
                q.ncols()
            )));
        }
        if q.iter().any(|x| !x.is_finite()) {
            return Err(LinalgError::NotFinite("Q"));
        }
        let f = self.u.transpose() * q * &self.u;
        let y = match self.kind {
            LyapunovKind::Continuous => self.solve_continuous_schur(&f)?,
            LyapunovKind::Discrete => self.solve_discrete_schur(&f)?,
        };
        let mut x = &self.u * y * self.u.transpose();
        if (q - q.transpose()).norm() <= 1e-14 * q.norm() {
            x = (&x + x.transpose()) * 0.5;
        }
        if x.iter().any(|v| !v.is_finite()) {
            return Err(LinalgError::NotFinite("solution X"));
        }
        let residual = self.residual(&x, q);
        Ok(LyapunovSolution { x, residual })
    }

    /// Relative residual of a candidate X.
    pub fn residual(&self, x: &DMatrix<f64>, q: &DMatrix<f64>) -> f64 {
        let a = &self.a;
        let (r, scale) = match self.kind {
            LyapunovKind::Continuous => (
                a.transpose() * x + x * a + q,
                2.0 * a.norm() * x.norm() + q.norm(),
            ),
            LyapunovKind::Discrete => (
                a.transpose() * x * a - x + q,
                a.norm().powi(2) * x.norm() + x.norm() + q.norm(),
            ),
        };
        if scale == 0.0 { 0.0 } else { r.norm() / scale }
    }

    /// Tᵀ Y + Y T + F = 0, block rows i ascending, block columns j ascending.
    fn solve_continuous_schur(&self, f: &DMatrix<f64>) -> Result<DMatrix<f64>, LinalgError> {
        let n = f.nrows();
        let t = &self.t;
        let mut y = DMatrix::<f64>::zeros(n, n);
        for &(ri, si) in &self.blocks {
            for &(cj, sj) in &self.blocks {
                // rhs = −F_ij − Σ_{k<i} T_kiᵀ Y_kj − Σ_{l<j} Y_il T_lj
                let mut rhs = -f.view((ri, cj), (si, sj)).into_owned();
                if ri > 0 {
                    rhs -= t.view((0, ri), (ri, si)).transpose() * y.view((0, cj), (ri, sj));
                }
                if cj > 0 {
                    rhs -= y.view((ri, 0), (si, cj)) * t.view((0, cj), (cj, sj));
                }
                let tii = t.view((ri, ri), (si, si)).into_owned();
                let tjj = t.view((cj, cj), (sj, sj)).into_owned();
                // (I ⊗ T_iiᵀ + T_jjᵀ ⊗ I) vec(Y) = vec(rhs)
                let k = kron_sum(&tii.transpose(), &tjj);
                let sol = solve_small(
                    &k,
                    &rhs,
                    "continuous Lyapunov",
                    "λ_i + λ_j ≈ 0 (a rigid-body, marginally stable or mirrored pair of poles)",
                )?;
                y.view_mut((ri, cj), (si, sj)).copy_from(&sol);
            }
        }
        Ok(y)
    }

    /// Tᵀ Y T − Y + F = 0.
    fn solve_discrete_schur(&self, f: &DMatrix<f64>) -> Result<DMatrix<f64>, LinalgError> {
        let n = f.nrows();
        let t = &self.t;
        let mut y = DMatrix::<f64>::zeros(n, n);
        // yt = Y·T for finished block rows.
        let mut yt = DMatrix::<f64>::zeros(n, n);
        for &(ri, si) in &self.blocks {
            for &(cj, sj) in &self.blocks {
                // rhs = −F_ij − Σ_{k<i} T_kiᵀ (Y T)_kj − T_iiᵀ Σ_{l<j} Y_il T_lj
                let mut rhs = -f.view((ri, cj), (si, sj)).into_owned();
                if ri > 0 {
                    rhs -= t.view((0, ri), (ri, si)).transpose() * yt.view((0, cj), (ri, sj));
                }
                let tii = t.view((ri, ri), (si, si)).into_owned();
                if cj > 0 {
                    let partial = y.view((ri, 0), (si, cj)) * t.view((0, cj), (cj, sj));
                    rhs -= tii.transpose() * partial;
                }
                let tjj = t.view((cj, cj), (sj, sj)).into_owned();
                // (T_jjᵀ ⊗ T_iiᵀ − I) vec(Y) = vec(rhs)
                let mut k = kron(&tjj.transpose(), &tii.transpose());
                for d in 0..k.nrows() {
                    k[(d, d)] -= 1.0;
                }
                let sol = solve_small(
                    &k,
                    &rhs,
                    "Stein (discrete Lyapunov)",
                    "λ_i·λ_j ≈ 1 (a pole on or mirrored about the unit circle)",
                )?;
                y.view_mut((ri, cj), (si, sj)).copy_from(&sol);
            }
            // Row block i is complete: (Y T)_i,: = Y_i,: T.
            let row = y.view((ri, 0), (si, n)) * t;
            yt.view_mut((ri, 0), (si, n)).copy_from(&row);
        }
        Ok(y)
    }
}

/// I ⊗ A + Bᵀ ⊗ I for vec(AY + YB) (A is s_i×s_i, B is s_j×s_j).
fn kron_sum(a: &DMatrix<f64>, b: &DMatrix<f64>) -> DMatrix<f64> {
    let (si, sj) = (a.nrows(), b.nrows());
    let mut k = DMatrix::zeros(si * sj, si * sj);
    for p in 0..sj {
        for r in 0..si {
            for c in 0..si {
                k[(p * si + r, p * si + c)] += a[(r, c)];
            }
        }
    }
    for p in 0..sj {
        for q in 0..sj {
            for r in 0..si {
                k[(p * si + r, q * si + r)] += b[(q, p)];
            }
        }
    }
    k
}

/// Kronecker product A ⊗ B.
fn kron(a: &DMatrix<f64>, b: &DMatrix<f64>) -> DMatrix<f64> {
    let (ar, ac, br, bc) = (a.nrows(), a.ncols(), b.nrows(), b.ncols());
    let mut k = DMatrix::zeros(ar * br, ac * bc);
    for i in 0..ar {
        for j in 0..ac {
            k.view_mut((i * br, j * bc), (br, bc))
                .copy_from(&(b * a[(i, j)]));
        }
    }
    k
}

/// Solves K·vec(Y) = vec(R) for a block of at most 2×2 (K at most 4×4), column-major vec.
fn solve_small(
    k: &DMatrix<f64>,
    rhs: &DMatrix<f64>,
    equation: &'static str,
    reason: &str,
) -> Result<DMatrix<f64>, LinalgError> {
    let m = k.nrows();
    let mut k4 = Matrix4::<f64>::identity();
    let mut r4 = Vector4::<f64>::zeros();
    for i in 0..m {
        for j in 0..m {
            k4[(i, j)] = k[(i, j)];
        }
    }
    // column-major vec of rhs
    let (rr, rc) = rhs.shape();
    for c in 0..rc {
        for r in 0..rr {
            r4[c * rr + r] = rhs[(r, c)];
        }
    }
    let scale = k.amax().max(f64::MIN_POSITIVE);
    let lu = k4.full_piv_lu();
    let det = lu.determinant();
    if !det.is_finite() || det.abs() <= (1e-14 * scale).powi(m as i32) {
        return Err(LinalgError::Singular {
            equation,
            reason: reason.to_owned(),
        });
    }
    let x = lu.solve(&r4).ok_or_else(|| LinalgError::Singular {
        equation,
        reason: reason.to_owned(),
    })?;
    let mut out = DMatrix::zeros(rr, rc);
    for c in 0..rc {
        for r in 0..rr {
            out[(r, c)] = x[c * rr + r];
        }
    }
    Ok(out)
}

/// Solves AᵀX + XA + Q = 0 once.
pub fn lyapunov_continuous(
    a: &DMatrix<f64>,
    q: &DMatrix<f64>,
) -> Result<LyapunovSolution, LinalgError> {
    LyapunovSolver::new(LyapunovKind::Continuous, a)?.solve(q)
}

/// Solves AᵀXA − X + Q = 0 once.
pub fn stein(a: &DMatrix<f64>, q: &DMatrix<f64>) -> Result<LyapunovSolution, LinalgError> {
    LyapunovSolver::new(LyapunovKind::Discrete, a)?.solve(q)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Kronecker reference: vec(AᵀX + XA) = (I ⊗ Aᵀ + Aᵀ ⊗ I) vec X.
    fn kron_reference(kind: LyapunovKind, a: &DMatrix<f64>, q: &DMatrix<f64>) -> DMatrix<f64> {
        let n = a.nrows();
        let at = a.transpose();
        let id = DMatrix::identity(n, n);
        let k = match kind {
            LyapunovKind::Continuous => kron(&id, &at) + kron(&at, &id),
            LyapunovKind::Discrete => kron(&at, &at) - DMatrix::identity(n * n, n * n),
        };
        let rhs = DMatrix::from_column_slice(n * n, 1, (-q).as_slice());
        let x = k.lu().solve(&rhs).unwrap();
        DMatrix::from_column_slice(n, n, x.as_slice())
    }

    /// A deterministic pseudo-random matrix (LCG), entries in [−1, 1).
    fn pseudo_random(n: usize, seed: u64) -> DMatrix<f64> {
        let mut s = seed;
        DMatrix::from_fn(n, n, |_, _| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
    }

    fn stable_continuous(n: usize, seed: u64) -> DMatrix<f64> {
        // Shift a random matrix left of its spectral abscissa.
        let m = pseudo_random(n, seed);
        let shift = m
            .complex_eigenvalues()
            .iter()
            .map(|l| l.re)
            .fold(f64::MIN, f64::max)
            + 0.5;
        m - DMatrix::identity(n, n) * shift
    }

    #[test]
    fn continuous_matches_kronecker_and_has_tiny_residual() {
        for (n, seed) in [(1, 1), (2, 2), (3, 3), (6, 4), (9, 5), (12, 6)] {
            let a = stable_continuous(n, seed);
            let c = pseudo_random(n, seed + 100);
            let q = c.transpose() * &c;
            let sol = lyapunov_continuous(&a, &q).unwrap();
            assert!(sol.residual < 1e-13, "n = {n}: residual {}", sol.residual);
            let reference = kron_reference(LyapunovKind::Continuous, &a, &q);
            assert!(
                (&sol.x - &reference).norm() < 1e-9 * reference.norm(),
                "n = {n}"
            );
        }
    }

    #[test]
    fn stein_matches_kronecker_and_has_tiny_residual() {
        for (n, seed) in [(1, 7), (2, 8), (4, 9), (6, 10), (10, 11)] {
            let m = pseudo_random(n, seed);
            let rho = m
                .complex_eigenvalues()
                .iter()
                .map(|l| l.norm())
                .fold(0.0, f64::max);
            let a = m / (rho * 1.05);
            let q = DMatrix::identity(n, n);
            let sol = stein(&a, &q).unwrap();
            assert!(sol.residual < 1e-13, "n = {n}: residual {}", sol.residual);
            let reference = kron_reference(LyapunovKind::Discrete, &a, &q);
            assert!(
                (&sol.x - &reference).norm() < 1e-8 * reference.norm(),
                "n = {n}"
            );
        }
    }

    #[test]
    fn lightly_damped_oscillators_are_solved_accurately() {
        // ζ = 1e-3 at 400 rad/s next to a 30 rad/s mode: an ill-conditioned but valid case.
        let mut a = DMatrix::zeros(4, 4);
        for (i, (w, z)) in [(30.0, 0.02), (400.0, 1e-3)].iter().enumerate() {
            a[(i, i + 2)] = 1.0;
            a[(i + 2, i)] = -w * w;
            a[(i + 2, i + 2)] = -2.0 * z * w;
        }
        let c = DMatrix::from_row_slice(1, 4, &[1.0, 1.0, 0.0, 0.0]);
        let sol = lyapunov_continuous(&a, &(c.transpose() * &c)).unwrap();
        assert!(sol.residual < 1e-12, "{}", sol.residual);
        // Zero-order hold at 1 kHz, Stein: residual small too.
        let ad = crate::linalg::zoh(&a, &DMatrix::zeros(4, 1), 1e-3).0;
        let sol = stein(&ad, &(c.transpose() * &c)).unwrap();
        assert!(sol.residual < 1e-12, "{}", sol.residual);
    }

    #[test]
    fn singular_equations_are_reported() {
        // A rigid-body pole (λ = 0) makes AᵀX + XA + Q = 0 singular.
        let a = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 0.0, -1.0]);
        let e = lyapunov_continuous(&a, &DMatrix::identity(2, 2)).unwrap_err();
        assert!(matches!(e, LinalgError::Singular { .. }), "{e}");
        // λ = 1 in discrete time.
        let ad = DMatrix::from_row_slice(2, 2, &[1.0, 0.001, 0.0, 0.99]);
        let e = stein(&ad, &DMatrix::identity(2, 2)).unwrap_err();
        assert!(matches!(e, LinalgError::Singular { .. }), "{e}");
    }

    #[test]
    fn shapes_and_non_finite_input_are_rejected() {
        let a = DMatrix::from_row_slice(2, 3, &[0.0; 6]);
        assert!(matches!(
            LyapunovSolver::new(LyapunovKind::Continuous, &a),
            Err(LinalgError::Dimension(_))
        ));
        let a = DMatrix::from_row_slice(1, 1, &[f64::NAN]);
        assert!(matches!(
            LyapunovSolver::new(LyapunovKind::Continuous, &a),
            Err(LinalgError::NotFinite(_))
        ));
        let s = LyapunovSolver::new(LyapunovKind::Continuous, &DMatrix::from_element(1, 1, -1.0))
            .unwrap();
        assert!(matches!(
            s.solve(&DMatrix::zeros(2, 2)),
            Err(LinalgError::Dimension(_))
        ));
    }
}
