"""The dashboard in headless Chromium against a real `slr up`: it loads clean and only from
its own origin, the live view moves, the forms start real work and show the service's errors
(422, 409, 401) in the page, and the API's own documentation renders offline.

With SLR_DASHBOARD_SCREENSHOTS=DIR the tests also save each panel as DIR/dashboard_<panel>.png
(the smoke comparison's Table II makes the Comparisons panel's picture)."""

from __future__ import annotations

import base64
import time
from collections.abc import Callable
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest
from selenium.common.exceptions import StaleElementReferenceException
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys
from selenium.webdriver.remote.webdriver import WebDriver
from selenium.webdriver.remote.webelement import WebElement
from selenium.webdriver.support.ui import Select, WebDriverWait

from services.core.labels import PAPER
from tests.analysis.conftest import served_api
from tests.browser.conftest import SCREENSHOTS, START_TIMEOUT_S, Stack

STUDY_TIMEOUT_S = 420  # a smoke study trains on 2 cores beside the running pipeline
COMPARISON_TIMEOUT_S = 900
# a test's limit covers the session's slr up (START_TIMEOUT_S) for whichever test comes first
pytestmark = [pytest.mark.browser, pytest.mark.timeout(START_TIMEOUT_S + 120)]
# the paper's table with Poles (and the signs it takes) kept apart from Fences: no shipped
# model reads it
UNTRAINED = {**PAPER.as_dict(), "Poles": "Poles", "TrafficSigns": "Poles"}


def open_page(driver: WebDriver, url: str, panel: str = "live") -> None:
    """A fresh load of the dashboard on `panel`, with the console log of earlier pages read
    off first."""
    driver.get("about:blank")
    driver.get_log("browser")
    driver.get(f"{url}/#{panel}")


def wait_until(driver: WebDriver, condition: Callable[[WebDriver], object], timeout_s: float = 20):
    return WebDriverWait(driver, timeout_s, poll_frequency=0.2).until(condition)


def click_when_it_stays(driver: WebDriver, selector: str, timeout_s: float = 20) -> None:
    """Clicks what `selector` finds. A table the page polls for is drawn anew each time, so an
    element found may be gone before the click reaches it: it is found again until a click
    lands."""
    WebDriverWait(
        driver, timeout_s, poll_frequency=0.2, ignored_exceptions=[StaleElementReferenceException]
    ).until(lambda d: d.find_element(By.CSS_SELECTOR, selector).click() or True)


def attribute_when_it_stays(
    driver: WebDriver, selector: str, name: str, timeout_s: float = 20
) -> str:
    """Attribute `name` of the first element `selector` finds, found again while the table it
    is in is drawn anew under it (see `click_when_it_stays`)."""
    return WebDriverWait(
        driver, timeout_s, poll_frequency=0.2, ignored_exceptions=[StaleElementReferenceException]
    ).until(lambda d: d.find_element(By.CSS_SELECTOR, selector).get_attribute(name))


def by_id(driver: WebDriver, element_id: str) -> WebElement:
    return driver.find_element(By.ID, element_id)


def shown_message(driver: WebDriver, box_id: str, kind: str, timeout_s: float = 30) -> WebElement:
    """The message box once it shows a message of `kind` (error, ok)."""
    box = by_id(driver, box_id)
    wait_until(
        driver,
        lambda d: box.is_displayed() and box.get_attribute("data-kind") == kind,
        timeout_s,
    )
    return box


def severe_entries(driver: WebDriver, provoked: tuple[str, ...] = ()) -> list[dict]:
    """The console's SEVERE entries, but for the failed requests a test provoked on purpose
    (Chromium logs each 4xx answer as one): `provoked` names them "PATH STATUS"."""
    expected = [
        f"{path} - Failed to load resource: the server responded with a status of {status}"
        for path, status in (p.rsplit(" ", 1) for p in provoked)
    ]
    return [
        entry
        for entry in driver.get_log("browser")
        if entry["level"] == "SEVERE" and not any(e in entry["message"] for e in expected)
    ]


def foreign_resources(driver: WebDriver, origin: str) -> list[str]:
    names = driver.execute_script(
        "return performance.getEntriesByType('resource').map(entry => entry.name)"
    )
    assert names, "the page loaded no resource at all"
    return [name for name in names if origin_of(name) != origin]


def origin_of(url: str) -> str:
    parts = urlsplit(url)
    return f"{parts.scheme}://{parts.netloc}"


