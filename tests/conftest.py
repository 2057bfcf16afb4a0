"""Shared fixtures: a real Zenoh router on a free loopback port, shared by the session with a
namespace per test, and settings that use it."""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from services.analysis.app import create_app
from services.core.collect_spec import CollectSpec
from services.core.datasets import DatasetWriter
from services.core.files import made_once
from services.core.secure import CertSet, write_cert_set
from services.core.settings import Settings
from services.simulator.collect import collect, corl2017_split
from services.stack.launcher import free_port
from tests.helpers.processes import router_process

REPO = Path(__file__).resolve().parents[1]


def slr_in_process(*args: str):
    """`slr ARGS` run in this process (exit code, stdout and stderr apart), for the checks
    that end before any work starts."""
    from typer.testing import CliRunner

    from services.cli import app

    return CliRunner().invoke(app, list(args))


def bus_env(endpoint: str, **extra: str) -> dict[str, str]:
    """Environment for a child process that joins the test's router (under the test's
    namespace, when it has one)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLR_") or k in TEST_ENV}
    env.update(SLR_ZENOH_CONNECT=endpoint, SLR_ZENOH_LISTEN=endpoint, PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = str(REPO)
    env.update(extra)
    return env


@pytest.fixture(autouse=True)
def own_data_dir(tmp_path_factory, monkeypatch) -> Path:
    """Each test's slr, and the commands it starts, keep their caches and stores in a folder
    of their own, never in the user's data directory."""
    path = tmp_path_factory.mktemp("slr-data")
    monkeypatch.setenv("SLR_DATA_DIR", str(path))
    return path


TEST_ENV = ("SLR_NAMESPACE",)  # what a test's children inherit of its SLR_* settings
NAMESPACES = itertools.count()


@pytest.fixture(scope="session")
def session_router() -> Iterator[str]:
    """A real router (`python -m services.router`) on a free loopback port, for the session."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {k: v for k, v in bus_env(endpoint).items() if k not in TEST_ENV}
    with router_process(endpoint, env):
        yield endpoint


@pytest.fixture
def bus_namespace(monkeypatch) -> str:
    """A key namespace of the test's own (SLR_NAMESPACE, which `bus_env` passes on to the
    test's children): no key of an earlier test's, nor a token, reaches it on a shared router."""
    namespace = f"test{next(NAMESPACES)}"
    monkeypatch.setenv("SLR_NAMESPACE", namespace)
    return namespace


@pytest.fixture
def router_endpoint(bus_namespace: str, request) -> Iterator[str]:
    """The session's router, the test's keys under its own namespace; a test marked `own_router`
    (one of the router itself: its token, its health) gets a router of its own in that
    namespace."""
    if request.node.get_closest_marker("own_router") is None:
        yield request.getfixturevalue("session_router")
        return
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with router_process(endpoint, bus_env(endpoint)):
        yield endpoint


@pytest.fixture
def own_router_endpoint() -> Iterator[str]:
    """A router of the test's own, keys under the default namespace: for a test of keys as the
    docs write them."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with router_process(endpoint, bus_env(endpoint)):
        yield endpoint


@pytest.fixture
def bus_settings(router_endpoint: str, bus_namespace: str) -> Settings:
    return Settings(
        zenoh_connect=[router_endpoint],
        zenoh_listen=[router_endpoint],
        instance="pytest",
        namespace=bus_namespace,
    )


@pytest.fixture(scope="session")
def cert_set(tmp_path_factory) -> CertSet:
    """A `slr certs` set: CA, router certificate, a password for every user."""
    root = tmp_path_factory.mktemp("certs")
    write_cert_set(root)
    return CertSet(root)


@pytest.fixture
def secure_router(cert_set: CertSet) -> Iterator[str]:
    """A real router with TLS, user/password authentication and access control on a free
    loopback port; its tls/ endpoint."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    with router_process(endpoint, bus_env(endpoint, **cert_set.router_env(endpoint))):
        yield endpoint


def secure_settings(cert_set: CertSet, endpoint: str, user: str, **extra) -> Settings:
    """Settings of a client that logs in to `endpoint` as `user`."""
    return Settings(
        **cert_set.client_settings(user, endpoint),
        zenoh_listen=[endpoint],
        instance="pytest",
        **extra,
    )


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


@pytest.fixture(scope="session")
def tiny_perception(tiny_dataset, tmp_path_factory):
    """A perception model trained for one epoch on `tiny_dataset` (all labels, seed 0), for
    the tests that drive or record with a learned pipeline rather than test training."""
    from services.models.train import TrainConfig, train

    out = tmp_path_factory.mktemp("tiny-perception") / "perception--identity.safetensors"
    checkpoint, _ = train("perception", tiny_dataset, out, TrainConfig(epochs=1, seed=0))
    return checkpoint


@pytest.fixture(scope="session")
def shared_caches(tmp_path_factory) -> Path:
    """The model and dataset caches the end-to-end study tests share. Both are
    content-addressed (a model's id hashes its config, its data's content and the training
    code; a dataset's name its specs and the simulator's code), so a test finds there only what
    it would have made itself, and only the first to need a model trains it. The pytest-xdist
    workers of one run share them too: a model or dataset one worker is making, another waits
    for (the caches' own lock files)."""
    path = run_folder(tmp_path_factory) / "shared-caches"
    path.mkdir(exist_ok=True)
    return path


def run_folder(tmp_path_factory) -> Path:
    """The folder this pytest run's workers share: the one above each worker's own base
    folder under pytest-xdist, the base folder itself without it."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


def share_caches(data_dir: Path, shared: Path) -> Path:
    """`data_dir` with its model and dataset caches linked to `shared`; everything else in it
    (the job store, the drives' folders) stays the test's own."""
    for name in ("models", "datasets"):
        (shared / name).mkdir(parents=True, exist_ok=True)
        link = data_dir / "cache" / name
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(shared / name, target_is_directory=True)
    return data_dir


@pytest.fixture
def settings(tmp_path):
    return Settings(data_dir=tmp_path)


@pytest.fixture
def shared_cache_client(tmp_path, shared_caches):
    """The API on a data dir of the test's own whose caches are the shared ones."""
    settings = Settings(data_dir=share_caches(tmp_path / "data", shared_caches))
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.fixture
def client(settings):
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.fixture(scope="session")
def planted(tmp_path_factory) -> tuple[Path, Path]:
    """Planted two-label data (tests.helpers.planted) and a data dir whose model cache the
    studies and searches on it share."""
    from tests.helpers.planted import planted_two_labels

    root = run_folder(tmp_path_factory) / "planted"
    data = root / "planted.h5"
    with made_once(data) as missing:  # one worker writes it, the others wait and read it
        if missing:
            planted_two_labels(data, {"train": 600, "val": 150, "test": 150}, 1)
    return data, root / "data"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The grouped tests first, each group on one pytest-xdist worker (the "training" group's
    longest trainings, the "ray" group's cluster): started last, they would keep that worker
    busy long after the other has run out of tests."""
    items.sort(key=lambda item: item.get_closest_marker("xdist_group") is None)
