"""Load real city models into a labelled :class:`~semvps.citymodel.scene.Scene`.

``load_model(paths, crs=None, lod=None, rules=None, bbox_m=None) -> LoadedModel(scene, report)``

Formats, by extension and then by content:

- CityJSON 1.0 / 1.1 / 2.0 (``.json``, ``.city.json``) and CityJSON Lines (``.jsonl``):
  :mod:`.cityjson`;
- CityGML 1.0 / 2.0 (``.gml``, ``.xml``): :mod:`.citygml`;
- OBJ (+MTL), glTF / GLB, PLY through trimesh: :mod:`.mesh`;
- VRML97 (``.wrl``, ``.wrz``, gzip or plain): :mod:`.vrml`;
- a folder: every model file in it (not recursive), concatenated as tiles into one Scene
  with a common origin and CRS.

Every reader collects polygons (rings of vertices in the model CRS, with their semantic
type, material, texture and UVs) into a :class:`PolygonSoup`; the shared back end here
validates them, triangulates them (Newell normal -> best-fit plane -> mapbox_earcut with
holes -> back to 3D), labels them (:mod:`.labels`) and builds the Scene in a local frame
around a rounded origin near the model's centre (``floor(centre / 100 m) * 100 m`` in x
and y, 0 in z unless the model lies more than 1 km from height 0), so that float32 copies
of the geometry stay exact to well under a millimetre.

**Ground.** A model without any terrain-like object (relief, land use, roads, water) gets
a ground surface: a TIN through the buildings' base points (so it follows a sloping site),
reaching ``[geometry] ground_margin_m`` (1 km) beyond the model's bounding box, labelled
``others`` (object id -1); with fewer than 3 objects, a flat quad at the lowest vertex. Rays below the horizon must hit something: without it, a
camera between buildings would see "sky" on the street. ``[geometry] add_ground`` in the
rules ("auto", "always", "never") controls it; the report says when it was added.

Bad input never raises anything but :class:`ModelError` (a ``ValueError``) naming the file
and the field; damage that leaves the rest readable (a polygon with NaN vertices or
indices out of range, a missing texture) is skipped and counted in the report's warnings,
which name the file and the object.
"""

from __future__ import annotations

import math
import os
import re
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .scene import Scene

__all__ = ["ModelError", "ModelReport", "LoadedModel", "PolygonSoup", "load_model", "triangulate_polygon", "resolve_crs"]


class ModelError(ValueError):
    """A city model (or an argument for it) that cannot be used; the message names the file and field."""


# -- warnings ---------------------------------------------------------------------------------

_MAX_WARNINGS_PER_KIND = 20


def read_model_bytes(path: Path) -> bytes:
    """A model file's bytes, gunzipped when gzip-compressed; ModelError naming the file otherwise."""
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise ModelError(f"{path}: cannot be read: {e}") from None
    if raw[:2] == b"\x1f\x8b":
        import gzip

        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError) as e:
            raise ModelError(f"{path}: broken gzip data: {e}") from None
    return raw


class Warnings:
    """Warnings by kind: every one counted, the first few of each kind kept as text."""

    def __init__(self) -> None:
        self.counts: Counter = Counter()
        self.messages: list[str] = []

    def add(self, kind: str, message: str, count: int = 1) -> None:
        self.counts[kind] += count
        if self.counts[kind] - count < _MAX_WARNINGS_PER_KIND:
            self.messages.append(message)

    def merge(self, other: "Warnings") -> None:
        for k, n in other.counts.items():
            self.counts[k] += n
        self.messages.extend(other.messages)

    def lines(self) -> list[str]:
        out = list(self.messages)
        for k, n in sorted(self.counts.items()):
            if n > _MAX_WARNINGS_PER_KIND:
                out.append(f"... {n - _MAX_WARNINGS_PER_KIND} more warnings of kind {k!r} ({n} in all)")
        return out


# -- CRS ---------------------------------------------------------------------------------------

_EPSG_RX = re.compile(r"EPSG[:/]+(?:[\d.]+[:/]+)?(\d+)", re.IGNORECASE)
# German AdV CRS names (urn:adv:crs:ETRS89_UTM32*DE_DHHN2016_NH, ...), common in CityGML
_ADV = {"ETRS89_UTM32": 25832, "ETRS89_UTM33": 25833, "DE_DHDN_3GK2": 31466, "DE_DHDN_3GK3": 31467, "DE_DHDN_3GK4": 31468, "DE_DHDN_3GK5": 31469}


def resolve_crs(value: str, where: str) -> str:
    """A CRS as found in a file or given by a user -> its horizontal part as ``"EPSG:n"``.

    Takes ``urn:ogc:def:crs:EPSG::7415``, ``urn:ogc:def:crs,crs:EPSG::25832,crs:EPSG::5783``,
    ``https://www.opengis.net/def/crs/EPSG/0/2056``, ``EPSG:31467``, AdV names, WKT, ...
    Compound CRSs give their horizontal component. Raises ModelError (naming ``where``) for
    an unknown or geographic CRS.
    """
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    s = str(value).strip()
    if not s:
        raise ModelError(f"{where}: empty CRS")
    candidates: list = []
    codes = _EPSG_RX.findall(s)
    if codes:
        candidates = [int(c) for c in codes]
    else:
        for k, code in _ADV.items():
            if k in s.upper():
                candidates = [code]
                break
    crs_objs = []
    if candidates:
        for c in candidates:
            try:
                crs_objs.append(CRS.from_epsg(c))
            except (CRSError, OverflowError, ValueError, TypeError):
                raise ModelError(f"{where}: unknown CRS EPSG:{c} (in {s!r})") from None
    else:
        try:
            crs_objs = [CRS.from_user_input(s)]
        except (CRSError, OverflowError, ValueError, TypeError) as e:
            raise ModelError(f"{where}: unknown CRS {s!r}: {e}") from None
    for c in crs_objs:
        if c.is_compound and c.sub_crs_list:
            c = c.sub_crs_list[0]
        if c.is_vertical:
            continue
        if c.is_geographic:
            raise ModelError(f"{where}: CRS {s!r} is geographic (degrees); city models need a projected CRS in metres")
        epsg = c.to_epsg()
        return f"EPSG:{epsg}" if epsg else c.to_wkt()
    raise ModelError(f"{where}: CRS {s!r} has no horizontal part")


# -- polygon soup ----------------------------------------------------------------------------

_MAX_ABS_COORD = 1e9  # metres; anything beyond is damage


