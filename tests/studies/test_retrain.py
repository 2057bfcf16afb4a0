"""Remove and retrain on planted data: steering depends on RoadLines and Vehicles only, so the
models retrained without either of them are the worst, and the cost is said before training."""

import dataclasses

import pytest
from matplotlib.collections import LineCollection, PathCollection
from matplotlib.figure import Figure
from scipy.stats import kendalltau

from services.core.labels import CARLA_LABELS
from services.studies import presets
from services.studies.data import Caches
from services.studies.requests import StudyRequest
from services.studies.results import RankAgreement, RetrainResult, RetrainRow, SeedIncrease
from services.studies.retrain import fold_targets, rank_figure
from services.studies.studies import run_study, study_jobs
from tests.helpers.planted import STEERING_LABELS

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]
PLANTED_EPOCHS = 12  # the tiny planted net needs more passes than the smoke preset's 3


@pytest.fixture
def planted_preset(monkeypatch):
    smoke = dataclasses.replace(presets.PRESETS["smoke"], study_epochs=PLANTED_EPOCHS)
    monkeypatch.setitem(presets.PRESETS, "smoke", smoke)


def test_fold_targets_leave_none_out_when_zeroing_and_follow_camouflage():
    zero = fold_targets("zero", None)
    assert set(zero) == set(CARLA_LABELS.names) - {"None"}
    assert set(zero.values()) == {"None"}
    camouflage = fold_targets("camouflage", {"RoadLines": "Sidewalks"})
    assert camouflage["RoadLines"] == "Sidewalks" and camouflage["None"] == "Buildings"


def test_the_rank_figure_draws_a_rank_its_bootstrap_range_leaves_out(tmp_path, monkeypatch):
    # a steady label can rank first while the draws mostly rank noisier ones above it
    # only the fields the figure draws: model_construct leaves the others out
    rows = [
        RetrainRow.model_construct(label="Roads", rank=1, rank_range=(2, 3), removal_rank=2),
        RetrainRow.model_construct(label="Poles", rank=2, rank_range=(1, 3), removal_rank=1),
        RetrainRow.model_construct(label="Walls", rank=3, rank_range=(1, 3), removal_rank=3),
    ]
    result = RetrainResult.model_construct(
        labels=rows,
        per_seed=[SeedIncrease.model_construct()],
        rank_agreement=RankAgreement.model_construct(kendall_tau=-0.33),
    )
    drawn: list[Figure] = []
    save = Figure.savefig

    def keep_and_save(fig: Figure, *args, **kwargs) -> None:
        drawn.append(fig)
        save(fig, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", keep_and_save)
    rank_figure(result, tmp_path / "figure.png")
    assert (tmp_path / "figure.png").read_bytes()[:4] == b"\x89PNG"
    [ax] = drawn[0].axes
    # each label at (removal rank, retrain rank), its 95% range a vertical line at the same x
    points = [tuple(c.get_offsets()[0]) for c in ax.collections if isinstance(c, PathCollection)]
    ranges = [
        tuple(map(tuple, c.get_segments()[0]))
        for c in ax.collections
        if isinstance(c, LineCollection)
    ]
    assert [t.get_text() for t in ax.texts] == ["Roads", "Poles", "Walls"]
    assert points == [(2, 1), (1, 2), (3, 3)]
    assert ranges == [((2, 2), (2, 3)), ((1, 1), (1, 3)), ((3, 1), (3, 3))]
    assert not 2 <= points[0][1] <= 3  # Roads's rank 1 lies outside its range, drawn all the same
    assert ax.get_ylim()[0] > ax.get_ylim()[1]  # rank 1 at the top
    assert "Kendall's tau -0.33" in ax.get_title() and "1 seed(s)" in ax.get_title()
    assert "label removal" in ax.get_xlabel() and "retrain" in ax.get_ylabel()


def test_retrain_jobs_share_the_label_removal_models(planted):
    data, _ = planted
    removal = study_jobs(StudyRequest(kind="label_removal", seeds=2), data)
    retrain = study_jobs(StudyRequest(kind="retrain", seeds=2), data)
    assert retrain[:2] == removal
    assert len(retrain) == 2 * (1 + len(CARLA_LABELS) - 1)
    assert {job.config.seed for job in retrain} == {0, 1}


@pytest.mark.xdist_group("training")
def test_retrain_ranks_the_two_steering_labels_first(planted, planted_preset, tmp_path):
    data, data_dir = planted
    messages = []
    result = run_study(
        StudyRequest(kind="retrain", seed=1),
        data,
        tmp_path / "retrain",
        lambda p, message: messages.append((p, message)),
        Caches.of(data_dir),
    )
    assert isinstance(result, RetrainResult)
    ranked = [row.label for row in result.labels]
    assert set(ranked[:2]) == set(STEERING_LABELS), ranked
    assert all(row.important for row in result.labels[:2]), result.labels[:2]
    assert len(ranked) == len(CARLA_LABELS) - 1 and "None" not in ranked
    for row in result.labels:
        assert row.increase_ci[0] <= row.increase <= row.increase_ci[1]
        assert row.folded_into == "None" and 1 <= row.removal_rank <= len(ranked)
        assert set(row.dead_seeds) <= set(result.seeds)
    assert result.dead_seeds == []  # the all-label models learnt to steer by the bands
    assert sorted(r.removal_rank for r in result.labels) == list(range(1, len(ranked) + 1))
    retrained = [row.rank for row in result.labels]
    removed = [row.removal_rank for row in result.labels]
    tau = kendalltau(retrained, removed).statistic  # the two rankings' agreement
    assert result.rank_agreement.kendall_tau == pytest.approx(tau)
    # the cost is said before the first model trains, as the 0.1 mark's message
    cost = next(m for p, m in messages if "models to train" in m)
    assert messages.index(next(x for x in messages if x[1] == cost)) < len(messages) - 1
    assert result.cost.models + result.cost.cached == len(ranked) + 1
    for figure in ("figure.png", "bars.png"):
        assert (tmp_path / "retrain" / figure).read_bytes()[:4] == b"\x89PNG"
