"""Road paint: which lines a town's roads carry (the paint profile), and an exact per-point
test of that paint for the renderer.

Profiles:
- `carla08` (the default): CARLA 0.8's Town01/Town02, as the paper saw them. The centre of every
  two-way road outside junctions carries a continuous double solid yellow line; other marks of
  the OpenDRIVE file are kept as written.
- `carla09`: the OpenDRIVE marks as written. CARLA's 0.9.5 content changed the centre line of
  Town01/Town02 to one broken yellow line (carla-simulator/carla pull request 1455), and the
  OpenDRIVE files we read are of that later content.

Why analytic: paint lines are 0.10-0.125 m wide, and the ground raster's 0.1 m cells would
quantise them to one or two cells (0.1 or 0.2 m, jagged on curves and diagonals). Instead, every
raster cell within reach of a line stores that line's frame at the cell centre (lateral offset,
arc length, normal), so the renderer computes the exact offset and arc length of each pixel's
ground point and tests it against the line's stripes. Curvature within a cell is neglected
(radii of 13 m and more: under a millimetre), and a line's ends are exact to half a cell.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.core.schemas import PAINT_PROFILES
from services.simulator.lanes import sample_s, section_range
from services.simulator.opendrive import OpenDrive, Road, RoadMark

DASH_ON_M, DASH_PERIOD_M = 3.0, 9.0  # a broken line: 3 m painted, 6 m gap
STEP_M = 0.25  # polyline step along a line (chord error under 1 mm at 13 m radius)
CARLA08_WIDTH_M = (0.10, 0.125)  # each of the double line's two lines, from the mark's width
CARLA08_GAP_M = 0.12  # between the two lines
YELLOW, WHITE = 0, 1


def check_paint(name: str) -> str:
    if name not in PAINT_PROFILES:
        raise ValueError(f"unknown paint profile {name!r}; known: {', '.join(PAINT_PROFILES)}")
    return name


@dataclass(frozen=True)
class Stripe:
    offset_m: float  # of the stripe's centre from the line, positive to the left
    width_m: float
    broken: bool


@dataclass(frozen=True)
class LineStyle:
    """The stripes painted along one line, and their colour."""

    stripes: tuple[Stripe, ...]
    colour: int  # YELLOW | WHITE

    @property
    def reach_m(self) -> float:
        return max(abs(s.offset_m) + s.width_m / 2 for s in self.stripes)


@dataclass
class PaintLine:
    points: np.ndarray  # (N, 2) the line, world metres, in the road's +s direction
    s: np.ndarray  # (N,) the road's s at each point: broken lines keep the road's dash phase
    style: LineStyle


def style_of(mark: RoadMark) -> LineStyle | None:
    """An OpenDRIVE mark as written: solid, broken, or two parts (`solid solid`, ...)."""
    parts = mark.type.split()
    if not parts or any(p not in ("solid", "broken") for p in parts) or len(parts) > 2:
        return None
    width = max(mark.width, 0.1)
    offsets = [0.0] if len(parts) == 1 else [width * 0.75, -width * 0.75]
    stripes = tuple(
        Stripe(offset, width, part == "broken") for part, offset in zip(parts, offsets, strict=True)
    )
    return LineStyle(stripes, YELLOW if mark.color == "yellow" else WHITE)


def carla08_centre(mark: RoadMark | None) -> LineStyle:
    """Two solid yellow lines of the painted mark's width (clipped to 0.10-0.125 m), 0.12 m
    apart; 0.125 m (the files' centre-line width) where the file paints none."""
    painted = mark is not None and mark.type not in ("none", "curb") and mark.width > 0
    width = float(np.clip(mark.width if painted else CARLA08_WIDTH_M[1], *CARLA08_WIDTH_M))
    offset = (CARLA08_GAP_M + width) / 2
    return LineStyle((Stripe(offset, width, False), Stripe(-offset, width, False)), YELLOW)


def mark_spans(marks: tuple[RoadMark, ...], start: float, end: float):
    """(s0, s1, mark) for each mark of a lane section: a mark holds until the next begins."""
    for k, mark in enumerate(marks):
        s0 = start + mark.s
        s1 = start + marks[k + 1].s if k + 1 < len(marks) else end
        if s1 > s0:
            yield s0, min(s1, end), mark


def line_along(road: Road, section, border: tuple[int, int], s0, s1, style) -> PaintLine | None:
    """The line along one lane border (lane id, 0 inner | 1 outer) from s0 to s1."""
    if style is None or s1 - s0 < STEP_M:
        return None
    s = sample_s(s0, s1, STEP_M)
    lane_id, side = border
    x, y = road.point(s, road.lane_borders(section, s)[lane_id][side])
    return PaintLine(np.stack([x, y], 1), s, style)


def road_lines(road: Road, profile: str) -> list[PaintLine]:
    if road.in_junction:  # CARLA paints no lines inside junctions
        return []
    lines = []
    for k, section in enumerate(road.sections):
        start, end = section_range(road, k)
        driving = {lane.id for lane in section.lanes.values() if lane.type == "driving"}
        two_way = any(i > 0 for i in driving) and any(i < 0 for i in driving)
        centre = section.lanes.get(0)
        centre_marks = centre.marks if centre else ()
        if profile == "carla08" and two_way:
            style = carla08_centre(centre_marks[0] if centre_marks else None)
            lines.append(line_along(road, section, (0, 0), start, end, style))
        else:
            for s0, s1, mark in mark_spans(centre_marks, start, end):
                lines.append(line_along(road, section, (0, 0), s0, s1, style_of(mark)))
        for lane in section.lanes.values():
            if lane.type == "driving" and lane.id != 0:
                for s0, s1, mark in mark_spans(lane.marks, start, end):
                    lines.append(line_along(road, section, (lane.id, 1), s0, s1, style_of(mark)))
    return [line for line in lines if line is not None]


def paint_lines(network: OpenDrive, profile: str) -> list[PaintLine]:
    check_paint(profile)
    return [line for road in network.roads.values() for line in road_lines(road, profile)]


@dataclass
class PaintField:
    """The line frame at the centre of every raster cell within reach of paint, sorted by cell
    (row * cols + col), and the styles as flat tables for the compiled renderer."""

    profile: str
    keys: np.ndarray  # (K,) int64
    offset: np.ndarray  # (K,) float32: lateral offset of the cell centre from its line
    arc: np.ndarray  # (K,) float32: the road's s at the cell centre
    normal: np.ndarray  # (K, 2) float32: unit normal of the line (+offset side)
    style: np.ndarray  # (K,) int16
    stripe_offset: np.ndarray  # (styles, 2) float64
    stripe_half_width: np.ndarray  # (styles, 2) float64; -1 where a style has one stripe
    stripe_broken: np.ndarray  # (styles, 2) bool
    colour: np.ndarray  # (styles,) uint8 YELLOW | WHITE

    def cells(self, shape: tuple[int, int]) -> np.ndarray:
        """(rows, cols) bool: the cells that need the exact test."""
        mask = np.zeros(shape[0] * shape[1], bool)
        mask[self.keys] = True
        return mask.reshape(shape)


def build_paint_field(
    lines: list[PaintLine], profile: str, origin: tuple[float, float], res_m: float, shape
) -> PaintField:
    """Every cell within reach of a line (its stripes plus half a cell diagonal), with the
    frame of the nearest line at the cell centre."""
    styles: list[LineStyle] = []
    style_index: dict[LineStyle, int] = {}
    keys, offsets, arcs, normals, style_ids, distances = [], [], [], [], [], []
    rows, cols = shape
    half_diagonal = res_m * np.sqrt(0.5)
    for line in lines:
        if line.style not in style_index:
            style_index[line.style] = len(styles)
            styles.append(line.style)
        reach = line.style.reach_m + half_diagonal
        a, b = line.points[:-1], line.points[1:]
        seg = b - a
        length = np.hypot(seg[:, 0], seg[:, 1])
        keep = length > 1e-9
        a, seg, length, s0 = a[keep], seg[keep], length[keep], line.s[:-1][keep]
        tangent = seg / length[:, None]
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)  # left of travel along +s
        lo = np.minimum(a, a + seg) - reach
        window = int(np.ceil((length.max() + 2 * reach) / res_m)) + 2
        grid = np.stack(np.meshgrid(np.arange(window), np.arange(window)), -1).reshape(-1, 2)
        base = np.floor((lo - origin) / res_m).astype(np.int64)  # (M, 2) col, row
        cell = base[:, None, :] + grid[None, :, :]  # (M, W*W, 2)
        centre = np.asarray(origin) + (cell + 0.5) * res_m
        rel = centre - a[:, None, :]
        along = (rel * tangent[:, None, :]).sum(-1)
        across = (rel * normal[:, None, :]).sum(-1)
        beyond = np.maximum(0.0, np.maximum(-along, along - length[:, None]))
        near = (np.abs(across) <= reach) & (beyond <= half_diagonal)
        near &= (cell[..., 0] >= 0) & (cell[..., 0] < cols) & (cell[..., 1] >= 0)
        near &= cell[..., 1] < rows
        m, c = np.nonzero(near)
        keys.append(cell[m, c, 1] * cols + cell[m, c, 0])
        offsets.append(across[m, c])
        arcs.append(s0[m] + along[m, c])
        normals.append(normal[m])
        style_ids.append(np.full(len(m), style_index[line.style]))
        distances.append(np.hypot(across[m, c], beyond[m, c]))
    if keys:
        key = np.concatenate(keys)
        order = np.lexsort((np.concatenate(distances), key))  # by cell, nearest line first
        key = key[order]
        first = np.ones(len(key), bool)
        first[1:] = key[1:] != key[:-1]
        pick = order[first]
        key = key[first]
    else:
        key, pick = np.zeros(0, np.int64), np.zeros(0, np.int64)

    def cat(parts, dtype, width=None):
        if not parts:
            return np.zeros((0, width) if width else 0, dtype)
        return np.concatenate(parts)[pick].astype(dtype)

    n = max(1, len(styles))
    stripe_offset = np.zeros((n, 2))
    stripe_half_width = np.full((n, 2), -1.0)  # no second stripe: nothing is within -1 m
    stripe_broken = np.zeros((n, 2), bool)
    colour = np.zeros(n, np.uint8)
    for i, style in enumerate(styles):
        colour[i] = style.colour
        for k, stripe in enumerate(style.stripes):
            stripe_offset[i, k] = stripe.offset_m
            stripe_half_width[i, k] = stripe.width_m / 2
            stripe_broken[i, k] = stripe.broken
    return PaintField(
        profile=profile,
        keys=key.astype(np.int64),
        offset=cat(offsets, np.float32),
        arc=cat(arcs, np.float32),
        normal=cat(normals, np.float32, 2),
        style=cat(style_ids, np.int16),
        stripe_offset=stripe_offset,
        stripe_half_width=stripe_half_width,
        stripe_broken=stripe_broken,
        colour=colour,
    )
