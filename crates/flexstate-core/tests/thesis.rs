//! Thesis reproductions and independent checks of the modeling core.
//!
//! Modules:
//! - `table2`: natural frequencies of Table 2 (TMM clamped link, AMM with each basis);
//! - `section_3_6`: the full FLASHMan model's undamped and damped frequencies;
//! - `reference_vectors`: shared/reference/flashman-vectors.md to many digits;
//! - `independent`: AMM against exact transfer-matrix chains of the whole robot (gantry,
//!   torque- and joint-driven rotary links) for geometries unlike FLASHMan;
//! - `table5`: single-sensor placements of Table 5 (Table 3 parameters), both state rules;
//! - `section_4_6`: the payload-induced loss of observability and the robust placement;
//! - `gramians`: which gramians exist for which models;
//! - `riccati_golden`: DARE, LQR and Kalman gains against SciPy (tests/golden/);
//! - `observers`: observers track the plant, reject bad samples and allocate nothing per step;
//! - `properties`: random robots across the allowed ranges either build a model that
//!   satisfies the identities or fail with an error — never a panic;
//! - `bad_input`: descriptions the core must refuse, with the field named.

use std::f64::consts::TAU;

use flexstate_core::model::tmm::{BeamSegment, Boundary, Chain, Element};
use flexstate_core::model::*;

/// Table 1 FLASHMan (payload 0.281 kg) with the given basis, mode count and γ, no sensors.
fn flashman(basis: BasisSpec, modes: usize, gamma: f64) -> RobotSpec {
    let mut s = presets::flashman_table1();
    s.basis = basis;
    s.beam_modes = modes;
    s.link.structural_damping_s = gamma;
    s.sensors.clear();
    s
}

const TMM: BasisSpec = BasisSpec::Tmm {
    sweep_limit_hz: 1000.0,
};

fn poly(series_length: usize) -> BasisSpec {
    BasisSpec::Polynomial {
        series_length,
        sweep_limit_hz: 1000.0,
    }
}

fn model(spec: RobotSpec) -> ModalModel {
    ModalModel::new(&Robot::new(spec).expect("valid robot")).expect("model builds")
}

fn rel(a: f64, b: f64) -> f64 {
    (a / b - 1.0).abs()
}

/// Beam-mode frequencies (Hz) of the full model, in order.
fn beam_modes_hz(m: &ModalModel) -> Vec<f64> {
    m.frequencies()
        .iter()
        .filter(|f| matches!(f.label, ModeLabel::Beam(_)))
        .map(|f| f.undamped_hz)
        .collect()
}

mod table2 {
    use super::*;

    #[test]
    fn tmm_clamped_link_gives_the_true_values() {
        // 4.81 and 66.63 Hz, ±0.1 %.
        let m = model(flashman(TMM, 2, 0.0025));
        let f = m.clamped_frequencies_hz();
        assert!(rel(f[0], 4.81) < 1e-3, "{f:?}");
        assert!(rel(f[1], 66.63) < 1e-3, "{f:?}");
    }

    #[test]
    fn polynomial_series_of_two_overestimates_the_second_mode() {
        // 4.81 and 89.32 Hz, ±0.1 %.
        let f = beam_modes_hz(&model(flashman(poly(2), 2, 0.0025)));
        assert!(rel(f[0], 4.81) < 1e-3, "{f:?}");
        assert!(rel(f[1], 89.32) < 1e-3, "{f:?}");
    }

    #[test]
    fn polynomial_series_of_three_converges_from_above() {
        // 4.81 and 66.9 Hz, ±0.1 %; upper-bound theorem: above the length-2 TMM model.
        let f = beam_modes_hz(&model(flashman(poly(3), 2, 0.0025)));
        assert!(rel(f[0], 4.81) < 1e-3, "{f:?}");
        assert!(rel(f[1], 66.90) < 1e-3, "{f:?}");
        let t = beam_modes_hz(&model(flashman(TMM, 2, 0.0025)));
        assert!(f[1] > t[1]);
    }

    #[test]
    fn tmm_basis_of_two_modes_is_accurate_without_extending_the_series() {
        // 4.81 and 66.64 Hz, ±0.3 %.
        let f = beam_modes_hz(&model(flashman(TMM, 2, 0.0025)));
        assert!(rel(f[0], 4.81) < 3e-3, "{f:?}");
        assert!(rel(f[1], 66.64) < 3e-3, "{f:?}");
    }

    #[test]
    fn clamped_amm_with_tmm_basis_reproduces_tmm_exactly() {
        // Exact eigenfunctions as basis: Rayleigh–Ritz returns the TMM frequencies (1e-9).
        let robot = Robot::new(flashman(TMM, 3, 0.0025)).unwrap();
        let m = ModalModel::new(&robot).unwrap();
        let amm = ModalModel::clamped_amm_frequencies_hz(&robot, m.basis().unwrap()).unwrap();
        for (a, t) in amm.iter().zip(m.clamped_frequencies_hz()) {
            assert!(rel(*a, t) < 1e-9, "{a} vs {t}");
        }
    }
}

mod section_3_6 {
    use super::*;

    #[test]
    fn full_model_has_beam_drive_beam_modes_at_the_quoted_frequencies() {
        // 4.81, 23.4 (belt/cart), 66.8 Hz undamped; 4.8 and 56.8 Hz damped beam modes (±0.5 %).
        let f = model(flashman(TMM, 2, 0.0025)).frequencies().to_vec();
        let labels: Vec<_> = f.iter().map(|m| m.label).collect();
        assert_eq!(
            labels,
            vec![ModeLabel::Beam(1), ModeLabel::Drive, ModeLabel::Beam(2)]
        );
        for (got, want) in f.iter().map(|m| m.undamped_hz).zip([4.81, 23.4, 66.8]) {
            assert!(rel(got, want) < 5e-3, "{got} vs {want}");
        }
        assert!(rel(f[0].damped_hz, 4.8) < 5e-3, "{}", f[0].damped_hz);
        assert!(rel(f[2].damped_hz, 56.8) < 5e-3, "{}", f[2].damped_hz);
        // γ = 0.0025 damps the second beam mode heavily (ζ ≈ γω/2 ≈ 0.52).
        assert!(
            rel(
                f[2].damping_ratio.unwrap(),
                0.0025 * TAU * f[2].undamped_hz / 2.0
            ) < 0.01
        );
    }
}

