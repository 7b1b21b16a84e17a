//! `/api/v1/runs/{id}/series` and `/api/v1/runs/{id}/live`: a run's signals decimated for
//! a plot (min and max per bucket, `service::series`), read page by page from the stored
//! chunks (or, for buckets wider than two chunks, from the chunks' stored overviews), and the
//! same for an open run as server-sent events while it streams.
//!
//! Time on these plots is run time, `(seq − origin_seq) / sample_rate_hz`, monotonic by
//! construction (the client's `t_ns` may jump); `from_t_ns`/`to_t_ns` still select a range
//! by the client's clock. The live feed only reads what the writer has committed: a page
//! that watches costs the run nothing, and leaving it ends the feed.

use std::time::Duration;

use axum::Json;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::response::sse::{Event, KeepAlive, Sse};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::query;
use super::runs::{RangeQuery, range, storable};
use crate::error::{Problem, ServiceError};
use crate::service::AppState;
use crate::service::runs::RunStatus;
use crate::service::series::{Decimator, signals};
use crate::store::RunRow;
use crate::store::codec;
use flexstate_core::estimate::bank::OutputPredictor;

/// Seqs read per store page.
const PAGE_SEQS: u64 = 20_000;
/// Chunk overviews read per store page.
const PAGE_CHUNKS: u32 = 2_000;
/// Buckets at least this many seqs wide are built from the chunks' overviews (each then
/// spans two chunks or more).
const OVERVIEW_SPAN: u64 = 2 * crate::store::MAX_CHUNK_SAMPLES as u64;
/// Most buckets one request asks for.
const MAX_WIDTH: u32 = 4_000;
/// Updates per second of the live feed, at most.
const LIVE_HZ: u64 = 30;
/// Run time the live feed starts with, s.
const LIVE_HISTORY_S: f64 = 10.0;

/// A range and the plot's width.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct SeriesQuery {
    /// First seq (default the run's first).
    #[param(maximum = 9223372036854775807_u64)]
    pub from_seq: Option<u64>,
    /// Last seq, inclusive (default the last committed).
    #[param(maximum = 9223372036854775807_u64)]
    pub to_seq: Option<u64>,
    /// From the first sample with `t_ns` at or after this (the client's clock, ns).
    pub from_t_ns: Option<i64>,
    /// To the last sample with `t_ns` at or before this, inclusive.
    pub to_t_ns: Option<i64>,
    /// Buckets wanted, 1–4000 (the plot's width in pixels; default 1000).
    #[param(minimum = 1, maximum = 4000)]
    pub width: Option<u32>,
}

/// A decimated signal.
#[derive(Debug, Serialize, ToSchema)]
pub struct SignalJson {
    /// `drive_position_m`, `setpoint_m`, `command_m`, `tip_position_m`,
    /// `tip_velocity_m_s`, `payload_kg`, `payload_low_kg`, `payload_high_kg` (payload ∓
    /// spread), `selected`, then `acc:<sensor>` (measured) and `acc_est:<sensor>` (the
    /// estimate's predicted output C z + D u) per sensor.
    pub key: String,
    /// Legend text.
    pub label: String,
    /// SI unit.
    pub unit: &'static str,
    /// Bucket minima (null: no value in the bucket).
    pub min: Vec<Option<f64>>,
    /// Bucket maxima.
    pub max: Vec<Option<f64>>,
}

/// A run's signals over a range, at most one bucket per pixel.
#[derive(Debug, Serialize, ToSchema)]
pub struct SeriesJson {
    /// Run id.
    pub run_id: String,
    /// Where the run stands.
    pub status: String,
    /// Hz.
    pub sample_rate_hz: f64,
    /// The run's first stored seq: run time is `(seq − origin_seq) / sample_rate_hz`.
    pub origin_seq: Option<u64>,
    /// Highest committed seq.
    pub latest_seq: Option<u64>,
    /// The seqs the buckets cover (`from_seq > to_seq`: none stored in the range).
    pub from_seq: u64,
    /// See `from_seq`.
    pub to_seq: u64,
    /// Stored samples in the range (with `overview`, in the chunks overlapping it).
    pub samples: u64,
    /// Whether buckets hold more than one sample (else one point per sample).
    pub decimated: bool,
    /// Whether the buckets were built from the stored chunk overviews (buckets over 2000
    /// seqs wide): each chunk counts whole in the bucket of its first seq, and the predicted
    /// outputs (`acc_est:*`) are left out (null); zoom in for them.
    pub overview: bool,
    /// First seq of each bucket.
    pub seq: Vec<u64>,
    /// Run time of each bucket's first sample, s.
    pub t_s: Vec<f64>,
    /// Samples in each bucket.
    pub count: Vec<u32>,
    /// Union of the bucket's estimate flags: 1 warming up, 2 low excitation, 4 at the grid
    /// edge, 8 degraded (a sensor excluded), 16 time gap, 32 an unusable reading.
    pub flags: Vec<u32>,
    /// The signals, each bucket's min and max.
    pub signals: Vec<SignalJson>,
}

