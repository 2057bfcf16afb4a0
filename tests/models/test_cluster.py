"""Training and driving on a real Ray cluster on loopback: a head and a second node started
with `ray start`, one CPU each. A study trains on both nodes and gives the local run's result,
so does a benchmark's driving, an interrupted training cancels its tasks, a node stopped
mid-training has its task run again on the other, and an address where no cluster answers is
refused within seconds, naming it. A comparison drives its pipelines there and gives the local
run's result. A third node that says it has a GPU takes the trainings, each with a GPU of its
own under a cuda run's model id, and when it leaves, work that needs a GPU fails."""

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import psutil
import pytest
import torch

from services.core.labels import PAPER
from services.driving import benchmark
from services.driving.benchmark import BenchmarkSpec, run_benchmark
from services.models.cache import ModelCache, TrainJob
from services.models.cluster import ClusterError, RayCluster, on_device
from services.models.store import SHIPPED
from services.models.train import TrainConfig
from services.stack.launcher import free_port
from services.studies import comparisons
from services.studies.comparisons import run_comparison
from services.studies.data import Caches
from services.studies.requests import ComparisonRequest, StudyRequest
from services.studies.studies import run_study, study_jobs
from tests.conftest import share_caches

# one cluster for the module: its tests share one pytest-xdist worker
pytestmark = [pytest.mark.slow, pytest.mark.timeout(600), pytest.mark.xdist_group("ray")]

RAY = str(Path(sys.executable).parent / "ray")
# a node whose raylet is gone is marked dead within seconds, not Ray's default half-minute
RAY_ENV = {
    **os.environ,
    "RAY_USAGE_STATS_ENABLED": "0",
    "RAY_health_check_period_ms": "500",
    "RAY_health_check_failure_threshold": "4",
}


