"""The simulator service against a real router: live frames, lockstep closed loop, collection
on request, and recording with sequence checks."""

import subprocess
import sys
import time

import numpy as np
import pytest

from services.core.bus import Bus
from services.core.collect_spec import CollectSpec
from services.core.datasets import Dataset
from services.core.messages import CODECS, DriveState, Frame, SimCommand, SimReply, Steering, decode
from services.core.topics import COMMAND, FRAME, STATE, STEERING, Delivery
from services.simulator.record import RecordError, record
from services.stack.launcher import stop_process
from tests.conftest import REPO, bus_env

pytestmark = [pytest.mark.bus, pytest.mark.slow]


def start_simulator(endpoint: str, sim: str, **env: str) -> subprocess.Popen:
    variables = {
        "SLR_SIM_ID": sim,
        "SLR_SIM_TOWN": "Town02",
        "SLR_SIM_RATE_HZ": "40",
        **{f"SLR_{k.upper()}": v for k, v in env.items()},
    }
    return subprocess.Popen(
        [sys.executable, "-m", "services.simulator"],
        env=bus_env(endpoint, **variables),
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


@pytest.fixture
def open_loop(router_endpoint):
    process = start_simulator(router_endpoint, "open")
    yield "open"
    stop_process(process)


def first(subscription, timeout=60):
    received = subscription.recv(timeout=timeout)
    assert received is not None, "nothing arrived"
    return received.message


def test_publishes_frames_and_state(bus_settings, open_loop):
    with Bus.connect(bus_settings, "pytest") as bus:
        frames = bus.subscribe(FRAME, sim="open")
        states = bus.subscribe(STATE, sim="open")
        frame = first(frames)
        assert isinstance(frame, Frame) and frame.town == "Town02"
        assert frame.rgb.shape == (88, 200, 3) and frame.semantic.max() <= 12
        later = first(frames)
        assert later.seq > frame.seq
        state = first(states)
        assert isinstance(state, DriveState) and state.in_lane and state.driver == "expert"
        assert frame.paint == "carla08" and frame.camera.kind == "corl2017"  # the defaults


def test_status_names_the_paint_and_camera(router_endpoint, bus_settings):
    process = start_simulator(router_endpoint, "old", sim_paint="carla09", sim_camera="pinhole")
    try:
        with Bus.connect(bus_settings, "pytest") as bus:
            first(bus.subscribe(FRAME, sim="old"))
            replies = bus.ask(COMMAND, SimCommand(action="status"), SimReply.SCHEMA, 10, sim="old")
            status = replies[0].status
            assert status["paint"] == "carla09" and status["camera"]["kind"] == "pinhole"
            assert status["camera"]["width"] == 200
    finally:
        stop_process(process)


def test_bad_commands_get_a_clear_refusal(bus_settings, open_loop):
    with Bus.connect(bus_settings, "pytest") as bus:
        first(bus.subscribe(FRAME, sim="open"))  # it is up

        def refusal(spec: bytes) -> str:
            """The simulator's answer to a command slr's own client would not send."""
            command = b'{"schema":"slr.SimCommand/1","action":"collect","spec":' + spec + b"}"
            replies = list(
                bus.session.get(
                    bus.key(COMMAND, sim="open"),
                    payload=command,
                    encoding=CODECS[SimCommand.SCHEMA].encoding,
                    timeout=10,
                )
            )
            answer = decode(replies[0].ok.payload.to_bytes(), expected=SimReply.SCHEMA)
            assert not answer.ok
            return answer.message

        assert "colour" in refusal(b'{"frames":5,"colour":"red"}')
        assert "unknown town 'Atlantis'" in refusal(b'{"frames":5,"town":"Atlantis"}')
        with pytest.raises(ValueError, match="unknown town"):  # slr's client checks first
            record(
                bus,
                "open",
                5,
                bus_settings.data_dir / "never.h5",
                collect_spec=CollectSpec(frames=5, town="Atlantis"),
            )
        assert not (bus_settings.data_dir / "never.h5").exists()


def test_collection_is_recorded_without_a_gap(bus_settings, open_loop, tmp_path):
    with Bus.connect(bus_settings, "pytest") as bus:
        first(bus.subscribe(FRAME, sim="open"))
        out = tmp_path / "collected.h5"
        result = record(
            bus,
            "open",
            45,
            out,
            collect_spec=CollectSpec(
                frames=45, seed=2, episode_frames=15, weathers="3,8", paint="carla09"
            ),
        )
    assert result.frames == 45 and out.exists()
    with Dataset(out) as ds:
        assert ds.paint == "carla09"  # the spec's paint, not the live world's
        seq = ds.column("seq")  # every third tick, across episodes too (the default stride)
        assert seq[0] == result.first_seq and (np.diff(seq) == 3).all()
        assert ds.info()["episodes"] == 3 and ds.info()["weathers"] == [3, 8]


def test_slr_record_cli_records_the_live_stream(router_endpoint, open_loop, tmp_path):
    out = tmp_path / "live.h5"
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli",
            "record",
            "--frames",
            "12",
            "--out",
            str(out),
            "--sim",
            "open",
            "--timeout",
            "60",
        ],
        env=bus_env(router_endpoint),
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    with Dataset(out) as ds:
        assert len(ds) == 12 and (np.diff(ds.column("seq")) == 1).all()


