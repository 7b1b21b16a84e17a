//! Transfer matrix method (thesis §3.1, eq. 7–36, 60–62): natural frequencies and mode
//! shapes of planar chains of beams, joints and bodies.
//!
//! **State and direction.** Every element maps the state on its base side to the state on
//! its tip side, `v_tip = U(ω)·v_base`, with `v = [w, θ, M, V]ᵀ` = [displacement w (m),
//! slope θ = w′ (rad), bending moment M = EI·w″ (N·m), shear V = EI·w‴ (N)].
//!
//! Math note: the thesis mixes two conventions. Eq. (8) and (17) map tip side to base side
//! in `[−w, ψ, M, V]` with s² = −ω², while the closed-form beam matrix of eq. (31)–(33) is the
//! Pestel–Leckie matrix, which maps base side to tip side. Read literally, eq. (17)'s point
//! mass then enters with the wrong sign and the first (4.8 Hz) FLASHMan root disappears;
//! Appendix B's `+m·ω²` at (4,1) is the consistent choice, and it is what the one-direction
//! convention here gives (`V_tip = V_base + m·ω²·w`). In our state the beam matrix of
//! eq. (31) is exactly `exp(G·l)` of the field equations w′ = θ, θ′ = M/EI, M′ = V,
//! V′ = μω²·w (eq. 18–22), which a unit test checks.
//!
//! The controlled joint (eq. 11) is modelled with a real stiffness k (the PD damping term
//! would make the roots complex), and the planar rotation (eq. 12, printed with a typo: its
//! (3,3) entry must be 1) assumes axially rigid links. Roots are bracketed by a sign-change
//! sweep uniform in √ω (so uniform in β for beams) and refined with Brent's method; roots of
//! even multiplicity are not detected. Damping plays no part here: these are undamped
//! frequencies.

use nalgebra::{Matrix2, Matrix4, Vector4};

use super::error::{ModelError, Result};
use crate::linalg::{brent, sign_change_brackets};

/// Sweep step in β (dimensionless beam frequency parameter); roots are ≈ π apart.
const SWEEP_STEP_BETA: f64 = 0.01;
/// Steps used for chains without beams.
const LUMPED_SWEEP_STEPS: usize = 20_000;
/// Largest summed β over the chain's beams the sweep goes to. The characteristic
/// determinant is a difference of products of entries of size ~cosh β whose true value is
/// smaller by ~cosh β, so it keeps about 16 − log₁₀(cosh β) digits: past β ≈ 35 sign changes
/// are noise, and at β = 24 about 6 digits remain (roots still good to ~1e-8). 24 covers the
/// first seven modes of a single beam.
const MAX_TOTAL_BETA: f64 = 24.0;
/// Relative tolerance of the Brent refinement of each natural frequency.
pub const ROOT_REL_TOL: f64 = 1e-12;

/// A uniform Euler–Bernoulli beam segment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BeamSegment {
    /// Length l, m.
    pub length_m: f64,
    /// Mass per length μ, kg/m.
    pub mass_per_length_kg_m: f64,
    /// Flexural rigidity EI, N·m².
    pub flexural_rigidity_n_m2: f64,
}

impl BeamSegment {
    /// (l⁴μ/EI)^{1/4}: β = √ω · this.
    pub(crate) fn beta_per_sqrt_omega(&self) -> f64 {
        (self.length_m.powi(4) * self.mass_per_length_kg_m / self.flexural_rigidity_n_m2).powf(0.25)
    }