class PolygonSoup:
    """Polygons of one file, before triangulation and labelling.

    Vertices are stored in blocks (model CRS, float64); a polygon is a list of rings
    (outer first, then holes), each a list of global vertex indices, optionally with UV
    indices. Per polygon: the (root) object it belongs to, the type of its owning city
    object, its semantic type and semantic surface entity, material, texture and names.
    """

    def __init__(self, path: str | Path, fmt: str) -> None:
        self.path = Path(path)
        self.fmt = fmt
        self.crs_declared: str | None = None
        self.crs_field = ""
        self.warnings = Warnings()
        self.degenerate = 0
        self.lods: Counter = Counter()  # lod -> number of city objects using it
        self.version = ""
        self._vblocks: list[np.ndarray] = []
        self.n_vertices = 0
        self._uvblocks: list[np.ndarray] = []
        self.n_uv = 0
        self._blocks: list[dict[str, np.ndarray]] = []
        self._reset_lists()
        self._interned: dict[str, dict] = {"obj": {}, "type": {}, "sem": {}, "mat": {}, "tex": {}, "names": {}}
        self.objects: list[str] = []
        self.object_types: list[str] = []
        self.types: list[str] = []
        self.semantics: list[str] = []
        self.materials: list[str | None] = []
        self.textures: list[str] = []  # absolute or as given
        self.texture_missing: list[bool] = []
        self.name_sets: list[tuple[str, ...]] = []
        self._entities = 0

    def _reset_lists(self) -> None:
        self._rv: list[int] = []
        self._ruv: list[int] = []
        self._rl: list[int] = []
        self._pn: list[int] = []
        self._po: list[int] = []
        self._pt: list[int] = []
        self._ps: list[int] = []
        self._pe: list[int] = []
        self._pm: list[int] = []
        self._px: list[int] = []
        self._pg: list[int] = []

    # -- interning ------------------------------------------------------------------
    def object(self, oid: str, otype: str) -> int:
        d = self._interned["obj"]
        i = d.get(oid)
        if i is None:
            i = d[oid] = len(self.objects)
            self.objects.append(oid)
            self.object_types.append(otype)
        return i

    def _intern(self, kind: str, value, store: list) -> int:
        d = self._interned[kind]
        i = d.get(value)
        if i is None:
            i = d[value] = len(store)
            store.append(value)
        return i

    def type_id(self, t: str) -> int:
        return self._intern("type", t, self.types)

    def semantic_id(self, t: str | None) -> int:
        return -1 if not t else self._intern("sem", t, self.semantics)

    def material_id(self, name: str | None) -> int:
        return self._intern("mat", name, self.materials)

    def names_id(self, names: tuple[str, ...]) -> int:
        names = tuple(n for n in names if n)
        return -1 if not names else self._intern("names", names, self.name_sets)

    def texture_id(self, ref: str, base_dir: Path | None = None, obj: str = "") -> int:
        """Intern a texture image reference (relative to ``base_dir``); a missing file is
        counted (once) as a warning naming the file and the first object that uses it."""
        key = str(ref)
        d = self._interned["tex"]
        i = d.get(key)
        if i is None:
            p = Path(ref)
            if base_dir is not None and not p.is_absolute():
                p = base_dir / p
            i = d[key] = len(self.textures)
            self.textures.append(str(p))
            missing = not p.is_file()
            self.texture_missing.append(missing)
            if missing:
                self.warnings.add("missing-texture", f"{self.path}: " + (f"object {obj!r}: " if obj else "") + f"texture {ref!r} not found ({p})")
        return i

    def new_entity(self) -> int:
        self._entities += 1
        return self._entities - 1

    # -- geometry -------------------------------------------------------------------
    def add_vertices(self, v: np.ndarray) -> int:
        v = np.asarray(v, dtype=np.float64).reshape(-1, 3)
        base = self.n_vertices
        self._vblocks.append(v)
        self.n_vertices += len(v)
        return base

    def add_uvs(self, uv: np.ndarray) -> int:
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        base = self.n_uv
        self._uvblocks.append(uv)
        self.n_uv += len(uv)
        return base

    def add_polygon(self, rings, obj: int, otype: int, sem: int = -1, mat: int = -1, tex: int = -1,
                    uv_rings=None, names: int = -1, entity: int = -1) -> bool:
        """Add one polygon (rings of global vertex indices, outer first). Rings of fewer than
        3 vertices are dropped (a polygon whose outer ring is one counts as degenerate).
        UV rings, when given, must match the rings' lengths; otherwise they are ignored."""
        if not rings or len(rings[0]) < 3:
            self.degenerate += 1
            return False
        if uv_rings is not None and (len(uv_rings) != len(rings) or any(len(a) != len(b) for a, b in zip(rings, uv_rings))):
            uv_rings = None
        n = 0
        for k, r in enumerate(rings):
            if len(r) < 3:
                continue
            self._rv.extend(r)
            self._rl.append(len(r))
            if uv_rings is None:
                self._ruv.extend([-1] * len(r))
            else:
                self._ruv.extend(uv_rings[k])
            n += 1
        self._pn.append(n)
        self._po.append(obj)
        self._pt.append(otype)
        self._ps.append(sem)
        self._pe.append(entity)
        self._pm.append(mat)
        self._px.append(tex)
        self._pg.append(names)
        return True

    def add_block(self, rv, ruv, rl, pn, po, pt, ps, pe, pm, px, pg) -> None:
        """Bulk add polygons given as arrays (global vertex / UV indices flat per ring vertex,
        ring lengths, rings per polygon, per-polygon attributes). Rings of fewer than 3
        vertices are dropped; a polygon whose outer ring is one counts as degenerate."""
        rv, ruv, rl, pn = (np.asarray(x, dtype=np.int64) for x in (rv, ruv, rl, pn))
        attrs = [np.asarray(x, dtype=np.int64) for x in (po, pt, ps, pe, pm, px, pg)]
        if not len(pn):
            return
        short = rl < 3
        if short.any():
            ring_poly = np.repeat(np.arange(len(pn)), pn)
            first = np.concatenate([[0], np.cumsum(pn)[:-1]])
            outer_short = short[first]
            self.degenerate += int(outer_short.sum())
            drop_ring = short | outer_short[ring_poly]
            vkeep = np.repeat(~drop_ring, rl)
            rv, ruv = rv[vkeep], ruv[vkeep]
            pn = np.bincount(ring_poly[~drop_ring], minlength=len(pn))
            rl = rl[~drop_ring]
            keep = pn > 0
            pn = pn[keep]
            attrs = [a[keep] for a in attrs]
        self._flush()
        self._blocks.append(dict(zip(("rv", "ruv", "rl", "pn", "po", "pt", "ps", "pe", "pm", "px", "pg"), [rv, ruv, rl, pn, *attrs])))

    def add_faces(self, vidx: np.ndarray, ring_len: np.ndarray, obj, otype, sem=-1, mat=-1, tex=-1,
                  uvidx: np.ndarray | None = None, names=-1, entity=-1) -> None:
        """Bulk add single-ring polygons: ``vidx`` flat global vertex indices, ``ring_len``
        per polygon; per-polygon attributes are scalars or arrays."""
        ring_len = np.asarray(ring_len, dtype=np.int64)
        vidx = np.asarray(vidx, dtype=np.int64)
        if not len(ring_len):
            return
        if int(ring_len.sum()) != len(vidx):
            raise ModelError(f"{self.path}: internal: face lengths do not add up")
        keep = ring_len >= 3
        if not keep.all():
            self.degenerate += int((~keep).sum())
            vkeep = np.repeat(keep, ring_len)
            vidx = vidx[vkeep]
            if uvidx is not None:
                uvidx = np.asarray(uvidx)[vkeep]
        np_ = int(keep.sum())

        def arr(x):
            a = np.asarray(x, dtype=np.int64)
            return np.full(np_, int(a), np.int64) if a.ndim == 0 else a[keep]

        self._flush()
        self._blocks.append({
            "rv": vidx, "ruv": np.full(len(vidx), -1, np.int64) if uvidx is None else np.asarray(uvidx, np.int64),
            "rl": ring_len[keep], "pn": np.ones(np_, np.int64), "po": arr(obj), "pt": arr(otype), "ps": arr(sem),
            "pe": arr(entity), "pm": arr(mat), "px": arr(tex), "pg": arr(names),
        })

    def _flush(self) -> None:
        if not self._pn:
            return
        self._blocks.append({k: np.asarray(getattr(self, "_" + k), dtype=np.int64) for k in ("rv", "ruv", "rl", "pn", "po", "pt", "ps", "pe", "pm", "px", "pg")})
        self._reset_lists()

    @property
    def n_polygons(self) -> int:
        return len(self._pn) + sum(len(b["pn"]) for b in self._blocks)

    def pack(self) -> "_Packed":
        self._flush()
        keys = ("rv", "ruv", "rl", "pn", "po", "pt", "ps", "pe", "pm", "px", "pg")
        cat = {k: (np.concatenate([b[k] for b in self._blocks]) if self._blocks else np.zeros(0, np.int64)) for k in keys}
        V = np.concatenate(self._vblocks) if self._vblocks else np.zeros((0, 3))
        UV = np.concatenate(self._uvblocks) if self._uvblocks else np.zeros((0, 2))
        return _Packed(self, V, UV, **cat)


