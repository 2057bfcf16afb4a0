"""The benchmark's scores against DAgger rounds (and the frames control trained on), for the
round checkpoints `slr train control --dagger` leaves in `<out>.dagger/` (docs/results.md).

    .venv/bin/python scripts/dagger_curve.py --perception P.safetensors \
        --rounds DIR/control-round*.safetensors --routes 10 --out curve
    .venv/bin/python scripts/dagger_curve.py provenance OUT.png CONTROL.safetensors ...

The second draws the Town01 drives each round's provenance records, driving nothing.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.benchmark import BenchmarkSpec, run_benchmark  # noqa: E402
from services.models.checkpoint import load_checkpoint  # noqa: E402

SHOWN = ("success_rate", "time_in_lane", "rms_lateral_m", "departures_per_km")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--perception", type=Path, required=True)
    parser.add_argument("--rounds", type=Path, nargs="+", required=True, help="round checkpoints")
    parser.add_argument("--routes", type=int, default=10, help="routes per test weather")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("dagger_curve"))
    args = parser.parse_args()
    perception = load_checkpoint(args.perception)
    table = perception.remapping.name
    spec = BenchmarkSpec(routes=args.routes)
    rows = []
    for path in sorted(args.rounds, key=lambda p: int(p.stem.rpartition("round")[2])):
        control = load_checkpoint(path)
        with tempfile.TemporaryDirectory() as folder:
            shutil.copy(args.perception, Path(folder) / f"perception--{table}.safetensors")
            shutil.copy(path, Path(folder) / f"control--{table}.safetensors")
            result = run_benchmark(spec, [f"pipeline:{table}"], [[Path(folder)]], args.workers)
        scores = result.policies[f"pipeline:{table}"]["overall"]
        row = {
            "round": int(path.stem.rpartition("round")[2]),
            "train_frames": control.provenance["split_frames"]["train"],
            "val_mse": control.metrics["val_loss"],
            "test_mse": control.metrics.get("test_loss"),
            **{k: scores[k] for k in ("success_rate", "time_in_lane", "rms_lateral_m")},
            "lane_departures": scores["lane_departures"],
            "offroad_events": scores["offroad_events"],
            "distance_km": scores["distance_km"],
        }
        row["departures_per_km"] = row["lane_departures"] / row["distance_km"]
        rows.append(row)
        print(json.dumps(row), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"curve-{table}.json").write_text(json.dumps(rows, indent=1) + "\n")


def figure(
    curves: dict[str, list[dict]],
    path: Path,
    shown: tuple[str, ...] = SHOWN,
    title: str = "DAgger rounds on the Town02 benchmark (test weathers 4, 14)",
) -> None:
    """One panel per score, a line per remapping, against the frames control trained on."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(shown), figsize=(3.6 * len(shown), 3.4))
    for ax, key in zip(axes, shown, strict=True):
        for name, rows in curves.items():
            ax.plot([r["train_frames"] for r in rows], [r[key] for r in rows], "o-", label=name)
            for r in rows:
                ax.annotate(str(r["round"]), (r["train_frames"], r[key]), fontsize=7)
        ax.set_title(key.replace("_", " "))
        ax.set_xlabel("frames control trained on (round)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize="small")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def provenance_rows(path: Path) -> list[dict]:
    """The rounds a DAgger-trained control's provenance records, each driven on Town01."""
    rows = []
    for r in load_checkpoint(path).provenance["dagger"]["rounds"]:
        drive = r["drive"]
        rows.append(
            {
                "round": r["round"],
                "train_frames": r["train_frames"],
                "val_mse": r["val_loss"],
                "time_in_lane": drive["time_in_lane"],
                "rms_lateral_m": drive["rms_lateral_m"],
                "departures_per_km": drive["lane_departures"] / drive["distance_km"],
            }
        )
    return rows


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "figure":  # figure OUT.png curve-a.json ...
        curves = {
            Path(p).stem.removeprefix("curve-"): json.loads(Path(p).read_text())
            for p in sys.argv[3:]
        }
        figure(curves, Path(sys.argv[2]))
    elif len(sys.argv) > 2 and sys.argv[1] == "provenance":  # provenance OUT.png CONTROL ...
        curves = {load_checkpoint(p).remapping.name: provenance_rows(Path(p)) for p in sys.argv[3:]}
        title = "DAgger rounds, each driven 0.9 km on Town01 (training weathers)"
        figure(curves, Path(sys.argv[2]), ("val_mse", *SHOWN[1:]), title)
    else:
        main()
