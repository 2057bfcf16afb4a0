"""GET /models and GET /models/{id}: the model cache of the service's data dir."""

import pytest

from services.core.datasets import Dataset
from services.models.cache import ModelCache, TrainJob
from services.models.train import TrainConfig
from tests.models.test_cache import steering_dataset


def test_an_empty_cache_lists_no_models(client):
    assert client.get("/models").json() == []


def test_a_cached_model_is_listed_and_read(client, settings):
    data = steering_dataset(settings.data_dir / "tiny.h5")
    cache = ModelCache.default(settings.data_dir)
    job = TrainJob("steering-rgb", data, TrainConfig(epochs=1, batch_size=8, max_train=8, seed=3))
    assert cache.ensure([job], lambda p, what: None, workers=1) == 1
    model_id = cache.model_id(job)
    (cache.root / "junk.safetensors").write_bytes(b"not a checkpoint")

    listed = client.get("/models")
    assert listed.status_code == 200
    [model] = listed.json()
    with Dataset(data) as ds:
        content_id = ds.content_id
    assert model == {
        "id": model_id,
        "kind": "steering-rgb",
        "labels": "identity",
        "dataset": content_id,
        "dataset_path": str(data),
        "seed": 3,
        "metrics": model["metrics"],
        "created": model["created"],
    }
    assert model["metrics"]["val_loss"] > 0 and model["created"]

    one = client.get(f"/models/{model_id}")
    assert one.status_code == 200 and one.json() == model


def test_an_unknown_id_is_a_404_naming_it(client):
    answer = client.get("/models/0123456789abcdef0123")
    assert answer.status_code == 404
    assert answer.json()["detail"] == "no cached model '0123456789abcdef0123'"


@pytest.mark.parametrize("model_id", ["not-a-model", "x y", "a.b", "0123456789ABCDEF0123"])
def test_a_malformed_id_is_a_422_naming_it(client, model_id):
    answer = client.get(f"/models/{model_id}")
    assert answer.status_code == 422
    (issue,) = answer.json()["detail"]
    assert issue["loc"] == ["path", "model_id"] and issue["input"] == model_id


def test_a_file_that_is_no_checkpoint_is_no_model(client, settings):
    root = ModelCache.default(settings.data_dir).root
    root.mkdir(parents=True)
    junk = "0123456789abcdef0123"  # a well-formed id
    (root / f"{junk}.safetensors").write_bytes(b"not a checkpoint")
    assert client.get("/models").json() == []
    answer = client.get(f"/models/{junk}")
    assert answer.status_code == 404 and "not a readable checkpoint" in answer.json()["detail"]
