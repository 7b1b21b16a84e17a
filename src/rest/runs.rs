//! `/api/v1/runs`: the run history. List and filter, one run, its samples and estimates
//! over a seq or sample-time range with decimation, its events, its cycle analysis (moves with motion
//! time, settle time, residual vibration and payload), CSV export, and two runs compared.

use std::fmt::Write as _;

use axum::Json;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::header;
use axum::response::IntoResponse;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::query;
use super::views::{self, EventJson, MoveJson, RunJson, SampleJson};
use crate::error::{Problem, ServiceError};
use crate::service::AppState;
use crate::service::finalize::{Summary, analyse_stored, tip_sensor};
use crate::store::codec::{EstimateRecord, FLAG_DEGRADED, FLAG_TIME_GAP, SampleRecord};
use crate::store::{MoveRow, RunFilter, RunRow};

/// Most rows one samples/estimates request returns.
const MAX_ROWS: usize = 200_000;

/// Filters of the run list.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct RunsQuery {
    /// Only this robot.
    pub robot_id: Option<String>,
    /// `open`, `finished` or `interrupted`.
    #[param(pattern = "^(open|finished|interrupted)$")]
    pub status: Option<String>,
    /// Label contains this text.
    pub label: Option<String>,
    /// Started at or after (ms since the Unix epoch).
    pub from_ms: Option<i64>,
    /// Started before (ms).
    pub to_ms: Option<i64>,
    /// Only the replays of this run.
    pub source_run_id: Option<String>,
    /// Page size 1–500 (default 50).
    #[param(minimum = 1, maximum = 500)]
    pub limit: Option<u32>,
    /// Runs to skip.
    #[param(maximum = 9223372036854775807_u64)]
    pub offset: Option<u64>,
}

/// A page of runs.
#[derive(Debug, Serialize, ToSchema)]
pub struct RunPage {
    /// Newest first.
    pub items: Vec<RunJson>,
}

/// A range of a run, by seq or by sample time (not both), with decimation.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct RangeQuery {
    /// First seq (default 0).
    #[param(maximum = 9223372036854775807_u64)]
    pub from_seq: Option<u64>,
    /// Last seq, inclusive (default the end).
    #[param(maximum = 9223372036854775807_u64)]
    pub to_seq: Option<u64>,
    /// From the first sample with `t_ns` at or after this (the client's clock, ns).
    pub from_t_ns: Option<i64>,
    /// To the last sample with `t_ns` at or before this, inclusive.
    pub to_t_ns: Option<i64>,
    /// Keep every k-th row (default 1).
    #[param(minimum = 1, maximum = 9223372036854775807_u64)]
    pub every: Option<u64>,
}

/// Samples of a run.
#[derive(Debug, Serialize, ToSchema)]
pub struct SamplesPage {
    /// Sensor ids, the order of `accelerations_m_s2`.
    pub sensor_layout: Vec<String>,
    /// The samples.
    pub samples: Vec<SampleJson>,
}

/// Estimates of a run.
#[derive(Debug, Serialize, ToSchema)]
pub struct EstimatesPage {
    /// The estimates.
    pub estimates: Vec<EstimateJson>,
}

/// One estimate.
#[derive(Debug, Serialize, ToSchema)]
pub struct EstimateJson {
    /// seq.
    pub seq: u64,
    /// Modal state.
    pub state: Vec<f64>,
    /// Tip position, m.
    pub tip_position_m: f64,
    /// Tip velocity, m/s.
    pub tip_velocity_m_s: f64,
    /// Payload, kg (null for a bank over another parameter).
    pub payload_kg: Option<f64>,
    /// Payload spread, kg.
    pub payload_spread_kg: Option<f64>,
    /// Selected candidate.
    pub selected: u32,
    /// Drive command, m.
    pub command_m: f64,
    /// Flag names (`warming_up`, `low_excitation`, `at_grid_edge`, `degraded`, `time_gap`).
    pub flags: Vec<&'static str>,
}

/// The cycle analysis of a run.
#[derive(Debug, Serialize, ToSchema)]
pub struct CyclesReport {
    /// Summary.
    pub summary: Summary,
    /// Moves.
    pub moves: Vec<MoveJson>,
}

