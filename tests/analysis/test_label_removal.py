import numpy as np
import pytest
import torch
from captum.attr import FeatureAblation

from services.analysis.label_removal import DEFAULT_CAMOUFLAGE, label_removal, one_hot
from services.core.labels import CARLA_LABELS, PAPER
from services.models.steering_cnn import SteeringCNN, SteeringCNNConfig


@pytest.fixture
def case():
    torch.manual_seed(0)
    model = SteeringCNN(SteeringCNNConfig.semantic()).eval()
    rng = np.random.default_rng(0)
    semantic = rng.integers(0, 13, (12, 88, 200)).astype(np.uint8)
    steer = rng.uniform(-0.5, 0.5, 12).astype(np.float32)
    return model, semantic, steer


def test_zeroing_equals_captum_feature_ablation(case):
    model, semantic, steer = case
    ours = label_removal(model, semantic, steer, batch_size=5)
    x = one_hot(torch.from_numpy(semantic.astype(np.int64)), 13)
    t = torch.from_numpy(steer)
    mask = torch.arange(13).view(1, 13, 1, 1).expand(1, 13, 88, 200)

    def squared_error(inputs):
        return (model(inputs) - t) ** 2

    with torch.no_grad():
        attribution = FeatureAblation(squared_error).attribute(x, baselines=0.0, feature_mask=mask)
        baseline = float(squared_error(x).mean())
    # captum: error(original) - error(channel zeroed), per sample; the increase is minus its mean
    captum_increase = {
        CARLA_LABELS[c].name: float(-attribution[:, c, 0, 0].mean()) for c in range(13)
    }
    assert ours.baseline_mse == pytest.approx(baseline, abs=1e-6)
    for result in ours.labels:
        assert result.increase == pytest.approx(captum_increase[result.label], abs=1e-6)
        assert result.mse == pytest.approx(baseline + captum_increase[result.label], abs=1e-6)
    increases = [r.increase for r in ours.labels]
    assert increases == sorted(increases, reverse=True)


def test_camouflage_folds_a_label_into_another(case):
    model, semantic, steer = case
    zero = label_removal(model, semantic, steer)
    camo = label_removal(model, semantic, steer, camouflage={"RoadLines": "Roads"})
    by = {r.label: r for r in camo.labels}
    zero_by = {r.label: r for r in zero.labels}
    assert by["Poles"].mse == pytest.approx(zero_by["Poles"].mse)  # untouched labels: zeroed
    assert by["RoadLines"].mse != pytest.approx(zero_by["RoadLines"].mse)
    # folding RoadLines into Roads equals relabelling those pixels Roads
    relabelled = semantic.copy()
    relabelled[semantic == 6] = 7
    x = one_hot(torch.from_numpy(relabelled.astype(np.int64)), 13)
    with torch.no_grad():
        expected = float(((model(x) - torch.from_numpy(steer)) ** 2).mean())
    assert by["RoadLines"].mse == pytest.approx(expected, abs=1e-6)
    assert set(DEFAULT_CAMOUFLAGE) == set(CARLA_LABELS.names)


def test_removal_on_a_remapped_label_set():
    torch.manual_seed(1)
    model = SteeringCNN(SteeringCNNConfig.semantic(7)).eval()
    semantic = PAPER.apply(np.random.default_rng(1).integers(0, 13, (4, 88, 200)))
    result = label_removal(model, semantic, np.zeros(4, np.float32), PAPER.target_labels)
    assert {r.label for r in result.labels} == set(PAPER.target_labels.names)


class Wrapped(torch.nn.Module):
    """The same network behind an opaque module: label removal takes its generic path."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x)


@pytest.mark.parametrize("camouflage", [None, DEFAULT_CAMOUFLAGE], ids=["removal", "camouflage"])
def test_the_fig2_shortcut_matches_the_generic_stacked_pass(case, camouflage):
    model, semantic, steer = case
    fast = label_removal(model, semantic, steer, camouflage=camouflage, batch_size=5)
    generic = label_removal(Wrapped(model), semantic, steer, camouflage=camouflage, batch_size=5)
    assert fast.baseline_mse == generic.baseline_mse
    generic_by = {r.label: r.mse for r in generic.labels}
    for result in fast.labels:
        assert result.mse == pytest.approx(generic_by[result.label], abs=1e-6)
