"""Where a panorama DB lives: a local folder or an object store, through zarr's store layer.

Every DB argument (``build --out``, ``--db``, ``db info|verify``) is a :func:`location`:

* a plain path or ``file://`` URL: a folder, read and written by zarr's ``LocalStore`` (writes
  are atomic renames of ``*.partial`` files, a discarded DB is renamed away before deletion);
* ``s3://bucket/prefix/city.zarr`` (S3 and S3-compatible stores: the endpoint from
  ``AWS_ENDPOINT_URL`` / ``AWS_ENDPOINT_URL_S3``, credentials the standard way: environment,
  profile, instance role), ``gs://`` and ``az://`` (``abfs://``): zarr's ``FsspecStore`` over
  s3fs / gcsfs / adlfs. Each chunk is one object, written once by one PUT (whole or absent);
  the DB's completion marker (``status: complete`` in the root ``zarr.json``) is written last.

fsspec or obstore (measured, 2 cores, moto S3 on 127.0.0.1, a 113-position DB at 0.5°, chunks
of 4 positions, ``zarr.open_array(...)[:]`` of labels/0, second pass): zarr's ``FsspecStore``
(s3fs) 0.57 s (197 panoramas/s; it then sent a HEAD before each GET: the reader's s3fs now has
``max_concurrency=1``, one GET per object), zarr's ``ObjectStore`` (obstore) 0.16 s (690 panoramas/s),
3.5x faster. This module uses fsspec today because it
also gives the listing, ``du`` and ``rm`` the build and verify need, with one API for s3, gs
and az; the measurement says the reader's store should move to ``ObjectStore`` (open_store's
remote branch, read-only), which is the next step.

A reader's store is wrapped in a :class:`CachingStore`: it counts the requests that reach the
store (by kind), the time inside it, the objects and bytes read and, with ``cache_dir``, keeps a bounded disk copy of every chunk it
read (keyed by the DB's ``build_id``, so a rebuilt DB never serves stale chunks). The
decoded-chunk LRU in memory is :class:`semvps.db.reader.PanoramaDB`'s.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import shutil
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

from . import layout as L
from .layout import DatabaseError

__all__ = ["CachingStore", "Location", "StoreStats", "location", "open_store"]

#: URL schemes read through fsspec, and the package each needs
REMOTE_PACKAGES = {"s3": "s3fs", "s3a": "s3fs", "gs": "gcsfs", "gcs": "gcsfs", "az": "adlfs", "abfs": "adlfs", "abfss": "adlfs"}
#: default bound of the disk cache (``cache_dir``)
DEFAULT_CACHE_DIR_BYTES = 8 << 30


@dataclass(frozen=True)
class Location:
    """A DB's place: ``protocol`` ``file`` (``path`` is an absolute folder) or a remote scheme
    (``path`` is ``bucket/prefix``, no trailing slash)."""

    protocol: str
    path: str

    @property
    def is_local(self) -> bool:
        return self.protocol == "file"

    @property
    def local_path(self) -> Path:
        if not self.is_local:
            raise DatabaseError(f"{self} is not a local folder")
        return Path(self.path)

    @property
    def url(self) -> str:
        return self.path if self.is_local else f"{self.protocol}://{self.path}"

    @property
    def name(self) -> str:
        return self.path.rstrip("/").rsplit("/", 1)[-1]

    def key_path(self, key: str) -> str:
        """The full path (fsspec) of a key inside the DB."""
        return f"{self.path}/{key}"

    def __str__(self) -> str:
        return self.url


def location(where: "str | os.PathLike | Location") -> Location:
    """Parse a DB argument: a path, ``file://`` URL or object-store URL (see the module docstring)."""
    if isinstance(where, Location):
        return where
    if isinstance(where, os.PathLike):
        return Location("file", str(Path(where).absolute()))
    if not isinstance(where, str) or not where.strip():
        raise DatabaseError(f"a DB location must be a path or URL, got {where!r}")
    s = where.strip()
    if "://" not in s:
        return Location("file", str(Path(s).expanduser().absolute()))
    u = urlsplit(s)
    scheme = u.scheme.lower()
    if scheme == "file":
        if u.netloc not in ("", "localhost"):
            raise DatabaseError(f"{s}: a file:// URL names a local path (file:///abs/path), not host {u.netloc!r}")
        return Location("file", str(Path(unquote(u.path)).absolute()))
    if scheme not in REMOTE_PACKAGES:
        raise DatabaseError(f"{s}: unsupported DB URL scheme {scheme!r} (use a path, file://, s3://, gs:// or az://)")
    if not u.netloc:
        raise DatabaseError(f"{s}: the URL names no bucket (s3://BUCKET/prefix/city.zarr)")
    path = f"{u.netloc}/{u.path.strip('/')}".rstrip("/")
    if u.query or u.fragment:
        raise DatabaseError(f"{s}: a DB URL takes no query or fragment")
    return Location({"s3a": "s3", "gcs": "gs", "abfs": "az", "abfss": "az"}.get(scheme, scheme), path)