@dataclass
class _Packed:
    soup: PolygonSoup
    V: np.ndarray
    UV: np.ndarray
    rv: np.ndarray
    ruv: np.ndarray
    rl: np.ndarray
    pn: np.ndarray
    po: np.ndarray
    pt: np.ndarray
    ps: np.ndarray
    pe: np.ndarray
    pm: np.ndarray
    px: np.ndarray
    pg: np.ndarray

    @property
    def n_polygons(self) -> int:
        return len(self.pn)

    def poly_vstart(self) -> tuple[np.ndarray, np.ndarray]:
        ring_start = np.concatenate([[0], np.cumsum(self.rl)])
        poly_rstart = np.concatenate([[0], np.cumsum(self.pn)])
        return ring_start[poly_rstart[:-1]], ring_start[poly_rstart[1:]] - ring_start[poly_rstart[:-1]]

    def select(self, keep: np.ndarray) -> "_Packed":
        """Polygons where ``keep`` is True (vertex blocks unchanged)."""
        if keep.all():
            return self
        vstart, vcount = self.poly_vstart()
        vmask = np.repeat(keep, vcount)
        rmask = np.repeat(keep, self.pn)
        return _Packed(self.soup, self.V, self.UV, self.rv[vmask], self.ruv[vmask], self.rl[rmask], self.pn[keep],
                       self.po[keep], self.pt[keep], self.ps[keep], self.pe[keep], self.pm[keep], self.px[keep], self.pg[keep])

    def validate(self) -> "_Packed":
        """Drop polygons with vertex or UV indices out of range or non-finite / absurd
        coordinates, with a warning naming the file and object."""
        if not self.n_polygons:
            return self
        soup = self.soup
        n = len(self.V)
        vstart, vcount = self.poly_vstart()
        bad_idx = (self.rv < 0) | (self.rv >= n)
        safe = np.where(bad_idx, 0, self.rv)
        if n:
            vbad = ~np.all(np.isfinite(self.V), axis=1) | np.any(np.abs(np.nan_to_num(self.V)) > _MAX_ABS_COORD, axis=1)
            bad_val = vbad[safe] & ~bad_idx
        else:
            bad_val = np.zeros(len(self.rv), bool)
        poly_bad_idx = np.logical_or.reduceat(bad_idx, vstart) if len(self.rv) else np.zeros(0, bool)
        poly_bad_val = np.logical_or.reduceat(bad_val, vstart) if len(self.rv) else np.zeros(0, bool)
        # UV indices out of range: drop the UVs, keep the polygon
        uv_bad = (self.ruv >= len(self.UV)) | (self.ruv < -1)
        if len(self.UV):
            uvnf = ~np.all(np.isfinite(self.UV), axis=1) | np.any(np.abs(np.nan_to_num(self.UV)) > 1e6, axis=1)
            uv_bad |= (self.ruv >= 0) & uvnf[np.clip(self.ruv, 0, len(self.UV) - 1)]
        if uv_bad.any():
            puv = np.logical_or.reduceat(uv_bad, vstart)
            soup.warnings.add("bad-uv", f"{soup.path}: {int(puv.sum())} polygons have texture coordinates out of range or not finite; "
                              f"their UVs are ignored (first object {soup.objects[self.po[np.argmax(puv)]]!r})", int(puv.sum()))
            self.ruv = np.where(np.repeat(puv, vcount), -1, self.ruv)
        for mask, kind, what in ((poly_bad_idx, "index-out-of-range", f"vertex indices outside 0..{n - 1}"),
                                 (poly_bad_val & ~poly_bad_idx, "bad-vertex", "non-finite or absurd (> 1e9 m) vertex coordinates")):
            if mask.any():
                objs = Counter(self.po[mask].tolist())
                for o, c in list(objs.items())[:_MAX_WARNINGS_PER_KIND]:
                    soup.warnings.add(kind, f"{soup.path}: object {soup.objects[o]!r}: {c} polygon(s) with {what}; skipped", c)
                rest = sum(list(objs.values())[_MAX_WARNINGS_PER_KIND:])
                if rest:
                    soup.warnings.add(kind, f"{soup.path}: {rest} more polygon(s) with {what}; skipped", rest)
        return self.select(~(poly_bad_idx | poly_bad_val))

    def object_bboxes(self) -> tuple[np.ndarray, np.ndarray]:
        """(O, 3) min and max per object index (inf where an object has no polygon)."""
        no = len(self.soup.objects)
        lo = np.full((no, 3), np.inf)
        hi = np.full((no, 3), -np.inf)
        if self.n_polygons:
            vstart, vcount = self.poly_vstart()
            P = self.V[self.rv]
            pid_obj = np.repeat(self.po, vcount)
            np.minimum.at(lo, pid_obj, P)
            np.maximum.at(hi, pid_obj, P)
        return lo, hi


