#!/usr/bin/env python3
"""The dashboard in a real browser: Debian's chromium, headless, driven by selenium through
Debian's chromedriver (its path given, so selenium's driver manager downloads nothing).

Against a running server (usage: browser.py HTTP_BASE READER_TOKEN SCREENSHOT_DIR, with
FLEXSTATE_GRPC and FLEXSTATE_ADMIN_TOKEN for `flexstate loadgen`) that holds a finished demo
run, and a run `flexstate loadgen` streams in real time while the live page is checked:
- the login form takes the reader token and sets an HttpOnly, SameSite=Strict cookie, and
  the token is in no URL the browser visits;
- every page (runs, run, live, compare, robots, robot, banks, bank) loads with no console
  error and no failed request;
- each plot has drawn (its canvas is not blank) and the points it holds are the decimated
  series the API gives for the same request;
- dragging across a run plot re-requests a narrower range, and every plot follows;
- the live page's latest seq advances while the run streams;
- the run page reads at 1280 px and at 800 px wide (no page-wide horizontal scroll);
- a screenshot of every page goes to SCREENSHOT_DIR.
"""

import json
import os
import subprocess
import sys
import time
import urllib.request

from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.action_chains import ActionChains
from selenium.webdriver.common.by import By

BASE, TOKEN, SHOTS = sys.argv[1].rstrip("/"), sys.argv[2], sys.argv[3]
os.makedirs(SHOTS, exist_ok=True)


def api(path):
    req = urllib.request.Request(BASE + path, headers={"Authorization": f"Bearer {TOKEN}"})
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.load(r)


def browser(width):
    o = webdriver.ChromeOptions()
    o.binary_location = "/usr/bin/chromium"
    for a in ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
              "--disable-background-networking", "--disable-component-update", "--disable-sync",
              "--disable-dev-shm-usage", f"--window-size={width},1000"]:
        o.add_argument(a)
    o.set_capability("goog:loggingPrefs", {"browser": "ALL", "performance": "ALL"})
    return webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=o)


visited = []


def problems(d):
    """Console errors and failed requests since the last call."""
    bad = [f"console: {e['message']}" for e in d.get_log("browser") if e["level"] == "SEVERE"]
    for e in d.get_log("performance"):
        m = json.loads(e["message"])["message"]
        p = m.get("params", {})
        if m["method"] == "Network.responseReceived" and p["response"]["status"] >= 400:
            bad.append(f"request: {p['response']['status']} {p['response']['url']}")
        if m["method"] == "Network.loadingFailed" and not p.get("canceled"):
            bad.append(f"request failed: {p.get('errorText')} ({p.get('type')})")
        if m["method"] == "Network.requestWillBeSent":
            visited.append(p["request"]["url"])
    return bad


def load(d, path, name, timeout=60):
    d.get(BASE + path)
    deadline = time.time() + timeout
    while time.time() < deadline:
        st = d.execute_script("return window.flexstate && [window.flexstate.ready, window.flexstate.error || null]")
        if st and st[1]:
            raise AssertionError(f"{name}: the page reports {st[1]}")
        if st and st[0]:
            break
        time.sleep(0.2)
    else:
        raise AssertionError(f"{name}: not ready after {timeout} s")
    time.sleep(0.5)
    bad = problems(d)
    assert not bad, f"{name}: {bad}"
    d.save_screenshot(os.path.join(SHOTS, f"{name}.png"))
    print(f"  {name}: loaded, {d.execute_script('return window.flexstate.plots.length')} plots")


def plots_drawn(d, name):
    """Every plot's canvas has drawn pixels of more than one colour."""
    blank = d.execute_script("""
        return window.flexstate.plots.map((u, i) => {
          const c = u.ctx.canvas, g = u.ctx.getImageData(0, 0, c.width, c.height).data;
          const seen = new Set();
          for (let k = 0; k < g.length; k += 4 * 97) seen.add(g[k] << 16 | g[k + 1] << 8 | g[k + 2]);
          return [i, u.root.querySelector('.u-title') ? u.root.querySelector('.u-title').textContent : '', seen.size,
                  u.flexstate ? u.flexstate.received.reduce((a, b) => a + b, 0) : 0];
        }).filter(([, , colours, points]) => colours < 3 || points === 0);""")
    assert not blank, f"{name}: blank plots or plots without points: {blank}"


