"""Tracking sessions of the HTTP service: a phone that moves sends frames, each answered with
the filtered pose; the smoothed track so far on request.

The interface is one small object per session (:class:`~.online_track.OnlineTrack`): ``update(result, t_s,
odometry, ...)`` takes a frame's :class:`~semvps.localize.LocalizationResult` and returns the
filtered pose; ``prediction(t_s)`` is the motion prior for the next frame's search;
``track()`` the smoothed poses so far. It is built from :mod:`semvps.track`'s pieces (the
same observation, motion model and forward step as ``semvps track --online``: an HMM over
each frame's scored candidate grid, Gaussian motion from odometry or a pedestrian random
walk, GNSS as an inflated-variance term), run one frame at a time. Memory is bounded: only
the last ``window`` frames keep their (pruned, float32) likelihood grids for the smoother;
older frames keep their estimate only. A time gap over ``max_gap_s`` (default 30 s) restarts
the filter from that frame's own answer (the frame's answer says so: ``restart``), so no
kernel, prediction or smoother step spans it; the motion kernel's normaliser is closed-form
(:func:`semvps.track.filter._norm_1d`), so no allocation grows with ``t_s``.
``memory_bytes`` is measured: the kept objects' sizes (``sys.getsizeof`` over the frame
records, their arrays' ``nbytes``) plus the largest working memory the smoother has
allocated for the session (its arrays, measured after each run).

:class:`SessionStore` holds the sessions: bounded in number (per server and per API key),
each expiring ``ttl_s`` after its last frame, owned by the API key that made it (another
key sees 404, as for an unknown id).
"""

from __future__ import annotations

import hashlib
import secrets
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

from ..frames import wrap_deg
# the filter and its constants live in online_track; these names stay importable from here
from .online_track import (DEFAULT_MAX_FRAMES, DEFAULT_MAX_GAP_S, DEFAULT_WINDOW, PAIRS_KEPT,  # noqa: F401
                           PREDICTION_MAX_ACCURACY_M, SESSION_MAX_POSITIONS, OnlineTrack, _Kept, measured_bytes)

DEFAULT_MAX_SESSIONS = 64
DEFAULT_MAX_SESSIONS_PER_KEY = 16
DEFAULT_TTL_S = 300.0
#: All sessions' measured memory together (a frame beyond it is a 503 ``sessions_memory_full``).
DEFAULT_SESSIONS_MEMORY_BYTES = 256 * 2**20


def key_id(api_key: str | None) -> str:
    """A session owner's id: a hash of the API key (the key itself is never stored)."""
    return hashlib.sha256((api_key or "").encode()).hexdigest()[:16]


def client_id(api_key: str | None, address: str | None, keyed: bool) -> str:
    """Who a request is, for ownership and per-client caps: the hashed API key on a keyed server
    (the gate has checked it), else the client's address (a header anyone may set is no identity)."""
    if keyed:
        return "key:" + key_id(api_key)
    return "addr:" + hashlib.sha256((address or "").encode()).hexdigest()[:16]


@dataclass
class Session:
    id: str
    owner: str
    created: float
    expires: float
    ttl_s: float
    tracker: OnlineTrack
    preset: str | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)

    def info(self) -> dict:
        return {"id": self.id, "created": int(self.created * 1000), "expires": int(self.expires * 1000),
                "ttl_s": self.ttl_s, "frames": self.tracker.n_frames, "preset": self.preset,
                "memory_bytes": self.tracker.nbytes()}


class SessionError(Exception):
    def __init__(self, status: int, code: str, message: str):
        super().__init__(message)
        self.status, self.code, self.message = status, code, message


