"""Bench helper process: COUNT dashboards on `GET /live` of URL, in one asyncio loop. Each reads
every event as a browser's EventSource and page would (parse the stream, JSON-decode the event,
base64-decode its three data-URL images). Prints "ready" once every dashboard has its first
event; when stdin closes, prints one JSON line: per dashboard, each event's arrival
(time.monotonic, one clock with the bench process) and tick, and what went wrong, if anything.

A process of its own, as a browser is: the dashboards' decoding then never holds the GIL of the
bench process, whose arrival times are the latency figures."""

from __future__ import annotations

import asyncio
import base64
import binascii
import json
import sys
import time
from dataclasses import dataclass, field

import httpx

IMAGE_FIELDS = ("camera", "semantic", "reconstruction")
MAGIC = {"jpeg": b"\xff\xd8", "png": b"\x89PNG"}


@dataclass
class Dashboard:
    arrivals: list[tuple[float, int]] = field(default_factory=list)  # (monotonic s, tick)
    images: int = 0  # images decoded
    image_bytes: int = 0
    missing_images: int = 0  # image fields that were null
    errors: list[str] = field(default_factory=list)

    def take(self, data: str) -> None:
        event = json.loads(data)
        for name in IMAGE_FIELDS:
            url = event.get(name)
            if url is None:
                self.missing_images += 1
                continue
            header, _, body = url.partition(",")
            kind = header.removeprefix("data:image/").removesuffix(";base64")
            image = base64.b64decode(body, validate=True)
            if not image.startswith(MAGIC.get(kind, b"?")):
                raise ValueError(f"{name} is not the {kind} its data URL names")
            self.images += 1
            self.image_bytes += len(image)
        self.arrivals.append((time.monotonic(), int(event["tick"])))


async def watch(client: httpx.AsyncClient, url: str, dashboard: Dashboard, first: asyncio.Event):
    """One `EventSource`: `event:` and `data:` lines up to a blank line make one event."""
    try:
        async with client.stream("GET", url, headers={"Accept": "text/event-stream"}) as response:
            response.raise_for_status()
            kind, data = "message", []
            async for line in response.aiter_lines():
                if line.startswith("event:"):
                    kind = line[6:].strip()
                elif line.startswith("data:"):
                    data.append(line[5:].removeprefix(" "))
                elif not line and data:
                    if kind == "live":
                        dashboard.take("\n".join(data))
                        first.set()
                    kind, data = "message", []
        dashboard.errors.append("the stream ended")
    except (httpx.HTTPError, ValueError, binascii.Error, KeyError) as error:
        dashboard.errors.append(f"{type(error).__name__}: {error}")
    finally:
        first.set()  # the bench waits for every dashboard: one that failed says so at the end


async def main(url: str, count: int) -> None:
    dashboards = [Dashboard() for _ in range(count)]
    firsts = [asyncio.Event() for _ in range(count)]
    timeout = httpx.Timeout(10.0, read=None)  # a stream waits between ticks as long as it must
    async with httpx.AsyncClient(timeout=timeout) as client:
        tasks = [
            asyncio.create_task(watch(client, url, dashboard, first))
            for dashboard, first in zip(dashboards, firsts, strict=True)
        ]
        await asyncio.gather(*(first.wait() for first in firsts))
        print("ready", flush=True)
        await asyncio.get_running_loop().run_in_executor(None, sys.stdin.read)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    print(json.dumps([vars(d) for d in dashboards]), flush=True)


if __name__ == "__main__":
    asyncio.run(main(sys.argv[1], int(sys.argv[2])))
