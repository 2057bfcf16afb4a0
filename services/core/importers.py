"""Converters from real CARLA data to the slr dataset format (docs/design.md section 1.5).

- `cil`: CoRL2017 imitation-learning HDF5 (`data_XXXXX.h5`: `rgb` (N, 88, 200, 3) uint8 and
  `targets` (N, 28): steer 0, gas 1, brake 2, steer with noise 5, position 8-9, speed 10 km/h,
  orientation 21-22, command 24). No segmentation.
- `collector`: carla-simulator/data-collector episodes (`episode_*/CentralRGB_*.png`,
  `CentralSemanticSeg_*.png` with the id in the red channel, `measurements_*.json`).
- `lyft`: the Lyft/Udacity perception challenge (`CameraRGB/*.png`, `CameraSeg/*.png`, id in the
  red channel); the ego hood, labelled Vehicles, is masked to None. No steering (stored as NaN).

Readers are liberal about key names and strict about content: every problem raises
ImportFailed naming the file.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np

from services.core.camera import Camera
from services.core.datasets import DatasetWriter
from services.core.labels import CARLA_LABELS, NUM_CARLA_LABELS

FORMATS = ("cil", "collector", "lyft")
REAL_CARLA_PAINT = "carla08"  # all three were recorded in CARLA 0.8, whose paint they show
VEHICLES = CARLA_LABELS.by_name("Vehicles").id


class ImportFailed(ValueError):
    """The source is not valid data of the format asked for; the message names the file."""


def number_in(name: str) -> int:
    found = re.findall(r"\d+", name)
    return int(found[-1]) if found else -1


def read_png(path: Path, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    image = cv2.imread(str(path), flags)
    if image is None:
        raise ImportFailed(f"{path}: not a readable image")
    return image


def semantic_from_png(path: Path) -> np.ndarray:
    """CARLA 0.8 writes the label id into the red channel."""
    bgr = read_png(path)
    ids = bgr[..., 2]
    if ids.max() >= NUM_CARLA_LABELS:
        raise ImportFailed(
            f"{path}: label id {int(ids.max())} in the red channel; CARLA 0.8 ids are 0..12 "
            "(CARLA 0.9.10+ data has 23 tags and needs a version-aware id map)"
        )
    return ids


def fit(rgb: np.ndarray, semantic: np.ndarray | None, size: tuple[int, int] | None):
    if size is None or (rgb.shape[1], rgb.shape[0]) == size:
        return rgb, semantic
    rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    if semantic is not None:
        semantic = cv2.resize(semantic, size, interpolation=cv2.INTER_NEAREST)
    return rgb, semantic


def hood_pixels(semantic: np.ndarray, labels: tuple[int, ...] = (VEHICLES,)) -> np.ndarray:
    """(H, W) bool: pixels of `labels` connected to the bottom edge, the ego's hood."""
    hood = np.isin(semantic, labels).astype(np.uint8)
    _, components = cv2.connectedComponents(hood, connectivity=4)
    bottom = np.unique(components[-1][hood[-1] > 0])
    return np.isin(components, bottom[bottom > 0])


def mask_hood(semantic: np.ndarray) -> np.ndarray:
    """Vehicles pixels connected to the bottom edge are the ego's hood: set them to None."""
    hood = hood_pixels(semantic)
    if not hood.any():
        return semantic
    out = semantic.copy()
    out[hood] = 0
    return out


# ---------------------------------------------------------------- CoRL2017 (CIL)


