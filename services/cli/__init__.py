"""The `slr` command line."""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console
from rich.table import Table

from services.core.settings import Settings

app = typer.Typer(
    help="slr: which semantic labels does a driving policy need? (Zenoh pipeline + studies)",
    no_args_is_help=True,
    add_completion=False,
)
T = TypeVar("T")
console = Console(highlight=False)
errors = Console(stderr=True, highlight=False)


def fail(message: str, code: int = 1) -> typer.Exit:
    errors.print(f"[bold red]error:[/] {message}")
    return typer.Exit(code)


@contextlib.contextmanager
def spec_errors() -> Iterator[None]:
    """Bad input in building a spec leaves the command with exit code 2 and one clear line."""
    from pydantic import ValidationError

    from services.core.schemas import validation_message

    try:
        yield
    except ValidationError as err:
        raise fail(validation_message(err), 2) from None
    except ValueError as err:
        raise fail(str(err), 2) from None


def tool_bus(settings: Settings, name: str, stop=None):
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


@app.command()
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
    table = Table(title=f"slr is running ({time.monotonic() - started:.1f} s to start)")
    for column in ("service", "pid", "module", "where"):
        table.add_column(column)
    for child in supervisor.children:
        where = (
            ", ".join(supervisor.listen)
            if child.spec.name == "router"
            else f"http://{settings.api_host}:{settings.api_port} (OpenAPI at /docs)"
            if child.spec.name == "analysis"
            else f"client of {supervisor.connect}"
        )
        table.add_row(child.spec.name, str(child.pid), child.spec.module, where)
    console.print(table)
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


@app.command()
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


