//! Real block-diagonal form with 2×2 blocks: T⁻¹·A·T = diag(B₁, …, B_m) for a square A of
//! even size whose eigenvalues are distinct (or repeated only within one block).
//!
//! A = U·S·Uᵀ in real Schur form; S's diagonal blocks (2×2 for a complex pair, 1×1 for a
//! real eigenvalue) are decoupled, top to bottom, from everything below them by the
//! Sylvester equation S₁₁X − XS₂₂ = −S₁₂ (Bavely & Stewart 1979): with V = [[I, X], [0, I]],
//! V⁻¹·S·V = diag(S₁₁, S₂₂), so T = U·V₁·V₂⋯. Two adjacent real eigenvalues closer than
//! [`REPEATED`] (a rigid-body pair, a Jordan block) stay one block instead: their Sylvester
//! equation would be singular. Decoupled real eigenvalues are then paired into diagonal
//! 2×2 blocks, and every column of T is scaled to unit length.
//!
//! Used by the compact bank kernel, where Ad in this form costs 2n numbers instead of n².
//! What it does not do: reorder the Schur form, so two equal real eigenvalues in different
//! places (or an odd count of real ones) are refused rather than grouped; and it refuses a
//! T whose condition number ‖T‖‖T⁻¹‖ exceeds [`MAX_CONDITION`] (nearly parallel
//! eigenvectors) rather than return one.

use nalgebra::DMatrix;

use super::lyapunov::{LinalgError, RealSchur};

/// Two real Schur eigenvalues this close (relative to max(1, |λ|)) stay in one block.
pub const REPEATED: f64 = 1e-6;
/// Largest accepted ‖T‖_F·‖T⁻¹‖_F.
pub const MAX_CONDITION: f64 = 1e6;

/// T, T⁻¹ and the blocks of T⁻¹·A·T.
#[derive(Debug, Clone, PartialEq)]
pub struct BlockDiagonal {
    /// Columns 2k, 2k+1 span block k's invariant subspace; each column has unit length.
    pub t: DMatrix<f64>,
    /// T⁻¹.
    pub t_inv: DMatrix<f64>,
    /// Block k = [[b₀, b₁], [b₂, b₃]] acting on states 2k, 2k+1.
    pub blocks: Vec<[f64; 4]>,
    /// ‖T‖_F·‖T⁻¹‖_F.
    pub condition: f64,
    /// ‖T⁻¹AT − diag(B)‖_F / ‖A‖_F: what the blocks leave out.
    pub residual: f64,
}

fn singular(reason: String) -> LinalgError {
    LinalgError::Singular {
        equation: "block diagonalisation",
        reason,
    }
}

