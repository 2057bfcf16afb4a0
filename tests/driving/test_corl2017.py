"""`slr benchmark --suite corl2017`: CoRL2017's tasks as start and goal pairs the planner joins,
time limits and CARLA's infraction rules."""

import json
import math

import numpy as np
import pytest

from services.core.camera import TURN_LEFT, TURN_RIGHT
from services.driving import corl2017
from services.driving.closed_loop import ExpertPolicy
from services.driving.corl2017 import (
    ENDINGS,
    OPPOSITE_LANE_RULE,
    SIDEWALK_RULE,
    TASK_LENGTHS_M,
    TASKS,
    Corl2017Result,
    Corl2017Spec,
    carla_infractions,
    drive_episode,
    ending,
    episodes,
    path_points,
    shortest_plan,
)
from services.simulator.town import load_town
from services.simulator.vehicle import CAR_WIDTH_M, Pose, Route, junction_command
from services.simulator.weather import WEATHERS
from services.simulator.world import World
from tests.conftest import slr_in_process
from tests.helpers.policies import WeavingPolicy


@pytest.fixture(scope="module")
def town02():
    return load_town("Town02")


def test_the_pairs_are_fixed_by_the_seed_the_same_under_each_weather_and_of_their_task(town02):
    spec = Corl2017Spec(routes=6)
    planned = episodes(spec, town02)
    assert planned == episodes(Corl2017Spec(routes=6), town02)  # nothing else picks them
    assert len(planned) == 6 * len(TASKS) * 2
    under = {w: [e for e in planned if e.weather == w] for w in (4, 14)}
    pair = lambda e: (e.task, e.index, e.start, e.goal, e.plan)  # noqa: E731
    assert [pair(e) for e in under[4]] == [pair(e) for e in under[14]]
    graph = town02.lanes
    for e in under[4]:
        turns = [
            junction_command(graph.lanes[lane]) for lane in e.plan if graph.lanes[lane].in_junction
        ]
        left_or_right = sum(c in (TURN_LEFT, TURN_RIGHT) for c in turns)
        assert left_or_right == e.turns
        assert {"straight": e.turns == 0, "one_turn": e.turns == 1, "navigation": e.turns >= 2}[
            e.task
        ]
        low, high = TASK_LENGTHS_M[e.task]
        assert low <= e.length_m <= high
        assert e.time_limit_s == pytest.approx(0.36 * e.length_m + 10.0)
        for before, after in zip(e.plan, e.plan[1:], strict=False):  # a drivable chain
            assert after in graph.lanes[before].successors
    other = episodes(Corl2017Spec(routes=6, seed=1), town02)
    assert {pair(e) for e in other}.isdisjoint(pair(e) for e in planned)


def test_the_planner_takes_the_shortest_way_and_loops_back_to_a_goal_behind(town02):
    graph = town02.lanes
    lane = max(
        (i for i in graph.driving if not graph.lanes[i].in_junction),
        key=lambda i: graph.lanes[i].length_m,
    )
    assert shortest_plan(graph, (lane, 5), (lane, 40)) == [lane]
    around = shortest_plan(graph, (lane, 40), (lane, 5))
    assert around[0] == around[-1] == lane and len(around) > 2
    points = path_points(graph, (lane, 40), around, 5)
    assert np.allclose(points[0], graph.lanes[lane].points[40])
    assert np.allclose(points[-1], graph.lanes[lane].points[5])
    # no other chain of successors reaches the goal's lane sooner: Bellman-Ford's distances
    # from the end of the start's lane to the start of every lane
    for start, goal in [((lane, 40), (lane, 5)), *((e.start, e.goal) for e in some_pairs(town02))]:
        plan = shortest_plan(graph, start, goal)
        if len(plan) == 1:  # ahead on the start's lane
            assert start[0] == goal[0] and goal[1] > start[1]
            continue
        sooner = {nxt: 0.0 for nxt in graph.lanes[start[0]].successors}
        changed = True
        while changed:
            changed = False
            for before, distance in list(sooner.items()):
                for nxt in graph.lanes[before].successors:
                    through = distance + graph.lanes[before].length_m
                    if through < sooner.get(nxt, math.inf):
                        sooner[nxt], changed = through, True
        via = sum(graph.lanes[i].length_m for i in plan[1:-1])
        assert via == pytest.approx(sooner[goal[0]], abs=1e-9), (start, goal, plan)


def some_pairs(town):
    return episodes(Corl2017Spec(routes=4, weathers=(4,)), town)


def test_a_plan_whose_lanes_do_not_join_is_refused(town02):
    graph = town02.lanes
    lane = graph.driving[0]
    stranger = next(i for i in graph.driving if i not in graph.lanes[lane].successors)
    with pytest.raises(ValueError, match=f"lane {stranger} of the plan does not follow"):
        Route(graph, lane, 0, np.random.default_rng(0), plan=[stranger])


def test_the_expert_completes_every_task_without_an_infraction(town02):
    for episode in episodes(Corl2017Spec(routes=3, weathers=(4,)), town02):
        result = drive_episode(ExpertPolicy(), episode, town02)
        assert result.success and result.ended == "goal", (episode, result)
        assert result.time_s <= episode.time_limit_s
        assert (result.opposite_lane, result.sidewalk, result.lane_departures) == (0, 0, 0)
        assert result.in_lane_samples == result.samples


def test_a_weaving_car_fails_its_task_and_its_departures_count(town02):
    [episode] = [e for e in episodes(Corl2017Spec(routes=1, weathers=(4,)), town02)][2:]
    result = drive_episode(WeavingPolicy(steer=0.3, ticks=20), episode, town02)
    assert not result.success and result.ended in ("lost", "time limit")
    assert ending(result) in ENDINGS[1:]
    assert result.lane_departures > 0 and result.in_lane_samples < result.samples


