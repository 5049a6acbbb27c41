"""``db_info`` (what a DB holds) and ``verify_database`` (is it whole and unchanged)."""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..geo import model_to_lonlat
from . import layout as L
from . import store as S
from .layout import DatabaseError

_MAX_LISTED = 10


@dataclass
class VerifyReport:
    path: str
    ok: bool
    problems: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    n_positions: int = 0
    n_units: int = 0
    n_units_complete: int = 0
    n_positions_checked: int = 0
    seconds: float = 0.0

    def to_json(self) -> dict:
        return asdict(self)


def _open_meta(path: S.Location) -> dict:
    if (path.is_local and not path.local_path.exists()) or (not path.is_local and not S.exists(path)):
        raise DatabaseError(f"panorama DB {path} not found")
    meta = S.read_root_attrs(path)
    if meta is None:
        raise DatabaseError(f"{path} is not a semvps panorama DB (no {L.FORMAT} metadata in {path}/zarr.json)")
    return meta


def _top_level_bytes(loc: S.Location) -> dict[str, int]:
    if not loc.is_local:
        return S.top_level_bytes(loc)
    path = loc.local_path
    out: dict[str, int] = {}
    for entry in sorted(os.listdir(path)):
        p = path / entry
        if p.is_dir():
            for sub in sorted(os.listdir(p)) if entry in ("labels", "depth") else [None]:
                key = f"{entry}/{sub}" if sub else entry
                q = p / sub if sub else p
                if q.is_dir():
                    out[key] = L.dir_bytes(q)
    return out


def _chunk_presence(loc: S.Location, keys):
    """``present(key)``: is that object in the store (local: a file; remote: one listing per array)."""
    if loc.is_local:
        root = loc.local_path
        return lambda key: (root / key).is_file()
    fs = S.filesystem(loc)
    fs.invalidate_cache(loc.path)
    have = set()
    for k in keys:
        have.update(f[len(loc.path) + 1:] for f in fs.find(loc.key_path(k)))
    return lambda key: key in have


def db_info(path) -> dict:
    """What a DB holds: status, counts, levels, grid, CRS, bounds, sizes, provenance."""
    import zarr

    path = S.location(path)
    meta = _open_meta(path)
    store = S.open_store(path, read_only=True)
    info = {"path": str(path), "status": meta.get("status"), "build_id": meta.get("build_id"),
            "created_utc": meta.get("created_utc"), "completed_utc": meta.get("completed_utc"),
            "semvps_version": meta.get("semvps_version")}
    if meta.get("status") == L.STATUS_INITIALIZING:
        info["note"] = "killed while initialising: run the build again"
        return info
    from .build import _Spec, incomplete_units

    spec = _Spec.from_meta(meta)
    try:
        cs = zarr.open_array(store=store, path="checksums", mode="r")
        left = incomplete_units(cs, spec)
    except (FileNotFoundError, KeyError):
        left = np.arange(spec.n_units)
    n = spec.n_positions
    pos = np.asarray(zarr.open_array(store=store, path="positions_local", mode="r")[:])
    ll = np.asarray(zarr.open_array(store=store, path="positions_latlon", mode="r")[:])
    nbytes = S.total_bytes(path)
    info.update({
        "n_positions": n, "n_units": spec.n_units, "n_units_complete": spec.n_units - len(left),
        "chunk_positions": spec.chunk,
        "class_set": meta["class_set"]["name"], "class_names": meta["class_set"]["names"],
        "crs": meta.get("crs"), "origin_m": meta.get("origin_m"),
        "grid": {k: v for k, v in meta["grid"].items()},
        "panorama": meta["panorama"],
        "levels": [dict(d, shape=[n, d["height_px"], d["width_px"]]) for d in meta["levels"]],
        "depth": meta["depth"]["stored"],
        "bounds_local_m": [pos.min(0).tolist(), pos.max(0).tolist()] if n else None,
        "bounds_latlon_deg": [np.nanmin(ll[:, :2], 0).tolist(), np.nanmax(ll[:, :2], 0).tolist()] if n and np.isfinite(ll).any() else None,
        "bytes_on_disk": nbytes, "bytes_per_position": nbytes / max(1, n), "bytes_by_array": _top_level_bytes(path),
        "scene": meta.get("scene"), "model_files": meta.get("model_files"), "compression": meta.get("compression"),
    })
    return info


