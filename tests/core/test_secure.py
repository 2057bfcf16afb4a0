"""The secure bus profile: the certificate set, the access control built from the registry, the
settings that turn it on, and a real TLS router with users and access control on 127.0.0.1."""

from __future__ import annotations

import contextlib
import dataclasses
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from pydantic import SecretStr, ValidationError

from services.core.bus import Bus, zenoh_config
from services.core.messages import DriveState, Frame, SimCommand, SimReply, Steering
from services.core.secure import (
    SERVICE_USERS,
    USERS,
    VIEWER,
    CertSet,
    CertSetError,
    access_control,
    is_every_service,
    own_key,
    publishers,
    scope,
    write_cert_set,
)
from services.core.settings import Settings
from services.core.topics import COMMAND, FRAME, STATE, STEERING, TOPICS, Delivery, Topic
from services.stack.launcher import stop_process
from tests.conftest import REPO, bus_env, secure_settings, slr_in_process

SIM = "sec"


# --- the certificate set --------------------------------------------------------------------------


def test_a_set_has_a_ca_that_signed_the_router_for_its_hosts_and_one_password_per_user(tmp_path):
    written = write_cert_set(tmp_path / "certs", hosts=["10.1.2.3", "slr.lab"])
    certs = CertSet(tmp_path / "certs").check()
    assert sorted(written) == sorted(certs.files())
    ca = x509.load_pem_x509_certificate(certs.ca.read_bytes())
    router = x509.load_pem_x509_certificate(certs.router_cert.read_bytes())
    router.verify_directly_issued_by(ca)
    names = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    hosts = {str(n.value) for n in names}
    assert {"localhost", "127.0.0.1", "router", "10.1.2.3", "slr.lab"} == hosts
    dictionary = dict(line.split(":", 1) for line in certs.users_file.read_text().splitlines())
    assert set(dictionary) == set(USERS)
    for user in USERS:
        assert certs.password_file(user).read_text().strip() == dictionary[user]
    assert len(set(dictionary.values())) == len(USERS)
    for path in (certs.router_key, certs.users_file, certs.viewer_config):
        assert path.stat().st_mode & 0o777 == 0o600, path
    for user in USERS:
        assert certs.password_file(user).stat().st_mode & 0o777 == 0o600


def test_a_set_holds_the_api_token_and_names_it_and_its_port_in_the_env_files(tmp_path):
    write_cert_set(tmp_path, port=17447)
    certs = CertSet(tmp_path).check()
    token = certs.api_token_file.read_text().strip()
    assert len(token) >= 32 and certs.api_token_file.stat().st_mode & 0o777 == 0o600
    assert Settings(**certs.client_settings("analysis", "tls/localhost:17447")).api_token
    for user in USERS:
        env = certs.env_file(user).read_text()
        assert "SLR_ZENOH_CONNECT=tls/localhost:17447" in env, user
        names = f"SLR_API_TOKEN_FILE={certs.api_token_file}" in env
        assert names == (user == "analysis") and token not in env, user
    assert certs.router_listen == "tls/127.0.0.1:17447"


def test_an_existing_set_is_replaced_only_with_force(tmp_path):
    write_cert_set(tmp_path)
    before = CertSet(tmp_path).password_file("control").read_text()
    with pytest.raises(CertSetError, match="--force"):
        write_cert_set(tmp_path)
    assert CertSet(tmp_path).password_file("control").read_text() == before
    write_cert_set(tmp_path, force=True)
    assert CertSet(tmp_path).password_file("control").read_text() != before


def test_an_incomplete_set_or_a_bad_host_is_named(tmp_path):
    write_cert_set(tmp_path)
    CertSet(tmp_path).password_file("perception").unlink()
    with pytest.raises(CertSetError, match="passwords/perception"):
        CertSet(tmp_path).check()
    with pytest.raises(CertSetError, match="neither an IP address nor a host name"):
        write_cert_set(tmp_path / "other", hosts=["bad host"])


def test_slr_certs_writes_a_set_and_refuses_to_overwrite_it(tmp_path):
    first = slr_in_process("certs", str(tmp_path / "set"), "--host", "10.9.8.7")
    assert first.exit_code == 0, first.output
    certs = CertSet(tmp_path / "set").check()
    assert f"0600  {certs.router_key.name}" in first.stdout
    assert f"0644  {certs.ca.name}" in first.stdout
    again = slr_in_process("certs", str(tmp_path / "set"))
    assert again.exit_code == 2 and "--force" in again.stderr


# --- the access control, from the registry -------------------------------------------------------


