import pytest
import torch

from services.models.rate import training_rate, training_step
from services.models.train import TrainConfig


def test_the_training_rate_is_measured_here(tiny_dataset):
    assert training_rate("steering-semantic", tiny_dataset, TrainConfig(batch_size=8)) > 0
    with pytest.raises(ValueError, match="perception model trained first"):
        training_rate("control", tiny_dataset, TrainConfig())


def test_a_control_step_trains_on_the_perception_models_latents_and_leaves_that_model_alone(
    tiny_dataset, tiny_perception
):
    step, batch = training_step(
        "control", tiny_dataset, TrainConfig(batch_size=8), perception=tiny_perception
    )
    assert batch == 8
    frozen = [p.detach().clone() for p in tiny_perception.model.parameters()]
    step()
    assert all(
        torch.equal(a, b) for a, b in zip(frozen, tiny_perception.model.parameters(), strict=True)
    )
    assert (
        training_rate(
            "control", tiny_dataset, TrainConfig(batch_size=8), perception=tiny_perception
        )
        > 0
    )
