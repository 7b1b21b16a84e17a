//! Test support: an independent finite-element model of a planar chain, to check the
//! transfer-matrix chain (`model::chain`) and its assumed-modes model (`model::chain_amm`)
//! by a different method.
//!
//! Two-node frame elements in global coordinates (X, Y, θ per node): Euler–Bernoulli
//! bending with cubic Hermite shapes and axial bars with linear shapes and the links' real
//! EA (not axially rigid), consistent mass matrices. A joint's two nodes share X and Y and
//! have their own rotations tied by the joint spring; a point mass loads X, Y and θ. The base
//! is clamped, a cart (X free with the cart mass and the belt spring to ground, Y and θ
//! held) or a hub (θ free with the hub inertia and its joint spring to ground, X and Y held). Natural frequencies from the generalised symmetric eigenproblem (Cholesky).

#![cfg(test)]

use nalgebra::{DMatrix, SMatrix};

use super::amm::RigidCoordinate;
use super::chain_amm::ChainSpec;
use super::modal::generalized_eigen;

/// One link: length, μ, EI, EA, and the joint before it (angle to the previous link,
/// stiffness; ignored for the first link).
#[derive(Debug, Clone, Copy)]
pub struct FeLink {
    pub length_m: f64,
    pub mass_per_length_kg_m: f64,
    pub flexural_rigidity_n_m2: f64,
    pub axial_rigidity_n: f64,
    pub joint_angle_rad: f64,
    pub joint_stiffness_n_m_rad: f64,
    /// A point mass at the joint before this link (an elbow motor), kg.
    pub joint_mass_kg: f64,
}

/// The base of the chain.
#[derive(Debug, Clone, Copy)]
pub enum FeBase {
    Clamped,
    /// A cart moving along X, on a belt spring to ground.
    Cart {
        mass_kg: f64,
        belt_n_m: f64,
    },
    /// A hub turning about the base node: θ free with the hub's inertia and a spring to
    /// ground (the joint to a held motor; 0 for a torque drive), X and Y held.
    Hub {
        inertia_kg_m2: f64,
        spring_n_m_rad: f64,
    },
}

