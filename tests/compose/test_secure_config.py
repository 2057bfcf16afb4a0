"""docker-compose.secure.yml over docker-compose.yml, as compose merges them (`config`, no
engine, no build): each container's settings are valid slr settings once its mounts are the
`slr certs` files they name, the router is the secure one, and each service logs in as itself."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from services.core.bus import zenoh_config
from services.core.secure import SERVICE_USERS, CertSet, write_cert_set
from services.core.settings import Settings
from services.stack.processes import PROCESSES
from tests.compose.conftest import REPO

pytestmark = pytest.mark.compose


def compose_cli() -> list[str]:
    docker = shutil.which("docker")
    plugin = docker and subprocess.run([docker, "compose", "version"], capture_output=True)
    if plugin and plugin.returncode == 0:
        return [docker, "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    pytest.skip("no compose CLI (scripts/compose/engine.sh installs one)")


@pytest.fixture(scope="module")
def merged(tmp_path_factory) -> tuple[dict, CertSet]:
    certs = CertSet(tmp_path_factory.mktemp("compose-certs"))
    write_cert_set(certs.root)
    done = subprocess.run(
        [*compose_cli(), "-f", "docker-compose.yml", "-f", "docker-compose.secure.yml", "config"],
        cwd=REPO,
        env={"PATH": "/usr/local/bin:/usr/bin:/bin", "SLR_CERTS": str(certs.root)},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    return yaml.safe_load(done.stdout)["services"], certs


def binds(service: dict) -> list[dict]:
    """The service's bind mounts (the named volume is written as a short string)."""
    return [v for v in service["volumes"] if isinstance(v, dict) and v["type"] == "bind"]


def settings_in(service: dict) -> Settings:
    """The container's SLR_* settings, its mounted paths read as the host files behind them."""
    mounts = {v["target"]: v["source"] for v in binds(service)}
    values = {
        name.removeprefix("SLR_").lower(): mounts.get(str(value), str(value))
        for name, value in service["environment"].items()
        if name.startswith("SLR_")
    }
    return Settings(_env_file=None, **values)


def test_the_router_listens_on_tls_only_with_users_and_access_control(merged) -> None:
    services, certs = merged
    router = settings_in(services["router"])
    assert router.zenoh_listen == ["tls/0.0.0.0:7447"] and router.zenoh_access_control
    assert router.zenoh_tls_key == certs.router_key and router.zenoh_users_file == certs.users_file
    options = zenoh_config(router, "router")
    assert options.get_json("access_control")  # the rules from the registry are in place
    assert all(v.get("read_only") for v in binds(services["router"]))
    mounted = {Path(v["source"]) for v in binds(services["router"])}
    assert mounted == {certs.router_cert, certs.router_key, certs.users_file}


def test_each_service_logs_in_as_itself_with_only_its_own_password(merged) -> None:
    services, certs = merged
    assert set(services) == {p.name for p in PROCESSES}
    for name in SERVICE_USERS:
        settings = settings_in(services[name])
        assert settings.zenoh_user == name and settings.zenoh_connect == ["tls/router:7447"]
        assert settings.zenoh_password_file == certs.password_file(name)
        assert settings.zenoh_tls_root_ca == certs.ca
        zenoh_config(settings)  # TLS endpoints and login fit together
        assert all(v.get("read_only") for v in binds(services[name])), name
        mounted = {Path(v["source"]) for v in binds(services[name])}
        api_token = {certs.api_token_file} if name == "analysis" else set()
        assert mounted == {certs.ca, certs.password_file(name), *api_token}, name
        assert (settings.api_token_file == certs.api_token_file) == (name == "analysis"), name
