"""The tables a study's result is shown in wherever the console and the reproduction report show
the same one: a label ranking, remove and retrain's ranking, the search's steps and its closed
loop. Each is built once as a header and rows of text; `slr`'s renderers print it as a rich
table, the report as markdown. The console shows more digits than the report, so a builder
takes the number formats of its columns. Imports only the studies' dead-model names."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from services.studies.dead import seeds_named

if TYPE_CHECKING:
    from services.studies.results import RankedLabel, RetrainRow, SearchResult, TableDrive

Interval = tuple[float, float]


def labelling_line(labelling: dict[str, str] | None) -> str:
    """How the labels the models learned from were made (a dataset's `labelling`)."""
    if labelling is None:
        return "Labels: how they were made is not recorded in the dataset."
    return "Labels: " + "; ".join(f"{key} {value}" for key, value in labelling.items()) + "."


@dataclass(frozen=True)
class TextTable:
    """A table as text: its column names and, per row, one cell per column."""

    header: list[str]
    rows: list[list[str]]

    def markdown(self) -> list[str]:
        """The table as markdown lines, the header first."""
        return [
            "| " + " | ".join(self.header) + " |",
            "|" + "---|" * len(self.header),
            *("| " + " | ".join(row) + " |" for row in self.rows),
        ]


def interval(ci: Interval | None, spec: str = ".2e") -> str:
    """A 95% interval as `[lo, hi]`; `-` where there is none."""
    return "-" if ci is None else f"[{ci[0]:{spec}}, {ci[1]:{spec}}]"


def rank_cell(row: RankedLabel) -> str:
    """A label's rank and its 95% rank range: `3 (2-5)`."""
    return f"{row.rank} ({row.rank_range[0]}-{row.rank_range[1]})"


def ranking(
    rows: Sequence[RankedLabel],
    value: str,
    values: Sequence[float],
    intervals: Sequence[Interval],
    spec: str,
) -> TextTable:
    """A ranking, label by label: its rank, `values` (the column named `value`) with their
    `intervals`, and whether it counts as important."""
    return TextTable(
        ["rank (95% range)", "label", value, "95% interval", "important"],
        [
            [
                rank_cell(row),
                row.label,
                f"{estimate:{spec}}",
                interval(ci, spec),
                "yes" if row.important else "no",
            ]
            for row, estimate, ci in zip(rows, values, intervals, strict=True)
        ],
    )


def retrain_ranking(
    rows: Sequence[RetrainRow], spec: str, interval_spec: str, folded_into: bool
) -> TextTable:
    """Remove and retrain's ranking by test-MSE increase, with each label's label-removal rank
    and the seeds whose retrained model is dead; `folded_into`: also the label each was folded
    into (always None where the study zeroes labels)."""
    return TextTable(
        [
            "rank (95% range)",
            "label",
            "increase",
            "95% interval",
            "important",
            *(["folded into"] if folded_into else []),
            "label-removal rank",
            "dead",
        ],
        [
            [
                rank_cell(row),
                row.label,
                f"{row.increase:{spec}}",
                interval(row.increase_ci, interval_spec),
                "yes" if row.important else "no",
                *([row.folded_into] if folded_into else []),
                str(row.removal_rank),
                seeds_named(row.dead_seeds),
            ]
            for row in rows
        ],
    )


def search_steps(search: SearchResult, mse_spec: str, increase_interval_spec: str) -> TextTable:
    """Every step of the greedy search and then the paper's table: the class count (the chosen
    step marked), the merge that made it (a table no merge made by its name, in brackets), its
    validation and test MSE and its test-MSE increase over all labels, and its dead seeds."""
    rows = []
    for step in [*search.steps, search.paper]:
        chosen = step is not search.paper and step.classes == search.chosen
        rows.append(
            [
                f"{step.classes}{' (chosen)' if chosen else ''}",
                " into ".join(step.merge) if step.merge else f"({step.name})",
                f"{step.val_mse:{mse_spec}}",
                f"{step.test_mse:{mse_spec}} {interval(step.test_mse_ci)}",
                f"{step.test_increase:+.2e} "
                f"{interval(step.test_increase_ci, increase_interval_spec)}",
                seeds_named(step.dead_seeds),
            ]
        )
    return TextTable(
        ["classes", "merged", "val MSE", "test MSE (95%)", "vs all labels (95%)", "dead"], rows
    )


def closed_loop(drives: Sequence[TableDrive]) -> TextTable:
    """Each table's pipelines driven on Town02: time in lane, departures and off-road events
    per km, and the distance."""
    return TextTable(
        ["table", "classes", "in lane", "departures per km", "off-road per km", "km"],
        [
            [
                d.table,
                str(d.classes),
                f"{d.time_in_lane:.1%}",
                f"{d.departures_per_km:.1f}",
                f"{d.offroad_per_km:.1f}",
                f"{d.distance_km:.2f}",
            ]
            for d in drives
        ],
    )
