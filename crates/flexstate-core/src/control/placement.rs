//! Robust pole placement for several inputs (Kautsky, Nichols & Van Dooren 1985, "method 0"),
//! and its dual for observers with several outputs.
//!
//! For A − B·K with B (n × m, full column rank) and requested eigenvalues λ_j: with
//! B = [U₀ U₁]·[Z; 0] (QR), each closed-loop eigenvector x_j must lie in
//! S_j = null(U₁ᵀ(A − λ_j·I)). Starting from arbitrary x_j ∈ S_j, each sweep replaces x_j
//! by the projection onto S_j of the direction orthogonal to all other eigenvectors, which
//! drives the eigenvector matrix X towards orthogonality (a well-conditioned, robust
//! assignment). Then K = Z⁻¹U₀ᵀ(A − X·Λ·X⁻¹). Complex poles must come in conjugate pairs;
//! their eigenvectors are kept conjugate so K is real. A pole may be repeated at most m
//! times. The achieved eigenvalues are returned so callers can check them.

use nalgebra::{Complex, DMatrix};

use super::ControlError;

type C64 = Complex<f64>;

/// A robust pole assignment.
#[derive(Debug, Clone, PartialEq)]
pub struct PolePlacement {
    /// The gain (m × n for state feedback; n × p for an observer).
    pub gain: DMatrix<f64>,
    /// Eigenvalues of the closed loop.
    pub achieved: Vec<Complex<f64>>,
    /// 2-norm condition number of the eigenvector matrix (1 = perfectly robust).
    pub eigenvector_condition: f64,
}

fn invalid(reason: impl Into<String>) -> ControlError {
    ControlError::Invalid {
        field: "poles".into(),
        reason: reason.into(),
    }
}

/// Eigenvalues with a bounded Schur iteration.
fn eigenvalues(m: &DMatrix<f64>) -> Result<Vec<Complex<f64>>, ControlError> {
    // Repeated poles (allowed up to the input count) stall Francis steps at ε; 1e-13 of the
    // norm is ample for reporting.
    nalgebra::Schur::try_new(m.clone(), 1e-13, 10_000)
        .map(|s| s.complex_eigenvalues().iter().copied().collect())
        .ok_or_else(|| invalid("the closed-loop eigenvalues did not converge"))
}

/// Orthonormal basis of null(M) for a complex M (columns), from its SVD.
fn null_space(m: &DMatrix<C64>, dim: usize) -> DMatrix<C64> {
    let n = m.ncols();
    // Pad to square so the SVD returns a full set of right singular vectors.
    let mut sq = DMatrix::<C64>::zeros(n, n);
    sq.view_mut((0, 0), (m.nrows(), n)).copy_from(m);
    // Bounded iterations: nalgebra's default SVD iterates without limit.
    let Some(svd) = nalgebra::linalg::SVD::try_new(sq, false, true, 1e-15, 10_000) else {
        return DMatrix::<C64>::zeros(n, dim);
    };
    let Some(vt) = svd.v_t else {
        return DMatrix::<C64>::zeros(n, dim);
    };
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| svd.singular_values[a].total_cmp(&svd.singular_values[b]));
    let mut out = DMatrix::<C64>::zeros(n, dim);
    for (k, &i) in order.iter().take(dim).enumerate() {
        for r in 0..n {
            out[(r, k)] = vt[(i, r)].conj();
        }
    }
    out
}

