"""Procedural towns: an OpenDRIVE network generated from a seed, read by the same reader.

A jittered grid of nodes joined by two-lane roads (CARLA's lane layout: 4 m driving lanes,
0.3 m gutter with a kerb, 4 m sidewalk), some edges left out. A node of three or four roads is a
T or X junction; a node of two perpendicular roads is a corner curve of a seeded radius; long
edges may carry an S-bend. Every lane is linked, so the lane graph has no dead ends.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.simulator.opendrive import Geometry, OpenDrive, parse_opendrive

JUNCTION_M = 10.0  # distance from a junction's centre to where its approaches end
LANES = [  # (id, type, width, road mark)
    (3, "sidewalk", 4.0, "none"),
    (2, "shoulder", 0.3, "curb"),
    (1, "driving", 4.0, "none"),
    (-1, "driving", 4.0, "none"),
    (-2, "shoulder", 0.3, "curb"),
    (-3, "sidewalk", 4.0, "none"),
]


@dataclass
class Road:
    id: int
    geometry: list[tuple[str, float, float]]  # (kind, length, curvature)
    start: tuple[float, float, float]  # x, y, heading
    lanes: list[tuple[int, str, float, str]]
    junction: int = -1
    centre_mark: str = "broken"
    links: dict[str, tuple[str, int, str | None]] = field(default_factory=dict)
    lane_links: dict[int, dict[str, int]] = field(default_factory=dict)

    @property
    def length(self) -> float:
        return sum(g[1] for g in self.geometry)

    def xml(self) -> str:
        x, y, h = self.start
        s, parts = 0.0, []
        for kind, length, k in self.geometry:
            inner = "<line/>" if kind == "line" else f'<arc curvature="{k!r}"/>'
            parts.append(
                f'<geometry s="{s!r}" x="{x!r}" y="{y!r}" hdg="{h!r}" '
                f'length="{length!r}">{inner}</geometry>'
            )
            x, y, h = advance(x, y, h, length, k)
            s += length
        link = "".join(
            f'<{end} elementType="{kind}" elementId="{eid}"'
            + (f' contactPoint="{cp}"' if cp else "")
            + "/>"
            for end, (kind, eid, cp) in self.links.items()
        )

        def lane(lid, kind, width, mark):
            ends = "".join(f'<{e} id="{t}"/>' for e, t in self.lane_links.get(lid, {}).items())
            return (
                f'<lane id="{lid}" type="{kind}"><link>{ends}</link>'
                f'<width sOffset="0" a="{width}" b="0" c="0" d="0"/>'
                f'<roadMark sOffset="0" type="{mark}" color="white" width="0.125"/></lane>'
            )

        left = "".join(lane(*ln) for ln in self.lanes if ln[0] > 0)
        right = "".join(lane(*ln) for ln in self.lanes if ln[0] < 0)
        centre = (
            f'<center><lane id="0" type="none"><roadMark sOffset="0" '
            f'type="{self.centre_mark}" color="yellow" width="0.125"/></lane></center>'
        )
        return (
            f'<road name="r{self.id}" length="{self.length!r}" id="{self.id}" '
            f'junction="{self.junction}"><link>{link}</link><planView>{"".join(parts)}'
            f'</planView><lanes><laneSection s="0"><left>{left}</left>{centre}'
            f"<right>{right}</right></laneSection></lanes></road>"
        )


def advance(x: float, y: float, h: float, length: float, k: float) -> tuple[float, float, float]:
    """Where a line (k = 0) or an arc from (x, y, h) ends, with the reader's own geometry."""
    ex, ey, eh = Geometry(0.0, x, y, h, length, k).at(np.array([length]))
    return float(np.asarray(ex).ravel()[0]), float(np.asarray(ey).ravel()[0]), float(eh[0])


def s_bend_geometry(length: float, rng: np.random.Generator) -> list[tuple[str, float, float]]:
    """line, arc(+k), arc(-k) twice as long, arc(+k), line: the road swings aside and back."""
    radius = float(rng.uniform(35, 70))
    theta = math.radians(float(rng.uniform(10, 22)))
    arc = theta * radius
    k = 1.0 / radius * float(rng.choice([-1, 1]))
    forward = 4 * radius * math.sin(theta)  # how far the four arcs advance along the edge
    straight = (length - forward) / 2
    if straight < 5:
        return [("line", length, 0.0)]
    return [
        ("line", straight, 0.0),
        ("arc", arc, k),
        ("arc", 2 * arc, -k),
        ("arc", arc, k),
        ("line", straight, 0.0),
    ]


