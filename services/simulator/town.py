"""A drivable town: an OpenDRIVE road network with its lane graph, its ground rasterised into
materials (`ground.py`), its road paint (`paint.py`) and the props it is dressed with from a
seed (`props.py`). The renderer draws RGB and the semantic map from these same surfaces, so they
agree per pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from services.core.camera import DEFAULT_PAINT
from services.core.collect_spec import CARLA_TOWNS, check_town_name
from services.simulator.ground import (
    GROUND_LABEL,
    PAINT_FLAG,
    RES_M,
    Material,
    material_in,
    rasterise,
)
from services.simulator.lanes import LaneGraph
from services.simulator.opendrive import OpenDrive, read_opendrive
from services.simulator.paint import PaintField, build_paint_field, paint_lines
from services.simulator.procedural import procedural_network
from services.simulator.props import Dresser, Props

TOWNS_DIR = Path(__file__).resolve().parent / "towns"


@dataclass
class Town:
    name: str
    network: OpenDrive
    lanes: LaneGraph
    material: np.ndarray  # (rows, cols) uint8 Material, row = y, col = x; paint is not in it
    origin: tuple[float, float]  # world (x, y) of cell (0, 0)
    props: Props
    seed: int
    paint: PaintField

    @property
    def ground_label(self) -> np.ndarray:
        return GROUND_LABEL

    @cached_property
    def ground_codes(self) -> np.ndarray:
        """(rows, cols) uint8: the material, with PAINT_FLAG where paint may lie."""
        codes = self.material.copy()
        codes[self.paint.cells(self.material.shape)] |= PAINT_FLAG
        return codes

    def cell(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raster (row, col) of world points, clipped to the map."""
        rows, cols = self.material.shape
        col = np.clip(((x - self.origin[0]) / RES_M).astype(np.int32), 0, cols - 1)
        row = np.clip(((y - self.origin[1]) / RES_M).astype(np.int32), 0, rows - 1)
        return row, col

    @cached_property
    def on_road(self) -> np.ndarray:
        """(rows, cols) bool: cells a car may drive on."""
        return material_in(
            self.material,
            [Material.ASPHALT, Material.GUTTER, Material.PAINT_YELLOW, Material.PAINT_WHITE],
        )


def town_path(name: str) -> Path:
    path = TOWNS_DIR / f"{name}.xodr"
    if not path.exists():
        raise FileNotFoundError(
            f"unknown town {name!r}: expected {', '.join(CARLA_TOWNS)} or procedural:<seed>"
        )
    return path


def build_town(
    network: OpenDrive, seed: int = 0, name: str | None = None, paint: str = DEFAULT_PAINT
) -> Town:
    material, origin = rasterise(network)
    field_ = build_paint_field(paint_lines(network, paint), paint, origin, RES_M, material.shape)
    props = Dresser(network, material, origin, seed).dress()
    return Town(
        name or network.name, network, LaneGraph(network), material, origin, props, seed, field_
    )


def load_town(name: str, seed: int = 0, paint: str = DEFAULT_PAINT) -> Town:
    """`Town01`, `Town02` (CARLA's road networks) or `procedural:<seed>`, with a paint profile
    (`carla08` or `carla09`, see `paint.py`)."""
    check_town_name(name)
    if name.startswith("procedural:"):
        return build_town(procedural_network(int(name.partition(":")[2])), seed, name, paint)
    return build_town(read_opendrive(town_path(name)), seed, name, paint)
