"""Simulator render rate: RGB + semantic map on one core, at 200x88 and 800x600.

Goal: at least 1000 frames/s at 200x88 and 40 at 800x600, with the default camera
(corl2017 at 200x88, pinhole at 800x600) and paint (carla08). Poses follow a real route through
Town01 with its traffic, under a dry, a wet and a rainy weather, interleaved. A context table
sets carla08's double line beside carla09's broken one on the same poses.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import time

import numpy as np

from bench.harness import Verdict, table, verdict
from services.core.camera import Camera
from services.simulator.town import load_town
from services.simulator.weather import WEATHERS
from services.simulator.world import World

SIZES = {"200x88": (200, 88, 1000.0), "800x600": (800, 600, 40.0)}
WEATHER_IDS = (1, 3, 6)
POSES = 150


def route_poses(world: World) -> list[tuple[float, float, float, object]]:
    poses = []
    for _ in range(POSES):
        world.observe(render=False)
        poses.append((world.pose.x, world.pose.y, world.pose.yaw, world.dynamic_props()))
        for _ in range(3):
            world.advance()
    return poses


@contextlib.contextmanager
def one_core():
    """Pin this process to one core while rendering (the goal is per core), then restore the
    affinity, so benchmarks that run after this one get every core back."""
    if not hasattr(os, "sched_setaffinity"):
        yield
        return
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(before)})
    try:
        yield
    finally:
        os.sched_setaffinity(0, before)


def stages(renderer, x, y, yaw, weather, dynamic, repeats=30) -> dict[str, float]:
    """Where the time goes for one pose: prop faces and their fill, then the pixel kernel."""
    props = renderer.static.concat(dynamic)
    start = time.perf_counter()
    for _ in range(repeats):
        renderer.surfaces(props, x, y, yaw, weather)
    faces = (time.perf_counter() - start) / repeats
    start = time.perf_counter()
    for _ in range(repeats):
        renderer.render(x, y, yaw, weather, dynamic)
    return {"faces": faces, "total": (time.perf_counter() - start) / repeats}


def run() -> list[Verdict]:
    with one_core():
        return measure()


def pass_rate(renderer, poses, weather) -> float:
    start = time.perf_counter()
    for x, y, yaw, dynamic in poses:
        renderer.render(x, y, yaw, weather, dynamic)
    return len(poses) / (time.perf_counter() - start)


def measure() -> list[str]:
    town = load_town("Town01", seed=0)
    town09 = load_town("Town01", seed=0, paint="carla09")
    verdicts, rows, where, paints = [], [], [], []
    for name, (w, h, goal) in SIZES.items():
        camera = Camera.of_kind("auto", w, h)
        world = World(town, camera, seed=1)
        world.start_episode(WEATHERS[1], noisy=False)
        poses = route_poses(world)
        renderer = world.renderer
        for wid in WEATHER_IDS:  # warm-up: compile the kernels, build each weather's look
            renderer.render(*poses[0][:3], WEATHERS[wid], poses[0][3])
        rates = {wid: [] for wid in WEATHER_IDS}
        for _ in range(3):
            for wid in WEATHER_IDS:
                rates[wid].append(pass_rate(renderer, poses, WEATHERS[wid]))
        medians = {wid: statistics.median(r) for wid, r in rates.items()}
        overall = statistics.median(medians.values())
        rows.append(
            [
                name,
                camera.kind,
                *(medians[wid] for wid in WEATHER_IDS),
                overall,
                goal,
                overall / goal,
            ]
        )
        renderer09 = World(town09, camera, seed=1).renderer
        renderer09.render(*poses[0][:3], WEATHERS[1], poses[0][3])
        by_paint = {"carla08": [], "carla09": []}
        for _ in range(3):
            by_paint["carla08"].append(pass_rate(renderer, poses, WEATHERS[1]))
            by_paint["carla09"].append(pass_rate(renderer09, poses, WEATHERS[1]))
        r08, r09 = (statistics.median(by_paint[p]) for p in ("carla08", "carla09"))
        paints.append([name, r08, r09, r08 / r09])
        verdicts.append(verdict(f"render {name} frames/s vs goal {goal:.0f}", overall / goal, 1.0))
        split = [
            stages(renderer, *poses[k][:3], WEATHERS[1], poses[k][3]) for k in range(0, POSES, 30)
        ]
        faces = statistics.median(s["faces"] for s in split)
        total = statistics.median(s["total"] for s in split)
        where.append(
            [
                name,
                total * 1e3,
                faces * 1e3,
                (total - faces) * 1e3,
                float(np.mean([len(p[3]) for p in poses])),
            ]
        )
    table(
        "render rate, frames/s (one core, median of 3 interleaved passes over 150 poses)",
        ["size", "camera", *(WEATHERS[w].name for w in WEATHER_IDS), "median", "goal", "ratio"],
        rows,
    )
    table(
        "paint profiles on the same poses (ClearNoon, frames/s, median of 3 interleaved passes)",
        ["size", "carla08 (double solid)", "carla09 (broken)", "ratio"],
        paints,
    )
    table(
        "where the time goes (ClearNoon, ms per frame)",
        ["size", "total", "prop faces + fill", "pixel kernel + rest", "moving actors"],
        where,
    )
    return verdicts
