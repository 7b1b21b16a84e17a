//! A serial chain of links on a belt-driven cart or a hub, linearised about a joint
//! configuration: the clamped modes of the chain at that pose (`model::chain`, transfer
//! matrices) as the assumed modes, with the base's rigid coordinate (thesis §3.5's gantry,
//! eq. 105–113, or §3.2.1's hub, eq. 39–55, with the single link replaced by the chain).
//!
//! Coordinates q = [x, η₁…η_m]: every point of the chain moves by x·g(s) + Σ η_i·r_i(s), r_i
//! the i-th clamped mode's displacement vector (u·t + w·n in the local link frame) and g the
//! rigid coordinate's field: e_x for the cart's translation, e_z × p(s) for the hub's angle
//! (p the point's position from the hub, with every body also turning by x). Then (eq. 63–113
//! with the chain's integrals; ρ = 0 for the cart, 1 for the hub)
//!
//! ```text
//! M_xx = m₀ + ∫μ g·g + Σ(m_k g·g + J_k ρ²)    M_xi = ∫μ g·r_i + Σ(m_k g·r_i + J_k ρ ψ_i)(s_k)
//! M_ij = ∫μ r_i·r_j + Σ (m_k r_i·r_j + J_k ψ_i ψ_j)(s_k)
//! K_xx = k₀                  K_ij = ∫EI w_i″w_j″ + Σ_joints M_i M_j / k_joint
//! C_xx = c₀                  C_ij = Σ_links γ ∫EI w_i″w_j″        Q = [k₀, 0…]
//! ```
//!
//! with (m₀, c₀, k₀) = (m_cart, c_cart, K_belt) and the input u the belt displacement, or
//! (J_hub, c_j, k_j) and u the motor angle (a torque drive: k₀ = 0, Q = e₀, a rigid-body
//! mode). The clamped modes are K- and M-orthogonal on the chain alone (K_ij = ω_i²·M_ij
//! without the base), which a test checks as the quadrature's accuracy. A sensor's row is the
//! displacement along its link's normal (its sensing axis): β(s) = [g·n(s), w₁(s)…w_m(s)].
//!
//! The elbow joints hold their angles (their motors' position loops are taken as stiff
//! against the links' modes; the joint's compliance is its stiffness): the base's drive is
//! the one input. Not here: gravity (the chain moves in a horizontal plane), the hub's
//! centrifugal stiffening (small angular rates, as in §3.2.1), and anything that varies the
//! pose during a run (`model::ChainRobot::with_pose` builds the model at another one).

use nalgebra::{DMatrix, DVector, Vector6};

use super::amm::{MechanicalModel, RigidCoordinate};
use super::chain::{ChainElement, ChainPoint, PlanarChain};
use super::error::{Bound, ModelError, Result, check_count, check_range};
use super::modal::ModalModel;
use super::robot::{DriveSpec, LinkSpec, MAX_SENSORS, SensorSpec, TipSpec, check_sensor};
use super::tmm::BeamSegment;
use crate::linalg::GaussLegendre;

/// Largest number of links.
pub const MAX_LINKS: usize = 6;
/// Largest number of clamped chain modes kept.
pub const MAX_CHAIN_MODES: usize = 6;
/// Gauss–Legendre order and panels per link for the integrals.
const QUAD_ORDER: usize = 16;
const QUAD_PANELS: usize = 8;
/// The first link points along −y; the cart runs along x, the first link's normal.
const BASE_ANGLE_RAD: f64 = -std::f64::consts::FRAC_PI_2;

/// One link and the joint at its base (the first link's joint fields are unused: it is
/// clamped to the cart).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChainLink {
    /// Its geometry and material (`structural_damping_s` is its C = γK).
    pub link: LinkSpec,
    /// A rigid link: its mass lumped at its middle with the inertia of a uniform bar.
    pub rigid: bool,
    /// The joint angle to the previous link at the configured pose, rad.
    pub joint_angle_rad: f64,
    /// The joint's stiffness, N·m/rad.
    pub joint_stiffness_n_m_rad: f64,
    /// Mass at the joint (its motor), kg.
    pub joint_mass_kg: f64,
}

