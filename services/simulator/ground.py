"""The ground of a town: its OpenDRIVE road network rasterised into a top-down map of materials
(asphalt, gutter, sidewalk, curb, grass), each with its semantic label. Paint is not in the
raster: it is drawn exactly from the paint field (`paint.py`).
"""

from __future__ import annotations

from collections.abc import Callable
from enum import IntEnum

import cv2
import numpy as np

from services.core.labels import CARLA_LABELS
from services.simulator.lanes import sample_s, section_range
from services.simulator.opendrive import OpenDrive, Road

RES_M = 0.1  # raster cell size
PAINT_FLAG = 64  # bit 6 of a ground code: the cell is within reach of paint (materials < 64)
MARGIN_M = 45.0  # dressed ground around the road network


class Material(IntEnum):
    """Surface materials; `kernels.py` holds a copy of the ids as plain ints (a test checks)."""

    GRASS = 0
    ASPHALT = 1
    GUTTER = 2
    PAINT_YELLOW = 3
    PAINT_WHITE = 4
    SIDEWALK = 5
    CURB = 6
    # materials of standing things (boxes); their label comes from the prop
    FACADE = 7
    WALL = 8
    FENCE = 9
    FOLIAGE = 10
    METAL = 11
    SIGN = 12
    CAR = 13
    PERSON = 14
    BARK = 15


GROUND_LABEL = np.zeros(len(Material), dtype=np.uint8)
GROUND_LABEL[Material.GRASS] = CARLA_LABELS.by_name("Vegetation").id
GROUND_LABEL[[Material.ASPHALT, Material.GUTTER]] = CARLA_LABELS.by_name("Roads").id
GROUND_LABEL[[Material.PAINT_YELLOW, Material.PAINT_WHITE]] = CARLA_LABELS.by_name("RoadLines").id
GROUND_LABEL[[Material.SIDEWALK, Material.CURB]] = CARLA_LABELS.by_name("Sidewalks").id


def material_in(material: np.ndarray, members: list[Material]) -> np.ndarray:
    """(rows, cols) bool: the cells whose material is one of `members`, by a lookup per code
    (np.isin sorts the whole raster)."""
    lookup = np.zeros(256, dtype=bool)
    lookup[members] = True
    return lookup[material]


LANE_MATERIAL = {
    "driving": Material.ASPHALT,
    "shoulder": Material.GUTTER,
    "sidewalk": Material.SIDEWALK,
    "parking": Material.ASPHALT,
}

Borders = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]  # s -> (t_in, t_out)


def border_quads(
    road: Road, s: np.ndarray, t_in: np.ndarray, t_out: np.ndarray
) -> list[np.ndarray]:
    """Quads between two borders t_in(s), t_out(s) of a road, in world metres."""
    xi, yi = road.point(s, t_in)
    xo, yo = road.point(s, t_out)
    quads = np.stack(
        [
            np.stack([xi[:-1], yi[:-1]], 1),
            np.stack([xi[1:], yi[1:]], 1),
            np.stack([xo[1:], yo[1:]], 1),
            np.stack([xo[:-1], yo[:-1]], 1),
        ],
        axis=1,
    )
    return list(quads)


def strip_polygons(road: Road, index: int, t_of: Borders, step: float = 0.5) -> list[np.ndarray]:
    """Quads along one lane section between the borders t_of(s) = (t_in, t_out)."""
    s = sample_s(*section_range(road, index), step)
    return border_quads(road, s, *t_of(s))


def rasterise(network: OpenDrive) -> tuple[np.ndarray, tuple[float, float]]:
    """(rows, cols) uint8 Material with row = y, col = x, and the world (x, y) of cell (0, 0)."""
    x0, y0, x1, y1 = network.bounds
    if x1 <= x0 or y1 <= y0:  # no header bounds: measure the roads
        pts = np.concatenate(
            [
                np.stack(r.reference(np.linspace(0, r.length, 20))[:2], 1)
                for r in network.roads.values()
            ]
        )
        x0, y0 = pts.min(0)
        x1, y1 = pts.max(0)
    origin = (x0 - MARGIN_M, y0 - MARGIN_M)
    shape = (int((y1 - y0 + 2 * MARGIN_M) / RES_M) + 1, int((x1 - x0 + 2 * MARGIN_M) / RES_M) + 1)
    raster = np.full(shape, Material.GRASS, dtype=np.uint8)
    layers: dict[Material, list[np.ndarray]] = {m: [] for m in Material}
    for road in network.roads.values():
        for k, section in enumerate(road.sections):
            s = sample_s(*section_range(road, k), 0.25)
            borders = road.lane_borders(section, s)
            for lane in section.lanes.values():
                material = LANE_MATERIAL.get(lane.type)
                if material is None or lane.id == 0:
                    continue
                layers[material] += strip_polygons(
                    road,
                    k,
                    lambda ss, lid=lane.id, sec=section, r=road: r.lane_borders(sec, ss)[lid],
                )
                mark = lane.marks[0] if lane.marks else None
                if mark and mark.type == "curb":  # a kerb stone on the sidewalk side
                    outer = borders[lane.id][1]
                    kerb = outer + np.sign(lane.id) * 0.15  # a 0.3 m stone
                    layers[Material.CURB] += border_quads(road, s, kerb - 0.15, kerb + 0.15)
    # Connecting roads leave gaps between them: pave each junction's driving area as a whole.
    for junction_id in network.junctions:
        corners = [
            q
            for road in network.roads.values()
            if road.junction == junction_id
            for k, sec in enumerate(road.sections)
            for lane in sec.lanes.values()
            if lane.type == "driving"
            for q in strip_polygons(
                road, k, lambda ss, lid=lane.id, sec=sec, r=road: r.lane_borders(sec, ss)[lid], 1.0
            )
        ]
        if corners:
            hull = cv2.convexHull(np.concatenate(corners).astype(np.float32))[:, 0]
            cv2.fillConvexPoly(
                raster,
                np.round((hull - origin) / RES_M * 16).astype(np.int32),
                int(Material.ASPHALT),
                lineType=cv2.LINE_8,
                shift=4,
            )
    for material in (Material.SIDEWALK, Material.CURB, Material.GUTTER, Material.ASPHALT):
        polygons = layers[material]
        if polygons:
            # the quads at once, in sixteenths of a cell (fillPoly's shift)
            pixels = list(np.round((np.stack(polygons) - origin) / RES_M * 16).astype(np.int32))
            cv2.fillPoly(raster, pixels, int(material), lineType=cv2.LINE_8, shift=4)
    return raster, origin
