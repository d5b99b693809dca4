"""`POST /admin/reload` (service/reload.py, service/served.py): an index rebuilt in place and swapped in
while a client queries in a loop, with no failed request; broken rebuilds refused with the old index kept;
nothing changed, nothing swapped; one reload at a time; a request in flight keeps the old build open; live
tracks across a reload; the API keys."""

from __future__ import annotations

import json
import shutil
import sqlite3
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from index.publish import publish_directory
from index.sources import Sources
from index.store import MANIFEST_FILE
from service.app import create_app
from service.reload import retire
from service.schemas import ReloadAnswer
from tests.support.index import build
from tests.support.region import drone_photo
from tests.support.servers import start_serve
from tests.support.service import assert_problem, settings

PHOTO = "0000"  # the location the query photo shows (a drone view of the region)
DROPPED = (PHOTO, "0003", "0004")  # locations the smaller rebuild leaves out: 8 satellite items -> 5


def smaller_sources(region: Path, folder: Path) -> Sources:
    """The region's satellite gallery without the DROPPED locations."""
    locations = sorted((region / "synth" / "test" / "gallery_satellite").iterdir())
    assert set(DROPPED) <= {location.name for location in locations}
    for location in locations:
        if location.name not in DROPPED:
            shutil.copytree(location, folder / location.name)
    return Sources(images=[(folder, region / "synth" / "geotags.csv")])


@pytest.fixture(scope="module")
def smaller(region, tmp_path_factory) -> Path:
    """A satellite index of the smaller gallery, built once; read-only (tests publish copies of it)."""
    root = tmp_path_factory.mktemp("smaller")
    out = root / "index"
    build(out, smaller_sources(region, root / "gallery"))
    return out


@pytest.fixture
def served(region, tmp_path) -> Path:
    """Copies of the region's indexes that a test may rebuild under a running server."""
    for view in ("satellite", "drone"):
        shutil.copytree(region / view, tmp_path / view)
    return tmp_path


def republish(target: Path, source: Path, **manifest: object) -> None:
    """Publish a copy of the index `source` as `target`, as a rebuild does, its manifest changed by
    `manifest` (a different `built_at` makes another build of the same items)."""
    staging = target.parent / f".{target.name}.test"
    shutil.copytree(source, staging)
    if manifest:
        path = staging / MANIFEST_FILE
        path.write_text(json.dumps({**json.loads(path.read_text()), **manifest}))
    publish_directory(staging, target)


def names(answer: dict) -> list[str]:
    return [f["properties"]["name"] for f in answer["features"]]


def version(client, view: str = "satellite") -> str:
    return client.get("/readyz").json()["indexes"][view]["version"]


# --- under load ---------------------------------------------------------------------------------------------


class QueryLoop:
    """Clients that post /localize in a loop, recording (started, finished, status, names) of each."""

    def __init__(self, url: str, photo: bytes, clients: int = 2) -> None:
        self.url, self.photo = url, photo
        self.results: list[tuple[float, float, int, list[str] | str]] = []
        self.stop = threading.Event()
        self.threads = [threading.Thread(target=self._run) for _ in range(clients)]

    def _run(self) -> None:
        with httpx.Client(base_url=self.url, timeout=60) as http:
            while not self.stop.is_set():
                started = time.monotonic()
                try:
                    response = http.post("/localize?top_k=100", content=self.photo)
                    status = response.status_code
                    body = names(response.json()) if status == 200 else response.text
                except httpx.HTTPError as exc:  # a refused connection counts as a failure too
                    status, body = 0, repr(exc)
                self.results.append((started, time.monotonic(), status, body))

    def wait_for(self, count: int, after: float = 0.0, timeout: float = 60) -> None:
        deadline = time.monotonic() + timeout
        while sum(r[0] > after for r in self.results) < count:
            assert time.monotonic() < deadline, "the query loop made no progress"
            time.sleep(0.05)

    def __enter__(self) -> QueryLoop:
        for thread in self.threads:
            thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        for thread in self.threads:
            thread.join(timeout=60)


