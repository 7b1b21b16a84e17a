//! Robot descriptions: what a user says about a flexible manipulator, validated once.
//!
//! Two kinds are supported (thesis Chapter III):
//! - a **gantry** (FLASHMan-like, §3.5): a cart on a belt drive carrying a clamped flexible
//!   link with a tip payload; the input is the belt (pulley) displacement x_d, which reaches
//!   the cart through the belt stiffness K_belt (eq. 105–113);
//! - a **rotary** single flexible link (§3.2.1, eq. 39–55): a hub with inertia and viscous
//!   joint damping driven either by a torque, or — the same trick as the belt (§5.1,
//!   Figure 42) — through a joint spring whose far end is the measured motor angle.
//!
//! `RobotSpec` and its parts are plain data; `Robot::new` checks every field (finite, in
//! range, consistent) and is the only way to get a `Robot`, so everything downstream can rely
//! on a valid description. Units are SI and carried in the field names. This module does no
//! parsing: the service and CLI convert TOML/JSON into a `RobotSpec`.

use super::amm::RigidCoordinate;
use super::error::{Bound, ModelError, Result, check_count, check_range};

/// Standard gravity, m/s² (for converting µg noise densities).
pub const STANDARD_GRAVITY_M_S2: f64 = 9.806_65;

/// ADXL325 accelerometer noise density, 250 µg/√Hz, in (m/s²)/√Hz (thesis §4.2.3).
pub const ADXL325_NOISE_DENSITY: f64 = 250e-6 * STANDARD_GRAVITY_M_S2;

/// Largest number of beam modes a robot model may keep.
pub const MAX_BEAM_MODES: usize = 4;
/// Largest polynomial series length (monomial bases grow ill-conditioned beyond).
pub const MAX_SERIES_LENGTH: usize = 10;
/// Largest number of sensors on one robot.
pub const MAX_SENSORS: usize = 64;

/// Cross-section of the link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Section {
    /// Solid rectangle bending about its width: A = b·t, I = b·t³/12.
    Rectangular {
        /// Width b, m.
        width_m: f64,
        /// Thickness t (in the bending direction), m.
        thickness_m: f64,
    },
    /// Any section given by its area and area moment.
    General {
        /// Cross-sectional area, m².
        area_m2: f64,
        /// Second moment of area about the bending axis, m⁴.
        area_moment_m4: f64,
    },
}

impl Section {
    /// Cross-sectional area A, m².
    pub fn area_m2(&self) -> f64 {
        match *self {
            Section::Rectangular {
                width_m,
                thickness_m,
            } => width_m * thickness_m,
            Section::General { area_m2, .. } => area_m2,
        }
    }

    /// Area moment I, m⁴.
    pub fn area_moment_m4(&self) -> f64 {
        match *self {
            Section::Rectangular {
                width_m,
                thickness_m,
            } => width_m * thickness_m.powi(3) / 12.0,
            Section::General { area_moment_m4, .. } => area_moment_m4,
        }
    }

    /// Half the thickness for a rectangle (the default strain-gauge distance from the
    /// neutral axis); `None` for a general section.
    pub fn half_thickness_m(&self) -> Option<f64> {
        match *self {
            Section::Rectangular { thickness_m, .. } => Some(0.5 * thickness_m),
            Section::General { .. } => None,
        }
    }
}

/// The uniform Euler–Bernoulli flexible link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkSpec {
    /// Length L, m.
    pub length_m: f64,
    /// Cross-section.
    pub section: Section,
    /// Young's modulus E, Pa.
    pub youngs_modulus_pa: f64,
    /// Density ρ, kg/m³.
    pub density_kg_m3: f64,
    /// Structural damping coefficient γ, s: the "loss factor" of Table 1, used as
    /// stiffness-proportional damping C_flex = γ·K_flex (Appendix B).
    pub structural_damping_s: f64,
}

impl LinkSpec {
    /// Mass per unit length μ = ρA, kg/m.
    pub fn mass_per_length_kg_m(&self) -> f64 {
        self.density_kg_m3 * self.section.area_m2()
    }

    /// Flexural rigidity EI, N·m².
    pub fn flexural_rigidity_n_m2(&self) -> f64 {
        self.youngs_modulus_pa * self.section.area_moment_m4()
    }

    /// Link mass ρAL, kg.
    pub fn mass_kg(&self) -> f64 {
        self.mass_per_length_kg_m() * self.length_m
    }
}

