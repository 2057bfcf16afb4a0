import numpy as np
import pytest

from services.core.labels import (
    BUILTIN_TABLES,
    CARLA_LABELS,
    IDENTITY,
    PAPER,
    RemappingError,
    RemappingTable,
    colourise,
    one_hot,
)

# docs/design.md section 1.3, verbatim.
EXPECTED = [
    (0, "None", (0, 0, 0), "None"),
    (1, "Buildings", (70, 70, 70), "Other"),
    (2, "Fences", (190, 153, 153), "Fences"),
    (3, "Other", (72, 0, 90), "Other"),
    (4, "Pedestrians", (220, 20, 60), "Other"),
    (5, "Poles", (153, 153, 153), "Fences"),
    (6, "RoadLines", (157, 234, 50), "RoadLines"),
    (7, "Roads", (128, 64, 128), "Roads"),
    (8, "Sidewalks", (244, 35, 232), "Sidewalks"),
    (9, "Vegetation", (107, 142, 35), "Other"),
    (10, "Vehicles", (0, 0, 255), "Vehicles"),
    (11, "Walls", (102, 102, 156), "Other"),
    (12, "TrafficSigns", (220, 220, 0), "Fences"),
]


def test_the_13_carla_labels_exactly():
    assert [(x.id, x.name, x.color) for x in CARLA_LABELS] == [e[:3] for e in EXPECTED]


def test_paper_table_is_table_one():
    assert PAPER.as_dict() == {name: target for _, name, _, target in EXPECTED}
    targets = PAPER.target_labels
    assert targets.names == [
        "None",
        "Fences",
        "Other",
        "RoadLines",
        "Roads",
        "Sidewalks",
        "Vehicles",
    ]
    assert [x.id for x in targets] == list(range(7))
    assert [x.color for x in targets] == [CARLA_LABELS.by_name(n).color for n in targets.names]


def test_identity_keeps_every_label():
    assert IDENTITY.is_identity and len(IDENTITY.target_labels) == 13
    assert set(BUILTIN_TABLES) == {"identity", "paper"}
    ids = np.arange(13, dtype=np.uint8).reshape(1, 13)
    assert (IDENTITY.apply(ids) == ids).all()


def test_apply_is_one_lookup_per_pixel():
    label_map = np.random.default_rng(0).integers(0, 13, (88, 200), dtype=np.uint8)
    remapped = PAPER.apply(label_map)
    assert remapped.shape == label_map.shape and remapped.dtype == np.uint8
    names = PAPER.target_labels.names
    for src in range(13):
        expected = names.index(PAPER.as_dict()[CARLA_LABELS[src].name])
        assert (remapped[label_map == src] == expected).all()
    carla = PAPER.apply_carla(label_map)
    assert set(np.unique(carla)) <= {0, 2, 3, 6, 7, 8, 10}


def test_colourise_and_one_hot():
    label_map = np.array([[0, 7], [8, 12]], dtype=np.uint8)
    rgb = colourise(label_map)
    assert rgb.shape == (2, 2, 3) and tuple(rgb[0, 1]) == (128, 64, 128)
    hot = one_hot(label_map)
    assert hot.shape == (13, 2, 2) and hot.dtype == np.float32
    assert (hot.sum(axis=0) == 1).all() and hot[12, 1, 1] == 1
    batch = one_hot(np.stack([label_map, label_map]))
    assert batch.shape == (2, 13, 2, 2)
    with pytest.raises(ValueError, match="13"):
        colourise(np.array([[13]], dtype=np.uint8))
    with pytest.raises(ValueError, match="label id 7 >= num_classes 7"):
        one_hot(np.array([[7]]), num_classes=7)


def full(**changes: str) -> dict[str, str]:
    table = {n: n for n in CARLA_LABELS.names}
    table.update(changes)
    return table


def test_user_table_is_validated_and_names_the_offender():
    table = RemappingTable.from_mapping("mine", full(RoadLines="Roads"))
    assert "RoadLines" not in table.target_labels and len(table.target_labels) == 12

    incomplete = full()
    del incomplete["Poles"]
    with pytest.raises(RemappingError, match="Poles") as err:
        RemappingTable.from_mapping("t", incomplete)
    assert err.value.label == "Poles"

    with pytest.raises(RemappingError, match="Kerbs") as err:
        RemappingTable.from_mapping("t", {**full(), "Kerbs": "Roads"})
    assert err.value.label == "Kerbs"

    with pytest.raises(RemappingError, match="Tarmac") as err:
        RemappingTable.from_mapping("t", full(Roads="Tarmac"))
    assert err.value.label == "Tarmac"

    twice = [*full().items(), ("Roads", "Other")]
    with pytest.raises(RemappingError, match="more than once") as err:
        RemappingTable.from_mapping("t", twice)
    assert err.value.label == "Roads"

    with pytest.raises(RemappingError, match="table name"):
        RemappingTable.from_mapping("no spaces/here", full())


def test_merging_a_class_folds_its_labels_and_names_the_table_by_its_mapping():
    merged = PAPER.merged("Fences", "Other")
    assert merged.as_dict()["Poles"] == "Other" and merged.as_dict()["Fences"] == "Other"
    assert len(merged.target_labels) == len(PAPER.target_labels) - 1
    # the same table reached two ways has one name (and so one set of cached models)
    a = IDENTITY.merged("Poles", "Fences").merged("Fences", "Walls")
    b = IDENTITY.merged("Fences", "Walls").merged("Poles", "Walls")
    assert a.as_dict() == b.as_dict() and a.name == b.name
    assert a.name != IDENTITY.merged("Poles", "Walls").name
    with pytest.raises(RemappingError, match="not a class of table 'paper'") as err:
        PAPER.merged("Poles", "Roads")  # Poles is folded into Fences there
    assert err.value.label == "Poles"
    with pytest.raises(RemappingError, match="into itself"):
        PAPER.merged("Roads", "Roads")