def NULLS_LAST(v):
    return (v is None, 0.0 if v is None else v)


def buckets_of(points, decimated):
    """The page's points per bucket: two (its minimum and maximum, drawn in either order)
    when decimated, else one."""
    if not decimated:
        return [(v,) for v in points]
    return [tuple(sorted(points[i:i + 2], key=NULLS_LAST)) for i in range(0, len(points), 2)]


def points_match_api(d, run_id, name):
    """The drive plot holds exactly the decimated series the API answers for its request."""
    got = d.execute_script("""
        const u = window.flexstate.plots[0], s = window.flexstate.series[window.flexstate.series.length - 1];
        return {url: s.url, data: u.data.slice(1, 4), x: u.data[0].length};""")
    api_json = api(got["url"][len(BASE):] if got["url"].startswith(BASE) else got["url"])
    sig = {s["key"]: s for s in api_json["signals"]}
    for k, key in enumerate(["drive_position_m", "setpoint_m", "command_m"]):
        want = [tuple(sorted((lo, hi), key=NULLS_LAST)) if api_json["decimated"] else (hi,)
                for lo, hi in zip(sig[key]["min"], sig[key]["max"])]
        have = buckets_of(got["data"][k], api_json["decimated"])
        assert have == want, f"{name}: {key} differs from the API's series ({len(have)} vs {len(want)} buckets)"
    assert api_json["samples"] > 0 and got["x"] > 0
    return api_json


def main():
    before = {r["id"] for r in api("/api/v1/runs?limit=500")["items"]}
    stored = next(r for r in api("/api/v1/runs?limit=50")["items"]
                  if r["status"] == "finished" and not r.get("source_run_id"))
    streamer = subprocess.Popen(
        ["target/debug/flexstate", "loadgen", "--grpc", os.environ["FLEXSTATE_GRPC"], "--http", BASE,
         "--robots", "1", "--seconds", "600", "--token", os.environ["FLEXSTATE_ADMIN_TOKEN"]],
        stdout=subprocess.DEVNULL)
    try:
        run_pages(stored, before)
    finally:
        streamer.kill()
        streamer.wait()
    leaked = [u for u in visited if TOKEN in u]
    assert not leaked, f"the token was in a URL: {leaked[:3]}"
    print(f"browser: every page passed; {len(visited)} requests, screenshots in {SHOTS}")


