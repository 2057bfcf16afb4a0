"""`slr benchmark`: a CoRL2017-style driving benchmark. N fixed routes (default 25 of 300 m on
Town02, each under the test weathers 4 and 14), seeded and the same for every policy and every
training seed; each policy drives every route closed loop, in process (docs/results.md).

A route succeeds when the car neither leaves its lane nor the road on it. Per weather and
overall: success rate, km per lane departure, km per off-road event, time in lane and RMS
lateral deviation, pooled over the routes' ticks. Policies that are trained (the semantic CNN on
true maps, the pipeline of each remapping) are driven once per model folder (one per training
seed) and reported as mean and std over them. Chunks of routes drive in a pool of local
processes, or with a cluster as Ray tasks that get their policy's checkpoints through the
object store (`services.models.cluster`)."""

from __future__ import annotations

import json
import tempfile
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from services.driving.closed_loop import (
    ExpertPolicy,
    PipelinePolicy,
    Policy,
    RouteSpec,
    SemanticPolicy,
    drive_route,
)
from services.models.store import ModelStore
from services.runtime.process import worker_server
from services.simulator.collect import CORL2017_TEST_TOWN
from services.simulator.town import Town, load_town
from services.simulator.weather import TEST_WEATHERS, WEATHERS
from services.simulator.world import DriveMetrics

if TYPE_CHECKING:
    from services.models.cluster import RayCluster

ROUTE_SEED_STRIDE = 1000  # the routes of benchmark seed s are s * 1000 + k
CHUNK_ROUTES = 5  # routes a worker drives per task (the town loads once per task)
SCORES = ("success_rate", "km_per_departure", "km_per_offroad", "time_in_lane", "rms_lateral_m")


def check_routes_and_weathers(routes: int, weathers: Sequence[int]) -> None:
    """A suite's routes (per weather, or per task) and weathers, or a ValueError naming them."""
    if not 1 <= routes <= ROUTE_SEED_STRIDE:
        raise ValueError(f"routes must be in 1..{ROUTE_SEED_STRIDE}, not {routes}")
    if not weathers:
        raise ValueError("name at least one weather")
    for weather in weathers:
        if weather not in WEATHERS:
            raise ValueError(f"unknown weather {weather}")


@dataclass(frozen=True)
class BenchmarkSpec:
    routes: int = 25
    distance_m: float = 300.0
    town: str = CORL2017_TEST_TOWN
    weathers: tuple[int, ...] = TEST_WEATHERS
    seed: int = 0
    speed_mps: float = 6.0

    def __post_init__(self) -> None:
        check_routes_and_weathers(self.routes, self.weathers)
        if not 0 < self.distance_m <= 100_000:
            raise ValueError(f"a route's distance must be in (0, 100000] m, not {self.distance_m}")

    def route_list(self) -> list[RouteSpec]:
        """Every route under every weather: route k has the same start, forks and traffic
        under each weather."""
        return [
            RouteSpec(
                self.town,
                self.seed * ROUTE_SEED_STRIDE + k,
                weather,
                self.distance_m,
                self.speed_mps,
            )
            for weather in self.weathers
            for k in range(self.routes)
        ]


POLICY_KINDS = {  # the models each kind of policy drives with
    "expert": (),
    "steering-semantic": ("steering-semantic",),
    "pipeline": ("perception", "control"),
}


def policy_kinds(name: str) -> tuple[str, str]:
    """(kind, remapping) of a policy name, or a ValueError naming the forms there are."""
    kind, _, remapping = name.partition(":")
    if kind not in POLICY_KINDS or (kind == "expert") == bool(remapping):
        forms = "expert, steering-semantic:<remapping> or pipeline:<remapping>"
        raise ValueError(f"unknown policy {name!r}: {forms}")
    return kind, remapping


def make_policy(name: str, store: ModelStore) -> Policy:
    """`expert`, `steering-semantic:<remapping>` or `pipeline:<remapping>`."""
    kind, remapping = policy_kinds(name)
    if kind == "expert":
        return ExpertPolicy()
    if kind == "steering-semantic":
        return SemanticPolicy(store.load("steering-semantic", remapping))
    return PipelinePolicy(store, remapping)


