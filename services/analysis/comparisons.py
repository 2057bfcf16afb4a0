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

from services.core.datasets import DatasetWriter  # noqa: E402
from services.core.labels import IDENTITY, RemappingTable  # noqa: E402
from services.core.schemas import DEFAULT_PAINT  # noqa: E402
from services.core.settings import Settings  # noqa: E402
from services.drive import DriveSpec, drive_learned  # noqa: E402
from services.models.store import ModelStore  # noqa: E402
from services.models.train import TrainConfig, train  # noqa: E402
from services.simulator.collect import collect, corl2017_specs, corl2017_split  # noqa: E402

PRESETS: dict[str, dict[str, float]] = {
    "smoke": {"frames": 250, "episode_frames": 50, "epochs": 2, "control_epochs": 5, "km": 0.03},
    "default": {
        "frames": 3000,
        "episode_frames": 150,
        "epochs": 8,
        "control_epochs": 30,
        "km": 1.0,
    },
    "paper": {
        "frames": 20000,
        "episode_frames": 200,
        "epochs": 30,
        "control_epochs": 60,
        "km": 5.0,
    },
}
ROW_METRICS = ("train_mse", "val_mse", "test_mse", "pixel_accuracy", "miou")
DRIVE_METRICS = ("time_in_lane", "rms_lateral_m", "lane_departures", "offroad_events")


def simulate_corl2017(
    preset: dict, seed: int, out: Path, progress, paint: str = DEFAULT_PAINT
) -> Path:
    """Town01 train/val under the training weathers, Town02 test under the test weathers."""
    specs = corl2017_specs(
        int(preset["frames"]),
        max(20, int(preset["frames"]) // 4),
        seed,
        episode_frames=int(preset["episode_frames"]),
        noise=0.3,
        paint=paint,
    )
    total = sum(s.frames for s in specs)
    done, episodes = 0, 0
    with DatasetWriter(
        out, specs[0].render_camera, seed=seed, source="slr comparison", paint=specs[0].paint
    ) as writer:
        for spec in specs:
            base_e, base_f = episodes, done
            collect(
                spec,
                lambda f, e, b=base_e: writer.append_frame(f, b + e, corl2017_split(f.town, e)),
                progress=lambda n, b=base_f: progress(0.15 * (b + n) / total, "simulating"),
            )
            done += spec.frames
            episodes += spec.episodes
    return out


def run_comparison(
    request: dict[str, Any], table: RemappingTable, workdir: Path, progress
) -> dict[str, Any]:
    preset = PRESETS[request["preset"]]
    seeds = list(range(int(request.get("seeds", 1))))
    workdir.mkdir(parents=True, exist_ok=True)
    data = (
        Path(request["dataset_path"])
        if request.get("dataset_path")
        else simulate_corl2017(preset, int(request.get("seed", 0)), workdir / "data.h5", progress)
    )
    runs: dict[str, list[dict[str, Any]]] = {"all_labels": [], "remapped": []}
    steps = len(seeds) * 2
    step = 0
    for seed in seeds:
        for name, labels in (("all_labels", IDENTITY), ("remapped", table)):
            base = 0.15 + 0.85 * step / steps
            span = 0.85 / steps
            progress(base, f"seed {seed}: {name} perception")
            store = ModelStore(workdir / f"seed{seed}-{name}" / "models")
            config = TrainConfig(epochs=int(preset["epochs"]), seed=seed)
            perception, _ = train(
                "perception", data, store.path("perception", labels.name), config, remapping=labels
            )
            progress(base + span * 0.6, f"seed {seed}: {name} control")
            control, _ = train(
                "control",
                data,
                store.path("control", labels.name),
                TrainConfig(epochs=int(preset["control_epochs"]), seed=seed, patience=5),
                remapping=labels,
                perception=perception,
            )
            progress(base + span * 0.8, f"seed {seed}: {name} closed loop")
            drive = drive_learned(
                DriveSpec(km=float(preset["km"]), seed=seed, remapping=labels.name, timeout_s=10.0),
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
        "preset": request["preset"],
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
