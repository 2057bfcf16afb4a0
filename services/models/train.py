"""One training loop for every model: seeded and deterministic on the CPU, validation every
epoch, early stopping, the best weights kept and saved as a checkpoint carrying its config,
label set and data provenance. Device: cuda when present, else cpu."""

from __future__ import annotations

import copy
import functools
import os
import random
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from services.core.camera import COMMANDS, command_branch
from services.core.datasets import Dataset, DatasetError
from services.core.labels import IDENTITY, RemappingTable
from services.models.checkpoint import KINDS, Checkpoint, load_checkpoint, save_checkpoint
from services.models.control import ControlConfig, ControlNet
from services.models.perception import PerceptionConfig, PerceptionNet
from services.models.steering_cnn import SteeringCNN, SteeringCNNConfig

MEMORY_BUDGET_BYTES = 4 * 2**30  # splits larger than this stream from disk instead
# evaluation's batches as small as training's: a batch's inputs and activations then stay in
# cache and in malloc's heap, where larger ones are mapped and faulted in anew each time
EVAL_BATCH = 32


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 10
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-5
    patience: int = 3
    seed: int = 0
    device: str = "auto"
    max_train: int | None = None  # cap on training frames (smoke runs)
    commands: bool = False  # steering conditioned on the CoRL2017 command (its one-hot)
    class_weights: tuple[float, ...] | None = None  # perception: cross-entropy weight per class

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0 or self.patience < 1:
            raise ValueError("epochs, batch size and patience must be >= 1 and lr > 0")
        if self.class_weights is not None and not all(
            np.isfinite(w) and w > 0 for w in self.class_weights
        ):
            raise ValueError(f"class weights must be finite and > 0, not {self.class_weights}")


@dataclass
class History:
    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    best_epoch: int = -1
    seconds: float = 0.0
    samples_per_s: float = 0.0
    val_metrics: dict[str, Any] = field(default_factory=dict)


def pick_device(name: str = "auto") -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def seed_everything(seed: int) -> None:
    # cuBLAS gives the same sums twice only with a fixed workspace; read when cuda starts
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    # every new tensor is written before it is read here: filling it with NaN first (the
    # deterministic mode's default, a guard for kernels that read uninitialised memory) is
    # pure cost, and a large one on perception's decoder
    torch.utils.deterministic.fill_uninitialized_memory = False


def code_version() -> str:
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty"],
            capture_output=True,
            text=True,
            timeout=5,
            cwd=Path(__file__).parent,
        )
        if out.returncode == 0:
            return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    from services.core.datasets import versions

    return versions().get("slr", "unknown")


# ---------------------------------------------------------------- data


@dataclass
class Split:
    """In-memory arrays of one split: rgb (N, H, W, 3) uint8, semantic (N, H, W), steer (N,)."""

    rgb: np.ndarray
    semantic: np.ndarray | None
    steer: np.ndarray
    command: np.ndarray  # (N,) CARLA 0.8 directions

    def __len__(self) -> int:
        return len(self.steer)


def split_indices(ds: Dataset, name: str) -> np.ndarray:
    """Rows of a split. A file without split labels uses every fifth episode for validation
    (and has no test split)."""
    splits = ds.column("split")
    if (splits != "").any():
        return np.flatnonzero(splits == name)
    episodes = ds.column("episode")
    held_out = episodes % 5 == 4
    if name == "val":
        return np.flatnonzero(held_out)
    if name == "train":
        return np.flatnonzero(~held_out)
    return np.zeros(0, dtype=np.int64)


def load_split(path: str | Path, name: str, needs_semantic: bool, cap: int | None = None) -> Split:
    with Dataset(path) as ds:
        rows = split_indices(ds, name)
        if cap is not None:
            rows = rows[:cap]
        if len(rows) == 0:
            raise DatasetError(f"{path} has no {name!r} frames")
        if needs_semantic and not ds.has_semantic:
            raise DatasetError(f"{path} has no semantic maps (needed here)")
        steer = ds.column("steer")[rows]
        command = ds.column("command")[rows]
        if not np.isfinite(steer).all():
            raise DatasetError(f"{path} has no steering labels for its {name!r} frames")
        bytes_needed = len(rows) * ds.camera.width * ds.camera.height * 4
        if bytes_needed > MEMORY_BUDGET_BYTES:
            raise DatasetError(
                f"the {name!r} split of {path} needs {bytes_needed / 2**30:.1f} GiB in memory; "
                "train on fewer frames (--max-train) or use services.core.datasets.TorchFrames"
            )
        f = ds.file
        # read contiguous runs: h5py is fast on slices, slow on scattered indices
        breaks = np.flatnonzero(np.diff(rows) != 1) + 1
        runs = np.split(rows, breaks)
        rgb = np.concatenate([f["rgb"][r[0] : r[-1] + 1] for r in runs])
        semantic = (
            np.concatenate([f["semantic"][r[0] : r[-1] + 1] for r in runs])
            if ds.has_semantic
            else None
        )
    return Split(rgb, semantic, steer.astype(np.float32), command)


