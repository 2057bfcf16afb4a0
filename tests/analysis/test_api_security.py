"""The hardened API: the token on every state-changing route (enumerated from the app, so a new
route is covered), reads open, the body limit, CORS only when configured, names in paths and
bodies that never reach the file system unchecked, errors that always serialise, and the rule
that an API open to the network has a token."""

from __future__ import annotations

import hmac
import http.client
import time
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import quote, urlsplit

import httpx
import pytest
from fastapi.routing import iter_route_contexts
from fastapi.testclient import TestClient
from pydantic import ValidationError

from services.analysis import security
from services.analysis.app import create_app
from services.analysis.security import STATE_CHANGING, InsecureBindError, check_bind
from services.core.labels import PAPER
from services.core.settings import Settings
from services.stack.launcher import free_port, stop_process
from tests.analysis.conftest import ServedApi, analysis_process, served_api
from tests.conftest import bus_env

TOKEN = "test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
BODY_LIMIT = 4096
SECRET = b"slr-outside-the-data-dir"  # the content of every file a traversal could reach
JOB_ID, MODEL_ID = "0123456789ab", "0123456789abcdef0123"  # well-formed, and unknown
VALID_PARAMS = {"name": "paper", "job_id": JOB_ID, "dataset_id": JOB_ID, "model_id": MODEL_ID}
OUTSIDE = ("outside", "outside.h5", "outside.safetensors", "figure.png", "passwd")
# one authorised request per state-changing route, and its answer (the bus routes answer 503
# without a bus: the token check is behind them by then)
EXPECTED = {
    ("PUT", "/remappings/{name}"): 201,
    ("DELETE", "/remappings/{name}"): 204,
    ("PUT", "/pipeline/remapping"): 503,
    ("POST", "/datasets"): 503,
    ("POST", "/studies"): 202,
    ("POST", "/comparisons"): 202,
    ("POST", "/studies/{job_id}/cancel"): 200,
    ("POST", "/searches"): 202,
    ("POST", "/searches/{job_id}/cancel"): 200,
    ("POST", "/reproductions"): 202,
    ("POST", "/reproductions/{job_id}/cancel"): 200,
}


def app_routes(app) -> list[tuple[str, str, list[str]]]:
    """(method, path, path parameters) of every route the app serves."""
    found = []
    for route in iter_route_contexts(app.routes):
        dependant = getattr(route, "dependant", None)
        params = [p.name for p in dependant.path_params] if dependant is not None else []
        found += [(m, route.path, params) for m in sorted(route.methods or ()) if m != "HEAD"]
    return found


@pytest.fixture(scope="module")
def routes(tmp_path_factory) -> list[tuple[str, str, list[str]]]:
    return app_routes(create_app(Settings(data_dir=tmp_path_factory.mktemp("routes"))))


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    """A folder whose `data` is the service's data dir; beside it, files it must never read."""
    root = tmp_path_factory.mktemp("hardened")
    for name in OUTSIDE:
        (root / name).write_bytes(SECRET)
    return root


@pytest.fixture(scope="module")
def api(root) -> Iterator[ServedApi]:
    env = {"SLR_API_TOKEN": TOKEN, "SLR_API_MAX_BODY_BYTES": str(BODY_LIMIT)}
    with served_api(root / "data", **env) as served:
        yield served


def filled(path: str, **values: str) -> str:
    for name, value in (VALID_PARAMS | values).items():
        path = path.replace("{" + name + "}", value)
    return path


def raw_request(url: str, method: str, path: str) -> tuple[int, bytes]:
    """`path` sent as it is, with the token: no client normalises `..` or `%2F` on the way."""
    parts = urlsplit(url)
    connection = http.client.HTTPConnection(parts.hostname, parts.port, timeout=30)
    try:
        body = None if method == "GET" else b"{}"
        headers = AUTH | ({"Content-Type": "application/json"} if body else {})
        connection.request(method, path, body=body, headers=headers)
        response = connection.getresponse()
        return response.status, response.read()
    finally:
        connection.close()