def rule_keys(config: dict, rule_id: str) -> list[str]:
    found = [r for r in config["rules"] if r["id"] == rule_id]
    return found[0]["key_exprs"] if found else []


def test_each_stream_may_be_put_only_by_the_publisher_the_registry_names():
    config = access_control("slr")
    streams = [t for t in TOPICS.values() if t.schema and not t.is_queryable]
    assert streams
    for topic in streams:
        for user in SERVICE_USERS:
            allowed = topic.wildcard("slr") in rule_keys(config, f"{user}:put")
            assert allowed == (user in publishers(topic)), (topic.name, user)
    assert rule_keys(config, "control:put") == [STEERING.wildcard("slr")]
    everyone = next(p for p in config["policies"] if p["id"] == "everyone")
    assert set(everyone["subjects"]) == set(USERS)  # viewer: only what everyone may
    assert not [p for p in config["policies"] if VIEWER in p["subjects"] and p is not everyone]


def test_a_new_every_service_queryable_maps_to_each_users_own_chunk():
    status = Topic(
        "status",
        "status/{service}/{instance}",
        "slr.SimReply/1",
        rate_hz=None,
        delivery=Delivery.RELIABLE,
        servers=SERVICE_USERS,
        queriers=USERS,
        reply="slr.SimReply/1",
    )
    config = access_control("lab", [*TOPICS.values(), status])
    for user in SERVICE_USERS:
        assert f"lab/status/{user}/*" in rule_keys(config, f"{user}:queryables"), user
    assert rule_keys(config, "everyone:query-every-service") == ["lab/status/**"]
    assert "lab/status/**" in rule_keys(config, "analysis:query")


def test_a_publisher_that_is_no_service_is_refused():
    with pytest.raises(ValueError, match="radar"):
        Topic(
            "x",
            "x/{sim}",
            "slr.Steering/1",
            rate_hz=None,
            delivery=Delivery.LATEST,
            publishers=("radar",),
        )
    for topic in TOPICS.values():  # the registry itself names only services
        assert set(publishers(topic)) <= set(SERVICE_USERS)


def test_the_rules_follow_the_registrys_fields():
    moved = {
        **TOPICS,
        STEERING.name: dataclasses.replace(STEERING, publishers=("perception",)),
        COMMAND.name: dataclasses.replace(COMMAND, queriers=("analysis", "control")),
    }
    config = access_control("slr", moved.values())
    assert STEERING.wildcard("slr") in rule_keys(config, "perception:put")
    assert rule_keys(config, "control:put") == []  # control publishes nothing else
    assert scope(COMMAND, "slr") in rule_keys(config, "control:query")
    assert rule_keys(access_control("slr"), "control:query") == []  # the registry's: analysis


# --- settings ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"zenoh_password": SecretStr("x")}, "needs its user"),
        ({"zenoh_user": "control"}, "needs a password"),
        ({"zenoh_tls_root_ca": Path("/no/such/ca.pem")}, "no file at /no/such/ca.pem"),
        ({"zenoh_access_control": True}, "SLR_ZENOH_USERS_FILE"),
    ],
)
def test_bad_security_settings_are_refused_with_a_reason(fields, message):
    with pytest.raises(ValidationError, match=message):
        Settings(**fields)


def test_password_and_file_together_and_a_lone_key_are_refused(cert_set: CertSet):
    with pytest.raises(ValidationError, match="not both"):
        Settings(
            zenoh_user="control",
            zenoh_password=SecretStr("x"),
            zenoh_password_file=cert_set.password_file("control"),
        )
    with pytest.raises(ValidationError, match="go together"):
        Settings(zenoh_tls_cert=cert_set.router_cert)


def test_a_secure_router_or_client_on_a_plain_endpoint_is_refused(cert_set: CertSet):
    router = Settings(
        zenoh_listen=["tcp/127.0.0.1:7447"],
        zenoh_tls_cert=cert_set.router_cert,
        zenoh_tls_key=cert_set.router_key,
    )
    with pytest.raises(ValueError, match="listens on tls/host:port only"):
        zenoh_config(router, "router")
    with pytest.raises(ValueError, match="needs the router's SLR_ZENOH_TLS_CERT"):
        zenoh_config(Settings(zenoh_listen=["tls/127.0.0.1:7447"]), "router")
    client = Settings(zenoh_connect=["tcp/127.0.0.1:7447"], zenoh_tls_root_ca=cert_set.ca)
    with pytest.raises(ValueError, match="connect to the router with tls/host:port"):
        zenoh_config(client)


