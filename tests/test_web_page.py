"""The web page, driven in headless Chromium through the DevTools protocol: pick a drone photo and a
satellite tile in the page's file inputs and check that ranked results, thumbnails and footprints appear."""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import subprocess
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from tests.support import REPO
from tests.support.region import drone_photo, satellite_tile
from tests.support.servers import start_server

SCREENSHOT = Path(os.environ.get("ASA_TEST_ARTIFACTS") or REPO / "test-artifacts") / "page.png"
BROWSER = next((b for b in ("chromium", "chromium-browser", "google-chrome") if shutil.which(b)), None)


@pytest.fixture(scope="module")
def browser_missing() -> None:
    if BROWSER is None:
        if os.environ.get("CI"):
            pytest.fail("CI must provide chromium (.ci/run installs Debian's chromium package)")
        pytest.skip("no chromium on this machine (Debian: apt-get install chromium)")


class DevTools:
    """The few DevTools-protocol calls the test needs, over the page's websocket."""

    def __init__(self, url: str) -> None:
        from websockets.sync.client import connect

        self.socket = connect(url, max_size=2**24, open_timeout=30)
        self.next_id = 0

    def call(self, method: str, **params) -> dict:
        self.next_id += 1
        self.socket.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            message = json.loads(self.socket.recv(timeout=60))
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise AssertionError(f"{method}: {message['error']}")
                return message.get("result", {})

    def evaluate(self, expression: str):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 60):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = self.evaluate(expression)
            if value:
                return value
            time.sleep(0.1)
        raise AssertionError(f"timed out waiting for {expression}")

    def pick_file(self, selector: str, path: Path) -> None:
        self.pick_files(selector, [path])

    def pick_files(self, selector: str, paths: list[Path]) -> None:
        root = self.call("DOM.getDocument")["root"]["nodeId"]
        node = self.call("DOM.querySelector", nodeId=root, selector=selector)["nodeId"]
        self.call("DOM.setFileInputFiles", files=[str(p) for p in paths], nodeId=node)


