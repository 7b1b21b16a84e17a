//! Planar serial chains of links at a fixed joint configuration: the transfer-matrix method
//! of thesis §3.1 (eq. 7–36) carried in the in-plane state of a frame, so that a link's
//! bending can load the next link's axis at any joint angle.
//!
//! **State.** Every element maps the state on its base side to its tip side in the local
//! frame of the link it belongs to: `z = [u, w, ψ, M, V, N]` with u the axial and w the
//! transverse displacement (along the link's tangent t and normal n = t rotated by +90°),
//! ψ = w′ the slope, M = EI·w″, V = EI·w‴, and N the axial force. (w, ψ, M, V) is
//! `model::tmm`'s state and follows its convention; N is the axial component of the same
//! force vector F = N·t + V·n that the base side exerts on the tip side, so that
//! F′ = μω²·r along a link and F jumps by m·ω²·r at a point mass (eq. 17's V row, for both
//! components).
//!
//! **Links** are Euler–Bernoulli beams, axially rigid (u′ = 0, N′ = μω²·u), or massless
//! rigid offsets. **A joint** turns the frame by its angle θ: (u, w) and (N, V) rotate as
//! vectors, M passes, and the slope jumps by M/k for a joint stiffness k (eq. 11 with a real
//! stiffness). Unlike eq. 12, which assumes the outboard link's axis stays nearly along the
//! inboard one (its 1/cos θ fails at 90°), this holds at any angle.
//!
//! The chain is clamped at its base (u = w = ψ = 0) and free at its tip (M = V = N = 0), so
//! the natural frequencies are the roots of the 3×3 determinant of eq. 36's reduced matrix.
//! Not here: the base drive and the assumed-modes model (`model::chain_amm`).

use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};

use super::error::{ModelError, Result};
use super::tmm::{BeamSegment, ROOT_REL_TOL, element_out_of_range};
use crate::linalg::{brent, sign_change_brackets};

/// Sweep step in summed β; roots are ≈ π apart per beam.
const SWEEP_STEP_BETA: f64 = 0.01;
/// Largest summed β (as `model::tmm`: past it the determinant is round-off).
const MAX_TOTAL_BETA: f64 = 24.0;

/// One element of a planar chain.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ChainElement {
    /// A flexible, axially rigid link segment.
    Beam(BeamSegment),
    /// A massless rigid offset along the link, m.
    Offset {
        /// Length, m.
        length_m: f64,
    },
    /// A point mass with rotary inertia (a payload, an elbow motor).
    Mass {
        /// Mass, kg.
        mass_kg: f64,
        /// Rotary inertia, kg·m².
        rotary_inertia_kg_m2: f64,
    },
    /// A revolute joint: the next link turned by `angle_rad`, with rotational stiffness
    /// (`f64::INFINITY` for a locked joint).
    Joint {
        /// Angle of the next link to this one, rad.
        angle_rad: f64,
        /// Joint stiffness, N·m/rad.
        stiffness_n_m_rad: f64,
    },
}

impl ChainElement {
    /// Length along the chain, m.
    pub fn length_m(&self) -> f64 {
        match *self {
            ChainElement::Beam(b) => b.length_m,
            ChainElement::Offset { length_m } => length_m,
            _ => 0.0,
        }
    }

    /// Transfer matrix over the first `x` metres of the element (all of a point element).
    pub fn transfer_over(&self, x: f64, omega: f64) -> Matrix6<f64> {
        let w2 = omega * omega;
        let mut t = Matrix6::identity();
        match *self {
            ChainElement::Beam(b) => {
                let bend = b.transfer_over(x, omega);
                t.view_mut((1, 1), (4, 4)).copy_from(&bend);
                // Axially rigid: u constant, N′ = μω²u.
                t[(5, 0)] = b.mass_per_length_kg_m * x * w2;
            }
            ChainElement::Offset { .. } => {
                t[(1, 2)] = x;
                t[(3, 4)] = x;
            }
            ChainElement::Mass {
                mass_kg,
                rotary_inertia_kg_m2,
            } => {
                t[(5, 0)] = mass_kg * w2;
                t[(4, 1)] = mass_kg * w2;
                t[(3, 2)] = -rotary_inertia_kg_m2 * w2;
            }
            ChainElement::Joint {
                angle_rad,
                stiffness_n_m_rad,
            } => {
                let (s, c) = angle_rad.sin_cos();
                // (u, w) and (N, V) in the next link's frame: rotated by −θ.
                t[(0, 0)] = c;
                t[(0, 1)] = s;
                t[(1, 0)] = -s;
                t[(1, 1)] = c;
                t[(5, 5)] = c;
                t[(5, 4)] = s;
                t[(4, 5)] = -s;
                t[(4, 4)] = c;
                if stiffness_n_m_rad.is_finite() {
                    t[(2, 3)] = 1.0 / stiffness_n_m_rad;
                }
            }
        }
        t
    }