/// A run's signals decimated for a plot.
#[utoipa::path(get, path = "/api/v1/runs/{id}/series", params(("id" = String, Path), SeriesQuery),
    responses((status = 200, body = SeriesJson), (status = 404, body = Problem), (status = 422, body = Problem)))]
pub async fn run_series(
    State(s): State<AppState>,
    Path(id): Path<String>,
    q: Result<Query<SeriesQuery>, QueryRejection>,
) -> Result<Json<SeriesJson>, ServiceError> {
    let q = query(q)?;
    let width = width(q.width, 1_000)?;
    let run = s.store.get_run(&id).await?;
    let r = RangeQuery {
        from_seq: q.from_seq,
        to_seq: q.to_seq,
        from_t_ns: q.from_t_ns,
        to_t_ns: q.to_t_ns,
        every: None,
    };
    let (from, to, _) = range(&s, &run, &r).await?;
    let mut predictor = predictor(&s, &run).await;
    Ok(Json(
        series(&s, &run, from, to, width, predictor.as_mut()).await?,
    ))
}

fn width(w: Option<u32>, default: u32) -> Result<usize, ServiceError> {
    match w.unwrap_or(default) {
        w @ 1..=MAX_WIDTH => Ok(w as usize),
        w => Err(ServiceError::invalid(
            "width",
            format!("{w}: allowed 1–{MAX_WIDTH}"),
        )),
    }
}

/// The run's output predictor, if its robot and bank revisions still build one (a run
/// page without the estimated outputs is better than none).
async fn predictor(s: &AppState, run: &RunRow) -> Option<OutputPredictor> {
    let (_, robot) = s
        .robot(&run.robot_id, Some(run.robot_revision))
        .await
        .ok()?;
    let bank = crate::service::run_bank(&s.store, run).await.ok()?;
    // A pose-scheduled bank's state is in the chain's pose-independent coordinates, not a
    // candidate's fixed-pose modes: no fixed output model predicts it.
    if bank.poses_deg.is_some() {
        return None;
    }
    let spec = bank
        .to_spec(robot.sensors().len(), s.limits.max_models, &|f| {
            f.to_owned()
        })
        .ok()?;
    OutputPredictor::new(robot, spec, &run.sensor_layout)
}

/// The run's signals over seqs `from..=to` in at most `width` buckets, read a page at a
/// time.
async fn series(
    s: &AppState,
    run: &RunRow,
    from: u64,
    to: u64,
    width: usize,
    predictor: Option<&mut OutputPredictor>,
) -> Result<SeriesJson, ServiceError> {
    let origin = s.store.first_stored_seq_from(&run.id, 0).await?;
    let latest = run.durable_seq;
    let (from, to) = match (origin, latest) {
        (Some(o), Some(l)) => (from.max(o), to.min(l)),
        _ => (1, 0),
    };
    let first = if from <= to {
        s.store.first_stored_seq_from(&run.id, from).await?
    } else {
        None
    };
    let from = first.unwrap_or(from);
    let stored = first.is_some_and(|f| f <= to);
    // A range this wide is read from the chunks' overviews, and its samples are counted
    // from them (counting the chunks themselves would read a page per chunk).
    let overview = stored && (to - from + 1) / width as u64 >= OVERVIEW_SPAN;
    let counted = if stored && !overview {
        s.store.count_samples(&run.id, from, to).await?
    } else {
        0
    };
    let decimated = overview || counted > width as u64;
    let sigs = signals(&run.sensor_layout);
    let mut d = Decimator::new(
        sigs.len(),
        from,
        to,
        if decimated { width } else { usize::MAX },
    );
    if overview {
        fold_overviews(s, run, from, to, &mut d).await?;
    } else if counted > 0 {
        fold_samples(s, run, from, to, &mut d, predictor).await?;
    }
    let b = d.finish();
    let samples = if overview {
        b.count.iter().map(|c| u64::from(*c)).sum()
    } else {
        counted
    };
    let o = origin.unwrap_or(0);
    let fs = run.sample_rate_hz;
    let opt = |v: Vec<f64>| {
        v.into_iter()
            .map(|x| Some(x).filter(|x| x.is_finite()))
            .collect()
    };
    Ok(SeriesJson {
        run_id: run.id.clone(),
        status: run.status.as_str().to_owned(),
        sample_rate_hz: fs,
        origin_seq: origin,
        latest_seq: latest,
        from_seq: from,
        to_seq: to,
        samples,
        decimated,
        overview,
        t_s: b
            .seq
            .iter()
            .map(|q| q.saturating_sub(o) as f64 / fs)
            .collect(),
        seq: b.seq,
        count: b.count,
        flags: b.flags,
        signals: sigs
            .into_iter()
            .zip(b.min.into_iter().zip(b.max))
            .map(|(sig, (min, max))| SignalJson {
                key: sig.key,
                label: sig.label,
                unit: sig.unit,
                min: opt(min),
                max: opt(max),
            })
            .collect(),
    })
}

