//! The dashboard's server side, black-box: the decimated series (min/max per bucket, a
//! spike kept, a narrow range returned sample for sample, the estimated accelerometer
//! output against the measured one), the live feed over server-sent events, the robot's and
//! bank's derived views, the pages and assets, and the login cookie when tokens are on.
//! The pages themselves are driven in a real browser by `.ci/browser.py`.

mod common;

use std::time::Duration;

use common::*;
use serde_json::Value;

/// A finished run of `n` cell samples; sample `spike_at` has its tip reading raised by 40 m/s²
/// (inside the sensor's range).
async fn stored_run(s: &Server, n: u64, spike_at: u64) -> (String, Vec<String>) {
    let (mut samples, layout) = cell_samples(n);
    let tip = layout.iter().position(|id| id == "tip").unwrap();
    samples[spike_at as usize].accelerations_m_s2[tip] += 40.0;
    let mut frames = vec![start_frame(layout.clone())];
    for (k, chunk) in samples.chunks(100).enumerate() {
        frames.push(samples_frame(k as u64 * 100, chunk.to_vec()));
    }
    frames.push(finish_frame());
    let out = exchange(s, frames).await;
    assert!(out.summary.is_some(), "{:?}", out.error);
    (out.run_id, layout)
}

fn signal<'a>(json: &'a Value, key: &str) -> &'a Value {
    json["signals"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["key"] == key)
        .unwrap_or_else(|| panic!("no signal {key}"))
}

fn f64s(v: &Value) -> Vec<Option<f64>> {
    v.as_array().unwrap().iter().map(Value::as_f64).collect()
}

