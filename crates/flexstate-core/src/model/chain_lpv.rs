//! A chain on its cart or hub in coordinates that keep their meaning at every pose: the ground for
//! models scheduled over the joint angles (thesis §7.2.2: one model set no longer fits the
//! workspace).
//!
//! `model::chain_amm` builds each pose's model on that pose's clamped chain modes, so two
//! poses' states are in different coordinates (and the modes cross as the forearm swings).
//! Here each link keeps its own assumed modes W_ji, the clamped-free modes of the link alone
//! with everything outboard of it as a body at its tip (its mass and its inertia about the
//! tip, computed once), and each joint after the first adds its spring's deflection φ_j:
//!
//! ```text
//! q = [x, a_11…a_1m, φ_2, a_21…a_2m, …]
//! link 1:  r(s) = x·e_x + w_1(s)·n_1,                      ρ(s) = w_1′(s)   (cart)
//!          r(s) = (x·s + w_1(s))·n_1,                       ρ(s) = x + w_1′(s) (hub)
//! link j:  r(s) = d_j + (ρ_j·s + w_j(s))·n_j,               ρ(s) = ρ_j + w_j′(s)
//!          d_{j+1} = r_j(L_j),  ρ_{j+1} = ρ_j(L_j) + φ_{j+1},  w_j = Σ a_ji·W_ji
//! ```
//!
//! (small displacements about the pose; the links axially rigid). The pose enters only
//! through the normals n_j (n_1·n_2 = cos θ₂), so M(θ) varies and K, C and Q do not:
//! M = ∫μ gᵀg + Σ(m gᵀg + J ρᵀρ) + m₀ e_x e_xᵀ, K = ∫EI κᵀκ + Σ k_j e_φj e_φjᵀ + k₀ e_x e_xᵀ,
//! C = Σγ∫EI κᵀκ + c₀ e_x e_xᵀ, Q = k₀ e_x (e_x for a hub torque), with g(s), ρ(s), κ(s) the
//! rows of r, the rotation and w″ in q, and (m₀, c₀, k₀) the drive's (`model::chain_amm`). The state space is in q itself, z = [q, q̇] (not modal), so
//! models and gains at two poses can be interpolated entry by entry.
//!
//! Not here: the velocity terms of a moving joint (the pose is taken to change slowly against
//! the modes), and the bank that schedules on it.

use nalgebra::{DMatrix, DVector, RowDVector};

use super::amm::{MechanicalModel, RigidCoordinate};
use super::basis::{ShapeFunctions, clamped_link_chain};
use super::chain_amm::{ChainRobot, drive_input};
use super::error::{ModelError, Result, check_count};
use super::output::{Measurement, OutputModel, OutputRow};
use super::robot::TipSpec;
use super::state_space::LinearModel;
use crate::linalg::GaussLegendre;

/// The first link points along −y; the cart runs along x (as in `model::chain_amm`).
const BASE_ANGLE_RAD: f64 = -std::f64::consts::FRAC_PI_2;
const QUAD_ORDER: usize = 16;
const QUAD_PANELS: usize = 8;
/// Largest number of modes per link.
pub const MAX_MODES_PER_LINK: usize = 6;

/// A chain robot's pose-independent coordinates and its model at any pose and payload.
#[derive(Debug, Clone, PartialEq)]
pub struct ChainLpv {
    robot: ChainRobot,
    /// Per link: its assumed modes (`None` for a rigid link) and the index of its first
    /// modal coordinate.
    links: Vec<(Option<ShapeFunctions>, usize)>,
    /// Index of each joint's deflection (`None` for the first link and locked joints).
    joints: Vec<Option<usize>>,
    dof: usize,
}

/// The first `count` natural frequencies of one link's clamped-free chain, rad/s. A link
/// alone is stiffer than the chain, so its modes can lie past the robot's sweep limit
/// (`limit_rad_s`, chosen for the chain's modes): the sweep widens, doubling, up to 64
/// times it before the missing roots are an error.
fn link_frequencies(chain: &super::tmm::Chain, count: usize, limit_rad_s: f64) -> Result<Vec<f64>> {
    let mut limit = limit_rad_s;
    loop {
        match chain.natural_frequencies(count, limit) {
            Err(ModelError::TooFewRoots { .. }) if limit < 64.0 * limit_rad_s => limit *= 2.0,
            found => return found,
        }
    }
}

/// A link's frame at a pose: the rows of its base's displacement (x, y) and rotation in q,
/// and its normal.
struct Frame {
    d: [RowDVector<f64>; 2],
    rho: RowDVector<f64>,
    normal: [f64; 2],
}

