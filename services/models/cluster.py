"""Work on a Ray cluster (`--cluster ADDRESS`, `SLR_CLUSTER`): each missing model trains, and
each chunk of benchmark routes drives, as a Ray task of one CPU on whichever node has one free;
where the cluster has GPUs, each training asks for one of them as well and trains on cuda.
The task gets the dataset (and a control model's perception checkpoint) through Ray's object
store, so the nodes need no shared disk; it trains into a model cache of its own on that node
and returns the checkpoint's bytes, which land in the local cache under the id a local run on
the same device gives it (a CPU cluster's models are a CPU run's, a GPU cluster's a cuda
run's). A task whose node dies is run again elsewhere (Ray's retries). Ray is the optional
`cluster` extra: this module imports it only when a cluster is used."""

from __future__ import annotations

import socket
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from services.core.files import atomic_write
from services.core.progress import Progress

if TYPE_CHECKING:
    from services.models.cache import ModelCache, TrainJob

CONNECT_TIMEOUT_S = 5.0  # how long the cluster's address may take to answer at all
TASK_RETRIES = 3  # runs of a task whose node died, before the training fails
POLL_S = 0.5


class ClusterError(RuntimeError):
    """No Ray cluster at the address, or Ray is not installed."""


def host_and_port(address: str) -> tuple[str, int]:
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise ClusterError(f"a cluster address is HOST:PORT (a Ray head's GCS), not {address!r}")
    return host, int(port)


class RayCluster:
    """A connection to the Ray cluster at `address`, made when first used."""

    def __init__(self, address: str):
        self.address = address
        self._ray: Any = None
        self._device: str | None = None

    def connect(self) -> Any:
        if self._ray is not None:
            return self._ray
        host, port = host_and_port(self.address)
        try:  # Ray itself would wait a minute for a head that is not there
            socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S).close()
        except OSError as err:
            raise ClusterError(f"no Ray cluster at {self.address} ({err})") from None
        try:
            import ray
        except ImportError:
            raise ClusterError(
                "training on a cluster needs Ray: pip install 'slr[cluster]'"
            ) from None
        if not ray.is_initialized():  # one driver connection per process
            ray.init(address=f"{host}:{port}", logging_level="ERROR", log_to_driver=False)
        self._ray = ray
        return ray

    def device(self) -> str:
        """Where its trainings run: "cuda" when any node has a GPU (each training then takes
        one, so only GPU nodes train), else "cpu"."""
        if self._device is None:
            gpus = self.connect().cluster_resources().get("GPU", 0)
            self._device = "cuda" if gpus >= 1 else "cpu"
        return self._device

    def put(self, value: Any) -> Any:
        """`value` in the cluster's object store, once: tasks given the reference share it."""
        return self.connect().put(value)

    def run(
        self,
        function: Callable[..., Any],
        calls: Sequence[tuple[Any, ...]],
        on_result: Callable[[int, Any], None],
        on_wait: Callable[[int], None] = lambda done: None,
        gpus: int = 0,
    ) -> None:
        """`function(*calls[k])` for every k as Ray tasks of one CPU (and `gpus` GPUs), run
        again elsewhere when their node dies; `on_result(k, value)` as each ends, `on_wait(done)`
        between. An exception there (Ctrl-C, a failed task) cancels the tasks still running."""
        ray = self.connect()
        remote = ray.remote(function).options(
            num_cpus=1, num_gpus=gpus, max_retries=TASK_RETRIES, retry_exceptions=False
        )
        pending = {remote.remote(*call): k for k, call in enumerate(calls)}
        done = 0
        try:
            while pending:
                finished, _ = ray.wait(list(pending), num_returns=1, timeout=POLL_S)
                for ref in finished:
                    on_result(pending.pop(ref), ray.get(ref))
                    done += 1
                on_wait(done)
                if pending and gpus and ray.cluster_resources().get("GPU", 0) < gpus:
                    raise ClusterError(  # Ray would wait for a GPU node for ever
                        f"no node with a GPU is left in the cluster at {self.address}, and "
                        f"{len(pending)} task(s) need one"
                    )
        except BaseException:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise

    def train(self, cache: ModelCache, todo: list[TrainJob], progress: Progress) -> None:
        """Train `todo` (none of them reading a model trained in this round) as Ray tasks and
        file each model in `cache`."""
        datasets: dict[Path, Any] = {}
        calls, ids = [], []
        device = self.device()
        for job in todo:
            if job.data not in datasets:  # each file through the object store once
                datasets[job.data] = self.put(job.data.read_bytes())
            perception = None
            if job.perception is not None:
                perception = cache.path(cache.model_id(job.perception)).read_bytes()
            ids.append(cache.model_id(job))
            calls.append((on_device(job, device), datasets[job.data], perception, ids[-1]))

        def file(k: int, checkpoint: bytes) -> None:
            with atomic_write(cache.path(ids[k])) as partial:
                partial.write_bytes(checkpoint)

        def said(done: int) -> None:
            progress(done / len(todo), f"trained {done} of {len(todo)} models on {self.address}")

        self.run(train_on_node, calls, file, said, gpus=1 if device == "cuda" else 0)


def on_device(job: TrainJob, device: str) -> TrainJob:
    """The job, and the perception job it reads, with device "auto" made `device`: what it
    resolved to in the model's id, which a node without a GPU would resolve otherwise."""
    config = job.config if job.config.device != "auto" else replace(job.config, device=device)
    perception = on_device(job.perception, device) if job.perception is not None else None
    return replace(job, config=config, perception=perception)


def train_on_node(job: TrainJob, data: bytes, perception: bytes | None, model_id: str) -> bytes:
    """A Ray task: the job trained on this node, its checkpoint's bytes. The node's id is in
    the model's provenance."""
    import ray
    import torch

    from services.models.cache import ModelCache

    torch.set_num_threads(1)  # one CPU per task, as a local training worker
    node = ray.get_runtime_context().get_node_id()
    if job.config.device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(
            f"node {node} gave this training a GPU, but its torch has no CUDA: install a CUDA "
            "build of torch there"
        )
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        local = root / job.data.name
        local.write_bytes(data)
        cache = ModelCache(root / "models", provenance={"node": node})
        here = replace(job, data=local)
        if job.perception is not None:
            here = replace(here, perception=replace(job.perception, data=local))
            path = cache.path(cache.model_id(here.perception))
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(perception)
        if cache.model_id(here) != model_id:  # the same data and code give the same id
            raise RuntimeError(f"node {node} makes model {cache.model_id(here)}, not {model_id}")
        return cache.fetch(here).path.read_bytes()