def _storage_options(protocol: str, *, reading: bool = False) -> dict[str, Any]:
    """fsspec options of a remote protocol. ``reading``: the reader's options — for S3
    ``max_concurrency=1``: s3fs otherwise sends a HEAD (the object's size) before every whole-object
    GET, to split objects over its block size (50 MiB, far above a chunk) into parallel ranges."""
    if protocol == "s3":
        ep = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
        opts: dict[str, Any] = {"client_kwargs": {"endpoint_url": ep}} if ep else {}
        if reading:
            opts["max_concurrency"] = 1
        return opts
    return {}


def _need_package(protocol: str) -> None:
    import importlib.util

    pkg = REMOTE_PACKAGES[protocol]
    if importlib.util.find_spec(pkg) is None:
        raise DatabaseError(f"{protocol}:// DBs need the {pkg} package: pip install {pkg}"
                            + (" (or pip install 'semvps[cloud]')" if pkg == "s3fs" else ""))


def filesystem(loc: Location, *, asynchronous: bool = False, reading: bool = False):
    """The fsspec filesystem of a remote location (one per process and option set: fsspec caches it);
    ``reading``: one request per whole-object read (see :func:`_storage_options`)."""
    import fsspec

    _need_package(loc.protocol)
    return fsspec.filesystem(loc.protocol, asynchronous=asynchronous, **_storage_options(loc.protocol, reading=reading))


# -- small operations the build, the reader and verify need ---------------------------------------

def read_bytes(loc: Location, key: str) -> bytes | None:
    """One object's bytes, None if absent."""
    if loc.is_local:
        try:
            return (loc.local_path / key).read_bytes()
        except (FileNotFoundError, NotADirectoryError, IsADirectoryError):
            return None
        except OSError as e:
            raise DatabaseError(f"cannot read {loc.local_path / key}: {e.strerror or e}") from None
    try:
        return filesystem(loc, reading=True).cat_file(loc.key_path(key))
    except FileNotFoundError:
        return None
    except Exception as e:  # the client's own errors (credentials, endpoint, permissions)
        raise DatabaseError(f"cannot read {loc}/{key}: {type(e).__name__}: {e}") from None


def write_bytes(loc: Location, key: str, data: bytes) -> None:
    if loc.is_local:
        from ..io import atomic_write

        atomic_write(loc.local_path / key, lambda tmp: Path(tmp).write_bytes(data))
        return
    try:
        filesystem(loc).pipe_file(loc.key_path(key), data)
    except Exception as e:
        raise DatabaseError(f"cannot write {loc}/{key}: {type(e).__name__}: {e}") from None


def read_root_attrs(loc: Location) -> dict | None:
    """The semvps metadata of the DB at ``loc`` (its root ``zarr.json``), None if not a semvps DB."""
    raw = read_bytes(loc, "zarr.json")
    if raw is None:
        return None
    try:
        d = json.loads(raw)
    except ValueError:
        return None
    meta = (d.get("attributes") or {}).get(L.ATTRS_KEY)
    if not isinstance(meta, dict) or meta.get("format") != L.FORMAT:
        return None
    return meta


