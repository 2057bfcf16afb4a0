import pytest

from services.simulator.town import load_town


@pytest.fixture(scope="session")
def town01():
    return load_town("Town01", seed=0)


@pytest.fixture(scope="session")
def town02():
    return load_town("Town02", seed=0)
