"""The model cache: a model's id hashes what determines its weights, so the same job loads what
was trained before, anything that changes the weights misses, and several missing models
train in worker processes."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import psutil
import pytest
import torch

import services.models.cache
import services.models.train
from services.core.camera import Camera
from services.core.datasets import Dataset, DatasetWriter
from services.core.labels import IDENTITY, PAPER
from services.models.cache import ModelCache, TrainJob
from services.models.checkpoint import CheckpointError, load_checkpoint
from services.models.train import TrainConfig
from tests.conftest import REPO
from tests.helpers.processes import training_workers

SIZE = 48  # the smallest square both Fig. 2's net and the perception net take, about
CONFIG = TrainConfig(epochs=1, batch_size=8, max_train=16, seed=0)


def steering_dataset(path, seed: int = 0, steer_changes: dict[int, float] | None = None):
    """24 train and 8 val frames of noise at SIZE x SIZE, steering at random; `steer_changes`
    sets the steering of given frames."""
    rng = np.random.default_rng(seed)
    with DatasetWriter(path, Camera(width=SIZE, height=SIZE), seed=seed, source="test") as writer:
        for i in range(32):
            steer = float(rng.uniform(-1, 1))
            writer.append(
                rgb=rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8),
                semantic=rng.integers(0, 13, (SIZE, SIZE), dtype=np.uint8),
                steer=(steer_changes or {}).get(i, steer),
                episode=i // 8,
                seq=i,
                town="Town01",
                split="val" if i >= 24 else "train",
            )
    return path


def weights(path) -> dict[str, torch.Tensor]:
    return load_checkpoint(path).model.state_dict()


def same_weights(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def no_progress(fraction: float, what: str) -> None:
    pass


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return steering_dataset(tmp_path_factory.mktemp("data") / "tiny.h5")


@pytest.fixture(scope="module")
def cached(tmp_path_factory, data):
    """A cache folder holding one trained steering-rgb model: (root, job, model id)."""
    root = tmp_path_factory.mktemp("cache")
    cache, job = ModelCache(root), TrainJob("steering-rgb", data, CONFIG)
    assert cache.ensure([job], no_progress, workers=1) == 1
    return root, job, cache.model_id(job)


def test_a_cache_hit_trains_nothing_and_loads_the_same_weights(tmp_path, data, monkeypatch):
    cache = ModelCache(tmp_path)
    job = TrainJob("steering-semantic", data, CONFIG)
    reports = []
    assert cache.ensure([job, job], lambda p, what: reports.append(p), workers=1) == 1
    assert reports and all(0 <= p <= 1 for p in reports)
    trained = weights(cache.path(cache.model_id(job)))

    def no_training(*args, **kwargs):
        raise AssertionError("a cached model was trained again")

    monkeypatch.setattr(services.models.train, "train", no_training)
    assert cache.ensure([job], no_progress, workers=1) == 0
    assert cache.ensure([job], no_progress, workers=2) == 0  # no worker is started for it
    assert cache.has(job)
    assert same_weights(cache.fetch(job).model.state_dict(), trained)
    assert same_weights(ModelCache(tmp_path).fetch(job).model.state_dict(), trained)


def test_a_changed_dataset_or_setting_misses(tmp_path, data):
    cache = ModelCache(tmp_path / "cache")
    job = TrainJob("steering-semantic", data, CONFIG)
    copy = steering_dataset(tmp_path / "same.h5")  # the same frames in another file
    changed = steering_dataset(tmp_path / "changed.h5", steer_changes={3: 0.25})
    with Dataset(data) as a, Dataset(copy) as b, Dataset(changed) as c:
        assert a.content_id == b.content_id != c.content_id
    model_id = cache.model_id(job)
    assert cache.model_id(TrainJob("steering-semantic", copy, CONFIG)) == model_id
    assert cache.model_id(TrainJob("steering-semantic", changed, CONFIG)) != model_id

    others = [
        TrainJob("steering-rgb", data, CONFIG),
        TrainJob(
            "steering-semantic", data, TrainConfig(epochs=1, batch_size=8, max_train=16, seed=1)
        ),
        TrainJob("steering-semantic", data, TrainConfig(epochs=2, batch_size=8, max_train=16)),
        TrainJob("steering-semantic", data, TrainConfig(epochs=1, batch_size=8, max_train=8)),
        TrainJob("steering-semantic", data, CONFIG, remapping=PAPER),
    ]
    ids = [cache.model_id(other) for other in others]
    assert len({model_id, *ids}) == len(others) + 1

    again = ModelCache(tmp_path / "elsewhere")  # a new instance: nothing remembered
    assert again.model_id(TrainJob("steering-semantic", data, CONFIG, IDENTITY)) == model_id
    assert [again.model_id(other) for other in others] == ids


def test_a_change_to_the_training_code_misses(tmp_path, data, monkeypatch):
    code = []
    for source in services.models.cache.TRAINING_CODE:
        copy = tmp_path / "code" / source.parent.name / source.name
        copy.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(source, copy)
        code.append(copy)
    monkeypatch.setattr(services.models.cache, "TRAINING_CODE", tuple(code))
    job = TrainJob("steering-semantic", data, CONFIG)
    before = ModelCache(tmp_path / "cache").model_id(job)
    assert ModelCache(tmp_path / "cache").model_id(job) == before
    train_py = next(path for path in code if path.name == "train.py")
    train_py.write_text(train_py.read_text() + "\n# an edit\n")
    assert ModelCache(tmp_path / "cache").model_id(job) != before


def test_a_control_model_s_id_depends_on_its_perception_model(tmp_path, data):
    cache = ModelCache(tmp_path)
    perception = TrainJob("perception", data, CONFIG, PAPER)
    other_perception = TrainJob("perception", data, TrainConfig(epochs=1, seed=1), PAPER)
    control = TrainJob("control", data, CONFIG, PAPER, perception=perception)
    assert cache.model_id(control) != cache.model_id(
        TrainJob("control", data, CONFIG, PAPER, perception=other_perception)
    )
    assert cache.model_id(control) != cache.model_id(TrainJob("control", data, CONFIG, PAPER))
    assert ModelCache(tmp_path).model_id(
        TrainJob(
            "control", data, CONFIG, PAPER, perception=TrainJob("perception", data, CONFIG, PAPER)
        )
    ) == cache.model_id(control)


def test_missing_models_train_in_worker_processes(tmp_path, data, monkeypatch):
    def not_here(*args, **kwargs):
        raise AssertionError("trained in the test's own process")

    monkeypatch.setattr(services.models.train, "train", not_here)  # spawned workers import theirs
    cache = ModelCache(tmp_path)
    jobs = [
        TrainJob("steering-rgb", data, TrainConfig(epochs=1, batch_size=8, max_train=8, seed=s))
        for s in (4, 5)
    ]
    reports = []
    assert cache.ensure(jobs, lambda p, what: reports.append((p, what)), workers=2) == 2
    assert all(cache.path(cache.model_id(job)).exists() for job in jobs)
    assert reports[-1][0] == pytest.approx(1.0)
    entries = cache.entries()
    assert sorted((e.seed, e.kind) for e in entries) == [(4, "steering-rgb"), (5, "steering-rgb")]
    assert {e.id for e in entries} == {cache.model_id(job) for job in jobs}
    assert cache.ensure(jobs, no_progress, workers=2) == 0


def test_kept_workers_train_every_round_in_the_same_processes(tmp_path, data):
    cache = ModelCache(tmp_path)
    me = psutil.Process()
    rounds = [
        [
            TrainJob("steering-rgb", data, TrainConfig(epochs=1, batch_size=8, max_train=8, seed=s))
            for s in seeds
        ]
        for seeds in ((6, 7), (8, 9))
    ]

    workers = []
    with cache.kept_workers():
        for jobs in rounds:
            assert cache.ensure(jobs, no_progress, workers=2) == 2
            workers.append(training_workers(me))
    assert len(workers[0]) == 2 and workers[1] == workers[0]  # started once, for both rounds
    assert not training_workers(me) & workers[0]  # and stopped with the block
    assert all(cache.has(job) for jobs in rounds for job in jobs)


def test_pool_workers_start_with_the_models_kernels_loaded():
    # in a process of its own: the pytest process's worker server may have started earlier,
    # with another pool's preload
    code = (
        "import json; from services.models.cache import TrainingPool; "
        "from tests.helpers.processes import kernel_signatures; pool = TrainingPool(); "
        "print(json.dumps(pool.run(kernel_signatures, [()], lambda count: None)[0])); "
        "pool.close()"
    )
    run = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 0, run.stderr[-2000:]
    signatures = json.loads(run.stdout.splitlines()[-1])
    assert len(signatures) == 4 and all(n >= 1 for n in signatures.values()), signatures


def test_an_entry_says_what_trained_the_model(cached, data):
    root, job, model_id = cached
    entry = ModelCache(root).entry(model_id)
    with Dataset(data) as ds:
        assert entry.dataset == ds.content_id
    assert (entry.id, entry.kind, entry.labels, entry.seed) == (
        model_id,
        "steering-rgb",
        "identity",
        0,
    )
    assert entry.dataset_path == str(data) and entry.created
    assert entry.metrics["val_loss"] > 0
    public = entry.public()
    assert "path" not in public and public["id"] == model_id
    assert [e.id for e in ModelCache(root).entries()] == [model_id]


@pytest.mark.parametrize("model_id", ["0123456789abcdef0123", "../cache", "", "a b"])
def test_an_unknown_or_malformed_id_is_a_checkpoint_error(cached, model_id):
    root, _, _ = cached
    with pytest.raises(CheckpointError, match="no cached model"):
        ModelCache(root).entry(model_id)
    with pytest.raises(CheckpointError, match="no cached model"):
        ModelCache(root).remove(model_id)


def test_entries_skip_files_that_are_no_checkpoints_and_remove_deletes_one(cached, tmp_path):
    root, job, model_id = cached
    shutil.copytree(root, tmp_path, dirs_exist_ok=True)
    garbage = "e" * 20  # named like a model
    (tmp_path / f"{garbage}.safetensors").write_bytes(b"not a checkpoint")
    (tmp_path / "junk.safetensors").write_bytes(b"not named like one")
    (tmp_path / "notes.txt").write_text("not a model")
    (tmp_path / f"{'f' * 20}.safetensors.partial").write_bytes(b"half written")
    cache = ModelCache(tmp_path)
    assert [e.id for e in cache.entries()] == [model_id]
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        cache.entry(garbage)
    with pytest.raises(CheckpointError, match="no cached model 'junk'"):
        cache.entry("junk")

    removed = cache.remove(model_id)
    assert removed.id == model_id and not removed.path.exists()
    assert not cache.has(job) and cache.entries() == []
    with pytest.raises(CheckpointError, match="no cached model"):
        cache.entry(model_id)
    assert (tmp_path / f"{garbage}.safetensors").exists()  # only the model's file went
