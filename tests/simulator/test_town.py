import pytest

from services.simulator.town import load_town


def test_unknown_town_is_named():
    with pytest.raises(ValueError, match="Town01, Town02 or procedural"):
        load_town("Town99")
