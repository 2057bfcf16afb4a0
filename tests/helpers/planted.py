"""Planted data for label studies: frames whose steering depends on two labels only."""

from pathlib import Path

import numpy as np

from services.core.camera import Camera
from services.core.datasets import DatasetWriter
from services.core.labels import CARLA_LABELS

STEERING_LABELS = ("RoadLines", "Vehicles")
# 36 rows: the fewest the steering CNN's three 5x5 convolutions and 2x2 poolings bring down to
# one; each half of the 64 columns holds a steering band of up to 24 columns
HEIGHT, WIDTH, MAX_BAND = 36, 64, 24


def planted_two_labels(path: Path, splits: dict[str, int], seed: int) -> Path:
    """Bands on a None background: a RoadLines and a Vehicles band, one in each half (which
    one left is random), whose widths set the steer (their difference), and a band of each
    other label,
    of random width at a random column, in half the frames, drawn beneath. Folding a steering
    label into None loses its width; folding it into another label (or another label into it)
    leaves its channel's area confounded; folding any other label into any label but the two
    costs nothing."""
    rng = np.random.default_rng(seed)
    ids = {label.name: label.id for label in CARLA_LABELS}
    distractors = [n for n in CARLA_LABELS.names if n not in (*STEERING_LABELS, "None")]
    camera = Camera(width=WIDTH, height=HEIGHT)
    half = WIDTH // 2
    with DatasetWriter(path, camera, source="planted") as writer:
        for split, frames in splits.items():
            for _ in range(frames):
                semantic = np.full((HEIGHT, WIDTH), ids["None"], np.uint8)
                for name in distractors:
                    if rng.random() < 0.5:
                        width = int(rng.integers(2, MAX_BAND))
                        column = int(rng.integers(0, WIDTH - width))
                        semantic[:, column : column + width] = ids[name]
                widths = {}
                sides = rng.permutation(len(STEERING_LABELS))  # which one is on the left
                for k, name in zip(sides, STEERING_LABELS, strict=True):
                    widths[name] = int(rng.integers(2, MAX_BAND))
                    column = k * half + int(rng.integers(0, half - widths[name]))
                    semantic[:, column : column + widths[name]] = ids[name]
                steer = 0.4 * (widths["RoadLines"] - widths["Vehicles"]) / MAX_BAND
                writer.append(
                    rgb=np.zeros((HEIGHT, WIDTH, 3), np.uint8),
                    semantic=semantic,
                    steer=steer,
                    town="planted",
                    split=split,
                )
    return path
