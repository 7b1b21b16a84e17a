//! Tests of the transfer-matrix chain.

use super::*;

fn flashman_beam() -> BeamSegment {
    let (b, t) = (0.0381, 0.00317);
    BeamSegment {
        length_m: 0.42,
        mass_per_length_kg_m: 2700.0 * b * t,
        flexural_rigidity_n_m2: 7e10 * b * t * t * t / 12.0,
    }
}

fn clamped_with_tip(m: f64, j: f64) -> Chain {
    Chain::new(
        vec![
            Element::Beam(flashman_beam()),
            Element::PointMass {
                mass_kg: m,
                rotary_inertia_kg_m2: j,
            },
        ],
        Boundary::Clamped,
        Boundary::Free,
    )
    .unwrap()
}

const TAU: f64 = std::f64::consts::TAU;

#[test]
fn beam_matrix_equals_exponential_of_field_equations() {
    // eq. (31) == exp(G·l) with w′ = θ, θ′ = M/EI, M′ = V, V′ = μω²w; 1e-11 relative.
    let b = flashman_beam();
    for omega in [1.0, 30.2, 418.6, 2000.0] {
        for x in [0.0, 1e-4, 0.13, 0.42] {
            #[rustfmt::skip]
            let g = Matrix4::new(
                0.0, 1.0, 0.0, 0.0,
                0.0, 0.0, 1.0 / b.flexural_rigidity_n_m2, 0.0,
                0.0, 0.0, 0.0, 1.0,
                b.mass_per_length_kg_m * omega * omega, 0.0, 0.0, 0.0,
            );
            let exact = (g * x).exp();
            let got = b.transfer_over(x, omega);
            for i in 0..4 {
                for j in 0..4 {
                    let scale = exact[(i, j)].abs().max(1e-300);
                    let err = (got[(i, j)] - exact[(i, j)]).abs();
                    assert!(
                        err <= 1e-11 * scale || err < 1e-14,
                        "ω = {omega}, x = {x}, ({i},{j}): {} vs {}",
                        got[(i, j)],
                        exact[(i, j)]
                    );
                }
            }
        }
    }
}

#[test]
fn rayleigh_series_and_closed_form_agree_at_switch() {
    let below = rayleigh_functions(2.0f64.powi(4) * (1.0 - 1e-12));
    let beta: f64 = 2.0;
    let closed = [
        (beta.cos() + beta.cosh()) / 2.0,
        (beta.sin() + beta.sinh()) / (2.0 * beta),
        (beta.cosh() - beta.cos()) / (2.0 * beta * beta),
        (beta.sinh() - beta.sin()) / (2.0 * beta.powi(3)),
    ];
    for k in 0..4 {
        assert!((below[k] - closed[k]).abs() < 1e-11 * closed[k], "c{k}");
    }
}

#[test]
fn flashman_clamped_frequencies_match_table2_and_classical_equation() {
    // Table 2 "true values": 4.81 and 66.63 Hz (±0.1 %).
    let chain = clamped_with_tip(0.281, 0.0);
    let w = chain.natural_frequencies(2, TAU * 1000.0).unwrap();
    let hz: Vec<f64> = w.iter().map(|w| w / TAU).collect();
    assert!((hz[0] / 4.81 - 1.0).abs() < 1e-3, "{hz:?}");
    assert!((hz[1] / 66.63 - 1.0).abs() < 1e-3, "{hz:?}");
    let classical = cantilever_tip_mass_frequencies(&flashman_beam(), 0.281, 2);
    for (a, b) in w.iter().zip(&classical) {
        assert!((a / b - 1.0).abs() < 1e-10, "{a} vs {b}");
    }
}

#[test]
fn tmm_matches_classical_equation_for_other_tip_masses_and_geometries() {
    for (len, m) in [(0.42, 0.0), (1.3, 2.5), (0.1, 0.01), (3.0, 40.0)] {
        let mut beam = flashman_beam();
        beam.length_m = len;
        let chain = Chain::new(
            vec![
                Element::Beam(beam),
                Element::PointMass {
                    mass_kg: m,
                    rotary_inertia_kg_m2: 0.0,
                },
            ],
            Boundary::Clamped,
            Boundary::Free,
        )
        .unwrap();
        let limit = 1.05 * cantilever_tip_mass_frequencies(&beam, m, 4)[3];
        let w = chain.natural_frequencies(4, limit).unwrap();
        let c = cantilever_tip_mass_frequencies(&beam, m, 4);
        for (a, b) in w.iter().zip(&c) {
            assert!(
                (a / b - 1.0).abs() < 1e-10,
                "L = {len}, m = {m}: {a} vs {b}"
            );
        }
    }
}