def editor_ready(driver: WebDriver) -> None:
    """Until the editor has its 13 label selects (GET /labels answered)."""
    selects = "#editor-labels select"
    wait_until(driver, lambda d: len(d.find_elements(By.CSS_SELECTOR, selects)) == 13)


def image_loaded(driver: WebDriver, image: WebElement) -> bool:
    return image.is_displayed() and driver.execute_script(
        "return arguments[0].complete && arguments[0].naturalWidth > 0", image
    )


def option_values(select: WebElement) -> list[str]:
    return [option.get_attribute("value") for option in Select(select).options]


def save_panel(driver: WebDriver, panel: str) -> None:
    """docs/img's picture of a panel, the whole page tall, when SLR_DASHBOARD_SCREENSHOTS asks
    for them."""
    if not SCREENSHOTS:
        return
    folder = Path(SCREENSHOTS)
    folder.mkdir(parents=True, exist_ok=True)
    size = driver.execute_cdp_cmd("Page.getLayoutMetrics", {})["cssContentSize"]
    # the whole window wide: a page drawn beyond the viewport has no scroll bar to leave out
    width = driver.execute_script("return window.innerWidth")
    clip = {"x": 0, "y": 0, "width": width, "height": size["height"], "scale": 1}
    shot = driver.execute_cdp_cmd(
        "Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True, "clip": clip}
    )
    (folder / f"dashboard_{panel}.png").write_bytes(base64.b64decode(shot["data"]))


def live_camera(driver: WebDriver) -> WebElement:
    camera = by_id(driver, "live-camera")
    wait_until(driver, lambda d: camera.is_displayed() and camera.get_attribute("src"), 60)
    return camera


def test_the_page_loads_clean_and_only_from_its_own_origin(browser: WebDriver, stack: Stack):
    open_page(browser, stack.url)
    live_camera(browser)
    for panel in ("studies", "comparisons", "remappings", "datasets"):
        by_id(browser, f"tab-{panel}").click()
        assert by_id(browser, f"panel-{panel}").is_displayed()
    # what every panel reads at start has arrived
    editor_ready(browser)
    wait_until(browser, lambda d: d.find_elements(By.CSS_SELECTOR, "#tables-table tr[data-table]"))
    assert option_values(by_id(browser, "study-preset")) == ["smoke", "default", "paper"]
    legend = browser.find_elements(By.CSS_SELECTOR, "#live-semantic-legend li")
    assert [item.get_attribute("textContent").strip() for item in legend][:3] == [
        "None",
        "Buildings",
        "Fences",
    ]
    assert severe_entries(browser) == []
    assert foreign_resources(browser, stack.url) == []


UNNAMED_CONTROLS = """
const name = (control) => {
  const labelled = control.labels && [...control.labels].some((l) => l.textContent.trim());
  return labelled || control.getAttribute("aria-label") || control.textContent.trim();
};
return [...document.querySelectorAll("button, select, input, a[href]")]
  .filter((control) => control.type !== "hidden" && !name(control))
  .map((control) => control.outerHTML.slice(0, 120));
"""


def test_every_control_is_named_and_the_panels_are_reached_by_keyboard(
    browser: WebDriver, stack: Stack
):
    open_page(browser, stack.url)
    editor_ready(browser)
    wait_until(browser, lambda d: d.find_elements(By.CSS_SELECTOR, "#tables-table tr[data-table]"))
    assert browser.execute_script(UNNAMED_CONTROLS) == []
    by_id(browser, "tab-live").send_keys(Keys.ARROW_RIGHT)
    assert browser.switch_to.active_element == by_id(browser, "tab-studies")
    assert by_id(browser, "panel-studies").is_displayed()
    assert not by_id(browser, "panel-live").is_displayed()
    by_id(browser, "tab-studies").send_keys(Keys.END)
    assert by_id(browser, "panel-datasets").is_displayed()
    # Tab alone walks from the tab row into the panel's form
    reached = []
    for _ in range(12):
        browser.switch_to.active_element.send_keys(Keys.TAB)
        reached.append(browser.switch_to.active_element.get_attribute("id"))
    assert "dataset-frames" in reached and "dataset-start" in reached, reached
    assert browser.execute_script("return location.hash") == "#datasets"


