import numpy as np
import pytest

from services.core.messages import Frame
from services.simulator.vehicle import Pose
from services.simulator.weather import WEATHERS
from services.simulator.world import World


@pytest.mark.slow
@pytest.mark.parametrize("town", ["town01", "town02"])
def test_expert_keeps_its_lane_through_junctions(town, request):
    world = World(request.getfixturevalue(town), seed=3)
    world.start_episode(WEATHERS[1], noisy=False)
    for _ in range(2500):  # 1.5 km at 6 m/s
        world.observe(render=False)
        world.advance()
    summary = world.metrics.summary()
    assert summary["distance_km"] == pytest.approx(1.5, abs=0.02)
    assert summary["time_in_lane"] == 1.0 and summary["lane_departures"] == 0
    # its look-ahead of 1.2 s of travel cuts the bends a little, within the lane
    assert summary["offroad_events"] == 0 and summary["rms_lateral_m"] < 0.3
    assert world.route.turns >= 5  # it chose at forks along the way


def test_noise_drives_while_the_label_stays_clean(town02):
    world = World(town02, seed=4)
    world.start_episode(WEATHERS[1], noisy=True)
    labels, applied = [], []
    for _ in range(300):
        frame = world.observe()
        labels.append(frame.steer_expert)
        applied.append(frame.steer_applied)
        world.advance()
    labels, applied = np.array(labels), np.array(applied)
    assert (np.abs(applied - labels) > 1e-3).sum() > 20  # the car was pushed off course
    assert world.metrics.summary()["mean_abs_lateral_m"] > 0.05  # and it felt it
    assert world.metrics.resets == 0  # yet the expert recovered every time


def test_frames_carry_pose_time_and_sequence(town02):
    world = World(town02, seed=5)
    world.start_episode(WEATHERS[3], noisy=False)
    frames = []
    for _ in range(3):
        frames.append(world.observe())
        world.advance()
    assert [f.seq for f in frames] == [0, 1, 2]
    assert [f.sim_time_s for f in frames] == pytest.approx([0.0, 0.1, 0.2])
    assert all(isinstance(f, Frame) and f.weather == 3 and f.town == "Town02" for f in frames)
    assert frames[1].pose_x_m != frames[0].pose_x_m
    Frame.decode(frames[0].encode())  # valid on the wire


def test_driving_by_outside_steering_counts_departures(town02):
    world = World(town02, seed=6)
    world.start_episode(WEATHERS[1], noisy=False)
    for _ in range(60):
        world.observe(render=False)
        world.advance(steer=0.3)  # a bad driver, hard right
    summary = world.metrics.summary()
    assert summary["lane_departures"] >= 1 and summary["km_to_first_departure"] is not None
    assert summary["offroad_events"] >= 1


def test_the_command_names_the_turn_of_the_next_junction(town02):
    from services.core.camera import COMMANDS, GO_STRAIGHT, LANE_FOLLOW, TURN_LEFT, TURN_RIGHT
    from services.simulator.vehicle import COMMAND_AHEAD_M

    world = World(town02, seed=1)
    world.start_episode(WEATHERS[4], noisy=False)
    seen = set()
    for _ in range(1500):
        world.observe(render=False)
        route, i = world.route, world.route.cursor
        command = world.command
        assert command in COMMANDS
        lane = town02.lanes.lanes[int(route.lane_of_point[i])]
        if lane.in_junction:  # inside a junction: its own turn
            turn = np.degrees(np.angle(np.exp(1j * (lane.headings[-1] - lane.headings[0]))))
            expected = TURN_LEFT if turn > 30 else TURN_RIGHT if turn < -30 else GO_STRAIGHT
            assert command == expected
        ahead = np.hypot(*np.diff(route.points[i:], axis=0).T).cumsum()
        near = route.lane_of_point[i : i + int(np.searchsorted(ahead, COMMAND_AHEAD_M)) + 2]
        if not any(town02.lanes.lanes[int(k)].in_junction for k in near):
            assert command == LANE_FOLLOW
        seen.add(command)
        world.advance()
    assert LANE_FOLLOW in seen and len(seen) >= 3  # 900 m of Town02 turn at junctions


def test_a_frame_seen_from_beside_the_car_carries_that_pose_and_its_own_label(town02):
    def world_at_start():
        world = World(town02, seed=2, vehicles=0, pedestrians=0)
        world.start_episode(WEATHERS[4], noisy=False)
        for _ in range(30):
            world.observe(render=False)
            world.advance()
        return world

    seeing, plain, placed = world_at_start(), world_at_start(), world_at_start()
    beside = seeing.observe(offset=(0.8, np.radians(10.0)))
    own = plain.observe()
    assert np.hypot(beside.pose_x_m - own.pose_x_m, beside.pose_y_m - own.pose_y_m) == (
        pytest.approx(0.8)
    )
    assert beside.pose_yaw_rad == pytest.approx(own.pose_yaw_rad + np.radians(10.0))
    assert beside.steer_expert > own.steer_expert + 0.05  # turned and shifted left: steer right
    # a car that stands where that camera stood sees the same and is labelled the same
    placed.pose = Pose(beside.pose_x_m, beside.pose_y_m, beside.pose_yaw_rad)
    there = placed.observe()
    assert there.steer_expert == beside.steer_expert
    assert np.array_equal(there.semantic, beside.semantic)
    # and the car itself drives on from its own pose
    assert seeing.advance() == plain.advance()
