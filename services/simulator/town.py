"""A drivable town: the OpenDRIVE road network rasterised into a top-down material map, dressed
procedurally and deterministically from a seed with the props of a CARLA 0.8 town.

The ground is a raster of materials (asphalt, paint, sidewalk, curb, grass, ...), each with its
semantic label; everything that stands up is a box (buildings, walls, fences, hedges, poles,
signs, vehicles, pedestrians, tree trunks) or a billboard (tree crowns), carrying its label too.
The renderer draws RGB and the semantic map from these same surfaces, so they agree per pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from services.core.labels import CARLA_LABELS
from services.core.schemas import DEFAULT_PAINT
from services.simulator.lanes import LaneGraph, sample_s, section_range
from services.simulator.opendrive import OpenDrive, Road, read_opendrive
from services.simulator.paint import PaintField, build_paint_field, paint_lines

RES_M = 0.1  # raster cell size
PAINT_FLAG = 64  # bit 6 of a ground code: the cell is within reach of paint (materials < 64)
MARGIN_M = 45.0  # dressed ground around the road network
TOWNS_DIR = Path(__file__).resolve().parent / "towns"
CARLA_TOWNS = ("Town01", "Town02")

L = {label.name: label.id for label in CARLA_LABELS}


class Material(IntEnum):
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
GROUND_LABEL[Material.GRASS] = L["Vegetation"]
GROUND_LABEL[[Material.ASPHALT, Material.GUTTER]] = L["Roads"]
GROUND_LABEL[[Material.PAINT_YELLOW, Material.PAINT_WHITE]] = L["RoadLines"]
GROUND_LABEL[[Material.SIDEWALK, Material.CURB]] = L["Sidewalks"]


@dataclass
class Props:
    """Boxes standing on the ground, as parallel arrays (one row per box)."""

    x: np.ndarray  # centre, m
    y: np.ndarray
    yaw: np.ndarray  # rad
    half_length: np.ndarray  # along yaw
    half_width: np.ndarray
    z0: np.ndarray  # bottom height
    height: np.ndarray
    label: np.ndarray  # CARLA id
    material: np.ndarray
    color: np.ndarray  # (N, 3) uint8
    billboard: np.ndarray  # bool: a camera-facing disc (tree crowns) instead of a box

    @classmethod
    def empty(cls) -> Props:
        f = np.zeros(0)
        return cls(
            f,
            f,
            f,
            f,
            f,
            f,
            f,
            np.zeros(0, np.uint8),
            np.zeros(0, np.uint8),
            np.zeros((0, 3), np.uint8),
            np.zeros(0, bool),
        )

    @classmethod
    def from_rows(cls, rows: list[tuple]) -> Props:
        if not rows:
            return cls.empty()
        cols = list(zip(*rows, strict=True))
        return cls(
            *(np.asarray(c, dtype=np.float64) for c in cols[:7]),
            np.asarray(cols[7], np.uint8),
            np.asarray(cols[8], np.uint8),
            np.asarray(cols[9], np.uint8).reshape(-1, 3),
            np.asarray(cols[10], bool),
        )

    def __len__(self) -> int:
        return len(self.x)

    def concat(self, other: Props) -> Props:
        return Props(
            *(
                np.concatenate([getattr(self, f), getattr(other, f)])
                for f in self.__dataclass_fields__
            )
        )

    def counts(self) -> dict[str, int]:
        return {CARLA_LABELS[i].name: int((self.label == i).sum()) for i in np.unique(self.label)}


def box_row(x, y, yaw, length, width, height, label, material, color, z0=0.0, billboard=False):
    return (
        x,
        y,
        yaw,
        length / 2,
        width / 2,
        z0,
        height,
        L[label] if isinstance(label, str) else label,
        int(material),
        tuple(int(c) for c in color),
        billboard,
    )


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
    notes: dict = field(default_factory=dict)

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
        return np.isin(
            self.material,
            [Material.ASPHALT, Material.GUTTER, Material.PAINT_YELLOW, Material.PAINT_WHITE],
        )


# ---------------------------------------------------------------- rasterising the roads


def border_quads(road: Road, s: np.ndarray, t_in: np.ndarray, t_out: np.ndarray) -> list:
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


def strip_polygons(road: Road, index: int, t_of: callable, step: float = 0.5) -> list[np.ndarray]:
    """Quads along one lane section between the borders t_of(s) = (t_in, t_out)."""
    s = sample_s(*section_range(road, index), step)
    return border_quads(road, s, *t_of(s))


LANE_MATERIAL = {
    "driving": Material.ASPHALT,
    "shoulder": Material.GUTTER,
    "sidewalk": Material.SIDEWALK,
    "parking": Material.ASPHALT,
}


def rasterise(network: OpenDrive) -> tuple[np.ndarray, tuple[float, float]]:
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
            pixels = [np.round(((p - origin) / RES_M) * 16).astype(np.int32) for p in polygons]
            cv2.fillPoly(raster, pixels, int(material), lineType=cv2.LINE_8, shift=4)
    return raster, origin


# ---------------------------------------------------------------- dressing


FACADE_COLOURS = [
    (170, 150, 130),
    (150, 120, 100),
    (190, 180, 160),
    (120, 110, 110),
    (200, 190, 170),
    (140, 90, 70),
    (175, 165, 150),
    (110, 100, 95),
]
CAR_COLOURS = [
    (30, 30, 30),
    (200, 200, 205),
    (150, 20, 20),
    (20, 40, 120),
    (230, 230, 230),
    (90, 90, 95),
    (40, 90, 50),
    (180, 140, 30),
]
CLOTHES = [
    (40, 40, 60),
    (120, 30, 30),
    (30, 70, 120),
    (200, 190, 170),
    (60, 60, 60),
    (150, 120, 60),
]


class Dresser:
    """Places props next to the roads, never on asphalt, paint or sidewalk, never overlapping."""

    def __init__(self, network: OpenDrive, material: np.ndarray, origin, seed: int):
        self.network = network
        self.material = material
        self.origin = origin
        self.rng = np.random.default_rng(seed)
        self.paved = material != Material.GRASS  # nothing is built on roads and sidewalks
        self.road = ~np.isin(material, [Material.GRASS, Material.SIDEWALK, Material.CURB])
        self.taken = np.zeros(material.shape, bool)  # footprints of placed props
        self.rows: list[tuple] = []

    def free(self, x, y, yaw, length, width, pad=0.3, on_sidewalk=False) -> bool:
        corners = self.footprint(x, y, yaw, length + 2 * pad, width + 2 * pad)
        cells = np.round((corners - self.origin) / RES_M).astype(np.int32)
        mask = np.zeros((np.ptp(cells[:, 1]) + 3, np.ptp(cells[:, 0]) + 3), np.uint8)
        base = cells.min(0) - 1
        cv2.fillConvexPoly(mask, cells - base, 1)
        r0, c0 = base[1], base[0]
        rows, cols = self.taken.shape
        if r0 < 0 or c0 < 0 or r0 + mask.shape[0] > rows or c0 + mask.shape[1] > cols:
            return False
        window = (slice(r0, r0 + mask.shape[0]), slice(c0, c0 + mask.shape[1]))
        blocked = self.taken[window] | (self.road if on_sidewalk else self.paved)[window]
        return not (blocked & mask.astype(bool)).any()

    def claim(self, x, y, yaw, length, width) -> None:
        corners = self.footprint(x, y, yaw, length, width)
        cells = np.round((corners - self.origin) / RES_M).astype(np.int32)
        cv2.fillConvexPoly(self.taken.view(np.uint8), cells, 1)

    @staticmethod
    def footprint(x, y, yaw, length, width) -> np.ndarray:
        c, s = math.cos(yaw), math.sin(yaw)
        dx = np.array([1, 1, -1, -1]) * length / 2
        dy = np.array([1, -1, -1, 1]) * width / 2
        return np.stack([x + c * dx - s * dy, y + s * dx + c * dy], 1)

    def place(self, row: tuple, pad: float = 0.3, on_sidewalk: bool = False) -> bool:
        x, y, yaw, hl, hw = row[:5]
        if row[10] or row[5] > 2.0:  # crowns and lamp arms overhang freely
            self.rows.append(row)
            return True
        if not self.free(x, y, yaw, 2 * hl, 2 * hw, pad, on_sidewalk):
            return False
        self.claim(x, y, yaw, 2 * hl, 2 * hw)
        self.rows.append(row)
        return True

    def edges(self):
        """(road, points, outward normals, headings) along each sidewalk's outer border."""
        for road in self.network.roads.values():
            if road.in_junction:
                continue
            for k, section in enumerate(road.sections):
                for lane in section.lanes.values():
                    if lane.type != "sidewalk":
                        continue
                    s = sample_s(*section_range(road, k), 1.0)
                    _, outer = road.lane_borders(section, s)[lane.id]
                    x, y, h = road.reference(s)
                    side = float(np.sign(lane.id))
                    nx, ny = -np.sin(h) * side, np.cos(h) * side
                    ex, ey = x + outer * -np.sin(h), y + outer * np.cos(h)
                    yield road, lane, s, np.stack([ex, ey], 1), np.stack([nx, ny], 1), h, side

    def dress(self) -> Props:
        rng = self.rng
        for road, _lane, s, edge, normal, heading, side in self.edges():
            n = len(s)
            i = int(rng.integers(0, 6))
            while i < n - 4:
                kind = rng.choice(
                    ["building", "building", "wall", "fence", "hedge", "open"],
                    p=[0.3, 0.15, 0.15, 0.15, 0.13, 0.12],
                )
                span = int(rng.integers(8, 26))
                j = min(n - 1, i + span)
                p0, p1 = edge[i], edge[j]
                mid, nrm = (p0 + p1) / 2, normal[(i + j) // 2]
                yaw = math.atan2(p1[1] - p0[1], p1[0] - p0[0])
                length = float(np.linalg.norm(p1 - p0))
                if kind == "building":
                    depth = float(rng.uniform(8, 18))
                    setback = float(rng.uniform(1.0, 6.0))
                    c = mid + nrm * (setback + depth / 2)
                    self.place(
                        box_row(
                            c[0],
                            c[1],
                            yaw,
                            length - 1.0,
                            depth,
                            float(rng.uniform(5, 16)),
                            "Buildings",
                            Material.FACADE,
                            FACADE_COLOURS[rng.integers(len(FACADE_COLOURS))],
                        )
                    )
                elif kind in ("wall", "fence", "hedge"):
                    label, material, height, colour = {
                        "wall": ("Walls", Material.WALL, rng.uniform(1.2, 2.6), (150, 140, 130)),
                        "fence": ("Fences", Material.FENCE, rng.uniform(0.9, 1.6), (120, 100, 80)),
                        "hedge": (
                            "Vegetation",
                            Material.FOLIAGE,
                            rng.uniform(0.8, 1.8),
                            (50, 95, 40),
                        ),
                    }[kind]
                    thickness = 0.3 if kind != "hedge" else 1.0
                    for a in range(i, j, 5):  # short segments keep the painter's order honest
                        b = min(j, a + 5)
                        q0, q1 = edge[a], edge[b]
                        c = (q0 + q1) / 2 + normal[a] * (thickness / 2 + 0.2)
                        self.place(
                            box_row(
                                c[0],
                                c[1],
                                yaw,
                                float(np.linalg.norm(q1 - q0)),
                                thickness,
                                float(height),
                                label,
                                material,
                                colour,
                            ),
                            pad=0.0,
                        )
                    if rng.random() < 0.5:
                        self.tree(mid + nrm * float(rng.uniform(3, 7)))
                else:
                    for _ in range(int(rng.integers(1, 4))):
                        self.tree(
                            mid
                            + nrm * float(rng.uniform(2, 9))
                            + (p1 - p0) * float(rng.uniform(-0.4, 0.4))
                        )
                    if rng.random() < 0.4:
                        c = mid + nrm * float(rng.uniform(3.5, 6))
                        self.car(c[0], c[1], yaw + float(rng.choice([0, math.pi])))
                i = j + int(rng.integers(1, 4))
            self.street_furniture(road, s, edge, normal, heading, side)
        self.fill_background()
        return Props.from_rows(self.rows)

    def tree(self, c: np.ndarray) -> None:
        rng = self.rng
        trunk = float(rng.uniform(2.0, 3.5))
        if not self.place(
            box_row(c[0], c[1], 0.0, 0.35, 0.35, trunk, "Vegetation", Material.BARK, (90, 70, 50))
        ):
            return
        radius = float(rng.uniform(1.5, 3.2))
        green = (int(rng.integers(40, 80)), int(rng.integers(90, 140)), int(rng.integers(30, 60)))
        self.place(
            box_row(
                c[0],
                c[1],
                0.0,
                2 * radius,
                2 * radius,
                2 * radius * 0.9,
                "Vegetation",
                Material.FOLIAGE,
                green,
                z0=trunk - 0.4,
                billboard=True,
            )
        )

    def car(self, x, y, yaw) -> None:
        colour = CAR_COLOURS[self.rng.integers(len(CAR_COLOURS))]
        self.place(box_row(x, y, yaw, 4.5, 1.85, 1.45, "Vehicles", Material.CAR, colour))

    def street_furniture(self, road, s, edge, normal, heading, side) -> None:
        """Lamps along the curb side of the sidewalk, benches, bins and boxes (CARLA's Other)
        at its back, a sign near each road end."""
        rng = self.rng
        curb = edge - normal * 3.4  # 0.6 m inside the 4 m sidewalk, from the road
        back = edge - normal * 0.5
        for i in range(int(rng.integers(5, 20)), len(s), int(rng.integers(15, 40))):
            x, y = back[i]
            kind = int(rng.integers(3))
            size = ((1.6, 0.5, 0.8), (0.5, 0.5, 1.0), (0.8, 0.6, 1.3))[kind]  # bench, bin, box
            colour = ((120, 85, 60), (60, 90, 60), (70, 70, 140))[kind]
            self.place(
                box_row(x, y, heading[i], *size, "Other", Material.METAL, colour), on_sidewalk=True
            )
        for i in range(int(rng.integers(0, 10)), len(s), int(rng.integers(22, 32))):
            x, y = curb[i]
            if self.place(
                box_row(x, y, 0.0, 0.2, 0.2, 6.5, "Poles", Material.METAL, (110, 110, 115)),
                on_sidewalk=True,
            ):
                arm = curb[i] - normal[i] * 0.9
                self.place(
                    box_row(
                        arm[0],
                        arm[1],
                        heading[i],
                        0.4,
                        1.8,
                        0.25,
                        "Poles",
                        Material.METAL,
                        (90, 90, 95),
                        z0=6.2,
                    )
                )
        for i in (3, len(s) - 4):
            if 0 <= i < len(s) and rng.random() < 0.6:
                x, y = curb[i] + normal[i] * 1.5
                if self.place(
                    box_row(x, y, 0.0, 0.12, 0.12, 2.4, "Poles", Material.METAL, (120, 120, 125)),
                    on_sidewalk=True,
                ):
                    # the board faces oncoming traffic: its broad side across the road
                    self.rows.append(
                        box_row(
                            x,
                            y,
                            heading[i] + math.pi / 2,
                            0.75,
                            0.06,
                            0.75,
                            "TrafficSigns",
                            Material.SIGN,
                            (200, 30, 30),
                            z0=1.9,
                        )
                    )

    def fill_background(self) -> None:
        """Trees and houses on the open land away from the streets."""
        rng = self.rng
        rows, cols = self.taken.shape
        for _ in range(int(rows * cols * RES_M**2 / 900)):
            x = self.origin[0] + rng.uniform(0, cols * RES_M)
            y = self.origin[1] + rng.uniform(0, rows * RES_M)
            if rng.random() < 0.7:
                self.tree(np.array([x, y]))
            else:
                yaw = float(rng.uniform(0, math.pi))
                self.place(
                    box_row(
                        x,
                        y,
                        yaw,
                        float(rng.uniform(8, 16)),
                        float(rng.uniform(8, 14)),
                        float(rng.uniform(4, 10)),
                        "Buildings",
                        Material.FACADE,
                        FACADE_COLOURS[rng.integers(len(FACADE_COLOURS))],
                    ),
                    pad=2.0,
                )


def check_town_name(name: str) -> str:
    """The name if it is a town we can build; ValueError naming the choices otherwise."""
    if name in CARLA_TOWNS:
        return name
    kind, sep, seed = name.partition(":")
    if kind == "procedural" and sep and seed.isdigit():
        return name
    raise ValueError(
        f"unknown town {name!r}: expected {', '.join(CARLA_TOWNS)} or procedural:<seed>"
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
        from services.simulator.procedural import procedural_network

        return build_town(procedural_network(int(name.partition(":")[2])), seed, name, paint)
    return build_town(read_opendrive(town_path(name)), seed, name, paint)