def cil_rows(source: Path, size) -> Iterator[dict[str, Any]]:
    files = sorted(source.glob("*.h5")) if source.is_dir() else [source]
    if not files:
        raise ImportFailed(f"{source}: no data_*.h5 files")
    for episode, path in enumerate(files):
        try:
            handle = h5py.File(path, "r")
        except OSError as err:
            raise ImportFailed(f"{path}: not HDF5 ({err})") from None
        with handle:
            if "rgb" not in handle or "targets" not in handle:
                raise ImportFailed(
                    f"{path}: needs datasets 'rgb' and 'targets', has {sorted(handle.keys())}"
                )
            rgb, targets = handle["rgb"], handle["targets"]
            if rgb.ndim != 4 or rgb.shape[3] != 3 or rgb.dtype != np.uint8:
                raise ImportFailed(
                    f"{path}: rgb is {rgb.shape} {rgb.dtype}, expected (N, 88, 200, 3) uint8"
                )
            if targets.ndim != 2 or targets.shape[1] < 25 or targets.shape[0] != rgb.shape[0]:
                raise ImportFailed(
                    f"{path}: targets is {targets.shape}, expected (N, 28) with N = {rgb.shape[0]}"
                )
            t = targets[:].astype(np.float64)
            if not np.isfinite(t[:, 0]).all() or np.abs(t[:, 0]).max() > 1.0 + 1e-6:
                raise ImportFailed(f"{path}: steer (column 0) outside [-1, 1] or not finite")
            for i in range(rgb.shape[0]):
                image, _ = fit(rgb[i], None, size)
                applied = t[i, 5] if abs(t[i, 5]) <= 1 and t.shape[1] > 5 else t[i, 0]
                yaw = -math.atan2(t[i, 22], t[i, 21]) if t.shape[1] > 22 else 0.0
                yield dict(
                    rgb=image,
                    steer=t[i, 0],
                    steer_applied=applied,
                    speed=t[i, 10] / 3.6,
                    episode=episode,
                    weather=-1,
                    seq=i,
                    sim_time_s=i * 0.1,
                    pose_x=t[i, 8],
                    pose_y=-t[i, 9],
                    pose_yaw=yaw,
                    town="",
                    command=int(t[i, 24]),
                )


# ---------------------------------------------------------------- data-collector


def find_value(data: Any, names: tuple[str, ...]) -> Any:
    """First value under any of `names`, searching nested objects breadth first."""
    queue = [data]
    while queue:
        item = queue.pop(0)
        if isinstance(item, dict):
            for name in names:
                if name in item and not isinstance(item[name], dict | list):
                    return item[name]
            queue.extend(v for v in item.values() if isinstance(v, dict))
    return None


def collector_rows(source: Path, size) -> Iterator[dict[str, Any]]:
    episodes = (
        sorted(p for p in source.iterdir() if p.is_dir() and "episode" in p.name)
        if source.is_dir()
        else []
    )
    if not episodes:
        raise ImportFailed(f"{source}: no episode_* folders")
    for episode_index, folder in enumerate(episodes):
        frames = sorted(folder.glob("CentralRGB_*.png"), key=lambda p: number_in(p.name))
        if not frames:
            raise ImportFailed(f"{folder}: no CentralRGB_*.png")
        weather = -1
        meta = folder / "metadata.json"
        if meta.exists():
            value = find_value(json.loads(meta.read_text()), ("weather", "WeatherId"))
            weather = int(value) if value is not None else -1
        for seq, rgb_path in enumerate(frames):
            n = rgb_path.name.split("_", 1)[1]
            seg_path = folder / f"CentralSemanticSeg_{n}"
            meas_path = folder / f"measurements_{n.rsplit('.', 1)[0]}.json"
            if not seg_path.exists():
                raise ImportFailed(f"{seg_path}: missing (every RGB frame needs its map)")
            if not meas_path.exists():
                raise ImportFailed(f"{meas_path}: missing")
            try:
                measurements = json.loads(meas_path.read_text())
            except json.JSONDecodeError as err:
                raise ImportFailed(f"{meas_path}: not JSON ({err})") from None
            steer = find_value(measurements, ("steer", "Steer"))
            if steer is None or not -1.0 <= float(steer) <= 1.0:
                raise ImportFailed(f"{meas_path}: no steer in [-1, 1] (found {steer!r})")
            noise = find_value(measurements, ("steer_noise", "steerNoise"))
            speed = find_value(measurements, ("forwardSpeed", "forward_speed", "speed"))
            rgb = read_png(rgb_path)[..., ::-1]
            semantic = semantic_from_png(seg_path)
            if semantic.shape != rgb.shape[:2]:
                raise ImportFailed(
                    f"{seg_path}: {semantic.shape} does not match the RGB {rgb.shape[:2]}"
                )
            sensor_size = (rgb.shape[1], rgb.shape[0])
            rgb, semantic = fit(np.ascontiguousarray(rgb), semantic, size)
            applied = float(noise) if noise is not None and -1 <= float(noise) <= 1 else steer
            yield dict(
                rgb=rgb,
                semantic=semantic,
                steer=float(steer),
                steer_applied=applied,
                speed=float(speed or 0.0),
                episode=episode_index,
                weather=weather,
                seq=seq,
                sim_time_s=seq * 0.1,
                town="",
                sensor_size=sensor_size,
            )