mod reference_vectors {
    //! shared/reference/flashman-vectors.md: Table 10 model (payload 0.281, γ = 0.0005).
    use super::*;

    fn table10() -> ModalModel {
        // Belt from 7 cables (K_belt = 2.181376e5 N/m to the digits printed).
        model(presets::flashman_table10())
    }

    /// Agreement to the 9 significant digits printed (2e-8 relative), or absolutely for
    /// entries far below the row's scale.
    fn close(got: f64, want: f64, scale: f64) -> bool {
        (got - want).abs() <= 2e-8 * want.abs() + 1e-12 * scale
    }

    #[test]
    fn frequencies_and_modal_matrices() {
        let m = table10();
        for (g, w) in
            m.omega_sq()
                .iter()
                .zip([913.378_941_551_9, 21_695.694_963_300_4, 175_975.404_823_133])
        {
            assert!(close(*g, w, w), "ω² {g} vs {w}");
        }
        let damped: Vec<f64> = m.frequencies().iter().map(|f| f.damped_hz).collect();
        for (g, w) in damped
            .iter()
            .zip([4.809_868_87, 23.429_291_89, 66.396_443_44])
        {
            assert!(close(*g, w, w), "damped {g} vs {w}");
        }
        #[rustfmt::skip]
        let chat = [
            4.566_283_24e-01, -7.418_428_99e-03, -4.956_117_47e-04,
            -7.418_428_99e-03, 9.947_824_95e+00, -6.012_886_80e-02,
            -4.956_117_47e-04, -6.012_886_80e-02, 8.798_368_53e+01,
        ];
        for i in 0..3 {
            for j in 0..3 {
                let g = m.modal_damping()[(i, j)];
                assert!(close(g, chat[3 * i + j], 88.0), "Ĉ[{i},{j}] {g}");
            }
        }
        for (g, w) in
            m.modal_input()
                .iter()
                .zip([566.423_383_77, 68_719.914_558_98, 4_591.052_486_43])
        {
            assert!(close(*g, w, w), "ΦᵀQ {g} vs {w}");
        }
    }

    #[test]
    fn physical_mode_shapes() {
        let m = table10();
        let rows: [(f64, [f64; 3]); 7] = [
            (0.0, [0.002_596_63, 0.315_030_16, 0.021_046_59]),
            (0.1, [0.144_086_97, 0.300_973_13, -1.635_541_86]),
            (0.2, [0.517_561_93, 0.245_465_04, -3.773_907_25]),
            (0.239, [0.709_677_97, 0.209_838_47, -4.015_148_37]),
            (0.3, [1.047_239_39, 0.138_906_45, -3.427_253_35]),
            (0.4122, [1.736_589_35, -0.025_294_24, 0.122_215_7]),
            (0.42, [1.785_844_08, -0.037_438_66, 0.425_864_1]),
        ];
        for (y, want) in rows {
            let g = m.displacement_row(y);
            for i in 0..3 {
                // printed to 8 decimals: agree to half a unit in the last place.
                assert!(
                    (g[i] - want[i]).abs() <= 5.1e-9,
                    "g({y})[{i}] = {} vs {}",
                    g[i],
                    want[i]
                );
            }
        }
    }

    #[test]
    fn accelerometer_rows() {
        let m = table10();
        #[rustfmt::skip]
        let rows: [(f64, [f64; 6], f64); 3] = [
            (0.0, [-2.371_710_62e+00, -6.834_798_36e+03, -3.703_682_59e+03, 1.161_763_31e-03, -3.132_580_16e+00, -1.832_813_06e+00], 21_746.942_815_86),
            (0.239, [-6.482_049_16e+02, -4.552_591_44e+03, 7.065_673_60e+05, -3.244_923_47e-01, -2.323_598_00e+00, 3.532_805_20e+02], -3_611.696_981_67),
            (0.42, [-1.631_152_38e+03, 8.122_578_29e+02, -7.494_160_66e+04, -8.155_336_63e-01, 4.112_881_57e-01, -3.747_045_86e+01], 393.926_486_19),
        ];
        for (y, c, d) in rows {
            let row = m.output_row(Measurement::Acceleration, y);
            let scale = c.iter().fold(0.0f64, |a, x| a.max(x.abs()));
            for (j, want) in c.iter().enumerate() {
                assert!(
                    close(row.c[j], *want, scale),
                    "C({y})[{j}] = {} vs {want}",
                    row.c[j]
                );
            }
            assert!(close(row.d, d, d.abs()), "D({y}) = {} vs {d}", row.d);
        }
    }

    #[test]
    fn zero_order_hold_at_one_kilohertz() {
        let m = table10();
        let dm = DiscreteModel::new(&m, 1000.0, m.outputs(&[])).unwrap();
        #[rustfmt::skip]
        let ad = [
            9.995_434_15e-01, -2.672_484_55e-08, -1.409_894_11e-08, 9.996_195_32e-04, 3.689_431_56e-09, 2.372_237_80e-10,
            -1.125_103_91e-09, 9.892_075_55e-01, -1.704_261_75e-06, 3.689_431_56e-09, 9.914_484_24e-04, 2.862_924_63e-08,
            -7.317_884_40e-11, -2.101_154_02e-07, 9.157_756_27e-01, 2.372_237_80e-10, 2.862_924_63e-08, 9.294_440_28e-04,
            -9.130_314_31e-01, -8.004_478_18e-05, -4.174_555_07e-05, 9.990_869_60e-01, 7.352_194_12e-06, 4.606_742_60e-07,
            -3.369_849_10e-06, -2.151_016_26e+01, -5.038_043_21e-03, 7.352_194_12e-06, 9.793_448_01e-01, 5.539_150_49e-05,
            -2.166_752_14e-07, -6.211_313_95e-04, -1.635_592_89e+02, 4.606_742_60e-07, 5.539_150_49e-05, 8.339_997_18e-01,
        ];
        for i in 0..6 {
            for j in 0..6 {
                let w = ad[6 * i + j];
                assert!(
                    close(dm.ad[(i, j)], w, 1.0),
                    "Ad[{i},{j}] = {} vs {w}",
                    dm.ad[(i, j)]
                );
            }
        }
        let bd = [
            2.832_320_55e-04,
            3.418_451_90e-02,
            2.198_009_67e-03,
            5.664_625_05e-01,
            6.813_238_45e+01,
            4.269_093_85,
        ];
        for (i, w) in bd.iter().enumerate() {
            assert!(
                close(dm.bd[(i, 0)], *w, 1.0),
                "Bd[{i}] = {} vs {w}",
                dm.bd[(i, 0)]
            );
        }
    }
}

