"""The model cache: every model a study, comparison or reproduction trains is filed under an id
that hashes everything that determines its weights (kind, label set, the training data's
content id, training settings and seed, the perception model a control model reads, and the
training code itself), so any later study that needs the same model loads it instead.

Missing models train in worker processes, one torch thread each, when there are several to
train, so every core has a training of its own (docs/benchmarks.md, bench_training, measures
what that gains against one process using all cores)."""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, as_completed, wait
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar

import safetensors
import torch

from services.core.datasets import Dataset, source_version
from services.core.files import atomic_write, made_once
from services.core.labels import IDENTITY, RemappingTable
from services.core.progress import Progress
from services.models.checkpoint import FORMAT, Checkpoint, CheckpointError, load_checkpoint
from services.models.ids import MODEL_ID_PATTERN, model_id_of
from services.runtime.process import end_processes, worker_server

T = TypeVar("T")

PACKAGE = Path(__file__).parents[1]
TRAINING_CODE = tuple(  # the code that turns data into weights
    PACKAGE / name
    for name in (
        "models/train.py",
        "models/checkpoint.py",
        "models/steering_cnn.py",
        "models/one_hot_conv.py",
        "models/relu_max_pool.py",
        "models/perception.py",
        "models/control.py",
        "core/datasets.py",
        "core/labels.py",
    )
)


class Cluster(Protocol):
    """Where a cache's missing models train instead of here, and where the studies' other
    work can run as tasks (services.models.cluster)."""

    address: str

    def connect(self) -> Any: ...

    def put(self, value: Any) -> Any: ...

    def run(
        self,
        function: Callable[..., Any],
        calls: Sequence[tuple[Any, ...]],
        on_result: Callable[[int, Any], None],
        on_wait: Callable[[int], None] = ...,
    ) -> None: ...

    def train(self, cache: ModelCache, todo: list[TrainJob], progress: Progress) -> None: ...

    def device(self) -> str: ...


@dataclass(frozen=True)
class TrainJob:
    """One model to train: what `services.models.train.train` is called with."""

    kind: str
    data: Path
    config: Any  # TrainConfig; typed loosely so this module imports no torch training code
    remapping: RemappingTable = IDENTITY
    perception: TrainJob | None = None  # the model whose latents a control model reads
    latent_dim: int = 64

    def key(self, dataset_id: str, code: str, auto_device: str) -> dict[str, Any]:
        """What determines the weights; "auto" as the device it resolves to where it trains
        (`auto_device`): weights differ by device."""
        train = asdict(self.config)
        if train["device"] == "auto":
            train["device"] = auto_device
        return {
            "kind": self.kind,
            "dataset": dataset_id,
            "labels": {"name": self.remapping.name, "mapping": self.remapping.as_dict()},
            "train": train,
            "latent_dim": self.latent_dim,
            "code": code,
        }

    @property
    def describe(self) -> str:
        return f"{self.kind} ({self.remapping.name}, seed {self.config.seed})"


@dataclass(frozen=True)
class TrainingCost:
    """What training a request's models costs before it starts: models to train, models the
    cache already has, and the training time measured ahead (`services.models.rate`); models
    that read a perception model's latents train in seconds and are counted, not timed."""

    models: int
    cached: int
    seconds: float  # at the rate training runs here, one model at a time per worker
    cluster: str | None = None  # the address of the Ray cluster they train on instead

    def describe(self) -> str:
        return (
            f"{self.models} models to train ({self.cached} cached), about "
            f"{self.seconds / 60:.0f} min of training {trained_where(self.cluster)}"
        )


def trained_where(cluster: str | None) -> str:
    """How a cost in minutes measured here reads where the trainings run."""
    return "here" if cluster is None else f"at this machine's rate, on the Ray cluster at {cluster}"


@dataclass(frozen=True)
class ModelEntry:
    """A cached model as `GET /models` and `slr models ls` show it."""

    id: str
    kind: str
    labels: str
    dataset: str  # content id of the training data
    dataset_path: str
    seed: int | None
    metrics: dict[str, Any]
    created: str
    path: Path

    def public(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if k != "path"}


