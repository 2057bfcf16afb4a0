"""The Zenoh bus: session factory, typed publishers and subscriptions, liveliness.

Practice (docs/design.md section 2.3): client mode against explicit router endpoints, multicast
scouting off, connect timeout -1, sessions always closed. Callbacks never block on the consumer
nor call Zenoh: they only queue the sample. Live streams keep the newest `depth` valid samples
(decoded as they arrive, so garbage never pushes a valid sample out); reliable streams are
published with blocking congestion control and queue raw samples without loss. Malformed
samples are counted per kind (per subscription and per bus), logged once per kind, and dropped;
queryables hold a bounded ring of queries.
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, NamedTuple

import zenoh

from services.core.messages import ARRAY_MESSAGES, CODECS, SubscriptionStatus, codec_for, decode
from services.core.settings import Settings
from services.core.topics import ALIVE, Delivery, Topic
from services.core.wire import DecodeError

log = logging.getLogger(__name__)
RELIABLE_QUEUE_BYTES = 256 * 2**20  # a reliable subscription holds this much, then pushes back
# queries a queryable holds until its service polls; past that the oldest go unanswered (their
# senders time out), where zenoh's default FIFO would block the session's receiving thread
QUERY_QUEUE = 64


def zenoh_config(settings: Settings, mode: str | None = None) -> zenoh.Config:
    mode = mode or settings.zenoh_mode
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", json.dumps(settings.zenoh_multicast_scouting))
    if mode == "router":
        config.insert_json5("listen/endpoints", json.dumps(settings.zenoh_listen))
        config.insert_json5("connect/endpoints", json.dumps([]))
    else:
        config.insert_json5("connect/endpoints", json.dumps(settings.zenoh_connect))
        config.insert_json5("connect/timeout_ms", json.dumps(settings.zenoh_connect_timeout_ms))
        listen = settings.zenoh_listen if mode == "peer" else []
        config.insert_json5("listen/endpoints", json.dumps(listen))
    for path, value in secure_options(settings, mode).items():
        config.insert_json5(path, json.dumps(value))
    return config


def secure_options(settings: Settings, mode: str) -> dict[str, object]:
    """The Zenoh options of the secure profile (TLS, user/password, the router's access control)
    that `settings` ask for; a ValueError when they do not fit the endpoints."""
    options: dict[str, object] = {}
    tls = "transport/link/tls"
    if mode == "router":
        listen_tls = [e for e in settings.zenoh_listen if e.startswith("tls/")]
        if settings.zenoh_tls_cert is not None:
            plain = [e for e in settings.zenoh_listen if not e.startswith("tls/")]
            if plain:  # a client could reach the router past TLS
                raise ValueError(
                    f"SLR_ZENOH_TLS_CERT is set but SLR_ZENOH_LISTEN has {', '.join(plain)}: "
                    "a router with a certificate listens on tls/host:port only"
                )
            options[f"{tls}/listen_certificate"] = str(settings.zenoh_tls_cert)
            options[f"{tls}/listen_private_key"] = str(settings.zenoh_tls_key)
        elif listen_tls:
            raise ValueError(
                f"{', '.join(listen_tls)} needs the router's SLR_ZENOH_TLS_CERT and "
                "SLR_ZENOH_TLS_KEY (`slr certs DIR` makes them)"
            )
        if settings.zenoh_users_file is not None:
            options["transport/auth/usrpwd/dictionary_file"] = str(settings.zenoh_users_file)
        if settings.zenoh_access_control:
            from services.core.secure import access_control

            options["access_control"] = access_control(settings.namespace)
    elif settings.zenoh_tls_root_ca is not None:
        plain = [e for e in settings.zenoh_connect if not e.startswith("tls/")]
        if plain:
            raise ValueError(
                f"SLR_ZENOH_TLS_ROOT_CA is set but SLR_ZENOH_CONNECT has {', '.join(plain)}: "
                "connect to the router with tls/host:port"
            )
    if settings.zenoh_tls_root_ca is not None:
        options[f"{tls}/root_ca_certificate"] = str(settings.zenoh_tls_root_ca)
    if settings.zenoh_user and mode != "router":
        options["transport/auth/usrpwd/user"] = settings.zenoh_user
        options["transport/auth/usrpwd/password"] = settings.zenoh_secret()
    return options


def open_session(settings: Settings, mode: str | None = None) -> zenoh.Session:
    """Open a session; use it as a context manager so it is always closed."""
    return zenoh.open(zenoh_config(settings, mode))


class MalformedCounter:
    """Counts malformed samples per kind and logs the first of each kind. A counter with a
    `parent` (a subscription's, under its bus's) also counts into the parent, which logs."""

    def __init__(self, where: str, parent: MalformedCounter | None = None):
        self.where = where
        self.parent = parent
        self.counts: collections.Counter[str] = collections.Counter()
        self._lock = threading.Lock()

    def add(self, key: str, error: DecodeError) -> None:
        with self._lock:
            self.counts[error.kind] += 1
            first = self.counts[error.kind] == 1
        if self.parent is not None:
            self.parent.add(key, error)
        elif first:
            log.warning(
                "%s: dropped malformed sample on %s (%s); further ones of this kind "
                "are counted silently",
                self.where,
                key,
                error,
            )

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)


class SequenceGapError(RuntimeError):
    """A reliable stream skipped sequence numbers: samples were lost."""


@dataclass(frozen=True)
class Received:
    key: str
    message: Any
    encoding: str


class Publisher:
    """Publishes messages of one topic's schema, with the topic's encoding and QoS."""

    def __init__(self, publisher: zenoh.Publisher, topic: Topic):
        self._publisher = publisher
        self.topic = topic
        self.schema = topic.schema
        self.key = str(publisher.key_expr)
        # large array messages are written into one reused buffer (zenoh copies it at put): a
        # fresh megabyte payload per message costs page faults (docs/benchmarks.md, bench_wire)
        self._buffer = bytearray()
        self._buffer_lock = threading.Lock()

    def put(self, message: Any) -> None:
        schema = type(message).SCHEMA
        if schema != self.schema:
            raise TypeError(f"{self.key} carries {self.schema}, not {schema}")
        if isinstance(message, ARRAY_MESSAGES):
            with self._buffer_lock:
                self.put_raw(message.encode(self._buffer))
        else:
            self.put_raw(message.encode())

    def put_raw(self, payload: bytes | bytearray, encoding: str | None = None) -> None:
        """Publish bytes as they are (benchmarks and fault-injection tests); without an
        encoding the sample carries the publisher's."""
        if encoding is None:
            self._publisher.put(payload)
        else:
            self._publisher.put(payload, encoding=encoding)

    @property
    def has_subscribers(self) -> bool:
        return self._publisher.matching_status

    def close(self) -> None:
        self._publisher.undeclare()


class Queued(NamedTuple):
    key: str
    body: Any  # the raw payload, or the message a live ring decoded at arrival
    encoding: str
    size: int  # payload bytes
    decoded: bool


class Subscription:
    """Queues samples from a callback for a consumer that waits with a deadline.

    `Delivery.LATEST`: a ring of `depth` valid messages; older ones are overwritten (`dropped`
    counts them), so a slow consumer keeps bounded memory and sees the newest data. The callback
    decodes each sample as it arrives, so a malformed one is counted by kind and never pushes a
    valid one out of the ring (a flood of garbage on a live key cannot starve its consumer).
    `Delivery.RELIABLE`: a FIFO of raw samples that never drops, decoded in the consumer's
    thread; past RELIABLE_QUEUE_BYTES the callback waits, which pushes back on a publisher using
    blocking congestion control. With `check_sequence`, a gap in the `seq` field raises
    `SequenceGapError` from `recv`.

    The queue is our own, not zenoh's RingChannel or FifoChannel: their handler has a `recv()`
    that blocks with no timeout, and `try_recv()`, where every consumer here waits with a deadline
    (a stage between remapping requests, the simulator for lockstep steering) and would have to
    poll and sleep; a RingChannel overwrites silently, counting neither what arrived nor what it
    dropped, so `dropped` could not be kept; and a FifoChannel bounds items, not bytes.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        delivery: Delivery,
        depth: int,
        expected_schema: str | None,
        malformed: MalformedCounter,
        check_sequence: bool = False,
        decode_messages: bool = True,
        check: Callable[[Any], None] | None = None,
    ):
        self.key_expr = key_expr
        self.check = check
        self.delivery = delivery
        self.depth = depth
        self.expected_schema = expected_schema
        self.check_sequence = check_sequence
        self.decode_messages = decode_messages
        self.malformed = MalformedCounter(key_expr, parent=malformed)
        self.dropped = 0  # valid messages overwritten in a LATEST ring before the consumer came
        self.received = 0
        self.delivered = 0  # handed to the consumer (and, when decoding, valid)
        self._decode_at_arrival = delivery is Delivery.LATEST and decode_messages
        self._queue: collections.deque[Queued] = collections.deque()
        self._queued_bytes = 0
        self._cond = threading.Condition()
        self._closed = False
        self._last_seq: dict[str, int] = {}
        self._subscriber = session.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        encoding = str(sample.encoding)
        item = Queued(key, payload, encoding, len(payload), decoded=False)
        if self._decode_at_arrival:
            try:
                message = self._decode(payload, encoding)
            except DecodeError as error:
                with self._cond:
                    self.received += 1
                self.malformed.add(key, error)
                return
            item = Queued(key, message, encoding, len(payload), decoded=True)
        with self._cond:
            if self.delivery is Delivery.LATEST:
                if len(self._queue) >= self.depth:
                    self._queued_bytes -= self._queue.popleft().size
                    self.dropped += 1
            else:
                while self._queue and self._full(item.size) and not self._closed:
                    self._cond.wait(0.1)
            self.received += 1
            self._queue.append(item)
            self._queued_bytes += item.size
            self._cond.notify_all()

    def _full(self, incoming: int) -> bool:
        return self._queued_bytes + incoming > RELIABLE_QUEUE_BYTES

    def __len__(self) -> int:
        return len(self._queue)

    def _take(self, timeout: float | None) -> Queued | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while not self._queue:
                if self._closed:
                    return None
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(remaining if remaining is not None else 0.5)
            item = self._queue.popleft()
            self._queued_bytes -= item.size
            self._cond.notify_all()
            return item

    def recv(self, timeout: float | None = None) -> Received | None:
        """The next valid message, or None once `timeout` seconds pass without one."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            item = self._take(remaining)
            if item is None:
                return None
            message = item.body
            if self.decode_messages and not item.decoded:
                try:
                    message = self._decode(item.body, item.encoding)
                except DecodeError as error:
                    self.malformed.add(item.key, error)
                    continue
            self.delivered += 1
            if self.check_sequence:
                self._check_seq(message)
            return Received(item.key, message, item.encoding)

    def _decode(self, payload: bytes, encoding: str) -> Any:
        message = decode(payload, encoding, self.expected_schema)
        if self.check is not None:
            self.check(message)
        return message

    def reject(self, received: Received, error: DecodeError) -> None:
        """Count a message its consumer cannot use (a frame of a size its model does not take)
        as malformed of `error`'s kind, not as delivered: it then shows as the rest do."""
        self.delivered -= 1
        self.malformed.add(received.key, error)

    def status(self) -> SubscriptionStatus:
        """Counters and queue of this subscription; received = delivered + malformed +
        dropped + queued, once the consumer has decoded what it took."""
        with self._cond:
            queued, queued_bytes = len(self._queue), self._queued_bytes
            received, dropped, delivered = self.received, self.dropped, self.delivered
        return SubscriptionStatus(
            key_expr=self.key_expr,
            delivery=self.delivery.value,
            depth=self.depth,
            queued=queued,
            queued_bytes=queued_bytes,
            received=received,
            delivered=delivered,
            dropped=dropped,
            malformed=self.malformed.snapshot(),
        )

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_seq(self, message: Any) -> None:
        sim, seq = getattr(message, "sim", ""), message.seq
        last = self._last_seq.get(sim)
        self._last_seq[sim] = seq
        if last is None or seq == last + 1:
            return
        if seq > last:
            problem = f"jumped from {last} to {seq}: {seq - last - 1} sample(s) lost"
        else:
            problem = f"went back from {last} to {seq}"
        raise SequenceGapError(f"{self.key_expr}: sequence of {sim!r} {problem}")

    def try_recv(self) -> Received | None:
        return self.recv(timeout=0.0)

    def __iter__(self) -> Iterator[Received]:
        while not self._closed:
            received = self.recv(timeout=0.5)
            if received is not None:
                yield received

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._subscriber.undeclare()


class Bus:
    """One Zenoh session plus the slr conventions: namespace, topics, codecs, liveliness."""

    def __init__(
        self,
        session: zenoh.Session,
        settings: Settings,
        service: str = "tool",
        mode: str | None = None,
    ):
        self.session = session
        self.settings = settings
        self.mode = mode or settings.zenoh_mode  # what the session was opened as
        self.namespace = settings.namespace
        self.service = service
        self.malformed = MalformedCounter(service)  # every malformed sample, request and reply
        self.malformed_requests = MalformedCounter(f"{service} requests", parent=self.malformed)
        self._owned: list[Any] = []

    @classmethod
    def connect(cls, settings: Settings, service: str = "tool", mode: str | None = None) -> Bus:
        return cls(open_session(settings, mode), settings, service, mode)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def key(self, topic: Topic, **parts: str) -> str:
        return topic.key(self.namespace, **parts)

    def publisher(self, topic: Topic, delivery: Delivery | None = None, **parts: str) -> Publisher:
        if topic.schema is None:
            raise ValueError(f"{topic.name} is a liveliness key: it is declared, not published")
        delivery = delivery or topic.delivery
        reliable = delivery is Delivery.RELIABLE
        publisher = self.session.declare_publisher(
            self.key(topic, **parts),
            encoding=CODECS[topic.schema].encoding,
            congestion_control=(
                zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
            ),
            reliability=zenoh.Reliability.RELIABLE,
            express=topic.express,
        )
        wrapped = Publisher(publisher, topic)
        self.own(wrapped)
        return wrapped

    def subscribe(
        self,
        topic: Topic | None = None,
        *,
        key_expr: str | None = None,
        delivery: Delivery | None = None,
        depth: int | None = None,
        check_sequence: bool = False,
        decode_messages: bool = True,
        check: Callable[[Any], None] | None = None,
        **parts: str,
    ) -> Subscription:
        """Subscribe to a topic (parts not given match anything) or to a raw key expression.
        `check` raises DecodeError for a valid message the consumer cannot use: it is then
        counted and dropped as a malformed one (in a live ring, as it arrives)."""
        if key_expr is None:
            if topic is None:
                raise ValueError("subscribe needs a topic or a key expression")
            key_expr = topic.wildcard(self.namespace, **parts)
        subscription = Subscription(
            self.session,
            key_expr,
            delivery or (topic.delivery if topic else Delivery.RELIABLE),
            depth or self.settings.live_depth,
            topic.schema if topic else None,
            self.malformed,
            check_sequence=check_sequence,
            decode_messages=decode_messages,
            check=check,
        )
        self.own(subscription)
        return subscription

    def queryable(self, topic: Topic, **parts: str) -> tuple[zenoh.Queryable, str]:
        """A queryable (polled with try_recv; its ring of QUERY_QUEUE queries never blocks
        zenoh's thread) and its key."""
        key = self.key(topic, **parts)
        queryable = self.session.declare_queryable(key, zenoh.handlers.RingChannel(QUERY_QUEUE))
        self.own(queryable)
        return queryable, key

    @staticmethod
    def reply(query: zenoh.Query, key: str, message: Any) -> None:
        query.reply(key, message.encode(), encoding=codec_for(message).encoding)
        query.drop()

    def request_of(self, query: zenoh.Query, schema: str) -> Any:
        """The decoded payload of a query; DecodeError when it is missing or malformed, counted
        in `malformed_requests`."""
        try:
            if query.payload is None:
                raise DecodeError("field", f"the request needs a {schema} payload")
            return decode(query.payload.to_bytes(), expected=schema)
        except DecodeError as error:
            self.malformed_requests.add(str(query.key_expr), error)
            raise

    def ask(
        self,
        topic: Topic,
        message: Any | None,
        reply_schema: str,
        timeout_s: float = 10.0,
        **parts: str,
    ) -> list[Any]:
        """Send a request (None: a query without payload) to every queryable matching the
        topic; the decoded replies."""
        key = topic.wildcard(self.namespace, **parts)
        answers = []
        request = {}
        if message is not None:
            request = {"payload": message.encode(), "encoding": codec_for(message).encoding}
        replies = self.session.get(
            key, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE, **request
        )
        for reply in replies:
            if reply.ok is not None:
                try:
                    answers.append(decode(reply.ok.payload.to_bytes(), expected=reply_schema))
                except DecodeError as error:
                    self.malformed.add(str(reply.ok.key_expr), error)
        return answers

    @property
    def subscriptions(self) -> list[Subscription]:
        return [s for s in list(self._owned) if isinstance(s, Subscription) and not s.closed]

    @property
    def declared(self) -> int:
        """Publishers, subscriptions, queryables, tokens and helpers the bus holds."""
        return len(self._owned)

    def own(self, resource: Any) -> None:
        """Close `resource` (it has `close()` or `undeclare()`) with the bus, before anything
        declared earlier."""
        self._owned.append(resource)

    def release(self, resource: Any) -> None:
        """Close a resource the bus owns before the bus closes (one a service declares and
        drops again, such as the dashboard's subscriptions, would otherwise pile up)."""
        with contextlib.suppress(ValueError):
            self._owned.remove(resource)
        resource.close() if hasattr(resource, "close") else resource.undeclare()

    def declare_alive(self, service: str | None = None) -> zenoh.LivelinessToken:
        """The liveliness token `slr health` and the other services look for; a service's health
        beacon comes with `services.runtime.service.announce`."""
        key = ALIVE.key(
            self.namespace, service=service or self.service, instance=self.settings.instance
        )
        token = self.session.liveliness().declare_token(key)
        self.own(token)
        return token

    def alive(self, timeout_s: float = 1.0, **parts: str) -> list[dict[str, str]]:
        """Services whose liveliness tokens are visible now (only `service`/`instance` if given)."""
        found: set[tuple[str, str]] = set()
        for reply in self.session.liveliness().get(
            ALIVE.wildcard(self.namespace, **parts), timeout=timeout_s
        ):
            if reply.ok is not None:
                token = ALIVE.match(self.namespace, str(reply.ok.key_expr))
                if token:
                    found.add((token["service"], token["instance"]))
        return [{"service": s, "instance": i} for s, i in sorted(found)]

    def close(self) -> None:
        for owned in reversed(self._owned):
            # already released with the session: nothing left to free
            with contextlib.suppress(Exception):
                owned.close() if hasattr(owned, "close") else owned.undeclare()
        self._owned.clear()
        if not self.session.is_closed():
            self.session.close()


WAIT_REPORT_EVERY_S = 10.0


class BusOpening:
    """A session opening in a thread of its own. A client waits for its router without end
    inside `zenoh.open` (connect timeout -1), where no signal or deadline reaches it; from a
    thread, the caller can say what it waits for, serve what needs no bus, or give up."""

    def __init__(self, settings: Settings, service: str = "tool", mode: str | None = None):
        self.settings, self.service, self.mode = settings, service, mode
        self._opened = threading.Event()
        self._bus: Bus | None = None
        self._error: Exception | None = None
        threading.Thread(target=self._open, name=f"{service}-bus", daemon=True).start()

    @property
    def endpoints(self) -> str:
        return ", ".join(self.settings.zenoh_connect)

    def _open(self) -> None:
        try:
            self._bus = Bus.connect(self.settings, self.service, self.mode)
        except Exception as err:  # zenoh's own error type, raised in the caller's thread
            self._error = err
        finally:
            self._opened.set()

    @property
    def bus(self) -> Bus | None:
        """The bus if it is open by now; None while it opens or when opening failed."""
        return self._bus

    def wait(self, timeout_s: float | None = None) -> Bus | None:
        """The bus once open (None while `timeout_s` passes first); the open's error, raised."""
        self._opened.wait(timeout_s)
        if self._error is not None:
            raise self._error
        return self._bus


def connect_waiting(
    settings: Settings,
    service: str = "tool",
    mode: str | None = None,
    say=log.info,
    stop: threading.Event | None = None,
) -> Bus | None:
    """Open a session, saying at once and every 10 s until the router answers which endpoints
    it waits for; None when `stop` is set first. A router's own session opens without waiting."""
    if (mode or settings.zenoh_mode) == "router":
        return Bus.connect(settings, service, mode)
    opening = BusOpening(settings, service, mode)
    started = time.monotonic()
    next_report = started + WAIT_REPORT_EVERY_S
    say(f"waiting for the Zenoh router at {opening.endpoints}")
    while (bus := opening.wait(0.2)) is None:
        if stop is not None and stop.is_set():
            return None
        if time.monotonic() >= next_report:
            waited = time.monotonic() - started
            login = (
                f"; if it runs, it may refuse {settings.zenoh_user!r}"
                if settings.zenoh_user
                else ""
            )
            say(
                f"still waiting for the Zenoh router at {opening.endpoints} ({waited:.0f} s{login})"
            )
            next_report += WAIT_REPORT_EVERY_S
    say(f"connected to the Zenoh router at {opening.endpoints}")
    return bus