class SessionStore:
    """Sessions by id: bounded in number (server-wide and per key), expiring after ``ttl_s``
    without a frame, each owned by one API key. Thread-safe."""

    def __init__(self, *, max_sessions: int = DEFAULT_MAX_SESSIONS, max_per_key: int = DEFAULT_MAX_SESSIONS_PER_KEY,
                 ttl_s: float = DEFAULT_TTL_S, window: int = DEFAULT_WINDOW, max_frames: int = DEFAULT_MAX_FRAMES,
                 max_gap_s: float = DEFAULT_MAX_GAP_S, max_memory_bytes: int = DEFAULT_SESSIONS_MEMORY_BYTES,
                 clock=time.time):
        if max_sessions < 1 or max_per_key < 1 or not ttl_s > 0:
            raise ValueError("max_sessions and max_per_key must be >= 1 and ttl_s > 0")
        self.max_sessions, self.max_per_key, self.ttl_s = int(max_sessions), int(max_per_key), float(ttl_s)
        self.window, self.max_frames = int(window), int(max_frames)
        self.max_gap_s, self.max_memory_bytes = float(max_gap_s), int(max_memory_bytes)
        self.clock = clock
        self._d: OrderedDict[str, Session] = OrderedDict()
        self._lock = threading.Lock()

    def _expire(self) -> None:
        now = self.clock()
        for sid in [s.id for s in self._d.values() if s.expires <= now]:
            del self._d[sid]

    def create(self, owner: str, *, ttl_s: float | None = None, preset: str | None = None,
               motion: str = "pedestrian") -> Session:
        ttl = min(float(ttl_s or self.ttl_s), self.ttl_s)
        with self._lock:
            self._expire()
            mine = sum(1 for s in self._d.values() if s.owner == owner)
            if mine >= self.max_per_key:
                raise SessionError(429, "too_many_sessions", f"this client holds {mine} sessions, the most allowed "
                                   f"({self.max_per_key}): DELETE one or let it expire ({self.ttl_s:g} s without frames)")
            if len(self._d) >= self.max_sessions:
                raise SessionError(503, "sessions_full", f"the server holds its maximum of {self.max_sessions} sessions: "
                                   "retry later")
            now = self.clock()
            s = Session(secrets.token_urlsafe(12), owner, now, now + ttl, ttl,
                        OnlineTrack(window=self.window, motion=motion, max_frames=self.max_frames,
                                    max_gap_s=self.max_gap_s), preset)
            self._d[s.id] = s
            return s

    def get(self, sid: str, owner: str) -> Session:
        with self._lock:
            self._expire()
            s = self._d.get(sid)
            if s is None or s.owner != owner:  # another key's session is as unknown as a missing one
                raise SessionError(404, "not_found", f"no session {sid!r} (sessions expire {self.ttl_s:g} s after their "
                                   "last frame)")
            return s

    def memory_bytes(self) -> int:
        """All sessions' measured memory."""
        with self._lock:
            return int(sum(s.tracker.nbytes() for s in self._d.values()))

    def check_memory(self) -> None:
        """503 ``sessions_memory_full`` when the sessions hold their memory budget already."""
        used = self.memory_bytes()
        if used >= self.max_memory_bytes:
            raise SessionError(503, "sessions_memory_full", f"the sessions hold {used} bytes, their budget of "
                               f"{self.max_memory_bytes}: retry later, or DELETE a session")

    def touch(self, s: Session) -> None:
        with self._lock:
            s.expires = self.clock() + s.ttl_s

    def delete(self, sid: str, owner: str) -> None:
        with self._lock:
            s = self._d.get(sid)
            if s is None or s.owner != owner:
                raise SessionError(404, "not_found", f"no session {sid!r}")
            del self._d[sid]

    def __len__(self) -> int:
        with self._lock:
            self._expire()
            return len(self._d)

    def stats(self) -> dict:
        with self._lock:
            self._expire()
            return {"sessions": len(self._d), "max_sessions": self.max_sessions, "max_per_key": self.max_per_key,
                    "ttl_s": self.ttl_s, "window_frames": self.window, "max_frames": self.max_frames,
                    "max_gap_s": self.max_gap_s, "max_memory_bytes": self.max_memory_bytes,
                    "memory_bytes": int(sum(s.tracker.nbytes() for s in self._d.values()))}


def wrap(yaw: float) -> float:
    return float(wrap_deg(yaw))
