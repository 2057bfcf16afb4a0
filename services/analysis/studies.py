"""Running a study end to end: data (simulated from the preset, or a stored dataset), the model
(trained for the study), the perturbation or attribution, the result and its figure."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from services.analysis.api import StudyRequest  # noqa: E402
from services.analysis.gradcam import gradcam_targets, heat_per_label  # noqa: E402
from services.analysis.label_removal import DEFAULT_CAMOUFLAGE, label_removal  # noqa: E402
from services.analysis.presets import PRESETS, PresetName  # noqa: E402
from services.core.labels import CARLA_LABELS, colourise  # noqa: E402
from services.core.schemas import CollectSpec  # noqa: E402
from services.models.train import TrainConfig, load_split, rgb_tensor, train  # noqa: E402
from services.simulator.collect import write_dataset  # noqa: E402
from services.simulator.weather import TRAIN_WEATHERS  # noqa: E402

Progress = Callable[[float, str], None]


def simulate_preset(preset: PresetName, seed: int, out: Path, progress: Progress) -> Path:
    """Town01 under the training weathers; every fifth episode is the evaluation split."""
    p = PRESETS[preset]
    spec = CollectSpec(
        frames=p.frames,
        seed=seed,
        town="Town01",
        weathers=TRAIN_WEATHERS,
        episode_frames=p.episode_frames,
        noise=p.collect_noise,
    )
    write_dataset(
        [spec],
        out,
        source=f"slr study preset {preset}",
        split_rule="corl2017",
        progress=lambda done, total: progress(0.3 * done / total, "simulating"),
    )
    return out


def run_study(
    request: StudyRequest, data: Path | None, workdir: Path, progress: Progress
) -> dict[str, Any]:
    """The study of `request` on `data` (default: the preset's simulated data)."""
    workdir.mkdir(parents=True, exist_ok=True)
    epochs = PRESETS[request.preset].study_epochs
    seed = request.seed
    if data is None:
        data = simulate_preset(request.preset, seed, workdir / "data.h5", progress)
    kind = "steering-semantic" if request.kind == "label_removal" else "steering-rgb"

    def on_train(epoch: int, step: int, info: dict) -> None:
        progress(0.3 + 0.5 * (epoch + step / info["steps"]) / epochs, f"training {kind}")

    checkpoint, _ = train(
        kind,
        data,
        workdir / f"{kind}.safetensors",
        TrainConfig(epochs=epochs, seed=seed, patience=epochs),
        on_progress=on_train,
    )
    evaluation = load_split(data, "val", needs_semantic=True)
    progress(0.85, "evaluating")
    if request.kind == "label_removal":
        camouflage = None
        if request.perturbation == "camouflage":
            camouflage = {**DEFAULT_CAMOUFLAGE, **(request.camouflage or {})}
        result = label_removal(
            checkpoint.model, evaluation.semantic, evaluation.steer, camouflage=camouflage
        ).to_dict()
        result["perturbation"] = request.perturbation
        removal_figure(result, workdir / "figure.png")
    else:
        result = gradcam_study(checkpoint.model, evaluation, workdir / "figure.png")
    result["model"] = {
        "kind": kind,
        "val_loss": checkpoint.metrics["val_loss"],
        "frames": {
            "train": checkpoint.provenance["split_frames"]["train"],
            "eval": len(evaluation),
        },
    }
    progress(1.0, "done")
    return result


def removal_figure(result: dict, path: Path) -> None:
    """Fig. 4: the MSE increase per removed label, sorted."""
    labels = result["labels"]
    fig, ax = plt.subplots(figsize=(8, 3.6))
    colours = [np.array(CARLA_LABELS.by_name(r["label"]).color) / 255 for r in labels]
    ax.bar(
        [r["label"] for r in labels],
        [r["increase"] for r in labels],
        color=colours,
        edgecolor="black",
        linewidth=0.5,
    )
    ax.set_ylabel("MSE increase")
    verb = "folded into another label" if result["perturbation"] == "camouflage" else "removed"
    ax.set_title(
        f"steering MSE increase when a label is {verb} (baseline {result['baseline_mse']:.2e})",
        fontsize=9,
    )
    ax.tick_params(axis="x", rotation=45, labelsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def gradcam_study(model, evaluation, path: Path, batch: int = 32) -> dict[str, Any]:
    rgb = rgb_tensor(evaluation.rgb, "cpu")
    out: dict[str, Any] = {}
    parts = [
        gradcam_targets(model, model.layer(7), rgb[i : i + batch])
        for i in range(0, len(rgb), batch)
    ]
    for target in ("signed", "magnitude"):
        heat = torch.cat([p[target] for p in parts]).numpy()
        ranked = heat_per_label(heat, evaluation.semantic)
        out[target] = {"labels": [r.__dict__ for r in ranked]}
        if target == "magnitude":
            overlay_figure(evaluation, heat, path)
    out["labels"] = out["magnitude"]["labels"]
    return out


def overlay_figure(evaluation, heat: np.ndarray, path: Path, samples: int = 4) -> None:
    """Fig. 3: Grad-CAM heat over sample frames, beside their semantic maps."""
    picks = np.linspace(0, len(heat) - 1, samples).astype(int)
    fig, axes = plt.subplots(samples, 2, figsize=(6, 1.5 * samples), squeeze=False)
    for row, i in enumerate(picks):
        axes[row][0].imshow(evaluation.rgb[i])
        axes[row][0].imshow(heat[i], cmap="jet", alpha=0.45)
        axes[row][1].imshow(colourise(evaluation.semantic[i]))
        for ax in axes[row]:
            ax.set_xticks([])
            ax.set_yticks([])
    axes[0][0].set_title("Grad-CAM (layer 7, |steer|)", fontsize=8)
    axes[0][1].set_title("semantic map", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
