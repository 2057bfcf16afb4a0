import dataclasses
import math

import numpy as np
import pytest

from services.core.camera import Camera
from services.core.labels import CARLA_LABELS
from services.simulator.ground import Material
from services.simulator.props import Props, box_row
from services.simulator.render import CameraRays, Renderer
from services.simulator.weather import WEATHERS

L = {label.name: label.id for label in CARLA_LABELS}


def pose_on_straight(town):
    """A pose in a driving lane, looking along it."""
    lane = max(
        (town.lanes.lanes[i] for i in town.lanes.driving if not town.lanes.lanes[i].in_junction),
        key=lambda p: p.length_m,
    )
    i = len(lane.points) // 3
    return float(lane.points[i][0]), float(lane.points[i][1]), float(lane.headings[i])


def ahead(pose, metres, left=0.0):
    x, y, yaw = pose
    return (
        x + metres * math.cos(yaw) - left * math.sin(yaw),
        y + metres * math.sin(yaw) + left * math.cos(yaw),
    )


def scene(town, rows):
    return Renderer(dataclasses.replace(town, props=Props.from_rows(rows)), Camera())


def test_pinhole_follows_the_corl_mount():
    cam = Camera()
    assert cam.focal_px == pytest.approx(200 / (2 * math.tan(math.radians(50))))
    rays = CameraRays(cam)
    # a ground point straight ahead projects onto the centre column, below the horizon
    x_m = 10.0
    cam_pt = rays.to_camera(np.array([cam.x_m + x_m, 0.0, 0.0]), 0.0, 0.0, 0.0)
    u, v = rays.project(cam_pt)
    assert u == pytest.approx(100.0)
    expected = 44 + cam.focal_px * math.tan(math.atan2(cam.z_m, x_m) - math.radians(15))
    assert v == pytest.approx(expected, abs=1e-6)
    # and the precomputed ground table agrees with it
    row, col = int(v), 99
    assert rays.ground_x[row, col] == pytest.approx(cam.x_m + x_m, rel=0.08)


@pytest.mark.parametrize("size", [(200, 88), (400, 300), (800, 600)])
def test_any_resolution_renders_both_images(town02, size):
    r = Renderer(town02, Camera(width=size[0], height=size[1]))
    rgb, semantic = r.render(*pose_on_straight(town02), WEATHERS[1])
    assert rgb.shape == (size[1], size[0], 3) and rgb.dtype == np.uint8
    assert semantic.shape == (size[1], size[0]) and semantic.max() <= 12
    assert {L["Roads"], L["None"]} <= set(np.unique(semantic).tolist())


def test_labels_mark_exactly_the_pixels_a_surface_shows(town02):
    """Recolour one car: the RGB changes on exactly the pixels labelled Vehicles."""
    pose = pose_on_straight(town02)
    x, y = ahead(pose, 12)
    red = scene(
        town02, [box_row(x, y, pose[2], 4.5, 1.85, 1.45, "Vehicles", Material.CAR, (200, 20, 20))]
    )
    blue = scene(
        town02, [box_row(x, y, pose[2], 4.5, 1.85, 1.45, "Vehicles", Material.CAR, (20, 20, 200))]
    )
    rgb_a, sem_a = red.render(*pose, WEATHERS[1])
    rgb_b, sem_b = blue.render(*pose, WEATHERS[1])
    assert np.array_equal(sem_a, sem_b)
    changed = (rgb_a != rgb_b).any(axis=2)
    car = sem_a == L["Vehicles"]
    assert car.sum() > 100
    # dark glass and tyres do not take the body colour; everything else that changed is car
    assert not (changed & ~car).any()
    assert changed.sum() > 0.5 * car.sum()


def test_nearer_surfaces_hide_farther_ones(town02):
    pose = pose_on_straight(town02)
    car = box_row(
        *ahead(pose, 10), pose[2], 4.5, 1.85, 1.45, "Vehicles", Material.CAR, (200, 20, 20)
    )
    wall = box_row(*ahead(pose, 25), pose[2], 0.3, 12, 3.0, "Walls", Material.WALL, (150, 140, 130))
    _, sem = scene(town02, [wall, car]).render(*pose, WEATHERS[1])
    _, sem_rev = scene(town02, [car, wall]).render(*pose, WEATHERS[1])
    assert np.array_equal(sem, sem_rev)  # the order props are listed in does not matter
    col = 100
    column = sem[:, col]
    assert L["Vehicles"] in column and L["Walls"] in column
    # the car, nearer, is drawn over the wall where they overlap: directly above the car's
    # lowest pixel the wall never reappears below it
    car_rows = np.nonzero(column == L["Vehicles"])[0]
    wall_rows = np.nonzero(column == L["Walls"])[0]
    assert wall_rows.max() < car_rows.max()
    # a wall nearer than the car hides it completely
    near_wall = box_row(
        *ahead(pose, 6), pose[2], 0.3, 30, 6.0, "Walls", Material.WALL, (150, 140, 130)
    )
    _, hidden = scene(town02, [car, near_wall]).render(*pose, WEATHERS[1])
    assert not (hidden == L["Vehicles"]).any()


def test_a_box_beside_the_camera_is_clipped_not_lost(town02):
    pose = pose_on_straight(town02)
    beside = box_row(
        *ahead(pose, 2.5, left=2.5), pose[2], 6.0, 1.0, 2.0, "Walls", Material.WALL, (150, 140, 130)
    )
    _, sem = scene(town02, [beside]).render(*pose, WEATHERS[1])
    assert (sem[:, :40] == L["Walls"]).sum() > 200  # it fills the left edge of the view


def test_corl2017_camera_has_cil_geometry():
    cam = Camera.corl2017()
    assert cam.kind == "corl2017" and Camera.of_kind("auto", 200, 88) == cam
    assert Camera.of_kind("auto", 400, 300).kind == "pinhole"
    f800 = 400 / math.tan(math.radians(50))
    assert cam.focal_px == pytest.approx(f800 / 4)  # pixels 4.0 sensor pixels wide
    assert cam.focal_y_px == pytest.approx(f800 * 88 / 395)  # and 4.49 tall
    # the principal point sits 12.5 sensor rows above the strip's centre
    assert cam.principal_point[1] == pytest.approx(44 - 12.5 * 88 / 395)


def test_corl2017_frame_is_the_800x600_frame_cut_to_rows_115_510_and_resized(town02):
    """The same pose and traffic through the 800x600 sensor, cropped and resized by nearest
    pixel centre, gives the corl2017 200x88 labels on at least 97% of pixels."""
    import cv2

    from services.simulator.world import World

    world = World(town02, seed=4)
    world.start_episode(WEATHERS[1], noisy=False)
    small = Renderer(town02, Camera.corl2017())
    big = Renderer(town02, Camera(width=800, height=600))
    for _ in range(4):
        for _ in range(25):
            world.observe(render=False)
            world.advance()
        pose, dynamic = (world.pose.x, world.pose.y, world.pose.yaw), world.dynamic_props()
        _, labels = small.render(*pose, WEATHERS[1], dynamic)
        _, sensor = big.render(*pose, WEATHERS[1], dynamic)
        cut = cv2.resize(sensor[115:510], (200, 88), interpolation=cv2.INTER_NEAREST_EXACT)
        assert (cut == labels).mean() >= 0.97
        assert len(np.unique(labels)) >= 4  # a scene, not an empty frame