def run_pages(stored, before):
    deadline = time.time() + 60
    live = None
    while live is None and time.time() < deadline:
        live = next((r for r in api("/api/v1/runs?status=open&limit=50")["items"]
                     if r["id"] not in before and r["durable_seq"] is not None), None)
        time.sleep(0.2)
    assert live, "the streamed run did not start"
    print(f"stored run {stored['id']}, live run {live['id']}")

    d = browser(1280)
    try:
        # The login: the token once, into an HttpOnly, SameSite=Strict cookie.
        d.get(BASE + "/")
        assert d.current_url.endswith("/login"), f"without a token / goes to {d.current_url}"
        d.find_element(By.ID, "token").send_keys(TOKEN)
        d.find_element(By.CSS_SELECTOR, "form button").click()
        time.sleep(0.5)
        cookies = {c["name"]: c for c in d.get_cookies()}
        c = cookies["flexstate_token"]
        assert c["httpOnly"] and c.get("sameSite") == "Strict", c
        assert d.execute_script("return document.cookie").find("flexstate_token") < 0, "the script can read the token"
        problems(d)

        # Live first, while the run still streams.
        load(d, f"/runs/{live['id']}/live", "live")
        seq = "return Number(document.getElementById('latest-seq').textContent)"
        first = d.execute_script(seq)
        time.sleep(3)
        later = d.execute_script(seq)
        assert later > first, f"live: the latest seq stayed at {first}"
        plots_drawn(d, "live")
        d.save_screenshot(os.path.join(SHOTS, "live.png"))
        print(f"  live: latest seq {first} → {later} in 3 s")

        load(d, "/", "runs")
        links = d.execute_script("return [...document.querySelectorAll('#runs tbody tr td:nth-child(2) a')].map(a => a.getAttribute('href'))")
        assert f"/runs/{stored['id']}" in links and f"/runs/{live['id']}" in links, links

        load(d, f"/runs/{stored['id']}", "run")
        plots_drawn(d, "run")
        full = points_match_api(d, stored["id"], "run")
        moves = d.execute_script("return document.querySelectorAll('#moves tbody tr').length")
        assert moves >= 1, "run: no moves in the cycle table"
        assert d.find_element(By.ID, "csv").get_attribute("href").endswith(f"/runs/{stored['id']}/export.csv")
        # Its shadow bank (the first demo names one): listed, with the overlay link.
        shadows = api(f"/api/v1/runs?source_run_id={stored['id']}")["items"]
        assert len(shadows) == 1, shadows
        assert d.find_element(By.ID, "derived").is_displayed(), "run: the shadow bank is not listed"
        overlay = d.find_element(By.ID, "derived-compare").get_attribute("href")
        assert overlay.endswith(f"/compare?runs={stored['id']},{shadows[0]['id']}"), overlay

        # Zoom: drag across the middle of the first plot; every plot follows and the page asks
        # for the narrower range.
        over = d.find_elements(By.CSS_SELECTOR, ".u-over")[0]
        w = over.size["width"]
        ActionChains(d).move_to_element_with_offset(over, -w // 10, 0).click_and_hold() \
            .move_by_offset(w // 5, 0).release().perform()
        deadline = time.time() + 20
        while time.time() < deadline and d.execute_script("return window.flexstate.series.length") < 2:
            time.sleep(0.2)
        zoomed = d.execute_script("return window.flexstate.series[window.flexstate.series.length - 1]")
        span = lambda j: j["to_seq"] - j["from_seq"]
        assert span(zoomed) < span(full) / 2, f"zoom: {span(zoomed)} seqs against {span(full)}"
        scales = d.execute_script("return window.flexstate.plots.map(u => [u.scales.x.min, u.scales.x.max])")
        assert all(abs(s[0] - scales[0][0]) < 1e-9 and abs(s[1] - scales[0][1]) < 1e-9 for s in scales), scales
        time.sleep(0.5)
        points_match_api(d, stored["id"], "run zoomed")
        assert not problems(d)
        d.save_screenshot(os.path.join(SHOTS, "run-zoomed.png"))
        print(f"  run: zoomed to {span(zoomed)} of {span(full)} seqs, all plots follow")

        load(d, f"/compare?runs={stored['id']},{live['id']}", "compare")
        plots_drawn(d, "compare")
        load(d, "/robots", "robots")
        load(d, f"/robots/{stored['robot_id']}", "robot")
        plots_drawn(d, "robot")
        load(d, "/banks", "banks")
        load(d, f"/banks/{stored['bank_id']}", "bank")
        rows = d.execute_script("return document.querySelectorAll('#candidates tbody tr').length")
        assert rows >= 2, f"bank: {rows} candidates"
    finally:
        d.quit()

    # Narrow: the run page at 800 px.
    d = browser(800)
    try:
        d.get(BASE + "/login")
        d.find_element(By.ID, "token").send_keys(TOKEN)
        d.find_element(By.CSS_SELECTOR, "form button").click()
        time.sleep(0.5)
        problems(d)
        load(d, f"/runs/{stored['id']}", "run-800px")
        plots_drawn(d, "run-800px")
        over = d.execute_script("return document.documentElement.scrollWidth - window.innerWidth")
        assert over <= 1, f"run at 800 px scrolls sideways by {over} px"
    finally:
        d.quit()


if __name__ == "__main__":
    main()
