"""The one dataset format: HDF5 (h5py), chunked and compressed, one row per frame.

Datasets: `rgb` (N, H, W, 3) uint8, `semantic` (N, H, W) uint8 CARLA 0.8 ids, `steer` (clean
expert label), `steer_applied`, `speed`, `episode`, `weather`, `town`, `seq`, `sim_time_s`,
`pose_x`, `pose_y`, `pose_yaw`, and `split` (train | val | test, empty when unassigned).
Attributes: `format`, `camera` (JSON), `paint` (the road paint profile the frames show; a file
without it shows `carla09`; empty: unknown),
`label_set`, `seed`, `source`, `versions` (JSON), `created`. A file may lack semantic maps
(CoRL2017 imports): then `has_semantic` is false.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import re
import time
from collections.abc import Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from services.core.camera import LANE_FOLLOW, LEGACY_PAINT, Camera
from services.core.files import partial_path
from services.core.labels import CARLA_LABELS, NUM_CARLA_LABELS
from services.core.messages import Frame

FORMAT = "slr.dataset/1"
# The column and dtype of each Frame field a row stores, keyed by the field's name (`town` is a
# text column; `sim` is not stored; `camera` and `paint` are the file's attributes)
FRAME_COLUMNS: dict[str, tuple[str, Any]] = {
    "steer_expert": ("steer", np.float32),
    "steer_applied": ("steer_applied", np.float32),
    "speed_mps": ("speed", np.float32),
    "episode": ("episode", np.int32),
    "weather": ("weather", np.int16),
    "seq": ("seq", np.int64),
    "sim_time_s": ("sim_time_s", np.float64),
    "pose_x_m": ("pose_x", np.float32),
    "pose_y_m": ("pose_y", np.float32),
    "pose_yaw_rad": ("pose_yaw", np.float32),
    "command": ("command", np.int8),  # absent in older files: they read as lane following
}
SCALARS: dict[str, Any] = dict(FRAME_COLUMNS.values())
SCALAR_DEFAULTS = {"command": LANE_FOLLOW}
TEXT = h5py.string_dtype("utf-8")
CHUNK_FRAMES = 16
CONTENT_ATTRS = ("camera", "paint", "label_set", "has_semantic")  # what frames mean


def content_id(f: h5py.File) -> str:
    """A hash of a dataset's frames and of the attributes that give them meaning (not of when
    or by what command it was made): two files with the same id train the same models."""
    digest = hashlib.blake2b(digest_size=12)
    for key in CONTENT_ATTRS:
        digest.update(f"{key}={f.attrs.get(key, '')};".encode())
    for name in sorted(f):
        data = f[name]
        digest.update(f"{name}:{data.dtype}:{data.shape};".encode())
        for start in range(0, data.shape[0], 256):
            block = data[start : start + 256]
            if block.dtype == object:  # variable-length strings: hash the text, not pointers
                digest.update("\0".join(map(str, block)).encode())
            else:
                digest.update(np.ascontiguousarray(block).tobytes())
    return digest.hexdigest()


class DatasetError(ValueError):
    """A dataset file that slr cannot use; the message says which file and why."""


def source_version(*sources: Path) -> str:
    """A hash of Python sources, files as named and folders by their `*.py` files: which
    code made a cached file. Sources without one Python file between them are an error,
    since a hash of nothing would never change with the code."""
    files = [
        path
        for source in sources
        for path in (sorted(source.glob("*.py")) if source.is_dir() else [source])
    ]
    if not files:
        raise ValueError(f"no Python sources to hash in {[str(s) for s in sources]}")
    digest = hashlib.blake2b(digest_size=8)
    for path in files:
        digest.update(path.name.encode() + path.read_bytes())
    return digest.hexdigest()


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version(), "numpy": np.__version__, "h5py": h5py.__version__}
    try:
        out["slr"] = version("slr")
    except PackageNotFoundError:
        out["slr"] = "unknown"
    return out


def write_failure(err: Exception) -> str:
    """What the operating system said when HDF5 could not write (it quotes it in its own text)."""
    if isinstance(err, OSError) and err.errno:
        return os.strerror(err.errno)
    found = re.search(r"error message = '([^']+)'", str(err))
    return found.group(1) if found else str(err)


class DatasetWriter:
    """Appends frames to a new HDF5 file. It writes `path.partial` and renames it to `path`
    when closed, so a reader never finds a half-written file under `path`. As a context
    manager, an exception removes the partial file, or keeps it with `keep_partial` (the
    frames so far, which a recording that hit a gap must not lose)."""

    def __init__(
        self,
        path: str | Path,
        camera: Camera,
        *,
        seed: int | None = None,
        source: str = "slr simulate",
        semantic: bool = True,
        paint: str = "",
        extra_attrs: dict[str, Any] | None = None,
        keep_partial: bool = False,
    ):
        self.path = Path(path)
        if self.path.is_dir():
            raise DatasetError(f"{self.path} is a directory")
        self.partial = partial_path(self.path)
        self.keep_partial = keep_partial
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.camera = camera
        # no chunk cache: rows go out in whole chunks anyway, and a cached chunk that cannot be
        # written (a full disk) fails in a destructor that tells nobody, then crashes HDF5
        self.file = h5py.File(self.partial, "w", rdcc_nbytes=0)
        h, w = camera.height, camera.width
        f = self.file
        f.attrs.update(
            format=FORMAT,
            camera=json.dumps(asdict(camera)),
            paint=paint,
            label_set=CARLA_LABELS.name,
            source=source,
            versions=json.dumps(versions()),
            created=time.strftime("%Y-%m-%dT%H:%M:%S"),
            has_semantic=semantic,
        )
        if seed is not None:
            f.attrs["seed"] = seed
        for key, value in (extra_attrs or {}).items():
            f.attrs[key] = value if isinstance(value, str | int | float) else json.dumps(value)
        opts = dict(compression="gzip", compression_opts=1, shuffle=False)
        f.create_dataset(
            "rgb",
            (0, h, w, 3),
            np.uint8,
            maxshape=(None, h, w, 3),
            chunks=(CHUNK_FRAMES, h, w, 3),
            **opts,
        )
        if semantic:
            f.create_dataset(
                "semantic",
                (0, h, w),
                np.uint8,
                maxshape=(None, h, w),
                chunks=(CHUNK_FRAMES, h, w),
                **opts,
            )
        for name, dtype in SCALARS.items():
            f.create_dataset(name, (0,), dtype, maxshape=(None,), chunks=(1024,))
        for name in ("town", "split"):
            f.create_dataset(name, (0,), TEXT, maxshape=(None,), chunks=(1024,))
        self.count = 0
        self.failed = False  # a write failed: the partial file is not kept
        self._buffer: list[dict[str, Any]] = []

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, kind: type[BaseException] | None, *exc: object) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()

    def append_frame(self, frame: Frame, episode: int, split: str = "") -> None:
        row = {column: getattr(frame, name) for name, (column, _) in FRAME_COLUMNS.items()}
        row["episode"] = episode  # the caller numbers the episodes of its file
        self.append(**row, rgb=frame.rgb, semantic=frame.semantic, town=frame.town, split=split)

    def append(self, **row: Any) -> None:
        rgb = np.asarray(row["rgb"])
        expected = (self.camera.height, self.camera.width, 3)
        if rgb.shape != expected or rgb.dtype != np.uint8:
            raise DatasetError(
                f"{self.path}: rgb {rgb.shape} {rgb.dtype}, expected {expected} uint8"
            )
        if "semantic" in self.file:
            semantic = np.asarray(row["semantic"])
            if semantic.shape != expected[:2] or semantic.dtype != np.uint8:
                raise DatasetError(f"{self.path}: semantic {semantic.shape} does not match rgb")
            if semantic.size and semantic.max() >= NUM_CARLA_LABELS:
                raise DatasetError(f"{self.path}: label id {semantic.max()} is above 12")
        self._buffer.append(row)
        if len(self._buffer) >= CHUNK_FRAMES:
            self.flush()

    def flush(self) -> None:
        if not self._buffer:
            return
        rows, self._buffer = self._buffer, []
        n, start = len(rows), self.count
        f = self.file
        names = ["rgb", *(["semantic"] if "semantic" in f else []), *SCALARS, "town", "split"]
        try:
            for name in names:
                data = f[name]
                data.resize(start + n, axis=0)
                text = name in ("town", "split")
                values = [r.get(name, "" if text else 0) for r in rows]
                data[start : start + n] = values if text else np.asarray(values, data.dtype)
        except (OSError, RuntimeError) as err:
            self.failed = True
            raise DatasetError(f"could not write {self.path}: {write_failure(err)}") from None
        self.count += n

    def close(self) -> None:
        """Write what is buffered and move the file to `path`; a file that cannot be written
        (a full disk, a file-size limit) is removed, and `path` keeps what it held."""
        if self.file.id.valid:
            self.flush()
            try:
                self.file.attrs["frames"] = self.count
                self.file.close()
            except (OSError, RuntimeError) as err:
                self.failed = True
                self.abort()
                raise DatasetError(f"could not write {self.path}: {write_failure(err)}") from None
            self.partial.replace(self.path)

    def abort(self) -> None:
        """Stop writing: the partial file is removed, or kept (closed) with `keep_partial`
        unless writing it failed, when what it holds cannot be trusted."""
        keep = self.keep_partial and not self.failed
        if self.file.id.valid:
            with contextlib.suppress(DatasetError):
                if keep:
                    self.flush()
            keep = keep and not self.failed
            with contextlib.suppress(OSError, RuntimeError):  # its writes failed already
                if keep:
                    self.file.attrs["frames"] = self.count
                self.file.close()
        if not keep:
            self.partial.unlink(missing_ok=True)


class Dataset:
    """Read access to one dataset file (metadata in memory, pixels streamed from disk)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self.file = h5py.File(self.path, "r")
        except (OSError, FileNotFoundError) as err:
            raise DatasetError(f"cannot open {self.path} as HDF5: {err}") from None
        f = self.file
        if f.attrs.get("format") != FORMAT:
            raise DatasetError(
                f"{self.path} is not an slr dataset (format attribute "
                f"{f.attrs.get('format')!r}, expected {FORMAT!r})"
            )
        missing = [k for k in ("rgb", *SCALARS, "town") if k not in f and k not in SCALAR_DEFAULTS]
        if missing:
            raise DatasetError(f"{self.path}: missing datasets {', '.join(missing)}")
        try:
            self.camera = Camera(**json.loads(f.attrs["camera"]))
        except (KeyError, TypeError, ValueError) as err:
            raise DatasetError(f"{self.path}: camera attribute is not a camera ({err})") from None
        self.paint = str(f.attrs.get("paint", LEGACY_PAINT))
        self.has_semantic = "semantic" in f
        # how the labels were made: the expert and the command's timing (None: not recorded,
        # a file from before slr recorded it or imported from CARLA)
        self.labelling: dict[str, str] | None = (
            json.loads(f.attrs["labelling"]) if "labelling" in f.attrs else None
        )

    def __len__(self) -> int:
        return int(self.file["rgb"].shape[0])

    def __enter__(self) -> Dataset:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self.file.id.valid:
            self.file.close()

    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self.file.attrs)

    @property
    def content_id(self) -> str:
        """Hashed from the frames on each call: it reads the whole file."""
        return content_id(self.file)

    def column(self, name: str) -> np.ndarray:
        if name not in self.file and name in SCALAR_DEFAULTS:  # a column older files lack
            return np.full(len(self), SCALAR_DEFAULTS[name], SCALARS[name])
        data = self.file[name][:]
        return data.astype(str) if name in ("town", "split") else data

    def info(self) -> dict[str, Any]:
        attrs = self.attrs
        out = {
            "path": str(self.path),
            "frames": len(self),
            "camera": asdict(self.camera) | {"kind": self.camera.kind},
            "paint": self.paint,
            "has_semantic": self.has_semantic,
            "source": str(attrs.get("source", "")),
            "seed": int(attrs["seed"]) if "seed" in attrs else None,
            "labelling": self.labelling,
        }
        if len(self):
            out["towns"] = sorted({str(t) for t in self.column("town")})
            out["weathers"] = sorted(int(w) for w in np.unique(self.column("weather")))
            out["episodes"] = int(len(np.unique(self.column("episode"))))
            splits = self.column("split")
            out["splits"] = {str(s): int((splits == s).sum()) for s in np.unique(splits) if s}
        return out

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[dict[str, Any]]:
        stop = len(self) if stop is None else stop
        for i in range(start, stop):
            yield self.row(i)

    def row(self, i: int) -> dict[str, Any]:
        f = self.file
        out = {"rgb": f["rgb"][i]}
        if self.has_semantic:
            out["semantic"] = f["semantic"][i]
        for name in SCALARS:
            out[name] = f[name][i] if name in f else SCALAR_DEFAULTS[name]
        out["town"] = f["town"][i].decode() if isinstance(f["town"][i], bytes) else f["town"][i]
        return out