#[tokio::test]
async fn series_are_decimated_by_min_and_max_and_exact_when_narrow() {
    let db = temp_db("series");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    let (id, _) = stored_run(&s, 6_000, 4_321).await;

    // Whole run at 300 px: at most 300 buckets covering every sample, the spike the maximum.
    let (st, j) = get(&s, &format!("/api/v1/runs/{id}/series?width=300")).await;
    assert_eq!(st, 200, "{j}");
    assert_eq!(j["samples"], 6_000);
    assert_eq!(j["decimated"], true);
    let counts: Vec<u64> = j["count"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_u64().unwrap())
        .collect();
    assert!(
        counts.len() <= 300 && counts.len() >= 290,
        "{} buckets",
        counts.len()
    );
    assert_eq!(counts.iter().sum::<u64>(), 6_000);
    let tip_max = f64s(&signal(&j, "acc:tip")["max"]);
    let peak = tip_max.iter().flatten().fold(f64::MIN, |m, v| m.max(*v));
    assert!(peak > 35.0, "the 40 m/s² spike is kept: peak {peak}");
    // Run time is seq / rate from the first stored seq.
    let t: Vec<f64> = j["t_s"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(t[0], 0.0);
    assert!(t.windows(2).all(|w| w[1] > w[0]));

    // Buckets wider than two chunks come from the chunks' stored overviews: the same
    // extremes (the spike), every chunk counted once, no predicted outputs.
    let (st, o) = get(&s, &format!("/api/v1/runs/{id}/series?width=2")).await;
    assert_eq!(st, 200, "{o}");
    assert_eq!(o["overview"], true);
    assert_eq!(j["overview"], false);
    let counts: u64 = o["count"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_u64().unwrap())
        .sum();
    assert_eq!(counts, 6_000);
    let o_max = f64s(&signal(&o, "acc:tip")["max"])
        .into_iter()
        .flatten()
        .fold(f64::MIN, f64::max);
    assert_eq!(o_max, peak, "the overview keeps the spike");
    let drive = |v: &Value, k: &str| -> f64 {
        f64s(&signal(v, "drive_position_m")[k])
            .into_iter()
            .flatten()
            .fold(
                if k == "max" { f64::MIN } else { f64::MAX },
                if k == "max" { f64::max } else { f64::min },
            )
    };
    assert_eq!(
        (drive(&o, "min"), drive(&o, "max")),
        (drive(&j, "min"), drive(&j, "max"))
    );
    assert!(
        f64s(&signal(&o, "acc_est:tip")["max"])
            .iter()
            .all(Option::is_none)
    );
    // Chunks without an overview (stored before migration 10) are read sample by sample,
    // with the same answer.
    {
        let url = format!("sqlite://{}", db.display());
        let pool = sqlx::SqlitePool::connect(&url).await.unwrap();
        let gone = sqlx::query("DELETE FROM chunk_overviews WHERE first_seq % 200 = 0")
            .execute(&pool)
            .await
            .unwrap()
            .rows_affected();
        assert_eq!(gone, 30);
        pool.close().await;
    }
    let (_, o2) = get(&s, &format!("/api/v1/runs/{id}/series?width=2")).await;
    assert_eq!(o2["overview"], true);
    assert_eq!((&o2["count"], &o2["signals"]), (&o["count"], &o["signals"]));

    // A 200-sample window at 1000 px: every sample as it was stored.
    let (st, z) = get(
        &s,
        &format!("/api/v1/runs/{id}/series?from_seq=4300&to_seq=4499&width=1000"),
    )
    .await;
    assert_eq!(st, 200, "{z}");
    assert_eq!(z["decimated"], false);
    assert_eq!(z["samples"], 200);
    let (_, raw) = get(
        &s,
        &format!("/api/v1/runs/{id}/samples?from_seq=4300&to_seq=4499"),
    )
    .await;
    let tip = raw["sensor_layout"]
        .as_array()
        .unwrap()
        .iter()
        .position(|v| v == "tip")
        .unwrap();
    let want: Vec<Option<f64>> = raw["samples"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["accelerations_m_s2"][tip].as_f64())
        .collect();
    assert_eq!(f64s(&signal(&z, "acc:tip")["min"]), want);
    assert_eq!(f64s(&signal(&z, "acc:tip")["max"]), want);
    let (_, est) = get(
        &s,
        &format!("/api/v1/runs/{id}/estimates?from_seq=4300&to_seq=4499"),
    )
    .await;
    let payload: Vec<Option<f64>> = est["estimates"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["payload_kg"].as_f64())
        .collect();
    assert_eq!(f64s(&signal(&z, "payload_kg")["max"]), payload);

    // The estimate's predicted output C z + D u follows the measured accelerations: away
    // from the spike, its error is the sensor noise and the filter's lag, under a fifth of
    // the signal's RMS (measured: 0.026 cart, 0.024 mid, 0.11 tip). Another sensor's rows
    // (the cart's prediction against the tip's reading) are off by more than half.
    let (_, w) = get(
        &s,
        &format!("/api/v1/runs/{id}/series?from_seq=1000&to_seq=3999&width=4000"),
    )
    .await;
    for sensor in ["cart", "mid", "tip"] {
        let m = f64s(&signal(&w, &format!("acc:{sensor}"))["max"]);
        let e = f64s(&signal(&w, &format!("acc_est:{sensor}"))["max"]);
        let (mut err2, mut sig2) = (0.0, 0.0);
        for (a, b) in m.iter().zip(&e) {
            let (a, b) = (a.unwrap(), b.expect("a prediction for every sample"));
            err2 += (a - b).powi(2);
            sig2 += a * a;
        }
        let ratio = (err2 / sig2).sqrt();
        assert!(
            ratio < 0.2,
            "{sensor}: predicted output off by {ratio:.3} of the signal RMS"
        );
    }
    let tip_m = f64s(&signal(&w, "acc:tip")["max"]);
    let cart_e = f64s(&signal(&w, "acc_est:cart")["max"]);
    let (mut err2, mut sig2) = (0.0, 0.0);
    for (a, b) in tip_m.iter().zip(&cart_e) {
        err2 += (a.unwrap() - b.unwrap()).powi(2);
        sig2 += a.unwrap().powi(2);
    }
    assert!((err2 / sig2).sqrt() > 0.5, "the check tells sensors apart");

    // Bad ranges and widths are refused naming the parameter.
    for (q, field) in [
        ("width=0", "width"),
        ("width=4001", "width"),
        ("from_seq=9&to_seq=3", "to_seq"),
        ("from_seq=1&from_t_ns=5", "from_t_ns"),
    ] {
        let (st, p) = get(&s, &format!("/api/v1/runs/{id}/series?{q}")).await;
        assert_eq!(st, 422, "{q}: {p}");
        assert!(p["detail"].as_str().unwrap().contains(field), "{q}: {p}");
    }
    let (st, _) = get(&s, "/api/v1/runs/nope/series").await;
    assert_eq!(st, 404);
    // A range past the end holds nothing.
    let (st, e) = get(&s, &format!("/api/v1/runs/{id}/series?from_seq=100000")).await;
    assert_eq!(st, 200);
    assert_eq!(e["samples"], 0);
    assert!(e["seq"].as_array().unwrap().is_empty());
    s.stop();
}

/// Reads server-sent events from `resp` until `stop` says so or `limit` passes.
async fn events(
    resp: reqwest::Response,
    limit: Duration,
    mut stop: impl FnMut(&str, &str) -> bool,
) -> Vec<(String, String)> {
    let mut resp = resp;
    let mut buf = String::new();
    let mut out = Vec::new();
    let deadline = tokio::time::Instant::now() + limit;
    while let Ok(Ok(Some(chunk))) = tokio::time::timeout_at(deadline, resp.chunk()).await {
        buf.push_str(&String::from_utf8_lossy(&chunk));
        while let Some(end) = buf.find("\n\n") {
            let block: String = buf.drain(..end + 2).collect();
            let mut kind = String::from("message");
            let mut data = String::new();
            for line in block.lines() {
                if let Some(k) = line.strip_prefix("event:") {
                    kind = k.trim().to_owned();
                } else if let Some(d) = line.strip_prefix("data:") {
                    data.push_str(d.trim_start());
                }
            }
            if data.is_empty() {
                continue; // a keep-alive comment
            }
            let done = stop(&kind, &data);
            out.push((kind, data));
            if done {
                return out;
            }
        }
    }
    out
}

#[tokio::test]
async fn the_live_feed_follows_an_open_run_and_ends_with_it() {
    let db = temp_db("live");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    let (samples, layout) = cell_samples(3_000);
    let stream = open_stream(&s).await;
    stream.tx.send(start_frame(layout)).await.unwrap();
    stream
        .tx
        .send(samples_frame(0, samples[..500].to_vec()))
        .await
        .unwrap();
    // Wait until the first samples are committed, then watch.
    let id = loop {
        tokio::time::sleep(Duration::from_millis(50)).await;
        if stream.last_ack().is_some() {
            break stream.received.lock().unwrap().run_id.clone();
        }
    };
    let resp = reqwest::get(s.url(&format!("/api/v1/runs/{id}/live?width=50")))
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    assert!(
        resp.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/event-stream")
    );
    let feeder = {
        let tx = stream.tx.clone();
        tokio::spawn(async move {
            for k in 1..30 {
                tokio::time::sleep(Duration::from_millis(40)).await;
                let lo = 500 + (k - 1) * 80;
                let _ = tx
                    .send(samples_frame(lo as u64, samples[lo..lo + 80].to_vec()))
                    .await;
            }
        })
    };
    let mut last_to = None;
    let got = events(resp, Duration::from_secs(30), |kind, data| {
        if kind == "series" {
            let j: Value = serde_json::from_str(data).unwrap();
            let (from, to) = (
                j["from_seq"].as_u64().unwrap(),
                j["to_seq"].as_u64().unwrap(),
            );
            if let Some(prev) = last_to {
                assert_eq!(from, prev + 1, "each update starts after the last");
            }
            assert!(j["seq"].as_array().unwrap().len() <= 50);
            last_to = Some(to);
        }
        kind == "end" || last_to.is_some_and(|t| t >= 2_800)
    })
    .await;
    feeder.await.unwrap();
    let series = got.iter().filter(|(k, _)| k == "series").count();
    assert!(series >= 5, "{series} updates while the run streamed");
    assert!(
        last_to.unwrap() >= 2_800,
        "the feed reached seq {last_to:?}"
    );

    // Finish: a feed opened now sends what is left and then `end` with the status.
    let out = stream.finish().await;
    assert!(out.summary.is_some());
    let resp = reqwest::get(s.url(&format!("/api/v1/runs/{id}/live?after_seq=2900")))
        .await
        .unwrap();
    let got = events(resp, Duration::from_secs(10), |kind, _| kind == "end").await;
    assert_eq!(
        got.last().unwrap(),
        &("end".to_owned(), "finished".to_owned()),
        "{got:?}"
    );
    s.stop();
}

#[tokio::test]
async fn robot_and_bank_pages_have_their_derived_views() {
    let db = temp_db("derived");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    let (st, a) = get(&s, "/api/v1/robots/flashman/along-link?points=41").await;
    assert_eq!(st, 200, "{a}");
    assert_eq!(a["positions_m"].as_array().unwrap().len(), 41);
    for m in a["mode_shapes"].as_array().unwrap() {
        let d = f64s(&m["displacement"]);
        let peak = d.iter().flatten().fold(0.0f64, |p, v| p.max(v.abs()));
        assert!(
            (peak - 1.0).abs() < 1e-12,
            "{}: normalised to 1, got {peak}",
            m["mode"]
        );
    }
    assert_eq!(a["sensors"].as_array().unwrap().len(), 3);
    assert_eq!(a["sweep"]["quality"].as_array().unwrap().len(), 41);
    let (st, _) = get(&s, "/api/v1/robots/flashman/along-link?points=2").await;
    assert_eq!(st, 422);

    // The closed-loop bank: every candidate's |λ|max within 1 − 2ε, one per candidate.
    let (st, _) = post(
        &s,
        "/api/v1/banks?id=scheduled",
        flexstate::demo::DEMO_SCHEDULED_BANK_JSON,
    )
    .await;
    assert_eq!(st, 201);
    let (st, d) = get(&s, "/api/v1/banks/scheduled/design?robot=flashman").await;
    assert_eq!(st, 200, "{d}");
    let bound = d["radius_bound"].as_f64().unwrap();
    let c = d["candidates"].as_array().unwrap();
    assert_eq!(c.len(), 5);
    for cand in c {
        let r = cand["closed_loop_radius"].as_f64().unwrap();
        assert!(r > 0.9 && r <= bound, "radius {r} against {bound}");
    }
    assert!(d["slow_variation_bound"].as_f64().unwrap() > 0.0);
    // Without scheduling there is nothing to check, and the answer says so.
    let (st, d) = get(&s, "/api/v1/banks/payload/design?robot=flashman").await;
    assert_eq!(st, 200, "{d}");
    assert!(d["radius_bound"].is_null() && d["candidates"][0]["closed_loop_radius"].is_null());
    let (st, _) = get(&s, "/api/v1/banks/payload/design?robot=nope").await;
    assert_eq!(st, 404);
    s.stop();
}

#[tokio::test]
async fn pages_and_assets_are_served_and_a_login_sets_an_httponly_cookie() {
    let db = temp_db("pages");
    let s = Server::start(&db, &[]);
    // Without tokens every page is open and /login sends you home.
    for p in [
        "/",
        "/runs/x",
        "/runs/x/live",
        "/compare",
        "/robots",
        "/robots/x",
        "/banks",
        "/banks/x",
    ] {
        let r = reqwest::get(s.url(p)).await.unwrap();
        assert_eq!(r.status(), 200, "{p}");
        let html = r.text().await.unwrap();
        assert!(
            html.starts_with("<!doctype html>") && html.contains("/assets/app.js"),
            "{p}"
        );
    }
    let r = reqwest::get(s.url("/runs/%3Cscript%3E")).await.unwrap();
    let html = r.text().await.unwrap();
    assert!(
        !html.contains("<script>") && html.contains("&lt;script&gt;"),
        "the id is escaped"
    );
    for (a, kind) in [
        ("/assets/app.js", "text/javascript"),
        ("/assets/uPlot.iife.min.js", "text/javascript"),
        ("/assets/uPlot.min.css", "text/css"),
        ("/assets/style.css", "text/css"),
    ] {
        let r = reqwest::get(s.url(a)).await.unwrap();
        assert_eq!(r.status(), 200, "{a}");
        assert!(
            r.headers()["content-type"]
                .to_str()
                .unwrap()
                .starts_with(kind)
        );
    }
    assert_eq!(
        reqwest::get(s.url("/assets/nope.js"))
            .await
            .unwrap()
            .status(),
        404
    );
    s.stop();

    // With tokens: a page redirects to the login, which takes a reader token once.
    let reader = create_token(&db, "wall-screen", "reader");
    let s = Server::start(&db, &[]);
    let client = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    let r = client.get(s.url("/runs/x")).send().await.unwrap();
    assert_eq!(r.status(), 303);
    assert_eq!(r.headers()["location"], "/login");
    let r = client.get(s.url("/api/v1/runs")).send().await.unwrap();
    assert_eq!(r.status(), 401, "the API still answers 401");
    assert_eq!(
        client
            .get(s.url("/assets/app.js"))
            .send()
            .await
            .unwrap()
            .status(),
        200
    );
    let r = client.get(s.url("/login")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let r = client
        .post(s.url("/login"))
        .header("content-type", "application/x-www-form-urlencoded")
        .body("token=fst_wrong")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    assert!(r.headers().get("set-cookie").is_none());
    let r = client
        .post(s.url("/login"))
        .header("content-type", "application/x-www-form-urlencoded")
        .body(format!("token={reader}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 303);
    let cookie = r.headers()["set-cookie"].to_str().unwrap().to_owned();
    assert!(
        cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"),
        "{cookie}"
    );
    assert!(
        !cookie.contains("Secure"),
        "plain HTTP: no Secure attribute"
    );
    let pair = cookie.split(';').next().unwrap().to_owned();
    for p in ["/", "/api/v1/runs"] {
        let r = client
            .get(s.url(p))
            .header("cookie", &pair)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{p} with the cookie");
    }
    // The cookie is a reader's: no writes.
    let r = client
        .post(s.url("/api/v1/robots?id=r"))
        .header("cookie", &pair)
        .header("content-type", "application/json")
        .body(robot_json())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 403);
    let r = client.post(s.url("/logout")).send().await.unwrap();
    assert_eq!(r.status(), 303);
    assert!(
        r.headers()["set-cookie"]
            .to_str()
            .unwrap()
            .contains("Max-Age=0")
    );
    s.stop();
}

#[tokio::test]
async fn the_summary_names_the_worst_settle_time_and_the_unsettled_moves() {
    let db = temp_db("worst-settle");
    let s = Server::start(&db, &[]);
    provision(&s).await;
    // The tip reading quietened for the first 7 s: those moves settle, the later ones (the
    // open-loop cell rings for long) do not.
    let (mut samples, layout) = cell_samples(12_000);
    let tip = layout.iter().position(|id| id == "tip").unwrap();
    for (k, smp) in samples.iter_mut().enumerate().take(7_000) {
        smp.accelerations_m_s2[tip] =
            0.3 * (k as f64 * 0.05).sin() * (-((k % 3_163) as f64) / 100.0).exp();
    }
    let mut frames = vec![start_frame(layout)];
    for (k, chunk) in samples.chunks(100).enumerate() {
        frames.push(samples_frame(k as u64 * 100, chunk.to_vec()));
    }
    frames.push(finish_frame());
    let id = exchange(&s, frames).await.run_id;
    let (_, c) = get(&s, &format!("/api/v1/runs/{id}/cycles")).await;
    let moves = c["moves"].as_array().unwrap();
    let settles: Vec<f64> = moves
        .iter()
        .filter_map(|m| m["settle_time_s"].as_f64())
        .collect();
    assert!(!settles.is_empty() && settles.len() < moves.len(), "{c}");
    let worst = settles.iter().copied().fold(f64::MIN, f64::max);
    assert_eq!(c["summary"]["worst_settle_time_s"].as_f64(), Some(worst));
    let unsettled = (moves.len() - settles.len()) as u64;
    assert_eq!(c["summary"]["unsettled_moves"].as_u64(), Some(unsettled));
    s.stop();
}
