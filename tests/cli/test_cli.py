"""`slr study` and `slr compare` as a user calls them."""

import io
import json
import re
import subprocess
import sys

import pytest
from rich.console import Console

from services.cli.progress import ProgressLines
from tests.conftest import REPO, slr_in_process


def slr(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.slow
def test_slr_study_gradcam_on_a_dataset(tmp_path):
    data = tmp_path / "d.h5"
    made = slr(
        "simulate",
        "--frames",
        "60",
        "--episode-frames",
        "12",
        "--town",
        "Town02",
        "--out",
        str(data),
    )
    assert made.returncode == 0, made.stderr
    # no terminal here: the bar is timestamped lines, the last one the whole
    assert re.search(r"^\d\d:\d\d:\d\d simulating 100% \(60/60\)$", made.stderr, re.M)
    out = str(tmp_path / "s")
    refused = slr("study", "gradcam", "--data", str(data), "--out", out)
    assert refused.returncode == 2 and "no 'test' split" in " ".join(refused.stderr.split())
    run = slr("study", "gradcam", "--data", str(data), "--split", "val", "--out", out)
    assert run.returncode == 0, run.stderr
    result = json.loads((tmp_path / "s" / "result.json").read_text())
    assert result["labels"] and result["split"] == "val" and "share" in run.stdout
    # the cost printed first is the one the study records: measured once
    cost = result["cost"]
    printed = f"{cost['models']} models to train ({cost['cached']} cached), about "
    printed += f"{cost['estimated_s'] / 60:.0f} min of training here"
    assert printed in " ".join(run.stdout.split())
    assert (tmp_path / "s" / "figure.png").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["study", "saliency"], "unknown study"),
        (["study", "gradcam", "--preset", "huge"], "unknown preset"),
        (["study", "gradcam", "--data", "/nowhere.h5"], "no dataset"),
        (["compare", "--remapping", "nope"], "unknown remapping"),
        (["compare", "--seeds", "0"], "greater than or equal to 1"),
        (["study", "gradcam", "--split", "train"], "split"),
        (["reproduce", "--preset", "huge"], "unknown preset"),
        (["models", "rm", "nosuch"], "no cached model 'nosuch'"),
        (["benchmark", "--routes", "0"], "Invalid value for '--routes'"),
        (["benchmark", "--weather", "99"], "not one of CARLA 0.8's"),
        (["benchmark", "--town", "Town09"], "Town09"),
        (["benchmark", "--models", "/nowhere"], "no such model folder: /nowhere"),
        (["benchmark", "--policy", "pilot"], "unknown policy 'pilot'"),
        (["drive", "--policy", "pilot"], "unknown policy 'pilot'"),
        (["train", "perception", "--dagger", "1"], "--dagger trains the control module"),
        (["study", "retrain", "--preset", "huge"], "unknown preset"),
        (["search", "--preset", "huge"], "unknown preset"),
        (["search", "--tolerance", "0"], "greater than 0"),
        (["search", "--top-k", "0"], "greater than or equal to 1"),
        (["search", "--data", "/nowhere.h5"], "no dataset"),
        (["search", "--save", "no good"], "a table name is 1-64"),
        (["search", "--save", "paper"], "built in and fixed"),
        (["compare", "--loss-weights", "heavy"], "'uniform' or 'importance'"),
    ],
)
def test_bad_arguments_are_refused(args, message):
    run = slr_in_process(*args)
    assert run.exit_code == 2 and message in run.stderr


def test_progress_lines_show_each_stage_and_not_every_step():
    log = io.StringIO()
    lines = ProgressLines(Console(file=log, width=200), every_s=3600, least_s=0)
    task = lines.add_task("training", total=10)
    for step in range(1, 6):
        lines.update(task, completed=step)  # the same stage: no line until every_s
    lines.update(task, completed=6, description="evaluating")
    lines.update(task, description="training")  # two workers' stages in turn: seen before
    lines.update(task, description="evaluating")
    lines.update(task, total=None, completed=7)
    lines.show(force=True)
    lines.show(force=True)  # the last line again: work that ended at once shows one line
    shown = [line.split(" ", 1)[1] for line in log.getvalue().splitlines()]
    assert shown == ["training   0% (0/10)", "evaluating  60% (6/10)", "evaluating  70% (7/10)"]


def test_a_long_stage_text_is_one_whole_line_in_a_log():
    log = io.StringIO()
    lines = ProgressLines(Console(file=log, width=40), least_s=0)
    stage = "search: step 1 of 11: ranking merges of 13 classes: merges into Pedestrians"
    lines.add_task(stage, total=100)
    [line] = log.getvalue().splitlines()
    assert line.endswith(f" {stage}   0% (0/100)")
