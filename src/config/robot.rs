//! The robot configuration file format (TOML or JSON) and its checked conversion into the
//! core's `Robot`.
//!
//! These DTOs only describe the wire/file shape: which sections and keys exist, which are
//! required for which robot kind, and the defaults. Physical validation (ranges, sensors on
//! the link, mode counts) happens once, in `flexstate_core::model::Robot::new`, whose errors
//! name the same keys used here. Unknown keys are rejected so a typo never silently falls
//! back to a default.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use flexstate_core::model::{
    ADXL325_NOISE_DENSITY, BasisSpec, BeltSpec, DriveSpec, LinkSpec, Robot, RobotSpec, RotaryInput,
    Section, SensorKind, SensorSpec, TipSpec,
};

use super::ConfigError;

/// Default strain-gauge noise density, 1/√Hz (a quarter bridge read by a 24-bit ADC).
pub const DEFAULT_STRAIN_NOISE_DENSITY: f64 = 1e-7;
/// Default position-sensor noise density, m/√Hz (a fine linear encoder).
pub const DEFAULT_POSITION_NOISE_DENSITY: f64 = 1e-6;
/// Default number of beam modes.
pub const DEFAULT_BEAM_MODES: usize = 2;
/// Default TMM sweep limit, Hz (Appendix B's F_Max).
pub const DEFAULT_SWEEP_LIMIT_HZ: f64 = 1000.0;

/// Which kind of robot the file describes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum RobotKind {
    /// Cart on a belt carrying a flexible link (needs `[cart]` and `[belt]`).
    Gantry,
    /// Flexible link on a rotating hub (needs `[hub]`).
    Rotary,
}

/// A whole robot file.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    /// Human-readable name.
    pub name: String,
    /// `gantry` or `rotary`.
    pub kind: RobotKind,
    /// The flexible link.
    pub link: LinkConfig,
    /// The tip payload.
    pub tip: TipConfig,
    /// Gantry only: the cart.
    pub cart: Option<CartConfig>,
    /// Gantry only: the belt.
    pub belt: Option<BeltConfig>,
    /// Rotary only: the hub.
    pub hub: Option<HubConfig>,
    /// Shape functions and mode count.
    #[serde(default)]
    pub basis: BasisConfig,
    /// Sensors in output order.
    #[serde(default)]
    pub sensors: Vec<SensorConfig>,
}

/// `[link]`: give `width_m` + `thickness_m`, or `area_m2` + `area_moment_m4`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LinkConfig {
    /// Length, m.
    pub length_m: f64,
    /// Rectangular section width, m.
    pub width_m: Option<f64>,
    /// Rectangular section thickness (bending direction), m.
    pub thickness_m: Option<f64>,
    /// General section area, m².
    pub area_m2: Option<f64>,
    /// General section area moment, m⁴.
    pub area_moment_m4: Option<f64>,
    /// Young's modulus, Pa.
    pub youngs_modulus_pa: f64,
    /// Density, kg/m³.
    pub density_kg_m3: f64,
    /// Structural damping coefficient γ (C = γK), s.
    pub structural_damping_s: f64,
}

/// `[tip]`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TipConfig {
    /// Payload mass, kg.
    pub mass_kg: f64,
    /// Rotary inertia about the tip, kg·m² (default 0).
    #[serde(default)]
    pub rotary_inertia_kg_m2: f64,
}

/// `[cart]`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CartConfig {
    /// Cart mass, kg.
    pub mass_kg: f64,
    /// Viscous damping to the track, N·s/m.
    pub damping_n_s_m: f64,
}

/// `[belt]`: `stiffness_n_m`, or the four cable keys (eq. 105–106).
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct BeltConfig {
    /// K_belt, N/m.
    pub stiffness_n_m: Option<f64>,
    /// Number of steel cables.
    pub cables: Option<usize>,
    /// Cable diameter, m.
    pub cable_diameter_m: Option<f64>,
    /// Cable Young's modulus, Pa.
    pub cable_modulus_pa: Option<f64>,
    /// Free belt length, m.
    pub free_length_m: Option<f64>,
}

/// What drives the hub.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum HubInput {
    /// A hub torque, N·m.
    Torque,
    /// The measured motor angle through a joint spring, rad.
    MotorAngle,
}