/// Two runs side by side.
#[derive(Debug, Serialize, ToSchema)]
pub struct Comparison {
    /// Run a.
    pub a: CompareSide,
    /// Run b.
    pub b: CompareSide,
    /// b − a of the mean cycle time, s.
    pub cycle_time_delta_s: Option<f64>,
    /// b − a of the residual vibration RMS, m/s².
    pub residual_vibration_delta_m_s2: f64,
}

/// One side of a comparison.
#[derive(Debug, Serialize, ToSchema)]
pub struct CompareSide {
    /// The run.
    pub run: RunJson,
    /// Its summary.
    pub summary: Summary,
    /// Its moves.
    pub moves: Vec<MoveJson>,
}

/// Query of a comparison.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct CompareQuery {
    /// First run id.
    pub a: String,
    /// Second run id.
    pub b: String,
}

/// Refuses a count or seq the store cannot hold: it binds them as signed 64-bit (what
/// `/openapi.json` documents as their maximum).
pub(super) fn storable(field: &str, v: Option<u64>) -> Result<(), ServiceError> {
    match v {
        Some(v) if v > i64::MAX as u64 => Err(ServiceError::invalid(
            field,
            format!("{v}: at most {} (stored as signed 64-bit)", i64::MAX),
        )),
        _ => Ok(()),
    }
}

/// The seqs `from..=to` a range query selects (`from > to`: none) and its decimation.
pub(super) async fn range(
    s: &AppState,
    run: &RunRow,
    q: &RangeQuery,
) -> Result<(u64, u64, usize), ServiceError> {
    for (field, v) in [
        ("from_seq", q.from_seq),
        ("to_seq", q.to_seq),
        ("every", q.every),
    ] {
        storable(field, v)?;
    }
    let every = q.every.unwrap_or(1);
    if every == 0 {
        return Err(ServiceError::invalid("every", "must be ≥ 1"));
    }
    let every = usize::try_from(every).unwrap_or(usize::MAX);
    let by_time = q.from_t_ns.is_some() || q.to_t_ns.is_some();
    if by_time && (q.from_seq.is_some() || q.to_seq.is_some()) {
        let field = if q.from_t_ns.is_some() {
            "from_t_ns"
        } else {
            "to_t_ns"
        };
        return Err(ServiceError::invalid(
            field,
            "a range is by seq or by time, not both",
        ));
    }
    if by_time {
        if let (Some(a), Some(b)) = (q.from_t_ns, q.to_t_ns)
            && b < a
        {
            return Err(ServiceError::invalid("to_t_ns", "must be ≥ from_t_ns"));
        }
        let seqs = s.store.seq_bounds_at(run, q.from_t_ns, q.to_t_ns).await?;
        return Ok(seqs.map_or((1, 0, every), |(a, b)| (a, b, every)));
    }
    let from = q.from_seq.unwrap_or(0);
    let to = q.to_seq.unwrap_or(u64::MAX);
    if to < from {
        return Err(ServiceError::invalid("to_seq", "must be ≥ from_seq"));
    }
    Ok((from, to, every))
}

/// Refuses a range whose stored rows (after decimation) exceed `MAX_ROWS`, before any is
/// read: the rows the store holds in the range, not the width of the range (a run's seqs
/// may jump).
async fn check_rows(
    s: &AppState,
    run: &RunRow,
    from: u64,
    to: u64,
    every: usize,
) -> Result<(), ServiceError> {
    if run.durable_seq.is_none() || to < from {
        return Ok(());
    }
    let rows = s
        .store
        .count_samples(&run.id, from, to)
        .await?
        .div_ceil(every as u64);
    if rows > MAX_ROWS as u64 {
        return Err(too_many(usize::try_from(rows).unwrap_or(usize::MAX)));
    }
    Ok(())
}

fn too_many(n: usize) -> ServiceError {
    ServiceError::exhausted(
        "range",
        format!("{n} rows; at most {MAX_ROWS} per request: narrow the range or raise every"),
    )
}