# -- triangulation ---------------------------------------------------------------------------

@dataclass
class _Tris:
    corners: np.ndarray  # (T, 3) positions into the packed flat ring-vertex list
    poly: np.ndarray  # (T,) polygon index
    normal: np.ndarray  # (P, 3) unit Newell normals
    degenerate: np.ndarray  # (P,) bool
    nonplanar: np.ndarray  # (P,) bool


def _triangulate_packed(P: np.ndarray, rl: np.ndarray, pn: np.ndarray, tol_m: float) -> _Tris:
    """Triangulate polygons given as flat ring vertices ``P`` (K, 3), ring lengths and rings
    per polygon: project each on the plane of its outer ring's Newell normal, earcut with
    holes, keep orientation along the normal. Zero-area or < 3-distinct-point polygons are
    flagged degenerate and give no triangles; non-planar ones are flagged and triangulated."""
    import mapbox_earcut

    npoly = len(pn)
    if npoly == 0:
        z = np.zeros(0, bool)
        return _Tris(np.zeros((0, 3), np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), z, z)
    K = len(P)
    ring_start = np.concatenate([[0], np.cumsum(rl)])
    poly_rstart = np.concatenate([[0], np.cumsum(pn)])
    vstart = ring_start[poly_rstart[:-1]]
    vcount = ring_start[poly_rstart[1:]] - vstart
    outer_len = rl[poly_rstart[:-1]]
    pid = np.repeat(np.arange(npoly), vcount)
    nxt = np.arange(1, K + 1)
    nxt[ring_start[1:] - 1] = ring_start[:-1]
    Q = P - P[vstart][pid]
    is_outer = (np.arange(K) - vstart[pid]) < outer_len[pid]
    Qn = Q[nxt]
    C = np.cross(Q, Qn) * is_outer[:, None]
    N = np.add.reduceat(C, vstart, axis=0)
    nlen = np.linalg.norm(N, axis=1)
    edge_ok = (np.linalg.norm(Qn - Q, axis=1) > 1e-7) & is_outer
    n_distinct = np.add.reduceat(edge_ok.astype(np.int64), vstart)
    degenerate = (n_distinct < 3) | (nlen < 2e-9) | ~np.isfinite(nlen)
    nrm = N / np.where(nlen > 0, nlen, 1.0)[:, None]
    nrm[degenerate] = (0.0, 0.0, 1.0)
    cen = np.add.reduceat(Q * is_outer[:, None], vstart, axis=0) / outer_len[:, None]
    dist = np.abs(np.einsum("ij,ij->i", Q - cen[pid], nrm[pid]))
    nonplanar = (np.maximum.reduceat(dist, vstart) > tol_m) & ~degenerate
    # plane basis: u = e x n / |e x n| with e the axis least aligned with n, v = n x u (u x v = n)
    ax = np.argmin(np.abs(nrm), axis=1)
    e = np.eye(3)[ax]
    u = np.cross(e, nrm)
    u /= np.linalg.norm(u, axis=1)[:, None]
    v = np.cross(nrm, u)
    x = np.einsum("ij,ij->i", Q, u[pid])
    y = np.einsum("ij,ij->i", Q, v[pid])
    xy = np.stack([x, y], axis=1)

    tris: list[np.ndarray] = []
    owners: list[np.ndarray] = []
    good = ~degenerate
    single = pn == 1
    # fast paths: triangles, convex quads
    t3 = good & single & (vcount == 3)
    if t3.any():
        s = vstart[t3]
        tris.append(np.stack([s, s + 1, s + 2], axis=1))
        owners.append(np.nonzero(t3)[0])
    q4 = good & single & (vcount == 4)
    if q4.any():
        idx = np.nonzero(q4)[0]
        s = vstart[idx]
        c = xy[s[:, None] + np.arange(4)]  # (n, 4, 2)
        d1 = np.roll(c, -1, axis=1) - c
        d2 = np.roll(d1, -1, axis=1)
        cr = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
        convex = np.all(cr > 0, axis=1) | np.all(cr < 0, axis=1)
        s = s[convex]
        tris.append(np.concatenate([np.stack([s, s + 1, s + 2], 1), np.stack([s, s + 2, s + 3], 1)]))
        owners.append(np.concatenate([idx[convex], idx[convex]]))
        q4[idx[~convex]] = False
    rest = np.nonzero(good & ~t3 & ~q4)[0]
    if len(rest):
        ring_end_local = (ring_start[1:] - vstart[np.repeat(np.arange(npoly), pn)]).astype(np.uint32)
        earcut = mapbox_earcut.triangulate_float64
        out, own = [], []
        for p in rest.tolist():
            s = int(vstart[p])
            r0, r1 = int(poly_rstart[p]), int(poly_rstart[p + 1])
            t = earcut(xy[s:s + int(vcount[p])], ring_end_local[r0:r1])
            if len(t):
                out.append(t.astype(np.int64) + s)
                own.append(np.full(len(t) // 3, p, np.int64))
        if out:
            tris.append(np.concatenate(out).reshape(-1, 3))
            owners.append(np.concatenate(own))
    if tris:
        T = np.concatenate(tris).astype(np.int64)
        own = np.concatenate(owners).astype(np.int64)
    else:
        T, own = np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    # orientation along the polygon normal; drop zero-area slivers
    a = xy[T[:, 0]]
    b = xy[T[:, 1]]
    c = xy[T[:, 2]]
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    flip = area2 < 0
    T[flip] = T[flip][:, [0, 2, 1]]
    keep = np.abs(area2) > 1e-12
    T, own = T[keep], own[keep]
    # polygons that gave no triangle at all (e.g. all collinear after projection) are degenerate
    has = np.zeros(npoly, bool)
    has[own] = True
    degenerate |= good & ~has
    order = np.argsort(own, kind="stable")
    return _Tris(T[order], own[order], nrm, degenerate, nonplanar)


def triangulate_polygon(rings, tol_m: float = 0.05) -> tuple[np.ndarray, np.ndarray, dict]:
    """Triangulate one 3D polygon with holes: ``rings`` = [outer, hole, ...], each (n, 3).

    Returns ``(vertices (n, 3), triangles (t, 3) indices into them, info)`` where info has
    ``normal``, ``degenerate`` and ``nonplanar``. Triangles are oriented along the outer
    ring's Newell normal.
    """
    rings = [np.asarray(r, dtype=np.float64).reshape(-1, 3) for r in rings]
    rings = [r[:-1] if len(r) > 3 and np.array_equal(r[0], r[-1]) else r for r in rings]
    rings = [r for i, r in enumerate(rings) if len(r) >= 3 or i == 0]
    P = np.concatenate(rings) if rings else np.zeros((0, 3))
    if not rings or len(rings[0]) < 3:
        return P, np.zeros((0, 3), np.int64), {"normal": np.array([0.0, 0.0, 1.0]), "degenerate": True, "nonplanar": False}
    t = _triangulate_packed(P, np.array([len(r) for r in rings]), np.array([len(rings)]), tol_m)
    return P, t.corners, {"normal": t.normal[0], "degenerate": bool(t.degenerate[0]), "nonplanar": bool(t.nonplanar[0])}


# -- report --------------------------------------------------------------------------------

@dataclass
class ModelReport:
    """What a load found. ``to_dict()`` gives plain JSON-able types."""

    files: list[str] = field(default_factory=list)
    formats: list[str] = field(default_factory=list)
    objects: int = 0  # city objects (roots: buildings, trees, ...) with triangles
    object_types: dict[str, int] = field(default_factory=dict)
    object_ids: list[str] = field(default_factory=list)  # face_object id -> object name ("file:id" for tiles)
    polygons: int = 0  # surfaces read (after LoD choice and bbox filter)
    triangles: int = 0  # triangles of the model (the added ground not included)
    crs: str | None = None  # horizontal CRS of the scene
    crs_declared: list[str | None] = field(default_factory=list)  # per file, as written
    origin_m: list[float] = field(default_factory=list)
    bbox_model: list[float] | None = None  # [xmin, ymin, zmin, xmax, ymax, zmax] in the model CRS
    bbox_wgs84: list[float] | None = None  # [lat_min, lon_min, lat_max, lon_max]
    centre_wgs84: list[float] | None = None  # [lat, lon] of the bbox centre
    lods: dict[str, int] = field(default_factory=dict)  # LoD -> objects using it
    area_per_class_m2: dict[str, float] = field(default_factory=dict)  # model only (no added ground)
    surfaces_per_rule: dict[str, int] = field(default_factory=dict)
    semantic_surfaces: dict[str, int] = field(default_factory=dict)  # semantic surfaces by type
    unlabelled_surfaces: int = 0  # surfaces that got the default class
    skipped_surfaces: int = 0  # surfaces dropped by a "skip" rule (ClosureSurface, ...)
    label_textures: list[str] = field(default_factory=list)
    missing_textures: list[str] = field(default_factory=list)
    degenerate_polygons: int = 0
    nonplanar_polygons: int = 0
    invalid_polygons: int = 0  # NaN vertices, indices out of range, malformed geometry
    ground_added: bool = False
    rules: str = ""
    warning_counts: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("object_ids")
        d["n_object_ids"] = len(self.object_ids)
        return d


@dataclass
class LoadedModel:
    scene: Scene
    report: ModelReport


# -- dispatch --------------------------------------------------------------------------------

_EXT = {
    ".json": "cityjson", ".cityjson": "cityjson", ".jsonl": "cityjson",
    ".gml": "citygml", ".xml": "citygml", ".citygml": "citygml",
    ".obj": "mesh", ".gltf": "mesh", ".glb": "mesh", ".ply": "mesh",
    ".wrl": "vrml", ".wrz": "vrml", ".vrml": "vrml",
}


def _sniff(path: Path) -> str | None:
    try:
        with open(path, "rb") as f:
            head = f.read(512)
    except OSError as e:
        raise ModelError(f"{path}: cannot be read: {e}") from None
    if head[:2] == b"\x1f\x8b":
        name = path.name.lower()
        if name.endswith((".wrl.gz", ".wrz")) or ".wrl" in name:
            return "vrml"
        import gzip

        try:
            head = gzip.open(path).read(512)
        except (OSError, EOFError):
            return None
    s = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    if s.startswith(b"#VRML"):
        return "vrml"
    if s.startswith(b"{"):
        return "cityjson"
    if s.startswith(b"<"):
        return "citygml"
    if s.startswith((b"ply", b"glTF")):
        return "mesh"
    return None


def _kind(path: Path) -> str | None:
    name = path.name.lower()
    if name.endswith(".gz"):
        name = name[:-3]
    k = _EXT.get(os.path.splitext(name)[1])
    return k


def _expand(paths) -> list[Path]:
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    try:
        items = [Path(p) for p in paths]
    except TypeError:
        raise ModelError(f"paths: expected a path or a list of paths, got {paths!r}") from None
    if not items:
        raise ModelError("paths: no file given")
    out: list[Path] = []
    for p in items:
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.is_file() and _kind(f) is not None and not f.name.startswith("."))
            if not files:
                raise ModelError(f"{p}: folder has no city model files ({', '.join(sorted(_EXT))})")
            out.extend(files)
        elif p.is_file():
            out.append(p)
        else:
            raise ModelError(f"{p}: no such file or folder")
    return out


def read_soup(path: Path, rules, lod=None) -> PolygonSoup:
    """Read one file into a PolygonSoup with the reader its extension (or content) names."""
    kind = _kind(path) or _sniff(path)
    if kind is None:
        raise ModelError(f"{path}: unknown model format (known extensions: {', '.join(sorted(_EXT))})")
    if kind == "cityjson":
        from . import cityjson as mod
    elif kind == "citygml":
        from . import citygml as mod
    elif kind == "vrml":
        from . import vrml as mod
    else:
        from . import mesh as mod
    try:
        return mod.read(path, rules=rules, lod=lod)
    except ModelError:
        raise
    except RecursionError:
        raise ModelError(f"{path}: structure nested too deeply to read") from None
    except (ValueError, TypeError, KeyError, IndexError, AttributeError, OverflowError, UnicodeError, OSError, EOFError) as e:
        raise ModelError(f"{path}: cannot be read as {kind} ({type(e).__name__}: {e})") from None


# -- building the scene ------------------------------------------------------------------------

_TERRAIN_TYPES = {"TINRelief", "ReliefFeature", "ReliefComponent", "LandUse", "Road", "Railway", "Track", "Square",
                  "TransportSquare", "TransportationComplex", "WaterBody", "Waterway", "PlantCover"}
_TERRAIN_SEMANTICS = {"TrafficArea", "AuxiliaryTrafficArea", "WaterSurface"}
_BUILDING_TYPES = {"Building", "BuildingPart", "BuildingInstallation", "BuildingConstructiveElement", "Bridge", "BridgePart",
                   "BridgeInstallation", "BridgeConstructiveElement", "Tunnel", "TunnelPart", "TunnelInstallation", "OtherConstruction"}


def _choose_origin(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    c = 0.5 * (lo + hi)
    o = np.floor(c / 100.0) * 100.0
    o[2] = 0.0 if abs(lo[2]) <= 1000.0 else math.floor(lo[2] / 100.0) * 100.0
    return o


class _LabelCache:
    def __init__(self, rules):
        self.rules = rules
        self.twins: dict[str, tuple[int, np.ndarray] | None] = {}
        self.textures: list[np.ndarray] = []
        self.paths: list[str] = []

    def twin(self, texture_path: str, warnings: Warnings, where: str) -> tuple[int, np.ndarray] | None:
        if texture_path in self.twins:
            return self.twins[texture_path]
        from .labels import read_label_texture

        res = None
        p = self.rules.label_texture_for(texture_path)
        if p is not None:
            try:
                lab, unknown = read_label_texture(p, self.rules.class_set)
            except ModelError as e:
                warnings.add("bad-label-texture", f"{where}: {e}")
            else:
                if unknown:
                    n = sum(unknown.values())
                    warnings.add("label-texture-colours", f"{where}: label texture {p}: {n} pixels of {len(unknown)} colours not in the palette (read as void)")
                res = (len(self.textures), lab)
                self.textures.append(lab)
                self.paths.append(str(p))
        self.twins[texture_path] = res
        return res


def _per_object_warnings(soup: PolygonSoup, objs: np.ndarray, kind: str, what: str, first: int = 5) -> None:
    if not len(objs):
        return
    cnt = Counter(objs.tolist())
    items = list(cnt.items())
    for o, c in items[:first]:
        soup.warnings.add(kind, f"{soup.path}: object {soup.objects[o]!r}: {c} {what}", c)
    rest = sum(c for _, c in items[first:])
    if rest:
        soup.warnings.add(kind, f"{soup.path}: {rest} more {what} in {len(items) - first} more objects", rest)


def _build(pk: _Packed, rules, origin: np.ndarray, cache: _LabelCache, report: ModelReport, obj_offset: int) -> dict | None:
    """Triangulate and label one file's polygons: arrays of its part of the Scene."""
    from .labels import RULE_LABEL_TEXTURE, SKIP, Surface

    soup = pk.soup
    vstart, vcount = pk.poly_vstart()
    P = pk.V[pk.rv]
    tr = _triangulate_packed(P, pk.rl, pk.pn, rules.planarity_tol_m)
    report.degenerate_polygons += int(tr.degenerate.sum())
    report.nonplanar_polygons += int(tr.nonplanar.sum())
    _per_object_warnings(soup, pk.po[tr.degenerate], "degenerate", "degenerate polygon(s) (zero area or < 3 distinct points); skipped")
    _per_object_warnings(soup, pk.po[tr.nonplanar], "nonplanar",
                         f"non-planar polygon(s) (> {rules.planarity_tol_m} m from their plane); triangulated on their best-fit plane")

    # inferred semantics from the normal for building surfaces without a semantic type
    inferred = np.zeros(pk.n_polygons, np.int64)
    if rules.infer_semantics_from_normal and pk.n_polygons:
        btype = np.array([t.lstrip("+") in _BUILDING_TYPES for t in soup.types] + [False], bool)
        cand = (pk.ps < 0) & btype[pk.pt]
        nz = tr.normal[:, 2]
        inferred = np.where(cand, np.where(nz >= rules.roof_min_cos, 1, np.where(nz <= -rules.roof_min_cos, 3, 2)), 0)
    inferred_names = (None, "RoofSurface", "WallSurface", "GroundSurface")

    # classify each distinct combination of attributes
    keys = np.stack([pk.pt, pk.ps, pk.pm, pk.px, pk.pg, inferred], axis=1) if pk.n_polygons else np.zeros((0, 6), np.int64)
    dims = tuple(int(x) for x in (keys.max(0) + 2)) if len(keys) else (1,) * 6
    if len(keys) and math.prod(dims) < 2**62:
        code = np.ravel_multi_index(tuple((keys + 1).T), dims)
        ucode, inv = np.unique(code, return_inverse=True)
        uniq = np.stack(np.unravel_index(ucode, dims), axis=1) - 1
    else:
        uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = np.asarray(inv).reshape(-1)
    ucls = np.empty(len(uniq), np.int64)
    ukey: list[str] = []
    for i, (t, s, m, x, g, inf) in enumerate(uniq.tolist()):
        surf = Surface(
            texture=soup.textures[x] if x >= 0 else None,
            material=soup.materials[m] if m >= 0 else None,
            names=soup.name_sets[g] if g >= 0 else (),
            semantic=soup.semantics[s] if s >= 0 else None,
            inferred=inferred_names[inf],
            object_type=soup.types[t] if t >= 0 else None,
        )
        c, k = rules.classify(surf)
        ucls[i] = c
        ukey.append(k)
    pcls = ucls[inv] if len(uniq) else np.zeros(0, np.int64)
    prule = np.asarray(ukey, dtype=object)[inv] if len(uniq) else np.zeros(0, object)

    # label textures: polygons whose texture has a twin and whose corners all have UVs
    ptex = np.full(pk.n_polygons, -1, np.int64)
    if soup.textures:
        where = str(soup.path)
        twin_of = np.full(len(soup.textures), -1, np.int64)
        for ti, tp in enumerate(soup.textures):
            if not np.any(pk.px == ti):
                continue
            tw = cache.twin(tp, soup.warnings, where)
            if tw is not None:
                twin_of[ti] = tw[0]
        has_uv = np.logical_and.reduceat(pk.ruv >= 0, vstart) if len(pk.rv) else np.zeros(0, bool)
        ptex = np.where((pk.px >= 0) & has_uv, twin_of[np.clip(pk.px, 0, None)], -1)
        ptex[pk.px < 0] = -1
    textured_poly = ptex >= 0
    prule = np.where(textured_poly, RULE_LABEL_TEXTURE, prule)

    # report counts per surface
    for k, c in Counter(prule.tolist()).items():
        report.surfaces_per_rule[k] = report.surfaces_per_rule.get(k, 0) + c
    report.unlabelled_surfaces += int(np.sum(prule == "default"))
    skipped = (pcls == SKIP) & ~textured_poly
    report.skipped_surfaces += int(skipped.sum())
    report.polygons += pk.n_polygons
    ent = pk.pe >= 0
    if ent.any():
        pairs = np.unique(np.stack([pk.pe[ent], pk.ps[ent]], 1), axis=0)
        for s, c in Counter(pairs[:, 1].tolist()).items():
            if s >= 0:
                name = soup.semantics[s]
                report.semantic_surfaces[name] = report.semantic_surfaces.get(name, 0) + c

    # triangles of kept polygons
    tkeep = ~skipped[tr.poly]
    T = tr.corners[tkeep]
    TP = tr.poly[tkeep]
    if not len(T):
        return None
    faces_g = pk.rv[T]
    used = np.zeros(len(pk.V), bool)
    used[faces_g] = True
    remap = np.cumsum(used) - 1
    out = {"verts": pk.V[used] - origin, "faces": remap[faces_g], "obj": (pk.po[TP] + obj_offset).astype(np.int32)}
    fcls = np.where(pcls[TP] == SKIP, 255, pcls[TP]).astype(np.int64)
    ftex = ptex[TP]
    out["tex"] = ftex.astype(np.int32)
    out["uv"] = None
    if (ftex >= 0).any():
        m = ftex >= 0
        face_uv = np.zeros((len(T), 3, 2), np.float64)
        face_uv[m] = pk.UV[pk.ruv[T][m]]
        # face class = the twin's class at the triangle's UV centroid (void keeps the rules' class)
        for ti in np.unique(ftex[m]).tolist():
            sel = ftex == ti
            img = cache.textures[ti]
            h, w = img.shape
            c = face_uv[sel].mean(axis=1)
            col = np.floor(np.mod(c[:, 0], 1.0) * w).astype(np.int64).clip(0, w - 1)
            row = np.floor((1.0 - np.mod(c[:, 1], 1.0)) * h).astype(np.int64).clip(0, h - 1)
            lab = img[row, col].astype(np.int64)
            fcls[sel] = np.where(lab == 255, fcls[sel], lab)
        out["uv"] = face_uv
    out["cls"] = fcls.astype(np.uint8)
    return out


def _ground_quad(lo: np.ndarray, hi: np.ndarray, margin: float, origin: np.ndarray, cls: int) -> dict:
    x0, y0, x1, y1, z = lo[0] - margin, lo[1] - margin, hi[0] + margin, hi[1] + margin, lo[2]
    v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]]) - origin
    return {"verts": v, "faces": np.array([[0, 1, 2], [0, 2, 3]]), "obj": np.full(2, -1, np.int32),
            "cls": np.full(2, cls, np.uint8), "tex": np.full(2, -1, np.int32), "uv": None}