/// The rows of one point in q: displacement vector (x and y rows), rotation, curvature.
struct PointRows {
    g: [RowDVector<f64>; 2],
    rho: RowDVector<f64>,
    kappa: RowDVector<f64>,
    normal: [f64; 2],
}

impl ChainLpv {
    /// The coordinates of `robot` with `modes_per_link` modes on each flexible link.
    pub fn new(robot: &ChainRobot, modes_per_link: usize) -> Result<Self> {
        check_count("modes_per_link", modes_per_link, 1, MAX_MODES_PER_LINK)?;
        let spec = robot.spec();
        let limit = std::f64::consts::TAU * spec.sweep_limit_hz;
        let mut links = Vec::with_capacity(spec.links.len());
        let mut joints = Vec::with_capacity(spec.links.len());
        let mut next = 1; // q[0] is the cart
        for (j, l) in spec.links.iter().enumerate() {
            if j > 0 && l.joint_stiffness_n_m_rad.is_finite() {
                joints.push(Some(next));
                next += 1;
            } else {
                joints.push(None);
            }
            if l.rigid {
                links.push((None, next));
                continue;
            }
            // Everything outboard of link j as a body at its tip: its mass, and its inertia
            // about the tip with the outboard links straight (a basis choice: the modes
            // only need to span the motion well).
            let (mut mass, mut inertia, mut reach) = (0.0, 0.0, 0.0);
            for o in &spec.links[j + 1..] {
                let (m, len) = (o.link.mass_kg(), o.link.length_m);
                mass += m + o.joint_mass_kg;
                inertia += o.joint_mass_kg * reach * reach
                    + m * (len * len / 12.0 + (reach + len / 2.0).powi(2));
                reach += len;
            }
            mass += spec.tip.mass_kg;
            inertia += spec.tip.mass_kg * reach * reach + spec.tip.rotary_inertia_kg_m2;
            let tip = TipSpec {
                mass_kg: mass,
                rotary_inertia_kg_m2: inertia,
            };
            let chain = clamped_link_chain(&l.link, &tip)?;
            let w = link_frequencies(&chain, modes_per_link, limit)?;
            links.push((Some(ShapeFunctions::tmm(&chain, &w)?), next));
            next += modes_per_link;
        }
        Ok(Self {
            robot: robot.clone(),
            links,
            joints,
            dof: next,
        })
    }

    /// Number of coordinates q.
    pub fn dof(&self) -> usize {
        self.dof
    }

    /// The chain's arc length, m.
    pub fn length_m(&self) -> f64 {
        self.robot
            .spec()
            .links
            .iter()
            .map(|l| l.link.length_m)
            .sum()
    }

    /// Each link's frame at `pose_rad`: its base's displacement rows, its base rotation row
    /// and its normal (the recursion of the module doc).
    fn frames(&self, pose_rad: &[f64]) -> Vec<Frame> {
        let n = self.dof;
        let spec = self.robot.spec();
        let mut d = [RowDVector::zeros(n), RowDVector::zeros(n)];
        let mut rho = RowDVector::zeros(n);
        match spec.drive.rigid_terms().0 {
            RigidCoordinate::CartTranslation => d[0][0] = 1.0, // the cart moves along x
            RigidCoordinate::HubRotation => rho[0] = 1.0,      // the hub turns the first link
        }
        let mut angle = BASE_ANGLE_RAD;
        let mut frames = Vec::with_capacity(spec.links.len());
        for (j, l) in spec.links.iter().enumerate() {
            if j > 0 {
                angle += pose_rad[j - 1];
                if let Some(k) = self.joints[j] {
                    rho[k] += 1.0;
                }
            }
            let frame = Frame {
                d: d.clone(),
                rho: rho.clone(),
                normal: [-angle.sin(), angle.cos()],
            };
            let end = self.rows_at(j, &frame, l.link.length_m);
            frames.push(frame);
            d = end.g;
            rho = end.rho;
        }
        frames
    }

    /// The rows of the point `s` metres along link `j` in its `frame`.
    fn rows_at(&self, j: usize, frame: &Frame, s: f64) -> PointRows {
        let n = self.dof;
        let mut lateral = &frame.rho * s; // ρ_j·s
        let mut rho = frame.rho.clone();
        let mut kappa = RowDVector::zeros(n);
        let (shapes, first) = &self.links[j];
        if let Some(sh) = shapes {
            for i in 0..sh.len() {
                let v = sh.eval(i, s);
                lateral[first + i] += v.value;
                rho[first + i] += v.slope;
                kappa[first + i] += v.curvature;
            }
        }
        PointRows {
            g: [
                &frame.d[0] + &lateral * frame.normal[0],
                &frame.d[1] + &lateral * frame.normal[1],
            ],
            rho,
            kappa,
            normal: frame.normal,
        }
    }

