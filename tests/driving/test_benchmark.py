import json
import shutil

import pytest

from services.driving.benchmark import BenchmarkSpec, make_policy, run_benchmark, write_report
from services.driving.closed_loop import ExpertPolicy, RouteSpec, drive_route
from services.models.checkpoint import CheckpointError
from services.models.store import ModelStore
from services.models.train import TrainConfig, train
from services.simulator.town import load_town
from tests.helpers.policies import WeavingPolicy


def test_the_routes_are_fixed_by_the_seed_and_the_same_under_each_weather():
    spec = BenchmarkSpec(routes=4, distance_m=300.0)
    routes = spec.route_list()
    assert routes == BenchmarkSpec(routes=4).route_list()  # nothing else picks them
    assert [r.weather for r in routes] == [4] * 4 + [14] * 4
    assert [r.seed for r in routes[:4]] == [r.seed for r in routes[4:]]
    assert {r.town for r in routes} == {"Town02"}
    assert {r.seed for r in BenchmarkSpec(routes=4, seed=1).route_list()}.isdisjoint(
        r.seed for r in routes
    )


def test_a_route_takes_the_same_turns_whoever_drives():
    town = load_town("Town02")
    route = RouteSpec("Town02", 3, 4, 200.0)
    expert = drive_route(ExpertPolicy(), route, town=town)
    weaving = drive_route(WeavingPolicy(), route, town=town)
    shared = min(len(expert.route.lanes), len(weaving.route.lanes))
    assert shared >= 3 and expert.route.lanes[:shared] == weaving.route.lanes[:shared]
    assert weaving.metrics.lane_departures > 0 and expert.metrics.lane_departures == 0


def test_the_expert_scores_full_marks(tmp_path):
    spec = BenchmarkSpec(routes=3, distance_m=150.0)
    result = run_benchmark(spec, ["expert"], [[tmp_path]], workers=2)
    overall = result.policies["expert"]["overall"]
    assert overall["routes"] == 6 and overall["seeds"] == 1
    assert overall["success_rate"] == 1.0 and overall["time_in_lane"] == 1.0
    assert overall["km_per_departure"] is None and overall["km_per_offroad"] is None
    assert overall["distance_km"] == pytest.approx(0.9, abs=0.01)
    assert overall["rms_lateral_m"] < 0.3  # its look-ahead cuts the bends a little
    for weather in ("4", "14"):
        assert result.policies["expert"]["by_weather"][weather]["routes"] == 3

    paths = write_report(result, tmp_path / "report")
    saved = json.loads(paths["json"].read_text())
    assert saved["policies"]["expert"]["overall"]["success_rate"] == 1.0
    assert len(saved["policies"]["expert"]["per_seed"][0]["routes"]) == 6
    table = paths["markdown"].read_text()
    assert "| expert | 1 | 100.0% | 100.0% | none in 0.9 km | none in 0.9 km |" in table
    assert paths["figure"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def model_folders(tiny_dataset, tiny_perception, tmp_path_factory):
    """Two model folders holding the same pipeline: two 'training seeds' that agree."""
    first = tmp_path_factory.mktemp("seed0")
    perception = tiny_perception
    shutil.copy(perception.path, first / "perception--identity.safetensors")
    train(
        "control",
        tiny_dataset,
        first / "control--identity.safetensors",
        TrainConfig(epochs=2, commands=True),
        perception=perception,
    )
    second = tmp_path_factory.mktemp("seed1")
    for path in first.iterdir():
        shutil.copy(path, second / path.name)
    return first, second


@pytest.mark.slow
def test_every_seed_drives_the_same_routes(model_folders):
    spec = BenchmarkSpec(routes=2, distance_m=40.0, weathers=(4,))
    result = run_benchmark(spec, ["pipeline:identity"], [[f] for f in model_folders], workers=2)
    entry = result.policies["pipeline:identity"]
    first, second = (s["routes"] for s in entry["per_seed"])
    assert first == second  # same routes, same models: the same drive, tick for tick
    assert entry["overall"]["seeds"] == 2 and entry["overall"]["routes"] == 4
    assert entry["overall"]["time_in_lane_std"] == 0.0


def test_bad_policies_and_missing_models_are_refused_before_driving(tmp_path, model_folders):
    with pytest.raises(ValueError, match="unknown policy 'pipeline'"):
        make_policy("pipeline", ModelStore(tmp_path))
    with pytest.raises(CheckpointError, match="no steering-semantic model"):
        run_benchmark(BenchmarkSpec(routes=1), ["steering-semantic:identity"], [[tmp_path]])
    with pytest.raises(CheckpointError, match="remapping 'paper'"):
        run_benchmark(BenchmarkSpec(routes=1), ["pipeline:paper"], [[model_folders[0]]])
    for bad, message in (
        (dict(routes=0), "routes must be in 1..1000, not 0"),
        (dict(distance_m=-1.0), r"a route's distance must be in \(0, 100000\] m, not -1.0"),
        (dict(weathers=()), "name at least one weather"),
        (dict(weathers=(99,)), "unknown weather 99"),
    ):
        with pytest.raises(ValueError, match=message):
            BenchmarkSpec(**bad)


def test_slr_benchmark_writes_its_report(tmp_path):
    from tests.conftest import slr_in_process

    out = tmp_path / "bench"
    run = slr_in_process(
        "benchmark", "--policy", "expert", "--routes", "1", "--distance", "30", "--out", str(out)
    )
    assert run.exit_code == 0, run.stderr
    assert "| expert | 1 | 100.0% |" in run.stdout
    for name in ("benchmark.json", "benchmark.md", "benchmark.png"):
        assert (out / name).stat().st_size > 0
