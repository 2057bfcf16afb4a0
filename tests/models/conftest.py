import pytest

from services.core.datasets import DatasetWriter
from services.core.schemas import CollectSpec
from services.simulator.collect import collect, corl2017_split


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """160 frames of Town02, five episodes: the fifth is the validation split."""
    path = tmp_path_factory.mktemp("data") / "tiny.h5"
    spec = CollectSpec(
        frames=160,
        seed=3,
        town="Town02",
        weathers=(1, 3),
        episode_frames=32,
        noise=0.5,
        vehicles=5,
        pedestrians=5,
    )
    with DatasetWriter(path, spec.render_camera, seed=3, paint=spec.paint) as writer:
        collect(spec, lambda f, e: writer.append_frame(f, e, corl2017_split("Town01", e)))
    return path