def test_the_live_camera_moves_and_the_metrics_fill(browser: WebDriver, stack: Stack):
    open_page(browser, stack.url)
    camera = live_camera(browser)
    first = camera.screenshot_as_png
    time.sleep(1.0)
    second = camera.screenshot_as_png
    assert first != second, "the camera image did not change in one second"
    assert by_id(browser, "live-bus").text == "connected"
    services = by_id(browser, "live-services").text
    for service in ("simulator", "perception", "control", "analysis"):
        assert service in services
    assert "connected" in by_id(browser, "stream-status").text
    in_lane = browser.find_element(By.CSS_SELECTOR, '[data-metric="in_lane_pct"]')
    wait_until(browser, lambda d: in_lane.text.endswith("%"))
    wait_until(browser, lambda d: by_id(d, "live-remapping").text == "paper")
    if SCREENSHOTS:  # the plot with a few seconds of driving on it
        time.sleep(12)
        save_panel(browser, "live")


def test_swagger_ui_lists_the_endpoints_from_the_service_alone(browser: WebDriver, stack: Stack):
    browser.get("about:blank")
    browser.get(f"{stack.url}/docs")
    wait_until(
        browser,
        lambda d: d.find_elements(By.CSS_SELECTOR, '.opblock-summary-path[data-path="/studies"]'),
        30,
    )
    operations = browser.find_elements(By.CSS_SELECTOR, ".opblock")
    assert len(operations) > 10
    assert foreign_resources(browser, stack.url) == []


def test_redoc_renders_from_the_service_alone(browser: WebDriver, stack: Stack):
    browser.get("about:blank")
    browser.get(f"{stack.url}/redoc")
    wait_until(browser, lambda d: "slr analysis" in d.find_element(By.TAG_NAME, "body").text, 30)
    wait_until(browser, lambda d: "/studies" in d.find_element(By.TAG_NAME, "body").text, 30)
    assert foreign_resources(browser, stack.url) == []


def choose(select: WebElement, value: str) -> None:
    Select(select).select_by_value(value)


def test_the_editor_names_the_missing_label_then_saves_with_a_preview(
    browser: WebDriver, stack: Stack
):
    open_page(browser, stack.url, "remappings")
    editor_ready(browser)
    by_id(browser, "editor-name").send_keys("no_poles_yet")
    for label, target in UNTRAINED.items():
        if label != "Poles":
            choose(by_id(browser, f"map-{label}"), target)
    by_id(browser, "editor-save").click()
    box = shown_message(browser, "editor-message", "error")
    assert box.get_attribute("data-status") == "422"
    assert "'Poles' is not mapped" in box.text
    poles = by_id(browser, "map-Poles")
    assert poles.get_attribute("aria-invalid") == "true"
    assert browser.switch_to.active_element == poles
    others = browser.find_elements(By.CSS_SELECTOR, '#editor-labels select[aria-invalid="true"]')
    assert others == [poles]

    choose(poles, "Poles")
    by_id(browser, "editor-save").click()
    box = shown_message(browser, "editor-message", "ok", 90)
    preview = by_id(browser, "editor-preview")
    wait_until(browser, lambda d: image_loaded(d, preview), 90)
    assert "Fig. 5 preview" in box.text
    assert browser.find_elements(By.CSS_SELECTOR, '#tables-table tr[data-table="no_poles_yet"]')
    save_panel(browser, "remappings")
    browser.find_element(By.CSS_SELECTOR, '[data-action="delete"][data-id="no_poles_yet"]').click()
    box = shown_message(browser, "tables-message", "ok")
    assert "Deleted table no_poles_yet" in box.text
    deleted_row = '#tables-table tr[data-table="no_poles_yet"]'
    wait_until(browser, lambda d: not d.find_elements(By.CSS_SELECTOR, deleted_row))
    assert httpx.get(f"{stack.url}/remappings/no_poles_yet").status_code == 404
    # the built-in tables offer no delete
    assert not browser.find_elements(By.CSS_SELECTOR, '[data-action="delete"][data-id="paper"]')
    assert severe_entries(browser, provoked=("/remappings/no_poles_yet 422",)) == []


def test_switching_to_a_table_without_models_shows_the_409(browser: WebDriver, stack: Stack):
    httpx.put(f"{stack.url}/remappings/untrained", json={"mapping": UNTRAINED}).raise_for_status()
    open_page(browser, stack.url)
    switch = by_id(browser, "pipeline-remapping")
    wait_until(browser, lambda d: "untrained" in option_values(switch))
    choose(switch, "untrained")
    by_id(browser, "pipeline-switch").click()
    box = shown_message(browser, "pipeline-message", "error", 30)
    assert box.get_attribute("data-status") == "409"
    replies = box.find_elements(By.CSS_SELECTOR, "ul.replies li")
    assert replies, box.text
    assert any("refused" in reply.text for reply in replies)
    assert "untrained" in box.text
    # the pipeline keeps the table it had
    wait_until(browser, lambda d: by_id(d, "live-remapping").text == "paper")


