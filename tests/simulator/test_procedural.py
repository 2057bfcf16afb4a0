import numpy as np
import pytest

from services.simulator.lanes import LaneGraph
from services.simulator.procedural import procedural_network
from services.simulator.town import load_town
from services.simulator.weather import WEATHERS
from services.simulator.world import World


def junction_sizes(network):
    """Approaches per junction: 3 for a T, 4 for an X."""
    return [
        len({c.incoming_road for c in connections}) for connections in network.junctions.values()
    ]


def test_seeds_give_t_and_x_junctions_and_curves():
    sizes, curvatures = [], []
    for seed in range(8):
        network = procedural_network(seed)
        sizes += junction_sizes(network)
        curvatures += [
            abs(g.curvature)
            for r in network.roads.values()
            if not r.in_junction
            for g in r.geometries
            if g.curvature
        ]
    assert 3 in sizes and 4 in sizes
    radii = 1 / np.array(curvatures)
    assert radii.min() < 20 and radii.max() > 40  # tight corners and gentle bends


@pytest.mark.parametrize("seed", [0, 5])
def test_every_lane_is_linked_and_continuous(seed):
    graph = LaneGraph(procedural_network(seed))
    assert graph.stats()["dead_ends"] == 0
    for i in graph.driving:
        end = graph.lanes[i].points[-1]
        for j in graph.lanes[i].successors:
            assert np.linalg.norm(graph.lanes[j].points[0] - end) < 0.6


def test_same_seed_same_town():
    a, b = procedural_network(4), procedural_network(4)
    assert [r.length for r in a.roads.values()] == [r.length for r in b.roads.values()]
    assert [r.length for r in procedural_network(5).roads.values()] != [
        r.length for r in a.roads.values()
    ]


@pytest.mark.slow
def test_the_expert_drives_a_procedural_town():
    world = World(load_town("procedural:2"), seed=1)
    world.start_episode(WEATHERS[1], noisy=False)
    for _ in range(1700):
        world.observe(render=False)
        world.advance()
    summary = world.metrics.summary()
    assert summary["distance_km"] > 1.0 and summary["time_in_lane"] == 1.0
    assert world.route.turns >= 3 and world.metrics.resets == 0
    frame = world.observe()
    assert frame.semantic.max() <= 12 and frame.town == "procedural:2"
