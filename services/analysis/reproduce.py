"""`slr reproduce`: the whole paper in one run — data, both steering CNNs, Grad-CAM, label
removal, camouflage, the remapping picture (Fig. 5), Table II with the closed loop — written as
report.md (every figure and table, and where we agree with the paper or not) and results.json."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402

from services.analysis.api import ComparisonRequest, StudyRequest  # noqa: E402
from services.analysis.comparisons import run_comparison, simulate_corl2017  # noqa: E402
from services.analysis.fidelity import fidelity  # noqa: E402
from services.analysis.figures import remapping_figure  # noqa: E402
from services.analysis.presets import PresetName  # noqa: E402
from services.analysis.studies import run_study  # noqa: E402
from services.core.datasets import Dataset  # noqa: E402
from services.core.labels import PAPER, RemappingTable  # noqa: E402

PAPER_TOP = ["Sidewalks", "RoadLines", "Roads", "Fences"]  # Fig. 4's most important labels
PAPER_TABLE2 = {"all_labels": (5.68, 9.59, 9.15), "remapped": (4.64, 9.20, 9.11)}  # 1e-3
OTHER_PAINT = "carla09"  # the paint label removal is repeated under, beside the default


def remap_figure(data: Path, path: Path, table: RemappingTable = PAPER, samples: int = 3) -> None:
    """Fig. 5 from a dataset's frames."""
    with Dataset(data) as ds:
        picks = np.linspace(0, len(ds) - 1, samples).astype(int)
        rows = [ds.row(int(i)) for i in picks]
    remapping_figure([(r["rgb"], r["semantic"]) for r in rows], table, path)


def reproduce(preset: PresetName, out: Path, seed: int = 0, progress=lambda p, m: None) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    started = time.monotonic()

    def stage(name: str, share: tuple[float, float]):
        lo, hi = share

        def report(p: float, message: str) -> None:
            progress(lo + (hi - lo) * p, f"{name}: {message}")

        return report

    t = time.monotonic()
    data = simulate_corl2017(preset, seed, out / "data.h5", stage("data", (0.0, 0.08)))
    timings["data"] = time.monotonic() - t
    removal = StudyRequest(kind="label_removal", preset=preset, seed=seed)
    results: dict[str, Any] = {"preset": preset, "seed": seed}
    for name, request, share in (
        ("label_removal", removal, (0.08, 0.2)),
        ("camouflage", removal.model_copy(update={"perturbation": "camouflage"}), (0.2, 0.32)),
        ("gradcam", StudyRequest(kind="gradcam", preset=preset, seed=seed), (0.32, 0.42)),
    ):
        t = time.monotonic()
        results[name] = run_study(request, data, out / name, stage(name, share))
        timings[name] = time.monotonic() - t
    # The same recipe and seed under CARLA 0.9.5+'s paint: what the paint does to the answer.
    t = time.monotonic()
    data_other = simulate_corl2017(
        preset,
        seed,
        out / f"data_{OTHER_PAINT}.h5",
        stage(f"{OTHER_PAINT} data", (0.42, 0.45)),
        paint=OTHER_PAINT,
    )
    results[f"label_removal_{OTHER_PAINT}"] = run_study(
        removal,
        data_other,
        out / f"label_removal_{OTHER_PAINT}",
        stage(f"label removal, {OTHER_PAINT} paint", (0.45, 0.55)),
    )
    results["paint_fidelity"] = fidelity(data_other, data, out / "paint_fidelity")
    timings[f"label_removal_{OTHER_PAINT}"] = time.monotonic() - t
    t = time.monotonic()
    remap_figure(data, out / "fig5_remapping.png")
    results["table2"] = run_comparison(
        ComparisonRequest(remapping=PAPER.name, preset=preset, seed=seed),
        PAPER,
        data,
        out / "table2",
        stage("table2", (0.55, 1.0)),
    )
    timings["table2"] = time.monotonic() - t
    timings["total"] = time.monotonic() - started
    results["timings_s"] = timings
    with Dataset(data) as ds:
        results["data"] = ds.info() | {"path": str(data)}
    (out / "results.json").write_text(json.dumps(results, indent=2, default=str))
    (out / "report.md").write_text(report(results))
    return results