/// What a user says about a chain on a cart.
#[derive(Debug, Clone, PartialEq)]
pub struct ChainSpec {
    /// Human-readable name.
    pub name: String,
    /// What moves the chain's base: a cart on a belt or a hub (the single link's drives).
    pub drive: DriveSpec,
    /// Links, base to tip.
    pub links: Vec<ChainLink>,
    /// The payload at the tip.
    pub tip: TipSpec,
    /// Clamped chain modes kept.
    pub modes: usize,
    /// The transfer-matrix sweep's limit, Hz.
    pub sweep_limit_hz: f64,
    /// Sensors; `location_m` is the arc length from the cart along the chain (a point at a
    /// joint belongs to the inboard link).
    pub sensors: Vec<SensorSpec>,
}

/// A validated chain robot.
#[derive(Debug, Clone, PartialEq)]
pub struct ChainRobot {
    spec: ChainSpec,
}

/// The chain's clamped modes, evaluated along the arc for `ModalModel`'s rows.
#[derive(Debug, Clone, PartialEq)]
pub struct ChainShapes {
    chain: PlanarChain,
    /// The base's rigid coordinate: the cart's translation or the hub's rotation.
    rigid: RigidCoordinate,
    omegas: Vec<f64>,
    /// Each mode's base state, scaled to unit modal mass on the chain.
    bases: Vec<Vector6<f64>>,
}

impl ChainShapes {
    /// Arc length of the chain, m.
    pub fn length_m(&self) -> f64 {
        self.chain.length_m()
    }

    /// β(s), β′(s), β″(s) in [x, η₁…]: displacement along the local normal, slope and
    /// curvature at arc length `s_m`.
    pub fn rows(&self, s_m: f64) -> (DVector<f64>, DVector<f64>, DVector<f64>) {
        let m = self.omegas.len();
        let (mut v, mut sl, mut c) = (
            DVector::zeros(m + 1),
            DVector::zeros(m + 1),
            DVector::zeros(m + 1),
        );
        for (i, (&w, base)) in self.omegas.iter().zip(&self.bases).enumerate() {
            let p = self.chain.at(w, base, s_m);
            if i == 0 {
                let (g, rotation) = rigid_field(self.rigid, &p);
                let a = BASE_ANGLE_RAD + p.angle_rad;
                v[0] = -a.sin() * g[0] + a.cos() * g[1]; // g · n
                sl[0] = rotation;
            }
            v[i + 1] = p.state[1];
            sl[i + 1] = p.state[2];
            c[i + 1] = p.curvature;
        }
        (v, sl, c)
    }
}

/// The rigid coordinate's displacement vector (global frame) and rotation at a point of the
/// chain: the cart's e_x and 0; the hub's e_z × p (p the point's position from the hub)
/// and 1.
fn rigid_field(rigid: RigidCoordinate, p: &ChainPoint) -> ([f64; 2], f64) {
    match rigid {
        RigidCoordinate::CartTranslation => ([1.0, 0.0], 0.0),
        RigidCoordinate::HubRotation => {
            let (sb, cb) = BASE_ANGLE_RAD.sin_cos();
            let [x, y] = p.position_m;
            let (gx, gy) = (x * cb - y * sb, x * sb + y * cb);
            ([-gy, gx], 1.0)
        }
    }
}

fn positive(field: &str, v: f64, hi: f64, unit: &str) -> Result<()> {
    check_range(field, v, Bound::Open(0.0), Bound::Closed(hi), unit)
}

