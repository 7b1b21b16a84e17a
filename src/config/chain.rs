//! The `kind = "chain"` robot file: links in series on a belt-driven cart or a hub (README,
//! "Chain robots"), converted into the core's `ChainRobot`, which checks every value.
//!
//! The cart and belt tables (or a rotary file's hub table), tip, basis and sensors are a
//! link file's; `[[links]]` are its `[link]` tables in order, each after the first with a
//! `[links.joint]` table for the joint at its base (its angle at the configured pose,
//! stiffness and motor mass). A sensor's `location_m` is its arc length from the base along
//! the chain.

use serde::{Deserialize, Serialize};

use flexstate_core::model::{ChainLink, ChainRobot, ChainSpec, ModelError, TipSpec};

use super::ConfigError;
use super::robot::{
    BeltConfig, CartConfig, DEFAULT_SWEEP_LIMIT_HZ, HubConfig, LinkConfig, SensorConfig, TipConfig,
    drive_spec, link_spec, sensor_specs,
};

/// Clamped chain modes kept by default.
pub const DEFAULT_CHAIN_MODES: usize = 3;

/// A whole `kind = "chain"` file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChainConfig {
    /// Human-readable name.
    pub name: String,
    /// Always `chain` here.
    pub kind: String,
    /// The cart (with `belt`; or `hub`).
    pub cart: Option<CartConfig>,
    /// The belt.
    pub belt: Option<BeltConfig>,
    /// The hub, for a chain turned about its base instead of carried by a cart.
    pub hub: Option<HubConfig>,
    /// The links, base to tip (two or more).
    pub links: Vec<ChainLinkConfig>,
    /// The payload at the tip.
    pub tip: TipConfig,
    /// Modes kept and the transfer-matrix sweep.
    #[serde(default)]
    pub basis: ChainBasisConfig,
    /// Sensors; `location_m` along the chain from the base.
    #[serde(default)]
    pub sensors: Vec<SensorConfig>,
}

/// `[[links]]`: a `[link]` table, `rigid`, and the joint at its base.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChainLinkConfig {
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
    #[serde(default)]
    pub structural_damping_s: f64,
    /// A rigid link (default false): its mass at its middle with a uniform bar's inertia.
    #[serde(default)]
    pub rigid: bool,
    /// The joint at this link's base (required for every link but the first).
    pub joint: Option<JointConfig>,
}

/// `[links.joint]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointConfig {
    /// The angle to the previous link at the configured pose, degrees (or `angle_rad`).
    pub angle_deg: Option<f64>,
    /// The same in radians.
    pub angle_rad: Option<f64>,
    /// Joint stiffness, N·m/rad.
    pub stiffness_n_m_rad: f64,
    /// Mass at the joint (its motor), kg (default 0).
    #[serde(default)]
    pub mass_kg: f64,
}

/// `[basis]` of a chain.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChainBasisConfig {
    /// Clamped chain modes kept, 1–6 (default 3).
    #[serde(default = "default_modes")]
    pub modes: usize,
    /// Transfer-matrix sweep limit, Hz (default 1000).
    #[serde(default = "default_sweep")]
    pub sweep_limit_hz: f64,
}

fn default_modes() -> usize {
    DEFAULT_CHAIN_MODES
}

fn default_sweep() -> f64 {
    DEFAULT_SWEEP_LIMIT_HZ
}

impl Default for ChainBasisConfig {
    fn default() -> Self {
        Self {
            modes: DEFAULT_CHAIN_MODES,
            sweep_limit_hz: DEFAULT_SWEEP_LIMIT_HZ,
        }
    }
}

fn invalid(field: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field: field.to_owned(),
        reason: reason.into(),
    }
}

impl TryFrom<ChainConfig> for ChainRobot {
    type Error = ConfigError;

