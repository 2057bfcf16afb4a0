"""Figures shared by the REST service and `slr reproduce`."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from services.core.labels import RemappingTable, colourise


def remapping_samples(
    town: str = "Town01", ticks: int = 121, every: int = 60
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Fig. 5's sample frames: (RGB, semantic map) every `every` ticks of an expert drive
    under ClearNoon, deterministic."""
    from services.simulator.town import load_town
    from services.simulator.weather import WEATHERS
    from services.simulator.world import World

    world = World(load_town(town, 0), seed=0, vehicles=10, pedestrians=10)
    world.start_episode(WEATHERS[1], noisy=False)
    samples = []
    for tick in range(ticks):
        frame = world.observe(render=tick % every == 0)
        if frame is not None:
            samples.append((frame.rgb, frame.semantic))
        world.advance()
    return samples


def remapping_figure(
    samples: list[tuple[np.ndarray, np.ndarray]], table: RemappingTable, path: Path | None = None
) -> bytes:
    """Fig. 5: RGB, the 13-label map and the table's remapped map for sample frames; the PNG
    bytes (also written to `path` when given)."""
    fig = Figure(figsize=(9, 1.6 * len(samples)))
    axes = fig.subplots(len(samples), 3, squeeze=False)
    for r, (rgb, semantic) in enumerate(samples):
        images = (rgb, colourise(semantic), colourise(table.apply(semantic), table.target_labels))
        for c, image in enumerate(images):
            axes[r][c].imshow(image)
            axes[r][c].set_xticks([])
            axes[r][c].set_yticks([])
    k = len(table.target_labels)
    for c, title in enumerate(("RGB", "13 labels", f"remapped: {table.name} ({k} labels)")):
        axes[0][c].set_title(title, fontsize=8)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120)
    png = buffer.getvalue()
    if path is not None:
        Path(path).write_bytes(png)
    return png