    fn check(&self, index: usize) -> Result<()> {
        let bad = |what: &str, value: f64| Err(element_out_of_range(index, what, value));
        let pos = |v: f64| v.is_finite() && v > 0.0;
        let nonneg = |v: f64| v.is_finite() && v >= 0.0;
        match *self {
            ChainElement::Beam(b) => {
                for (what, v) in [
                    ("beam length_m > 0", b.length_m),
                    ("beam mass_per_length_kg_m > 0", b.mass_per_length_kg_m),
                    ("beam flexural_rigidity_n_m2 > 0", b.flexural_rigidity_n_m2),
                ] {
                    if !pos(v) {
                        return bad(what, v);
                    }
                }
            }
            ChainElement::Offset { length_m } if !pos(length_m) => {
                return bad("offset length_m > 0", length_m);
            }
            ChainElement::Mass {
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
            ChainElement::Joint {
                angle_rad,
                stiffness_n_m_rad,
            } => {
                if !(angle_rad.is_finite() && angle_rad.abs() <= std::f64::consts::PI) {
                    return bad("joint angle_rad in [−π, π]", angle_rad);
                }
                if stiffness_n_m_rad.is_nan() || stiffness_n_m_rad <= 0.0 {
                    return bad("joint stiffness_n_m_rad > 0", stiffness_n_m_rad);
                }
            }
            _ => {}
        }
        Ok(())
    }
}

/// A chain clamped at its base and free at its tip.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanarChain {
    elements: Vec<ChainElement>,
}

/// The state at one point of a mode shape, with the point's link orientation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChainPoint {
    /// Arc length from the base, m.
    pub arc_m: f64,
    /// The local link's angle to the first link, rad (the sum of the joint angles so far).
    pub angle_rad: f64,
    /// The point's undeformed position from the base, m, in the chain's frame (the first
    /// link along +x).
    pub position_m: [f64; 2],
    /// `[u, w, ψ, M, V, N]` in the local frame.
    pub state: Vector6<f64>,
    /// w″ (curvature), 1/m: M/EI on a beam, 0 elsewhere.
    pub curvature: f64,
}

impl PlanarChain {
    /// A checked chain (at least one beam).
    pub fn new(elements: Vec<ChainElement>) -> Result<Self> {
        for (i, e) in elements.iter().enumerate() {
            e.check(i)?;
        }
        if !elements.iter().any(|e| matches!(e, ChainElement::Beam(_))) {
            return Err(ModelError::inconsistent(
                "links",
                "a chain needs at least one flexible link",
            ));
        }
        Ok(Self { elements })
    }

    /// The elements, base to tip.
    pub fn elements(&self) -> &[ChainElement] {
        &self.elements
    }

    /// Total arc length, m.
    pub fn length_m(&self) -> f64 {
        self.elements.iter().map(ChainElement::length_m).sum()
    }

    /// Base-to-tip transfer matrix at ω.
    pub fn transfer(&self, omega: f64) -> Matrix6<f64> {
        self.elements.iter().fold(Matrix6::identity(), |acc, e| {
            e.transfer_over(e.length_m(), omega) * acc
        })
    }

    /// Rows M, V, N of the tip against columns M, V, N of the base (clamped base, free tip).
    fn reduced(&self, omega: f64) -> Matrix3<f64> {
        self.transfer(omega).fixed_view::<3, 3>(3, 3).into_owned()
    }

    /// The characteristic determinant; zero at the natural frequencies.
    pub fn characteristic(&self, omega: f64) -> f64 {
        self.reduced(omega).determinant()
    }

