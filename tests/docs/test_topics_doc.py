"""docs/topics.md is the contract outside tools read: it lists every registered key with its
schema and rate, names every field, and its two commands work as printed."""

from __future__ import annotations

import ast
import dataclasses
import json
import os
import re
import shlex
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from services.core.bus import Bus
from services.core.camera import Camera
from services.core.collect_spec import CollectSpec
from services.core.messages import (
    ARRAY_MESSAGES,
    MESSAGE_TYPES,
    Frame,
    Latent,
    Steering,
    SubscriptionStatus,
)
from services.core.secure import CertSet
from services.core.settings import Settings
from services.core.topics import FRAME, STEERING, TOPICS
from tests.conftest import secure_settings

DOC = Path(__file__).resolve().parents[2] / "docs" / "topics.md"
OUTSIDE_TOOL_MODULES = {"json", "os", "numpy", "zenoh", "safetensors", "safetensors.numpy"}


def block(name: str) -> str:
    """The code block right after `<!-- tested: name -->`."""
    found = re.search(
        rf"<!-- tested: {name} -->\s*```\w*\n(.*?)```", DOC.read_text(), flags=re.DOTALL
    )
    assert found, f"docs/topics.md has no tested block {name!r}"
    return found.group(1)


def snippet() -> str:
    return block("decode-frame")


def row_of(pattern: str) -> str:
    for line in DOC.read_text().splitlines():
        if line.startswith(f"| `slr/{pattern}` |"):
            return line
    raise AssertionError(f"slr/{pattern} has no row in docs/topics.md")


def test_every_registered_key_has_a_row_with_its_schema_and_rate() -> None:
    for topic in TOPICS.values():
        row = row_of(topic.pattern)
        if topic.schema:
            assert f"`{topic.schema}`" in row, f"{topic.name}: schema missing in {row}"
        if topic.rate_hz:
            assert f"{topic.rate_hz:g} Hz" in row, f"{topic.name}: rate missing in {row}"
        assert topic.delivery.value in row or "—" in row


def test_every_row_names_who_publishes_and_what_a_queryable_replies() -> None:
    for topic in TOPICS.values():
        row = row_of(topic.pattern)
        publisher = row.split("|")[5].strip()  # | key | schema | format | rate | publisher |
        assert publisher == topic.publisher, f"{topic.name}: {publisher!r} in {row}"
        if topic.reply:
            assert f"→ `{topic.reply}`" in row, f"{topic.name}: reply missing in {row}"


def test_every_field_of_every_message_is_named() -> None:
    text = DOC.read_text()
    fields = {
        "Frame": [f.name for f in dataclasses.fields(Frame)],
        "Latent": [f.name for f in dataclasses.fields(Latent)],
        "Camera": [f.name for f in dataclasses.fields(Camera)],
    }
    fields["SimCommand.spec"] = list(CollectSpec.model_fields)
    fields["ServiceStatus.subscriptions"] = list(SubscriptionStatus.model_fields)
    for model in MESSAGE_TYPES:
        if model not in ARRAY_MESSAGES:  # JSON messages: pydantic models
            fields[model.__name__] = list(model.model_fields)
    for message, names in fields.items():
        missing = [n for n in names if f"`{n}`" not in text]
        assert not missing, f"{message} fields not in docs/topics.md: {missing}"


def test_the_frame_snippet_needs_nothing_of_slr() -> None:
    imported: set[str] = set()
    for node in ast.walk(ast.parse(snippet())):
        if isinstance(node, ast.Import):
            imported |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            imported.add(node.module or "")
    assert imported <= OUTSIDE_TOOL_MODULES, imported - OUTSIDE_TOOL_MODULES


def publish_until(stop: threading.Event, settings: Settings, topic, make) -> None:
    with Bus.connect(settings, "doc-test") as bus:
        publisher = bus.publisher(topic, sim="sim0")
        seq = 0
        while not stop.is_set():
            publisher.put(make(seq))
            seq += 1
            time.sleep(0.05)


def a_frame(seq: int) -> Frame:
    semantic = np.zeros((88, 200), np.uint8)
    semantic[44:] = 7  # the lower half is road
    rgb = np.full((88, 200, 3), 90, np.uint8)
    return Frame(rgb=rgb, semantic=semantic, sim="sim0", seq=seq, sim_time_s=seq * 0.1)


