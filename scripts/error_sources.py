"""Where a learned driver's error comes from, on the benchmark's routes (docs/results.md).

For each driver (the semantic CNN on true maps, the learned pipeline) it drives the routes
closed loop and, frame by frame, measures the steering error against the expert's label for
the same state, the decoder's mIoU against the true map (the pipeline), and whether the car is
at a junction (the route's command is not lane following) when it leaves its lane. Then the
expert drives the same routes with the pipeline riding along ("shadow"): the pipeline's error
on the states the expert visits, the states its training data shows.

    .venv/bin/python scripts/error_sources.py --models DIR --remapping paper --routes 10
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from services.core.camera import LANE_FOLLOW
from services.driving.benchmark import BenchmarkSpec
from services.driving.closed_loop import (
    ExpertPolicy,
    PipelinePolicy,
    SemanticPolicy,
    drive_route,
)
from services.models.store import ModelStore
from services.simulator.town import load_town


def frame_miou(predicted: np.ndarray, true: np.ndarray, classes: int) -> float:
    """Mean IoU over the classes either map shows."""
    ious = []
    for k in range(classes):
        p, t = predicted == k, true == k
        union = np.logical_or(p, t).sum()
        if union:
            ious.append(np.logical_and(p, t).sum() / union)
    return float(np.mean(ious))


class Watch:
    """Per tick: steering error, junction flag, mIoU; per departure: at a junction or not."""

    def __init__(self, pipeline: PipelinePolicy | None = None):
        self.pipeline = pipeline
        self.errors, self.at_junction, self.miou = [], [], []
        self.departures = {"junction": 0, "lane": 0}
        self.in_lane = True

    def __call__(self, frame, steer, state) -> None:
        junction = frame.command != LANE_FOLLOW
        if self.pipeline is not None:
            predicted = self.pipeline.last_latent
            table = self.pipeline.perception.checkpoint.remapping
            self.miou.append(
                frame_miou(predicted.semantic, table.apply(frame.semantic), predicted.num_classes)
            )
            if steer is None:  # the expert drives: the pipeline's steer rides along
                steer = self.pipeline.control.process(predicted).steer
        self.errors.append(steer - frame.steer_expert)
        self.at_junction.append(junction)
        if self.in_lane and not state.in_lane:
            self.departures["junction" if junction else "lane"] += 1
        self.in_lane = state.in_lane

    def summary(self) -> dict:
        errors, junction = np.array(self.errors), np.array(self.at_junction)
        out = {
            "frames": len(errors),
            "steer_rmse": float(np.sqrt(np.mean(errors**2))),
            "steer_rmse_at_junctions": float(np.sqrt(np.mean(errors[junction] ** 2))),
            "steer_rmse_lane_following": float(np.sqrt(np.mean(errors[~junction] ** 2))),
            "share_of_frames_at_junctions": float(junction.mean()),
            "departures": self.departures,
        }
        if self.miou:
            out["miou"] = float(np.mean(self.miou))
        return out


class Shadow(ExpertPolicy):
    """The expert drives while the pipeline computes its steer for every frame."""

    renders = True

    def __init__(self, pipeline: PipelinePolicy):
        self.pipeline = pipeline

    def steer(self, frame):
        self.pipeline.steer(frame)
        return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", type=Path, required=True, help="model folder")
    parser.add_argument("--remapping", default="paper")
    parser.add_argument("--semantic", default="identity", help="the semantic CNN's remapping")
    parser.add_argument("--routes", type=int, default=10, help="routes per test weather")
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    args = parser.parse_args()
    torch.set_num_threads(2)
    store = ModelStore(args.models)
    routes = BenchmarkSpec(routes=args.routes).route_list()
    town = load_town(routes[0].town)
    drivers = {
        "steering-semantic (true maps)": lambda: (
            SemanticPolicy(store.load("steering-semantic", args.semantic)),
            None,
        ),
        f"pipeline:{args.remapping}": lambda: (
            (p := PipelinePolicy(store, args.remapping, reconstruct=True)),
            p,
        ),
        f"pipeline:{args.remapping} riding along the expert": lambda: (
            Shadow(p := PipelinePolicy(store, args.remapping, reconstruct=True)),
            p,
        ),
    }
    results = {}
    for name, build in drivers.items():
        policy, pipeline = build()
        watch = Watch(pipeline)
        for route in routes:
            watch.in_lane = True
            drive_route(policy, route, watch, town=town)
        results[name] = watch.summary()
        print(name, json.dumps(results[name]), flush=True)
    if args.out:
        args.out.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