    /// Field transfer matrix over the first `x` metres (eq. 31–33 with l = x).
    pub(crate) fn transfer_over(&self, x: f64, omega: f64) -> Matrix4<f64> {
        let ei = self.flexural_rigidity_n_m2;
        let mw2 = self.mass_per_length_kg_m * omega * omega; // μω²
        let beta4 = mw2 * x.powi(4) / ei;
        let [c0, c1, c2, c3] = rayleigh_functions(beta4);
        let b4l = mw2 * x.powi(3) / ei; // β⁴/l, finite as l → 0
        #[rustfmt::skip]
        let u = Matrix4::new(
            c0,             x * c1,             x * x / ei * c2,  x.powi(3) / ei * c3,
            b4l * c3,       c0,                 x / ei * c1,      x * x / ei * c2,
            mw2 * x * x * c2, mw2 * x.powi(3) * c3, c0,           x * c1,
            mw2 * x * c1,   mw2 * x * x * c2,   b4l * c3,         c0,
        );
        u
    }
}

/// c₀…c₃ of eq. (33) as functions of β⁴: c_k = Σ_j β^{4j}/(4j+k)!.
///
/// The series is used for small β, where the closed forms cancel catastrophically
/// (c₃ = (sinh β − sin β)/(2β³)).
fn rayleigh_functions(beta4: f64) -> [f64; 4] {
    let beta = beta4.powf(0.25);
    if beta < 2.0 {
        let mut c = [0.0; 4];
        // term_k for j = 0: 1/k!
        let mut term = [1.0, 1.0, 0.5, 1.0 / 6.0];
        for j in 0..30 {
            for k in 0..4 {
                c[k] += term[k];
                let n = (4 * j + k) as f64;
                term[k] *= beta4 / ((n + 1.0) * (n + 2.0) * (n + 3.0) * (n + 4.0));
            }
            if term[0] < 1e-18 * c[0] {
                break;
            }
        }
        c
    } else {
        let (s, co) = beta.sin_cos();
        let (sh, ch) = (beta.sinh(), beta.cosh());
        [
            (co + ch) / 2.0,
            (s + sh) / (2.0 * beta),
            (ch - co) / (2.0 * beta * beta),
            (sh - s) / (2.0 * beta.powi(3)),
        ]
    }
}

/// One element of a transfer-matrix chain.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Element {
    /// Distributed flexibility (eq. 31–33).
    Beam(BeamSegment),
    /// Point mass with rotary inertia (eq. 17 with zero length): V jumps by m·ω²·w,
    /// M by −J·ω²·θ.
    PointMass {
        /// Mass, kg.
        mass_kg: f64,
        /// Rotary inertia, kg·m².
        rotary_inertia_kg_m2: f64,
    },
    /// Rigid body of length l with mass m, centre of mass r from its base end and rotary
    /// inertia J about the centre of mass (eq. 13–17).
    RigidBody {
        /// Length l, m.
        length_m: f64,
        /// Mass m, kg.
        mass_kg: f64,
        /// Distance r of the centre of mass from the base end, m.
        cg_offset_m: f64,
        /// Inertia about the centre of mass, kg·m².
        rotary_inertia_kg_m2: f64,
    },
    /// Joint with rotational stiffness k (the controlled joint of eq. 11 with k(s) = k):
    /// θ jumps by M/k.
    RotationalSpring {
        /// k, N·m/rad.
        stiffness_n_m_rad: f64,
    },
    /// Translational spring to ground at a point (a support or a drive stiffness):
    /// V jumps by −k·w.
    TranslationalSpring {
        /// k, N/m.
        stiffness_n_m: f64,
    },
    /// Static rotation by `angle_rad` between two axially rigid links (eq. 12) carrying the
    /// outboard mass `outboard_mass_kg`, whose axial inertia loads the inboard link.
    PlanarRotation {
        /// Angle, rad (|angle| < π/2).
        angle_rad: f64,
        /// Mass outboard of the rotation, kg.
        outboard_mass_kg: f64,
    },
}

/// The error for chain element `index` whose `what` (a key and its rule) is `value`.
pub(crate) fn element_out_of_range(index: usize, what: &str, value: f64) -> ModelError {
    ModelError::OutOfRange {
        field: format!("chain element {index}: {what}"),
        value,
        allowed: "a finite value in the physical range".into(),
    }
}

