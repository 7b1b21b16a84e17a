//! Assumed-modes model M·q̈ + C·q̇ + K·q = Q·u of a drive plus flexible link
//! (thesis §3.2.1 eq. 39–55 for the rotary link, §3.5 eq. 63–113 for the gantry).
//!
//! Generalised coordinates q = [q₀, q_f1, …, q_fn]: q₀ is the rigid (drive) coordinate —
//! cart position x_c for a gantry, hub angle θ for a rotary link — and q_fi the amplitudes of
//! the shape functions ψ_i. A link point at y moves by u(y) = r(y)·q₀ + Σψ_i(y)·q_fi with
//! r(y) = 1 (gantry) or r(y) = y (rotary), so with β(y) = [r(y), ψ_1(y), …, ψ_n(y)]:
//!
//! - M = m₀·e₀e₀ᵀ + ∫₀ᴸ μ·β·βᵀ dy + m_p·β(L)β(L)ᵀ + J_p·β′(L)β′(L)ᵀ, which is eq. (90)–(92)
//!   (W_i = ρA∫ψ_i + m_pψ_i(L)) for the gantry and eq. (45)–(48) for the rotary link;
//! - K = k₀·e₀e₀ᵀ + EI∫β″β″ᵀ (eq. 97–98, 110; k₀ = K_belt, k_j, or 0 for torque input);
//! - C = c₀·e₀e₀ᵀ + γ·EI∫β″β″ᵀ (eq. 102–103, 111, 53–54): the "loss factor" as
//!   stiffness-proportional damping, as Appendix B applies it;
//! - Q = k₀·e₀ for a displacement/angle input (eq. 112), Q = β′(0) for a hub torque (eq. 55).
//!
//! Integrals use composite Gauss–Legendre quadrature.
//!
//! Math note: Appendix B integrates ρA·ψ_i(y)·y for W_i — the rotary link's eq. (46) — although
//! the gantry's eq. (91) has no factor y. We follow eq. (91), which the Lagrangian derivation
//! (eq. 82) gives.

use nalgebra::{DMatrix, DVector};

use super::basis::ShapeFunctions;
use super::robot::{LinkSpec, Robot, TipSpec};
use crate::linalg::GaussLegendre;

/// Quadrature: panels × points per panel (96 points, as the reference vectors use).
const QUAD_PANELS: usize = 4;
const QUAD_ORDER: usize = 24;

/// What the rigid coordinate q₀ is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RigidCoordinate {
    /// Cart translation x_c, m: r(y) = 1.
    CartTranslation,
    /// Hub rotation θ, rad: r(y) = y (small angles, tangential motion).
    HubRotation,
}

impl RigidCoordinate {
    /// (r(y), r′(y)).
    pub fn influence(self, y: f64) -> (f64, f64) {
        match self {
            RigidCoordinate::CartTranslation => (1.0, 0.0),
            RigidCoordinate::HubRotation => (y, 1.0),
        }
    }
}

/// Second-order model M·q̈ + C·q̇ + K·q = Q·u.
#[derive(Debug, Clone, PartialEq)]
pub struct MechanicalModel {
    /// Mass matrix M (symmetric positive definite).
    pub mass: DMatrix<f64>,
    /// Damping matrix C.
    pub damping: DMatrix<f64>,
    /// Stiffness matrix K (symmetric positive semidefinite).
    pub stiffness: DMatrix<f64>,
    /// Input vector Q.
    pub input: DVector<f64>,
    /// The rigid coordinate, if any (index 0).
    pub rigid: Option<RigidCoordinate>,
}

/// β(y), β′(y), β″(y) stacked for the rigid coordinate (if any) and the shape functions.
pub(crate) fn influence(
    rigid: Option<RigidCoordinate>,
    basis: &ShapeFunctions,
    y: f64,
) -> (DVector<f64>, DVector<f64>, DVector<f64>) {
    let off = usize::from(rigid.is_some());
    let n = off + basis.len();
    let mut v = DVector::zeros(n);
    let mut s = DVector::zeros(n);
    let mut c = DVector::zeros(n);
    if let Some(r) = rigid {
        let (rv, rs) = r.influence(y);
        v[0] = rv;
        s[0] = rs;
    }
    for i in 0..basis.len() {
        let e = basis.eval(i, y);
        v[off + i] = e.value;
        s[off + i] = e.slope;
        c[off + i] = e.curvature;
    }
    (v, s, c)
}

/// Mass and (link-only) stiffness from the link, tip body and basis.
fn link_blocks(
    link: &LinkSpec,
    tip: &TipSpec,
    basis: &ShapeFunctions,
    rigid: Option<RigidCoordinate>,
) -> (DMatrix<f64>, DMatrix<f64>) {
    let n = usize::from(rigid.is_some()) + basis.len();
    let mu = link.mass_per_length_kg_m();
    let ei = link.flexural_rigidity_n_m2();
    let l = link.length_m;
    let mut m = DMatrix::zeros(n, n);
    let mut k = DMatrix::zeros(n, n);
    for (y, w) in GaussLegendre::new(QUAD_ORDER).composite(0.0, l, QUAD_PANELS) {
        let (v, _, c) = influence(rigid, basis, y);
        m.ger(w * mu, &v, &v, 1.0);
        k.ger(w * ei, &c, &c, 1.0);
    }
    let (v, s, _) = influence(rigid, basis, l);
    m.ger(tip.mass_kg, &v, &v, 1.0);
    m.ger(tip.rotary_inertia_kg_m2, &s, &s, 1.0);
    (m, k)
}

