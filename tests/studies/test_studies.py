"""Studies as jobs over REST: 202 at once, progress, a ranked result and its figure, stored in
SQLite; cancellation; jobs that were running when the service stopped read `interrupted`."""

import time

import pytest
from fastapi.testclient import TestClient

from services.analysis.app import create_app
from services.analysis.jobs import JobRunner
from services.analysis.store import Store
from services.core.labels import CARLA_LABELS
from services.studies.requests import StudyRequest
from tests.helpers.results import gradcam_result, retrain_result, search_result

pytestmark = pytest.mark.timeout(900)  # end to end, on a busy machine


def wait_done(client, job_id, timeout_s=240):
    deadline = time.monotonic() + timeout_s
    seen, progress = set(), 0.0
    while time.monotonic() < deadline:
        job = client.get(f"/studies/{job_id}").json()
        seen.add(job["status"])
        assert job["progress"] >= progress, "the progress went back"
        progress = job["progress"]
        if job["status"] in ("done", "failed", "cancelled", "interrupted"):
            return job, seen
        time.sleep(0.5)
    raise AssertionError(f"study {job_id} did not finish: {job}")


@pytest.mark.slow
@pytest.mark.parametrize("perturbation", ["zero", "camouflage"])
def test_label_removal_study_end_to_end(shared_cache_client, perturbation):
    client = shared_cache_client
    answer = client.post(
        "/studies", json={"kind": "label_removal", "preset": "smoke", "perturbation": perturbation}
    )
    assert answer.status_code == 202
    job = answer.json()
    assert job["status"] in ("queued", "running") and job["kind"] == "label_removal"
    assert client.get(f"/studies/{job['id']}/figure.png").status_code == 404  # not yet
    job, _ = wait_done(client, job["id"])
    assert job["status"] == "done", job["message"]
    result = job["result"]
    assert result["perturbation"] == perturbation
    assert result["seeds"] == [0] and result["split"] == "test" and len(result["models"]) == 1
    assert set(result["dead_seeds"]) <= {0}
    increases = [r["increase"] for r in result["labels"]]
    assert increases == sorted(increases, reverse=True)
    assert [r["rank"] for r in result["labels"]] == list(range(1, len(CARLA_LABELS) + 1))
    assert {r["label"] for r in result["labels"]} == set(CARLA_LABELS.names)
    for row in result["labels"]:
        lo, hi = row["increase_ci"]
        assert lo <= row["increase"] <= hi and row["important"] == (lo > 0)
    models = {m["id"] for m in client.get("/models").json()}
    assert set(result["models"]) <= models
    figure = client.get(f"/studies/{job['id']}/figure.png")
    assert figure.status_code == 200 and figure.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert job["id"] in [j["id"] for j in client.get("/studies").json()]


@pytest.mark.slow
def test_gradcam_study_ranks_labels_by_heat(shared_cache_client):
    client = shared_cache_client
    job = client.post("/studies", json={"kind": "gradcam", "preset": "smoke"}).json()
    job, _ = wait_done(client, job["id"])
    assert job["status"] == "done", job["message"]
    result = job["result"]
    shares = [r["share"] for r in result["labels"]]
    assert shares == sorted(shares, reverse=True)
    assert sum(shares) == pytest.approx(1.0, abs=1e-6)
    assert all(r["share_ci"][0] <= r["share"] <= r["share_ci"][1] for r in result["labels"])
    empty = result["empty_maps"]
    assert 0 <= empty["magnitude"] <= empty["frames"] and empty["frames"] > 0
    sanity = result["sanity_check"]  # the verdict follows its rule
    assert sanity["passes"] == (sanity["frames"] > 0 and sanity["spearman"] < 0.5)
    assert {p["why"] for p in result["panels"]} <= {
        "left turn",
        "straight",
        "right turn",
        "vehicle ahead",
    }
    assert client.get(f"/studies/{job['id']}/figure.png").status_code == 200


@pytest.mark.parametrize(
    "body, code",
    [
        ({"kind": "saliency"}, 422),
        ({"kind": "label_removal", "preset": "huge"}, 422),
        ({"kind": "label_removal", "perturbation": "blur"}, 422),
        (
            {
                "kind": "label_removal",
                "perturbation": "camouflage",
                "camouflage": {"RoadLines": "Tarmac"},
            },
            422,
        ),
        ({"kind": "label_removal", "dataset": "no-such-dataset"}, 404),
    ],
)
def test_bad_study_requests(client, body, code):
    assert client.post("/studies", json=body).status_code == code


