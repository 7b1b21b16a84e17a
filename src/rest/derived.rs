//! What the dashboard's robot and bank pages show beyond the stored documents, computed as
//! the CLI computes it: a robot's mode shapes and placement sweep along its link (one
//! accelerometer, the placement defaults of `flexstate placement`, thesis §4), and a bank
//! built on a robot with each candidate's scheduled-LQR closed-loop check (§6.8, eq.
//! 306–307). Both are bounded (points, `--max-models`) and run on the expensive-request
//! permits, off the runtime.
//!
//! Not here: a placement search (that is `POST …/placement`, an operator's request).

use axum::Json;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use flexstate_core::analysis::placement::PlacementProblem;
use flexstate_core::estimate::bank::Bank;

use super::query;
use crate::config::PlacementRequest;
use crate::config::placement::{SweepOutput, sweep_output};
use crate::error::{Problem, ServiceError};
use crate::service::AppState;

/// Points along the link.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct AlongLinkQuery {
    /// Points from the drive end to the tip, 3–401 (default 81).
    #[param(minimum = 3, maximum = 401)]
    pub points: Option<u32>,
    /// A revision number (default the latest).
    pub revision: Option<u64>,
}

/// One mode's shape.
#[derive(Debug, Serialize, ToSchema)]
pub struct ModeShapeJson {
    /// The mode's label (`rigid`, `drive`, `beam1` …).
    pub mode: String,
    /// Physical displacement per unit modal coordinate at each position, scaled so that
    /// its largest magnitude is 1.
    pub displacement: Vec<f64>,
}

/// A configured sensor.
#[derive(Debug, Serialize, ToSchema)]
pub struct SensorJson {
    /// Id.
    pub id: String,
    /// Position along the link, m.
    pub location_m: f64,
}

/// A robot's mode shapes and one accelerometer's placement sweep along the link.
#[derive(Debug, Serialize, ToSchema)]
pub struct AlongLink {
    /// Positions, m (the sweep's as well).
    pub positions_m: Vec<f64>,
    /// Each mode's shape.
    pub mode_shapes: Vec<ModeShapeJson>,
    /// The configured sensors.
    pub sensors: Vec<SensorJson>,
    /// Observation quality and each state's singular value of one accelerometer at each
    /// position, with the robot's other sensors not fixed (`flexstate placement
    /// --sweep-points`).
    pub sweep: SweepOutput,
}

/// The robot's mode shapes and placement sweep along the link.
#[utoipa::path(get, path = "/api/v1/robots/{id}/along-link", params(("id" = String, Path), AlongLinkQuery),
    responses((status = 200, body = AlongLink), (status = 404, body = Problem), (status = 412, body = Problem)))]
pub async fn robot_along_link(
    State(s): State<AppState>,
    Path(id): Path<String>,
    q: Result<Query<AlongLinkQuery>, QueryRejection>,
) -> Result<Json<AlongLink>, ServiceError> {
    let q = query(q)?;
    let points = match q.points.unwrap_or(81) {
        p @ 3..=401 => p as usize,
        p => {
            return Err(ServiceError::invalid(
                "points",
                format!("{p}: allowed 3–401"),
            ));
        }
    };
    let (_, robot) = s.robot(&id, q.revision).await?;
    let subject = format!("robot '{id}'");
    let out = s
        .expensive(move |_| {
            let request = PlacementRequest::default();
            let spec = request.to_spec(&robot).map_err(|e| e.to_string())?;
            let problem =
                PlacementProblem::for_source(&robot, Some(robot.reference_value()), &spec)
                    .map_err(|e| e.to_string())?;
            let sweep = sweep_output(&problem, &request, points).map_err(|e| e.to_string())?;
            let modal = problem.nominal().model().clone();
            let rows: Vec<_> = sweep
                .positions_m
                .iter()
                .map(|&y| modal.displacement_row(y))
                .collect();
            let mode_shapes = modal
                .frequencies()
                .iter()
                .enumerate()
                .map(|(j, f)| {
                    let v: Vec<f64> = rows.iter().map(|r| r[j]).collect();
                    let peak = v.iter().fold(0.0f64, |m, x| m.max(x.abs()));
                    let scale = if peak > 0.0 { 1.0 / peak } else { 1.0 };
                    ModeShapeJson {
                        mode: f.label.key(),
                        displacement: v.iter().map(|x| x * scale).collect(),
                    }
                })
                .collect();
            Ok::<_, String>(AlongLink {
                positions_m: sweep.positions_m.clone(),
                mode_shapes,
                sensors: robot
                    .sensors()
                    .iter()
                    .map(|s| SensorJson {
                        id: s.id.clone(),
                        location_m: s.location_m,
                    })
                    .collect(),
                sweep,
            })
        })
        .await?
        .map_err(|e| ServiceError::precondition(subject, e))?;
    Ok(Json(out))
}

