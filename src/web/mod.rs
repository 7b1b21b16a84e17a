//! The dashboard `flexstate serve` serves at `/` (issue 18): server-rendered page shells
//! whose script draws from the documented REST endpoints (runs, series, live, cycles,
//! compare, robots, banks), the vendored uPlot, and the login that puts a token in an
//! HttpOnly, SameSite=Strict cookie. Everything is in the binary; nothing is fetched from
//! elsewhere.
//!
//! Not here: any data. A page holds only its kind and the id in its path; what it shows it
//! asks the API for, with the same role checks as any client (`rest::auth`).

mod login;

use axum::Router;
use axum::extract::{Path, State};
use axum::http::{StatusCode, header};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};

use crate::service::AppState;

/// The dashboard's routes, merged into the REST router (behind `rest::auth::require_login`).
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/", get(runs_page))
        .route("/runs/{id}", get(run_page))
        .route("/runs/{id}/live", get(live_page))
        .route("/compare", get(compare_page))
        .route("/robots", get(robots_page))
        .route("/robots/{id}", get(robot_page))
        .route("/banks", get(banks_page))
        .route("/banks/{id}", get(bank_page))
        .route("/login", get(login::form).post(login::login))
        .route("/logout", post(login::logout))
        .route("/assets/{file}", get(asset))
}

/// The files the pages load, compiled in.
const ASSETS: [(&str, &str, &[u8]); 4] = [
    (
        "app.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../web/app.js"),
    ),
    (
        "style.css",
        "text/css; charset=utf-8",
        include_bytes!("../../web/style.css"),
    ),
    (
        "uPlot.iife.min.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../web/vendor/uplot/uPlot.iife.min.js"),
    ),
    (
        "uPlot.min.css",
        "text/css; charset=utf-8",
        include_bytes!("../../web/vendor/uplot/uPlot.min.css"),
    ),
];

async fn asset(Path(file): Path<String>) -> Response {
    match ASSETS.iter().find(|(name, _, _)| *name == file) {
        Some((_, kind, bytes)) => (
            [
                (header::CONTENT_TYPE, *kind),
                (header::CACHE_CONTROL, "no-cache"),
            ],
            *bytes,
        )
            .into_response(),
        None => crate::error::ServiceError::NotFound {
            what: "asset",
            id: file,
        }
        .into_response(),
    }
}

/// `s` safe inside HTML text and double-quoted attributes.
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// A page: the shared layout around `body`, the script told which page it is.
fn page(s: &AppState, kind: &str, id: &str, title: &str, body: &str) -> Response {
    let logout = if s.auth.enforced() {
        r#"<form method="post" action="/logout" class="logout"><button type="submit">Log out</button></form>"#
    } else {
        ""
    };
    let html = format!(
        r#"<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{title} · flexstate</title>
<link rel="icon" href="data:,">
<link rel="stylesheet" href="/assets/uPlot.min.css">
<link rel="stylesheet" href="/assets/style.css">
</head>
<body data-page="{kind}" data-id="{id}">
<header>
<nav aria-label="main"><a class="brand" href="/">flexstate</a> <a href="/">Runs</a> <a href="/compare">Compare</a> <a href="/robots">Robots</a> <a href="/banks">Banks</a></nav>
{logout}
</header>
<main>
<h1>{title}</h1>
<p class="status" id="status" role="status"></p>
{body}
</main>
<script src="/assets/uPlot.iife.min.js"></script>
<script src="/assets/app.js"></script>
</body>
</html>
"#,
        title = escape(title),
        kind = kind,
        id = escape(id),
    );
    (StatusCode::OK, Html(html)).into_response()
}

async fn runs_page(State(s): State<AppState>) -> Response {
    page(
        &s,
        "runs",
        "",
        "Runs",
        r#"<form id="filters" class="filters">
<label>Robot <select name="robot_id"><option value="">any</option></select></label>
<label>Label <input name="label" type="search" placeholder="contains"></label>
<label>Status <select name="status"><option value="">any</option><option>open</option><option>finished</option><option>interrupted</option></select></label>
<label>From <input name="from" type="date"></label>
<label>To <input name="to" type="date"></label>
<button type="submit">Filter</button>
</form>
<p><button type="button" id="compare-selected">Compare selected</button></p>
<div class="table"><table id="runs">
<caption>Runs, newest first (open runs refresh every 2 s)</caption>
<thead><tr><th scope="col">Compare</th><th scope="col">Run</th><th scope="col">Label</th><th scope="col">Status</th><th scope="col">Robot</th><th scope="col">Bank</th><th scope="col">Started</th><th scope="col">Duration, s</th><th scope="col">Samples</th><th scope="col">Mean cycle, s</th><th scope="col">Worst settle, s</th><th scope="col">Residual RMS, m/s²</th><th scope="col">Final payload, kg</th></tr></thead>
<tbody></tbody>
</table></div>"#,
    )
}