@pytest.fixture
def api_of_its_own(tmp_path) -> Iterator[ServedApi]:
    """A service whose jobs stop when the test ends (the jobs it starts run in the meantime)."""
    with served_api(tmp_path / "data", SLR_API_TOKEN=TOKEN) as served:
        yield served


def test_every_state_changing_route_needs_the_token(api_of_its_own, routes):
    api = api_of_its_own
    changing = {(m, p) for m, p, _ in routes if m in STATE_CHANGING}
    assert changing == set(EXPECTED), "a new state-changing route needs its request here"
    refused = [
        {},
        {"Authorization": "Bearer wrong-token-0123456789"},
        {"Authorization": f"Bearer {TOKEN}x"},
        {"Authorization": f"Basic {TOKEN}"},
        {"Authorization": TOKEN},
    ]
    for method, path in sorted(changing):
        for headers in refused:
            answer = httpx.request(method, f"{api.url}{filled(path)}", headers=headers, json={})
            assert answer.status_code == 401, (method, path, headers)
            assert answer.headers["www-authenticate"].startswith("Bearer")
            assert "SLR_API_TOKEN" in answer.json()["detail"]

    answers = {}

    def send(method: str, route: str, path: str, body: dict | None = None) -> httpx.Response:
        answer = httpx.request(method, f"{api.url}{path}", headers=AUTH, json=body, timeout=30)
        answers[method, route] = answer.status_code
        return answer

    send("PUT", "/remappings/{name}", "/remappings/mine", {"mapping": PAPER.as_dict()})
    send("DELETE", "/remappings/{name}", "/remappings/mine")
    send("PUT", "/pipeline/remapping", "/pipeline/remapping", {"name": "paper"})
    send("POST", "/datasets", "/datasets", {"frames": 5})
    study = {"kind": "gradcam", "preset": "smoke"}
    send("POST", "/studies", "/studies", study)  # runs: one job at a time
    waiting = send("POST", "/comparisons", "/comparisons", {"preset": "smoke"}).json()
    assert waiting["status"] == "queued"
    queued = httpx.post(f"{api.url}/studies", headers=AUTH, json=study).json()
    cancelled = send("POST", "/studies/{job_id}/cancel", f"/studies/{queued['id']}/cancel")
    assert cancelled.json()["status"] == "cancelled"
    search = send("POST", "/searches", "/searches", {"preset": "smoke", "drive": False}).json()
    assert search["status"] == "queued"
    path = f"/searches/{search['id']}/cancel"
    assert send("POST", "/searches/{job_id}/cancel", path).json()["status"] == "cancelled"
    reproduction = send("POST", "/reproductions", "/reproductions", {"part": "paper"}).json()
    assert reproduction["status"] == "queued" and reproduction["plan"] is None
    path = f"/reproductions/{reproduction['id']}/cancel"
    assert send("POST", "/reproductions/{job_id}/cancel", path).json()["status"] == "cancelled"
    assert answers == EXPECTED
    lower = {"Authorization": f"bearer {TOKEN}"}  # the scheme is case-insensitive
    assert httpx.put(f"{api.url}/remappings/x", headers=lower, json={}).status_code == 422


def test_reads_need_no_token(api, routes):
    for method, path, _ in routes:
        if method == "GET":
            # /models loads torch; /live streams without end, so only its head is read
            with httpx.stream("GET", f"{api.url}{filled(path)}", timeout=120) as answer:
                # /health: 503 while the service waits for its router, as this one does
                expected = (200, 404, 503) if path == "/health" else (200, 404)
                assert answer.status_code in expected, (path, answer.read())