def _ground_surface(parts: list[dict], lo: np.ndarray, hi: np.ndarray, margin: float, origin: np.ndarray, cls: int) -> dict:
    """A terrain guessed from the buildings: a Delaunay TIN through every object's base points
    (its vertices within 0.3 m of its lowest one), extended ``margin`` beyond the bbox at the
    nearest base height. On a sloping site (Zurich: 396-621 m) a flat quad at the lowest
    vertex would put most streets tens of metres above "the ground"; the TIN follows them.
    Falls back to the flat quad with fewer than 3 objects."""
    from scipy.spatial import Delaunay, QhullError, cKDTree

    pts = []
    for p in parts:
        obj, v, f = p["obj"], p["verts"], p["faces"]
        for o in np.unique(obj[obj >= 0]):
            vv = v[np.unique(f[obj == o])]
            pts.append(vv[vv[:, 2] <= vv[:, 2].min() + 0.3])
    base = np.unique(np.concatenate(pts), axis=0) if pts else np.zeros((0, 3))
    if len(pts) < 3 or len(np.unique(base[:, :2], axis=0)) < 3:
        return _ground_quad(lo, hi, margin, origin, cls)
    _, first = np.unique(np.round(base[:, :2], 3), axis=0, return_index=True)
    base = base[first]
    x0, y0, x1, y1 = lo[0] - margin - origin[0], lo[1] - margin - origin[1], hi[0] + margin - origin[0], hi[1] + margin - origin[1]
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    _, near = cKDTree(base[:, :2]).query(corners)
    v = np.concatenate([base, np.column_stack([corners, base[near, 2]])])
    try:
        tri = Delaunay(v[:, :2]).simplices
    except QhullError:
        return _ground_quad(lo, hi, margin, origin, cls)
    return {"verts": v, "faces": tri.astype(np.int64), "obj": np.full(len(tri), -1, np.int32),
            "cls": np.full(len(tri), cls, np.uint8), "tex": np.full(len(tri), -1, np.int32), "uv": None}


