"""CityJSON 1.0 / 1.1 / 2.0 (and CityJSON Lines) -> PolygonSoup.

Reads ``transform`` (scale / translate), the surface geometries (MultiSurface,
CompositeSurface, Solid, MultiSolid, CompositeSolid; points and lines are ignored), the
semantic surfaces (incl. LoD3 Window / Door), ``appearance`` materials (per-surface
material index of one theme) and textures with their ``vertices-texture`` UVs, geometry
templates (``GeometryInstance``), and chooses one LoD per city object (the highest it has,
or the ``lod`` asked for). Faces are assigned to the root of each object's ``parents``
chain (a BuildingPart's faces belong to its Building).

Damage inside one object (wrong types, bad indices) skips that object's geometry with a
counted warning naming the file and object; damage to the file's structure raises
ModelError. Time and memory are linear in the file size.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import ModelError
from .soup import PolygonSoup, read_model_bytes

_SURFACE_DEPTH = {"MultiSurface": 1, "CompositeSurface": 1, "Solid": 2, "MultiSolid": 3, "CompositeSolid": 3}


def _lod_value(lod) -> tuple[float, str]:
    """CityJSON LoD ("2.2", 2, 2.0, "1") -> (sortable number, canonical string)."""
    if isinstance(lod, bool) or lod is None:
        return (-1.0, "")
    if isinstance(lod, (int, float)):
        s = f"{lod:g}"
    else:
        s = str(lod).strip()
    try:
        return (float(s), s)
    except ValueError:
        return (-1.0, s)


def lod_matches(requested, lod) -> bool:
    """``lod=2`` matches 2, 2.0, 2.1, 2.2; ``lod="2.2"`` matches 2.2 only."""
    r = _lod_value(requested)[1]
    g = _lod_value(lod)[1]
    if "." in r:
        return float(r) == _lod_value(lod)[0] if _lod_value(lod)[0] >= 0 else r == g
    return g == r or g.split(".")[0] == r


def _load_json(path: Path, text: str, where: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise ModelError(f"{where}: not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    except RecursionError:
        raise ModelError(f"{where}: JSON nested too deeply") from None


def _read_text(path: Path) -> str:
    raw = read_model_bytes(path)
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise ModelError(f"{path}: not UTF-8 text (byte {e.start}): not a CityJSON file") from None


def _crs_of(meta, soup: PolygonSoup) -> None:
    if not isinstance(meta, dict):
        return
    rs = meta.get("referenceSystem")
    if isinstance(rs, str) and rs.strip():
        soup.crs_declared, soup.crs_field = rs.strip(), "metadata.referenceSystem"
        return
    if isinstance(rs, dict):  # some writers: {"type": "EPSG", "code": 7415}
        code = rs.get("code") or rs.get("epsg")
        if code is not None:
            soup.crs_declared, soup.crs_field = f"EPSG:{code}", "metadata.referenceSystem"
            return
    crs = meta.get("crs")  # CityJSON 0.x
    if isinstance(crs, dict) and crs.get("epsg") is not None:
        soup.crs_declared, soup.crs_field = f"EPSG:{crs['epsg']}", "metadata.crs.epsg"
        return
    soup.crs_field = "metadata.referenceSystem (absent)"


def _transform(doc: dict, where: str) -> tuple[np.ndarray, np.ndarray]:
    tf = doc.get("transform")
    if tf is None:
        return np.ones(3), np.zeros(3)
    try:
        scale = np.asarray(tf["scale"], dtype=np.float64).reshape(3)
        trans = np.asarray(tf["translate"], dtype=np.float64).reshape(3)
    except (KeyError, TypeError, ValueError):
        raise ModelError(f"{where}: transform: needs 'scale' and 'translate' of 3 numbers each, got {tf!r:.200}") from None
    if not (np.all(np.isfinite(scale)) and np.all(np.isfinite(trans))):
        raise ModelError(f"{where}: transform: scale / translate must be finite, got {tf!r:.200}")
    return scale, trans


def _vertices(v, where: str, field: str) -> np.ndarray:
    if v is None:
        return np.zeros((0, 3))
    if not isinstance(v, list):
        raise ModelError(f"{where}: {field}: expected a list of [x, y, z], got {type(v).__name__}")
    if not v:
        return np.zeros((0, 3))
    try:
        a = np.array(v, dtype=np.float64)
    except (ValueError, TypeError):
        a = None
    if a is None or a.ndim != 2 or a.shape[1] != 3:
        # ragged or non-numeric rows: keep what can be read, NaN the rest (polygons on them are skipped)
        a = np.full((len(v), 3), np.nan)
        for i, p in enumerate(v):
            if isinstance(p, list) and len(p) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in p):
                a[i] = p
    return a


class _Appearance:
    def __init__(self, app, soup: PolygonSoup, base: Path, where: str, theme_pref: str):
        self.soup = soup
        self.base = base
        self.where = where
        self.theme_pref = theme_pref
        self.mat_ids: list[int] = []
        self.tex_refs: list[str | None] = []
        self.uv_base = 0
        self.n_uv = 0
        if not isinstance(app, dict):
            return
        mats = app.get("materials") or []
        texs = app.get("textures") or []
        if isinstance(mats, list):
            for m in mats:
                name = m.get("name") if isinstance(m, dict) else None
                self.mat_ids.append(soup.material_id(str(name)) if name is not None else soup.material_id(None))
        if isinstance(texs, list):
            for t in texs:
                img = t.get("image") if isinstance(t, dict) else None
                self.tex_refs.append(str(img) if isinstance(img, str) else None)
        vt = app.get("vertices-texture")
        if isinstance(vt, list) and vt:
            try:
                uv = np.array(vt, dtype=np.float64)
            except (ValueError, TypeError):
                uv = None
            if uv is None or uv.ndim != 2 or uv.shape[1] != 2:
                soup.warnings.add("bad-uv", f"{where}: appearance.vertices-texture: not a list of [u, v]; textures ignored")
            else:
                self.uv_base = soup.add_uvs(uv)
                self.n_uv = len(uv)
        self._tex_ids: dict[int, int] = {}

    def theme(self, d) -> str | None:
        if not isinstance(d, dict) or not d:
            return None
        if self.theme_pref and self.theme_pref in d:
            return self.theme_pref
        return next(iter(d))

    def material(self, i, obj: str) -> int:
        if isinstance(i, int) and not isinstance(i, bool) and 0 <= i < len(self.mat_ids):
            return self.mat_ids[i]
        return -1

    def texture(self, i, obj: str) -> int:
        if not (isinstance(i, int) and not isinstance(i, bool) and 0 <= i < len(self.tex_refs)):
            return -1
        tid = self._tex_ids.get(i)
        if tid is None:
            ref = self.tex_refs[i]
            tid = -1 if ref is None else self.soup.texture_id(ref, self.base, obj)
            self._tex_ids[i] = tid
        return tid


def _nested(values, depth: int):
    """Flatten semantic / material 'values' nested ``depth`` levels (surface level = 1)
    into a list aligned with the flattened surfaces; None where absent."""
    if depth == 1:
        return values if isinstance(values, list) else None
    if not isinstance(values, list):
        return None
    out = []
    for v in values:
        sub = _nested(v, depth - 1)
        if sub is None:
            return None
        out.extend(sub)
    return out


def _surfaces(boundaries, depth: int) -> list:
    """Flatten boundaries to a list of surfaces (each a list of rings)."""
    if depth == 1:
        if not isinstance(boundaries, list):
            raise TypeError("boundaries: expected a list")
        return boundaries
    out = []
    if not isinstance(boundaries, list):
        raise TypeError("boundaries: expected a list")
    for b in boundaries:
        out.extend(_surfaces(b, depth - 1))
    return out


class _Reader:
    def __init__(self, path: Path, rules, lod):
        self.path = path
        self.rules = rules
        self.lod = lod
        self.soup = PolygonSoup(path, "CityJSON")
        self.base = path.parent
        self.n_lod_missing = 0
        self.lod_missing_example = ""
        self.rv: list = []
        self.ruv: list = []
        self.rl: list = []
        self.pn: list = []
        self.ps: list = []
        self.pe: list = []
        self.pm: list = []
        self.px: list = []
        self.po: list = []
        self.pt: list = []
        self.segs: list[tuple[int, int, int]] = []  # (ring vertices, vertex base, vertices in block) per geometry

    def flush(self) -> None:
        """Hand the collected polygons to the soup: vertex indices checked against their own
        block (out of range -> -1, reported by the soup) and offset to global indices."""
        if not self.pn:
            return
        seg = np.array(self.segs, dtype=np.int64).reshape(-1, 3)
        sid = np.repeat(np.arange(len(seg)), seg[:, 0])
        a = np.asarray(self.rv, dtype=np.int64)
        a = np.where((a >= 0) & (a < seg[sid, 2]), a + seg[sid, 1], -1)
        npoly = len(self.pn)
        self.soup.add_block(a, np.asarray(self.ruv, dtype=np.int64), self.rl, self.pn, self.po, self.pt, self.ps, self.pe,
                            self.pm, self.px, np.full(npoly, -1))
        for lst in (self.rv, self.ruv, self.rl, self.pn, self.ps, self.pe, self.pm, self.px, self.po, self.pt, self.segs):
            lst.clear()

    # -- one geometry ---------------------------------------------------------------
    def geometry(self, g: dict, oid: str, root: int, otype: int, vbase: int, nverts: int, app: _Appearance,
                 templates=None, vertex_block=None) -> None:
        soup = self.soup
        gtype = g.get("type")
        if gtype == "GeometryInstance":
            self.instance(g, oid, root, otype, vbase, nverts, app, templates, vertex_block)
            return
        depth = _SURFACE_DEPTH.get(gtype)
        if depth is None:
            return  # MultiPoint, MultiLineString: no surfaces
        surfaces = _surfaces(g.get("boundaries"), depth)
        sem = g.get("semantics")
        sem_vals = sem_objs = None
        if isinstance(sem, dict):
            sem_objs = sem.get("surfaces")
            sem_vals = _nested(sem.get("values"), depth)
            if not isinstance(sem_objs, list) or sem_vals is None or len(sem_vals) != len(surfaces):
                if sem.get("values") is not None:
                    soup.warnings.add("bad-semantics", f"{self.path}: object {oid!r}: semantics values do not match the surfaces; ignored")
                sem_vals = None
        mat_ids = None
        mat = g.get("material")
        th = app.theme(mat)
        if th is not None:
            m = mat[th]
            if isinstance(m, dict):
                if "value" in m:
                    mat_ids = [m["value"]] * len(surfaces)
                else:
                    mat_ids = _nested(m.get("values"), depth)
                    if mat_ids is not None and len(mat_ids) != len(surfaces):
                        soup.warnings.add("bad-material",
                                          f"{self.path}: object {oid!r}: material values do not match the surfaces; ignored")
                        mat_ids = None
        tex_vals = None
        tex = g.get("texture")
        tth = app.theme(tex)
        if tth is not None and isinstance(tex[tth], dict):
            tex_vals = _nested(tex[tth].get("values"), depth)
            if tex_vals is not None and len(tex_vals) != len(surfaces):
                soup.warnings.add("bad-texture", f"{self.path}: object {oid!r}: texture values do not match the surfaces; ignored")
                tex_vals = None
        # semantic entity ids for this geometry
        ent_base = {}
        sem_type_ids = []
        if sem_vals is not None:
            for so in sem_objs:
                t = so.get("type") if isinstance(so, dict) else None
                sem_type_ids.append(soup.semantic_id(str(t)) if isinstance(t, str) else -1)
        uvb = app.uv_base
        nuv = app.n_uv
        rv, ruv, rl, pn, ps, pe, pm, px = self.rv, self.ruv, self.rl, self.pn, self.ps, self.pe, self.pm, self.px
        v0, r0, p0 = len(rv), len(rl), len(pn)
        try:
            for k, surf in enumerate(surfaces):
                if not isinstance(surf, list) or not surf:
                    soup.warnings.add("malformed", f"{self.path}: object {oid!r}: surface {k} is not a list of rings; skipped")
                    continue
                n0 = len(rv)
                nr = 0
                for r in surf:
                    if not isinstance(r, list):
                        raise TypeError(f"surface {k}: a ring is not a list of vertex indices")
                    rv.extend(r)
                    rl.append(len(r))
                    nr += 1
                pn.append(nr)
                s_id, ent = -1, -1
                if sem_vals is not None:
                    sv = sem_vals[k]
                    if isinstance(sv, int) and not isinstance(sv, bool) and 0 <= sv < len(sem_type_ids):
                        s_id = sem_type_ids[sv]
                        ent = ent_base.get(sv)
                        if ent is None:
                            ent = ent_base[sv] = soup.new_entity()
                ps.append(s_id)
                pe.append(ent)
                pm.append(app.material(mat_ids[k], oid) if mat_ids is not None else -1)
                t_id = -1
                uv_ok = False
                if tex_vals is not None:
                    tv = tex_vals[k]
                    if isinstance(tv, list) and tv and isinstance(tv[0], list) and tv[0] and tv[0][0] is not None:
                        t_id = app.texture(tv[0][0], oid)
                        if t_id >= 0 and nuv and len(tv) == nr:
                            m0 = len(ruv)
                            uv_ok = True
                            for tr, r in zip(tv, surf):
                                if not isinstance(tr, list) or len(tr) != len(r) + 1:
                                    uv_ok = False
                                    break
                                ruv.extend([uvb + i if type(i) is int and 0 <= i < nuv else -2 for i in tr[1:]])
                            if not uv_ok:
                                del ruv[m0:]
                if not uv_ok:
                    ruv += [-1] * (len(rv) - n0)
                px.append(t_id)
            if set(map(type, rv[v0:])) - {int}:
                raise TypeError("a ring holds something other than vertex indices")
        except BaseException:
            for lst, n in ((rv, v0), (ruv, v0), (rl, r0), (pn, p0), (ps, p0), (pe, p0), (pm, p0), (px, p0)):
                del lst[n:]
            raise
        n = len(pn) - p0
        if n:
            self.po.extend([root] * n)
            self.pt.extend([otype] * n)
            self.segs.append((len(rv) - v0, vbase, nverts))

    def instance(self, g, oid, root, otype, vbase, nverts, app, templates, vertex_block) -> None:
        soup = self.soup
        if templates is None:
            raise TypeError("GeometryInstance without geometry-templates")
        tpls, tverts = templates
        ti = g.get("template")
        if not (isinstance(ti, int) and 0 <= ti < len(tpls)):
            raise TypeError(f"GeometryInstance: template {ti!r} not in geometry-templates")
        b = g.get("boundaries")
        if not (isinstance(b, list) and len(b) == 1 and type(b[0]) is int and 0 <= b[0] < nverts):
            raise TypeError(f"GeometryInstance: boundaries must be one reference vertex index, got {b!r:.100}")
        ref = vertex_block[b[0]]
        M = np.asarray(g.get("transformationMatrix", np.eye(4).ravel().tolist()), dtype=np.float64).reshape(4, 4)
        if not np.all(np.isfinite(M)):
            raise ValueError("GeometryInstance: transformationMatrix not finite")
        v = tverts @ M[:3, :3].T + M[:3, 3] + ref
        base = soup.add_vertices(v)
        self.geometry(tpls[ti], oid, root, otype, base, len(v), app)

    # -- objects --------------------------------------------------------------------
    def objects(self, cos: dict, verts: np.ndarray, vbase: int, app: _Appearance, templates, where: str) -> None:
        soup = self.soup
        if not isinstance(cos, dict):
            raise ModelError(f"{where}: CityObjects: expected an object, got {type(cos).__name__}")

        def root_of(oid: str) -> str:
            seen = {oid}
            cur = oid
            while True:
                o = cos.get(cur)
                par = o.get("parents") if isinstance(o, dict) else None
                if not isinstance(par, list) or not par or not isinstance(par[0], str) or par[0] not in cos or par[0] in seen:
                    return cur
                cur = par[0]
                seen.add(cur)

        nverts = len(verts)
        for oid, o in cos.items():
            if not isinstance(o, dict):
                soup.warnings.add("malformed", f"{where}: object {oid!r}: not a JSON object; skipped")
                continue
            geoms = o.get("geometry")
            if not geoms:
                continue
            if not isinstance(geoms, list):
                soup.warnings.add("malformed", f"{where}: object {oid!r}: geometry is not a list; skipped")
                continue
            otype_name = str(o.get("type", "CityObject"))
            # LoD choice
            cands = []
            for g in geoms:
                if not isinstance(g, dict):
                    continue
                lv = g.get("lod")
                if lv is None and g.get("type") == "GeometryInstance" and templates is not None:
                    ti = g.get("template")
                    if isinstance(ti, int) and 0 <= ti < len(templates[0]) and isinstance(templates[0][ti], dict):
                        lv = templates[0][ti].get("lod")
                cands.append((_lod_value(lv), g))
            if self.lod is not None:
                cands = [c for c in cands if lod_matches(self.lod, c[0][1])]
                if not cands:
                    self.n_lod_missing += 1
                    self.lod_missing_example = self.lod_missing_example or oid
                    continue
            if not cands:
                continue
            best = max(c[0][0] for c in cands)
            chosen = [g for (lv, g) in cands if lv[0] == best]
            soup.lods[next(lv[1] for lv, g in cands if lv[0] == best) or "?"] += 1
            rid = root_of(oid)
            rtype = cos[rid].get("type", otype_name) if isinstance(cos.get(rid), dict) else otype_name
            root = soup.object(rid, str(rtype))
            otype = soup.type_id(otype_name)
            for g in chosen:
                try:
                    self.geometry(g, oid, root, otype, vbase, nverts, app, templates, verts)
                except (TypeError, ValueError, KeyError, IndexError, AttributeError) as e:
                    soup.warnings.add("malformed", f"{where}: object {oid!r}: malformed {g.get('type', '?')} geometry ({e}); skipped")


def _templates(doc, scale, trans, where: str):
    gt = doc.get("geometry-templates")
    if gt is None:
        return None
    if not isinstance(gt, dict) or not isinstance(gt.get("templates"), list):
        raise ModelError(f"{where}: geometry-templates: expected {{'templates': [...], 'vertices-templates': [...]}}")
    tv = _vertices(gt.get("vertices-templates"), where, "geometry-templates.vertices-templates")
    return gt["templates"], tv


def read(path: Path, rules, lod=None) -> PolygonSoup:
    path = Path(path)
    text = _read_text(path)
    name = path.name.lower()
    if name.endswith((".jsonl", ".jsonl.gz")):
        return _read_jsonl(path, text, rules, lod)
    where = str(path)
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        if e.msg == "Extra data" and _is_jsonl(text):
            return _read_jsonl(path, text, rules, lod)
        raise ModelError(f"{where}: not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    except RecursionError:
        raise ModelError(f"{where}: JSON nested too deeply") from None
    del text
    r = _Reader(path, rules, lod)
    soup = r.soup
    if not isinstance(doc, dict):
        raise ModelError(f"{where}: expected a JSON object at the top, got {type(doc).__name__}")
    if doc.get("type") != "CityJSON":
        raise ModelError(f"{where}: type: expected 'CityJSON', got {doc.get('type')!r}")
    ver = str(doc.get("version", ""))
    soup.version = ver
    if ver.split(".")[0] not in ("1", "2"):
        soup.warnings.add("version", f"{where}: version: CityJSON {ver!r} is not 1.x or 2.x; reading it as 2.0")
    _crs_of(doc.get("metadata"), soup)
    scale, trans = _transform(doc, where)
    if "CityObjects" not in doc:
        raise ModelError(f"{where}: CityObjects: missing")
    if "vertices" not in doc:
        raise ModelError(f"{where}: vertices: missing")
    verts = _vertices(doc["vertices"], where, "vertices") * scale + trans
    vbase = soup.add_vertices(verts)
    app = _Appearance(doc.get("appearance"), soup, path.parent, where, rules.theme)
    templates = _templates(doc, scale, trans, where)
    r.objects(doc["CityObjects"], verts, vbase, app, templates, where)
    _finish(r, where)
    return soup


def _finish(r: _Reader, where: str) -> None:
    r.flush()
    if r.n_lod_missing:
        r.soup.warnings.add("lod-missing",
                            f"{where}: {r.n_lod_missing} objects have no LoD {r.lod} (e.g. {r.lod_missing_example!r}); left out",
                            r.n_lod_missing)


def _is_jsonl(text: str) -> bool:
    first = text.lstrip().split("\n", 1)[0]
    try:
        d = json.loads(first)
    except json.JSONDecodeError:
        return False
    return isinstance(d, dict) and d.get("type") == "CityJSON" and not d.get("CityObjects")


def _read_jsonl(path: Path, text: str, rules, lod) -> PolygonSoup:
    """CityJSON Lines: a CityJSON header line (transform, metadata) and one CityJSONFeature per line."""
    where = str(path)
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines:
        raise ModelError(f"{where}: empty file")
    header = _load_json(path, lines[0], f"{where}: line 1")
    if not isinstance(header, dict) or header.get("type") != "CityJSON":
        raise ModelError(f"{where}: line 1: type: expected a 'CityJSON' header, "
                         f"got {header.get('type') if isinstance(header, dict) else header!r:.50}")
    r = _Reader(path, rules, lod)
    soup = r.soup
    soup.version = str(header.get("version", ""))
    soup.fmt = "CityJSONL"
    _crs_of(header.get("metadata"), soup)
    scale, trans = _transform(header, where)
    templates = _templates(header, scale, trans, where)
    for n, ln in enumerate(lines[1:], start=2):
        lw = f"{where}: line {n}"
        try:
            f = json.loads(ln)
        except json.JSONDecodeError as e:
            soup.warnings.add("malformed", f"{lw}: not valid JSON ({e.msg}); feature skipped")
            continue
        if not isinstance(f, dict) or f.get("type") != "CityJSONFeature":
            soup.warnings.add("malformed", f"{lw}: not a CityJSONFeature; skipped")
            continue
        verts = _vertices(f.get("vertices"), lw, "vertices") * scale + trans
        vbase = soup.add_vertices(verts)
        app = _Appearance(f.get("appearance"), soup, path.parent, lw, rules.theme)
        r.objects(f.get("CityObjects"), verts, vbase, app, templates, lw)
    _finish(r, where)
    return soup
