"""The dashboard in a real browser: one `slr up` on free loopback ports with a data directory
of its own, and one headless Chromium, shared by the whole session."""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from selenium import webdriver
from selenium.webdriver.chrome.options import Options
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.remote.webdriver import WebDriver

from services.stack.launcher import free_port
from tests.conftest import REPO, bus_env
from tests.helpers.processes import UpProcess

START_TIMEOUT_S = 120  # slr up on 2 busy cores: five processes importing torch
# where the panels' screenshots go when asked for (docs/img); unset: none are taken
SCREENSHOTS = os.environ.get("SLR_DASHBOARD_SCREENSHOTS")


@dataclass
class Stack:
    url: str
    data_dir: Path
    up: UpProcess


@pytest.fixture(scope="session")
def stack(tmp_path_factory) -> Iterator[Stack]:
    """A real `slr up`: router, simulator (closed loop), perception, control, analysis."""
    data_dir = tmp_path_factory.mktemp("browser-stack") / "data"
    port = free_port()
    env = bus_env(
        f"tcp/127.0.0.1:{free_port()}",
        SLR_API_PORT=str(port),
        SLR_DATA_DIR=str(data_dir),
        SLR_SIM_STEER_TIMEOUT_S="2.0",  # a loaded machine still answers in time
    )
    up = UpProcess(env, cwd=REPO)
    try:
        url = f"http://127.0.0.1:{port}"
        up.wait_healthy(url, START_TIMEOUT_S)
        yield Stack(url, data_dir, up)
    finally:
        up.stop()


def chromium_paths() -> tuple[str, str]:
    chromium, driver = shutil.which("chromium"), shutil.which("chromedriver")
    if chromium is None or driver is None:
        pytest.fail("chromium and chromedriver are needed: run scripts/browser/install.sh")
    return chromium, driver


@pytest.fixture(scope="session")
def browser() -> Iterator[WebDriver]:
    """Headless Chromium with its console log kept; the driver named here, never downloaded."""
    chromium, driver_path = chromium_paths()
    options = Options()
    options.binary_location = chromium
    for argument in (
        "--headless=new",
        "--no-sandbox",
        "--disable-dev-shm-usage",
        "--window-size=1400,1000",
    ):
        options.add_argument(argument)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=options, service=Service(executable_path=driver_path))
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()