def test_a_password_given_as_a_value_reaches_a_child_process():
    settings = Settings(zenoh_user="analysis", zenoh_password=SecretStr("s3cret"))
    assert settings.model_dump(mode="json")["zenoh_password"] != "s3cret"  # masked
    assert Settings(**settings.dump_for_child()).zenoh_secret() == "s3cret"


# --- a real secure router ------------------------------------------------------------------------

QUICK = {"zenoh_connect_timeout_ms": 1500}


def refused(settings: Settings) -> bool:
    try:
        Bus.connect(settings, "pytest").close()
    except zenoh.ZError:
        return True
    return False


@pytest.mark.bus
def test_only_a_known_user_with_its_password_over_tls_joins(secure_router, cert_set):
    tcp = secure_router.replace("tls/", "tcp/")
    assert not refused(secure_settings(cert_set, secure_router, VIEWER, **QUICK))
    anonymous = Settings(
        zenoh_connect=[secure_router], zenoh_tls_root_ca=cert_set.ca, instance="pytest", **QUICK
    )
    assert refused(anonymous)
    wrong = secure_settings(cert_set, secure_router, VIEWER, **QUICK).model_copy(
        update={"zenoh_password_file": None, "zenoh_password": SecretStr("not-the-password")}
    )
    assert refused(wrong)
    plain = Settings(zenoh_connect=[tcp], zenoh_user=VIEWER, zenoh_password=SecretStr("x"), **QUICK)
    assert refused(plain)


def received_seqs(subscription, until_seq: int, timeout_s: float = 15.0) -> list[int]:
    """The seqs that arrive until `until_seq` does, and for half a second after it."""
    seqs: list[int] = []
    deadline = time.monotonic() + timeout_s
    while until_seq not in seqs and time.monotonic() < deadline:
        got = subscription.recv(timeout=0.2)
        if got is not None:
            seqs.append(got.message.seq)
    while (got := subscription.recv(timeout=0.5)) is not None:
        seqs.append(got.message.seq)
    return seqs


@pytest.fixture
def login(secure_router: str, cert_set: CertSet) -> Iterator[Callable[[str], Bus]]:
    """`login(user)`: a bus on the secure router as `user`, closed after the test."""
    with contextlib.ExitStack() as opened:

        def connect(user: str) -> Bus:
            settings = secure_settings(cert_set, secure_router, user)
            return opened.enter_context(Bus.connect(settings, user))

        yield connect


@pytest.mark.bus
def test_only_control_puts_steering(login):
    sim, perception, viewer, control = map(login, ("simulator", "perception", VIEWER, "control"))
    steering = sim.subscribe(STEERING, delivery=Delivery.RELIABLE, sim=SIM)
    writers = {
        1: perception.publisher(STEERING, sim=SIM),
        2: viewer.publisher(STEERING, sim=SIM),
        3: control.publisher(STEERING, sim=SIM),
    }
    deadline = time.monotonic() + 10  # every writer knows of the subscription: no put is lost
    while not all(p.has_subscribers for p in writers.values()) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert control_reaches(steering, writers[3])  # the route through the router is up
    for seq, publisher in writers.items():
        publisher.put(Steering(sim=SIM, seq=seq, steer=0.5, model="pytest"))
    assert received_seqs(steering, until_seq=3) == [3]