def outside_env(router: str) -> dict[str, str]:
    """A child without slr on its path: only what an outside tool would have installed."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLR_") and k != "PYTHONPATH"}
    return {**env, "ZENOH_ROUTER": router}


def run_frame_snippet(publisher: Settings, env: dict[str, str], cwd: Path) -> str:
    """The snippet's output while `publisher` publishes frames."""
    stop = threading.Event()
    thread = threading.Thread(
        target=publish_until, args=(stop, publisher, FRAME, a_frame), daemon=True
    )
    thread.start()
    try:
        done = subprocess.run(
            [sys.executable, "-c", snippet()],
            cwd=cwd,  # not the repository: `services` must not be importable
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
    finally:
        stop.set()
        thread.join(timeout=5)
    assert done.returncode == 0, done.stderr
    return done.stdout


def assert_decoded(stdout: str) -> None:
    assert "slr.Frame/1" in stdout
    assert "rgb (88, 200, 3) uint8" in stdout
    assert "semantic (88, 200) uint8" in stdout
    assert "label ids in view: {0: 8800, 7: 8800}" in stdout


@pytest.fixture
def doc_settings(own_router_endpoint: str) -> Settings:
    """A publisher on a router of the test's own, under the namespace the docs' keys name."""
    return Settings(
        zenoh_connect=[own_router_endpoint], zenoh_listen=[own_router_endpoint], instance="pytest"
    )


@pytest.mark.bus
def test_the_frame_snippet_decodes_a_published_frame(
    own_router_endpoint: str, doc_settings: Settings, tmp_path: Path
) -> None:
    assert_decoded(run_frame_snippet(doc_settings, outside_env(own_router_endpoint), tmp_path))


def first_cli_line(command: list[str], publisher: Settings) -> str:
    """The first line zenoh-cli prints while `publisher` publishes steering."""
    command[0] = str(Path(sys.executable).with_name(command[0]))
    cli = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stop = threading.Event()
    steering = lambda seq: Steering(sim="sim0", seq=seq, steer=0.25, model="doc-test")  # noqa: E731
    thread = threading.Thread(
        target=publish_until, args=(stop, publisher, STEERING, steering), daemon=True
    )
    thread.start()
    try:
        line = cli.stdout.readline()
    finally:
        stop.set()
        cli.terminate()
        cli.wait(timeout=10)
        thread.join(timeout=5)
    return line if line else cli.stderr.read()


def assert_steering_line(line: str) -> None:
    key, _, value = line.partition(" ")
    assert key == "slr/control/sim0/steering", line
    message = json.loads(value)
    assert message["schema"] == "slr.Steering/1" and message["steer"] == 0.25


def cli_command(name: str, replace: dict[str, str]) -> list[str]:
    command = shlex.split(block(name).replace("\\\n", " "))
    return [replace.get(arg, arg) for arg in command]


@pytest.mark.bus
def test_the_zenoh_cli_command_prints_steering(
    own_router_endpoint: str, doc_settings: Settings
) -> None:
    command = cli_command("zenoh-cli", {"tcp/127.0.0.1:7447": own_router_endpoint})
    assert_steering_line(first_cli_line(command, doc_settings))


@pytest.mark.bus
def test_the_zenoh_cli_command_prints_steering_as_viewer_over_tls(
    secure_router: str, cert_set: CertSet
) -> None:
    command = cli_command(
        "zenoh-cli-viewer",
        {"tls/localhost:7447": secure_router, "certs/viewer.json5": str(cert_set.viewer_config)},
    )
    control = secure_settings(cert_set, secure_router, "control")
    assert_steering_line(first_cli_line(command, control))


@pytest.mark.bus
def test_the_frame_snippet_decodes_a_frame_as_viewer_over_tls(
    secure_router: str, cert_set: CertSet, tmp_path: Path
) -> None:
    env = {**outside_env(secure_router), "ZENOH_CONFIG": str(cert_set.viewer_config)}
    simulator = secure_settings(cert_set, secure_router, "simulator")
    assert_decoded(run_frame_snippet(simulator, env, tmp_path))


def test_the_secure_commands_name_the_files_slr_certs_writes(tmp_path: Path) -> None:
    certs = CertSet(tmp_path / "certs")  # `slr certs certs`, as the commands assume
    for path in (certs.viewer_config, certs.env_file("viewer")):
        assert path.relative_to(tmp_path).as_posix() in DOC.read_text(), path.name
