//! `flexstate placement` on a state-space robot: which of its listed outputs to install
//! (`analysis::output_selection`), as a table and as JSON.
//!
//! Not here: the search (the core's), or positions along a link (`config::placement`).

use serde::Serialize;

use flexstate_core::analysis::AnalysisError;
use flexstate_core::analysis::gramian::GramianKind;
use flexstate_core::analysis::output_selection::{OutputSelection, select_outputs};
use flexstate_core::model::StateSpaceRobot;

use super::ConfigError;

/// Subsets listed in the report, best first.
pub const LISTED: usize = 10;

/// One subset in the report.
#[derive(Debug, Clone, Serialize)]
pub struct ChoiceReport {
    /// Output ids, in C's order.
    pub sensors: Vec<String>,
    /// The worst Q over the values: the score.
    pub worst_quality: f64,
    /// Q at each value, in `values`' order.
    pub quality: Vec<f64>,
}

/// `placement --json` of a state-space robot.
#[derive(Debug, Clone, Serialize)]
pub struct OutputPlacementReport {
    /// Robot name.
    pub robot: String,
    /// `state_space`.
    pub kind: &'static str,
    /// The robot's parameter.
    pub parameter: String,
    /// The values every subset was scored at.
    pub values: Vec<f64>,
    /// Which gramian.
    pub gramian: String,
    /// Weighted by the outputs' noise (eq. 170).
    pub noise_weighted: bool,
    /// Outputs per subset.
    pub sensors: usize,
    /// Subsets scored.
    pub subsets: usize,
    /// The best [`LISTED`], best first.
    pub ranked: Vec<ChoiceReport>,
}

impl OutputPlacementReport {
    /// Scores `count` of `robot`'s outputs (with the ids `fixed` in every subset) at `at`
    /// or, without it, at every set's value.
    pub fn build(
        robot: &StateSpaceRobot,
        count: usize,
        fixed: &[String],
        at: Option<f64>,
        gramian: GramianKind,
        noise_weighted: bool,
    ) -> Result<Self, ConfigError> {
        let ids: Vec<&str> = robot.spec().sensors.iter().map(|s| s.id.as_str()).collect();
        let fixed = fixed
            .iter()
            .map(|f| {
                ids.iter()
                    .position(|i| i == f)
                    .ok_or_else(|| ConfigError::Invalid {
                        field: "fixed".into(),
                        reason: format!("no output '{f}' (the robot's: {})", ids.join(", ")),
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let values = at.map_or_else(|| robot.values(), |v| vec![v]);
        let OutputSelection { values, ranked } =
            select_outputs(robot, count, &fixed, &values, gramian, noise_weighted).map_err(
                |e| match e {
                    AnalysisError::Invalid { field, reason } => {
                        ConfigError::Invalid { field, reason }
                    }
                    AnalysisError::NoSteadyStateGramian { .. } => ConfigError::Invalid {
                        field: "gramian".into(),
                        reason: format!(
                            "{e}; a finite-horizon one (finite:HZ:SAMPLES) exists for any model"
                        ),
                    },
                    other => ConfigError::Invalid {
                        field: "robot".into(),
                        reason: other.to_string(),
                    },
                },
            )?;
        Ok(Self {
            robot: robot.spec().name.clone(),
            kind: "state_space",
            parameter: robot.spec().parameter.clone(),
            values,
            gramian: gramian.describe(),
            noise_weighted,
            sensors: count,
            subsets: ranked.len(),
            ranked: ranked
                .iter()
                .take(LISTED)
                .map(|c| ChoiceReport {
                    sensors: c.outputs.iter().map(|&k| ids[k].to_owned()).collect(),
                    worst_quality: c.worst_quality,
                    quality: c.quality.clone(),
                })
                .collect(),
        })
    }

    /// The report as a table.
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let mut s = format!(
            "{} (state_space): {} of its outputs, {} subset(s), gramian {}{}\n",
            self.robot,
            self.sensors,
            self.subsets,
            self.gramian,
            if self.noise_weighted {
                ", noise-weighted"
            } else {
                ""
            }
        );
        let _ = write!(s, "{:<4} {:<32} {:>12}", "rank", "outputs", "worst Q");
        for v in &self.values {
            let _ = write!(s, " {:>12}", format!("Q @ {v}"));
        }
        s.push('\n');
        for (i, c) in self.ranked.iter().enumerate() {
            let _ = write!(
                s,
                "{:<4} {:<32} {:>12.4e}",
                i + 1,
                c.sensors.join(", "),
                c.worst_quality
            );
            for q in &c.quality {
                let _ = write!(s, " {q:>12.4e}");
            }
            s.push('\n');
        }
        s
    }
}