/// The robot a bank is built on.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct DesignQuery {
    /// Robot id.
    pub robot: String,
    /// Robot revision (default the latest).
    pub robot_revision: Option<u64>,
    /// Bank revision (default the latest).
    pub revision: Option<u64>,
    /// Sample rate the bank is designed at, Hz (default 1000).
    pub sample_rate_hz: Option<f64>,
}

/// A grid axis.
#[derive(Debug, Serialize, ToSchema)]
pub struct AxisJson {
    /// The parameter (`tip_mass_kg` …; the unit is in the name).
    pub key: &'static str,
    /// Its values.
    pub values: Vec<f64>,
}

/// One candidate.
#[derive(Debug, Serialize, ToSchema)]
pub struct CandidateJson {
    /// Its value on each axis.
    pub values: Vec<f64>,
    /// |λ(A − BK)|max of its scheduled LQR (null without scheduling).
    pub closed_loop_radius: Option<f64>,
}

/// A bank as built on a robot.
#[derive(Debug, Serialize, ToSchema)]
pub struct BankDesign {
    /// Robot id.
    pub robot_id: String,
    /// Robot revision.
    pub robot_revision: u64,
    /// Bank revision.
    pub bank_revision: u64,
    /// Sample rate, Hz.
    pub sample_rate_hz: f64,
    /// The grid's axes (first axis fastest in the candidate order).
    pub axes: Vec<AxisJson>,
    /// The candidates in order.
    pub candidates: Vec<CandidateJson>,
    /// 1 − 2ε: every candidate's closed loop is within it (eq. 306; null without scheduling).
    pub radius_bound: Option<f64>,
    /// The largest ‖Ã_i − Ã_j‖ between neighbouring candidates' closed loops, Appendix A's
    /// δ (eq. 307; null without scheduling).
    pub slow_variation_bound: Option<f64>,
}

/// The bank built on a robot: its grid and each candidate's closed-loop check.
#[utoipa::path(get, path = "/api/v1/banks/{id}/design", params(("id" = String, Path), DesignQuery),
    responses((status = 200, body = BankDesign), (status = 404, body = Problem), (status = 412, body = Problem)))]
pub async fn bank_design(
    State(s): State<AppState>,
    Path(id): Path<String>,
    q: Result<Query<DesignQuery>, QueryRejection>,
) -> Result<Json<BankDesign>, ServiceError> {
    let q = query(q)?;
    let fs = q.sample_rate_hz.unwrap_or(1_000.0);
    flexstate_core::model::discrete::check_sample_rate(fs)
        .map_err(|e| ServiceError::invalid("sample_rate_hz", e.to_string()))?;
    let (rev, bank) = s.bank(&id, q.revision).await?;
    let (robot_rev, robot) = s.robot(&q.robot, q.robot_revision).await?;
    let spec = bank
        .to_spec(robot.sensors().len(), s.limits.max_models, &|f| {
            f.to_owned()
        })
        .map_err(|e| ServiceError::config("", e))?;
    let plan = bank
        .pose_plan(&|f| f.to_owned())
        .map_err(|e| ServiceError::config("", e))?;
    let count: usize = spec.axes.iter().map(|a| a.values.len()).product();
    s.limits.check_models("candidates", count)?;
    if let Some(p) = &plan {
        s.limits
            .check_models("poses_deg", count.saturating_mul(p.grid_len()))?;
    }
    let axes = spec
        .axes
        .iter()
        .map(|a| AxisJson {
            key: a.parameter.key(),
            values: a.values.clone(),
        })
        .collect();
    let bound = spec.scheduling.map(|sch| 1.0 - 2.0 * sch.margin);
    let subject = format!("bank '{id}' on robot '{}'", q.robot);
    let built = s
        .expensive(move |_| {
            Bank::from_plan(&robot, spec, plan.as_ref(), fs, 0.0).map_err(|e| e.to_string())
        })
        .await?
        .map_err(|e| ServiceError::precondition(subject, e))?;
    let radii = built.closed_loop_radii();
    Ok(Json(BankDesign {
        robot_id: q.robot,
        robot_revision: robot_rev.revision,
        bank_revision: rev.revision,
        sample_rate_hz: fs,
        axes,
        candidates: (0..built.len())
            .map(|i| CandidateJson {
                values: built.candidate(i).to_vec(),
                closed_loop_radius: radii.get(i).copied(),
            })
            .collect(),
        radius_bound: bound,
        slow_variation_bound: built.closed_loop_variation(),
    }))
}