def test_an_index_rebuilt_in_place_is_swapped_in_under_load_with_no_failed_request(region, served, tmp_path):
    job, url = start_serve("--satellite-index", str(served / "satellite"), env={"ASA_TORCH_THREADS": "1"})
    try:
        before = httpx.get(url + "/readyz").json()["indexes"]["satellite"]
        with QueryLoop(url, drone_photo(region, PHOTO).read_bytes()) as loop:
            loop.wait_for(3)
            # asa-index build to the same --out: the server keeps answering from the build it has open
            build(served / "satellite", smaller_sources(region, tmp_path / "gallery"))
            loop.wait_for(3, after=time.monotonic())
            reloaded = httpx.post(url + "/admin/reload", timeout=120)
            swapped_at = time.monotonic()
            loop.wait_for(5, after=swapped_at)
        ready = httpx.get(url + "/readyz").json()["indexes"]["satellite"]
        metrics = httpx.get(url + "/metrics").text
    finally:
        job.terminate()
        job.communicate(timeout=30)
    assert reloaded.status_code == 200, reloaded.text
    answer = reloaded.json()
    assert answer["reloaded"] == ["satellite"] and answer["unchanged"] == []
    new = answer["indexes"]["satellite"]
    assert new["status"] == "reloaded" and new["count"] == 5
    assert new["previous_version"] == before["version"] != new["version"] == ready["version"]
    failures = [r for r in loop.results if r[2] != 200]
    assert not failures, failures[:3]
    old_answers = [r[3] for r in loop.results if r[1] < swapped_at]
    assert old_answers and all(len(a) == 8 for a in old_answers[:3])  # the old build answered first
    after = [r[3] for r in loop.results if r[0] > swapped_at]
    assert len(after) >= 5 and all(len(a) == 5 and PHOTO not in a for a in after)
    assert f'asa_index_info{{version="{new["version"]}",view="satellite"}} 1.0' in metrics
    assert before["version"] not in metrics
    assert 'asa_index_vectors{view="satellite"} 5.0' in metrics


# --- refused rebuilds, nothing changed, one at a time -------------------------------------------------------


def wrong_view(served: Path) -> None:
    republish(served / "satellite", served / "drone")


def other_checkpoint(served: Path) -> None:
    republish(served / "satellite", served / "satellite", checkpoint_sha256="0" * 64)


def damaged_manifest(served: Path) -> None:
    path = served / "satellite" / MANIFEST_FILE
    path.write_text(path.read_text()[:40])  # rewritten in place, cut short


@pytest.mark.parametrize(
    "breakage, reason",
    [
        (wrong_view, "is a drone index"),
        (other_checkpoint, "built with checkpoint 000000000000"),
        (damaged_manifest, "unreadable manifest"),
    ],
)
def test_a_broken_rebuild_is_refused_and_the_old_index_kept(region, served, breakage, reason):
    photo = drone_photo(region, PHOTO).read_bytes()
    with TestClient(create_app(settings(served)), raise_server_exceptions=False) as client:
        loaded = client.app.state.loaded
        kept, first = loaded.served["satellite"], client.post("/localize?top_k=100", content=photo).json()
        breakage(served)
        body = assert_problem(client.post("/admin/reload"), 409)
        assert body["detail"].startswith("satellite index: ") and reason in body["detail"]
        assert body["view"] == "satellite"
        assert body["version"] == kept.version.name == version(client)
        assert str(served) not in json.dumps(body)  # answers name no filesystem path
        assert loaded.served["satellite"] is kept and not kept.retired
        again = client.post("/localize?top_k=100", content=photo)
        assert again.status_code == 200 and names(again.json()) == names(first)
        assert f'version="{kept.version.name}"' in client.get("/metrics").text
        assert_problem(client.post("/admin/reload"), 409)  # still broken: still refused


def test_nothing_changed_nothing_swapped(served):
    with TestClient(create_app(settings(served))) as client:
        before = dict(client.app.state.loaded.served)
        answer = client.post("/admin/reload").json()
        assert ReloadAnswer.model_validate(answer).model_dump() == answer  # as declared
        assert answer["reloaded"] == [] and answer["unchanged"] == ["satellite", "drone"]
        ready = client.get("/readyz").json()["indexes"]
        for view in ("satellite", "drone"):
            entry = answer["indexes"][view]
            assert entry["status"] == "unchanged" and entry["previous_version"] is None
            assert entry["version"] == ready[view]["version"] == before[view].version.name
            assert client.app.state.loaded.served[view] is before[view] and not before[view].retired
        assert ready["drone"]["count"] == 17


def test_the_same_items_published_again_are_another_build(served):
    """A new build of unchanged items (new built_at) is reloaded: the version is the build, not the items."""
    with TestClient(create_app(settings(served))) as client:
        old = version(client, "drone")
        republish(served / "drone", served / "drone", built_at="2030-01-01T00:00:00+00:00")
        answer = client.post("/admin/reload").json()
        assert answer["reloaded"] == ["drone"] and answer["unchanged"] == ["satellite"]
        assert answer["indexes"]["drone"]["previous_version"] == old != version(client, "drone")
        assert client.get("/readyz").json()["indexes"]["drone"]["built_at"].startswith("2030-01-01")