impl MechanicalModel {
    /// The full drive + link model of a robot (eq. 109–113 or 45–55).
    pub fn assemble(robot: &Robot, basis: &ShapeFunctions) -> Self {
        let (rigid, m0, c0, k0) = robot.drive().rigid_terms();
        let (mut mass, k_link) = link_blocks(robot.link(), robot.tip(), basis, Some(rigid));
        mass[(0, 0)] += m0;
        let mut damping = &k_link * robot.link().structural_damping_s;
        damping[(0, 0)] = c0;
        let mut stiffness = k_link;
        stiffness[(0, 0)] += k0;
        let n = mass.nrows();
        let input = match robot.drive().drive_stiffness() {
            Some(k) => {
                let mut q = DVector::zeros(n);
                q[0] = k;
                q
            }
            // Hub torque: generalised force β′(0) (eq. 55; ψ′(0) = 0 for clamped bases).
            None => influence(Some(rigid), basis, 0.0).1,
        };
        Self {
            mass,
            damping,
            stiffness,
            input,
            rigid: Some(rigid),
        }
    }

    /// The link alone, clamped at its base (no rigid coordinate, no input): the AMM side of
    /// the Table 2 comparison.
    pub fn clamped_link(link: &LinkSpec, tip: &TipSpec, basis: &ShapeFunctions) -> Self {
        let (mass, stiffness) = link_blocks(link, tip, basis, None);
        let damping = &stiffness * link.structural_damping_s;
        let n = mass.nrows();
        Self {
            mass,
            damping,
            stiffness,
            input: DVector::zeros(n),
            rigid: None,
        }
    }

    /// Number of generalised coordinates.
    pub fn dof(&self) -> usize {
        self.mass.nrows()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::basis::clamped_link_chain;
    use crate::model::robot::tests::flashman_spec;

    #[test]
    fn gantry_mass_matrix_has_eq90_structure() {
        let robot = Robot::new(flashman_spec()).unwrap();
        let basis = ShapeFunctions::Polynomial {
            length_m: 0.42,
            count: 2,
        };
        let mm = MechanicalModel::assemble(&robot, &basis);
        let mu = robot.link().mass_per_length_kg_m();
        let l = 0.42;
        // M00 = m_c + ρAL + m_p; W_1 = ρA·L/3 + m_p (ψ₁ = (y/L)²); H_11 = ρA·L/5 + m_p.
        assert!((mm.mass[(0, 0)] - (10.0 + mu * l + 0.281)).abs() < 1e-12);
        assert!((mm.mass[(0, 1)] - (mu * l / 3.0 + 0.281)).abs() < 1e-12);
        assert!((mm.mass[(1, 1)] - (mu * l / 5.0 + 0.281)).abs() < 1e-12);
        // k_11 = EI·∫(2/L²)² = 4EI/L³; C = γK off the drive, cart damper at (0,0).
        let ei = robot.link().flexural_rigidity_n_m2();
        assert!((mm.stiffness[(1, 1)] - 4.0 * ei / l.powi(3)).abs() < 1e-9);
        assert!((mm.damping[(1, 1)] - 0.0025 * mm.stiffness[(1, 1)]).abs() < 1e-12);
        assert_eq!(mm.damping[(0, 0)], 100.0);
        assert!((mm.input[0] - robot.drive().drive_stiffness().unwrap()).abs() < 1e-9);
        assert_eq!(mm.input[1], 0.0);
        assert!((&mm.mass - mm.mass.transpose()).norm() < 1e-15);
    }

    #[test]
    fn quadrature_is_converged_for_four_tmm_modes() {
        let robot = Robot::new(flashman_spec()).unwrap();
        let chain = clamped_link_chain(robot.link(), robot.tip()).unwrap();
        let w = chain
            .natural_frequencies(4, std::f64::consts::TAU * 3000.0)
            .unwrap();
        let basis = ShapeFunctions::tmm(&chain, &w).unwrap();
        let (m96, k96) = link_blocks(
            robot.link(),
            robot.tip(),
            &basis,
            Some(RigidCoordinate::CartTranslation),
        );
        // Reference with twice the panels.
        let mu = robot.link().mass_per_length_kg_m();
        let ei = robot.link().flexural_rigidity_n_m2();
        let mut m = DMatrix::zeros(5, 5);
        let mut k = DMatrix::zeros(5, 5);
        for (y, wt) in GaussLegendre::new(32).composite(0.0, 0.42, 8) {
            let (v, _, c) = influence(Some(RigidCoordinate::CartTranslation), &basis, y);
            m.ger(wt * mu, &v, &v, 1.0);
            k.ger(wt * ei, &c, &c, 1.0);
        }
        let (v, _, _) = influence(Some(RigidCoordinate::CartTranslation), &basis, 0.42);
        m.ger(0.281, &v, &v, 1.0);
        assert!((&m96 - &m).norm() < 1e-12 * m.norm());
        assert!((&k96 - &k).norm() < 1e-11 * k.norm());
        // TMM shapes are orthogonal w.r.t. the clamped link's mass and stiffness.
        for i in 1..5 {
            for j in 1..5 {
                if i != j {
                    assert!(
                        m96[(i, j)].abs() < 1e-9 * m96[(i, i)],
                        "M[{i},{j}] = {}",
                        m96[(i, j)]
                    );
                    assert!(
                        k96[(i, j)].abs() < 1e-9 * k96[(i, i)],
                        "K[{i},{j}] = {}",
                        k96[(i, j)]
                    );
                }
            }
        }
    }
}
