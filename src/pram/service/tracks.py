"""The streaming tracks of `pram serve` (`POST /v1/track`): one Tracker per map and client track id.

A client sends the frames of a video one by one with the same `track` id; each track keeps its own
Tracker (the pose history and the landmarks seen last) over the map's shared Localizer. Tracks are
bounded in number (the least recently used one goes first) and forgotten after being idle; a track
whose map was reloaded starts again (its next frame is relocalized against the new map).
"""
from __future__ import annotations

import re
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

from ..localization.tracker import Tracker
from .maps import ServedMap

TRACK_ID = re.compile(r"[A-Za-z0-9._:-]{1,64}")


@dataclass
class ServedTrack:
    """A track's Tracker and the turns of its frames: each frame draws a ticket when it is handed to the
    worker pool, and runs only once every earlier ticket is done (run, failed or refused), so frames of
    one track run one at a time and in the order they came in, whichever worker takes them."""
    track_id: str
    generation: int  # of the map the tracker was made for
    tracker: Tracker
    last_used: float = field(default_factory=time.monotonic)
    _turns: threading.Condition = field(default_factory=threading.Condition, repr=False)
    _next_ticket: int = 0
    _serving: int = 0  # the ticket whose turn it is
    _done: set = field(default_factory=set, repr=False)  # tickets done before their turn came

    def ticket(self) -> int:
        with self._turns:
            t = self._next_ticket
            self._next_ticket += 1
            return t

    def wait_turn(self, ticket: int, timeout: float) -> bool:
        """Block until every ticket before `ticket` is done; False after `timeout` seconds."""
        with self._turns:
            return self._turns.wait_for(lambda: self._serving == ticket, timeout)

    def release(self, ticket: int) -> None:
        """`ticket` is done (once per ticket, whether it ran or not): the next one's turn may come."""
        with self._turns:
            if ticket < self._serving:
                return
            self._done.add(ticket)
            while self._serving in self._done:
                self._done.discard(self._serving)
                self._serving += 1
            self._turns.notify_all()


class TrackRegistry:
    def __init__(self, max_tracks: int, idle_timeout_s: float):
        self.max_tracks = max(1, int(max_tracks))
        self.idle_timeout_s = float(idle_timeout_s)
        self._tracks: OrderedDict[tuple[str, str], ServedTrack] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, served: ServedMap, track_id: str, reset: bool = False) -> ServedTrack:
        """The track `track_id` on `served`, made anew if unknown, idle too long, reset, or made for an
        older generation of the map."""
        key = (served.name, track_id)
        now = time.monotonic()
        with self._lock:
            for k in [k for k, t in self._tracks.items() if now - t.last_used > self.idle_timeout_s]:
                del self._tracks[k]
            track = self._tracks.get(key)
            if track is None or reset or track.generation != served.generation:
                track = ServedTrack(track_id, served.generation, Tracker(served.localizer))
                self._tracks[key] = track
                while len(self._tracks) > self.max_tracks:
                    self._tracks.popitem(last=False)
            track.last_used = now
            self._tracks.move_to_end(key)
            return track

    def __len__(self) -> int:
        with self._lock:
            return len(self._tracks)
