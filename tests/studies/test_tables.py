"""The tables the console and the report share: the same cells, as markdown or rows."""

from services.studies.results import RemovalRow, RetrainRow, SearchResult, TableDrive
from services.studies.tables import (
    TextTable,
    closed_loop,
    interval,
    ranking,
    retrain_ranking,
    search_steps,
)


def removal_row(label: str, rank: int, increase: float, important: bool) -> RemovalRow:
    return RemovalRow(
        label=label,
        rank=rank,
        rank_range=(rank, rank + 2),
        important=important,
        increase=increase,
        increase_ci=(increase / 2, increase * 2),
        mse=0.003,
    )


def test_a_table_in_markdown_has_its_header_a_rule_and_a_line_per_row():
    table = TextTable(["a", "b"], [["1", "2"], ["3", "4"]])
    assert table.markdown() == ["| a | b |", "|---|---|", "| 1 | 2 |", "| 3 | 4 |"]


def test_an_interval_is_its_two_ends_or_a_dash():
    assert interval((0.00125, -0.5), "+.2e") == "[+1.25e-03, -5.00e-01]"
    assert interval(None) == "-"


def test_a_ranking_shows_each_label_in_the_format_asked():
    rows = [removal_row("Roads", 1, 0.0042, True), removal_row("Poles", 2, -0.0001, False)]
    increases = [r.increase for r in rows]
    table = ranking(rows, "increase", increases, [r.increase_ci for r in rows], "+.3e")
    assert table.header == ["rank (95% range)", "label", "increase", "95% interval", "important"]
    assert table.rows[0] == ["1 (1-3)", "Roads", "+4.200e-03", "[+2.100e-03, +8.400e-03]", "yes"]
    assert table.rows[1][2:] == ["-1.000e-04", "[-5.000e-05, -2.000e-04]", "no"]
    report = ranking(rows, "increase", increases, [r.increase_ci for r in rows], ".2e")
    assert report.markdown()[2] == "| 1 (1-3) | Roads | 4.20e-03 | [2.10e-03, 8.40e-03] | yes |"


def test_retrain_names_the_label_removal_rank_and_dead_seeds_and_folded_into_on_request():
    row = RetrainRow(
        **removal_row("Fences", 4, 0.001, True).model_dump(),
        folded_into="None",
        removal_rank=7,
        dead_seeds=[1, 2],
    )
    console = retrain_ranking([row], "+.3e", "+.3e", folded_into=True)
    assert console.header[5:] == ["folded into", "label-removal rank", "dead"]
    assert console.rows[0][5:] == ["None", "7", "seed 1, seed 2"]
    report = retrain_ranking([row], "+.2e", ".2e", folded_into=False)
    assert report.header[5:] == ["label-removal rank", "dead"]
    assert report.rows[0][2:] == ["+1.00e-03", "[5.00e-04, 2.00e-03]", "yes", "7", "seed 1, seed 2"]


def step(classes: int, name: str, merge: tuple[str, str] | None, dead: list[int]) -> dict:
    return {
        "classes": classes,
        "name": name,
        "mapping": {},
        "targets": ["Roads", "None"],
        "merge": merge,
        "val_mse": 0.00123456,
        "test_mse": 0.0025,
        "test_mse_ci": (0.002, 0.003),
        "test_increase": 0.0001 * (13 - classes),
        "test_increase_ci": (-0.0001, 0.0004),
        "dead_seeds": dead,
    }


def test_the_search_marks_the_chosen_step_and_names_the_tables_no_merge_made():
    search = SearchResult(
        preset="smoke",
        seeds=[0],
        tolerance=0.05,
        top_k=2,
        steps=[step(13, "identity", None, []), step(12, "m1", ("Poles", "Fences"), [0])],
        chosen=12,
        paper=step(12, "paper", None, []),  # as many classes as the chosen: not marked
        rule="the fewest classes within 5%",
        cost="none",
        trained=3,
    )
    table = search_steps(search, ".3e", "+.2e")
    assert [row[:2] for row in table.rows] == [
        ["13", "(identity)"],
        ["12 (chosen)", "Poles into Fences"],
        ["12", "(paper)"],
    ]
    assert table.rows[1][2:] == [
        "1.235e-03",
        "2.500e-03 [2.00e-03, 3.00e-03]",
        "+1.00e-04 [-1.00e-04, +4.00e-04]",
        "seed 0",
    ]
    assert search_steps(search, ".2e", ".2e").rows[1][3:5] == [
        "2.50e-03 [2.00e-03, 3.00e-03]",
        "+1.00e-04 [-1.00e-04, 4.00e-04]",
    ]


def test_the_closed_loop_shows_each_table_driven():
    drive = TableDrive(
        table="paper",
        classes=7,
        time_in_lane=0.8775,
        departures_per_km=3.21,
        offroad_per_km=0.5,
        distance_km=2.004,
        per_seed=[],
    )
    assert closed_loop([drive]).rows == [["paper", "7", "87.8%", "3.2", "0.5", "2.00"]]
