"""A bus fuzz against a running closed-loop stack (`slr up` on free loopback ports): thousands of
malformed samples on the frame, latent, steering and state keys (and valid frames and latents
the models cannot take), and garbage queries on every queryable. Every service lives through it,
the loop keeps its rate, and each service's status counts what it was sent, kind by kind."""

from __future__ import annotations

import collections
import random
import threading
import time
from collections.abc import Iterator

import pytest
import zenoh

from services.core.bus import Bus
from services.core.messages import (
    RemapCommand,
    RemapReply,
    ServiceStatus,
    SimCommand,
    SimReply,
    decode,
)
from services.core.settings import Settings
from services.core.topics import COMMAND, FRAME, LATENT, REMAP, STATE, STATUS, Delivery, Topic
from services.stack.health import statuses
from services.stack.launcher import free_port
from services.stack.processes import PROCESSES
from tests.conftest import REPO, bus_env
from tests.helpers.fuzz import FUZZED_TOPICS, Fuzzer, Malformed, MalformedRequest
from tests.helpers.processes import UpProcess

pytestmark = [pytest.mark.bus, pytest.mark.slow]

SIM = "sim0"
SAMPLES = 4000
UNUSABLE = 100  # of them valid frames and latents the models cannot take, of each
FUZZ_S = 12.0  # the samples are spread over this long, about 330 a second
QUERY_EVERY = 20  # one garbage query per this many samples: 200 queries
RATE_WINDOW_S = 6.0
RATE_KEPT = 0.8  # of the rate measured before, during and after the fuzz


