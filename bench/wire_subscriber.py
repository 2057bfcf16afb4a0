"""Bench helper process: receive COUNT samples on KEY, decoding Frames or not, print rates."""

from __future__ import annotations

import json
import sys
import time

from services.core.bus import Bus
from services.core.runtime import keep_freed_memory
from services.core.settings import Settings
from services.core.topics import Delivery


def main() -> None:
    key, count, mode = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    keep_freed_memory()  # as the bench process does: both ends under one malloc policy
    with Bus.connect(Settings(), "bench-subscriber") as bus:
        subscription = bus.subscribe(
            key_expr=key, delivery=Delivery.RELIABLE, decode_messages=(mode == "frame")
        )
        bus.declare_alive("bench-subscriber")
        print("ready", flush=True)
        first = subscription.recv(timeout=60)
        start, cpu_start, got, size = time.perf_counter(), time.process_time(), 1, 0
        while got < count:
            received = subscription.recv(timeout=30)
            if received is None:
                break
            got += 1
        elapsed = time.perf_counter() - start
        cpu = time.process_time() - cpu_start
        if first is not None and mode == "frame":
            size = first.message.rgb.nbytes + first.message.semantic.nbytes
        elif first is not None:
            size = len(first.message)
        rate = (got - 1) / elapsed if elapsed > 0 else 0.0
        cpu_us = cpu / max(1, got - 1) * 1e6
        print(
            json.dumps({"received": got, "msgs_per_s": rate, "bytes": size, "cpu_us": cpu_us}),
            flush=True,
        )


if __name__ == "__main__":
    main()