def ray_node(*args: str, gpus: int = 0) -> subprocess.Popen:
    """`ray start --block` in a session of its own: stopping it stops its node. One CPU, and
    `gpus` GPUs whatever the machine has (Ray takes the count as given)."""
    return subprocess.Popen(
        [RAY, "start", "--block", "--num-cpus=1", f"--num-gpus={gpus}"]
        + ["--node-ip-address=127.0.0.1", *args],
        env=RAY_ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def stop_node(process: subprocess.Popen) -> None:
    family = [process.pid, *(p.pid for p in psutil.Process(process.pid).children(recursive=True))]
    for pid in family:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    process.wait(timeout=30)


@dataclass
class Cluster:
    address: str
    head: subprocess.Popen
    node: subprocess.Popen

    def node_ids(self) -> set[str]:
        import ray

        return {n["NodeID"] for n in ray.nodes() if n["Alive"]}


@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[Cluster]:
    port = free_port()
    address = f"127.0.0.1:{port}"
    head = ray_node("--head", f"--port={port}", "--include-dashboard=false")
    node = None
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                RayCluster(address).connect()
                break
            except Exception:
                assert time.monotonic() < deadline, "the Ray head did not start"
                time.sleep(0.5)
        node = ray_node(f"--address={address}")
        cluster = Cluster(address, head, node)
        while len(cluster.node_ids()) < 2:
            assert time.monotonic() < deadline, "the second Ray node did not join"
            time.sleep(0.5)
        yield cluster
    finally:
        import ray

        ray.shutdown()
        for process in (node, head):
            if process is not None and process.poll() is None:
                stop_node(process)


def weights(cache: ModelCache, job: TrainJob) -> list[torch.Tensor]:
    return list(cache.fetch(job).model.state_dict().values())


def test_a_study_trains_on_both_nodes_and_gives_the_local_result(ray_cluster, planted, tmp_path):
    data, _ = planted
    request = StudyRequest(kind="label_removal", seeds=2)
    on_cluster = Caches(ModelCache(tmp_path / "cluster", RayCluster(ray_cluster.address)), tmp_path)
    here = Caches(ModelCache(tmp_path / "here"), tmp_path)
    said = []
    remote = run_study(request, data, tmp_path / "a", lambda p, m: said.append(m), on_cluster)
    local = run_study(request, data, tmp_path / "b", lambda p, m: None, here)
    assert remote.labels == local.labels and remote.baseline_mse == local.baseline_mse
    jobs = study_jobs(request, data)
    # the same ids as here, and each model on a node of its own (one CPU each)
    assert remote.models == local.models
    nodes = {on_cluster.models.fetch(job).provenance["node"] for job in jobs}
    assert nodes == ray_cluster.node_ids()
    for job in jobs:
        assert all(
            torch.equal(a, b)
            for a, b in zip(weights(on_cluster.models, job), weights(here.models, job), strict=True)
        )
    assert any(f"on {ray_cluster.address}" in m for m in said)
    # its cost said first, as timed here, and where the trainings go
    on_the_cluster = (
        f"min of training at this machine's rate, on the Ray cluster at {ray_cluster.address}"
    )
    assert any(m.endswith(on_the_cluster) for m in said)


def test_a_model_fetched_from_a_cluster_cache_that_lacks_it_trains_on_the_cluster(
    ray_cluster, planted, tmp_path
):
    data, _ = planted
    job = TrainJob("steering-semantic", data, TrainConfig(epochs=1, seed=9))
    cache = ModelCache(tmp_path / "cluster", RayCluster(ray_cluster.address))
    assert cache.fetch(job).provenance["node"] in ray_cluster.node_ids()


def test_a_benchmark_drives_on_the_cluster_and_gives_the_local_result(
    ray_cluster, tmp_path, monkeypatch
):
    spec = BenchmarkSpec(routes=3, distance_m=40.0)  # 6 routes: two chunks for each policy
    policies, roots = ["expert", "pipeline:paper"], [[tmp_path, SHIPPED]]
    local = run_benchmark(spec, policies, roots, workers=2)

    def not_here(*args: object) -> None:
        raise AssertionError("a route chunk was driven in this process")

    monkeypatch.setattr(benchmark, "drive_chunk", not_here)  # the Ray workers import their own
    said = []
    remote = run_benchmark(
        spec,
        policies,
        roots,
        progress=lambda *p: said.append(p),
        cluster=RayCluster(ray_cluster.address),
    )
    assert remote.policies == local.policies
    assert said[-1] == (12, 12)


def test_a_comparison_drives_its_pipelines_on_the_cluster_and_gives_the_local_result(
    ray_cluster, shared_caches, tmp_path, monkeypatch
):
    # the session's smoke models (Table II's test trains the same): only the drives differ
    local_caches = Caches.of(share_caches(tmp_path / "here", shared_caches))
    request = ComparisonRequest(remapping="paper", preset="smoke")
    local = run_comparison(request, PAPER, None, tmp_path / "a", lambda p, m: None, local_caches)

    def not_here(*args: object) -> None:
        raise AssertionError("a pipeline was driven in this process")

    monkeypatch.setattr(comparisons, "drive_pipeline", not_here)  # Ray workers import their own
    on_cluster = Caches(
        ModelCache(local_caches.models.root, RayCluster(ray_cluster.address)),
        local_caches.datasets,
    )
    said = []
    remote = run_comparison(
        request, PAPER, None, tmp_path / "b", lambda p, m: said.append(m), on_cluster
    )
    assert remote.rows == local.rows and remote.differences == local.differences
    assert remote.trained == 0 and "drove 2 of 2 pipelines on " + ray_cluster.address in said


@pytest.mark.parametrize(
    ("command", "made_first"),
    [(["study", "label-removal"], "cache/datasets"), (["benchmark", "--out", "b"], "b")],
    ids=["study", "benchmark"],
)
def test_no_cluster_at_the_address_is_refused_within_seconds_naming_it(
    command, made_first, tmp_path
):
    address = f"127.0.0.1:{free_port()}"
    started = time.monotonic()
    run = subprocess.run(
        [sys.executable, "-m", "services.cli", *command, "--cluster", address],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "SLR_DATA_DIR": str(tmp_path)},
    )
    assert run.returncode == 2 and f"no Ray cluster at {address}" in run.stderr
    assert time.monotonic() - started < 15
    assert not (tmp_path / made_first).exists()  # refused before any work


class Interrupted(Exception):
    pass


def test_an_interrupted_training_cancels_its_tasks_and_keeps_nothing_half_made(
    ray_cluster, planted, tmp_path
):
    import ray

    data, _ = planted
    jobs = [TrainJob("steering-semantic", data, TrainConfig(epochs=12, seed=s)) for s in (7, 8)]
    cache = ModelCache(tmp_path / "cluster", RayCluster(ray_cluster.address))

    def interrupt_once_both_run(fraction: float, message: str) -> None:
        # what Ctrl-C raises while the command waits on its tasks
        if ray.available_resources().get("CPU", 0) == 0:
            raise Interrupted

    started = time.monotonic()
    with pytest.raises(Interrupted):
        cache.ensure(jobs, interrupt_once_both_run)
    deadline = time.monotonic() + 30
    while ray.available_resources().get("CPU", 0) < 2:  # both tasks' CPUs free again
        assert time.monotonic() < deadline, "the cancelled tasks still hold their CPUs"
        time.sleep(0.2)
    assert time.monotonic() - started < 60  # well before the trainings could have ended
    assert not any(cache.has(job) for job in jobs)
    assert not cache.root.exists() or not list(cache.root.glob("*.partial"))


