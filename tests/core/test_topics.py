import re
from pathlib import Path

import pytest

from services.core.messages import CODECS
from services.core.topics import ALIVE, FRAME, STATE, STEERING, TOPICS, Delivery

REPO = Path(__file__).resolve().parents[2]


def test_keys_are_unique_and_schemas_resolve():
    patterns = [t.pattern for t in TOPICS.values()]
    assert len(set(patterns)) == len(patterns)
    assert len(set(TOPICS)) == len(TOPICS)
    for topic in TOPICS.values():
        assert topic.schema is None or topic.schema in CODECS, topic.name
        assert isinstance(topic.delivery, Delivery) and topic.publisher


def test_every_design_key_is_registered():
    design = {
        "slr/sim/{sim}/frame",
        "slr/sim/{sim}/state",
        "slr/perception/{sim}/latent",
        "slr/control/{sim}/steering",
        "slr/analysis/jobs/{job}",
        "slr/alive/{service}/{instance}",
    }
    registered = {f"slr/{t.pattern}" for t in TOPICS.values()}
    assert design <= registered  # the registry may only gain keys (documented in README)
    readme = (REPO / "README.md").read_text()
    for extra in registered - design:
        assert f"`{extra}`" in readme, f"{extra} is not documented in README.md"


def test_key_building_and_matching():
    assert FRAME.key("slr", sim="sim0") == "slr/sim/sim0/frame"
    assert FRAME.wildcard("lab") == "lab/sim/*/frame"
    assert STEERING.match("slr", "slr/control/a-1/steering") == {"sim": "a-1"}
    assert ALIVE.match("slr", "slr/alive/router/h-1") == {"service": "router", "instance": "h-1"}
    assert STATE.match("slr", "slr/sim/x/state") == {"sim": "x"}
    assert STATE.match("slr", "other/sim/x/state") is None
    with pytest.raises(ValueError, match="needs sim"):
        FRAME.key("slr")
    with pytest.raises(ValueError, match="key chunk"):
        FRAME.key("slr", sim="a/b")


def test_no_key_string_is_written_outside_the_registry():
    # A literal that looks like one of our keys ("<root>/sim/", "/steering", ...) in the
    # package, apart from topics.py, means a key was written inline.
    pattern = re.compile(r"[\"'][^\"'\n]*/(sim|perception|control|analysis|alive)/[^\"'\n]*[\"']")
    offenders = []
    for path in (REPO / "services").rglob("*.py"):
        if path.name == "topics.py":
            continue
        for number, line in enumerate(path.read_text().splitlines(), 1):
            if pattern.search(line) and not line.lstrip().startswith("#"):
                offenders.append(f"{path.relative_to(REPO)}:{number}: {line.strip()}")
    assert not offenders, offenders
