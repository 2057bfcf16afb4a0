"""`slr fidelity`: how alike are the label statistics of two datasets (simulated, recorded or
imported real CARLA data), of any size and camera?

Both are resampled to a common frame: where the cameras share their horizontal field of view
and mount, the rows both see (by ray elevation, so a CIL 200x88 crop and a full 800x600 frame
meet on CIL's rows 115..510) at the smaller of their resolutions, each pixel taking the label at
its centre (nearest neighbour); otherwise whole frames, resized, with a note. Then, over every
frame and unmasked pixel: each label's pixel share overall and in 8 horizontal bands, RoadLines
pixels per Roads pixel in the lower half, how often each label appears in a frame, the boundary
length per frame between the pairs that steer a car, the steering distribution where both have
steering, and a Jensen-Shannon divergence (base 2, 0 = alike, 1 = disjoint) per band and overall.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from services.core.camera import Camera
from services.core.datasets import Dataset
from services.core.importers import hood_pixels
from services.core.labels import CARLA_LABELS, NUM_CARLA_LABELS

BANDS = 8
CHUNK_FRAMES = 256
L = {label.name: label.id for label in CARLA_LABELS}
BOUNDARY_PAIRS = (("Roads", "RoadLines"), ("Roads", "Sidewalks"), ("Roads", "Vehicles"))
STEER_BINS = np.linspace(-1.0, 1.0, 21)
HOOD_LABELS = (L["None"], L["Vehicles"])  # importers set the hood to None; raw data: Vehicles
FramesRead = Callable[[int, int], None]  # frames read so far, of all there are


class FidelityError(ValueError):
    """Datasets that cannot be compared; the message says which and why."""


@dataclass(frozen=True)
class CommonFrame:
    width: int
    height: int
    elevation: tuple[float, float] | None  # (top, bottom) as tan below the optical axis
    note: str = ""

    def sampling(self, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of `camera`'s frame that the common frame's pixel centres sample."""
        j = (np.arange(self.width) + 0.5) / self.width
        cols = np.minimum((j * camera.width).astype(np.int64), camera.width - 1)
        i = (np.arange(self.height) + 0.5) / self.height
        if self.elevation is None:
            rows = (i * camera.height).astype(np.int64)
        else:
            cy, fy = camera.principal_point[1], camera.focal_y_px
            top, bottom = self.elevation
            rows = np.floor(cy + fy * (top + i * (bottom - top))).astype(np.int64)
        return np.clip(rows, 0, camera.height - 1), cols


def elevation_range(camera: Camera) -> tuple[float, float]:
    cy, fy = camera.principal_point[1], camera.focal_y_px
    return -cy / fy, (camera.height - cy) / fy


def common_frame(a: Camera, b: Camera, size: tuple[int, int] | None = None) -> CommonFrame:
    """The view both cameras share, at the smaller resolution (or `size`)."""
    mount = ("fov_deg", "x_m", "z_m", "pitch_deg")
    differ = [k for k in mount if not math.isclose(getattr(a, k), getattr(b, k), abs_tol=1e-6)]
    if differ:
        width, height = size or (min(a.width, b.width), min(a.height, b.height))
        note = f"cameras differ in {', '.join(differ)}: whole frames are compared, resized"
        return CommonFrame(width, height, None, note)
    (ta, ba), (tb, bb) = elevation_range(a), elevation_range(b)
    top, bottom = max(ta, tb), min(ba, bb)
    if bottom <= top:
        raise FidelityError("the two cameras see no common rows")
    rows = min(round((bottom - top) * c.focal_y_px) for c in (a, b))
    width, height = size or (min(a.width, b.width), max(1, rows))
    return CommonFrame(width, height, (top, bottom))


@dataclass
class LabelStats:
    """What one dataset's frames add up to in the common frame."""

    name: str
    frames: int = 0
    pixels: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (13, H, W) counts
    presence: np.ndarray = field(default_factory=lambda: np.zeros(NUM_CARLA_LABELS, np.int64))
    boundaries: np.ndarray = field(default_factory=lambda: np.zeros(len(BOUNDARY_PAIRS)))
    steer: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))

    def add(self, labels: np.ndarray, keep: np.ndarray) -> None:
        """(N, H, W) labels in the common frame and the pixels that count."""
        n, h, w = labels.shape
        if not self.pixels.size:
            self.pixels = np.zeros((NUM_CARLA_LABELS, h, w), np.int64)
        flat = np.where(keep, labels, NUM_CARLA_LABELS).reshape(n, -1)  # masked: bin 13
        codes = flat + (NUM_CARLA_LABELS + 1) * np.arange(h * w)
        counts = np.bincount(codes.ravel(), minlength=(NUM_CARLA_LABELS + 1) * h * w)
        self.pixels += counts.reshape(h, w, NUM_CARLA_LABELS + 1)[..., :-1].transpose(2, 0, 1)
        seen = np.zeros((n, NUM_CARLA_LABELS + 1), bool)
        seen[np.repeat(np.arange(n), h * w), flat.ravel()] = True
        self.presence += seen[:, :-1].sum(0)
        for k, pair in enumerate(BOUNDARY_PAIRS):
            self.boundaries[k] += boundary_pixels(labels, keep, *(L[p] for p in pair))
        self.frames += n


