//! Scalar root finding: bracketing by a sweep of sign changes, refined by Brent's method.
//!
//! Used by the transfer-matrix frequency sweep (thesis §3.1.5: "evaluating the determinant …
//! for zero crossings"). Appendix B takes the midpoint of a 0.01 rad/s sweep interval as the
//! root; we refine each bracket with Brent's method (inverse quadratic interpolation with a
//! bisection safeguard, Brent 1973, ch. 4) to a relative tolerance the caller sets.
//!
//! Deliberately not here: roots of even multiplicity (no sign change) are not detected.

use thiserror::Error;

/// Why a bracketed root could not be refined.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RootError {
    /// f(a) and f(b) have the same sign, so [a, b] brackets no root.
    #[error("[{a}, {b}] does not bracket a root (f(a) = {fa}, f(b) = {fb})")]
    NotBracketed {
        /// Left end.
        a: f64,
        /// Right end.
        b: f64,
        /// f(a).
        fa: f64,
        /// f(b).
        fb: f64,
    },
    /// f returned NaN or ±∞ inside the bracket.
    #[error("the function is not finite at x = {x}")]
    NotFinite {
        /// Where f failed.
        x: f64,
    },
    /// No convergence within the iteration budget.
    #[error("no convergence after {iterations} iterations (bracket [{a}, {b}])")]
    NoConvergence {
        /// Iterations spent.
        iterations: usize,
        /// Last bracket, left.
        a: f64,
        /// Last bracket, right.
        b: f64,
    },
}

/// Brent's method on [a, b]; stops when the bracket is below `rel_tol·|x| + abs_tol`.
pub fn brent(
    mut f: impl FnMut(f64) -> f64,
    a: f64,
    b: f64,
    rel_tol: f64,
    abs_tol: f64,
) -> Result<f64, RootError> {
    let (mut a, mut b) = (a, b);
    let mut fa = f(a);
    let mut fb = f(b);
    if !fa.is_finite() {
        return Err(RootError::NotFinite { x: a });
    }
    if !fb.is_finite() {
        return Err(RootError::NotFinite { x: b });
    }
    if fa == 0.0 {
        return Ok(a);
    }
    if fb == 0.0 {
        return Ok(b);
    }
    if fa.signum() == fb.signum() {
        return Err(RootError::NotBracketed { a, b, fa, fb });
    }
    let mut c = a;
    let mut fc = fa;
    let mut d = b - a;
    let mut e = d;
    const MAX_ITER: usize = 200;
    for _ in 0..MAX_ITER {
        if fb.signum() == fc.signum() {
            c = a;
            fc = fa;
            d = b - a;
            e = d;
        }
        if fc.abs() < fb.abs() {
            a = b;
            b = c;
            c = a;
            fa = fb;
            fb = fc;
            fc = fa;
        }
        let tol = 2.0 * f64::EPSILON * b.abs() + 0.5 * (rel_tol * b.abs() + abs_tol);
        let m = 0.5 * (c - b);
        if m.abs() <= tol || fb == 0.0 {
            return Ok(b);
        }
        if e.abs() >= tol && fa.abs() > fb.abs() {
            let s = fb / fa;
            let (mut p, mut q);
            if a == c {
                p = 2.0 * m * s;
                q = 1.0 - s;
            } else {
                let qa = fa / fc;
                let r = fb / fc;
                p = s * (2.0 * m * qa * (qa - r) - (b - a) * (r - 1.0));
                q = (qa - 1.0) * (r - 1.0) * (s - 1.0);
            }
            if p > 0.0 {
                q = -q;
            } else {
                p = -p;
            }
            if 2.0 * p < (3.0 * m * q - (tol * q).abs()).min((e * q).abs()) {
                e = d;
                d = p / q;
            } else {
                d = m;
                e = m;
            }
        } else {
            d = m;
            e = m;
        }
        a = b;
        fa = fb;
        b += if d.abs() > tol { d } else { tol.copysign(m) };
        fb = f(b);
        if !fb.is_finite() {
            return Err(RootError::NotFinite { x: b });
        }
    }
    Err(RootError::NoConvergence {
        iterations: MAX_ITER,
        a: b.min(c),
        b: b.max(c),
    })
}

/// Brackets of sign changes of f over the increasing grid `xs`, in order.
///
/// Stops after `max_brackets` brackets. A grid point where f is exactly zero starts a
/// bracket with its right neighbour. Non-finite values end the sweep with an error.
pub fn sign_change_brackets(
    mut f: impl FnMut(f64) -> f64,
    xs: impl IntoIterator<Item = f64>,
    max_brackets: usize,
) -> Result<Vec<(f64, f64)>, RootError> {
    let mut out = Vec::new();
    let mut prev: Option<(f64, f64)> = None;
    for x in xs {
        if out.len() >= max_brackets {
            break;
        }
        let fx = f(x);
        if !fx.is_finite() {
            return Err(RootError::NotFinite { x });
        }
        if let Some((px, pf)) = prev
            && (pf == 0.0 || pf.signum() != fx.signum())
            && fx != 0.0
        {
            out.push((px, x));
        }
        prev = Some((x, fx));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn brent_finds_cubic_root_to_tolerance() {
        let r = brent(|x| x * x * x - 2.0 * x - 5.0, 2.0, 3.0, 1e-14, 0.0).unwrap();
        assert!((r - 2.094_551_481_542_326_6).abs() < 1e-13, "{r}");
    }

    #[test]
    fn brent_rejects_unbracketed_interval() {
        let e = brent(|x| x * x + 1.0, -1.0, 1.0, 1e-10, 0.0).unwrap_err();
        assert!(matches!(e, RootError::NotBracketed { .. }));
    }

    #[test]
    fn brent_reports_non_finite_function() {
        let e = brent(
            |x| if x > 0.5 { f64::NAN } else { x - 0.7 },
            0.0,
            1.0,
            1e-10,
            0.0,
        );
        assert!(matches!(e, Err(RootError::NotFinite { .. })));
    }

    #[test]
    fn sweep_brackets_every_simple_root_of_sine() {
        let xs = (0..=1000).map(|i| 0.1 + i as f64 * 0.01);
        let b = sign_change_brackets(f64::sin, xs, 10).unwrap();
        assert_eq!(b.len(), 3);
        for (k, (lo, hi)) in b.iter().enumerate() {
            let root = std::f64::consts::PI * (k + 1) as f64;
            assert!(*lo <= root && root <= *hi);
            let r = brent(f64::sin, *lo, *hi, 1e-12, 0.0).unwrap();
            assert!((r - root).abs() < 1e-11);
        }
    }
}