/// The payload (and end effector) at the tip, treated as a point mass with optional
/// rotary inertia.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TipSpec {
    /// Tip mass m_p, kg (may be 0).
    pub mass_kg: f64,
    /// Rotary inertia about the tip, kg·m² (may be 0).
    pub rotary_inertia_kg_m2: f64,
}

/// How the belt stiffness is known.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BeltSpec {
    /// K_belt given directly, N/m.
    Stiffness {
        /// K_belt, N/m.
        stiffness_n_m: f64,
    },
    /// K_belt = n·E·π·d²/(4·L_free) from the belt's steel cables (eq. 105–106).
    Cables {
        /// Number of cables n.
        count: usize,
        /// Cable diameter d, m.
        diameter_m: f64,
        /// Cable Young's modulus E, Pa.
        modulus_pa: f64,
        /// Free (equilibrium) length L, m.
        free_length_m: f64,
    },
}

impl BeltSpec {
    /// K_belt, N/m (eq. 106).
    pub fn stiffness_n_m(&self) -> f64 {
        match *self {
            BeltSpec::Stiffness { stiffness_n_m } => stiffness_n_m,
            BeltSpec::Cables {
                count,
                diameter_m,
                modulus_pa,
                free_length_m,
            } => {
                count as f64 * modulus_pa * std::f64::consts::PI * diameter_m * diameter_m
                    / (4.0 * free_length_m)
            }
        }
    }
}

/// What drives a rotary link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RotaryInput {
    /// A torque Γ at the hub (eq. 55); the model has a rigid-body mode.
    Torque,
    /// The measured motor angle θ_m, coupled to the hub through a joint spring
    /// (§5.1, Figure 42): Q = [k_j, 0, …]ᵀ θ_m.
    MotorAngle {
        /// Joint stiffness k_j, N·m/rad.
        joint_stiffness_n_m_rad: f64,
    },
}

/// The drive: what moves the link's base.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DriveSpec {
    /// Cart on a belt (FLASHMan, §3.5); input: belt displacement x_d, m.
    Gantry {
        /// Cart mass m_c, kg.
        cart_mass_kg: f64,
        /// Viscous damping between cart and track, N·s/m.
        cart_damping_n_s_m: f64,
        /// The belt.
        belt: BeltSpec,
    },
    /// Hub rotating about a fixed axis (§3.2.1); input: torque (N·m) or motor angle (rad).
    Rotary {
        /// Hub (joint-side) inertia J_j, kg·m².
        hub_inertia_kg_m2: f64,
        /// Viscous joint damping c_j, N·m·s/rad.
        joint_damping_n_m_s_rad: f64,
        /// Torque or motor-angle input.
        input: RotaryInput,
    },
}

impl DriveSpec {
    /// Stiffness tying the rigid coordinate to the input (K_belt or k_j), or `None` for a
    /// torque-driven hub (which then has a rigid-body mode).
    pub fn drive_stiffness(&self) -> Option<f64> {
        match *self {
            DriveSpec::Gantry { belt, .. } => Some(belt.stiffness_n_m()),
            DriveSpec::Rotary { input, .. } => match input {
                RotaryInput::Torque => None,
                RotaryInput::MotorAngle {
                    joint_stiffness_n_m_rad,
                } => Some(joint_stiffness_n_m_rad),
            },
        }
    }

