"""Commands that run and watch the stack: up, health, certs, tap, soak, remap."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from services.cli import render
from services.cli.common import console, errors, fail, load_settings, print_all, tool_bus


def up(
    services: Annotated[
        str | None,
        typer.Option(help="comma-separated services to run (default: all); the router always runs"),
    ] = None,
    secure: Annotated[
        Path | None,
        typer.Option(
            help="a `slr certs` folder: TLS, one user per service, the router's access control"
        ),
    ] = None,
) -> None:
    """Run the router and every service on this machine until Ctrl-C."""
    from services.core.secure import CertSet, CertSetError
    from services.runtime.process import shutdown_event
    from services.stack.launcher import StartupError, Supervisor
    from services.stack.processes import by_name

    settings = load_settings()
    try:
        certs = CertSet(secure.expanduser().resolve()).check() if secure else None
        specs = by_name([s.strip() for s in services.split(",")] if services else None)
        supervisor = Supervisor(
            settings, specs, lambda line: print(line, flush=True), shutdown_event(), certs
        )
    except (ValueError, StartupError, CertSetError) as err:
        raise fail(str(err), 2) from None
    started = time.monotonic()
    try:
        supervisor.start()
    except StartupError as err:
        supervisor.shutdown()
        raise fail(f"{err}\nstopped the other services.") from None
    console.print(render.running_stack(supervisor, settings, time.monotonic() - started))
    as_viewer = f"set -a; . {certs.env_file('viewer')}; set +a; " if certs else ""
    console.print(
        f"namespace [bold]{settings.namespace}[/]; watch it with "
        f"`{as_viewer}slr tap '{settings.namespace}/**'`; Ctrl-C stops everything."
    )
    dead = supervisor.watch()
    if dead is not None:
        errors.print(f"[bold red]{dead.spec.name} died:[/] {dead.why()}")
    took = supervisor.shutdown()
    console.print(f"stopped {len(supervisor.children)} process(es) in {took:.1f} s")
    if dead is not None:
        raise typer.Exit(1)


def health(
    service: Annotated[str, typer.Argument(help="a service of `slr up`, e.g. perception")],
    timeout: Annotated[float, typer.Option(help="seconds to wait for the bus")] = 3.0,
    verbose: Annotated[
        bool,
        typer.Option(
            "--verbose", "-v", help="also every service's malformed counts, queues and drops"
        ),
    ] = False,
) -> None:
    """Exit 0 when SERVICE runs on this host and is on the bus (analysis: and answers HTTP)."""
    from services.stack.health import check, describe_status, statuses

    settings = load_settings()
    try:
        report = check(settings, service, timeout)
    except ValueError as err:
        raise fail(str(err), 2) from None
    print(report.reason, flush=True)
    if verbose and report.healthy:
        for status in statuses(settings, timeout):
            print("\n".join(describe_status(status)), flush=True)
    if not report.healthy:
        raise typer.Exit(1)


def certs(
    directory: Annotated[Path, typer.Argument(help="folder for the set (made if missing)")],
    host: Annotated[
        list[str] | None,
        typer.Option(help="another name or IP the router is reached by (repeatable)"),
    ] = None,
    port: Annotated[
        int,
        typer.Option(help="the router's port: in the env files, and `slr up --secure`'s", min=1),
    ] = 7447,
    force: Annotated[bool, typer.Option(help="replace an existing set")] = False,
) -> None:
    """Make the secure bus profile's files: a CA, the router's certificate (localhost,
    127.0.0.1, router and each --host), one password per service and for `viewer`, the
    router's user dictionary, and an env file per process."""
    from services.core.secure import CertSet, CertSetError, write_cert_set

    try:
        written = write_cert_set(directory, host or [], force=force, port=port)
    except CertSetError as err:
        raise fail(str(err), 2) from None
    certs = CertSet(directory.expanduser().resolve())
    print(f"wrote {len(written)} files to {certs.root}:")  # plain: paths must not be wrapped
    for path in written:
        print(f"  {path.stat().st_mode & 0o777:04o}  {path.relative_to(certs.root)}")
    print(
        f"`slr up --secure {certs.root}` runs the stack with them; outside tools log in as "
        f"viewer with {certs.viewer_config} or {certs.env_file('viewer')}",
        flush=True,
    )


