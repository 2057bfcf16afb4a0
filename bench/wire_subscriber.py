"""Bench helper process: one reliable subscription per MODE=KEY argument; for each line
"MODE COUNT" on stdin, receive COUNT samples on that mode's key (decoding Frames in mode
"frame") and print the rate as one JSON line."""

from __future__ import annotations

import json
import sys
import time

from services.core.bus import Bus, Subscription
from services.core.settings import Settings
from services.core.topics import Delivery
from services.runtime.process import keep_freed_memory


def main() -> None:
    keys = dict(argument.split("=", 1) for argument in sys.argv[1:])
    keep_freed_memory()  # as the bench process does: both ends under one malloc policy
    with Bus.connect(Settings(), "bench-subscriber") as bus:
        subscriptions = {
            mode: bus.subscribe(
                key_expr=key, delivery=Delivery.RELIABLE, decode_messages=(mode == "frame")
            )
            for mode, key in keys.items()
        }
        bus.declare_alive("bench-subscriber")
        print("ready", flush=True)
        for line in sys.stdin:
            mode, count = line.split()
            print(json.dumps(receive(subscriptions[mode], int(count))), flush=True)


def receive(subscription: Subscription, count: int) -> dict:
    first = subscription.recv(timeout=60)
    start, cpu_start, got = time.perf_counter(), time.process_time(), int(first is not None)
    while 0 < got < count:
        if subscription.recv(timeout=30) is None:
            break
        got += 1
    elapsed = time.perf_counter() - start
    cpu = time.process_time() - cpu_start
    rate = (got - 1) / elapsed if got > 1 and elapsed > 0 else 0.0
    return {"received": got, "msgs_per_s": rate, "cpu_us": cpu / max(1, got - 1) * 1e6}


if __name__ == "__main__":
    main()