def exists(loc: Location) -> bool:
    """Anything at ``loc`` (a folder, or at least one object under the prefix)."""
    if loc.is_local:
        return loc.local_path.exists()
    fs = filesystem(loc)
    try:
        return bool(fs.ls(loc.path, detail=False))
    except FileNotFoundError:
        return False


def is_empty(loc: Location) -> bool:
    if loc.is_local:
        p = loc.local_path
        return not p.exists() or (p.is_dir() and not any(p.iterdir()))
    return not exists(loc)


def make_writable(loc: Location) -> None:
    """Create the folder (local) and prove we can write there (a probe object, removed)."""
    probe = f".semvps-write-probe-{uuid.uuid4().hex[:8]}"
    try:
        if loc.is_local:
            loc.local_path.mkdir(parents=True, exist_ok=True)
            (loc.local_path / probe).write_bytes(b"")
            (loc.local_path / probe).unlink()
            return
        fs = filesystem(loc)
        fs.pipe_file(loc.key_path(probe), b"")
        fs.rm_file(loc.key_path(probe))
    except OSError as e:
        raise DatabaseError(f"cannot write the DB at {loc}: {e.strerror or e}") from None
    except Exception as e:
        raise DatabaseError(f"cannot write the DB at {loc}: {type(e).__name__}: {e}") from None


def discard(loc: Location) -> None:
    """Remove a DB so that a kill half-way never leaves something that reads as a DB.

    Local: rename the folder out of the way (atomic), then delete. Object store (no rename):
    first mark the root metadata ``status: discarding`` (never complete, never resumable), then
    delete every object, the root ``zarr.json`` last."""
    if loc.is_local:
        path = loc.local_path
        tmp = path.with_name(f".{path.name}.discard-{uuid.uuid4().hex[:8]}")
        path.rename(tmp)
        shutil.rmtree(tmp, ignore_errors=True)
        return
    raw = read_bytes(loc, "zarr.json")
    if raw is not None:
        try:
            d = json.loads(raw)
            d.setdefault("attributes", {}).setdefault(L.ATTRS_KEY, {})["status"] = "discarding"
            write_bytes(loc, "zarr.json", json.dumps(d).encode())
        except ValueError:
            pass
    fs = filesystem(loc)
    keys = [k for k in fs.find(loc.path) if k.rstrip("/") != loc.key_path("zarr.json")]
    if keys:
        fs.rm(keys)
    if raw is not None:
        fs.rm_file(loc.key_path("zarr.json"))
    fs.invalidate_cache(loc.path)


def total_bytes(loc: Location) -> int:
    """Bytes stored under the DB (folder size, or the sum of the objects' sizes)."""
    if loc.is_local:
        return L.dir_bytes(loc.local_path)
    fs = filesystem(loc)
    fs.invalidate_cache(loc.path)
    return int(fs.du(loc.path, total=True))


def top_level_bytes(loc: Location) -> dict[str, int]:
    """Bytes under each top-level entry of the DB (``labels``, ``depth``, ``checksums``, ...)."""
    if loc.is_local:
        out = {}
        for p in sorted(loc.local_path.iterdir()):
            out[p.name] = L.dir_bytes(p) if p.is_dir() else p.stat().st_size
        return out
    fs = filesystem(loc)
    fs.invalidate_cache(loc.path)
    out: dict[str, int] = {}
    for k, info in fs.find(loc.path, detail=True).items():
        rel = k[len(loc.path) + 1:]
        out[rel.split("/", 1)[0]] = out.get(rel.split("/", 1)[0], 0) + int(info.get("size") or 0)
    return dict(sorted(out.items()))


def object_exists(loc: Location, key: str) -> bool:
    if loc.is_local:
        return (loc.local_path / key).is_file()
    return filesystem(loc).exists(loc.key_path(key))


# -- zarr stores -----------------------------------------------------------------------------------