def start_browser(tmp_path: Path) -> tuple[subprocess.Popen, str]:
    job = subprocess.Popen(
        [
            BROWSER,
            "--headless=new",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--remote-debugging-port=0",
            f"--user-data-dir={tmp_path / 'profile'}",
            "about:blank",
        ],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = job.stderr.readline()
        match = re.search(r"DevTools listening on (ws://\S+)", line)
        if match:
            return job, match.group(1)
        if job.poll() is not None:
            break
    job.kill()
    raise AssertionError("chromium did not start")


def page_socket(browser_ws: str) -> str:
    import httpx

    port = re.search(r":(\d+)/", browser_ws).group(1)
    pages = [
        t for t in httpx.get(f"http://127.0.0.1:{port}/json/list", timeout=10).json() if t["type"] == "page"
    ]
    return pages[0]["webSocketDebuggerUrl"]


def test_no_static_file_names_an_external_url():
    """The page works air-gapped: no static file refers to anything off the server. Comments (a vendored
    library's licence header, its notes on browser bugs) and XML namespace names are not requests."""
    static = REPO / "service" / "static"
    checked = 0
    for path in static.rglob("*"):
        if path.suffix not in {".html", ".js", ".css"}:
            continue
        text = re.sub(r"/\*.*?\*/|<!--.*?-->", "", path.read_text(), flags=re.S)
        urls = re.findall(r"(?:https?:)?//[a-z0-9-]+(?:\.[a-z0-9-]+)+[^\s\"'`)]*", text, re.I)
        urls = [u for u in urls if not re.match(r"(https?:)?//www\.w3\.org/", u)]
        assert not urls, f"{path.relative_to(REPO)}: {urls[:3]}"
        checked += 1
    assert checked >= 5  # the page, its script and style, Leaflet's script and style


@contextmanager
def served_page(region: Path, tmp_path: Path):
    """The page of a server over `region`, loaded and ready in headless Chromium (1280 x 1500)."""
    server, url = start_server(region)
    browser, browser_ws = start_browser(tmp_path)
    try:
        page = DevTools(page_socket(browser_ws))
        page.call("Page.enable")
        page.call(
            "Emulation.setDeviceMetricsOverride", width=1280, height=1500, deviceScaleFactor=1, mobile=False
        )
        page.call("Page.navigate", url=url + "/")
        page.wait_for("document.getElementById('status').textContent.startsWith('ready')")
        yield page
    finally:
        browser.kill()
        server.terminate()
        server.wait(timeout=30)


def test_page_shows_results_for_both_directions(browser_missing, region, tmp_path):
    with served_page(region, tmp_path) as page:
        tile = satellite_tile(region, 3)
        page.pick_file("#localize-file", tile)  # a gallery tile: its own location must come first
        page.wait_for("document.querySelectorAll('#localize-results li').length === 5")
        first = page.evaluate("document.querySelector('#localize-results li .name').textContent")
        assert first == tile.parent.name
        assert page.evaluate("document.querySelectorAll('#localize-map path.hit').length") == 5  # on the map
        assert page.evaluate("document.querySelectorAll('#localize-map path.rank-1').length") == 1
        # the page refines: a gallery tile verifies against itself, and its outline is drawn
        assert page.evaluate("document.querySelectorAll('#localize-map path.verified-footprint').length") == 1
        assert page.evaluate("!document.getElementById('localize-query').hidden")  # the photo itself
        # the basemap: gallery tiles drawn where their footprints are
        page.wait_for(
            "[...basemap.values()].filter(o => o && o.getElement() && o.getElement().complete).length > 3"
        )
        mismatch = page.evaluate(
            "fetch('/tiles?bbox=-180,-90,180,90&limit=500').then(r => r.json()).then(c => {"
            "  let worst = 0, checked = 0;"
            "  for (const f of c.features) { const o = basemap.get(f.id); if (!o) continue; checked++;"
            "    const b = o.getBounds(), e = boundsOf(f.geometry.coordinates[0]);"
            "    for (const side of ['getSouth', 'getNorth', 'getWest', 'getEast'])"
            "      worst = Math.max(worst, Math.abs(b[side]() - e[side]())); }"
            "  return [checked, worst]; })"
        )
        assert mismatch[0] > 3 and mismatch[1] < 1e-9, mismatch
        # the ASA heat-maps of the query and of the best match
        page.wait_for("!document.getElementById('localize-explain').hidden")
        page.wait_for(
            "['explain-query', 'explain-best'].every(i => document.getElementById(i).naturalWidth > 0)"
        )
        # a click on the map sets the search prior, drawn as a circle of the chosen radius
        # one point, clicked and read back in the same call (the map may still be moving between calls)
        centre = page.evaluate(
            "(c => { maps.localize.fire('click', {latlng: c}); return [c.lat, c.lng]; })"
            "(maps.localize.getCenter())"
        )
        prior = page.evaluate(
            "[layers.prior.getLatLng().lat, layers.prior.getLatLng().lng, layers.prior.getRadius()]"
        )
        assert prior == [*centre, 500] and page.evaluate("document.getElementById('prior-on').checked")
        assert page.evaluate("document.querySelectorAll('#localize-map path.prior').length") == 1
        shot = page.call("Page.captureScreenshot", format="png")["data"]
        SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
        SCREENSHOT.write_bytes(base64.b64decode(shot))  # a test artefact: what the page looks like
        assert page.wait_for(
            "[...document.querySelectorAll('#localize-results img')]"
            ".every(i => i.complete && i.naturalWidth > 0)"
        )
        assert "results in" in page.evaluate("document.getElementById('localize-message').textContent")

        page.pick_file("#navigate-file", tile)
        page.wait_for("document.querySelectorAll('#navigate-results li').length === 5")
        name = page.evaluate("document.querySelector('#navigate-results li .name').textContent")
        assert name.split("/")[0] == tile.parent.name

        frames = [drone_photo(region, f"{k:04d}") for k in (1, 2, 3)]  # three frames to a live track
        page.pick_files("#track-file", frames)
        page.wait_for("document.querySelectorAll('#track-results li').length === 3", timeout=120)
        assert (
            page.evaluate("layers.track.getLayers()[0].getLatLngs().length") == 3
        )  # the line grew per frame
        assert page.evaluate("document.querySelectorAll('#track-map path.track-fix').length") == 3
        assert "3 frames tracked" in page.evaluate("document.getElementById('track-message').textContent")

        junk = tmp_path / "notes.jpg"
        junk.write_text("not an image")
        page.pick_file("#localize-file", junk)
        message = page.wait_for(
            "(m => m.classList.contains('error') && m.textContent)"
            "(document.getElementById('localize-message'))"
        )
        assert "Unsupported image format" in message


def test_the_package_data_globs_ship_every_static_file():
    """A wheel (the Docker image's `pip install .`) carries what `tool.setuptools.package-data` matches: it
    must match every file the page serves, vendored ones included."""
    import fnmatch
    import tomllib

    patterns = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"][
        "service"
    ]
    files = [
        p.relative_to(REPO / "service").as_posix()
        for p in (REPO / "service" / "static").rglob("*")
        if p.is_file()
    ]
    unshipped = [
        f for f in files if not any(fnmatch.fnmatch(f, g) and f.count("/") == g.count("/") for g in patterns)
    ]
    assert files and not unshipped, unshipped


def test_every_map_opens_on_the_gallery_with_no_stray_control(browser_missing, region, tmp_path):
    with served_page(region, tmp_path) as page:
        zooms = page.evaluate("['localize', 'navigate', 'track'].map(n => maps[n].getZoom())")
        assert all(z > 10 for z in zooms), zooms  # the gallery's streets, not the whole world (zoom 2)
        sat = page.evaluate("maps.localize.getCenter()")
        nav = page.evaluate("maps.navigate.getCenter()")
        assert abs(sat["lat"] - nav["lat"]) < 0.05 and abs(sat["lng"] - nav["lng"]) < 0.05
        for name in ("navigate", "track"):  # the gallery's own tiles under every map, before any drop
            page.wait_for(f"[...basemaps.{name}.values()].filter(o => o && o.getElement()).length > 3")
        # the pointer's coordinates show only while it is over a map: nothing stray before
        assert page.evaluate("[...document.querySelectorAll('.coords-control')].every(c => c.hidden)")
        page.evaluate("maps.localize.fire('mousemove', {latlng: maps.localize.getCenter()}) && true")
        assert not page.evaluate("document.querySelector('#localize-map .coords-control').hidden")