    /// M(θ), C, K and Q at `pose_rad` (one angle per joint) with payload `tip_mass_kg`.
    pub fn mechanical(&self, pose_rad: &[f64], tip_mass_kg: f64) -> Result<MechanicalModel> {
        let spec = self.robot.spec();
        check_count(
            "pose (joints)",
            pose_rad.len(),
            spec.links.len() - 1,
            spec.links.len() - 1,
        )?;
        let n = self.dof;
        let mut mass = DMatrix::zeros(n, n);
        let mut stiffness = DMatrix::zeros(n, n);
        let mut damping = DMatrix::zeros(n, n);
        let point = |mass: &mut DMatrix<f64>, r: &PointRows, m: f64, j: f64| {
            for g in &r.g {
                mass.ger(m, &g.transpose(), &g.transpose(), 1.0);
            }
            mass.ger(j, &r.rho.transpose(), &r.rho.transpose(), 1.0);
        };
        for (j, (l, frame)) in spec.links.iter().zip(self.frames(pose_rad)).enumerate() {
            let len = l.link.length_m;
            if self.links[j].0.is_some() {
                let mu = l.link.mass_per_length_kg_m();
                let ei = l.link.flexural_rigidity_n_m2();
                for (s, wt) in GaussLegendre::new(QUAD_ORDER).composite(0.0, len, QUAD_PANELS) {
                    let r = self.rows_at(j, &frame, s);
                    for g in &r.g {
                        mass.ger(wt * mu, &g.transpose(), &g.transpose(), 1.0);
                    }
                    let k = r.kappa.transpose();
                    stiffness.ger(wt * ei, &k, &k, 1.0);
                    damping.ger(wt * ei * l.link.structural_damping_s, &k, &k, 1.0);
                }
            } else {
                // A rigid link: its mass at its middle with a uniform bar's inertia.
                let m = l.link.mass_kg();
                point(
                    &mut mass,
                    &self.rows_at(j, &frame, len / 2.0),
                    m,
                    m * len * len / 12.0,
                );
            }
            let end = self.rows_at(j, &frame, len);
            match spec.links.get(j + 1) {
                Some(next) => point(&mut mass, &end, next.joint_mass_kg, 0.0),
                None => point(&mut mass, &end, tip_mass_kg, spec.tip.rotary_inertia_kg_m2),
            }
        }
        for (j, k) in self.joints.iter().enumerate() {
            if let Some(k) = k {
                stiffness[(*k, *k)] += spec.links[j].joint_stiffness_n_m_rad;
            }
        }
        let (rigid, m0, c0, k0) = spec.drive.rigid_terms();
        mass[(0, 0)] += m0;
        stiffness[(0, 0)] += k0;
        damping[(0, 0)] += c0;
        let input = drive_input(&spec.drive, n);
        if !mass.iter().all(|v| v.is_finite()) {
            return Err(ModelError::Numerical(
                "the chain's mass matrix is not finite".into(),
            ));
        }
        Ok(MechanicalModel {
            mass,
            damping,
            stiffness,
            input,
            rigid: Some(rigid),
        })
    }

    /// The rows of the point at arc length `s_m` at `pose_rad`: displacement along its link's
    /// normal, rotation and curvature, in q.
    fn point_rows(&self, pose_rad: &[f64], s_m: f64) -> PointRows {
        let spec = self.robot.spec();
        let frames = self.frames(pose_rad);
        let mut start = 0.0;
        for (j, l) in spec.links.iter().enumerate() {
            if s_m <= start + l.link.length_m || j + 1 == spec.links.len() {
                let local = (s_m - start).clamp(0.0, l.link.length_m);
                return self.rows_at(j, &frames[j], local);
            }
            start += l.link.length_m;
        }
        unreachable!("a chain has at least two links")
    }

    /// The row of the displacement along the local link's normal at arc length `s_m`, in
    /// z = [q, q̇] (the tip's: `s_m` = the chain's length).
    pub fn position_row(&self, pose_rad: &[f64], s_m: f64) -> RowDVector<f64> {
        let n = self.dof;
        let r = self.point_rows(pose_rad, s_m);
        let mut row = RowDVector::zeros(2 * n);
        row.columns_mut(0, n)
            .copy_from(&(&r.g[0] * r.normal[0] + &r.g[1] * r.normal[1]));
        row
    }

