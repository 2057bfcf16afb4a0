"""`slr drive`: the learned pipeline drives a closed loop over the router, and the expert drives
the same town, seed and weather; their lane metrics side by side (docs/design.md section 1.4)."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

from services.core.bus import Bus
from services.core.settings import Settings
from services.core.topics import STATE, Delivery
from services.driving.closed_loop import ExpertPolicy, Policy, RouteSpec, drive_route
from services.simulator.town import load_town
from services.simulator.world import DriveMetrics
from services.stack.launcher import StartupError, Supervisor, free_port
from services.stack.processes import by_name


@dataclass(frozen=True)
class DriveSpec:
    km: float = 1.0
    town: str = "Town02"
    weather: int = 4  # a CoRL2017 test weather
    seed: int = 0
    speed_mps: float = 6.0
    remapping: str = "paper"
    timeout_s: float = 2.0  # lockstep: after this the expert steers one tick (counted)

    def __post_init__(self) -> None:
        if not 0.0 < self.km <= 100.0:
            raise ValueError(f"km must be in (0, 100], not {self.km}")

    def route(self) -> RouteSpec:
        """The route this drive follows, as the benchmark and DAgger give theirs."""
        return RouteSpec(self.town, self.seed, self.weather, self.km * 1000, self.speed_mps)


def drive_in_process(spec: DriveSpec, policy: Policy) -> dict:
    """`policy` drives the same town, seed and weather in this process (no bus)."""
    return drive_route(policy, spec.route(), town=load_town(spec.town, spec.seed)).metrics.summary()


def drive_expert(spec: DriveSpec) -> dict:
    """The expert on the same town, seed and weather (no rendering needed)."""
    return drive_in_process(spec, ExpertPolicy())


def drive_learned(
    spec: DriveSpec,
    settings: Settings,
    echo: Callable[[str], None],
    progress: Callable[[float], None] | None = None,
    stop: threading.Event | None = None,
) -> dict:
    """Router, simulator (closed loop, lockstep), perception and control as child processes
    on a free loopback port; returns the lane metrics once the car has driven `spec.km`."""
    stop = stop or threading.Event()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    local = settings.model_copy(update={"zenoh_connect": [endpoint], "zenoh_listen": [endpoint]})
    supervisor = Supervisor(local, by_name(["simulator", "perception", "control"]), echo, stop)
    supervisor.extra_env = {
        "SLR_SIM_ID": "drive",
        "SLR_SIM_CLOSED_LOOP": "true",
        "SLR_SIM_RATE_HZ": "0",
        "SLR_SIM_TOWN": spec.town,
        "SLR_SIM_WEATHERS": str(spec.weather),
        "SLR_SIM_SEED": str(spec.seed),
        "SLR_SIM_SPEED_MPS": str(spec.speed_mps),
        "SLR_SIM_EPISODE_FRAMES": str(10**9),
        "SLR_SIM_STEER_TIMEOUT_S": str(spec.timeout_s),
        "SLR_REMAPPING": spec.remapping,
        "SLR_DATA_DIR": str(settings.data_dir),
        "SLR_SHIPPED_MODELS": str(settings.shipped_models).lower(),
        "SLR_PERCEPTION_RECONSTRUCT": "false",  # driving needs only the latent
    }
    metrics = DriveMetrics()
    try:
        supervisor.start()
        with Bus.connect(local, "drive") as bus:
            states = bus.subscribe(STATE, delivery=Delivery.RELIABLE, sim="drive")
            while metrics.distance_m < spec.km * 1000 and not stop.is_set():
                dead = supervisor.dead_child()
                if dead is not None:
                    raise StartupError(f"{dead.spec.name} died while driving: {dead.why()}")
                received = states.recv(timeout=30)
                if received is None:
                    raise StartupError("the simulator published no state for 30 s")
                metrics.add_state(received.message)
                if progress is not None:
                    progress(metrics.distance_m / 1000)
    finally:
        supervisor.shutdown()
    return metrics.summary()
