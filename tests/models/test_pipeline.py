"""Perception and control as real services over a real router: they exchange real messages,
switch remapping on request (or say clearly why not), and close the loop with the simulator."""

import subprocess
import sys
import time

import numpy as np
import pytest

from services.core.bus import Bus
from services.core.labels import IDENTITY, PAPER
from services.core.messages import Frame, Latent, RemapCommand, RemapReply, Steering
from services.core.settings import Settings
from services.core.topics import FRAME, LATENT, REMAP, STEERING
from services.driving.closed_loop import PipelinePolicy
from services.driving.drive import DriveSpec, drive_in_process, drive_learned
from services.models.pipeline import ControlRuntime, PerceptionRuntime
from services.models.store import ModelStore
from services.models.train import TrainConfig, train
from services.stack.launcher import stop_process
from tests.conftest import REPO, bus_env

pytestmark = [pytest.mark.bus, pytest.mark.slow, pytest.mark.timeout(600)]


@pytest.fixture(scope="module")
def data_dir(tiny_dataset, tmp_path_factory):
    """A model store with a tiny perception + control pair for `paper` (and only perception
    for `identity`, to see the refusal)."""
    root = tmp_path_factory.mktemp("slr")
    store = ModelStore(root / "models")
    config = TrainConfig(epochs=1, batch_size=16)
    perception, _ = train(
        "perception", tiny_dataset, store.path("perception", "paper"), config, remapping=PAPER
    )
    train(
        "control",
        tiny_dataset,
        store.path("control", "paper"),
        config,
        remapping=PAPER,
        perception=perception,
    )
    train(
        "perception", tiny_dataset, store.path("perception", "identity"), config, remapping=IDENTITY
    )
    return root


def start(endpoint, module, data_dir, **env):
    variables = {
        "SLR_DATA_DIR": str(data_dir),
        "SLR_REMAPPING": "paper",
        "SLR_SHIPPED_MODELS": "false",
        **{f"SLR_{k.upper()}": v for k, v in env.items()},
    }
    return subprocess.Popen(
        [sys.executable, "-m", module],
        env=bus_env(endpoint, **variables),
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def frame(seq):
    rng = np.random.default_rng(seq)
    return Frame(
        rgb=rng.integers(0, 256, (88, 200, 3), dtype=np.uint8),
        semantic=np.zeros((88, 200), np.uint8),
        sim="t",
        seq=seq,
        sim_time_s=seq / 10,
    )


def test_runtimes_in_process(data_dir):
    store = ModelStore(data_dir / "models")
    perception = PerceptionRuntime(store, "paper")
    latent = perception.process(frame(3))
    assert latent.seq == 3 and latent.remapping == "paper" and latent.num_classes == 7
    assert latent.semantic.shape == (88, 200) and latent.semantic.max() < 7
    Latent.decode(latent.encode())
    control = ControlRuntime(store, "paper")
    steering = control.process(latent)
    assert steering.seq == 3 and steering.sim == "t" and steering.model == control.checkpoint.id
    with pytest.raises(Exception, match="no control model is trained for remapping 'identity'"):
        perception.switch("identity")
    assert perception.checkpoint.remapping.name == "paper"  # unchanged after a refusal


def test_services_exchange_messages_and_switch_on_request(router_endpoint, bus_settings, data_dir):
    perception = start(router_endpoint, "services.perception", data_dir)
    control = start(router_endpoint, "services.control", data_dir)
    try:
        with Bus.connect(bus_settings, "pytest") as bus:
            frames = bus.publisher(FRAME, sim="t")
            latents = bus.subscribe(LATENT, sim="t")
            steers = bus.subscribe(STEERING, sim="t")
            got_latent = got_steer = None
            deadline = time.monotonic() + 60
            seq = 0
            while (got_latent is None or got_steer is None) and time.monotonic() < deadline:
                frames.put(frame(seq))
                seq += 1
                r = latents.recv(timeout=0.5)
                got_latent = got_latent or (r and r.message)
                s = steers.recv(timeout=0.5)
                got_steer = got_steer or (s and s.message)
            assert isinstance(got_latent, Latent) and got_latent.remapping == "paper"
            assert isinstance(got_steer, Steering) and got_steer.model.startswith("control:paper")
            refusals = bus.ask(REMAP, RemapCommand(name="identity"), RemapReply.SCHEMA)
            assert {r.service for r in refusals} == {"perception", "control"}
            assert not any(r.ok for r in refusals)
            assert all(
                "no control model is trained for remapping 'identity'" in r.message
                for r in refusals
            )
            accepted = bus.ask(REMAP, RemapCommand(name="paper"), RemapReply.SCHEMA)
            assert len(accepted) == 2 and all(r.ok and r.remapping == "paper" for r in accepted)
    finally:
        stop_process(perception)
        stop_process(control)


def test_a_closed_loop_over_the_bus_measures_what_the_same_drive_in_process_does(data_dir):
    settings = Settings(data_dir=data_dir, shipped_models=False)
    lines: list[str] = []
    spec = DriveSpec(km=0.05, seed=1, timeout_s=5.0)
    metrics = drive_learned(spec, settings, lines.append)
    assert metrics["distance_km"] >= 0.05
    assert metrics["expert_takeovers"] == 0  # the learned pipeline steered every tick
    assert any("[control]" in line for line in lines)
    # lockstep: frame N steers tick N, so the drive is the one the studies run in process,
    # every measure alike (the states carry the world's own counts)
    in_process = drive_in_process(spec, PipelinePolicy(ModelStore(data_dir / "models"), "paper"))
    assert metrics == in_process


def test_rest_switches_the_live_pipeline(router_endpoint, bus_settings, data_dir):
    from fastapi.testclient import TestClient

    from services.analysis.app import create_app

    perception = start(router_endpoint, "services.perception", data_dir)
    control = start(router_endpoint, "services.control", data_dir)
    try:
        with Bus.connect(bus_settings, "pytest") as bus:
            deadline = time.monotonic() + 60
            while {"perception", "control"} - {p["service"] for p in bus.alive(0.5)}:
                assert time.monotonic() < deadline
                time.sleep(0.3)
            app = create_app(Settings(data_dir=data_dir / "rest"), bus)
            with TestClient(app) as client:
                ok = client.put("/pipeline/remapping", json={"name": "paper"})
                assert ok.status_code == 200 and len(ok.json()["services"]) == 2
                refused = client.put("/pipeline/remapping", json={"name": "identity"})
                assert refused.status_code == 409
                assert "no control model is trained" in refused.json()["detail"]["message"]
                unknown = client.put("/pipeline/remapping", json={"name": "nope"})
                assert unknown.status_code == 404
    finally:
        stop_process(perception)
        stop_process(control)