class ModelCache:
    def __init__(
        self,
        root: str | Path,
        cluster: Cluster | None = None,
        provenance: dict[str, Any] | None = None,
    ):
        self.root = Path(root)
        self.cluster = cluster  # where missing models train (None: here, in worker processes)
        self.provenance = provenance or {}  # what each model trained here records beside
        self.code = source_version(*TRAINING_CODE)
        self.index = self.root / "datasets.json"  # content ids by path, size and mtime
        self._pool: TrainingPool | None = None

    @contextlib.contextmanager
    def kept_workers(self) -> Iterator[None]:
        """Every `ensure` within the block trains in one pool of worker processes, started at
        its first round that needs several and stopped when the block ends: work that trains in
        many rounds (a search's steps) starts its workers, and imports torch in them, once."""
        if self._pool is not None:  # an outer block keeps them already
            yield
            return
        pool = self._pool = TrainingPool()
        try:
            yield
        except BaseException:  # interrupted (Ctrl-C, SIGTERM) or failed: no training goes on
            pool.stop()
            raise
        else:
            pool.close()
        finally:
            self._pool = None

    @classmethod
    def default(cls, data_dir: Path, cluster: Cluster | None = None) -> ModelCache:
        return cls(data_dir / "cache" / "models", cluster)

    def dataset_id(self, data: Path) -> str:
        """The content id of a dataset file, hashed again whenever the file changed."""
        stat = data.stat()
        known = json.loads(self.index.read_text()) if self.index.exists() else {}
        where = str(data.resolve())
        seen = known.get(where, {})
        if seen.get("size") == stat.st_size and seen.get("mtime_ns") == stat.st_mtime_ns:
            return seen["id"]
        with Dataset(data) as ds:
            found = ds.content_id
        known[where] = {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns, "id": found}
        self.root.mkdir(parents=True, exist_ok=True)
        with atomic_write(self.index) as partial:
            partial.write_text(json.dumps(known, indent=1))
        return found

    def model_id(self, job: TrainJob) -> str:
        key = job.key(self.dataset_id(job.data), self.code, self.training_device())
        if job.perception is not None:
            key["perception"] = self.model_id(job.perception)
        return model_id_of(json.dumps(key, sort_keys=True, default=str))

    @property
    def cluster_address(self) -> str | None:
        """Where missing models train: the Ray cluster's address, None for here."""
        return None if self.cluster is None else self.cluster.address

    def training_device(self) -> str:
        """Where a model with device "auto" trains: the cluster's device, else this machine's."""
        if self.cluster is not None:
            return self.cluster.device()
        return "cuda" if torch.cuda.is_available() else "cpu"

    def path(self, model_id: str) -> Path:
        return self.root / f"{model_id}.safetensors"

    def has(self, job: TrainJob) -> bool:
        return self.path(self.model_id(job)).exists()

    def fetch(self, job: TrainJob, on_progress: Progress | None = None) -> Checkpoint:
        """The job's model: from the cache, or trained now (its perception model first)."""
        path = self.path(self.model_id(job))
        if path.exists():
            return load_checkpoint(path)
        if self.cluster is not None:  # trained there, on the device its id names
            self.ensure([job], on_progress or (lambda fraction, what: None))
            return load_checkpoint(path)
        with made_once(path) as missing:  # another process sharing the cache may train it
            if not missing:
                return load_checkpoint(path)
            return self._train(job, path, on_progress)

    def _train(self, job: TrainJob, path: Path, on_progress: Progress | None) -> Checkpoint:
        from services.models.train import train  # torch training code, only when training

        report = on_progress or (lambda fraction, what: None)
        perception = None
        if job.perception is not None:  # the first half of this job's progress
            perception = self.fetch(job.perception, lambda p, what: report(p / 2, what))
            report = (lambda outer: lambda p, what: outer(0.5 + p / 2, what))(report)
        epochs = job.config.epochs

        def on_epoch(epoch: int, step: int, info: dict) -> None:
            report((epoch + step / info["steps"]) / epochs, job.describe)

        checkpoint, _ = train(
            job.kind,
            job.data,
            path,
            job.config,
            remapping=job.remapping,
            perception=perception,
            on_progress=on_epoch,
            latent_dim=job.latent_dim,
            extra_provenance={
                "model_id": path.stem,
                "dataset_id": self.dataset_id(job.data),
                "training_code": self.code,
                "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
                **self.provenance,
            },
        )
        return checkpoint

    def missing(self, jobs: list[TrainJob]) -> dict[str, TrainJob]:
        """Every model the jobs need that is not cached yet, their perception models too,
        each once, by id."""
        out: dict[str, TrainJob] = {}
        for job in jobs:
            while job is not None:
                model_id = self.model_id(job)
                if not self.path(model_id).exists():
                    out.setdefault(model_id, job)
                job = job.perception
        return out

    def cost(self, jobs: list[TrainJob]) -> TrainingCost:
        """Models `jobs` need that are not cached, and about how long they take to train."""
        missing = self.missing(jobs)
        needed = {self.model_id(j) for job in jobs for j in (job, job.perception) if j}
        rates: dict[tuple, float] = {}
        seconds = sum(self.training_seconds(job, rates) for job in missing.values())
        return TrainingCost(len(missing), len(needed) - len(missing), seconds, self.cluster_address)

    def training_seconds(self, job: TrainJob, rates: dict[tuple, float] | None = None) -> float:
        """About how long `job` trains here, cached or not: its training frames times epochs
        at the rate a few steps of its kind run at (`rates` keeps the rates measured, by kind
        and input); 0 for a model reading a perception model's latents."""
        from services.models.rate import training_rate
        from services.models.train import split_indices

        if job.perception is not None:
            return 0.0
        rates = {} if rates is None else rates
        classes = len(job.remapping.target_labels)
        key = (job.kind, job.data, classes, job.config.commands, job.config.batch_size)
        if key not in rates:
            rates[key] = training_rate(job.kind, job.data, job.config, job.remapping)
        with Dataset(job.data) as ds:
            frames = len(split_indices(ds, "train"))
        frames = min(frames, job.config.max_train or frames)
        return frames * job.config.epochs / rates[key]

    def ensure(self, jobs: list[TrainJob], progress: Progress, workers: int = 0) -> int:
        """Train every model the jobs need that is not cached yet; returns how many trained.
        Models another one reads train first, so each trains once. `workers`: processes to
        train in (0: one per CPU core)."""
        missing = self.missing(jobs)
        # what another model reads trains in the first round, the model reading it after
        first = [j for j in missing.values() if j.perception is None or self.has(j.perception)]
        later = [j for j in missing.values() if j not in first]
        rounds = [todo for todo in (first, later) if todo]
        done = 0
        for todo in rounds:
            start, share = done / len(missing), len(todo) / len(missing)
            self._train_round(
                todo, lambda p, what, a=start, b=share: progress(a + b * p, what), workers
            )
            done += len(todo)
        return len(missing)

    def _train_round(self, todo: list[TrainJob], progress: Progress, workers: int) -> None:
        if self.cluster is not None:
            self.cluster.train(self, todo, progress)
            return
        count = min(workers or os.cpu_count() or 1, len(todo))
        if count == 1:  # in this process, with all its torch threads
            for k, job in enumerate(todo):
                self.fetch(job, lambda p, what, k=k: progress((k + p) / len(todo), what))
        else:
            self._train_in_workers(todo, progress, count)

    def _train_in_workers(self, todo: list[TrainJob], progress: Progress, workers: int) -> None:
        with self.kept_workers():  # for this round alone, unless a caller keeps them longer
            self._pool.train(self.root, todo, progress, workers)

    def in_workers(
        self, work: Callable[..., T], calls: Sequence[tuple], done: Callable[[int], None]
    ) -> list[T]:
        """`work(*call)` for every call in the training workers, one thread each, as many at
        once as there are cores (the workers a block keeps, or started for this); the results
        in order, `done(count)` each time one finishes. Stopped, it stops as training does."""
        with self.kept_workers():
            return self._pool.run(work, calls, done)

    def entries(self) -> list[ModelEntry]:
        out = []
        for path in sorted(self.root.glob("*.safetensors")):
            try:
                out.append(self.entry(path.stem))
            except CheckpointError:
                continue  # a file that is not a readable checkpoint is no cache entry
        return sorted(out, key=lambda e: e.created, reverse=True)

    def entry(self, model_id: str) -> ModelEntry:
        path = self.path(model_id)
        if not MODEL_ID_PATTERN.match(model_id) or not path.exists():
            raise CheckpointError(f"no cached model {model_id!r}")
        try:
            with safetensors.safe_open(str(path), "pt") as f:
                metadata = f.metadata() or {}
            if metadata.get("format") != FORMAT:
                raise ValueError(f"format {metadata.get('format')!r}, not {FORMAT!r}")
            provenance = json.loads(metadata.get("provenance", "{}"))
            metrics = json.loads(metadata.get("metrics", "{}"))
            labels = json.loads(metadata.get("remapping", "{}")).get("name", "")
        except Exception as err:  # safetensors raises its own error types for bad files
            raise CheckpointError(f"{path} is not a readable checkpoint ({err})") from None
        seed = provenance.get("train_config", {}).get("seed")
        return ModelEntry(
            id=model_id,
            kind=metadata.get("kind", ""),
            labels=labels,
            dataset=provenance.get("dataset_id", ""),
            dataset_path=provenance.get("dataset", ""),
            seed=seed,
            metrics=metrics,
            created=provenance.get("created", ""),
            path=path,
        )

    def remove(self, model_id: str) -> ModelEntry:
        entry = self.entry(model_id)
        entry.path.unlink()
        return entry


