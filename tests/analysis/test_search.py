"""The greedy label-set search on planted data: steering depends on RoadLines and Vehicles
only, so the search merges every other label away first and keeps those two apart to the end;
any step's table is a remapping the API takes."""

import dataclasses

import pytest
from fastapi.testclient import TestClient

from services.analysis import presets
from services.analysis.api import SearchRequest
from services.analysis.app import create_app
from services.analysis.search import run_search
from services.core.labels import CARLA_LABELS, RemappingTable
from services.core.settings import Settings
from tests.helpers.planted import STEERING_LABELS

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]


@pytest.fixture
def planted_preset(monkeypatch):
    smoke = dataclasses.replace(presets.PRESETS["smoke"], study_epochs=12)
    monkeypatch.setitem(presets.PRESETS, "smoke", smoke)


def sources_of(step: dict, target: str) -> set[str]:
    return {source for source, into in step["mapping"].items() if into == target}


def test_search_keeps_the_steering_labels_apart_to_the_end(planted, planted_preset, tmp_path):
    data, data_dir = planted
    result = run_search(
        SearchRequest(seed=1, top_k=2, drive=False),
        data,
        tmp_path / "search",
        lambda p, m: None,
        data_dir,
    )
    steps = result["steps"]
    assert [s["classes"] for s in steps] == list(range(len(CARLA_LABELS), 1, -1))
    for step in steps:
        classes = {step["mapping"][label] for label in STEERING_LABELS}
        assert len(classes) == 2, step["mapping"]  # never folded into one another
        if step["classes"] >= 3:  # nothing else folded into them, nor they into anything
            for label in STEERING_LABELS:
                assert sources_of(step, label) == {label}, (step["classes"], step["mapping"])
        assert step["test_mse_ci"][0] <= step["test_mse"] <= step["test_mse_ci"][1]
    for step in steps[1:]:
        assert len(step["candidates"]) == 2 and step["candidates_ranked"] >= 2
        predicted = [c["predicted_increase"] for c in step["candidates"]]
        assert predicted == sorted(predicted)
    assert result["chosen"] >= 3  # two classes lose one steering label's width
    assert result["paper"]["classes"] == len(
        RemappingTable.from_mapping("p", result["paper"]["mapping"]).target_labels
    )
    assert (tmp_path / "search" / "figure.png").read_bytes()[:4] == b"\x89PNG"

    # every step's table is a remapping the API takes as it is
    with TestClient(create_app(Settings(data_dir=tmp_path / "api"))) as client:
        for step in steps:
            name = f"search-{step['classes']}"
            put = client.put(f"/remappings/{name}", json={"mapping": step["mapping"]})
            assert put.status_code == 201, put.text
            assert put.json()["mapping"] == step["mapping"]
            assert [t["name"] for t in put.json()["targets"]] == step["targets"]


def test_ranking_the_merges_says_which_class_it_folds_into():
    from types import SimpleNamespace

    import numpy as np
    import torch

    from services.analysis.search import merge_candidates
    from services.core.labels import PAPER
    from services.models.steering_cnn import SteeringCNN, SteeringCNNConfig

    torch.manual_seed(0)
    classes = PAPER.target_labels.names
    model = SteeringCNN(SteeringCNNConfig.semantic(len(classes)))
    rng = np.random.default_rng(0)
    val = SimpleNamespace(semantic=rng.integers(0, 13, (4, 88, 200)), steer=rng.uniform(-1, 1, 4))
    said = []
    candidates = merge_candidates(
        [SimpleNamespace(model=model)], PAPER, val, lambda p, m: said.append((p, m))
    )
    assert said == [(k / len(classes), f"merges into {c}") for k, c in enumerate(classes)]
    assert len(candidates) == len(classes) * (len(classes) - 1)
    increases = [c["predicted_increase"] for c in candidates]
    assert increases == sorted(increases)