/// Transfer matrix of a massless rigid link of length d.
fn rigid_link(d: f64) -> Matrix4<f64> {
    #[rustfmt::skip]
    let u = Matrix4::new(
        1.0, d,   0.0, 0.0,
        0.0, 1.0, 0.0, 0.0,
        0.0, 0.0, 1.0, d,
        0.0, 0.0, 0.0, 1.0,
    );
    u
}

fn point_mass(m: f64, j: f64, omega: f64) -> Matrix4<f64> {
    let w2 = omega * omega;
    let mut u = Matrix4::identity();
    u[(2, 1)] = -j * w2;
    u[(3, 0)] = m * w2;
    u
}

impl Element {
    /// Length along the chain, m (zero for point elements).
    pub fn length_m(&self) -> f64 {
        match *self {
            Element::Beam(b) => b.length_m,
            Element::RigidBody { length_m, .. } => length_m,
            _ => 0.0,
        }
    }

    /// Transfer matrix of the whole element at frequency ω (rad/s).
    pub fn transfer(&self, omega: f64) -> Matrix4<f64> {
        self.transfer_over(self.length_m(), omega)
    }

    /// Transfer matrix over the first `x` metres of an element with length (for point
    /// elements `x` is ignored and the full matrix is returned).
    fn transfer_over(&self, x: f64, omega: f64) -> Matrix4<f64> {
        match *self {
            Element::Beam(b) => b.transfer_over(x, omega),
            Element::PointMass {
                mass_kg,
                rotary_inertia_kg_m2,
            } => point_mass(mass_kg, rotary_inertia_kg_m2, omega),
            Element::RigidBody {
                mass_kg,
                cg_offset_m,
                rotary_inertia_kg_m2,
                ..
            } => {
                if x < cg_offset_m {
                    rigid_link(x)
                } else {
                    rigid_link(x - cg_offset_m)
                        * point_mass(mass_kg, rotary_inertia_kg_m2, omega)
                        * rigid_link(cg_offset_m)
                }
            }
            Element::RotationalSpring { stiffness_n_m_rad } => {
                let mut u = Matrix4::identity();
                u[(1, 2)] = 1.0 / stiffness_n_m_rad;
                u
            }
            Element::TranslationalSpring { stiffness_n_m } => {
                let mut u = Matrix4::identity();
                u[(3, 0)] = -stiffness_n_m;
                u
            }
            Element::PlanarRotation {
                angle_rad,
                outboard_mass_kg,
            } => {
                let (s, c) = angle_rad.sin_cos();
                let mut u = Matrix4::identity();
                u[(0, 0)] = c;
                u[(3, 0)] = outboard_mass_kg * omega * omega * s * s / c;
                u[(3, 3)] = 1.0 / c;
                u
            }
        }
    }

