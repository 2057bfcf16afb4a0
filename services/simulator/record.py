"""Recording frames from the bus into a dataset: reliable delivery, sequence checked, so a lost
frame is an error and never a silent gap."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from services.core.bus import Bus
from services.core.collect_spec import CollectSpec
from services.core.datasets import DatasetWriter
from services.core.messages import Frame, SimCommand, SimReply
from services.core.topics import COMMAND, FRAME, Delivery


class RecordError(RuntimeError):
    pass


@dataclass
class RecordResult:
    frames: int
    first_seq: int | None
    path: Path


def request_collection(bus: Bus, sim: str, spec: CollectSpec, timeout_s: float = 30.0) -> SimReply:
    """Ask simulator `sim` to run collection episodes; its reply names the first seq."""
    command = SimCommand(action="collect", spec=spec)
    for answer in bus.ask(COMMAND, command, SimReply.SCHEMA, timeout_s, sim=sim):
        if not answer.ok:
            raise RecordError(f"simulator {sim} refused the collection: {answer.message}")
        return answer
    raise RecordError(
        f"no simulator {sim!r} answered on {bus.key(COMMAND, sim=sim)} within "
        f"{timeout_s:.0f} s (is it running? see `slr up`)"
    )


def record(
    bus: Bus,
    sim: str,
    frames: int,
    out: Path,
    *,
    collect_spec: CollectSpec | None = None,
    timeout_s: float = 30.0,
    progress: Callable[[int], None] | None = None,
    stop: threading.Event | None = None,
    source: str = "slr record",
) -> RecordResult:
    """Record `frames` consecutive frames of simulator `sim` into `out` (HDF5); with
    `collect_spec`, the simulator first runs those collection episodes (`frames` of them).

    On a gap or a timeout the frames recorded so far stay in `out.partial` and RecordError
    says so."""
    if frames < 1:
        raise RecordError(f"frames must be at least 1, not {frames}")
    subscription = bus.subscribe(FRAME, delivery=Delivery.RELIABLE, sim=sim)
    first_seq = None
    if collect_spec is not None:
        collect_spec = collect_spec.model_copy(update={"frames": frames})
        time.sleep(0.3)  # our subscription reaches the router before the first frame
        first_seq = request_collection(bus, sim, collect_spec).first_seq
    writer: DatasetWriter | None = None
    expected = first_seq
    # a collection publishes every frame_stride-th tick; the live stream every tick
    step = collect_spec.frame_stride if collect_spec is not None else 1
    count = 0
    try:
        while count < frames:
            if stop is not None and stop.is_set():
                raise RecordError("interrupted")
            received = subscription.recv(timeout=timeout_s)
            if received is None:
                raise RecordError(f"no frame from {sim!r} for {timeout_s:.0f} s")
            frame: Frame = received.message
            if expected is not None and frame.seq < expected:
                continue  # live frames from before the collection started
            if expected is not None and frame.seq != expected:
                raise RecordError(
                    f"sequence gap: expected frame {expected}, got {frame.seq} "
                    f"({(frame.seq - expected) // step} lost)"
                )
            if writer is None:
                asked = (
                    collect_spec.model_dump(mode="json", exclude_unset=True) if collect_spec else {}
                )
                writer = DatasetWriter(
                    out,
                    frame.camera,
                    source=source,
                    paint=frame.paint,
                    extra_attrs={"sim": sim, "collect_spec": json.dumps(asked)},
                    seed=asked.get("seed"),
                    keep_partial=True,
                )
            writer.append_frame(frame, frame.episode)
            expected = frame.seq + step
            count += 1
            if progress is not None:
                progress(count)
    except BaseException as err:
        if writer is None:
            raise
        writer.abort()
        if isinstance(err, RecordError):
            raise RecordError(
                f"{err}; the {count} frame(s) recorded so far are in {writer.partial}"
            ) from None
        raise
    finally:
        subscription.close()
    assert writer is not None
    writer.close()
    return RecordResult(count, first_seq, out)