/// State-feedback gain K placing the eigenvalues of A − B·K at `poles`.
pub fn place_state_feedback(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    poles: &[Complex<f64>],
) -> Result<PolePlacement, ControlError> {
    let n = a.nrows();
    let m = b.ncols();
    if !a.is_square() || b.nrows() != n || m == 0 || m > n {
        return Err(invalid(format!(
            "A is {}×{}, B is {}×{}",
            a.nrows(),
            a.ncols(),
            b.nrows(),
            b.ncols()
        )));
    }
    if poles.len() != n {
        return Err(invalid(format!("{} poles for {n} states", poles.len())));
    }
    // Conjugate pairing: order poles so each complex pole is followed by its conjugate.
    let mut ordered: Vec<C64> = Vec::with_capacity(n);
    let mut used = vec![false; n];
    for i in 0..n {
        if used[i] {
            continue;
        }
        used[i] = true;
        let p = poles[i];
        if !(p.re.is_finite() && p.im.is_finite()) {
            return Err(invalid("poles must be finite"));
        }
        ordered.push(p);
        if p.im.abs() > 1e-12 * p.norm().max(1.0) {
            let j = (0..n)
                .find(|&j| !used[j] && (poles[j] - p.conj()).norm() <= 1e-9 * p.norm().max(1.0))
                .ok_or_else(|| invalid(format!("{p} has no conjugate partner")))?;
            used[j] = true;
            ordered.push(p.conj());
        }
    }
    for p in &ordered {
        let mult = ordered
            .iter()
            .filter(|q| (*q - p).norm() <= 1e-9 * p.norm().max(1.0))
            .count();
        if mult > m {
            return Err(invalid(format!(
                "{p} is repeated {mult} times; at most {m} (the number of inputs) is possible"
            )));
        }
    }
    // QR of B: U₀ (n × m), U₁ (n × (n−m)), Z (m × m).
    let qr = b.clone().qr();
    let q_thin = qr.q();
    let z = qr.r();
    if z.diagonal()
        .iter()
        .any(|d| d.abs() <= 1e-12 * b.norm().max(1.0))
    {
        return Err(invalid("B does not have full column rank"));
    }
    // Full Q: complete U₀ with an orthonormal complement.
    let mut full = DMatrix::<f64>::identity(n, n);
    full.view_mut((0, 0), (n, m)).copy_from(&q_thin);
    let full_q = full.qr().q();
    let u1 = full_q.columns(m, n - m).into_owned();
    let ac = a.map(|x| C64::new(x, 0.0));
    let u1t = u1.transpose().map(|x| C64::new(x, 0.0));
    let bases: Vec<DMatrix<C64>> = ordered
        .iter()
        .map(|&l| {
            let shifted = &ac - DMatrix::<C64>::identity(n, n) * l;
            if n == m {
                DMatrix::<C64>::identity(n, n)
            } else {
                null_space(&(&u1t * shifted), m)
            }
        })
        .collect();
    // Initial eigenvectors: first basis vector of each S_j (conjugates for pairs).
    let mut x = DMatrix::<C64>::zeros(n, n);
    let is_pair_second = |j: usize| {
        j > 0
            && ordered[j].im.abs() > 0.0
            && (ordered[j] - ordered[j - 1].conj()).norm() <= 1e-9 * ordered[j].norm().max(1.0)
            && ordered[j].im < 0.0
    };
    for (j, basis) in bases.iter().enumerate() {
        let col = if is_pair_second(j) {
            x.column(j - 1).map(|c| c.conj())
        } else {
            basis.column(j % m.max(1)).into_owned()
        };
        x.set_column(j, &col);
    }
    // KNV method 0 sweeps.
    for _ in 0..50 {
        let before = x.clone();
        for (j, s) in bases.iter().enumerate() {
            if is_pair_second(j) {
                let c = x.column(j - 1).map(|v| v.conj());
                x.set_column(j, &c);
                continue;
            }
            // y_j ⟂ all other columns: the null space of their adjoint.
            let mut others = DMatrix::<C64>::zeros(n, n - 1);
            let mut k = 0;
            for c in 0..n {
                if c != j {
                    others.set_column(k, &x.column(c));
                    k += 1;
                }
            }
            let y = null_space(&others.adjoint(), 1);
            let proj = s * (s.adjoint() * y.column(0));
            let norm = proj.norm();
            if norm > 1e-14 {
                x.set_column(j, &(proj / C64::new(norm, 0.0)));
            }
        }
        if (&x - &before).norm() < 1e-12 * (n as f64) {
            break;
        }
    }
    let lambda = DMatrix::<C64>::from_diagonal(&nalgebra::DVector::from_vec(ordered.clone()));
    let x_inv = x.clone().try_inverse().ok_or_else(|| {
        invalid("the eigenvector matrix is singular; the poles cannot be assigned")
    })?;
    let m_cl = &x * lambda * x_inv;
    let target = a - m_cl.map(|v| v.re);
    let u0 = q_thin;
    let k = z
        .clone()
        .try_inverse()
        .ok_or_else(|| invalid("B does not have full column rank"))?
        * u0.transpose()
        * target;
    if k.iter().any(|v| !v.is_finite()) {
        return Err(invalid(
            "the assignment is numerically singular for these poles",
        ));
    }
    let sv = x.singular_values();
    let achieved = eigenvalues(&(a - b * &k))?;
    let cond = sv.max() / sv.min().max(f64::MIN_POSITIVE);
    Ok(PolePlacement {
        gain: k,
        achieved,
        eigenvector_condition: cond,
    })
}