def boundary_pixels(labels: np.ndarray, keep: np.ndarray, a: int, b: int) -> int:
    """Neighbouring pixel pairs (4-connectivity, both unmasked) of which one is a, one b."""
    total = 0
    for x, y, kx, ky in (
        (labels[:, :, 1:], labels[:, :, :-1], keep[:, :, 1:], keep[:, :, :-1]),
        (labels[:, 1:], labels[:, :-1], keep[:, 1:], keep[:, :-1]),
    ):
        pair = ((x == a) & (y == b)) | ((x == b) & (y == a))
        total += int((pair & kx & ky).sum())
    return total


def js_divergence(p: np.ndarray, q: np.ndarray) -> float:
    """Jensen-Shannon divergence of two count vectors, base 2 (0 alike .. 1 disjoint)."""
    p, q = np.asarray(p, np.float64), np.asarray(q, np.float64)
    if p.sum() == 0 or q.sum() == 0:
        return float("nan")
    p, q = p / p.sum(), q / q.sum()
    m = (p + q) / 2

    def kl(x: np.ndarray) -> float:
        nz = x > 0
        return float((x[nz] * np.log2(x[nz] / m[nz])).sum())

    return max(0.0, (kl(p) + kl(q)) / 2)


def gather(
    ds: Dataset,
    frame: CommonFrame,
    name: str,
    mask_rows_below: int | None,
    mask_hood: bool,
    progress: Callable[[int], None],
) -> LabelStats:
    rows, cols = frame.sampling(ds.camera)
    stats = LabelStats(name)
    keep_rows = np.ones((frame.height, frame.width), bool)
    if mask_rows_below is not None:
        keep_rows[mask_rows_below:] = False
    data = ds.file["semantic"]
    for start in range(0, len(ds), CHUNK_FRAMES):
        chunk = data[start : start + CHUNK_FRAMES]
        labels = chunk[:, rows[:, None], cols[None, :]]
        keep = np.broadcast_to(keep_rows, labels.shape)
        if mask_hood:
            keep = keep & ~np.stack([hood_pixels(m, HOOD_LABELS) for m in labels])
        stats.add(labels, keep)
        progress(len(chunk))
    steer = ds.column("steer").astype(np.float32)
    stats.steer = steer[np.isfinite(steer)]
    return stats


