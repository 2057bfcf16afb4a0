"""The checkpoints shipped with slr (so `make up` drives at once) load, say how they were made,
and drive the closed loop."""

import numpy as np
import pytest

from services.core.messages import Frame, Latent
from services.core.settings import Settings
from services.core.wire import DecodeError
from services.driving.drive import DriveSpec, drive_learned
from services.models.checkpoint import load_checkpoint
from services.models.pipeline import ControlRuntime, PerceptionRuntime, trained_pairs
from services.models.store import SHIPPED, ModelStore

SHIPPED_FILES = sorted(SHIPPED.glob("*.safetensors"))


def test_a_pair_is_shipped_for_the_paper_table_and_for_identity():
    assert set(trained_pairs(ModelStore(SHIPPED))) >= {"paper", "identity"}


@pytest.mark.parametrize("path", SHIPPED_FILES, ids=[p.stem for p in SHIPPED_FILES])
def test_shipped_checkpoints_record_how_they_were_made(path):
    checkpoint = load_checkpoint(path)
    provenance = checkpoint.provenance
    # the command that trained it: `slr train` of its kind and table, written to this file
    command = provenance["command"].split()
    assert command[0].endswith("slr") and command[1:3] == ["train", checkpoint.kind]
    assert command[command.index("--remapping") + 1] == checkpoint.remapping.name
    assert command[command.index("--out") + 1].endswith(f"shipped/{path.name}")
    assert provenance["dataset_seed"] and provenance["code_version"]
    assert provenance["split_frames"]["train"] > 1000
    assert checkpoint.metrics["val_loss"] > 0
    if checkpoint.kind in ("control", "steering-semantic"):  # they steer by the command
        assert checkpoint.config.commands == 4 and "--commands" in command


@pytest.mark.bus
@pytest.mark.slow
def test_shipped_models_drive_the_closed_loop(tmp_path):
    settings = Settings(data_dir=tmp_path)  # an empty user store: the shipped pair is used
    metrics = drive_learned(
        DriveSpec(km=0.1, remapping="paper", timeout_s=5.0), settings, lambda line: None
    )
    assert metrics["distance_km"] >= 0.1 and metrics["expert_takeovers"] == 0


def test_a_message_the_shipped_models_cannot_take_is_a_model_input_error():
    store = ModelStore(SHIPPED)
    frame = Frame(
        rgb=np.zeros((44, 100, 3), np.uint8),
        semantic=np.zeros((44, 100), np.uint8),
        sim="sim0",
        seq=1,
        sim_time_s=0.1,
    )
    with pytest.raises(DecodeError, match="frame is 100x44; .* takes 200x88") as err:
        PerceptionRuntime(store, "paper").process(frame)
    assert err.value.kind == "model_input"
    latent = Latent(
        latent=np.zeros(10, np.float32), sim="sim0", seq=1, sim_time_s=0.1, remapping="paper"
    )
    with pytest.raises(DecodeError, match="latent has 10 values; .* takes 64") as err:
        ControlRuntime(store, "paper").process(latent)
    assert err.value.kind == "model_input"
