//! Bounded scalar minimisation by Brent's method (golden section with parabolic steps;
//! Brent 1973, ch. 5 — the algorithm behind Matlab's `fminbnd`).
//!
//! Used to refine a sensor position found by the genetic search or a dense sweep. It finds
//! a local minimum inside the bracket; choosing the bracket is the caller's job.

/// Minimises f on [a, b]; returns (x, f(x)). Stops when the bracket is below
/// `tol·|x| + 1e-12·(b − a)`, or after 500 evaluations. Non-finite values count as +∞.
pub fn brent_minimize(mut f: impl FnMut(f64) -> f64, a: f64, b: f64, tol: f64) -> (f64, f64) {
    let mut eval = |x: f64| {
        let v = f(x);
        if v.is_finite() { v } else { f64::INFINITY }
    };
    let (mut a, mut b) = if a <= b { (a, b) } else { (b, a) };
    const GOLDEN: f64 = 0.381_966_011_250_105_1; // (3 − √5)/2
    let abs_tol = 1e-12 * (b - a).abs().max(f64::MIN_POSITIVE);
    let mut x = a + GOLDEN * (b - a);
    let (mut w, mut v) = (x, x);
    let mut fx = eval(x);
    let (mut fw, mut fv) = (fx, fx);
    let mut d: f64 = 0.0;
    let mut e: f64 = 0.0;
    for _ in 0..500 {
        let m = 0.5 * (a + b);
        let tol1 = tol * x.abs() + abs_tol;
        let tol2 = 2.0 * tol1;
        if (x - m).abs() <= tol2 - 0.5 * (b - a) {
            break;
        }
        let mut golden = true;
        if e.abs() > tol1 {
            // Parabola through (v, fv), (w, fw), (x, fx).
            let r = (x - w) * (fx - fv);
            let mut q = (x - v) * (fx - fw);
            let mut p = (x - v) * q - (x - w) * r;
            q = 2.0 * (q - r);
            if q > 0.0 {
                p = -p;
            } else {
                q = -q;
            }
            let e_old = e;
            if p.abs() < (0.5 * q * e_old).abs() && p > q * (a - x) && p < q * (b - x) {
                e = d;
                d = p / q;
                let u = x + d;
                if u - a < tol2 || b - u < tol2 {
                    d = tol1.copysign(m - x);
                }
                golden = false;
            }
        }
        if golden {
            e = if x < m { b - x } else { a - x };
            d = GOLDEN * e;
        }
        let u = if d.abs() >= tol1 {
            x + d
        } else {
            x + tol1.copysign(d)
        };
        let fu = eval(u);
        if fu <= fx {
            if u < x {
                b = x;
            } else {
                a = x;
            }
            v = w;
            fv = fw;
            w = x;
            fw = fx;
            x = u;
            fx = fu;
        } else {
            if u < x {
                a = u;
            } else {
                b = u;
            }
            if fu <= fw || w == x {
                v = w;
                fv = fw;
                w = u;
                fw = fu;
            } else if fu <= fv || v == x || v == w {
                v = u;
                fv = fu;
            }
        }
    }
    (x, fx)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_interior_minimum_of_a_smooth_function() {
        // A flat minimum is located to about √ε relative (f changes by ε·f there).
        let (x, fx) = brent_minimize(|x| (x - 0.4122).powi(2) + 3.0, 0.0, 0.42, 1e-10);
        assert!((x - 0.4122).abs() < 1e-7, "{x}");
        assert!((fx - 3.0).abs() < 1e-14);
    }

    #[test]
    fn stays_inside_the_bounds_for_a_boundary_minimum() {
        let (x, _) = brent_minimize(|x| x, 0.1, 0.3, 1e-10);
        assert!((0.1..=0.3).contains(&x) && x < 0.1 + 1e-8, "{x}");
    }

    #[test]
    fn non_finite_values_are_avoided() {
        let (x, fx) = brent_minimize(
            |x| if x < 0.5 { f64::NAN } else { (x - 0.7).powi(2) },
            0.0,
            1.0,
            1e-10,
        );
        assert!((x - 0.7).abs() < 1e-6 && fx.is_finite(), "{x}");
    }
}
