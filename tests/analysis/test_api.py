"""The REST API: TestClient for the contract, and once over real HTTP with a real router."""

import time

import httpx
import pytest
from fastapi.testclient import TestClient

from services.analysis.app import create_app
from services.core.labels import CARLA_LABELS, PAPER
from tests.analysis.conftest import served_api


def full(**changes):
    mapping = {n: n for n in CARLA_LABELS.names}
    mapping.update(changes)
    return {"mapping": mapping}


def test_labels(client):
    labels = client.get("/labels").json()
    assert [(x["id"], x["name"], tuple(x["color"])) for x in labels] == [
        (x.id, x.name, x.color) for x in CARLA_LABELS
    ]


def test_builtin_tables_always_exist(client):
    names = [t["name"] for t in client.get("/remappings").json()]
    assert names[:2] == ["identity", "paper"]
    paper = client.get("/remappings/paper").json()
    assert paper["mapping"] == PAPER.as_dict() and paper["builtin"]
    assert [t["name"] for t in paper["targets"]] == PAPER.target_labels.names
    assert client.put("/remappings/paper", json=full()).status_code == 409
    assert client.delete("/remappings/identity").status_code == 409


def test_create_replace_delete_a_table(client):
    created = client.put("/remappings/lines-as-road", json=full(RoadLines="Roads"))
    assert created.status_code == 201
    assert "RoadLines" not in [t["name"] for t in created.json()["targets"]]
    replaced = client.put("/remappings/lines-as-road", json=full(RoadLines="Roads", Poles="Fences"))
    assert replaced.status_code == 200 and replaced.json()["mapping"]["Poles"] == "Fences"
    assert client.delete("/remappings/lines-as-road").status_code == 204
    assert client.get("/remappings/lines-as-road").status_code == 404
    assert client.delete("/remappings/lines-as-road").status_code == 404


@pytest.mark.parametrize(
    "body, label",
    [
        ({"mapping": {k: v for k, v in full()["mapping"].items() if k != "Poles"}}, "Poles"),
        (full(Roads="Tarmac"), "Tarmac"),
        ({"mapping": {**full()["mapping"], "Kerbs": "Roads"}}, "Kerbs"),
    ],
)
def test_bad_tables_get_422_naming_the_label(client, body, label):
    answer = client.put("/remappings/bad", json=body)
    assert answer.status_code == 422
    detail = answer.json()["detail"]
    assert detail["label"] == label and label in detail["message"]
    assert client.get("/remappings/bad").status_code == 404  # nothing half-stored


def test_malformed_bodies_get_422(client):
    assert client.put("/remappings/x", json={"mapping": "all"}).status_code == 422
    assert client.put("/remappings/x", content=b"{not json").status_code == 422
    assert client.put("/remappings/has space", json=full()).status_code == 422


def test_tables_survive_a_restart(settings):
    with TestClient(create_app(settings)) as first:
        assert first.put("/remappings/mine", json=full(Walls="Buildings")).status_code == 201
    with TestClient(create_app(settings)) as second:
        assert second.get("/remappings/mine").json()["mapping"]["Walls"] == "Buildings"
    assert (settings.data_dir / "analysis.sqlite").exists()


def test_remapping_picture(client):
    picture = client.get("/remappings/paper/figure.png")
    assert picture.status_code == 200 and picture.content[:4] == b"\x89PNG"
    assert picture.headers["content-type"] == "image/png"
    assert client.get("/remappings/nope/figure.png").status_code == 404


def test_health_without_a_bus(client):
    health = client.get("/health").json()
    assert health["status"] == "ok" and health["bus"] == "not connected"


@pytest.mark.bus
def test_over_real_http_with_a_real_router(router_endpoint, tmp_path):
    with served_api(tmp_path, SLR_ZENOH_CONNECT=router_endpoint) as api:
        deadline = time.monotonic() + 60
        while True:
            health = httpx.get(f"{api.url}/health").json()
            if any(s["service"] == "analysis" for s in health["services"]):
                break
            assert time.monotonic() < deadline, "the analysis service did not join the bus"
            time.sleep(0.3)
        assert health["bus"] == "connected"
        assert httpx.get(f"{api.url}/docs", timeout=5).status_code == 200
        assert len(httpx.get(f"{api.url}/labels", timeout=5).json()) == 13