def policy_files(name: str, store: ModelStore) -> list[Path]:
    """The checkpoints policy `name` loads from `store` (`check_policies` found them there)."""
    kind, remapping = policy_kinds(name)
    return [store.find(model, remapping) for model in POLICY_KINDS[kind]]


def check_policies(names: Sequence[str], stores: Sequence[ModelStore]) -> None:
    """Every policy's checkpoints exist in every model folder (before hours of driving)."""
    for name in names:
        for store in stores:
            make_policy(name, store)


def route_result(route: RouteSpec, metrics: DriveMetrics) -> dict[str, Any]:
    """The route, its summary, and the counts behind it (what pools over routes)."""
    counts = {k: v.item() if isinstance(v, np.generic) else v for k, v in asdict(metrics).items()}
    return {**asdict(route), **metrics.summary(), "counts": counts}


def drive_route_result(policy: Policy, route: RouteSpec, town: Town) -> dict[str, Any]:
    return route_result(route, drive_route(policy, route, town=town).metrics)


DriveOne = Callable[[Policy, Any, Town], dict[str, Any]]  # one route driven, its result


def drive_chunk(
    name: str, roots: list[str], routes: list[Any], drive_one: DriveOne = drive_route_result
) -> list[dict[str, Any]]:
    """One worker's task: `routes` (of one town) driven by policy `name` from the model
    folders `roots`."""
    import torch

    torch.set_num_threads(1)  # the workers share the cores
    store = ModelStore(roots[0], tuple(Path(r) for r in roots[1:]))
    policy = make_policy(name, store)
    town = load_town(routes[0].town)
    return [drive_one(policy, route, town) for route in routes]


def drive_chunk_on_node(
    name: str, files: dict[str, Any], routes: list[Any], drive_one: DriveOne = drive_route_result
) -> list[dict[str, Any]]:
    """A Ray task: `drive_chunk` with the policy's checkpoints (file name -> object
    reference) written into a model folder of the task's own."""
    import ray

    with tempfile.TemporaryDirectory() as folder:
        for file_name, ref in files.items():
            (Path(folder) / file_name).write_bytes(ray.get(ref))
        return drive_chunk(name, [folder], routes, drive_one)


def run_drives(
    policies: Sequence[str],
    model_roots: Sequence[Sequence[Path]],
    routes: Sequence[Any],
    drive_one: DriveOne = drive_route_result,
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
    cluster: RayCluster | None = None,
) -> dict[tuple[str, int], list[dict[str, Any]]]:
    """Every route driven by every policy, the trained ones once per model folder (each entry
    of `model_roots` is one store: its folders in the order they are searched), in chunks:
    with `cluster`, as Ray tasks there, else in `workers` local processes. The results by
    (policy, model folder index), in the order of `routes`."""
    stores = [ModelStore(roots[0], tuple(roots[1:])) for roots in model_roots]
    check_policies(policies, stores)
    tasks = []
    for name in policies:
        folders = [[]] if name == "expert" else [[str(p) for p in roots] for roots in model_roots]
        for k, roots in enumerate(folders):
            for start in range(0, len(routes), CHUNK_ROUTES):
                tasks.append((name, k, roots, list(routes[start : start + CHUNK_ROUTES])))
    total = sum(len(chunk) for *_, chunk in tasks)  # routes to drive, every seed's
    chunks: dict[int, list[dict[str, Any]]] = {}
    done = 0

    def collect(k: int, chunk_results: list[dict[str, Any]]) -> None:
        nonlocal done
        chunks[k] = chunk_results
        done += len(chunk_results)
        if progress is not None:
            progress(done, total)

    calls = [(name, roots or [str(stores[0].root)], chunk) for name, _, roots, chunk in tasks]
    if cluster is not None:
        shipped: dict[Path, Any] = {}  # each checkpoint through the object store once
        remote_calls = []
        for name, roots, chunk in calls:
            store = ModelStore(roots[0], tuple(Path(r) for r in roots[1:]))
            files = {}
            for path in policy_files(name, store):
                if path not in shipped:
                    shipped[path] = cluster.put(path.read_bytes())
                files[path.name] = shipped[path]
            remote_calls.append((name, files, chunk, drive_one))
        cluster.run(drive_chunk_on_node, remote_calls, collect)
    else:
        preload = [__name__, drive_one.__module__]
        with ProcessPoolExecutor(max(1, workers), mp_context=worker_server(preload)) as pool:
            futures = {
                pool.submit(drive_chunk, *call, drive_one): k for k, call in enumerate(calls)
            }
            for future in as_completed(futures):
                collect(futures[future], future.result())
    results: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for k, (name, seed_index, _, _) in enumerate(tasks):
        results.setdefault((name, seed_index), []).extend(chunks[k])
    return results


