"""Test helper process: publish numbered Frames on the bus, then exit.

usage: python -m tests.helpers.publish_frames COUNT HEIGHT WIDTH RATE_HZ DELIVERY
Waits for a subscriber first, so the test's subscriber misses nothing at the start.
"""

import sys
import time

import numpy as np

from services.core.bus import Bus
from services.core.messages import Frame
from services.core.settings import Settings
from services.core.topics import FRAME, Delivery


def pattern(seq: int, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Content derived from seq, so the receiver can check every byte."""
    rgb = np.full((height, width, 3), seq % 256, dtype=np.uint8)
    rgb[0, 0] = (seq >> 16) & 255, (seq >> 8) & 255, seq & 255
    semantic = np.full((height, width), seq % 13, dtype=np.uint8)
    return rgb, semantic


def main() -> None:
    count, height, width = (int(a) for a in sys.argv[1:4])
    rate_hz, delivery = float(sys.argv[4]), Delivery(sys.argv[5])
    with Bus.connect(Settings(), "test-publisher") as bus:
        publisher = bus.publisher(FRAME, delivery=delivery, sim="sim0")
        deadline = time.monotonic() + 20
        while not publisher.has_subscribers and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.2)  # the route through the router settles
        period = 1.0 / rate_hz if rate_hz > 0 else 0.0
        start = time.monotonic()
        for seq in range(count):
            rgb, semantic = pattern(seq, height, width)
            publisher.put(
                Frame(rgb=rgb, semantic=semantic, sim="sim0", seq=seq, sim_time_s=seq * 0.1)
            )
            if period:
                time.sleep(max(0.0, start + (seq + 1) * period - time.monotonic()))
        print(f"published {count}", flush=True)
        time.sleep(0.5)  # let the last samples leave before the session closes


if __name__ == "__main__":
    main()
