"""The greedy label-set search on planted data: steering depends on RoadLines and Vehicles
only, so the search merges every other label away first and keeps those two apart to the end;
any step's table is a remapping the API takes; a search run again into the folder of an
interrupted one goes on after its last finished step."""

import dataclasses
import json

import pytest
from fastapi.testclient import TestClient

from services.analysis.app import create_app
from services.core.labels import CARLA_LABELS, RemappingTable
from services.core.settings import Settings
from services.studies import presets, search
from services.studies.data import Caches
from services.studies.requests import SearchRequest
from services.studies.results import StepRecord
from services.studies.search import run_search
from tests.helpers.planted import STEERING_LABELS
from tests.helpers.results import search_result

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]
# passes the planted net needs to converge, so that the search's ranking reflects the planted
# dependency (it holds on planted data seeds 1, 2 and 3)
SEARCH_EPOCHS = 20


@pytest.fixture
def planted_preset(monkeypatch):
    smoke = dataclasses.replace(presets.PRESETS["smoke"], study_epochs=SEARCH_EPOCHS)
    monkeypatch.setitem(presets.PRESETS, "smoke", smoke)


def sources_of(step: StepRecord, target: str) -> set[str]:
    return {source for source, into in step.mapping.items() if into == target}


class Interrupted(Exception):
    pass


@pytest.mark.xdist_group("training")
def test_search_keeps_the_steering_labels_apart_to_the_end_and_goes_on_where_it_stopped(
    planted, planted_preset, tmp_path, monkeypatch
):
    data, data_dir = planted
    caches = Caches.of(data_dir)
    request = SearchRequest(seed=1, top_k=2, drive=False)

    def stop_at_step_3(p: float, message: str) -> None:
        if message.startswith("step 3 of"):
            raise Interrupted

    with pytest.raises(Interrupted):
        run_search(request, data, tmp_path / "search", stop_at_step_3, caches)

    # run again into the same folder, it ranks only the steps it has not finished
    ranked, said = [], []
    rank = search.merge_candidates
    monkeypatch.setattr(
        search, "merge_candidates", lambda *a, **k: ranked.append(1) or rank(*a, **k)
    )
    result = run_search(request, data, tmp_path / "search", lambda p, m: said.append(m), caches)
    steps_total = len(CARLA_LABELS) - 2
    assert (
        f"resuming after step 2 of {steps_total} from {tmp_path / 'search' / 'path.json'}" in said
    )
    assert len(ranked) == steps_total - 2

    steps = result.steps
    assert [s.classes for s in steps] == list(range(len(CARLA_LABELS), 1, -1))
    for step in steps:
        classes = {step.mapping[label] for label in STEERING_LABELS}
        assert len(classes) == 2, step.mapping  # never folded into one another
        if step.classes >= 3:  # nothing else folded into them, nor they into anything
            for label in STEERING_LABELS:
                assert sources_of(step, label) == {label}, (step.classes, step.mapping)
        assert step.test_mse_ci[0] <= step.test_mse <= step.test_mse_ci[1]
        assert set(step.dead_seeds) <= set(result.seeds)
    for step in steps[1:]:
        assert step.candidates is not None and step.candidates_ranked is not None
        assert len(step.candidates) == 2 and step.candidates_ranked >= 2
        predicted = [c.predicted_increase for c in step.candidates]
        assert predicted == sorted(predicted)
        assert step.ranking_s is not None and step.ranking_s > 0
        assert step.training_s is not None and step.training_s > 0
    assert result.chosen >= 3  # two classes lose one steering label's width
    assert result.paper.classes == len(
        RemappingTable.from_mapping("p", result.paper.mapping).target_labels
    )
    assert (tmp_path / "search" / "figure.png").read_bytes()[:4] == b"\x89PNG"

    # every step's table is a remapping the API takes as it is
    with TestClient(create_app(Settings(data_dir=tmp_path / "api"))) as client:
        for step in steps:
            name = f"search-{step.classes}"
            put = client.put(f"/remappings/{name}", json={"mapping": step.mapping})
            assert put.status_code == 201, put.text
            assert put.json()["mapping"] == step.mapping
            assert [t["name"] for t in put.json()["targets"]] == step.targets


def test_a_record_of_another_search_or_an_unreadable_one_starts_over_and_says_why(tmp_path):
    record = tmp_path / "path.json"
    key = {"models": ["a", "b"], "top_k": 2, "ranking_code": "c"}
    first = StepRecord.model_validate(search_result().steps[0].model_dump(exclude={"dead_seeds"}))
    steps = [first, first.model_copy(update={"classes": 12})]
    assert search.recorded_steps(record, key) == ([], None)  # none yet
    recorded = [step.model_dump(mode="json") for step in steps]
    record.write_text(json.dumps({"key": key, "steps": recorded}))
    assert search.recorded_steps(record, key) == (steps, None)
    assert search.recorded_steps(record, key | {"top_k": 3}) == (
        [],
        "it was recorded for another number of merges trained a step",
    )
    # models trained on another device (a GPU cluster's after a CPU run) have other ids
    assert search.recorded_steps(record, key | {"models": ["a", "x"]}) == (
        [],
        "it was recorded for other all-label models (another dataset, seeds, training code "
        "or device)",
    )
    record.write_text('{"key": ')  # cut short
    assert search.recorded_steps(record, key) == ([], "it is unreadable")
    record.write_text("[1, 2]")
    assert search.recorded_steps(record, key) == ([], "it is unreadable")
    record.write_text(json.dumps({"key": key, "steps": [{"classes": 13}]}))  # an older shape
    assert search.recorded_steps(record, key) == (
        [],
        "its steps are in a shape this version does not read",
    )