def concatenate(splits: Sequence[Split]) -> Split:
    semantic = [s.semantic for s in splits]
    return Split(
        np.concatenate([s.rgb for s in splits]),
        None if any(m is None for m in semantic) else np.concatenate(semantic),
        np.concatenate([s.steer for s in splits]),
        np.concatenate([s.command for s in splits]),
    )


def batches(
    n: int, batch_size: int, rng: np.random.Generator | None, draw: np.ndarray | None = None
) -> Iterator[np.ndarray]:
    """Row indices batch by batch: a permutation of the n rows, or with `draw` (a probability per
    row) n rows drawn with replacement; in order without `rng`."""
    if draw is not None and rng is not None:
        order = rng.choice(n, n, replace=True, p=draw)
    else:
        order = rng.permutation(n) if rng is not None else np.arange(n)
    for start in range(0, n, batch_size):
        yield order[start : start + batch_size]


def rgb_tensor(rgb: np.ndarray, device: torch.device) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, 3, H, W) float in [0, 1], channels_last in memory (the permuted
    view keeps the pixel layout): the small first convolution runs faster that way on CPU."""
    return torch.from_numpy(rgb).to(device).permute(0, 3, 1, 2).float().div_(255.0)


# ---------------------------------------------------------------- what each kind learns


@dataclass(frozen=True)
class Context:
    """What a kind's model, inputs and targets are built from, fixed for one training run."""

    device: torch.device
    remapping: RemappingTable
    lut: torch.Tensor  # CARLA id -> remapped class id, on `device`
    height: int
    width: int
    latent_dim: int  # of a perception model trained here
    encoder: PerceptionNet | None  # the trained perception model whose latents control reads
    commands: int = 0  # steering branches, one per CoRL2017 command (0: none)
    class_weights: torch.Tensor | None = None  # perception's cross-entropy weight per class

    @property
    def classes(self) -> int:
        return len(self.remapping.target_labels)

    @classmethod
    def of(
        cls,
        device: torch.device,
        remapping: RemappingTable,
        split: Split,
        latent_dim: int = 64,
        perception: Checkpoint | None = None,
        commands: int = 0,
        class_weights: Sequence[float] | None = None,
    ) -> Context:
        return cls(
            device=device,
            remapping=remapping,
            lut=torch.from_numpy(remapping.lut.astype(np.int64)).to(device),
            height=split.rgb.shape[1],
            width=split.rgb.shape[2],
            latent_dim=latent_dim,
            encoder=perception.model.to(device) if perception is not None else None,
            commands=commands,
            class_weights=(
                torch.tensor(class_weights, dtype=torch.float32, device=device)
                if class_weights is not None
                else None
            ),
        )


Rows = np.ndarray  # row indices of a batch within its split
ByRow = Callable[[Rows], torch.Tensor]


@dataclass(frozen=True)
class Examples:
    """One split as a kind of model learns from it: inputs, targets, and the loss between the
    model's output and the target, batch by batch."""

    size: int
    inputs: ByRow
    targets: ByRow
    criterion: Callable[[Any, torch.Tensor], torch.Tensor]  # (model output, target) -> loss
    draw: np.ndarray | None = None  # training rows drawn with these probabilities (None: each once)

    def loss(self, model: nn.Module, rows: Rows) -> torch.Tensor:
        return self.criterion(self.predict(model, rows), self.targets(rows))

    def predict(self, model: nn.Module, rows: Rows) -> Any:
        """The model's output; a command-conditioned model also gets each row's branch."""
        x = self.inputs(rows)
        return model(*x) if isinstance(x, tuple) else model(x)