def test_a_sequence_gap_is_an_error_and_keeps_what_was_recorded(bus_settings, tmp_path):
    with Bus.connect(bus_settings, "pytest") as bus:
        publisher = bus.publisher(FRAME, delivery=Delivery.RELIABLE, sim="gappy")
        out = tmp_path / "gappy.h5"
        import threading

        def publish() -> None:
            time.sleep(1.0)
            for seq in (0, 1, 2, 4, 5):
                publisher.put(
                    Frame(
                        rgb=np.zeros((88, 200, 3), np.uint8),
                        semantic=np.zeros((88, 200), np.uint8),
                        sim="gappy",
                        seq=seq,
                        sim_time_s=seq * 0.1,
                    )
                )

        threading.Thread(target=publish, daemon=True).start()
        with pytest.raises(RecordError, match="expected frame 3, got 4") as err:
            record(bus, "gappy", 5, out, timeout_s=20)
    assert "3 frame(s) recorded so far" in str(err.value)
    assert not out.exists()
    with Dataset(out.with_name("gappy.h5.partial")) as ds:
        assert len(ds) == 3


def test_closed_loop_lockstep_and_expert_takeover(bus_settings, router_endpoint):
    process = start_simulator(
        router_endpoint,
        "loop",
        sim_closed_loop="true",
        sim_steer_timeout_s="1.0",
        sim_rate_hz="0",
        sim_driver_wait_s="1",
    )
    try:
        with Bus.connect(bus_settings, "pytest") as bus:
            frames = bus.subscribe(FRAME, sim="loop", depth=1)
            states = bus.subscribe(STATE, delivery=Delivery.RELIABLE, sim="loop")
            steering = bus.publisher(STEERING, sim="loop")
            applied = []
            for _ in range(8):  # we drive: each frame waits for our answer
                frame = first(frames)
                steering.put(Steering(sim="loop", seq=frame.seq, steer=0.25, model="pytest"))
                state = first(states)
                while state.seq != frame.seq + 1:
                    state = first(states)
                applied.append(state.steer_applied)
            assert applied == [0.25] * 8 and state.expert_takeovers == 0
            assert state.driver == "bus"
            started = time.monotonic()  # we stop answering: after the timeout the expert drives
            state = first(states, timeout=30)
            while state.expert_takeovers < 2:
                state = first(states, timeout=30)
            assert state.driver == "expert"
            assert time.monotonic() - started >= 1.0
    finally:
        stop_process(process)