#[test]
fn bare_cantilever_gives_textbook_beta_values() {
    // β₁…β₃ = 1.875104, 4.694091, 7.854757 for a clamped–free beam.
    let chain = clamped_with_tip(0.0, 0.0);
    let b = flashman_beam();
    let w = chain.natural_frequencies(3, TAU * 5000.0).unwrap();
    for (w, beta) in w.iter().zip([1.875_104_07, 4.694_091_13, 7.854_757_44]) {
        assert!((w.sqrt() * b.beta_per_sqrt_omega() / beta - 1.0).abs() < 1e-8);
    }
}

#[test]
fn first_seven_roots_have_no_spurious_companions() {
    // Up to the β cap every root is real: the first 7 match the classical equation.
    let chain = clamped_with_tip(0.281, 0.0);
    let w = chain.natural_frequencies(7, TAU * 1e6).unwrap();
    let c = cantilever_tip_mass_frequencies(&flashman_beam(), 0.281, 7);
    assert_eq!(c.len(), 7);
    for (a, b) in w.iter().zip(&c) {
        assert!((a / b - 1.0).abs() < 1e-8, "{a} vs {b}");
    }
}

#[test]
fn tip_rotary_inertia_matches_direct_boundary_value_problem() {
    // Independent check: W = A₁ sin + A₂ cos + A₃ sinh + A₄ cosh with W(0) = W′(0) = 0,
    // EI·W″(L) = ω²J·W′(L), EI·W‴(L) = −ω²m·W(L); the 4×4 determinant vanishes.
    let b = flashman_beam();
    let (m, j) = (0.281, 2e-4);
    let chain = clamped_with_tip(m, j);
    let w = chain.natural_frequencies(2, TAU * 1000.0).unwrap();
    let det = |omega: f64| {
        let k = omega.sqrt() * b.beta_per_sqrt_omega() / b.length_m;
        let x = b.length_m;
        let ei = b.flexural_rigidity_n_m2;
        let (s, c, sh, ch) = ((k * x).sin(), (k * x).cos(), (k * x).sinh(), (k * x).cosh());
        // rows: value, slope at 0; moment and shear conditions at L; columns: sin, cos, sinh, cosh
        let d0 = [s, c, sh, ch];
        let d1 = [k * c, -k * s, k * ch, k * sh];
        let d2 = [-k * k * s, -k * k * c, k * k * sh, k * k * ch];
        let d3 = [
            -k.powi(3) * c,
            k.powi(3) * s,
            k.powi(3) * ch,
            k.powi(3) * sh,
        ];
        let mut mat = nalgebra::Matrix4::zeros();
        for col in 0..4 {
            mat[(0, col)] = [0.0, 1.0, 0.0, 1.0][col];
            mat[(1, col)] = [k, 0.0, k, 0.0][col];
            mat[(2, col)] = ei * d2[col] - omega * omega * j * d1[col];
            mat[(3, col)] = ei * d3[col] + omega * omega * m * d0[col];
        }
        mat.determinant()
    };
    for wi in w {
        let r = brent(det, wi * 0.999, wi * 1.001, 1e-13, 0.0).unwrap();
        assert!((r / wi - 1.0).abs() < 1e-9, "{r} vs {wi}");
    }
}

#[test]
fn planar_rotation_with_corner_mass_does_not_change_frequencies() {
    // A point mass right after a rotation carries its full mass whatever the angle:
    // m·sin²θ through the axial load of eq. (12), m·cos²θ through the transverse shear.
    let reference = clamped_with_tip(0.5, 0.0)
        .natural_frequencies(2, TAU * 1000.0)
        .unwrap();
    for angle in [0.3, -0.9, 1.2] {
        let chain = Chain::new(
            vec![
                Element::Beam(flashman_beam()),
                Element::PlanarRotation {
                    angle_rad: angle,
                    outboard_mass_kg: 0.5,
                },
                Element::PointMass {
                    mass_kg: 0.5,
                    rotary_inertia_kg_m2: 0.0,
                },
            ],
            Boundary::Clamped,
            Boundary::Free,
        )
        .unwrap();
        let w = chain.natural_frequencies(2, TAU * 1000.0).unwrap();
        for (a, b) in w.iter().zip(&reference) {
            assert!((a / b - 1.0).abs() < 1e-10, "angle {angle}: {a} vs {b}");
        }
    }
}