/// The block-diagonal form of `a` (see the module documentation for what is refused).
pub fn block_diagonalize(a: &DMatrix<f64>) -> Result<BlockDiagonal, LinalgError> {
    let RealSchur { u, mut t, blocks } = RealSchur::new(a)?;
    let n = a.nrows();
    if n % 2 == 1 {
        return Err(LinalgError::Dimension(format!(
            "{n} states: 2×2 blocks need an even count"
        )));
    }
    let groups = group_blocks(&t, &blocks);
    // T = U·V₁·V₂⋯ and T⁻¹ = ⋯V₂⁻¹·V₁⁻¹·Uᵀ, V⁻¹ = [[I, −X], [0, I]].
    let mut tm = u.clone();
    let mut ti = u.transpose();
    for &(s, k) in &groups {
        let rest = s + k;
        if rest == n {
            break;
        }
        let m = n - rest;
        let x = sylvester(
            &t.view((s, s), (k, k)).into_owned(),
            &t.view((rest, rest), (m, m)).into_owned(),
            &t.view((s, rest), (k, m)).into_owned(),
        )
        .ok_or_else(|| {
            singular(format!(
                "the eigenvalues at Schur rows {s}..{} repeat below them",
                s + k
            ))
        })?;
        t.view_mut((s, rest), (k, m)).fill(0.0);
        // tm[:, rest] += tm[:, s..s+k]·X ; ti[s..s+k, :] −= X·ti[rest, :]
        let add = tm.columns(s, k) * &x;
        let mut cols = tm.columns_mut(rest, m);
        cols += add;
        let sub = &x * ti.rows(rest, m);
        let mut rows = ti.rows_mut(s, k);
        rows -= sub;
    }
    // The order of states: the 2×2 groups as they come, then the single real eigenvalues
    // in pairs.
    let mut order: Vec<usize> = Vec::with_capacity(n);
    let mut singles = Vec::new();
    for &(s, k) in &groups {
        if k == 2 {
            order.extend([s, s + 1]);
        } else {
            singles.push(s);
        }
    }
    order.extend(singles);
    let mut t_out = DMatrix::zeros(n, n);
    let mut t_inv_out = DMatrix::zeros(n, n);
    for (to, &from) in order.iter().enumerate() {
        let scale = tm.column(from).norm();
        t_out.set_column(to, &(tm.column(from) / scale));
        t_inv_out.set_row(to, &(ti.row(from) * scale));
    }
    let d = &t_inv_out * a * &t_out;
    let mut off = d.clone();
    let mut out_blocks = Vec::with_capacity(n / 2);
    for k in 0..n / 2 {
        let i = 2 * k;
        out_blocks.push([d[(i, i)], d[(i, i + 1)], d[(i + 1, i)], d[(i + 1, i + 1)]]);
        off.view_mut((i, i), (2, 2)).fill(0.0);
    }
    let condition = t_out.norm() * t_inv_out.norm();
    let residual = off.norm() / a.norm().max(f64::MIN_POSITIVE);
    if condition.is_nan() || condition > MAX_CONDITION || !residual.is_finite() {
        return Err(singular(format!(
            "the eigenvector matrix's condition number is {condition:.3e} (at most \
             {MAX_CONDITION:e})"
        )));
    }
    Ok(BlockDiagonal {
        t: t_out,
        t_inv: t_inv_out,
        blocks: out_blocks,
        condition,
        residual,
    })
}

/// Schur blocks as decoupling groups: (start, size); two adjacent real eigenvalues closer
/// than [`REPEATED`] make one group of two.
fn group_blocks(t: &DMatrix<f64>, blocks: &[(usize, usize)]) -> Vec<(usize, usize)> {
    let mut groups = Vec::with_capacity(blocks.len());
    let mut i = 0;
    while i < blocks.len() {
        let (s, k) = blocks[i];
        let pair = k == 1
            && blocks.get(i + 1).is_some_and(|&(s2, k2)| {
                let (a, b) = (t[(s, s)], t[(s2, s2)]);
                k2 == 1 && (a - b).abs() <= REPEATED * a.abs().max(b.abs()).max(1.0)
            });
        if pair {
            groups.push((s, 2));
            i += 2;
        } else {
            groups.push((s, k));
            i += 1;
        }
    }
    groups
}