    fn validate(&self, index: usize) -> Result<()> {
        let bad = |what: &str, value: f64| Err(element_out_of_range(index, what, value));
        let pos = |v: f64| v.is_finite() && v > 0.0;
        let nonneg = |v: f64| v.is_finite() && v >= 0.0;
        match *self {
            Element::Beam(b) => {
                if !pos(b.length_m) {
                    return bad("beam length_m > 0", b.length_m);
                }
                if !pos(b.mass_per_length_kg_m) {
                    return bad("beam mass_per_length_kg_m > 0", b.mass_per_length_kg_m);
                }
                if !pos(b.flexural_rigidity_n_m2) {
                    return bad("beam flexural_rigidity_n_m2 > 0", b.flexural_rigidity_n_m2);
                }
            }
            Element::PointMass {
                mass_kg,
                rotary_inertia_kg_m2,
            } => {
                if !nonneg(mass_kg) {
                    return bad("mass_kg ≥ 0", mass_kg);
                }
                if !nonneg(rotary_inertia_kg_m2) {
                    return bad("rotary_inertia_kg_m2 ≥ 0", rotary_inertia_kg_m2);
                }
            }
            Element::RigidBody {
                length_m,
                mass_kg,
                cg_offset_m,
                rotary_inertia_kg_m2,
            } => {
                if !pos(length_m) {
                    return bad("rigid body length_m > 0", length_m);
                }
                if !nonneg(mass_kg) {
                    return bad("mass_kg ≥ 0", mass_kg);
                }
                if !(nonneg(cg_offset_m) && cg_offset_m <= length_m) {
                    return bad("cg_offset_m in [0, length_m]", cg_offset_m);
                }
                if !nonneg(rotary_inertia_kg_m2) {
                    return bad("rotary_inertia_kg_m2 ≥ 0", rotary_inertia_kg_m2);
                }
            }
            Element::RotationalSpring { stiffness_n_m_rad } => {
                if !pos(stiffness_n_m_rad) {
                    return bad("stiffness_n_m_rad > 0", stiffness_n_m_rad);
                }
            }
            Element::TranslationalSpring { stiffness_n_m } => {
                if !pos(stiffness_n_m) {
                    return bad("stiffness_n_m > 0", stiffness_n_m);
                }
            }
            Element::PlanarRotation {
                angle_rad,
                outboard_mass_kg,
            } => {
                if !(angle_rad.is_finite() && angle_rad.abs() < 1.5) {
                    return bad("angle_rad in (−1.5, 1.5)", angle_rad);
                }
                if !nonneg(outboard_mass_kg) {
                    return bad("outboard_mass_kg ≥ 0", outboard_mass_kg);
                }
            }
        }
        Ok(())
    }
}

/// Boundary condition at either end of a chain: which two state components vanish.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Boundary {
    /// w = 0, θ = 0.
    Clamped,
    /// w = 0, M = 0.
    Pinned,
    /// M = 0, V = 0.
    Free,
    /// θ = 0, V = 0 (guided: translates without rotating, no transverse force).
    Sliding,
}

impl Boundary {
    /// Indices of the state components that vanish.
    fn zero(self) -> [usize; 2] {
        match self {
            Boundary::Clamped => [0, 1],
            Boundary::Pinned => [0, 2],
            Boundary::Free => [2, 3],
            Boundary::Sliding => [1, 3],
        }
    }

    /// Indices of the state components left unknown.
    fn unknown(self) -> [usize; 2] {
        match self {
            Boundary::Clamped => [2, 3],
            Boundary::Pinned => [1, 3],
            Boundary::Free => [0, 1],
            Boundary::Sliding => [0, 2],
        }
    }
}

/// A chain of elements from base to tip with its boundary conditions (eq. 34–36).
#[derive(Debug, Clone, PartialEq)]
pub struct Chain {
    elements: Vec<Element>,
    base: Boundary,
    tip: Boundary,
}

/// State at one point of a mode shape.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShapePoint {
    /// Displacement w.
    pub displacement: f64,
    /// Slope w′.
    pub slope: f64,
    /// Curvature w″ (M/EI inside a beam, 0 on rigid parts).
    pub curvature: f64,
    /// Bending moment M = EI·w″.
    pub moment: f64,
    /// Shear V = EI·w‴.
    pub shear: f64,
}

/// One mode shape of a chain at a natural frequency (eq. 60–62), evaluable anywhere along
/// the chain in closed form.
#[derive(Debug, Clone, PartialEq)]
pub struct ModeShape {
    omega_rad_s: f64,
    elements: Vec<Element>,
    /// Arc position of each element's base end, m.
    starts_m: Vec<f64>,
    /// State on each element's base side.
    base_states: Vec<Vector4<f64>>,
    /// State past the last element.
    tip_state: Vector4<f64>,
}

impl Chain {
    /// Builds a chain; elements must be physically valid and at least one must have length.
    pub fn new(elements: Vec<Element>, base: Boundary, tip: Boundary) -> Result<Self> {
        for (i, e) in elements.iter().enumerate() {
            e.validate(i)?;
        }
        if !elements.iter().any(|e| e.length_m() > 0.0) {
            return Err(ModelError::Inconsistent {
                field: "chain".into(),
                reason: "a chain needs at least one element with length (a beam or rigid body)"
                    .into(),
            });
        }
        Ok(Self {
            elements,
            base,
            tip,
        })
    }

