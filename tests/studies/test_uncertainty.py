"""Rankings with uncertainty: bootstrap intervals over frames and seeds, rank ranges, Kendall's
tau, paired differences; studies over several seeds taken from the model cache."""

import numpy as np
import pytest
import torch
from scipy.stats import kendalltau

from services.core.camera import LANE_FOLLOW
from services.core.datasets import DatasetError, require_split
from services.core.labels import CARLA_LABELS, IDENTITY
from services.core.progress import quiet
from services.models.checkpoint import Checkpoint
from services.models.steering_cnn import SteeringCNN, SteeringCNNConfig
from services.models.train import Split
from services.simulator.collect import corl2017_specs, write_dataset
from services.studies.data import Caches
from services.studies.requests import StudyRequest
from services.studies.results import (
    ClosedLoopMeans,
    ComparisonResult,
    ComparisonRow,
    ImportanceWeighting,
    RemovalRow,
)
from services.studies.stats import (
    bootstrap,
    interval,
    mean_kendall_tau,
    paired_difference,
    ranked_rows,
    ranks,
)
from services.studies.studies import removal_study, run_study


def spread(frames: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Per-label values over (seeds, frames, labels), their mean and its 95% interval's width."""
    values = np.random.default_rng(seed).normal([1.0, 0.5, 0.0], 1.0, size=(3, frames, 3))
    estimate = values.mean(axis=(0, 1))
    draws = bootstrap(lambda s, f: values[s][:, f].mean(axis=(0, 1)), 3, frames)
    lo, hi = interval(draws)
    assert (lo <= estimate).all() and (estimate <= hi).all()
    return estimate, hi - lo


def test_intervals_contain_the_estimate_and_narrow_with_more_frames():
    _, few = spread(100)
    _, many = spread(2500)
    assert (many < few / 3).all()  # about 1/sqrt(25) of the width


def test_the_bootstrap_is_seeded():
    values = np.arange(30.0).reshape(1, 30, 1)
    first = bootstrap(lambda s, f: values[s][:, f].mean(axis=(0, 1)), 1, 30)
    again = bootstrap(lambda s, f: values[s][:, f].mean(axis=(0, 1)), 1, 30)
    assert first.shape == (1000, 1) and np.array_equal(first, again)


def test_ranks_and_kendall_tau():
    assert ranks(np.array([0.1, 0.3, 0.2])).tolist() == [3, 1, 2]
    same = np.array([[3.0, 2.0, 1.0], [30.0, 20.0, 10.0]])
    assert mean_kendall_tau(same) == pytest.approx(1.0)
    assert mean_kendall_tau(np.array([[3.0, 2.0, 1.0], [1.0, 2.0, 3.0]])) == pytest.approx(-1.0)
    assert mean_kendall_tau(same[:1]) is None


def test_rows_rank_best_first_and_important_means_the_interval_is_above_zero():
    estimate = np.array([0.0, 2.0, 1.0])
    draws = estimate + np.random.default_rng(0).normal(0, 0.1, size=(1000, 3))
    rows = ranked_rows(
        RemovalRow,
        ["a", "b", "c"],
        estimate,
        draws,
        "increase",
        interval(draws)[0] > 0,
        extra={"mse": [1.0, 3.0, 2.0]},
    )
    assert [r.label for r in rows] == ["b", "c", "a"]
    assert [r.rank for r in rows] == [1, 2, 3]
    assert [r.important for r in rows] == [True, True, False]
    assert [r.mse for r in rows] == [3.0, 2.0, 1.0]  # each label keeps its own extra value
    for row in rows:
        lo, hi = row.increase_ci
        assert lo <= row.increase <= hi
        assert row.rank_range[0] <= row.rank <= row.rank_range[1]


def test_paired_differences():
    control = np.random.default_rng(2).normal(1.0, 0.3, size=(3, 200))
    found = paired_difference(control + 0.5, control, by_frame=True)
    assert found.difference == pytest.approx(0.5)
    assert found.ci is not None
    assert found.ci[0] == pytest.approx(0.5) and found.ci[1] == pytest.approx(0.5)
    noisy = paired_difference(control[:, ::-1], control, by_frame=True)
    assert noisy.ci is not None and noisy.ci[0] < noisy.difference < noisy.ci[1]
    assert paired_difference(np.array([2.0]), np.array([1.0]), by_frame=False).ci is None
    by_seed = paired_difference(np.array([2.0, 2.5, 3.0]), np.array([1.0, 1.0, 1.0]), False)
    assert by_seed.difference == pytest.approx(1.5)
    assert by_seed.ci is not None and by_seed.ci[0] >= 1.0


def seeded_models(count: int) -> list[Checkpoint]:
    out = []
    for seed in range(count):
        torch.manual_seed(seed)
        config = SteeringCNNConfig.semantic(len(CARLA_LABELS), 88, 200)
        out.append(Checkpoint("steering-semantic", SteeringCNN(config).eval(), config, IDENTITY))
    return out


def test_the_same_models_give_the_same_rankings():
    rng = np.random.default_rng(0)
    frames = Split(
        rgb=np.zeros((24, 88, 200, 3), np.uint8),
        semantic=rng.integers(0, len(CARLA_LABELS), size=(24, 88, 200)).astype(np.uint8),
        steer=rng.normal(0, 0.2, 24).astype(np.float32),
        command=np.full(24, LANE_FOLLOW, np.int8),
    )
    models = seeded_models(2)
    first = removal_study(models, frames, None)
    assert removal_study(seeded_models(2), frames, None) == first
    rows = first.labels
    assert sorted(r.rank for r in rows) == list(range(1, len(CARLA_LABELS) + 1))
    assert all(r.increase_ci[0] <= r.increase <= r.increase_ci[1] for r in rows)
    assert first.kendall_tau is not None
    # the agreement of the two seeds' rankings: Kendall's tau of their increases
    increases = [[seed.increase[name] for name in CARLA_LABELS.names] for seed in first.per_seed]
    assert len(increases) == 2
    assert first.kendall_tau == pytest.approx(kendalltau(*increases).statistic)


@pytest.fixture(scope="module")
def corl_data(tmp_path_factory):
    """Town01 train and validation (five episodes: the fifth validates), Town02 test."""
    path = tmp_path_factory.mktemp("corl") / "corl.h5"
    specs = corl2017_specs(125, 25, 0, episode_frames=25, vehicles=3, pedestrians=3)
    write_dataset(specs, path, source="test", split_rule="corl2017")
    return path


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_changed_seed_list_reuses_the_seeds_already_trained(corl_data, tmp_path):
    def study(seeds: int, kind: str = "gradcam", **extra):
        request = StudyRequest(kind=kind, preset="smoke", seeds=seeds, **extra)
        return run_study(request, corl_data, tmp_path / "work", quiet, Caches.of(tmp_path))

    one = study(1)
    assert one.trained == 1 and one.seeds == [0] and one.split == "test"
    two = study(2)
    assert two.trained == 1 and two.models[0] == one.models[0]
    again = study(2)
    assert again.trained == 0 and again.labels == two.labels  # a second study trains nothing
    assert two.empty_maps.frames == 2 * two.model.frames.eval
    assert (tmp_path / "work" / "bars.png").read_bytes()[:4] == b"\x89PNG"
    # label removal and camouflage share their models
    removal = study(1, "label_removal")
    camouflage = study(1, "label_removal", perturbation="camouflage")
    assert removal.trained == 1 and camouflage.trained == 0
    assert camouflage.models == removal.models
    validation = study(1, "label_removal", split="val")
    assert validation.split == "val" and validation.trained == 0


def test_the_split_to_measure_on_must_exist(tmp_path):
    from services.core.collect_spec import CollectSpec
    from services.core.datasets import DatasetWriter
    from services.simulator.collect import collect

    path = tmp_path / "no-test.h5"
    spec = CollectSpec(frames=20, seed=0, town="Town01", episode_frames=10)
    with DatasetWriter(path, spec.render_camera, seed=0, paint=spec.paint) as writer:
        collect(spec, lambda f, e: writer.append_frame(f, e, "train" if e == 0 else "val"))
    with pytest.raises(DatasetError, match="no 'test' split; it has train, val"):
        require_split(path, "test")
    require_split(path, "val")


def test_importance_weights_follow_the_measured_importance_and_average_one():
    from services.core.labels import PAPER
    from services.studies.comparisons import importance_weights

    increase = dict.fromkeys(CARLA_LABELS.names, 0.0) | {"RoadLines": 3.0, "Poles": 1.0}
    increase["Vegetation"] = -5.0  # below zero: no importance, not negative importance
    weights = dict(zip(PAPER.target_labels.names, importance_weights(increase, PAPER), strict=True))
    assert sum(weights.values()) / len(weights) == pytest.approx(1.0, abs=1e-3)  # 3 figures
    assert weights["RoadLines"] > weights["Fences"] > weights["Roads"] == weights["Other"] == 0.5
    # the last bits of a measured MSE leave the weights, and so the models' cache keys, alone
    nudged = {k: v * (1 + 1e-12) for k, v in increase.items()}
    assert importance_weights(nudged, PAPER) == importance_weights(increase, PAPER)
    nothing = dict.fromkeys(CARLA_LABELS.names, 0.0)
    assert set(importance_weights(nothing, PAPER)) == {1.0}


def test_the_table_two_figure_shows_each_class_s_iou_beside_its_weight(tmp_path):
    from matplotlib.figure import Figure

    from services.studies.comparisons import class_iou_bars, table_figure

    weights = {"None": 0.8, "RoadLines": 0.5, "Roads": 1.7}
    # only the fields the figure draws: model_construct leaves the others out
    rows = [
        ComparisonRow.model_construct(
            model=model,
            iou=iou,
            **dict.fromkeys(("train_mse", "val_mse", "test_mse", "miou"), 0.5),
            closed_loop=ClosedLoopMeans.model_construct(time_in_lane=0.9, rms_lateral_m=1.0),
        )
        for model, iou in (
            ("all_labels", {}),
            ("remapped", {"None": 0.8, "RoadLines": 0.8, "Roads": 0.9}),
            ("remapped_importance", {"None": 0.7, "RoadLines": None, "Roads": 0.95}),
        )
    ]
    ax = Figure().subplots()
    class_iou_bars(ax, rows[1:], weights)
    heights = [bar.get_height() for bar in ax.patches]
    assert heights[:3] == [0.8, 0.8, 0.9] and heights[3] == 0.7 and heights[5] == 0.95
    assert [t.get_text() for t in ax.get_xticklabels()][1] == "RoadLines\nweighted x0.50"
    result = ComparisonResult.model_construct(
        rows=rows,
        remapping="paper",
        seeds=[0],
        preset="smoke",
        importance_weighting=ImportanceWeighting.model_construct(weights=weights),
    )
    table_figure(result, tmp_path / "w.png")
    assert (tmp_path / "w.png").read_bytes()[:4] == b"\x89PNG"
