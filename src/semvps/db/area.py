"""Where a panorama DB is built: a disc, an axis-aligned box or polygons in the scene's local frame.

Everything here is in the *local* frame of the scene (model CRS minus ``Scene.origin_m``,
metres, x east, y north). Constructors convert from WGS84 (GeoJSON, lat/lon centre) and
from model-CRS coordinates through a :class:`~semvps.geo.GeoFrame`.

Polygons follow GeoJSON: each polygon is a list of rings, the first the outer boundary and
the rest holes; containment is the even-odd rule over a polygon's rings, and a point is in
the area when it is in any of the polygons. Points on an edge may go either way.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..geo import GeoFrame, lonlat_to_model
from .layout import DatabaseError

_TOL = 1e-9


def _finite(vals, what: str) -> list[float]:
    try:
        out = [float(v) for v in vals]
    except (TypeError, ValueError):
        raise DatabaseError(f"{what}: expected numbers, got {vals!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise DatabaseError(f"{what}: values must be finite, got {out}")
    return out


def _ring(arr, what: str) -> np.ndarray:
    try:
        r = np.asarray(arr, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatabaseError(f"{what}: expected a list of (x, y) vertices") from None
    if r.ndim != 2 or r.shape[1] < 2 or len(r) < 3:
        raise DatabaseError(f"{what}: expected at least 3 (x, y) vertices, got an array of shape {r.shape}")
    r = r[:, :2]
    if not np.all(np.isfinite(r)):
        raise DatabaseError(f"{what}: vertices must be finite")
    if np.allclose(r[0], r[-1]):
        r = r[:-1]
    if len(r) < 3:
        raise DatabaseError(f"{what}: a ring needs at least 3 distinct vertices")
    return np.ascontiguousarray(r)


def _in_ring(xy: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """Even-odd crossing test of (N, 2) points against one closed ring (K, 2)."""
    x, y = xy[:, 0:1], xy[:, 1:2]
    x0, y0 = ring[:, 0][None], ring[:, 1][None]
    x1, y1 = np.roll(ring[:, 0], -1)[None], np.roll(ring[:, 1], -1)[None]
    straddle = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return (straddle & (x < xc)).sum(axis=1) % 2 == 1


@dataclass(frozen=True)
class Area:
    """A build area in the local frame.

    kind "disc": ``center_xy`` + ``radius_m``; "bbox": ``bbox`` = (xmin, ymin, xmax, ymax);
    "polygon": ``polygons`` = tuple of polygons, each a tuple of rings (outer first, holes
    after), each ring a tuple of (x, y); "clip": ``base`` (another Area) within ``bbox``, both
    boundaries included (one tile of a tiled build). ``source`` says where it came from (for metadata).
    """

    kind: str
    center_xy: tuple[float, float] | None = None
    radius_m: float | None = None
    bbox: tuple[float, float, float, float] | None = None
    polygons: tuple | None = None
    source: str | None = None
    base: "Area | None" = None

    # -- constructors ---------------------------------------------------------------
    @staticmethod
    def disc(center_xy, radius_m: float) -> "Area":
        c = _finite(np.asarray(center_xy, dtype=object).reshape(-1)[:2], "disc centre")
        if len(c) != 2:
            raise DatabaseError(f"disc centre: expected (x, y), got {center_xy!r}")
        (r,) = _finite([radius_m], "disc radius_m")
        if not r > 0:
            raise DatabaseError(f"disc radius_m must be > 0, got {r}")
        return Area("disc", center_xy=(c[0], c[1]), radius_m=r)

    @staticmethod
    def box(xmin: float, ymin: float, xmax: float, ymax: float) -> "Area":
        b = _finite([xmin, ymin, xmax, ymax], "bbox")
        if not (b[0] < b[2] and b[1] < b[3]):
            raise DatabaseError(f"bbox (xmin, ymin, xmax, ymax) = {tuple(b)}: min must be below max")
        return Area("bbox", bbox=tuple(b))

    @staticmethod
    def polygon(rings_or_vertices, source: str | None = None) -> "Area":
        """One polygon: (K, 2) vertices, or a list of rings (outer first, then holes), local frame."""
        arr = rings_or_vertices
        try:
            flat = np.asarray(arr, dtype=np.float64)
            rings = [flat] if flat.ndim == 2 else None
        except (TypeError, ValueError):
            rings = None
        if rings is None:
            rings = list(arr)
        return Area.polygons_local([rings], source)

    @staticmethod
    def polygons_local(polygons, source: str | None = None) -> "Area":
        polys = []
        for pi, rings in enumerate(polygons):
            rs = tuple(tuple(map(tuple, _ring(r, f"polygon {pi} ring {ri}").tolist())) for ri, r in enumerate(rings))
            if not rs:
                raise DatabaseError(f"polygon {pi} has no rings")
            polys.append(rs)
        if not polys:
            raise DatabaseError("area: no polygon given")
        return Area("polygon", polygons=tuple(polys), source=source)

    @staticmethod
    def clipped(base: "Area", xmin: float, ymin: float, xmax: float, ymax: float) -> "Area":
        """``base`` within the box (xmin, ymin, xmax, ymax), edges included (min may equal max)."""
        b = _finite([xmin, ymin, xmax, ymax], "clip bbox")
        if not (b[0] <= b[2] and b[1] <= b[3]):
            raise DatabaseError(f"clip bbox (xmin, ymin, xmax, ymax) = {tuple(b)}: min must not exceed max")
        return Area("clip", bbox=tuple(b), base=Area.coerce(base))

    @staticmethod
    def disc_latlon(lat_deg: float, lon_deg: float, radius_m: float, frame: GeoFrame | None) -> "Area":
        if frame is None:
            raise DatabaseError("a centre in latitude/longitude needs a scene with a CRS (load the model with --crs EPSG:N)")
        p = frame.local_from_latlon(lat_deg, lon_deg)
        return Area.disc(p[:2], radius_m)

    @staticmethod
    def box_model(xmin: float, ymin: float, xmax: float, ymax: float, origin_m) -> "Area":
        """A box in model-CRS metres (as ``load_model``'s ``bbox_m``)."""
        o = np.asarray(origin_m, dtype=float).reshape(-1)
        b = _finite([xmin, ymin, xmax, ymax], "bbox")
        return Area.box(b[0] - o[0], b[1] - o[1], b[2] - o[0], b[3] - o[1])

    @staticmethod
    def from_geojson(geojson: str | Path | dict, frame: GeoFrame | None) -> "Area":
        """Polygon / MultiPolygon geometries (bare, Feature or FeatureCollection), WGS84 lon/lat (RFC 7946)."""
        source = None
        if isinstance(geojson, (str, Path)):
            path = Path(geojson)
            source = str(path)
            try:
                geojson = json.loads(path.read_text())
            except FileNotFoundError:
                raise DatabaseError(f"GeoJSON file {path} not found") from None
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
                raise DatabaseError(f"GeoJSON file {path}: cannot read it as JSON: {e}") from None
        if frame is None:
            raise DatabaseError("a GeoJSON area (WGS84) needs a scene with a CRS (load the model with --crs EPSG:N)")
        where = source or "GeoJSON"
        polys_ll = list(_geojson_polygons(geojson, where))
        if not polys_ll:
            raise DatabaseError(f"{where}: no Polygon or MultiPolygon geometry found")
        polys = []
        for pi, rings in enumerate(polys_ll):
            out = []
            for ri, ring in enumerate(rings):
                try:
                    r = np.asarray(ring, dtype=np.float64)
                except (TypeError, ValueError):
                    raise DatabaseError(f"{where}: polygon {pi} ring {ri}: coordinates must be [lon, lat] numbers") from None
                if r.ndim != 2 or r.shape[1] < 2:
                    raise DatabaseError(f"{where}: polygon {pi} ring {ri}: expected a list of [lon, lat] positions")
                try:
                    e, n = lonlat_to_model(r[:, 0], r[:, 1], frame.crs)
                except ValueError as ex:
                    raise DatabaseError(f"{where}: polygon {pi} ring {ri}: {ex}") from None
                out.append(np.column_stack([np.asarray(e) - frame.origin_m[0], np.asarray(n) - frame.origin_m[1]]))
            polys.append(out)
        return Area.polygons_local(polys, source=source)

    @staticmethod
    def coerce(area: Any, frame: GeoFrame | None = None) -> "Area":
        """An Area; a str/Path (GeoJSON file, WGS84) or GeoJSON dict; or (K, 2) local-frame vertices."""
        if isinstance(area, Area):
            return area
        if isinstance(area, (str, Path)):
            return Area.from_geojson(area, frame)
        if isinstance(area, dict):
            return Area.from_geojson(area, frame)
        if area is None:
            raise DatabaseError("area: give a disc (Area.disc), a box (Area.box), a polygon or a GeoJSON file")
        return Area.polygon(area, source="local vertices")

    # -- geometry -------------------------------------------------------------------
    def bounds(self) -> tuple[float, float, float, float]:
        if self.kind == "disc":
            (cx, cy), r = self.center_xy, self.radius_m
            return (cx - r, cy - r, cx + r, cy + r)
        if self.kind == "bbox":
            return self.bbox
        if self.kind == "clip":
            a, c = self.base.bounds(), self.bbox
            return (max(a[0], c[0]), max(a[1], c[1]), min(a[2], c[2]), min(a[3], c[3]))
        pts = np.array([p for poly in self.polygons for p in poly[0]])
        return (float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max()))

    def contains(self, xy_m) -> np.ndarray:
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        if self.kind == "disc":
            d2 = (xy[:, 0] - self.center_xy[0]) ** 2 + (xy[:, 1] - self.center_xy[1]) ** 2
            return d2 <= self.radius_m**2 + _TOL
        if self.kind == "bbox":
            b = self.bbox
            return (xy[:, 0] >= b[0] - _TOL) & (xy[:, 0] <= b[2] + _TOL) & (xy[:, 1] >= b[1] - _TOL) & (xy[:, 1] <= b[3] + _TOL)
        if self.kind == "clip":
            return Area("bbox", bbox=self.bbox).contains(xy) & self.base.contains(xy)
        out = np.zeros(len(xy), bool)
        for poly in self.polygons:
            inside = np.zeros(len(xy), bool)
            for ring in poly:
                inside ^= _in_ring(xy, np.asarray(ring))
            out |= inside
        return out

    def describe(self) -> str:
        if self.kind == "disc":
            return f"disc of radius {self.radius_m:g} m around local ({self.center_xy[0]:.2f}, {self.center_xy[1]:.2f})"
        b = self.bounds()
        if self.kind == "clip":
            c = self.bbox
            return f"{self.base.describe()}, within local x [{c[0]:.2f}, {c[2]:.2f}], y [{c[1]:.2f}, {c[3]:.2f}]"
        what = "box" if self.kind == "bbox" else f"{len(self.polygons)} polygon(s)" + (f" from {self.source}" if self.source else "")
        return f"{what} over local x [{b[0]:.2f}, {b[2]:.2f}], y [{b[1]:.2f}, {b[3]:.2f}]"

    def to_json(self) -> dict:
        d: dict = {"kind": self.kind, "frame": "local"}
        if self.kind == "disc":
            d.update(center_xy=list(self.center_xy), radius_m=self.radius_m)
        elif self.kind == "bbox":
            d.update(bbox=list(self.bbox))
        elif self.kind == "clip":
            d.update(bbox=list(self.bbox), base=self.base.to_json())
        else:
            d.update(polygons=[[[list(p) for p in ring] for ring in poly] for poly in self.polygons])
        if self.source:
            d["source"] = self.source
        return d

    @staticmethod
    def from_json(d: dict) -> "Area":
        k = d.get("kind")
        if k == "disc":
            return Area.disc(d["center_xy"], d["radius_m"])
        if k == "bbox":
            return Area.box(*d["bbox"])
        if k == "polygon":
            return Area.polygons_local(d["polygons"], d.get("source"))
        if k == "clip":
            return Area.clipped(Area.from_json(d["base"]), *d["bbox"])
        raise DatabaseError(f"unknown area kind {k!r}")


def _geojson_polygons(obj, where: str):
    if not isinstance(obj, dict):
        raise DatabaseError(f"{where}: expected a GeoJSON object")
    t = obj.get("type")
    if t == "FeatureCollection":
        for f in obj.get("features") or []:
            yield from _geojson_polygons(f, where)
    elif t == "Feature":
        g = obj.get("geometry")
        if g is not None:
            yield from _geojson_polygons(g, where)
    elif t == "GeometryCollection":
        for g in obj.get("geometries") or []:
            yield from _geojson_polygons(g, where)
    elif t == "Polygon":
        yield obj.get("coordinates") or []
    elif t == "MultiPolygon":
        yield from obj.get("coordinates") or []
    elif t in ("Point", "MultiPoint", "LineString", "MultiLineString"):
        return
    else:
        raise DatabaseError(f"{where}: unsupported GeoJSON type {t!r} (expected Polygon, MultiPolygon, Feature or FeatureCollection)")