impl ChainRobot {
    /// Checks every value of `spec`.
    pub fn new(spec: ChainSpec) -> Result<Self> {
        check_count("links (count)", spec.links.len(), 2, MAX_LINKS)?;
        check_count("basis.modes", spec.modes, 1, MAX_CHAIN_MODES)?;
        spec.drive.check()?;
        positive("basis.sweep_limit_hz", spec.sweep_limit_hz, 1e5, "Hz")?;
        for (i, l) in spec.links.iter().enumerate() {
            let f = |k: &str| format!("links[{i}].{k}");
            positive(&f("length_m"), l.link.length_m, 50.0, "m")?;
            positive(
                &f("youngs_modulus_pa"),
                l.link.youngs_modulus_pa,
                1e13,
                "Pa",
            )?;
            positive(&f("density_kg_m3"), l.link.density_kg_m3, 1e5, "kg/m³")?;
            positive(&f("area_m2"), l.link.section.area_m2(), 1.0, "m²")?;
            positive(
                &f("area_moment_m4"),
                l.link.section.area_moment_m4(),
                1.0,
                "m⁴",
            )?;
            check_range(
                &f("structural_damping_s"),
                l.link.structural_damping_s,
                Bound::Closed(0.0),
                Bound::Closed(1.0),
                "s",
            )?;
            if i > 0 {
                check_range(
                    &f("joint.angle_rad"),
                    l.joint_angle_rad,
                    Bound::Closed(-std::f64::consts::PI),
                    Bound::Closed(std::f64::consts::PI),
                    "rad",
                )?;
                if l.joint_stiffness_n_m_rad != f64::INFINITY {
                    positive(
                        &f("joint.stiffness_n_m_rad"),
                        l.joint_stiffness_n_m_rad,
                        1e9,
                        "N·m/rad",
                    )?;
                }
                check_range(
                    &f("joint.mass_kg"),
                    l.joint_mass_kg,
                    Bound::Closed(0.0),
                    Bound::Closed(1e3),
                    "kg",
                )?;
            }
        }
        if spec.links.iter().all(|l| l.rigid) {
            return Err(ModelError::inconsistent(
                "links",
                "a chain needs at least one flexible link",
            ));
        }
        check_range(
            "tip.mass_kg",
            spec.tip.mass_kg,
            Bound::Closed(0.0),
            Bound::Closed(1e3),
            "kg",
        )?;
        check_range(
            "tip.rotary_inertia_kg_m2",
            spec.tip.rotary_inertia_kg_m2,
            Bound::Closed(0.0),
            Bound::Closed(1e3),
            "kg·m²",
        )?;
        let length: f64 = spec.links.iter().map(|l| l.link.length_m).sum();
        check_count("sensors (count)", spec.sensors.len(), 0, MAX_SENSORS)?;
        for (i, s) in spec.sensors.iter().enumerate() {
            check_sensor(i, s, &spec.sensors[..i], length)?;
        }
        Ok(Self { spec })
    }

    /// The validated description.
    pub fn spec(&self) -> &ChainSpec {
        &self.spec
    }

    /// The sensors.
    pub fn sensors(&self) -> &[SensorSpec] {
        &self.spec.sensors
    }

    /// The joint angles of the configured pose, rad (one per joint, base to tip).
    pub fn pose_rad(&self) -> Vec<f64> {
        self.spec.links[1..]
            .iter()
            .map(|l| l.joint_angle_rad)
            .collect()
    }

    /// The same robot at another pose (one angle per joint), checked.
    pub fn with_pose(&self, angles_rad: &[f64]) -> Result<Self> {
        check_count(
            "pose (joints)",
            angles_rad.len(),
            self.spec.links.len() - 1,
            self.spec.links.len() - 1,
        )?;
        let mut spec = self.spec.clone();
        for (l, &a) in spec.links[1..].iter_mut().zip(angles_rad) {
            l.joint_angle_rad = a;
        }
        Self::new(spec)
    }

    /// The same robot with another payload, checked.
    pub fn with_tip_mass(&self, mass_kg: f64) -> Result<Self> {
        let mut spec = self.spec.clone();
        spec.tip.mass_kg = mass_kg;
        Self::new(spec)
    }