def test_a_node_stopped_mid_training_has_its_task_run_again_elsewhere(
    ray_cluster, planted, tmp_path
):
    data, _ = planted
    # long enough that the second node is stopped while it trains
    jobs = [TrainJob("steering-semantic", data, TrainConfig(epochs=12, seed=s)) for s in (5, 6)]
    cache = ModelCache(tmp_path / "cluster", RayCluster(ray_cluster.address))
    failed = []

    def train() -> None:
        try:
            cache.ensure(jobs, lambda p, m: None)
        except BaseException as err:
            failed.append(err)

    worker = threading.Thread(target=train)
    worker.start()
    import ray

    deadline = time.monotonic() + 60
    while ray.available_resources().get("CPU", 0) > 0:  # one CPU a node: a task on each
        assert time.monotonic() < deadline and worker.is_alive(), failed
        time.sleep(0.2)
    stop_node(ray_cluster.node)
    worker.join(timeout=300)
    assert not worker.is_alive() and not failed, failed
    [head] = ray_cluster.node_ids()  # the node left
    # both models in the cache, the stopped node's trained again on the head, as here
    here = ModelCache(tmp_path / "here")
    for job in jobs:
        assert cache.fetch(job).provenance["node"] == head
        assert all(
            torch.equal(a, b) for a, b in zip(weights(cache, job), weights(here, job), strict=True)
        )


def test_a_cluster_with_a_gpu_trains_there_on_cuda_under_the_id_a_cuda_run_gives(
    ray_cluster, planted, tmp_path, monkeypatch
):
    gpu_node = ray_node(f"--address={ray_cluster.address}", gpus=1)  # this machine has none
    try:
        deadline = time.monotonic() + 120
        while (cluster := RayCluster(ray_cluster.address)).device() != "cuda":
            assert time.monotonic() < deadline, "the GPU node did not join"
            time.sleep(0.5)
        import ray

        [gpu_node_id] = [
            n["NodeID"] for n in ray.nodes() if n["Alive"] and n["Resources"].get("GPU")
        ]
        # a task given a GPU runs on that node, with one GPU of its own
        probe = lambda: (ray.get_runtime_context().get_node_id(), ray.get_gpu_ids())  # noqa: E731
        ran = []
        cluster.run(probe, [()], lambda k, value: ran.append(value), gpus=1)
        [(node, gpu_ids)] = ran
        assert node == gpu_node_id and len(gpu_ids) == 1

        # every training asks for one, and is sent written out for cuda under a cuda run's id
        data, _ = planted
        auto = TrainConfig(epochs=1, seed=1)
        jobs = [TrainJob("perception", data, auto), TrainJob("steering-semantic", data, auto)]
        sent = {}

        def sent_to_ray(function, calls, on_result, on_wait, gpus) -> None:
            sent.update(calls=calls, gpus=gpus)

        monkeypatch.setattr(cluster, "run", sent_to_ray)
        on_cluster = ModelCache(tmp_path / "gpu", cluster)
        cluster.train(on_cluster, jobs, lambda p, m: None)
        here = ModelCache(tmp_path / "here")
        assert sent["gpus"] == 1
        for job, (shipped, _, _, model_id) in zip(jobs, sent["calls"], strict=True):
            assert shipped.config.device == "cuda"
            assert model_id == on_cluster.model_id(job) == here.model_id(shipped)
            if not torch.cuda.is_available():  # here "auto" is the cpu: another model
                assert here.model_id(job) != model_id
        # a control model reads its perception model's latents: both are made cuda's
        control = TrainJob("control", data, auto, perception=jobs[0])
        assert on_device(control, "cuda").perception.config.device == "cuda"
        assert on_cluster.model_id(control) == here.model_id(on_device(control, "cuda"))
        monkeypatch.undo()

        # with the GPU node gone, work that needs a GPU fails instead of waiting for one
        failed = []

        def wait_for_a_gpu() -> None:
            try:
                cluster.run(lambda: time.sleep(60), [()], lambda k, value: None, gpus=1)
            except ClusterError as err:
                failed.append(str(err))

        waiting = threading.Thread(target=wait_for_a_gpu)
        waiting.start()
        deadline = time.monotonic() + 60
        while ray.available_resources().get("GPU", 0) > 0:  # the task holds the GPU
            assert time.monotonic() < deadline, "the task never took the GPU"
            time.sleep(0.2)
        stop_node(gpu_node)
        waiting.join(timeout=60)
        assert not waiting.is_alive(), "still waiting for a GPU"
        assert (
            failed
            and "no node with a GPU is left" in failed[0]
            and ray_cluster.address in failed[0]
        )
    finally:
        if gpu_node.poll() is None:
            stop_node(gpu_node)
