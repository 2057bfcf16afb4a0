import pytest
from pydantic import ValidationError

from services.core.settings import Settings


def test_defaults_are_local_and_client_mode(monkeypatch):
    for name in ("SLR_ZENOH_MODE", "SLR_ZENOH_CONNECT", "SLR_API_PORT", "SLR_NAMESPACE"):
        monkeypatch.delenv(name, raising=False)
    settings = Settings()
    assert settings.zenoh_mode == "client"
    assert settings.zenoh_connect == ["tcp/127.0.0.1:7447"]
    assert settings.zenoh_connect_timeout_ms == -1 and not settings.zenoh_multicast_scouting
    assert settings.namespace == "slr" and settings.api_port == 8000


def test_environment_with_prefix(monkeypatch, tmp_path):
    monkeypatch.setenv("SLR_ZENOH_MODE", "peer")
    monkeypatch.setenv("SLR_ZENOH_CONNECT", "tcp/127.0.0.1:1, tcp/127.0.0.1:2")
    monkeypatch.setenv("SLR_ZENOH_LISTEN", '["tcp/0.0.0.0:7447"]')
    monkeypatch.setenv("SLR_NAMESPACE", "lab")
    monkeypatch.setenv("SLR_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("SLR_API_HOST", "0.0.0.0")
    monkeypatch.setenv("SLR_API_PORT", "9000")
    s = Settings()
    assert s.zenoh_mode == "peer"
    assert s.zenoh_connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert s.zenoh_listen == ["tcp/0.0.0.0:7447"]
    assert (s.namespace, s.data_dir, s.api_host, s.api_port) == ("lab", tmp_path, "0.0.0.0", 9000)


@pytest.mark.parametrize(
    "name, value, message",
    [
        ("SLR_ZENOH_MODE", "server", "client"),
        ("SLR_ZENOH_CONNECT", "127.0.0.1:7447", "proto/host:port"),
        ("SLR_NAMESPACE", "a/b", "key chunk"),
        ("SLR_API_PORT", "70000", "65535"),
    ],
)
def test_bad_values_are_refused_with_a_reason(monkeypatch, name, value, message):
    monkeypatch.setenv(name, value)
    with pytest.raises(ValidationError, match=message):
        Settings()
