"""VRML97 (``.wrl``, ``.wrz``; plain or gzip) -> PolygonSoup.

Hong Kong's 3D building models (paper §3.1) come as VRML97 with one JPG texture per
building; their manually labelled twins ("segmented vector maps") are read through the
texture coordinates (see :mod:`.labels`).

**Why a parser of our own.** The VRML parsers on PyPI were checked (2026): ``vrmlxpy``
(GPL-3.0, a binary wheel tagged py3-none-any that bundles one CPython build and Boost
libraries and does not import here: ``libboost_thread.so.1.74.0`` not found; it converts to
STL, dropping materials, textures and UVs), ``PyVRML97`` (last release 2019, needs the
unmaintained ``SimpleParse`` C extension) and ``wrlparser`` (GPL-3.0, 2022, installs
top-level modules ``ir``, ``log``, ``toks`` and a bundled ``ply``). None is sound enough to
depend on, so this module has a small tokenizer and a recursive-descent parser for the
subset city models use:

- ``Transform`` (translation, rotation axis-angle, scale, scaleOrientation, center,
  children), ``Group``, ``Collision``, ``Anchor``, ``Billboard`` (as groups), ``Switch``
  (whichChoice), ``LOD`` (level 0 = the most detailed), ``Inline`` (relative url);
- ``Shape`` with ``Appearance`` / ``Material`` (diffuseColor) / ``ImageTexture`` (url) and
  ``IndexedFaceSet`` (coord Coordinate point, coordIndex with -1 separators, texCoord
  TextureCoordinate point, texCoordIndex, ccw);
- ``DEF`` / ``USE``; ``PROTO`` / ``EXTERNPROTO`` declarations and ``ROUTE`` are skipped;
  nodes of other types are parsed generically (field values without a type table) and
  searched for shapes.

Numeric arrays (``point [...]``, ``coordIndex [...]``) are parsed in one numpy call each,
so time is linear in the file size. VRML is Y-up: coordinates are turned into the Z-up
model frame (x, y, z) -> (x, -z, y) unless the rules say ``up_axis_vrml = "z"``.
Object ids: the top-level nodes (a building per file, as Hong Kong's), or the children of
a single top-level group of groups (a tile of buildings), named by their DEF names.
Names used by the rules: texture file name, Material / Appearance DEF names, then the
DEF names of the Shape, its geometry and the enclosing nodes.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from ..errors import ModelError
from .soup import PolygonSoup, read_model_bytes

_TOKEN = re.compile(
    r"""(?P<ws>[\s,]+)
      | (?P<comment>\#[^\n\r]*)
      | (?P<str>"(?:[^"\\]|\\.)*")
      | (?P<punct>[\[\]{}])
      | (?P<num>[+-]?(?:0[xX][0-9a-fA-F]+|(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?))
      | (?P<id>[^\s,\[\]{}"\#]+)""",
    re.VERBOSE,
)
_NUMERIC_SLICE = re.compile(r"^[\s,0-9eE.+\-]*$")
_MAX_DEPTH = 100
_GROUPS = {"Group", "Transform", "Collision", "Anchor", "Billboard", "StaticGroup"}
_NON_GEOMETRY = {"WorldInfo", "NavigationInfo", "Viewpoint", "Background", "Fog", "DirectionalLight", "PointLight",
                 "SpotLight", "Sound", "AudioClip", "TimeSensor", "ProximitySensor", "VisibilitySensor", "TouchSensor",
                 "Script", "PositionInterpolator", "OrientationInterpolator", "ScalarInterpolator", "ColorInterpolator"}


class _Node:
    __slots__ = ("type", "fields", "name")

    def __init__(self, type_: str, name: str | None = None):
        self.type = type_
        self.fields: dict[str, object] = {}
        self.name = name


class _Parser:
    def __init__(self, text: str, where: str):
        self.text = text
        self.n = len(text)
        self.pos = 0
        self.where = where
        self.defs: dict[str, _Node] = {}
        self.depth = 0
        self.warnings: list[str] = []
        self._peeked = None

    def error(self, msg: str, pos: int | None = None) -> ModelError:
        p = self.pos if pos is None else pos
        line = self.text.count("\n", 0, p) + 1
        return ModelError(f"{self.where}: line {line}: {msg}")

    # -- tokens ---------------------------------------------------------------------
    def _scan(self):
        text, n = self.text, self.n
        pos = self.pos
        while pos < n:
            m = _TOKEN.match(text, pos)
            if m is None:
                raise self.error(f"unexpected character {text[pos]!r}", pos)
            kind = m.lastgroup
            if kind in ("ws", "comment"):
                pos = m.end()
                continue
            return kind, m.group(), pos, m.end()
        return None, None, pos, pos

    def peek(self):
        if self._peeked is None:
            self._peeked = self._scan()
        return self._peeked

    def next(self):
        t = self.peek()
        self._peeked = None
        self.pos = t[3]
        return t

    def expect(self, value: str):
        kind, v, p, _ = self.next()
        if v != value:
            raise self.error(f"expected {value!r}, got {'end of file' if kind is None else repr(v)}", p)

    # -- grammar --------------------------------------------------------------------
    def scene(self) -> list[_Node]:
        nodes = []
        while True:
            kind, v, p, _ = self.peek()
            if kind is None:
                return nodes
            if kind == "id" and v in ("PROTO", "EXTERNPROTO"):
                self.skip_proto()
                continue
            if kind == "id" and v == "ROUTE":
                self.skip_route()
                continue
            node = self.node_statement()
            if node is not None:
                nodes.append(node)

    def skip_route(self) -> None:
        self.next()  # ROUTE
        self.next()  # a.b
        kind, v, p, _ = self.next()
        if v != "TO":
            raise self.error(f"ROUTE: expected 'TO', got {v!r}", p)
        if self.next()[0] is None:
            raise self.error("unexpected end of file in ROUTE")

    def skip_balanced(self, open_: str, close: str) -> None:
        self.expect(open_)
        level = 1
        while level:
            kind, v, p, _ = self.next()
            if kind is None:
                raise self.error(f"unexpected end of file (unclosed {open_!r})")
            if v == open_:
                level += 1
            elif v == close:
                level -= 1

    def skip_proto(self) -> None:
        kind, v, p, _ = self.next()
        self.next()  # name
        self.skip_balanced("[", "]")
        if v == "PROTO":
            self.skip_balanced("{", "}")
        else:  # EXTERNPROTO: url(s)
            k2, v2, _, _ = self.peek()
            if v2 == "[":
                self.skip_balanced("[", "]")
            elif k2 == "str":
                self.next()

    def node_statement(self):
        kind, v, p, _ = self.next()
        if kind is None:
            raise self.error("unexpected end of file, expected a node")
        if kind != "id":
            raise self.error(f"expected a node, got {v!r}", p)
        if v == "NULL":
            return None
        if v == "USE":
            k2, name, p2, _ = self.next()
            if k2 != "id":
                raise self.error(f"USE: expected a name, got {name!r}", p2)
            node = self.defs.get(name)
            if node is None:
                self.warnings.append(f"{self.where}: line {self.text.count(chr(10), 0, p2) + 1}: "
                                     f"USE {name!r} of an undefined name; ignored")
            return node
        name = None
        if v == "DEF":
            k2, name, p2, _ = self.next()
            if k2 != "id":
                raise self.error(f"DEF: expected a name, got {name!r}", p2)
            kind, v, p, _ = self.next()
            if kind != "id":
                raise self.error(f"DEF {name}: expected a node type, got {v!r}", p)
        return self.node_body(v, name, p)

    def node_body(self, type_: str, name: str | None, p: int) -> _Node:
        self.depth += 1
        if self.depth > _MAX_DEPTH:
            raise self.error(f"nodes nested deeper than {_MAX_DEPTH}", p)
        node = _Node(type_, name)
        if name is not None:
            self.defs[name] = node
        self.expect("{")
        if type_ == "Script":
            # skip the body: interface declarations have their own syntax
            level = 1
            while level:
                kind, v, _, _ = self.next()
                if kind is None:
                    raise self.error("unexpected end of file in Script")
                level += (v == "{") - (v == "}")
            self.depth -= 1
            return node
        while True:
            kind, v, fp, _ = self.next()
            if kind is None:
                raise self.error(f"unexpected end of file in {type_} node", p)
            if v == "}":
                break
            if kind != "id":
                raise self.error(f"{type_}: expected a field name, got {v!r}", fp)
            if v in ("PROTO", "EXTERNPROTO"):
                self.pos = fp
                self._peeked = None
                self.skip_proto()
                continue
            if v == "ROUTE":
                self.pos = fp
                self._peeked = None
                self.skip_route()
                continue
            node.fields[v] = self.value(type_, v)
        self.depth -= 1
        return node

    def value(self, type_: str, field: str):
        kind, v, p, end = self.peek()
        if kind is None:
            raise self.error(f"{type_}.{field}: unexpected end of file")
        if v == "[":
            return self.list_value(type_, field)
        if kind == "str":
            self.next()
            return _unquote(v)
        if kind == "num":
            vals = []
            while kind == "num":
                self.next()
                vals.append(_num(v))
                kind, v, p, end = self.peek()
            return np.array(vals, dtype=np.float64)
        if kind == "id":
            if v in ("TRUE", "FALSE"):
                self.next()
                return v == "TRUE"
            if v == "IS":
                self.next()
                self.next()
                return None
            return self.node_statement()
        raise self.error(f"{type_}.{field}: unexpected {v!r}", p)

    def list_value(self, type_: str, field: str):
        self.expect("[")
        start = self.pos
        j = self.text.find("]", start)
        if j < 0:
            raise self.error(f"{type_}.{field}: unclosed '['")
        chunk = self.text[start:j]
        if "#" in chunk:
            chunk = re.sub(r"#[^\n\r]*", " ", chunk)
        if _NUMERIC_SLICE.match(chunk):
            try:
                a = np.array(chunk.replace(",", " ").split(), dtype=np.float64)
            except ValueError:
                a = None
            if a is not None:
                self.pos = j + 1
                self._peeked = None
                return a
        items: list = []
        nums: list[float] = []
        while True:
            kind, v, p, _ = self.peek()
            if kind is None:
                raise self.error(f"{type_}.{field}: unexpected end of file in a list")
            if v == "]":
                self.next()
                break
            if kind == "num":
                self.next()
                nums.append(_num(v))
            elif kind == "str":
                self.next()
                items.append(_unquote(v))
            elif v in ("TRUE", "FALSE"):
                self.next()
                items.append(v == "TRUE")
            elif kind == "id":
                n = self.node_statement()
                if n is not None:
                    items.append(n)
            else:
                raise self.error(f"{type_}.{field}: unexpected {v!r} in a list", p)
        if nums and not items:
            return np.array(nums, dtype=np.float64)
        return items


def _num(v: str) -> float:
    if v[:2].lower() in ("0x",) or v[:3].lower() in ("+0x", "-0x"):
        return float(int(v, 16))
    return float(v)


def _unquote(s: str) -> str:
    return re.sub(r"\\(.)", r"\1", s[1:-1])


def _rotation(axis_angle) -> np.ndarray:
    a = np.asarray(axis_angle, dtype=np.float64).reshape(-1)
    if a.size != 4 or not np.all(np.isfinite(a)):
        return np.eye(3)
    axis, ang = a[:3], a[3]
    nrm = np.linalg.norm(axis)
    if nrm == 0:
        return np.eye(3)
    x, y, z = axis / nrm
    c, s, C = math.cos(ang), math.sin(ang), 1 - math.cos(ang)
    return np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                     [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                     [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])


def _vec(v, n: int, default) -> np.ndarray:
    a = np.asarray(v if isinstance(v, np.ndarray) else default, dtype=np.float64).reshape(-1)
    return a[:n] if a.size >= n and np.all(np.isfinite(a[:n])) else np.asarray(default, dtype=np.float64)


def transform_matrix(node: _Node) -> np.ndarray:
    """VRML97 Transform: T * C * R * SR * S * -SR * -C."""
    f = node.fields
    T = _vec(f.get("translation"), 3, [0, 0, 0])
    C = _vec(f.get("center"), 3, [0, 0, 0])
    R = _rotation(_vec(f.get("rotation"), 4, [0, 0, 1, 0]))
    SR = _rotation(_vec(f.get("scaleOrientation"), 4, [0, 0, 1, 0]))
    S = np.diag(_vec(f.get("scale"), 3, [1, 1, 1]))
    L = R @ SR @ S @ SR.T
    M = np.eye(4)
    M[:3, :3] = L
    M[:3, 3] = T + C - L @ C
    return M


def _read_text(path: Path) -> str:
    return read_model_bytes(path).decode("utf-8", errors="replace")


def parse(text: str, where: str = "<vrml>") -> tuple[list[_Node], list[str]]:
    """Parse VRML97 text -> (top-level nodes, warnings). Raises ModelError."""
    head = text.lstrip("\ufeff")[:64]
    warnings = []
    if head.startswith("#VRML V1.0"):
        raise ModelError(f"{where}: VRML 1.0 is not supported (only VRML97 / V2.0)")
    if not head.startswith("#VRML V2.0"):
        warnings.append(f"{where}: no '#VRML V2.0 utf8' header; read as VRML97")
    p = _Parser(text, where)
    nodes = p.scene()
    return nodes, warnings + p.warnings


class _Walker:
    def __init__(self, soup: PolygonSoup, rules, where: str):
        self.soup = soup
        self.rules = rules
        self.where = where
        self.inline_depth = 0
        self.visiting: set[int] = set()

    def walk(self, node, M: np.ndarray, names: tuple, obj: int, base: Path) -> None:
        if node is None or not isinstance(node, _Node):
            return
        if id(node) in self.visiting:  # a USE inside its own DEF
            self.soup.warnings.add("vrml-cycle", f"{self.where}: node {node.name!r} uses itself; cycle cut")
            return
        self.visiting.add(id(node))
        try:
            self._walk(node, M, names, obj, base)
        finally:
            self.visiting.discard(id(node))

    def _children(self, v):
        if isinstance(v, _Node):
            return [v]
        if isinstance(v, list):
            return [c for c in v if isinstance(c, _Node)]
        return []

    def _walk(self, node: _Node, M, names, obj, base) -> None:
        t = node.type
        names = ((node.name,) if node.name else ()) + names
        f = node.fields
        if t == "Transform":
            M = M @ transform_matrix(node)
        if t in _GROUPS:
            for c in self._children(f.get("children")):
                self.walk(c, M, names, obj, base)
        elif t == "Switch":
            ch = self._children(f.get("choice"))
            w = f.get("whichChoice")
            i = int(w[0]) if isinstance(w, np.ndarray) and w.size and abs(w[0]) < 1e9 else -1
            if 0 <= i < len(ch):
                self.walk(ch[i], M, names, obj, base)
        elif t == "LOD":
            lv = self._children(f.get("level"))
            if lv:
                self.walk(lv[0], M, names, obj, base)
        elif t == "Inline":
            self.inline(node, M, names, obj, base)
        elif t == "Shape":
            self.shape(node, M, names, obj, base)
        else:
            for v in f.values():
                for c in self._children(v):
                    self.walk(c, M, names, obj, base)

    def inline(self, node, M, names, obj, base) -> None:
        urls = node.fields.get("url")
        urls = [urls] if isinstance(urls, str) else [u for u in (urls or []) if isinstance(u, str)]
        for u in urls:
            p = Path(u) if Path(u).is_absolute() else base / u
            if p.is_file():
                if self.inline_depth >= 8:
                    self.soup.warnings.add("inline", f"{self.where}: Inline {u!r}: nested too deeply; skipped")
                    return
                nodes, warns = parse(_read_text(p), str(p))
                for w in warns:
                    self.soup.warnings.add("vrml", w)
                self.inline_depth += 1
                try:
                    for n in nodes:
                        self.walk(n, M, names, obj, p.parent)
                finally:
                    self.inline_depth -= 1
                return
        self.soup.warnings.add("inline", f"{self.where}: object {self.soup.objects[obj]!r}: Inline {urls!r} not found; skipped")

    def shape(self, node: _Node, M, names, obj, base) -> None:
        soup = self.soup
        f = node.fields
        geo = f.get("geometry")
        if not isinstance(geo, _Node):
            return
        if geo.type != "IndexedFaceSet":
            if geo.type not in ("IndexedLineSet", "PointSet", "Text"):
                soup.warnings.add("vrml-geometry",
                                  f"{self.where}: object {soup.objects[obj]!r}: {geo.type} geometry is not read (only IndexedFaceSet)")
            return
        app = f.get("appearance")
        mat_name = tex_ref = None
        extra = []
        if isinstance(app, _Node):
            mat = app.fields.get("material")
            if isinstance(mat, _Node) and mat.name:
                mat_name = mat.name
            if app.name:
                extra.append(app.name)
            tx = app.fields.get("texture")
            if isinstance(tx, _Node) and tx.type == "ImageTexture":
                url = tx.fields.get("url")
                urls = [url] if isinstance(url, str) else [u for u in (url or []) if isinstance(u, str)] if isinstance(url, list) else []
                for u in urls:
                    if (Path(u) if Path(u).is_absolute() else base / u).is_file():
                        tex_ref = u
                        break
                if tex_ref is None and urls:
                    tex_ref = urls[0]
                if tx.name:
                    extra.append(tx.name)
        shape_names = tuple(extra) + ((geo.name,) if geo.name else ()) + names
        g = geo.fields
        coord = g.get("coord")
        pts = coord.fields.get("point") if isinstance(coord, _Node) else None
        ci = g.get("coordIndex")
        if not isinstance(pts, np.ndarray) or not isinstance(ci, np.ndarray) or not ci.size:
            return
        if pts.size % 3:
            soup.warnings.add("malformed", f"{self.where}: object {soup.objects[obj]!r}: "
                                           f"Coordinate point has {pts.size} numbers (not a multiple of 3); shape skipped")
            return
        P = pts.reshape(-1, 3)
        P = P @ M[:3, :3].T + M[:3, 3]
        vb = soup.add_vertices(P)
        faces = _split_faces(ci, len(P))
        if faces is None:
            soup.warnings.add("malformed", f"{self.where}: object {soup.objects[obj]!r}: coordIndex is not integers; shape skipped")
            return
        vidx, lens = faces
        uvidx = None
        tex = -1
        if tex_ref is not None:
            tex = soup.texture_id(tex_ref, base, soup.objects[obj] + (f", shape {node.name}" if node.name else ""))
            tc = g.get("texCoord")
            tpts = tc.fields.get("point") if isinstance(tc, _Node) else None
            if isinstance(tpts, np.ndarray) and tpts.size and tpts.size % 2 == 0:
                T = tpts.reshape(-1, 2)
                tci = g.get("texCoordIndex")
                if isinstance(tci, np.ndarray) and tci.size:
                    tf = _split_faces(tci, len(T))
                    if tf is None or len(tf[1]) != len(lens) or not np.array_equal(tf[1], lens):
                        soup.warnings.add("bad-uv", f"{self.where}: object {soup.objects[obj]!r}: "
                                                    "texCoordIndex does not match coordIndex; UVs ignored")
                        tuv = None
                    else:
                        tuv = tf[0]
                else:
                    tuv = np.where(vidx < len(T), vidx, -1)
                if tuv is not None:
                    ub = soup.add_uvs(T)
                    uvidx = np.where(tuv >= 0, tuv + ub, -2)
        ccw = g.get("ccw")
        if ccw is False:
            order = _reverse_faces(lens)
            vidx = vidx[order]
            if uvidx is not None:
                uvidx = uvidx[order]
        gv = np.where(vidx >= 0, vidx + vb, -1)
        soup.add_faces(gv, lens, obj, soup.type_id("Shape"), -1, soup.material_id(mat_name) if mat_name else -1, tex,
                       uvidx, soup.names_id(shape_names))


def _split_faces(ci: np.ndarray, n_points: int):
    """coordIndex -> (flat indices with out-of-range ones as -1, face lengths)."""
    if not np.all(np.isfinite(ci)) or np.any(ci != np.round(ci)) or np.any(np.abs(ci) > 2**53):
        return None
    ci = ci.astype(np.int64)
    if ci[-1] != -1:
        ci = np.append(ci, -1)
    sep = ci == -1
    ends = np.nonzero(sep)[0]
    starts = np.concatenate([[0], ends[:-1] + 1])
    lens = ends - starts
    keep = lens > 0
    flat = ci[~sep]
    flat = np.where((flat >= 0) & (flat < n_points), flat, -1)
    return flat, lens[keep]


def _reverse_faces(lens: np.ndarray) -> np.ndarray:
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]])
    fid = np.repeat(np.arange(len(lens)), lens)
    k = np.arange(int(lens.sum())) - starts[fid]
    return starts[fid] + lens[fid] - 1 - k


