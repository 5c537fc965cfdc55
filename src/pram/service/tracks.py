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
    track_id: str
    generation: int  # of the map the tracker was made for
    tracker: Tracker
    lock: threading.Lock = field(default_factory=threading.Lock)  # one frame of a track at a time
    frames: int = 0
    last_used: float = field(default_factory=time.monotonic)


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