    /// The transfer-matrix chain clamped at the cart, and each beam's structural damping in
    /// element order.
    pub fn clamped_chain(&self) -> Result<(PlanarChain, Vec<f64>)> {
        let mut elements = Vec::new();
        let mut gammas = Vec::new();
        for (i, l) in self.spec.links.iter().enumerate() {
            if i > 0 {
                if l.joint_mass_kg > 0.0 {
                    elements.push(ChainElement::Mass {
                        mass_kg: l.joint_mass_kg,
                        rotary_inertia_kg_m2: 0.0,
                    });
                }
                elements.push(ChainElement::Joint {
                    angle_rad: l.joint_angle_rad,
                    stiffness_n_m_rad: l.joint_stiffness_n_m_rad,
                });
            }
            let len = l.link.length_m;
            if l.rigid {
                let m = l.link.mass_kg();
                elements.push(ChainElement::Offset {
                    length_m: len / 2.0,
                });
                elements.push(ChainElement::Mass {
                    mass_kg: m,
                    rotary_inertia_kg_m2: m * len * len / 12.0,
                });
                elements.push(ChainElement::Offset {
                    length_m: len / 2.0,
                });
            } else {
                elements.push(ChainElement::Beam(BeamSegment {
                    length_m: len,
                    mass_per_length_kg_m: l.link.mass_per_length_kg_m(),
                    flexural_rigidity_n_m2: l.link.flexural_rigidity_n_m2(),
                }));
                gammas.push(l.link.structural_damping_s);
            }
        }
        elements.push(ChainElement::Mass {
            mass_kg: self.spec.tip.mass_kg,
            rotary_inertia_kg_m2: self.spec.tip.rotary_inertia_kg_m2,
        });
        Ok((PlanarChain::new(elements)?, gammas))
    }

    /// The clamped chain's natural frequencies (the assumed modes), Hz.
    pub fn clamped_frequencies_hz(&self) -> Result<Vec<f64>> {
        let (chain, _) = self.clamped_chain()?;
        Ok(chain
            .natural_frequencies(
                self.spec.modes,
                std::f64::consts::TAU * self.spec.sweep_limit_hz,
            )?
            .iter()
            .map(|w| w / std::f64::consts::TAU)
            .collect())
    }

    /// The modal model at the configured pose with payload `tip_mass_kg`.
    pub fn model_at(&self, tip_mass_kg: f64) -> Result<ModalModel> {
        let robot = self.with_tip_mass(tip_mass_kg)?;
        let (mechanical, shapes) = robot.assumed_modes()?;
        ModalModel::from_chain(
            &mechanical,
            self.spec.modes + 1,
            self.spec.drive.drive_stiffness(),
            self.spec.drive.input_unit(),
            shapes,
        )
    }

    /// M, C, K, Q in [x, η₁…η_m] (the module doc's integrals) and the shapes behind them.
    pub fn assumed_modes(&self) -> Result<(MechanicalModel, ChainShapes)> {
        let (chain, gammas) = self.clamped_chain()?;
        let m = self.spec.modes;
        let omegas =
            chain.natural_frequencies(m, std::f64::consts::TAU * self.spec.sweep_limit_hz)?;
        let raw: Vec<Vector6<f64>> = omegas.iter().map(|&w| chain.base_state(w)).collect();
        // Unit modal mass on the chain: scale each base state by 1/√M_ii.
        let (rigid, m0, c0, k0) = self.spec.drive.rigid_terms();
        let unscaled = ChainShapes {
            chain: chain.clone(),
            rigid,
            omegas: omegas.clone(),
            bases: raw.clone(),
        };
        let (chain_mass, _, _) = integrals(&unscaled, &gammas);
        let bases = raw
            .iter()
            .enumerate()
            .map(|(i, b)| b / chain_mass[(i + 1, i + 1)].sqrt())
            .collect();
        let shapes = ChainShapes {
            chain,
            rigid,
            omegas,
            bases,
        };
        let (mut mass, mut stiffness, mut damping) = integrals(&shapes, &gammas);
        mass[(0, 0)] += m0;
        stiffness[(0, 0)] += k0;
        damping[(0, 0)] += c0;
        let input = drive_input(&self.spec.drive, m + 1);
        if !mass.iter().chain(stiffness.iter()).all(|x| x.is_finite()) {
            return Err(ModelError::Numerical(
                "the chain's assumed-modes matrices are not finite".into(),
            ));
        }
        Ok((
            MechanicalModel {
                mass,
                damping,
                stiffness,
                input,
                rigid: Some(rigid),
            },
            shapes,
        ))
    }
}

/// Q of the drive in coordinates of length `n` (the rigid coordinate first): K_belt·e₀ for
/// a belt, k_j·e₀ for a hub's motor angle, e₀ for a hub torque (it acts on the hub alone:
/// the clamped modes do not rotate the base).
pub(crate) fn drive_input(drive: &DriveSpec, n: usize) -> DVector<f64> {
    let mut input = DVector::zeros(n);
    input[0] = drive.drive_stiffness().unwrap_or(1.0);
    input
}