def verify_database(path, model_files=None, *, n_threads: int = 2) -> VerifyReport:
    """Check a DB: metadata consistent, every chunk present and complete, every checksum
    recomputed, positions consistent with the grid and CRS, model files unchanged.

    model_files: files to compare with the hashes recorded at build time (matched by file
    name); default the recorded paths, where they still exist.
    """
    import zarr

    t0 = time.perf_counter()
    path = S.location(path)
    meta = _open_meta(path)
    store = S.open_store(path, read_only=True)
    rep = VerifyReport(str(path), False)
    P = rep.problems
    status = meta.get("status")
    if status == L.STATUS_INITIALIZING:
        P.append("the build was killed while initialising: no data; run the build again")
        rep.seconds = time.perf_counter() - t0
        return rep
    if status != L.STATUS_COMPLETE:
        P.append(f"status is {status!r}, not 'complete': the build has not finished")
    for k in ("class_set", "grid", "panorama", "levels", "depth", "n_positions", "chunk_positions", "checksums", "scene", "origin_m"):
        if k not in meta:
            P.append(f"metadata field {k!r} missing")
    if P and any(p.startswith("metadata field") for p in P):
        rep.seconds = time.perf_counter() - t0
        return rep
    from .build import _Spec

    spec = _Spec.from_meta(meta)
    n, c = spec.n_positions, spec.chunk
    rep.n_positions, rep.n_units = n, spec.n_units
    try:
        levels = L.pyramid(meta["panorama"]["res_deg"], [d["res_deg"] for d in meta["levels"][1:]])
        if ([(d["height_px"], d["width_px"], d["factor"]) for d in levels]
                != [(d["height_px"], d["width_px"], d["factor"]) for d in meta["levels"]]):
            P.append("metadata: the level table does not follow from pano_res_deg and levels_deg")
    except DatabaseError as e:
        P.append(f"metadata: {e}")
    if list(spec.columns) != [k for k, _ in spec.levels] + (["depth/0"] if spec.depth else []):
        P.append(f"metadata: checksum columns {list(spec.columns)} do not match the stored arrays")

    # arrays: present, shapes and dtypes
    arrays = {}
    expect = {k: ((n, d["height_px"], d["width_px"]), "uint8") for (k, _), d in zip(spec.levels, meta["levels"])}
    if spec.depth:
        expect["depth/0"] = ((n, spec.height_px, spec.width_px), "float16")
    expect.update({"positions_local": ((n, 3), "float64"), "positions_model": ((n, 3), "float64"),
                   "positions_latlon": ((n, 3), "float64"), "grid_ij": ((n, 2), "int64"),
                   "checksums": ((n, len(spec.columns)), "int64")})
    for k, (shape, dt) in expect.items():
        try:
            a = zarr.open_array(store=store, path=k, mode="r")
        except (FileNotFoundError, KeyError, ValueError) as e:
            P.append(f"array {k} missing or unreadable ({type(e).__name__})")
            continue
        if tuple(a.shape) != shape or str(a.dtype) != dt:
            P.append(f"array {k}: shape {tuple(a.shape)} {a.dtype}, expected {shape} {dt}")
            continue
        arrays[k] = a
    if "positions_local" in arrays and "grid_ij" in arrays:
        pos = np.asarray(arrays["positions_local"][:])
        gij = np.asarray(arrays["grid_ij"][:])
        s = float(meta["grid"]["spacing_m"])
        if not np.allclose(pos[:, :2], gij * s, atol=1e-9, rtol=0):
            P.append("positions_local (x, y) are not grid_ij * spacing_m")
        if len(gij) > 1:
            order = np.lexsort((gij[:, 0], gij[:, 1]))
            if not np.array_equal(order, np.arange(len(gij))) or (np.diff(gij[:, 1] * (1 << 32) + gij[:, 0]) == 0).any():
                P.append("grid_ij is not in raster order without repeats")
        if "positions_model" in arrays:
            model = np.asarray(arrays["positions_model"][:])
            if not np.allclose(model, pos + np.asarray(meta["origin_m"]), atol=1e-6, rtol=0):
                P.append("positions_model is not positions_local + origin_m")
            if "positions_latlon" in arrays and meta.get("crs") and n:
                ll = np.asarray(arrays["positions_latlon"][:])
                lon, lat = model_to_lonlat(model[:, 0], model[:, 1], meta["crs"])
                if not (np.allclose(ll[:, 0], lat, atol=1e-9, rtol=0) and np.allclose(ll[:, 1], lon, atol=1e-9, rtol=0)):
                    P.append(f"positions_latlon does not match positions_model in {meta['crs']}")

    # chunks and checksums, unit by unit
    data_keys = [k for k in spec.columns if k in arrays]
    if "checksums" in arrays and data_keys and len(data_keys) == len(spec.columns):
        from .build import read_checksums

        stored, unreadable = read_checksums(arrays["checksums"], spec)
        if unreadable:
            P.append(f"checksums: {len(unreadable)} chunk(s) unreadable (damaged), units {unreadable[:_MAX_LISTED]}")
        incomplete, missing, bad = [], {}, {}
        present = _chunk_presence(path, spec.columns)

        def check_units(us: range):
            """Units ``us`` (consecutive): one read per array, unit by unit only where that read fails."""
            s0, e0 = us[0] * c, min(n, (us[-1] + 1) * c)
            res = []
            open_units = set()
            for u in us:
                if (stored[u * c:min(n, (u + 1) * c)] == L.CHECKSUM_FILL).any():
                    res.append(("incomplete", None, u))
                    open_units.add(u)
            for col, k in enumerate(spec.columns):
                a = arrays[k]
                for u in us:
                    cc = (u,) + (0,) * (a.ndim - 1)
                    f = f"{k}/{a.metadata.encode_chunk_key(cc)}"
                    if u not in open_units and not present(f):  # an unfinished unit's files may be missing
                        res.append(("missing", k, f"{k} chunk {'/'.join(map(str, cc))} (positions {u * c}-{min(n, (u + 1) * c) - 1}): "
                                                  f"{'file' if path.is_local else 'object'} {f} missing"))
                try:
                    parts = [(s0, np.asarray(a[s0:e0]))]
                except Exception:  # a corrupt chunk somewhere in the block: find it
                    parts = []
                    for u in us:
                        s_, e_ = u * c, min(n, (u + 1) * c)
                        if u in open_units:
                            continue
                        try:
                            parts.append((s_, np.asarray(a[s_:e_])))
                        except Exception as ex:  # zstd / blosc decode errors
                            res.append(("bad", k, f"{k} positions {s_}-{e_ - 1}: chunk unreadable ({type(ex).__name__}: {ex})"))
                for s_, data in parts:
                    crc = L.crc32_rows(data)
                    want = stored[s_:s_ + len(data), col]
                    for w in np.flatnonzero((crc != want) & (want != L.CHECKSUM_FILL)).tolist():
                        i = s_ + w
                        u = i // c
                        f = f"{k}/{a.metadata.encode_chunk_key((u,) + (0,) * (a.ndim - 1))}"
                        if present(f):  # a missing file is reported above
                            res.append(("bad", k, f"{k} position {i}: checksum {int(crc[w]):08x}, recorded {int(want[w]):08x}"))
            return res, e0 - s0

        checked = 0
        blocks = [range(u, min(spec.n_units, u + 64)) for u in range(0, spec.n_units, 64)]
        with ThreadPoolExecutor(max_workers=max(1, int(n_threads))) as ex:
            for res, k in ex.map(check_units, blocks):
                checked += k
                for kind, key, msg in res:
                    if kind == "incomplete":
                        incomplete.append(msg)
                    elif kind == "missing":
                        missing.setdefault(key, []).append(msg)
                    else:
                        bad.setdefault(key, []).append(msg)
        rep.n_positions_checked = checked
        rep.n_units_complete = spec.n_units - len(incomplete)
        if incomplete:
            P.append(f"{len(incomplete)} of {spec.n_units} chunks not completed (no checksum recorded), first: {incomplete[:_MAX_LISTED]}")
        for key, msgs in missing.items():
            P.append(f"{key}: {len(msgs)} chunk file(s) missing: " + "; ".join(msgs[:_MAX_LISTED])
                     + (" …" if len(msgs) > _MAX_LISTED else ""))
        for key, msgs in bad.items():
            P.append(f"{key}: {len(msgs)} position(s) differ from their checksums: " + "; ".join(msgs[:_MAX_LISTED])
                     + (" …" if len(msgs) > _MAX_LISTED else ""))

    # model files
    recorded = meta.get("model_files") or []
    if model_files is not None:
        given = L.expand_model_files(model_files)
        by_name = {m["name"]: m for m in recorded}
        if not recorded:
            rep.warnings.append("the DB records no model files: nothing to compare the given files with")
        for p in given:
            m = by_name.get(p.name)
            if m is None:
                if recorded:
                    P.append(f"model file {p.name} was not among the files the DB was built from ({', '.join(by_name)})")
                continue
            if not p.is_file():
                P.append(f"model file {p} not found")
                continue
            sha = L.sha256_file(p)
            if sha != m["sha256"]:
                P.append(f"model file {p} changed since the build: sha256 {sha[:16]}…, recorded {m['sha256'][:16]}…")
        for name in set(by_name) - {p.name for p in given}:
            rep.warnings.append(f"model file {name} recorded at build time was not given: not checked")
    else:
        for m in recorded:
            p = Path(m["path"])
            if not p.is_file():
                rep.warnings.append(f"model file {m['path']} recorded at build time no longer exists: not checked")
                continue
            sha = L.sha256_file(p)
            if sha != m["sha256"]:
                P.append(f"model file {p} changed since the build: sha256 {sha[:16]}…, recorded {m['sha256'][:16]}…")
    rep.ok = not P
    rep.seconds = time.perf_counter() - t0
    return rep
