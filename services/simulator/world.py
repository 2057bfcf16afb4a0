"""The world: a town, the ego car on its route, traffic and pedestrians, weather, and the
camera, ticked in synchronous mode (every output of a tick shows the same instant).

`observe()` renders the current pose and computes the expert's steer for it (frame N);
`advance(steer)` applies a steer and moves the world to N + 1. Closed loop is just calling
`advance` with steering that came from outside.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from services.core.camera import LANE_FOLLOW, Camera
from services.core.messages import DriveState, Frame
from services.simulator.ground import Material
from services.simulator.props import CAR_COLOURS, CLOTHES, Props, box_row
from services.simulator.render import Renderer
from services.simulator.town import Town
from services.simulator.vehicle import (
    CAR_LENGTH_M,
    CAR_WIDTH_M,
    Pose,
    Route,
    SpikeNoiser,
    bicycle_step,
    pure_pursuit,
    route_command,
)
from services.simulator.weather import WEATHERS, Weather

LOST_M = 8.0  # farther than this from the route, the car is put back on it (and it counts)
# the car's rectangle sampled at the centres of a 10 x 10 grid (shares in steps of 1%)
FOOTPRINT_ALONG = (np.arange(10) + 0.5) / 10 * CAR_LENGTH_M - CAR_LENGTH_M / 2
FOOTPRINT_ACROSS = (np.arange(10) + 0.5) / 10 * CAR_WIDTH_M - CAR_WIDTH_M / 2


@dataclass
class DriveMetrics:
    distance_m: float = 0.0
    lane_departures: int = 0
    offroad_events: int = 0
    expert_takeovers: int = 0
    resets: int = 0
    samples: int = 0
    in_lane_samples: int = 0
    abs_deviation_sum: float = 0.0
    sq_deviation_sum: float = 0.0
    first_departure_m: float | None = None

    def add_state(self, state: DriveState) -> None:
        """Accumulate a DriveState from the bus (the same measures the world keeps itself)."""
        self.samples += 1
        self.in_lane_samples += state.in_lane
        self.abs_deviation_sum += abs(state.lateral_deviation_m)
        self.sq_deviation_sum += state.lateral_deviation_m**2
        self.distance_m = state.distance_m
        if state.lane_departures > self.lane_departures and self.first_departure_m is None:
            self.first_departure_m = state.distance_m
        self.lane_departures = state.lane_departures
        self.offroad_events = state.offroad_events
        self.expert_takeovers = state.expert_takeovers
        self.resets = state.resets

    def merge(self, other: DriveMetrics) -> None:
        """Add another drive's counts (one summary over several routes)."""
        if other.first_departure_m is not None and self.first_departure_m is None:
            self.first_departure_m = self.distance_m + other.first_departure_m
        for name in (
            "distance_m",
            "lane_departures",
            "offroad_events",
            "expert_takeovers",
            "resets",
            "samples",
            "in_lane_samples",
            "abs_deviation_sum",
            "sq_deviation_sum",
        ):
            setattr(self, name, getattr(self, name) + getattr(other, name))

    def summary(self) -> dict[str, float | int | None]:
        n = max(1, self.samples)
        km = self.distance_m / 1000.0
        return {
            "distance_km": km,
            "mean_abs_lateral_m": float(self.abs_deviation_sum / n),
            "rms_lateral_m": math.sqrt(self.sq_deviation_sum / n),
            "time_in_lane": float(self.in_lane_samples / n),
            "lane_departures": self.lane_departures,
            "offroad_events": self.offroad_events,
            "success": self.lane_departures == 0 and self.offroad_events == 0,
            "km_per_departure": km / self.lane_departures if self.lane_departures else None,
            "km_per_offroad": km / self.offroad_events if self.offroad_events else None,
            "km_to_first_departure": (
                self.first_departure_m / 1000.0 if self.first_departure_m is not None else None
            ),
            "expert_takeovers": self.expert_takeovers,
            "resets": self.resets,
            "samples": self.samples,
        }


