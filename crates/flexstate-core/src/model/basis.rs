//! Assumed-mode shape functions ψ_i(y) of the link (thesis §3.3).
//!
//! Two families: the transfer-matrix mode shapes of the clamped link with its tip body
//! (eq. 60–62; the thesis's choice, exact eigenfunctions, so two functions already give
//! accurate low modes) and the monomials ψ_j = (y/L)^{j+1} of eq. (59). Both satisfy the
//! clamped geometric conditions ψ(0) = ψ′(0) = 0, so the rigid (cart or hub) coordinate
//! carries all base motion.
//!
//! TMM shapes are evaluated in closed form (no 0.1 mm chunks and no finite-difference
//! curvature as in Appendix B) and scaled to unit RMS over the link, with the sign chosen
//! so that the tip deflection is positive. The scaling is arbitrary for the physics: modal
//! quantities do not depend on it.

use super::error::{ModelError, Result};
use super::robot::{BasisSpec, LinkSpec, Robot, TipSpec};
use super::tmm::{BeamSegment, Boundary, Chain, Element, ModeShape};
use crate::linalg::GaussLegendre;

/// ψ, ψ′ and ψ″ of one shape function at one point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShapeValue {
    /// ψ(y).
    pub value: f64,
    /// ψ′(y), 1/m.
    pub slope: f64,
    /// ψ″(y), 1/m².
    pub curvature: f64,
}

/// Points used to normalise TMM shapes (composite Gauss–Legendre).
const NORM_PANELS: usize = 4;
const NORM_ORDER: usize = 24;

/// A family of shape functions on [0, L].
#[derive(Debug, Clone, PartialEq)]
pub enum ShapeFunctions {
    /// Clamped-link TMM mode shapes with per-function scale factors.
    Tmm {
        /// Link length, m.
        length_m: f64,
        /// The shapes, ascending in frequency.
        shapes: Vec<ModeShape>,
        /// Scale applied to each shape.
        scales: Vec<f64>,
    },
    /// ψ_j = (y/L)^{j+1}, j = 1 … count.
    Polynomial {
        /// Link length, m.
        length_m: f64,
        /// Series length.
        count: usize,
    },
}

/// The TMM chain of the link clamped at its base with the tip body at its free end — the
/// model that gives the basis functions and the "clamped" frequencies of Table 2.
pub fn clamped_link_chain(link: &LinkSpec, tip: &TipSpec) -> Result<Chain> {
    Chain::new(
        vec![
            Element::Beam(BeamSegment {
                length_m: link.length_m,
                mass_per_length_kg_m: link.mass_per_length_kg_m(),
                flexural_rigidity_n_m2: link.flexural_rigidity_n_m2(),
            }),
            Element::PointMass {
                mass_kg: tip.mass_kg,
                rotary_inertia_kg_m2: tip.rotary_inertia_kg_m2,
            },
        ],
        Boundary::Clamped,
        Boundary::Free,
    )
}

impl ShapeFunctions {
    /// The shape functions a robot's description asks for, with the TMM frequencies of its
    /// clamped link (rad/s; computed for both bases, since reports show them).
    pub fn for_robot(robot: &Robot) -> Result<(Self, Vec<f64>)> {
        let spec = robot.spec();
        let chain = clamped_link_chain(robot.link(), robot.tip())?;
        let limit = std::f64::consts::TAU * spec.basis.sweep_limit_hz();
        let clamped = chain.natural_frequencies(spec.beam_modes, limit)?;
        let basis = match spec.basis {
            BasisSpec::Tmm { .. } => Self::tmm(&chain, &clamped)?,
            BasisSpec::Polynomial { series_length, .. } => ShapeFunctions::Polynomial {
                length_m: robot.link().length_m,
                count: series_length,
            },
        };
        Ok((basis, clamped))
    }

    /// TMM shapes at the given clamped-link natural frequencies (rad/s).
    pub fn tmm(chain: &Chain, frequencies_rad_s: &[f64]) -> Result<Self> {
        let length_m = chain.length_m();
        let rule = GaussLegendre::new(NORM_ORDER);
        let nodes = rule.composite(0.0, length_m, NORM_PANELS);
        let mut shapes = Vec::with_capacity(frequencies_rad_s.len());
        let mut scales = Vec::with_capacity(frequencies_rad_s.len());
        for (i, &w) in frequencies_rad_s.iter().enumerate() {
            let shape = chain.mode_shape(w);
            let disp = |y: f64| shape.at(y).map_or(0.0, |p| p.displacement);
            let rms = (nodes
                .iter()
                .map(|&(y, wt)| wt * disp(y).powi(2))
                .sum::<f64>()
                / length_m)
                .sqrt();
            let tip = disp(length_m);
            if !(rms.is_finite() && rms > 0.0) {
                return Err(ModelError::Numerical(format!(
                    "TMM mode shape {} at {:.4} Hz has no usable amplitude",
                    i + 1,
                    w / std::f64::consts::TAU
                )));
            }
            let sign = if tip < 0.0 { -1.0 } else { 1.0 };
            shapes.push(shape);
            scales.push(sign / rms);
        }
        Ok(ShapeFunctions::Tmm {
            length_m,
            shapes,
            scales,
        })
    }