class StateClock:
    """Arrival times of the simulator's DriveState samples, taken by a thread that always waits
    for the next one (its reliable queue would otherwise hold a backlog back)."""

    def __init__(self, bus: Bus, sim: str):
        self.subscription = bus.subscribe(STATE, delivery=Delivery.RELIABLE, sim=sim)
        self.arrivals: list[float] = []
        self.takeovers: list[int] = []  # the expert steered these ticks: steering came late
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self.subscription.closed:
            received = self.subscription.recv(timeout=0.2)
            if received is not None:
                self.arrivals.append(time.monotonic())
                self.takeovers.append(received.message.expert_takeovers)

    def wait_for_first(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not self.arrivals and time.monotonic() < deadline:
            time.sleep(0.1)
        return bool(self.arrivals)

    def rate(self, start: float, end: float) -> float:
        return sum(start <= t < end for t in self.arrivals) / (end - start)

    def measure(self, seconds: float) -> float:
        start = time.monotonic()
        time.sleep(seconds)
        return self.rate(start, start + seconds)


@pytest.fixture
def stack(own_data_dir) -> Iterator[tuple[UpProcess, Settings]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = bus_env(endpoint, SLR_API_PORT=str(free_port()), SLR_DATA_DIR=str(own_data_dir))
    stack = UpProcess(env, cwd=REPO)
    try:
        stack.wait_running(90)
        yield stack, Settings(zenoh_connect=[endpoint], zenoh_listen=[endpoint], instance="fuzz")
    finally:
        stack.stop()


def by_service(found: list[ServiceStatus]) -> dict[str, ServiceStatus]:
    return {status.service: status for status in found}


def subscribed_topic(namespace: str, key_expr: str) -> Topic | None:
    for topic in FUZZED_TOPICS:
        if key_expr in (topic.wildcard(namespace), topic.wildcard(namespace, sim=SIM)):
            return topic
    return None


def malformed_by_topic(namespace: str, status: ServiceStatus) -> dict[str, collections.Counter]:
    counts: dict[str, collections.Counter] = {}
    for subscription in status.subscriptions:
        topic = subscribed_topic(namespace, subscription.key_expr)
        if topic is not None:
            counts[topic.name] = collections.Counter(subscription.malformed)
    return counts


def queryable_keys(namespace: str) -> list[tuple[str, str | None, str]]:
    """(key, the schema its queryable reads (None for status: it reads nothing), service)."""
    keys = [
        (COMMAND.key(namespace, sim=SIM), SimCommand.SCHEMA, "simulator"),
        (REMAP.key(namespace, service="perception"), RemapCommand.SCHEMA, "perception"),
        (REMAP.key(namespace, service="control"), RemapCommand.SCHEMA, "control"),
    ]
    return keys + [(STATUS.wildcard(namespace, service=p.name), None, p.name) for p in PROCESSES]


def send_query(
    bus: Bus, key: str, request: MalformedRequest | None, garbage: bytes
) -> zenoh.Handler:
    payload = request.payload if request is not None else garbage
    options = {} if payload is None else {"payload": payload}
    return bus.session.get(key, timeout=15.0, **options)


def replies_of(handler: zenoh.Handler) -> list[bytes]:
    return [reply.ok.payload.to_bytes() for reply in handler if reply.ok is not None]


def test_a_fuzzed_stack_counts_every_malformed_sample_and_keeps_its_rate(stack) -> None:
    stack, settings = stack
    fuzzer = Fuzzer(seed=20260)
    samples: list[Malformed] = list(fuzzer.samples(SAMPLES - 2 * UNUSABLE))
    samples += [fuzzer.unusable(topic) for topic in (FRAME, LATENT) for _ in range(UNUSABLE)]
    random.Random(20260).shuffle(samples)
    targets = queryable_keys(settings.namespace)
    with Bus.connect(settings, "fuzz") as bus:
        clock = StateClock(bus, SIM)
        assert clock.wait_for_first(60), f"the loop never ran:\n{stack.output}"
        before = by_service(statuses(settings))
        assert set(before) == {p.name for p in PROCESSES}, before.keys()
        rate_before = clock.measure(RATE_WINDOW_S)
        assert rate_before > 5, f"the loop runs at {rate_before:.1f} Hz before any fuzz"

        publishers = {
            t.name: bus.publisher(t, delivery=Delivery.RELIABLE, sim=SIM) for t in FUZZED_TOPICS
        }
        queries: list[tuple[str, str, MalformedRequest | None, zenoh.Handler]] = []
        started = time.monotonic()
        for index, sample in enumerate(samples):
            publishers[sample.topic.name].put_raw(sample.payload, sample.encoding)
            if index % QUERY_EVERY == 0:
                key, schema, service = targets[(index // QUERY_EVERY) % len(targets)]
                request = fuzzer.request(schema) if schema else None
                garbage = sample.payload[:256]  # a status query's payload is ignored
                queries.append((key, service, request, send_query(bus, key, request, garbage)))
            time.sleep(max(0.0, started + (index + 1) * FUZZ_S / SAMPLES - time.monotonic()))
        ended = time.monotonic()
        rate_during = clock.rate(started, ended)
        rate_after = clock.measure(RATE_WINDOW_S)
        takeovers = clock.takeovers[-1] - clock.takeovers[0]

        answered = collections.Counter()
        refused = collections.defaultdict(collections.Counter)  # service -> kind -> requests
        for key, service, request, handler in queries:
            for payload in replies_of(handler):
                answered[key] += 1
                if request is None:
                    assert decode(payload, expected=ServiceStatus.SCHEMA).service == service
                    continue
                is_command = request.schema == SimCommand.SCHEMA
                reply = decode(
                    payload, expected=SimReply.SCHEMA if is_command else RemapReply.SCHEMA
                )
                assert not reply.ok, (key, request, reply)
                refused[service][request.kind] += 1
        assert answered == collections.Counter(key for key, *_ in queries), (
            "a query went unanswered"
        )

        sent = collections.defaultdict(collections.Counter)
        for sample in samples:
            sent[sample.topic.name][sample.kind] += 1
        own = collections.Counter(clock.subscription.malformed.counts)
        assert own == sent[STATE.name], "our own state subscription counted otherwise"

        deadline = time.monotonic() + 20
        while True:  # the services' queues drain; then their counts are final
            after = by_service(statuses(settings))
            if all(s.queued == 0 for s in after.values()) or time.monotonic() > deadline:
                break
            time.sleep(0.5)

    assert stack.process.poll() is None, f"slr up stopped:\n{stack.output}"
    assert {name: s.pid for name, s in after.items()} == {
        name: s.pid for name, s in before.items()
    }, "a service restarted or vanished"
    print(
        f"loop rate: {rate_before:.2f} Hz before, {rate_during:.2f} during "
        f"{SAMPLES} samples in {ended - started:.1f} s, {rate_after:.2f} after; the expert "
        f"steered {takeovers} tick(s) while we measured"
    )
    assert rate_during >= RATE_KEPT * rate_before, (rate_before, rate_during)
    assert rate_after >= RATE_KEPT * rate_before, (rate_before, rate_after)
    # the pipeline steered every tick through the fuzz: no steering came later than the
    # simulator waits for it (SLR_SIM_STEER_TIMEOUT_S), so the expert never took over
    assert takeovers == 0, f"the expert steered {takeovers} tick(s)"

    namespace = settings.namespace
    counted_topics = set()
    for name, status in after.items():
        earlier = malformed_by_topic(namespace, before[name])
        for topic, counts in malformed_by_topic(namespace, status).items():
            counts.subtract(earlier.get(topic, collections.Counter()))
            assert +counts == sent[topic], f"{name} counted {topic} samples otherwise"
            counted_topics.add(topic)
        for subscription in status.subscriptions:
            malformed = sum(subscription.malformed.values())
            total = subscription.delivered + malformed + subscription.dropped + subscription.queued
            assert subscription.received == total, (name, subscription)
        requests = collections.Counter(status.malformed_requests)
        requests.subtract(before[name].malformed_requests)
        assert +requests == refused[name], f"{name} counted garbage requests otherwise"
    assert counted_topics == {t.name for t in FUZZED_TOPICS} - {STATE.name}
    for service, kinds in sorted(refused.items()):
        if kinds:
            print(f"{service}: {sum(kinds.values())} garbage requests refused ({dict(kinds)})")
