"""What every command group shares: the two consoles, failing with an exit code and one
line, settings from the environment, a tool's bus session. May import core only."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterable, Iterator
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console, RenderableType

from services.core.settings import Settings

if TYPE_CHECKING:
    from services.core.bus import Bus
    from services.models.cluster import RayCluster

console = Console(highlight=False)
errors = Console(stderr=True, highlight=False)


def print_all(parts: Iterable[RenderableType]) -> None:
    """A renderer's table and lines, each on its own."""
    for part in parts:
        console.print(part)


def fail(message: str, code: int = 1) -> typer.Exit:
    errors.print(f"[bold red]error:[/] {message}")
    return typer.Exit(code)


@contextlib.contextmanager
def spec_errors() -> Iterator[None]:
    """Bad input in building a spec leaves the command with exit code 2 and one clear line."""
    from pydantic import ValidationError

    from services.core.collect_spec import validation_message

    try:
        yield
    except ValidationError as err:
        raise fail(validation_message(err), 2) from None
    except ValueError as err:
        raise fail(str(err), 2) from None


def tool_bus(settings: Settings, name: str, stop: threading.Event | None = None) -> Bus:
    """A command's bus session, saying on stderr which router it waits for until it answers;
    Ctrl-C while it waits leaves with 130."""
    from services.core.bus import connect_waiting

    def say(line: str) -> None:
        errors.print(f"{name}: {line}")

    bus = connect_waiting(settings, name, say=say, stop=stop)
    if bus is None:
        raise typer.Exit(130)
    return bus


def load_settings() -> Settings:
    try:
        return Settings()
    except Exception as err:  # pydantic ValidationError: say which SLR_ variable is wrong
        raise fail(f"bad settings (SLR_* environment): {err}", 2) from None


ClusterOption = Annotated[
    str | None,
    typer.Option(help="a Ray cluster's HOST:PORT to run the work on (env SLR_CLUSTER)"),
]


def connected_cluster(address: str | None) -> RayCluster | None:
    """The Ray cluster at `address` (else SLR_CLUSTER's, else none), connected: a cluster that
    is not there stops the command before any work."""
    from services.models.cluster import ClusterError, RayCluster

    address = address or load_settings().cluster
    if not address:
        return None
    cluster = RayCluster(address)
    try:
        cluster.connect()
    except ClusterError as err:
        raise fail(str(err), 2) from None
    return cluster