@dataclass(frozen=True)
class Recipe:
    """How one kind of model trains: its model, what it reads, what it predicts, how that is
    scored."""

    model: Callable[[Context], nn.Module]
    inputs: Callable[[Context, Split], ByRow]  # called once per split
    targets: Callable[[Context, Split], ByRow]
    criterion: Callable[[Any, torch.Tensor], torch.Tensor]
    semantic: bool = False  # its inputs or targets are semantic maps
    perception: bool = False  # it reads the latents of a trained perception model
    metrics: Callable[[nn.Module, Split, Context], dict[str, Any]] | None = None  # on validation

    def examples(self, context: Context, split: Split) -> Examples:
        inputs = self.inputs(context, split)
        if context.commands:
            inputs = with_branches(inputs, context, split)
        criterion = self.criterion
        if context.class_weights is not None:
            criterion = functools.partial(reconstruction_loss, weight=context.class_weights)
        # a command-conditioned model trains on every command equally often: turns are a few
        # frames in ten, and the layers the heads share would learn lane following alone
        draw = command_balanced(split.command) if context.commands else None
        return Examples(len(split), inputs, self.targets(context, split), criterion, draw)


def command_balanced(commands: np.ndarray) -> np.ndarray:
    """A probability per row that gives each command the same share of the draws."""
    _, index, counts = np.unique(commands, return_inverse=True, return_counts=True)
    weight = 1.0 / counts[index]
    return weight / weight.sum()


def with_branches(inputs: ByRow, context: Context, split: Split) -> ByRow:
    """Inputs and each row's command branch, for a command-conditioned model."""
    branches = torch.tensor([command_branch(int(c)) for c in split.command], dtype=torch.int64)
    branches = branches.to(context.device)
    return lambda rows: (inputs(rows), branches[rows])


def rgb_inputs(context: Context, split: Split) -> ByRow:
    return lambda rows: rgb_tensor(split.rgb[rows], context.device)


def semantic_inputs(context: Context, split: Split) -> ByRow:
    """The semantic map in the remapping's classes, as label ids (the steering CNN's first
    layer reads them without a one-hot map)."""
    return lambda rows: torch.from_numpy(context.remapping.apply(split.semantic[rows])).to(
        context.device
    )


def latent_inputs(context: Context, split: Split) -> ByRow:
    """The perception encoder's latents, computed once for the whole split."""
    latents = encode_all(context.encoder, split, context.device)
    return lambda rows: latents[rows]


def steer_targets(context: Context, split: Split) -> ByRow:
    return lambda rows: torch.from_numpy(split.steer[rows]).to(context.device)


def class_targets(context: Context, split: Split) -> ByRow:
    """The semantic map in the remapping's classes."""
    return lambda rows: context.lut[
        torch.from_numpy(split.semantic[rows].astype(np.int64)).to(context.device)
    ]


