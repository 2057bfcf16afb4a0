import dataclasses
import math

import numpy as np
import pytest

from services.core.camera import PAINT_PROFILES, Camera
from services.core.labels import CARLA_LABELS
from services.simulator import kernels, paint
from services.simulator.ground import PAINT_FLAG, Material
from services.simulator.opendrive import read_opendrive
from services.simulator.props import Props
from services.simulator.render import Renderer
from services.simulator.town import load_town, town_path
from services.simulator.weather import WEATHERS

ROAD_LINES = CARLA_LABELS.by_name("RoadLines").id


@pytest.fixture(scope="module")
def town02_carla09():
    return load_town("Town02", seed=0, paint="carla09")


def longest_straight(town):
    """(road, s0, s1): the longest straight reference-line piece of a two-way road."""
    best = None
    for road in town.network.roads.values():
        if road.in_junction:
            continue
        for g in road.geometries:
            if abs(g.curvature) < 1e-12 and (best is None or g.length > best[2] - best[1]):
                best = (road, g.s, g.s + g.length)
    return best


def centre_offset(road, x, y, s0, s1):
    """(t, s) of world points relative to a straight piece of the road's centre line."""
    x0, y0 = road.point(np.array([s0]), road.lane_borders(road.sections[0], np.array([s0]))[0][0])
    h = road.reference(np.array([s0]))[2][0]
    dx, dy = x - x0[0], y - y0[0]
    along = dx * math.cos(h) + dy * math.sin(h)
    across = -dx * math.sin(h) + dy * math.cos(h)
    return across, s0 + along


def expected_paint(profile, t, s):
    """The paint a profile puts at (t, s) of a Town centre line, from the profile's numbers."""
    if profile == "carla08":
        width = 0.125
        offset = (paint.CARLA08_GAP_M + width) / 2
        return (np.abs(np.abs(t) - offset) <= width / 2), (np.abs(np.abs(t) - offset) - width / 2)
    on = (s % paint.DASH_PERIOD_M) < paint.DASH_ON_M
    edge = np.minimum(np.abs(np.abs(t) - 0.0625), np.abs(s % paint.DASH_PERIOD_M - 3.0))
    return (np.abs(t) <= 0.0625) & on, edge


@pytest.mark.parametrize("profile", ["carla08", "carla09"])
@pytest.mark.parametrize("camera", [Camera.corl2017(), Camera(width=800, height=600)])
def test_rendered_paint_is_exact_where_each_pixel_meets_the_ground(
    town02, town02_carla09, profile, camera
):
    """Every ground pixel near the centre line is RoadLines exactly where its ray meets the
    profile's stripes (up to 2 mm of an edge), at 200x88 as at 800x600."""
    town = town02 if profile == "carla08" else town02_carla09
    bare = dataclasses.replace(town, props=Props.empty())
    road, s0, s1 = longest_straight(town)
    s = s0 + 0.3 * (s1 - s0)
    x, y = road.point(np.array([s]), np.array([-2.0]))  # the right lane's centre
    yaw = float(road.reference(np.array([s]))[2][0])
    renderer = Renderer(bare, camera)
    _, semantic = renderer.render(float(x[0]), float(y[0]), yaw, WEATHERS[1])
    rays = renderer.rays
    c, sn = math.cos(yaw), math.sin(yaw)
    wx = x[0] + c * rays.ground_x - sn * rays.ground_y
    wy = y[0] + sn * rays.ground_x + c * rays.ground_y
    t, along = centre_offset(road, wx, wy, s0, s1)
    near = rays.ground & (np.abs(t) < 1.0) & (along > s0 + 1) & (along < s1 - 1)
    want, edge = expected_paint(profile, t, along)
    got = semantic == ROAD_LINES
    decided = near & (np.abs(edge) > 2e-3)
    assert want[decided].sum() > (30 if camera.width == 200 else 400)
    assert np.array_equal(got[decided], want[decided])


