//! The discrete algebraic Riccati equation (DARE)
//!
//! ```text
//! X = AᵀXA − AᵀXB (R + BᵀXB)⁻¹ BᵀXA + Q
//! ```
//!
//! solved by the structured doubling algorithm (SDA; Chu, Fan, Lin & Wang 2004), which
//! converges quadratically to the stabilising solution when (A, B) is stabilisable, (A, Q) is
//! detectable and R > 0, then polished by Newton (Hewer 1971) steps through the Stein solver
//! when its residual is above 1e-14. When the iteration does not deliver a stabilising
//! solution, those conditions are checked with PBH rank tests on the
//! eigenvalues of A outside the open unit disc, and the failing one is named. The solution
//! comes with its relative residual, the gain K = (R + BᵀXB)⁻¹BᵀXA and the closed-loop
//! spectral radius of A − BK. Used for discrete LQR (`control`) and, through duality, the
//! steady-state Kalman filter (`estimate`).
//!
//! The continuous ARE AᵀX + XA − XBR⁻¹BᵀX + Q = 0 is solved by Newton–Kleinman iteration
//! (each step a continuous Lyapunov solve), started from the gain of the DARE of a finely
//! sampled equivalent (which stabilises the continuous pair for a short enough sample).
//!
//! Deliberately not here: time-varying Riccati recursions (the Kalman filter steps its own
//! covariance).

use nalgebra::{Complex, DMatrix};

use super::dense::{lu_in_place, lu_solve_in_place, mul_into, mul_rt_into, mul_tr_into};
use super::lyapunov::LinalgError;

/// Why a DARE has no stabilising solution (or could not be solved).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RiccatiError {
    /// (A, B) is not stabilisable: a mode on or outside the unit circle cannot be moved.
    #[error(
        "(A, B) is not stabilisable: the mode at {re:.6} {sign} {im:.6}i (|λ| = {abs:.6}) is uncontrollable"
    )]
    NotStabilisable {
        /// Real part of the eigenvalue.
        re: f64,
        /// `+` or `−`.
        sign: char,
        /// |imaginary part|.
        im: f64,
        /// |λ|.
        abs: f64,
    },
    /// (A, Q) is not detectable: a mode on or outside the unit circle is not penalised/seen.
    #[error(
        "(A, Q) is not detectable: the mode at {re:.6} {sign} {im:.6}i (|λ| = {abs:.6}) is unobservable through Q"
    )]
    NotDetectable {
        /// Real part of the eigenvalue.
        re: f64,
        /// `+` or `−`.
        sign: char,
        /// |imaginary part|.
        im: f64,
        /// |λ|.
        abs: f64,
    },
    /// R is not symmetric positive definite, or shapes do not fit.
    #[error("invalid Riccati data: {0}")]
    Invalid(String),
    /// The doubling iteration did not converge.
    #[error("the doubling iteration did not converge in {0} steps")]
    NoConvergence(usize),
    /// A linear solve failed.
    #[error(transparent)]
    Linalg(#[from] LinalgError),
}

/// A stabilising DARE solution.
#[derive(Debug, Clone, PartialEq)]
pub struct DareSolution {
    /// X (symmetric positive semidefinite).
    pub x: DMatrix<f64>,
    /// K = (R + BᵀXB)⁻¹BᵀXA.
    pub gain: DMatrix<f64>,
    /// ‖residual‖_F / max(‖X‖_F, ‖Q‖_F).
    pub residual: f64,
    /// Spectral radius of A − BK (< 1).
    pub closed_loop_radius: f64,
    /// Doubling steps taken.
    pub iterations: usize,
}

const MAX_DOUBLING_STEPS: usize = 100;

fn signed(l: Complex<f64>) -> (f64, char, f64, f64) {
    (
        l.re,
        if l.im < 0.0 { '−' } else { '+' },
        l.im.abs(),
        l.norm(),
    )
}

