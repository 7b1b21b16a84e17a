#!/usr/bin/env python3
"""Times the dashboard's series requests against a running server: zoomed windows of a run
at random places (what the run page asks for when you drag across a plot) and the whole
run (its first view), each over one kept-alive connection, and prints the figures.

usage: series_latency.py HTTP_BASE RUN_ID [--window-s 10] [--width 1600] [--requests 50]
       [--token T]

A benchmark, not a test: run it against a release build with the machine otherwise quiet,
several rounds, and report the ranges (README, "The dashboard").
"""

import argparse
import http.client
import json
import random
import statistics
import time
import urllib.parse

p = argparse.ArgumentParser()
p.add_argument("base")
p.add_argument("run")
p.add_argument("--window-s", type=float, default=10.0)
p.add_argument("--width", type=int, default=1600)
p.add_argument("--requests", type=int, default=50)
p.add_argument("--whole", type=int, default=3, help="requests of the whole run")
p.add_argument("--token")
a = p.parse_args()

u = urllib.parse.urlparse(a.base)
conn = http.client.HTTPConnection(u.hostname, u.port, timeout=600)
headers = {"Authorization": f"Bearer {a.token}"} if a.token else {}


def get(path):
    t = time.perf_counter()
    conn.request("GET", path, headers=headers)
    r = conn.getresponse()
    body = r.read()
    dt = time.perf_counter() - t
    if r.status != 200:
        raise SystemExit(f"{path}: {r.status} {body[:200]!r}")
    return dt, json.loads(body), len(body)


_, run, _ = get(f"/api/v1/runs/{a.run}")
fs = run["sample_rate_hz"]
last = run["durable_seq"]
window = int(a.window_s * fs)
random.seed(1)
times = []
for _ in range(a.requests):
    lo = random.randrange(0, max(1, last - window))
    dt, j, size = get(f"/api/v1/runs/{a.run}/series?from_seq={lo}&to_seq={lo + window - 1}&width={a.width}")
    assert j["samples"] == window, j["samples"]
    times.append(dt * 1000)
times.sort()
print(f"{a.window_s:g} s window of a {last + 1} sample run at width {a.width}: "
      f"min {times[0]:.1f} ms, median {statistics.median(times):.1f} ms, "
      f"p95 {times[int(len(times) * 0.95) - 1]:.1f} ms, max {times[-1]:.1f} ms ({size} bytes)")
for _ in range(a.whole):
    dt, j, size = get(f"/api/v1/runs/{a.run}/series?width={a.width}")
    print(f"whole run ({j['samples']} samples) at width {a.width}: {dt * 1000:.0f} ms ({size} bytes)")
