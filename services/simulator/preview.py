"""Fig. 1 of the paper: the same poses under several weathers beside their semantic map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from services.core.labels import CARLA_LABELS, colourise
from services.simulator.collect import Snapshot
from services.simulator.render import Renderer
from services.simulator.weather import WEATHERS

PREVIEW_WEATHERS = (1, 3, 6, 8, 14)


def preview_grid(
    renderer: Renderer, snapshots: list[Snapshot], weathers=PREVIEW_WEATHERS, rows: int = 3
) -> tuple[list[list[np.ndarray]], list[np.ndarray]]:
    """Per pose: RGB under each weather, and the semantic map (the same under all of them)."""
    picks = snapshots[:: max(1, len(snapshots) // rows)][:rows]
    images, maps = [], []
    for snap in picks:
        row, semantic = [], None
        for w in weathers:
            rgb, semantic = renderer.render(snap.x, snap.y, snap.yaw, WEATHERS[w], snap.dynamic)
            row.append(rgb)
        images.append(row)
        maps.append(semantic)
    return images, maps


def write_preview(
    path: str | Path,
    renderer: Renderer,
    snapshots: list[Snapshot],
    weathers=PREVIEW_WEATHERS,
    title: str = "",
) -> Path:
    images, maps = preview_grid(renderer, snapshots, weathers)
    if not images:
        raise ValueError("no frames to preview")
    n_rows, n_cols = len(images), len(weathers) + 1
    h, w = images[0][0].shape[:2]
    fig = Figure(figsize=(2.6 * n_cols * w / 200 * 0.9 + 1, 2.6 * n_rows * h / 200 * 0.9 + 1.2))
    axes = fig.subplots(n_rows, n_cols, squeeze=False)
    for r in range(n_rows):
        for c in range(n_cols):
            ax = axes[r][c]
            ax.imshow(images[r][c] if c < len(weathers) else colourise(maps[r]))
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(
                    WEATHERS[weathers[c]].name if c < len(weathers) else "semantic (all weathers)",
                    fontsize=8,
                )
    present = sorted(set(np.unique(np.concatenate([m.ravel() for m in maps]))))
    handles = [
        Rectangle((0, 0), 1, 1, color=np.array(CARLA_LABELS[i].color) / 255) for i in present
    ]
    fig.legend(
        handles,
        [CARLA_LABELS[i].name for i in present],
        loc="lower center",
        ncol=min(7, len(present)),
        fontsize=7,
        frameon=False,
    )
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout(rect=(0, 0.06, 1, 0.95))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    return path