mod independent {
    use super::*;

    fn beam(link: &LinkSpec) -> Element {
        Element::Beam(BeamSegment {
            length_m: link.length_m,
            mass_per_length_kg_m: link.mass_per_length_kg_m(),
            flexural_rigidity_n_m2: link.flexural_rigidity_n_m2(),
        })
    }

    fn steel_tube() -> LinkSpec {
        LinkSpec {
            length_m: 1.2,
            section: Section::General {
                area_m2: 2.4e-4,
                area_moment_m4: 4.1e-8,
            },
            youngs_modulus_pa: 2.1e11,
            density_kg_m3: 7850.0,
            structural_damping_s: 0.0,
        }
    }

    #[test]
    fn gantry_amm_converges_to_the_exact_whole_robot_chain() {
        // Sliding base (no rotation, no base shear) → belt spring → cart mass → link → payload.
        // Four TMM basis functions: the three lowest modes within 1e-5 relative.
        for (link, payload, cart, belt) in [
            (steel_tube(), 3.0, 25.0, 4e6),
            (flashman(TMM, 2, 0.0).link, 0.05, 4.0, 5e4),
        ] {
            let spec = RobotSpec {
                name: "g".into(),
                link,
                tip: TipSpec {
                    mass_kg: payload,
                    rotary_inertia_kg_m2: 0.0,
                },
                drive: DriveSpec::Gantry {
                    cart_mass_kg: cart,
                    cart_damping_n_s_m: 0.0,
                    belt: BeltSpec::Stiffness {
                        stiffness_n_m: belt,
                    },
                },
                beam_modes: 4,
                basis: BasisSpec::Tmm {
                    sweep_limit_hz: 5000.0,
                },
                sensors: vec![],
            };
            let amm = model(spec).natural_frequencies_hz();
            let chain = Chain::new(
                vec![
                    Element::TranslationalSpring {
                        stiffness_n_m: belt,
                    },
                    Element::PointMass {
                        mass_kg: cart,
                        rotary_inertia_kg_m2: 0.0,
                    },
                    beam(&link),
                    Element::PointMass {
                        mass_kg: payload,
                        rotary_inertia_kg_m2: 0.0,
                    },
                ],
                Boundary::Sliding,
                Boundary::Free,
            )
            .unwrap();
            let exact = chain.natural_frequencies(3, TAU * 5000.0).unwrap();
            for (a, e) in amm.iter().zip(&exact) {
                assert!(
                    rel(*a, e / TAU) < 1e-5,
                    "AMM {a} Hz vs exact {} Hz",
                    e / TAU
                );
                assert!(*a >= e / TAU * (1.0 - 1e-12), "Ritz bound violated");
            }
        }
    }

    #[test]
    fn rotary_links_converge_to_exact_hub_chains() {
        let link = steel_tube();
        for input in [
            RotaryInput::Torque,
            RotaryInput::MotorAngle {
                joint_stiffness_n_m_rad: 800.0,
            },
        ] {
            let spec = RobotSpec {
                name: "r".into(),
                link,
                tip: TipSpec {
                    mass_kg: 1.5,
                    rotary_inertia_kg_m2: 2e-3,
                },
                drive: DriveSpec::Rotary {
                    hub_inertia_kg_m2: 0.4,
                    joint_damping_n_m_s_rad: 0.0,
                    input,
                },
                beam_modes: 4,
                basis: BasisSpec::Tmm {
                    sweep_limit_hz: 5000.0,
                },
                sensors: vec![],
            };
            let m = model(spec);
            let mut elements = Vec::new();
            let base = match input {
                RotaryInput::Torque => Boundary::Pinned,
                RotaryInput::MotorAngle {
                    joint_stiffness_n_m_rad,
                } => {
                    elements.push(Element::RotationalSpring {
                        stiffness_n_m_rad: joint_stiffness_n_m_rad,
                    });
                    Boundary::Clamped
                }
            };
            elements.extend([
                Element::PointMass {
                    mass_kg: 0.0,
                    rotary_inertia_kg_m2: 0.4,
                },
                beam(&link),
                Element::PointMass {
                    mass_kg: 1.5,
                    rotary_inertia_kg_m2: 2e-3,
                },
            ]);
            let exact = Chain::new(elements, base, Boundary::Free)
                .unwrap()
                .natural_frequencies(3, TAU * 5000.0)
                .unwrap();
            let hz = m.natural_frequencies_hz();
            let flexible: Vec<f64> = match input {
                RotaryInput::Torque => {
                    assert_eq!(m.labels()[0], ModeLabel::RigidBody);
                    assert_eq!(hz[0], 0.0);
                    assert!(m.frequencies()[0].damping_ratio.is_none());
                    hz[1..].to_vec()
                }
                RotaryInput::MotorAngle { .. } => hz.clone(),
            };
            for (a, e) in flexible.iter().zip(&exact) {
                assert!(
                    rel(*a, e / TAU) < 1e-5,
                    "{input:?}: AMM {a} Hz vs exact {} Hz",
                    e / TAU
                );
            }
        }
    }