    /// Checks every value, naming the robot file's key (`cart.*`, `belt.*`, `hub.*`).
    pub fn check(&self) -> Result<()> {
        use Bound::{Closed, Open};
        match *self {
            DriveSpec::Gantry {
                cart_mass_kg,
                cart_damping_n_s_m,
                belt,
            } => {
                check_range("cart.mass_kg", cart_mass_kg, Open(0.0), Closed(1e5), "kg")?;
                let (lo, hi, unit) = CART_DAMPING_N_S_M;
                check_range("cart.damping_n_s_m", cart_damping_n_s_m, lo, hi, unit)?;
                match belt {
                    BeltSpec::Stiffness { stiffness_n_m } => {
                        let (lo, hi, unit) = BELT_STIFFNESS_N_M;
                        check_range("belt.stiffness_n_m", stiffness_n_m, lo, hi, unit)?;
                    }
                    BeltSpec::Cables {
                        count,
                        diameter_m,
                        modulus_pa,
                        free_length_m,
                    } => {
                        check_count("belt.cables", count, 1, 1000)?;
                        check_range(
                            "belt.cable_diameter_m",
                            diameter_m,
                            Open(0.0),
                            Closed(0.1),
                            "m",
                        )?;
                        check_range(
                            "belt.cable_modulus_pa",
                            modulus_pa,
                            Closed(1e5),
                            Closed(2e12),
                            "Pa",
                        )?;
                        check_range(
                            "belt.free_length_m",
                            free_length_m,
                            Open(0.0),
                            Closed(100.0),
                            "m",
                        )?;
                        check_range(
                            "belt (derived stiffness)",
                            belt.stiffness_n_m(),
                            Open(0.0),
                            Closed(1e10),
                            "N/m",
                        )?;
                    }
                }
            }
            DriveSpec::Rotary {
                hub_inertia_kg_m2,
                joint_damping_n_m_s_rad,
                input,
            } => {
                check_range(
                    "hub.inertia_kg_m2",
                    hub_inertia_kg_m2,
                    Open(0.0),
                    Closed(1e5),
                    "kg·m²",
                )?;
                check_range(
                    "hub.damping_n_m_s_rad",
                    joint_damping_n_m_s_rad,
                    Closed(0.0),
                    Closed(1e7),
                    "N·m·s/rad",
                )?;
                if let RotaryInput::MotorAngle {
                    joint_stiffness_n_m_rad,
                } = input
                {
                    check_range(
                        "hub.joint_stiffness_n_m_rad",
                        joint_stiffness_n_m_rad,
                        Open(0.0),
                        Closed(1e10),
                        "N·m/rad",
                    )?;
                }
            }
        }
        Ok(())
    }

    /// The rigid coordinate it moves and the drive's own terms on it: (coordinate, mass or
    /// inertia, damping, stiffness to the input) — m_c, c_c, K_belt for a gantry (eq. 109),
    /// J_j, c_j and k_j (0 for a torque input) for a hub (eq. 45–55).
    pub fn rigid_terms(&self) -> (RigidCoordinate, f64, f64, f64) {
        match *self {
            DriveSpec::Gantry {
                cart_mass_kg,
                cart_damping_n_s_m,
                belt,
            } => (
                RigidCoordinate::CartTranslation,
                cart_mass_kg,
                cart_damping_n_s_m,
                belt.stiffness_n_m(),
            ),
            DriveSpec::Rotary {
                hub_inertia_kg_m2,
                joint_damping_n_m_s_rad,
                ..
            } => (
                RigidCoordinate::HubRotation,
                hub_inertia_kg_m2,
                joint_damping_n_m_s_rad,
                self.drive_stiffness().unwrap_or(0.0),
            ),
        }
    }

    /// Unit of the input u, for reports.
    pub fn input_unit(&self) -> &'static str {
        match *self {
            DriveSpec::Gantry { .. } => "m",
            DriveSpec::Rotary {
                input: RotaryInput::Torque,
                ..
            } => "N·m",
            DriveSpec::Rotary { .. } => "rad",
        }
    }
}

/// The family of assumed-mode shape functions ψ_i for the link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BasisSpec {
    /// Mode shapes of the clamped link with its tip body from the transfer matrix method
    /// (§3.3, eq. 60–62): one function per beam mode.
    Tmm {
        /// Frequency sweep limit for the mode search, Hz (Appendix B uses 1000 Hz).
        sweep_limit_hz: f64,
    },
    /// Monomials ψ_j = (y/L)^{j+1}, j = 1 … `series_length` (eq. 59).
    Polynomial {
        /// Number of basis functions.
        series_length: usize,
        /// Frequency sweep limit for the TMM clamped-link reference frequencies, Hz.
        sweep_limit_hz: f64,
    },
}

impl BasisSpec {
    /// The TMM sweep limit, Hz.
    pub fn sweep_limit_hz(&self) -> f64 {
        match *self {
            BasisSpec::Tmm { sweep_limit_hz } | BasisSpec::Polynomial { sweep_limit_hz, .. } => {
                sweep_limit_hz
            }
        }
    }
}

/// What a sensor measures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SensorKind {
    /// Acceleration of a link point in the direction of motion, m/s² (eq. 135–145).
    Accelerometer,
    /// Surface bending strain at a distance v from the neutral axis (eq. 130–134).
    Strain {
        /// v, m.
        distance_from_neutral_axis_m: f64,
    },
    /// Absolute position of a link point (eq. 121); at location 0 this is the cart
    /// position (encoder), for a rotary link the arc position y·θ + w.
    Position,
}