/// Every stored sample of seqs `from..=to` into `d`, a page at a time, with the
/// predicted outputs when there is a predictor.
async fn fold_samples(
    s: &AppState,
    run: &RunRow,
    from: u64,
    to: u64,
    d: &mut Decimator,
    mut predictor: Option<&mut OutputPredictor>,
) -> Result<(), ServiceError> {
    let nan = vec![f64::NAN; run.sensor_layout.len()];
    let mut next = Some(from);
    while let Some(at) = next {
        let page = s.store.page(run, at, to, PAGE_SEQS).await?;
        for (smp, est) in page.samples.iter().zip(&page.estimates) {
            let y = match predictor.as_deref_mut() {
                Some(p) => p.predict(est.head.selected, &est.state, smp.drive_position_m),
                None => &nan,
            };
            d.push(smp, est, y);
        }
        next = page.next;
    }
    Ok(())
}

/// The overviews of the chunks overlapping seqs `from..=to` into `d`; the seqs between
/// them (chunks stored before migration 10, or an overview that does not decode) are read
/// sample by sample, a stretch at a time.
async fn fold_overviews(
    s: &AppState,
    run: &RunRow,
    from: u64,
    to: u64,
    d: &mut Decimator,
) -> Result<(), ServiceError> {
    let mut after = None;
    // The first seq no overview or sample read so far covers.
    let mut next = from;
    loop {
        let rows = s
            .store
            .overviews(&run.id, from, to, after, PAGE_CHUNKS)
            .await?;
        let Some(last) = rows.last() else {
            break;
        };
        after = Some(last.0);
        for (first, count, ov) in rows {
            let Some((flags, pairs)) = codec::decode_overview(&ov) else {
                continue;
            };
            if first > next {
                fold_samples(s, run, next, (first - 1).min(to), d, None).await?;
            }
            d.push_overview(first, count, flags, &pairs);
            next = next.max(first + u64::from(count));
        }
    }
    if next <= to {
        fold_samples(s, run, next, to, d, None).await?;
    }
    Ok(())
}

/// What the live feed sends at most per update.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct LiveQuery {
    /// Buckets per update, 1–4000 (default 200).
    #[param(minimum = 1, maximum = 4000)]
    pub width: Option<u32>,
    /// Start after this seq (default: the last 10 s of run time).
    #[param(maximum = 9223372036854775807_u64)]
    pub after_seq: Option<u64>,
}

/// An open run as it streams: `series` events (a [`SeriesJson`] of what was committed
/// since the last one, at most 30 a second), then one `end` event when the run is no longer
/// open (its status as data).
#[utoipa::path(get, path = "/api/v1/runs/{id}/live", params(("id" = String, Path), LiveQuery),
    responses((status = 200, description = "Server-sent events: `series` (a SeriesJson as data) and a last `end`", content_type = "text/event-stream"), (status = 404, body = Problem)))]
pub async fn run_live(
    State(s): State<AppState>,
    Path(id): Path<String>,
    q: Result<Query<LiveQuery>, QueryRejection>,
) -> Result<
    Sse<impl futures_util::Stream<Item = Result<Event, std::convert::Infallible>>>,
    ServiceError,
> {
    let q = query(q)?;
    let width = width(q.width, 200)?;
    storable("after_seq", q.after_seq)?;
    let run = s.store.get_run(&id).await?;
    let after = match q.after_seq {
        Some(a) => Some(a),
        None => run
            .durable_seq
            .map(|d| d.saturating_sub((LIVE_HISTORY_S * run.sample_rate_hz) as u64 + 1)),
    };
    let predictor = predictor(&s, &run).await;
    let mut tick = tokio::time::interval(Duration::from_millis(1_000 / LIVE_HZ));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let feed = Feed {
        s,
        id,
        after,
        predictor,
        width,
        tick,
        ended: false,
    };
    let events = futures_util::stream::unfold(feed, |mut f| async move {
        let ev = f.next().await?;
        Some((Ok(ev), f))
    });
    Ok(Sse::new(events).keep_alive(KeepAlive::default()))
}

/// One viewer's live feed.
struct Feed {
    s: AppState,
    id: String,
    /// Last seq sent.
    after: Option<u64>,
    predictor: Option<OutputPredictor>,
    width: usize,
    tick: tokio::time::Interval,
    ended: bool,
}

impl Feed {
    /// The next event; `None` once the run ended (after its `end` event), at shutdown or
    /// when the store cannot be read.
    async fn next(&mut self) -> Option<Event> {
        if self.ended {
            return None;
        }
        let mut shutdown = self.s.shutdown.clone();
        loop {
            tokio::select! {
                _ = self.tick.tick() => {}
                _ = shutdown.wait_for(|v| *v) => return None,
            }
            let run = self.s.store.get_run(&self.id).await.ok()?;
            let from = self.after.map_or(0, |a| a + 1);
            if run.durable_seq.is_some_and(|d| d >= from) {
                let to = run.durable_seq.unwrap_or(0);
                let json = series(&self.s, &run, from, to, self.width, self.predictor.as_mut())
                    .await
                    .ok()?;
                self.after = Some(to);
                return Event::default().event("series").json_data(json).ok();
            }
            if run.status != RunStatus::Open {
                self.ended = true;
                return Some(Event::default().event("end").data(run.status.as_str()));
            }
        }
    }
}