def w_children(v) -> list:
    if isinstance(v, _Node):
        return [v]
    return [c for c in v if isinstance(c, _Node)] if isinstance(v, list) else []


def read(path: Path, rules, lod=None) -> PolygonSoup:
    path = Path(path)
    where = str(path)
    soup = PolygonSoup(path, "VRML97")
    soup.crs_field = "no CRS in VRML files"
    nodes, warns = parse(_read_text(path), where)
    for w in warns:
        soup.warnings.add("vrml", w)
    M0 = np.eye(4)
    if rules.up_axis.get("vrml", "y") == "y":
        M0[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    top = [n for n in nodes if isinstance(n, _Node) and n.type not in _NON_GEOMETRY]
    outer: tuple = ()
    objs = top
    if len(top) == 1 and top[0].type in _GROUPS:
        # a single group of groups is a tile: its children are the objects (buildings);
        # a group holding shapes is one object
        g = top[0]
        kids = w_children(g.fields.get("children"))
        if len(kids) > 1 and all(k.type in _GROUPS for k in kids):
            M0 = M0 @ transform_matrix(g) if g.type == "Transform" else M0
            outer = (g.name,) if g.name else ()
            objs = kids
    w = _Walker(soup, rules, where)
    for i, n in enumerate(objs):
        oid = n.name or f"{path.stem}#{i}"
        obj = soup.object(oid, n.type)
        w.walk(n, M0, outer, obj, path.parent)
    return soup