/// `[hub]`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct HubConfig {
    /// Hub inertia, kg·m².
    pub inertia_kg_m2: f64,
    /// Viscous joint damping, N·m·s/rad.
    pub damping_n_m_s_rad: f64,
    /// `torque` or `motor_angle`.
    pub input: HubInput,
    /// Joint stiffness, N·m/rad (required for `motor_angle`).
    pub joint_stiffness_n_m_rad: Option<f64>,
}

/// Basis family.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum BasisKind {
    /// TMM mode shapes of the clamped link (default).
    #[default]
    Tmm,
    /// Monomials (y/L)^{j+1}.
    Polynomial,
}

/// `[basis]`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct BasisConfig {
    /// `tmm` (default) or `polynomial`.
    #[serde(default)]
    pub kind: BasisKind,
    /// Beam modes kept, 1–4 (default 2; not with `accuracy`).
    pub modes: Option<usize>,
    /// Instead of `modes`: the fewest beam modes (2–4) for which no mode's frequency moved
    /// by more than this (relative, e.g. 1e-3) when the last was added.
    pub accuracy: Option<f64>,
    /// Polynomial series length (polynomial only).
    pub series_length: Option<usize>,
    /// TMM frequency sweep limit, Hz (default 1000).
    #[serde(default = "default_sweep_limit")]
    pub sweep_limit_hz: f64,
}

fn default_sweep_limit() -> f64 {
    DEFAULT_SWEEP_LIMIT_HZ
}

impl Default for BasisConfig {
    fn default() -> Self {
        Self {
            kind: BasisKind::Tmm,
            modes: None,
            accuracy: None,
            series_length: None,
            sweep_limit_hz: DEFAULT_SWEEP_LIMIT_HZ,
        }
    }
}

/// Sensor kind names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum SensorKindConfig {
    /// Accelerometer, m/s².
    Accelerometer,
    /// Strain gauge.
    Strain,
    /// Position (encoder at 0), m.
    Position,
}

/// `[[sensors]]`.
#[derive(Debug, Clone, Deserialize, Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// Unique id.
    pub id: String,
    /// `accelerometer`, `strain` or `position`.
    pub kind: SensorKindConfig,
    /// Distance from the link base, m.
    pub location_m: f64,
    /// Noise density in the measurement unit per √Hz (defaults: accelerometer 250 µg/√Hz
    /// (ADXL325), strain 1e-7, position 1e-6 m).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub noise_density: Option<f64>,
    /// Strain only: distance from the neutral axis, m (default: half the thickness).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub distance_from_neutral_axis_m: Option<f64>,
    /// Accelerometer only: its full scale, m/s² (the ADXL325 is ±5 g, 49 m/s²): a reading
    /// at or past ±range is saturated, stored as it came and not used by the bank.
    /// Default: unbounded (only non-finite readings are unusable).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub range_m_s2: Option<f64>,
}

impl From<&SensorSpec> for SensorConfig {
    /// The file entry that gives `s` back (every value explicit).
    fn from(s: &SensorSpec) -> Self {
        let (kind, distance) = match s.kind {
            SensorKind::Accelerometer => (SensorKindConfig::Accelerometer, None),
            SensorKind::Position => (SensorKindConfig::Position, None),
            SensorKind::Strain {
                distance_from_neutral_axis_m,
            } => (SensorKindConfig::Strain, Some(distance_from_neutral_axis_m)),
        };
        Self {
            id: s.id.clone(),
            kind,
            location_m: s.location_m,
            noise_density: Some(s.noise_density),
            distance_from_neutral_axis_m: distance,
            range_m_s2: s.range,
        }
    }
}

fn invalid(field: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field: field.to_owned(),
        reason: reason.into(),
    }
}

impl TryFrom<RobotConfig> for Robot {
    type Error = ConfigError;

