"""Live tracks kept by the server (`/tracks`): bounded in number, frames and idle time.

- A track id is 128 random bits (URL-safe), bound to the API key that created it when keys are on;
  another key's track answers 404 as an unknown one does (its existence is not disclosed).
- At most `max_tracks` live at once (429 beyond); each keeps its last `track_max_frames` fixes
  (`locate.live.LiveTrack`); one idle for `track_ttl_s` is dropped and its id answers 410 afterwards
  (remembered among the last `GONE_REMEMBERED` dropped ids).
- Frames of one track are folded in one at a time (a lock per track), frames of different tracks in
  parallel on the decode threads.
"""

from __future__ import annotations

import asyncio
import secrets
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from datetime import datetime

from locate.grid import MotionModel, Transition
from locate.live import LiveTrack
from locate.states import GalleryStates, LargeGallery
from locate.verify import Matcher
from service.problems import Problem
from service.settings import ServiceSettings

GONE_REMEMBERED = 10_000


@dataclass
class TrackEntry:
    id: str
    owner: str | None
    track: LiveTrack
    created: datetime  # UTC
    opened: float = field(default_factory=time.monotonic)  # the origin of frame times not given
    last_seen: float = field(default_factory=time.monotonic)
    # (receipt time UTC, altitude_m) of the last two frames: what the NMEA sentences need besides the fixes
    receipts: deque[tuple[datetime, float | None]] = field(default_factory=lambda: deque(maxlen=2))
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)


class TrackStore:
    def __init__(
        self,
        gallery: GalleryStates | LargeGallery | None,
        settings: ServiceSettings,
        matcher: Matcher | None = None,
    ) -> None:
        """`matcher`: what verifies the frames (None: tracks run unverified; verify=true is a 501)."""
        self.settings, self.matcher = settings, matcher
        self.motion = MotionModel(max_speed_m_s=settings.track_max_speed_m_s)
        self.use_gallery(gallery)
        self.tracks: dict[str, TrackEntry] = {}
        self.gone: OrderedDict[str, None] = OrderedDict()

    def use_gallery(self, gallery: GalleryStates | LargeGallery | None) -> None:
        """The gallery new tracks use (None: no track can be opened, 501). A track keeps the gallery it
        was opened with: its belief is over that gallery's items, so after a reload it finishes there.
        Tracks over held states share one transition (its cached neighbourhoods)."""
        self.gallery = gallery
        held = isinstance(gallery, GalleryStates)
        self.transition = Transition(gallery.plane.states, self.motion) if held else None

    def create(self, owner: str | None, now: datetime) -> TrackEntry:
        if self.gallery is None:
            raise Problem(501, "Tracks unavailable", "the satellite gallery has no positions to track over")
        self.expire()
        if len(self.tracks) >= self.settings.max_tracks:
            raise Problem(
                429,
                "Too many tracks",
                f"{self.settings.max_tracks} live tracks are open; delete one or wait for one to expire",
                headers={"Retry-After": str(int(self.settings.track_ttl_s))},
            )
        track = LiveTrack(
            self.gallery,
            self.motion,
            self.settings.temperature,
            self.settings.track_max_frames,
            transition=self.transition,
            matcher=self.matcher,
        )
        entry = TrackEntry(secrets.token_urlsafe(16), owner, track, now)
        self.tracks[entry.id] = entry
        return entry

    def get(self, track_id: str, owner: str | None) -> TrackEntry:
        self.expire()
        entry = self.tracks.get(track_id)
        if entry is None or entry.owner != owner:
            if track_id in self.gone and entry is None:
                raise Problem(410, "Track expired", f"track {track_id} was idle too long or deleted")
            raise Problem(404, "No such track", f"no live track {track_id}")
        entry.last_seen = time.monotonic()
        return entry

    def delete(self, track_id: str, owner: str | None) -> None:
        entry = self.get(track_id, owner)
        self._drop(entry.id)

    def expire(self) -> None:
        """Drop the tracks idle for longer than the TTL."""
        cutoff = time.monotonic() - self.settings.track_ttl_s
        for track_id in [i for i, e in self.tracks.items() if e.last_seen < cutoff and not e.lock.locked()]:
            self._drop(track_id)

    def _drop(self, track_id: str) -> None:
        del self.tracks[track_id]
        self.gone[track_id] = None
        while len(self.gone) > GONE_REMEMBERED:
            self.gone.popitem(last=False)
