//! The thesis's FLASHMan testbed as ready-made robot descriptions, so tests, benchmarks and
//! demos build the same robot from one place (the TOML files in `examples/` are the same
//! data for users).
//!
//! - [`flashman_table1`]: Table 1 / Appendix B (payload 0.281 kg, γ = 0.0025);
//! - [`flashman_table3`]: Table 3, the sensor-placement study (payload 0.291 kg, γ = 0.0005);
//! - [`flashman_table10`]: Table 10, the Chapter VI bank plant (payload 0.281 kg, γ = 0.0005);
//! - [`two_link_arm`]: `examples/chain/two-link.toml`'s chain on Table 10's cart.
//!
//! Each has one tip accelerometer (ADXL325 noise) and two TMM beam modes;
//! [`with_accelerometers`] swaps in another set (e.g. Table 12's cart, 0.239 m and tip).

use super::chain_amm::{ChainLink, ChainSpec};
use super::robot::{
    ADXL325_NOISE_DENSITY, BasisSpec, BeltSpec, DriveSpec, LinkSpec, RobotSpec, RotaryInput,
    Section, SensorKind, SensorSpec, TipSpec,
};

/// Thesis Table 1 (and Appendix B): the nominal FLASHMan.
pub fn flashman_table1() -> RobotSpec {
    RobotSpec {
        name: "FLASHMan".into(),
        link: LinkSpec {
            length_m: 0.42,
            section: Section::Rectangular {
                width_m: 0.0381,
                thickness_m: 0.00317,
            },
            youngs_modulus_pa: 7e10,
            density_kg_m3: 2700.0,
            structural_damping_s: 0.0025,
        },
        tip: TipSpec {
            mass_kg: 0.281,
            rotary_inertia_kg_m2: 0.0,
        },
        drive: DriveSpec::Gantry {
            cart_mass_kg: 10.0,
            cart_damping_n_s_m: 100.0,
            // 7 steel cables: K_belt = 2.1814e5 N/m (eq. 105–106).
            belt: BeltSpec::Cables {
                count: 7,
                diameter_m: 3.81e-4,
                modulus_pa: 2.05e11,
                free_length_m: 0.75,
            },
        },
        beam_modes: 2,
        basis: BasisSpec::Tmm {
            sweep_limit_hz: 1000.0,
        },
        sensors: vec![SensorSpec {
            id: "tip".into(),
            kind: SensorKind::Accelerometer,
            location_m: 0.42,
            noise_density: ADXL325_NOISE_DENSITY,
            range: None,
        }],
    }
}

/// Thesis Table 3: Table 1 with a 0.291 kg payload and structural damping 0.0005.
pub fn flashman_table3() -> RobotSpec {
    let mut s = flashman_table1();
    s.name = "FLASHMan (Table 3)".into();
    s.tip.mass_kg = 0.291;
    s.link.structural_damping_s = 0.0005;
    s
}

/// Thesis Table 10: Table 1 with structural damping 0.0005 (the reference vectors' model).
pub fn flashman_table10() -> RobotSpec {
    let mut s = flashman_table1();
    s.name = "FLASHMan (Table 10)".into();
    s.link.structural_damping_s = 0.0005;
    s
}

/// Table 12's sensor set: accelerometers at the cart, 0.239 m and the tip (§6.4.1).
pub const TABLE12_ACCELEROMETERS: [(&str, f64); 3] = [("cart", 0.0), ("mid", 0.239), ("tip", 0.42)];

/// `spec` with ADXL325 accelerometers at the given (id, location) pairs instead of its sensors.
pub fn with_accelerometers(mut spec: RobotSpec, sensors: &[(&str, f64)]) -> RobotSpec {
    spec.sensors = sensors
        .iter()
        .map(|(id, y)| SensorSpec {
            id: (*id).into(),
            kind: SensorKind::Accelerometer,
            location_m: *y,
            noise_density: ADXL325_NOISE_DENSITY,
            range: None,
        })
        .collect();
    spec
}