/// The chain's own M, K and C in [x, η…] (no cart mass, belt or cart damper).
fn integrals(shapes: &ChainShapes, gammas: &[f64]) -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
    let m = shapes.omegas.len();
    let n = m + 1;
    let (mut mass, mut stiff, mut damp) = (
        DMatrix::zeros(n, n),
        DMatrix::zeros(n, n),
        DMatrix::zeros(n, n),
    );
    // At arc s: the rigid coordinate's displacement vector and rotation, and per mode the
    // global displacement vector, slope, M, curvature.
    let rigid_at = |s: f64| rigid_field(shapes.rigid, &shapes.chain.at(0.0, &Vector6::zeros(), s));
    let sample = |s: f64| -> Vec<([f64; 2], f64, f64, f64)> {
        shapes
            .omegas
            .iter()
            .zip(&shapes.bases)
            .map(|(&w, b)| {
                let p = shapes.chain.at(w, b, s);
                let a = BASE_ANGLE_RAD + p.angle_rad;
                let (sa, ca) = a.sin_cos();
                let (u, wv) = (p.state[0], p.state[1]);
                // r = u·t + w·n with t = (cos a, sin a), n = (−sin a, cos a).
                let r = [u * ca - wv * sa, u * sa + wv * ca];
                (r, p.state[2], p.state[3], p.curvature)
            })
            .collect()
    };
    let dot = |a: [f64; 2], b: [f64; 2]| a[0] * b[0] + a[1] * b[1];
    let add_mass = |mass: &mut DMatrix<f64>, s: f64, kg: f64, j: f64| {
        let pts = sample(s);
        let (g, rot) = rigid_at(s);
        mass[(0, 0)] += kg * dot(g, g) + j * rot * rot;
        for (i, pi) in pts.iter().enumerate() {
            let coupling = kg * dot(g, pi.0) + j * rot * pi.1;
            mass[(0, i + 1)] += coupling;
            mass[(i + 1, 0)] += coupling;
            for (k, pk) in pts.iter().enumerate() {
                mass[(i + 1, k + 1)] +=
                    kg * (pi.0[0] * pk.0[0] + pi.0[1] * pk.0[1]) + j * pi.1 * pk.1;
            }
        }
    };
    let mut s0 = 0.0;
    let mut beam = 0;
    for e in shapes.chain.elements() {
        match *e {
            ChainElement::Beam(b) => {
                let gamma = gammas.get(beam).copied().unwrap_or(0.0);
                beam += 1;
                for (x, wt) in
                    GaussLegendre::new(QUAD_ORDER).composite(0.0, b.length_m, QUAD_PANELS)
                {
                    let pts = sample(s0 + x);
                    let (g, _) = rigid_at(s0 + x);
                    let mu = b.mass_per_length_kg_m * wt;
                    let ei = b.flexural_rigidity_n_m2 * wt;
                    mass[(0, 0)] += mu * dot(g, g);
                    for (i, pi) in pts.iter().enumerate() {
                        mass[(0, i + 1)] += mu * dot(g, pi.0);
                        mass[(i + 1, 0)] += mu * dot(g, pi.0);
                        for (k, pk) in pts.iter().enumerate() {
                            mass[(i + 1, k + 1)] += mu * (pi.0[0] * pk.0[0] + pi.0[1] * pk.0[1]);
                            stiff[(i + 1, k + 1)] += ei * pi.3 * pk.3;
                            damp[(i + 1, k + 1)] += gamma * ei * pi.3 * pk.3;
                        }
                    }
                }
            }
            ChainElement::Mass {
                mass_kg,
                rotary_inertia_kg_m2,
            } => add_mass(&mut mass, s0, mass_kg, rotary_inertia_kg_m2),
            ChainElement::Joint {
                stiffness_n_m_rad, ..
            } if stiffness_n_m_rad.is_finite() => {
                let pts = sample(s0);
                for (i, pi) in pts.iter().enumerate() {
                    for (k, pk) in pts.iter().enumerate() {
                        stiff[(i + 1, k + 1)] += pi.2 * pk.2 / stiffness_n_m_rad;
                    }
                }
            }
            _ => {}
        }
        s0 += e.length_m();
    }
    (mass, stiff, damp)
}

#[cfg(test)]
mod tests;
