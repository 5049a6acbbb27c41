"""Store layout, metadata, checksums and label downsampling of the panorama DB.

Store (a Zarr v3 directory ``DB.zarr``)::

    zarr.json              root group; attributes["semvps"] = the metadata (below)
    labels/0               (N, H0, W0) uint8 class ids at pano_res_deg, chunks (c, H0, W0)
    labels/1, labels/2 ..  (N, H0/f, W0/f) uint8 at levels_deg, block-mode downsampled from labels/0
    depth/0                (N, H0, W0) float16 range along the ray in metres, inf = sky (optional)
    positions_local        (N, 3) float64 camera centres, local ENU frame of the scene
    positions_model        (N, 3) float64 the same in the model CRS (local + origin_m)
    positions_latlon       (N, 3) float64 WGS84 latitude, longitude (deg) and height (model datum); NaN without CRS
    grid_ij                (N, 2) int64 grid node (i, j): position xy = (i, j) * spacing_m (local frame)
    checksums              (N, K) int64 CRC-32 of each position's raw bytes per data array
                           (columns named in the metadata), chunks (c, K), fill -1

``c`` = ``chunk_positions`` (default 1): one build *unit* is one chunk of positions in every
data array. A unit's data chunks are written first and its ``checksums`` chunk last: a
unit is complete exactly when its checksum rows are not -1 (the per-chunk completion
marker). Zarr's LocalStore writes every chunk object atomically (temporary file +
rename), so a chunk is never half-written, and a kill can leave at most ``*.partial``
files that the next build removes.

Positions are in raster order: grid rows south to north (j ascending), east along a row
(i ascending).

Downsampling (coarse levels): **block mode** of the level-0 labels over each f x f block
(f = level_deg / pano_res_deg, an integer); ties go to the lowest class id; void (255)
does not vote (a block is void only when all of it is void). Block mode keeps each
class's area share to within one coarse cell, which is what Dice/Jaccard measure, and
is what a query downsampled by the same rule (:func:`downsample_labels`) gives; block-centre
nearest sampling would alias thin structures (a 1-px mullion at 0.25° becomes a 4-px
one or vanishes at 1°) and, for even f, no fine pixel lies at a coarse pixel's centre.
Depth is stored at level 0 only.

Metadata is written as whole ``zarr.json`` objects (atomic on LocalStore): first with
status "initializing" (the build's fingerprint only), then "building" (everything but the
completion fields) once the arrays and positions exist, then "complete".
"""

from __future__ import annotations

import functools
import hashlib
import os
import time
import zlib
from pathlib import Path

import numpy as np

from ..classes import VOID, ClassSet
from ..errors import DatabaseError  # defined there, re-exported here

FORMAT = "semvps.panorama-db"
FORMAT_VERSION = 1
ATTRS_KEY = "semvps"

STATUS_INITIALIZING = "initializing"
STATUS_BUILDING = "building"
STATUS_COMPLETE = "complete"

CHECKSUM_ALGORITHM = "crc32"
CHECKSUM_FILL = -1

#: Zstd level for labels (measured on 0.25° street panoramas: level 9 ~16 kB/position at
#: ~7 ms to encode, level 3 ~24 kB at ~1 ms; a panorama takes ~140 ms to ray-cast).
LABELS_ZSTD_LEVEL = 9
#: Blosc-zstd with byte shuffle for float16 depth (~20 % smaller than plain zstd).
DEPTH_BLOSC = {"cname": "zstd", "clevel": 5, "shuffle": "shuffle"}


def labels_codecs(level: int = LABELS_ZSTD_LEVEL):
    from zarr.codecs import ZstdCodec

    return (ZstdCodec(level=level),)


def depth_codecs():
    from zarr.codecs import BloscCodec

    return (BloscCodec(typesize=2, **DEPTH_BLOSC),)


def compression_json(labels_level: int = LABELS_ZSTD_LEVEL) -> dict:
    return {"labels": {"codec": "zstd", "level": labels_level}, "depth": {"codec": "blosc", **DEPTH_BLOSC}, "other": "zarr default (zstd)"}


# -- pyramid --------------------------------------------------------------------------------


def pano_shape(res_deg: float) -> tuple[int, int]:
    """(H, W) of an equirectangular panorama at ``res_deg`` per pixel; 180 / res must be an integer."""
    if not (isinstance(res_deg, (int, float)) and np.isfinite(res_deg) and res_deg > 0):
        raise DatabaseError(f"pano_res_deg must be a positive number of degrees, got {res_deg!r}")
    h = 180.0 / res_deg
    hi = int(round(h))
    if hi < 2 or abs(h - hi) > 1e-6:
        raise DatabaseError(f"pano_res_deg = {res_deg}: 180° must be a whole number (>= 2) of pixels (e.g. 0.25, 0.5, 1, 2)")
    return hi, 2 * hi


