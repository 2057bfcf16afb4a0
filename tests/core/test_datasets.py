import resource
import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch

from services.core.camera import Camera
from services.core.datasets import (
    Dataset,
    DatasetError,
    DatasetWriter,
    TorchFrames,
    source_version,
)
from tests.conftest import REPO


def write(path, n=40, camera: Camera | None = None):
    camera = camera or Camera()
    rng = np.random.default_rng(0)
    with DatasetWriter(path, camera, seed=7) as writer:
        for i in range(n):
            writer.append(
                rgb=rng.integers(0, 256, (camera.height, camera.width, 3), np.uint8),
                semantic=np.full((camera.height, camera.width), i % 13, np.uint8),
                steer=i / n,
                steer_applied=0.0,
                speed=5.0,
                episode=i // 20,
                weather=1 + i % 2,
                seq=i,
                sim_time_s=i * 0.1,
                town="Town01",
                split="train" if i < 30 else "val",
            )
    return path


def test_format_datasets_chunked_compressed_and_attributes(tmp_path):
    path = write(tmp_path / "d.h5")
    with h5py.File(path) as f:
        assert f["rgb"].shape == (40, 88, 200, 3) and f["rgb"].dtype == np.uint8
        assert f["semantic"].shape == (40, 88, 200) and f["rgb"].compression == "gzip"
        assert f["rgb"].chunks[0] == 16
        for name in (
            "steer",
            "steer_applied",
            "speed",
            "episode",
            "weather",
            "town",
            "seq",
            "split",
        ):
            assert f[name].shape == (40,), name
        assert f.attrs["format"] == "slr.dataset/1" and f.attrs["seed"] == 7
        assert "camera" in f.attrs and "versions" in f.attrs and f.attrs["label_set"] == "carla08"
    with Dataset(path) as ds:
        info = ds.info()
        assert info["frames"] == 40 and info["episodes"] == 2 and info["weathers"] == [1, 2]
        assert info["splits"] == {"train": 30, "val": 10}
        assert ds.row(13)["semantic"].max() == 0 and ds.column("steer")[20] == pytest.approx(0.5)


def test_paint_is_recorded_and_a_file_without_it_reads_as_carla09(tmp_path):
    with DatasetWriter(tmp_path / "new.h5", Camera.corl2017(), paint="carla08"):
        pass
    with Dataset(tmp_path / "new.h5") as ds:
        assert ds.paint == "carla08" and ds.info()["paint"] == "carla08"
        assert ds.camera == Camera.corl2017() and ds.info()["camera"]["kind"] == "corl2017"
    path = write(tmp_path / "old.h5")
    with h5py.File(path, "a") as f:  # as written before paint profiles and cropped cameras
        del f.attrs["paint"]
        f.attrs["camera"] = '{"width": 200, "height": 88, "fov_deg": 100.0, "x_m": 2.0, ' + (
            '"z_m": 1.4, "pitch_deg": -15.0}'
        )
    with Dataset(path) as ds:
        assert ds.paint == "carla09" and ds.camera.kind == "pinhole" and len(ds) == 40


def test_writer_refuses_bad_rows(tmp_path):
    with DatasetWriter(tmp_path / "d.h5", Camera()) as writer:
        with pytest.raises(DatasetError, match="rgb"):
            writer.append(rgb=np.zeros((10, 10, 3), np.uint8), semantic=np.zeros((10, 10)))
        with pytest.raises(DatasetError, match="above 12"):
            writer.append(
                rgb=np.zeros((88, 200, 3), np.uint8), semantic=np.full((88, 200), 13, np.uint8)
            )


def test_reader_refuses_what_is_not_a_dataset(tmp_path):
    (tmp_path / "text.h5").write_text("hello")
    with pytest.raises(DatasetError, match="cannot open"):
        Dataset(tmp_path / "text.h5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["x"] = [1]
    with pytest.raises(DatasetError, match="not an slr dataset"):
        Dataset(tmp_path / "other.h5")


@pytest.mark.parametrize("workers", [0, 2])
def test_torch_dataset_streams_from_disk(tmp_path, workers):
    path = write(tmp_path / "d.h5")
    frames = TorchFrames(path, indices=np.arange(0, 40, 2))
    loader = torch.utils.data.DataLoader(frames, batch_size=8, num_workers=workers)
    batches = list(loader)
    assert sum(len(b["steer"]) for b in batches) == 20
    first = batches[0]
    assert first["rgb"].shape == (8, 3, 88, 200) and first["rgb"].dtype == torch.uint8
    assert first["semantic"].dtype == torch.int64 and first["semantic"][1].max() == 2
    assert frames._file is None or workers == 0  # workers opened their own handles


# a process whose files may not grow past 200 kB: the disk is full for it
WRITE_UNDER_LIMIT = """
import resource, sys
resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))
from services.core.datasets import DatasetError
from tests.core.test_datasets import write
try:
    write(sys.argv[1], n=200)
except DatasetError as err:
    sys.exit(f"DatasetError: {err}")
"""


def files_of(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_a_write_that_fails_leaves_earlier_files_untouched_and_says_why(tmp_path):
    earlier = write(tmp_path / "earlier.h5")
    write(tmp_path / "other.h5", n=10)
    before = files_of(tmp_path)
    for target in ("earlier.h5", "new.h5"):  # over an earlier file, and beside it
        run = subprocess.run(
            [sys.executable, "-c", WRITE_UNDER_LIMIT, str(tmp_path / target)],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert run.returncode == 1, run.stderr  # not a crash: the error, said
        assert f"could not write {tmp_path / target}: File too large" in run.stderr
        assert files_of(tmp_path) == before, "no partial file stays, nothing earlier changed"
    with Dataset(earlier) as ds:
        assert len(ds) == 40


def test_slr_simulate_on_a_full_disk_exits_with_the_reason(tmp_path):
    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))

    run = subprocess.run(
        [sys.executable, "-m", "services.cli", "simulate", "--frames", "200", "--out", "d.h5"],
        cwd=tmp_path,
        preexec_fn=limit,
        capture_output=True,
        text=True,
        timeout=300,
        env={
            **__import__("os").environ,
            "PYTHONPATH": str(__import__("tests.conftest").conftest.REPO),
        },
    )
    assert run.returncode == 2, run.stderr
    assert "could not write d.h5: File too large" in " ".join(run.stderr.split())
    assert list(tmp_path.iterdir()) == []


def test_a_file_without_commands_reads_as_lane_following_and_cannot_train_them(tmp_path):
    from services.core.camera import LANE_FOLLOW
    from services.models.train import TrainConfig, train

    path = tmp_path / "old.h5"
    write(path)
    with h5py.File(path, "a") as f:
        del f["command"]  # as files written before the column
    with Dataset(path) as ds:
        assert (ds.column("command") == LANE_FOLLOW).all()
        assert ds.row(0)["command"] == LANE_FOLLOW
    with pytest.raises(DatasetError, match="no command column"):
        train("steering-rgb", path, tmp_path / "m.safetensors", TrainConfig(commands=True))


def test_the_source_version_follows_every_file_and_folder_it_is_given(tmp_path):
    folder = tmp_path / "package"
    folder.mkdir()
    (folder / "a.py").write_text("A = 1\n")
    single = tmp_path / "b.py"
    single.write_text("B = 1\n")
    before = source_version(folder, single)
    (folder / "a.py").write_text("A = 2\n")
    after_folder = source_version(folder, single)
    single.write_text("B = 2\n")
    assert len({before, after_folder, source_version(folder, single)}) == 3
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no Python sources"):
        source_version(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="missing.py"):
        source_version(tmp_path / "missing.py")
