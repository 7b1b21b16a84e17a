"""Checks that every operation in /openapi.json but the open ones refuses a request without
a token: 401 with a `Bearer` challenge, before any parameter or body is looked at.

usage: refused_without_token.py https://HOST:PORT   (FLEXSTATE_CA: the CA to trust)
"""

import json
import os
import re
import ssl
import sys
import urllib.error
import urllib.request

BASE = sys.argv[1].rstrip("/")
CONTEXT = ssl.create_default_context(cafile=os.environ.get("FLEXSTATE_CA"))
OPEN = {"/healthz", "/readyz", "/openapi.json"}
SPEC = json.load(urllib.request.urlopen(BASE + "/openapi.json", context=CONTEXT))

checked, failures = 0, []
for path, item in SPEC["paths"].items():
    for method in ("get", "put", "post", "delete"):
        if method not in item or path in OPEN:
            continue
        url = BASE + re.sub(r"\{[^}]+\}", "x", path)
        req = urllib.request.Request(url, method=method.upper(), data=b"{}" if method in ("put", "post") else None,
                                     headers={"content-type": "application/json"})
        try:
            urllib.request.urlopen(req, context=CONTEXT)
            failures.append(f"{method.upper()} {path}: answered without a token")
        except urllib.error.HTTPError as e:
            challenge = e.headers.get("WWW-Authenticate", "")
            if e.code != 401 or not challenge.startswith("Bearer"):
                failures.append(f"{method.upper()} {path}: {e.code} {challenge!r}, not 401 with a Bearer challenge")
        checked += 1
if failures:
    sys.exit("\n".join(failures))
print(f"{checked} operations refuse a request without a token (401, Bearer challenge)")