    fn try_from(c: ChainConfig) -> Result<Self, ConfigError> {
        let mut links = Vec::with_capacity(c.links.len());
        for (i, l) in c.links.iter().enumerate() {
            let field = format!("links[{i}]");
            let link = link_spec(
                &LinkConfig {
                    length_m: l.length_m,
                    width_m: l.width_m,
                    thickness_m: l.thickness_m,
                    area_m2: l.area_m2,
                    area_moment_m4: l.area_moment_m4,
                    youngs_modulus_pa: l.youngs_modulus_pa,
                    density_kg_m3: l.density_kg_m3,
                    structural_damping_s: l.structural_damping_s,
                },
                &field,
            )?;
            let (angle, stiffness, mass) = match (i, &l.joint) {
                (0, None) => (0.0, f64::INFINITY, 0.0),
                (0, Some(_)) => {
                    return Err(invalid(
                        &format!("{field}.joint"),
                        "the first link is clamped to the cart or hub: it has no joint",
                    ));
                }
                (_, None) => {
                    return Err(invalid(
                        &format!("{field}.joint"),
                        "every link after the first needs the joint at its base",
                    ));
                }
                (_, Some(j)) => {
                    let angle = match (j.angle_deg, j.angle_rad) {
                        (Some(d), None) => d.to_radians(),
                        (None, Some(r)) => r,
                        _ => {
                            return Err(invalid(
                                &format!("{field}.joint"),
                                "give angle_deg or angle_rad (one of them)",
                            ));
                        }
                    };
                    (angle, j.stiffness_n_m_rad, j.mass_kg)
                }
            };
            links.push(ChainLink {
                link,
                rigid: l.rigid,
                joint_angle_rad: angle,
                joint_stiffness_n_m_rad: stiffness,
                joint_mass_kg: mass,
            });
        }
        if c.cart.is_none() && c.belt.is_none() && c.hub.is_none() {
            return Err(invalid(
                "cart",
                "a chain needs [cart] and [belt] (a belt-driven cart) or [hub]",
            ));
        }
        let drive = drive_spec(
            if c.hub.is_some() {
                "a chain on a hub"
            } else {
                "a chain on a cart"
            },
            c.hub.is_some(),
            c.cart.as_ref(),
            c.belt.as_ref(),
            c.hub.as_ref(),
        )?;
        // A strain gauge's default distance: half the thickness, when every link has the
        // same rectangular section (otherwise each gauge names its own).
        let half_thickness = links
            .first()
            .and_then(|l| l.link.section.half_thickness_m())
            .filter(|_| {
                links
                    .iter()
                    .all(|l| l.link.section == links[0].link.section)
            });
        Ok(ChainRobot::new(ChainSpec {
            name: c.name,
            drive,
            links,
            tip: TipSpec {
                mass_kg: c.tip.mass_kg,
                rotary_inertia_kg_m2: c.tip.rotary_inertia_kg_m2,
            },
            modes: c.basis.modes,
            sweep_limit_hz: c.basis.sweep_limit_hz,
            sensors: sensor_specs(&c.sensors, half_thickness)?,
        })?)
    }
}

/// `flexstate model CHAIN --over-pose …`: the modes at each of a grid of poses.
#[derive(Debug, Clone, Serialize)]
pub struct PoseSweepReport {
    /// Robot name.
    pub robot: String,
    /// Per pose, base to tip.
    pub poses: Vec<PoseModes>,
}

/// The modes at one pose.
#[derive(Debug, Clone, Serialize)]
pub struct PoseModes {
    /// Joint angles, degrees.
    pub pose_deg: Vec<f64>,
    /// Undamped natural frequencies, Hz, ascending.
    pub natural_frequencies_hz: Vec<f64>,
    /// Damping ratios.
    pub damping_ratios: Vec<Option<f64>>,
    /// `drive`, `beam_1`, … in the same order.
    pub mode_labels: Vec<String>,
}

impl PoseSweepReport {
    /// The model of `robot` at each pose (joint angles, rad).
    pub fn build(robot: &ChainRobot, poses_rad: &[Vec<f64>]) -> Result<Self, ModelError> {
        let poses = poses_rad
            .iter()
            .map(|p| {
                let r = robot.with_pose(p)?;
                let m = r.model_at(r.spec().tip.mass_kg)?;
                Ok(PoseModes {
                    pose_deg: p.iter().map(|a| a.to_degrees()).collect(),
                    natural_frequencies_hz: m.frequencies().iter().map(|f| f.undamped_hz).collect(),
                    damping_ratios: m.frequencies().iter().map(|f| f.damping_ratio).collect(),
                    mode_labels: m.frequencies().iter().map(|f| f.label.key()).collect(),
                })
            })
            .collect::<Result<_, ModelError>>()?;
        Ok(Self {
            robot: robot.spec().name.clone(),
            poses,
        })
    }

    /// The readable table: one row per pose, each mode's frequency and label.
    pub fn table(&self) -> String {
        use std::fmt::Write as _;
        let mut s = format!("{} — modes against the pose (Hz)\n", self.robot);
        for p in &self.poses {
            let pose = p
                .pose_deg
                .iter()
                .map(|a| format!("{a:.1}°"))
                .collect::<Vec<_>>()
                .join(";");
            let _ = write!(s, "{pose:>12}");
            for (f, l) in p.natural_frequencies_hz.iter().zip(&p.mode_labels) {
                let _ = write!(s, "  {f:>10.4} {l:<7}");
            }
            let _ = writeln!(s);
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{AnyRobot, Format, parse_any_robot};
    use flexstate_core::model::presets::two_link_arm;

    #[test]
    fn the_example_file_is_the_core_preset() {
        let text = include_str!("../../examples/chain/two-link.toml");
        let AnyRobot::Chain(r) = parse_any_robot(text, Format::Toml).unwrap() else {
            panic!("not a chain");
        };
        let mut want = two_link_arm(45f64.to_radians());
        want.sweep_limit_hz = DEFAULT_SWEEP_LIMIT_HZ;
        assert_eq!(r.spec(), ChainRobot::new(want).unwrap().spec());
    }
}
