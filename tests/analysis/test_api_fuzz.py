"""schemathesis against the analysis API over real HTTP (uvicorn on a free loopback port, a
data dir of its own): every operation of the OpenAPI schema, a fixed number of examples each
from a fixed seed, every check schemathesis has (no 5xx, status codes, content types and
bodies as declared, invalid input refused, valid input accepted, the token enforced).

The service runs with no router at its endpoint, so `/health` and the two routes that need the
bus answer their declared 503, saying what they wait for;
jobs that valid requests start run one at a time (the others wait queued), and the service's
shutdown stops them. The store starts with one finished job of each kind, so the job lists
answer with results, each checked against its kind's declared model."""

from __future__ import annotations

import time
from pathlib import Path

import httpx
import pytest
import schemathesis
from schemathesis.config import SchemathesisConfig

from services.analysis.store import Store
from tests.analysis.conftest import served_api
from tests.helpers.results import FINISHED

TOKEN = "fuzz-token-0123456789abcdef"
SEED = 1
EXAMPLES = 10  # per operation in the fuzzing phase, beside the coverage phase's edge cases
WAITING = "waiting for"  # the bus: what /health and the routes that need one say meanwhile

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def descendants(pid: int) -> set[int]:
    """Every process below `pid` (job workers and the training workers they start)."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # it ended while we looked
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def finished_jobs(data_dir: Path) -> None:
    """One finished job of each kind in the store, so that the lists and reads the fuzzing
    calls answer with results and their shapes are checked against the schema."""
    store = Store(data_dir / "analysis.sqlite")
    for kind, result in FINISHED.items():
        job = store.create_job(kind, {"kind": kind})
        store.update_job(job, status="done", progress=1.0, result=result().model_dump(mode="json"))
    store.close()


@pytest.fixture(scope="module")
def api_schema(tmp_path_factory):
    env = {"SLR_API_TOKEN": TOKEN, "SLR_API_MAX_RUNNING_JOBS": "1"}
    data_dir = tmp_path_factory.mktemp("fuzz")
    finished_jobs(data_dir)
    with served_api(data_dir, **env) as api:
        declared = httpx.get(f"{api.url}/openapi.json").json()
        needs_bus = [
            operation["operationId"]
            for operations in declared["paths"].values()
            for operation in operations.values()
            if "503" in operation["responses"]
        ]
        config = SchemathesisConfig.from_dict(
            {
                "seed": SEED,
                "generation": {"max-examples": EXAMPLES},
                "request-timeout": 60,  # the first GET /models loads torch
                "headers": {"Authorization": f"Bearer {TOKEN}"},
                "operations": [
                    {  # their declared 503; each one's body is checked in the test below
                        "include-operation-id": needs_bus,
                        "checks": {
                            "not_a_server_error": {
                                "expected-statuses": ["2xx", "3xx", "4xx", "503"]
                            }
                        },
                    }
                ],
            }
        )
        yield schemathesis.openapi.from_url(f"{api.url}/openapi.json", config=config)
        workers = descendants(api.process.pid)
    deadline = time.monotonic() + 10  # multiprocessing's resource tracker exits after its parent
    while (left := [pid for pid in workers if alive(pid)]) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not left, f"processes left behind: {left}"


# GET /live is an endless event stream: tests/analysis/test_live.py reads it
schema = schemathesis.pytest.from_fixture("api_schema").exclude(path="/live")


@schema.parametrize()
def test_the_api_holds_to_its_schema(case):
    response = case.call_and_validate()
    if response.status_code >= 500:
        body = response.json()
        assert response.status_code == 503, body
        assert WAITING in (body.get("detail") or body.get("bus")), body