#[test]
fn rigid_body_equals_its_decomposition_and_stiff_spring_is_a_clamp() {
    // A rigid body whose CG is at its far end behaves as massless link + point mass.
    let body = Element::RigidBody {
        length_m: 0.05,
        mass_kg: 0.3,
        cg_offset_m: 0.05,
        rotary_inertia_kg_m2: 1e-4,
    };
    let omega = 250.0;
    let u = body.transfer(omega);
    let v = point_mass(0.3, 1e-4, omega) * rigid_link(0.05);
    assert!((u - v).norm() < 1e-12);
    // A very stiff rotational spring at the root changes nothing measurable.
    let stiff = Chain::new(
        vec![
            Element::RotationalSpring {
                stiffness_n_m_rad: 1e12,
            },
            Element::Beam(flashman_beam()),
            Element::PointMass {
                mass_kg: 0.281,
                rotary_inertia_kg_m2: 0.0,
            },
        ],
        Boundary::Clamped,
        Boundary::Free,
    )
    .unwrap();
    let a = stiff.natural_frequencies(2, TAU * 1000.0).unwrap();
    let b = clamped_with_tip(0.281, 0.0)
        .natural_frequencies(2, TAU * 1000.0)
        .unwrap();
    for (x, y) in a.iter().zip(&b) {
        assert!((x / y - 1.0).abs() < 1e-9);
    }
}

#[test]
fn spring_mass_chain_has_the_lumped_frequency() {
    // Clamped massless rigid link, then a spring to ground and a mass: ω² = k/m.
    let chain = Chain::new(
        vec![
            Element::RigidBody {
                length_m: 1.0,
                mass_kg: 0.0,
                cg_offset_m: 0.5,
                rotary_inertia_kg_m2: 0.0,
            },
            Element::TranslationalSpring {
                stiffness_n_m: 400.0,
            },
            Element::PointMass {
                mass_kg: 4.0,
                rotary_inertia_kg_m2: 0.0,
            },
        ],
        Boundary::Sliding,
        Boundary::Free,
    )
    .unwrap();
    let w = chain.natural_frequencies(1, 100.0).unwrap();
    assert!((w[0] - 10.0).abs() < 1e-9, "{w:?}");
}

#[test]
fn mode_shape_meets_both_boundary_conditions() {
    let chain = clamped_with_tip(0.281, 0.0);
    for w in chain.natural_frequencies(3, TAU * 1000.0).unwrap() {
        let shape = chain.mode_shape(w);
        let base = shape.at(0.0).unwrap();
        assert_eq!(base.displacement, 0.0);
        assert_eq!(base.slope, 0.0);
        let tip = shape.tip_state();
        let scale = base.moment.abs().max(base.shear.abs());
        assert!(
            tip[2].abs() < 1e-8 * scale && tip[3].abs() < 1e-8 * scale,
            "{tip:?}"
        );
        // Moment at the free tip vanishes (no tip inertia), shear balances the tip mass.
        let at_tip = shape.at(0.42).unwrap();
        assert!(at_tip.moment.abs() < 1e-8 * scale);
        assert!((at_tip.shear + 0.281 * w * w * at_tip.displacement).abs() < 1e-8 * scale);
    }
}

#[test]
fn too_few_roots_and_absurd_sweeps_are_errors() {
    let chain = clamped_with_tip(0.281, 0.0);
    let e = chain.natural_frequencies(3, TAU * 100.0).unwrap_err();
    assert!(
        matches!(
            e,
            ModelError::TooFewRoots {
                found: 2,
                requested: 3,
                ..
            }
        ),
        "{e}"
    );
    // A huge limit is fine when the roots come early …
    assert_eq!(chain.natural_frequencies(3, TAU * 1e9).unwrap().len(), 3);
    // … but asking for more roots than double precision can resolve is an error.
    let e = chain.natural_frequencies(9, TAU * 1e9).unwrap_err();
    assert!(matches!(e, ModelError::SweepIntractable { .. }), "{e}");
    assert!(Chain::new(vec![], Boundary::Clamped, Boundary::Free).is_err());
}