    #[test]
    fn rotary_accelerometer_sees_tangential_acceleration() {
        // C_acc = C_pos·A², D = C_pos·A·B also holds for the hub's r(y) = y (1e-12).
        let link = steel_tube();
        let spec = RobotSpec {
            name: "r".into(),
            link,
            tip: TipSpec {
                mass_kg: 1.5,
                rotary_inertia_kg_m2: 0.0,
            },
            drive: DriveSpec::Rotary {
                hub_inertia_kg_m2: 0.4,
                joint_damping_n_m_s_rad: 2.0,
                input: RotaryInput::Torque,
            },
            beam_modes: 2,
            basis: BasisSpec::Tmm {
                sweep_limit_hz: 1000.0,
            },
            sensors: vec![],
        };
        let m = model(spec);
        let pos = m.output_row(Measurement::Position, 1.2);
        let acc = m.output_row(Measurement::Acceleration, 1.2);
        let c2 = &pos.c * m.a() * m.a();
        assert!((&acc.c - &c2).norm() < 1e-12 * c2.norm());
        assert!((acc.d - (&pos.c * m.a() * m.b())[0]).abs() < 1e-12 * acc.d.abs());
        // A torque on a free hub: the rigid mode's input gain is 1/√J_total-ish, positive.
        assert!(m.modal_input()[0] > 0.0);
    }
}

mod bad_input {
    use super::*;

    #[test]
    fn non_physical_values_name_their_field() {
        type Mutation = Box<dyn Fn(&mut RobotSpec)>;
        let cases: Vec<(Mutation, &str)> = vec![
            (Box::new(|s| s.link.length_m = 0.0), "link.length_m"),
            (
                Box::new(|s| s.link.density_kg_m3 = -1.0),
                "link.density_kg_m3",
            ),
            (
                Box::new(|s| s.link.youngs_modulus_pa = f64::NAN),
                "link.youngs_modulus_pa",
            ),
            (Box::new(|s| s.tip.mass_kg = -0.1), "tip.mass_kg"),
            (
                Box::new(|s| {
                    s.link.section = Section::Rectangular {
                        width_m: 0.03,
                        thickness_m: 0.0,
                    }
                }),
                "link.thickness_m",
            ),
            (Box::new(|s| s.beam_modes = 9), "basis.modes"),
        ];
        for (mutate, field) in cases {
            let mut s = flashman(TMM, 2, 0.0025);
            mutate(&mut s);
            let e = Robot::new(s).unwrap_err().to_string();
            assert!(e.contains(field), "expected {field} in: {e}");
            assert!(
                e.contains("allowed") || e.contains("finite"),
                "no range in: {e}"
            );
        }
    }

