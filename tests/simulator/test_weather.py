import numpy as np
import pytest

from services.core.camera import Camera
from services.simulator.render import Renderer
from services.simulator.weather import WEATHER_NAMES, WEATHERS, weather_by
from tests.simulator.test_render import pose_on_straight


def test_the_15_carla_presets_by_id_and_name():
    assert [WEATHERS[i].name for i in range(15)] == list(WEATHER_NAMES)
    assert WEATHER_NAMES[1] == "ClearNoon" and WEATHER_NAMES[14] == "SoftRainSunset"
    assert weather_by("hardrainnoon").id == 6 and weather_by(8).name == "ClearSunset"
    assert weather_by("3").name == "WetNoon"
    with pytest.raises(ValueError, match="0..14"):
        weather_by(15)
    with pytest.raises(ValueError, match="unknown weather"):
        weather_by("Snow")
    assert all(w.sunset for w in WEATHERS.values() if "Sunset" in w.name)
    assert WEATHERS[6].rain > WEATHERS[7].rain > 0 and WEATHERS[1].rain == 0
    assert WEATHERS[3].wetness > 0 and WEATHERS[1].wetness == 0


def test_weather_changes_rgb_only(town01):
    renderer = Renderer(town01, Camera())
    pose = pose_on_straight(town01)
    images = {w: renderer.render(*pose, WEATHERS[w]) for w in range(15)}
    reference = images[1][1]
    for w, (_, semantic) in images.items():
        assert np.array_equal(semantic, reference), WEATHERS[w].name
    clear, rain, sunset = images[1][0], images[6][0], images[8][0]
    assert np.abs(clear.astype(int) - rain.astype(int)).mean() > 10
    assert np.abs(clear.astype(int) - sunset.astype(int)).mean() > 10
    # sunset light is warm: more red than blue on the road
    road = reference == 7
    assert sunset[road][:, 0].mean() > sunset[road][:, 2].mean()
