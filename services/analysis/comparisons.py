"""Table II: for a remapping, perception trained with all 13 labels and with the remapped set
on the same data and seed, control trained on each one's latents; train/val/test MSE of control,
perception quality, and the closed loop, over one or more seeds (mean and std)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from services.analysis.api import ComparisonRequest  # noqa: E402
from services.analysis.presets import PRESETS, PresetName  # noqa: E402
from services.core.labels import IDENTITY, RemappingTable  # noqa: E402
from services.core.schemas import DEFAULT_PAINT  # noqa: E402
from services.core.settings import Settings  # noqa: E402
from services.drive import DriveSpec, drive_learned  # noqa: E402
from services.models.store import ModelStore  # noqa: E402
from services.models.train import TrainConfig, train  # noqa: E402
from services.simulator.collect import corl2017_specs, write_dataset  # noqa: E402

ROW_METRICS = ("train_mse", "val_mse", "test_mse", "pixel_accuracy", "miou")
DRIVE_METRICS = ("time_in_lane", "rms_lateral_m", "lane_departures", "offroad_events")


def simulate_corl2017(
    preset: PresetName, seed: int, out: Path, progress, paint: str = DEFAULT_PAINT
) -> Path:
    """Town01 train/val under the training weathers, Town02 test under the test weathers."""
    p = PRESETS[preset]
    specs = corl2017_specs(
        p.frames,
        max(20, p.frames // 4),
        seed,
        episode_frames=p.episode_frames,
        noise=p.collect_noise,
        paint=paint,
    )
    write_dataset(
        specs,
        out,
        source="slr comparison",
        split_rule="corl2017",
        progress=lambda done, total: progress(0.15 * done / total, "simulating"),
    )
    return out


def run_comparison(
    request: ComparisonRequest,
    table: RemappingTable,
    data: Path | None,
    workdir: Path,
    progress,
) -> dict[str, Any]:
    """Table II for `table` on `data` (default: the preset's simulated CoRL2017 split)."""
    preset = PRESETS[request.preset]
    seeds = list(range(request.seeds))
    workdir.mkdir(parents=True, exist_ok=True)
    if data is None:
        data = simulate_corl2017(request.preset, request.seed, workdir / "data.h5", progress)
    runs: dict[str, list[dict[str, Any]]] = {"all_labels": [], "remapped": []}
    steps = len(seeds) * 2
    step = 0
    for seed in seeds:
        for name, labels in (("all_labels", IDENTITY), ("remapped", table)):
            base = 0.15 + 0.85 * step / steps
            span = 0.85 / steps
            progress(base, f"seed {seed}: {name} perception")
            store = ModelStore(workdir / f"seed{seed}-{name}" / "models")
            config = TrainConfig(epochs=preset.perception_epochs, seed=seed)
            perception, _ = train(
                "perception", data, store.path("perception", labels.name), config, remapping=labels
            )
            progress(base + span * 0.6, f"seed {seed}: {name} control")
            control, _ = train(
                "control",
                data,
                store.path("control", labels.name),
                TrainConfig(epochs=preset.control_epochs, seed=seed, patience=5),
                remapping=labels,
                perception=perception,
            )
            progress(base + span * 0.8, f"seed {seed}: {name} closed loop")
            drive = drive_learned(
                DriveSpec(km=preset.km, seed=seed, remapping=labels.name, timeout_s=10.0),
                Settings(data_dir=workdir / f"seed{seed}-{name}", shipped_models=False),
                lambda line: None,
            )
            runs[name].append(
                {
                    "train_mse": control.metrics["train_loss"],
                    "val_mse": control.metrics["val_loss"],
                    "test_mse": control.metrics.get("test_loss"),
                    "pixel_accuracy": perception.metrics["pixel_accuracy"],
                    "miou": perception.metrics["miou"],
                    "closed_loop": drive,
                }
            )
            step += 1
    rows = [
        summarise(name, table.name if name == "remapped" else "identity", values)
        for name, values in runs.items()
    ]
    result = {
        "remapping": table.name,
        "seeds": len(seeds),
        "preset": request.preset,
        "rows": rows,
    }
    table_figure(result, workdir / "figure.png")
    progress(1.0, "done")
    return result


def summarise(model: str, remapping: str, values: list[dict[str, Any]]) -> dict[str, Any]:
    row: dict[str, Any] = {"model": model, "remapping": remapping}
    for key in ROW_METRICS:
        numbers = [v[key] for v in values if v[key] is not None]
        row[key] = float(np.mean(numbers)) if numbers else None
        row[f"{key}_std"] = float(np.std(numbers)) if len(numbers) > 1 else None
    row["closed_loop"] = {
        key: float(np.mean([v["closed_loop"][key] for v in values])) for key in DRIVE_METRICS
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
        f"{result['seeds']} seed(s), preset {result['preset']}",
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
