"""One renderer per result kind, for the console: each takes what a command got back and gives
what it prints (a rich table, or a table and the lines under it), so a command only runs its
work and prints. Where the reproduction report shows the same table (a ranking, the search),
the rows come from services/studies/tables and are only wrapped here. Rich markup in a line is
the console's. The types come in for the checker only: importing this module stays cheap, as
every command's start does."""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

from rich.console import RenderableType
from rich.table import Table

if TYPE_CHECKING:
    from services.core.settings import Settings
    from services.driving.drive import DriveSpec
    from services.models.cache import ModelEntry
    from services.stack.launcher import Supervisor
    from services.stack.soak import Check, SoakSample
    from services.studies.results import ComparisonResult, SearchResult, StudyResult
    from services.studies.tables import TextTable


def running_stack(supervisor: Supervisor, settings: Settings, start_s: float) -> Table:
    """`slr up`: each process, its pid and module, and where it is reached."""
    table = Table(title=f"slr is running ({start_s:.1f} s to start)")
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
    return table


def soak_sample(sample: SoakSample) -> Table:
    """One `slr soak` sample: the loop's rate and each process's figures."""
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
    return table


def soak_verdict(checks: list[Check]) -> list[str]:
    """`slr soak`'s checks, a failed one in red, and the verdict."""
    failed = [c for c in checks if not c.ok]
    return [
        *(("" if check.ok else "[bold red]") + check.describe() for check in checks),
        "verdict: ok" if not failed else f"[bold red]verdict: FAILED[/] ({len(failed)} checks)",
    ]


def fidelity(result: dict[str, Any]) -> list[RenderableType]:
    """`slr fidelity`: the label shares of both datasets, the note on their common frame, the
    divergence by band and the road-line density."""
    from services.studies.fidelity import label_rows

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
    bands = ", ".join(f"{band['js']:.3f}" for band in result["js_divergence"]["bands"])
    return [
        table,
        *([f"note: {frame['note']}"] if frame["note"] else []),
        f"JS divergence by band, top to bottom: {bands}",
        "RoadLines per Roads pixel, lower half: "
        + " vs ".join(f"{d['road_lines_per_road_lower_half']:.4f}" for d in (first, second)),
    ]


def dagger(record: dict[str, Any]) -> Table:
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


def drive(
    spec: DriveSpec, learned_column: str, learned: dict[str, Any], expert: dict[str, Any]
) -> Table:
    """`slr drive`: each metric of the learned driver beside the expert's."""
    table = Table(
        title=f"{spec.km:g} km on {spec.town}, weather {spec.weather}, remapping {spec.remapping}"
    )
    for column in ("metric", learned_column, "expert"):
        table.add_column(column)
    for key in learned:

        def show(value: object) -> str:
            return (
                "-"
                if value is None
                else (f"{value:.3f}" if isinstance(value, float) else str(value))
            )

        table.add_row(key, show(learned[key]), show(expert.get(key)))
    return table


def rich_table(table: TextTable, title: str) -> Table:
    """A table the console shares with the reproduction report, as a rich table."""
    shown = Table(title=title)
    for column in table.header:
        shown.add_column(column)
    for row in table.rows:
        shown.add_row(*row)
    return shown


def study(name: str, preset: str, result: StudyResult) -> list[RenderableType]:
    """`slr study NAME`: the labels ranked with their 95% intervals (a retrain also with the
    label each folds into, its label-removal rank and its dead seeds), the dead models, and a
    retrain's agreement with label removal."""
    from services.studies import tables
    from services.studies.dead import DEAD_MODEL, dead_line
    from services.studies.results import GradcamResult, RetrainResult

    if isinstance(result, RetrainResult):
        ranking = tables.retrain_ranking(result.labels, "+.3e", "+.3e", folded_into=True)
    elif isinstance(result, GradcamResult):
        shares = [row.share for row in result.labels]
        intervals = [row.share_ci for row in result.labels]
        ranking = tables.ranking(result.labels, "share", shares, intervals, ".1%")
    else:
        increases = [row.increase for row in result.labels]
        intervals = [row.increase_ci for row in result.labels]
        ranking = tables.ranking(result.labels, "increase", increases, intervals, "+.3e")
    title = (
        f"{name}, preset {preset}, seeds {result.seeds}, {result.split} split "
        f"({result.trained} models trained)"
    )
    shown: list[RenderableType] = [
        rich_table(ranking, title),
        tables.labelling_line(result.labelling),
    ]
    if line := dead_line(result.dead_seeds):
        shown.append(line)
    if isinstance(result, RetrainResult):
        if any(row.dead_seeds for row in result.labels):
            shown.append(f"dead: {DEAD_MODEL}")
        agreement = result.rank_agreement
        shown.append(
            f"Kendall's tau, retrain vs label removal ranks: {agreement.kendall_tau:.2f}; "
            f"disagree: {', '.join(agreement.disagree) or 'none'} ({agreement.rule})"
        )
    return shown


def comparison(remapping: str, preset: str, result: ComparisonResult) -> list[RenderableType]:
    """`slr compare`: Table II (each model's MSEs, mIoU, time in lane and IoU per class) and
    each difference's verdict."""
    from services.studies import tables

    table = Table(title=f"Table II: all labels vs {remapping} ({preset}, seeds {result.seeds})")
    for column in ("model", "train MSE", "val MSE", "test MSE", "mIoU", "in lane", "IoU"):
        table.add_column(column)
    for row in result.rows:
        table.add_row(
            row.model,
            *(
                "-" if mse is None else f"{mse * 1e3:.2f}e-3"
                for mse in (row.train_mse, row.val_mse, row.test_mse)
            ),
            f"{row.miou:.2f}",
            f"{row.closed_loop.time_in_lane:.0%}",
            " ".join(f"{k} {v:.2f}" for k, v in row.iou.items() if v is not None),
        )
    return [
        table,
        tables.labelling_line(result.labelling),
        *(
            f"{d.metric}: remapped - all labels {d.difference:+.3g}: {d.verdict}"
            for d in result.differences
        ),
        *(
            f"{d.metric}: importance-weighted - remapped {d.difference:+.3g}: {d.verdict}"
            for d in result.differences_importance or []
        ),
    ]


def search(preset: str, result: SearchResult) -> list[RenderableType]:
    """`slr search`: every merge step and the paper's table with their MSEs against all labels
    and dead seeds, the chosen step's labels, and the closed loop of each table driven."""
    from services.studies import tables
    from services.studies.dead import DEAD_MODEL

    title = (
        f"greedy label merges, preset {preset}, seeds {result.seeds} "
        f"({result.trained} models trained)"
    )
    shown: list[RenderableType] = [rich_table(tables.search_steps(result, ".3e", "+.2e"), title)]
    if any(step.dead_seeds for step in [*result.steps, result.paper]):
        shown.append(f"dead: {DEAD_MODEL}")
    shown.append(f"{result.rule}: {', '.join(result.chosen_step().targets)}")
    for table, classes, in_lane, departures, offroad, km in tables.closed_loop(
        result.closed_loop or []
    ).rows:
        shown.append(
            f"closed loop, {table} ({classes} classes): {in_lane} in lane, {departures} "
            f"departures and {offroad} off-road per km over {km} km"
        )
    return shown


def cached_models(entries: Iterable[ModelEntry]) -> Table:
    """`slr models ls`: every cached model, with its whole id."""
    table = Table(title="cached models")
    for column in ("id", "kind", "labels", "seed", "dataset", "val loss", "created"):
        table.add_column(column, overflow="fold")  # whole ids, to copy into `slr models rm`
    for entry in entries:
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
    return table