const RUN_BODY: &str = r#"<section id="summary" aria-label="summary"></section>
<p class="hint">Drag across a plot to zoom (all plots follow), double-click to zoom out. <a id="csv" href="">Download CSV</a> <a id="live-link" href="" hidden>Watch live</a></p>
<div id="plots"></div>
<section aria-labelledby="moves-title"><h2 id="moves-title">Moves</h2>
<div id="moves-bars"></div>
<div class="table"><table id="moves"><caption>Per move: motion, settle time (tip RMS below 0.5 m/s², §6.6.1), residual vibration, payload</caption>
<thead><tr><th scope="col">Move</th><th scope="col">From, m</th><th scope="col">To, m</th><th scope="col">Motion, s</th><th scope="col">Settle, s</th><th scope="col">Residual RMS, m/s²</th><th scope="col">Residual peak, m/s²</th><th scope="col">Payload, kg</th></tr></thead>
<tbody></tbody></table></div></section>
<section id="derived" aria-labelledby="derived-title" hidden><h2 id="derived-title">Shadow banks and replays</h2>
<p class="hint">Other banks' estimates of this run's samples; only the run's own bank commanded the drive. <a id="derived-compare" href="">Overlay them on this run</a></p>
<ul id="derived-list"></ul></section>"#;

async fn run_page(State(s): State<AppState>, Path(id): Path<String>) -> Response {
    page(&s, "run", &id, &format!("Run {id}"), RUN_BODY)
}

async fn live_page(State(s): State<AppState>, Path(id): Path<String>) -> Response {
    page(
        &s,
        "live",
        &id,
        &format!("Live: run {id}"),
        r#"<section id="current" aria-label="current estimate" class="current"></section>
<div id="plots"></div>"#,
    )
}

async fn compare_page(State(s): State<AppState>) -> Response {
    page(
        &s,
        "compare",
        "",
        "Compare runs",
        r#"<form id="pick" class="filters"><label>Runs <input name="runs" size="60" placeholder="run ids, comma-separated"></label> <button type="submit">Compare</button></form>
<div id="compare-plots"></div>
<div class="table"><table id="compare"><caption>Per move and run: cycle time (motion + settle) and residual vibration</caption><thead></thead><tbody></tbody></table></div>"#,
    )
}

async fn robots_page(State(s): State<AppState>) -> Response {
    page(
        &s,
        "robots",
        "",
        "Robots",
        r#"<div class="table"><table id="configs"><caption>Robots (latest revisions)</caption><thead><tr><th scope="col">Robot</th><th scope="col">Revision</th><th scope="col">Updated</th></tr></thead><tbody></tbody></table></div>"#,
    )
}

async fn banks_page(State(s): State<AppState>) -> Response {
    page(
        &s,
        "banks",
        "",
        "Banks",
        r#"<div class="table"><table id="configs"><caption>Banks (latest revisions)</caption><thead><tr><th scope="col">Bank</th><th scope="col">Revision</th><th scope="col">Updated</th></tr></thead><tbody></tbody></table></div>"#,
    )
}

async fn robot_page(State(s): State<AppState>, Path(id): Path<String>) -> Response {
    page(
        &s,
        "robot",
        &id,
        &format!("Robot {id}"),
        r#"<section aria-labelledby="modes-title"><h2 id="modes-title">Modes</h2>
<div class="table"><table id="modes"><caption>Modes of the low-order model (§3)</caption><thead><tr><th scope="col">Mode</th><th scope="col">Natural, Hz</th><th scope="col">Damped, Hz</th><th scope="col">Damping ratio</th><th scope="col">Change from one beam mode fewer</th></tr></thead><tbody></tbody></table></div></section>
<div id="shapes"></div>
<div id="sweep"></div>
<section aria-labelledby="revs-title"><h2 id="revs-title">Revisions</h2>
<div class="table"><table id="revisions"><caption>Each revision and what it changed</caption><thead><tr><th scope="col">Revision</th><th scope="col">Made</th><th scope="col">Changed</th></tr></thead><tbody></tbody></table></div></section>"#,
    )
}

async fn bank_page(State(s): State<AppState>, Path(id): Path<String>) -> Response {
    page(
        &s,
        "bank",
        &id,
        &format!("Bank {id}"),
        r#"<form id="robot-pick" class="filters"><label>Robot <select name="robot"></select></label></form>
<section aria-labelledby="settings-title"><h2 id="settings-title">Settings</h2><div class="table"><table id="settings"><caption>Scoring, selection and scheduling</caption><thead><tr><th scope="col">Setting</th><th scope="col">Value</th></tr></thead><tbody></tbody></table></div></section>
<section aria-labelledby="grid-title"><h2 id="grid-title">Candidates</h2>
<div class="table"><table id="candidates"><caption>The candidate grid and each scheduled LQR's closed-loop check (§6.8)</caption><thead></thead><tbody></tbody></table></div></section>"#,
    )
}