def test_carla08_is_a_continuous_double_solid_yellow_line_on_every_two_way_road(town01):
    lines = paint.paint_lines(town01.network, "carla08")
    two_way_roads = {
        road.id
        for road in town01.network.roads.values()
        if not road.in_junction
        and {lane.id for lane in road.sections[0].lanes.values() if lane.type == "driving"}
        >= {-1, 1}
    }
    assert len(lines) == len(two_way_roads) > 20
    for line in lines:
        stripes = line.style.stripes
        assert line.style.colour == paint.YELLOW and len(stripes) == 2
        assert not any(stripe.broken for stripe in stripes)
        widths = [stripe.width_m for stripe in stripes]
        gap = abs(stripes[0].offset_m - stripes[1].offset_m) - sum(widths) / 2
        assert all(0.10 <= w <= 0.125 for w in widths) and 0.10 <= gap <= 0.15
        assert stripes[0].offset_m == -stripes[1].offset_m  # centred on the lane border


def test_carla09_paints_the_opendrive_marks_as_written(town01):
    lines = paint.paint_lines(town01.network, "carla09")
    assert lines and all(len(line.style.stripes) == 1 for line in lines)
    assert all(line.style.stripes[0].broken for line in lines)
    assert all(line.style.stripes[0].width_m == 0.125 for line in lines)


def test_no_paint_inside_junctions(town01):
    for profile in PAINT_PROFILES:
        network = town01.network
        assert all(
            not paint.road_lines(road, profile)
            for road in network.roads.values()
            if road.in_junction
        )


@pytest.mark.parametrize("profile", ["carla08", "carla09"])
def test_procedural_towns_follow_the_profile(profile):
    town = load_town("procedural:2", paint=profile)
    assert town.paint.profile == profile
    lines = paint.paint_lines(town.network, profile)
    stripes = {len(line.style.stripes) for line in lines}
    assert stripes == ({2} if profile == "carla08" else {1})


def test_carla08_carries_more_road_lines_than_carla09(town02, town02_carla09):
    """Same poses, same props: only the paint differs, and 0.8's double line shows more."""
    from services.simulator.world import World

    shares = {}
    for name, town in (("carla08", town02), ("carla09", town02_carla09)):
        world = World(town, seed=7, vehicles=0, pedestrians=0)
        world.start_episode(WEATHERS[1], noisy=False)
        pixels = 0
        for _ in range(40):
            frame = world.observe()
            pixels += int((frame.semantic == ROAD_LINES).sum())
            assert frame.paint == name
            world.advance()
        shares[name] = pixels
    assert shares["carla08"] > 2 * shares["carla09"] > 0


def test_the_raster_flags_exactly_the_cells_of_the_field(town02):
    codes = town02.ground_codes
    flagged = (codes & PAINT_FLAG) > 0
    assert flagged.sum() == len(town02.paint)
    assert flagged[town02.paint.cells(codes.shape)].all()
    assert np.array_equal(codes & 63, town02.material)
    assert not np.isin(town02.material, [Material.PAINT_YELLOW, Material.PAINT_WHITE]).any()


def test_unknown_profile_is_named():
    with pytest.raises(ValueError, match="carla08, carla09"):
        load_town("Town02", paint="carla10")
    with pytest.raises(ValueError, match="carla08, carla09"):
        paint.paint_lines(read_opendrive(town_path("Town02")), "none")


def test_kernel_constants_mirror_their_sources():
    assert (kernels.DASH_ON_M, kernels.DASH_PERIOD_M) == (paint.DASH_ON_M, paint.DASH_PERIOD_M)
    assert kernels.PAINT_FLAG == PAINT_FLAG and kernels.MATERIAL_BITS == PAINT_FLAG - 1
    assert (1 << kernels.TILE_BITS, kernels.TILE_MASK + 1) == (1 << paint.TILE_BITS,) * 2
    assert max(Material) < PAINT_FLAG
    for name in ("FACADE", "WALL", "FENCE", "FOLIAGE", "METAL", "SIGN", "CAR", "PERSON", "BARK"):
        assert getattr(kernels, name) == Material[name], name
