"""Uncertainty for label rankings and paired comparisons: a seeded bootstrap over evaluation
frames and training seeds (frames and seeds drawn with replacement, the same draw for every
label, so labels stay comparable), percentile 95% intervals, rank ranges, and Kendall's tau
between the seeds' rankings."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from itertools import combinations
from typing import TypeVar

import numpy as np

from services.studies.results import (
    IncreaseSummary,
    PairedDifference,
    RankedLabel,
    RemovalRow,
    SeedIncrease,
)

RESAMPLES = 1000
CONFIDENCE = 0.95
BOOTSTRAP_SEED = 0

Statistic = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (seed rows, frame rows) -> (K,)
Row = TypeVar("Row", bound=RankedLabel)


def bootstrap(
    statistic: Statistic,
    seeds: int,
    frames: int,
    resamples: int = RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> np.ndarray:
    """(resamples, K): `statistic` on `resamples` draws of seeds and frames with replacement.
    With one seed only frames are drawn."""
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(resamples):
        seed_rows = rng.integers(0, seeds, seeds)
        frame_rows = rng.integers(0, frames, frames)
        draws.append(statistic(seed_rows, frame_rows))
    return np.asarray(draws)


def interval(draws: np.ndarray) -> np.ndarray:
    """(2, ...) percentile interval of bootstrap draws along axis 0."""
    tail = (1 - CONFIDENCE) / 2 * 100
    return np.percentile(draws, [tail, 100 - tail], axis=0)


def ranks(values: np.ndarray) -> np.ndarray:
    """1 for the largest value along the last axis."""
    order = np.argsort(-values, axis=-1, kind="stable")
    out = np.empty_like(order)
    np.put_along_axis(out, order, np.arange(1, values.shape[-1] + 1), axis=-1)
    return out


def kendall_tau(a: np.ndarray, b: np.ndarray) -> float:
    """Kendall's tau of two sets of values for the same items."""
    from scipy.stats import kendalltau  # here: scipy.stats is slow to import, and few runs rank

    return float(kendalltau(a, b).statistic)


def mean_kendall_tau(per_seed: np.ndarray) -> float | None:
    """Mean Kendall's tau over every pair of seeds' values (S, K); None with one seed."""
    taus = [kendall_tau(a, b) for a, b in combinations(per_seed, 2)]
    return float(np.mean(taus)) if taus else None


def ranked_rows(
    row: type[Row],
    names: Sequence[str],
    estimate: np.ndarray,  # (K,)
    draws: np.ndarray,  # (resamples, K)
    value: str,
    important: np.ndarray,  # (K,) bool
    extra: dict[str, Sequence[object]] | None = None,
) -> list[Row]:
    """One `row` per label, best first: the estimate (field `value`), its interval (field
    `{value}_ci`), its rank and rank range; `extra`: more fields, one value per label."""
    lo, hi = interval(draws)
    rank_lo, rank_hi = interval(ranks(draws))
    point_ranks = ranks(estimate)
    rows = [
        row.model_validate(
            {
                "label": names[k],
                value: float(estimate[k]),
                f"{value}_ci": (float(lo[k]), float(hi[k])),
                "rank": int(point_ranks[k]),
                "rank_range": (int(np.floor(rank_lo[k])), int(np.ceil(rank_hi[k]))),
                "important": bool(important[k]),
                **{key: column[k] for key, column in (extra or {}).items()},
            }
        )
        for k in range(len(names))
    ]
    return sorted(rows, key=lambda r: r.rank)


def paired_difference(
    treated: np.ndarray, control: np.ndarray, by_frame: bool, resamples: int = RESAMPLES
) -> PairedDifference:
    """Mean of treated minus control, paired, with a 95% interval. `by_frame`: the arrays are
    (seeds, frames) of per-frame values and both seeds and frames are drawn; otherwise they are
    (seeds,) and seeds are drawn (no interval from one seed)."""
    treated, control = np.asarray(treated, float), np.asarray(control, float)
    difference = treated - control
    estimate = float(difference.mean())
    seeds = difference.shape[0]
    if by_frame:
        draws = bootstrap(
            lambda s, f: np.array([difference[s][:, f].mean()]),
            seeds,
            difference.shape[1],
            resamples,
        )[:, 0]
    elif seeds > 1:
        draws = bootstrap(lambda s, f: np.array([difference[s].mean()]), seeds, 1, resamples)[:, 0]
    else:
        return PairedDifference(difference=estimate, ci=None)
    lo, hi = interval(draws)
    return PairedDifference(difference=estimate, ci=(float(lo), float(hi)))


def increase_summary(errors: np.ndarray, names: list[str]) -> IncreaseSummary:
    """`errors` (seeds, 1 + labels, frames): squared errors of the baseline (row 0) and with
    each label taken away. Each label's MSE increase over the baseline, paired by seed and
    frame, with bootstrap intervals, ranked; important where the interval lies above zero."""
    errors = errors.astype(np.float64)
    seeds, _, frames = errors.shape
    mse_draws = bootstrap(lambda s, f: errors[s][:, :, f].mean(axis=(0, 2)), seeds, frames)
    mse = errors.mean(axis=(0, 2))
    increase = mse[1:] - mse[0]
    increase_draws = mse_draws[:, 1:] - mse_draws[:, :1]
    per_seed = errors[:, 1:].mean(axis=2) - errors[:, :1].mean(axis=2)
    rows = ranked_rows(
        RemovalRow,
        names,
        increase,
        increase_draws,
        "increase",
        important=interval(increase_draws)[0] > 0,
        extra={"mse": [float(v) for v in mse[1:]]},
    )
    lo, hi = interval(mse_draws[:, 0])
    return IncreaseSummary(
        baseline_mse=float(mse[0]),
        baseline_mse_ci=(float(lo), float(hi)),
        labels=rows,
        kendall_tau=mean_kendall_tau(per_seed),
        per_seed=[
            SeedIncrease(
                baseline_mse=float(errors[k, 0].mean()),
                increase=dict(zip(names, map(float, per_seed[k]), strict=True)),
            )
            for k in range(seeds)
        ],
        rule="important: the 95% interval of the MSE increase lies above zero",
    )
