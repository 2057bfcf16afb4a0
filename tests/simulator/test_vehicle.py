import math

import numpy as np
import pytest

from services.simulator.vehicle import (
    MAX_STEER_DEG,
    WHEELBASE_M,
    Pose,
    SpikeNoiser,
    angle_to_steer,
    bicycle_step,
    steer_to_angle,
)


def test_steer_maps_to_plus_minus_70_degrees():
    assert steer_to_angle(1.0) == pytest.approx(math.radians(MAX_STEER_DEG))
    assert steer_to_angle(-3.0) == pytest.approx(-math.radians(70))  # clipped
    assert angle_to_steer(math.radians(35)) == pytest.approx(0.5)


def test_kinematic_bicycle():
    pose = Pose(0.0, 0.0, 0.0)
    straight = bicycle_step(pose, 5.0, 0.0, 0.1)
    assert (straight.x, straight.y, straight.yaw) == pytest.approx((0.5, 0.0, 0.0))
    right = bicycle_step(pose, 5.0, 0.1, 0.1)  # CARLA: positive steer turns right
    expected_rate = -5.0 * math.tan(steer_to_angle(0.1)) / WHEELBASE_M
    assert right.yaw == pytest.approx(expected_rate * 0.1)
    assert right.y < 0
    # a full circle at constant steer comes back to the start
    p = pose
    radius = WHEELBASE_M / math.tan(steer_to_angle(0.2))
    steps = int(round(2 * math.pi * radius / (5.0 * 0.01)))
    for _ in range(steps):
        p = bicycle_step(p, 5.0, 0.2, 0.01)
    assert math.hypot(p.x, p.y) < 0.1


def test_spike_noise_is_bounded_lasts_and_is_seeded():
    def run(seed):
        noiser = SpikeNoiser(np.random.default_rng(seed))
        return np.array([noiser.noise(t * 0.1, 6.0) for t in range(3000)])

    a, b = run(1), run(1)
    assert np.array_equal(a, b)
    scale = 25 / (2.3 * 6.0 * 3.6 + 5)
    assert np.abs(a).max() <= 0.55 * scale + 1e-9
    active = a != 0
    assert 0.05 < active.mean() < 0.9
    # pulses last at least 0.5 s (5 ticks) and are one-signed, triangular
    edges = np.flatnonzero(np.diff(active.astype(int)))
    lengths = np.diff(edges)[::2] if active[0] == 0 else np.diff(edges)[1::2]
    assert lengths.min() >= 5
