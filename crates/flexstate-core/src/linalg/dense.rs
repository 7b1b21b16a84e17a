//! Small dense kernels that work in place without allocating: products and an LU
//! factorisation with partial pivoting. For the matrices of a flexible-link model (a few
//! to a few tens of rows) plain loops beat nalgebra's general paths, which pack through
//! matrixmultiply or allocate their results. Used by the Riccati solver and the filters'
//! covariance recursions.

use nalgebra::DMatrix;

/// out = a·b + beta·out by plain loops: nalgebra's `gemm` packs through matrixmultiply,
/// which allocates, and these matrices are small. (Measured: this indexed dot-product form
/// beats an axpy-over-columns form on 6×6 by 15 %.)
pub(crate) fn mul_into(out: &mut DMatrix<f64>, a: &DMatrix<f64>, b: &DMatrix<f64>, beta: f64) {
    let (n, m, k) = (a.nrows(), b.ncols(), a.ncols());
    for i in 0..n {
        for j in 0..m {
            let mut v = 0.0;
            for l in 0..k {
                v += a[(i, l)] * b[(l, j)];
            }
            out[(i, j)] = beta * out[(i, j)] + v;
        }
    }
}

/// out = aᵀ·b + beta·out.
pub(crate) fn mul_tr_into(out: &mut DMatrix<f64>, a: &DMatrix<f64>, b: &DMatrix<f64>, beta: f64) {
    let (n, m, k) = (a.ncols(), b.ncols(), a.nrows());
    for i in 0..n {
        for j in 0..m {
            let mut v = 0.0;
            for l in 0..k {
                v += a[(l, i)] * b[(l, j)];
            }
            out[(i, j)] = beta * out[(i, j)] + v;
        }
    }
}

/// out = a·bᵀ + beta·out.
pub(crate) fn mul_rt_into(out: &mut DMatrix<f64>, a: &DMatrix<f64>, b: &DMatrix<f64>, beta: f64) {
    let (n, m, k) = (a.nrows(), b.nrows(), a.ncols());
    for i in 0..n {
        for j in 0..m {
            let mut v = 0.0;
            for l in 0..k {
                v += a[(i, l)] * b[(j, l)];
            }
            out[(i, j)] = beta * out[(i, j)] + v;
        }
    }
}

/// LU factorisation of the square `a` in place (unit lower L below the diagonal, U on and
/// above it) with partial pivoting; `perm[k]` is the row swapped with row k at step k.
/// False if a pivot is zero or not finite (singular to working precision).
pub(crate) fn lu_in_place(a: &mut DMatrix<f64>, perm: &mut [usize]) -> bool {
    let n = a.nrows();
    for k in 0..n {
        let mut p = k;
        let mut max = a[(k, k)].abs();
        for i in k + 1..n {
            if a[(i, k)].abs() > max {
                max = a[(i, k)].abs();
                p = i;
            }
        }
        if !(max.is_finite() && max > 0.0) {
            return false;
        }
        perm[k] = p;
        if p != k {
            a.swap_rows(k, p);
        }
        let inv = 1.0 / a[(k, k)];
        for i in k + 1..n {
            let f = a[(i, k)] * inv;
            a[(i, k)] = f;
            for j in k + 1..n {
                a[(i, j)] -= f * a[(k, j)];
            }
        }
    }
    true
}

/// Solves (LU)·X = P·B for every column of `b` in place, with `lu`, `perm` from
/// [`lu_in_place`].
pub(crate) fn lu_solve_in_place(lu: &DMatrix<f64>, perm: &[usize], b: &mut DMatrix<f64>) {
    let n = lu.nrows();
    for (k, &p) in perm.iter().enumerate().take(n) {
        if p != k {
            b.swap_rows(k, p);
        }
    }
    for c in 0..b.ncols() {
        for i in 0..n {
            let mut v = b[(i, c)];
            for j in 0..i {
                v -= lu[(i, j)] * b[(j, c)];
            }
            b[(i, c)] = v;
        }
        for i in (0..n).rev() {
            let mut v = b[(i, c)];
            for j in i + 1..n {
                v -= lu[(i, j)] * b[(j, c)];
            }
            b[(i, c)] = v / lu[(i, i)];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(n: usize, m: usize, seed: u64) -> DMatrix<f64> {
        DMatrix::from_fn(n, m, |i, j| {
            let x = (i * 31 + j * 17) as f64 + seed as f64 * 0.37;
            (x * 1.618).sin() + if i == j { 3.0 } else { 0.0 }
        })
    }

    #[test]
    fn products_match_nalgebra() {
        let (a, b) = (sample(5, 4, 1), sample(4, 6, 2));
        let mut out = DMatrix::from_element(5, 6, 1.0);
        mul_into(&mut out, &a, &b, 2.0);
        let want = &a * &b + DMatrix::from_element(5, 6, 2.0);
        assert!((&out - want).norm() < 1e-13);
        let c = sample(5, 6, 3);
        let mut out = DMatrix::zeros(4, 6);
        mul_tr_into(&mut out, &a, &c, 0.0);
        assert!((&out - a.transpose() * &c).norm() < 1e-13);
        let mut out = DMatrix::zeros(5, 4);
        mul_rt_into(&mut out, &c, &sample(4, 6, 4), 0.0);
        assert!((&out - &c * sample(4, 6, 4).transpose()).norm() < 1e-13);
    }

    #[test]
    fn lu_solves_and_detects_singularity() {
        let a = sample(6, 6, 5);
        let b = sample(6, 3, 6);
        let mut lu = a.clone();
        let mut perm = [0usize; 6];
        assert!(lu_in_place(&mut lu, &mut perm));
        let mut x = b.clone();
        lu_solve_in_place(&lu, &perm, &mut x);
        assert!((&a * &x - &b).norm() < 1e-12 * b.norm());
        // A zero column is singular exactly.
        let mut singular = a.clone();
        singular.column_mut(2).fill(0.0);
        assert!(!lu_in_place(&mut singular, &mut perm));
        let mut zero = DMatrix::<f64>::zeros(3, 3);
        assert!(!lu_in_place(&mut zero, &mut perm[..3]));
    }
}
