#!/usr/bin/env python3
"""Measures `flexstate serve` against `flexstate echo-server` with `flexstate loadgen`, as
the README's load table does: each case back to back, the two servers alternating, the
server pinned to one core and loadgen to another (taskset), persistence on (durability
full), several rounds; prints each run and then each case's ranges and ratios.

    scripts/load_vs_echo.py [--bin target/release/flexstate] [--rounds 2] [--seconds 10]
                            [--cases 50x1,100x10,1x1,heavy] [--tls]

With `--tls`, each case also runs flexstate over TLS (a CA and a server certificate made
with openssl, loadgen trusting the CA with `--ca`), to show what TLS costs against the same echo.

With `--postgres URL` (an empty database on a PostgreSQL server the caller started, pinned to
the server core as well, e.g. `taskset -c 0 pg_ctl start`), each case also runs on two
flexstate nodes sharing that database, both pinned to the server core, half the robots
streaming through each (two loadgens at once on the client core): CPU per sample is the mean
of the two nodes' (the database's own CPU is not in it), p99 the larger.

The `heavy` case is 24 light robots plus one on a 10 000-model bank, against the same 24
light robots without it (the echo plays no part there). Nothing here is a test: the
numbers depend on the machine and its neighbours.
"""

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time

HEAVY_BANK = '{"candidates": "0.05..1.0:10000"}'


def start(cmd):
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = p.stdout.readline()
    m = re.search(r"grpc=([0-9.:]+)", line)
    if not m:
        p.kill()
        raise SystemExit(f"no address in {line!r} from {cmd}")
    http = re.search(r"http=([0-9.:]+)", line)
    return p, m.group(1), (http.group(1) if http else None)


def stop(p):
    p.send_signal(signal.SIGTERM)
    try:
        p.wait(timeout=20)
    except subprocess.TimeoutExpired:
        p.kill()


def loadgen(args, grpc, http, pid, robots, batch, heavy=False, tls=None):
    p = subprocess.Popen(loadgen_cmd(args, grpc, http, pid, robots, batch, heavy, tls),
                         stdout=subprocess.PIPE, text=True)
    out, _ = p.communicate()
    if p.returncode != 0:
        raise SystemExit(f"loadgen failed ({p.returncode})")
    return json.loads(out)


def two_nodes(args, robots, batch):
    """Two nodes on args.postgres, half the robots through each, at once."""
    nodes = []
    try:
        for k in range(2):
            nodes.append(start(["taskset", "-c", args.server_core, args.bin, "serve",
                                "--database", args.postgres, "--node-id", f"load-{k}",
                                "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0"]))
        gens = [subprocess.Popen(loadgen_cmd(args, g, h, p.pid, robots // 2, batch),
                                 stdout=subprocess.PIPE, text=True) for p, g, h in nodes]
        outs = [json.loads(g.communicate()[0]) for g in gens]
    finally:
        for p, _, _ in nodes:
            stop(p)
    a, b = (summary(o) for o in outs)
    return {"cpu_us": (a["cpu_us"] + b["cpu_us"]) / 2, "p50_ms": max(a["p50_ms"], b["p50_ms"]),
            "p99_ms": max(a["p99_ms"], b["p99_ms"]), "ack_p99_ms": max(a["ack_p99_ms"], b["ack_p99_ms"]),
            "failed": a["failed"] + b["failed"], "heavy_p99_ms": None}


def loadgen_cmd(args, grpc, http, pid, robots, batch, heavy=False, tls=None):
    scheme = "https" if tls else "http"
    cmd = ["taskset", "-c", args.client_core, args.bin, "loadgen", "--grpc", f"{scheme}://{grpc}",
           "--robots", str(robots), "--batch", str(batch), "--seconds", str(args.seconds),
           "--server-pid", str(pid)]
    if http:
        cmd += ["--http", f"{scheme}://{http}"]
    if tls:
        cmd += ["--ca", tls[2]]
    if heavy:
        cmd += ["--heavy-bank", HEAVY_BANK]
    return cmd


def serve(args, db_dir, tls=None):
    db = os.path.join(db_dir, f"load-{time.monotonic_ns()}.db")
    extra = ["--tls-cert", tls[0], "--tls-key", tls[1]] if tls else []
    return start(["taskset", "-c", args.server_core, args.bin, "serve", "--database", db,
                  "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0",
                  "--durability", "full"] + extra)


def certificates(dir):
    """A CA and a server certificate for 127.0.0.1 signed by it, made with openssl:
    (server cert, server key, CA cert). (rustls, like any WebPKI client, refuses a CA
    certificate as the server's own, so a single self-signed certificate will not do.)"""
    p = lambda name: os.path.join(dir, name)  # noqa: E731
    run = lambda *cmd: subprocess.run(cmd, check=True, capture_output=True)  # noqa: E731
    curve = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]
    run("openssl", "req", "-x509", *curve, "-days", "1", "-subj", "/CN=load CA",
        "-keyout", p("ca.key"), "-out", p("ca.pem"))
    run("openssl", "req", *curve, "-subj", "/CN=loadtest", "-keyout", p("key.pem"),
        "-out", p("server.csr"))
    with open(p("ext"), "w") as f:
        f.write("subjectAltName=IP:127.0.0.1\n")
    run("openssl", "x509", "-req", "-in", p("server.csr"), "-CA", p("ca.pem"), "-CAkey",
        p("ca.key"), "-CAcreateserial", "-days", "1", "-extfile", p("ext"), "-out", p("cert.pem"))
    return p("cert.pem"), p("key.pem"), p("ca.pem")


