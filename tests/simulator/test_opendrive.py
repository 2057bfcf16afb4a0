import math

import numpy as np
import pytest

from services.simulator.lanes import LaneGraph
from services.simulator.opendrive import Geometry, OpenDriveError, parse_opendrive, read_opendrive
from services.simulator.town import town_path


@pytest.mark.parametrize(
    "name, lanes, in_junction, km",
    [("Town01", 124, 72, 6.4), ("Town02", 88, 48, 2.9)],  # the facts in the towns' README
)
def test_carla_towns_read_as_measured(name, lanes, in_junction, km):
    network = read_opendrive(town_path(name))
    stats = LaneGraph(network).stats()
    assert stats["driving_lanes"] == lanes
    assert stats["junction_lanes"] == in_junction
    assert stats["lane_km"] == pytest.approx(km, abs=0.06)
    assert stats["dead_ends"] == 0
    widths = {round(float(w), 2) for p in LaneGraph(network).lanes for w in p.widths[:1]}
    assert 4.0 in widths


def test_successor_lanes_continue_where_a_lane_ends(town01):
    graph = town01.lanes
    for i in graph.driving:
        end = graph.lanes[i].points[-1]
        for j in graph.lanes[i].successors:
            gap = np.linalg.norm(graph.lanes[j].points[0] - end)
            assert gap < 0.6, (graph.lanes[i].key, graph.lanes[j].key, gap)


def test_arc_geometry_is_exact():
    quarter = Geometry(s=0, x=0, y=0, hdg=0, length=math.pi / 2 * 10, curvature=0.1)
    x, y, h = quarter.at(np.array([quarter.length]))
    assert (x[0], y[0], h[0]) == pytest.approx((10.0, 10.0, math.pi / 2))
    line = Geometry(s=0, x=1, y=2, hdg=math.pi / 2, length=5)
    x, y, _ = line.at(np.array([5.0]))
    assert (x, y) == pytest.approx((1.0, 7.0))


ROAD = """<OpenDRIVE><header/><road id="1" length="10" junction="-1"><planView>
<geometry s="0" x="0" y="0" hdg="0" length="10">{geometry}</geometry></planView>
<lanes><laneSection s="0"><center><lane id="0" type="none"/></center>
<right><lane id="-1" type="driving">{width}</lane></right></laneSection></lanes>{link}
</road></OpenDRIVE>"""
WIDTH = '<width sOffset="0" a="4" b="0" c="0" d="0"/>'


@pytest.mark.parametrize(
    "text, message",
    [
        ("not xml at all", "not XML"),
        ("<Other/>", "not <OpenDRIVE>"),
        ("<OpenDRIVE/>", "no roads"),
        (ROAD.format(geometry="<spiral/>", width=WIDTH, link=""), "spiral"),
        (ROAD.format(geometry="<line/>", width="", link=""), "lane -1 has no width"),
        (ROAD.format(geometry='<arc curvature="x"/>', width=WIDTH, link=""), "not a number"),
        (
            ROAD.format(
                geometry="<line/>",
                width=WIDTH,
                link='<link><successor elementType="road" elementId="9"/></link>',
            ),
            "missing road 9",
        ),
    ],
)
def test_malformed_opendrive_is_refused_with_the_reason(text, message):
    with pytest.raises(OpenDriveError, match=message):
        parse_opendrive(text)


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(OpenDriveError, match="cannot read"):
        read_opendrive(tmp_path / "nope.xodr")
