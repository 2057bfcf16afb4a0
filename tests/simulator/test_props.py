import dataclasses

import numpy as np

from services.simulator.ground import Material
from services.simulator.opendrive import read_opendrive
from services.simulator.props import PropRow, Props, box_row
from services.simulator.town import build_town, town_path


def test_a_prop_row_is_a_row_of_props():
    assert PropRow._fields == tuple(f.name for f in dataclasses.fields(Props))
    row = box_row(1.0, 2.0, 0.5, 4.0, 2.0, 1.5, "Vehicles", Material.CAR, (9, 8, 7), z0=0.25)
    props = Props.from_rows([row, row._replace(billboard=True)])
    assert (row.half_length, row.half_width, row.material) == (2.0, 1.0, int(Material.CAR))
    for name, value in row._asdict().items():
        assert np.array_equal(getattr(props, name)[0], value), name
    assert props.color.shape == (2, 3) and props.color.dtype == np.uint8
    assert props.billboard.tolist() == [False, True]
    empty = Props.empty()
    assert len(empty) == 0 and len(empty.concat(props)) == 2
    assert all(getattr(empty, f).dtype == getattr(props, f).dtype for f in PropRow._fields)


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
