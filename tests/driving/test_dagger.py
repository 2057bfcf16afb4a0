import numpy as np
import pytest

from services.core.datasets import Dataset
from services.driving.closed_loop import RouteSpec, drive_route
from services.driving.dagger import DaggerConfig, ExpertTakeover, dagger, drive_and_record
from services.models.checkpoint import load_checkpoint
from services.models.train import TrainConfig
from services.simulator.town import load_town


class ConstantPolicy:
    """A bad driver, hard right: the states it visits are ones the expert never drives."""

    name, renders = "constant", True

    def steer(self, frame):
        return 0.3


def test_recorded_states_are_the_visited_ones_labelled_by_the_expert(tmp_path, tiny_dataset):
    routes = [RouteSpec("Town02", 5, 1, 30.0), RouteSpec("Town02", 6, 3, 30.0)]
    with Dataset(tiny_dataset) as ds:
        camera = ds.camera
    frames, metrics = drive_and_record(ConstantPolicy(), routes, tmp_path / "r.h5", camera)

    town = load_town("Town02")
    labels, poses = [], []
    for route in routes:  # the same drives again, watched tick by tick

        def watch(frame, steer, state):
            labels.append(frame.steer_expert)
            poses.append((frame.pose_x_m, frame.pose_y_m))

        drive_route(ConstantPolicy(), route, watch, town=town)
    with Dataset(tmp_path / "r.h5") as ds:
        assert len(ds) == frames == len(labels) == metrics.samples
        assert set(ds.column("split")) == {"train"}
        assert list(np.unique(ds.column("episode"))) == [0, 1]
        np.testing.assert_allclose(ds.column("steer"), labels, atol=1e-6)
        np.testing.assert_allclose(ds.column("pose_x"), [p[0] for p in poses], atol=1e-3)
        assert (ds.column("steer_applied") == np.float32(0.3)).all()  # the policy drove
        assert ds.column("steer").mean() < -0.1  # the expert steers back, to the left
    assert metrics.lane_departures >= 1


@pytest.mark.slow
def test_a_dagger_round_adds_the_visited_states_with_their_provenance(
    tiny_dataset, tiny_perception, tmp_path
):
    out = tmp_path / "control--identity.safetensors"
    config = DaggerConfig(rounds=1, frames_per_round=40, episode_frames=20, seed=2)
    kept, records = dagger(
        tiny_dataset, tiny_perception, out, config, TrainConfig(epochs=2, seed=0, commands=True)
    )
    base = records[0].train_frames
    assert [r.round for r in records] == [0, 1]
    assert records[1].frames == 40 and records[1].train_frames == base + 40
    round1 = load_checkpoint(tmp_path / "control--identity.dagger" / "control-round1.safetensors")
    assert round1.provenance["split_frames"]["train"] == base + 40
    with Dataset(records[1].dataset) as ds:
        assert len(ds) == 40 and ds.attrs["source"] == "slr train --dagger"
        assert set(ds.column("town")) == {"Town01"}  # the training town, never the test town
        assert set(ds.column("weather")) <= {1, 3, 6, 8}
    for record in records:  # every round's control was driven and measured
        assert record.drive["distance_km"] > 0 and "time_in_lane" in record.drive
    dagger_record = load_checkpoint(out).provenance["dagger"]
    assert dagger_record["kept_round"] in (0, 1)
    assert dagger_record["config"]["frames_per_round"] == 40
    assert [r["frames"] for r in dagger_record["rounds"]] == [0, 40]
    assert kept.config.commands == 4


def test_dagger_round_routes_differ_by_round_and_repeat_by_seed():
    config = DaggerConfig(rounds=2, frames_per_round=900, episode_frames=300, seed=1)
    first, second = config.routes(1), config.routes(2)
    assert len(first) == 3 and {r.town for r in first} == {"Town01"}
    assert not {r.seed for r in first} & {r.seed for r in second}
    assert first == DaggerConfig(rounds=2, frames_per_round=900, seed=1).routes(1)
    assert first[0].distance_m == pytest.approx(180.0)  # 300 ticks at 6 m/s, 10 Hz
    with pytest.raises(ValueError, match="rounds"):
        DaggerConfig(rounds=0)


def test_the_expert_takes_the_wheel_far_from_the_centre_and_hands_it_back(tmp_path, tiny_dataset):
    takeover = ExpertTakeover(ConstantPolicy(), takeover_m=1.0, return_m=0.2)
    with Dataset(tiny_dataset) as ds:
        camera = ds.camera
    route = RouteSpec("Town02", 5, 1, 60.0)
    frames, metrics = drive_and_record(takeover, [route], tmp_path / "t.h5", camera)
    with Dataset(tmp_path / "t.h5") as ds:
        applied = ds.column("steer_applied")
    assert takeover.takeovers >= 1 and metrics.expert_takeovers == takeover.takeovers
    assert (applied == np.float32(0.3)).any() and (applied != np.float32(0.3)).any()
    assert metrics.offroad_events == 0 and metrics.resets == 0  # never let onto the verge
    with pytest.raises(ValueError, match="return_m"):
        DaggerConfig(rounds=1, takeover_m=0.5, return_m=0.5)
