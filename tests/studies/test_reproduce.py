"""`slr reproduce --preset smoke`, end to end, as a user runs it: every part on the command
line, then the paper's part over REST and the part beyond it again, both from the cache."""

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from services.analysis.app import create_app
from services.core.settings import Settings
from services.simulator.collect import LABELLING
from services.studies.dead import dead_line
from tests.conftest import REPO, share_caches

pytestmark = [pytest.mark.slow, pytest.mark.bus, pytest.mark.timeout(1500)]


def reproduce_smoke(out, part: str = "all") -> dict:
    """Runs the part; its results.json."""
    command = ["reproduce", "--preset", "smoke", "--part", part, "--out", str(out)]
    run = subprocess.run(
        [sys.executable, "-m", "services.cli", *command],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    return json.loads((out / "results.json").read_text())


def paper_part_over_rest(data_dir: Path) -> None:
    """POST /reproductions for the paper's part, its models cached: the job says its plan
    while it runs, before its result, and the plan holds (nothing to train, all cached)."""
    with TestClient(create_app(Settings(data_dir=data_dir))) as client:
        answer = client.post("/reproductions", json={"preset": "smoke", "part": "paper"})
        assert answer.status_code == 202, answer.text
        job_id = answer.json()["id"]
        planned_while_running = None
        deadline = time.monotonic() + 900
        while (job := client.get(f"/reproductions/{job_id}").json())["status"] in (
            "queued",
            "running",
        ):
            if job["plan"] is not None and planned_while_running is None:
                planned_while_running = job["plan"]
                assert job["result"] is None
            assert time.monotonic() < deadline, job
            time.sleep(0.5)
    assert job["status"] == "done", job["message"]
    assert planned_while_running == job["plan"]
    # smoke, one seed: two perception and control pairs, three steering CNNs
    assert (job["plan"]["models"], job["plan"]["cached"]) == (0, 7)
    result = job["result"]
    assert (result["models_trained"], result["models_cached"]) == (
        job["plan"]["models"],
        job["plan"]["cached"],
    )
    assert result["part"] == "paper" and result["retrain"] is None and result["search"] is None
    assert [r["model"] for r in result["table2"]["rows"]] == ["all_labels", "remapped"]
    report = (data_dir / "artifacts" / job_id / "report.md").read_text()
    assert "## Table II" in report and "Beyond the paper" not in report


@pytest.mark.xdist_group("training")
def test_smoke_reproduction_writes_report_results_and_figures(
    tmp_path, own_data_dir, shared_caches
):
    # the session's simulated data and models: what a study test trained first is cached
    share_caches(own_data_dir, shared_caches)
    out = tmp_path / "repro"
    results = reproduce_smoke(out)
    assert {"label_removal", "camouflage", "gradcam", "table2", "timings_s"} <= set(results)
    assert {"retrain", "search"} <= set(results)
    assert results["data"]["paint"] == "carla08" and results["paint_fidelity"]["datasets"]
    # every study says how the labels it learned from were made
    for study in ("data", "label_removal", "camouflage", "gradcam", "table2", "retrain"):
        assert results[study]["labelling"] == LABELLING, study
    assert {r["label"] for r in results["label_removal_carla09"]["labels"]} == {
        r["label"] for r in results["label_removal"]["labels"]
    }
    rows = results["table2"]["rows"]
    assert [r["model"] for r in rows] == ["all_labels", "remapped", "remapped_importance"]
    assert set(rows[2]["iou"]) == set(results["table2"]["importance_weighting"]["weights"])
    # smoke, one seed, trained up front: two perception and control pairs, three steering
    # CNNs, and the 12 retrained without one label each; those not cached yet train
    assert results["seeds"] == [0] and results["part"] == "all"
    assert results["models_trained"] + results["models_cached"] == 7 + 12
    assert {r["label"] for r in results["retrain"]["labels"]} == {
        r["label"] for r in results["label_removal"]["labels"]
    } - {"None"}
    search = results["search"]
    assert [s["classes"] for s in search["steps"]] == list(range(13, 1, -1))
    driven = [d["table"] for d in search["closed_loop"]]
    assert driven[0] == "identity" and driven[-1] == "paper" and len(driven) == len(set(driven))
    for row in results["label_removal"]["labels"]:
        assert row["increase_ci"][0] <= row["increase"] <= row["increase_ci"][1]
    assert set(results["timings_s"]) >= {"data", "models", "label_removal", "table2", "total"}
    report = (out / "report.md").read_text()
    for section in (
        "Label removal (Fig. 4)",
        "Label removal under carla09 paint",
        "Camouflage",
        "Grad-CAM",
        "Fig. 5",
        "Table II",
        "Beyond the paper",
        "Remove and retrain",
        "The smallest label set that still drives",
        "Importance-weighted perception",
    ):
        assert section in report
    for figure in (
        "label_removal/figure.png",
        "label_removal_carla09/figure.png",
        "camouflage/figure.png",
        "gradcam/figure.png",
        "fig5_remapping.png",
        "table2/figure.png",
        "retrain/figure.png",
        "search/figure.png",
    ):
        assert (out / figure).read_bytes()[:4] == b"\x89PNG", figure
        assert f"]({figure})" in report
    assert "the paper" in report  # it says where it agrees and where not
    for name in ("label_removal", "label_removal_carla09", "gradcam"):
        assert set(results[name]["dead_seeds"]) <= {0}
        line = dead_line(results[name]["dead_seeds"])
        assert line is None or line in report  # a dead model is named where its study is
    assert "| label-removal rank | dead |" in report
    assert "Rule: " in report and "95% interval" in report and "no verdict" in report
    [search_time] = [line for line in report.splitlines() if line.startswith("Its steps took ")]
    # run again, each part finds its models in the cache and trains none
    paper_part_over_rest(own_data_dir)
    # and the search goes on from its record of finished steps: their times are the first run's
    again = reproduce_smoke(out, "beyond")
    assert again["models_trained"] == 0 and again["models_cached"] > 0
    assert again["part"] == "beyond" and again["label_removal"] is None
    assert again["retrain"]["labels"] == results["retrain"]["labels"]
    assert again["search"]["steps"] == search["steps"]
    report = (out / "report.md").read_text()
    assert search_time in report.splitlines() and "## Label removal (Fig. 4)" not in report
