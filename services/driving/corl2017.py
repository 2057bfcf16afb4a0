"""`slr benchmark --suite corl2017`: CoRL2017's driving tasks (Dosovitskiy et al. 2017, as
CARLA 0.8.4's driving benchmark runs them) on the embedded simulator.

Three task types, each of seeded start and goal pairs that are the same for every policy and
training seed and under every weather: `straight` (the planner's route takes no turn at a
junction), `one_turn` (exactly one) and `navigation` (two or more). The route is the planner's
shortest path through the lane graph; the high-level command comes from it. No other cars or
pedestrians, as in CoRL2017's first three tasks. An episode succeeds when the car's centre comes
within SUCCESS_M of the goal before the time limit, the route's length at 10 km/h plus 10 s
(CoRL2017's); a car more than `LOST_M` from its route ends its episode as failed (CARLA's
planner would route it again; here it has missed the route). Infractions are counted by
CARLA's rule: the share of the car's footprint on the opposite lane (or off the road) rising by
more than 0.4 (0.3) within 10 frames counts once, then 20 frames are skipped; beside them slr's
strict lane rule (any part of the car across its lane's border) and time in lane.

Scores per policy and task, under each weather and over them: success rate, time in lane, km per
opposite-lane and per sidewalk infraction, km per lane departure; trained policies as mean and
std over their model folders (training seeds), km per infraction pooled."""

from __future__ import annotations

import heapq
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from pydantic import BaseModel

from services.core.camera import LANE_FOLLOW, TURN_LEFT, TURN_RIGHT
from services.driving.benchmark import (
    check_routes_and_weathers,
    fmt_km,
    fmt_share,
    run_drives,
    write_files,
)
from services.driving.closed_loop import Policy
from services.simulator.collect import CORL2017_TEST_TOWN
from services.simulator.lanes import LaneGraph
from services.simulator.town import Town, load_town
from services.simulator.vehicle import junction_command
from services.simulator.weather import TEST_WEATHERS, WEATHERS
from services.simulator.world import LOST_M, World

if TYPE_CHECKING:
    from services.models.cluster import RayCluster

TASKS = ("straight", "one_turn", "navigation")
# planned route lengths a task's pairs are drawn within (CARLA's own pairs are indices into
# start spots of its Unreal maps, which no public file lists)
TASK_LENGTHS_M = {
    "straight": (50.0, 200.0),
    "one_turn": (50.0, 200.0),
    "navigation": (150.0, 500.0),
}
SUCCESS_M = 2.0
TIME_PER_M_S, TIME_EXTRA_S = 3.6 / 10.0, 10.0  # the route at 10 km/h, plus 10 s
# CARLA 0.8.4's metrics_parameters: (threshold, frames_skip, frames_recount)
OPPOSITE_LANE_RULE, SIDEWALK_RULE = (0.4, 10, 20), (0.3, 10, 20)
MAX_DRAWS = 200_000  # start and goal pairs tried per task before giving up


class Corl2017Spec(BaseModel, frozen=True):
    routes: int = 25  # start and goal pairs per task, each driven under every weather
    town: str = CORL2017_TEST_TOWN
    weathers: tuple[int, ...] = TEST_WEATHERS
    seed: int = 0
    speed_mps: float = 6.0

    def model_post_init(self, _context: object) -> None:
        check_routes_and_weathers(self.routes, self.weathers)
        if self.speed_mps <= 0:
            raise ValueError(f"the speed must be above 0 m/s, not {self.speed_mps}")


class Episode(BaseModel, frozen=True):
    """One start and goal pair under one weather, with the planner's route between them."""

    town: str
    task: str
    index: int  # the pair's number within its task
    weather: int
    start: tuple[int, int]  # lane, point index
    goal: tuple[int, int]
    plan: tuple[int, ...]  # the lanes from the start's to the goal's
    goal_xy: tuple[float, float]
    length_m: float
    turns: int
    speed_mps: float = 6.0

    @property
    def time_limit_s(self) -> float:
        return TIME_PER_M_S * self.length_m + TIME_EXTRA_S


class EpisodeResult(BaseModel):
    task: str
    index: int
    weather: int
    success: bool
    ended: str  # goal | time limit | lost
    last_command: int  # the route's command at the last tick: where a lost car left its route
    time_s: float
    distance_km: float
    opposite_lane: int  # CARLA-rule infractions
    sidewalk: int
    lane_departures: int  # slr's strict rule
    samples: int
    in_lane_samples: int


class TaskScores(BaseModel):
    episodes: int
    seeds: int
    success_rate: float
    success_rate_std: float | None
    time_in_lane: float
    time_in_lane_std: float | None
    distance_km: float
    opposite_lane: int
    sidewalk: int
    lane_departures: int
    km_per_opposite_lane: float | None  # None: no infraction in distance_km
    km_per_sidewalk: float | None
    km_per_departure: float | None
    ended: dict[str, int]  # episodes by how they ended (ENDINGS)