    fn try_from(c: RobotConfig) -> Result<Self, Self::Error> {
        let link = link_spec(&c.link, "link")?;
        let what = match c.kind {
            RobotKind::Gantry => "a gantry",
            RobotKind::Rotary => "a rotary robot",
        };
        let drive = drive_spec(
            what,
            c.kind == RobotKind::Rotary,
            c.cart.as_ref(),
            c.belt.as_ref(),
            c.hub.as_ref(),
        )?;
        let b = &c.basis;
        let basis = match (b.kind, b.series_length) {
            (BasisKind::Tmm, None) => BasisSpec::Tmm {
                sweep_limit_hz: b.sweep_limit_hz,
            },
            (BasisKind::Tmm, Some(_)) => {
                return Err(invalid(
                    "basis.series_length",
                    "only used with kind = \"polynomial\"",
                ));
            }
            (BasisKind::Polynomial, Some(series_length)) => BasisSpec::Polynomial {
                series_length,
                sweep_limit_hz: b.sweep_limit_hz,
            },
            (BasisKind::Polynomial, None) => {
                return Err(invalid(
                    "basis.series_length",
                    "required with kind = \"polynomial\"",
                ));
            }
        };
        let sensors = sensor_specs(&c.sensors, link.section.half_thickness_m())?;
        let spec = RobotSpec {
            name: c.name,
            link,
            tip: TipSpec {
                mass_kg: c.tip.mass_kg,
                rotary_inertia_kg_m2: c.tip.rotary_inertia_kg_m2,
            },
            drive,
            beam_modes: b.modes.unwrap_or(DEFAULT_BEAM_MODES),
            basis,
            sensors,
        };
        let spec = match (b.modes, b.accuracy) {
            (Some(_), Some(_)) => {
                return Err(invalid(
                    "basis.accuracy",
                    "give basis.modes or basis.accuracy, not both",
                ));
            }
            (None, Some(accuracy)) => RobotSpec {
                beam_modes: flexstate_core::model::convergence::fewest_beam_modes(&spec, accuracy)?,
                ..spec
            },
            _ => spec,
        };
        Ok(Robot::new(spec)?)
    }
}

/// A `[link]` table's link (`field` names it in errors: `link`, `links[1]`).
pub(crate) fn link_spec(l: &LinkConfig, field: &str) -> Result<LinkSpec, ConfigError> {
    let section = match (l.width_m, l.thickness_m, l.area_m2, l.area_moment_m4) {
        (Some(width_m), Some(thickness_m), None, None) => Section::Rectangular {
            width_m,
            thickness_m,
        },
        (None, None, Some(area_m2), Some(area_moment_m4)) => Section::General {
            area_m2,
            area_moment_m4,
        },
        _ => {
            return Err(invalid(
                field,
                "give either width_m and thickness_m, or area_m2 and area_moment_m4",
            ));
        }
    };
    Ok(LinkSpec {
        length_m: l.length_m,
        section,
        youngs_modulus_pa: l.youngs_modulus_pa,
        density_kg_m3: l.density_kg_m3,
        structural_damping_s: l.structural_damping_s,
    })
}
/// The drive of a robot file from its tables: `[cart]` and `[belt]` for a belt-driven cart,
/// `[hub]` for a hub (`rotary`); `what` names the robot in the refusals.
pub(crate) fn drive_spec(
    what: &str,
    rotary: bool,
    cart: Option<&CartConfig>,
    belt: Option<&BeltConfig>,
    hub: Option<&HubConfig>,
) -> Result<DriveSpec, ConfigError> {
    if !rotary {
        if hub.is_some() {
            return Err(invalid(
                "hub",
                format!("{what} has no [hub]; use [cart] and [belt]"),
            ));
        }
        let cart = cart.ok_or_else(|| invalid("cart", format!("{what} needs a [cart] section")))?;
        let belt = belt.ok_or_else(|| invalid("belt", format!("{what} needs a [belt] section")))?;
        return Ok(DriveSpec::Gantry {
            cart_mass_kg: cart.mass_kg,
            cart_damping_n_s_m: cart.damping_n_s_m,
            belt: belt_spec(belt)?,
        });
    }
    if cart.is_some() || belt.is_some() {
        return Err(invalid(
            "cart",
            format!("{what} has no [cart] or [belt]; use [hub]"),
        ));
    }
    let hub = hub.ok_or_else(|| invalid("hub", format!("{what} needs a [hub] section")))?;
    let input = match (hub.input, hub.joint_stiffness_n_m_rad) {
        (HubInput::Torque, None) => RotaryInput::Torque,
        (HubInput::MotorAngle, Some(joint_stiffness_n_m_rad)) => RotaryInput::MotorAngle {
            joint_stiffness_n_m_rad,
        },
        (HubInput::Torque, Some(_)) => {
            return Err(invalid(
                "hub.joint_stiffness_n_m_rad",
                "only used with input = \"motor_angle\"",
            ));
        }
        (HubInput::MotorAngle, None) => {
            return Err(invalid(
                "hub.joint_stiffness_n_m_rad",
                "required with input = \"motor_angle\"",
            ));
        }
    };
    Ok(DriveSpec::Rotary {
        hub_inertia_kg_m2: hub.inertia_kg_m2,
        joint_damping_n_m_s_rad: hub.damping_n_m_s_rad,
        input,
    })
}

