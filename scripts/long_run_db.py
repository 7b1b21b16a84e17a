#!/usr/bin/env python3
"""Adds a synthetic long run to a flexstate database, for measuring the dashboard's series
endpoint on a 4-hour run at 1 kHz (14.4 M samples) without streaming one for 4 hours.

usage: long_run_db.py DATABASE [--hours 4] [--chunk 100]

The database must already hold a run made by `flexstate demo --fast --exit` (the new run
copies its robot and bank revisions, sensor layout and state size). Samples and estimates are
written in the store's chunk layout (src/store/codec.rs) with the chunk's time bounds, in
chunks of `--chunk` samples as the writer stores them (its default, 100): a 0.5 Hz square
move of the drive, a decaying 20 Hz ring on each accelerometer after every move, an estimate
that follows them, and one 60 m/s² spike per minute; on a store at migration 10 or later,
each chunk's overview too (codec::overview), as the run machine writes it. It prints the new
run's id.
"""

import argparse
import math
import sqlite3
import struct
import time

p = argparse.ArgumentParser()
p.add_argument("database")
p.add_argument("--hours", type=float, default=4.0)
p.add_argument("--chunk", type=int, default=100)
a = p.parse_args()

db = sqlite3.connect(a.database)
src = db.execute(
    "SELECT robot_id, robot_revision, bank_id, bank_revision, sensor_layout, state_dim FROM runs "
    "WHERE status = 'finished' ORDER BY started_at_ms LIMIT 1"
).fetchone()
if src is None:
    raise SystemExit("no finished run to copy: run `flexstate demo --fast --exit` on it first")
robot, robot_rev, bank, bank_rev, layout, n = src
p_sensors = len(__import__("json").loads(layout))
fs = 1000.0
total = int(a.hours * 3600 * fs)
run_id = f"long{int(a.hours)}h{int(time.time())}"
now_ms = int(time.time() * 1000)
db.execute(
    "INSERT INTO runs (id, robot_id, robot_revision, bank_id, bank_revision, label, sample_rate_hz, "
    "sensor_layout, state_dim, reply_every, status, started_at_ms, ended_at_ms, durable_seq, samples) "
    "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, 1, 'interrupted', ?, ?, ?, ?)",
    (run_id, robot, robot_rev, bank, bank_rev, f"synthetic {a.hours} h", fs, layout, n,
     now_ms, now_ms + int(total / fs * 1000), total - 1, total),
)
sample = struct.Struct("<Qqdd" + "d" * p_sensors)
estimate = struct.Struct("<QdddddII" + "d" * n)
t0 = 1_700_000_000_000_000_000
has_overview = db.execute("SELECT 1 FROM sqlite_master WHERE name = 'chunk_overviews'").fetchone() is not None
rows_o = []
overview_head = struct.Struct("<I")
pair = struct.Struct("<dd")
rows_s, rows_e = [], []


def flush():
    db.executemany("INSERT INTO sample_chunks (run_id, first_seq, count, data, t_min_ns, t_max_ns) VALUES (?, ?, ?, ?, ?, ?)", rows_s)
    db.executemany("INSERT INTO estimate_chunks (run_id, first_seq, count, data) VALUES (?, ?, ?, ?)", rows_e)
    db.executemany("INSERT INTO chunk_overviews (run_id, first_seq, count, overview) VALUES (?, ?, ?, ?)", rows_o)
    rows_s.clear()
    rows_e.clear()
    rows_o.clear()


started = time.time()
for first in range(0, total, a.chunk):
    s_buf, e_buf = bytearray(), bytearray()
    count = min(a.chunk, total - first)
    lo = [math.inf] * (9 + p_sensors)
    hi = [-math.inf] * (9 + p_sensors)
    for k in range(first, first + count):
        t = k / fs
        phase = t % 2.0
        target = 0.2 if (t % 4.0) < 2.0 else 0.0
        ring = math.exp(-phase * 3.0) * math.sin(2 * math.pi * 20 * phase)
        acc = [ring * (3.0 + i) for i in range(p_sensors)]
        if k % 60_000 == 30_000:
            acc[-1] += 60.0
        s_buf += sample.pack(k, t0 + k * 1_000_000, target, target, *acc)
        e_buf += estimate.pack(k, target, 0.0, 0.5, 0.01, target, 3, 0, *([ring * 1e-3] * n))
        # The order of codec::signal_values: drive, setpoint, command, tip, tip velocity,
        # payload, payload ∓ spread, selected, the readings.
        for i, v in enumerate([target, target, target, target, 0.0, 0.5, 0.49, 0.51, 3.0, *acc]):
            if v < lo[i]:
                lo[i] = v
            if v > hi[i]:
                hi[i] = v
    if has_overview:
        rows_o.append((run_id, first, count, overview_head.pack(0) + b"".join(pair.pack(l, h) for l, h in zip(lo, hi))))
    rows_s.append((run_id, first, count, bytes(s_buf), t0 + first * 1_000_000, t0 + (first + count - 1) * 1_000_000))
    rows_e.append((run_id, first, count, bytes(e_buf)))
    if len(rows_s) >= 2_000:
        flush()
flush()
db.commit()
print(run_id)
print(f"{total} samples in {time.time() - started:.0f} s", file=__import__("sys").stderr)
