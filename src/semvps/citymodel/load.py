"""Load real city models into a labelled :class:`~semvps.citymodel.scene.Scene`.

``load_model(paths, crs=None, lod=None, rules=None, bbox_m=None, class_set=None) -> LoadedModel(scene, report)``

Formats, by extension and then by content:

- CityJSON 1.0 / 1.1 / 2.0 (``.json``, ``.city.json``) and CityJSON Lines (``.jsonl``):
  :mod:`.cityjson`;
- CityGML 1.0 / 2.0 (``.gml``, ``.xml``): :mod:`.citygml`;
- OBJ (+MTL), glTF / GLB, PLY through trimesh: :mod:`.mesh`;
- VRML97 (``.wrl``, ``.wrz``, gzip or plain): :mod:`.vrml`;
- a folder: every model file in it (not recursive), concatenated as tiles into one Scene
  with a common origin and CRS.

Every reader collects polygons (rings of vertices in the model CRS, with their semantic
type, material, texture and UVs) into a :class:`~.soup.PolygonSoup`; the shared back end
(:mod:`.builder`) validates them, triangulates them (:mod:`.triangulate`: Newell normal ->
best-fit plane -> mapbox_earcut with holes -> back to 3D), types untyped building and mesh
surfaces from their normals (:mod:`.surfaces`), labels them (:mod:`.labels`) and builds the
Scene in a local frame around a rounded origin near the model's centre
(``floor(centre / 100 m) * 100 m`` in x and y, 0 in z unless the model lies more than 1 km
from height 0), so that float32 copies of the geometry stay exact to well under a
millimetre. This module only dispatches files to readers and puts the parts together.

**Untyped meshes** (OBJ / glTF / PLY / VRML without semantics) are buildings: each surface
gets a wall / roof / ground type from its normal, so the rules label walls like CityGML
walls (``stone`` in the shipped rules) unless its material or name says otherwise; a mesh
whose up-facing surfaces at its lowest level span its extent keeps them as its terrain
(type ``TINRelief``). The report's ``surface_types`` says how each surface was typed.

**Ground.** A model without any terrain-like object (relief, land use, roads, water, a
mesh's own terrain) gets a ground surface: a TIN through the buildings' base points (so it
follows a sloping site), reaching ``[geometry] ground_margin_m`` (1 km) beyond the model's
bounding box, labelled ``others`` (``ground`` in the coarse class set; object id -1); with
fewer than 3 objects, a flat quad at the lowest vertex. Rays below the horizon must hit
something: without it, a camera between buildings would see "sky" on the street. A mesh
(OBJ / glTF / PLY / VRML: one mesh for a district, or grouped by material) is split into
buildings by connectivity for this, and its base points are the bottoms of its walls
(:mod:`.ground`). ``terrain=DTM.tif`` uses a terrain raster as the ground instead
(:mod:`.terrain`); ``report.ground`` says how the ground was made. ``[geometry] add_ground`` in the
rules ("auto", "always", "never") controls it; the report says when it was added.

Bad input never raises anything but :class:`ModelError` (a ``ValueError``) naming the file
and the field; damage that leaves the rest readable (a polygon with NaN vertices or
indices out of range, a missing texture) is skipped and counted in the report's warnings,
which name the file and the object.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import ModelError  # defined there, re-exported here
from . import citygml, cityjson, mesh, vrml
from .builder import LabelCache, assemble, build_part, choose_origin, ground_class, has_terrain
from .ground import GroundInfo, ground_surface
from .crs import resolve_crs
from .labels import load_rules
from .report import LoadedModel, ModelReport
from .soup import PackedSoup, PolygonSoup, Warnings, read_model_bytes
from .triangulate import triangulate_polygon

# The back end lives in .crs, .soup, .triangulate, .surfaces, .builder, .report;
# these names are re-exported here for callers of ``semvps.citymodel.load``.
__all__ = ["ModelError", "ModelReport", "LoadedModel", "PolygonSoup", "Warnings", "load_model", "read_soup",
           "read_model_bytes", "triangulate_polygon", "resolve_crs"]

_READERS = {"cityjson": cityjson, "citygml": citygml, "mesh": mesh, "vrml": vrml}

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
    mod = _READERS[kind]
    try:
        return mod.read(path, rules=rules, lod=lod)
    except ModelError:
        raise
    except RecursionError:
        raise ModelError(f"{path}: structure nested too deeply to read") from None
    except (ValueError, TypeError, KeyError, IndexError, AttributeError, OverflowError, UnicodeError, OSError, EOFError) as e:
        raise ModelError(f"{path}: cannot be read as {kind} ({type(e).__name__}: {e})") from None



def load_model(paths, crs: str | None = None, lod=None, rules=None, bbox_m=None, class_set: str | None = None,
               terrain=None) -> LoadedModel:
    """Read city model file(s) or a folder of tiles into one labelled Scene and a report.

    paths:  a file, a folder (every model file in it), or a list of them.
    crs:    the model CRS when the file has none, or to override it ("EPSG:7415",
            "urn:ogc:def:crs:EPSG::28992", ...; the horizontal part is used). "local" loads
            a file without CRS as a purely local scene (``Scene.crs`` None).
    lod:    LoD to read from CityJSON / CityGML (2, "2.2", ...); default: the highest each
            object has. Objects without it are left out (counted in the warnings).
    rules:  a rules TOML path, dict or MaterialRules; default the shipped rules of
            ``class_set``.
    class_set: name of the class set to label with ("materials", the paper's six, the
            default; "coarse"; "fine"): picks the shipped rules for it, and the shipped
            sections a user's rules file leaves out (see :func:`.labels.load_rules`).
    bbox_m: (xmin, ymin, xmax, ymax) or (xmin, ymin, zmin, xmax, ymax, zmax) in the model
            CRS: keep only objects whose bounding box intersects it.
    terrain: a GeoTIFF DTM (any CRS) to use as the ground (:mod:`.terrain`): reprojected to
            the model's CRS, triangulated over the model's extent, labelled as the added
            ground; no TIN is guessed then.
    """
    rules = load_rules(rules, class_set=class_set)
    files = _expand(paths)
    terrain_file = None if terrain is None else Path(terrain)
    if terrain_file is not None and not terrain_file.is_file():
        raise ModelError(f"terrain {terrain_file}: no such file")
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
    packs: list[PackedSoup] = []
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
        raise ModelError(f"{', '.join(map(str, files))}: no usable surfaces"
                         + (" inside bbox_m" if box is not None else "")
                         + (f" ({detail})" if detail else ""))
    origin = choose_origin(lo, hi)
    cache = LabelCache(rules)
    parts = []
    obj_offset = 0
    multi = len(packs) > 1
    for pk in packs:
        part = build_part(pk, rules, origin, cache, report, obj_offset)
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
    scene = assemble(parts, origin, scene_crs, rules, cache.textures, name)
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
    # ground: terrain objects / surfaces in the files, or a mesh's own terrain (.surfaces)
    terrain = any(has_terrain(pk) for pk in packs) or any(p.get("terrain", False) for p in parts)
    ground = GroundInfo("own terrain" if terrain else "none")
    if terrain_file is not None:
        from .terrain import terrain_part

        if terrain:
            warnings.add("terrain", f"{files[0]}: the model has its own terrain; the terrain file {terrain_file} is added too")
        g, ground = terrain_part(terrain_file, scene_crs, mlo, mhi, origin, ground_class(rules), rules.ground_margin_m)
        parts.append(g)
        scene = assemble(parts, origin, scene_crs, rules, cache.textures, name)
        report.ground_added = True
    elif rules.add_ground == "always" or (rules.add_ground == "auto" and not terrain):
        g, ground = ground_surface(parts, mlo, mhi, rules.ground_margin_m, origin, ground_class(rules))
        parts.append(g)
        scene = assemble(parts, origin, scene_crs, rules, cache.textures, name)
        report.ground_added = True
    report.ground = ground.to_dict()
    report.missing_textures = sorted({t for pk in packs for t, m in zip(pk.soup.textures, pk.soup.texture_missing) if m})
    report.label_textures = list(cache.paths)
    report.warning_counts = dict(warnings.counts)
    report.warnings = warnings.lines()
    return LoadedModel(scene, report)
