//! What a gramian says about each state (thesis §4.3, eq. 157–161; §4.7, eq. 165).
//!
//! - per-state singular values by two rules:
//!   - `StateRule::Thesis`: for state i, the singular value whose singular vector has its
//!     largest component on i (Appendix C, `min(1 − |U(i,:)|)`). It jumps where singular
//!     values cross — the "discrete jumps" of Figure 23 and the σ₅ artefact of Table 5;
//!   - `StateRule::Physical`: the gramian's diagonal W_ii in modal coordinates (eq. 159,
//!     W ≈ Σ_z), the output energy an initial unit of state i produces; no jumps;
//! - observation quality Q = σ_min/σ_max = 1/cond(W) (eq. 161);
//! - the ellipsoid of detectability (eq. 157–158): singular values with their directions;
//! - the Ackermann observer gain for one output (eq. 165), whose size per state mirrors the
//!   singular values (Figure 39).

use nalgebra::{Complex, DMatrix, DVector, SymmetricEigen};

use super::error::{AnalysisError, Result};
use super::observability::observability_matrix;

/// How a singular value is attributed to a state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StateRule {
    /// Largest singular-vector component (Appendix C).
    Thesis,
    /// Gramian diagonal in modal coordinates (eq. 159).
    Physical,
}

/// Singular values (descending) and the unit directions of the ellipsoid of detectability.
#[derive(Debug, Clone, PartialEq)]
pub struct Ellipsoid {
    /// σ_1 ≥ σ_2 ≥ … (eigenvalues of the symmetric W).
    pub singular_values: Vec<f64>,
    /// Column k is the direction u_k of σ_k.
    pub directions: DMatrix<f64>,
}

const MAX_EIGEN_ITERATIONS: usize = 10_000;

/// The ellipsoid of detectability of W (eq. 157–158).
pub fn ellipsoid(w: &DMatrix<f64>) -> Ellipsoid {
    let sym = (w + w.transpose()) * 0.5;
    let n = sym.nrows();
    match SymmetricEigen::try_new(sym, f64::EPSILON, MAX_EIGEN_ITERATIONS) {
        Some(e) => {
            let mut order: Vec<usize> = (0..n).collect();
            order.sort_by(|&i, &j| e.eigenvalues[j].total_cmp(&e.eigenvalues[i]));
            let mut directions = DMatrix::zeros(n, n);
            for (k, &i) in order.iter().enumerate() {
                directions.set_column(k, &e.eigenvectors.column(i));
            }
            Ellipsoid {
                // A PSD gramian: tiny negative eigenvalues are round-off.
                singular_values: order.iter().map(|&i| e.eigenvalues[i].max(0.0)).collect(),
                directions,
            }
        }
        None => Ellipsoid {
            singular_values: vec![0.0; n],
            directions: DMatrix::identity(n, n),
        },
    }
}

/// Per-state singular values of W by `rule` (one per state).
pub fn state_singular_values(w: &DMatrix<f64>, rule: StateRule) -> Vec<f64> {
    match rule {
        StateRule::Physical => w.diagonal().iter().map(|x| x.max(0.0)).collect(),
        StateRule::Thesis => {
            let e = ellipsoid(w);
            (0..w.nrows())
                .map(|i| {
                    let k = (0..w.ncols())
                        .max_by(|&a, &b| {
                            e.directions[(i, a)]
                                .abs()
                                .total_cmp(&e.directions[(i, b)].abs())
                        })
                        .unwrap_or(0);
                    e.singular_values[k]
                })
                .collect()
        }
    }
}

/// Observation quality Q = σ_min/σ_max (eq. 161); 0 for a zero gramian.
pub fn observation_quality(w: &DMatrix<f64>) -> f64 {
    let e = ellipsoid(w);
    let max = e.singular_values.first().copied().unwrap_or(0.0);
    let min = e.singular_values.last().copied().unwrap_or(0.0);
    if max > 0.0 { min / max } else { 0.0 }
}

