"""Table II: for a remapping, perception trained with all 13 labels and with the remapped set
on the same data and seeds, control trained on each one's latents; train/val/test MSE of control,
perception quality and the closed loop, mean and std over seeds, and the paired difference
remapped minus all labels with its 95% interval and a verdict per metric."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from services.analysis.api import ComparisonRequest  # noqa: E402
from services.analysis.data import preset_data, within  # noqa: E402
from services.analysis.presets import PRESETS, training_seeds  # noqa: E402
from services.analysis.stats import paired_difference  # noqa: E402
from services.core.datasets import require_split  # noqa: E402
from services.core.labels import IDENTITY, RemappingTable  # noqa: E402
from services.core.settings import Settings  # noqa: E402
from services.drive import DriveSpec, drive_learned  # noqa: E402
from services.models.cache import ModelCache, TrainJob  # noqa: E402
from services.models.store import ModelStore  # noqa: E402
from services.models.train import TrainConfig, squared_errors  # noqa: E402

ROW_METRICS = ("train_mse", "val_mse", "test_mse", "pixel_accuracy", "miou")
DRIVE_METRICS = ("time_in_lane", "rms_lateral_m", "lane_departures", "offroad_events")
MSE_SPLITS = {"train_mse": "train", "val_mse": "val", "test_mse": "test"}
# How much worse the remapped model may be and still count as not degraded, per metric:
# (direction in which a metric is better, tolerance, whether the tolerance is relative to the
# all-labels value). A verdict of "no measurable degradation" needs the 95% interval of the
# paired difference to include zero and its worse end to lie within the tolerance.
TOLERANCES: dict[str, tuple[int, float, bool]] = {
    "train_mse": (-1, 0.10, True),
    "val_mse": (-1, 0.10, True),
    "test_mse": (-1, 0.10, True),
    "time_in_lane": (+1, 0.05, False),
    "rms_lateral_m": (-1, 0.10, False),
    "lane_departures": (-1, 1.0, False),
    "offroad_events": (-1, 1.0, False),
}
MODELS = ("all_labels", "remapped")


def comparison_jobs(request: ComparisonRequest, table: RemappingTable, data: Path):
    """(seed, model name, control job) for every seed and both label sets; each control job
    carries the perception job whose latents it reads."""
    preset = PRESETS[request.preset]
    out = []
    for seed in training_seeds(request.seed, request.seeds, request.preset):
        for name, labels in zip(MODELS, (IDENTITY, table), strict=True):
            perception = TrainJob(
                "perception", data, TrainConfig(epochs=preset.perception_epochs, seed=seed), labels
            )
            control = TrainJob(
                "control",
                data,
                TrainConfig(epochs=preset.control_epochs, seed=seed, patience=5, commands=True),
                labels,
                perception=perception,
            )
            out.append((seed, name, control))
    return out


def run_comparison(
    request: ComparisonRequest,
    table: RemappingTable,
    data: Path | None,
    workdir: Path,
    progress,
    data_dir: Path,
) -> dict[str, Any]:
    """Table II for `table` on `data` (default: the preset's simulated CoRL2017 split); models
    come from the cache under `data_dir` and train there when missing."""
    preset = PRESETS[request.preset]
    workdir.mkdir(parents=True, exist_ok=True)
    if data is None:
        data = preset_data(request.preset, request.seed, data_dir, within(progress, 0, 0.1))
    require_split(data, "test")
    cache = ModelCache.default(data_dir)
    jobs = comparison_jobs(request, table, data)
    trained = cache.ensure([job for _, _, job in jobs], within(progress, 0.1, 0.7))
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in MODELS}
    errors: dict[str, dict[str, list[np.ndarray]]] = {
        name: {key: [] for key in MSE_SPLITS} for name in MODELS
    }
    models = []
    for k, (seed, name, job) in enumerate(jobs):
        progress(0.7 + 0.3 * k / len(jobs), f"seed {seed}: {name} closed loop")
        perception, control = cache.fetch(job.perception), cache.fetch(job)
        models += [perception.path.stem, control.path.stem]
        for key, split in MSE_SPLITS.items():
            errors[name][key].append(squared_errors(control, data, split, perception))
        drive_dir = workdir / f"seed{seed}-{name}"
        store = ModelStore(drive_dir / "models")
        for checkpoint in (perception, control):
            target = store.path(checkpoint.kind, job.remapping.name)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(checkpoint.path, target)
        drive = drive_learned(
            DriveSpec(km=preset.km, seed=seed, remapping=job.remapping.name, timeout_s=10.0),
            Settings(data_dir=drive_dir, shipped_models=False),
            lambda line: None,
        )
        runs[name].append(
            {
                **{key: float(errors[name][key][-1].mean()) for key in MSE_SPLITS},
                "pixel_accuracy": perception.metrics["pixel_accuracy"],
                "miou": perception.metrics["miou"],
                "closed_loop": drive,
            }
        )
    rows = [
        summarise(name, table.name if name == "remapped" else "identity", values)
        for name, values in runs.items()
    ]
    result = {
        "remapping": table.name,
        "seeds": training_seeds(request.seed, request.seeds, request.preset),
        "preset": request.preset,
        "rows": rows,
        "differences": differences(runs, errors),
        "models": models,
        "trained": trained,
    }
    table_figure(result, workdir / "figure.png")
    progress(1.0, "done")
    return result


def verdict(metric: str, difference: float, ci: list[float] | None, baseline: float) -> str:
    """One line, by the rule of TOLERANCES."""
    better, tolerance, relative = TOLERANCES[metric]
    if relative:
        tolerance *= abs(baseline)
    if ci is None:
        return "one seed: no interval, no verdict"
    lo, hi = ci
    worse_end = hi if better < 0 else -lo  # how much worse, at the interval's worse end
    if lo <= 0 <= hi:
        if worse_end <= tolerance:
            return f"no measurable degradation (within {tolerance:.3g})"
        return f"inconclusive: the interval reaches {worse_end:.3g} worse, beyond {tolerance:.3g}"
    degraded = (lo > 0) == (better < 0)
    return "degraded" if degraded else "improved"


def differences(
    runs: dict[str, list[dict[str, Any]]], errors: dict[str, dict[str, list[np.ndarray]]]
) -> list[dict[str, Any]]:
    """Remapped minus all labels, paired by seed (and, for the MSEs, by frame)."""
    out = []
    for metric in (*MSE_SPLITS, *DRIVE_METRICS):
        if metric in MSE_SPLITS:
            treated = np.stack(errors["remapped"][metric])
            control = np.stack(errors["all_labels"][metric])
            found = paired_difference(treated, control, by_frame=True)
            baseline = float(control.mean())
        else:
            treated = np.array([r["closed_loop"][metric] for r in runs["remapped"]])
            control = np.array([r["closed_loop"][metric] for r in runs["all_labels"]])
            found = paired_difference(treated, control, by_frame=False)
            baseline = float(control.mean())
        out.append(
            {
                "metric": metric,
                "all_labels": baseline,
                **found,
                "verdict": verdict(metric, found["difference"], found["ci"], baseline),
            }
        )
    return out


def summarise(model: str, remapping: str, values: list[dict[str, Any]]) -> dict[str, Any]:
    row: dict[str, Any] = {"model": model, "remapping": remapping}
    for key in ROW_METRICS:
        numbers = [v[key] for v in values if v[key] is not None]
        row[key] = float(np.mean(numbers)) if numbers else None
        row[f"{key}_std"] = float(np.std(numbers)) if len(numbers) > 1 else None
    row["closed_loop"] = {
        key: float(np.mean([v["closed_loop"][key] for v in values])) for key in DRIVE_METRICS
    }
    row["closed_loop_std"] = {
        key: float(np.std([v["closed_loop"][key] for v in values])) if len(values) > 1 else None
        for key in DRIVE_METRICS
    }
    row["closed_loop"]["distance_km"] = float(
        np.sum([v["closed_loop"]["distance_km"] for v in values])
    )
    return row


def table_figure(result: dict[str, Any], path: Path) -> None:
    """Table II as a picture: control MSE (1e-3) per split, perception mIoU, closed loop."""
    header = ["model", "train", "val", "test", "mIoU", "in lane", "RMS lat. m"]
    cells = []
    for row in result["rows"]:

        def mse(key: str, row: dict = row) -> str:
            return "-" if row[key] is None else f"{row[key] * 1e3:.2f}"

        cells.append(
            [
                row["model"],
                mse("train_mse"),
                mse("val_mse"),
                mse("test_mse"),
                f"{row['miou']:.2f}",
                f"{row['closed_loop']['time_in_lane']:.0%}",
                f"{row['closed_loop']['rms_lateral_m']:.2f}",
            ]
        )
    fig, ax = plt.subplots(figsize=(7, 1.4))
    ax.axis("off")
    ax.table(cellText=cells, colLabels=header, loc="center").scale(1, 1.4)
    ax.set_title(
        f"Table II: control MSE (1e-3) with all labels vs {result['remapping']}, "
        f"{len(result['seeds'])} seed(s), preset {result['preset']}",
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