    /// The elements, base to tip.
    pub fn elements(&self) -> &[Element] {
        &self.elements
    }

    /// Total length along the chain, m.
    pub fn length_m(&self) -> f64 {
        self.elements.iter().map(Element::length_m).sum()
    }

    /// Global transfer matrix U_G(ω): v_tip = U_G·v_base (eq. 34).
    pub fn transfer(&self, omega: f64) -> Matrix4<f64> {
        self.elements
            .iter()
            .fold(Matrix4::identity(), |acc, e| e.transfer(omega) * acc)
    }

    fn reduced(&self, u: &Matrix4<f64>) -> Matrix2<f64> {
        let r = self.tip.zero();
        let c = self.base.unknown();
        Matrix2::new(
            u[(r[0], c[0])],
            u[(r[0], c[1])],
            u[(r[1], c[0])],
            u[(r[1], c[1])],
        )
    }

    /// Characteristic determinant det(subU_G(ω)) (eq. 36); zero at natural frequencies.
    pub fn characteristic(&self, omega: f64) -> f64 {
        self.reduced(&self.transfer(omega)).determinant()
    }

    /// The lowest `count` natural frequencies in (0, `limit_rad_s`], ascending, rad/s.
    ///
    /// Errors if fewer are found below the limit, or if β would grow past the range where
    /// the determinant is meaningful in double precision before the limit (about the eighth
    /// mode of a beam).
    pub fn natural_frequencies(&self, count: usize, limit_rad_s: f64) -> Result<Vec<f64>> {
        let limit_hz = limit_rad_s / std::f64::consts::TAU;
        let kappa: f64 = self
            .elements
            .iter()
            .filter_map(|e| match e {
                Element::Beam(b) => Some(b.beta_per_sqrt_omega()),
                _ => None,
            })
            .sum();
        let sigma_max = limit_rad_s.sqrt();
        // Sweep in σ = √ω, so each beam's β = σ·(l⁴μ/EI)^{1/4} advances evenly; stop at the
        // sweep limit or where β would overflow, whichever comes first, or once enough
        // roots are bracketed.
        let (step, sigma_end) = if kappa > 0.0 {
            (
                SWEEP_STEP_BETA / kappa,
                sigma_max.min(MAX_TOTAL_BETA / kappa),
            )
        } else {
            (sigma_max / LUMPED_SWEEP_STEPS as f64, sigma_max)
        };
        let steps = (sigma_end / step).ceil() as usize;
        let grid = (1..=steps).map(|k| {
            let s = (k as f64 * step).min(sigma_end);
            s * s
        });
        let brackets = sign_change_brackets(|w| self.characteristic(w), grid, count)?;
        if brackets.len() < count {
            if sigma_end < sigma_max {
                return Err(ModelError::SweepIntractable {
                    limit_hz,
                    reason: format!(
                        "found {} of {count} roots before the beams' frequency parameter β reached {MAX_TOTAL_BETA:.0} (at {:.1} Hz), beyond which the transfer-matrix determinant is lost to round-off",
                        brackets.len(),
                        sigma_end * sigma_end / std::f64::consts::TAU
                    ),
                });
            }
            return Err(ModelError::TooFewRoots {
                found: brackets.len(),
                requested: count,
                limit_hz,
            });
        }
        brackets
            .into_iter()
            .map(|(lo, hi)| {
                Ok(brent(
                    |w| self.characteristic(w),
                    lo,
                    hi,
                    ROOT_REL_TOL,
                    0.0,
                )?)
            })
            .collect()
    }

