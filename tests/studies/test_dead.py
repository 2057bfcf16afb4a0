import numpy as np
import pytest
import torch

from services.core.labels import CARLA_LABELS, IDENTITY
from services.models.checkpoint import Checkpoint
from services.models.steering_cnn import SteeringCNN, SteeringCNNConfig
from services.models.train import Split
from services.studies import dead

FRAMES = 16


def frames(steer_std: float = 0.1) -> Split:
    rng = np.random.default_rng(0)
    return Split(
        rgb=rng.integers(0, 256, (FRAMES, 88, 200, 3), dtype=np.uint8),
        semantic=rng.integers(0, len(CARLA_LABELS), (FRAMES, 88, 200)),
        steer=(rng.standard_normal(FRAMES) * steer_std).astype(np.float32),
        command=np.zeros(FRAMES, np.int64),
    )


def checkpoint(kind: str) -> Checkpoint:
    torch.manual_seed(0)
    config = (
        SteeringCNNConfig.rgb()
        if kind == "steering-rgb"
        else SteeringCNNConfig.semantic(len(CARLA_LABELS))
    )
    model = SteeringCNN(config)
    return Checkpoint(kind, model, config, IDENTITY)


@pytest.mark.parametrize("kind", ["steering-semantic", "steering-rgb"])
def test_a_model_whose_units_all_died_is_told_from_one_that_steers(kind):
    alive = checkpoint(kind)
    val = frames()
    val.steer = dead.steers(alive, val)  # labels it fits exactly: as alive as a model gets
    assert np.std(val.steer) > 0
    assert not dead.is_dead(alive, val)
    with torch.no_grad():  # every unit of layer 10 off for any input: only layer 12's bias
        alive.model.layer(10).bias.fill_(-1e3)
    assert np.all(dead.steers(alive, val) == dead.steers(alive, val)[0])
    assert dead.is_dead(alive, val)


def test_a_model_that_hardly_steers_is_dead_and_constant_labels_make_none_dead():
    model = checkpoint("steering-semantic")
    val = frames()
    spread = float(np.std(dead.steers(model, val)))
    # the steer scaled down to a thousandth of the labels' spread, not to a constant
    scale = 1e-3 * float(np.std(val.steer)) / spread
    with torch.no_grad():
        model.model.layer(12).weight.mul_(scale)
    steer = dead.steers(model, val)
    assert 0 < np.std(steer) < dead.DEAD_SPREAD * np.std(val.steer)
    assert dead.is_dead(model, val)
    assert not dead.is_dead(model, frames(steer_std=0.0))  # nothing to fall short of


def test_dead_seeds_names_the_seeds_of_the_dead_models_and_a_line_says_so():
    alive, failed = checkpoint("steering-semantic"), checkpoint("steering-semantic")
    val = frames()
    val.steer = dead.steers(alive, val)
    with torch.no_grad():
        failed.model.layer(10).bias.fill_(-1e3)
    assert dead.dead_seeds([alive, failed, alive], [4, 5, 6], val) == [5]
    assert dead.dead_line([]) is None
    assert dead.dead_line([5]).startswith("Dead models: seed 5 (")
    with pytest.raises(ValueError, match="argument 2 is longer"):  # a model per seed
        dead.dead_seeds([alive], [4, 5], val)
