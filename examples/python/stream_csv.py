#!/usr/bin/env python3
"""Stream a recorded run (CSV) to flexstate over gRPC and print the estimates.

A cell controller in a dozen lines of grpcio: the stubs are generated from
proto/flexstate/v1/estimation.proto at start-up (grpcio-tools bundles protoc), the robot
and bank are stored over REST if they are not there yet, and the samples go out in
batches; the script prints every 250th estimate, the acknowledgements and the summary.

    pip install grpcio grpcio-tools
    flexstate serve &
    python3 examples/python/stream_csv.py examples/python/recorded-run.csv

On a cell network (README, "Deploying on a cell network") the server speaks TLS and wants a
token or a client certificate it knows:

    python3 examples/python/stream_csv.py run.csv --grpc plant-host:50051 \
        --http https://plant-host:8080 --ca ca.pem --token "$FLEXSTATE_TOKEN"
    python3 examples/python/stream_csv.py run.csv --grpc plant-host:50051 \
        --http https://plant-host:8080 --ca ca.pem --cert cell-3.pem --key cell-3.key

(storing the robot and bank needs an admin; with an operator's token or certificate they
must exist already).

CSV columns: seq, t_ns, drive_position_m, setpoint_m (may be empty), then one
acc_<sensor>_m_s2 column per accelerometer in the robot's sensor order and, for a chain
robot, one joint_<k>_angle_rad column per joint from the cart outward (the layout of
GET /api/v1/runs/{id}/export.csv; its estimate columns are ignored). Another robot and
bank than FLASHMan's:

    python3 examples/python/stream_csv.py arm-run.csv --robot examples/chain/two-link.toml \
        --bank '{"candidates": "0.1..0.4:7", "poses_deg": "0..150:11"}' --bank-id arm-poses
"""

import argparse
import csv
import json
import os
import pathlib
import re
import ssl
import sys
import tempfile
import tomllib
import urllib.error
import urllib.request

import grpc
from grpc_tools import protoc

ROOT = pathlib.Path(__file__).resolve().parents[2]


def load_stubs():
    out = tempfile.mkdtemp(prefix="flexstate-stubs-")
    proto_dir = ROOT / "proto"
    rc = protoc.main(
        [
            "protoc",
            f"-I{proto_dir}",
            f"--python_out={out}",
            f"--grpc_python_out={out}",
            str(proto_dir / "flexstate/v1/estimation.proto"),
        ]
    )
    if rc != 0:
        sys.exit(f"protoc failed ({rc})")
    sys.path.insert(0, out)
    from flexstate.v1 import estimation_pb2, estimation_pb2_grpc  # noqa: E402

    return estimation_pb2, estimation_pb2_grpc


class Access:
    """How this client reaches the server: TLS (a CA to trust, a client certificate) and a
    token, for both REST and gRPC."""

    def __init__(self, args):
        self.token = args.token
        self.tls = args.ca is not None
        self.context = None
        if self.tls:
            self.context = ssl.create_default_context(cafile=args.ca)
            if args.cert:
                self.context.load_cert_chain(args.cert, args.key)
        self.args = args

    def headers(self, extra=None):
        h = dict(extra or {})
        if self.token:
            h["authorization"] = f"Bearer {self.token}"
        return h

    def open(self, req):
        return urllib.request.urlopen(req, context=self.context)

    def channel(self, target):
        if not self.tls:
            return grpc.insecure_channel(target)
        read = lambda p: pathlib.Path(p).read_bytes() if p else None  # noqa: E731
        creds = grpc.ssl_channel_credentials(
            root_certificates=read(self.args.ca),
            private_key=read(self.args.key),
            certificate_chain=read(self.args.cert),
        )
        return grpc.secure_channel(target, creds)

    def metadata(self):
        return [("authorization", f"Bearer {self.token}")] if self.token else []


def ensure(access, http, kind, ident, body):
    """Stores a configuration unless it is there (a reader may check; storing needs an admin)."""
    try:
        access.open(urllib.request.Request(f"{http}/api/v1/{kind}/{ident}", headers=access.headers()))
        return
    except urllib.error.HTTPError as e:
        if e.code != 404:
            sys.exit(f"GET {kind}/{ident}: {e.code} {e.read().decode()}")
    req = urllib.request.Request(
        f"{http}/api/v1/{kind}?id={ident}",
        data=json.dumps(body).encode(),
        headers=access.headers({"content-type": "application/json"}),
        method="POST",
    )
    try:
        access.open(req)
    except urllib.error.HTTPError as e:
        if e.code != 409:  # 409: made meanwhile
            sys.exit(f"POST {kind}: {e.code} {e.read().decode()}")


