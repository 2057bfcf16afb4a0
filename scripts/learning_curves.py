"""The Town02 benchmark against the frames control trained on, over training seeds: more of the
collector's frames, or DAgger rounds on top of a smaller collector set (docs/results.md).

    .venv/bin/python scripts/learning_curves.py run --data BIG.h5 --perception P.safetensors \
        --sizes 2400 4800 9600 --dagger-from 2400 --rounds 3 --seeds 1 2 3 --routes 5 --out DIR
    .venv/bin/python scripts/learning_curves.py figure OUT.png paper=DIR/curves.json ...
    .venv/bin/python scripts/learning_curves.py provenance OUT.png CONTROL.safetensors ...

`run` trains control on the first N training frames of `--data` for every size and seed, runs
DAgger from `--dagger-from` frames with the same seed, and benchmarks every checkpoint on the
same routes; every row is written to DIR/curves.json as it is measured. `provenance` draws the
Town01 drives a DAgger checkpoint's provenance records, driving nothing.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from services.driving.benchmark import BenchmarkSpec, run_benchmark
from services.driving.dagger import DaggerConfig, dagger
from services.models.checkpoint import Checkpoint, load_checkpoint
from services.models.train import TrainConfig, train

SHOWN = ("success_rate", "time_in_lane", "rms_lateral_m", "departures_per_km")
# the lane-keeping goal (docs/results.md): 90% route success, 99% in lane, 2 km per departure
GOALS = {"success_rate": 0.9, "time_in_lane": 0.99, "departures_per_km": 0.5}
CONTROL = {"epochs": 30, "patience": 5, "commands": True}  # as scripts/train_shipped_models.sh


def benchmark_row(
    perception: Checkpoint, control: Checkpoint, folder: Path, spec: BenchmarkSpec, workers: int
) -> dict[str, Any]:
    """One control checkpoint driven on the benchmark's routes, with what it trained on."""
    table = perception.remapping.name
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(perception.path, folder / f"perception--{table}.safetensors")
    shutil.copy(control.path, folder / f"control--{table}.safetensors")
    result = run_benchmark(spec, [f"pipeline:{table}"], [[folder]], workers)
    scores = result.policies[f"pipeline:{table}"]["overall"]
    row = {
        "train_frames": control.provenance["split_frames"]["train"],
        "val_mse": control.metrics["val_loss"],
        "test_mse": control.metrics.get("test_loss"),
        **{k: scores[k] for k in ("success_rate", "time_in_lane", "rms_lateral_m")},
        "lane_departures": scores["lane_departures"],
        "offroad_events": scores["offroad_events"],
        "distance_km": scores["distance_km"],
    }
    row["departures_per_km"] = row["lane_departures"] / row["distance_km"]
    return row


def run(args: argparse.Namespace) -> None:
    perception = load_checkpoint(args.perception)
    spec = BenchmarkSpec(routes=args.routes)
    args.out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []

    def record(row: dict[str, Any]) -> None:
        rows.append(row)
        print(json.dumps(row), flush=True)
        (args.out / "curves.json").write_text(json.dumps(rows, indent=1) + "\n")

    for seed in args.seeds:
        work = args.out / f"seed{seed}"
        for size in args.sizes:
            control, _ = train(
                "control",
                args.data,
                work / f"collector-{size}.safetensors",
                TrainConfig(seed=seed, max_train=size, **CONTROL),
                perception.remapping,
                perception,
            )
            row = benchmark_row(perception, control, work / f"bench-{size}", spec, args.workers)
            record({"seed": seed, "curve": "collector", "round": 0, **row})
        if not args.rounds:
            continue
        out = work / "dagger.safetensors"
        dagger(
            args.data,
            perception,
            out,
            DaggerConfig(rounds=args.rounds, seed=seed),
            TrainConfig(seed=seed, max_train=args.dagger_from, **CONTROL),
        )
        rounds = out.with_suffix(".dagger")
        for round_ in range(args.rounds + 1):
            control = load_checkpoint(rounds / f"control-round{round_}.safetensors")
            # round 0 is the collector point of its size, when that was trained with the seed
            same = [r for r in rows if r["seed"] == seed and r["train_frames"] == args.dagger_from]
            if (
                round_ == 0
                and same
                and same_weights(control, work / f"collector-{args.dagger_from}")
            ):
                row = {k: v for k, v in same[0].items() if k not in ("seed", "curve", "round")}
            else:
                row = benchmark_row(
                    perception, control, work / f"bench-round{round_}", spec, args.workers
                )
            record({"seed": seed, "curve": "dagger", "round": round_, **row})


def same_weights(control: Checkpoint, other: Path) -> bool:
    theirs = load_checkpoint(other.with_suffix(".safetensors")).model.state_dict()
    return all(torch.equal(v, theirs[k]) for k, v in control.model.state_dict().items())


def curve_points(rows: list[dict[str, Any]], curve: str) -> list[dict[str, Any]]:
    """Mean and std over seeds of every score, a point per collector size or DAgger round
    (whose aggregates differ by a few frames between seeds)."""
    mine = [r for r in rows if r["curve"] == curve]
    point_of = (lambda r: r["round"]) if curve == "dagger" else (lambda r: r["train_frames"])
    points = []
    for key_value in sorted({point_of(r) for r in mine}):
        same = [r for r in mine if point_of(r) == key_value]
        point: dict[str, Any] = {
            "train_frames": round(float(np.mean([r["train_frames"] for r in same]))),
            "round": same[0]["round"],
            "seeds": len(same),
        }
        for key in (*SHOWN, "offroad_per_km", "val_mse"):
            values = [score(r, key) for r in same]
            point[key], point[f"{key}_std"] = float(np.mean(values)), float(np.std(values))
        points.append(point)
    return points


