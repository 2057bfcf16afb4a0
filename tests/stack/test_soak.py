"""`slr soak`: the verdict on a soak's samples, and a soak of the real stack (the issue's
requirement: it runs in `make test`), half a minute long: two samples, as many as the verdict
needs, with every check a longer soak makes."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from services.stack.launcher import free_port
from services.stack.processes import PROCESSES
from services.stack.soak import RATE_KEPT, RSS_GROWTH, ProcessFigures, SoakSample, verdict
from tests.conftest import REPO, bus_env

MIB = 2**20


def figures(rss_mib: float = 300, fds: int = 20, threads: int = 12, queued: int | None = 0):
    return ProcessFigures("perception", 42, int(rss_mib * MIB), fds, threads, queued, 0)


def sample(minute: int, rate_hz: float = 10.0, **values) -> SoakSample:
    return SoakSample(minute * 60.0, rate_hz, (figures(**values),))


def failed(checks) -> set[str]:
    return {c.figure for c in checks if not c.ok}


def test_a_steady_stack_passes_and_every_figure_is_checked():
    checks = verdict([sample(1), sample(5, rss_mib=301), sample(10, rss_mib=302)], 2)
    assert not failed(checks)
    assert {c.figure for c in checks} == {"rss_bytes", "open_fds", "threads", "queued", "rate_hz"}


def test_rss_may_grow_less_than_five_percent_after_the_first_sample():
    grown = 300 * (1 + RSS_GROWTH) + 1
    assert failed(verdict([sample(1), sample(10, rss_mib=grown)], 2)) == {"rss_bytes"}
    # growth within the first minute is start-up: the first sample is the baseline
    assert not failed(verdict([sample(1, rss_mib=200), sample(2, rss_mib=205)], 2))


@pytest.mark.parametrize(
    ("later", "figure"),
    [({"fds": 21}, "open_fds"), ({"threads": 13}, "threads"), ({"queued": 3}, "queued")],
)
def test_descriptors_threads_and_queues_may_not_grow(later, figure):
    assert failed(verdict([sample(1), sample(2), sample(3, **later)], 2)) == {figure}


def test_a_queue_within_a_live_ring_is_no_growth_and_an_unanswered_status_is_not_judged():
    assert not failed(verdict([sample(1, queued=0), sample(2, queued=2)], 2))
    checks = verdict([sample(1, queued=None), sample(2, queued=5)], 2)
    assert "queued" not in {c.figure for c in checks}


def test_the_loop_must_keep_its_rate_on_average():
    slow = 10.0 * RATE_KEPT - 0.5
    assert failed(verdict([sample(1), sample(2, rate_hz=slow), sample(3, rate_hz=slow)], 2)) == {
        "rate_hz"
    }
    # one slow interval among fast ones (a job elsewhere on the machine) passes
    assert not failed(verdict([sample(1), sample(2, rate_hz=slow), sample(3), sample(4)], 2))


def test_a_verdict_needs_two_samples():
    with pytest.raises(ValueError, match="two samples"):
        verdict([sample(1)], 2)


@pytest.mark.bus
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_soak_of_the_stack_passes_and_prints_each_process(tmp_path, own_data_dir):
    report = tmp_path / "soak.json"
    unused = f"tcp/127.0.0.1:{free_port()}"  # the soak runs its stack on free ports of its own
    done = subprocess.run(
        [sys.executable, "-m", "services.cli", "soak", "--minutes", "0.5", "--interval-s", "15"]
        + ["--json", str(report)],
        env=bus_env(unused, SLR_DATA_DIR=str(own_data_dir)),
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=280,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    out = done.stdout
    for column in ("process", "pid", "RSS MiB", "fds", "threads", "queued", "dropped"):
        assert column in out, column
    for process in PROCESSES:
        assert out.count(f" {process.name} ") >= 2, process.name  # a row in each sample
    assert out.rstrip().endswith("verdict: ok")
    result = json.loads(report.read_text())
    assert result["ok"] and len(result["samples"]) == 2
    for one in result["samples"]:  # each sample's table is printed under its time and rate
        assert f"{one['elapsed_s'] / 60:.1f} min: loop {one['rate_hz']:.2f} Hz" in out
    assert [round(one["elapsed_s"] / 15) for one in result["samples"]] == [1, 2]
    assert all(c["ok"] for c in result["checks"])
    for one in result["samples"]:
        assert {p["process"] for p in one["processes"]} == {p.name for p in PROCESSES}
        assert one["rate_hz"] > 5
        assert all(p["queued"] is not None for p in one["processes"])
