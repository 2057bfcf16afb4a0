"""Fig. 3: Grad-CAM heat on frames that span the steering range, split into the heat pushing the
steer right and the heat pushing it left, beside the semantic map; and the sanity check that the
maps depend on the trained weights (Adebayo et al. 2018, "Sanity checks for saliency maps")."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure
from torch import nn

from services.core.labels import CARLA_LABELS, LabelSet, colourise
from services.studies.gradcam import (
    empty_maps,
    gradcam_targets,
    randomised_copy,
    rank_correlation,
)
from services.studies.results import EmptyMaps, SanityCheck

# Above this the randomised network's maps still rank pixels like the trained one's: the maps
# would then show the architecture or the input, not what training learnt.
SANITY_MAX_SPEARMAN = 0.5
AHEAD_TOP = 0.3  # the rows above the region ahead of the car: the CoRL2017 crop's horizon


def vehicles_ahead(semantic: np.ndarray, labels: LabelSet = CARLA_LABELS) -> np.ndarray:
    """(N,) Vehicles pixels in the region ahead of the car: central third of columns, rows below
    `AHEAD_TOP`."""
    _, height, width = semantic.shape
    ahead = semantic[:, int(AHEAD_TOP * height) :, width // 3 : 2 * width // 3]
    return (ahead == labels.by_name("Vehicles").id).sum(axis=(1, 2))


def pick_frames(
    steer: np.ndarray, semantic: np.ndarray, labels: LabelSet = CARLA_LABELS
) -> list[tuple[int, str]]:
    """Up to 4 (index, why), in the figure's order: "left turn" (most negative steer),
    "straight" (smallest |steer|), "right turn" (most positive steer), "vehicle ahead" (most
    Vehicles pixels ahead, up to half of that region). A reason with no frame to show it is
    skipped (no negative steer, no vehicle ahead, ...); no frame is shown twice."""
    steer = np.asarray(steer, dtype=np.float64)
    if len(steer) != len(semantic):
        raise ValueError(f"{len(steer)} steers for {len(semantic)} semantic maps")
    vehicles = vehicles_ahead(np.asarray(semantic), labels)
    used: set[int] = set()

    def best(score: np.ndarray, allowed: np.ndarray) -> int | None:
        """Index of the highest score among allowed, unused frames."""
        candidates = [i for i in np.argsort(-score, kind="stable") if allowed[i] and i not in used]
        if not candidates:
            return None
        used.add(int(candidates[0]))
        return int(candidates[0])

    # the turns first: "straight" must not take the only left or right turn there is
    chosen = {
        "left turn": best(-steer, steer < 0),
        "right turn": best(steer, steer > 0),
    }
    chosen["straight"] = best(-np.abs(steer), np.ones(len(steer), bool))
    # a car ahead, not the camera inside one: at most half of the region ahead
    _, height, width = semantic.shape
    region = (height - int(AHEAD_TOP * height)) * (width // 3)
    chosen["vehicle ahead"] = best(
        vehicles.astype(np.float64), (vehicles > 0) & (vehicles <= region // 2)
    )
    order = ("left turn", "straight", "right turn", "vehicle ahead")
    return [(chosen[why], why) for why in order if chosen[why] is not None]


def sanity_check(
    model: nn.Module, layer: nn.Module, rgb_tensor_batch: torch.Tensor, seed: int = 0
) -> SanityCheck:
    """Mean Spearman rank correlation between the |steer| heat of `model` and of a copy with
    randomised weights, on one batch (the caller keeps it modest, at most 64 frames).

    Only frames whose trained map has heat are compared: an empty trained map correlates 0 with
    anything and would pass the check without testing it. The randomised network's maps are often
    empty after the ReLU, so the correlation of the maps before it comes too."""
    randomised = randomised_copy(model, seed)
    # the same layer in the copy, found by its name in the original
    name = next(n for n, m in model.named_modules() if m is layer)
    randomised_layer = randomised.get_submodule(name)

    def magnitude(net: nn.Module, net_layer: nn.Module, relu: bool) -> np.ndarray:
        return gradcam_targets(net, net_layer, rgb_tensor_batch, relu)["magnitude"].numpy()

    trained = magnitude(model, layer, relu=True)
    random = magnitude(randomised, randomised_layer, relu=True)
    has_heat = trained.reshape(len(trained), -1).max(axis=1) > 0
    frames = int(has_heat.sum())
    spearman = rank_correlation(trained[has_heat], random[has_heat]) if frames else 0.0
    return SanityCheck(
        spearman=spearman,
        passes=frames > 0 and spearman < SANITY_MAX_SPEARMAN,
        rule=(
            "passes when the mean Spearman rank correlation between the |steer| Grad-CAM maps of "
            f"the trained network and of the same network with randomised weights (seed {seed}) "
            f"is below {SANITY_MAX_SPEARMAN} (Adebayo et al. 2018), over the frames whose "
            "trained map has heat; fails when none has"
        ),
        frames=frames,
        empty_trained=empty_maps(trained),
        empty_randomised=empty_maps(random),
        spearman_before_relu=rank_correlation(
            magnitude(model, layer, relu=False), magnitude(randomised, randomised_layer, relu=False)
        ),
    )


def _overlay(ax, rgb: np.ndarray, heat: np.ndarray, vmax: float, title: str) -> None:
    ax.imshow(rgb)
    ax.imshow(heat, cmap="jet", alpha=0.45, vmin=0.0, vmax=vmax)
    ax.set_title(title, fontsize=6)


def fig3(
    rgb: np.ndarray,
    semantic: np.ndarray,
    steer: np.ndarray,
    parts: dict[str, np.ndarray],
    picks: list[tuple[int, str]],
    path: Path,
    empty: EmptyMaps | None = None,
) -> None:
    """One row per picked frame: RGB + heat pushing right, RGB + heat pushing left, semantic map.
    Both heat panels of a row share one colour scale, so their strengths compare. `empty` (maps
    with no heat per target, and the "frames" they were counted over) goes into the suptitle."""
    if not picks:
        raise ValueError("no frames to show")
    fig = Figure(figsize=(9, 1.9 * len(picks)))
    axes = fig.subplots(len(picks), 3, squeeze=False)
    for row, (i, why) in enumerate(picks):
        right, left = parts["right"][i], parts["left"][i]
        peak = float(max(right.max(), left.max()))
        vmax = peak if peak > 0 else 1.0  # an empty row is drawn as empty, not as noise
        frame = f"{why}, steer {float(steer[i]):+.2f}"
        for column, (heat, side, part) in enumerate(
            ((right, "right", "positive"), (left, "left", "negative"))
        ):
            note = " (empty)" if heat.max() <= 0 else ""
            title = f"{frame}:\nheat pushing {side} (signed target, {part} part){note}"
            _overlay(axes[row][column], rgb[i], heat, vmax, title)
        axes[row][2].imshow(colourise(semantic[i]))
        axes[row][2].set_title(f"{frame}:\nsemantic map (ground truth)", fontsize=6)
        for ax in axes[row]:
            ax.set_xticks([])
            ax.set_yticks([])
    title = "Grad-CAM at layer 7; colour scale shared within a row"
    if empty:
        counts = f"magnitude {empty.magnitude}, right {empty.right}, left {empty.left}"
        title += f"\nempty maps (no heat left after the ReLU) of {empty.frames} maps: {counts}"
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
