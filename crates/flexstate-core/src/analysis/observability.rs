//! The observability test matrix O = [C; CA; …; CA^{n−1}] and its rank (thesis eq. 150,
//! 166 and the rank test of §5.1, eq. 174–178).
//!
//! The rank is numerical: singular values of O below `n·ε·σ_max` count as zero. Rows of O
//! grow like |λ|^k, so for lightly damped structures with widely spread frequencies the test
//! is poorly scaled; the gramian-based quality measures (`analysis::quality`) are the better
//! tool for comparing sensors, and this test is the litmus check.

use nalgebra::DMatrix;

/// O = [C; CA; …; CA^{n−1}] for A (n × n) and C (p × n).
pub fn observability_matrix(a: &DMatrix<f64>, c: &DMatrix<f64>) -> DMatrix<f64> {
    let n = a.nrows();
    let p = c.nrows();
    let mut o = DMatrix::zeros(n * p, n);
    let mut row = c.clone();
    for k in 0..n {
        o.view_mut((k * p, 0), (p, n)).copy_from(&row);
        row = &row * a;
    }
    o
}

/// Numerical rank of O and its singular values (descending).
pub fn observability_rank(a: &DMatrix<f64>, c: &DMatrix<f64>) -> (usize, Vec<f64>) {
    let o = observability_matrix(a, c);
    let mut sv: Vec<f64> = o.singular_values().iter().copied().collect();
    sv.sort_by(|x, y| y.total_cmp(x));
    let tol = o.nrows().max(o.ncols()) as f64 * f64::EPSILON * sv.first().copied().unwrap_or(0.0);
    let rank = sv.iter().filter(|&&s| s > tol).count();
    (rank, sv)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn position_observes_a_free_mass_velocity_does_not() {
        // eq. (172)–(175): the double integrator.
        let a = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 0.0, 0.0]);
        let pos = DMatrix::from_row_slice(1, 2, &[1.0, 0.0]);
        let vel = DMatrix::from_row_slice(1, 2, &[0.0, 1.0]);
        assert_eq!(observability_rank(&a, &pos).0, 2);
        assert_eq!(observability_rank(&a, &vel).0, 1);
    }

    #[test]
    fn acceleration_observes_a_spring_restrained_mass() {
        // eq. (176)–(178): with a spring to the input, acceleration suffices.
        let (k, m) = (400.0, 2.0);
        let a = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, -k / m, 0.0]);
        let acc = DMatrix::from_row_slice(1, 2, &[-k / m, 0.0]);
        assert_eq!(observability_rank(&a, &acc).0, 2);
    }
}