# ---------------------------------------------------------------- Lyft / Udacity


def lyft_rows(source: Path, size) -> Iterator[dict[str, Any]]:
    rgb_dir, seg_dir = source / "CameraRGB", source / "CameraSeg"
    for folder in (rgb_dir, seg_dir):
        if not folder.is_dir():
            raise ImportFailed(f"{folder}: missing (expected CameraRGB/ and CameraSeg/)")
    frames = sorted(rgb_dir.glob("*.png"), key=lambda p: (number_in(p.name), p.name))
    if not frames:
        raise ImportFailed(f"{rgb_dir}: no PNG files")
    for seq, rgb_path in enumerate(frames):
        seg_path = seg_dir / rgb_path.name
        if not seg_path.exists():
            raise ImportFailed(f"{seg_path}: missing (every RGB frame needs its map)")
        rgb = np.ascontiguousarray(read_png(rgb_path)[..., ::-1])
        semantic = semantic_from_png(seg_path)
        if semantic.shape != rgb.shape[:2]:
            raise ImportFailed(f"{seg_path}: {semantic.shape} does not match {rgb.shape[:2]}")
        sensor_size = (rgb.shape[1], rgb.shape[0])
        rgb, semantic = fit(rgb, mask_hood(semantic), size)
        yield dict(
            rgb=rgb,
            semantic=semantic,
            steer=math.nan,
            steer_applied=math.nan,
            speed=0.0,
            episode=0,
            weather=-1,
            seq=seq,
            sim_time_s=seq * 0.1,
            town="",
            sensor_size=sensor_size,
        )


def import_camera(kind: str, row: dict[str, Any]) -> Camera:
    """CoRL2017's frames are its 800x600 crop, resized; the others are whole sensor images
    (resized when --size asked for it)."""
    h, w = row["rgb"].shape[:2]
    if kind == "cil":
        return Camera.corl2017(w, h)
    sensor_w, sensor_h = row["sensor_size"]
    return Camera(width=w, height=h, sensor_width=sensor_w, sensor_height=sensor_h)


READERS: dict[str, tuple[Callable[..., Iterator[dict[str, Any]]], bool, bool]] = {
    # format: (rows, has semantic maps, has steering)
    "cil": (cil_rows, False, True),
    "collector": (collector_rows, True, True),
    "lyft": (lyft_rows, True, False),
}


def import_dataset(
    kind: str,
    source: str | Path,
    out: str | Path,
    size: tuple[int, int] | None = None,
    progress: Callable[[int], None] | None = None,
) -> int:
    """Convert `source` (format `kind`) into an slr dataset at `out`; returns the frame count.

    A failed import never leaves a half file under `out` (DatasetWriter writes `out.partial`)."""
    if kind not in READERS:
        raise ImportFailed(f"unknown format {kind!r}; known: {', '.join(FORMATS)}")
    source, out = Path(source), Path(out)
    if not source.exists():
        raise ImportFailed(f"{source}: no such file or folder")
    rows_of, has_semantic, has_steering = READERS[kind]
    writer = None
    count = 0
    try:
        for row in rows_of(source, size):
            if writer is None:
                writer = DatasetWriter(
                    out,
                    import_camera(kind, row),
                    source=f"slr import {kind}",
                    semantic=has_semantic,
                    paint=REAL_CARLA_PAINT,
                    extra_attrs={"imported_from": str(source), "has_steering": has_steering},
                )
            writer.append(**row)
            count += 1
            if progress is not None:
                progress(count)
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    if writer is None:
        raise ImportFailed(f"{source}: no frames")
    writer.close()
    return count
