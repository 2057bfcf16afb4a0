"""`slr tap` shows what another process publishes, summarised, and names malformed samples."""

import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from services.core.bus import Bus
from services.core.messages import Frame, Steering
from services.core.topics import FRAME, STEERING
from services.stack.tap import describe, summarise
from tests.conftest import REPO, bus_env

pytestmark = pytest.mark.bus


def test_summary_of_arrays_is_shape_dtype_min_max():
    frame = Frame(
        rgb=np.full((88, 200, 3), 9, np.uint8),
        semantic=np.full((88, 200), 7, np.uint8),
        sim="s",
        seq=1,
        sim_time_s=0.5,
    )
    summary = summarise(frame)
    assert summary["rgb"] == "uint8[88, 200, 3] min=9 max=9"
    assert summary["schema"] == "slr.Frame/1" and summary["seq"] == 1
    ok, line = describe("slr/sim/s/frame", b"\x01\x02", "application/safetensors;slr.Frame/1")
    assert not ok and line.startswith("MALFORMED slr/sim/s/frame") and "truncated" in line


def test_tap_prints_messages_another_process_published(bus_settings, router_endpoint):
    namespace = bus_settings.namespace
    tap = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "tap", f"{namespace}/**"]
        + ["--count", "6", "--timeout", "30"],
        env=bus_env(router_endpoint),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    ready = threading.Event()

    def wait_ready() -> None:
        for line in tap.stderr:
            if line.startswith("tapping"):
                ready.set()
                return

    threading.Thread(target=wait_ready, daemon=True).start()
    assert ready.wait(30), "tap never subscribed"
    frame = Frame(
        rgb=np.zeros((88, 200, 3), np.uint8),
        semantic=np.full((88, 200), 8, np.uint8),
        sim="sim0",
        seq=4,
        sim_time_s=0.4,
    )
    with Bus.connect(bus_settings, "pytest") as bus:
        frames = bus.publisher(FRAME, sim="sim0")
        steering = bus.publisher(STEERING, sim="sim0")
        deadline = time.monotonic() + 20
        while tap.poll() is None and time.monotonic() < deadline:
            frames.put(frame)
            steering.put(Steering(sim="sim0", seq=4, steer=-0.5))
            steering.put_raw(b"not a message", encoding="application/json;slr.Steering/1")
            time.sleep(0.3)
    out, _ = tap.communicate(timeout=10)
    assert tap.returncode == 0
    assert f"{namespace}/sim/sim0/frame slr.Frame/1" in out
    assert "semantic=uint8[88, 200] min=8 max=8" in out
    assert f"{namespace}/control/sim0/steering slr.Steering/1" in out and "steer=-0.5" in out
    assert f"MALFORMED {namespace}/control/sim0/steering" in out
