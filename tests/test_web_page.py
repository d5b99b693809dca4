"""The web page, driven in headless Chromium through the DevTools protocol: pick a drone photo and a
satellite tile in the page's file inputs and check that ranked results, thumbnails and footprints appear."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from tests.support.region import satellite_tile
from tests.support.servers import start_server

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
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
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
        root = self.call("DOM.getDocument")["root"]["nodeId"]
        node = self.call("DOM.querySelector", nodeId=root, selector=selector)["nodeId"]
        self.call("DOM.setFileInputFiles", files=[str(path)], nodeId=node)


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


def test_page_shows_results_for_both_directions(browser_missing, region, tmp_path):
    server, url = start_server(region)
    browser, browser_ws = start_browser(tmp_path)
    try:
        page = DevTools(page_socket(browser_ws))
        page.call("Page.enable")
        page.call("Page.navigate", url=url + "/")
        page.wait_for("document.getElementById('status').textContent.startsWith('ready')")

        tile = satellite_tile(region, 3)
        page.pick_file("#localize-file", tile)  # a gallery tile: its own location must come first
        page.wait_for("document.querySelectorAll('#localize-results li').length === 5")
        first = page.evaluate("document.querySelector('#localize-results li .name').textContent")
        assert first == tile.parent.name
        assert page.evaluate("document.querySelectorAll('#localize-map polygon.hit.best').length") == 1
        assert page.wait_for(
            "[...document.querySelectorAll('#localize-results img')]"
            ".every(i => i.complete && i.naturalWidth > 0)"
        )
        assert "results in" in page.evaluate("document.getElementById('localize-message').textContent")

        page.pick_file("#navigate-file", tile)
        page.wait_for("document.querySelectorAll('#navigate-results li').length === 5")
        name = page.evaluate("document.querySelector('#navigate-results li .name').textContent")
        assert name.split("/")[0] == tile.parent.name

        junk = tmp_path / "notes.jpg"
        junk.write_text("not an image")
        page.pick_file("#localize-file", junk)
        message = page.wait_for(
            "(m => m.classList.contains('error') && m.textContent)"
            "(document.getElementById('localize-message'))"
        )
        assert "Unsupported image format" in message
    finally:
        browser.kill()
        server.terminate()
        server.wait(timeout=30)