def placed(town, over: float) -> World:
    """A car on a straight lane of Town02, heading along it, `over` of its width across the
    lane's left border (the centre line, the opposite lane beyond it)."""
    graph = town.lanes
    lane = max(
        (i for i in graph.driving if not graph.lanes[i].in_junction),
        key=lambda i: graph.lanes[i].length_m,
    )
    world = World(town, vehicles=0, pedestrians=0)
    world.start_episode(WEATHERS[4], noisy=False, start=(lane, 20))
    points, width = world.route.points, float(world.route.widths[5])
    (x0, y0), (x1, y1) = points[5], points[6]
    yaw = math.atan2(y1 - y0, x1 - x0)
    offset = width / 2 + (over - 0.5) * CAR_WIDTH_M  # the car's centre, left of the lane's
    world.pose = Pose(x0 - offset * math.sin(yaw), y0 + offset * math.cos(yaw), yaw)
    return world


@pytest.mark.parametrize(("over", "counts"), [(0.5, 1), (0.3, 0), (0.0, 0)])
def test_a_car_half_over_the_centre_line_counts_and_a_third_does_not(town02, over, counts):
    world = placed(town02, over)
    opposite, offroad = world.footprint_shares()
    assert opposite == pytest.approx(over, abs=0.01) and offroad == 0.0
    # the car swerves there within a second and stays: CARLA's rule counts the rise once
    series = np.array([0.0] * 15 + [opposite] * 40)
    assert len(carla_infractions(series, OPPOSITE_LANE_RULE)) == counts


def test_carla_counts_a_rise_within_ten_frames_once_then_skips_twenty():
    threshold, skip, recount = SIDEWALK_RULE
    step = np.array([0.0] * 12 + [0.5] * 30)
    assert carla_infractions(step, SIDEWALK_RULE).tolist() == [12]
    # a slow drift of the same height rises less than the threshold in any 10 frames
    drift = np.concatenate([np.zeros(5), np.linspace(0.0, 0.5, 30), np.full(10, 0.5)])
    assert carla_infractions(drift, SIDEWALK_RULE).size == 0
    # out and back in twice within the lockout counts once; again after it, twice
    twice = np.array(([0.0] * 12 + [0.6] * 3) * 2 + [0.0] * 30)
    assert carla_infractions(twice, SIDEWALK_RULE).tolist() == [12]
    later = np.array(([0.0] * 12 + [0.6] * 3) + [0.0] * (recount + 5) + [0.6] * 5)
    assert carla_infractions(later, SIDEWALK_RULE).tolist() == [12, 12 + 3 + recount + 5]
    assert threshold == 0.3 and skip == 10 and OPPOSITE_LANE_RULE[0] == 0.4


def test_too_few_pairs_in_a_town_is_said(town02, monkeypatch):
    monkeypatch.setattr(corl2017, "MAX_DRAWS", 3)
    with pytest.raises(ValueError, match=r"Town02 gave \d straight pairs .* not the 25 asked for"):
        episodes(Corl2017Spec(), town02)


def test_slr_benchmark_runs_the_corl2017_suite_scores_each_task_and_weather(tmp_path):
    out = tmp_path / "bench"
    args = ["benchmark", "--suite", "corl2017", "--policy", "expert", "--routes", "2"]
    run = slr_in_process(*args, "--out", str(out))
    assert run.exit_code == 0, run.output
    saved = json.loads((out / "benchmark.json").read_text())
    result = Corl2017Result.model_validate(saved)
    assert result.suite == "corl2017" and len(result.episodes) == 2 * len(TASKS) * 2
    entry = result.policies["expert"]
    assert len(entry.per_seed) == 1 and len(entry.per_seed[0]) == len(result.episodes)
    for task in TASKS:
        assert {"success_rate", "time_in_lane", "km_per_opposite_lane", "km_per_sidewalk"} <= set(
            saved["policies"]["expert"]["tasks"][task]
        )
        scores = entry.tasks[task]
        assert (scores.episodes, scores.seeds, scores.success_rate) == (4, 1, 1.0)
        assert scores.km_per_opposite_lane is None and scores.km_per_sidewalk is None
        assert scores.time_in_lane == 1.0 and scores.distance_km > 0.1
        assert scores.ended == dict.fromkeys(ENDINGS, 0) | {"goal": 4}
        assert [entry.by_weather[w][task].episodes for w in ("4", "14")] == [2, 2]
    table = (out / "benchmark.md").read_text()
    assert "CoRL2017 tasks on Town02" in table
    assert "| expert | one_turn | 1 | 100.0% | 100.0% | none in" in table
    assert (out / "benchmark.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_slr_benchmark_refuses_what_the_corl2017_suite_does_not_take(tmp_path):
    out = tmp_path / "bench"
    args = ["benchmark", "--suite", "corl2017", "--policy", "expert", "--routes", "1"]
    run = slr_in_process(*args, "--distance", "100", "--out", str(out))
    assert run.exit_code == 2 and "--distance is the routes suite's" in run.output
    run = slr_in_process("benchmark", "--suite", "carla", "--out", str(out))
    assert run.exit_code == 2 and "unknown suite 'carla'; known: routes, corl2017" in run.output
    assert not out.exists()
    for bad, message in (
        (dict(routes=0), "routes must be in 1..1000, not 0"),
        (dict(weathers=()), "name at least one weather"),
        (dict(weathers=(99,)), "unknown weather 99"),
    ):
        with pytest.raises(ValueError, match=message):
            Corl2017Spec(**bad)
