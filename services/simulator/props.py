"""What stands on a town's ground: boxes (buildings, walls, fences, hedges, poles, signs,
vehicles, pedestrians, tree trunks) and billboards (tree crowns), each carrying its semantic
label, and the dressing that places them procedurally and deterministically from a seed, as the
props of a CARLA 0.8 town.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, fields
from typing import NamedTuple

import cv2
import numpy as np

from services.core.labels import CARLA_LABELS
from services.simulator.ground import RES_M, Material, material_in
from services.simulator.lanes import sample_s, section_range
from services.simulator.opendrive import OpenDrive

Colour = tuple[int, int, int]


class PropRow(NamedTuple):
    """One prop, as built; `Props` holds many as columns of the same names."""

    x: float  # centre, m
    y: float
    yaw: float  # rad
    half_length: float  # along yaw
    half_width: float
    z0: float  # bottom height
    height: float
    label: int  # CARLA id
    material: int
    color: Colour
    billboard: bool  # a camera-facing disc (tree crowns) instead of a box


COLUMN_DTYPES = {"label": np.uint8, "material": np.uint8, "color": np.uint8, "billboard": bool}


@dataclass
class Props:
    """Props as parallel arrays (one row per prop), the layout the render kernels read."""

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
    billboard: np.ndarray  # bool

    @classmethod
    def empty(cls) -> Props:
        shapes = {"color": (0, 3)}
        return cls(
            **{
                name: np.zeros(shapes.get(name, 0), COLUMN_DTYPES.get(name, np.float64))
                for name in PropRow._fields
            }
        )

    @classmethod
    def from_rows(cls, rows: Sequence[PropRow]) -> Props:
        if not rows:
            return cls.empty()
        columns = {
            name: np.asarray(column, COLUMN_DTYPES.get(name, np.float64))
            for name, column in zip(PropRow._fields, zip(*rows, strict=True), strict=True)
        }
        columns["color"] = columns["color"].reshape(-1, 3)
        return cls(**columns)

    def __len__(self) -> int:
        return len(self.x)

    def concat(self, other: Props) -> Props:
        return Props(
            *(np.concatenate([getattr(self, f.name), getattr(other, f.name)]) for f in fields(self))
        )

    def counts(self) -> dict[str, int]:
        return {CARLA_LABELS[i].name: int((self.label == i).sum()) for i in np.unique(self.label)}


def box_row(
    x: float,
    y: float,
    yaw: float,
    length: float,
    width: float,
    height: float,
    label: str | int,
    material: Material,
    color: Sequence[int],
    z0: float = 0.0,
    billboard: bool = False,
) -> PropRow:
    """A prop of the given full size; `label` is a CARLA name or id."""
    return PropRow(
        x,
        y,
        yaw,
        length / 2,
        width / 2,
        z0,
        height,
        CARLA_LABELS.by_name(label).id if isinstance(label, str) else label,
        int(material),
        tuple(int(c) for c in color),
        billboard,
    )


FACADE_COLOURS: list[Colour] = [
    (170, 150, 130),
    (150, 120, 100),
    (190, 180, 160),
    (120, 110, 110),
    (200, 190, 170),
    (140, 90, 70),
    (175, 165, 150),
    (110, 100, 95),
]
CAR_COLOURS: list[Colour] = [
    (30, 30, 30),
    (200, 200, 205),
    (150, 20, 20),
    (20, 40, 120),
    (230, 230, 230),
    (90, 90, 95),
    (40, 90, 50),
    (180, 140, 30),
]
CLOTHES: list[Colour] = [
    (40, 40, 60),
    (120, 30, 30),
    (30, 70, 120),
    (200, 190, 170),
    (60, 60, 60),
    (150, 120, 60),
]


class SidewalkEdge(NamedTuple):
    """A sidewalk's outer border (the side away from the road), sampled every metre."""

    s: np.ndarray  # (n,) arc length along the road
    points: np.ndarray  # (n, 2) world metres
    normal: np.ndarray  # (n, 2) unit, pointing away from the road
    heading: np.ndarray  # (n,) the road's heading, rad


