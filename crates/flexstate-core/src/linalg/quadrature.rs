//! Gauss–Legendre quadrature on an interval, optionally composite (several panels).
//!
//! The assumed-modes integrals (∫ψ, ∫ψψ, ∫ψ''ψ'', thesis eq. 91, 92, 97) are integrals of
//! smooth (analytic) functions, so Gauss–Legendre converges geometrically; the thesis's
//! Appendix B used trapezoids on 0.1 mm chunks with finite-difference curvature, which we
//! deliberately do not reproduce.
//!
//! Nodes and weights come from Newton's method on the Legendre recurrence (the classical
//! approach of Numerical Recipes' `gauleg`), accurate to machine precision for the orders
//! used here. This module does not adapt the panel count itself: callers choose it.

use std::f64::consts::PI;

/// Nodes and weights of an n-point Gauss–Legendre rule on [−1, 1].
#[derive(Debug, Clone)]
pub struct GaussLegendre {
    nodes: Vec<f64>,
    weights: Vec<f64>,
}

impl GaussLegendre {
    /// Builds the `n`-point rule (`n` ≥ 1). Exact for polynomials of degree ≤ 2n − 1.
    pub fn new(n: usize) -> Self {
        let n = n.max(1);
        let mut nodes = vec![0.0; n];
        let mut weights = vec![0.0; n];
        let m = n.div_ceil(2);
        let nf = n as f64;
        for i in 0..m {
            // Initial guess: Chebyshev-like approximation to the i-th root.
            let mut z = (PI * (i as f64 + 0.75) / (nf + 0.5)).cos();
            let mut dp = 1.0;
            for _ in 0..100 {
                let (p, d) = legendre_and_derivative(n, z);
                dp = d;
                let dz = p / d;
                z -= dz;
                if dz.abs() <= 1e-16 {
                    break;
                }
            }
            let (_, d) = legendre_and_derivative(n, z);
            dp = if d.is_finite() { d } else { dp };
            let w = 2.0 / ((1.0 - z * z) * dp * dp);
            nodes[i] = -z;
            nodes[n - 1 - i] = z;
            weights[i] = w;
            weights[n - 1 - i] = w;
        }
        Self { nodes, weights }
    }

    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    /// Always false: a rule has at least one node.
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// Nodes and weights mapped onto [a, b] split into `panels` equal panels, in order.
    pub fn composite(&self, a: f64, b: f64, panels: usize) -> Vec<(f64, f64)> {
        let panels = panels.max(1);
        let h = (b - a) / panels as f64;
        let mut out = Vec::with_capacity(panels * self.len());
        for p in 0..panels {
            let lo = a + h * p as f64;
            let mid = lo + 0.5 * h;
            for (x, w) in self.nodes.iter().zip(&self.weights) {
                out.push((mid + 0.5 * h * x, 0.5 * h * w));
            }
        }
        out
    }

    /// ∫ₐᵇ f(x) dx over `panels` equal panels.
    pub fn integrate(&self, a: f64, b: f64, panels: usize, mut f: impl FnMut(f64) -> f64) -> f64 {
        self.composite(a, b, panels)
            .into_iter()
            .map(|(x, w)| w * f(x))
            .sum()
    }
}

/// P_n(z) and P_n'(z) by the three-term recurrence.
fn legendre_and_derivative(n: usize, z: f64) -> (f64, f64) {
    let mut p0 = 1.0;
    let mut p1 = z;
    if n == 0 {
        return (1.0, 0.0);
    }
    for k in 2..=n {
        let kf = k as f64;
        let p2 = ((2.0 * kf - 1.0) * z * p1 - (kf - 1.0) * p0) / kf;
        p0 = p1;
        p1 = p2;
    }
    let d = n as f64 * (z * p1 - p0) / (z * z - 1.0);
    (p1, d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_interval_length() {
        for n in [1, 2, 5, 16, 24, 48] {
            let g = GaussLegendre::new(n);
            let s: f64 = g.composite(0.0, 3.0, 4).iter().map(|(_, w)| w).sum();
            assert!((s - 3.0).abs() < 1e-13, "n = {n}: sum {s}");
        }
    }

    #[test]
    fn exact_for_polynomials_up_to_degree_2n_minus_1() {
        let g = GaussLegendre::new(6);
        for deg in 0..=11 {
            let exact = 2.0_f64.powi(deg + 1) / f64::from(deg + 1);
            let got = g.integrate(0.0, 2.0, 1, |x| x.powi(deg));
            assert!(
                (got - exact).abs() < 1e-12 * exact.max(1.0),
                "degree {deg}: {got} vs {exact}"
            );
        }
    }

    #[test]
    fn converges_on_hyperbolic_integrands() {
        // ∫₀^β cosh²(x) dx = (sinh(2β)/2 + β)/2, the kind of integrand a high beam mode gives.
        let beta = 11.0_f64;
        let exact = ((2.0 * beta).sinh() / 2.0 + beta) / 2.0;
        let got = GaussLegendre::new(24).integrate(0.0, beta, 4, |x| x.cosh().powi(2));
        assert!(((got - exact) / exact).abs() < 1e-13, "{got} vs {exact}");
    }
}