@dataclass
class Mover:
    """A car or pedestrian that follows a polyline at a constant speed."""

    points: np.ndarray
    speed_mps: float
    position_m: float
    kind: str  # vehicle | pedestrian
    color: tuple[int, int, int]
    route: Route | None = None
    direction: float = 1.0
    cum: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        self._recum()

    def _recum(self) -> None:
        seg = np.hypot(*np.diff(self.points, axis=0).T)
        self.cum = np.concatenate([[0.0], np.cumsum(seg)])

    def step(self, dt: float) -> None:
        self.position_m += self.direction * self.speed_mps * dt
        if self.route is not None:  # cars: keep extending (and trimming) their route
            i = int(np.clip(np.searchsorted(self.cum, self.position_m) - 1, 0, len(self.cum) - 1))
            self.route.cursor = i
            self.route._extend(60.0)
            if self.route.points is not self.points:
                drop = i - self.route.cursor
                self.position_m -= self.cum[drop]
                self.points = self.route.points
                self._recum()
        elif not 0 <= self.position_m <= self.cum[-1]:  # pedestrians turn at the ends
            self.direction *= -1
            self.position_m = float(np.clip(self.position_m, 0, self.cum[-1]))

    def pose(self) -> tuple[float, float, float]:
        s = float(np.clip(self.position_m, 0, self.cum[-1]))
        i = int(np.clip(np.searchsorted(self.cum, s) - 1, 0, len(self.points) - 2))
        a, b = self.points[i], self.points[i + 1]
        seg = self.cum[i + 1] - self.cum[i] or 1.0
        p = a + (b - a) * (s - self.cum[i]) / seg
        yaw = math.atan2(b[1] - a[1], b[0] - a[0]) + (math.pi if self.direction < 0 else 0)
        return float(p[0]), float(p[1]), yaw


