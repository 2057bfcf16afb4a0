"""The lane graph: every driving lane as a centre line in its direction of travel, linked to
the lanes it leads to (through road links and junction connections); sidewalks as paths for
pedestrians. Right-hand traffic: right lanes (id < 0) run along +s, left lanes against it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.simulator.opendrive import OpenDrive, Road

STEP_M = 0.5
LaneKey = tuple[str, int, int]  # road id, lane section index, lane id


@dataclass
class LanePath:
    key: LaneKey
    kind: str  # driving | sidewalk
    points: np.ndarray  # (N, 2) centre line, in travel direction
    widths: np.ndarray  # (N,)
    in_junction: bool
    successors: list[int] = field(default_factory=list)

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())

    @property
    def headings(self) -> np.ndarray:
        d = np.diff(self.points, axis=0)
        h = np.arctan2(d[:, 1], d[:, 0])
        return np.append(h, h[-1])


def sample_s(start: float, end: float, step: float = STEP_M) -> np.ndarray:
    count = max(2, int(np.ceil((end - start) / step)) + 1)
    return np.linspace(start, end, count)


def section_range(road: Road, index: int) -> tuple[float, float]:
    start = road.sections[index].s
    end = road.sections[index + 1].s if index + 1 < len(road.sections) else road.length
    return start, end


def lane_centre(road: Road, index: int, lane_id: int) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 2), widths (N,)) of a lane's centre line along +s."""
    section = road.sections[index]
    s = sample_s(*section_range(road, index))
    inner, outer = road.lane_borders(section, s)[lane_id]
    x, y = road.point(s, (inner + outer) / 2)
    return np.stack([x, y], axis=1), np.abs(outer - inner)


class LaneGraph:
    def __init__(self, town: OpenDrive):
        self.town = town
        self.lanes: list[LanePath] = []
        self.index: dict[LaneKey, int] = {}
        for road in town.roads.values():
            for k, section in enumerate(road.sections):
                for lane in section.lanes.values():
                    if lane.type not in ("driving", "sidewalk"):
                        continue
                    points, widths = lane_centre(road, k, lane.id)
                    if lane.id > 0:  # left lanes travel against s
                        points, widths = points[::-1].copy(), widths[::-1].copy()
                    key = (road.id, k, lane.id)
                    self.index[key] = len(self.lanes)
                    self.lanes.append(LanePath(key, lane.type, points, widths, road.in_junction))
        for path in self.lanes:
            if path.kind == "driving":
                path.successors = [
                    self.index[k] for k in self._next_keys(path.key) if k in self.index
                ]
        self.driving = [i for i, p in enumerate(self.lanes) if p.kind == "driving"]
        self.sidewalks = [i for i, p in enumerate(self.lanes) if p.kind == "sidewalk"]

    def _entry(self, road_id: str, contact_point: str | None, lane_id: int | None) -> list[LaneKey]:
        road = self.town.roads.get(road_id)
        if road is None or lane_id is None:
            return []
        section = 0 if contact_point != "end" else len(road.sections) - 1
        return [(road_id, section, lane_id)]

    def _next_keys(self, key: LaneKey) -> list[LaneKey]:
        road_id, k, lane_id = key
        road = self.town.roads[road_id]
        lane = road.sections[k].lanes[lane_id]
        forward = lane_id < 0
        if forward and k + 1 < len(road.sections):
            return [(road_id, k + 1, lane.successor if lane.successor is not None else lane_id)]
        if not forward and k > 0:
            return [(road_id, k - 1, lane.predecessor if lane.predecessor is not None else lane_id)]
        link = road.successor if forward else road.predecessor
        lane_link = lane.successor if forward else lane.predecessor
        if link is None:
            return []
        if link.element_type == "road":
            return self._entry(link.element_id, link.contact_point, lane_link)
        keys = []
        for connection in self.town.junctions.get(link.element_id, []):
            if connection.incoming_road != road_id:
                continue
            for source, target in connection.lane_links:
                if source == lane_id:
                    keys += self._entry(
                        connection.connecting_road, connection.contact_point, target
                    )
        return keys

    def nearest(
        self, x: float, y: float, kinds: tuple[str, ...] = ("driving",)
    ) -> tuple[int, int, float]:
        """(lane index, point index, distance) of the closest centre-line point."""
        best = (-1, -1, np.inf)
        for i, path in enumerate(self.lanes):
            if path.kind not in kinds:
                continue
            d2 = (path.points[:, 0] - x) ** 2 + (path.points[:, 1] - y) ** 2
            j = int(np.argmin(d2))
            if d2[j] < best[2]:
                best = (i, j, float(d2[j]))
        return best[0], best[1], float(np.sqrt(best[2]))

    def stats(self) -> dict[str, float]:
        driving = [self.lanes[i] for i in self.driving]
        return {
            "driving_lanes": len(driving),
            "junction_lanes": sum(p.in_junction for p in driving),
            "lane_km": sum(p.length_m for p in driving) / 1000.0,
            "dead_ends": sum(not p.successors for p in driving),
        }