    /// Number of functions.
    pub fn len(&self) -> usize {
        match self {
            ShapeFunctions::Tmm { shapes, .. } => shapes.len(),
            ShapeFunctions::Polynomial { count, .. } => *count,
        }
    }

    /// True if there are no functions (never for a validated robot).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Link length, m.
    pub fn length_m(&self) -> f64 {
        match self {
            ShapeFunctions::Tmm { length_m, .. } | ShapeFunctions::Polynomial { length_m, .. } => {
                *length_m
            }
        }
    }

    /// ψ_i, ψ_i′, ψ_i″ at y ∈ [0, L] (i from 0). Outside the link the value is clamped to
    /// the nearest end.
    pub fn eval(&self, i: usize, y: f64) -> ShapeValue {
        let y = y.clamp(0.0, self.length_m());
        match self {
            ShapeFunctions::Tmm { shapes, scales, .. } => {
                let p = shapes[i].at(y).unwrap_or(super::tmm::ShapePoint {
                    displacement: 0.0,
                    slope: 0.0,
                    curvature: 0.0,
                    moment: 0.0,
                    shear: 0.0,
                });
                let s = scales[i];
                ShapeValue {
                    value: s * p.displacement,
                    slope: s * p.slope,
                    curvature: s * p.curvature,
                }
            }
            ShapeFunctions::Polynomial { length_m, .. } => {
                // ψ = (y/L)^p with p = i + 2 (eq. 59 with j = i + 1).
                let p = (i + 2) as i32;
                let l = *length_m;
                let x = y / l;
                ShapeValue {
                    value: x.powi(p),
                    slope: f64::from(p) * x.powi(p - 1) / l,
                    curvature: f64::from(p * (p - 1)) * x.powi(p - 2) / (l * l),
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::robot::{Robot, tests::flashman_spec};

    #[test]
    fn tmm_shapes_are_clamped_normalised_and_smooth() {
        let r = Robot::new(flashman_spec()).unwrap();
        let chain = clamped_link_chain(r.link(), r.tip()).unwrap();
        let w = chain
            .natural_frequencies(3, std::f64::consts::TAU * 1000.0)
            .unwrap();
        let basis = ShapeFunctions::tmm(&chain, &w).unwrap();
        let rule = GaussLegendre::new(24);
        for i in 0..3 {
            let v0 = basis.eval(i, 0.0);
            assert_eq!((v0.value, v0.slope), (0.0, 0.0));
            let ms = rule.integrate(0.0, 0.42, 4, |y| basis.eval(i, y).value.powi(2)) / 0.42;
            assert!((ms - 1.0).abs() < 1e-12, "mode {i}: mean square {ms}");
            assert!(basis.eval(i, 0.42).value > 0.0);
            // Slope and curvature agree with central differences of the value (1e-6 rel).
            let h = 1e-5;
            for y in [0.05, 0.2, 0.37] {
                let fd_slope =
                    (basis.eval(i, y + h).value - basis.eval(i, y - h).value) / (2.0 * h);
                let fd_curv = (basis.eval(i, y + h).slope - basis.eval(i, y - h).slope) / (2.0 * h);
                let s = basis.eval(i, y);
                assert!((fd_slope - s.slope).abs() < 1e-6 * s.slope.abs().max(1.0));
                assert!((fd_curv - s.curvature).abs() < 1e-6 * s.curvature.abs().max(1.0));
            }
        }
    }

    #[test]
    fn polynomial_basis_derivatives() {
        let b = ShapeFunctions::Polynomial {
            length_m: 2.0,
            count: 3,
        };
        let v = b.eval(1, 1.0); // (y/2)^3
        assert!((v.value - 0.125).abs() < 1e-15);
        assert!((v.slope - 3.0 * 0.25 / 2.0).abs() < 1e-15);
        assert!((v.curvature - 6.0 * 0.5 / 4.0).abs() < 1e-15);
    }
}