def test_without_the_token_a_change_says_so_and_with_it_succeeds(browser: WebDriver, tmp_path):
    token = "dashboard-test-token"
    with served_api(tmp_path, SLR_API_TOKEN=token) as api:
        open_page(browser, api.url, "remappings")
        editor_ready(browser)
        start_from = by_id(browser, "editor-start")
        wait_until(browser, lambda d: "paper" in option_values(start_from))
        choose(start_from, "paper")
        by_id(browser, "editor-load").click()
        by_id(browser, "editor-name").send_keys("paper_copy")
        by_id(browser, "editor-save").click()
        box = shown_message(browser, "editor-message", "error")
        assert box.get_attribute("data-status") == "401"
        assert "This needs the API token" in box.text
        assert httpx.get(f"{api.url}/remappings/paper_copy").status_code == 404

        by_id(browser, "api-token").send_keys(token)
        by_id(browser, "editor-save").click()
        shown_message(browser, "editor-message", "ok", 60)
        assert httpx.get(f"{api.url}/remappings/paper_copy").status_code == 200
        # the token stays with the tab, and is not in the page's address or storage for good
        assert browser.execute_script("return sessionStorage.getItem('slr.apiToken')") == token
        assert browser.execute_script("return localStorage.getItem('slr.apiToken')") is None
        browser.execute_script("sessionStorage.clear()")


def test_a_dataset_collected_from_the_form_is_listed_done(browser: WebDriver, stack: Stack):
    open_page(browser, stack.url, "datasets")
    frames = by_id(browser, "dataset-frames")
    frames.clear()
    frames.send_keys("abc")
    by_id(browser, "dataset-start").click()
    box = shown_message(browser, "dataset-form-message", "error")
    assert box.get_attribute("data-status") == "422" and "frames" in box.text
    frames.clear()
    frames.send_keys("40")
    by_id(browser, "dataset-start").click()
    box = shown_message(browser, "dataset-form-message", "ok")
    dataset_id = box.text.split("as dataset ")[1].split(";")[0]
    row = f'#datasets-table tr[data-job="{dataset_id}"][data-status="done"]'
    wait_until(browser, lambda d: d.find_elements(By.CSS_SELECTOR, row), 120)
    cells = browser.find_element(By.CSS_SELECTOR, row).text
    assert "Town01" in cells and "40" in cells
    save_panel(browser, "datasets")
    assert severe_entries(browser, provoked=("/datasets 422",)) == []


def test_a_study_cancelled_from_its_row_reads_cancelled(browser: WebDriver, stack: Stack):
    open_page(browser, stack.url, "studies")
    wait_until(browser, lambda d: option_values(by_id(d, "study-preset")))
    choose(by_id(browser, "study-preset"), "default")  # minutes of work: time to cancel it
    by_id(browser, "study-start").click()
    shown_message(browser, "study-form-message", "ok")
    job_id = attribute_when_it_stays(browser, '#studies-table [data-action="cancel"]', "data-id")
    click_when_it_stays(browser, f'#studies-table [data-action="cancel"][data-id="{job_id}"]')
    box = shown_message(browser, "studies-message", "ok")
    assert f"Cancelled study {job_id[:8]}" in box.text
    row = f'#studies-table tr[data-job="{job_id}"][data-status="cancelled"]'
    wait_until(browser, lambda d: d.find_elements(By.CSS_SELECTOR, row))
    assert httpx.get(f"{stack.url}/studies/{job_id}").json()["status"] == "cancelled"
    assert severe_entries(browser) == []