/// Observer gain L placing the eigenvalues of A − L·C (several outputs) by duality.
///
/// The states are first scaled by T = diag(1/‖C e_i‖) (the placement runs on T⁻¹AT, CT and
/// L = T·L̃): accelerometer rows span many orders of magnitude across modal states, and the
/// eigenvector conditioning the method optimises is only meaningful in balanced coordinates.
pub fn place_observer(
    a: &DMatrix<f64>,
    c: &DMatrix<f64>,
    poles: &[Complex<f64>],
) -> Result<PolePlacement, ControlError> {
    let n = a.nrows();
    if c.ncols() != n {
        return Err(invalid(format!(
            "C has {} columns for {n} states",
            c.ncols()
        )));
    }
    let t: Vec<f64> = (0..n)
        .map(|i| {
            let norm = c.column(i).norm();
            if norm > 0.0 && norm.is_finite() {
                1.0 / norm
            } else {
                1.0
            }
        })
        .collect();
    let a_s = DMatrix::from_fn(n, n, |i, j| a[(i, j)] * t[j] / t[i]);
    let c_s = DMatrix::from_fn(c.nrows(), n, |i, j| c[(i, j)] * t[j]);
    let dual = place_state_feedback(&a_s.transpose(), &c_s.transpose(), poles)?;
    let gain = DMatrix::from_fn(n, c.nrows(), |i, j| t[i] * dual.gain[(j, i)]);
    let achieved = (a - &gain * c)
        .complex_eigenvalues()
        .iter()
        .copied()
        .collect();
    Ok(PolePlacement {
        gain,
        achieved,
        eigenvector_condition: dual.eigenvector_condition,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{DiscreteModel, ModalModel, Robot};

    fn sorted(v: &[Complex<f64>]) -> Vec<Complex<f64>> {
        let mut v = v.to_vec();
        v.sort_by(|a, b| a.re.total_cmp(&b.re).then(a.im.total_cmp(&b.im)));
        v
    }

    fn assert_placed(achieved: &[Complex<f64>], wanted: &[Complex<f64>]) {
        for (g, w) in sorted(achieved).iter().zip(sorted(wanted)) {
            assert!((g - w).norm() <= 1e-8 * w.norm().max(1.0), "{g} vs {w}");
        }
    }

    #[test]
    fn three_accelerometer_observer_poles_are_placed_exactly() {
        let spec = crate::model::presets::with_accelerometers(
            crate::model::presets::flashman_table10(),
            &crate::model::presets::TABLE12_ACCELEROMETERS,
        );
        let r = Robot::new(spec).unwrap();
        let m = ModalModel::new(&r).unwrap();
        let d = DiscreteModel::new(&m, 1000.0, m.outputs(r.sensors())).unwrap();
        let poles: Vec<Complex<f64>> = vec![
            Complex::new(0.9, 0.05),
            Complex::new(0.9, -0.05),
            Complex::new(0.8, 0.0),
            Complex::new(0.85, 0.0),
            Complex::new(0.95, 0.02),
            Complex::new(0.95, -0.02),
        ];
        let p = place_observer(&d.ad, &d.outputs.c, &poles).unwrap();
        assert_placed(&p.achieved, &poles);
        assert!(p.gain.iter().all(|x| x.is_finite()));
        // Repeated poles up to the number of outputs are allowed.
        let rep = vec![Complex::new(0.9, 0.0); 3]
            .into_iter()
            .chain(vec![Complex::new(0.8, 0.0); 3])
            .collect::<Vec<_>>();
        let p = place_observer(&d.ad, &d.outputs.c, &rep).unwrap();
        assert_placed(&p.achieved, &rep);
    }

    #[test]
    fn state_feedback_on_a_random_multi_input_system() {
        let a = DMatrix::from_row_slice(
            4,
            4,
            &[
                1.2, 0.3, -0.5, 0.1, 0.0, 0.9, 0.4, -0.2, 0.3, -0.1, 1.1, 0.6, -0.4, 0.2, 0.0, 0.8,
            ],
        );
        let b = DMatrix::from_row_slice(4, 2, &[1.0, 0.0, 0.5, 1.0, 0.0, 0.3, -0.2, 1.0]);
        let poles = [
            Complex::new(0.5, 0.0),
            Complex::new(-0.3, 0.0),
            Complex::new(0.2, 0.4),
            Complex::new(0.2, -0.4),
        ];
        let p = place_state_feedback(&a, &b, &poles).unwrap();
        assert_placed(&p.achieved, &poles);
        assert!(p.eigenvector_condition < 1e3, "{}", p.eigenvector_condition);
    }

    #[test]
    fn impossible_requests_are_refused() {
        let a = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, -1.0, 0.0]);
        let b = DMatrix::from_column_slice(2, 1, &[0.0, 1.0]);
        // A complex pole without its conjugate.
        assert!(
            place_state_feedback(&a, &b, &[Complex::new(0.1, 0.2), Complex::new(0.3, 0.0)])
                .is_err()
        );
        // A pole repeated more often than there are inputs.
        let e = place_state_feedback(&a, &b, &[Complex::new(0.5, 0.0); 2]).unwrap_err();
        assert!(e.to_string().contains("at most 1"), "{e}");
    }
}