impl SensorKind {
    /// Short lowercase name used in configurations and reports.
    pub fn name(&self) -> &'static str {
        match self {
            SensorKind::Accelerometer => "accelerometer",
            SensorKind::Strain { .. } => "strain",
            SensorKind::Position => "position",
        }
    }

    /// Unit of the measurement.
    pub fn unit(&self) -> &'static str {
        match self {
            SensorKind::Accelerometer => "m/s²",
            SensorKind::Strain { .. } => "strain",
            SensorKind::Position => "m",
        }
    }
}

/// One sensor on the link.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorSpec {
    /// Unique id (1–64 characters).
    pub id: String,
    /// What it measures.
    pub kind: SensorKind,
    /// Distance from the link base along the link, m (0 = cart/hub, L = tip).
    pub location_m: f64,
    /// White-noise density in the measurement's unit per √Hz.
    pub noise_density: f64,
    /// Full scale in the measurement's unit: a reading at or past ±range is saturated and
    /// not used (`None`: unbounded).
    pub range: Option<f64>,
}

/// A whole robot as the user describes it.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotSpec {
    /// Human-readable name.
    pub name: String,
    /// The flexible link.
    pub link: LinkSpec,
    /// The tip payload.
    pub tip: TipSpec,
    /// The drive.
    pub drive: DriveSpec,
    /// Number of beam (flexible) modes kept in the model, 1–4.
    pub beam_modes: usize,
    /// Shape functions for the assumed-modes model.
    pub basis: BasisSpec,
    /// Sensors, in output order.
    pub sensors: Vec<SensorSpec>,
}