def test_the_token_is_compared_in_constant_time(tmp_path, monkeypatch):
    compared = []
    constant_time = hmac.compare_digest

    def compare_digest(a: bytes, b: bytes) -> bool:
        compared.append((a, b))
        return constant_time(a, b)

    monkeypatch.setattr(security.hmac, "compare_digest", compare_digest)
    with TestClient(create_app(Settings(data_dir=tmp_path, api_token=TOKEN))) as client:
        assert client.put("/remappings/x", headers=AUTH, json={}).status_code == 422
        wrong = {"Authorization": "Bearer no"}
        assert client.put("/remappings/x", headers=wrong).status_code == 401
    assert compared == [(TOKEN.encode(), TOKEN.encode()), (b"no", TOKEN.encode())]


def test_bodies_over_the_limit_are_413(api):
    url = f"{api.url}/studies"
    body = b'{"kind": "nope"}'
    padded = body + b" " * (BODY_LIMIT + 1 - len(body))  # Content-Length over the limit
    answer = httpx.post(url, content=padded, headers=AUTH | {"Content-Type": "application/json"})
    assert answer.status_code == 413
    assert f"over {BODY_LIMIT} bytes" in answer.json()["detail"]

    def chunks(total: int) -> Iterator[bytes]:  # no Content-Length: the body grows past it
        yield body
        for _ in range((total - len(body)) // 512):
            yield b" " * 512

    headers = AUTH | {"Content-Type": "application/json"}
    grown = httpx.post(url, content=chunks(BODY_LIMIT * 4), headers=headers)
    assert grown.request.headers["transfer-encoding"] == "chunked"
    assert grown.status_code == 413 and grown.json() == answer.json()
    within = httpx.post(url, content=chunks(BODY_LIMIT // 2), headers=headers)
    assert within.status_code == 422  # read and checked: {"kind": "nope"}


def test_cors_is_closed_unless_an_origin_is_configured(tmp_path):
    origin = "https://dashboard.example"
    preflight = {"Origin": origin, "Access-Control-Request-Method": "POST"}
    preflight["Access-Control-Request-Headers"] = "authorization, content-type"
    with TestClient(create_app(Settings(data_dir=tmp_path / "closed"))) as closed:
        answer = closed.get("/labels", headers={"Origin": origin})
        assert answer.status_code == 200
        assert not [h for h in answer.headers if h.startswith("access-control-")]
        refused = closed.options("/studies", headers=preflight)
        assert "access-control-allow-origin" not in refused.headers
    settings = Settings(data_dir=tmp_path / "open", api_cors_origins=origin)
    with TestClient(create_app(settings)) as configured:
        answer = configured.get("/labels", headers={"Origin": origin})
        assert answer.headers["access-control-allow-origin"] == origin
        allowed = configured.options("/studies", headers=preflight)
        assert allowed.status_code == 200
        assert allowed.headers["access-control-allow-origin"] == origin
        assert "POST" in allowed.headers["access-control-allow-methods"]
        assert "authorization" in allowed.headers["access-control-allow-headers"].lower()
        other = configured.get("/labels", headers={"Origin": "https://elsewhere.example"})
        assert "access-control-allow-origin" not in other.headers


def test_names_in_paths_never_reach_the_file_system(api, routes, root):
    absolute = quote(str(root / "outside"), safe="")
    payloads = [
        "../x",
        "..%2Fx",
        "..",
        "%2e%2e",
        "..%2F..%2Foutside",
        "..%2F..%2F..%2Foutside",
        "%2e%2e%2f%2e%2e%2f%2e%2e%2foutside",
        "..%5C..%5Coutside",
        "%2Fetc%2Fpasswd",
        "/etc/passwd",
        absolute,
        str(root / "outside"),
    ]
    tried = 0
    for method, path, params in routes:
        for param in params:
            for payload in payloads:
                status, body = raw_request(api.url, method, filled(path, **{param: payload}))
                assert 400 <= status < 500 and status != 401, (method, path, payload, status)
                assert SECRET not in body, (method, path, payload)
                tried += 1
    assert tried >= 10 * len(payloads)  # every route with a parameter was tried


def test_names_in_bodies_are_checked(api):
    """Every string a request body carries has a pattern or a set of values (so a new field
    is covered), and names that would leave the data dir are refused."""
    declared = httpx.get(f"{api.url}/openapi.json").json()["components"]["schemas"]
    bodies = {"StudyRequest", "ComparisonRequest", "DatasetCreate", "PipelineRemap"}

    def strings(schema: dict) -> Iterator[dict]:
        for option in schema.get("anyOf", [schema]):
            if option.get("type") == "string":
                yield option
            for nested in (option.get("additionalProperties"), option.get("items")):
                if isinstance(nested, dict):
                    yield from strings(nested)

    for name in bodies | {"RemappingCreate"}:
        for field, schema in declared[name]["properties"].items():
            for string in strings(schema):
                assert "pattern" in string or "enum" in string, (name, field)
    mapping = declared["RemappingCreate"]["properties"]["mapping"]
    assert mapping["additionalProperties"] is False

    for bad in ("../../outside", "/etc/passwd", api.url, "x/../../outside", "..", ".hidden"):
        for path, body in [
            ("/studies", {"kind": "gradcam", "dataset": bad}),
            ("/comparisons", {"dataset": bad}),
            ("/comparisons", {"remapping": bad}),
            ("/pipeline/remapping", {"name": bad}),
            *([("/datasets", {"frames": 5, "sim": bad})] if "/" in bad else []),  # a key chunk
        ]:
            method = "PUT" if path.startswith("/pipeline") else "POST"
            answer = httpx.request(method, f"{api.url}{path}", headers=AUTH, json=body)
            assert answer.status_code == 422, (path, body, answer.text)
            assert SECRET.decode() not in answer.text
    wildcard = httpx.post(f"{api.url}/datasets", headers=AUTH, json={"frames": 5, "sim": "**"})
    assert wildcard.status_code == 422  # a simulator id is one key chunk, never a wildcard


@pytest.mark.parametrize(
    "body, where",
    [
        (b'{"kind": "gradcam", "seed": 1e309}', "inf"),
        (b'{"kind": "gradcam", "seed": -1}', -1),
        (b'{"kind": "gradcam", "seed": 99999999999999999999999}', 99999999999999999999999),
        (b'{"kind": "gradcam", "seed": NaN}', "nan"),
        (b'{"kind": "gradcam", "seeds": 1e309}', "inf"),
        (b'{"kind": "gradcam", "seed": true}', True),
        (b'{"kind": "gradcam", "seed": "5"}', "5"),
    ],
)
def test_numbers_out_of_range_are_422_quoting_them(api, body, where):
    headers = AUTH | {"Content-Type": "application/json"}
    answer = httpx.post(f"{api.url}/studies", content=body, headers=headers)
    assert answer.status_code == 422, answer.text
    (issue,) = answer.json()["detail"]
    assert issue["loc"][:2] == ["body", "seed" if b'"seed"' in body else "seeds"]
    assert issue["input"] == where


def test_method_not_allowed_lists_every_method_of_the_path(api):
    answer = httpx.patch(f"{api.url}/remappings/paper", headers=AUTH)
    assert answer.status_code == 405 and answer.headers["allow"] == "DELETE, GET, PUT"


@pytest.mark.parametrize(
    "host, published, token, insecure, refused",
    [
        ("127.0.0.1", None, None, False, False),
        ("::1", None, None, False, False),
        ("localhost", None, None, False, False),
        ("0.0.0.0", None, None, False, True),
        ("::", None, None, False, True),
        ("192.168.1.5", None, None, False, True),
        ("analysis.example", None, None, False, True),
        ("0.0.0.0", None, TOKEN, False, False),
        ("0.0.0.0", None, None, True, False),
        ("0.0.0.0", "127.0.0.1", None, False, False),  # compose: published on this host only
        ("0.0.0.0", "0.0.0.0", None, False, True),  # compose with SLR_BIND=0.0.0.0
    ],
)
def test_the_bind_rule(host, published, token, insecure, refused):
    settings = Settings(
        api_host=host, api_published_host=published, api_token=token, api_insecure=insecure
    )
    if refused:
        with pytest.raises(InsecureBindError, match="SLR_API_TOKEN"):
            check_bind(settings)
    else:
        check_bind(settings)


def test_the_service_refuses_an_open_bind_without_a_token(tmp_path):
    env = bus_env("tcp/127.0.0.1:9", SLR_API_HOST="0.0.0.0", SLR_DATA_DIR=str(tmp_path))
    process = analysis_process(env | {"SLR_API_PORT": str(free_port())})
    try:
        _, stderr = process.communicate(timeout=60)
    finally:
        stop_process(process)
    assert process.returncode != 0
    assert "refusing to serve the API on 0.0.0.0" in stderr and "Traceback" not in stderr


@pytest.mark.bus
@pytest.mark.parametrize("escape", [{"SLR_API_TOKEN": TOKEN}, {"SLR_API_INSECURE": "1"}])
def test_a_token_or_insecure_lets_the_service_bind_every_address(router_endpoint, tmp_path, escape):
    port = free_port()
    env = bus_env(
        router_endpoint,
        SLR_API_HOST="0.0.0.0",
        SLR_API_PORT=str(port),
        SLR_DATA_DIR=str(tmp_path),
        **escape,
    )
    process = analysis_process(env)
    try:
        deadline = time.monotonic() + 60
        while True:
            assert process.poll() is None, process.stderr.read()
            try:
                if httpx.get(f"http://127.0.0.1:{port}/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "the service did not come up"
            time.sleep(0.3)
        changed = httpx.put(f"http://127.0.0.1:{port}/remappings/x", json={}, timeout=10)
        assert changed.status_code == (401 if "SLR_API_TOKEN" in escape else 422)
    finally:
        stop_process(process)


def test_on_the_secure_bus_a_state_change_needs_the_sets_api_token(cert_set, tmp_path):
    settings = Settings(
        **cert_set.client_settings("analysis", "tls/127.0.0.1:7447"), data_dir=tmp_path
    )
    check_bind(settings)  # loopback, with the set's token
    client = TestClient(create_app(settings))
    body = {"mapping": PAPER.as_dict()}
    refused = client.put("/remappings/mine", json=body)
    assert refused.status_code == 401 and "api-token" in refused.json()["detail"]
    token = cert_set.api_token_file.read_text().strip()
    wrong = client.put(
        "/remappings/mine", json=body, headers={"Authorization": "Bearer " + "x" * 32}
    )
    assert wrong.status_code == 401
    bearer = {"Authorization": f"Bearer {token}"}
    assert client.put("/remappings/mine", json=body, headers=bearer).status_code == 201
    assert client.get("/remappings/mine").status_code == 200  # reads stay open
    tokenless = settings.model_copy(update={"api_token": None, "api_token_file": None})
    with pytest.raises(InsecureBindError, match="without a token on the secure bus"):
        check_bind(tokenless)  # the service would not start so, even on loopback
    with pytest.raises(ValidationError, match="not both"):
        Settings(api_token=TOKEN, api_token_file=cert_set.api_token_file)


def test_token_and_origin_settings():
    assert Settings(api_token="").api_token is None  # compose passes an unset one as ""
    for weak in ("short", "a token with spaces in it", "tøken-0123456789abcdef"):
        with pytest.raises(ValidationError, match="at least 16 printable ASCII"):
            Settings(api_token=weak)
    assert "api_token" not in Settings(api_token=TOKEN).model_dump(mode="json")  # jobs get it
    origins = Settings(api_cors_origins="https://a.example, http://localhost:3000")
    assert origins.api_cors_origins == ["https://a.example", "http://localhost:3000"]
    assert Settings(api_cors_origins="").api_cors_origins == []
    for bad in ("a.example", "ftp://a.example", "https://a.example/path"):
        with pytest.raises(ValidationError, match="CORS origin"):
            Settings(api_cors_origins=bad)