def test_two_reloads_at_once_do_not_interleave(served, smaller):
    with TestClient(create_app(settings(served))) as client:
        republish(served / "satellite", smaller)
        with ThreadPoolExecutor(2) as pool:
            answers = list(pool.map(lambda _: client.post("/admin/reload"), range(2)))
        assert [a.status_code for a in answers] == [200, 200]
        statuses = sorted(a.json()["indexes"]["satellite"]["status"] for a in answers)
        assert statuses == ["reloaded", "unchanged"]  # the second waited and found the first one's build
        assert client.get("/readyz").json()["satellite_vectors"] == 5


# --- requests in flight, live tracks, keys ------------------------------------------------------------------


def test_a_request_in_flight_keeps_the_old_build_open_until_it_ends(served, smaller):
    with TestClient(create_app(settings(served))) as client:
        loaded = client.app.state.loaded
        old = loaded.served["satellite"]
        lease = loaded.lease("satellite")
        held = client.portal.call(lease.__enter__)  # leases are taken on the event loop, as requests do
        republish(served / "satellite", smaller)
        assert client.post("/admin/reload").json()["reloaded"] == ["satellite"]
        assert loaded.served["satellite"] is not old and old.retired and not old.closed
        assert held.table.count() == 8 and len(loaded.satellite) == 5  # the holder still reads the old build
        client.portal.call(lease.__exit__, None, None, None)
        assert old.closed and old.users == 0
        deadline = time.monotonic() + 10  # closed on the inference thread, after its batches
        while True:
            try:
                held.table.count()
            except sqlite3.ProgrammingError:
                break
            assert time.monotonic() < deadline, "the replaced build was never closed"
            time.sleep(0.02)


def test_a_replaced_build_is_closed_after_the_batch_still_searching_it(region, served):
    """A request that timed out has let go of its build while its batch still runs on the inference
    thread: the build is closed there, after that batch."""
    with TestClient(create_app(settings(served, request_timeout_s=0.3, max_batch_size=1))) as client:
        loaded, events = client.app.state.loaded, []
        old = loaded.served["satellite"]
        real_infer, real_close = loaded.batcher._infer, old.index.close

        def slow_infer(batch):
            time.sleep(1.0)
            answers = real_infer(batch)  # describe, search and the records of the hits
            events.append("batch done")
            return answers

        def close() -> None:
            events.append(f"closed on {threading.current_thread().name}")
            real_close()

        loaded.batcher._infer, old.index.close = slow_infer, close
        assert_problem(client.post("/localize", content=drone_photo(region, PHOTO).read_bytes()), 503)
        assert old.users == 0 and events == []  # let go of, and its batch still running
        client.portal.call(retire, loaded, [old])  # what a reload does with the build it replaced
        deadline = time.monotonic() + 10
        while len(events) < 2:
            assert time.monotonic() < deadline, events
            time.sleep(0.02)
        loaded.batcher._infer = real_infer
        assert events[0] == "batch done" and events[1].startswith("closed on inference"), events


def test_live_tracks_across_a_reload(region, served, smaller):
    pytest.importorskip("cv2", reason="OpenCV (the [refine] extra) is not installed")
    photo = drone_photo(region, PHOTO).read_bytes()
    with TestClient(create_app(settings(served))) as client:
        opened_before = client.post("/tracks").json()["id"]
        republish(served / "satellite", smaller)
        assert client.post("/admin/reload").json()["reloaded"] == ["satellite"]
        opened_after = client.post("/tracks").json()["id"]
        seen = {}
        for track in (opened_before, opened_after):
            frame = client.post(f"/tracks/{track}/frames?verify=false&time_s=1", content=photo)
            assert frame.status_code == 200, frame.text
            seen[track] = [c["name"] for c in frame.json()["properties"]["candidates"]]
            assert client.get(f"/tracks/{track}").json()["features"][0]["properties"]["frames"] == 1
        assert PHOTO in seen[opened_before]  # the track opened before finishes on the old gallery
        assert seen[opened_after] and not set(seen[opened_after]) & set(DROPPED)  # the new one: the new