/// The lowest `count` natural frequencies, rad/s, of the chain with link 1 along
/// `base_angle_rad`, `elements` per link and a tip mass.
pub fn frequencies(
    links: &[FeLink],
    base: FeBase,
    base_angle_rad: f64,
    tip_mass_kg: f64,
    tip_inertia_kg_m2: f64,
    elements: usize,
    count: usize,
) -> Vec<f64> {
    // DOF numbering: per node (X, Y, θ); a joint's outboard node reuses X, Y.
    let mut next = 0usize;
    let mut alloc = |n: usize| {
        let first = next;
        next += n;
        first
    };
    let base_xy = [alloc(1), alloc(1)];
    let base_theta = alloc(1);
    struct Node {
        x: usize,
        y: usize,
        theta: usize,
    }
    let mut nodes: Vec<Vec<Node>> = Vec::new();
    let mut springs: Vec<(usize, usize, f64)> = Vec::new();
    let mut masses: Vec<(usize, f64, f64)> = Vec::new(); // (node x dof, m, J) with y = x+1, θ
    // Per element: its six global dofs, its angle and its link.
    let mut elems: Vec<([usize; 6], f64, FeLink)> = Vec::new();
    let mut angle = base_angle_rad;
    let (mut px, mut py, mut ptheta) = (base_xy[0], base_xy[1], base_theta);
    for (j, link) in links.iter().enumerate() {
        if j > 0 {
            angle += link.joint_angle_rad;
            let theta = if link.joint_stiffness_n_m_rad.is_finite() {
                let t = alloc(1);
                springs.push((ptheta, t, link.joint_stiffness_n_m_rad));
                t
            } else {
                ptheta
            };
            if link.joint_mass_kg > 0.0 {
                masses.push((px, link.joint_mass_kg, 0.0));
            }
            ptheta = theta;
        }
        let mut link_nodes = vec![Node {
            x: px,
            y: py,
            theta: ptheta,
        }];
        for _ in 0..elements {
            let n = Node {
                x: alloc(1),
                y: alloc(1),
                theta: alloc(1),
            };
            let prev = link_nodes.last().unwrap();
            elems.push((
                [prev.x, prev.y, prev.theta, n.x, n.y, n.theta],
                angle,
                *link,
            ));
            link_nodes.push(n);
        }
        let last = link_nodes.last().unwrap();
        (px, py, ptheta) = (last.x, last.y, last.theta);
        nodes.push(link_nodes);
    }
    let n = next;
    let mut k = DMatrix::<f64>::zeros(n, n);
    let mut m = DMatrix::<f64>::zeros(n, n);
    for &(dofs, a, link) in &elems {
        let h = link.length_m / elements as f64;
        let (ei, ea, mu) = (
            link.flexural_rigidity_n_m2,
            link.axial_rigidity_n,
            link.mass_per_length_kg_m,
        );
        // Local [u1, w1, θ1, u2, w2, θ2].
        let mut kl = SMatrix::<f64, 6, 6>::zeros();
        let mut ml = SMatrix::<f64, 6, 6>::zeros();
        let bend_k = [
            [12.0, 6.0 * h, -12.0, 6.0 * h],
            [6.0 * h, 4.0 * h * h, -6.0 * h, 2.0 * h * h],
            [-12.0, -6.0 * h, 12.0, -6.0 * h],
            [6.0 * h, 2.0 * h * h, -6.0 * h, 4.0 * h * h],
        ];
        let bend_m = [
            [156.0, 22.0 * h, 54.0, -13.0 * h],
            [22.0 * h, 4.0 * h * h, 13.0 * h, -3.0 * h * h],
            [54.0, 13.0 * h, 156.0, -22.0 * h],
            [-13.0 * h, -3.0 * h * h, -22.0 * h, 4.0 * h * h],
        ];
        let bi = [1, 2, 4, 5];
        for r in 0..4 {
            for c in 0..4 {
                kl[(bi[r], bi[c])] += ei / h.powi(3) * bend_k[r][c];
                ml[(bi[r], bi[c])] += mu * h / 420.0 * bend_m[r][c];
            }
        }
        for (r, c, sk, sm) in [
            (0, 0, 1.0, 2.0),
            (0, 3, -1.0, 1.0),
            (3, 0, -1.0, 1.0),
            (3, 3, 1.0, 2.0),
        ] {
            kl[(r, c)] += ea / h * sk;
            ml[(r, c)] += mu * h / 6.0 * sm;
        }
        let (s, c) = a.sin_cos();
        let mut t = SMatrix::<f64, 6, 6>::zeros();
        for o in [0, 3] {
            t[(o, o)] = c;
            t[(o, o + 1)] = s;
            t[(o + 1, o)] = -s;
            t[(o + 1, o + 1)] = c;
            t[(o + 2, o + 2)] = 1.0;
        }
        let kg = t.transpose() * kl * t;
        let mg = t.transpose() * ml * t;
        for r in 0..6 {
            for cc in 0..6 {
                k[(dofs[r], dofs[cc])] += kg[(r, cc)];
                m[(dofs[r], dofs[cc])] += mg[(r, cc)];
            }
        }
    }
    for &(a, b, ks) in &springs {
        k[(a, a)] += ks;
        k[(b, b)] += ks;
        k[(a, b)] -= ks;
        k[(b, a)] -= ks;
    }
    // Joint masses sit on the inboard link's last node: x and y = x + 1 by allocation.
    for &(x, mass, _) in &masses {
        m[(x, x)] += mass;
        m[(x + 1, x + 1)] += mass;
    }
    m[(px, px)] += tip_mass_kg;
    m[(py, py)] += tip_mass_kg;
    m[(ptheta, ptheta)] += tip_inertia_kg_m2;
    // The base: which of its dofs stay.
    let mut held = vec![base_xy[1], base_theta];
    match base {
        FeBase::Clamped => held.push(base_xy[0]),
        FeBase::Cart { mass_kg, belt_n_m } => {
            m[(base_xy[0], base_xy[0])] += mass_kg;
            k[(base_xy[0], base_xy[0])] += belt_n_m;
        }
        FeBase::Hub {
            inertia_kg_m2,
            spring_n_m_rad,
        } => {
            held = vec![base_xy[0], base_xy[1]];
            m[(base_theta, base_theta)] += inertia_kg_m2;
            k[(base_theta, base_theta)] += spring_n_m_rad;
        }
    }
    let keep: Vec<usize> = (0..n).filter(|d| !held.contains(d)).collect();
    let kr = k.select_rows(&keep).select_columns(&keep);
    let mr = m.select_rows(&keep).select_columns(&keep);
    let (w2, _) = generalized_eigen(&mr, &kr).expect("FE eigenproblem");
    w2.iter().take(count).map(|x| x.max(0.0).sqrt()).collect()
}

/// The lowest `count` natural frequencies, rad/s, of `spec`'s chain on its drive (a cart
/// and belt, or a hub with its joint spring; 40 elements per link with each link's real EA),
/// link 1 along `base_angle_rad`.
pub fn chain_on_drive(spec: &ChainSpec, base_angle_rad: f64, count: usize) -> Vec<f64> {
    let links: Vec<FeLink> = spec
        .links
        .iter()
        .map(|l| FeLink {
            length_m: l.link.length_m,
            mass_per_length_kg_m: l.link.mass_per_length_kg_m(),
            flexural_rigidity_n_m2: l.link.flexural_rigidity_n_m2(),
            axial_rigidity_n: l.link.youngs_modulus_pa * l.link.section.area_m2(),
            joint_angle_rad: l.joint_angle_rad,
            joint_stiffness_n_m_rad: l.joint_stiffness_n_m_rad,
            joint_mass_kg: l.joint_mass_kg,
        })
        .collect();
    let (rigid, m0, _, k0) = spec.drive.rigid_terms();
    let base = match rigid {
        RigidCoordinate::CartTranslation => FeBase::Cart {
            mass_kg: m0,
            belt_n_m: k0,
        },
        RigidCoordinate::HubRotation => FeBase::Hub {
            inertia_kg_m2: m0,
            spring_n_m_rad: k0,
        },
    };
    frequencies(
        &links,
        base,
        base_angle_rad,
        spec.tip.mass_kg,
        spec.tip.rotary_inertia_kg_m2,
        40,
        count,
    )
}