/// A `[belt]` table's belt: its stiffness, or its cables (eq. 105–106).
pub(crate) fn belt_spec(belt: &BeltConfig) -> Result<BeltSpec, ConfigError> {
    match (
        belt.stiffness_n_m,
        belt.cables,
        belt.cable_diameter_m,
        belt.cable_modulus_pa,
        belt.free_length_m,
    ) {
        (Some(stiffness_n_m), None, None, None, None) => Ok(BeltSpec::Stiffness { stiffness_n_m }),
        (None, Some(count), Some(diameter_m), Some(modulus_pa), Some(free_length_m)) => {
            Ok(BeltSpec::Cables {
                count,
                diameter_m,
                modulus_pa,
                free_length_m,
            })
        }
        _ => Err(invalid(
            "belt",
            "give either stiffness_n_m, or cables, cable_diameter_m, cable_modulus_pa and free_length_m",
        )),
    }
}

/// The sensors of a robot file: kinds, the keys that apply to each, default noise. A strain
/// gauge's distance from the neutral axis defaults to `half_thickness_m` when the link's
/// section gives one.
pub(crate) fn sensor_specs(
    configs: &[SensorConfig],
    half_thickness_m: Option<f64>,
) -> Result<Vec<SensorSpec>, ConfigError> {
    let mut sensors = Vec::with_capacity(configs.len());
    for (i, s) in configs.iter().enumerate() {
        let kind = match s.kind {
            SensorKindConfig::Accelerometer | SensorKindConfig::Position
                if s.distance_from_neutral_axis_m.is_some() =>
            {
                return Err(invalid(
                    &format!("sensors[{i}].distance_from_neutral_axis_m"),
                    "only used by strain sensors",
                ));
            }
            SensorKindConfig::Accelerometer => SensorKind::Accelerometer,
            SensorKindConfig::Position => SensorKind::Position,
            SensorKindConfig::Strain => SensorKind::Strain {
                distance_from_neutral_axis_m: match s
                    .distance_from_neutral_axis_m
                    .or(half_thickness_m)
                {
                    Some(v) => v,
                    None => {
                        return Err(invalid(
                            &format!("sensors[{i}].distance_from_neutral_axis_m"),
                            "required for a strain sensor unless the link is a rectangle (half its thickness is the default)",
                        ));
                    }
                },
            },
        };
        if let Some(r) = s.range_m_s2 {
            let key = format!("sensors[{i}].range_m_s2");
            if s.kind != SensorKindConfig::Accelerometer {
                return Err(invalid(&key, "only for accelerometers"));
            }
            if !(r.is_finite() && r > 0.0 && r <= 1e6) {
                return Err(invalid(&key, format!("{r}: allowed (0, 1e6] m/s²")));
            }
        }
        let default_noise = match s.kind {
            SensorKindConfig::Accelerometer => ADXL325_NOISE_DENSITY,
            SensorKindConfig::Strain => DEFAULT_STRAIN_NOISE_DENSITY,
            SensorKindConfig::Position => DEFAULT_POSITION_NOISE_DENSITY,
        };
        sensors.push(SensorSpec {
            id: s.id.clone(),
            kind,
            location_m: s.location_m,
            noise_density: s.noise_density.unwrap_or(default_noise),
            range: s.range_m_s2,
        });
    }
    Ok(sensors)
}
