"""A reader for the OpenDRIVE 1.4 subset CARLA's towns use: line and arc geometry, lane offsets,
lanes with polynomial widths, road marks, road links and junction connections.

Coordinates stay in OpenDRIVE's right-handed frame (x east, y north). CARLA's world frame is
left-handed: a CARLA location is (x, -y) of ours.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class OpenDriveError(ValueError):
    """The file is not OpenDRIVE we can read; the message says where and why."""


@dataclass(frozen=True)
class Poly3:
    """a + b ds + c ds^2 + d ds^3 from `s` on (OpenDRIVE's width, laneOffset, ... records)."""

    s: float
    a: float
    b: float = 0.0
    c: float = 0.0
    d: float = 0.0

    def __call__(self, s: np.ndarray) -> np.ndarray:
        ds = s - self.s
        return self.a + ds * (self.b + ds * (self.c + ds * self.d))


def piecewise(records: list[Poly3], s: np.ndarray) -> np.ndarray:
    """Evaluate a list of Poly3 records, each valid from its `s` to the next one's."""
    s = np.asarray(s, dtype=np.float64)
    if not records:
        return np.zeros_like(s)
    starts = np.array([r.s for r in records])
    index = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(records) - 1)
    out = np.empty_like(s)
    for i, record in enumerate(records):
        mask = index == i
        if mask.any():
            out[mask] = record(s[mask])
    return out


@dataclass(frozen=True)
class Geometry:
    s: float
    x: float
    y: float
    hdg: float
    length: float
    curvature: float = 0.0  # 0 for a line

    def at(self, ds: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, heading) at distances `ds` from this record's start."""
        k = self.curvature
        heading = self.hdg + k * ds
        if abs(k) < 1e-12:
            return self.x + ds * math.cos(self.hdg), self.y + ds * math.sin(self.hdg), heading
        x = self.x + (np.sin(heading) - math.sin(self.hdg)) / k
        y = self.y - (np.cos(heading) - math.cos(self.hdg)) / k
        return x, y, heading


@dataclass(frozen=True)
class RoadMark:
    s: float  # relative to the lane section
    type: str  # none, solid, broken, "solid solid", "broken solid", curb, ...
    color: str
    width: float


@dataclass(frozen=True)
class Lane:
    id: int
    type: str  # driving, shoulder, sidewalk, none, ...
    widths: tuple[Poly3, ...]  # s relative to the lane section
    marks: tuple[RoadMark, ...]
    predecessor: int | None
    successor: int | None


@dataclass(frozen=True)
class LaneSection:
    s: float
    lanes: dict[int, Lane]  # left > 0, centre 0, right < 0

    def ordered(self, side: int) -> list[Lane]:
        """Lanes of one side (1 left, -1 right), from the centre outwards."""
        ids = sorted((i for i in self.lanes if i * side > 0), key=abs)
        return [self.lanes[i] for i in ids]


@dataclass(frozen=True)
class Link:
    element_type: str  # road | junction
    element_id: str
    contact_point: str | None  # start | end, for roads


