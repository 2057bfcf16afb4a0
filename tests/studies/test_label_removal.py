from types import SimpleNamespace

import numpy as np
import pytest
import torch
from captum.attr import FeatureAblation

from services.core.camera import Camera
from services.core.datasets import DatasetWriter
from services.core.labels import CARLA_LABELS, PAPER
from services.models.cache import ModelCache
from services.models.one_hot_conv import one_hot
from services.models.steering_cnn import SteeringCNN, SteeringCNNConfig
from services.models.train import TrainConfig, load_split, train
from services.studies.label_removal import DEFAULT_CAMOUFLAGE, label_removal, merge_candidates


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
    assert fast.baseline_mse == pytest.approx(generic.baseline_mse, abs=1e-6)
    generic_by = {r.label: r.mse for r in generic.labels}
    for result in fast.labels:
        assert result.mse == pytest.approx(generic_by[result.label], abs=1e-6)


def planted_road_lines(path, splits: dict[str, int], seed: int) -> None:
    """Frames whose steering depends only on where a RoadLines stripe lies; every other label
    is laid out at random, independent of the steer."""
    rng = np.random.default_rng(seed)
    ids = {label.name: label.id for label in CARLA_LABELS}
    with DatasetWriter(path, Camera(), source="planted") as writer:
        for split, frames in splits.items():
            for _ in range(frames):
                semantic = np.empty((88, 200), np.uint8)
                semantic[:40] = rng.choice([ids["Buildings"], ids["Vegetation"], ids["None"]])
                semantic[40:] = rng.choice([ids["Roads"], ids["Sidewalks"]])
                for name in ("Vehicles", "Pedestrians", "Poles", "Fences", "TrafficSigns"):
                    for _ in range(rng.integers(0, 3)):
                        top, left = rng.integers(0, 76), rng.integers(0, 188)
                        height, width = rng.integers(4, 12, size=2)
                        semantic[top : top + height, left : left + width] = ids[name]
                column = int(rng.integers(20, 180))
                semantic[44:, column : column + 4] = ids["RoadLines"]
                writer.append(
                    rgb=np.zeros((88, 200, 3), np.uint8),
                    semantic=semantic,
                    steer=0.8 * (column - 98) / 80,
                    town="planted",
                    split=split,
                )


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_planted_road_line_dependency_ranks_road_lines_first(tmp_path):
    data = tmp_path / "planted.h5"
    planted_road_lines(data, {"train": 256, "val": 64}, seed=3)
    checkpoint, _ = train(
        "steering-semantic", data, tmp_path / "cnn.safetensors", TrainConfig(epochs=6, seed=0)
    )
    val = load_split(data, "val", needs_semantic=True)
    result = label_removal(checkpoint.model, val.semantic, val.steer)
    ranked = [r.label for r in result.labels]
    assert ranked[0] == "RoadLines", ranked
    assert result.labels[0].increase > 5 * result.labels[1].increase, result.to_dict()


def test_ranking_the_merges_counts_the_classes_done_and_puts_the_least_increase_first(tmp_path):
    torch.manual_seed(0)
    classes = PAPER.target_labels.names
    models = [SimpleNamespace(model=SteeringCNN(SteeringCNNConfig.semantic(len(classes))))]
    rng = np.random.default_rng(0)
    val = SimpleNamespace(semantic=rng.integers(0, 13, (4, 88, 200)), steer=rng.uniform(-1, 1, 4))
    said = []
    cache = ModelCache(tmp_path / "models")
    candidates = merge_candidates(models, PAPER, val, cache, lambda p, m: said.append((p, m)))
    total = len(classes)
    assert said == [(k / total, f"{k} of {total} classes done") for k in range(1, total + 1)]
    assert len(candidates) == len(classes) * (len(classes) - 1)
    increases = [c.predicted_increase for c in candidates]
    assert increases == sorted(increases)