class World:
    def __init__(
        self,
        town: Town,
        camera: Camera | None = None,
        sim_id: str = "sim0",
        seed: int = 0,
        speed_mps: float = 6.0,
        dt_s: float = 0.1,
        vehicles: int = 25,
        pedestrians: int = 40,
    ):
        self.town = town
        self.camera = camera or Camera.corl2017()
        self.renderer = Renderer(town, self.camera, seed)
        self.sim_id = sim_id
        self.speed_mps = speed_mps
        self.dt_s = dt_s
        self.rng = np.random.default_rng(seed)
        self.n_vehicles, self.n_pedestrians = vehicles, pedestrians
        self.seq = 0
        self.sim_time_s = 0.0
        self.episode = -1
        self.metrics = DriveMetrics()
        self.weather: Weather = WEATHERS[1]
        self.noiser: SpikeNoiser | None = None
        self.pose = Pose(0.0, 0.0, 0.0)
        self.route: Route | None = None
        self.movers: list[Mover] = []
        self._expert = 0.0
        self._command = LANE_FOLLOW
        self._noise = 0.0
        self._in_lane = True
        self._on_road = True

    # ------------------------------------------------------------ episodes

    def start_episode(
        self,
        weather: Weather,
        noisy: bool,
        episode: int | None = None,
        start: tuple[int, int] | None = None,
        plan: Sequence[int] = (),
    ) -> None:
        """Spawn the ego at `start` (lane, point index), by default on a random lane outside
        junctions, to follow the lanes of `plan` after it, and populate the town."""
        rng = self.rng
        graph = self.town.lanes
        if start is None:
            candidates = [
                i
                for i in graph.driving
                if not graph.lanes[i].in_junction and len(graph.lanes[i].points) > 20
            ]
            lane = int(candidates[rng.integers(len(candidates))])
            start = lane, int(rng.integers(2, len(graph.lanes[lane].points) - 10))
        self.route = Route(graph, *start, rng, plan)
        p0, p1 = self.route.points[0], self.route.points[1]
        self.pose = Pose(float(p0[0]), float(p0[1]), math.atan2(p1[1] - p0[1], p1[0] - p0[0]))
        self.weather = weather
        self.episode = self.episode + 1 if episode is None else episode
        self.noiser = SpikeNoiser(rng) if noisy else None
        self.movers = self._populate()
        self._in_lane, self._on_road = True, True

    def _populate(self) -> list[Mover]:
        rng, graph = self.rng, self.town.lanes
        movers = []
        for _ in range(self.n_vehicles):
            lane = int(graph.driving[rng.integers(len(graph.driving))])
            route = Route(graph, lane, 0, np.random.default_rng(int(rng.integers(1 << 30))))
            route._extend(150.0)
            colour = CAR_COLOURS[rng.integers(len(CAR_COLOURS))]
            movers.append(
                Mover(
                    route.points,
                    float(rng.uniform(3.0, 7.0)),
                    float(rng.uniform(0, 20)),
                    "vehicle",
                    colour,
                    route=route,
                )
            )
        for _ in range(self.n_pedestrians if graph.sidewalks else 0):
            path = graph.lanes[graph.sidewalks[rng.integers(len(graph.sidewalks))]]
            side = float(rng.uniform(-1.2, 1.2))
            heading = path.headings
            pts = path.points + side * np.stack([-np.sin(heading), np.cos(heading)], 1)
            colour = CLOTHES[rng.integers(len(CLOTHES))]
            length = float(np.hypot(*np.diff(pts, axis=0).T).sum())
            movers.append(
                Mover(
                    pts,
                    float(rng.uniform(0.8, 1.6)),
                    float(rng.uniform(0, length)),
                    "pedestrian",
                    colour,
                    direction=float(rng.choice([-1, 1])),
                )
            )
        return movers

    def dynamic_props(self) -> Props:
        rows = []
        ex, ey = self.pose.x, self.pose.y
        for mover in self.movers:
            x, y, yaw = mover.pose()
            if (x - ex) ** 2 + (y - ey) ** 2 > 100.0**2:
                continue
            if mover.kind == "vehicle":
                if (x - ex) ** 2 + (y - ey) ** 2 < 9.0:  # never drawn inside the ego car
                    continue
                rows.append(
                    box_row(
                        x,
                        y,
                        yaw,
                        CAR_LENGTH_M,
                        CAR_WIDTH_M,
                        1.45,
                        "Vehicles",
                        Material.CAR,
                        mover.color,
                    )
                )
            else:
                rows.append(
                    box_row(
                        x, y, yaw, 0.35, 0.55, 1.75, "Pedestrians", Material.PERSON, mover.color
                    )
                )
        return Props.from_rows(rows)

    # ------------------------------------------------------------ ticking

    def observe(
        self, render: bool = True, offset: tuple[float, float] | None = None
    ) -> Frame | None:
        """Render the current instant; the label is the clean expert steer for this pose.
        With render=False only the expert's steer is computed (fast expert drives). With
        `offset` (metres to the left, radians to the left), the camera sees from the car's
        pose shifted and turned by it, and the frame carries that pose and the expert's steer
        from it; the car drives on from its own."""
        assert self.route is not None, "start_episode first"
        self._expert = pure_pursuit(self.pose, self.route, self.speed_mps)
        self._command = route_command(self.route, self.route.cursor)
        self._noise = self.noiser.noise(self.sim_time_s, self.speed_mps) if self.noiser else 0.0
        if not render:
            return None
        pose, label = self.pose, self._expert
        if offset is not None:
            shift, turn = offset
            cursor = self.route.cursor
            pose = Pose(
                pose.x - shift * math.sin(pose.yaw),
                pose.y + shift * math.cos(pose.yaw),
                math.atan2(math.sin(pose.yaw + turn), math.cos(pose.yaw + turn)),
            )
            label = pure_pursuit(pose, self.route, self.speed_mps)
            self.route.cursor = cursor
        rgb, semantic = self.renderer.render(
            pose.x, pose.y, pose.yaw, self.weather, self.dynamic_props(), self.seq
        )
        return Frame(
            rgb=rgb,
            semantic=semantic,
            sim=self.sim_id,
            seq=self.seq,
            sim_time_s=round(self.sim_time_s, 6),
            steer_expert=label,
            steer_applied=self.noisy_expert,
            speed_mps=self.speed_mps,
            weather=self.weather.id,
            town=self.town.name,
            pose_x_m=pose.x,
            pose_y_m=pose.y,
            pose_yaw_rad=pose.yaw,
            camera=self.camera,
            episode=max(0, self.episode),
            paint=self.town.paint.profile,
            command=self._command,
        )

    @property
    def command(self) -> int:
        """The route's CoRL2017 command at the pose `observe` last saw."""
        return self._command

    @property
    def noisy_expert(self) -> float:
        """What the data collector drives with: expert plus noise (the label stays clean)."""
        return float(np.clip(self._expert + self._noise, -1.0, 1.0))

    def advance(self, steer: float | None = None) -> DriveState:
        """Apply `steer` (default: the noisy expert) for one tick and move everything."""
        applied = self.noisy_expert if steer is None else float(np.clip(steer, -1.0, 1.0))
        before = self.pose
        self.pose = bicycle_step(self.pose, self.speed_mps, applied, self.dt_s)
        for mover in self.movers:
            mover.step(self.dt_s)
        self.metrics.distance_m += math.hypot(self.pose.x - before.x, self.pose.y - before.y)
        self.sim_time_s += self.dt_s
        self.seq += 1
        return self._measure(applied, "expert" if steer is None else "bus")

    def _measure(self, applied: float, driver: str) -> DriveState:
        assert self.route is not None
        i, lateral = self.route.locate(*self.pose.rear_axle())
        _, lateral = self._lateral_at_centre(i)
        width = float(self.route.widths[min(i, len(self.route.widths) - 1)])
        in_lane = abs(lateral) <= width / 2 - CAR_WIDTH_M / 2
        on_road = bool(
            self.town.on_road[
                tuple(
                    a[0] for a in self.town.cell(np.array([self.pose.x]), np.array([self.pose.y]))
                )
            ]
        )
        m = self.metrics
        m.samples += 1
        m.in_lane_samples += in_lane
        m.abs_deviation_sum += abs(lateral)
        m.sq_deviation_sum += lateral**2
        if self._in_lane and not in_lane:
            m.lane_departures += 1
            if m.first_departure_m is None:
                m.first_departure_m = m.distance_m
        if self._on_road and not on_road:
            m.offroad_events += 1
        self._in_lane, self._on_road = in_lane, on_road
        if abs(lateral) > LOST_M:  # put it back on the route, facing along it
            p = self.route.points[i]
            self.pose = Pose(float(p[0]), float(p[1]), self.route.heading_at(i))
            m.resets += 1
        return DriveState(
            sim=self.sim_id,
            seq=self.seq,
            sim_time_s=round(self.sim_time_s, 6),
            town=self.town.name,
            weather=self.weather.id,
            x_m=self.pose.x,
            y_m=self.pose.y,
            yaw_rad=self.pose.yaw,
            speed_mps=self.speed_mps,
            steer_applied=applied,
            driver=driver,
            lateral_deviation_m=lateral,
            in_lane=in_lane,
            distance_m=m.distance_m,
            lane_departures=m.lane_departures,
            offroad_events=m.offroad_events,
            expert_takeovers=m.expert_takeovers,
            samples=m.samples,
            in_lane_samples=m.in_lane_samples,
            resets=m.resets,
        )

    def footprint_shares(self) -> tuple[float, float]:
        """(share on the opposite lane, share off the road) of the car's footprint, as CARLA
        0.8 measures `intersection_otherlane` and `intersection_offroad`: points over the car's
        rectangle, on the road but left of the route's lane (right-hand traffic; not inside a
        junction, where no lane is opposite), and off the road."""
        assert self.route is not None
        j, _ = self._lateral_at_centre(self.route.cursor)
        pts = self.route.points
        k = min(j + 1, len(pts) - 1)
        a, b = pts[max(0, k - 1)], pts[k]
        tx, ty = (b - a) / (math.hypot(*(b - a)) or 1.0)
        heading = np.array([math.cos(self.pose.yaw), math.sin(self.pose.yaw)])
        left = np.array([-heading[1], heading[0]])
        x = self.pose.x + FOOTPRINT_ALONG[:, None] * heading[0] + FOOTPRINT_ACROSS * left[0]
        y = self.pose.y + FOOTPRINT_ALONG[:, None] * heading[1] + FOOTPRINT_ACROSS * left[1]
        on_road = self.town.on_road[self.town.cell(x.ravel(), y.ravel())]
        lateral = (x.ravel() - a[0]) * -ty + (y.ravel() - a[1]) * tx
        width = float(self.route.widths[min(j, len(self.route.widths) - 1)])
        junction = self.town.lanes.lanes[int(self.route.lane_of_point[j])].in_junction
        opposite = on_road & (lateral > width / 2) & (not junction)
        return float(opposite.mean()), float(1.0 - on_road.mean())

    def _lateral_at_centre(self, i: int) -> tuple[int, float]:
        pts = self.route.points
        lo, hi = max(0, i - 5), min(len(pts), i + 15)
        d2 = (pts[lo:hi, 0] - self.pose.x) ** 2 + (pts[lo:hi, 1] - self.pose.y) ** 2
        j = lo + int(np.argmin(d2))
        k = min(j + 1, len(pts) - 1)
        a, b = pts[max(0, k - 1)], pts[k]
        t = b - a
        norm = math.hypot(*t) or 1.0
        return j, ((self.pose.x - a[0]) * -t[1] + (self.pose.y - a[1]) * t[0]) / norm


def compile_kernels() -> None:
    """Renders one frame of Town01, so that the renderer's numba kernels are in numba's cache
    before a simulator, a collection or a closed loop needs them."""
    from services.simulator.town import load_town

    world = World(load_town("Town01"))
    world.start_episode(WEATHERS[1], noisy=False)
    world.observe()