def pyramid(pano_res_deg: float, levels_deg) -> list[dict]:
    """Level table: level 0 at pano_res_deg, then each of levels_deg (ascending) as an integer factor."""
    h0, w0 = pano_shape(pano_res_deg)
    out = [{"level": 0, "res_deg": float(pano_res_deg), "height_px": h0, "width_px": w0, "factor": 1, "rule": "rendered"}]
    try:
        lv = [float(v) for v in (levels_deg or ())]
    except (TypeError, ValueError):
        raise DatabaseError(f"levels_deg: expected numbers of degrees, got {levels_deg!r}") from None
    if len(set(lv)) != len(lv):
        raise DatabaseError(f"levels_deg {lv}: repeated level")
    for k, deg in enumerate(sorted(lv), start=1):
        f = deg / pano_res_deg
        fi = int(round(f))
        if not np.isfinite(f) or fi < 2 or abs(f - fi) > 1e-6:
            raise DatabaseError(f"levels_deg: {deg}° is not a whole multiple (>= 2) of pano_res_deg {pano_res_deg}°")
        if h0 % fi or w0 % fi:
            raise DatabaseError(f"levels_deg: {deg}° gives a factor {fi} that does not divide the {w0}x{h0} panorama")
        out.append({"level": k, "res_deg": deg, "height_px": h0 // fi, "width_px": w0 // fi, "factor": fi, "rule": "block-mode"})
    return out


@functools.lru_cache(maxsize=16)
def _block_ids(h: int, w: int, f: int) -> np.ndarray:
    """(H*W,) int32 index of the f x f block each pixel of an (H, W) image falls in (raster order of blocks)."""
    r = (np.arange(h) // f)[:, None] * (w // f)
    c = (np.arange(w) // f)[None, :]
    b = (r + c).astype(np.int32).ravel()
    b.setflags(write=False)
    return b


def _block_counts(lab2d: np.ndarray, f: int, vals: np.ndarray) -> np.ndarray:
    """(H/f, W/f, K) pixel count of each value of ``vals`` (sorted) in each block."""
    h, w = lab2d.shape
    k = len(vals)
    lut = np.zeros(256, np.int32)
    lut[vals] = np.arange(k, dtype=np.int32)
    idx = _block_ids(h, w, f) * np.int32(k) + np.take(lut, lab2d.ravel())
    return np.bincount(idx, minlength=(h // f) * (w // f) * k).reshape(h // f, w // f, k)


def _mode_of_counts(counts: np.ndarray, vals: np.ndarray) -> np.ndarray:
    """Most frequent value per block; ties to the lowest value; VOID only where nothing else."""
    has_void = bool(len(vals)) and vals[-1] == VOID
    if has_void:
        counts, vals = counts[..., :-1], vals[:-1]
    if not len(vals):
        return np.full(counts.shape[:-1], VOID, np.uint8)
    out = vals[np.argmax(counts, axis=-1)].astype(np.uint8)  # argmax: first of the tied = lowest id
    if has_void:  # only a block of nothing but void has no vote
        out[counts.max(axis=-1) == 0] = VOID
    return out


def downsample_pyramid(labels: np.ndarray, factors) -> list[np.ndarray]:
    """Block mode of (..., H, W) uint8 labels at each factor, every one exact with respect to the
    full-resolution labels (counts at a factor that divides the next are summed, not re-voted)."""
    lab = np.asarray(labels, dtype=np.uint8)
    *lead, h, w = lab.shape
    fs = [int(f) for f in factors]
    for f in fs:
        if f < 1 or h % f or w % f:
            raise ValueError(f"downsample_labels: factor {f} must divide the image size {w}x{h}")
    flat = lab.reshape(-1, h, w)
    outs = [np.empty((len(flat), h // f, w // f), np.uint8) for f in fs]
    for n in range(len(flat)):
        top = int(flat[n].max()) if flat[n].size else 0
        if top < 64:  # class ids 0..top (absent ones only add empty bins)
            vals = np.arange(top + 1, dtype=np.uint8)
        else:
            vals = np.flatnonzero(np.bincount(flat[n].ravel(), minlength=256)).astype(np.uint8)
        base_f, base = None, None
        for k, f in enumerate(fs):
            if f == 1:
                outs[k][n] = flat[n]
                continue
            if base_f is not None and f % base_f == 0:
                g = f // base_f
                hb, wb, kk = base.shape
                cnt = base.reshape(hb // g, g, wb // g, g, kk).sum(axis=(1, 3))
            else:
                cnt = _block_counts(flat[n], f, vals)
            base_f, base = f, cnt
            outs[k][n] = _mode_of_counts(cnt, vals)
    return [o.reshape(*lead, h // f, w // f) for o, f in zip(outs, fs)]


def downsample_labels(labels: np.ndarray, factor: int) -> np.ndarray:
    """Block mode over ``factor`` x ``factor`` blocks of (..., H, W) uint8 labels (see the module doc).

    Ties go to the lowest class id; VOID (255) only where a whole block is void.
    """
    return downsample_pyramid(labels, [factor])[0]


# -- checksums and hashes ---------------------------------------------------------------------


def crc32_rows(a: np.ndarray) -> np.ndarray:
    """CRC-32 of each leading-axis slice's raw C-order bytes, as int64."""
    a = np.ascontiguousarray(a)
    return np.array([zlib.crc32(a[i].tobytes()) for i in range(len(a))], dtype=np.int64)


def sha256_file(path: Path, bufsize: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(bufsize)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def expand_model_files(model_files) -> list[Path]:
    """Files named, with folders expanded to their files (sorted, not recursive)."""
    out: list[Path] = []
    for p in model_files or ():
        p = Path(p)
        if p.is_dir():
            out.extend(sorted(q for q in p.iterdir() if q.is_file()))
        else:
            out.append(p)
    return out


def model_file_records(model_files) -> list[dict]:
    recs = []
    for p in expand_model_files(model_files):
        if not p.is_file():
            raise DatabaseError(f"model file {p} not found (model_files are hashed into the DB's metadata)")
        recs.append({"name": p.name, "path": str(p.resolve()), "bytes": p.stat().st_size, "sha256": sha256_file(p)})
    return recs


def scene_sha256(scene) -> str:
    """Content hash of everything in a Scene that changes a rendering or a position."""
    h = hashlib.sha256()
    for a in (scene.vertices_m, scene.faces, scene.face_class, scene.origin_m):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr((scene.crs, scene.class_set.name, scene.class_set.names)).encode())
    if scene.face_uv is not None and scene.label_textures:
        h.update(np.ascontiguousarray(scene.face_uv).tobytes())
        h.update(np.ascontiguousarray(scene.face_texture).tobytes())
        for t in scene.label_textures:
            h.update(repr(t.shape).encode())
            h.update(np.ascontiguousarray(t).tobytes())
    return h.hexdigest()


def class_set_json(cs: ClassSet) -> dict:
    return {"name": cs.name, "names": list(cs.names), "colors_rgb": [list(c) for c in cs.colors_rgb]}


def class_set_from_json(d: dict) -> ClassSet:
    from ..classes import CLASS_SETS

    cs = ClassSet(d["name"], tuple(d["names"]), tuple(tuple(int(v) for v in c) for c in d["colors_rgb"]))
    known = CLASS_SETS.get(cs.name)
    return known if known == cs else cs


# -- files ------------------------------------------------------------------------------------


def utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def dir_bytes(path: Path) -> int:
    total = 0
    for root, _, files in os.walk(path):
        for f in files:
            try:
                total += os.stat(os.path.join(root, f)).st_size
            except OSError:
                pass
    return total


def remove_partials(path: Path) -> int:
    """Delete leftover ``*.partial`` files of interrupted atomic writes (zarr's LocalStore)."""
    n = 0
    for root, _, files in os.walk(path):
        for f in files:
            if f.endswith(".partial"):
                try:
                    os.unlink(os.path.join(root, f))
                    n += 1
                except OSError:
                    pass
    return n


def read_root_attrs(path: Path) -> dict | None:
    """The semvps metadata of a store at ``path``, or None if it is not (yet) a semvps DB."""
    import json

    zj = Path(path) / "zarr.json"
    try:
        d = json.loads(zj.read_text())
    except (OSError, ValueError):
        return None
    meta = (d.get("attributes") or {}).get(ATTRS_KEY)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        return None
    return meta


def chunk_file(path: Path, array_key: str, array, chunk_coords: tuple[int, ...]) -> Path:
    """Where a chunk of a local store's array lives on disk."""
    return Path(path) / array_key / array.metadata.encode_chunk_key(chunk_coords)