/// X with B·X − X·C = −E (B k×k, C m×m) through the Kronecker form
/// (I ⊗ B − Cᵀ ⊗ I)·vec X = −vec E; `None` when that is singular.
fn sylvester(b: &DMatrix<f64>, c: &DMatrix<f64>, e: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let (k, m) = (b.nrows(), c.nrows());
    let mut kron = DMatrix::zeros(k * m, k * m);
    for j in 0..m {
        for i in 0..k {
            let row = j * k + i;
            for l in 0..k {
                kron[(row, j * k + l)] += b[(i, l)];
            }
            for l in 0..m {
                kron[(row, l * k + i)] -= c[(l, j)];
            }
        }
    }
    let rhs = nalgebra::DVector::from_iterator(k * m, e.iter().map(|v| -v));
    let x = kron.lu().solve(&rhs)?;
    x.iter()
        .all(|v| v.is_finite())
        .then(|| DMatrix::from_column_slice(k, m, x.as_slice()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blockdiag(blocks: &[[f64; 4]]) -> DMatrix<f64> {
        let n = 2 * blocks.len();
        let mut d = DMatrix::zeros(n, n);
        for (k, b) in blocks.iter().enumerate() {
            let i = 2 * k;
            d[(i, i)] = b[0];
            d[(i, i + 1)] = b[1];
            d[(i + 1, i)] = b[2];
            d[(i + 1, i + 1)] = b[3];
        }
        d
    }

    fn check(a: &DMatrix<f64>) -> BlockDiagonal {
        let f = block_diagonalize(a).unwrap();
        let n = a.nrows();
        // T·T⁻¹ = I and T·diag(B)·T⁻¹ = A, to 1e-12 relative.
        let eye = &f.t * &f.t_inv;
        assert!((eye - DMatrix::identity(n, n)).norm() < 1e-12 * f.condition);
        let back = &f.t * blockdiag(&f.blocks) * &f.t_inv;
        assert!((back - a).norm() < 1e-12 * f.condition * a.norm());
        assert!(f.residual < 1e-12 * f.condition, "{}", f.residual);
        for j in 0..n {
            assert!((f.t.column(j).norm() - 1.0).abs() < 1e-14);
        }
        f
    }

    #[test]
    fn a_damped_coupled_system_splits_into_its_modes() {
        // Three coupled damped oscillators (non-proportional damping), discretised roughly:
        // A = [[0, I], [−K, −C]] with a dense C.
        let k = DMatrix::from_row_slice(3, 3, &[4.0, -1.0, 0.0, -1.0, 9.0, -2.0, 0.0, -2.0, 25.0]);
        let c = DMatrix::from_row_slice(3, 3, &[0.5, 0.2, 0.0, 0.2, 0.1, 0.05, 0.0, 0.05, 0.3]);
        let mut a = DMatrix::zeros(6, 6);
        a.view_mut((0, 3), (3, 3)).fill_with_identity();
        a.view_mut((3, 0), (3, 3)).copy_from(&(-k));
        a.view_mut((3, 3), (3, 3)).copy_from(&(-c));
        let f = check(&a);
        // Each block's eigenvalues are a complex pair of A's: the traces and determinants
        // match eig(A) pairwise.
        let mut eig: Vec<_> = a.complex_eigenvalues().iter().copied().collect();
        for b in &f.blocks {
            let (tr, det) = (b[0] + b[3], b[0] * b[3] - b[1] * b[2]);
            let disc = tr * tr / 4.0 - det;
            assert!(disc < 0.0, "complex pair expected");
            let lam = nalgebra::Complex::new(tr / 2.0, (-disc).sqrt());
            let at = eig
                .iter()
                .position(|e| (e - lam).norm() < 1e-10)
                .expect("a pole of A");
            eig.remove(at);
        }
    }

    #[test]
    fn real_poles_pair_up_and_a_jordan_block_stays_together() {
        // Real distinct eigenvalues 0.5, 0.7 and a complex pair.
        let a = DMatrix::from_row_slice(
            4,
            4,
            &[
                0.5, 1.0, 0.3, 0.0, 0.0, 0.9, -0.4, 0.2, 0.0, 0.4, 0.9, 0.1, 0.0, 0.0, 0.0, 0.7,
            ],
        );
        check(&a);
        // A rigid-body pair [[1, h], [0, 1]] beside an oscillator: the pair is one block.
        let mut j = DMatrix::zeros(4, 4);
        j[(0, 0)] = 1.0;
        j[(0, 1)] = 1e-3;
        j[(1, 1)] = 1.0;
        j[(0, 2)] = 0.3;
        j.view_mut((2, 2), (2, 2))
            .copy_from_slice(&[0.99, -0.1, 0.1, 0.99]);
        let f = check(&j);
        let rigid = f
            .blocks
            .iter()
            .filter(|b| (b[0] - 1.0).abs() < 1e-9)
            .count();
        assert_eq!(rigid, 1);
    }

    #[test]
    fn refusals_name_the_reason() {
        let odd = DMatrix::<f64>::identity(3, 3) * 0.5;
        assert!(matches!(
            block_diagonalize(&odd),
            Err(LinalgError::Dimension(_))
        ));
        // Nearly parallel eigenvectors (two close real poles with a huge coupling).
        let err = block_diagonalize(&DMatrix::from_row_slice(
            4,
            4,
            &[
                0.5,
                1e9,
                0.0,
                0.0,
                0.0,
                0.5 + 1e-3,
                0.0,
                0.0,
                0.0,
                0.0,
                0.2,
                0.0,
                0.0,
                0.0,
                0.0,
                0.3,
            ],
        ));
        assert!(matches!(err, Err(LinalgError::Singular { .. })), "{err:?}");
        let nan = DMatrix::from_element(2, 2, f64::NAN);
        assert!(matches!(
            block_diagonalize(&nan),
            Err(LinalgError::NotFinite(_))
        ));
    }
}
