"""Sessions kept in Redis (``semvps serve --session-store redis://HOST:PORT/DB``), so that any
replica of the service answers any session's next frame.

:class:`RedisSessionStore` has the interface of :class:`~.sessions.SessionStore` (``create``,
``get``, ``touch``, ``delete``, ``memory_bytes``, ``check_memory``, ``stats``, ``len``) and the
same rules: at most ``max_sessions`` live sessions and ``max_per_key`` per owner, each owned by
the client that made it (another sees 404), expiring ``ttl_s`` after its last frame (Redis
expires the keys), bounded in frames and memory by the filter itself.

A session's :class:`~.sessions.OnlineTrack` lives in Redis between frames.  The routes use a
session as they use an in-process one: its ``lock`` is here a Redis lock (one frame of a
session at a time across all replicas; it expires after :data:`LOCK_TTL_S` if a replica dies
holding it) that, on ``acquire``, reads the filter's latest state into ``session.tracker`` and,
on ``release``, writes it back.  The state is encoded as JSON with numpy arrays as raw bytes
(:func:`encode_state` / :func:`decode_state`: only plain values, arrays, paths and the
filter's own dataclasses; never pickle), so a replica continues the filter bit for bit.

Keys (``prefix`` = ``semvps:``): ``s:<id>`` a hash (owner, created, expires, ttl_s, preset,
motion, nbytes, state) expiring with the session; ``all`` and ``o:<owner>`` sorted sets of
the live ids by expiry (the counts behind the bounds); ``lock:<id>``, ``lock:create``.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import secrets
import time
import zlib
from pathlib import Path, PurePath

import numpy as np

from .sessions import DEFAULT_MAX_GAP_S, DEFAULT_MAX_FRAMES, DEFAULT_MAX_SESSIONS, DEFAULT_MAX_SESSIONS_PER_KEY, \
    DEFAULT_SESSIONS_MEMORY_BYTES, DEFAULT_TTL_S, DEFAULT_WINDOW, OnlineTrack, Session, SessionError

__all__ = ["RedisSessionStore", "make_session_store", "encode_state", "decode_state", "LOCK_TTL_S"]

#: A session's lock expires after this (a replica that died holding it frees it): longer than a frame may take.
LOCK_TTL_S = 120.0
PREFIX = "semvps:"


# ----------------------------------------------------------------------------- the filter's state


def _registry() -> dict[str, type]:
    """The dataclasses a session's state is made of (decoded by name; anything else is refused)."""
    from ..track.filter import FrameObservation
    from ..track.frames import Frame
    from ..track.motion import MotionParams, Step
    from .sessions import _Kept

    return {c.__name__: c for c in (FrameObservation, Frame, MotionParams, Step, _Kept)}


def _enc(o, reg: dict[str, type]):
    if o is None or isinstance(o, (bool, str)):
        return o
    if isinstance(o, (int, float)) and not isinstance(o, np.generic):
        return o
    if isinstance(o, np.ndarray):
        a = np.ascontiguousarray(o)
        return {"__a": a.dtype.str, "s": list(a.shape), "b": base64.b64encode(a.tobytes()).decode()}
    if isinstance(o, np.generic):
        return {"__g": o.dtype.str, "b": base64.b64encode(o.tobytes()).decode()}
    if isinstance(o, tuple):
        return {"__t": [_enc(v, reg) for v in o]}
    if isinstance(o, list):
        return [_enc(v, reg) for v in o]
    if isinstance(o, dict):
        return {"__d": [[_enc(k, reg), _enc(v, reg)] for k, v in o.items()]}
    if isinstance(o, PurePath):
        return {"__p": str(o)}
    if dataclasses.is_dataclass(o) and type(o).__name__ in reg and reg[type(o).__name__] is type(o):
        return {"__c": type(o).__name__, "f": {f.name: _enc(getattr(o, f.name), reg) for f in dataclasses.fields(o)}}
    raise TypeError(f"a session's state holds a {type(o).__name__}, which the Redis session store does not encode")


def _dec(o, reg: dict[str, type]):
    if isinstance(o, list):
        return [_dec(v, reg) for v in o]
    if not isinstance(o, dict):
        return o
    if "__a" in o:
        return np.frombuffer(base64.b64decode(o["b"]), dtype=np.dtype(o["__a"])).reshape(o["s"]).copy()
    if "__g" in o:
        return np.frombuffer(base64.b64decode(o["b"]), dtype=np.dtype(o["__g"]))[0]
    if "__t" in o:
        return tuple(_dec(v, reg) for v in o["__t"])
    if "__d" in o:
        return {_dec(k, reg): _dec(v, reg) for k, v in o["__d"]}
    if "__p" in o:
        return Path(o["__p"])
    if "__c" in o:
        return reg[o["__c"]](**{k: _dec(v, reg) for k, v in o["f"].items()})
    raise ValueError(f"not an encoded session state: {sorted(o)[:4]}")