class PolicyScores(BaseModel):
    tasks: dict[str, TaskScores]
    by_weather: dict[str, dict[str, TaskScores]]  # weather -> task -> scores
    per_seed: list[list[EpisodeResult]]


class Corl2017Result(BaseModel):
    suite: str = "corl2017"
    spec: Corl2017Spec
    models: list[str]
    episodes: list[Episode]
    policies: dict[str, PolicyScores]


# ---------------------------------------------------------------- routes


def path_points(graph: LaneGraph, start: tuple[int, int], plan: Sequence[int], goal_point: int):
    """The centre-line points from `start` along the lanes of `plan` to the goal's point."""
    lanes = graph.lanes
    if len(plan) == 1:
        return lanes[plan[0]].points[start[1] : goal_point + 1]
    parts = [lanes[plan[0]].points[start[1] :]]
    parts += [lanes[lane].points[1:] for lane in plan[1:-1]]
    parts.append(lanes[plan[-1]].points[1 : goal_point + 1])
    return np.concatenate(parts)


def shortest_plan(
    graph: LaneGraph, start: tuple[int, int], goal: tuple[int, int]
) -> list[int] | None:
    """The lanes of the shortest drive from `start` to `goal` (lane, point index), the
    start's lane first (and last too when the goal lies behind the start on it), None when the
    goal cannot be reached."""
    (start_lane, start_point), (goal_lane, goal_point) = start, goal
    if start_lane == goal_lane and goal_point > start_point:
        return [start_lane]
    lanes = graph.lanes
    reached: dict[int, int] = {}  # lane -> the lane before it (-1: the start's)
    # metres from the end of the start's lane: every way out of it leaves from there
    queue = [(0.0, lane, -1) for lane in lanes[start_lane].successors]
    heapq.heapify(queue)
    while queue and goal_lane not in reached:
        cost, lane, before = heapq.heappop(queue)
        if lane in reached:
            continue
        reached[lane] = before
        for nxt in lanes[lane].successors:
            if nxt not in reached:
                heapq.heappush(queue, (cost + lanes[lane].length_m, nxt, lane))
    if goal_lane not in reached:
        return None
    plan = [goal_lane]
    while reached[plan[-1]] != -1:
        plan.append(reached[plan[-1]])
    return [start_lane, *plan[::-1]]


def turns_of(graph: LaneGraph, plan: Sequence[int]) -> int:
    """Left and right turns the plan takes at junctions."""
    return sum(
        junction_command(graph.lanes[lane]) in (TURN_LEFT, TURN_RIGHT)
        for lane in plan
        if graph.lanes[lane].in_junction
    )


def task_of(turns: int) -> str:
    return TASKS[min(turns, 2)]


def plan_pairs(spec: Corl2017Spec, town: Town) -> dict[str, list[dict]]:
    """Each task's `spec.routes` start and goal pairs, drawn from `spec.seed` alone: random
    points on lanes outside junctions, kept when the planner's route between them has the
    task's turns and a length within its range."""
    graph = town.lanes
    starts = [i for i in graph.driving if not graph.lanes[i].in_junction]
    pairs: dict[str, list[dict]] = {}
    for k, task in enumerate(TASKS):
        rng = np.random.default_rng([spec.seed, k])
        low, high = TASK_LENGTHS_M[task]
        found: list[dict] = []
        seen: set[tuple] = set()
        for _ in range(MAX_DRAWS):
            if len(found) == spec.routes:
                break
            ends = []
            for _ in range(2):
                lane = int(starts[rng.integers(len(starts))])
                ends.append((lane, int(rng.integers(2, len(graph.lanes[lane].points) - 2))))
            start, goal = ends
            plan = shortest_plan(graph, start, goal)
            if plan is None or (start, goal) in seen:
                continue
            turns = turns_of(graph, plan)
            if task_of(turns) != task:
                continue
            points = path_points(graph, start, plan, goal[1])
            length = float(np.hypot(*np.diff(points, axis=0).T).sum())
            if not low <= length <= high:
                continue
            seen.add((start, goal))
            xy = graph.lanes[goal[0]].points[goal[1]]
            found.append(
                dict(
                    start=start,
                    goal=goal,
                    plan=tuple(plan),
                    goal_xy=(float(xy[0]), float(xy[1])),
                    length_m=length,
                    turns=turns,
                )
            )
        if len(found) < spec.routes:
            raise ValueError(
                f"{town.name} gave {len(found)} {task} pairs of {low:g} to {high:g} m in "
                f"{MAX_DRAWS} draws, not the {spec.routes} asked for"
            )
        pairs[task] = found
    return pairs