    /// The state-space model in z = [q, q̇] at `pose_rad` with payload `tip_mass_kg`, its
    /// sensors' rows (an accelerometer measures along its link's normal).
    pub fn linear_model(&self, pose_rad: &[f64], tip_mass_kg: f64) -> Result<LinearModel> {
        let dynamics = self.dynamics(pose_rad, tip_mass_kg)?;
        let n = self.dof;
        let mut a = DMatrix::zeros(2 * n, 2 * n);
        a.view_mut((0, n), (n, n)).fill_with_identity();
        a.view_mut((n, 0), (n, n)).copy_from(&(-&dynamics.minv_k));
        a.view_mut((n, n), (n, n)).copy_from(&(-&dynamics.minv_c));
        let mut b = DMatrix::zeros(2 * n, 1);
        b.view_mut((n, 0), (n, 1)).copy_from(&dynamics.minv_q);
        let sensors = self.robot.sensors();
        let mut c = DMatrix::zeros(sensors.len(), 2 * n);
        let mut d = DMatrix::zeros(sensors.len(), 1);
        for (i, s) in sensors.iter().enumerate() {
            let row = self.row(pose_rad, &dynamics, s.kind.into(), s.location_m);
            c.set_row(i, &row.c);
            d[(i, 0)] = row.d;
        }
        Ok(LinearModel {
            parameter_value: tip_mass_kg,
            a,
            b,
            outputs: OutputModel {
                ids: sensors.iter().map(|s| s.id.clone()).collect(),
                c,
                d,
                noise_density: sensors.iter().map(|s| s.noise_density).collect(),
            },
        })
    }

    /// The output row of `measurement` at arc length `s_m` (along the local link's normal)
    /// at `pose_rad` with payload `tip_mass_kg`: an LQR's penalised outputs, a sensor
    /// that is not on the robot.
    pub fn output_row(
        &self,
        pose_rad: &[f64],
        tip_mass_kg: f64,
        measurement: Measurement,
        s_m: f64,
    ) -> Result<OutputRow> {
        let dynamics = self.dynamics(pose_rad, tip_mass_kg)?;
        Ok(self.row(pose_rad, &dynamics, measurement, s_m))
    }

    /// The static equilibrium under a unit input: [K⁻¹Q; 0] (K and Q do not depend on the
    /// pose or the payload).
    pub fn equilibrium_per_unit_input(&self) -> Result<DVector<f64>> {
        let m = self.mechanical(
            &vec![0.0; self.robot.spec().links.len() - 1],
            self.robot.spec().tip.mass_kg,
        )?;
        let q = m
            .stiffness
            .clone()
            .lu()
            .solve(&m.input)
            .ok_or_else(|| ModelError::Numerical("the chain's stiffness is singular".into()))?;
        let mut z = DVector::zeros(2 * self.dof);
        z.rows_mut(0, self.dof).copy_from(&q);
        Ok(z)
    }

    /// M⁻¹K, M⁻¹C and M⁻¹Q at a pose and payload.
    fn dynamics(&self, pose_rad: &[f64], tip_mass_kg: f64) -> Result<Dynamics> {
        let m = self.mechanical(pose_rad, tip_mass_kg)?;
        let chol = m
            .mass
            .clone()
            .cholesky()
            .ok_or_else(|| ModelError::Numerical("M(θ) is not positive definite".into()))?;
        Ok(Dynamics {
            minv_k: chol.solve(&m.stiffness),
            minv_c: chol.solve(&m.damping),
            minv_q: chol.solve(&m.input),
        })
    }

    /// y = c·z + d·u of `measurement` at `s_m` (eq. 121/134/143–144 in q).
    fn row(
        &self,
        pose_rad: &[f64],
        dynamics: &Dynamics,
        measurement: Measurement,
        s_m: f64,
    ) -> OutputRow {
        let n = self.dof;
        let r = self.point_rows(pose_rad, s_m);
        let along = &r.g[0] * r.normal[0] + &r.g[1] * r.normal[1];
        let mut c = RowDVector::zeros(2 * n);
        let mut d = 0.0;
        match measurement {
            Measurement::Position => c.columns_mut(0, n).copy_from(&along),
            Measurement::Velocity => c.columns_mut(n, n).copy_from(&along),
            Measurement::Acceleration => {
                c.columns_mut(0, n)
                    .copy_from(&(-(&along * &dynamics.minv_k)));
                c.columns_mut(n, n)
                    .copy_from(&(-(&along * &dynamics.minv_c)));
                d = (&along * &dynamics.minv_q)[0];
            }
            Measurement::Strain {
                distance_from_neutral_axis_m,
            } => c
                .columns_mut(0, n)
                .copy_from(&(&r.kappa * -distance_from_neutral_axis_m)),
        }
        OutputRow { c, d }
    }
}

/// M⁻¹K, M⁻¹C and M⁻¹Q.
struct Dynamics {
    minv_k: DMatrix<f64>,
    minv_c: DMatrix<f64>,
    minv_q: DVector<f64>,
}

#[cfg(test)]
mod tests;