/// Runs, newest first.
#[utoipa::path(get, path = "/api/v1/runs", params(RunsQuery), responses((status = 200, body = RunPage), (status = 422, body = Problem)))]
pub async fn list_runs(
    State(s): State<AppState>,
    q: Result<Query<RunsQuery>, QueryRejection>,
) -> Result<Json<RunPage>, ServiceError> {
    let q = query(q)?;
    let limit = super::page_limit(q.limit, 50)?;
    storable("offset", q.offset)?;
    let status = match &q.status {
        None => None,
        Some(st) => Some(
            crate::service::runs::RunStatus::parse(st)
                .ok_or_else(|| ServiceError::invalid("status", "open, finished or interrupted"))?,
        ),
    };
    let items = s
        .store
        .list_runs(&RunFilter {
            robot_id: q.robot_id,
            status,
            label: q.label,
            from_ms: q.from_ms,
            to_ms: q.to_ms,
            source_run_id: q.source_run_id,
            limit,
            offset: q.offset.unwrap_or(0),
        })
        .await?;
    Ok(Json(RunPage {
        items: views::all(items),
    }))
}

/// One run.
#[utoipa::path(get, path = "/api/v1/runs/{id}", params(("id" = String, Path)), responses((status = 200, body = RunJson), (status = 404, body = Problem)))]
pub async fn get_run(
    State(s): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<RunJson>, ServiceError> {
    Ok(Json(s.store.get_run(&id).await?.into()))
}

fn flag_names(f: u32) -> Vec<&'static str> {
    use crate::store::codec::{FLAG_AT_GRID_EDGE, FLAG_LOW_EXCITATION, FLAG_WARMING_UP};
    [
        (FLAG_WARMING_UP, "warming_up"),
        (FLAG_LOW_EXCITATION, "low_excitation"),
        (FLAG_AT_GRID_EDGE, "at_grid_edge"),
        (FLAG_DEGRADED, "degraded"),
        (FLAG_TIME_GAP, "time_gap"),
    ]
    .iter()
    .filter(|(b, _)| f & b != 0)
    .map(|(_, n)| *n)
    .collect()
}

fn estimate_json(e: EstimateRecord) -> EstimateJson {
    let h = e.head;
    EstimateJson {
        seq: h.seq,
        flags: flag_names(h.flags),
        state: e.state,
        tip_position_m: h.tip_position_m,
        tip_velocity_m_s: h.tip_velocity_m_s,
        payload_kg: Some(h.payload_kg).filter(|v| v.is_finite()),
        payload_spread_kg: Some(h.payload_spread_kg).filter(|v| v.is_finite()),
        selected: h.selected,
        command_m: h.command_m,
    }
}

/// Stored samples over a seq or time range, every k-th.
#[utoipa::path(get, path = "/api/v1/runs/{id}/samples", params(("id" = String, Path), RangeQuery),
    responses((status = 200, body = SamplesPage), (status = 404, body = Problem), (status = 413, body = Problem)))]
pub async fn run_samples(
    State(s): State<AppState>,
    Path(id): Path<String>,
    q: Result<Query<RangeQuery>, QueryRejection>,
) -> Result<Json<SamplesPage>, ServiceError> {
    let q = query(q)?;
    let run = s.store.get_run(&id).await?;
    let (from, to, every) = range(&s, &run, &q).await?;
    check_rows(&s, &run, from, to, every).await?;
    let rows = s.store.samples(&run, from, to).await?;
    Ok(Json(SamplesPage {
        sensor_layout: run.sensor_layout.clone(),
        samples: rows
            .into_iter()
            .step_by(every)
            .map(SampleJson::from)
            .collect(),
    }))
}

/// Stored estimates over a seq or time range, every k-th.
#[utoipa::path(get, path = "/api/v1/runs/{id}/estimates", params(("id" = String, Path), RangeQuery),
    responses((status = 200, body = EstimatesPage), (status = 404, body = Problem)))]
pub async fn run_estimates(
    State(s): State<AppState>,
    Path(id): Path<String>,
    q: Result<Query<RangeQuery>, QueryRejection>,
) -> Result<Json<EstimatesPage>, ServiceError> {
    let q = query(q)?;
    let run = s.store.get_run(&id).await?;
    let (from, to, every) = range(&s, &run, &q).await?;
    check_rows(&s, &run, from, to, every).await?;
    let rows = s.store.estimates(&run, from, to).await?;
    Ok(Json(EstimatesPage {
        estimates: rows.into_iter().step_by(every).map(estimate_json).collect(),
    }))
}

