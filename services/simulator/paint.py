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

from services.core.camera import check_paint
from services.simulator.lanes import sample_s, section_range
from services.simulator.opendrive import OpenDrive, Road, RoadMark

DASH_ON_M, DASH_PERIOD_M = 3.0, 9.0  # a broken line: 3 m painted, 6 m gap
STEP_M = 0.25  # polyline step along a line (chord error under 1 mm at 13 m radius)
CARLA08_WIDTH_M = (0.10, 0.125)  # each of the double line's two lines, from the mark's width
CARLA08_GAP_M = 0.12  # between the two lines
YELLOW, WHITE = 0, 1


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


TILE_BITS = 3  # the field is bucketed in tiles of 8 x 8 raster cells


@dataclass
class PaintField:
    """The line frame at the centre of every raster cell within reach of paint, bucketed by
    tile of 8 x 8 cells so that the renderer finds a cell's entry in a few steps, and the
    styles as flat tables for the compiled renderer."""

    profile: str
    tiles_per_row: int
    tile_start: np.ndarray  # (tiles + 1,) int32: tile t's entries are tile_start[t] .. [t + 1]
    local: np.ndarray  # (K,) uint8: the cell within its tile (row % 8 * 8 + col % 8), sorted
    frame: np.ndarray  # (K, 4) float32 at the cell centre: offset from the line, the road's s,
    #   the line's unit normal (nx, ny) pointing to +offset
    style: np.ndarray  # (K,) int16
    stripe_offset: np.ndarray  # (styles, 2) float64
    stripe_half_width: np.ndarray  # (styles, 2) float64; -1 where a style has one stripe
    stripe_broken: np.ndarray  # (styles, 2) bool
    colour: np.ndarray  # (styles,) uint8 YELLOW | WHITE

    def __len__(self) -> int:
        return len(self.local)

    def cells(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of every cell in the field."""
        tile = np.repeat(np.arange(len(self.tile_start) - 1), np.diff(self.tile_start))
        size = 1 << TILE_BITS
        row = (tile // self.tiles_per_row) * size + self.local // size
        col = (tile % self.tiles_per_row) * size + self.local % size
        return row, col


def line_cells(line: PaintLine, origin, res_m: float, shape) -> tuple[np.ndarray, ...]:
    """(row, col, frame (n, 4), distance) of every cell within reach of one line: its stripes
    plus half a cell diagonal across, half a diagonal beyond its ends."""
    half_diagonal = res_m * np.sqrt(0.5)
    reach = line.style.reach_m + half_diagonal
    a, b = line.points[:-1], line.points[1:]
    length = np.hypot(*(b - a).T)
    keep = length > 1e-9
    a, seg, length, s0 = a[keep], (b - a)[keep], length[keep], line.s[:-1][keep]
    tangent = seg / length[:, None]
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)  # left of travel along +s
    window = int(np.ceil((length.max() + 2 * reach) / res_m)) + 2
    grid = np.stack(np.meshgrid(np.arange(window), np.arange(window)), -1).reshape(-1, 2)
    base = np.floor((np.minimum(a, a + seg) - reach - origin) / res_m).astype(np.int64)
    cell = base[:, None, :] + grid[None, :, :]  # (segments, window^2, 2): col, row
    rel = np.asarray(origin) + (cell + 0.5) * res_m - a[:, None, :]
    along = (rel * tangent[:, None, :]).sum(-1)
    across = (rel * normal[:, None, :]).sum(-1)
    beyond = np.maximum(0.0, np.maximum(-along, along - length[:, None]))
    inside = (cell >= 0).all(-1) & (cell[..., 1] < shape[0]) & (cell[..., 0] < shape[1])
    m, c = np.nonzero(inside & (np.abs(across) <= reach) & (beyond <= half_diagonal))
    frame = np.stack([across[m, c], s0[m] + along[m, c], normal[m, 0], normal[m, 1]], 1)
    return cell[m, c, 1], cell[m, c, 0], frame, np.hypot(across[m, c], beyond[m, c])


def build_paint_field(
    lines: list[PaintLine], profile: str, origin: tuple[float, float], res_m: float, shape
) -> PaintField:
    """Every cell within reach of a line, with the frame of the nearest line at its centre."""
    styles = list(dict.fromkeys(line.style for line in lines))
    parts = [(*line_cells(line, origin, res_m, shape), styles.index(line.style)) for line in lines]
    parts = [p for p in parts if len(p[0])]
    size = 1 << TILE_BITS
    tiles_per_row = -(-shape[1] // size)
    tiles = -(-shape[0] // size) * tiles_per_row
    if parts:
        row = np.concatenate([p[0] for p in parts])
        col = np.concatenate([p[1] for p in parts])
        frame = np.concatenate([p[2] for p in parts])
        distance = np.concatenate([p[3] for p in parts])
        style = np.concatenate([np.full(len(p[0]), p[4], np.int16) for p in parts])
    else:
        row = col = np.zeros(0, np.int64)
        frame, distance, style = np.zeros((0, 4)), np.zeros(0), np.zeros(0, np.int16)
    tile = (row // size) * tiles_per_row + col // size
    local = (row % size) * size + col % size
    order = np.lexsort((distance, local, tile))  # by tile, by cell, the nearest line first
    tile, local = tile[order], local[order]
    first = np.ones(len(order), bool)
    first[1:] = (tile[1:] != tile[:-1]) | (local[1:] != local[:-1])
    pick, tile = order[first], tile[first]
    n = max(1, len(styles))
    stripe_offset = np.zeros((n, 2))
    stripe_half_width = np.full((n, 2), -1.0)  # no second stripe: nothing is within -1 m
    stripe_broken = np.zeros((n, 2), bool)
    for i, line_style in enumerate(styles):
        for k, stripe in enumerate(line_style.stripes):
            stripe_offset[i, k] = stripe.offset_m
            stripe_half_width[i, k] = stripe.width_m / 2
            stripe_broken[i, k] = stripe.broken
    return PaintField(
        profile=profile,
        tiles_per_row=tiles_per_row,
        tile_start=np.concatenate([[0], np.cumsum(np.bincount(tile, minlength=tiles))]).astype(
            np.int32
        ),
        local=local[first].astype(np.uint8),
        frame=frame[pick].astype(np.float32),
        style=style[pick],
        stripe_offset=stripe_offset,
        stripe_half_width=stripe_half_width,
        stripe_broken=stripe_broken,
        colour=np.array([st.colour for st in styles] or [YELLOW], np.uint8),
    )
