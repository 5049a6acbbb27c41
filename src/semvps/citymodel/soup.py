"""The readers' common output: the polygons of one file before triangulation and labelling.

A reader (:mod:`.cityjson`, :mod:`.citygml`, :mod:`.mesh`, :mod:`.vrml`) fills a
:class:`PolygonSoup`; :meth:`PolygonSoup.pack` gives a :class:`PackedSoup` of flat arrays
that :mod:`.builder` validates, triangulates and labels.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ModelError

__all__ = ["PolygonSoup", "PackedSoup", "Warnings", "MAX_WARNINGS_PER_KIND", "read_model_bytes"]


#: Warnings of one kind kept as text; the rest are only counted.
MAX_WARNINGS_PER_KIND = 20


class Warnings:
    """Warnings by kind: every one counted, the first few of each kind kept as text."""

    def __init__(self) -> None:
        self.counts: Counter = Counter()
        self.messages: list[str] = []

    def add(self, kind: str, message: str, count: int = 1) -> None:
        self.counts[kind] += count
        if self.counts[kind] - count < MAX_WARNINGS_PER_KIND:
            self.messages.append(message)

    def merge(self, other: "Warnings") -> None:
        for k, n in other.counts.items():
            self.counts[k] += n
        self.messages.extend(other.messages)

    def lines(self) -> list[str]:
        out = list(self.messages)
        for k, n in sorted(self.counts.items()):
            if n > MAX_WARNINGS_PER_KIND:
                out.append(f"... {n - MAX_WARNINGS_PER_KIND} more warnings of kind {k!r} ({n} in all)")
        return out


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
                self.warnings.add("missing-texture",
                                  f"{self.path}: " + (f"object {obj!r}: " if obj else "") + f"texture {ref!r} not found ({p})")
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
        self._blocks.append({k: np.asarray(getattr(self, "_" + k), dtype=np.int64)
                             for k in ("rv", "ruv", "rl", "pn", "po", "pt", "ps", "pe", "pm", "px", "pg")})
        self._reset_lists()

    @property
    def n_polygons(self) -> int:
        return len(self._pn) + sum(len(b["pn"]) for b in self._blocks)

    def pack(self) -> "PackedSoup":
        self._flush()
        keys = ("rv", "ruv", "rl", "pn", "po", "pt", "ps", "pe", "pm", "px", "pg")
        cat = {k: (np.concatenate([b[k] for b in self._blocks]) if self._blocks else np.zeros(0, np.int64)) for k in keys}
        V = np.concatenate(self._vblocks) if self._vblocks else np.zeros((0, 3))
        UV = np.concatenate(self._uvblocks) if self._uvblocks else np.zeros((0, 2))
        return PackedSoup(self, V, UV, **cat)


@dataclass
class PackedSoup:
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

    def select(self, keep: np.ndarray) -> "PackedSoup":
        """Polygons where ``keep`` is True (vertex blocks unchanged)."""
        if keep.all():
            return self
        vstart, vcount = self.poly_vstart()
        vmask = np.repeat(keep, vcount)
        rmask = np.repeat(keep, self.pn)
        return PackedSoup(self.soup, self.V, self.UV, self.rv[vmask], self.ruv[vmask], self.rl[rmask], self.pn[keep],
                       self.po[keep], self.pt[keep], self.ps[keep], self.pe[keep], self.pm[keep], self.px[keep], self.pg[keep])

    def validate(self) -> "PackedSoup":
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
                for o, c in list(objs.items())[:MAX_WARNINGS_PER_KIND]:
                    soup.warnings.add(kind, f"{soup.path}: object {soup.objects[o]!r}: {c} polygon(s) with {what}; skipped", c)
                rest = sum(list(objs.values())[MAX_WARNINGS_PER_KIND:])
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