# what a training worker imports: this module, torch._dynamo, which an optimiser's first step
# imports, and the models' kernels, loaded
WORKER_PRELOAD = [__name__, "torch._dynamo", "services.models.kernels"]


class TrainingPool:
    """Worker processes that train a cache's models, and run other work of one thread each
    between rounds (`run`: a search's ranking), started when first needed; a round that needs
    more workers than are running starts a larger pool in their place."""

    def __init__(self) -> None:
        self.updates: Any = None
        self.executor: ProcessPoolExecutor | None = None
        self.size = 0
        self.rounds = 0  # tags the progress updates, so a round never reads an earlier one's

    def start(self, workers: int) -> ProcessPoolExecutor:
        """The pool, at least `workers` large."""
        if self.executor is None or self.size < workers:
            self.close()
            context = worker_server(WORKER_PRELOAD)
            self.updates = context.Queue()
            self.executor = ProcessPoolExecutor(
                workers,
                mp_context=context,
                initializer=start_worker,
                initargs=(self.updates,),
            )
            self.size = workers
        return self.executor

    def train(self, root: Path, todo: list[TrainJob], progress: Progress, workers: int) -> None:
        self.start(workers)
        self.rounds += 1
        done = [0.0] * len(todo)
        running: dict[Future, int] = {
            self.executor.submit(train_in_worker, str(root), job, (self.rounds, k)): k
            for k, job in enumerate(todo)
        }
        while running:
            finished, _ = wait(running, timeout=0.5, return_when=FIRST_COMPLETED)
            for future in finished:
                done[running.pop(future)] = 1.0
                future.result()  # a failed training fails the whole request, loudly
            message = ""
            while True:
                try:
                    (round_number, k), fraction, what = self.updates.get_nowait()
                except queue.Empty:
                    break
                if round_number == self.rounds:
                    done[k], message = max(done[k], fraction), what
            progress(sum(done) / len(todo), message or f"training {len(todo)} models")

    def run(
        self, work: Callable[..., T], calls: Sequence[tuple], done: Callable[[int], None]
    ) -> list[T]:
        """`work(*call)` for every call, one per worker at a time, the results in order;
        `done(count)` each time one finishes."""
        executor = self.start(min(os.cpu_count() or 1, len(calls)))
        futures = [executor.submit(work, *call) for call in calls]
        for count, future in enumerate(as_completed(futures), 1):
            future.result()  # a failed call fails the whole request, loudly
            done(count)
        return [future.result() for future in futures]

    def close(self) -> None:
        if self.executor is not None:
            self.executor.shutdown(cancel_futures=True)
            self.executor = None
            self.size = 0

    def stop(self) -> None:
        """End the running trainings now: every worker is terminated. What one was writing
        never became a cache entry (atomic writes), and its lock file is free again."""
        if self.executor is None:
            return
        executor = self.executor
        workers = list((executor._processes or {}).values())  # public only from 3.14
        end_processes(workers, lambda: executor.shutdown(wait=False, cancel_futures=True))
        self.executor = None
        self.size = 0


_updates: Any = None


def start_worker(updates: Any) -> None:
    """A training worker: one torch thread, freed memory kept for the next batch."""
    global _updates
    import torch

    from services.runtime.process import keep_freed_memory

    torch.set_num_threads(1)
    keep_freed_memory()
    # Ctrl-C reaches the whole process group: the process that started the pool decides, and
    # stops the workers (a worker would otherwise fail its job and take the next one)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _updates = updates


def train_in_worker(root: str, job: TrainJob, k: tuple[int, int]) -> str:
    def report(fraction: float, what: str) -> None:
        _updates.put((k, fraction, what))

    return str(ModelCache(root).fetch(job, report).path)
