import subprocess
import sys

import numpy as np
import pytest

from services.core.collect_spec import CollectSpec, parse_size, parse_weathers
from services.core.datasets import Dataset
from tests.conftest import REPO, slr_in_process


def simulate(tmp_path, name, *args):
    out = tmp_path / f"{name}.h5"
    run = subprocess.run(
        [sys.executable, "-m", "services.cli", "simulate", "--out", str(out), *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=180,
    )
    return run, out


@pytest.mark.slow
def test_simulate_is_deterministic_from_the_seed_and_previews(tmp_path):
    common = [
        "--frames",
        "40",
        "--town",
        "Town02",
        "--weather",
        "1,WetNoon",
        "--episode-frames",
        "20",
        "--noise",
        "0.5",
    ]
    run_a, a = simulate(
        tmp_path, "a", "--seed", "11", *common, "--preview", str(tmp_path / "fig1.png")
    )
    run_b, b = simulate(tmp_path, "b", "--seed", "11", *common)
    run_c, c = simulate(tmp_path, "c", "--seed", "12", *common)
    for run in (run_a, run_b, run_c):
        assert run.returncode == 0, run.stderr
    assert "wrote 40 frames (2 episodes" in run_a.stdout
    with Dataset(a) as da, Dataset(b) as db, Dataset(c) as dc:
        assert len(da) == 40 and da.info()["weathers"] == [1, 3] and da.info()["episodes"] == 2
        for name in ("rgb", "semantic", "steer", "steer_applied", "pose_x"):
            assert np.array_equal(da.column(name), db.column(name)), name
        assert not np.array_equal(da.column("pose_x"), dc.column("pose_x"))
        assert da.attrs["seed"] == 11 and "specs" in da.attrs
        assert da.paint == "carla08" and da.camera.kind == "corl2017"
    png = (tmp_path / "fig1.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


@pytest.mark.parametrize(
    "args, message",
    [
        (["--frames", "0"], "frames: Input should be greater than or equal to 1"),
        (["--weather", "Snow"], "unknown weather"),
        (["--size", "100x50"], "width: Input should be greater than or equal to 200"),
        (["--size", "big"], "not WIDTHxHEIGHT"),
        (["--town", "Atlantis"], "unknown town"),
        (["--noise", "2"], "noise: Input should be less than or equal to 1"),
        (["--frame-stride", "0"], "frame_stride: Input should be greater than or equal to 1"),
        (["--paint", "carla10"], "unknown paint profile 'carla10'; known: carla08, carla09"),
        (["--camera", "fisheye"], "unknown camera 'fisheye'; known: auto, corl2017, pinhole"),
    ],
)
def test_simulate_refuses_bad_input_clearly(tmp_path, args, message):
    out = tmp_path / "x.h5"
    run = slr_in_process("simulate", "--out", str(out), "--frames", "5", *args)
    assert run.exit_code == 2 and message in run.stderr
    assert not out.exists() and not out.with_name("x.h5.partial").exists()


def test_spec_parsing():
    assert parse_weathers("1, WetNoon,14") == (1, 3, 14)
    assert parse_size("800x600") == (800, 600)
    spec = CollectSpec(frames=450, episode_frames=200)
    assert spec.episodes == 3 and spec.render_camera.width == 200
    assert spec.render_camera.kind == "corl2017" and spec.paint == "carla08"
    assert CollectSpec(frames=1, width=400, height=300).render_camera.kind == "pinhole"


def test_off_centre_frames_see_from_beside_the_car_and_the_dataset_says_how_it_was_labelled(
    tmp_path,
):
    import json

    from services.models.train import TrainConfig, train
    from services.simulator.collect import LABELLING, OFFSET_DEG, OFFSET_M, write_dataset

    def collected(share):
        spec = CollectSpec(
            frames=30, episode_frames=6, seed=5, noise=0.0, offset_share=share, vehicles=0
        )
        out = tmp_path / f"{share}.h5"
        write_dataset([spec], out, source="test", split_rule="corl2017")  # fifth episode: val
        return out

    centred, beside = collected(0.0), collected(1.0)
    with Dataset(centred) as a, Dataset(beside) as b:
        pose_a = np.stack([a.column("pose_x"), a.column("pose_y")], 1)
        pose_b = np.stack([b.column("pose_x"), b.column("pose_y")], 1)
        shift = np.hypot(*(pose_b - pose_a).T)
        yaw = b.column("pose_yaw") - a.column("pose_yaw")
        turn = np.degrees(np.abs(np.angle(np.exp(1j * yaw))))
        # the same drive, every frame of it seen from up to 1 m and 15 degrees beside the car
        assert (shift <= OFFSET_M + 1e-6).all() and shift.mean() > 0.2
        assert (turn <= OFFSET_DEG + 1e-6).all() and turn.mean() > 2.0
        assert not np.allclose(a.column("steer"), b.column("steer"))
        assert json.loads(b.attrs["labelling"]) == LABELLING
    checkpoint, _ = train(
        "steering-semantic", beside, tmp_path / "m.safetensors", TrainConfig(epochs=1)
    )
    assert json.loads(checkpoint.provenance["dataset_labelling"]) == LABELLING


def test_a_frame_stride_records_every_nth_tick_of_the_same_drive(tmp_path):
    from services.simulator.collect import write_dataset

    def collected(stride: int, frames: int) -> Dataset:
        spec = CollectSpec(
            frames=frames,
            episode_frames=frames,
            frame_stride=stride,
            seed=3,
            noise=0.0,
            offset_share=0.0,
            vehicles=0,
            pedestrians=0,
        )
        out = tmp_path / f"stride{stride}.h5"
        write_dataset([spec], out, source="test")
        return Dataset(out)

    with collected(1, 30) as every, collected(3, 10) as third:
        assert len(third) == 10
        for name in ("pose_x", "pose_y", "pose_yaw", "semantic"):
            assert np.array_equal(third.column(name), every.column(name)[::3]), name
        # the expert's steer to rounding: where it locates the car on the route depends on
        # where it looked last
        assert np.allclose(third.column("steer"), every.column("steer")[::3], atol=1e-9)