def pooled(results: list[dict[str, Any]]) -> dict[str, Any]:
    """The scores of a set of routes: success over routes, the rest pooled over ticks."""
    metrics = DriveMetrics()
    for r in results:
        metrics.merge(DriveMetrics(**r["counts"]))
    summary = metrics.summary()
    return {
        "routes": len(results),
        "success_rate": float(np.mean([r["success"] for r in results])),
        **{k: summary[k] for k in SCORES[1:]},
        "distance_km": summary["distance_km"],
        "lane_departures": summary["lane_departures"],
        "offroad_events": summary["offroad_events"],
    }


def scores(results: list[dict[str, Any]], weathers: Sequence[int]) -> dict[str, Any]:
    return {
        "routes": results,
        "overall": pooled(results),
        "by_weather": {str(w): pooled([r for r in results if r["weather"] == w]) for w in weathers},
    }


def over_seeds(per_seed: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean and std over the model folders of each score (km per event pooled: total km over
    total events, None where there were none)."""
    out: dict[str, Any] = {}
    for key in ("success_rate", "time_in_lane", "rms_lateral_m"):
        values = [s[key] for s in per_seed]
        out[key] = float(np.mean(values))
        out[f"{key}_std"] = float(np.std(values)) if len(values) > 1 else None
    km = sum(s["distance_km"] for s in per_seed)
    for key, count in (
        ("km_per_departure", "lane_departures"),
        ("km_per_offroad", "offroad_events"),
    ):
        events = sum(s[count] for s in per_seed)
        out[key] = km / events if events else None
        out[count] = events
    out["distance_km"] = km
    out["routes"] = sum(s["routes"] for s in per_seed)
    out["seeds"] = len(per_seed)
    return out


@dataclass
class BenchmarkResult:
    spec: BenchmarkSpec
    policies: dict[str, dict[str, Any]] = field(default_factory=dict)
    models: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {"spec": asdict(self.spec), "models": self.models, "policies": self.policies}


def run_benchmark(
    spec: BenchmarkSpec,
    policies: Sequence[str],
    model_roots: Sequence[Sequence[Path]],
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
    cluster: RayCluster | None = None,
) -> BenchmarkResult:
    """Drive every route with every policy, the trained ones once per model folder (each
    entry of `model_roots` is one store: its folders in the order they are searched); with
    `cluster`, as Ray tasks there instead of in `workers` local processes."""
    routes = spec.route_list()
    results = run_drives(
        policies, model_roots, routes, workers=workers, progress=progress, cluster=cluster
    )
    out = BenchmarkResult(spec, models=[":".join(map(str, roots)) for roots in model_roots])
    for name in policies:
        per_seed = [
            scores(sorted(rs, key=lambda r: (r["weather"], r["seed"])), spec.weathers)
            for (n, _), rs in sorted(results.items())
            if n == name
        ]
        out.policies[name] = {
            "overall": over_seeds([s["overall"] for s in per_seed]),
            "by_weather": {
                str(w): over_seeds([s["by_weather"][str(w)] for s in per_seed])
                for w in spec.weathers
            },
            "per_seed": per_seed,
        }
    return out


def fmt_km(value: float | None, distance_km: float) -> str:
    return f"none in {distance_km:.1f} km" if value is None else f"{value:.2f}"


def fmt_share(mean: float, std: float | None) -> str:
    return f"{mean:.1%}" + (f" ± {std:.1%}" if std is not None else "")


def markdown(result: BenchmarkResult) -> str:
    """One table per scope (overall, then each weather): a row per policy."""
    spec = result.spec
    lines = [
        f"# Driving benchmark: {spec.routes} routes x {spec.distance_m:g} m on {spec.town}, "
        f"weathers {', '.join(map(str, spec.weathers))} (route seed {spec.seed})",
        "",
        "Success: a route without a lane departure or off-road event. Trained policies: mean ± "
        "std over the model folders (training seeds); km per event pooled over them.",
    ]
    scopes = [("overall", None), *((f"weather {w}", str(w)) for w in spec.weathers)]
    for title, weather in scopes:
        lines += [
            "",
            f"## {title}",
            "",
            "| policy | seeds | success | time in lane | km per departure | km per off-road "
            "| RMS lateral (m) | km driven |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for name, entry in result.policies.items():
            s = entry["overall"] if weather is None else entry["by_weather"][weather]
            rms = f"{s['rms_lateral_m']:.3f}" + (
                f" ± {s['rms_lateral_m_std']:.3f}" if s["rms_lateral_m_std"] is not None else ""
            )
            lines.append(
                f"| {name} | {s['seeds']} | {fmt_share(s['success_rate'], s['success_rate_std'])} "
                f"| {fmt_share(s['time_in_lane'], s['time_in_lane_std'])} "
                f"| {fmt_km(s['km_per_departure'], s['distance_km'])} "
                f"| {fmt_km(s['km_per_offroad'], s['distance_km'])} | {rms} "
                f"| {s['distance_km']:.1f} |"
            )
    return "\n".join(lines) + "\n"


def figure(result: BenchmarkResult, path: Path) -> None:
    """Success rate and time in lane per policy and weather, std over seeds as whiskers."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import PercentFormatter

    names = list(result.policies)
    scopes = [("overall", None), *((f"weather {w}", str(w)) for w in result.spec.weathers)]
    fig = Figure(figsize=(11, 0.6 * len(names) + 2.2))
    axes = fig.subplots(1, 2, sharey=True)
    height = 0.8 / len(scopes)
    for ax, key, title in zip(
        axes, ("success_rate", "time_in_lane"), ("route success", "time in lane"), strict=True
    ):
        for k, (label, weather) in enumerate(scopes):
            rows = [
                result.policies[n]["overall" if weather is None else "by_weather"] for n in names
            ]
            rows = [r if weather is None else r[weather] for r in rows]
            y = np.arange(len(names)) + (k - (len(scopes) - 1) / 2) * height
            ax.barh(
                y,
                [r[key] for r in rows],
                height,
                xerr=[r[f"{key}_std"] or 0.0 for r in rows],
                label=label,
            )
        ax.set_xlim(0, 1.0)
        ax.set_title(title)
        ax.xaxis.set_major_formatter(PercentFormatter(1.0))
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(np.arange(len(names)), names)
    axes[0].invert_yaxis()
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(scopes), fontsize="small")
    spec = result.spec
    fig.suptitle(
        f"{spec.routes} routes x {spec.distance_m:g} m on {spec.town}, "
        f"weathers {', '.join(map(str, spec.weathers))}"
    )
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def write_files(
    out: Path, data: dict[str, Any], text: str, draw: Callable[[Path], None]
) -> dict[str, Path]:
    """A suite's report in `out`: benchmark.json (`data`), benchmark.md (`text`) and the
    figure `draw` makes, benchmark.png."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": out / "benchmark.json",
        "markdown": out / "benchmark.md",
        "figure": out / "benchmark.png",
    }
    paths["json"].write_text(json.dumps(data, indent=1) + "\n")
    paths["markdown"].write_text(text)
    draw(paths["figure"])
    return paths


def write_report(result: BenchmarkResult, out: Path) -> dict[str, Path]:
    """benchmark.json, benchmark.md and benchmark.png in `out`."""
    return write_files(out, result.to_json(), markdown(result), lambda p: figure(result, p))
