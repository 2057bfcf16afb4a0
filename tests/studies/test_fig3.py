import copy

import numpy as np
import pytest
import torch

import services.studies.fig3 as fig3_module
from services.core.labels import CARLA_LABELS
from services.models.steering_cnn import SteeringCNN, SteeringCNNConfig
from services.studies.fig3 import fig3, pick_frames, sanity_check, vehicles_ahead
from services.studies.gradcam import empty_maps, signed_parts
from services.studies.results import EmptyMaps

ROADS = CARLA_LABELS.by_name("Roads").id
VEHICLES = CARLA_LABELS.by_name("Vehicles").id


def road_maps(frames: int) -> np.ndarray:
    return np.full((frames, 88, 200), ROADS, np.uint8)


def test_pick_frames_spans_the_steering_range_and_finds_the_vehicle_ahead():
    steer = np.array([0.05, -0.4, 0.3, 0.01, -0.1])
    semantic = road_maps(5)
    semantic[4, 60:80, 90:110] = VEHICLES  # ahead: lower half, central third
    semantic[2, 60:88, 0:60] = VEHICLES  # more vehicle pixels, but off to the left
    semantic[0, 0:20, 90:110] = VEHICLES  # central but above the horizon: not ahead
    assert vehicles_ahead(semantic).tolist() == [0, 0, 0, 0, 400]
    assert pick_frames(steer, semantic) == [
        (1, "left turn"),
        (3, "straight"),
        (2, "right turn"),
        (4, "vehicle ahead"),
    ]
    semantic[0, 26:88, 66:133] = VEHICLES  # the whole region: the camera inside a car
    assert pick_frames(steer, semantic)[-1] == (4, "vehicle ahead")


def test_pick_frames_skips_what_the_frames_do_not_show_and_never_repeats():
    # no vehicle ahead anywhere: three picks
    steer = np.array([0.2, -0.3, 0.0])
    assert pick_frames(steer, road_maps(3)) == [
        (1, "left turn"),
        (2, "straight"),
        (0, "right turn"),
    ]
    # no left turn, and the vehicle is in the frame already shown as the right turn
    steer = np.array([0.1, 0.5])
    semantic = road_maps(2)
    semantic[1, 60:80, 90:110] = VEHICLES
    assert pick_frames(steer, semantic) == [(0, "straight"), (1, "right turn")]
    # one frame is shown once, as the turn it is
    assert pick_frames(np.array([-0.2]), road_maps(1)) == [(0, "left turn")]


def model_and_frames(seed: int, frames: int = 4):
    torch.manual_seed(seed)
    model = SteeringCNN(SteeringCNNConfig.rgb()).eval()
    return model, torch.rand(frames, 3, 88, 200)


def test_sanity_check_reports_a_correlation_and_a_verdict(monkeypatch):
    model, x = model_and_frames(seed=2)  # a seed whose |steer| maps all have heat
    before = {k: v.clone() for k, v in model.state_dict().items()}
    result = sanity_check(model, model.layer(7), x, seed=0)
    assert result.frames == 4 and result.empty_trained == 0
    assert result.passes == (result.spearman < 0.5)
    assert "Spearman" in result.rule and "randomised" in result.rule
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())
    # a "randomised" copy that kept the trained weights correlates perfectly: the check fails
    monkeypatch.setattr(fig3_module, "randomised_copy", lambda net, seed: copy.deepcopy(net))
    unrandomised = sanity_check(model, model.layer(7), x, seed=0)
    assert unrandomised.spearman == pytest.approx(1.0) and unrandomised.frames == 4
    assert unrandomised.passes is False


def test_sanity_check_fails_when_the_trained_maps_are_empty():
    model, x = model_and_frames(seed=0)  # its |steer| maps are all empty after the ReLU
    result = sanity_check(model, model.layer(7), x, seed=0)
    assert result.empty_trained == 4 and result.frames == 0
    assert result.passes is False  # a correlation of 0 with nothing compared proves nothing


def test_fig3_writes_a_png(tmp_path):
    model, x = model_and_frames(seed=2)
    rgb = (x.permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8)
    steer = np.array([-0.3, 0.0, 0.4, 0.1])
    semantic = road_maps(4)
    semantic[3, 60:80, 90:110] = VEHICLES
    parts = {k: v.numpy() for k, v in signed_parts(model, model.layer(7), x).items()}
    parts["left"][1] = 0.0  # an empty map is drawn, not skipped
    picks = pick_frames(steer, semantic)
    assert len(picks) == 4
    path = tmp_path / "fig3.png"
    fig3(
        rgb,
        semantic,
        steer,
        parts,
        picks,
        path,
        empty=EmptyMaps(
            magnitude=0, frames=len(steer), **{k: empty_maps(v) for k, v in parts.items()}
        ),
    )
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000
    with pytest.raises(ValueError, match="no frames to show"):
        fig3(rgb, semantic, steer, parts, [], tmp_path / "none.png")