def encode_state(tracker: OnlineTrack) -> bytes:
    """The filter's data (its attributes, not its functions) as compressed JSON."""
    reg = _registry()
    data = {k: _enc(v, reg) for k, v in vars(tracker).items() if not callable(v)}
    return zlib.compress(json.dumps(data, separators=(",", ":")).encode(), 1)


def decode_state(blob: bytes) -> OnlineTrack:
    """An :class:`OnlineTrack` in the state :func:`encode_state` saved."""
    reg = _registry()
    data = {k: _dec(v, reg) for k, v in json.loads(zlib.decompress(blob)).items()}
    t = OnlineTrack(window=data["window"], motion=data["params"].mode, max_frames=data["max_frames"], max_gap_s=data["max_gap_s"])
    vars(t).update(data)
    return t


# ----------------------------------------------------------------------------- the store


class _RedisSessionLock:
    """``Session.lock`` of a Redis session: the lock across replicas; acquiring it loads the
    session's latest filter state, releasing it saves the state."""

    def __init__(self, store: "RedisSessionStore", session: Session):
        self.store, self.session, self._lock = store, session, None

    def acquire(self, blocking: bool = True, timeout: float = -1) -> bool:
        lk = self.store.r.lock(self.store.key("lock:", self.session.id), timeout=LOCK_TTL_S)
        if not lk.acquire(blocking=blocking, blocking_timeout=None if timeout is None or timeout < 0 else timeout):
            return False
        try:
            self.store.load(self.session)
        except BaseException:
            lk.release()
            raise
        self._lock = lk
        return True

    def release(self) -> None:
        lk, self._lock = self._lock, None
        try:
            self.store.save(self.session)
        finally:
            lk.release()

    def __enter__(self):
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