@dataclass
class StoreStats:
    """What a reader asked of its store and took from it (thread-safe counters).

    Requests are the calls that reach the store behind the caches, by kind: ``get_requests``
    (whole objects, one GET each on an object store; ``metadata_requests`` of them are
    ``zarr.json`` keys), ``range_requests`` (byte ranges), ``head_requests`` (``exists`` /
    ``getsize`` probes: a HEAD), ``list_requests`` (listings). ``store_s`` is the time spent
    inside those calls (summed over concurrent calls); ``disk_cache_s`` the time reading the
    ``cache_dir`` copy. ``objects_read`` / ``bytes_read``: what came back from the store."""

    objects_read: int = 0
    bytes_read: int = 0
    get_requests: int = 0
    metadata_requests: int = 0
    range_requests: int = 0
    head_requests: int = 0
    list_requests: int = 0
    store_s: float = 0.0
    disk_cache_hits: int = 0
    disk_cache_bytes_read: int = 0
    disk_cache_bytes: int = 0
    disk_cache_s: float = 0.0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    #: the counters, in ``to_json`` order
    FIELDS = ("objects_read", "bytes_read", "get_requests", "metadata_requests", "range_requests", "head_requests",
              "list_requests", "store_s", "disk_cache_hits", "disk_cache_bytes_read", "disk_cache_bytes", "disk_cache_s")

    def add(self, **kw: float) -> None:
        with self._lock:
            for k, v in kw.items():
                if k not in self.FIELDS:
                    raise ValueError(f"StoreStats has no counter {k!r} (counters: {', '.join(self.FIELDS)})")
                cur = getattr(self, k)
                setattr(self, k, cur + type(cur)(v))

    @property
    def requests(self) -> int:
        """All requests that reached the store."""
        with self._lock:
            return self.get_requests + self.range_requests + self.head_requests + self.list_requests

    def to_json(self) -> dict:
        with self._lock:
            return {k: (round(getattr(self, k), 6) if k.endswith("_s") else getattr(self, k)) for k in self.FIELDS}