/// Events of a run.
#[utoipa::path(get, path = "/api/v1/runs/{id}/events", params(("id" = String, Path)), responses((status = 200, body = [EventJson]), (status = 404, body = Problem)))]
pub async fn run_events(
    State(s): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<Vec<EventJson>>, ServiceError> {
    s.store.get_run(&id).await?;
    Ok(Json(views::all(s.store.events(&id).await?)))
}

async fn cycles_of(s: &AppState, run: &RunRow) -> Result<(Summary, Vec<MoveRow>), ServiceError> {
    let (_, robot) = s
        .stored_robot(&run.robot_id, Some(run.robot_revision))
        .await?;
    // A state-space robot has no accelerometer geometry: no tip signal (as at its finish).
    let tip = robot.modal().and_then(|m| tip_sensor(run, m));
    analyse_stored(&s.store, run, tip).await
}

/// Cycle analysis: moves segmented at the cell's `move` marker events, or else from the
/// setpoint (or the drive position when the cell sent no setpoint), each with motion time,
/// §6.6.1 settle time, peak and RMS residual vibration and the payload at its end.
#[utoipa::path(get, path = "/api/v1/runs/{id}/cycles", params(("id" = String, Path)), responses((status = 200, body = CyclesReport), (status = 404, body = Problem)))]
pub async fn run_cycles(
    State(s): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<CyclesReport>, ServiceError> {
    let run = s.store.get_run(&id).await?;
    let (summary, moves) = cycles_of(&s, &run).await?;
    Ok(Json(CyclesReport {
        summary,
        moves: views::all(moves),
    }))
}

/// Samples per page of the streamed CSV.
const CSV_PAGE: u64 = 5_000;

/// Samples and estimates as CSV, one row per sample, streamed page by page (any length).
#[utoipa::path(get, path = "/api/v1/runs/{id}/export.csv", params(("id" = String, Path), RangeQuery),
    responses((status = 200, description = "CSV", content_type = "text/csv"), (status = 404, body = Problem)))]
pub async fn run_csv(
    State(s): State<AppState>,
    Path(id): Path<String>,
    q: Result<Query<RangeQuery>, QueryRejection>,
) -> Result<impl IntoResponse, ServiceError> {
    let q = query(q)?;
    let run = s.store.get_run(&id).await?;
    let (from, to, every) = range(&s, &run, &q).await?;
    let mut head = String::from("seq,t_ns,drive_position_m,setpoint_m");
    for id in &run.sensor_layout {
        let _ = write!(head, ",acc_{}_m_s2", id.replace([',', '"', '\n'], "_"));
    }
    for k in 1..=run.joint_count {
        let _ = write!(head, ",joint_{k}_angle_rad");
    }
    head.push_str(",tip_position_m,tip_velocity_m_s,payload_kg,selected,command_m,flags\n");
    let end = to.min(run.durable_seq.unwrap_or(0));
    let empty = run.durable_seq.is_none() || end < from;
    let filename = format!("attachment; filename=\"run-{}.csv\"", run.id);
    let start = if empty {
        CsvCursor::Done
    } else {
        CsvCursor::Next { seq: from, seen: 0 }
    };
    let store = s.store.clone();
    let pages = futures_util::stream::unfold(start, move |cursor| {
        let (store, run) = (store.clone(), run.clone());
        async move { csv_page(&store, &run, end, every, cursor).await }
    });
    let body = futures_util::StreamExt::chain(
        futures_util::stream::once(async move {
            Ok::<_, std::io::Error>(axum::body::Bytes::from(head))
        }),
        pages,
    );
    Ok((
        [
            (header::CONTENT_TYPE, "text/csv; charset=utf-8".to_owned()),
            (header::CONTENT_DISPOSITION, filename),
        ],
        axum::body::Body::from_stream(body),
    ))
}

/// Where a CSV export stands between two pages.
enum CsvCursor {
    /// The next seq to read, and the rows seen so far (for the decimation).
    Next { seq: u64, seen: usize },
    /// A page failed: its trailer went out, the body is to be aborted.
    Failed,
    /// Everything is out.
    Done,
}