class Dresser:
    """Places props next to the roads, never on asphalt, paint or sidewalk, never overlapping."""

    def __init__(
        self, network: OpenDrive, material: np.ndarray, origin: tuple[float, float], seed: int
    ):
        self.network = network
        self.material = material
        self.origin = origin
        self.rng = np.random.default_rng(seed)
        self.paved = material != Material.GRASS  # nothing is built on roads and sidewalks
        self.road = ~material_in(material, [Material.GRASS, Material.SIDEWALK, Material.CURB])
        self.taken = np.zeros(material.shape, bool)  # footprints of placed props
        self.rows: list[PropRow] = []

    def free(
        self,
        x: float,
        y: float,
        yaw: float,
        length: float,
        width: float,
        pad: float = 0.3,
        on_sidewalk: bool = False,
    ) -> bool:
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

    def claim(self, x: float, y: float, yaw: float, length: float, width: float) -> None:
        corners = self.footprint(x, y, yaw, length, width)
        cells = np.round((corners - self.origin) / RES_M).astype(np.int32)
        cv2.fillConvexPoly(self.taken.view(np.uint8), cells, 1)

    @staticmethod
    def footprint(x: float, y: float, yaw: float, length: float, width: float) -> np.ndarray:
        c, s = math.cos(yaw), math.sin(yaw)
        dx = np.array([1, 1, -1, -1]) * length / 2
        dy = np.array([1, -1, -1, 1]) * width / 2
        return np.stack([x + c * dx - s * dy, y + s * dx + c * dy], 1)

    def place(self, row: PropRow, pad: float = 0.3, on_sidewalk: bool = False) -> bool:
        """Keep `row` if its footprint is free, and claim it."""
        if row.billboard or row.z0 > 2.0:  # crowns and lamp arms overhang freely
            self.rows.append(row)
            return True
        length, width = 2 * row.half_length, 2 * row.half_width
        if not self.free(row.x, row.y, row.yaw, length, width, pad, on_sidewalk):
            return False
        self.claim(row.x, row.y, row.yaw, length, width)
        self.rows.append(row)
        return True

    def edges(self) -> Iterator[SidewalkEdge]:
        """The outer border of every sidewalk outside junctions."""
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
                    yield SidewalkEdge(s, np.stack([ex, ey], 1), np.stack([nx, ny], 1), h)

    def dress(self) -> Props:
        rng = self.rng
        for sidewalk in self.edges():
            edge, normal = sidewalk.points, sidewalk.normal
            n = len(sidewalk.s)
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
            self.street_furniture(sidewalk)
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

    def car(self, x: float, y: float, yaw: float) -> None:
        colour = CAR_COLOURS[self.rng.integers(len(CAR_COLOURS))]
        self.place(box_row(x, y, yaw, 4.5, 1.85, 1.45, "Vehicles", Material.CAR, colour))

    def street_furniture(self, sidewalk: SidewalkEdge) -> None:
        """Lamps along the curb side of the sidewalk, benches, bins and boxes (CARLA's Other)
        at its back, a sign near each road end."""
        rng = self.rng
        n, normal, heading = len(sidewalk.s), sidewalk.normal, sidewalk.heading
        curb = sidewalk.points - normal * 3.4  # 0.6 m inside the 4 m sidewalk, from the road
        back = sidewalk.points - normal * 0.5
        for i in range(int(rng.integers(5, 20)), n, int(rng.integers(15, 40))):
            x, y = back[i]
            kind = int(rng.integers(3))
            size = ((1.6, 0.5, 0.8), (0.5, 0.5, 1.0), (0.8, 0.6, 1.3))[kind]  # bench, bin, box
            colour = ((120, 85, 60), (60, 90, 60), (70, 70, 140))[kind]
            self.place(
                box_row(x, y, heading[i], *size, "Other", Material.METAL, colour), on_sidewalk=True
            )
        for i in range(int(rng.integers(0, 10)), n, int(rng.integers(22, 32))):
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
        for i in (3, n - 4):
            if 0 <= i < n and rng.random() < 0.6:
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