# FLASHMan's Table 13 bank: the state-difference scores of §6.2.
TABLE13_BANK = {
    "candidates": "0.35..0.55:5",
    "scoring": "state_difference",
    "weight_sharpness": 1e-4,
}
ACC = re.compile(r"acc_(.+)_m_s2")
JOINT = re.compile(r"joint_\d+_angle_rad")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("csv")
    ap.add_argument("--grpc", default="127.0.0.1:50051")
    ap.add_argument("--http", default="http://127.0.0.1:8080")
    ap.add_argument("--batch", type=int, default=20)
    ap.add_argument("--robot", default=str(ROOT / "examples/flashman-table10.toml"),
                    help="robot file (TOML) to store and run (default FLASHMan, Table 10)")
    ap.add_argument("--robot-id", help="its id on the server (default: the file's stem)")
    ap.add_argument("--bank", default=json.dumps(TABLE13_BANK),
                    help="bank configuration (JSON) to store and run")
    ap.add_argument("--bank-id", default="table13-payload")
    ap.add_argument("--ca", help="CA certificate (PEM) to trust: the server speaks TLS")
    ap.add_argument("--cert", help="client certificate (PEM) for mutual TLS")
    ap.add_argument("--key", help="the client certificate's key (PEM)")
    ap.add_argument("--token", default=os.environ.get("FLEXSTATE_TOKEN"),
                    help="API token (default: $FLEXSTATE_TOKEN)")
    args = ap.parse_args()
    if (args.cert is None) != (args.key is None):
        sys.exit("--cert and --key go together")
    if args.cert and not args.ca:
        sys.exit("--cert needs --ca (client certificates are sent over TLS)")
    access = Access(args)

    pb, rpc = load_stubs()
    robot_path = pathlib.Path(args.robot)
    robot_id = args.robot_id or robot_path.stem
    ensure(access, args.http, "robots", robot_id, tomllib.loads(robot_path.read_text()))
    ensure(access, args.http, "banks", args.bank_id, json.loads(args.bank))

    with open(args.csv, newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        acc = [(i, m.group(1)) for i, h in enumerate(header) if (m := ACC.fullmatch(h))]
        joints = [i for i, h in enumerate(header) if JOINT.fullmatch(h)]
        sensors = [name for _, name in acc]
        rows = list(reader)

    def frames():
        yield pb.ClientFrame(
            start=pb.Start(
                robot_id=robot_id,
                bank_id=args.bank_id,
                sample_rate_hz=1000.0,
                sensor_layout=sensors,
                label="python example",
                reply_every=1,
            )
        )
        for i in range(0, len(rows), args.batch):
            batch = []
            for r in rows[i : i + args.batch]:
                s = pb.Sample(
                    seq=int(r[0]),
                    t_ns=int(r[1]),
                    drive_position_m=float(r[2]),
                    accelerations_m_s2=[float(r[i]) for i, _ in acc],
                    joint_angles_rad=[float(r[i]) for i in joints],
                )
                if r[3] != "":
                    s.setpoint_m = float(r[3])
                batch.append(s)
            yield pb.ClientFrame(samples=pb.Samples(first_seq=batch[0].seq, samples=batch))
        yield pb.ClientFrame(finish=pb.Finish())

    stub = rpc.EstimationServiceStub(access.channel(args.grpc))
    estimates, last_ack, summary = 0, None, None
    try:
        for frame in stub.Run(frames(), metadata=access.metadata()):
            kind = frame.WhichOneof("frame")
            if kind == "started":
                print(f"run {frame.started.run_id}: {frame.started.models} models, "
                      f"state {list(frame.started.state_names)}")
            elif kind == "estimates":
                for e in frame.estimates.estimates:
                    estimates += 1
                    if e.seq % 250 == 0:
                        print(f"seq {e.seq:5d}  tip {e.tip_position_m:+.5f} m  "
                              f"payload {e.payload_kg:.3f} kg  command {e.command_m:+.5f} m")
            elif kind == "ack":
                last_ack = frame.ack.durable_up_to_seq
            elif kind == "finished":
                summary = frame.finished.summary
    except grpc.RpcError as e:
        sys.exit(f"stream failed: {e.code().name}: {e.details()}")
    if summary is None:
        sys.exit("no summary")
    print(f"{estimates} estimates; durable up to seq {last_ack}; "
          f"summary: {summary.samples} samples, {summary.moves} moves, "
          f"final payload {summary.final_payload_kg:.3f} kg")
    if estimates != len(rows) or last_ack != int(rows[-1][0]) or summary.samples != len(rows):
        sys.exit("the server did not answer and acknowledge every sample")


if __name__ == "__main__":
    main()
