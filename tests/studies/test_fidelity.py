import json
import subprocess
import sys

import numpy as np
import pytest

from services.core.camera import Camera
from services.core.collect_spec import CollectSpec
from services.core.datasets import DatasetWriter
from services.simulator.collect import collect
from services.studies.fidelity import FidelityError, common_frame, fidelity, js_divergence
from tests.conftest import REPO, slr_in_process


def simulate(path, **spec):
    spec = CollectSpec(**{"frames": 24, "town": "Town02", "seed": 3, "episode_frames": 12, **spec})
    with DatasetWriter(path, spec.render_camera, paint=spec.paint, seed=spec.seed) as writer:
        collect(spec, lambda frame, episode: writer.append_frame(frame, episode))
    return path


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("fidelity")
    return {
        "carla08": simulate(root / "carla08.h5"),
        "carla09": simulate(root / "carla09.h5", paint="carla09"),
        "800x600": simulate(root / "big.h5", width=800, height=600),
    }


def labelled(path, semantic, steer=np.nan):
    """A dataset of given label maps (and no camera of note)."""
    h, w = semantic.shape[1:]
    with DatasetWriter(path, Camera(width=w, height=h)) as writer:
        for i, labels in enumerate(semantic):
            writer.append(
                rgb=np.zeros((h, w, 3), np.uint8),
                semantic=labels,
                steer=steer,
                steer_applied=steer,
                speed=0.0,
                episode=0,
                weather=1,
                seq=i,
                sim_time_s=0.0,
                town="",
            )
    return path


def test_a_dataset_against_itself_diverges_by_nothing(data, tmp_path):
    result = fidelity(data["carla08"], data["carla08"], tmp_path / "out")
    js = result["js_divergence"]
    assert js["overall"] == 0 and all(band["js"] == 0 for band in js["bands"])
    assert js["steering"] == 0
    a, b = result["datasets"]
    assert a["share"] == b["share"] and a["frames"] == b["frames"] == 24
    assert sum(a["share"].values()) == pytest.approx(1.0)
    for name in ("fidelity.json", "fidelity.md", "fidelity.png"):
        assert (tmp_path / "out" / name).stat().st_size > 500, name
    assert json.loads((tmp_path / "out" / "fidelity.json").read_text()) == result


def test_carla08_paint_shows_more_road_lines_than_carla09(data):
    result = fidelity(data["carla09"], data["carla08"])
    old, new = result["datasets"]
    assert (old["paint"], new["paint"]) == ("carla09", "carla08")
    assert new["share"]["RoadLines"] > 2 * old["share"]["RoadLines"] > 0
    ratio = "road_lines_per_road_lower_half"
    assert new[ratio] > 2 * old[ratio] > 0
    pair = "Roads|RoadLines"
    assert new["boundary_px_per_frame"][pair] > 1.5 * old["boundary_px_per_frame"][pair]
    # the paint is all that differs: the other labels, and so the steering, stay
    assert new["share"]["Sidewalks"] == old["share"]["Sidewalks"]
    assert result["js_divergence"]["steering"] == 0
    assert result["js_divergence"]["overall"] > 0


def test_200x88_and_800x600_meet_on_the_rows_both_cameras_see(data):
    """The same poses through CIL's crop at 200x88 and the whole 800x600 sensor: compared on
    CIL's rows 115..510 at 200x88, the statistics agree almost exactly."""
    result = fidelity(data["800x600"], data["carla08"])
    frame = result["common_frame"]
    assert (frame["width"], frame["height"]) == (200, 88)
    f800 = 400 / np.tan(np.radians(50))
    assert frame["elevation"] == pytest.approx([(115 - 300) / f800, (510 - 300) / f800])
    assert result["js_divergence"]["overall"] < 1e-3
    assert max(band["js"] for band in result["js_divergence"]["bands"]) < 5e-3
    big, small = result["datasets"]
    assert big["share"]["RoadLines"] == pytest.approx(small["share"]["RoadLines"], rel=0.1)


def test_cameras_of_another_mount_are_compared_whole_with_a_note():
    frame = common_frame(Camera(width=400, height=300), Camera(width=200, height=88, fov_deg=90))
    assert frame.elevation is None and "fov_deg" in frame.note
    assert (frame.width, frame.height) == (200, 88)


def test_masks_keep_rows_and_hoods_out(tmp_path):
    semantic = np.full((3, 40, 60), 7, np.uint8)
    semantic[:, 30:] = 0  # a hood, as the importers leave it (None)
    semantic[:, 30:, :5] = 7
    path = labelled(tmp_path / "hood.h5", semantic)
    rows = fidelity(path, path, mask_rows_below=30)["datasets"][0]
    assert rows["pixels"] == 3 * 30 * 60 and rows["share"]["Roads"] == 1.0
    hood = fidelity(path, path, mask_hood=True)["datasets"][0]
    assert hood["pixels"] == 3 * (30 * 60 + 10 * 5) and hood["share"]["None"] == 0
    assert "steering" not in hood  # no steering in the data: none compared
    with pytest.raises(FidelityError, match="outside the common frame's 40 rows"):
        fidelity(path, path, mask_rows_below=41)


def test_a_dataset_without_label_maps_is_refused(tmp_path, data):
    path = tmp_path / "rgb_only.h5"
    with DatasetWriter(path, Camera(), semantic=False) as writer:
        writer.append(rgb=np.zeros((88, 200, 3), np.uint8), steer=0.0)
    with pytest.raises(FidelityError, match="no semantic maps"):
        fidelity(path, data["carla08"])


def test_js_divergence_bounds():
    assert js_divergence([1, 0], [0, 1]) == pytest.approx(1.0)
    assert js_divergence([3, 1], [3, 1]) == 0.0
    assert 0 < js_divergence([3, 1], [1, 3]) < 1


def test_cli_prints_the_table_and_refuses_bad_input(data, tmp_path):
    def slr(*args):
        return subprocess.run(
            [sys.executable, "-m", "services.cli", "fidelity", *map(str, args)],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=120,
        )

    run = slr(data["carla09"], data["carla08"], "--out", tmp_path / "f")
    assert run.returncode == 0, run.stderr
    assert "RoadLines" in run.stdout and "JS divergence" in run.stdout
    assert (tmp_path / "f" / "fidelity.md").exists()
    missing = slr_in_process("fidelity", str(tmp_path / "nope.h5"), str(data["carla08"]))
    assert missing.exit_code == 2 and "no dataset at" in missing.stderr
    (tmp_path / "junk.h5").write_text("not hdf5")
    junk = slr_in_process("fidelity", str(tmp_path / "junk.h5"), str(data["carla08"]))
    assert junk.exit_code == 2 and "cannot open" in junk.stderr
