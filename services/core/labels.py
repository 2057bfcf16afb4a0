"""The 13 CARLA 0.8 semantic labels, colour and one-hot helpers, and label remapping tables.

Ids are CARLA 0.8's (the red channel of its raw semantic image); colours are those of the 0.8
Python converter and the paper (docs/design.md section 1.3).
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class Label:
    id: int
    name: str
    color: tuple[int, int, int]


class LabelSet:
    """An ordered set of labels whose ids are 0..K-1 (compact)."""

    def __init__(self, name: str, labels: Iterable[Label]):
        self.name = name
        self.labels: tuple[Label, ...] = tuple(labels)
        if [label.id for label in self.labels] != list(range(len(self.labels))):
            raise ValueError(f"label set {name!r}: ids must be 0..{len(self.labels) - 1}")
        self._by_name = {label.name: label for label in self.labels}
        if len(self._by_name) != len(self.labels):
            raise ValueError(f"label set {name!r}: duplicate label names")

    def __len__(self) -> int:
        return len(self.labels)

    def __iter__(self):
        return iter(self.labels)

    def __getitem__(self, label_id: int) -> Label:
        return self.labels[label_id]

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    @property
    def names(self) -> list[str]:
        return [label.name for label in self.labels]

    def by_name(self, name: str) -> Label:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(f"unknown label {name!r}; known: {', '.join(self.names)}") from None

    @cached_property
    def palette(self) -> np.ndarray:
        """(K, 3) uint8 colours indexed by label id."""
        return np.array([label.color for label in self.labels], dtype=np.uint8)

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "labels": [{"id": x.id, "name": x.name, "color": list(x.color)} for x in self.labels],
        }


CARLA_LABELS = LabelSet(
    "carla08",
    [
        Label(0, "None", (0, 0, 0)),
        Label(1, "Buildings", (70, 70, 70)),
        Label(2, "Fences", (190, 153, 153)),
        Label(3, "Other", (72, 0, 90)),
        Label(4, "Pedestrians", (220, 20, 60)),
        Label(5, "Poles", (153, 153, 153)),
        Label(6, "RoadLines", (157, 234, 50)),
        Label(7, "Roads", (128, 64, 128)),
        Label(8, "Sidewalks", (244, 35, 232)),
        Label(9, "Vegetation", (107, 142, 35)),
        Label(10, "Vehicles", (0, 0, 255)),
        Label(11, "Walls", (102, 102, 156)),
        Label(12, "TrafficSigns", (220, 220, 0)),
    ],
)
NUM_CARLA_LABELS = len(CARLA_LABELS)


def colourise(label_map: np.ndarray, label_set: LabelSet = CARLA_LABELS) -> np.ndarray:
    """(..., H, W) label ids -> (..., H, W, 3) uint8 colours."""
    label_map = np.asarray(label_map)
    if label_map.size and int(label_map.max()) >= len(label_set):
        raise ValueError(
            f"label id {int(label_map.max())} is outside {label_set.name} (0..{len(label_set) - 1})"
        )
    return label_set.palette[label_map]


def one_hot(label_map: np.ndarray, num_classes: int = NUM_CARLA_LABELS) -> np.ndarray:
    """(..., H, W) label ids -> (..., K, H, W) float32 one-hot, channels first as the CNNs want."""
    label_map = np.asarray(label_map)
    if label_map.size and int(label_map.max()) >= num_classes:
        raise ValueError(f"label id {int(label_map.max())} >= num_classes {num_classes}")
    eye = np.eye(num_classes, dtype=np.float32)
    return np.moveaxis(eye[label_map], -1, -3)


class RemappingError(ValueError):
    """A remapping table is invalid; `label` names the offending label when there is one."""

    def __init__(self, message: str, label: str | None = None):
        super().__init__(message)
        self.label = label


TABLE_NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


@dataclass(frozen=True)
class RemappingTable:
    """Maps every one of the 13 CARLA labels (by name) to a target label name.

    The targets form a smaller label set whose compact ids follow the targets' CARLA ids, so the
    paper's table yields None, Fences, Other, RoadLines, Roads, Sidewalks, Vehicles = 0..6.
    """

    name: str
    mapping: tuple[tuple[str, str], ...]

    @classmethod
    def from_mapping(
        cls, name: str, mapping: Mapping[str, str] | Iterable[tuple[str, str]]
    ) -> RemappingTable:
        if not isinstance(name, str) or not TABLE_NAME_PATTERN.match(name):
            raise RemappingError(
                f"table name {name!r} must be 1-64 letters, digits, '_', '-' or '.', "
                "starting with a letter or digit"
            )
        pairs = list(mapping.items()) if isinstance(mapping, Mapping) else list(mapping)
        seen: dict[str, str] = {}
        for pair in pairs:
            if not (isinstance(pair, tuple | list) and len(pair) == 2):
                raise RemappingError(f"entry {pair!r} is not a (label, target) pair")
            source, target = pair
            if source not in CARLA_LABELS:
                raise RemappingError(
                    f"unknown source label {source!r}; known: {', '.join(CARLA_LABELS.names)}",
                    label=str(source),
                )
            if source in seen:
                raise RemappingError(f"label {source!r} is mapped more than once", label=source)
            if target not in CARLA_LABELS:
                raise RemappingError(
                    f"label {source!r} maps to unknown label {target!r}; "
                    f"known: {', '.join(CARLA_LABELS.names)}",
                    label=str(target),
                )
            seen[source] = target
        missing = [n for n in CARLA_LABELS.names if n not in seen]
        if missing:
            raise RemappingError(
                f"label {missing[0]!r} is not mapped (missing: {', '.join(missing)}); "
                "a table maps every one of the 13 labels",
                label=missing[0],
            )
        ordered = tuple((n, seen[n]) for n in CARLA_LABELS.names)
        return cls(name=name, mapping=ordered)

    def as_dict(self) -> dict[str, str]:
        return dict(self.mapping)

    @cached_property
    def target_labels(self) -> LabelSet:
        """The compact target label set, ordered by the targets' CARLA ids, CARLA colours kept."""
        targets = sorted({t for _, t in self.mapping}, key=lambda n: CARLA_LABELS.by_name(n).id)
        labels = [Label(i, n, CARLA_LABELS.by_name(n).color) for i, n in enumerate(targets)]
        return LabelSet(self.name, labels)

    @cached_property
    def lut(self) -> np.ndarray:
        """(13,) uint8: CARLA id -> compact target id."""
        targets = self.target_labels
        return np.array([targets.by_name(t).id for _, t in self.mapping], dtype=np.uint8)

    @cached_property
    def carla_lut(self) -> np.ndarray:
        """(13,) uint8: CARLA id -> the target's CARLA id (the map stays in CARLA ids)."""
        return np.array([CARLA_LABELS.by_name(t).id for _, t in self.mapping], dtype=np.uint8)

    def apply(self, label_map: np.ndarray) -> np.ndarray:
        """CARLA ids -> compact target ids, one vectorised lookup."""
        return self.lut[label_map]

    def apply_carla(self, label_map: np.ndarray) -> np.ndarray:
        """CARLA ids -> CARLA ids of the targets (for pictures and camouflage)."""
        return self.carla_lut[label_map]

    @property
    def is_identity(self) -> bool:
        return all(s == t for s, t in self.mapping)

    def merged(self, source: str, into: str) -> RemappingTable:
        """This table with target class `source` folded into target class `into`, named by
        its mapping: the same merge reached two ways is one table (and one set of cached
        models)."""
        targets = self.target_labels
        for name in (source, into):
            if name not in targets:
                raise RemappingError(
                    f"{name!r} is not a class of table {self.name!r}; its classes: "
                    f"{', '.join(targets.names)}",
                    label=name,
                )
        if source == into:
            raise RemappingError(f"cannot merge {source!r} into itself", label=source)
        mapping = {s: (into if t == source else t) for s, t in self.mapping}
        key = json.dumps(mapping, sort_keys=True).encode()
        return RemappingTable.from_mapping(
            f"merged-{hashlib.blake2b(key, digest_size=6).hexdigest()}", mapping
        )


IDENTITY = RemappingTable.from_mapping("identity", {n: n for n in CARLA_LABELS.names})

# Table I of the paper.
PAPER = RemappingTable.from_mapping(
    "paper",
    {
        "None": "None",
        "Buildings": "Other",
        "Fences": "Fences",
        "Other": "Other",
        "Pedestrians": "Other",
        "Poles": "Fences",
        "RoadLines": "RoadLines",
        "Roads": "Roads",
        "Sidewalks": "Sidewalks",
        "Vegetation": "Other",
        "Vehicles": "Vehicles",
        "Walls": "Other",
        "TrafficSigns": "Fences",
    },
)

BUILTIN_TABLES: dict[str, RemappingTable] = {IDENTITY.name: IDENTITY, PAPER.name: PAPER}
