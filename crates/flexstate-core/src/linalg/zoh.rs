//! Zero-order-hold discretization: Ad = e^{AT}, Bd = ∫₀ᵀ e^{Aτ} dτ · B.
//!
//! Computed from the matrix exponential of the augmented matrix
//! `[[A, B], [0, 0]]·T = [[Ad, Bd], [0, I]]` (Van Loan 1978), which stays exact when A is
//! singular (rigid-body modes), unlike `A⁻¹(Ad − I)B`. The exponential is nalgebra's
//! scaling-and-squaring Padé implementation. This module does not discretize noise
//! covariances (that belongs with the Kalman design).

use nalgebra::DMatrix;

/// Returns (Ad, Bd) for the continuous pair (A, B) held for `dt_s` seconds.
///
/// Panics never; the caller guarantees A is square, B has A's row count and `dt_s` > 0
/// (the model layer checks the sample rate).
pub fn zoh(a: &DMatrix<f64>, b: &DMatrix<f64>, dt_s: f64) -> (DMatrix<f64>, DMatrix<f64>) {
    let n = a.nrows();
    let m = b.ncols();
    let mut aug = DMatrix::zeros(n + m, n + m);
    aug.view_mut((0, 0), (n, n)).copy_from(&(a * dt_s));
    aug.view_mut((0, n), (n, m)).copy_from(&(b * dt_s));
    let e = aug.exp();
    (
        e.view((0, 0), (n, n)).into_owned(),
        e.view((0, n), (n, m)).into_owned(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn double_integrator_matches_closed_form() {
        let a = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 0.0, 0.0]);
        let b = DMatrix::from_row_slice(2, 1, &[0.0, 1.0]);
        let t = 0.01;
        let (ad, bd) = zoh(&a, &b, t);
        let ad_exact = DMatrix::from_row_slice(2, 2, &[1.0, t, 0.0, 1.0]);
        let bd_exact = DMatrix::from_row_slice(2, 1, &[t * t / 2.0, t]);
        assert!((ad - ad_exact).norm() < 1e-15);
        assert!((bd - bd_exact).norm() < 1e-15);
    }

    #[test]
    fn invertible_a_satisfies_integral_identity() {
        // Bd = A⁻¹ (Ad − I) B for invertible A (tolerance 1e-12 relative).
        let a = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, -400.0, -2.0]);
        let b = DMatrix::from_row_slice(2, 1, &[0.0, 400.0]);
        let (ad, bd) = zoh(&a, &b, 0.001);
        let check = a.clone().try_inverse().unwrap() * (&ad - DMatrix::identity(2, 2)) * &b;
        assert!((&bd - &check).norm() < 1e-12 * bd.norm());
    }
}