def summary(stats: LabelStats, height: int) -> dict[str, Any]:
    per_label = stats.pixels.sum((1, 2))
    total = max(1, int(per_label.sum()))
    lower = stats.pixels[:, height // 2 :].sum((1, 2))
    bands = band_counts(stats.pixels)
    out: dict[str, Any] = {
        "name": stats.name,
        "frames": stats.frames,
        "pixels": int(per_label.sum()),
        "share": {lab.name: float(per_label[lab.id] / total) for lab in CARLA_LABELS},
        "band_share": [
            {lab.name: float(b[lab.id] / max(1, b.sum())) for lab in CARLA_LABELS} for b in bands
        ],
        "road_lines_per_road_lower_half": float(lower[L["RoadLines"]] / max(1, lower[L["Roads"]])),
        "presence": {
            lab.name: float(stats.presence[lab.id] / max(1, stats.frames)) for lab in CARLA_LABELS
        },
        "boundary_px_per_frame": {
            "|".join(pair): float(stats.boundaries[k] / max(1, stats.frames))
            for k, pair in enumerate(BOUNDARY_PAIRS)
        },
    }
    if len(stats.steer):
        out["steering"] = {
            "frames": len(stats.steer),
            "mean_abs": float(np.abs(stats.steer).mean()),
            "std": float(stats.steer.std()),
            "histogram": (np.histogram(stats.steer, STEER_BINS)[0] / len(stats.steer)).tolist(),
        }
    return out


def band_counts(pixels: np.ndarray) -> list[np.ndarray]:
    """Label counts of each of BANDS horizontal bands, top to bottom."""
    edges = np.linspace(0, pixels.shape[1], BANDS + 1).round().astype(int)
    return [pixels[:, edges[k] : edges[k + 1]].sum((1, 2)) for k in range(BANDS)]


def fidelity(
    path_a: Path,
    path_b: Path,
    out: Path | None = None,
    *,
    size: tuple[int, int] | None = None,
    mask_rows_below: int | None = None,
    mask_hood: bool = False,
    progress: FramesRead = lambda done, total: None,
) -> dict[str, Any]:
    """Compare two datasets' label statistics; writes fidelity.json, .md and .png to `out`."""
    paths = (Path(path_a), Path(path_b))
    names = [p.stem for p in paths]
    if names[0] == names[1]:
        names = [str(p) for p in paths]
    with Dataset(paths[0]) as a, Dataset(paths[1]) as b:
        for ds in (a, b):
            if not ds.has_semantic:
                raise FidelityError(f"{ds.path} has no semantic maps: fidelity compares labels")
            if not len(ds):
                raise FidelityError(f"{ds.path} has no frames")
        frame = common_frame(a.camera, b.camera, size)
        if mask_rows_below is not None and not 0 < mask_rows_below <= frame.height:
            raise FidelityError(
                f"--mask-rows-below {mask_rows_below} is outside the common frame's "
                f"{frame.height} rows"
            )
        total, done = len(a) + len(b), 0

        def step(n: int) -> None:
            nonlocal done
            done += n
            progress(done, total)

        stats = [
            gather(ds, frame, name, mask_rows_below, mask_hood, step)
            for ds, name in zip((a, b), names, strict=True)
        ]
        sources = [ds.info() for ds in (a, b)]
    result = compare(stats, frame, sources, mask_rows_below, mask_hood)
    if out is not None:
        write_outputs(result, stats, out)
    return result


def compare(stats, frame, sources, mask_rows_below, mask_hood) -> dict[str, Any]:
    a, b = stats
    bands_a, bands_b = band_counts(a.pixels), band_counts(b.pixels)
    edges = np.linspace(0, frame.height, BANDS + 1).round().astype(int)
    result: dict[str, Any] = {
        "common_frame": asdict(frame) | {"elevation": frame.elevation and list(frame.elevation)},
        "mask": {"rows_below": mask_rows_below, "hood": mask_hood},
        "datasets": [
            summary(s, frame.height)
            | {"source": src["source"], "paint": src["paint"], "camera": src["camera"]}
            for s, src in zip(stats, sources, strict=True)
        ],
        "js_divergence": {
            "overall": js_divergence(a.pixels.sum((1, 2)), b.pixels.sum((1, 2))),
            "bands": [
                {"rows": [int(edges[k]), int(edges[k + 1])], "js": js_divergence(pa, pb)}
                for k, (pa, pb) in enumerate(zip(bands_a, bands_b, strict=True))
            ],
        },
    }
    if len(a.steer) and len(b.steer):
        result["js_divergence"]["steering"] = js_divergence(
            np.histogram(a.steer, STEER_BINS)[0], np.histogram(b.steer, STEER_BINS)[0]
        )
    return result


def write_outputs(result: dict[str, Any], stats: list[LabelStats], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "fidelity.json").write_text(json.dumps(result, indent=2))
    (out / "fidelity.md").write_text(markdown(result))
    figure(result, stats, out / "fidelity.png")


def label_rows(result: dict[str, Any]) -> list[list[str]]:
    """Per label: share A, share B, B - A, presence A, presence B (as printed and in .md)."""
    a, b = result["datasets"]
    return [
        [
            lab.name,
            f"{a['share'][lab.name]:.2%}",
            f"{b['share'][lab.name]:.2%}",
            f"{b['share'][lab.name] - a['share'][lab.name]:+.2%}",
            f"{a['presence'][lab.name]:.0%}",
            f"{b['presence'][lab.name]:.0%}",
        ]
        for lab in CARLA_LABELS
    ]


def markdown(result: dict[str, Any]) -> str:
    a, b = result["datasets"]
    frame = result["common_frame"]
    js = result["js_divergence"]

    def table(header: list[str], rows: list[list[str]]) -> list[str]:
        return [
            "| " + " | ".join(header) + " |",
            "|" + "---|" * len(header),
            *("| " + " | ".join(r) + " |" for r in rows),
        ]

    where = (
        f"rows seen by both cameras (elevation tan {frame['elevation'][0]:.3f} .. "
        f"{frame['elevation'][1]:.3f})"
        if frame["elevation"]
        else frame["note"]
    )
    lines = [
        f"# Label fidelity: {a['name']} vs {b['name']}",
        "",
        f"- A: `{a['name']}`: {a['frames']} frames, {a['source']}, paint {a['paint'] or '?'}, "
        f"camera {a['camera']['kind']} {a['camera']['width']}x{a['camera']['height']}",
        f"- B: `{b['name']}`: {b['frames']} frames, {b['source']}, paint {b['paint'] or '?'}, "
        f"camera {b['camera']['kind']} {b['camera']['width']}x{b['camera']['height']}",
        f"- common frame {frame['width']}x{frame['height']}: {where}",
        f"- masked: rows from {result['mask']['rows_below']} down"
        if result["mask"]["rows_below"] is not None
        else "- masked: no rows",
        f"- ego hood masked: {'yes' if result['mask']['hood'] else 'no'}",
        "",
        f"Jensen-Shannon divergence of the label distributions: **{js['overall']:.4f}** overall "
        "(0 = alike, 1 = disjoint).",
        "",
        *table(
            ["label", "share A", "share B", "B - A", "in frames A", "in frames B"],
            label_rows(result),
        ),  # fmt: skip
        "",
        "## By band (top to bottom)",
        "",
        *table(
            ["band rows", "JS divergence", "RoadLines A", "RoadLines B", "Roads A", "Roads B"],
            [
                [
                    f"{band['rows'][0]}..{band['rows'][1]}",
                    f"{band['js']:.4f}",
                    *(f"{d['band_share'][k][n]:.2%}" for n in ("RoadLines",) for d in (a, b)),
                    *(f"{d['band_share'][k][n]:.2%}" for n in ("Roads",) for d in (a, b)),
                ]
                for k, band in enumerate(js["bands"])
            ],
        ),
        "",
        "## What steers a car",
        "",
        *table(
            ["measure", "A", "B"],
            [
                [
                    "RoadLines pixels per Roads pixel, lower half",
                    *(f"{d['road_lines_per_road_lower_half']:.4f}" for d in (a, b)),
                ],
                *(
                    [f"boundary {pair} (px per frame)"]
                    + [f"{d['boundary_px_per_frame'][pair]:.1f}" for d in (a, b)]
                    for pair in a["boundary_px_per_frame"]
                ),
            ],
        ),
        "",
    ]
    if "steering" in js:
        lines += [
            "## Steering",
            "",
            *table(
                ["measure", "A", "B"],
                [
                    ["mean abs steer", *(f"{d['steering']['mean_abs']:.4f}" for d in (a, b))],
                    ["std", *(f"{d['steering']['std']:.4f}" for d in (a, b))],
                    ["JS divergence of the histograms", f"{js['steering']:.4f}", ""],
                ],
            ),
            "",
        ]
    else:
        lines += ["Steering: not compared (a dataset has no steering).", ""]
    lines += ["![fidelity](fidelity.png)", ""]
    return "\n".join(lines)


def mean_label_map(pixels: np.ndarray) -> np.ndarray:
    """(H, W, 3) float: each pixel's label colours weighted by how often it shows each."""
    counts = pixels.transpose(1, 2, 0).astype(np.float64)
    total = counts.sum(-1, keepdims=True)
    colours = CARLA_LABELS.palette.astype(np.float64) / 255
    image = counts @ colours / np.maximum(total, 1)
    return np.where(total > 0, image, 0.5)  # masked pixels grey


def figure(result: dict[str, Any], stats: list[LabelStats], path: Path) -> None:
    a, b = result["datasets"]
    fig = Figure(figsize=(10, 7.2))
    grid = fig.add_gridspec(3, 2, height_ratios=[1.0, 1.1, 0.8])
    for c, (s, d) in enumerate(zip(stats, (a, b), strict=True)):
        ax = fig.add_subplot(grid[0, c])
        ax.imshow(mean_label_map(s.pixels), interpolation="nearest")
        ax.set_title(f"{d['name']}: mean label map ({d['frames']} frames)", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    ax = fig.add_subplot(grid[1, :])
    names = [lab.name for lab in CARLA_LABELS]
    x = np.arange(len(names))
    for k, (d, hatch) in enumerate(((a, ""), (b, "//"))):
        ax.bar(
            x + (k - 0.5) * 0.4,
            [d["share"][n] for n in names],
            0.4,
            color=[np.array(CARLA_LABELS.by_name(n).color) / 255 for n in names],
            edgecolor="black",
            linewidth=0.5,
            hatch=hatch,
        )
    ax.set_yscale("log")
    ax.set_xticks(x, names, rotation=45, fontsize=7)
    ax.set_ylabel("pixel share (log)", fontsize=8)
    ax.legend(
        handles=[
            Patch(facecolor="white", edgecolor="black", hatch=hatch, label=f"{key}: {d['name']}")
            for key, d, hatch in (("A", a, ""), ("B", b, "//"))
        ],
        fontsize=7,
    )
    ax = fig.add_subplot(grid[2, :])
    bands = result["js_divergence"]["bands"]
    ax.bar([f"{bd['rows'][0]}..{bd['rows'][1]}" for bd in bands], [bd["js"] for bd in bands])
    ax.set_ylabel("JS divergence", fontsize=8)
    ax.set_xlabel("band (rows of the common frame, top to bottom)", fontsize=8)
    ax.tick_params(labelsize=7)
    fig.suptitle(
        f"label fidelity: {a['name']} vs {b['name']} "
        f"(JS divergence {result['js_divergence']['overall']:.4f})",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