/// PBH test: the first eigenvalue λ of A that `critical` selects (on or outside the
/// stability boundary) with rank [A − λI, M] < n (controllability side) or, with `transpose`,
/// rank [A − λI; M] < n (observability side).
fn pbh_fails(
    a: &DMatrix<f64>,
    m: &DMatrix<f64>,
    transpose: bool,
    critical: impl Fn(Complex<f64>) -> bool,
) -> Option<Complex<f64>> {
    let n = a.nrows();
    let scale = a.norm().max(m.norm()).max(1.0);
    for l in a.complex_eigenvalues().iter() {
        if !critical(*l) {
            continue;
        }
        let ac: DMatrix<Complex<f64>> =
            a.map(|x| Complex::new(x, 0.0)) - DMatrix::identity(n, n) * *l;
        let mc = m.map(|x| Complex::new(x, 0.0));
        let stacked = if transpose {
            let mut s = DMatrix::zeros(n + mc.nrows(), n);
            s.view_mut((0, 0), (n, n)).copy_from(&ac);
            s.view_mut((n, 0), (mc.nrows(), n)).copy_from(&mc);
            s
        } else {
            let mut s = DMatrix::zeros(n, n + mc.ncols());
            s.view_mut((0, 0), (n, n)).copy_from(&ac);
            s.view_mut((0, n), (n, mc.ncols())).copy_from(&mc);
            s
        };
        let smallest = stacked
            .singular_values()
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min);
        if smallest <= 1e-10 * scale {
            return Some(*l);
        }
    }
    None
}

/// Discrete critical eigenvalues: |λ| ≥ 1.
fn outside_unit_disc(l: Complex<f64>) -> bool {
    l.norm() >= 1.0 - 1e-10
}