def test_unknown_ids_are_404_and_malformed_ones_422(client):
    unknown = "0123456789ab"
    assert client.get(f"/studies/{unknown}").json()["detail"] == f"no study with id {unknown!r}"
    assert client.get(f"/studies/{unknown}/figure.png").status_code == 404
    assert client.post(f"/studies/{unknown}/cancel").status_code == 404
    for path in ("/studies/nope", "/studies/nope/figure.png"):
        (issue,) = client.get(path).json()["detail"]
        assert issue["loc"] == ["path", "job_id"] and issue["input"] == "nope"
    assert client.post("/studies/nope/cancel").status_code == 422


def test_a_running_study_can_be_cancelled(client):
    job = client.post("/studies", json={"kind": "label_removal", "preset": "default"}).json()
    cancelled = client.post(f"/studies/{job['id']}/cancel")
    assert cancelled.status_code == 200 and cancelled.json()["status"] == "cancelled"
    assert client.post(f"/studies/{job['id']}/cancel").status_code == 409


RESULTS = {"gradcam": gradcam_result, "retrain": retrain_result, "search": search_result}


@pytest.mark.parametrize(
    ("kind", "route"),
    [("gradcam", "studies"), ("retrain", "studies"), ("search", "searches")],
)
def test_results_survive_a_restart_and_running_jobs_read_interrupted(settings, kind, route):
    store = Store(settings.data_dir / "analysis.sqlite")
    finished = store.create_job(kind, {"kind": kind})
    stored = RESULTS[kind]().model_dump(mode="json")
    store.update_job(finished, status="done", progress=1.0, result=stored)
    running = store.create_job(kind, {"kind": kind})
    store.update_job(running, status="running", progress=0.4)
    queued = store.create_job(kind, {"kind": kind})
    store.close()
    with TestClient(create_app(settings)) as client:
        assert client.get(f"/{route}/{finished}").json()["result"] == stored
        job = client.get(f"/{route}/{running}").json()
        assert job["status"] == "interrupted" and job["progress"] == 0.4
        assert client.get(f"/{route}/{queued}").json()["status"] == "interrupted"
        listed = {j["id"]: j["status"] for j in client.get(f"/{route}").json()}
        assert listed == {finished: "done", running: "interrupted", queued: "interrupted"}


def test_a_stored_result_of_an_older_shape_reads_as_null_and_the_message_says_why(settings):
    store = Store(settings.data_dir / "analysis.sqlite")
    old = store.create_job("retrain", {"kind": "retrain"})
    store.update_job(
        old, status="done", progress=1.0, message="done", result={"baseline_mse": 0.01}
    )
    store.close()
    with TestClient(create_app(settings)) as client:
        job = client.get(f"/studies/{old}").json()
        assert job["status"] == "done" and job["result"] is None
        assert "does not read as a retrain result" in job["message"]
        assert job["message"].endswith("the job said: done")
        assert [j["id"] for j in client.get("/studies").json()] == [old]


@pytest.mark.parametrize(
    "body",
    [
        {"tolerance": 0},
        {"tolerance": 1.5},
        {"tolerance": "5%"},
        {"top_k": 0},
        {"top_k": 21},
        {"top_k": 2.5},
        {"preset": "huge"},
        {"seeds": 0},
        {"dataset": "../etc"},
        {"surprise": 1},
    ],
)
def test_a_bad_search_request_is_refused_naming_the_field(client, body):
    answer = client.post("/searches", json=body)
    assert answer.status_code == 422, answer.text
    assert client.get("/searches").json() == []  # nothing was started


def test_a_search_on_a_dataset_that_is_not_there_is_404(client):
    answer = client.post("/searches", json={"dataset": "nosuchdata"})
    assert answer.status_code == 404 and "nosuchdata" in answer.json()["detail"]


def test_a_search_starts_at_once_says_its_cost_and_can_be_cancelled(client):
    job = client.post("/searches", json={"preset": "smoke", "drive": False}).json()
    assert job["kind"] == "search" and job["status"] in ("queued", "running")
    assert job["request"]["top_k"] is None and job["request"]["tolerance"] == 0.05
    deadline = time.monotonic() + 120
    while "steering CNNs" not in (
        message := client.get(f"/searches/{job['id']}").json()["message"]
    ):
        assert time.monotonic() < deadline, message
        time.sleep(0.05)  # the cost is the message only until the first step starts
    assert (
        "up to 13 steering CNNs (11 steps x 1 merges x 1 seeds" in message
        and "min of training" in message
    )
    cancelled = client.post(f"/searches/{job['id']}/cancel")
    assert cancelled.status_code == 200 and cancelled.json()["status"] == "cancelled"
    assert client.post(f"/searches/{job['id']}/cancel").status_code == 409
    assert client.get(f"/searches/{job['id']}/figure.png").status_code == 404
    assert client.get(f"/studies/{job['id']}").status_code == 404  # a search is no study


