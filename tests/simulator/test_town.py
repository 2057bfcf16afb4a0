import numpy as np

from services.core.labels import CARLA_LABELS
from services.simulator.opendrive import read_opendrive
from services.simulator.town import GROUND_LABEL, Material, build_town, load_town, town_path

L = {label.name: label.id for label in CARLA_LABELS}


def test_ground_has_roads_sidewalks_and_grass_and_paint_beside_them(town01):
    labels = set(np.unique(GROUND_LABEL[town01.material]).tolist())
    assert {L["Roads"], L["Sidewalks"], L["Vegetation"]} <= labels
    # the paint field (paint.py) reaches ~0.4 m either side of ~2.3 km of centre line
    assert len(town01.paint) > 100_000
    assert (
        town01.material[town01.paint.cells(town01.material.shape)] == Material.ASPHALT
    ).mean() > 0.95


def test_dressing_has_every_kind_of_prop(town01):
    counts = town01.props.counts()
    for name in (
        "Buildings",
        "Walls",
        "Fences",
        "Vegetation",
        "Poles",
        "TrafficSigns",
        "Vehicles",
        "Other",
    ):
        assert counts.get(name, 0) > 0, name


def test_no_prop_stands_on_the_carriageway(town01):
    p = town01.props
    ground = ~p.billboard & (p.z0 < 1.0)
    row, col = town01.cell(p.x[ground], p.y[ground])
    on_road = town01.on_road[row, col]
    assert not on_road.any(), p.label[ground][on_road]


def test_dressing_is_deterministic_from_the_seed():
    network = read_opendrive(town_path("Town02"))
    a, b, c = build_town(network, 5), build_town(network, 5), build_town(network, 6)
    assert np.array_equal(a.props.x, b.props.x) and np.array_equal(a.props.color, b.props.color)
    assert len(a.props) != len(c.props) or not np.array_equal(a.props.x, c.props.x)


def test_unknown_town_is_named():
    import pytest

    with pytest.raises(ValueError, match="Town01, Town02 or procedural"):
        load_town("Town99")