@pytest.mark.timeout(START_TIMEOUT_S + STUDY_TIMEOUT_S)
def test_a_smoke_study_from_the_form_finishes_with_its_bars(browser: WebDriver, stack: Stack):
    open_page(browser, stack.url, "studies")
    wait_until(browser, lambda d: Select(by_id(d, "study-preset")).options)
    choose(by_id(browser, "study-kind"), "label_removal")
    choose(by_id(browser, "study-perturbation"), "zero")
    choose(by_id(browser, "study-preset"), "smoke")
    started = time.monotonic()
    by_id(browser, "study-start").click()
    box = shown_message(browser, "study-form-message", "ok")
    assert "Started study" in box.text
    wait_until(
        browser,
        lambda d: len(d.find_elements(By.CSS_SELECTOR, "#study-bars g.bar")) == 13,
        STUDY_TIMEOUT_S,
    )
    took = time.monotonic() - started
    print(f"\nsmoke label-removal study, form to bars: {took:.0f} s")
    bars = browser.find_elements(By.CSS_SELECTOR, "#study-bars g.bar")
    whiskers = browser.find_elements(By.CSS_SELECTOR, "#study-bars g.bar .whisker")
    assert len(whiskers) == 3 * 13  # a stem and two caps per label
    job_id = by_id(browser, "study-detail").get_attribute("data-job")
    result = httpx.get(f"{stack.url}/studies/{job_id}").json()["result"]
    assert [bar.get_attribute("data-label") for bar in bars] == [
        row["label"] for row in result["labels"]
    ]
    figure = by_id(browser, "study-figure")
    wait_until(browser, lambda d: image_loaded(d, figure))
    assert by_id(browser, "study-json").get_attribute("href") == f"{stack.url}/studies/{job_id}"
    row = browser.find_element(By.CSS_SELECTOR, f'#studies-table tr[data-job="{job_id}"]')
    assert row.get_attribute("data-status") == "done"
    save_panel(browser, "studies")
    assert severe_entries(browser) == []


@pytest.mark.timeout(START_TIMEOUT_S + 3 * STUDY_TIMEOUT_S)
def test_a_smoke_retrain_study_shows_each_labels_fold_and_removal_rank(
    browser: WebDriver, stack: Stack
):
    open_page(browser, stack.url, "studies")
    wait_until(browser, lambda d: Select(by_id(d, "study-preset")).options)
    assert "retrain" in option_values(by_id(browser, "study-kind"))
    choose(by_id(browser, "study-kind"), "retrain")
    choose(by_id(browser, "study-perturbation"), "zero")
    choose(by_id(browser, "study-preset"), "smoke")
    by_id(browser, "study-start").click()
    assert "Started study" in shown_message(browser, "study-form-message", "ok").text
    wait_until(  # None has nothing to fold into: 12 labels
        browser,
        lambda d: len(d.find_elements(By.CSS_SELECTOR, "#study-bars g.bar")) == 12,
        3 * STUDY_TIMEOUT_S,
    )
    assert "remove and retrain" in by_id(browser, "study-detail-heading").text
    headers = [th.text for th in browser.find_elements(By.CSS_SELECTOR, "#study-ranking th")]
    assert "folded into" in headers and "label-removal rank" in headers and "dead" in headers
    job_id = by_id(browser, "study-detail").get_attribute("data-job")
    result = httpx.get(f"{stack.url}/studies/{job_id}").json()["result"]
    first = browser.find_element(By.CSS_SELECTOR, "#study-ranking tbody tr")
    cells = [td.text for td in first.find_elements(By.TAG_NAME, "td")]
    top = result["labels"][0]
    assert top["label"] in cells[1] and cells[-3] == str(top["removal_rank"])
    assert cells[-2] == (", ".join(f"seed {s}" for s in top["dead_seeds"]) or "\u2013")
    assert "None" in cells
    figure = by_id(browser, "study-figure")
    wait_until(browser, lambda d: image_loaded(d, figure))
    assert severe_entries(browser) == []


@pytest.mark.timeout(START_TIMEOUT_S + COMPARISON_TIMEOUT_S)
def test_a_smoke_comparison_from_the_form_shows_table_ii(browser: WebDriver, stack: Stack):
    open_page(browser, stack.url, "comparisons")
    wait_until(browser, lambda d: Select(by_id(d, "comparison-remapping")).options)
    choose(by_id(browser, "comparison-remapping"), "paper")
    choose(by_id(browser, "comparison-preset"), "smoke")
    started = time.monotonic()
    by_id(browser, "comparison-start").click()
    shown_message(browser, "comparison-form-message", "ok")
    wait_until(
        browser,
        lambda d: len(d.find_elements(By.CSS_SELECTOR, "#comparison-table2 tbody tr")) == 2,
        COMPARISON_TIMEOUT_S,
    )
    print(f"\nsmoke comparison, form to Table II: {time.monotonic() - started:.0f} s")
    models = [
        row.get_attribute("data-model")
        for row in browser.find_elements(By.CSS_SELECTOR, "#comparison-table2 tbody tr")
    ]
    assert models == ["all_labels", "remapped"]
    figure = by_id(browser, "comparison-figure")
    wait_until(browser, lambda d: image_loaded(d, figure))
    save_panel(browser, "comparisons")
    assert severe_entries(browser) == []
