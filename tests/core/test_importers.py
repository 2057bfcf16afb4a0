import json

import cv2
import h5py
import numpy as np
import pytest

from services.core.datasets import Dataset
from services.core.importers import ImportFailed, import_dataset, mask_hood


def make_cil(folder, files=2, n=5):
    folder.mkdir()
    for k in range(files):
        with h5py.File(folder / f"data_{k:05d}.h5", "w") as f:
            f["rgb"] = np.full((n, 88, 200, 3), 10 * k, np.uint8)
            targets = np.zeros((n, 28))
            targets[:, 0] = np.linspace(-0.5, 0.5, n)
            targets[:, 10] = 36.0  # km/h
            targets[:, 24] = 2
            f["targets"] = targets
    return folder


def seg_png(path, ids, size=(800, 600)):
    image = np.zeros((size[1], size[0], 3), np.uint8)
    image[..., 2] = ids  # BGR: the id lives in the red channel
    cv2.imwrite(str(path), image)


def make_collector(root, episodes=2, n=3):
    root.mkdir()
    for e in range(episodes):
        folder = root / f"episode_{e:05d}"
        folder.mkdir()
        (folder / "metadata.json").write_text(json.dumps({"weather": 3}))
        for i in range(n):
            cv2.imwrite(
                str(folder / f"CentralRGB_{i:05d}.png"), np.full((600, 800, 3), 50, np.uint8)
            )
            ids = np.full((600, 800), 7, np.uint8)
            ids[:100] = 0
            seg_png(folder / f"CentralSemanticSeg_{i:05d}.png", ids)
            (folder / f"measurements_{i:05d}.json").write_text(
                json.dumps(
                    {
                        "playerMeasurements": {"forwardSpeed": 5.5},
                        "steer": 0.1 * i,
                        "steer_noise": 0.1 * i + 0.05,
                        "throttle": 0.5,
                        "brake": 0,
                    }
                )
            )
    return root


def make_lyft(root, n=3):
    (root / "CameraRGB").mkdir(parents=True)
    (root / "CameraSeg").mkdir()
    for i in range(n):
        cv2.imwrite(str(root / "CameraRGB" / f"{i}.png"), np.full((600, 800, 3), 80, np.uint8))
        ids = np.full((600, 800), 7, np.uint8)
        ids[500:] = 10  # the hood
        ids[300:320, 100:200] = 10  # a real car ahead
        seg_png(root / "CameraSeg" / f"{i}.png", ids)
    return root


def test_cil_import(tmp_path):
    out = tmp_path / "cil.h5"
    assert import_dataset("cil", make_cil(tmp_path / "cil"), out) == 10
    with Dataset(out) as ds:
        assert not ds.has_semantic and len(ds) == 10
        assert ds.column("steer")[:5] == pytest.approx(np.linspace(-0.5, 0.5, 5))
        assert ds.column("speed")[0] == pytest.approx(10.0)  # 36 km/h
        assert sorted(set(ds.column("episode"))) == [0, 1]
        assert ds.camera.kind == "corl2017" and ds.paint == "carla08"  # CIL's crop, CARLA 0.8


def test_collector_import_resized(tmp_path):
    out = tmp_path / "c.h5"
    assert import_dataset("collector", make_collector(tmp_path / "c"), out, size=(200, 88)) == 6
    with Dataset(out) as ds:
        row = ds.row(2)
        assert row["rgb"].shape == (88, 200, 3) and set(np.unique(row["semantic"])) == {0, 7}
        assert row["steer"] == pytest.approx(0.2) and row["steer_applied"] == pytest.approx(0.25)
        assert row["speed"] == pytest.approx(5.5) and row["weather"] == 3
        assert ds.camera.sensor_size == (800, 600) and ds.camera.kind == "resized"


def test_lyft_import_masks_the_hood(tmp_path):
    out = tmp_path / "l.h5"
    assert import_dataset("lyft", make_lyft(tmp_path / "l"), out) == 3
    with Dataset(out) as ds:
        semantic = ds.row(0)["semantic"]
        assert (semantic[500:] == 0).all()  # hood masked
        assert (semantic[300:320, 100:200] == 10).all()  # the car ahead kept
        assert np.isnan(ds.column("steer")).all() and ds.attrs["has_steering"] == 0


def test_hood_mask_keeps_cars_not_touching_the_bottom():
    ids = np.zeros((10, 10), np.uint8)
    ids[8:] = 10
    ids[2:4, 2:4] = 10
    masked = mask_hood(ids)
    assert (masked[8:] == 0).all() and (masked[2:4, 2:4] == 10).all()


def test_malformed_sources_are_named(tmp_path):
    with pytest.raises(ImportFailed, match="no such file"):
        import_dataset("cil", tmp_path / "missing", tmp_path / "o.h5")
    with pytest.raises(ImportFailed, match="unknown format"):
        import_dataset("kitti", tmp_path, tmp_path / "o.h5")
    bad = tmp_path / "bad"
    bad.mkdir()
    with h5py.File(bad / "data_00000.h5", "w") as f:
        f["rgb"] = np.zeros((3, 88, 200, 3), np.uint8)
        f["targets"] = np.zeros((2, 28))
    with pytest.raises(ImportFailed, match="targets is"):
        import_dataset("cil", bad, tmp_path / "o.h5")
    assert not (tmp_path / "o.h5").exists() and not (tmp_path / "o.h5.partial").exists()

    collector = make_collector(tmp_path / "col", episodes=1, n=2)
    (collector / "episode_00000" / "measurements_00001.json").write_text("{oops")
    with pytest.raises(ImportFailed, match="measurements_00001.json: not JSON"):
        import_dataset("collector", collector, tmp_path / "o.h5")

    lyft = make_lyft(tmp_path / "ly", n=1)
    seg_png(lyft / "CameraSeg" / "0.png", np.full((600, 800), 22, np.uint8))
    with pytest.raises(ImportFailed, match="version-aware"):
        import_dataset("lyft", lyft, tmp_path / "o.h5")
    with pytest.raises(ImportFailed, match="CameraRGB"):
        import_dataset("lyft", tmp_path / "col", tmp_path / "o.h5")