/// The next piece of a CSV export: a page of rows; or, when the store fails mid-stream,
/// a trailing `# error` line with an error id (logged with the run and the seqs it could
/// not read), then an aborted body (the chunked encoding never terminated), so a client
/// can always tell an incomplete export from a whole one.
async fn csv_page(
    store: &crate::store::Store,
    run: &crate::store::RunRow,
    end: u64,
    every: usize,
    cursor: CsvCursor,
) -> Option<(std::io::Result<axum::body::Bytes>, CsvCursor)> {
    let (next, mut seen) = match cursor {
        CsvCursor::Next { seq, seen } => (seq, seen),
        CsvCursor::Failed => {
            // hyper drops what it has not written yet when a body fails: the trailer goes
            // out first (the connection flushes while this waits).
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
            let abort = std::io::Error::other("the CSV export failed mid-stream");
            return Some((Err(abort), CsvCursor::Done));
        }
        CsvCursor::Done => return None,
    };
    let page = match store.page(run, next, end, CSV_PAGE).await {
        Ok(p) => p,
        Err(e) => {
            let id = uuid::Uuid::new_v4().simple().to_string();
            tracing::error!(error_id = %id, run = %run.id, from_seq = next, error = %e, "the CSV export failed mid-stream");
            let trailer = format!(
                "# error: export incomplete, rows from seq {next} on are missing (error id {id}; the cause is in the server's log)\n"
            );
            return Some((Ok(axum::body::Bytes::from(trailer)), CsvCursor::Failed));
        }
    };
    let mut out = String::with_capacity(page.samples.len() * 160);
    for (smp, est) in page.samples.iter().zip(&page.estimates) {
        seen += 1;
        if (seen - 1) % every == 0 {
            csv_row(&mut out, smp, est);
        }
    }
    let cursor = page
        .next
        .map_or(CsvCursor::Done, |seq| CsvCursor::Next { seq, seen });
    Some((Ok(axum::body::Bytes::from(out)), cursor))
}

fn csv_row(out: &mut String, smp: &SampleRecord, est: &EstimateRecord) {
    let est = &est.head;
    let _ = write!(
        out,
        "{},{},{},{}",
        smp.seq,
        smp.t_ns,
        smp.drive_position_m,
        smp.setpoint_m.map(|v| v.to_string()).unwrap_or_default()
    );
    for a in smp.accelerations_m_s2.iter().chain(&smp.joint_angles_rad) {
        let _ = write!(out, ",{a}");
    }
    let _ = writeln!(
        out,
        ",{},{},{},{},{},{}",
        est.tip_position_m,
        est.tip_velocity_m_s,
        if est.payload_kg.is_finite() {
            est.payload_kg.to_string()
        } else {
            String::new()
        },
        est.selected,
        est.command_m,
        flag_names(est.flags).join("|")
    );
}

/// Two runs side by side: summaries, moves and the differences.
#[utoipa::path(get, path = "/api/v1/runs/compare", params(CompareQuery), responses((status = 200, body = Comparison), (status = 404, body = Problem)))]
pub async fn compare_runs(
    State(s): State<AppState>,
    q: Result<Query<CompareQuery>, QueryRejection>,
) -> Result<Json<Comparison>, ServiceError> {
    let q = query(q)?;
    let mut sides = Vec::with_capacity(2);
    for id in [&q.a, &q.b] {
        let run = s.store.get_run(id).await?;
        let (summary, moves) = cycles_of(&s, &run).await?;
        sides.push(CompareSide {
            run: run.into(),
            summary,
            moves: views::all(moves),
        });
    }
    let b = sides
        .pop()
        .ok_or_else(|| ServiceError::Internal("compare".into()))?;
    let a = sides
        .pop()
        .ok_or_else(|| ServiceError::Internal("compare".into()))?;
    Ok(Json(Comparison {
        cycle_time_delta_s: a
            .summary
            .cycle_time_s
            .zip(b.summary.cycle_time_s)
            .map(|(x, y)| y - x),
        residual_vibration_delta_m_s2: b.summary.residual_vibration_rms_m_s2
            - a.summary.residual_vibration_rms_m_s2,
        a,
        b,
    }))
}
