"""`python -m bench`'s command line and verdicts: the benchmarks themselves run in `make bench`."""

import subprocess
import sys

import pytest

from bench.harness import Verdict
from tests.conftest import REPO


def bench(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "bench", *args], cwd=REPO, capture_output=True, text=True
    )


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["nothing"], "no benchmark bench_nothing; known: bench_dashboard"),
        (["wire", "--json", "out.json"], "--json needs exactly one benchmark that writes a record"),
    ],
)
def test_a_wrong_command_line_is_refused_before_anything_runs(args, message):
    run = bench(*args)
    assert run.returncode == 2 and message in run.stderr


def test_a_verdict_is_met_on_its_goals_side_and_context_judges_nothing():
    assert Verdict("rate", 0.5, 0.45).met and not Verdict("rate", 0.44, 0.45).met
    assert Verdict("latency", 1.05, 1.1, higher_is_better=False).met
    assert not Verdict("latency", 1.2, 1.1, higher_is_better=False).met
    assert Verdict("context", 0.01).met
    assert str(Verdict("rate", 0.44, 0.45)) == "rate: ratio 0.440 (goal >= 0.45) NOT MET"
    assert str(Verdict("context", 0.01)) == "context: ratio 0.010 (context, no goal)"
    # a difference held under a tolerance keeps its digits
    same = Verdict("max |difference|", 9.1e-9, 1e-6, higher_is_better=False)
    assert same.met and str(same) == "max |difference|: ratio 9.1e-09 (goal <= 1e-06) MET"
