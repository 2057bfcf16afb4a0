"""Figures shared by the REST service and `slr reproduce`."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from services.core.labels import RemappingTable, colourise  # noqa: E402


def remapping_figure(
    samples: list[tuple[np.ndarray, np.ndarray]], table: RemappingTable, path: Path | None = None
) -> bytes:
    """Fig. 5: RGB, the 13-label map and the table's remapped map for sample frames; the PNG
    bytes (also written to `path` when given)."""
    fig, axes = plt.subplots(len(samples), 3, figsize=(9, 1.6 * len(samples)), squeeze=False)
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
    plt.close(fig)
    png = buffer.getvalue()
    if path is not None:
        Path(path).write_bytes(png)
    return png