    #[test]
    fn fewer_roots_than_requested_below_the_sweep_limit() {
        let mut s = flashman(
            BasisSpec::Tmm {
                sweep_limit_hz: 50.0,
            },
            2,
            0.0025,
        );
        s.beam_modes = 2;
        let e = ModalModel::new(&Robot::new(s).unwrap()).unwrap_err();
        assert!(
            matches!(
                e,
                ModelError::TooFewRoots {
                    found: 1,
                    requested: 2,
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("sweep_limit_hz"));
    }

    #[test]
    fn a_sample_rate_of_zero_is_refused() {
        let m = model(flashman(TMM, 2, 0.0025));
        let e = DiscreteModel::new(&m, 0.0, m.outputs(&[])).unwrap_err();
        assert!(e.to_string().contains("sample_rate_hz"));
    }
}

mod properties {
    use super::*;
    use proptest::prelude::*;

    fn robot_strategy() -> impl Strategy<Value = RobotSpec> {
        (
            (0.05f64..5.0, 0.005f64..0.2, 0.0005f64..0.02),
            (1e9f64..3e11, 500.0f64..20_000.0, 0.0f64..0.01),
            (0.0f64..50.0, 0.0f64..1e-2),
            (0.1f64..500.0, 0.0f64..5_000.0, 1e2f64..1e8),
            (0usize..3, 1usize..=4),
        )
            .prop_map(|(geo, mat, tip, drive, (kind, modes))| {
                let (length_m, width_m, thickness_m) = geo;
                let (e, rho, gamma) = mat;
                let (m0, c0, k0) = drive;
                let drive = match kind {
                    0 => DriveSpec::Gantry {
                        cart_mass_kg: m0,
                        cart_damping_n_s_m: c0,
                        belt: BeltSpec::Stiffness { stiffness_n_m: k0 },
                    },
                    1 => DriveSpec::Rotary {
                        hub_inertia_kg_m2: m0 * 1e-2,
                        joint_damping_n_m_s_rad: c0 * 1e-3,
                        input: RotaryInput::Torque,
                    },
                    _ => DriveSpec::Rotary {
                        hub_inertia_kg_m2: m0 * 1e-2,
                        joint_damping_n_m_s_rad: c0 * 1e-3,
                        input: RotaryInput::MotorAngle {
                            joint_stiffness_n_m_rad: k0 * 1e-3,
                        },
                    },
                };
                RobotSpec {
                    name: "random".into(),
                    link: LinkSpec {
                        length_m,
                        section: Section::Rectangular {
                            width_m,
                            thickness_m,
                        },
                        youngs_modulus_pa: e,
                        density_kg_m3: rho,
                        structural_damping_s: gamma,
                    },
                    tip: TipSpec {
                        mass_kg: tip.0,
                        rotary_inertia_kg_m2: tip.1,
                    },
                    drive,
                    beam_modes: modes,
                    basis: BasisSpec::Tmm {
                        sweep_limit_hz: 20_000.0,
                    },
                    sensors: vec![],
                }
            })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn dare_and_stein_residuals_are_tiny_on_random_systems(
            entries in proptest::collection::vec(-1.0f64..1.0, 36),
            b_entries in proptest::collection::vec(-1.0f64..1.0, 12),
            n in 2usize..=6,
            m in 1usize..=2,
        ) {
            // Random A (possibly unstable), B with m columns: generically controllable, so
            // (A, B) stabilisable and (A, I) detectable. Relative residual < 1e-9.
            let a = nalgebra::DMatrix::from_fn(n, n, |i, j| entries[i * 6 + j] * 1.2);
            let b = nalgebra::DMatrix::from_fn(n, m, |i, j| b_entries[i * 2 + j]);
            let q = nalgebra::DMatrix::identity(n, n);
            let r = nalgebra::DMatrix::identity(m, m);
            match flexstate_core::linalg::dare(&a, &b, &q, &r) {
                Ok(s) => {
                    prop_assert!(s.residual < 1e-9, "DARE residual {}", s.residual);
                    prop_assert!(s.closed_loop_radius < 1.0);
                }
                Err(flexstate_core::linalg::RiccatiError::NotStabilisable { .. }) => {}
                Err(e) => prop_assert!(false, "unexpected {e}"),
            }
            // Stein equation for a stable scaling of A.
            let rho = a.complex_eigenvalues().iter().map(|l| l.norm()).fold(0.0, f64::max);
            if rho > 0.0 {
                let stable = &a / (1.05 * rho);
                let sol = flexstate_core::linalg::stein(&stable, &q).unwrap();
                prop_assert!(sol.residual < 1e-9, "Stein residual {}", sol.residual);
            }
        }

        #[test]
        fn any_valid_robot_builds_a_consistent_model_or_says_why(spec in robot_strategy()) {
            let robot = Robot::new(spec).expect("strategy stays inside the allowed ranges");
            match ModalModel::new(&robot) {
                Ok(m) => {
                    // ΦᵀMΦ = I (1e-9), frequencies ascending, accelerometer identity (1e-9).
                    let (mm, phi) = (m.mechanical().unwrap(), m.phi().unwrap());
                    let id = phi.transpose() * &mm.mass * phi;
                    let n = m.modes();
                    prop_assert!((id - nalgebra::DMatrix::identity(n, n)).norm() < 1e-9);
                    let hz = m.natural_frequencies_hz();
                    prop_assert!(hz.windows(2).all(|w| w[0] <= w[1]));
                    let l = m.link_length_m();
                    let pos = m.output_row(Measurement::Position, l);
                    let acc = m.output_row(Measurement::Acceleration, l);
                    let c2 = &pos.c * m.a() * m.a();
                    prop_assert!((&acc.c - &c2).norm() <= 1e-9 * c2.norm().max(1e-300));
                    prop_assert_eq!(m.frequencies().len(), n);
                }
                Err(e) => {
                    prop_assert!(
                        matches!(e, ModelError::TooFewRoots { .. } | ModelError::SweepIntractable { .. }),
                        "unexpected error {e}"
                    );
                }
            }
        }
    }
}

/// Table 3 (payload 0.291 kg, γ = 0.0005) with another payload.
fn table3(payload_kg: f64) -> Robot {
    let mut s = presets::flashman_table3();
    s.tip.mass_kg = payload_kg;
    Robot::new(s).unwrap()
}

mod table5 {
    //! Gramian used: continuous, AᵀW + WA = −CᵀC (Appendix C calls Matlab's `gram(sys,'o')`
    //! on the continuous plant).
    use super::*;
    use flexstate_core::analysis::placement::*;
    use flexstate_core::analysis::sweep::Probe;
    use flexstate_core::analysis::{GramianKind, StateRule};

    fn spec(fitness: Fitness, seed: u64) -> PlacementSpec {
        PlacementSpec {
            fitness,
            sensors: 1,
            probe: Probe {
                measurement: Measurement::Acceleration,
                noise_density: ADXL325_NOISE_DENSITY,
            },
            fixed: vec![],
            gramian: GramianKind::Continuous,
            noise_weighted: false,
            payloads: None,
            poses_rad: vec![],
            ga: GaSettings::table4(seed),
            dense_points: 4201,
        }
    }

    #[test]
    fn quality_optimum_is_near_the_tip_at_0_4122_m() {
        // ±1 mm, from the GA (refined) and from the dense sweep.
        let (_, r) = place(&table3(0.291), &spec(Fitness::Quality, 1)).unwrap();
        assert!(
            (r.refined_positions_m[0] - 0.4122).abs() < 1e-3,
            "{:?}",
            r.refined_positions_m
        );
        let (dense, _) = r.dense.unwrap();
        assert!((dense - 0.4122).abs() < 1e-3, "{dense}");
    }

    #[test]
    fn per_state_maxima_by_the_physical_rule() {
        // σ1, σ4 at the tip; σ3, σ6 at ≈ 0.239 m (±2 mm); σ2, σ5 (belt/cart) at the cart.
        let (_, r) = place(&table3(0.291), &spec(Fitness::Quality, 1)).unwrap();
        let p = &r.per_state.physical_m;
        assert!(p[0] > 0.419 && p[3] > 0.419, "{p:?}");
        assert!(
            (p[2] - 0.2388).abs() < 2e-3 && (p[5] - 0.2388).abs() < 2e-3,
            "{p:?}"
        );
        assert!(p[1] < 1e-3 && p[4] < 1e-3, "{p:?}");
        // §4.4: one sensor per mode — tip, cart, mid-link (0.420, 0.005, 0.239 in the thesis).
        let m = &r.per_mode_m;
        assert!(
            m[0] > 0.419 && m[1] < 5e-3 && (m[2] - 0.239).abs() < 2e-3,
            "{m:?}"
        );
    }

    #[test]
    fn thesis_rule_reproduces_the_sigma5_artefact_near_one_centimetre() {
        let (_, r) = place(&table3(0.291), &spec(Fitness::Quality, 1)).unwrap();
        let t = &r.per_state.thesis_m;
        assert!(
            (t[4] - 0.0098).abs() < 2e-3,
            "σ5 at {} (thesis: 0.0098 m)",
            t[4]
        );
        assert!((t[2] - 0.2387).abs() < 2e-3 && t[0] > 0.419, "{t:?}");
    }

    #[test]
    fn state_fitness_drives_the_search_to_that_states_maximum() {
        let fitness = Fitness::State {
            index: 2,
            rule: StateRule::Physical,
        };
        let (_, r) = place(&table3(0.291), &spec(fitness, 4)).unwrap();
        assert!(
            (r.refined_positions_m[0] - 0.2388).abs() < 2e-3,
            "{:?}",
            r.refined_positions_m
        );
    }

    #[test]
    fn the_genetic_search_finds_the_dense_optimum_for_nine_of_ten_seeds() {
        let robot = table3(0.291);
        let dense = dense_search(
            &PlacementProblem::new(&robot, &spec(Fitness::Quality, 0)).unwrap(),
            4201,
        )
        .unwrap()
        .0;
        let hits = (1..=10)
            .filter(|&seed| {
                let s = spec(Fitness::Quality, seed);
                let p = PlacementProblem::new(&robot, &s).unwrap();
                let ga = genetic_search(&p, &s.ga).unwrap();
                let (x, _) = refine(&p, &ga.best_positions_m, 0.0042);
                (x[0] - dense).abs() < 1e-3
            })
            .count();
        assert!(hits >= 9, "{hits}/10 seeds within 1 mm of {dense}");
    }
}

mod section_4_6 {
    use super::*;
    use flexstate_core::analysis::GramianKind;
    use flexstate_core::analysis::placement::*;
    use flexstate_core::analysis::sweep::{ObservationSetup, Probe, nodal_points, sweep};

    const ACCEL: Probe = Probe {
        measurement: Measurement::Acceleration,
        noise_density: ADXL325_NOISE_DENSITY,
    };

    fn spec(fitness: Fitness) -> PlacementSpec {
        PlacementSpec {
            fitness,
            sensors: 1,
            probe: ACCEL,
            fixed: vec![],
            gramian: GramianKind::Continuous,
            noise_weighted: false,
            // 0.131–0.431 kg in 10 g steps.
            payloads: Some(PayloadSet::Range {
                lo_kg: 0.131,
                hi_kg: 0.431,
                count: 31,
            }),
            poses_rad: vec![],
            ga: GaSettings::table4(11),
            dense_points: 2101,
        }
    }

    #[test]
    fn a_heavier_payload_moves_the_second_mode_node_onto_the_nominal_optimum() {
        let heavy = ModalModel::new(&table3(0.425)).unwrap();
        let nodes = nodal_points(&heavy, Measurement::Acceleration);
        let beam2 = nodes
            .iter()
            .find(|n| n.label == ModeLabel::Beam(2))
            .unwrap();
        let outer = *beam2.nodes_m.last().unwrap();
        assert!((outer - 0.412).abs() < 1.5e-3, "node at {outer}");
        // The nominal optimum loses most of its observation quality (×10 or worse).
        let (_, nominal) = place(&table3(0.291), &spec(Fitness::Quality)).unwrap();
        let y = nominal.refined_positions_m[0];
        let q_nominal = nominal.refined_fitness;
        let setup =
            ObservationSetup::new(heavy, GramianKind::Continuous, &[], ACCEL, false).unwrap();
        let q_heavy = sweep(&setup, &[y], None).unwrap().quality[0];
        assert!(q_heavy < 0.1 * q_nominal, "Q {q_nominal:e} → {q_heavy:e}");
    }

    #[test]
    fn robust_fitness_moves_the_optimum_outboard_and_keeps_worst_case_quality() {
        let robot = table3(0.291);
        let (_, nominal) = place(&robot, &spec(Fitness::Quality)).unwrap();
        let (robust_problem, robust) = place(&robot, &spec(Fitness::RobustQuality)).unwrap();
        let y_nominal = nominal.refined_positions_m[0];
        let y_robust = robust.refined_positions_m[0];
        assert!(y_robust > y_nominal, "{y_robust} vs {y_nominal}");
        assert!((y_robust - 0.413).abs() < 1e-3, "{y_robust}");
        let worst_nominal = robust_problem.fitness(&[y_nominal]);
        let worst_robust = robust.refined_fitness;
        assert!(
            worst_robust > 10.0 * worst_nominal,
            "{worst_robust:e} vs {worst_nominal:e}"
        );
    }

    #[test]
    fn appendix_c_bug_is_not_reproduced_every_plant_counts() {
        // The robust fitness is the minimum over all perturbed plants, not plant 1's value.
        let robot = table3(0.291);
        let p = PlacementProblem::new(&robot, &spec(Fitness::RobustQuality)).unwrap();
        let per_model = p.perturbed_quality(&[0.4125]);
        let min = per_model.iter().copied().fold(f64::INFINITY, f64::min);
        assert_eq!(p.fitness(&[0.4125]), min);
        assert!(min < per_model[0], "plant 1 is not the worst here");
    }
}

mod gramians {
    use super::*;
    use flexstate_core::analysis::{GramianKind, GramianSolver};

    #[test]
    fn torque_driven_hub_has_no_steady_state_gramian() {
        let mut s = flashman(TMM, 2, 0.0005);
        s.drive = DriveSpec::Rotary {
            hub_inertia_kg_m2: 0.02,
            joint_damping_n_m_s_rad: 0.0,
            input: RotaryInput::Torque,
        };
        let m = model(s);
        for kind in [
            GramianKind::Continuous,
            GramianKind::Discrete {
                sample_rate_hz: 1000.0,
            },
        ] {
            let e = GramianSolver::new(&m, kind).unwrap_err().to_string();
            assert!(
                e.contains("rigid-body") && e.contains("finite-horizon"),
                "{e}"
            );
        }
        let finite = GramianKind::FiniteHorizon {
            sample_rate_hz: 1000.0,
            samples: 5000,
        };
        assert!(GramianSolver::new(&m, finite).is_ok());
    }
}

mod riccati_golden {
    //! tests/golden/riccati_flashman.rs was produced by make_riccati_golden.py (SciPy's
    //! solve_discrete_are) from the model the CLI prints; see the script's docstring.
    use flexstate_core::linalg::dare;
    use flexstate_core::nalgebra::DMatrix;

    mod golden {
        include!("golden/riccati_flashman.rs");
    }

    fn m(g: (usize, usize, &[f64])) -> DMatrix<f64> {
        DMatrix::from_row_slice(g.0, g.1, g.2)
    }

    fn rel(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
        (a - b).norm() / b.norm()
    }

    #[test]
    fn lqr_riccati_solution_and_gain_match_scipy() {
        let s = dare(
            &m(golden::AD),
            &m(golden::BD),
            &DMatrix::identity(6, 6),
            &DMatrix::from_element(1, 1, 1e-6),
        )
        .unwrap();
        assert!(s.residual < 1e-9, "residual {}", s.residual);
        assert!(
            rel(&s.x, &m(golden::X_LQR)) < 1e-7,
            "X off by {}",
            rel(&s.x, &m(golden::X_LQR))
        );
        assert!(
            rel(&s.gain, &m(golden::K_LQR)) < 1e-7,
            "K off by {}",
            rel(&s.gain, &m(golden::K_LQR))
        );
    }

    #[test]
    fn continuous_riccati_solution_matches_scipy() {
        let s = flexstate_core::linalg::care(
            &m(golden::A),
            &m(golden::B),
            &DMatrix::identity(6, 6),
            &DMatrix::from_element(1, 1, 1e-4),
        )
        .unwrap();
        assert!(s.residual < 1e-9, "residual {}", s.residual);
        assert!(
            rel(&s.x, &m(golden::X_CARE)) < 1e-6,
            "X off by {}",
            rel(&s.x, &m(golden::X_CARE))
        );
        assert!(s.closed_loop_abscissa < 0.0);
    }

    #[test]
    fn kalman_covariance_and_gain_match_scipy() {
        let c = m(golden::C);
        let s = dare(
            &m(golden::AD).transpose(),
            &c.transpose(),
            &m(golden::Q_KALMAN),
            &m(golden::R_KALMAN),
        )
        .unwrap();
        assert!(s.residual < 1e-9, "residual {}", s.residual);
        assert!(
            rel(&s.x, &m(golden::P_KALMAN)) < 1e-6,
            "P off by {}",
            rel(&s.x, &m(golden::P_KALMAN))
        );
        let p = &s.x;
        let r = m(golden::R_KALMAN);
        let l = p * c.transpose() * (&c * p * c.transpose() + r).try_inverse().unwrap();
        assert!(
            rel(&l, &m(golden::L_KALMAN)) < 1e-6,
            "L off by {}",
            rel(&l, &m(golden::L_KALMAN))
        );
    }
}

mod observers {
    use super::*;
    use flexstate_core::estimate::*;
    use flexstate_core::nalgebra::{Complex, DMatrix, DVector};

    fn plant() -> (Robot, DiscreteModel) {
        let mut spec = presets::flashman_table10();
        spec.sensors.push(SensorSpec {
            id: "mid".into(),
            kind: SensorKind::Accelerometer,
            location_m: 0.239,
            noise_density: ADXL325_NOISE_DENSITY,
            range: None,
        });
        let robot = Robot::new(spec).unwrap();
        let m = ModalModel::new(&robot).unwrap();
        let d = DiscreteModel::new(&m, 1000.0, m.outputs(robot.sensors())).unwrap();
        (robot, d)
    }

    /// Runs the true plant (same model) from z0 under a smoothed 0.2 m belt move, feeding
    /// the observer; returns the final estimation error norm relative to the state.
    fn track(d: &DiscreteModel, obs: &mut LinearObserver, steps: usize) -> f64 {
        let n = d.ad.nrows();
        let mut z = DVector::from_element(n, 1e-4);
        let mut y = vec![0.0; d.outputs.c.nrows()];
        let mut err = f64::INFINITY;
        for k in 0..steps {
            let t = k as f64 / d.sample_rate_hz;
            let u = 0.2 * (1.0 - (-5.0 * t).exp());
            for (i, yi) in y.iter_mut().enumerate() {
                *yi = (d.outputs.c.row(i) * &z)[0] + d.outputs.d[(i, 0)] * u;
            }
            obs.step(u, &y).unwrap();
            let truth = match obs.form() {
                ObserverForm::Current => z.clone(),
                ObserverForm::Prediction => &d.ad * &z + &d.bd * u,
            };
            err = (obs.state() - &truth).norm() / truth.norm().max(1e-12);
            z = &d.ad * &z + &d.bd * u;
        }
        err
    }

    #[test]
    fn kalman_observers_converge_on_a_correct_model_in_both_forms() {
        let (_, d) = plant();
        let gains = KalmanDesign {
            noise: NoiseModel {
                input_std: 1e-4,
                state_variance: 1e-12,
            },
        }
        .gains(&d)
        .unwrap();
        assert!(gains.riccati.residual < 1e-9);
        for (form, l) in [
            (ObserverForm::Current, gains.current.clone()),
            (ObserverForm::Prediction, gains.prediction.clone()),
        ] {
            let mut obs = LinearObserver::new(&d, l, form).unwrap();
            let err = track(&d, &mut obs, 4000);
            assert!(err < 1e-3, "{form:?}: relative error {err}");
        }
    }

    #[test]
    fn ackermann_places_discrete_observer_poles_for_one_accelerometer() {
        let (_, d) = plant();
        let c = DMatrix::from_row_slice(1, 6, d.outputs.c.row(0).transpose().as_slice());
        let poles: Vec<Complex<f64>> = [0.90, 0.91, 0.92, 0.93, 0.94, 0.95]
            .iter()
            .map(|&p| Complex::new(p, 0.0))
            .collect();
        let l = ackermann_discrete(&d.ad, &c, &poles).unwrap();
        let closed = &d.ad - &l * &c;
        let mut eig: Vec<f64> = closed.complex_eigenvalues().iter().map(|z| z.re).collect();
        eig.sort_by(f64::total_cmp);
        for (got, want) in eig.iter().zip([0.90, 0.91, 0.92, 0.93, 0.94, 0.95]) {
            assert!((got - want).abs() < 1e-6, "{eig:?}");
        }
        assert!(ackermann_discrete(&d.ad, &c, &[Complex::new(1.2, 0.0); 6]).is_err());
    }

    #[test]
    fn non_finite_and_misshapen_samples_are_rejected_and_the_state_kept() {
        let (_, d) = plant();
        let l = DMatrix::from_element(6, 2, 1e-3);
        let mut obs = LinearObserver::new(&d, l, ObserverForm::Current).unwrap();
        obs.step(0.01, &[0.1, 0.2]).unwrap();
        let before = obs.state().clone();
        let e = obs.step(0.01, &[f64::NAN, 0.2]).unwrap_err();
        assert!(
            matches!(
                e,
                ObserverError::NotFinite {
                    what: "output",
                    index: 0
                }
            ),
            "{e}"
        );
        assert!(matches!(
            obs.step(f64::INFINITY, &[0.1, 0.2]),
            Err(ObserverError::NotFinite { what: "input", .. })
        ));
        assert!(matches!(
            obs.step(0.0, &[0.1]),
            Err(ObserverError::OutputCount {
                expected: 2,
                got: 1
            })
        ));
        assert_eq!(obs.state(), &before);
        assert!(LinearObserver::new(&d, DMatrix::zeros(6, 3), ObserverForm::Current).is_err());
    }

    #[test]
    fn time_varying_kalman_filter_converges_to_the_steady_state_gain() {
        let (_, d) = plant();
        let design = KalmanDesign {
            noise: NoiseModel {
                input_std: 1e-4,
                state_variance: 1e-12,
            },
        };
        let gains = design.gains(&d).unwrap();
        let n = d.ad.nrows();
        let mut kf = KalmanFilter::new(
            &d,
            gains.q.clone(),
            gains.r.clone(),
            DVector::zeros(n),
            DMatrix::identity(n, n) * 1e-6,
        )
        .unwrap();
        let y = vec![0.0; d.outputs.c.nrows()];
        for _ in 0..20_000 {
            kf.step(0.0, &y).unwrap();
        }
        let rel = (kf.gain() - &gains.current).norm() / gains.current.norm();
        assert!(rel < 1e-6, "gain differs by {rel}");
        // P stays symmetric positive semidefinite.
        assert!(
            kf.covariance()
                .symmetric_eigenvalues()
                .iter()
                .all(|&l| l > -1e-18)
        );
        // A rejected sample keeps state and covariance; steps allocate nothing.
        let (z, p) = (kf.state().clone(), kf.covariance().clone());
        assert!(kf.step(0.0, &[f64::NAN, 0.0]).is_err());
        assert_eq!((kf.state(), kf.covariance()), (&z, &p));
        let info = allocation_counter::measure(|| {
            for _ in 0..100 {
                kf.step(1e-3, &y).unwrap();
            }
        });
        assert_eq!(info.count_total, 0);
    }

    /// Runs the truth plant (payload `truth_kg`) through one Table 8 move and back, feeding a
    /// payload EKF that starts from `guess_kg`; returns (final estimate, its std).
    fn ekf_run(truth_kg: f64, guess_kg: f64, noise: bool) -> (f64, f64, usize) {
        use flexstate_core::control::{Cycle, Leg};
        use flexstate_core::sim::{Plant, SensorNoise};
        let mut truth_spec = presets::flashman_table10();
        truth_spec.tip.mass_kg = truth_kg;
        let truth = Robot::new(truth_spec.clone()).unwrap();
        let mut plant = Plant::new(
            &truth,
            1000.0,
            1,
            SensorNoise {
                enabled: noise,
                encoder_resolution: None,
                seed: 5,
            },
        )
        .unwrap();
        plant.settle_at(0.0).unwrap();
        let mut guess_spec = truth_spec;
        guess_spec.tip.mass_kg = guess_kg;
        let guess = Robot::new(guess_spec).unwrap();
        let mut ekf = PayloadEkf::new(
            &guess,
            1000.0,
            EkfNoise {
                input_std: 1e-5,
                mass_std_per_sqrt_s: 1e-4,
                initial_mass_std_kg: 0.1,
            },
            0.0,
        )
        .unwrap();
        let cycle = Cycle::new(
            0.0,
            &[
                Leg {
                    target: 0.2,
                    dwell_s: 1.5,
                },
                Leg {
                    target: 0.0,
                    dwell_s: 1.5,
                },
            ],
            2.0,
            30.0,
        )
        .unwrap();
        let sensors = guess.sensors().to_vec();
        let mut y = Vec::new();
        let mut rejected = 0;
        for k in 0..(cycle.duration_s() * 1000.0) as usize {
            let u = cycle.at(k as f64 / 1000.0).0;
            plant.measure(&sensors, u, &mut y);
            if ekf.step(u, &y).is_err() {
                rejected += 1;
            }
            plant.step(u);
        }
        (ekf.payload_kg(), ekf.payload_std_kg(), rejected)
    }

    #[test]
    fn payload_ekf_identifies_the_true_payload_from_a_wrong_start() {
        // Noise-free: within 5 g of the truth from 0.2 kg and from 0.4 kg.
        for guess in [0.2, 0.4] {
            let (m, std, rejected) = ekf_run(0.281, guess, false);
            assert_eq!(rejected, 0);
            assert!((m - 0.281).abs() < 5e-3, "from {guess} kg: {m} kg (±{std})");
        }
        // With ADXL325 noise: within 20 g, and the filter knows it is uncertain.
        let (m, std, _) = ekf_run(0.281, 0.2, true);
        assert!((m - 0.281).abs() < 0.02, "noisy: {m} kg (±{std})");
        assert!(std < 0.05 && std > 0.0);
    }

    #[test]
    fn payload_ekf_steps_allocate_nothing_and_refuse_nan() {
        let robot = Robot::new(presets::flashman_table10()).unwrap();
        let mut ekf = PayloadEkf::new(
            &robot,
            1000.0,
            EkfNoise {
                input_std: 1e-5,
                mass_std_per_sqrt_s: 1e-4,
                initial_mass_std_kg: 0.1,
            },
            0.0,
        )
        .unwrap();
        ekf.step(0.0, &[0.0]).unwrap();
        let info = allocation_counter::measure(|| {
            for k in 0..200 {
                ekf.step(1e-4 * k as f64, &[0.01]).unwrap();
            }
        });
        assert_eq!(info.count_total, 0);
        let before = ekf.state().clone();
        assert!(ekf.step(0.0, &[f64::NAN]).is_err());
        assert_eq!(ekf.state(), &before);
    }

    #[test]
    fn observer_step_allocates_nothing() {
        let (_, d) = plant();
        let mut obs = LinearObserver::new(
            &d,
            DMatrix::from_element(6, 2, 1e-3),
            ObserverForm::Prediction,
        )
        .unwrap();
        let y = [0.1, -0.2];
        obs.step(0.0, &y).unwrap();
        let info = allocation_counter::measure(|| {
            for k in 0..1000 {
                obs.step(k as f64 * 1e-6, &y).unwrap();
            }
        });
        assert_eq!(info.count_total, 0, "allocations in 1000 observer steps");
        // The counter does count: one boxed value is one allocation.
        let probe = allocation_counter::measure(|| {
            std::hint::black_box(Box::new(7u64));
        });
        assert_eq!(probe.count_total, 1);
    }
}
