"""Bench helper process, plain eclipse-zenoh and nothing of slr: on every sample of IN_KEY, put
SIZE bytes on OUT_KEY from the callback. Two of them make the pipeline's hops without any slr
code or model, the transport floor that `bench_pipeline` prints beside the live pipeline."""

from __future__ import annotations

import json
import signal
import sys
import threading

import zenoh


def main() -> None:
    endpoint, in_key, out_key, size = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    payload = bytes(size)
    with zenoh.open(config) as session:
        publisher = session.declare_publisher(out_key)

        def relay(sample: zenoh.Sample) -> None:
            sample.payload.to_bytes()  # what any Python consumer must do to read a sample
            publisher.put(payload)

        session.declare_subscriber(in_key, relay)
        print("ready", flush=True)
        stop.wait()


if __name__ == "__main__":
    main()