def _assemble(parts: list[dict], origin, crs, rules, textures: list[np.ndarray], name: str) -> Scene:
    off = 0
    faces = []
    for p in parts:
        faces.append(p["faces"] + off)
        off += len(p["verts"])
    any_uv = any(p["uv"] is not None for p in parts)
    uv = tex = None
    if any_uv:
        uv = np.concatenate([p["uv"] if p["uv"] is not None else np.zeros((len(p["faces"]), 3, 2)) for p in parts])
        tex = np.concatenate([p["tex"] for p in parts])
    return Scene(np.concatenate([p["verts"] for p in parts]), np.concatenate(faces), np.concatenate([p["cls"] for p in parts]),
                 origin, crs, rules.class_set, np.concatenate([p["obj"] for p in parts]), uv, tex,
                 list(textures) if any_uv else [], name)


def load_model(paths, crs: str | None = None, lod=None, rules=None, bbox_m=None) -> LoadedModel:
    """Read city model file(s) or a folder of tiles into one labelled Scene and a report.

    paths:  a file, a folder (every model file in it), or a list of them.
    crs:    the model CRS when the file has none, or to override it ("EPSG:7415",
            "urn:ogc:def:crs:EPSG::28992", ...; the horizontal part is used). "local" loads
            a file without CRS as a purely local scene (``Scene.crs`` None).
    lod:    LoD to read from CityJSON / CityGML (2, "2.2", ...); default: the highest each
            object has. Objects without it are left out (counted in the warnings).
    rules:  a rules TOML path, dict or MaterialRules; default the shipped rules.
    bbox_m: (xmin, ymin, xmax, ymax) or (xmin, ymin, zmin, xmax, ymax, zmax) in the model
            CRS: keep only objects whose bounding box intersects it.
    """
    from .labels import load_rules

    rules = load_rules(rules)
    files = _expand(paths)
    box = None
    if bbox_m is not None:
        try:
            b = np.asarray(bbox_m, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ModelError(f"bbox_m: expected 4 or 6 numbers, got {bbox_m!r}") from None
        if b.size == 4:
            box = (np.array([b[0], b[1], -np.inf]), np.array([b[2], b[3], np.inf]))
        elif b.size == 6:
            box = (b[:3].copy(), b[3:].copy())
        else:
            raise ModelError(f"bbox_m: expected 4 or 6 numbers, got {b.size}")
        if not (np.all(box[0] <= box[1]) and not np.any(np.isnan(b))):
            raise ModelError(f"bbox_m: min must not exceed max, got {bbox_m!r}")
    local = isinstance(crs, str) and crs.strip().lower() == "local"
    want_crs = None
    if crs is not None and not local:
        want_crs = resolve_crs(crs, "crs argument")

    report = ModelReport(rules=rules.source)
    warnings = Warnings()
    packs: list[_Packed] = []
    scene_crs: str | None = None
    for i, path in enumerate(files):
        soup = read_soup(path, rules, lod)
        report.files.append(str(path))
        report.formats.append(soup.fmt + (f" {soup.version}" if soup.version else ""))
        report.crs_declared.append(soup.crs_declared)
        if want_crs is not None:
            fcrs = want_crs
            if soup.crs_declared:
                try:
                    declared = resolve_crs(soup.crs_declared, f"{path}: {soup.crs_field}")
                except ModelError:
                    declared = None
                if declared != want_crs:
                    soup.warnings.add("crs-override", f"{path}: CRS {soup.crs_declared!r} in the file overridden by crs={crs!r}")
        elif local:
            fcrs = None
        elif soup.crs_declared:
            fcrs = resolve_crs(soup.crs_declared, f"{path}: {soup.crs_field}")
        else:
            raise ModelError(f"{path}: no CRS in the file ({soup.crs_field or 'no CRS field'}); pass crs='EPSG:...' "
                             f"(or crs='local' for a purely local scene)")
        if i == 0:
            scene_crs = fcrs
        elif fcrs != scene_crs:
            raise ModelError(f"{path}: CRS {fcrs} differs from {scene_crs} of {files[0]}; tiles must share one CRS (pass crs= to override)")
        for k, n in soup.lods.items():
            report.lods[str(k)] = report.lods.get(str(k), 0) + n
        pk = soup.pack()
        n0 = pk.n_polygons
        pk = pk.validate()
        report.invalid_polygons += n0 - pk.n_polygons + soup.warnings.counts.get("malformed", 0)
        report.degenerate_polygons += soup.degenerate
        if box is not None and pk.n_polygons:
            lo, hi = pk.object_bboxes()
            inside = np.all(lo <= box[1], axis=1) & np.all(hi >= box[0], axis=1)
            pk = pk.select(inside[pk.po])
        packs.append(pk)

    # common origin from the kept geometry
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for pk in packs:
        if pk.n_polygons:
            P = pk.V[pk.rv]
            lo = np.minimum(lo, P.min(0))
            hi = np.maximum(hi, P.max(0))
    if not np.all(np.isfinite(lo)):
        detail = "; ".join(packs[0].soup.warnings.lines()[:3]) if packs else ""
        raise ModelError(f"{', '.join(map(str, files))}: no usable surfaces" + (" inside bbox_m" if box is not None else "") + (f" ({detail})" if detail else ""))
    origin = _choose_origin(lo, hi)
    cache = _LabelCache(rules)
    parts = []
    obj_offset = 0
    multi = len(packs) > 1
    for pk in packs:
        part = _build(pk, rules, origin, cache, report, obj_offset)
        soup = pk.soup
        report.object_ids.extend([f"{soup.path.name}:{o}" if multi else o for o in soup.objects])
        if part is not None:
            parts.append(part)
            used = np.unique(part["obj"][part["obj"] >= 0]) - obj_offset
            for o in used.tolist():
                t = soup.object_types[o]
                report.object_types[t] = report.object_types.get(t, 0) + 1
            report.objects += len(used)
        obj_offset += len(soup.objects)
        warnings.merge(soup.warnings)
    if not parts:
        raise ModelError(f"{', '.join(map(str, files))}: no triangles left after triangulation and labelling")
    name = files[0].stem if len(files) == 1 else files[0].parent.name
    scene = _assemble(parts, origin, scene_crs, rules, cache.textures, name)
    report.triangles = scene.n_faces
    report.area_per_class_m2 = {k: round(v, 3) for k, v in scene.area_per_class_m2().items()}
    void_area = float(scene.face_areas_m2()[scene.face_class == 255].sum())
    if void_area:
        report.area_per_class_m2["void"] = round(void_area, 3)
    mlo, mhi = scene.bounds_m() + origin
    report.bbox_model = [float(x) for x in np.concatenate([mlo, mhi])]
    report.origin_m = [float(x) for x in origin]
    report.crs = scene_crs
    if scene_crs is not None:
        from ..geo import GeoError, model_to_lonlat

        try:
            xs = np.array([mlo[0], mhi[0], mhi[0], mlo[0], 0.5 * (mlo[0] + mhi[0])])
            ys = np.array([mlo[1], mlo[1], mhi[1], mhi[1], 0.5 * (mlo[1] + mhi[1])])
            lon, lat = model_to_lonlat(xs, ys, scene_crs)
            if np.all(np.isfinite(lon)) and np.all(np.isfinite(lat)):
                report.bbox_wgs84 = [float(lat[:4].min()), float(lon[:4].min()), float(lat[:4].max()), float(lon[:4].max())]
                report.centre_wgs84 = [float(lat[4]), float(lon[4])]
            else:
                warnings.add("crs", f"{files[0]}: bounding box cannot be transformed from {scene_crs} to WGS84 (outside the CRS's area?)")
        except GeoError as e:
            warnings.add("crs", f"{files[0]}: {e}")
    # ground
    terrain = False
    for pk in packs:
        s = pk.soup
        tt = {s.types[t].lstrip("+") for t in np.unique(pk.pt).tolist() if t >= 0}
        ss = {s.semantics[x] for x in np.unique(pk.ps).tolist() if x >= 0}
        terrain |= bool(tt & _TERRAIN_TYPES) or bool(ss & _TERRAIN_SEMANTICS)
    if rules.add_ground == "always" or (rules.add_ground == "auto" and not terrain):
        cs = rules.class_set
        gcls = cs.names.index("others") if "others" in cs.names else (rules.default if rules.default >= 0 else 255)
        parts.append(_ground_surface(parts, mlo, mhi, rules.ground_margin_m, origin, gcls))
        scene = _assemble(parts, origin, scene_crs, rules, cache.textures, name)
        report.ground_added = True
    report.missing_textures = sorted({t for pk in packs for t, m in zip(pk.soup.textures, pk.soup.texture_missing) if m})
    report.label_textures = list(cache.paths)
    report.warning_counts = dict(warnings.counts)
    report.warnings = warnings.lines()
    return LoadedModel(scene, report)