/// FLASHMan's link (Table 1's section and material, Table 10's γ) cut to `length_m`.
pub fn flashman_link(length_m: f64) -> LinkSpec {
    LinkSpec {
        length_m,
        ..flashman_table10().link
    }
}

/// `examples/chain/two-link.toml`'s arm at elbow angle `elbow_rad`: Table 10's cart and
/// belt, a 0.25 m upper link and a 0.2 m forearm of FLASHMan's link on a 40 N·m/rad elbow
/// with a 0.1 kg motor, a 0.2 kg payload, three chain modes, accelerometers at the cart, the
/// elbow and the tip.
pub fn two_link_arm(elbow_rad: f64) -> ChainSpec {
    let link = |length_m: f64, angle: f64, k: f64, m: f64| ChainLink {
        link: flashman_link(length_m),
        rigid: false,
        joint_angle_rad: angle,
        joint_stiffness_n_m_rad: k,
        joint_mass_kg: m,
    };
    let accel = |id: &str, at: f64| SensorSpec {
        id: id.into(),
        kind: SensorKind::Accelerometer,
        location_m: at,
        noise_density: ADXL325_NOISE_DENSITY,
        range: None,
    };
    ChainSpec {
        name: "two-link arm".into(),
        drive: DriveSpec::Gantry {
            cart_mass_kg: 10.0,
            cart_damping_n_s_m: 100.0,
            belt: BeltSpec::Stiffness {
                stiffness_n_m: 2.1814e5,
            },
        },
        links: vec![
            link(0.25, 0.0, f64::INFINITY, 0.0),
            link(0.2, elbow_rad, 40.0, 0.1),
        ],
        tip: TipSpec {
            mass_kg: 0.2,
            rotary_inertia_kg_m2: 0.0,
        },
        modes: 3,
        sweep_limit_hz: 2000.0,
        sensors: vec![accel("cart", 0.0), accel("elbow", 0.25), accel("tip", 0.45)],
    }
}

/// `examples/chain/three-link.toml`'s arm at elbow and wrist angles `elbow_rad`, `wrist_rad`:
/// [`two_link_arm`] with a 0.15 m hand of FLASHMan's link on a 20 N·m/rad wrist carrying a
/// 0.05 kg motor, accelerometers at the cart, the elbow, the wrist and the tip.
pub fn three_link_arm(elbow_rad: f64, wrist_rad: f64) -> ChainSpec {
    let mut spec = two_link_arm(elbow_rad);
    spec.name = "three-link arm".into();
    spec.links.push(ChainLink {
        link: flashman_link(0.15),
        rigid: false,
        joint_angle_rad: wrist_rad,
        joint_stiffness_n_m_rad: 20.0,
        joint_mass_kg: 0.05,
    });
    let mut wrist = spec.sensors[1].clone();
    wrist.id = "wrist".into();
    wrist.location_m = 0.45;
    spec.sensors.insert(2, wrist);
    spec.sensors[3].location_m = 0.6;
    spec
}

/// `examples/chain/two-link-hub.toml`'s arm: [`two_link_arm`]'s links, elbow and payload on
/// a hub instead of the cart (0.01 kg·m², 0.05 N·m·s/rad, driven by its motor angle through
/// a 200 N·m/rad joint), accelerometers on the upper link, at the elbow and at the tip.
pub fn two_link_arm_on_hub(elbow_rad: f64) -> ChainSpec {
    let mut spec = two_link_arm(elbow_rad);
    spec.name = "two-link arm on a hub".into();
    spec.drive = DriveSpec::Rotary {
        hub_inertia_kg_m2: 0.01,
        joint_damping_n_m_s_rad: 0.05,
        input: RotaryInput::MotorAngle {
            joint_stiffness_n_m_rad: 200.0,
        },
    };
    spec.sensors[0].id = "upper".into();
    spec.sensors[0].location_m = 0.12;
    spec
}