def tap(
    key_expr: Annotated[
        str | None,
        typer.Argument(help="Zenoh key expression (default: every key under the namespace)"),
    ] = None,
    count: Annotated[int | None, typer.Option(help="exit after this many samples")] = None,
    timeout: Annotated[float | None, typer.Option(help="exit after this many seconds")] = None,
) -> None:
    """Print every slr message on matching keys; arrays by shape, dtype, min and max."""
    from services.runtime.process import shutdown_event
    from services.stack.tap import describe

    settings = load_settings()
    key_expr = key_expr or f"{settings.namespace}/**"
    stop = shutdown_event()
    seen = malformed = 0
    deadline = None if timeout is None else time.monotonic() + timeout
    with tool_bus(settings, "tap", stop) as bus:
        subscription = bus.subscribe(key_expr=key_expr, decode_messages=False)
        errors.print(f"tapping {key_expr} via {', '.join(settings.zenoh_connect)}")
        while not stop.is_set() and (count is None or seen < count):
            if deadline is not None and time.monotonic() > deadline:
                break
            received = subscription.recv(timeout=0.2)
            if received is None:
                continue
            ok, line = describe(received.key, received.message, received.encoding)
            seen += 1
            malformed += not ok
            print(line, flush=True)
    errors.print(f"{seen} sample(s), {malformed} malformed")


def soak(
    minutes: Annotated[float, typer.Option(help="how long the loop runs, after it starts")] = 10.0,
    interval_s: Annotated[
        float, typer.Option("--interval-s", help="seconds between samples")
    ] = 60.0,
    json_file: Annotated[
        Path | None, typer.Option("--json", help="also write the samples and verdict here")
    ] = None,
) -> None:
    """Run the closed-loop stack and watch each process for leaks; exit 1 when one grows."""
    import json

    from services.runtime.process import shutdown_event
    from services.stack.launcher import StartupError
    from services.stack.soak import SoakSample
    from services.stack.soak import soak as run_soak

    def show(sample: SoakSample) -> None:
        console.print(render.soak_sample(sample))
        sys.stdout.flush()  # each sample as it comes, also into a pipe

    settings = load_settings()
    stop = shutdown_event()
    errors.print(f"soak: {minutes:g} min of the closed loop, a sample every {interval_s:g} s")
    try:
        result = run_soak(settings, minutes, interval_s, show, stop)
    except ValueError as err:
        raise fail(str(err), 2) from None
    except StartupError as err:
        raise fail(str(err)) from None
    if json_file is not None:
        json_file.parent.mkdir(parents=True, exist_ok=True)
        json_file.write_text(json.dumps(result.to_json(), indent=2))
    if not result.checks:
        raise fail("stopped before the soak had two samples: no verdict")
    print_all(render.soak_verdict(result.checks))
    if not all(check.ok for check in result.checks):
        raise typer.Exit(1)


def remap(
    name: Annotated[str, typer.Argument(help="remapping table the live pipeline switches to")],
) -> None:
    """Switch the running perception and control to the models trained for a table."""
    from services.core.messages import RemapCommand, RemapReply
    from services.core.topics import REMAP

    settings = load_settings()
    with tool_bus(settings, "remap") as bus:
        replies = bus.ask(REMAP, RemapCommand(name=name), RemapReply.SCHEMA, timeout_s=10)
    if not replies:
        login = settings.zenoh_user
        refused = login is not None and login not in REMAP.queriers
        askers = " or ".join(map(repr, REMAP.queriers))
        why = f"; on the secure bus only {askers} may ask, not {login!r}" if refused else ""
        raise fail(f"no perception or control service answered (is `slr up` running?){why}")
    for reply in replies:
        state = "switched to" if reply.ok else "kept"
        console.print(
            f"{reply.service}: {state} {reply.model}"
            + (f" ({reply.message})" if reply.message else "")
        )
    if not all(r.ok for r in replies):
        raise typer.Exit(1)
