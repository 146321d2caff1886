"""The page and the API docs in a real headless browser against a real ``larpose serve``.

Debian's chromium (``apt-get install -y chromium``; ``.ci/run`` installs it) driven by Playwright
for Python; Playwright's own browsers are never downloaded. Every request to another host is
aborted and recorded, so the page and the docs are checked air-gapped. The bundle is the committed
default one, served as it is (no scene map, no ground truth shown) and as a copy with the scene map
of its own training cameras (their labels planned again without rendering: same config and seed,
the same dataset hash as its manifest) and ``LARPOSE_MODEL_DETAILS``.

``LARPOSE_UPDATE_SCREENSHOT=1`` writes the screenshot to docs/page.png (shown in the README);
otherwise it goes to the test's temporary folder.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest

from larpose.bundle import load_manifest
from service.problems import CODES
from service.settings import DEFAULT_BUNDLE_DIR
from tests.service.conftest import copy_bundle, larpose_serve

CHROMIUM = Path("/usr/bin/chromium")
BROWSER_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync"]
SCREENSHOT = Path(__file__).resolve().parents[2] / "docs" / "page.png"
WAIT_MS = 30_000
REDOC_LOGO = "https://cdn.redoc.ly/redoc/logo-mini.svg"
"""The footer image built into ReDoc's script: its one request to outside; blocked, the docs work."""

pytestmark = pytest.mark.skipif(not CHROMIUM.is_file(), reason=f"no browser at {CHROMIUM}: apt-get install -y chromium")


@pytest.fixture(scope="module")
def browser() -> Iterator:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright, tempfile.TemporaryDirectory(prefix="larpose-chromium-") as profile:
        context = playwright.chromium.launch_persistent_context(
            profile, executable_path=str(CHROMIUM), headless=True, args=BROWSER_ARGS)
        yield context
        context.close()


class Tab:
    """A page of `browser` that records console errors and aborts (and records) foreign requests."""

    def __init__(self, browser, base: str, width: int, height: int):
        self.errors: list[str] = []
        self.foreign: list[str] = []
        self.page = browser.new_page()
        self.page.set_viewport_size({"width": width, "height": height})
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        self.page.on("pageerror", lambda exc: self.errors.append(str(exc)))
        own = urlsplit(base).netloc

        def route(r):
            if urlsplit(r.request.url).netloc == own:
                r.continue_()
            else:
                self.foreign.append(r.request.url)
                r.abort()

        self.page.route("**/*", route)


@pytest.fixture(scope="module")
def mapped_server() -> Iterator[str]:
    """The committed default bundle (it carries its scene map), ground truth shown."""
    assert load_manifest(DEFAULT_BUNDLE_DIR).scene_map is not None
    with larpose_serve(DEFAULT_BUNDLE_DIR, env={"LARPOSE_MODEL_DETAILS": "true"}) as served:
        yield served.base


@pytest.fixture(scope="module")
def plain_server(tmp_path_factory) -> Iterator[str]:
    """The default bundle without its scene map, no ground truth shown (a bundle exported before maps)."""
    bundle = copy_bundle(DEFAULT_BUNDLE_DIR, tmp_path_factory.mktemp("page") / "bundle", scene_map=False)
    with larpose_serve(bundle) as served:
        yield served.base


def _localized(tab: Tab, submit) -> dict:
    """Run `submit` (a click or a key press) and wait for the answer to be drawn; its JSON."""
    with tab.page.expect_response(lambda r: "/v1/localize" in r.url, timeout=WAIT_MS) as answer:
        submit()
    tab.page.wait_for_selector("#map .marker.pose", timeout=WAIT_MS)
    return answer.value.json()


def _drawn_at(tab: Tab, selector: str) -> tuple[float, float]:
    marker = tab.page.locator(selector)
    return float(marker.get_attribute("cx")), float(marker.get_attribute("cy"))


