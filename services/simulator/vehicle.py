"""The ego vehicle: a kinematic bicycle, a route through the lane graph, the pure-pursuit expert
and the data collector's steering noise, all in simulation time.

Steer follows CARLA: in [-1, 1], positive turns right, 1.0 is a 70 degree wheel angle. Our map
frame is right-handed (yaw counter-clockwise), so a positive steer lowers the yaw.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from services.core.camera import GO_STRAIGHT, LANE_FOLLOW, TURN_LEFT, TURN_RIGHT
from services.simulator.lanes import LaneGraph, LanePath

WHEELBASE_M = 2.65
MAX_STEER_DEG = 70.0  # steer 1.0 of CARLA 0.8's default vehicle
CAR_LENGTH_M, CAR_WIDTH_M = 4.5, 1.85


def steer_to_angle(steer: float) -> float:
    """CARLA steer -> wheel angle, positive to the right."""
    return float(np.clip(steer, -1.0, 1.0)) * math.radians(MAX_STEER_DEG)


def angle_to_steer(right_rad: float) -> float:
    """Wheel angle to the right -> CARLA steer, clipped to [-1, 1]."""
    return float(np.clip(right_rad / math.radians(MAX_STEER_DEG), -1.0, 1.0))


@dataclass
class Pose:
    """Vehicle centre and heading in the town frame (x east, y north)."""

    x: float
    y: float
    yaw: float

    def rear_axle(self) -> tuple[float, float]:
        return (
            self.x - WHEELBASE_M / 2 * math.cos(self.yaw),
            self.y - WHEELBASE_M / 2 * math.sin(self.yaw),
        )


def bicycle_step(pose: Pose, speed_mps: float, steer: float, dt: float) -> Pose:
    """x' = v cos th, y' = v sin th, th' = v tan(delta) / L, about the rear axle; delta is the
    wheel angle to the left (CARLA's steer is to the right, hence the sign)."""
    rx, ry = pose.rear_axle()
    delta = -steer_to_angle(steer)
    yaw = pose.yaw + speed_mps * math.tan(delta) / WHEELBASE_M * dt
    mid = (pose.yaw + yaw) / 2
    rx += speed_mps * math.cos(mid) * dt
    ry += speed_mps * math.sin(mid) * dt
    yaw = math.atan2(math.sin(yaw), math.cos(yaw))
    return Pose(rx + WHEELBASE_M / 2 * math.cos(yaw), ry + WHEELBASE_M / 2 * math.sin(yaw), yaw)


class Route:
    """A path through the lane graph, extended lane by lane: the lanes of `plan` (the lanes
    after the first, in order) while it lasts, then at each fork a seeded choice."""

    def __init__(
        self,
        graph: LaneGraph,
        lane: int,
        start_index: int,
        rng: np.random.Generator,
        plan: Sequence[int] = (),
    ):
        self.graph = graph
        self.rng = rng
        self.plan = list(plan)
        for before, after in zip([lane, *self.plan], self.plan, strict=False):
            if after not in graph.lanes[before].successors:
                raise ValueError(f"lane {after} of the plan does not follow lane {before}")
        self.lanes = [lane]
        pts = graph.lanes[lane].points[start_index:]
        self.points = pts if len(pts) >= 2 else graph.lanes[lane].points[-2:]
        self.widths = graph.lanes[lane].widths[start_index:][: len(self.points)]
        self.lane_of_point = np.full(len(self.points), lane)
        self.cursor = 0  # index of the point nearest the car last time
        self.turns = 0
        self._extend(80.0)

    def _extend(self, ahead_m: float) -> None:
        while self._length_from(self.cursor) < ahead_m:
            last = self.graph.lanes[self.lanes[-1]]
            options = last.successors
            if not options:
                break
            if len(options) > 1:
                self.turns += 1
            planned = len(self.lanes) - 1
            if planned < len(self.plan):
                nxt = self.plan[planned]
            else:
                nxt = int(options[self.rng.integers(len(options))])
            lane = self.graph.lanes[nxt]
            self.lanes.append(nxt)
            self.points = np.concatenate([self.points, lane.points[1:]])
            self.widths = np.concatenate([self.widths, lane.widths[1:]])
            self.lane_of_point = np.concatenate(
                [self.lane_of_point, np.full(len(lane.points) - 1, nxt)]
            )
        # forget what is far behind, so the arrays stay short on long drives
        if self.cursor > 400:
            drop = self.cursor - 200
            self.points, self.widths = self.points[drop:], self.widths[drop:]
            self.lane_of_point = self.lane_of_point[drop:]
            self.cursor -= drop

    def _length_from(self, i: int) -> float:
        seg = np.diff(self.points[i:], axis=0)
        return float(np.hypot(seg[:, 0], seg[:, 1]).sum()) if len(seg) else 0.0

    def locate(self, x: float, y: float) -> tuple[int, float]:
        """(nearest point index, signed lateral offset, left positive) near the last cursor."""
        lo, hi = max(0, self.cursor - 10), min(len(self.points), self.cursor + 80)
        window = self.points[lo:hi]
        d2 = (window[:, 0] - x) ** 2 + (window[:, 1] - y) ** 2
        i = lo + int(np.argmin(d2))
        self.cursor = i
        self._extend(80.0)
        i = self.cursor
        j = min(i + 1, len(self.points) - 1)
        a, b = self.points[max(0, j - 1)], self.points[j]
        tx, ty = b - a
        norm = math.hypot(tx, ty) or 1.0
        lateral = ((x - a[0]) * -ty + (y - a[1]) * tx) / norm
        return i, lateral

    def point_ahead(self, i: int, distance_m: float) -> np.ndarray:
        seg = np.hypot(*np.diff(self.points[i:], axis=0).T)
        cum = np.cumsum(seg)
        k = int(np.searchsorted(cum, distance_m))
        return self.points[min(i + 1 + k, len(self.points) - 1)]

    def heading_at(self, i: int) -> float:
        j = min(i + 1, len(self.points) - 1)
        d = self.points[j] - self.points[max(0, j - 1)]
        return math.atan2(d[1], d[0])


COMMAND_AHEAD_M = 15.0  # a junction this near ahead sets the command
TURN_RAD = math.radians(30.0)  # a junction lane turning less than this goes straight


def junction_command(lane: LanePath) -> int:
    """The command a junction lane gives: its turn from entry to exit."""
    turn = lane.headings[-1] - lane.headings[0]
    turn = math.atan2(math.sin(turn), math.cos(turn))  # left is positive
    if turn > TURN_RAD:
        return TURN_LEFT
    return TURN_RIGHT if turn < -TURN_RAD else GO_STRAIGHT


def route_command(route: Route, i: int) -> int:
    """The CoRL2017 high-level command at route point `i`: the turn of the first junction lane
    of the route within COMMAND_AHEAD_M ahead (or the one the car is in), else lane following.
    CARLA 0.8's planner gives it from about 33 m of the junction's centre: measured on the
    CoRL2017 tasks, that timing drove worse here (docs/results.md)."""
    seg = np.hypot(*np.diff(route.points[i:], axis=0).T)
    reach = int(np.searchsorted(np.cumsum(seg), COMMAND_AHEAD_M)) + 2
    for lane_id in dict.fromkeys(route.lane_of_point[i : i + reach].tolist()):
        lane = route.graph.lanes[lane_id]
        if lane.in_junction:
            return junction_command(lane)
    return LANE_FOLLOW


LOOKAHEAD_S = 1.2  # of travel: a turn begins where a camera sees it coming


def pure_pursuit(pose: Pose, route: Route, speed_mps: float) -> float:
    """Expert steer in [-1, 1]: delta = atan(2 L sin(alpha) / l_d), l_d = clip(1.2 s x v, 3,
    20 m)."""
    rx, ry = pose.rear_axle()
    i, _ = route.locate(rx, ry)
    lookahead = float(np.clip(LOOKAHEAD_S * speed_mps, 3.0, 20.0))
    target = route.point_ahead(i, lookahead)
    alpha = math.atan2(target[1] - ry, target[0] - rx) - pose.yaw
    alpha = math.atan2(math.sin(alpha), math.cos(alpha))  # target to the left is positive
    return angle_to_steer(-math.atan2(2 * WHEELBASE_M * math.sin(alpha), lookahead))


@dataclass
class SpikeNoiser:
    """carla-simulator/data-collector's 'Spike' noise, on simulation time: once a second a draw
    may start a pulse that ramps away from the expert up to +-0.55, holds for its duration
    (at least `min_time_s`), ramps back, scaled by 25 / (2.3 speed_kmh + 5)."""

    rng: np.random.Generator
    frequency: int = 15  # pulses start when a draw in 0..60 falls below this
    intensity: float = 10.0
    min_time_s: float = 0.5
    _state: str = "idle"  # idle | rising | falling
    _sign: float = 1.0
    _t0: float = 0.0
    _t_end: float = 0.0
    _duration: float = 1.0
    _next_draw: float = 1.0
    _intensity: float = field(default=0.0)

    def __post_init__(self) -> None:
        self._intensity = self.intensity + float(self.rng.integers(-2, 3))

    def _amount(self, t: float) -> float:
        ramp = 0.03 * self._intensity
        if self._state == "rising":
            return min(0.55, 0.001 + (t - self._t0) * ramp)
        peak = min(0.55, 0.001 + (self._t_end - self._t0) * ramp)
        return max(0.0, peak - (t - self._t_end) * ramp)

    def noise(self, t: float, speed_mps: float) -> float:
        """The steering offset at simulation time t (0 outside pulses)."""
        if self._state == "rising" and t - self._t0 >= self._duration:
            self._state, self._t_end = "falling", t
        if self._state == "falling" and (
            t - self._t_end > self._duration or self._amount(t) <= 0.0
        ):
            self._state = "idle"
        if self._state == "idle" and t >= self._next_draw:
            self._next_draw = t + 1.0
            if int(self.rng.integers(0, 61)) < self.frequency:
                self._state, self._t0 = "rising", t
                self._sign = 1.0 if self.rng.integers(0, 2) else -1.0
                self._duration = self.min_time_s + float(self.rng.integers(50, 201)) / 100.0
        if self._state == "idle":
            return 0.0
        speed_kmh = speed_mps * 3.6
        return self._sign * self._amount(t) * 25.0 / (2.3 * speed_kmh + 5.0)
