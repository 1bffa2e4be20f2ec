"""The OpenAPI document is true: every /api/v1 route is in it and vice versa, and a bounded, deterministic
schemathesis run against the app (through WSGI, no network) finds no 5xx and no undocumented response."""

from __future__ import annotations

import collections
import re
import tempfile

import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis import checks as st_checks
from schemathesis.specs.openapi import checks as oa_checks

from server.app import create_app
from server.app.openapi import document
from server.app.simphone import jpeg_bytes, multipart, noise_image

EXAMPLES_PER_OPERATION = 5  # plus the coverage phase: about 500 calls in all

_DATA = tempfile.TemporaryDirectory(prefix="vantage-schemathesis-")
APP = create_app(
    {
        "DATA_DIR": _DATA.name,
        "GUIDANCE_HZ": 1000,
        "GUIDANCE_BURST": 1000,
        "SESSIONS_PER_MINUTE": 1e6,
        "RECOMMEND_FUNCTION": "vantage_no_pipeline:run",
    }
)  # jobs end at once: HTTP only here
_client = APP.test_client()
SESSION = _client.post("/api/v1/sessions", json={"n_views": 4}).get_json()
AUTH = {"Authorization": f"Bearer {SESSION['token']}"}
_meta = {
    "world_from_cam": SESSION["plan"]["cells"][0]["ar_world_from_cam"],
    "width": 64,
    "height": 48,
    "K": [[50, 0, 32], [0, 50, 24], [0, 0, 1]],
}
VIEW = _client.post(
    f"/api/v1/sessions/{SESSION['id']}/views", headers=AUTH, data=multipart(jpeg_bytes(noise_image()), _meta)
).get_json()["id"]


@schemathesis.serializer("video/mp4", "video/quicktime", "video/webm")
def _video_body(ctx, value) -> bytes:
    """PUT .../video takes the file itself as its body: whatever schemathesis makes, sent as raw bytes."""
    from schemathesis.transport.serialization import serialize_binary

    return serialize_binary(value)


schema = schemathesis.openapi.from_wsgi("/api/v1/openapi.json", APP)


def flask_routes() -> set[tuple[str, str]]:
    out = set()
    for rule in APP.url_map.iter_rules():
        if not rule.rule.startswith("/api/v1/"):
            continue
        path = re.sub(r"<(?:[^:<>]+:)?([^<>]+)>", r"{\1}", rule.rule[len("/api/v1") :])
        for method in rule.methods - {"HEAD", "OPTIONS"}:
            out.add((method.lower(), path))
    return out


def document_routes() -> set[tuple[str, str]]:
    return {(method, path) for path, item in document()["paths"].items() for method in item}


def test_every_route_is_documented_and_every_documented_route_exists():
    flask, doc = flask_routes(), document_routes()
    assert flask - doc == set(), "routes missing from the OpenAPI document"
    assert doc - flask == set(), "documented operations that the app does not have"
    assert len(doc) >= 20


def test_document_is_valid_openapi_and_operation_ids_are_unique():
    doc = _client.get("/api/v1/openapi.json").get_json()
    assert doc["openapi"].startswith("3.") and doc == document()
    ids = [op["operationId"] for item in doc["paths"].values() for op in item.values()]
    assert len(ids) == len(set(ids))
    for item in doc["paths"].values():  # every operation that takes a path parameter declares it
        for path_op in item.values():
            for p in path_op.get("parameters", []):
                assert p["in"] == "path" and p["required"] is True
    for path in doc["paths"]:
        names = re.findall(r"{([^}]+)}", path)
        for op in doc["paths"][path].values():
            assert sorted(p["name"] for p in op.get("parameters", [])) == sorted(names)


CALLS: dict[tuple[str, str], list[int]] = collections.defaultdict(list)
CHECKS = [
    st_checks.not_a_server_error,
    oa_checks.status_code_conformance,
    oa_checks.content_type_conformance,
    oa_checks.response_schema_conformance,
]


@schema.parametrize()
@settings(
    max_examples=EXAMPLES_PER_OPERATION,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=list(HealthCheck),
)
def test_schemathesis_finds_no_server_error(case):
    if "session_id" in (case.path_parameters or {}):
        if case.method.upper() == "DELETE" and case.path == "/sessions/{session_id}":
            throwaway = _client.post("/api/v1/sessions", json={"n_views": 4}).get_json()
            case.path_parameters["session_id"] = throwaway["id"]
            headers = {"Authorization": f"Bearer {throwaway['token']}"}
        else:
            case.path_parameters["session_id"] = SESSION["id"]
            headers = AUTH
        if "view_id" in case.path_parameters and case.method.upper() == "GET":
            case.path_parameters["view_id"] = VIEW
    else:
        headers = {}
    case.headers = {**(case.headers or {}), **headers}
    response = case.call_and_validate(checks=CHECKS)
    CALLS[(case.method.upper(), case.path)].append(response.status_code)


def test_schemathesis_ran_a_bounded_but_real_number_of_examples():
    """Runs after the parametrized test (file order): about 300 calls, and the happy paths were reached."""
    total = sum(len(v) for v in CALLS.values())
    print(f"schemathesis made {total} calls over {len(CALLS)} (method, path) pairs")
    assert 200 <= total <= 800, total
    documented = {(m.upper(), p) for m, p in document_routes()}
    assert documented - {("GET", "/openapi.json")} <= set(CALLS)  # schemathesis skips the schema itself
    for op, codes in CALLS.items():  # schemathesis also tries methods the document does not list: all 405
        if op not in documented and op[0] not in ("OPTIONS", "HEAD"):  # those two Flask answers itself
            assert set(codes) == {405}, (op, codes)
    reached = {op for op, codes in CALLS.items() if any(200 <= c < 300 for c in codes)}
    # (random 16-number matrices are almost never rigid, so guidance and plan mostly see 400s here; their happy
    # paths are in test_server_api.py)
    for op in [
        ("POST", "/sessions"),
        ("GET", "/sessions/{session_id}"),
        ("GET", "/sessions/{session_id}/pair.svg"),
        ("GET", "/sessions/{session_id}/views/{view_id}/image"),
        ("DELETE", "/sessions/{session_id}"),
    ]:
        assert op in reached, (op, CALLS.get(op))


def teardown_module():
    APP.extensions["vantage"].close()
    _DATA.cleanup()
