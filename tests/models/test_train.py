import shutil

import h5py
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from services.core.camera import Camera
from services.core.labels import PAPER
from services.models.checkpoint import KINDS, CheckpointError, load_checkpoint, save_checkpoint
from services.models.steering_cnn import SteeringCNN, SteeringCNNConfig
from services.models.store import ModelStore
from services.models.train import RECIPES, TrainConfig, load_split, rgb_tensor, train


def test_every_kind_has_a_recipe():
    assert RECIPES.keys() == KINDS.keys()


def test_training_lowers_the_loss(tiny_dataset, tmp_path):
    checkpoint, history = train(
        "steering-rgb",
        tiny_dataset,
        tmp_path / "rgb.safetensors",
        TrainConfig(epochs=4, batch_size=16, seed=0, patience=4),
    )
    assert history.train_loss[-1] < history.train_loss[0]
    assert checkpoint.metrics["val_loss"] == min(history.val_loss)  # the best epoch was kept


def test_same_seed_same_weights(tiny_dataset, tmp_path):
    config = TrainConfig(epochs=2, batch_size=16, seed=7)
    a, _ = train("steering-semantic", tiny_dataset, tmp_path / "a.safetensors", config)
    b, _ = train("steering-semantic", tiny_dataset, tmp_path / "b.safetensors", config)
    c, _ = train(
        "steering-semantic",
        tiny_dataset,
        tmp_path / "c.safetensors",
        TrainConfig(epochs=2, batch_size=16, seed=8),
    )
    sa, sb, sc = a.model.state_dict(), b.model.state_dict(), c.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert a.provenance["device"] == expected  # where "auto" trained it


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no GPU on this machine")
def test_a_model_trains_on_cuda_to_the_same_weights_twice_and_says_so(tiny_dataset, tmp_path):
    config = TrainConfig(epochs=2, batch_size=16, seed=7, device="cuda")
    runs = [
        train(kind, tiny_dataset, tmp_path / f"{kind}-{k}.safetensors", config)[0]
        for kind in ("steering-semantic", "perception")
        for k in (0, 1)
    ]
    for a, b in (runs[:2], runs[2:]):
        assert a.provenance["device"] == "cuda"
        sa, sb = a.model.state_dict(), b.model.state_dict()
        assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_validation_and_test_splits_are_each_scored_on_their_own_frames(tiny_dataset, tmp_path):
    data = tmp_path / "with-test.h5"
    shutil.copy(tiny_dataset, data)
    with h5py.File(data, "r+") as f:
        held_out = f["episode"][:] == 3
        split = f["split"].asstr()[:]
        split[held_out] = "test"
        f["split"][...] = split
    checkpoint, _ = train(
        "steering-rgb", data, tmp_path / "m.safetensors", TrainConfig(epochs=2, batch_size=16)
    )
    metrics = checkpoint.metrics
    assert metrics["test_frames"] == held_out.sum()
    with torch.no_grad():
        for name in ("val", "test"):
            frames = load_split(data, name, needs_semantic=False)
            prediction = checkpoint.model(rgb_tensor(frames.rgb, torch.device("cpu")))
            loss = float(F.mse_loss(prediction, torch.from_numpy(frames.steer)))
            assert metrics[f"{name}_loss"] == pytest.approx(loss, rel=1e-4), name


@pytest.mark.slow
def test_perception_on_remapped_labels_then_control_on_its_latents(tiny_dataset, tmp_path):
    perception, history = train(
        "perception",
        tiny_dataset,
        tmp_path / "p.safetensors",
        TrainConfig(epochs=2, batch_size=16),
        remapping=PAPER,
    )
    assert perception.config.num_classes == 7 and perception.remapping.name == "paper"
    assert perception.provenance["dataset_paint"] == "carla08"  # what it learned from
    assert Camera.from_json(perception.provenance["dataset_camera"]).kind == "corl2017"
    assert history.train_loss[-1] < history.train_loss[0]
    metrics = perception.metrics
    assert 0 < metrics["pixel_accuracy"] <= 1 and set(metrics["iou"]) == set(
        PAPER.target_labels.names
    )
    control, _ = train(
        "control",
        tiny_dataset,
        tmp_path / "c.safetensors",
        TrainConfig(epochs=2),
        remapping=PAPER,
        perception=perception,
    )
    assert control.config.latent_dim == perception.config.latent_dim
    assert control.provenance["perception"].endswith("p.safetensors")
    with pytest.raises(ValueError, match="needs a trained perception"):
        train(
            "control",
            tiny_dataset,
            tmp_path / "x.safetensors",
            TrainConfig(epochs=1),
            remapping=PAPER,
        )