/// Allowed range of a value a bank may vary (`estimate::bank::Parameter`): `Robot::new`
/// checks the robot's own value against it, and a bank its candidates, before any robot
/// is known, so that a bank that no robot could take is refused where it is configured.
pub(crate) type ValueRange = (Bound, Bound, &'static str);
/// `tip.mass_kg`.
pub(crate) const TIP_MASS_KG: ValueRange = (Bound::Closed(0.0), Bound::Closed(1e4), "kg");
/// `link.structural_damping_s`.
pub(crate) const STRUCTURAL_DAMPING_S: ValueRange = (Bound::Closed(0.0), Bound::Closed(1.0), "s");
/// `cart.damping_n_s_m`.
pub(crate) const CART_DAMPING_N_S_M: ValueRange = (Bound::Closed(0.0), Bound::Closed(1e7), "N·s/m");
/// `belt.stiffness_n_m`.
pub(crate) const BELT_STIFFNESS_N_M: ValueRange = (Bound::Open(0.0), Bound::Closed(1e10), "N/m");
/// Smallest section dimension, m: a thinner beam's stiffness underflows the modal
/// computation (its area moment goes as the fourth power).
const MIN_SECTION_M: f64 = 1e-5;

/// A validated robot description. Only `Robot::new` makes one.
#[derive(Debug, Clone, PartialEq)]
pub struct Robot {
    spec: RobotSpec,
}

impl Robot {
    /// Validates every field of `spec`; errors name the field and the allowed range.
    pub fn new(spec: RobotSpec) -> Result<Self> {
        use Bound::{Closed, Open};
        let l = &spec.link;
        check_range("link.length_m", l.length_m, Open(0.0), Closed(50.0), "m")?;
        match l.section {
            Section::Rectangular {
                width_m,
                thickness_m,
            } => {
                let lo = Closed(MIN_SECTION_M);
                check_range("link.width_m", width_m, lo, Closed(2.0), "m")?;
                check_range("link.thickness_m", thickness_m, lo, Closed(2.0), "m")?;
            }
            Section::General {
                area_m2,
                area_moment_m4,
            } => {
                let lo = MIN_SECTION_M * MIN_SECTION_M;
                check_range("link.area_m2", area_m2, Closed(lo), Closed(1.0), "m²")?;
                check_range(
                    "link.area_moment_m4",
                    area_moment_m4,
                    Closed(lo * lo / 12.0),
                    Closed(1.0),
                    "m⁴",
                )?;
            }
        }
        check_range(
            "link.youngs_modulus_pa",
            l.youngs_modulus_pa,
            Closed(1e5),
            Closed(2e12),
            "Pa",
        )?;
        check_range(
            "link.density_kg_m3",
            l.density_kg_m3,
            Closed(1.0),
            Closed(3e4),
            "kg/m³",
        )?;
        let (lo, hi, unit) = STRUCTURAL_DAMPING_S;
        check_range(
            "link.structural_damping_s",
            l.structural_damping_s,
            lo,
            hi,
            unit,
        )?;
        let (lo, hi, unit) = TIP_MASS_KG;
        check_range("tip.mass_kg", spec.tip.mass_kg, lo, hi, unit)?;
        check_range(
            "tip.rotary_inertia_kg_m2",
            spec.tip.rotary_inertia_kg_m2,
            Closed(0.0),
            Closed(1e4),
            "kg·m²",
        )?;
        spec.drive.check()?;
        check_count("basis.modes", spec.beam_modes, 1, MAX_BEAM_MODES)?;
        check_range(
            "basis.sweep_limit_hz",
            spec.basis.sweep_limit_hz(),
            Open(0.0),
            Closed(1e6),
            "Hz",
        )?;
        if let BasisSpec::Polynomial { series_length, .. } = spec.basis {
            check_count("basis.series_length", series_length, 1, MAX_SERIES_LENGTH)?;
            if series_length < spec.beam_modes {
                return Err(ModelError::Inconsistent {
                    field: "basis.series_length".into(),
                    reason: format!(
                        "a series of {series_length} polynomial(s) cannot give {} beam modes; use series_length ≥ modes",
                        spec.beam_modes
                    ),
                });
            }
        }
        check_count("sensors (count)", spec.sensors.len(), 0, MAX_SENSORS)?;
        for (i, s) in spec.sensors.iter().enumerate() {
            check_sensor(i, s, &spec.sensors[..i], l.length_m)?;
        }
        Ok(Self { spec })
    }

    /// The validated description.
    pub fn spec(&self) -> &RobotSpec {
        &self.spec
    }

    /// The link.
    pub fn link(&self) -> &LinkSpec {
        &self.spec.link
    }

    /// The tip payload.
    pub fn tip(&self) -> &TipSpec {
        &self.spec.tip
    }

    /// The drive.
    pub fn drive(&self) -> &DriveSpec {
        &self.spec.drive
    }

    /// The sensors in output order.
    pub fn sensors(&self) -> &[SensorSpec] {
        &self.spec.sensors
    }

    /// A copy with another tip payload mass (the parameter a bank varies), re-validated.
    pub fn with_tip_mass(&self, mass_kg: f64) -> Result<Self> {
        let mut spec = self.spec.clone();
        spec.tip.mass_kg = mass_kg;
        Self::new(spec)
    }

    /// A copy of a gantry with its belt given as this stiffness (eq. 106's K_belt),
    /// re-validated; a rotary robot has no belt.
    pub fn with_belt_stiffness(&self, stiffness_n_m: f64) -> Result<Self> {
        let mut spec = self.spec.clone();
        match &mut spec.drive {
            DriveSpec::Gantry { belt, .. } => *belt = BeltSpec::Stiffness { stiffness_n_m },
            DriveSpec::Rotary { .. } => {
                return Err(ModelError::Inconsistent {
                    field: "belt.stiffness_n_m".into(),
                    reason: "a rotary robot has no belt".into(),
                });
            }
        }
        Self::new(spec)
    }
}

/// A sensor's white-noise density, unit/√Hz: positive, at most 1e3 (every robot kind's).
pub(crate) fn check_noise_density(field: &str, value: f64) -> Result<()> {
    check_range(
        field,
        value,
        Bound::Open(0.0),
        Bound::Closed(1e3),
        "unit/√Hz",
    )
}

/// What every robot kind checks of sensor `i` (`sensors[i].…`): its id against the
/// `earlier` sensors', its place in [0, `length_m`] along the link or chain, its noise
/// density, range and a strain gauge's distance from the neutral axis. (An imported robot
/// also needs it at a station.)
pub(crate) fn check_sensor(
    i: usize,
    s: &SensorSpec,
    earlier: &[SensorSpec],
    length_m: f64,
) -> Result<()> {
    let field = |f: &str| format!("sensors[{i}].{f}");
    check_sensor_id(&field("id"), &s.id, earlier.iter().map(|o| &o.id))?;
    if !s.location_m.is_finite() {
        return Err(ModelError::NotFinite {
            field: field("location_m"),
            value: s.location_m,
        });
    }
    if !(0.0..=length_m).contains(&s.location_m) {
        return Err(ModelError::SensorOffLink {
            field: field("location_m"),
            location_m: s.location_m,
            length_m,
        });
    }
    check_noise_density(&field("noise_density"), s.noise_density)?;
    if let Some(range) = s.range {
        check_range(
            &field("range"),
            range,
            Bound::Open(0.0),
            Bound::Closed(1e9),
            "unit",
        )?;
    }
    if let SensorKind::Strain {
        distance_from_neutral_axis_m,
    } = s.kind
    {
        check_range(
            &field("distance_from_neutral_axis_m"),
            distance_from_neutral_axis_m,
            Bound::Open(0.0),
            Bound::Closed(1.0),
            "m",
        )?;
    }
    Ok(())
}

/// A sensor id is 1 to 64 characters and not one of the `earlier` ids (which are the
/// `sensors[j]` before it); `field` is the id's configuration path.
pub(crate) fn check_sensor_id<'a>(
    field: &str,
    id: &str,
    earlier: impl Iterator<Item = &'a String>,
) -> Result<()> {
    if id.is_empty() || id.chars().count() > 64 {
        return Err(ModelError::InvalidSensorId {
            field: field.into(),
            reason: "must be 1 to 64 characters".into(),
        });
    }
    if let Some(j) = earlier.into_iter().position(|o| o == id) {
        return Err(ModelError::InvalidSensorId {
            field: field.into(),
            reason: format!("'{id}' is already used by sensors[{j}]"),
        });
    }
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// The FLASHMan description of thesis Table 1 / Appendix B.
    pub(crate) fn flashman_spec() -> RobotSpec {
        crate::model::presets::flashman_table1()
    }

    #[test]
    fn table1_derived_quantities() {
        let r = Robot::new(flashman_spec()).unwrap();
        // Table 1: I = 1.0114e-10 m⁴, K_b = 2.1814e5 N/m.
        assert!((r.link().section.area_moment_m4() - 1.0114e-10).abs() < 5e-15);
        let kb = r.drive().drive_stiffness().unwrap();
        assert!((kb - 2.1814e5).abs() < 5.0, "{kb}");
    }

    #[test]
    fn negative_length_is_rejected_with_field_name() {
        let mut s = flashman_spec();
        s.link.length_m = -0.4;
        let e = Robot::new(s).unwrap_err();
        assert!(e.to_string().contains("link.length_m"), "{e}");
    }

    #[test]
    fn zero_cart_mass_and_modulus_are_rejected() {
        let mut s = flashman_spec();
        s.drive = DriveSpec::Gantry {
            cart_mass_kg: 0.0,
            cart_damping_n_s_m: 100.0,
            belt: BeltSpec::Stiffness { stiffness_n_m: 1e5 },
        };
        assert!(
            Robot::new(s)
                .unwrap_err()
                .to_string()
                .contains("cart.mass_kg")
        );
        let mut s = flashman_spec();
        s.link.youngs_modulus_pa = 0.0;
        assert!(
            Robot::new(s)
                .unwrap_err()
                .to_string()
                .contains("youngs_modulus_pa")
        );
    }

    #[test]
    fn sensor_off_the_link_is_rejected() {
        let mut s = flashman_spec();
        s.sensors[0].location_m = 0.5;
        let e = Robot::new(s).unwrap_err();
        assert!(matches!(e, ModelError::SensorOffLink { .. }), "{e}");
        assert!(e.to_string().contains("sensors[0].location_m"), "{e}");
    }

    #[test]
    fn mode_count_out_of_range_is_rejected() {
        for modes in [0, 5] {
            let mut s = flashman_spec();
            s.beam_modes = modes;
            let e = Robot::new(s).unwrap_err();
            assert!(e.to_string().contains("basis.modes"), "{e}");
            assert!(e.to_string().contains("1..=4"), "{e}");
        }
    }

    #[test]
    fn duplicate_sensor_ids_are_rejected() {
        let mut s = flashman_spec();
        s.sensors.push(s.sensors[0].clone());
        let e = Robot::new(s).unwrap_err();
        assert!(e.to_string().contains("already used"), "{e}");
    }

    #[test]
    fn short_polynomial_series_is_inconsistent() {
        let mut s = flashman_spec();
        s.basis = BasisSpec::Polynomial {
            series_length: 1,
            sweep_limit_hz: 1000.0,
        };
        assert!(matches!(
            Robot::new(s),
            Err(ModelError::Inconsistent { .. })
        ));
    }
}