def episodes(spec: Corl2017Spec, town: Town | None = None) -> list[Episode]:
    """Every pair of every task under every weather."""
    town = town or load_town(spec.town)
    pairs = plan_pairs(spec, town)
    return [
        Episode(town=spec.town, task=task, index=i, weather=w, speed_mps=spec.speed_mps, **pair)
        for w in spec.weathers
        for task in TASKS
        for i, pair in enumerate(pairs[task])
    ]


# ---------------------------------------------------------------- driving


def carla_infractions(shares: np.ndarray, rule: tuple[float, int, int]) -> np.ndarray:
    """Frames at which CARLA's rule counts an infraction in a series of footprint shares: a
    rise of more than the threshold over `frames_skip` frames, after which `frames_recount`
    frames are not looked at."""
    threshold, skip, recount = rule
    counted = []
    i = skip
    while i < len(shares):
        if shares[i] - shares[i - skip] > threshold:
            counted.append(i)
            i += recount
        i += 1
    return np.array(counted, dtype=np.int64)


def drive_episode(policy: Policy, episode: Episode, town: Town) -> EpisodeResult:
    """Drive `episode` with `policy` until the goal, the time limit or the car is lost."""
    world = World(town, seed=episode.index, speed_mps=episode.speed_mps, vehicles=0, pedestrians=0)
    world.start_episode(
        WEATHERS[episode.weather], noisy=False, start=episode.start, plan=episode.plan[1:]
    )
    goal = np.array(episode.goal_xy)
    opposite, offroad = [], []
    ended = "time limit"
    steps = int(np.ceil(episode.time_limit_s / world.dt_s))
    for _ in range(steps):
        frame = world.observe(render=policy.renders)
        world.advance(policy.steer(frame))
        if world.metrics.resets:  # farther than LOST_M from its route
            ended = "lost"
            break
        shares = world.footprint_shares()
        opposite.append(shares[0])
        offroad.append(shares[1])
        if np.hypot(world.pose.x - goal[0], world.pose.y - goal[1]) < SUCCESS_M:
            ended = "goal"
            break
    m = world.metrics
    return EpisodeResult(
        task=episode.task,
        index=episode.index,
        weather=episode.weather,
        success=ended == "goal",
        ended=ended,
        last_command=world.command,
        time_s=round(world.sim_time_s, 6),
        distance_km=m.distance_m / 1000.0,
        opposite_lane=len(carla_infractions(np.array(opposite), OPPOSITE_LANE_RULE)),
        sidewalk=len(carla_infractions(np.array(offroad), SIDEWALK_RULE)),
        lane_departures=m.lane_departures,
        samples=m.samples,
        in_lane_samples=m.in_lane_samples,
    )


# ---------------------------------------------------------------- scores


ENDINGS = ("goal", "time limit", "lost at a junction", "lost following the lane")


def ending(result: EpisodeResult) -> str:
    """How an episode ended, a lost car's by the command it had: a junction's or the lane's."""
    if result.ended != "lost":
        return result.ended
    return ENDINGS[3] if result.last_command == LANE_FOLLOW else ENDINGS[2]


def per_km(km: float, count: int) -> float | None:
    return km / count if count else None


def task_scores(per_seed: list[list[EpisodeResult]]) -> TaskScores:
    """One task's (or scope's) episodes, each seed's list apart: success and time in lane as
    mean and std over seeds, km per event pooled."""
    success = [float(np.mean([r.success for r in rs])) for rs in per_seed]
    in_lane = [
        sum(r.in_lane_samples for r in rs) / max(1, sum(r.samples for r in rs)) for rs in per_seed
    ]
    every = [r for rs in per_seed for r in rs]
    km = sum(r.distance_km for r in every)
    counts = {
        k: sum(getattr(r, k) for r in every)
        for k in ("opposite_lane", "sidewalk", "lane_departures")
    }
    several = len(per_seed) > 1
    return TaskScores(
        episodes=len(every),
        seeds=len(per_seed),
        success_rate=float(np.mean(success)),
        success_rate_std=float(np.std(success)) if several else None,
        time_in_lane=float(np.mean(in_lane)),
        time_in_lane_std=float(np.std(in_lane)) if several else None,
        distance_km=km,
        **counts,
        km_per_opposite_lane=per_km(km, counts["opposite_lane"]),
        km_per_sidewalk=per_km(km, counts["sidewalk"]),
        km_per_departure=per_km(km, counts["lane_departures"]),
        ended={e: sum(ending(r) == e for r in every) for e in ENDINGS},
    )