def test_checkpoint_round_trip_carries_config_labels_and_provenance(tmp_path):
    model = SteeringCNN(SteeringCNNConfig.semantic(7)).eval()
    path = save_checkpoint(
        tmp_path / "m.safetensors",
        "steering-semantic",
        model,
        PAPER,
        {"dataset": "d.h5", "command": "slr train"},
        {"val_loss": 0.01},
    )
    loaded = load_checkpoint(path)
    assert loaded.kind == "steering-semantic" and loaded.config == model.config
    assert loaded.remapping.name == "paper" and loaded.provenance["command"] == "slr train"
    x = torch.rand(2, 7, 88, 200)
    assert torch.equal(loaded.model(x), model(x))
    assert "torch" in loaded.versions


def test_checkpoint_errors_are_clear(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "none.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"junk" * 10)
    with pytest.raises(CheckpointError, match="not a safetensors"):
        load_checkpoint(tmp_path / "junk.safetensors")
    import safetensors.torch

    safetensors.torch.save_file({"x": torch.zeros(1)}, str(tmp_path / "plain.safetensors"))
    with pytest.raises(CheckpointError, match="not an slr checkpoint"):
        load_checkpoint(tmp_path / "plain.safetensors")
    store = ModelStore(tmp_path / "store")
    with pytest.raises(CheckpointError, match="no perception model is trained for remapping"):
        store.load("perception", "paper")
    np.testing.assert_equal(store.remappings("perception"), [])


def test_class_weights_weight_perception_loss_and_are_checked(tiny_dataset, tmp_path):
    weights = (1.0, 0.5, 0.5, 3.0, 1.0, 1.0, 0.5)  # one per class of the paper's table
    weighted, _ = train(
        "perception",
        tiny_dataset,
        tmp_path / "w.safetensors",
        TrainConfig(epochs=1, batch_size=16, class_weights=weights),
        remapping=PAPER,
    )
    uniform, _ = train(
        "perception",
        tiny_dataset,
        tmp_path / "u.safetensors",
        TrainConfig(epochs=1, batch_size=16),
        remapping=PAPER,
    )
    assert weighted.provenance["train_config"]["class_weights"] == list(weights)
    pairs = zip(
        weighted.model.state_dict().values(), uniform.model.state_dict().values(), strict=True
    )
    changed = [not torch.equal(a, b) for a, b in pairs]
    assert any(changed)  # the same seed and data: only the loss differs
    with pytest.raises(ValueError, match="one per class"):
        train(
            "perception",
            tiny_dataset,
            tmp_path / "x.safetensors",
            TrainConfig(epochs=1, class_weights=(1.0, 2.0)),
            remapping=PAPER,
        )
    with pytest.raises(ValueError, match="class weights are for perception"):
        train(
            "steering-semantic",
            tiny_dataset,
            tmp_path / "x.safetensors",
            TrainConfig(epochs=1, class_weights=weights),
            remapping=PAPER,
        )
    with pytest.raises(ValueError, match="finite and > 0"):
        TrainConfig(class_weights=(1.0, 0.0))


def test_a_command_conditioned_model_trains_on_every_command_equally_often():
    from services.models.train import batches, command_balanced

    commands = np.array([2] * 90 + [3] * 4 + [4] * 6)  # lane following outnumbers the turns
    draw = command_balanced(commands)
    assert draw.sum() == pytest.approx(1.0)
    for command in (2, 3, 4):
        assert draw[commands == command].sum() == pytest.approx(1 / 3)
    rows = np.concatenate(list(batches(100, 16, np.random.default_rng(0), draw)))
    assert len(rows) == 100  # an epoch is as long as without the draw
    drawn = np.array([(commands[rows] == c).mean() for c in (2, 3, 4)])
    assert np.abs(drawn - 1 / 3).max() < 0.15 and drawn.min() > 0.2
    assert sorted(np.concatenate(list(batches(5, 2, np.random.default_rng(0))))) == [0, 1, 2, 3, 4]