@dataclass
class Road:
    id: str
    name: str
    length: float
    junction: str  # "-1" outside junctions
    predecessor: Link | None
    successor: Link | None
    geometries: list[Geometry]
    lane_offsets: list[Poly3]
    sections: list[LaneSection]

    @property
    def in_junction(self) -> bool:
        return self.junction != "-1"

    def reference(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, heading) of the reference line at `s`."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        starts = np.array([g.s for g in self.geometries])
        index = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(starts) - 1)
        x, y, h = np.empty_like(s), np.empty_like(s), np.empty_like(s)
        for i, geometry in enumerate(self.geometries):
            mask = index == i
            if mask.any():
                x[mask], y[mask], h[mask] = geometry.at(s[mask] - geometry.s)
        return x, y, h

    def lane_borders(
        self, section: LaneSection, s: np.ndarray
    ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """{lane id: (inner t, outer t)} for every lane of a section at `s` (t > 0 is left)."""
        offset = piecewise(self.lane_offsets, s)
        ds = s - section.s
        borders: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for side in (1, -1):
            inner = offset
            for lane in section.ordered(side):
                outer = inner + side * piecewise(list(lane.widths), ds)
                borders[lane.id] = (inner, outer)
                inner = outer
        borders[0] = (offset, offset)
        return borders

    def point(self, s: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World (x, y) at road coordinates (s, t)."""
        x, y, h = self.reference(s)
        return x - t * np.sin(h), y + t * np.cos(h)


@dataclass(frozen=True)
class Connection:
    id: str
    incoming_road: str
    connecting_road: str
    contact_point: str  # where the connecting road is entered: start | end
    lane_links: tuple[tuple[int, int], ...]  # (incoming lane, connecting lane)


@dataclass
class OpenDrive:
    name: str
    roads: dict[str, Road]
    junctions: dict[str, list[Connection]]
    bounds: tuple[float, float, float, float] = field(default=(0.0, 0.0, 0.0, 0.0))  # x0 y0 x1 y1


# ---------------------------------------------------------------- parsing


def _float(element: ET.Element, name: str, where: str, default: float | None = None) -> float:
    raw = element.get(name)
    if raw is None:
        if default is not None:
            return default
        raise OpenDriveError(f"{where}: <{element.tag}> has no attribute {name!r}")
    try:
        return float(raw)
    except ValueError:
        raise OpenDriveError(f"{where}: <{element.tag} {name}={raw!r}> is not a number") from None


def _poly(element: ET.Element, where: str, s_name: str = "s") -> Poly3:
    return Poly3(
        _float(element, s_name, where),
        _float(element, "a", where),
        _float(element, "b", where, 0.0),
        _float(element, "c", where, 0.0),
        _float(element, "d", where, 0.0),
    )


def _link(element: ET.Element | None) -> Link | None:
    if element is None:
        return None
    return Link(
        element.get("elementType", "road"),
        element.get("elementId", ""),
        element.get("contactPoint"),
    )


def _lane_link(lane: ET.Element, which: str) -> int | None:
    node = lane.find(f"link/{which}")
    return int(node.get("id")) if node is not None and node.get("id") is not None else None


def _geometry(element: ET.Element, where: str) -> Geometry:
    args = [_float(element, k, where) for k in ("s", "x", "y", "hdg", "length")]
    kinds = [child.tag for child in element]
    if kinds == ["line"]:
        return Geometry(*args)
    if kinds == ["arc"]:
        return Geometry(*args, curvature=_float(element[0], "curvature", where))
    raise OpenDriveError(
        f"{where}: geometry {kinds or ['(empty)']} is not supported (only line and arc)"
    )


def _road(element: ET.Element, where: str) -> Road:
    road_id = element.get("id")
    if road_id is None:
        raise OpenDriveError(f"{where}: <road> has no id")
    where = f"{where} road {road_id}"
    geometries = [_geometry(g, where) for g in element.findall("planView/geometry")]
    if not geometries:
        raise OpenDriveError(f"{where}: no planView geometry")
    sections = []
    for section in element.findall("lanes/laneSection"):
        section_where = f"{where} laneSection s={section.get('s')}"
        lanes = {}
        for lane in section.iter("lane"):
            lane_id = int(lane.get("id", "0"))
            widths = tuple(_poly(w, section_where, "sOffset") for w in lane.findall("width"))
            marks = tuple(
                RoadMark(
                    _float(m, "sOffset", section_where, 0.0),
                    m.get("type", "none"),
                    m.get("color", "white") or "white",
                    _float(m, "width", section_where, 0.125),
                )
                for m in lane.findall("roadMark")
            )
            if lane_id != 0 and not widths:
                raise OpenDriveError(f"{section_where}: lane {lane_id} has no width")
            lanes[lane_id] = Lane(
                lane_id,
                lane.get("type", "none"),
                widths,
                marks,
                _lane_link(lane, "predecessor"),
                _lane_link(lane, "successor"),
            )
        sections.append(LaneSection(_float(section, "s", section_where), lanes))
    if not sections:
        raise OpenDriveError(f"{where}: no laneSection")
    return Road(
        id=road_id,
        name=element.get("name", ""),
        length=_float(element, "length", where),
        junction=element.get("junction", "-1"),
        predecessor=_link(element.find("link/predecessor")),
        successor=_link(element.find("link/successor")),
        geometries=geometries,
        lane_offsets=[_poly(o, where) for o in element.findall("lanes/laneOffset")],
        sections=sections,
    )


def parse_opendrive(text: str | bytes, name: str = "town") -> OpenDrive:
    try:
        root = ET.fromstring(text)
    except ET.ParseError as err:
        raise OpenDriveError(f"{name}: not XML ({err})") from None
    if root.tag != "OpenDRIVE":
        raise OpenDriveError(f"{name}: root element is <{root.tag}>, not <OpenDRIVE>")
    roads = {}
    for element in root.findall("road"):
        road = _road(element, name)
        roads[road.id] = road
    if not roads:
        raise OpenDriveError(f"{name}: no roads")
    junctions: dict[str, list[Connection]] = {}
    for junction in root.findall("junction"):
        connections = []
        for c in junction.findall("connection"):
            links = tuple(
                (int(link.get("from")), int(link.get("to"))) for link in c.findall("laneLink")
            )
            connections.append(
                Connection(
                    c.get("id", ""),
                    c.get("incomingRoad", ""),
                    c.get("connectingRoad", ""),
                    c.get("contactPoint", "start"),
                    links,
                )
            )
        junctions[junction.get("id", "")] = connections
    for road in roads.values():
        for link in (road.predecessor, road.successor):
            if link and link.element_type == "road" and link.element_id not in roads:
                raise OpenDriveError(
                    f"{name}: road {road.id} links to missing road {link.element_id}"
                )
    header = root.find("header")
    bounds = (0.0, 0.0, 0.0, 0.0)
    if header is not None and header.get("west") is not None:
        bounds = tuple(_float(header, k, name) for k in ("west", "south", "east", "north"))
    return OpenDrive(name, roads, junctions, bounds)  # type: ignore[arg-type]


def read_opendrive(path: str | Path) -> OpenDrive:
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as err:
        raise OpenDriveError(f"cannot read {path}: {err.strerror}") from None
    return parse_opendrive(text, path.stem)