/// Solves the DARE for (A, B, Q, R); see the module docs.
pub fn dare(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<DareSolution, RiccatiError> {
    let n = a.nrows();
    let m = b.ncols();
    if !a.is_square() || b.nrows() != n || q.shape() != (n, n) || r.shape() != (m, m) {
        return Err(RiccatiError::Invalid(format!(
            "A {}×{}, B {}×{}, Q {}×{}, R {}×{}",
            a.nrows(),
            a.ncols(),
            b.nrows(),
            b.ncols(),
            q.nrows(),
            q.ncols(),
            r.nrows(),
            r.ncols()
        )));
    }
    for (name, mat) in [("A", a), ("B", b), ("Q", q), ("R", r)] {
        if mat.iter().any(|x| !x.is_finite()) {
            return Err(RiccatiError::Invalid(format!(
                "{name} has non-finite entries"
            )));
        }
    }
    if (q - q.transpose()).norm() > 1e-12 * q.norm().max(1.0)
        || q.symmetric_eigenvalues()
            .iter()
            .any(|&l| l < -1e-12 * q.norm())
    {
        return Err(RiccatiError::Invalid(
            "Q must be symmetric positive semidefinite".into(),
        ));
    }
    let r_chol = r
        .clone()
        .cholesky()
        .ok_or_else(|| RiccatiError::Invalid("R must be symmetric positive definite".into()))?;
    // A stabilising solution proves the PBH conditions; they are tested (and the failing
    // mode named) only when the iteration does not deliver one.
    match solve_stabilising(a, b, q, r, &r_chol) {
        Ok(s) if s.closed_loop_radius < 1.0 => Ok(s),
        other => {
            if let Some(l) = pbh_fails(a, b, false, outside_unit_disc) {
                let (re, sign, im, abs) = signed(l);
                return Err(RiccatiError::NotStabilisable { re, sign, im, abs });
            }
            if let Some(l) = pbh_fails(a, q, true, outside_unit_disc) {
                let (re, sign, im, abs) = signed(l);
                return Err(RiccatiError::NotDetectable { re, sign, im, abs });
            }
            other
        }
    }
}

/// SDA followed by the Newton polish (data already validated).
fn solve_stabilising(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    r_chol: &nalgebra::Cholesky<f64, nalgebra::Dyn>,
) -> Result<DareSolution, RiccatiError> {
    let n = a.nrows();
    // SDA: A₀ = A, G₀ = B R⁻¹ Bᵀ, H₀ = Q.
    // Every buffer is allocated once; the iteration works in place (small dense kernels:
    // nalgebra's products and LU allocate per call, which dominated the solve).
    let mut ak = a.clone();
    let mut gk = b * r_chol.solve(&b.transpose());
    let mut hk = q.clone();
    let zeros = || DMatrix::<f64>::zeros(n, n);
    let (mut w, mut w_a, mut w_g, mut t) = (zeros(), zeros(), zeros(), zeros());
    let (mut a_next, mut g_next, mut h_next) = (zeros(), zeros(), zeros());
    let mut perm = vec![0usize; n];
    let singular = || LinalgError::Singular {
        equation: "doubling step",
        reason: "I + G·H is singular".into(),
    };
    let mut iterations = 0;
    loop {
        iterations += 1;
        if iterations > MAX_DOUBLING_STEPS {
            return Err(RiccatiError::NoConvergence(MAX_DOUBLING_STEPS));
        }
        // W = I + G_k·H_k; W⁻¹A_k and W⁻¹G_k from one factorisation.
        mul_into(&mut w, &gk, &hk, 0.0);
        for d in 0..n {
            w[(d, d)] += 1.0;
        }
        if !lu_in_place(&mut w, &mut perm) {
            return Err(singular().into());
        }
        w_a.copy_from(&ak);
        lu_solve_in_place(&w, &perm, &mut w_a);
        w_g.copy_from(&gk);
        lu_solve_in_place(&w, &perm, &mut w_g);
        // A_{k+1} = A_k·W⁻¹A_k; G_{k+1} = G_k + A_k·W⁻¹G_k·A_kᵀ; H_{k+1} = H_k + A_kᵀ·H_k·W⁻¹A_k.
        mul_into(&mut a_next, &ak, &w_a, 0.0);
        mul_into(&mut t, &ak, &w_g, 0.0);
        g_next.copy_from(&gk);
        mul_rt_into(&mut g_next, &t, &ak, 1.0);
        mul_into(&mut t, &hk, &w_a, 0.0);
        h_next.copy_from(&hk);
        mul_tr_into(&mut h_next, &ak, &t, 1.0);
        let mut change: f64 = 0.0;
        for i in 0..n {
            for j in 0..i {
                let g = 0.5 * (g_next[(i, j)] + g_next[(j, i)]);
                g_next[(i, j)] = g;
                g_next[(j, i)] = g;
                let h = 0.5 * (h_next[(i, j)] + h_next[(j, i)]);
                h_next[(i, j)] = h;
                h_next[(j, i)] = h;
            }
        }
        for (x, y) in h_next.iter().zip(hk.iter()) {
            change += (x - y) * (x - y);
        }
        if h_next.iter().any(|x| !x.is_finite()) {
            return Err(RiccatiError::NoConvergence(iterations));
        }
        let done = change.sqrt() <= 1e-14 * h_next.norm() || a_next.norm() <= f64::EPSILON;
        std::mem::swap(&mut ak, &mut a_next);
        std::mem::swap(&mut gk, &mut g_next);
        std::mem::swap(&mut hk, &mut h_next);
        if done {
            break;
        }
    }
    // Polish with Newton (Hewer) steps: X ← solution of the closed-loop Stein equation
    // X = (A − BK)ᵀX(A − BK) + Q + KᵀRK. Doubling leaves ~1e-9 relative error on badly
    // scaled problems (cheap control, lightly damped modes); one or two steps reach ~1e-14.
    let mut best = evaluate(a, b, q, r, hk)?;
    for _ in 0..3 {
        if best.2 <= 1e-14 {
            break;
        }
        let closed = a - b * &best.1;
        let rhs = q + best.1.transpose() * r * &best.1;
        let Ok(step) = super::lyapunov::stein(&closed, &((&rhs + rhs.transpose()) * 0.5)) else {
            break;
        };
        let candidate = evaluate(a, b, q, r, step.x)?;
        if candidate.2 < best.2 {
            best = candidate;
        } else {
            break;
        }
    }
    let (x, gain, residual) = best;
    let closed = a - b * &gain;
    let closed_loop_radius = closed
        .complex_eigenvalues()
        .iter()
        .map(|l| l.norm())
        .fold(0.0, f64::max);
    Ok(DareSolution {
        x,
        gain,
        residual,
        closed_loop_radius,
        iterations,
    })
}

/// A stabilising CARE solution.
#[derive(Debug, Clone, PartialEq)]
pub struct CareSolution {
    /// X (symmetric positive semidefinite).
    pub x: DMatrix<f64>,
    /// K = R⁻¹BᵀX.
    pub gain: DMatrix<f64>,
    /// ‖residual‖_F / (2‖A‖‖X‖ + ‖XBR⁻¹BᵀX‖ + ‖Q‖) (Frobenius norms).
    pub residual: f64,
    /// Largest real part of the eigenvalues of A − BK (< 0).
    pub closed_loop_abscissa: f64,
    /// Newton steps taken.
    pub iterations: usize,
}

/// Solves the CARE for (A, B, Q, R); see the module docs.
pub fn care(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<CareSolution, RiccatiError> {
    let n = a.nrows();
    let m = b.ncols();
    if !a.is_square() || b.nrows() != n || q.shape() != (n, n) || r.shape() != (m, m) {
        return Err(RiccatiError::Invalid(
            "shapes of A, B, Q, R do not fit".into(),
        ));
    }
    for (name, mat) in [("A", a), ("B", b), ("Q", q), ("R", r)] {
        if mat.iter().any(|x| !x.is_finite()) {
            return Err(RiccatiError::Invalid(format!(
                "{name} has non-finite entries"
            )));
        }
    }
    let r_chol = r
        .clone()
        .cholesky()
        .ok_or_else(|| RiccatiError::Invalid("R must be symmetric positive definite".into()))?;
    let scale = a.norm().max(1.0);
    let right_half_plane = |l: Complex<f64>| l.re >= -1e-10 * scale;
    if let Some(l) = pbh_fails(a, b, false, right_half_plane) {
        let (re, sign, im, abs) = signed(l);
        return Err(RiccatiError::NotStabilisable { re, sign, im, abs });
    }
    if let Some(l) = pbh_fails(a, q, true, right_half_plane) {
        let (re, sign, im, abs) = signed(l);
        return Err(RiccatiError::NotDetectable { re, sign, im, abs });
    }
    // Initial stabilising gain from a finely sampled DARE (Q·h, R·h): K_d → K_c as h → 0.
    let abscissa = |k: &DMatrix<f64>| {
        (a - b * k)
            .complex_eigenvalues()
            .iter()
            .map(|l| l.re)
            .fold(f64::NEG_INFINITY, f64::max)
    };
    let mut k = DMatrix::zeros(m, n);
    if abscissa(&k) >= 0.0 {
        let mut h = 0.1 / a.norm().max(1.0);
        let mut found = false;
        for _ in 0..8 {
            let (ad, bd) = super::zoh(a, b, h);
            if let Ok(d) = dare(&ad, &bd, &(q * h), &(r * h))
                && abscissa(&d.gain) < 0.0
            {
                k = d.gain;
                found = true;
                break;
            }
            h *= 0.1;
        }
        if !found {
            return Err(RiccatiError::NoConvergence(0));
        }
    }
    let mut x = DMatrix::zeros(n, n);
    let mut iterations = 0;
    for _ in 0..60 {
        iterations += 1;
        let acl = a - b * &k;
        let rhs = q + k.transpose() * r * &k;
        let next = super::lyapunov::lyapunov_continuous(&acl, &((&rhs + rhs.transpose()) * 0.5))?.x;
        let k_next = r_chol.solve(&(b.transpose() * &next));
        let change = (&next - &x).norm();
        x = next;
        k = k_next;
        if change <= 1e-13 * x.norm() {
            break;
        }
    }
    let quad = &x * b * r_chol.solve(&(b.transpose() * &x));
    let residual_m = a.transpose() * &x + &x * a - &quad + q;
    // Relative to the size of the equation's terms, as for the Lyapunov solver.
    let scale = 2.0 * a.norm() * x.norm() + quad.norm() + q.norm();
    let residual = residual_m.norm() / scale.max(f64::MIN_POSITIVE);
    let closed_loop_abscissa = abscissa(&k);
    Ok(CareSolution {
        x,
        gain: k,
        residual,
        closed_loop_abscissa,
        iterations,
    })
}

/// (X, K, relative residual) for a candidate X.
fn evaluate(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    x: DMatrix<f64>,
) -> Result<(DMatrix<f64>, DMatrix<f64>, f64), RiccatiError> {
    let x = (&x + x.transpose()) * 0.5;
    let btx = b.transpose() * &x;
    let s = r + &btx * b;
    let gain = s
        .cholesky()
        .map(|c| c.solve(&(&btx * a)))
        .ok_or_else(|| RiccatiError::Invalid("R + BᵀXB is not positive definite".into()))?;
    let residual_m = a.transpose() * &x * a - &x - a.transpose() * &x * b * &gain + q;
    let residual = residual_m.norm() / x.norm().max(q.norm()).max(f64::MIN_POSITIVE);
    Ok((x, gain, residual))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// X from the Riccati difference equation iterated to convergence: an independent
    /// (slow, linear-rate) reference.
    fn riccati_iteration(
        a: &DMatrix<f64>,
        b: &DMatrix<f64>,
        q: &DMatrix<f64>,
        r: &DMatrix<f64>,
    ) -> DMatrix<f64> {
        let mut x = q.clone();
        for _ in 0..200_000 {
            let s = r + b.transpose() * &x * b;
            let k = s.lu().solve(&(b.transpose() * &x * a)).unwrap();
            let next = a.transpose() * &x * a - a.transpose() * &x * b * k + q;
            if (&next - &x).norm() <= 1e-15 * next.norm() {
                return next;
            }
            x = next;
        }
        x
    }

    #[test]
    fn scalar_dare_has_the_closed_form_solution() {
        // a = 1.2, b = 1, q = 1, r = 1: x² − (a² + q·r − r)x ... solve x = a²x − a²x²/(1+x) + 1.
        let a = DMatrix::from_element(1, 1, 1.2);
        let b = DMatrix::from_element(1, 1, 1.0);
        let q = DMatrix::from_element(1, 1, 1.0);
        let r = DMatrix::from_element(1, 1, 1.0);
        let s = dare(&a, &b, &q, &r).unwrap();
        // x = a²x/(1+x) + 1  ⇒  x² − a²x − 1 = 0 (with r = 1): x = (a² + √(a⁴ + 4))/2.
        let exact = (1.44 + (1.44f64 * 1.44 + 4.0).sqrt()) / 2.0;
        assert!(
            (s.x[(0, 0)] - exact).abs() < 1e-13,
            "{} vs {exact}",
            s.x[(0, 0)]
        );
        assert!(s.closed_loop_radius < 1.0);
    }

    #[test]
    fn oscillator_dare_matches_the_riccati_iteration_with_small_residual() {
        // Two lightly damped modes sampled at 1 kHz.
        let mut ac = DMatrix::zeros(4, 4);
        for (i, (w, z)) in [(30.0, 0.02), (420.0, 0.01)].iter().enumerate() {
            ac[(i, i + 2)] = 1.0;
            ac[(i + 2, i)] = -w * w;
            ac[(i + 2, i + 2)] = -2.0 * z * w;
        }
        let bc = DMatrix::from_column_slice(4, 1, &[0.0, 0.0, 900.0, 4e4]);
        let (a, b) = crate::linalg::zoh(&ac, &bc, 1e-3);
        let q = DMatrix::identity(4, 4);
        let r = DMatrix::from_element(1, 1, 0.1);
        let s = dare(&a, &b, &q, &r).unwrap();
        assert!(s.residual < 1e-10, "{}", s.residual);
        let reference = riccati_iteration(&a, &b, &q, &r);
        assert!((&s.x - &reference).norm() < 1e-9 * reference.norm());
        assert!(s.closed_loop_radius < 1.0);
        assert!(s.iterations < 40, "{}", s.iterations);
    }

    #[test]
    fn unstabilisable_and_undetectable_pairs_are_named() {
        // An unstable mode (|λ| = 1.1) that B cannot reach.
        let a = DMatrix::from_row_slice(2, 2, &[1.1, 0.0, 0.0, 0.5]);
        let b = DMatrix::from_column_slice(2, 1, &[0.0, 1.0]);
        let e = dare(&a, &b, &DMatrix::identity(2, 2), &DMatrix::identity(1, 1)).unwrap_err();
        assert!(matches!(e, RiccatiError::NotStabilisable { .. }), "{e}");
        // The same mode reachable but not penalised: undetectable.
        let b = DMatrix::from_column_slice(2, 1, &[1.0, 1.0]);
        let q = DMatrix::from_row_slice(2, 2, &[0.0, 0.0, 0.0, 1.0]);
        let e = dare(&a, &b, &q, &DMatrix::identity(1, 1)).unwrap_err();
        assert!(matches!(e, RiccatiError::NotDetectable { .. }), "{e}");
        assert!(e.to_string().contains("1.100000"), "{e}");
    }

    #[test]
    fn scalar_care_has_the_closed_form_solution() {
        // a = 1 (unstable), b = 1, q = 1, r = 1: 2x − x² + 1 = 0 ⇒ x = 1 + √2.
        let one = DMatrix::from_element(1, 1, 1.0);
        let s = care(&one, &one, &one, &one).unwrap();
        assert!(
            (s.x[(0, 0)] - (1.0 + 2f64.sqrt())).abs() < 1e-12,
            "{}",
            s.x[(0, 0)]
        );
        assert!(s.closed_loop_abscissa < 0.0);
    }

    #[test]
    fn care_on_a_lightly_damped_oscillator_has_a_small_residual() {
        let a = DMatrix::from_row_slice(
            4,
            4,
            &[
                0.0, 0.0, 1.0, 0.0, //
                0.0, 0.0, 0.0, 1.0, //
                -900.0, 0.0, -0.6, 0.0, //
                0.0, -1.7e5, 0.0, -8.0,
            ],
        );
        let b = DMatrix::from_column_slice(4, 1, &[0.0, 0.0, 560.0, 4500.0]);
        let s = care(
            &a,
            &b,
            &DMatrix::identity(4, 4),
            &DMatrix::from_element(1, 1, 1e-4),
        )
        .unwrap();
        assert!(s.residual < 1e-9, "{}", s.residual);
        assert!(s.closed_loop_abscissa < 0.0);
        // An unstable, uncontrollable mode is named.
        let a2 = DMatrix::from_row_slice(2, 2, &[0.5, 0.0, 0.0, -1.0]);
        let b2 = DMatrix::from_column_slice(2, 1, &[0.0, 1.0]);
        assert!(matches!(
            care(&a2, &b2, &DMatrix::identity(2, 2), &DMatrix::identity(1, 1)),
            Err(RiccatiError::NotStabilisable { .. })
        ));
    }

    #[test]
    fn invalid_weights_are_refused() {
        let a = DMatrix::from_element(1, 1, 0.5);
        let b = DMatrix::from_element(1, 1, 1.0);
        let q = DMatrix::from_element(1, 1, 1.0);
        assert!(matches!(
            dare(&a, &b, &q, &DMatrix::from_element(1, 1, 0.0)),
            Err(RiccatiError::Invalid(_))
        ));
        assert!(matches!(
            dare(&a, &b, &DMatrix::from_element(1, 1, -1.0), &q),
            Err(RiccatiError::Invalid(_))
        ));
        assert!(matches!(
            dare(&a, &b, &q, &DMatrix::from_element(2, 2, 1.0)),
            Err(RiccatiError::Invalid(_))
        ));
    }
}