def test_page_localizes_a_sample_on_the_scene_map(browser, mapped_server, tmp_path):
    tab = Tab(browser, mapped_server, 1200, 900)
    page = tab.page
    page.goto(f"{mapped_server}/")
    page.wait_for_selector("#sample option[value='cafe-000.png']", state="attached", timeout=WAIT_MS)
    model = httpx.get(f"{mapped_server}/v1/model").json()
    scene_map = httpx.get(f"{mapped_server}/v1/model/map").json()
    assert page.locator("#iterations").input_value() == str(model["default_iterations"])

    page.get_by_label("or a bundle sample").select_option("cafe-000.png")
    page.wait_for_selector("#preview:not([hidden])", timeout=WAIT_MS)
    page.get_by_label("Refinement iterations").fill("3")
    result = _localized(tab, lambda: page.get_by_role("button", name="Localize").click())

    plan = scene_map["scenes"][result["scene"]["name"]]
    a, b = plan["plan_axes"]
    drawn = _drawn_at(tab, "#map .marker.pose")
    assert drawn == pytest.approx((result["pose"]["position_m"][a], -result["pose"]["position_m"][b]), abs=1e-6)
    apr = result["apr_pose"]["position_m"]
    assert _drawn_at(tab, "#map .marker.apr") == pytest.approx((apr[a], -apr[b]), abs=1e-6)
    assert page.locator("#map .marker.trace").count() == len(result["trace"]) == 3
    assert len(page.locator("#map polyline.trace").get_attribute("points").split()) == 4  # APR, then 3 steps
    assert page.locator("#map path.cone.pose").count() == 1
    assert page.locator("#map .train circle").count() == len(plan["points"])
    truth = next(s for s in model["samples"] if s["file"].endswith("cafe-000.png"))
    assert _drawn_at(tab, "#map .marker.truth") == pytest.approx((truth["t"][a], -truth["t"][b]), abs=1e-6)
    facts = page.locator("#facts").inner_text()
    for text in (result["scene"]["name"], "probability", "Converged", "Error vs ground truth", "RSS", "Matching"):
        assert text in facts
    assert (f"{result['match']['inliers']} inliers" in facts) == result["match"]["accepted"]
    # decode, preprocess, apr, 3 refinement steps, matching (the default bundle has reference views)
    assert page.locator("#timing .stage").count() == 3 + 3 + 1
    assert page.locator("#timing .stage.match").count() == 1
    assert "beside the graphs" in page.locator("#timing-legend").inner_text()  # SIFT detection, not a segment
    assert "training cameras" in page.locator("#map-note").inner_text()
    shot = SCREENSHOT if os.environ.get("LARPOSE_UPDATE_SCREENSHOT") == "1" else tmp_path / "page.png"
    page.screenshot(path=str(shot), full_page=True)
    assert (tab.errors, tab.foreign) == ([], [])

    page.get_by_label("Photo (JPEG, PNG or WEBP; drop it here)").set_input_files(
        files=[{"name": "notes.txt", "mimeType": "text/plain", "buffer": b"not an image\n"}])
    page.get_by_role("button", name="Localize").click()
    page.wait_for_selector("#error:not([hidden])", timeout=WAIT_MS)
    problem = httpx.post(f"{mapped_server}/v1/localize", files={"image": ("notes.txt", b"not an image\n",
                                                                            "text/plain")}).json()
    assert page.locator("#error-title").inner_text() == problem["title"] == CODES["unsupported_media_type"][1]
    assert page.locator("#error-detail").inner_text() == problem["detail"]
    page.close()


def test_page_by_keyboard_at_phone_width_without_a_scene_map(browser, plain_server):
    tab = Tab(browser, plain_server, 390, 844)
    page = tab.page
    page.goto(f"{plain_server}/")
    page.wait_for_selector("#sample option[value='aisle-000.png']", state="attached", timeout=WAIT_MS)
    page.focus("#sample")
    page.keyboard.press("ArrowDown")  # the first sample
    page.wait_for_selector("#preview:not([hidden])", timeout=WAIT_MS)
    for _ in range(4):  # iterations, scene, prior pose, the button
        page.keyboard.press("Tab")
    assert page.evaluate("document.activeElement.id") == "go"
    result = _localized(tab, lambda: page.keyboard.press("Enter"))
    drawn = _drawn_at(tab, "#map .marker.pose")
    assert drawn == pytest.approx((result["pose"]["position_m"][0], -result["pose"]["position_m"][1]), abs=1e-6)
    assert page.locator("#map .marker.trace").count() == len(result["trace"]) == result["iterations"]
    assert page.locator("#map .train circle, #map .extent, #map .truth").count() == 0
    note = page.locator("#map-note").inner_text()
    assert "no scene map" in note and "LARPOSE_MODEL_DETAILS" in note
    assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth")  # nothing wider than a phone
    assert (tab.errors, tab.foreign) == ([], [])
    page.close()


@pytest.mark.parametrize(("path", "operation"), [("/docs", ".opblock-summary-path"), ("/redoc", "[data-section-id]")])
def test_api_docs_list_the_operations_offline(browser, plain_server, path, operation):
    tab = Tab(browser, plain_server, 1200, 900)
    tab.page.goto(f"{plain_server}{path}")
    tab.page.wait_for_selector(operation, timeout=WAIT_MS)
    text = tab.page.locator("body").inner_text()
    assert "/v1/localize" in text or "Localize" in text
    assert tab.page.locator(operation).count() >= 10
    foreign = [REDOC_LOGO] if path == "/redoc" else []
    assert (tab.errors, tab.foreign) == (["Failed to load resource: net::ERR_FAILED"] * len(foreign), foreign)
    tab.page.close()