class RedisSessionStore:
    """Sessions in Redis at ``url`` (see the module docstring). Thread-safe, and safe across replicas."""

    def __init__(self, url: str, *, max_sessions: int = DEFAULT_MAX_SESSIONS, max_per_key: int = DEFAULT_MAX_SESSIONS_PER_KEY,
                 ttl_s: float = DEFAULT_TTL_S, window: int = DEFAULT_WINDOW, max_frames: int = DEFAULT_MAX_FRAMES,
                 max_gap_s: float = DEFAULT_MAX_GAP_S, max_memory_bytes: int = DEFAULT_SESSIONS_MEMORY_BYTES,
                 prefix: str = PREFIX, clock=time.time):
        try:
            import redis
        except ImportError as e:
            raise ValueError("--session-store redis:// needs the redis package: pip install 'semvps[redis]'") from e
        if max_sessions < 1 or max_per_key < 1 or not ttl_s > 0:
            raise ValueError("max_sessions and max_per_key must be >= 1 and ttl_s > 0")
        self.max_sessions, self.max_per_key, self.ttl_s = int(max_sessions), int(max_per_key), float(ttl_s)
        self.window, self.max_frames = int(window), int(max_frames)
        self.max_gap_s, self.max_memory_bytes = float(max_gap_s), int(max_memory_bytes)
        self.prefix, self.clock, self.url = prefix, clock, url
        try:
            self.r = redis.Redis.from_url(url, socket_timeout=10, socket_connect_timeout=5)
            self.r.ping()
        except (ValueError, redis.RedisError) as e:
            raise ValueError(f"--session-store {url}: cannot reach Redis ({str(e).splitlines()[0] if str(e) else type(e).__name__})") \
                from None

    def key(self, kind: str, name: str = "") -> str:
        return f"{self.prefix}{kind}{name}"

    # -- the filter's state ---------------------------------------------------------------------
    def load(self, s: Session) -> None:
        blob = self.r.hget(self.key("s:", s.id), "state")
        if blob is None:
            raise SessionError(404, "not_found", f"no session {s.id!r} (sessions expire {self.ttl_s:g} s after their last frame)")
        s.tracker = decode_state(blob)

    def save(self, s: Session) -> None:
        k = self.key("s:", s.id)
        if not self.r.exists(k):  # only a live session is written back (a deleted one stays deleted)
            return
        with self.r.pipeline() as p:  # and it keeps its expiry (one that lapsed meanwhile is deleted by it)
            p.hset(k, mapping={"state": encode_state(s.tracker), "nbytes": int(s.tracker.nbytes())})
            p.pexpireat(k, int(float(self.r.hget(k, "expires") or 0) * 1000))
            p.execute()

    # -- the sessions -----------------------------------------------------------------------------
    def _live(self, zkey: str) -> list[str]:
        self.r.zremrangebyscore(zkey, "-inf", self.clock())
        return [m.decode() for m in self.r.zrange(zkey, 0, -1)]

    def _session(self, sid: str, meta: dict) -> Session:
        m = {k.decode(): v for k, v in meta.items()}
        s = Session(sid, m["owner"].decode(), float(m["created"]), float(m["expires"]), float(m["ttl_s"]),
                    decode_state(m["state"]), m["preset"].decode() or None)
        s.lock = _RedisSessionLock(self, s)
        return s

    def create(self, owner: str, *, ttl_s: float | None = None, preset: str | None = None, motion: str = "pedestrian") -> Session:
        ttl = min(float(ttl_s or self.ttl_s), self.ttl_s)
        tracker = OnlineTrack(window=self.window, motion=motion, max_frames=self.max_frames, max_gap_s=self.max_gap_s)
        with self.r.lock(self.key("lock:", "create"), timeout=30, blocking_timeout=10):
            mine = len(self._live(self.key("o:", owner)))
            if mine >= self.max_per_key:
                raise SessionError(429, "too_many_sessions", f"this client holds {mine} sessions, the most allowed "
                                   f"({self.max_per_key}): DELETE one or let it expire ({self.ttl_s:g} s without frames)")
            if len(self._live(self.key("all"))) >= self.max_sessions:
                raise SessionError(503, "sessions_full", f"the server holds its maximum of {self.max_sessions} sessions: "
                                   "retry later")
            now = self.clock()
            sid = secrets.token_urlsafe(12)
            k = self.key("s:", sid)
            with self.r.pipeline() as p:
                p.hset(k, mapping={"owner": owner, "created": repr(now), "expires": repr(now + ttl), "ttl_s": repr(ttl),
                                   "preset": preset or "", "motion": motion, "nbytes": int(tracker.nbytes()),
                                   "state": encode_state(tracker)})
                p.pexpireat(k, int((now + ttl) * 1000))
                p.zadd(self.key("all"), {sid: now + ttl})
                p.zadd(self.key("o:", owner), {sid: now + ttl})
                p.execute()
        s = Session(sid, owner, now, now + ttl, ttl, tracker, preset)
        s.lock = _RedisSessionLock(self, s)
        return s

    def get(self, sid: str, owner: str) -> Session:
        meta = self.r.hgetall(self.key("s:", sid))
        if not meta or meta.get(b"owner", b"").decode() != owner or float(meta[b"expires"]) <= self.clock():
            raise SessionError(404, "not_found", f"no session {sid!r} (sessions expire {self.ttl_s:g} s after their "
                               "last frame)")
        return self._session(sid, meta)

    def touch(self, s: Session) -> None:
        s.expires = self.clock() + s.ttl_s
        k = self.key("s:", s.id)
        if not self.r.exists(k):
            return
        with self.r.pipeline() as p:
            p.hset(k, "expires", repr(s.expires))
            p.pexpireat(k, int(s.expires * 1000))
            p.zadd(self.key("all"), {s.id: s.expires})
            p.zadd(self.key("o:", s.owner), {s.id: s.expires})
            p.execute()

    def delete(self, sid: str, owner: str) -> None:
        k = self.key("s:", sid)
        got = self.r.hget(k, "owner")
        if got is None or got.decode() != owner:
            raise SessionError(404, "not_found", f"no session {sid!r}")
        with self.r.pipeline() as p:
            p.delete(k)
            p.zrem(self.key("all"), sid)
            p.zrem(self.key("o:", owner), sid)
            p.execute()

    def memory_bytes(self) -> int:
        """All live sessions' measured memory (as each replica last saved it)."""
        ids = self._live(self.key("all"))
        if not ids:
            return 0
        with self.r.pipeline() as p:
            for sid in ids:
                p.hget(self.key("s:", sid), "nbytes")
            return int(sum(int(v) for v in p.execute() if v is not None))

    def check_memory(self) -> None:
        used = self.memory_bytes()
        if used >= self.max_memory_bytes:
            raise SessionError(503, "sessions_memory_full", f"the sessions hold {used} bytes, their budget of "
                               f"{self.max_memory_bytes}: retry later, or DELETE a session")

    def __len__(self) -> int:
        return len(self._live(self.key("all")))

    def stats(self) -> dict:
        return {"sessions": len(self), "max_sessions": self.max_sessions, "max_per_key": self.max_per_key,
                "ttl_s": self.ttl_s, "window_frames": self.window, "max_frames": self.max_frames,
                "max_gap_s": self.max_gap_s, "max_memory_bytes": self.max_memory_bytes,
                "memory_bytes": self.memory_bytes(), "store": "redis"}


def make_session_store(url: str | None, **kw):
    """The in-process :class:`~.sessions.SessionStore` (``url`` None, the default) or a
    :class:`RedisSessionStore` (``redis://`` / ``rediss://`` / ``unix://``)."""
    if url is None:
        from .sessions import SessionStore

        return SessionStore(**kw)
    if not str(url).startswith(("redis://", "rediss://", "unix://")):
        raise ValueError(f"--session-store {url}: give a redis://HOST:PORT/DB URL (or leave it out: sessions in this process)")
    return RedisSessionStore(str(url), **kw)
