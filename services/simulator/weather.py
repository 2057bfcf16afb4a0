"""The 15 weather presets of CARLA 0.8 (WeatherId), as lighting and atmosphere parameters.

Weather changes only how surfaces look: sun, sky, clouds, shadows, wet roads, rain and fog.
It never moves geometry, so the semantic map of a pose is the same under all of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.core.collect_spec import WEATHER_NAMES, weather_id


@dataclass(frozen=True)
class Weather:
    id: int
    name: str
    sun_elevation_deg: float
    cloudiness: float  # 0 clear .. 1 overcast
    wetness: float  # 0 dry .. 1 soaked (darker, reflective road)
    rain: float  # 0 none .. 1 hard rain (streaks)
    fog_per_m: float  # extinction coefficient of the distance fog
    sun_azimuth_deg: float = 215.0

    @property
    def sunset(self) -> bool:
        return self.sun_elevation_deg < 20

    @property
    def sun_direction(self) -> np.ndarray:
        """Unit vector towards the sun, world frame (x east, y north, z up)."""
        el, az = math.radians(self.sun_elevation_deg), math.radians(self.sun_azimuth_deg)
        return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])

    @property
    def sun_light(self) -> float:
        """Direct light reaching the ground: the sun's height, dimmed by clouds."""
        return max(0.0, math.sin(math.radians(self.sun_elevation_deg))) ** 0.5 * (
            1.0 - 0.8 * self.cloudiness
        )

    @property
    def ambient(self) -> float:
        return (0.42 if not self.sunset else 0.55) + 0.18 * self.cloudiness

    @property
    def tint(self) -> np.ndarray:
        """Colour of the light (RGB multipliers)."""
        if self.sunset:
            warm = np.array([1.12, 0.92, 0.72])
            return warm * (1 - self.cloudiness * 0.5) + np.array([0.8, 0.8, 0.85]) * (
                self.cloudiness * 0.5
            )
        grey = np.array([0.92, 0.94, 1.0])
        return np.array([1.0, 1.0, 0.97]) * (1 - self.cloudiness) + grey * self.cloudiness

    def sky(self, elevation: np.ndarray) -> np.ndarray:
        """(..., 3) float RGB of the sky at view elevations (rad)."""
        t = np.clip(elevation / 0.6, 0.0, 1.0)[..., None]
        if self.sunset:
            horizon, zenith = np.array([250.0, 170, 110]), np.array([90.0, 110, 170])
        else:
            horizon, zenith = np.array([200.0, 220, 240]), np.array([70.0, 130, 210])
        clear = horizon * (1 - t) + zenith * t
        overcast = np.array([175.0, 178, 185]) * (0.9 - 0.25 * self.rain) * (1 - 0.15 * t)
        return clear * (1 - self.cloudiness) + overcast * self.cloudiness

    @property
    def fog_colour(self) -> np.ndarray:
        return self.sky(np.array(0.02))


def _preset(id_: int, name: str) -> Weather:
    sunset = "Sunset" in name
    elevation = 8.0 if sunset else 68.0
    cloud = {
        "Clear": 0.05,
        "Cloudy": 0.75,
        "Wet": 0.1,
        "WetCloudy": 0.75,
        "MidRain": 0.85,
        "MidRainy": 0.85,
        "HardRain": 1.0,
        "SoftRain": 0.6,
        "Default": 0.15,
    }
    key = name.replace("Noon", "").replace("Sunset", "")
    rain = {"MidRain": 0.55, "MidRainy": 0.55, "HardRain": 1.0, "SoftRain": 0.25}.get(key, 0.0)
    wet = 0.0 if key in ("Clear", "Cloudy", "Default") else (0.7 if rain == 0 else 0.5 + rain / 2)
    fog = 0.004 + 0.02 * rain + (0.004 if sunset else 0.0)
    return Weather(id_, name, elevation, cloud[key], wet, rain, fog)


WEATHERS: dict[int, Weather] = {i: _preset(i, n) for i, n in enumerate(WEATHER_NAMES)}
TRAIN_WEATHERS = (1, 3, 6, 8)  # CoRL2017
TEST_WEATHERS = (4, 14)


def weather_by(ref: int | str) -> Weather:
    """A preset by id (`3`) or name (`WetNoon`)."""
    return WEATHERS[weather_id(ref)]