def paint_section(r: dict[str, Any]) -> str:
    """Label removal's ranking under the default paint beside the same run under the other."""
    other = {
        x["label"]: (k + 1, x["increase"])
        for k, x in enumerate(r[f"label_removal_{OTHER_PAINT}"]["labels"])
    }
    paint = r["paint_fidelity"]["datasets"]
    lines = [
        f"The same recipe and seed with CARLA 0.9.5+'s paint (one broken centre line): "
        f"RoadLines are {paint[0]['share']['RoadLines']:.2%} of pixels there against "
        f"{paint[1]['share']['RoadLines']:.2%} under {r['data']['paint']} "
        f"([fidelity](paint_fidelity/fidelity.md)).",
        "",
        f"| label | rank, {r['data']['paint']} | increase | rank, {OTHER_PAINT} | increase |",
        "|---|---|---|---|---|",
    ]
    for k, row in enumerate(r["label_removal"]["labels"]):
        rank, increase = other[row["label"]]
        lines.append(
            f"| {row['label']} | {k + 1} | {row['increase']:+.2e} | {rank} | {increase:+.2e} |"
        )
    return "\n".join(lines)


def report(r: dict[str, Any]) -> str:
    removal = [x["label"] for x in r["label_removal"]["labels"]]
    top = removal[:4]
    agree = sorted(set(top) & set(PAPER_TOP))
    rows = {row["model"]: row for row in r["table2"]["rows"]}
    base, remap = rows["all_labels"], rows["remapped"]
    degrade = remap["test_mse"] / base["test_mse"] if base["test_mse"] else float("nan")
    splits = r["data"].get("splits", {})

    def mse_row(name: str, row: dict) -> str:
        ours = " / ".join(f"{row[k] * 1e3:.2f}" for k in ("train_mse", "val_mse", "test_mse"))
        theirs = " / ".join(f"{v:.2f}" for v in PAPER_TABLE2[name])
        cl = row["closed_loop"]
        return (
            f"| {name} | {ours} | {theirs} | {row['miou']:.2f} | "
            f"{cl['time_in_lane']:.0%} | {cl['rms_lateral_m']:.2f} | "
            f"{cl['lane_departures']:.0f} |"
        )

    lines = [
        f"# slr reproduce — preset `{r['preset']}`, seed {r['seed']}",
        "",
        f"Data: {r['data']['frames']} frames of the embedded simulator, CoRL2017 splits "
        f"({', '.join(f'{k} {v}' for k, v in splits.items())}); Town01 trains, Town02 tests. "
        f"Took {r['timings_s']['total']:.0f} s "
        f"({', '.join(f'{k} {v:.0f} s' for k, v in r['timings_s'].items() if k != 'total')}).",
        "",
        "## Label removal (Fig. 4)",
        "",
        f"Baseline steering MSE {r['label_removal']['baseline_mse']:.2e}. Ranking by MSE "
        f"increase: {', '.join(removal)}.",
        "",
        "![label removal](label_removal/figure.png)",
        "",
        f"The paper finds {', '.join(PAPER_TOP)} most important. Our top four: "
        f"{', '.join(top)}; in common: {', '.join(agree) or 'none'}. "
        + (
            "This agrees with the paper."
            if len(agree) >= 2
            else "This does not agree well with the paper at this preset."
        ),
        "",
        f"## Label removal under {OTHER_PAINT} paint",
        "",
        paint_section(r),
        "",
        f"![label removal, {OTHER_PAINT} paint](label_removal_{OTHER_PAINT}/figure.png)",
        "",
        "## Camouflage",
        "",
        "Folding each label into its nearest look-alike instead of zeroing it: "
        + ", ".join(f"{x['label']} {x['increase']:+.1e}" for x in r["camouflage"]["labels"])
        + ".",
        "",
        "![camouflage](camouflage/figure.png)",
        "",
        "## Grad-CAM at layer 7 (Fig. 3)",
        "",
        "Labels ranked by mean heat (|steer| target): "
        + ", ".join(f"{x['label']} ({x['share']:.0%} of heat)" for x in r["gradcam"]["labels"][:6])
        + ".",
        "",
        "![grad-cam](gradcam/figure.png)",
        "",
        "## Remapping (Table I, Fig. 5)",
        "",
        "![remapping](fig5_remapping.png)",
        "",
        "## Table II",
        "",
        "Control MSE in 1e-3 (train / val / test), ours beside the paper's; perception mIoU; "
        "closed loop on Town02 (test weather 4).",
        "",
        "| model | ours | paper | mIoU | in lane | RMS lateral m | departures |",
        "|---|---|---|---|---|---|---|",
        mse_row("all_labels", base),
        mse_row("remapped", remap),
        "",
        "![table 2](table2/figure.png)",
        "",
        f"Remapped test MSE is {degrade:.2f}x the all-labels one. The paper's conclusion — "
        "remapping does not degrade control — "
        + ("holds here." if degrade <= 1.1 else "does not hold at this preset (ratio > 1.1).")
        + " Offline MSE and driving quality need not agree (Codevilla et al., ECCV 2018): both "
        "are reported.",
        "",
        "Caveats: the data is our embedded simulator, not CARLA; small presets train small "
        "models briefly, so rankings can move with the seed (run `--preset default`).",
    ]
    return "\n".join(lines) + "\n"