def policy_scores(per_seed: list[list[EpisodeResult]], weathers: Sequence[int]) -> PolicyScores:
    def scope(keep: Callable[[EpisodeResult], bool]) -> TaskScores:
        return task_scores([[r for r in rs if keep(r)] for rs in per_seed])

    return PolicyScores(
        tasks={task: scope(lambda r, t=task: r.task == t) for task in TASKS},
        by_weather={
            str(w): {
                task: scope(lambda r, t=task, w=w: r.task == t and r.weather == w) for task in TASKS
            }
            for w in weathers
        },
        per_seed=per_seed,
    )


def run_corl2017(
    spec: Corl2017Spec,
    policies: Sequence[str],
    model_roots: Sequence[Sequence[Path]],
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
    cluster: RayCluster | None = None,
) -> Corl2017Result:
    """Every episode driven by every policy, the trained ones once per model folder."""
    planned = episodes(spec)
    results = run_drives(policies, model_roots, planned, drive_episode, workers, progress, cluster)
    return Corl2017Result(
        spec=spec,
        models=[":".join(map(str, roots)) for roots in model_roots],
        episodes=planned,
        policies={
            name: policy_scores(
                [rs for (n, _), rs in sorted(results.items()) if n == name], spec.weathers
            )
            for name in policies
        },
    )


# ---------------------------------------------------------------- report


def markdown(result: Corl2017Result) -> str:
    """A table per scope (over the weathers, then each weather): a row per policy and task."""
    spec = result.spec
    lines = [
        f"# CoRL2017 tasks on {spec.town}: {spec.routes} start and goal pairs per task, "
        f"weathers {', '.join(map(str, spec.weathers))} (pair seed {spec.seed})",
        "",
        f"Success: within {SUCCESS_M:g} m of the goal before the route's time at 10 km/h plus "
        f"{TIME_EXTRA_S:g} s. Infractions by CARLA's rule (the footprint's share rising by more "
        "than 0.4 on the opposite lane, 0.3 off the road, within 10 frames); lane departures by "
        f"slr's strict rule. A car more than {LOST_M:g} m from its route is lost (its episode "
        "failed), counted by the command it had: a junction's or the lane's. Trained "
        "policies: mean ± std over the model folders (training seeds); km per event and "
        "episodes pooled.",
    ]
    scopes = [("over the weathers", None), *((f"weather {w}", str(w)) for w in spec.weathers)]
    for title, weather in scopes:
        lines += [
            "",
            f"## {title}",
            "",
            "| policy | task | seeds | success | time in lane | km per opposite lane "
            "| km per sidewalk | km per lane departure | km driven | lost at a junction "
            "| lost following the lane |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, entry in result.policies.items():
            for task in TASKS:
                s = entry.tasks[task] if weather is None else entry.by_weather[weather][task]
                lines.append(
                    f"| {name} | {task} | {s.seeds} "
                    f"| {fmt_share(s.success_rate, s.success_rate_std)} "
                    f"| {fmt_share(s.time_in_lane, s.time_in_lane_std)} "
                    f"| {fmt_km(s.km_per_opposite_lane, s.distance_km)} "
                    f"| {fmt_km(s.km_per_sidewalk, s.distance_km)} "
                    f"| {fmt_km(s.km_per_departure, s.distance_km)} | {s.distance_km:.2f} "
                    f"| {s.ended[ENDINGS[2]]} | {s.ended[ENDINGS[3]]} |"
                )
    return "\n".join(lines) + "\n"


def figure(result: Corl2017Result, path: Path) -> None:
    """Success rate per task and policy, over the weathers; std over seeds as whiskers."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import PercentFormatter

    names = list(result.policies)
    fig = Figure(figsize=(9, 0.5 * len(names) * len(TASKS) + 1.8))
    ax = fig.subplots()
    height = 0.8 / len(TASKS)
    for k, task in enumerate(TASKS):
        rows = [result.policies[n].tasks[task] for n in names]
        y = np.arange(len(names)) + (k - (len(TASKS) - 1) / 2) * height
        ax.barh(
            y,
            [r.success_rate for r in rows],
            height,
            xerr=[r.success_rate_std or 0.0 for r in rows],
            label=task.replace("_", " "),
        )
    ax.set_xlim(0, 1.0)
    ax.xaxis.set_major_formatter(PercentFormatter(1.0))
    ax.grid(axis="x", alpha=0.3)
    ax.set_yticks(np.arange(len(names)), names)
    ax.invert_yaxis()
    ax.legend(loc="lower right", fontsize="small")
    spec = result.spec
    ax.set_title(
        f"CoRL2017 success on {spec.town}, {spec.routes} pairs per task, "
        f"weathers {', '.join(map(str, spec.weathers))}"
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def write_report(result: Corl2017Result, out: Path) -> dict[str, Path]:
    """benchmark.json, benchmark.md and benchmark.png in `out`."""
    data = result.model_dump(mode="json")
    return write_files(out, data, markdown(result), lambda p: figure(result, p))