@app.command()
def certs(
    directory: Annotated[Path, typer.Argument(help="folder for the set (made if missing)")],
    host: Annotated[
        list[str] | None,
        typer.Option(help="another name or IP the router is reached by (repeatable)"),
    ] = None,
    port: Annotated[int, typer.Option(help="the router's port in the env files", min=1)] = 7447,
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


@app.command()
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


@app.command()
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
    from services.stack.soak import soak as run_soak

    def show(sample) -> None:
        table = Table(
            title=f"{sample.elapsed_s / 60:.1f} min: loop {sample.rate_hz:.2f} Hz",
            title_justify="left",
        )
        for column in ("process", "pid", "RSS MiB", "fds", "threads", "queued", "dropped"):
            table.add_column(column, justify="left" if column == "process" else "right")
        for p in sample.processes:
            table.add_row(
                p.process,
                str(p.pid),
                f"{p.rss_bytes / 2**20:.1f}",
                str(p.open_fds),
                str(p.threads),
                "-" if p.queued is None else str(p.queued),
                "-" if p.dropped is None else str(p.dropped),
            )
        console.print(table)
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
    for check in result.checks:
        console.print(("" if check.ok else "[bold red]") + check.describe())
    failed = [c for c in result.checks if not c.ok]
    console.print(
        "verdict: ok" if not failed else f"[bold red]verdict: FAILED[/] ({len(failed)} checks)"
    )
    if failed:
        raise typer.Exit(1)


class ProgressLines:
    """Progress as timestamped lines on stderr, for a log rather than a terminal (a redirect,
    nohup, a container's log), where a live bar would show nothing until the work ends: a
    line when a stage's text is new, at least `every_s` seconds apart otherwise (two workers'
    stages take turns in the text), and the final state. It takes the calls a rich `Progress`
    takes here."""

    def __init__(self, console: Console, every_s: float = 30.0, least_s: float = 1.0):
        self.console, self.every_s, self.least_s = console, every_s, least_s
        self.description, self.completed, self.total = "", 0.0, None
        self.shown, self.shown_text, self.seen = -float("inf"), None, set()

    def add_task(self, description: str, total: float | None = None) -> int:
        self.description, self.total = description, total
        self.show(force=True)
        return 0

    def update(
        self,
        task: int,
        *,
        completed: float | None = None,
        total: float | None = None,
        description: str | None = None,
    ) -> None:
        self.completed = self.completed if completed is None else completed
        self.total = self.total if total is None else total
        self.description = self.description if description is None else description
        self.show()

    def show(self, force: bool = False) -> None:
        """`force`: the first and the last line, left out when the line before says the same."""
        done = f"{self.completed:g}" + ("" if self.total is None else f"/{self.total:g}")
        percent = f" {100 * self.completed / self.total:3.0f}%" if self.total else ""
        text = f"{self.description}{percent} ({done})"
        since = time.monotonic() - self.shown
        new = self.description not in self.seen
        due = since >= self.every_s or (new and since >= self.least_s)
        if (force and text != self.shown_text) or (due and not force):
            line = f"{time.strftime('%H:%M:%S')} {text}"
            self.console.print(line, markup=False, soft_wrap=True)  # whole, for grep
            self.shown, self.shown_text = time.monotonic(), text
            self.seen.add(self.description)


@contextlib.contextmanager
def progress_bar(description: str, total: float | None) -> Iterator[tuple[Any, Any]]:
    """A bar on stderr and its task; the task's description is the bar's text, so a stage's
    message shows as the work goes (`bar.update(task, description=...)`). Without a
    terminal the bar is timestamped lines (`ProgressLines`)."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )
    from rich.table import Column

    if not errors.is_terminal:
        lines = ProgressLines(errors)
        task = lines.add_task(description, total=total)
        yield lines, task
        lines.show(force=True)
        return
    with Progress(
        # a long stage text folds onto a second line rather than pushing the bar out
        TextColumn("{task.description}", table_column=Column(ratio=1, overflow="fold")),
        BarColumn(bar_width=20),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=errors,
        transient=False,
    ) as bar:
        yield bar, bar.add_task(description, total=total)


def preset_dataset(preset: str, seed: int, data_dir: Path) -> Path:
    """The preset's simulated data (from the dataset cache once simulated), under a bar."""
    from services.studies.data import preset_data

    return with_percent_bar("simulating", lambda p: preset_data(preset, seed, data_dir, p))


def with_percent_bar(description: str, work: Callable[[Callable[[float, str], None]], T]) -> T:
    """Run `work(progress)` under a 0..100 % bar; `progress(fraction, message)` moves it."""
    with progress_bar(description, 100) as (bar, task):
        return work(
            lambda p, m: bar.update(
                task, completed=round(p * 100), description=f"{description}: {m}"
            )
        )


@app.command()
def simulate(
    frames: Annotated[
        int, typer.Option(help="frames to write (Town01 frames with --split)")
    ] = 1000,
    seed: Annotated[int, typer.Option(help="seed: same seed, same dataset")] = 0,
    town: Annotated[str, typer.Option(help="Town01, Town02 or procedural:<seed>")] = "Town01",
    weather: Annotated[str, typer.Option(help="weather ids or names, e.g. 1,3,6,8")] = "1",
    out: Annotated[Path, typer.Option(help="HDF5 file to write")] = Path("dataset.h5"),
    preview: Annotated[Path | None, typer.Option(help="also write a Fig. 1 style PNG")] = None,
    noise: Annotated[float, typer.Option(help="fraction of episodes with steering noise")] = 0.2,
    episode_frames: Annotated[int, typer.Option(help="frames per episode")] = 200,
    size: Annotated[str, typer.Option(help="camera WIDTHxHEIGHT, 200x88 .. 800x600")] = "200x88",
    speed: Annotated[float, typer.Option(help="ego speed, m/s")] = 6.0,
    paint: Annotated[
        str, typer.Option(help="road paint: carla08 (double solid centre line) or carla09")
    ] = "carla08",
    camera: Annotated[
        str, typer.Option(help="corl2017 (CIL's crop), pinhole, or auto: corl2017 at 200x88")
    ] = "auto",
    split: Annotated[
        str | None,
        typer.Option(help="corl2017: Town01 train/val (training weathers) + Town02 test"),
    ] = None,
    test_frames: Annotated[
        int | None, typer.Option(help="with --split corl2017: Town02 frames (default frames/4)")
    ] = None,
) -> None:
    """Drive episodes in the embedded simulator and write them to an HDF5 dataset."""
    from services.core.datasets import DatasetError
    from services.core.schemas import CollectSpec
    from services.simulator.collect import corl2017_specs, write_dataset

    common = dict(
        noise=noise,
        episode_frames=episode_frames,
        size=size,
        speed_mps=speed,
        paint=paint,
        camera=camera,
    )
    with spec_errors():
        if split is None:
            specs = [CollectSpec(frames=frames, seed=seed, town=town, weather=weather, **common)]
        elif split == "corl2017":
            specs = corl2017_specs(frames, test_frames or max(1, frames // 4), seed, **common)
        else:
            raise ValueError(f"unknown --split {split!r}; known: corl2017")
    started = time.monotonic()
    try:
        with progress_bar("simulating", sum(s.frames for s in specs)) as (bar, task):
            results = write_dataset(
                specs,
                out,
                source="slr simulate",
                split_rule=split or "",
                progress=lambda done, _total: bar.update(task, completed=done),
                snapshot_every=max(1, specs[0].frames // 3) if preview else 0,
            )
    except (FileNotFoundError, DatasetError) as err:
        raise fail(str(err), 2) from None
    took = time.monotonic() - started
    frames_done = sum(r.frames for r in results)
    console.print(
        f"wrote {frames_done} frames ({sum(r.episodes for r in results)} episodes, "
        f"{sum(r.noisy_episodes for r in results)} with noise) to {out} in "
        f"{took:.1f} s ({frames_done / took:.0f} frames/s)"
    )
    if preview:
        from services.simulator.preview import write_preview

        first = results[0]
        write_preview(
            preview, first.world.renderer, first.snapshots, title=f"{specs[0].town}, seed {seed}"
        )
        console.print(f"preview: {preview}")


@app.command("record")
def record_command(
    frames: Annotated[int, typer.Option(help="frames to record")] = 1000,
    out: Annotated[Path, typer.Option(help="HDF5 file to write")] = Path("recording.h5"),
    sim: Annotated[str | None, typer.Option(help="simulator id (default SLR_SIM_ID)")] = None,
    collect: Annotated[
        bool, typer.Option(help="ask the simulator for collection episodes (else: live stream)")
    ] = False,
    seed: Annotated[int | None, typer.Option(help="with --collect: episode seed")] = None,
    town: Annotated[str | None, typer.Option(help="with --collect: town")] = None,
    weather: Annotated[str | None, typer.Option(help="with --collect: weathers")] = None,
    noise: Annotated[float | None, typer.Option(help="with --collect: noisy fraction")] = None,
    episode_frames: Annotated[int | None, typer.Option(help="with --collect")] = None,
    size: Annotated[str | None, typer.Option(help="with --collect: WIDTHxHEIGHT")] = None,
    paint: Annotated[str | None, typer.Option(help="with --collect: carla08 | carla09")] = None,
    camera: Annotated[
        str | None, typer.Option(help="with --collect: corl2017 | pinhole | auto")
    ] = None,
    timeout: Annotated[float, typer.Option(help="seconds to wait for a frame")] = 30.0,
) -> None:
    """Record frames from a running simulator over the bus; a sequence gap is an error."""
    from services.runtime.process import shutdown_event
    from services.simulator.record import RecordError, record

    settings = load_settings()
    sim = sim or settings.sim_id
    options = dict(
        seed=seed,
        town=town,
        weathers=weather,
        noise=noise,
        episode_frames=episode_frames,
        size=size,
        paint=paint,
        camera=camera,
    )
    chosen = {k: v for k, v in options.items() if v is not None}
    if chosen and not collect:
        raise fail(
            "--seed/--town/--weather/--noise/--episode-frames/--size/--paint/--camera need "
            "--collect",
            2,
        )
    spec = None
    if collect:
        from services.core.schemas import CollectSpec

        with spec_errors():
            spec = CollectSpec(frames=frames, **chosen)
    stop = shutdown_event()
    try:
        with (
            tool_bus(settings, "recorder", stop) as bus,
            progress_bar(f"recording {sim}", frames) as (bar, task),
        ):
            result = record(
                bus,
                sim,
                frames,
                out,
                collect_spec=spec,
                timeout_s=timeout,
                stop=stop,
                progress=lambda n: bar.update(task, completed=n),
            )
    except RecordError as err:
        raise fail(str(err)) from None
    start = f" from seq {result.first_seq}" if result.first_seq is not None else ""
    console.print(f"recorded {result.frames} frames{start} to {out}")


@app.command("import")
def import_command(
    kind: Annotated[str, typer.Argument(help="cil | collector | lyft")],
    source: Annotated[Path, typer.Argument(help="file or folder to convert")],
    out: Annotated[Path, typer.Option(help="HDF5 file to write")] = Path("imported.h5"),
    size: Annotated[str | None, typer.Option(help="resize to WIDTHxHEIGHT, e.g. 200x88")] = None,
) -> None:
    """Convert real CARLA data (CoRL2017 HDF5, data-collector episodes, Lyft) to a dataset."""
    from services.core.importers import FORMATS, ImportFailed, import_dataset
    from services.core.schemas import parse_size

    if kind not in FORMATS:
        raise fail(f"unknown format {kind!r}; known: {', '.join(FORMATS)}", 2)
    try:
        target = parse_size(size) if size else None
        with progress_bar(f"importing {kind}", None) as (bar, task):
            count = import_dataset(
                kind, source, out, target, progress=lambda n: bar.update(task, completed=n)
            )
    except (ImportFailed, ValueError) as err:
        raise fail(str(err), 2) from None
    console.print(f"imported {count} frames from {source} to {out}")


@app.command()
def fidelity(
    a: Annotated[Path, typer.Argument(help="a dataset (HDF5): simulated, recorded or imported")],
    b: Annotated[Path, typer.Argument(help="the dataset to compare it with")],
    out: Annotated[
        Path, typer.Option(help="folder for fidelity.json, fidelity.md, fidelity.png")
    ] = Path("fidelity"),
    size: Annotated[
        str | None, typer.Option(help="common frame WIDTHxHEIGHT (default: the smaller)")
    ] = None,
    mask_rows_below: Annotated[
        int | None, typer.Option(help="leave out rows N.. of the common frame (an ego hood)")
    ] = None,
    mask_hood: Annotated[
        bool, typer.Option(help="leave out None/Vehicles pixels joined to the bottom edge")
    ] = False,
) -> None:
    """Compare the label statistics of two datasets of any size and source."""
    from services.core.datasets import DatasetError
    from services.core.schemas import parse_size
    from services.studies.fidelity import FidelityError, label_rows
    from services.studies.fidelity import fidelity as compare_fidelity

    for path in (a, b):
        if not path.is_file():
            raise fail(f"no dataset at {path}", 2)
    try:
        common = parse_size(size) if size else None
        with progress_bar("reading labels", None) as (bar, task):
            result = compare_fidelity(
                a,
                b,
                out,
                size=common,
                mask_rows_below=mask_rows_below,
                mask_hood=mask_hood,
                progress=lambda done, total: bar.update(task, completed=done, total=total),
            )
    except (DatasetError, FidelityError, ValueError) as err:
        raise fail(str(err), 2) from None
    first, second = result["datasets"]
    frame = result["common_frame"]
    table = Table(
        title=f"A {first['name']} vs B {second['name']}: common frame "
        f"{frame['width']}x{frame['height']}, JS divergence "
        f"{result['js_divergence']['overall']:.4f}"
    )
    for column in ("label", "share A", "share B", "B - A", "in frames A", "in frames B"):
        table.add_column(column, justify="left" if column == "label" else "right")
    for row in label_rows(result):
        table.add_row(*row)
    console.print(table)
    if frame["note"]:
        console.print(f"note: {frame['note']}")
    bands = ", ".join(f"{band['js']:.3f}" for band in result["js_divergence"]["bands"])
    console.print(f"JS divergence by band, top to bottom: {bands}")
    console.print(
        "RoadLines per Roads pixel, lower half: "
        + " vs ".join(f"{d['road_lines_per_road_lower_half']:.4f}" for d in (first, second))
    )
    console.print(f"wrote {out / 'fidelity.md'}, fidelity.json and fidelity.png")


@app.command("train")
def train_command(
    kind: Annotated[
        str, typer.Argument(help="steering-rgb | steering-semantic | perception | control")
    ],
    data: Annotated[Path, typer.Option(help="dataset (HDF5) with train/val splits")] = Path(
        "dataset.h5"
    ),
    remapping: Annotated[str, typer.Option(help="label table: identity or paper")] = "identity",
    epochs: Annotated[int, typer.Option()] = 10,
    batch_size: Annotated[int, typer.Option()] = 32,
    lr: Annotated[float, typer.Option()] = 1e-3,
    patience: Annotated[int, typer.Option(help="epochs without improvement before stopping")] = 3,
    seed: Annotated[int, typer.Option()] = 0,
    max_train: Annotated[int | None, typer.Option(help="cap on training frames")] = None,
    device: Annotated[str, typer.Option(help="auto (cuda when present), cpu or cuda")] = "auto",
    out: Annotated[Path | None, typer.Option(help="checkpoint path (default: model store)")] = None,
    perception: Annotated[
        Path | None, typer.Option(help="control: perception checkpoint (default: model store)")
    ] = None,
    commands: Annotated[
        bool | None,
        typer.Option(
            "--commands/--no-commands",
            help="steer with the CoRL2017 command as an input (default: on for control only)",
        ),
    ] = None,
    dagger: Annotated[
        int,
        typer.Option(
            help="control: DAgger rounds after the first training (the pipeline drives Town01, "
            "the expert labels what it visits)",
            min=0,
        ),
    ] = 0,
    dagger_frames: Annotated[
        int, typer.Option(help="control: states recorded per DAgger round", min=1)
    ] = 1500,
) -> None:
    """Train a model; the best weights are saved as a checkpoint with config and provenance."""
    from services.core.datasets import DatasetError
    from services.core.labels import BUILTIN_TABLES
    from services.models.checkpoint import KINDS, CheckpointError, load_checkpoint
    from services.models.store import ModelStore
    from services.models.train import TrainConfig, train

    if kind not in KINDS:
        raise fail(f"unknown model kind {kind!r}; known: {', '.join(KINDS)}", 2)
    if dagger and kind != "control":
        raise fail("--dagger trains the control module: `slr train control --dagger N`", 2)
    table = BUILTIN_TABLES.get(remapping)
    if table is None:
        raise fail(f"unknown remapping {remapping!r}; known: {', '.join(BUILTIN_TABLES)}", 2)
    settings = load_settings()
    store = ModelStore.default(settings.data_dir, settings.shipped_models)
    target = out or store.path(kind, remapping)
    try:
        config = TrainConfig(
            epochs=epochs,
            batch_size=batch_size,
            lr=lr,
            patience=patience,
            seed=seed,
            device=device,
            max_train=max_train,
            commands=kind == "control" if commands is None else commands,
        )
        encoder = None
        if kind == "control":
            encoder = (
                load_checkpoint(perception) if perception else store.load("perception", remapping)
            )
        with progress_bar(f"training {kind}", epochs) as (bar, task):

            def on_progress(epoch: int, step: int, info: dict) -> None:
                bar.update(
                    task,
                    completed=epoch + step / info["steps"],
                    description=f"training {kind} (epoch {epoch + 1}, loss {info['loss']:.4f})",
                )

            if dagger:
                checkpoint = train_with_dagger(
                    data, encoder, target, config, dagger, dagger_frames, seed, bar, task
                )
                console.print(dagger_table(checkpoint.provenance["dagger"]))
                console.print(
                    f"saved {target} (round {checkpoint.provenance['dagger']['kept_round']})"
                )
                return
            checkpoint, history = train(kind, data, target, config, table, encoder, on_progress)
    except (DatasetError, CheckpointError, ValueError) as err:
        raise fail(str(err), 2) from None
    metrics = {k: v for k, v in checkpoint.metrics.items() if k != "iou"}
    console.print(
        f"saved {target} (best epoch {history.best_epoch + 1} of "
        f"{len(history.val_loss)}, {history.samples_per_s:.0f} samples/s)"
    )
    for key, value in metrics.items():
        console.print(f"  {key}: {value:.5g}" if isinstance(value, float) else f"  {key}: {value}")


def train_with_dagger(data, perception, target, config, rounds, frames, seed, bar, task):
    """`slr train control --dagger ROUNDS`: the bar counts rounds (training, driving)."""
    from services.driving.dagger import DaggerConfig, dagger

    bar.update(task, total=rounds + 1, completed=0, description="DAgger round 0: training")

    def on_event(kind: str, info: dict) -> None:
        if kind == "train":
            bar.update(task, description=f"DAgger round {info['round']}: training")
        elif kind == "drive":
            bar.update(
                task, completed=info["round"], description=f"DAgger round {info['round']}: driving"
            )

    checkpoint, _ = dagger(
        data,
        perception,
        target,
        DaggerConfig(rounds=rounds, frames_per_round=frames, seed=seed),
        config,
        on_event=on_event,
    )
    bar.update(task, completed=rounds + 1)
    return checkpoint


def dagger_table(record: dict) -> Table:
    """Per round: states added, frames trained on, validation MSE, how that control drove."""
    table = Table(title=f"DAgger: kept round {record['kept_round']}")
    for column in (
        "round",
        "states added",
        "trained on",
        "val MSE",
        "time in lane",
        "departures/km",
    ):
        table.add_column(column)
    for r in record["rounds"]:
        drive = r["drive"]
        table.add_row(
            str(r["round"]),
            str(r["frames"]),
            str(r["train_frames"]),
            f"{r['val_loss']:.2e}",
            f"{drive['time_in_lane']:.1%}",
            f"{drive['lane_departures'] / max(drive['distance_km'], 1e-9):.1f}",
        )
    return table


@app.command()
def drive(
    km: Annotated[float, typer.Option(help="distance for each driver")] = 1.0,
    town: Annotated[str, typer.Option(help="town (CoRL2017 tests on Town02)")] = "Town02",
    weather: Annotated[str, typer.Option(help="weather id or name")] = "4",
    remapping: Annotated[str, typer.Option(help="label table of the models")] = "paper",
    seed: Annotated[int, typer.Option()] = 0,
    speed: Annotated[float, typer.Option(help="m/s")] = 6.0,
    policy: Annotated[
        str,
        typer.Option(
            help="pipeline (perception and control over Zenoh) or steering-semantic (Fig. 2's "
            "CNN on the simulator's true maps, in this process)"
        ),
    ] = "pipeline",
) -> None:
    """Closed loop: the learned pipeline over Zenoh (or the semantic CNN on true maps) drives,
    then the expert; both measured."""
    from services.driving.closed_loop import SemanticPolicy
    from services.driving.drive import DriveSpec, drive_expert, drive_in_process, drive_learned
    from services.models.checkpoint import CheckpointError
    from services.models.store import ModelStore
    from services.runtime.process import shutdown_event
    from services.simulator.weather import weather_by
    from services.stack.launcher import StartupError

    settings = load_settings()
    try:
        spec = DriveSpec(
            km=km,
            town=town,
            weather=weather_by(weather).id,
            seed=seed,
            speed_mps=speed,
            remapping=remapping,
        )
    except ValueError as err:
        raise fail(str(err), 2) from None
    if policy not in ("pipeline", "steering-semantic"):
        raise fail(f"unknown policy {policy!r}; known: pipeline, steering-semantic", 2)
    stop = shutdown_event()
    log_lines: list[str] = []
    try:
        if policy == "steering-semantic":
            store = ModelStore.default(settings.data_dir, settings.shipped_models)
            semantic = SemanticPolicy(store.load("steering-semantic", remapping))
            learned = drive_in_process(spec, semantic)
        else:
            with progress_bar("learned pipeline driving", round(km * 1000)) as (bar, task):
                learned = drive_learned(
                    spec,
                    settings,
                    log_lines.append,
                    progress=lambda d: bar.update(task, completed=min(d * 1000, km * 1000)),
                    stop=stop,
                )
    except StartupError as err:
        raise fail(str(err)) from None
    except CheckpointError as err:
        raise fail(str(err), 2) from None
    expert = drive_expert(spec)
    table = Table(title=f"{km:g} km on {town}, weather {spec.weather}, remapping {remapping}")
    learned_column = "learned (over Zenoh)" if policy == "pipeline" else "semantic CNN (true maps)"
    for column in ("metric", learned_column, "expert"):
        table.add_column(column)
    for key in learned:

        def show(value):
            return (
                "-"
                if value is None
                else (f"{value:.3f}" if isinstance(value, float) else str(value))
            )

        table.add_row(key, show(learned[key]), show(expert.get(key)))
    console.print(table)


DEFAULT_POLICIES = ["expert", "steering-semantic:identity", "pipeline:paper", "pipeline:identity"]


@app.command()
def benchmark(
    policy: Annotated[
        list[str] | None,
        typer.Option(
            help="expert, steering-semantic:<remapping> or pipeline:<remapping> (repeatable; "
            "default: expert, the semantic CNN on true maps, the pipeline of paper and identity)"
        ),
    ] = None,
    models: Annotated[
        list[Path] | None,
        typer.Option(
            help="a model folder, one per training seed (repeatable; default: the model store)"
        ),
    ] = None,
    routes: Annotated[int, typer.Option(help="routes per weather", min=1)] = 25,
    distance: Annotated[float, typer.Option(help="metres per route")] = 300.0,
    town: Annotated[str, typer.Option(help="town (CoRL2017 tests on Town02)")] = "Town02",
    weather: Annotated[str, typer.Option(help="weather ids or names")] = "4,14",
    seed: Annotated[int, typer.Option(help="route seed: same seed, same routes")] = 0,
    workers: Annotated[int, typer.Option(help="processes driving routes", min=1)] = 2,
    out: Annotated[Path, typer.Option(help="folder for benchmark.json, .md and .png")] = Path(
        "benchmark"
    ),
) -> None:
    """CoRL2017-style benchmark: every policy drives the same seeded routes closed loop."""
    from services.driving.benchmark import BenchmarkSpec, run_benchmark, write_report
    from services.models.checkpoint import CheckpointError
    from services.models.store import SHIPPED
    from services.simulator.town import check_town_name
    from services.simulator.weather import weather_by

    settings = load_settings()
    try:
        check_town_name(town)
        weathers = tuple(weather_by(w.strip()).id for w in weather.split(",") if w.strip())
        spec = BenchmarkSpec(routes, distance, town, weathers, seed)
    except ValueError as err:
        raise fail(str(err), 2) from None
    if models:
        missing = [str(m) for m in models if not m.is_dir()]
        if missing:
            raise fail(f"no such model folder: {', '.join(missing)}", 2)
        roots = [[m] for m in models]
    else:
        store = [settings.data_dir / "models", *([SHIPPED] if settings.shipped_models else [])]
        roots = [store]
    names = policy or DEFAULT_POLICIES
    with progress_bar("benchmark", None) as (bar, task):
        try:
            result = run_benchmark(
                spec,
                names,
                roots,
                workers,
                lambda done, total: bar.update(task, completed=done, total=total),
            )
        except (CheckpointError, ValueError) as err:
            raise fail(str(err), 2) from None
    paths = write_report(result, out)
    console.print(paths["markdown"].read_text())
    console.print(f"wrote {', '.join(str(p) for p in paths.values())}")


@app.command()
def remap(
    name: Annotated[str, typer.Argument(help="remapping table the live pipeline switches to")],
) -> None:
    """Switch the running perception and control to the models trained for a table."""
    from services.core.schemas import RemapCommand, RemapReply
    from services.core.topics import REMAP

    settings = load_settings()
    with tool_bus(settings, "remap") as bus:
        replies = bus.ask(REMAP, RemapCommand(name=name), RemapReply.SCHEMA, timeout_s=10)
    if not replies:
        from services.core.secure import OPERATOR

        login = settings.zenoh_user
        refused = login is not None and login != OPERATOR
        why = f"; on the secure bus only {OPERATOR!r} may ask, not {login!r}" if refused else ""
        raise fail(f"no perception or control service answered (is `slr up` running?){why}")
    for reply in replies:
        state = "switched to" if reply.ok else "kept"
        console.print(
            f"{reply.service}: {state} {reply.model}"
            + (f" ({reply.message})" if reply.message else "")
        )
    if not all(r.ok for r in replies):
        raise typer.Exit(1)


PresetOption = Annotated[str, typer.Option(help="smoke, default or paper")]
SeedOption = Annotated[int, typer.Option(help="data seed and first training seed")]
SeedsOption = Annotated[int | None, typer.Option(help="training seeds (default: the preset's)")]
STUDY_KINDS = {
    "label-removal": ("label_removal", "zero"),
    "camouflage": ("label_removal", "camouflage"),
    "gradcam": ("gradcam", "zero"),
    "retrain": ("retrain", "zero"),
    "retrain-camouflage": ("retrain", "camouflage"),
}


@app.command()
def study(
    kind: Annotated[
        str,
        typer.Argument(help="label-removal | camouflage | gradcam | retrain | retrain-camouflage"),
    ],
    preset: PresetOption = "smoke",
    data: Annotated[
        Path | None, typer.Option(help="dataset (default: simulate the preset)")
    ] = None,
    out: Annotated[Path, typer.Option(help="folder for result.json and figure.png")] = Path(
        "study"
    ),
    seed: SeedOption = 0,
    seeds: SeedsOption = None,
    split: Annotated[str, typer.Option(help="frames measured on: test or val")] = "test",
) -> None:
    """Run one sensitivity study in this process (models from the cache, trained when
    missing); prints what it will train, then the labels ranked with their 95% intervals."""
    import json

    from services.core.datasets import require_split
    from services.models.cache import ModelCache
    from services.studies.dead import DEAD_MODEL, dead_line, seeds_named
    from services.studies.requests import StudyRequest
    from services.studies.studies import run_study, study_jobs

    if kind not in STUDY_KINDS:
        raise fail(f"unknown study {kind!r}; known: {', '.join(STUDY_KINDS)}", 2)
    if data is not None and not data.exists():
        raise fail(f"no dataset at {data}", 2)
    study_kind, perturbation = STUDY_KINDS[kind]
    with spec_errors():
        request = StudyRequest(
            kind=study_kind,
            perturbation=perturbation,
            preset=preset,
            seed=seed,
            seeds=seeds,
            split=split,
        )
        if data is not None:  # refused before anything trains
            require_split(data, request.split)
    settings = load_settings()
    data = data or preset_dataset(request.preset, request.seed, settings.data_dir)
    cost = ModelCache.default(settings.data_dir).cost(study_jobs(request, data))
    console.print(f"{kind}: {cost.describe()}")
    result = with_percent_bar(
        kind, lambda progress: run_study(request, data, out, progress, settings.data_dir, cost)
    )
    (out / "result.json").write_text(json.dumps(result, indent=2, default=str))
    value, spec = ("share", ".1%") if request.kind == "gradcam" else ("increase", "+.3e")
    retrain = request.kind == "retrain"
    table = Table(
        title=f"{kind}, preset {preset}, seeds {result['seeds']}, {result['split']} split "
        f"({result['trained']} models trained)"
    )
    columns = ["rank (95% range)", "label", value, "95% interval", "important"]
    for column in columns + (["folded into", "label-removal rank", "dead"] if retrain else []):
        table.add_column(column)
    for row in result["labels"]:
        lo, hi = row[f"{value}_ci"]
        table.add_row(
            f"{row['rank']} ({row['rank_range'][0]}-{row['rank_range'][1]})",
            row["label"],
            f"{row[value]:{spec}}",
            f"[{lo:{spec}}, {hi:{spec}}]",
            "yes" if row["important"] else "no",
            *(
                [
                    row["folded_into"],
                    str(row["removal_rank"]),
                    seeds_named(row["dead_seeds"]),
                ]
                if retrain
                else []
            ),
        )
    console.print(table)
    if line := dead_line(result["dead_seeds"]):
        console.print(line)
    if retrain and any(row["dead_seeds"] for row in result["labels"]):
        console.print(f"dead: {DEAD_MODEL}")
    if retrain:
        agreement = result["rank_agreement"]
        console.print(
            f"Kendall's tau, retrain vs label removal ranks: {agreement['kendall_tau']:.2f}; "
            f"disagree: {', '.join(agreement['disagree']) or 'none'} ({agreement['rule']})"
        )
    console.print(f"figure: {out / 'figure.png'}")


@app.command()
def compare(
    remapping: Annotated[
        str, typer.Option(help="label table to compare with all labels")
    ] = "paper",
    preset: PresetOption = "smoke",
    seeds: Annotated[
        int | None, typer.Option(help="training seeds to average (default: the preset's)")
    ] = None,
    data: Annotated[Path | None, typer.Option(help="CoRL2017-split dataset")] = None,
    out: Annotated[Path, typer.Option(help="folder for result.json and figure.png")] = Path(
        "comparison"
    ),
    loss_weights: Annotated[
        str,
        typer.Option(
            help="importance: add the remapped perception trained with label removal's "
            "importance as its per-class loss weights"
        ),
    ] = "uniform",
) -> None:
    """Table II in this process: all labels vs a remapping, control MSE and the closed loop."""
    import json

    from services.core.datasets import require_split
    from services.core.labels import BUILTIN_TABLES
    from services.studies.comparisons import run_comparison
    from services.studies.requests import ComparisonRequest

    table_ = BUILTIN_TABLES.get(remapping)
    if table_ is None:
        raise fail(f"unknown remapping {remapping!r}; known: {', '.join(BUILTIN_TABLES)}", 2)
    if data is not None and not data.exists():
        raise fail(f"no dataset at {data}", 2)
    with spec_errors():
        request = ComparisonRequest(
            remapping=remapping, preset=preset, seeds=seeds, loss_weights=loss_weights
        )
        if data is not None:  # Table II measures on the test split: refused before training
            require_split(data, "test")
    settings = load_settings()
    result = with_percent_bar(
        "Table II",
        lambda progress: run_comparison(request, table_, data, out, progress, settings.data_dir),
    )
    (out / "result.json").write_text(json.dumps(result, indent=2, default=str))
    table = Table(title=f"Table II: all labels vs {remapping} ({preset}, seeds {result['seeds']})")
    for column in ("model", "train MSE", "val MSE", "test MSE", "mIoU", "in lane", "IoU"):
        table.add_column(column)
    for row in result["rows"]:
        table.add_row(
            row["model"],
            *(f"{row[k] * 1e3:.2f}e-3" for k in ("train_mse", "val_mse", "test_mse")),
            f"{row['miou']:.2f}",
            f"{row['closed_loop']['time_in_lane']:.0%}",
            " ".join(f"{k} {v:.2f}" for k, v in row["iou"].items() if v is not None),
        )
    console.print(table)
    for d in result["differences"]:
        console.print(
            f"{d['metric']}: remapped - all labels {d['difference']:+.3g}: {d['verdict']}"
        )
    for d in result.get("differences_importance", []):
        console.print(
            f"{d['metric']}: importance-weighted - remapped {d['difference']:+.3g}: {d['verdict']}"
        )
    console.print(f"figure: {out / 'figure.png'}")


@app.command()
def search(
    preset: PresetOption = "smoke",
    data: Annotated[
        Path | None, typer.Option(help="CoRL2017-split dataset (default: simulate the preset)")
    ] = None,
    out: Annotated[Path, typer.Option(help="folder for result.json, figure.png, tables/")] = Path(
        "search"
    ),
    seed: SeedOption = 0,
    seeds: SeedsOption = None,
    tolerance: Annotated[
        float, typer.Option(help="how much higher than all labels' the chosen val MSE may be")
    ] = 0.05,
    top_k: Annotated[
        int | None, typer.Option(help="merges trained per step (default: the preset's)")
    ] = None,
    drive: Annotated[
        bool, typer.Option(help="drive all labels, the chosen table and the paper's on Town02")
    ] = True,
    save: Annotated[
        str | None,
        typer.Option(help="save the chosen table as a remapping of this name (analysis store)"),
    ] = None,
) -> None:
    """The smallest label set that still drives: greedy merges from 13 labels down to 2, each
    scored by the retrained semantic steering CNN. Prints what it will train first; writes
    every step's table to tables/ (ready for PUT /remappings/{name})."""
    import json

    from services.analysis.store import Store
    from services.core.datasets import require_split
    from services.core.labels import BUILTIN_TABLES, TABLE_NAME_PATTERN, RemappingTable
    from services.models.cache import ModelCache
    from services.studies.dead import DEAD_MODEL, seeds_named
    from services.studies.requests import SearchRequest
    from services.studies.search import run_search, search_cost

    if data is not None and not data.exists():
        raise fail(f"no dataset at {data}", 2)
    if save is not None and not TABLE_NAME_PATTERN.match(save):
        raise fail(f"--save {save!r}: a table name is 1-64 letters, digits, '_', '-' or '.'", 2)
    if save in BUILTIN_TABLES:  # refused now, not after hours of search
        raise fail(f"--save {save!r}: {', '.join(BUILTIN_TABLES)} are built in and fixed", 2)
    with spec_errors():
        request = SearchRequest(
            preset=preset, seed=seed, seeds=seeds, tolerance=tolerance, top_k=top_k, drive=drive
        )
        if data is not None:  # refused before anything trains
            require_split(data, "test")
    settings = load_settings()
    data = data or preset_dataset(request.preset, request.seed, settings.data_dir)
    cost = search_cost(request, data, ModelCache.default(settings.data_dir))
    console.print(f"search: {cost}")
    result = with_percent_bar(
        "search",
        lambda progress: run_search(request, data, out, progress, settings.data_dir, cost),
    )
    (out / "result.json").write_text(json.dumps(result, indent=2, default=str))
    (out / "tables").mkdir(exist_ok=True)
    table = Table(
        title=f"greedy label merges, preset {preset}, seeds {result['seeds']} "
        f"({result['trained']} models trained)"
    )
    columns = ("classes", "merged", "val MSE", "test MSE (95%)", "vs all labels (95%)", "dead")
    for column in columns:
        table.add_column(column)
    for step in [*result["steps"], result["paper"]]:
        merged = " into ".join(step["merge"]) if step["merge"] else step["name"]
        lo, hi = step["test_increase_ci"] or (0.0, 0.0)
        mark = (
            " (chosen)" if step in result["steps"] and step["classes"] == result["chosen"] else ""
        )
        table.add_row(
            f"{step['classes']}{mark}",
            merged,
            f"{step['val_mse']:.3e}",
            f"{step['test_mse']:.3e} [{step['test_mse_ci'][0]:.2e}, {step['test_mse_ci'][1]:.2e}]",
            f"{step['test_increase']:+.2e} [{lo:+.2e}, {hi:+.2e}]",
            seeds_named(step["dead_seeds"]),
        )
        if step in result["steps"]:
            path = out / "tables" / f"{step['classes']}_classes.json"
            path.write_text(json.dumps({"mapping": step["mapping"]}, indent=1))
    console.print(table)
    if any(step["dead_seeds"] for step in [*result["steps"], result["paper"]]):
        console.print(f"dead: {DEAD_MODEL}")
    chosen = next(s for s in result["steps"] if s["classes"] == result["chosen"])
    console.print(f"{result['rule']}: {', '.join(chosen['targets'])}")
    for drive_row in result.get("closed_loop", []):
        console.print(
            f"closed loop, {drive_row['table']} ({drive_row['classes']} classes): "
            f"{drive_row['time_in_lane']:.1%} in lane, {drive_row['departures_per_km']:.1f} "
            f"departures and {drive_row['offroad_per_km']:.1f} off-road per km over "
            f"{drive_row['distance_km']:.2f} km"
        )
    if save is not None:
        store = Store(settings.data_dir / "analysis.sqlite")
        store.put_table(RemappingTable.from_mapping(save, chosen["mapping"]))
        store.close()
        console.print(f"saved the chosen table as remapping {save!r}")
    console.print(f"figure: {out / 'figure.png'}; every step's table: {out / 'tables'}")


@app.command("reproduce")
def reproduce_command(
    preset: Annotated[str, typer.Option(help="smoke (about 6 min), default, paper")] = "smoke",
    out: Annotated[Path, typer.Option(help="folder for report.md, results.json, figures")] = Path(
        "reproduction"
    ),
    seed: SeedOption = 0,
    seeds: Annotated[
        int | None, typer.Option(help="training seeds (default: the preset's)", min=1, max=10)
    ] = None,
) -> None:
    """The whole paper: data, models, Grad-CAM, label removal, camouflage, Table II, closed loop,
    over several training seeds with 95% intervals."""
    from services.studies.presets import PRESETS
    from services.studies.reproduce import reproduce

    if preset not in PRESETS:
        raise fail(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}", 2)
    data_dir = load_settings().data_dir
    results = with_percent_bar(
        f"reproducing ({preset})",
        lambda progress: reproduce(preset, out, data_dir, seed, seeds, progress),
    )
    console.print(
        f"wrote {out / 'report.md'} and {out / 'results.json'} in "
        f"{results['timings_s']['total']:.0f} s"
    )


models_app = typer.Typer(help="The model cache: every model a study or comparison trained.")
app.add_typer(models_app, name="models")


@models_app.command("ls")
def models_ls() -> None:
    """List the cached models, newest first."""
    from services.models.cache import ModelCache

    table = Table(title="cached models")
    for column in ("id", "kind", "labels", "seed", "dataset", "val loss", "created"):
        table.add_column(column, overflow="fold")  # whole ids, to copy into `slr models rm`
    for entry in ModelCache.default(load_settings().data_dir).entries():
        val = entry.metrics.get("val_loss")
        table.add_row(
            entry.id,
            entry.kind,
            entry.labels,
            str(entry.seed),
            entry.dataset,
            "-" if val is None else f"{val:.3e}",
            entry.created,
        )
    console.print(table)


@models_app.command("rm")
def models_rm(
    model_ids: Annotated[list[str], typer.Argument(help="ids from `slr models ls`")],
) -> None:
    """Remove cached models (a later study trains them again)."""
    from services.models.cache import ModelCache
    from services.models.checkpoint import CheckpointError

    cache = ModelCache.default(load_settings().data_dir)
    unknown = []
    for model_id in model_ids:
        try:
            entry = cache.remove(model_id)
            console.print(f"removed {entry.id} ({entry.kind}, {entry.labels}, seed {entry.seed})")
        except CheckpointError as err:
            unknown.append(str(err))
    if unknown:
        raise fail("; ".join(unknown), 2)


def main() -> None:
    app()