def _caching_store_class():
    from zarr.storage import WrapperStore

    class _CachingStore(WrapperStore):
        """A read-only store in front of another: counts the requests that reach it, the objects
        and bytes read and the time inside it; with ``cache_dir`` keeps a bounded disk copy of
        each whole object it read (write-once chunks)."""

        def __init__(self, store, stats: StoreStats | None = None, cache_dir: Path | None = None,
                     cache_dir_bytes: int = DEFAULT_CACHE_DIR_BYTES):
            super().__init__(store)
            self.stats = stats if stats is not None else StoreStats()
            self.cache_dir = None if cache_dir is None else Path(cache_dir)
            self.cache_dir_bytes = int(cache_dir_bytes)
            self._evict_lock = threading.Lock()
            if self.cache_dir is not None:
                self.cache_dir.mkdir(parents=True, exist_ok=True)
                self.stats.disk_cache_bytes = sum(f.stat().st_size for f in self.cache_dir.rglob("*") if f.is_file())

        def _with_store(self, store):
            return type(self)(store, self.stats, self.cache_dir, self.cache_dir_bytes)

        def _cache_file(self, key: str) -> Path:
            return self.cache_dir / hashlib.sha1(key.encode()).hexdigest()[:2] / key.replace("/", "~")

        def _evict_locked(self) -> None:
            """Drop the least recently read files down to 90 % of the bound (the caller holds
            ``_evict_lock``, under which every cache file is also put: the count is the folder's)."""
            if self.stats.disk_cache_bytes <= self.cache_dir_bytes:
                return
            files = sorted((f for f in self.cache_dir.rglob("*") if f.is_file() and not f.name.endswith(".partial")),
                           key=lambda f: f.stat().st_atime)
            total = sum(f.stat().st_size for f in files)
            for f in files:
                if total <= 0.9 * self.cache_dir_bytes:
                    break
                n = f.stat().st_size
                f.unlink(missing_ok=True)
                total -= n
            self.stats.disk_cache_bytes = total

        async def get(self, key, prototype, byte_range=None):
            if self.cache_dir is not None and byte_range is None and key != "zarr.json":
                t0 = time.perf_counter()
                f = self._cache_file(key)
                try:
                    data = await asyncio.to_thread(f.read_bytes)
                except FileNotFoundError:
                    data = None
                self.stats.add(disk_cache_s=time.perf_counter() - t0)
                if data is not None:
                    self.stats.add(disk_cache_hits=1, disk_cache_bytes_read=len(data))
                    return prototype.buffer.from_bytes(data)
            t0 = time.perf_counter()
            buf = await self._store.get(key, prototype, byte_range)
            whole = byte_range is None
            self.stats.add(store_s=time.perf_counter() - t0, get_requests=int(whole), range_requests=int(not whole),
                           metadata_requests=int(key.rsplit("/", 1)[-1] == "zarr.json"))
            if buf is not None:
                n = len(buf)
                self.stats.add(objects_read=1, bytes_read=n)
                if self.cache_dir is not None and whole and key != "zarr.json":
                    await asyncio.to_thread(self._put_file, key, buf.to_bytes())
            return buf

        def _put_file(self, key: str, data: bytes) -> None:
            f = self._cache_file(key)
            f.parent.mkdir(parents=True, exist_ok=True)
            tmp = f.with_name(f"{f.name}.{uuid.uuid4().hex[:6]}.partial")
            tmp.write_bytes(data)
            # the rename, its count and the eviction under one lock: a file put by another thread
            # between an eviction's listing and its count would otherwise go uncounted (the folder
            # then outgrew its bound by a chunk)
            with self._evict_lock:
                os.replace(tmp, f)
                self.stats.add(disk_cache_bytes=len(data))
                self._evict_locked()

        async def get_partial_values(self, prototype, key_ranges):
            key_ranges = list(key_ranges)
            t0 = time.perf_counter()
            out = await self._store.get_partial_values(prototype, key_ranges)
            self.stats.add(store_s=time.perf_counter() - t0, range_requests=len(key_ranges),
                           objects_read=sum(b is not None for b in out), bytes_read=sum(len(b) for b in out if b is not None))
            return out

        async def _probe(self, what, *args):
            t0 = time.perf_counter()
            try:
                return await what(*args)
            finally:
                self.stats.add(store_s=time.perf_counter() - t0, head_requests=1)

        async def exists(self, key):
            return await self._probe(self._store.exists, key)

        async def getsize(self, key):
            return await self._probe(self._store.getsize, key)

        async def _listing(self, it):
            t0 = time.perf_counter()
            try:
                async for k in it:
                    yield k
            finally:
                self.stats.add(store_s=time.perf_counter() - t0, list_requests=1)

        def list(self):
            return self._listing(self._store.list())

        def list_prefix(self, prefix):
            return self._listing(self._store.list_prefix(prefix))

        def list_dir(self, prefix):
            return self._listing(self._store.list_dir(prefix))

        async def is_empty(self, prefix):
            t0 = time.perf_counter()
            try:
                return await self._store.is_empty(prefix)
            finally:
                self.stats.add(store_s=time.perf_counter() - t0, list_requests=1)

    return _CachingStore


def CachingStore(store, stats: StoreStats | None = None, cache_dir=None, cache_dir_bytes: int = DEFAULT_CACHE_DIR_BYTES):
    """Wrap a zarr store (see :func:`_caching_store_class`); built lazily so zarr loads on use."""
    return _caching_store_class()(store, stats, None if cache_dir is None else Path(cache_dir), cache_dir_bytes)


def open_store(loc: Location, *, read_only: bool, stats: StoreStats | None = None, cache_dir=None,
               cache_dir_bytes: int = DEFAULT_CACHE_DIR_BYTES, build_id: str | None = None):
    """The zarr store of a DB. Read-only stores count what they read (``stats``) and, with
    ``cache_dir``, keep a disk copy under ``cache_dir/<build_id>/``."""
    from zarr.storage import FsspecStore, LocalStore

    if loc.is_local:
        inner = LocalStore(loc.local_path, read_only=read_only)
    else:
        _need_package(loc.protocol)
        inner = FsspecStore.from_url(loc.url, storage_options=_storage_options(loc.protocol, reading=read_only), read_only=read_only)
    if not read_only:
        return inner
    cd = None if cache_dir is None else Path(cache_dir) / (build_id or "unknown-build")
    return CachingStore(inner, stats, cd, cache_dir_bytes)