def procedural_network(seed: int, size: tuple[int, int] | None = None) -> OpenDrive:
    rng = np.random.default_rng(seed)
    nx, ny = size or (int(rng.integers(3, 5)), int(rng.integers(3, 5)))
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(70, 120, nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(70, 120, ny - 1))])
    nodes = {(i, j): (float(xs[i]), float(ys[j])) for i in range(nx) for j in range(ny)}
    edges = {((i, j), (i + 1, j)) for i in range(nx - 1) for j in range(ny)}
    edges |= {((i, j), (i, j + 1)) for i in range(nx) for j in range(ny - 1)}

    def degree(node, es):
        return sum(node in e for e in es)

    def connected(es) -> bool:
        seen, todo = set(), [next(iter(nodes))]
        while todo:
            n = todo.pop()
            if n in seen:
                continue
            seen.add(n)
            todo += [b if a == n else a for a, b in es if n in (a, b)]
        return len(seen) == len(nodes)

    for edge in sorted(edges, key=lambda e: rng.random()):  # thin the grid, keep it whole
        if rng.random() < 0.35:
            rest = edges - {edge}
            if all(degree(n, rest) >= 2 for n in edge) and connected(rest):
                edges = rest

    def heading(a, b):
        (ax, ay), (bx, by) = nodes[a], nodes[b]
        return math.atan2(by - ay, bx - ax)

    kinds, trims, radii = {}, {}, {}
    for node in nodes:
        incident = [e for e in edges if node in e]
        if len(incident) >= 3:
            kinds[node] = "junction"
        else:
            dirs = {round(heading(node, e[1] if e[0] == node else e[0]), 3) for e in incident}
            opposite = len(dirs) == 2 and abs(abs(dirs.pop() - dirs.pop()) - math.pi) < 1e-2
            kinds[node] = "straight" if opposite else "corner"
            radii[node] = float(rng.uniform(13, 30))
        trims[node] = {"junction": JUNCTION_M, "corner": radii.get(node, 0.0), "straight": 0.0}[
            kinds[node]
        ]

    roads: list[Road] = []
    edge_road: dict[tuple, Road] = {}
    for a, b in sorted(edges):
        h = heading(a, b)
        (ax, ay), (bx, by) = nodes[a], nodes[b]
        length = math.hypot(bx - ax, by - ay) - trims[a] - trims[b]
        start = (ax + trims[a] * math.cos(h), ay + trims[a] * math.sin(h), h)
        geometry = (
            s_bend_geometry(length, rng)
            if length > 70 and rng.random() < 0.4
            else [("line", length, 0.0)]
        )
        road = Road(len(roads), geometry, start, LANES)
        roads.append(road)
        edge_road[(a, b)] = road

    def ends_at(node):
        """(road, 'start'|'end', heading into the node) for every road touching a node."""
        out = []
        for (a, b), road in edge_road.items():
            if a == node:
                out.append((road, "start", heading(b, a)))
            elif b == node:
                out.append((road, "end", heading(a, b)))
        return out

    def arriving(end):  # lane that drives towards the node at this end of the road
        return -1 if end == "end" else 1

    def set_link(road, end, target):
        road.links["successor" if end == "end" else "predecessor"] = target

    def link_lane(road, lane, end, target_lane):
        road.lane_links.setdefault(lane, {})["successor" if end == "end" else "predecessor"] = (
            target_lane
        )

    junctions: dict[int, list[str]] = {}
    for node, kind in kinds.items():
        touching = ends_at(node)
        if kind == "straight":
            (r1, e1, _), (r2, e2, _) = touching
            set_link(r1, e1, ("road", r2.id, e2))
            set_link(r2, e2, ("road", r1.id, e1))
            link_lane(r1, arriving(e1), e1, -arriving(e2))
            link_lane(r2, -arriving(e2), e2, arriving(e1))
            link_lane(r2, arriving(e2), e2, -arriving(e1))
            link_lane(r1, -arriving(e1), e1, arriving(e2))
            continue
        if kind == "corner":
            (r1, e1, h1), (r2, e2, h2) = touching
            turn = math.atan2(math.sin(h2 + math.pi - h1), math.cos(h2 + math.pi - h1))
            radius = radii[node]
            x, y, _ = point_of(r1, e1)
            curve = Road(
                len(roads),
                [("arc", abs(turn) * radius, math.copysign(1 / radius, turn))],
                (x, y, h1),
                LANES,
            )
            roads.append(curve)
            wire(curve, r1, e1, r2, e2, link_lane, set_link, arriving)
            continue
        jid = 1000 + len(junctions)
        connections = []
        for i in range(len(touching)):
            for j in range(i + 1, len(touching)):
                r1, e1, h1 = touching[i]
                r2, e2, h2 = touching[j]
                turn = math.atan2(math.sin(h2 + math.pi - h1), math.cos(h2 + math.pi - h1))
                x, y, _ = point_of(r1, e1)
                if abs(turn) < 0.1:
                    geometry = [("line", 2 * JUNCTION_M, 0.0)]
                    lanes = [ln for ln in LANES if abs(ln[0]) == 1]
                    stems = [t for t in touching if t[0] not in (r1, r2)]
                    if stems:  # the T's top: a sidewalk on the side away from the stem
                        stem_h = stems[0][2] + math.pi
                        side = math.sin(stem_h - h1)  # > 0: the stem leaves to the left
                        lanes += [ln for ln in LANES if abs(ln[0]) > 1 and ln[0] * side < 0]
                else:
                    geometry = [
                        ("arc", abs(turn) * JUNCTION_M, math.copysign(1 / JUNCTION_M, turn))
                    ]
                    inner = 1 if turn > 0 else -1  # a left turn's inside is its left
                    lanes = [ln for ln in LANES if abs(ln[0]) == 1 or ln[0] * inner > 0]
                c = Road(len(roads), geometry, (x, y, h1), lanes, junction=jid, centre_mark="none")
                roads.append(c)
                c.links = {"predecessor": ("road", r1.id, e1), "successor": ("road", r2.id, e2)}
                c.lane_links = {
                    -1: {"predecessor": arriving(e1), "successor": -arriving(e2)},
                    1: {"predecessor": -arriving(e1), "successor": arriving(e2)},
                }
                connections.append(
                    f'<connection id="{len(connections)}" incomingRoad="{r1.id}" '
                    f'connectingRoad="{c.id}" contactPoint="start">'
                    f'<laneLink from="{arriving(e1)}" to="-1"/></connection>'
                )
                connections.append(
                    f'<connection id="{len(connections)}" incomingRoad="{r2.id}" '
                    f'connectingRoad="{c.id}" contactPoint="end">'
                    f'<laneLink from="{arriving(e2)}" to="1"/></connection>'
                )
        for road, end, _ in touching:
            set_link(road, end, ("junction", jid, None))
        junctions[jid] = connections

    x0, y0 = min(xs) - 15, min(ys) - 15
    x1, y1 = max(xs) + 15, max(ys) + 15
    text = (
        f'<?xml version="1.0"?><OpenDRIVE><header revMajor="1" revMinor="4" '
        f'name="procedural-{seed}" north="{y1}" south="{y0}" east="{x1}" west="{x0}"/>'
        + "".join(r.xml() for r in roads)
        + "".join(
            f'<junction id="{jid}" name="j{jid}">{"".join(c)}</junction>'
            for jid, c in junctions.items()
        )
        + "</OpenDRIVE>"
    )
    return parse_opendrive(text, f"procedural:{seed}")


def point_of(road: Road, end: str) -> tuple[float, float, float]:
    """Position and heading (pointing into the node) of a road's start or end."""
    x, y, h = road.start
    if end == "start":
        return x, y, h + math.pi
    for _, length, k in road.geometry:
        x, y, h = advance(x, y, h, length, k)
    return x, y, h


def wire(curve: Road, r1: Road, e1: str, r2: Road, e2: str, link_lane, set_link, arriving) -> None:
    """Link a corner curve between the node ends of two roads, lanes included."""
    curve.links = {"predecessor": ("road", r1.id, e1), "successor": ("road", r2.id, e2)}
    curve.lane_links = {
        -1: {"predecessor": arriving(e1), "successor": -arriving(e2)},
        1: {"predecessor": -arriving(e1), "successor": arriving(e2)},
    }
    set_link(r1, e1, ("road", curve.id, "start"))
    set_link(r2, e2, ("road", curve.id, "end"))
    link_lane(r1, arriving(e1), e1, -1)
    link_lane(r1, -arriving(e1), e1, 1)
    link_lane(r2, arriving(e2), e2, 1)
    link_lane(r2, -arriving(e2), e2, -1)