def test_a_retrain_study_starts_and_can_be_cancelled(client):
    job = client.post("/studies", json={"kind": "retrain", "preset": "default"}).json()
    assert job["kind"] == "retrain" and job["request"]["perturbation"] == "zero"
    cancelled = client.post(f"/studies/{job['id']}/cancel")
    assert cancelled.status_code == 200 and cancelled.json()["status"] == "cancelled"


@pytest.mark.slow
@pytest.mark.bus
def test_table_two_comparison_end_to_end(shared_cache_client):
    client = shared_cache_client
    answer = client.post("/comparisons", json={"remapping": "paper", "preset": "smoke"})
    assert answer.status_code == 202
    job_id = answer.json()["id"]
    deadline = time.monotonic() + 420
    while True:
        job = client.get(f"/comparisons/{job_id}").json()
        if job["status"] in ("done", "failed"):
            break
        assert time.monotonic() < deadline, job
        time.sleep(1.0)
    assert job["status"] == "done", job["message"]
    rows = {row["model"]: row for row in job["result"]["rows"]}
    assert set(rows) == {"all_labels", "remapped"}
    for row in rows.values():
        assert all(row[k] is not None for k in ("train_mse", "val_mse", "test_mse"))
        assert 0 < row["pixel_accuracy"] <= 1 and row["closed_loop"]["distance_km"] >= 0.03
    assert rows["remapped"]["remapping"] == "paper"
    differences = {d["metric"]: d for d in job["result"]["differences"]}
    assert set(differences) >= {"test_mse", "time_in_lane"}
    test = differences["test_mse"]  # paired by frame: an interval even from one seed
    remapped, all_labels = rows["remapped"]["test_mse"], rows["all_labels"]["test_mse"]
    # the mean of per-frame differences and the difference of means, both summed in float32:
    # they agree to float32's precision of the MSEs, not of their (smaller) difference
    assert test["difference"] == pytest.approx(
        remapped - all_labels, rel=0, abs=1e-5 * max(remapped, all_labels)
    )
    assert test["ci"][0] <= test["difference"] <= test["ci"][1] and test["verdict"]
    assert differences["time_in_lane"]["ci"] is None  # one seed: no interval
    assert client.get(f"/comparisons/{job_id}/figure.png").status_code == 200


def test_comparison_requests_are_checked(client):
    assert client.post("/comparisons", json={"remapping": "nope"}).status_code == 404
    assert client.post("/comparisons", json={"seeds": 0}).status_code == 422
    assert client.get("/comparisons/0123456789ab").status_code == 404
    assert client.get("/comparisons/nope").status_code == 422


def test_a_stored_dataset_without_the_split_measured_on_is_refused(client, settings):
    from services.analysis.jobs import dataset_path
    from services.core.collect_spec import CollectSpec
    from services.core.datasets import DatasetWriter
    from services.simulator.collect import collect

    path = dataset_path(settings.data_dir, "town01only")
    path.parent.mkdir(parents=True, exist_ok=True)
    spec = CollectSpec(frames=20, seed=0, town="Town01", episode_frames=10)
    with DatasetWriter(path, spec.render_camera, seed=0, paint=spec.paint) as writer:
        collect(spec, lambda f, e: writer.append_frame(f, e, "train" if e == 0 else "val"))
    answer = client.post("/studies", json={"kind": "gradcam", "dataset": "town01only"})
    assert answer.status_code == 422 and "no 'test' split" in answer.json()["detail"]
    assert client.post("/comparisons", json={"dataset": "town01only"}).status_code == 422
    body = {"kind": "gradcam", "dataset": "town01only", "split": "val"}
    assert client.post("/studies", json=body).status_code == 202


def test_jobs_past_the_limit_wait_queued_and_start_in_turn(settings, tmp_path):
    store = Store(settings.data_dir / "analysis.sqlite")
    runner = JobRunner(store, settings.data_dir, None, max_running=1)
    missing = tmp_path / "missing.h5"  # each job fails at once: there is no such dataset
    try:
        first, second = (
            runner.start("label_removal", StudyRequest(kind="label_removal"), missing)
            for _ in range(2)
        )
        assert store.job(second)["status"] == "queued" and runner.running() == [first]
        deadline = time.monotonic() + 120
        while {store.job(j)["status"] for j in (first, second)} != {"failed"}:
            assert len(runner.running()) <= 1
            assert time.monotonic() < deadline, [store.job(j) for j in (first, second)]
            time.sleep(0.2)
        assert "missing.h5" in store.job(second)["message"]
    finally:
        runner.shutdown()
        store.close()