def score(row: dict[str, Any], key: str) -> float:
    if key == "offroad_per_km":
        return row["offroad_events"] / row["distance_km"]
    return row[key]


def markdown(curves: dict[str, list[dict]]) -> str:
    """The curves as a table, mean +- std over seeds."""
    lines = [
        "| curve | frames control trained on | seeds | route success | time in lane "
        "| departures per km | off-road per km | RMS lateral m | validation MSE |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, points in curves.items():
        for p in points:
            label = f"{name}, round {p['round']}" if "DAgger" in name else name
            lines.append(
                f"| {label} | {p['train_frames']:,} | {p['seeds']} "
                f"| {p['success_rate']:.0%} ± {p['success_rate_std']:.0%} "
                f"| {p['time_in_lane']:.1%} ± {p['time_in_lane_std']:.1%} "
                f"| {p['departures_per_km']:.1f} ± {p['departures_per_km_std']:.1f} "
                f"| {p['offroad_per_km']:.1f} ± {p['offroad_per_km_std']:.1f} "
                f"| {p['rms_lateral_m']:.2f} ± {p['rms_lateral_m_std']:.2f} "
                f"| {p['val_mse']:.2e} |"
            )
    return "\n".join(lines)


def figure(
    curves: dict[str, list[dict]],
    path: Path,
    shown: tuple[str, ...] = SHOWN,
    title: str = "Town02 benchmark (test weathers 4, 14) against the frames control trained on",
    goals: dict[str, float] = GOALS,
) -> None:
    """One panel per score, a line per curve (mean with a band of one std where seeds vary),
    against the frames control trained on; DAgger points are labelled with their round."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(3.6 * len(shown), 3.4))
    axes = fig.subplots(1, len(shown))
    tables = list(dict.fromkeys(name.partition(":")[0] for name in curves))
    for ax, key in zip(axes, shown, strict=True):
        for name, points in curves.items():
            x = np.array([p["train_frames"] for p in points])
            y = np.array([p[key] for p in points])
            colour = f"C{tables.index(name.partition(':')[0])}"  # one colour per remapping
            style = "o--" if "DAgger" in name else "o-"
            ax.plot(x, y, style, color=colour, label=name)
            std = np.array([p.get(f"{key}_std", 0.0) for p in points])
            if std.any():
                ax.fill_between(x, y - std, y + std, color=colour, alpha=0.15)
            for p in points:
                if p["round"]:
                    ax.annotate(f"r{p['round']}", (p["train_frames"], p[key]), fontsize=7)
        if key in goals:
            ax.axhline(goals[key], color="grey", linestyle="--", linewidth=1, label="goal")
        ax.set_title(key.replace("_", " "))
        ax.set_xlabel("frames control trained on")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize="small")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def provenance_points(path: Path) -> list[dict]:
    """The rounds a DAgger-trained control's provenance records, each driven on Town01."""
    points = []
    for r in load_checkpoint(path).provenance["dagger"]["rounds"]:
        drive = r["drive"]
        points.append(
            {
                "round": r["round"],
                "train_frames": r["train_frames"],
                "val_mse": r["val_loss"],
                "time_in_lane": drive["time_in_lane"],
                "rms_lateral_m": drive["rms_lateral_m"],
                "departures_per_km": drive["lane_departures"] / drive["distance_km"],
            }
        )
    return points


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    modes = parser.add_subparsers(dest="mode", required=True)
    measure = modes.add_parser("run", help="train and benchmark every point")
    measure.add_argument("--data", type=Path, required=True, help="the collector's dataset")
    measure.add_argument("--perception", type=Path, required=True)
    measure.add_argument("--sizes", type=int, nargs="+", required=True, help="training frames")
    measure.add_argument("--dagger-from", type=int, default=2400, help="DAgger's round 0 frames")
    measure.add_argument("--rounds", type=int, default=3, help="DAgger rounds (0: none)")
    measure.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    measure.add_argument("--routes", type=int, default=5, help="routes per test weather")
    measure.add_argument("--workers", type=int, default=2)
    measure.add_argument("--out", type=Path, default=Path("learning_curves"))
    draw = modes.add_parser("figure", help="draw runs' curves.json, one per remapping")
    draw.add_argument("png", type=Path)
    draw.add_argument("curves", nargs="+", help="TABLE=DIR/curves.json")
    record = modes.add_parser("provenance", help="draw DAgger checkpoints' Town01 drives")
    record.add_argument("png", type=Path)
    record.add_argument("checkpoints", type=Path, nargs="+")
    args = parser.parse_args()
    if args.mode == "run":
        run(args)
    elif args.mode == "figure":
        curves = {}
        for item in args.curves:
            table, _, path = item.rpartition("=")
            rows = json.loads(Path(path).read_text())
            curves[f"{table}: collector frames"] = curve_points(rows, "collector")
            curves[f"{table}: DAgger rounds"] = curve_points(rows, "dagger")
        figure(curves, args.png)
        print(markdown(curves))
    else:
        curves = {load_checkpoint(p).remapping.name: provenance_points(p) for p in args.checkpoints}
        title = "DAgger rounds, each driven 0.9 km on Town01 (training weathers)"
        figure(curves, args.png, ("val_mse", *SHOWN[1:]), title, goals={})  # goals are Town02's


if __name__ == "__main__":
    main()