    /// The mode shape at natural frequency `omega_rad_s` (eq. 60–62): the base state's
    /// unknowns are the null vector of the reduced matrix, then the state is carried along.
    pub fn mode_shape(&self, omega_rad_s: f64) -> ModeShape {
        let sub = self.reduced(&self.transfer(omega_rad_s));
        // Null vector of a (numerically) singular 2×2: orthogonal to its larger row.
        let (r0, r1) = if sub.row(0).norm() >= sub.row(1).norm() {
            (sub[(0, 0)], sub[(0, 1)])
        } else {
            (sub[(1, 0)], sub[(1, 1)])
        };
        let (a, b) = if r0 == 0.0 && r1 == 0.0 {
            (1.0, 0.0)
        } else {
            (-r1, r0)
        };
        let mut v = Vector4::zeros();
        let unk = self.base.unknown();
        v[unk[0]] = a;
        v[unk[1]] = b;
        let mut starts_m = Vec::with_capacity(self.elements.len());
        let mut base_states = Vec::with_capacity(self.elements.len());
        let mut s = 0.0;
        for e in &self.elements {
            starts_m.push(s);
            base_states.push(v);
            v = e.transfer(omega_rad_s) * v;
            s += e.length_m();
        }
        ModeShape {
            omega_rad_s,
            elements: self.elements.clone(),
            starts_m,
            base_states,
            tip_state: v,
        }
    }
}

impl ModeShape {
    /// Natural frequency, rad/s.
    pub fn omega_rad_s(&self) -> f64 {
        self.omega_rad_s
    }

    /// State past the last element (what the tip boundary condition constrains).
    pub fn tip_state(&self) -> Vector4<f64> {
        self.tip_state
    }

    /// The shape at arc position `s_m` along the chain. Inside an element with length the
    /// state is exact; at a point shared with a point element the value on the base side of
    /// that point element is returned (e.g. the link's curvature just before a tip mass).
    /// `None` outside [0, length].
    pub fn at(&self, s_m: f64) -> Option<ShapePoint> {
        for (i, e) in self.elements.iter().enumerate() {
            let len = e.length_m();
            let start = self.starts_m[i];
            if len > 0.0 && s_m >= start && s_m <= start + len {
                let x = s_m - start;
                let v = e.transfer_over(x, self.omega_rad_s) * self.base_states[i];
                let curvature = match e {
                    Element::Beam(b) => v[2] / b.flexural_rigidity_n_m2,
                    _ => 0.0,
                };
                return Some(ShapePoint {
                    displacement: v[0],
                    slope: v[1],
                    curvature,
                    moment: v[2],
                    shear: v[3],
                });
            }
        }
        None
    }
}

/// Roots of the classical frequency equation of a uniform clamped–free beam with a tip
/// point mass: 1 + cos β cosh β + (m/μL)·β·(cos β sinh β − sin β cosh β) = 0
/// (e.g. Blevins, *Formulas for Natural Frequency and Mode Shape*, Table 8-8). Returned as
/// frequencies in rad/s; used to check the TMM.
pub fn cantilever_tip_mass_frequencies(
    beam: &BeamSegment,
    tip_mass_kg: f64,
    count: usize,
) -> Vec<f64> {
    let ratio = tip_mass_kg / (beam.mass_per_length_kg_m * beam.length_m);
    let f =
        |b: f64| 1.0 + b.cos() * b.cosh() + ratio * b * (b.cos() * b.sinh() - b.sin() * b.cosh());
    // Scale by e^{-β} to keep the function O(1) for large β.
    let g = |b: f64| f(b) * (-b).exp();
    let grid = (1..=400_000).map(|k| k as f64 * 1e-4);
    let brackets = sign_change_brackets(g, grid, count).unwrap_or_default();
    let kappa = beam.beta_per_sqrt_omega();
    brackets
        .into_iter()
        .filter_map(|(lo, hi)| brent(g, lo, hi, 1e-14, 0.0).ok())
        .map(|beta| (beta / kappa).powi(2))
        .collect()
}

#[cfg(test)]
mod tests;