def dataset_labelling(data: Path) -> dict[str, str] | None:
    """How `data`'s labels were made (None: not recorded)."""
    with Dataset(data) as ds:
        return ds.labelling


def require_split(data: Path, split: str) -> None:
    """A clear error before any training when the frames to measure on are missing."""
    with Dataset(data) as ds:
        splits = set(ds.column("split")) - {""}
    if split not in splits and not (split == "val" and not splits):
        hint = " (a CoRL2017 dataset has Town02 frames for it; or ask for split 'val')"
        raise DatasetError(
            f"{data} has no {split!r} split; it has {', '.join(sorted(splits)) or 'none'}"
            + (hint if split == "test" else "")
        )


class TorchFrames:
    """A PyTorch Dataset over one file that reads each item from disk when asked, so a file
    larger than memory still trains. The HDF5 handle opens lazily in each worker process."""

    def __init__(
        self,
        path: str | Path,
        indices: np.ndarray | None = None,
        fields: tuple[str, ...] = ("rgb", "semantic", "steer"),
    ):
        self.path = Path(path)
        with Dataset(self.path) as ds:
            self.length = len(ds)
            if "semantic" in fields and not ds.has_semantic:
                raise DatasetError(f"{self.path} has no semantic maps")
        self.indices = np.arange(self.length) if indices is None else np.asarray(indices)
        self.fields = fields
        self._file: h5py.File | None = None

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict[str, Any]:
        import torch

        if self._file is None:
            self._file = h5py.File(self.path, "r")
        j = int(self.indices[i])
        out = {}
        for name in self.fields:
            value = self._file[name][j]
            if name == "rgb":
                out[name] = torch.from_numpy(np.ascontiguousarray(value)).permute(2, 0, 1)
            elif name == "semantic":
                out[name] = torch.from_numpy(value.astype(np.int64))
            else:
                out[name] = torch.tensor(float(value), dtype=torch.float32)
        return out

    def __getstate__(self) -> dict[str, Any]:  # DataLoader workers reopen the file themselves
        state = dict(self.__dict__)
        state["_file"] = None
        return state
