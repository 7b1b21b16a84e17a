//! The file formats (robot, bank, scenario, placement and design requests): serde DTOs,
//! their checked conversions into core types, and the reports built from them.
//!
//! Nothing here computes; it parses, converts and reports. Core types are never
//! deserialized directly (nalgebra's serde trusts client-given dimensions).

pub mod bank;
pub mod chain;
pub mod design;
pub mod linear_design;
pub mod modal;
pub mod model;
pub mod output_placement;
pub mod placement;
pub mod robot;
pub mod scenario;
pub mod state_space;

use std::path::Path;

use thiserror::Error;

use flexstate_core::model::{
    ChainRobot, ModalRobot, ModelError, ModelSource, Robot, StateSpaceRobot,
};

pub use model::ModelReport;
pub use placement::{PlacementOutput, PlacementRequest};
pub use robot::RobotConfig;

/// A matrix as a list of rows (the JSON reports' convention).
pub(crate) fn rows(m: &flexstate_core::nalgebra::DMatrix<f64>) -> Vec<Vec<f64>> {
    m.row_iter().map(|r| r.iter().copied().collect()).collect()
}

/// Whether `id` is a valid id for a robot, bank or token: 1–64 letters, digits, '-' or '_'.
pub fn is_valid_id(id: &str) -> bool {
    (1..=64).contains(&id.len())
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

/// Largest robot file accepted, bytes.
pub const MAX_CONFIG_BYTES: usize = 1 << 20;

/// Why a configuration could not be used.
#[derive(Debug, Error)]
pub enum ConfigError {
    /// The text is not valid TOML/JSON for the format (the message includes the location).
    #[error("cannot parse {format}: {message}")]
    Parse {
        /// `TOML` or `JSON`.
        format: &'static str,
        /// The parser's message.
        message: String,
    },
    /// Keys are missing, contradictory or used where they do not apply.
    #[error("{field}: {reason}")]
    Invalid {
        /// Configuration path.
        field: String,
        /// What is wrong.
        reason: String,
    },
    /// The values describe no valid robot (ranges, sensors off the link, …).
    #[error(transparent)]
    Model(#[from] ModelError),
    /// The document is larger than `MAX_CONFIG_BYTES`.
    #[error("configuration is {size} bytes; at most {max} are accepted")]
    TooLarge {
        /// Size given.
        size: usize,
        /// Limit.
        max: usize,
    },
}

/// Text format of a configuration document.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// TOML.
    Toml,
    /// JSON.
    Json,
}

impl Format {
    /// JSON for a `.json` extension, TOML otherwise.
    pub fn from_path(path: &Path) -> Self {
        match path.extension().and_then(|e| e.to_str()) {
            Some(e) if e.eq_ignore_ascii_case("json") => Format::Json,
            _ => Format::Toml,
        }
    }
}

/// A robot file of any kind.
#[derive(Debug, Clone)]
pub enum AnyRobot {
    /// `gantry` or `rotary`: a flexible link modelled by TMM and AMM.
    Link(Robot),
    /// `modal`: modes imported from a finite-element model.
    Modal(ModalRobot),
    /// `chain`: links in series on a belt-driven cart, at a pose.
    Chain(ChainRobot),
    /// `state_space`: the user's own linear model.
    StateSpace(StateSpaceRobot),
}

impl From<ModelSource> for AnyRobot {
    fn from(s: ModelSource) -> Self {
        match s {
            ModelSource::Link(r) => AnyRobot::Link(r),
            ModelSource::Imported(r) => AnyRobot::Modal(r),
            ModelSource::Chain(r) => AnyRobot::Chain(r),
        }
    }
}

/// Just the `kind` key of a robot file.
#[derive(serde::Deserialize)]
struct KindOnly {
    kind: Option<String>,
}

/// Parses and validates a robot description of any kind.
pub fn parse_any_robot(text: &str, format: Format) -> Result<AnyRobot, ConfigError> {
    if text.len() > MAX_CONFIG_BYTES {
        return Err(ConfigError::TooLarge {
            size: text.len(),
            max: MAX_CONFIG_BYTES,
        });
    }
    let kind: KindOnly = parse_document(text, format)?;
    match kind.kind.as_deref() {
        Some("state_space") => {
            let config: state_space::StateSpaceConfig = parse_document(text, format)?;
            return Ok(AnyRobot::StateSpace(StateSpaceRobot::try_from(config)?));
        }
        Some("modal") => {
            let config: modal::ModalConfig = parse_document(text, format)?;
            return Ok(AnyRobot::Modal(ModalRobot::try_from(config)?));
        }
        Some("chain") => {
            let config: chain::ChainConfig = parse_document(text, format)?;
            return Ok(AnyRobot::Chain(ChainRobot::try_from(config)?));
        }
        _ => {}
    }
    let config: RobotConfig = parse_document(text, format)?;
    Ok(AnyRobot::Link(Robot::try_from(config)?))
}

/// Parses and validates a robot the service runs: a link (`gantry`, `rotary`), an imported
/// modal robot or a chain; a state-space robot is refused, naming `kind`.
pub fn parse_model_source(text: &str, format: Format) -> Result<ModelSource, ConfigError> {
    match parse_any_robot(text, format)? {
        AnyRobot::Link(r) => Ok(ModelSource::Link(r)),
        AnyRobot::Modal(r) => Ok(ModelSource::Imported(r)),
        AnyRobot::Chain(r) => Ok(ModelSource::Chain(r)),
        AnyRobot::StateSpace(_) => Err(ConfigError::Invalid {
            field: "kind".into(),
            reason: "the service runs banks of modal models: give a gantry, rotary, modal or chain robot (`flexstate model` and `flexstate design` take a state_space robot)".into(),
        }),
    }
}

/// Parses and validates the description of a link robot (`gantry` or `rotary`), the kind
/// the demo's simulated cell models; another kind is refused, naming `kind`.
pub fn parse_robot(text: &str, format: Format) -> Result<Robot, ConfigError> {
    match parse_any_robot(text, format)? {
        AnyRobot::Link(r) => Ok(r),
        AnyRobot::StateSpace(_) | AnyRobot::Modal(_) | AnyRobot::Chain(_) => Err(ConfigError::Invalid {
            field: "kind".into(),
            reason: "a gantry or rotary robot is needed here (`flexstate model`, `placement`, `design` and `simulate` take the other kinds too, and the service runs modal and chain robots)".into(),
        }),
    }
}

/// Deserialises a TOML or JSON document. A value of the wrong kind (an unknown variant, a
/// missing or unknown key, a string for a number) is `Invalid` naming its key path
/// (`estimators[1].observer`); text that is not TOML or JSON at all is `Parse`, naming the
/// format and the location.
pub fn parse_document<T: serde::de::DeserializeOwned>(
    text: &str,
    format: Format,
) -> Result<T, ConfigError> {
    /// `Invalid` at the error's path, or `Parse` when it has none (the document's root).
    fn located<E: std::fmt::Display>(
        e: serde_path_to_error::Error<E>,
        format: &'static str,
        message: impl Fn(&E) -> String,
    ) -> ConfigError {
        let field = e.path().to_string();
        if field.is_empty() || field == "." {
            ConfigError::Parse {
                format,
                message: e.inner().to_string(),
            }
        } else {
            ConfigError::Invalid {
                field,
                reason: message(e.inner()),
            }
        }
    }
    match format {
        Format::Toml => {
            // TOML has nan and ±inf, JSON does not: a stored configuration is JSON, where
            // a non-finite number would become null and fail (or quietly default) only when
            // a run opens. Refused here, naming the key, wherever it stands.
            if let Ok(table) = text.parse::<toml::Table>() {
                check_finite(&toml::Value::Table(table), &mut String::new())?;
            }
            let de = toml::Deserializer::parse(text).map_err(|e| ConfigError::Parse {
                format: "TOML",
                message: e.to_string(),
            })?;
            serde_path_to_error::deserialize(de)
                .map_err(|e| located(e, "TOML", |e: &toml::de::Error| e.message().to_owned()))
        }
        Format::Json => {
            let mut de = serde_json::Deserializer::from_str(text);
            let v = serde_path_to_error::deserialize(&mut de).map_err(|e| {
                if e.inner().is_data() {
                    located(e, "JSON", serde_json::Error::to_string)
                } else {
                    ConfigError::Parse {
                        format: "JSON",
                        message: e.inner().to_string(),
                    }
                }
            })?;
            de.end().map_err(|e| ConfigError::Parse {
                format: "JSON",
                message: e.to_string(),
            })?;
            Ok(v)
        }
    }
}

/// The first non-finite float in `v`, as an error naming its key path (`a.b[2]`).
fn check_finite(v: &toml::Value, path: &mut String) -> Result<(), ConfigError> {
    let len = path.len();
    match v {
        toml::Value::Float(x) if !x.is_finite() => {
            return Err(ConfigError::Invalid {
                field: path.clone(),
                reason: format!("{x} is not a finite number"),
            });
        }
        toml::Value::Table(t) => {
            for (k, item) in t {
                if !path.is_empty() {
                    path.push('.');
                }
                path.push_str(k);
                check_finite(item, path)?;
                path.truncate(len);
            }
        }
        toml::Value::Array(a) => {
            for (i, item) in a.iter().enumerate() {
                path.push_str(&format!("[{i}]"));
                check_finite(item, path)?;
                path.truncate(len);
            }
        }
        _ => {}
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const FLASHMAN: &str = include_str!("../../examples/flashman.toml");

    #[test]
    fn flashman_example_parses_to_table1() {
        let r = parse_robot(FLASHMAN, Format::Toml).unwrap();
        assert_eq!(r.spec().name, "FLASHMan");
        assert!((r.drive().drive_stiffness().unwrap() - 2.181376e5).abs() < 1.0);
        assert_eq!(r.sensors().len(), 3);
    }

    #[test]
    fn unknown_keys_are_rejected() {
        let text = FLASHMAN.replace("length_m = 0.42", "length_m = 0.42\nlenght_m = 1.0");
        let e = parse_robot(&text, Format::Toml).unwrap_err().to_string();
        assert!(e.contains("lenght_m"), "{e}");
    }

    #[test]
    fn section_must_be_given_one_way() {
        let text = FLASHMAN.replace("width_m = 0.0381", "width_m = 0.0381\narea_m2 = 1e-4");
        let e = parse_robot(&text, Format::Toml).unwrap_err().to_string();
        assert!(e.starts_with("link:"), "{e}");
    }

    #[test]
    fn gantry_without_cart_names_the_section() {
        let text = FLASHMAN.replace("[cart]", "[unused]");
        let e = parse_robot(&text, Format::Toml).unwrap_err().to_string();
        assert!(e.contains("unused"), "{e}");
    }

    #[test]
    fn range_errors_pass_through_with_the_key() {
        let text = FLASHMAN.replace("mass_kg = 10.0", "mass_kg = -10.0");
        let e = parse_robot(&text, Format::Toml).unwrap_err().to_string();
        assert!(e.contains("cart.mass_kg") && e.contains("allowed"), "{e}");
    }

    /// The rotary example with two beam modes: its drive mode moved 24 % when the second
    /// was added, which the report says; asking for 0.1 % instead keeps four, where no
    /// mode moved more than that (the drive mode 0.035 % from three to four).
    #[test]
    fn truncation_is_reported_and_an_accuracy_picks_the_mode_count() {
        const ROTARY: &str = include_str!("../../examples/rotary.toml");
        let two = parse_robot(ROTARY, Format::Toml).unwrap();
        let (report, _) = ModelReport::build(&two, None).unwrap();
        let drive = report
            .mode_labels
            .iter()
            .position(|l| l == "drive")
            .unwrap();
        let change = report.frequency_changes[drive].unwrap();
        assert!((0.2..0.3).contains(&change), "{change}");
        assert!(
            report
                .truncation_warning
                .as_deref()
                .unwrap()
                .contains("drive mode")
        );
        let text = ROTARY.replace("modes = 2", "accuracy = 1e-3");
        let fine = parse_robot(&text, Format::Toml).unwrap();
        assert_eq!(fine.spec().beam_modes, 4);
        let (report, _) = ModelReport::build(&fine, None).unwrap();
        assert!(
            report.truncation_warning.is_none(),
            "{:?}",
            report.truncation_warning
        );
        assert!(
            report
                .frequency_changes
                .iter()
                .flatten()
                .all(|c| *c <= 1e-3)
        );
        for (bad, key) in [
            (
                ROTARY.replace("modes = 2", "modes = 2\naccuracy = 1e-3"),
                "basis.accuracy",
            ),
            (
                ROTARY.replace("modes = 2", "accuracy = 1e-9"),
                "basis.accuracy",
            ),
            (
                ROTARY.replace("modes = 2", "accuracy = 2.0"),
                "basis.accuracy",
            ),
        ] {
            let e = parse_robot(&bad, Format::Toml).unwrap_err().to_string();
            assert!(e.contains(key), "{e}");
        }
    }

    #[test]
    fn non_finite_numbers_anywhere_name_their_key() {
        let bank = "candidates = \"0.1..0.5:5\"\nmode_weights = [1.0, nan, 1.0]\n[scheduling]\ninput_weight = inf\n";
        let e = parse_document::<toml::Table>(bank, Format::Toml).unwrap_err();
        assert!(
            matches!(&e, ConfigError::Invalid { field, .. } if field == "mode_weights[1]"),
            "{e}"
        );
        let e =
            parse_document::<toml::Table>(&bank.replace("nan", "2.0"), Format::Toml).unwrap_err();
        assert!(
            matches!(&e, ConfigError::Invalid { field, .. } if field == "scheduling.input_weight"),
            "{e}"
        );
    }

    #[test]
    fn nan_in_toml_is_reported_not_propagated() {
        let text = FLASHMAN.replace("density_kg_m3 = 2700.0", "density_kg_m3 = nan");
        let e = parse_robot(&text, Format::Toml).unwrap_err().to_string();
        assert!(
            e.contains("link.density_kg_m3") && e.contains("finite"),
            "{e}"
        );
    }
}
