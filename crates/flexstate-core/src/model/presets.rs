//! The thesis's FLASHMan testbed as ready-made robot descriptions, so tests, benchmarks and
//! demos build the same robot from one place (the TOML files in `examples/` are the same
//! data for users).
//!
//! - [`flashman_table1`]: Table 1 / Appendix B (payload 0.281 kg, γ = 0.0025);
//! - [`flashman_table3`]: Table 3, the sensor-placement study (payload 0.291 kg, γ = 0.0005);
//! - [`flashman_table10`]: Table 10, the Chapter VI bank plant (payload 0.281 kg, γ = 0.0005).
//!
//! Each has one tip accelerometer (ADXL325 noise) and two TMM beam modes;
//! [`with_accelerometers`] swaps in another set (e.g. Table 12's cart, 0.239 m and tip).

use super::robot::{
    ADXL325_NOISE_DENSITY, BasisSpec, BeltSpec, DriveSpec, LinkSpec, RobotSpec, Section,
    SensorKind, SensorSpec, TipSpec,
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