def control_reaches(subscription, publisher, timeout_s: float = 15.0) -> bool:
    """Whether a probe (seq 0) put again and again arrives within `timeout_s`; the probes
    still on their way are drained."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        publisher.put(Steering(sim=SIM, seq=0, steer=0.0, model="pytest"))
        if subscription.recv(timeout=0.2) is not None:
            while subscription.recv(timeout=0.5) is not None:
                pass
            return True
    return False


def alive_within(bus: Bus, wanted: set[str], timeout_s: float = 10.0) -> set[str]:
    """The services alive once `wanted` are (the router declares its token just after it
    listens), or what is alive at the deadline."""
    deadline = time.monotonic() + timeout_s
    while True:
        seen = {t["service"] for t in bus.alive(timeout_s=0.5)}
        if wanted <= seen or time.monotonic() > deadline:
            return seen
        time.sleep(0.1)


@pytest.mark.bus
def test_tokens_and_queryables_only_under_ones_own_name(login):
    sim, impostor, analysis, viewer = map(login, ("simulator", "perception", "analysis", VIEWER))
    for service_bus in (sim, impostor, analysis):
        service_bus.declare_alive()
    viewer.declare_alive("control")  # a viewer posing as the pipeline
    command = COMMAND.key("slr", sim=SIM)
    answer = SimReply(ok=True, message="the simulator").encode()
    fake = SimReply(ok=True, message="an impostor").encode()
    for service_bus, reply in ((sim, answer), (impostor, fake)):
        service_bus.own(
            service_bus.session.declare_queryable(
                command, lambda query, reply=reply: query.reply(command, reply)
            )
        )
    services = {"router", "simulator", "perception", "analysis"}
    seen = alive_within(analysis, services)
    assert services <= seen and "control" not in seen
    assert "simulator" in alive_within(viewer, {"simulator"})
    asked = SimCommand(action="status")
    replies = analysis.ask(COMMAND, asked, SimReply.SCHEMA, timeout_s=1.5, sim=SIM)
    assert [r.message for r in replies] == ["the simulator"]
    assert viewer.ask(COMMAND, asked, SimReply.SCHEMA, timeout_s=1.5, sim=SIM) == []


def start_simulator(endpoint: str, cert_set: CertSet) -> subprocess.Popen:
    env = bus_env(
        endpoint,
        **cert_set.client_env("simulator", endpoint),
        SLR_SIM_ID=SIM,
        SLR_SIM_TOWN="Town02",
        SLR_SIM_CLOSED_LOOP="true",
        SLR_SIM_RATE_HZ="0",
        SLR_SIM_STEER_TIMEOUT_S="0.5",
        SLR_SIM_DRIVER_WAIT_S="0",
    )
    return subprocess.Popen(
        [sys.executable, "-m", "services.simulator"],
        env=env,
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


@pytest.mark.bus
@pytest.mark.slow
def test_a_viewer_sees_frames_but_only_controls_steering_moves_the_car(
    secure_router, cert_set, login
):
    process = start_simulator(secure_router, cert_set)
    try:
        viewer, perception, control = map(login, (VIEWER, "perception", "control"))
        frames = viewer.subscribe(FRAME, depth=1, sim=SIM)
        states = viewer.subscribe(STATE, delivery=Delivery.RELIABLE, sim=SIM)
        drivers = {
            "viewer": viewer.publisher(STEERING, sim=SIM),
            "perception": perception.publisher(STEERING, sim=SIM),
            "control": control.publisher(STEERING, sim=SIM),
        }
        ticks: dict[str, list[tuple[str, float, float]]] = {}
        for who, steer in (("viewer", 0.9), ("perception", -0.9), ("control", 0.25)):
            for _ in range(3):  # each answers three frames, hard over
                frame = next_message(frames, Frame, timeout_s=60)
                drivers[who].put(Steering(sim=SIM, seq=frame.seq, steer=steer, model=who))
                state = next_message(states, DriveState)
                while state.seq != frame.seq + 1:
                    state = next_message(states, DriveState)
                # what the expert would apply at this frame, and what the car applied
                ticks.setdefault(who, []).append(
                    (state.driver, frame.steer_applied, state.steer_applied)
                )
    finally:
        stop_process(process)
    assert [(d, applied) for d, _, applied in ticks["control"]] == [("bus", 0.25)] * 3
    for who in ("viewer", "perception"):
        for driver, expert, applied in ticks[who]:
            assert driver == "expert" and applied == pytest.approx(expert), (who, ticks[who])


def next_message(subscription, kind: type, timeout_s: float = 10.0):
    received = subscription.recv(timeout=timeout_s)
    assert received is not None, f"no {kind.__name__} within {timeout_s} s"
    return received.message


def test_the_readme_names_every_file_of_a_set_and_what_the_api_token_guards():
    readme = (REPO / "README.md").read_text()
    section = readme[readme.index("## Running the bus securely") :]
    certs = CertSet(Path("certs"))
    for path in certs.files():
        name = path.relative_to(certs.root).as_posix()
        for user in USERS:  # one row stands for every user's file
            name = name.replace(f"passwords/{user}", "passwords/USER")
            name = name.replace(f"env/{user}.env", "env/USER.env")
        assert f"`{name}`" in section, name
    assert "Bearer $(cat certs/api-token)" in section and "--port" in section


def test_the_readme_table_shows_what_each_user_may_put_and_declare():
    readme = (REPO / "README.md").read_text()
    section = readme[readme.index("## Running the bus securely") :]
    config = access_control("slr")
    for user in USERS:
        row = next(line for line in section.splitlines() if line.startswith(f"| `{user}` |"))
        # what every service declares the text below the table covers
        shared = {own_key(t, "slr", user) for t in TOPICS.values() if is_every_service(t)}
        for kind in ("put", "queryables"):
            for key in set(rule_keys(config, f"{user}:{kind}")) - shared:
                assert f"`{key}`" in row, (user, key)
        if not rule_keys(config, f"{user}:put"):
            assert "| nothing |" in row, row
