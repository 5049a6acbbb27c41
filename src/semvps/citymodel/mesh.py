"""OBJ (+MTL), glTF / GLB and PLY -> PolygonSoup, through trimesh.

Each mesh of the file's scene graph (placed by its node transform) is one object, named
by its node. Classes come from the rules' names (b): the material name, the geometry and
node names (not the file name trimesh gives an unnamed mesh); then, as meshes carry no
semantics, the surface type inferred from each polygon's normal (:mod:`.surfaces`: walls,
roofs, undersides, the mesh's own terrain), then the default. Textures: OBJ ``map_Kd`` of the
MTL files the OBJ names and glTF ``baseColorTexture`` image URIs are looked up for labelled
twins (a); trimesh's UVs are v-up (it flips glTF's).

Axes: glTF is Y-up by specification and is turned into the Z-up model frame
((x, y, z) -> (x, -z, y)); OBJ and PLY are taken as Z-up (as city-model exports are).
``[geometry] up_axis_*`` in the rules changes either. Meshes have no CRS: pass ``crs=``.
"""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import numpy as np

from ..errors import ModelError
from .soup import PolygonSoup

_YUP = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


def _obj_textures(path: Path) -> dict[str, str]:
    """OBJ -> {material name: map_Kd path} from the MTL files it names."""
    out: dict[str, str] = {}
    try:
        with open(path, "rb") as f:
            libs = [ln.split(None, 1)[1].strip() for ln in (x.decode("utf-8", "replace") for x in f)
                    if ln.startswith("mtllib") and len(ln.split(None, 1)) == 2]
    except OSError:
        return out
    for lib in libs:
        mp = path.parent / lib
        try:
            text = mp.read_text(encoding="utf-8", errors="replace")
        except OSError:
            continue
        cur = None
        for ln in text.splitlines():
            parts = ln.strip().split()
            if not parts:
                continue
            if parts[0] == "newmtl" and len(parts) > 1:
                cur = " ".join(parts[1:])
            elif parts[0] == "map_Kd" and cur is not None and len(parts) > 1:
                out[cur] = parts[-1]
    return out


def _gltf_json(path: Path) -> dict | None:
    try:
        raw = path.read_bytes()
    except OSError:
        return None
    try:
        if raw[:4] == b"glTF":
            if len(raw) < 20:
                return None
            n, kind = struct.unpack_from("<II", raw, 12)
            if kind != 0x4E4F534A:
                return None
            return json.loads(raw[20:20 + n].decode("utf-8"))
        return json.loads(raw.decode("utf-8"))
    except (ValueError, UnicodeDecodeError, struct.error):
        return None


def _gltf_textures(path: Path) -> dict[str, str]:
    """glTF -> {material name: base colour image uri (or image name)}."""
    doc = _gltf_json(path)
    out: dict[str, str] = {}
    if not isinstance(doc, dict):
        return out
    try:
        mats, texs, imgs = doc.get("materials", []), doc.get("textures", []), doc.get("images", [])
        for m in mats:
            name = m.get("name")
            bct = (m.get("pbrMetallicRoughness") or {}).get("baseColorTexture")
            if not name or not bct:
                continue
            src = texs[bct["index"]].get("source")
            img = imgs[src]
            uri = img.get("uri")
            if uri and not uri.startswith("data:"):
                out[name] = uri
            elif img.get("name"):
                out[name] = img["name"]
    except (KeyError, IndexError, TypeError, AttributeError):
        pass
    return out


def read(path: Path, rules, lod=None) -> PolygonSoup:
    import trimesh

    path = Path(path)
    where = str(path)
    ext = path.suffix.lower()
    fmt = {".obj": "obj", ".gltf": "gltf", ".glb": "gltf", ".ply": "ply"}.get(ext)
    if fmt is None:
        with open(path, "rb") as f:
            head = f.read(4)
        fmt = "gltf" if head == b"glTF" else "ply" if head[:3] == b"ply" else None
        if fmt is None:
            raise ModelError(f"{where}: unknown mesh format")
    soup = PolygonSoup(path, {"obj": "OBJ", "gltf": "glTF", "ply": "PLY"}[fmt])
    soup.crs_field = f"no CRS in {soup.fmt} files"
    try:
        ftype = ext.lstrip(".") if ext in (".obj", ".gltf", ".glb", ".ply") else ("glb" if fmt == "gltf" else fmt)
        scene = trimesh.load(str(path), force="scene", file_type=ftype)
    except Exception as e:  # trimesh raises many kinds on damaged files; the contract is ModelError
        raise ModelError(f"{where}: cannot be read as {soup.fmt} ({type(e).__name__}: {e})") from None
    texmap = _obj_textures(path) if fmt == "obj" else _gltf_textures(path) if fmt == "gltf" else {}
    R = _YUP if rules.up_axis.get(fmt, "z") == "y" else np.eye(3)
    try:
        nodes = list(scene.graph.nodes_geometry)
    except Exception as e:
        raise ModelError(f"{where}: broken scene graph ({type(e).__name__}: {e})") from None
    file_names = {path.name, path.stem}
    for node in nodes:
        T, gname = scene.graph[node]
        geom = scene.geometry.get(gname)
        if not isinstance(geom, trimesh.Trimesh) or not len(geom.faces):
            continue
        V = np.asarray(geom.vertices, dtype=np.float64)
        V = (V @ T[:3, :3].T + T[:3, 3]) @ R.T
        F = np.asarray(geom.faces, dtype=np.int64)
        obj = soup.object(str(node), "Mesh")
        vb = soup.add_vertices(V)
        vis = geom.visual
        mat = getattr(vis, "material", None)
        mname = getattr(mat, "name", None) if mat is not None else None
        tex = -1
        uvidx = None
        tref = texmap.get(mname) if mname else None
        if tref:
            tex = soup.texture_id(tref, path.parent, str(node))
            uv = getattr(vis, "uv", None)
            if uv is not None and len(uv) == len(V):
                ub = soup.add_uvs(np.asarray(uv, dtype=np.float64)[:, :2])
                uvidx = (F + ub).reshape(-1)
        # trimesh names an unnamed mesh after the file ("roof_export.obj"): that names the
        # file, not the surface, and is no name for the rules
        names = tuple(dict.fromkeys(n for n in (str(gname), str(node))
                                    if n and not re.fullmatch(r"geometry_\d+", n) and n not in file_names))
        soup.add_faces((F + vb).reshape(-1), np.full(len(F), 3), obj, soup.type_id("Mesh"), -1,
                       soup.material_id(mname) if mname else -1, tex, uvidx, soup.names_id(names))
    return soup