/// Observer gain L for one output by Ackermann's formula (eq. 165):
/// L = α(A)·O⁻¹·e_n with α the polynomial whose roots are `poles` (complex poles in
/// conjugate pairs). A − L·C then has exactly those eigenvalues.
pub fn ackermann_observer_gain(
    a: &DMatrix<f64>,
    c: &DMatrix<f64>,
    poles: &[Complex<f64>],
) -> Result<DVector<f64>> {
    let n = a.nrows();
    if c.nrows() != 1 || c.ncols() != n {
        return Err(AnalysisError::invalid(
            "outputs",
            "Ackermann's formula needs exactly one output",
        ));
    }
    if poles.len() != n {
        return Err(AnalysisError::invalid(
            "observer_poles",
            format!("{} poles given for {n} states", poles.len()),
        ));
    }
    // Characteristic polynomial coefficients, highest first: Π (s − p).
    let mut coeff = vec![Complex::new(1.0, 0.0)];
    for p in poles {
        let mut next = vec![Complex::new(0.0, 0.0); coeff.len() + 1];
        for (k, c) in coeff.iter().enumerate() {
            next[k] += c;
            next[k + 1] -= c * p;
        }
        coeff = next;
    }
    if coeff.iter().any(|c| c.im.abs() > 1e-9 * c.norm().max(1.0)) {
        return Err(AnalysisError::invalid(
            "observer_poles",
            "complex poles must come in conjugate pairs",
        ));
    }
    // α(A) by Horner.
    let mut alpha = DMatrix::<f64>::zeros(n, n);
    for c in &coeff {
        alpha = &alpha * a + DMatrix::identity(n, n) * c.re;
    }
    let o = observability_matrix(a, c);
    let mut en = DVector::zeros(n);
    en[n - 1] = 1.0;
    let x = o.full_piv_lu().solve(&en).ok_or_else(|| {
        AnalysisError::invalid("outputs", "the system is not observable from this output")
    })?;
    Ok(alpha * x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn diagonal_gramian_rules_agree_and_quality_is_the_inverse_condition_number() {
        let w = DMatrix::from_diagonal(&DVector::from_vec(vec![4.0, 1.0, 0.5]));
        assert_eq!(
            state_singular_values(&w, StateRule::Physical),
            vec![4.0, 1.0, 0.5]
        );
        assert_eq!(
            state_singular_values(&w, StateRule::Thesis),
            vec![4.0, 1.0, 0.5]
        );
        assert!((observation_quality(&w) - 0.125).abs() < 1e-15);
    }

    #[test]
    fn thesis_rule_follows_singular_vectors_through_a_rotation() {
        // W = R diag(9, 1) Rᵀ with a 30° rotation: state 0 gets the direction nearest it.
        let (s, c) = (0.5f64, 0.75f64.sqrt());
        let r = DMatrix::from_row_slice(2, 2, &[c, -s, s, c]);
        let w = &r * DMatrix::from_diagonal(&DVector::from_vec(vec![9.0, 1.0])) * r.transpose();
        let t = state_singular_values(&w, StateRule::Thesis);
        assert!(
            (t[0] - 9.0).abs() < 1e-12 && (t[1] - 1.0).abs() < 1e-12,
            "{t:?}"
        );
        let p = state_singular_values(&w, StateRule::Physical);
        assert!((p[0] - (9.0 * c * c + s * s)).abs() < 1e-12, "{p:?}");
    }

    #[test]
    fn ackermann_places_the_requested_poles() {
        let a = DMatrix::from_row_slice(
            4,
            4,
            &[
                0.0, 0.0, 1.0, 0.0, //
                0.0, 0.0, 0.0, 1.0, //
                -900.0, 0.0, -0.5, 0.0, //
                0.0, -22_000.0, 0.0, -10.0,
            ],
        );
        let c = DMatrix::from_row_slice(1, 4, &[-900.0, -22_000.0, -0.5, -10.0]);
        let poles: Vec<Complex<f64>> = [-100.0, -110.0, -120.0, -130.0]
            .iter()
            .map(|&p| Complex::new(p, 0.0))
            .collect();
        let l = ackermann_observer_gain(&a, &c, &poles).unwrap();
        let closed = &a - &l * &c;
        let mut eig: Vec<f64> = closed.complex_eigenvalues().iter().map(|z| z.re).collect();
        eig.sort_by(f64::total_cmp);
        for (got, want) in eig.iter().zip([-130.0, -120.0, -110.0, -100.0]) {
            assert!((got - want).abs() < 1e-6 * 130.0, "{eig:?}");
        }
    }
}