def echo(args):
    return start(["taskset", "-c", args.server_core, args.bin, "echo-server",
                  "--addr", "127.0.0.1:0"])


def summary(r):
    e = r["estimate_latency_us"]
    return {
        "cpu_us": r["server_cpu_us_per_sample"],
        "p50_ms": e["p50"] / 1e3,
        "p99_ms": e["p99"] / 1e3,
        "ack_p99_ms": r["ack_latency_ms"]["p99"],
        "failed": r["failed_streams"] + (1 if r.get("heavy", {}).get("failed") else 0),
        "heavy_p99_ms": r["heavy"]["estimate_latency_us"]["p99"] / 1e3 if r.get("heavy") else None,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", default="target/release/flexstate")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--cases", default="50x1,100x10,1x1,heavy")
    ap.add_argument("--server-core", default="0")
    ap.add_argument("--client-core", default="1")
    ap.add_argument("--tls", action="store_true")
    ap.add_argument("--postgres", help="also two nodes on this PostgreSQL database URL")
    args = ap.parse_args()
    if not shutil.which("taskset"):
        raise SystemExit("taskset (util-linux) is needed")
    db_dir = tempfile.mkdtemp(prefix="flexstate-load-")
    tls = certificates(db_dir) if args.tls else None
    results = {}
    try:
        for rnd in range(args.rounds):
            for case in args.cases.split(","):
                runs = []
                if case == "heavy":
                    runs = [("flexstate 24x1 + heavy", 24, 1, True, "serve"),
                            ("flexstate 24x1", 24, 1, False, "serve")]
                else:
                    robots, batch = (int(x) for x in case.split("x"))
                    runs = [(f"flexstate {case}", robots, batch, False, "serve"),
                            (f"echo {case}", robots, batch, False, "echo")]
                    if tls:
                        runs.insert(1, (f"flexstate+tls {case}", robots, batch, False, "tls"))
                    if args.postgres:
                        runs.insert(1, (f"2 nodes on postgres {case}", robots, batch, False, "pg2"))
                if rnd % 2 == 1:
                    runs.reverse()
                for name, robots, batch, heavy, kind in runs:
                    with_tls = tls if kind == "tls" else None
                    if kind == "pg2":
                        r = two_nodes(args, robots, batch)
                    else:
                        p, grpc, http = echo(args) if kind == "echo" else serve(args, db_dir, with_tls)
                        try:
                            r = summary(loadgen(args, grpc, http, p.pid, robots, batch, heavy, with_tls))
                        finally:
                            stop(p)
                    results.setdefault(name, []).append(r)
                    print(f"round {rnd + 1} {name}: {json.dumps(r)}", flush=True)
    finally:
        shutil.rmtree(db_dir, ignore_errors=True)

    def span(name, key):
        v = [r[key] for r in results.get(name, []) if r[key] is not None]
        return (min(v), max(v)) if v else None

    print("\ncase | cpu µs/sample | p99 ms | ack p99 ms | failed")
    for name in results:
        c, p, a = span(name, "cpu_us"), span(name, "p99_ms"), span(name, "ack_p99_ms")
        f = sum(r["failed"] for r in results[name])
        print(f"{name} | {c[0]:.2f}–{c[1]:.2f} | {p[0]:.3f}–{p[1]:.3f} | {a[0]:.0f}–{a[1]:.0f} | {f}")
        if results[name][0]["heavy_p99_ms"] is not None:
            h = span(name, "heavy_p99_ms")
            print(f"  (the heavy robot's own p99: {h[0]:.2f}–{h[1]:.2f} ms)")
    print("\nratios, each round's pair of runs (min–max over rounds)")
    for case in args.cases.split(","):
        if case == "heavy":
            pairs = [("flexstate 24x1 + heavy", "flexstate 24x1", "light p99 with / without heavy")]
        else:
            pairs = [(f"flexstate {case}", f"echo {case}", f"{case} flexstate / echo"),
                     (f"2 nodes on postgres {case}", f"echo {case}", f"{case} two nodes on PostgreSQL / echo"),
                     (f"flexstate+tls {case}", f"echo {case}", f"{case} flexstate over TLS / echo")]
        for a, b, label in pairs:
            for key in ("cpu_us", "p99_ms"):
                q = [x[key] / y[key] for x, y in zip(results.get(a, []), results.get(b, []))
                     if x[key] is not None and y[key]]
                if q:
                    print(f"{label} {key}: {min(q):.2f}–{max(q):.2f}")


if __name__ == "__main__":
    sys.exit(main())
