"""Training against this machine: for each model kind, samples/s of slr's training step (the
step `train` takes, built by services.models.rate), FLOP per sample (forward and backward,
counted by torch.utils.flop_counter), the GFLOP/s that makes, and its share of a square float32
matmul timed in the same run with the same threads; then where each kind's step spends its
time, and beside it the roofline (a lower bound: each op at the copy bandwidth or the square
matmul's rate) and the matmul at shape (a reference: each convolution as long as the matmul
takes for its im2col GEMMs), with the share the step would have at each (bench/step_bounds.py).
`python -m bench training --json PATH` also writes {kind: {samples_per_s, flop_per_sample, gflops,
gemm_gflops, share, roofline_share, matmul_at_shape_share, of_matmul_at_shape}}.

Goal: a share of at least 0.45 for perception and for the semantic steering CNN."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

from bench.harness import Verdict, table, time_per_call, verdict
from bench.step_bounds import Machine, ops_of, step_times
from services.models.rate import training_step
from services.models.train import TrainConfig, train
from services.simulator.collect import corl2017_specs, write_dataset

KINDS = ("steering-rgb", "steering-semantic", "perception", "control")
GOALS = {"steering-semantic": 0.45, "perception": 0.45}
THREADS = 1  # what each of the model cache's training workers runs with
GEMM_SIZE = 2048
PROFILED_STEPS = 5
TOP_OPS = 6


def gemm_gflops() -> float:
    a, b = torch.rand(GEMM_SIZE, GEMM_SIZE), torch.rand(GEMM_SIZE, GEMM_SIZE)
    return 2 * GEMM_SIZE**3 / time_per_call(lambda: a @ b, min_time_s=2.0) / 1e9


def flop_per_sample(step, batch: int) -> float:
    with FlopCounterMode(display=False) as counter:
        step()
    return counter.get_total_flops() / batch


def where_time_goes(step) -> list[tuple[str, float]]:
    """The step's costliest operators and their shares of its CPU time."""
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(PROFILED_STEPS):
            step()
    ops = [e for e in prof.key_averages() if not e.key.startswith("ProfilerStep")]
    total = sum(e.self_cpu_time_total for e in ops)
    ops.sort(key=lambda e: e.self_cpu_time_total, reverse=True)
    return [(e.key, e.self_cpu_time_total / total) for e in ops[:TOP_OPS]]


def measure(data: Path, root: Path) -> tuple[dict[str, dict[str, float]], dict[str, list]]:
    config = TrainConfig()
    # control reads a perception model's latents: one trained briefly (its weights do not
    # change what a step costs)
    perception, _ = train(
        "perception", data, root / "perception.safetensors", TrainConfig(epochs=1, max_train=32)
    )
    runs, profiles = {}, {}
    for kind in KINDS:
        step, batch = training_step(kind, data, config, perception=perception)
        gemm = gemm_gflops()  # beside each kind: the machine's drift hits both alike
        step_s = time_per_call(step, min_time_s=5.0)
        samples_per_s = batch / step_s
        flops = flop_per_sample(step, batch)
        gflops = samples_per_s * flops / 1e9
        times = step_times(ops_of(step), Machine(gemm * 1e9))
        runs[kind] = {
            "samples_per_s": samples_per_s,
            "flop_per_sample": flops,
            "gflops": gflops,
            "gemm_gflops": gemm,
            "share": gflops / gemm,
            "roofline_share": times.flops / times.roofline_s / 1e9 / gemm,
            "matmul_at_shape_share": times.flops / times.matmul_at_shape_s / 1e9 / gemm,
            # how near the step runs to the matmul at its shapes
            "of_matmul_at_shape": times.matmul_at_shape_s / step_s,
        }
        profiles[kind] = where_time_goes(step)
    return runs, profiles


def run(json_path: Path | None = None) -> list[Verdict]:
    threads = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    try:
        with tempfile.TemporaryDirectory() as folder:
            root = Path(folder)
            data = root / "data.h5"
            specs = corl2017_specs(160, 40, 0, episode_frames=20)
            write_dataset(specs, data, source="bench", split_rule="corl2017")
            record, profiles = measure(data, root)
    finally:
        torch.set_num_threads(threads)
    table(
        f"training steps at 200x88, batch 32, {THREADS} thread(s), beside a "
        f"{GEMM_SIZE}x{GEMM_SIZE} float32 matmul",
        ["model", "samples/s", "MFLOP/sample", "GFLOP/s", "matmul GFLOP/s", "share"],
        [
            [kind, r["samples_per_s"], r["flop_per_sample"] / 1e6, r["gflops"]]
            + [r["gemm_gflops"], r["share"]]
            for kind, r in record.items()
        ],
    )
    table(
        "the same steps against the roofline (a lower bound) and the matmul at shape (a "
        "reference; bench/step_bounds.py): the share each allows, and the reference's time "
        "over the step's",
        ["model", "share", "roofline share", "matmul-at-shape share", "of matmul at shape"],
        [
            [kind, r["share"], r["roofline_share"], r["matmul_at_shape_share"]]
            + [r["of_matmul_at_shape"]]
            for kind, r in record.items()
        ],
    )
    for kind, ops in profiles.items():
        table(
            f"{kind}: where a training step's CPU time goes ({PROFILED_STEPS} steps profiled)",
            ["operator", "share of the step"],
            [[name, share] for name, share in ops],
        )
    if json_path is not None:
        json_path.write_text(json.dumps(record, indent=2))
    return [
        verdict(f"{kind}: training step, share of the matmul", r["share"], GOALS[kind])
        if kind in GOALS
        else Verdict(f"{kind}: training step, share of the matmul", r["share"])
        for kind, r in record.items()
    ]
