import pytest

from services.models.rate import training_rate
from services.models.train import TrainConfig


def test_the_training_rate_is_measured_here(tiny_dataset):
    assert training_rate("steering-semantic", tiny_dataset, TrainConfig(batch_size=8)) > 0
    with pytest.raises(ValueError, match="perception model trained first"):
        training_rate("control", tiny_dataset, TrainConfig())
