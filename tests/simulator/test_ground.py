import numpy as np

from services.core.labels import CARLA_LABELS
from services.simulator.ground import GROUND_LABEL, Material

L = {label.name: label.id for label in CARLA_LABELS}


def test_ground_has_roads_sidewalks_and_grass_and_paint_beside_them(town01):
    labels = set(np.unique(GROUND_LABEL[town01.material]).tolist())
    assert {L["Roads"], L["Sidewalks"], L["Vegetation"]} <= labels
    # the paint field (paint.py) reaches ~0.4 m either side of ~2.3 km of centre line
    assert len(town01.paint) > 100_000
    assert (
        town01.material[town01.paint.cells(town01.material.shape)] == Material.ASPHALT
    ).mean() > 0.95