    /// The lowest `count` natural frequencies below `limit_rad_s`, rad/s, ascending.
    pub fn natural_frequencies(&self, count: usize, limit_rad_s: f64) -> Result<Vec<f64>> {
        let kappa: f64 = self
            .elements
            .iter()
            .filter_map(|e| match e {
                ChainElement::Beam(b) => Some(b.beta_per_sqrt_omega()),
                _ => None,
            })
            .sum();
        let sigma_end = limit_rad_s.sqrt().min(MAX_TOTAL_BETA / kappa);
        let step = SWEEP_STEP_BETA / kappa;
        let steps = (sigma_end / step).ceil() as usize;
        let grid = (1..=steps).map(|k| {
            let s = (k as f64 * step).min(sigma_end);
            s * s
        });
        let brackets = sign_change_brackets(|w| self.characteristic(w), grid, count)?;
        if brackets.len() < count {
            return Err(ModelError::TooFewRoots {
                found: brackets.len(),
                requested: count,
                limit_hz: sigma_end * sigma_end / std::f64::consts::TAU,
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

    /// The base state of the mode at a natural frequency: [0, 0, 0, M, V, N] with (M, V, N)
    /// the reduced matrix's null vector (its smallest right singular vector), unit norm.
    pub fn base_state(&self, omega_rad_s: f64) -> Vector6<f64> {
        let sub = self.reduced(omega_rad_s);
        let svd = sub.svd(false, true);
        let v_t = svd.v_t.unwrap_or_else(Matrix3::identity);
        let k = svd.singular_values.imin();
        let null = Vector3::new(v_t[(k, 0)], v_t[(k, 1)], v_t[(k, 2)]);
        Vector6::new(0.0, 0.0, 0.0, null[0], null[1], null[2])
    }

    /// The state of the mode with base state `base` at arc length `arc_m` (clamped to the
    /// chain), with the local link's angle and curvature. At a joint's arc length the point
    /// is on the inboard side.
    pub fn at(&self, omega_rad_s: f64, base: &Vector6<f64>, arc_m: f64) -> ChainPoint {
        let target = arc_m.clamp(0.0, self.length_m());
        let mut z = *base;
        let mut s = 0.0;
        let mut angle = 0.0f64;
        let mut position = [0.0, 0.0];
        let along =
            |p: [f64; 2], angle: f64, d: f64| [p[0] + d * angle.cos(), p[1] + d * angle.sin()];
        for e in &self.elements {
            let l = e.length_m();
            if l > 0.0 && s + l >= target {
                let x = target - s;
                let z = e.transfer_over(x, omega_rad_s) * z;
                let curvature = match e {
                    ChainElement::Beam(b) => z[3] / b.flexural_rigidity_n_m2,
                    _ => 0.0,
                };
                return ChainPoint {
                    arc_m: target,
                    angle_rad: angle,
                    position_m: along(position, angle, x),
                    state: z,
                    curvature,
                };
            }
            z = e.transfer_over(l, omega_rad_s) * z;
            position = along(position, angle, l);
            if let ChainElement::Joint { angle_rad, .. } = e {
                angle += angle_rad;
            }
            s += l;
        }
        ChainPoint {
            arc_m: target,
            angle_rad: angle,
            position_m: position,
            state: z,
            curvature: 0.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::tmm::cantilever_tip_mass_frequencies;

    fn beam(length_m: f64) -> BeamSegment {
        // FLASHMan's link section (Table 1): 38.1 × 3.17 mm aluminium.
        BeamSegment {
            length_m,
            mass_per_length_kg_m: 2700.0 * 0.0381 * 0.00317,
            flexural_rigidity_n_m2: 7e10 * 0.0381 * 0.00317f64.powi(3) / 12.0,
        }
    }

    #[test]
    fn a_straight_locked_chain_is_one_cantilever() {
        // Two 0.21 m links with a locked straight joint and a 0.281 kg tip: the 0.42 m
        // cantilever's closed-form roots (1e-9).
        let chain = PlanarChain::new(vec![
            ChainElement::Beam(beam(0.21)),
            ChainElement::Joint {
                angle_rad: 0.0,
                stiffness_n_m_rad: f64::INFINITY,
            },
            ChainElement::Beam(beam(0.21)),
            ChainElement::Mass {
                mass_kg: 0.281,
                rotary_inertia_kg_m2: 0.0,
            },
        ])
        .unwrap();
        let got = chain.natural_frequencies(3, 1e5).unwrap();
        let want = cantilever_tip_mass_frequencies(&beam(0.42), 0.281, 3);
        for (g, w) in got.iter().zip(&want) {
            assert!((g / w - 1.0).abs() < 1e-9, "{g} vs {w}");
        }
    }

    #[test]
    fn a_right_angle_elbow_loads_the_first_link_with_the_whole_second_link() {
        // Elbow at 90° with a locked joint, massless second link ending in a point mass m:
        // link 1 bending carries m axially along link 2, so its first mode is the
        // cantilever with tip mass m (link 2 massless and rigid: w₂ of the mass is link 1's
        // tip rotation times the offset, which a point mass at the elbow would not have;
        // with a short offset the frequency approaches that cantilever's).
        let tiny = 1e-6;
        let chain = PlanarChain::new(vec![
            ChainElement::Beam(beam(0.3)),
            ChainElement::Joint {
                angle_rad: std::f64::consts::FRAC_PI_2,
                stiffness_n_m_rad: f64::INFINITY,
            },
            ChainElement::Offset { length_m: tiny },
            ChainElement::Mass {
                mass_kg: 0.5,
                rotary_inertia_kg_m2: 0.0,
            },
        ])
        .unwrap();
        let got = chain.natural_frequencies(1, 1e5).unwrap();
        let want = cantilever_tip_mass_frequencies(&beam(0.3), 0.5, 1);
        assert!((got[0] / want[0] - 1.0).abs() < 1e-6, "{got:?} vs {want:?}");
    }

    #[test]
    fn a_mode_shape_meets_the_free_tip() {
        let chain = PlanarChain::new(vec![
            ChainElement::Beam(beam(0.25)),
            ChainElement::Joint {
                angle_rad: 1.0,
                stiffness_n_m_rad: 40.0,
            },
            ChainElement::Beam(beam(0.2)),
            ChainElement::Mass {
                mass_kg: 0.2,
                rotary_inertia_kg_m2: 1e-4,
            },
        ])
        .unwrap();
        for w in chain.natural_frequencies(3, 1e5).unwrap() {
            let base = chain.base_state(w);
            let tip = chain.at(w, &base, chain.length_m()).state;
            let after = ChainElement::Mass {
                mass_kg: 0.2,
                rotary_inertia_kg_m2: 1e-4,
            }
            .transfer_over(0.0, w)
                * tip;
            let scale = tip.amax();
            for k in 3..6 {
                assert!(after[k].abs() < 1e-7 * scale.max(1.0), "{w}: {after}");
            }
        }
    }

    #[test]
    fn clamped_two_link_frequencies_match_an_independent_fe_model_at_every_elbow_angle() {
        // Links 0.25 m and 0.2 m (FLASHMan's section), a 40 N·m/rad elbow carrying a
        // 0.1 kg motor, 0.2 kg payload; elbow angles from −120° to 150°. The frame FE model
        // (40 elements per link, the real EA) against the TMM: the lowest three modes within
        // 1e-3. Measured: the first two within 4e-5, the third within 4e-4 (at 150°, where
        // the FE's finite EA matters most); the first mode runs from 4.45 Hz straight to
        // 7.93 Hz folded at 150°, and ±120° agree (the chain's mirror image).
        use crate::model::chain_fe::{FeBase, FeLink, frequencies};
        let b1 = beam(0.25);
        let b2 = beam(0.2);
        let ea = 7e10 * 0.0381 * 0.00317;
        for deg in [-120.0f64, 0.0, 30.0, 60.0, 90.0, 120.0, 150.0] {
            let angle = deg.to_radians();
            let chain = PlanarChain::new(vec![
                ChainElement::Beam(b1),
                ChainElement::Mass {
                    mass_kg: 0.1,
                    rotary_inertia_kg_m2: 0.0,
                },
                ChainElement::Joint {
                    angle_rad: angle,
                    stiffness_n_m_rad: 40.0,
                },
                ChainElement::Beam(b2),
                ChainElement::Mass {
                    mass_kg: 0.2,
                    rotary_inertia_kg_m2: 0.0,
                },
            ])
            .unwrap();
            let tmm = chain.natural_frequencies(3, 1e5).unwrap();
            let link = |b: BeamSegment, joint: f64, mass: f64| FeLink {
                length_m: b.length_m,
                mass_per_length_kg_m: b.mass_per_length_kg_m,
                flexural_rigidity_n_m2: b.flexural_rigidity_n_m2,
                axial_rigidity_n: ea,
                joint_angle_rad: joint,
                joint_stiffness_n_m_rad: 40.0,
                joint_mass_kg: mass,
            };
            let fe = frequencies(
                &[link(b1, 0.0, 0.0), link(b2, angle, 0.1)],
                FeBase::Clamped,
                0.3,
                0.2,
                0.0,
                40,
                3,
            );
            for (t, f) in tmm.iter().zip(&fe) {
                assert!((t / f - 1.0).abs() < 1e-3, "{deg}°: TMM {tmm:?} FE {fe:?}");
            }
        }
    }
}
