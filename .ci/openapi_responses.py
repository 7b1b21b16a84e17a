"""Checks the server's successful REST answers against its own /openapi.json.

schemathesis (the step after this one) fuzzes every operation, but it invents ids, so the
answers about a real run, a real robot's model, placement and simulation are rarely the
2xx ones. This asks for each of them with real data (the run the Python client streamed,
the robot and bank it stored) and validates every body against the response schema the
document gives for that status, with JSON Schema 2020-12 as OpenAPI 3.1 says.

usage: openapi_responses.py http(s)://HOST:PORT
(over TLS, FLEXSTATE_CA names the CA to trust; FLEXSTATE_TOKEN is sent as the bearer token)
"""

import json
import os
import pathlib
import ssl
import sys
import tomllib
import urllib.error
import urllib.request

import jsonschema
import referencing
import referencing.jsonschema

ROOT = pathlib.Path(__file__).resolve().parent.parent
BASE = sys.argv[1].rstrip("/")
CONTEXT = (
    ssl.create_default_context(cafile=os.environ["FLEXSTATE_CA"])
    if os.environ.get("FLEXSTATE_CA")
    else None
)
AUTH = (
    {"authorization": f"Bearer {os.environ['FLEXSTATE_TOKEN']}"}
    if os.environ.get("FLEXSTATE_TOKEN")
    else {}
)
SPEC = json.load(urllib.request.urlopen(BASE + "/openapi.json", context=CONTEXT))
REGISTRY = referencing.Registry().with_resource(
    "urn:openapi",
    referencing.Resource.from_contents(SPEC, referencing.jsonschema.DRAFT202012),
)


def call(method, path, body=None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(
        BASE + path, method=method, data=data, headers={"content-type": "application/json", **AUTH}
    )
    try:
        with urllib.request.urlopen(req, timeout=120, context=CONTEXT) as r:
            return r.status, r.headers.get("content-type", ""), r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.headers.get("content-type", ""), e.read()


def check(method, path, operation, status, body=None):
    """Sends the request, expects `status` and validates the body against the document."""
    code, content_type, raw = call(method, path, body)
    if code != status:
        sys.exit(f"{method} {path}: {code}, expected {status}: {raw[:300]!r}")
    documented = SPEC["paths"][operation][method.lower()]["responses"].get(str(code))
    if documented is None:
        sys.exit(f"{method} {operation}: {code} is not documented")
    media = documented.get("content", {})
    kind = content_type.split(";")[0].strip()
    if kind not in media:
        sys.exit(f"{method} {operation} {code}: {kind} is not documented ({list(media)})")
    schema = json.loads(
        json.dumps(media[kind].get("schema", {})).replace('"#/components', '"urn:openapi#/components')
    )
    value = json.loads(raw)
    errors = list(jsonschema.Draft202012Validator(schema, registry=REGISTRY).iter_errors(value))
    if errors:
        e = errors[0]
        sys.exit(f"{method} {path} {code}: {e.message} at {list(e.absolute_path)}")
    print(f"ok  {method} {path} {code}")
    return value


runs = check("GET", "/api/v1/runs?limit=5", "/api/v1/runs", 200)
if not runs["items"]:
    sys.exit("no run stored: run the Python client first")
run = runs["items"][0]["id"]
r = f"/api/v1/runs/{run}"
check("GET", r, "/api/v1/runs/{id}", 200)
check("GET", r + "/samples?every=100", "/api/v1/runs/{id}/samples", 200)
check("GET", r + "/estimates?from_seq=10&to_seq=20", "/api/v1/runs/{id}/estimates", 200)
check("GET", r + "/events", "/api/v1/runs/{id}/events", 200)
check("GET", r + "/cycles", "/api/v1/runs/{id}/cycles", 200)
check("GET", f"/api/v1/runs/compare?a={run}&b={run}", "/api/v1/runs/compare", 200)
check("GET", r + "/series?width=300", "/api/v1/runs/{id}/series", 200)
check("GET", r + "/series?from_seq=10&to_seq=20", "/api/v1/runs/{id}/series", 200)
check("GET", r + "/series?width=0", "/api/v1/runs/{id}/series", 422)
check("GET", "/api/v1/robots", "/api/v1/robots", 200)
check("GET", "/api/v1/banks", "/api/v1/banks", 200)
check("GET", "/api/v1/robots/flashman-table10", "/api/v1/robots/{id}", 200)
check("GET", "/api/v1/banks/table13-payload", "/api/v1/banks/{id}", 200)
robot = tomllib.loads((ROOT / "examples/flashman-table10.toml").read_text())
check("POST", "/api/v1/robots?id=conformance", "/api/v1/robots", 201, robot)
check("GET", "/api/v1/robots/conformance/model?sample_rate_hz=1000", "/api/v1/robots/{id}/model", 200)
check(
    "POST",
    "/api/v1/robots/conformance/placement",
    "/api/v1/robots/{id}/placement",
    200,
    {"fitness": "robust-quality", "payloads": "0.1..0.5:3", "generations": 5, "sweep_points": 11},
)
check("GET", "/api/v1/robots/conformance/along-link?points=11", "/api/v1/robots/{id}/along-link", 200)
check("GET", "/api/v1/banks/table13-payload/design?robot=conformance", "/api/v1/banks/{id}/design", 200)
scenario = tomllib.loads((ROOT / "examples/scenarios/bank-payload.toml").read_text())
scenario["robot"] = "conformance"
check("POST", "/api/v1/simulations", "/api/v1/simulations", 200, scenario)
check("GET", "/api/v1/runs/nope", "/api/v1/runs/{id}", 404)
check("GET", r + "/samples?every=0", "/api/v1/runs/{id}/samples", 422)
check("GET", "/readyz", "/readyz", 200)
check("GET", "/healthz", "/healthz", 200)