def reconstruction_loss(
    output: tuple[torch.Tensor, torch.Tensor],
    target: torch.Tensor,
    weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """Cross-entropy of the decoder's logits (the output is (latent, logits)), each class's
    pixels weighted by `weight` when given."""
    _, logits = output
    return F.cross_entropy(logits, target, weight=weight)


@torch.inference_mode()
def encode_all(model: PerceptionNet, split: Split, device: torch.device) -> torch.Tensor:
    """The latent of every frame of a split, dropout off."""
    model.eval()
    out = [
        model.encode(rgb_tensor(split.rgb[rows], device))
        for rows in batches(len(split), EVAL_BATCH, None)
    ]
    return torch.cat(out)


@torch.inference_mode()
def segmentation_metrics(model: PerceptionNet, split: Split, context: Context) -> dict[str, Any]:
    """Pixel accuracy and per-class IoU of the reconstructed maps."""
    remapping, k = context.remapping, context.classes
    confusion = torch.zeros((k, k), dtype=torch.int64)
    for rows in batches(len(split), EVAL_BATCH, None):
        target = torch.from_numpy(remapping.apply(split.semantic[rows]).astype(np.int64))
        _, logits = model(rgb_tensor(split.rgb[rows], context.device))
        predicted = logits.argmax(1).cpu()
        confusion += torch.bincount(
            target.flatten() * k + predicted.flatten(), minlength=k * k
        ).view(k, k)
    tp = confusion.diag().double()
    union = confusion.sum(0).double() + confusion.sum(1).double() - tp
    iou = {
        remapping.target_labels[i].name: (float(tp[i] / union[i]) if union[i] > 0 else None)
        for i in range(k)
    }
    present = [v for v in iou.values() if v is not None]
    return {
        "pixel_accuracy": float(tp.sum() / confusion.sum()),
        "iou": iou,
        "miou": float(np.mean(present)) if present else 0.0,
    }


RECIPES: dict[str, Recipe] = {
    "steering-rgb": Recipe(
        model=lambda c: SteeringCNN(SteeringCNNConfig.rgb(c.height, c.width, c.commands)),
        inputs=rgb_inputs,
        targets=steer_targets,
        criterion=F.mse_loss,
    ),
    "steering-semantic": Recipe(
        model=lambda c: SteeringCNN(
            SteeringCNNConfig.semantic(c.classes, c.height, c.width, c.commands)
        ),
        inputs=semantic_inputs,
        targets=steer_targets,
        criterion=F.mse_loss,
        semantic=True,
    ),
    "perception": Recipe(
        model=lambda c: PerceptionNet(
            PerceptionConfig(c.classes, c.latent_dim, 16, c.height, c.width)
        ),
        inputs=rgb_inputs,
        targets=class_targets,
        criterion=reconstruction_loss,
        semantic=True,
        metrics=segmentation_metrics,
    ),
    "control": Recipe(
        model=lambda c: ControlNet(ControlConfig(c.encoder.config.latent_dim, commands=c.commands)),
        inputs=latent_inputs,
        targets=steer_targets,
        criterion=F.mse_loss,
        perception=True,
    ),
}


# ---------------------------------------------------------------- the loop


@torch.inference_mode()
def evaluate(model: nn.Module, examples: Examples) -> float:
    """The mean loss over a split, dropout off."""
    model.eval()
    return (
        sum(
            float(examples.loss(model, rows)) * len(rows)
            for rows in batches(examples.size, EVAL_BATCH, None)
        )
        / examples.size
    )


def fit(
    model: nn.Module,
    train: Examples,
    val: Examples,
    config: TrainConfig,
    on_progress: Callable[[int, int, dict[str, float]], None] | None = None,
) -> History:
    """Train with Adam, validate every epoch, stop early, keep the best weights in `model`."""
    optimiser = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    history = History()
    best, best_state, waited = float("inf"), None, 0
    started = time.monotonic()
    seen = 0
    steps_per_epoch = -(-train.size // config.batch_size)
    for epoch in range(config.epochs):
        model.train()
        rng = np.random.default_rng(config.seed + epoch)
        total = 0.0
        for k, rows in enumerate(batches(train.size, config.batch_size, rng, train.draw)):
            optimiser.zero_grad()
            loss = train.loss(model, rows)
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * len(rows)
            seen += len(rows)
            if on_progress is not None:
                on_progress(epoch, k + 1, {"loss": float(loss.detach()), "steps": steps_per_epoch})
        history.train_loss.append(total / train.size)
        val_loss = evaluate(model, val)
        history.val_loss.append(val_loss)
        if val_loss < best - 1e-9:
            best, best_state, waited = val_loss, copy.deepcopy(model.state_dict()), 0
            history.best_epoch = epoch
        else:
            waited += 1
            if waited >= config.patience:
                break
    history.seconds = time.monotonic() - started
    history.samples_per_s = seen / max(history.seconds, 1e-9)
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    return history


# ---------------------------------------------------------------- training one model


def provenance(
    data: Path,
    kind: str,
    config: TrainConfig,
    remapping: RemappingTable,
    counts: dict[str, int],
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    with Dataset(data) as ds:
        attrs, paint, camera = ds.attrs, ds.paint, ds.camera
    return {
        "dataset": str(data),
        "dataset_created": str(attrs.get("created", "")),
        "dataset_seed": str(attrs.get("seed", "")),
        "dataset_source": str(attrs.get("source", "")),
        "dataset_paint": paint,  # the frames a model learned from: feed it the same kind
        "dataset_labelling": str(attrs.get("labelling", "")),  # the expert and command behind it
        "dataset_camera": camera.json_text,
        "split_frames": counts,
        "train_config": asdict(config),
        "remapping": remapping.name,
        "command": " ".join(sys.argv),
        "code_version": code_version(),
        "kind": kind,
        **(extra or {}),
    }


def train(
    kind: str,
    data: str | Path,
    out: str | Path,
    config: TrainConfig,
    remapping: RemappingTable = IDENTITY,
    perception: Checkpoint | None = None,
    on_progress: Callable[[int, int, dict[str, float]], None] | None = None,
    latent_dim: int = 64,
    extra_provenance: dict[str, Any] | None = None,
    more_train: Sequence[Path] = (),
) -> tuple[Checkpoint, History]:
    """Train one model of `kind` on `data` and save it to `out`; the train splits of
    `more_train` (DAgger's aggregated drives) join `data`'s."""
    if kind not in KINDS:
        raise ValueError(f"unknown model kind {kind!r}; known: {', '.join(KINDS)}")
    recipe = RECIPES[kind]
    if recipe.perception:
        if perception is None:
            raise ValueError(f"{kind} needs a trained perception checkpoint for its latents")
        if perception.remapping.name != remapping.name:
            raise ValueError(
                f"perception was trained for {perception.remapping.name!r}, not {remapping.name!r}"
            )
    data = Path(data)
    device = pick_device(config.device)
    seed_everything(config.seed)
    train_split = load_split(data, "train", recipe.semantic, config.max_train)
    if more_train:
        train_split = concatenate(
            [train_split, *(load_split(p, "train", recipe.semantic) for p in more_train)]
        )
    val_split = load_split(data, "val", recipe.semantic)
    classes = len(remapping.target_labels)
    if config.class_weights is not None and (
        recipe.criterion is not reconstruction_loss or len(config.class_weights) != classes
    ):
        raise ValueError(
            f"class weights are for perception, one per class ({classes} for "
            f"{remapping.name!r}); got {len(config.class_weights)} for {kind}"
        )
    if config.commands:
        if recipe.criterion is not F.mse_loss:
            raise ValueError(f"a {kind} model does not steer: it takes no command")
        with Dataset(data) as ds:
            if "command" not in ds.file:
                raise DatasetError(
                    f"{data} has no command column (an older file): simulate it again to train "
                    "a command-conditioned model"
                )
    context = Context.of(
        device,
        remapping,
        train_split,
        latent_dim,
        perception if recipe.perception else None,
        len(COMMANDS) if config.commands else 0,
        config.class_weights,
    )
    # the convolutions run faster on CPU with channels last (the inputs come that way)
    model = recipe.model(context).to(device, memory_format=torch.channels_last)
    train_examples = recipe.examples(context, train_split)
    val_examples = recipe.examples(context, val_split)

    history = fit(model, train_examples, val_examples, config, on_progress)
    metrics: dict[str, Any] = {
        "train_loss": evaluate(model, train_examples),  # the best weights
        "val_loss": history.val_loss[history.best_epoch],
        "best_epoch": history.best_epoch,
        "samples_per_s": history.samples_per_s,
    }
    if recipe.metrics is not None:
        metrics |= recipe.metrics(model, val_split, context)
    with Dataset(data) as ds:
        has_test = len(split_indices(ds, "test")) > 0
    if has_test:
        test_examples = recipe.examples(context, load_split(data, "test", recipe.semantic))
        metrics["test_loss"] = evaluate(model, test_examples)
        metrics["test_frames"] = test_examples.size
    history.val_metrics = metrics
    extra: dict[str, Any] = {"device": str(device)}  # where "auto" trained it
    if perception is not None:
        extra["perception"] = str(perception.path)
    extra |= extra_provenance or {}
    path = save_checkpoint(
        out,
        kind,
        model.cpu(),
        remapping,
        provenance(
            data, kind, config, remapping, {"train": len(train_split), "val": len(val_split)}, extra
        ),
        metrics,
    )
    return load_checkpoint(path), history


@torch.inference_mode()
def squared_errors(
    checkpoint: Checkpoint, data: str | Path, split: str, perception: Checkpoint | None = None
) -> np.ndarray:
    """(N,) squared steering error, frame by frame, of a steering or control model on a split
    (a control model reads the latents of `perception`)."""
    recipe = RECIPES[checkpoint.kind]
    if recipe.criterion is not F.mse_loss:
        raise ValueError(f"a {checkpoint.kind} model does not predict steering")
    frames = load_split(data, split, recipe.semantic)
    context = Context.of(
        torch.device("cpu"),
        checkpoint.remapping,
        frames,
        perception=perception,
        commands=getattr(checkpoint.config, "commands", 0),
    )
    examples = recipe.examples(context, frames)
    model = checkpoint.model.eval()
    return torch.cat(
        [
            (examples.predict(model, rows) - examples.targets(rows)) ** 2
            for rows in batches(examples.size, EVAL_BATCH, None)
        ]
    ).numpy()