def test_reload_needs_a_key_when_keys_are_set(served):
    with TestClient(create_app(settings(served, api_keys="alpha"))) as client:
        missing = client.post("/admin/reload")
        assert_problem(missing, 401)
        assert missing.headers["www-authenticate"] == "Bearer"
        assert_problem(client.post("/admin/reload", headers={"X-API-Key": "beta"}), 403)
        answer = client.post("/admin/reload", headers={"Authorization": "Bearer alpha"})
        assert answer.status_code == 200 and answer.json()["unchanged"] == ["satellite", "drone"]


def test_features_stored_under_a_running_server_are_used_after_a_reload(region, served, monkeypatch):
    pytest.importorskip("cv2", reason="OpenCV (the [refine] extra) is not installed")
    import locate.references as references_module
    from locate.features import extract_gallery_features
    from locate.matchers import matcher_named

    photo = drone_photo(region, PHOTO).read_bytes()
    with TestClient(create_app(settings(served))) as client:
        before = client.post("/localize?refine=true&top_k=3", content=photo).json()["position"]
        extract_gallery_features(served / "satellite", matcher_named("sift"), progress=False)
        assert client.post("/admin/reload").json()["reloaded"] == ["satellite"]  # the manifest changed
        monkeypatch.setattr(references_module, "open_rgb", lambda *a: pytest.fail("read a tile's pixels"))
        after = client.post("/localize?refine=true&top_k=3", content=photo).json()["position"]
    assert after["matcher"] == "sift" and after["verified"] == before["verified"]
    assert abs(after["inliers"] - before["inliers"]) <= 3  # float16 descriptors
    assert after["reranked"][:1] == before["reranked"][:1]


def test_vlad_candidates_need_stored_vlads_and_then_refine_with_them(region, served):
    pytest.importorskip("cv2", reason="OpenCV (the [refine] extra) is not installed")
    from locate.features import extract_gallery_features
    from locate.matchers import matcher_named
    from service.lifecycle import StartupError

    app = create_app(settings(served, candidates="vlad"))
    with pytest.raises(StartupError, match=r"no stored sift VLADs.*run asa-features"), TestClient(app):
        pass
    extract_gallery_features(served / "satellite", matcher_named("sift"), progress=False)
    photo = drone_photo(region, PHOTO).read_bytes()
    with TestClient(create_app(settings(served, candidates="vlad"))) as client:
        answer = client.post("/localize?refine=true&top_k=2", content=photo)
        republish(served / "satellite", region / "satellite")  # a new build without stored features
        refused = client.post("/admin/reload")
        assert client.post("/localize?refine=true&top_k=2", content=photo).status_code == 200  # still served
    assert answer.status_code == 200, answer.text
    position = answer.json()["position"]
    assert len(answer.json()["features"]) == 2 and len(position["reranked"]) == 5  # VLAD's top five
    assert position["matcher"] == "sift" and position["tried"] == 5
    assert "no stored sift VLADs" in assert_problem(refused, 409)["detail"]


# --- several workers --------------------------------------------------------------------------------------


def readiness_by_worker(url: str, tries: int = 40) -> dict[int, str]:
    """The satellite version each answering worker reports (a new connection per request, so the kernel
    hands them to different workers)."""
    seen: dict[int, str] = {}
    for _ in range(tries):
        ready = httpx.get(url + "/readyz", timeout=10).json()
        seen[ready["worker"]] = ready["indexes"]["satellite"]["version"]
    return seen


def test_one_reload_swaps_every_worker(served, smaller):
    job, url = start_serve(
        "--satellite-index", str(served / "satellite"), "--workers", "2", "--watch-indexes-s", "0.5",
        env={"ASA_TORCH_THREADS": "1"},
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60  # start_serve waits for one worker; the other may load later
        while len(before := readiness_by_worker(url)) < 2 and time.monotonic() < deadline:
            time.sleep(0.5)
        assert len(before) == 2 and len(set(before.values())) == 1  # two workers, one build
        republish(served / "satellite", smaller)
        answer = httpx.post(url + "/admin/reload", timeout=60).json()  # reaches one of them
        new = answer["indexes"]["satellite"]["version"]
        # The new build is served, swapped by this call or, a moment before it, by the worker's own watcher
        # (every 0.5 s): then the call finds nothing left to reload.
        assert new != next(iter(before.values())) and answer["reloaded"] in (["satellite"], [])
        deadline = time.monotonic() + 30
        while set((seen := readiness_by_worker(url, 20)).values()) != {new} and time.monotonic() < deadline:
            time.sleep(0.5)
        assert set(seen.values()) == {new} and len(readiness_by_worker(url)) == 2
    finally:
        job.terminate()
        job.wait(timeout=30)
