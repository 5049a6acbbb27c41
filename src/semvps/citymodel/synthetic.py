"""Synthetic labelled cities: a mapping office's *model* and the *reality* a phone sees.

Three presets follow the paper's test locations (§4.1, Tables II-IV):

``street``  high-rise along wide streets (20-30 m) with distinctive materials that differ
            building to building: glass curtain walls, metal panel bands, stone podiums
            under setback towers (Loc. 2).
``foliage`` a campus of similar medium-rise buildings (15-40 m) with many trees along
            its roads and in open lots, obscuring the skyline (Loc. 1).
``alley``   long narrow alleys (4-7 m) between symmetric rows of similar buildings with
            similar materials, mostly stone with window bands (Loc. 3).

The *model* holds buildings (walls tiled by labelled facade panels, roofs) and a ground
plane.  The *reality* is the model plus trees, pedestrians and vehicles, and with a share
of its facades' materials changed (paper Table IV: the city model is out of date).  The
model's faces come first in the reality, in the same order and with the same vertices, so
``reality.faces[:model.n_faces] == model.faces``.

Object ids (``Scene.face_object``):

* buildings ``0 .. len(buildings) - 1`` (the index in ``SyntheticCity.buildings``)
* ground ``GROUND_ID`` (-1)
* trees ``TREE_ID_MIN .. TREE_ID_MAX`` (500 000 .. 999 999)
* pedestrians and vehicles ``>= DYNAMIC_ID_MIN`` (1 000 000), so callers can void them

Coordinates are local ENU metres around ``SYNTHETIC_ORIGIN_M`` in ``SYNTHETIC_CRS``;
local (0, 0) is the city centre and the ground is z = 0.  Everything is drawn from a
``numpy.random.Generator`` seeded by (seed, preset): the same call gives byte-identical
arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np

from ..classes import FOLIAGE, GLASS, MATERIALS, METAL, OTHERS, STONE
from ..geo import SYNTHETIC_CRS, SYNTHETIC_ORIGIN_M
from .scene import Scene

#: face_object of the ground plane.
GROUND_ID = -1
#: face_object range of trees (inclusive).
TREE_ID_MIN = 500_000
TREE_ID_MAX = 999_999
#: face_object of pedestrians and vehicles start here (dynamic objects: absent from any map).
DYNAMIC_ID_MIN = 1_000_000
#: How far the ground plane extends beyond the city on every side.
GROUND_MARGIN_M = 300.0


def is_building_id(face_object: np.ndarray) -> np.ndarray:
    o = np.asarray(face_object)
    return (o >= 0) & (o < TREE_ID_MIN)


def is_tree_id(face_object: np.ndarray) -> np.ndarray:
    o = np.asarray(face_object)
    return (o >= TREE_ID_MIN) & (o <= TREE_ID_MAX)


def is_dynamic_id(face_object: np.ndarray) -> np.ndarray:
    return np.asarray(face_object) >= DYNAMIC_ID_MIN


class Preset(StrEnum):
    STREET = "street"
    FOLIAGE = "foliage"
    ALLEY = "alley"


class FacadeStyle(StrEnum):
    """How a building's walls are divided into material panels."""

    STONE_RIBBON = "stone_ribbon"  # glass window bands between stone spandrels
    METAL_RIBBON = "metal_ribbon"  # glass window bands between metal panel spandrels
    CURTAIN = "curtain"  # glass curtain wall, thin metal mullions, metal parapet
    METAL_PANEL = "metal_panel"  # metal cladding with vertical glass slits
    PUNCHED = "punched"  # stone wall with punched windows


_STYLES = tuple(FacadeStyle)

Range = tuple[float, float]


@dataclass(frozen=True)
class CityParams:
    """The numbers behind one preset (lengths in metres, ranges are (min, max)).

    The street grid is axis-aligned: ``street_width_m`` is for the streets that run along
    x (east-west, between block rows), ``cross_street_width_m`` for those along y.
    """

    size_m: float  # default side of the (square) city, border streets included
    street_width_m: Range  # streets along x
    cross_street_width_m: Range  # streets along y
    block_length_m: Range  # block extent along x
    block_depth_m: Range  # block extent along y
    lot_size_m: Range  # target lot side when a block is split into lots
    lot_gap_m: Range  # open gap between neighbouring lots of a block (0: party walls)
    setback_m: Range  # footprint inset from its lot's edge
    height_m: Range  # building top above ground (log-uniform)
    podium_height_m: Range  # podium top for podium+tower buildings
    tower_inset_m: Range  # tower footprint inset from the podium edge, per side
    shape_weights: tuple[float, float, float]  # rectangle, L-shape, podium+tower
    style_weights: tuple[float, ...]  # over FacadeStyle (order of the enum)
    distinct_styles: bool  # redraw a style equal to the previous lot's (distinctive streets)
    symmetric: bool  # same lot rhythm, heights and styles in every block row (alleys)
    height_jitter_m: float  # symmetric rows: per-building height jitter
    floor_height_m: Range
    spandrel_frac: Range  # ribbon facades: spandrel share of a storey's height
    ground_storey_m: Range  # shopfront / lobby storey
    roof_stone_prob: float  # roof class STONE with this probability, else OTHERS
    open_lot_fraction: float  # lots left open (plazas, lawns)
    open_lot_tree_spacing_m: float  # jittered grid of trees in open lots ...
    open_lot_tree_prob: float  # ... each kept with this probability
    street_tree_spacing_m: float  # trees along both sides of every street ...
    street_tree_prob: float  # ... each kept with this probability
    crown_radius_m: Range
    sidewalk_m: float  # sidewalk width (at most 30 % of a street's width)
    pedestrians_per_100m: float  # per 100 m of street length
    vehicles_per_100m: float
    vehicle_min_street_m: float  # no vehicles in narrower streets
    change_rate: float  # share of exposed facades whose materials changed in reality


PRESETS: dict[Preset, CityParams] = {
    Preset.STREET: CityParams(
        size_m=250.0, street_width_m=(20.0, 30.0), cross_street_width_m=(20.0, 30.0),
        block_length_m=(55.0, 80.0), block_depth_m=(55.0, 80.0), lot_size_m=(26.0, 40.0), lot_gap_m=(2.0, 8.0),
        setback_m=(0.5, 3.0), height_m=(30.0, 150.0), podium_height_m=(10.0, 22.0), tower_inset_m=(3.0, 8.0),
        shape_weights=(0.3, 0.25, 0.45), style_weights=(0.2, 0.2, 0.3, 0.2, 0.1), distinct_styles=True,
        symmetric=False, height_jitter_m=0.0, floor_height_m=(3.4, 4.2), spandrel_frac=(0.3, 0.5), ground_storey_m=(4.5, 6.0),
        roof_stone_prob=0.3, open_lot_fraction=0.06, open_lot_tree_spacing_m=9.0, open_lot_tree_prob=0.35,
        street_tree_spacing_m=14.0, street_tree_prob=0.4, crown_radius_m=(2.0, 3.5), sidewalk_m=4.0,
        pedestrians_per_100m=6.0, vehicles_per_100m=3.0, vehicle_min_street_m=7.0, change_rate=0.12,
    ),
    Preset.FOLIAGE: CityParams(
        size_m=250.0, street_width_m=(10.0, 16.0), cross_street_width_m=(10.0, 16.0),
        block_length_m=(50.0, 70.0), block_depth_m=(50.0, 70.0), lot_size_m=(24.0, 34.0), lot_gap_m=(7.0, 14.0),
        setback_m=(3.0, 7.0), height_m=(15.0, 40.0), podium_height_m=(10.0, 15.0), tower_inset_m=(3.0, 6.0),
        shape_weights=(0.6, 0.4, 0.0), style_weights=(0.6, 0.1, 0.0, 0.05, 0.25), distinct_styles=False,
        symmetric=False, height_jitter_m=0.0, floor_height_m=(3.4, 3.8), spandrel_frac=(0.4, 0.6), ground_storey_m=(3.8, 4.5),
        roof_stone_prob=0.2, open_lot_fraction=0.15, open_lot_tree_spacing_m=7.0, open_lot_tree_prob=0.7,
        street_tree_spacing_m=8.0, street_tree_prob=0.9, crown_radius_m=(2.5, 4.5), sidewalk_m=3.0,
        pedestrians_per_100m=3.0, vehicles_per_100m=1.5, vehicle_min_street_m=7.0, change_rate=0.15,
    ),
    Preset.ALLEY: CityParams(
        size_m=250.0, street_width_m=(4.0, 7.0), cross_street_width_m=(6.0, 9.0),
        block_length_m=(90.0, 130.0), block_depth_m=(18.0, 26.0), lot_size_m=(14.0, 20.0), lot_gap_m=(0.0, 0.0),
        setback_m=(0.0, 0.5), height_m=(30.0, 60.0), podium_height_m=(10.0, 15.0), tower_inset_m=(2.0, 4.0),
        shape_weights=(0.9, 0.1, 0.0), style_weights=(0.85, 0.1, 0.0, 0.0, 0.05), distinct_styles=False,
        symmetric=True, height_jitter_m=2.0, floor_height_m=(3.0, 3.4), spandrel_frac=(0.5, 0.65), ground_storey_m=(3.5, 4.2),
        roof_stone_prob=0.5, open_lot_fraction=0.0, open_lot_tree_spacing_m=7.0, open_lot_tree_prob=0.0,
        street_tree_spacing_m=12.0, street_tree_prob=0.03, crown_radius_m=(1.5, 2.5), sidewalk_m=1.5,
        pedestrians_per_100m=5.0, vehicles_per_100m=0.6, vehicle_min_street_m=6.5, change_rate=0.18,
    ),
}

_PRESET_SALT = {Preset.STREET: 101, Preset.FOLIAGE: 202, Preset.ALLEY: 303}


# --------------------------------------------------------------------------------------
# public records


@dataclass
class Building:
    """One extruded prism: ``footprint_m`` (K, 2) CCW polygon in local ENU, walls from
    ``base_m`` to ``base_m + height_m`` (a tower on a podium has ``base_m`` = podium top and
    shares the podium's ``group_id``)."""

    footprint_m: np.ndarray
    base_m: float
    height_m: float
    object_id: int
    group_id: int = -1
    style: FacadeStyle = FacadeStyle.STONE_RIBBON
    roof_class: int = OTHERS

    @property
    def top_m(self) -> float:
        return self.base_m + self.height_m


@dataclass(frozen=True)
class Wall:
    """A facade: the vertical rectangle over footprint edge ``edge`` of ``buildings[building]``
    (from vertex ``edge`` to ``edge + 1``), outward to the right of p0 -> p1."""

    index: int
    building: int
    edge: int
    p0_m: tuple[float, float]
    p1_m: tuple[float, float]
    z0_m: float
    z1_m: float
    exposed: bool  # not entirely hidden behind a neighbour (party walls are not)
    changed: bool  # its materials differ in reality

    @property
    def length_m(self) -> float:
        return math.hypot(self.p1_m[0] - self.p0_m[0], self.p1_m[1] - self.p0_m[1])


@dataclass(frozen=True)
class Street:
    """An axis-aligned street strip: along x (``axis`` 0, centre line y = ``center_m``) or
    along y (``axis`` 1, centre line x = ``center_m``), from ``start_m`` to ``end_m``."""

    axis: int
    center_m: float
    width_m: float
    start_m: float
    end_m: float

    @property
    def start_xy(self) -> np.ndarray:
        return np.array([self.start_m, self.center_m] if self.axis == 0 else [self.center_m, self.start_m])

    @property
    def end_xy(self) -> np.ndarray:
        return np.array([self.end_m, self.center_m] if self.axis == 0 else [self.center_m, self.end_m])

    @property
    def direction(self) -> np.ndarray:
        return np.array([1.0, 0.0]) if self.axis == 0 else np.array([0.0, 1.0])

    @property
    def length_m(self) -> float:
        return self.end_m - self.start_m

    @property
    def rect_m(self) -> np.ndarray:
        """[[xmin, ymin], [xmax, ymax]]."""
        lo, hi = self.center_m - self.width_m / 2, self.center_m + self.width_m / 2
        if self.axis == 0:
            return np.array([[self.start_m, lo], [self.end_m, hi]])
        return np.array([[lo, self.start_m], [hi, self.end_m]])

    def contains(self, xy_m: np.ndarray) -> np.ndarray:
        r = self.rect_m
        p = np.asarray(xy_m, dtype=float).reshape(-1, 2)
        return np.all((p >= r[0]) & (p <= r[1]), axis=1)


@dataclass(frozen=True)
class Tree:
    xy_m: tuple[float, float]
    trunk_radius_m: float
    crown_radius_m: float
    crown_base_m: float
    crown_top_m: float
    object_id: int


@dataclass(frozen=True)
class DynamicObject:
    kind: str  # "pedestrian" or "vehicle"
    center_m: tuple[float, float]
    size_m: tuple[float, float, float]  # along yaw, across, up
    yaw_deg: float  # direction of the long side, counter-clockwise from +x (east)
    object_id: int

    @property
    def radius_m(self) -> float:
        return 0.5 * math.hypot(self.size_m[0], self.size_m[1])


@dataclass
class SyntheticCity:
    """A generated city: the mapping office's ``model`` and the ``reality`` (model + trees +
    pedestrians/vehicles, some facades re-clad).  ``walls[i]`` is the facade whose model faces
    have ``model_face_wall == i`` (the same faces lead the reality); ``street_axes`` and
    ``open_spaces_m`` are where a camera may stand."""

    preset: Preset
    seed: int
    params: CityParams
    model: Scene
    reality: Scene
    buildings: list[Building]
    walls: list[Wall]
    model_face_wall: np.ndarray  # (model.n_faces,) int32 wall index per model face, -1 = roof/ground
    street_axes: list[Street]
    open_spaces_m: list[np.ndarray]  # (2, 2) rectangles of open lots (plazas, lawns)
    trees: list[Tree]
    dynamic_objects: list[DynamicObject]
    extent_m: np.ndarray  # [[xmin, ymin], [xmax, ymax]]
    #: the terrain's grade (dz/dx, dz/dy): (0, 0) for a flat city; the ground is z = gx x + gy y
    grade: tuple[float, float] = (0.0, 0.0)
    _edges: np.ndarray = field(init=False, repr=False)  # (E, 2, 2) all footprint edges

    def __post_init__(self) -> None:
        self._edges = _footprint_edges(self.buildings)

    def ground_height_m(self, xy_m: np.ndarray) -> np.ndarray:
        """(N, 2) -> (N,) height of the terrain (local frame)."""
        p = np.asarray(xy_m, dtype=float).reshape(-1, 2)
        return p[:, 0] * self.grade[0] + p[:, 1] * self.grade[1]

    @property
    def changed_walls(self) -> list[Wall]:
        return [w for w in self.walls if w.changed]

    def inside_building(self, xy_m: np.ndarray) -> np.ndarray:
        """(N, 2) -> (N,) bool: inside any footprint (exact even-odd test; points exactly on
        an edge may go either way)."""
        return _inside_any(self.buildings, np.asarray(xy_m, dtype=float).reshape(-1, 2))

    def facade_distance_m(self, xy_m: np.ndarray) -> np.ndarray:
        """(N, 2) -> (N,) horizontal distance to the nearest footprint edge (inf if none)."""
        p = np.asarray(xy_m, dtype=float).reshape(-1, 2)
        if not len(self._edges):
            return np.full(len(p), np.inf)
        return _segment_distance(p, self._edges).min(axis=1)

    def under_tree(self, xy_m: np.ndarray, clearance_m: float = 0.5) -> np.ndarray:
        """(N, 2) -> (N,) bool: within a crown's radius (+ clearance) of a tree."""
        p = np.asarray(xy_m, dtype=float).reshape(-1, 2)
        if not self.trees:
            return np.zeros(len(p), dtype=bool)
        c = np.array([t.xy_m for t in self.trees])
        r = np.array([t.crown_radius_m for t in self.trees]) + clearance_m
        return (np.linalg.norm(p[:, None] - c[None], axis=2) < r[None]).any(axis=1)

    def near_dynamic(self, xy_m: np.ndarray, clearance_m: float = 0.5) -> np.ndarray:
        """(N, 2) -> (N,) bool: within a pedestrian's or vehicle's bounding circle (+ clearance)."""
        p = np.asarray(xy_m, dtype=float).reshape(-1, 2)
        if not self.dynamic_objects:
            return np.zeros(len(p), dtype=bool)
        c = np.array([d.center_m for d in self.dynamic_objects])
        r = np.array([d.radius_m for d in self.dynamic_objects]) + clearance_m
        return (np.linalg.norm(p[:, None] - c[None], axis=2) < r[None]).any(axis=1)

    def sample_street_position(self, rng: np.random.Generator, margin_m: float = 1.0, avoid_trees: bool = True,
                               include_open_spaces: bool = True, edge_clearance_m: float = 20.0,
                               max_tries: int = 2000) -> np.ndarray:
        """A random (x, y) on a street (or open lot), >= ``margin_m`` from every facade, clear
        of pedestrians and vehicles by ``margin_m`` and, if it can be, not under a tree crown.

        Positions keep ``edge_clearance_m`` from the city's outer edge (reduced where the city
        is too small) so that a camera there sees buildings rather than the open ground beyond.
        """
        m = float(margin_m)
        if not m >= 0:
            raise ValueError(f"margin_m must be >= 0, got {margin_m}")
        size = self.extent_m[1] - self.extent_m[0]
        e = np.minimum(float(edge_clearance_m), 0.25 * size)
        box = self.extent_m + np.array([e, -e])
        rects = [s.rect_m + np.array([[0.0, m], [0.0, -m]]) if s.axis == 0 else s.rect_m + np.array([[m, 0.0], [-m, 0.0]])
                 for s in self.street_axes]
        if include_open_spaces:
            rects += [r + np.array([[m, m], [-m, -m]]) for r in self.open_spaces_m]
        rects = [np.stack([np.maximum(r[0], box[0]), np.minimum(r[1], box[1])]) for r in rects]
        rects = [r for r in rects if np.all(r[1] > r[0])]
        if not rects:
            raise ValueError(f"no street is wider than 2 x margin_m = {2 * m} m")
        r = np.array(rects)
        area = np.prod(r[:, 1] - r[:, 0], axis=1)
        prob = area / area.sum()
        fallback = None
        for _ in range(max_tries):
            k = int(rng.choice(len(r), p=prob))
            p = r[k, 0] + rng.random(2) * (r[k, 1] - r[k, 0])
            if self.inside_building(p)[0] or self.facade_distance_m(p)[0] < m or self.near_dynamic(p, m)[0]:
                continue
            if avoid_trees and self.under_tree(p)[0]:
                if fallback is None:
                    fallback = p
                continue
            return p
        if fallback is not None:
            return fallback
        raise RuntimeError(f"no street position {m} m clear of facades and traffic after {max_tries} tries")


# --------------------------------------------------------------------------------------
# geometry helpers


def _footprint_edges(buildings: list[Building]) -> np.ndarray:
    """(E, 2, 2) every footprint edge of every building."""
    if not buildings:
        return np.zeros((0, 2, 2))
    return np.concatenate([np.stack([b.footprint_m, np.roll(b.footprint_m, -1, axis=0)], axis=1) for b in buildings])


def _inside_any(buildings: list[Building], p: np.ndarray) -> np.ndarray:
    out = np.zeros(len(p), dtype=bool)
    for b in buildings:
        lo, hi = b.footprint_m.min(0), b.footprint_m.max(0)
        m = ~out & np.all((p >= lo) & (p <= hi), axis=1)
        if m.any():
            out[np.flatnonzero(m)] = _points_in_polygon(p[m], b.footprint_m)
    return out


def _points_in_polygon(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    x, y = p[:, 0:1], p[:, 1:2]
    x0, y0 = poly[None, :, 0], poly[None, :, 1]
    q = np.roll(poly, -1, axis=0)
    x1, y1 = q[None, :, 0], q[None, :, 1]
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return (crosses & (x < xi)).sum(axis=1) % 2 == 1


def _segment_distance(p: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """(N, 2) points, (E, 2, 2) segments -> (N, E) distances."""
    a, b = seg[None, :, 0], seg[None, :, 1]
    d = b - a
    dd = np.maximum((d * d).sum(-1), 1e-300)
    t = np.clip(((p[:, None] - a) * d).sum(-1) / dd, 0.0, 1.0)
    c = a + t[..., None] * d
    return np.linalg.norm(p[:, None] - c, axis=-1)


def _polygon_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _triangulate(poly: np.ndarray) -> np.ndarray:
    """Ear clipping of a simple CCW polygon -> (K-2, 3) vertex indices (CCW)."""
    idx = list(range(len(poly)))
    tris: list[tuple[int, int, int]] = []

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    guard = 0
    while len(idx) > 3:
        guard += 1
        if guard > 10 * len(poly) ** 2:
            raise ValueError("footprint polygon is not simple / not CCW")
        n = len(idx)
        for k in range(n):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % n]
            a, b, c = poly[i0], poly[i1], poly[i2]
            if cross(a, b, c) <= 1e-12:
                continue
            ok = True
            for j in idx:
                if j in (i0, i1, i2):
                    continue
                q = poly[j]
                if cross(a, b, q) >= -1e-12 and cross(b, c, q) >= -1e-12 and cross(c, a, q) >= -1e-12:
                    ok = False
                    break
            if ok:
                tris.append((i0, i1, i2))
                idx.pop(k)
                break
        else:
            raise ValueError("footprint polygon is not simple / not CCW")
    tris.append((idx[0], idx[1], idx[2]))
    return np.array(tris, dtype=np.int64)


def _rect(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)


def _l_shape(rect: np.ndarray, corner: int, fa: float, fb: float) -> np.ndarray:
    """Cut a rectangular notch out of corner ``corner`` of a CCW rectangle (still CCW)."""
    v = rect[corner]
    prev, nxt = rect[corner - 1], rect[(corner + 1) % 4]
    a = (prev - v) * fa
    b = (nxt - v) * fb
    pts = []
    for k in range(4):
        if k == corner:
            pts += [v + a, v + a + b, v + b]
        else:
            pts.append(rect[k])
    return np.array(pts)


class _Mesh:
    def __init__(self) -> None:
        self.v: list[np.ndarray] = []
        self.f: list[np.ndarray] = []
        self.c: list[np.ndarray] = []
        self.o: list[np.ndarray] = []
        self.w: list[np.ndarray] = []
        self.nv = 0

    def add(self, verts: np.ndarray, faces: np.ndarray, cls, obj: int, wall: int = -1) -> None:
        verts = np.asarray(verts, dtype=float).reshape(-1, 3)
        faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        self.v.append(verts)
        self.f.append(faces + self.nv)
        self.nv += len(verts)
        self.c.append(np.broadcast_to(np.asarray(cls, dtype=np.uint8), (len(faces),)).copy())
        self.o.append(np.full(len(faces), obj, dtype=np.int32))
        self.w.append(np.full(len(faces), wall, dtype=np.int32))

    def add_quads(self, corners: np.ndarray, cls: np.ndarray, obj: int, wall: int = -1) -> None:
        """(Q, 4, 3) CCW quads (seen from the front) -> 2 triangles each."""
        q = len(corners)
        base = 4 * np.arange(q)[:, None]
        faces = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], axis=1).reshape(-1, 3)
        self.add(corners.reshape(-1, 3), faces, np.repeat(np.asarray(cls, dtype=np.uint8), 2), obj, wall)

    def arrays(self):
        if not self.f:
            return (np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.uint8), np.zeros(0, np.int32),
                    np.zeros(0, np.int32))
        return (np.concatenate(self.v), np.concatenate(self.f), np.concatenate(self.c), np.concatenate(self.o),
                np.concatenate(self.w))


def _closed_mesh(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Orient the faces of a star-shaped closed(ish) mesh outward from its vertex centroid."""
    c = verts.mean(axis=0)
    t = verts[faces]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    flip = (n * (t.mean(axis=1) - c)).sum(axis=1) < 0
    faces = faces.copy()
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return faces


# --------------------------------------------------------------------------------------
# facades


@dataclass(frozen=True)
class _Facade:
    style: FacadeStyle
    floor_h: float
    spandrel_frac: float
    column_m: float
    strip_m: float
    band_every: int
    ground_h: float
    ground_bay_m: float
    ground_pier_m: float

    @property
    def frame_cls(self) -> int:
        return {FacadeStyle.STONE_RIBBON: STONE, FacadeStyle.PUNCHED: STONE, FacadeStyle.METAL_RIBBON: METAL,
                FacadeStyle.METAL_PANEL: METAL, FacadeStyle.CURTAIN: GLASS}[self.style]


def _draw_facade(rng: np.random.Generator, style: FacadeStyle, p: CityParams) -> _Facade:
    if style == FacadeStyle.CURTAIN:
        column, strip = rng.uniform(1.5, 3.0), rng.uniform(0.12, 0.3)
    elif style == FacadeStyle.METAL_PANEL:
        column, strip = rng.uniform(3.0, 5.0), rng.uniform(0.6, 1.4)
    elif style == FacadeStyle.PUNCHED:
        column, strip = rng.uniform(4.0, 6.0), rng.uniform(1.6, 2.8)
    else:
        column, strip = 0.0, 0.0
    return _Facade(
        style=style, floor_h=float(rng.uniform(*p.floor_height_m)), spandrel_frac=float(rng.uniform(*p.spandrel_frac)),
        column_m=float(column), strip_m=float(strip), band_every=int(rng.choice([0, 0, 3, 5])),
        ground_h=float(rng.uniform(*p.ground_storey_m)), ground_bay_m=float(rng.uniform(5.0, 8.0)),
        ground_pier_m=float(rng.uniform(0.6, 1.2)),
    )


Seg = tuple[float, float, int]


def _merge(segs: list[Seg]) -> list[Seg]:
    out: list[Seg] = []
    for s in segs:
        if s[1] <= s[0]:
            continue
        if out and out[-1][2] == s[2]:
            out[-1] = (out[-1][0], s[1], s[2])
        else:
            out.append(s)
    return out


def _bays(L: float, n: int, opening_m: float, frame: int, opening: int) -> list[Seg]:
    """n equal bays, each a centred opening of ``opening_m`` between frame piers."""
    segs: list[Seg] = []
    b = L / n
    w = min(opening_m, 0.8 * b)
    for i in range(n):
        u0 = L * i / n
        u1 = L * (i + 1) / n if i < n - 1 else L
        c = 0.5 * (u0 + u1)
        segs += [(u0, c - w / 2, frame), (c - w / 2, c + w / 2, opening), (c + w / 2, u1, frame)]
    return _merge(segs)


def _columns(L: float, spacing: float, strip: float, field_cls: int, strip_cls: int) -> list[Seg]:
    """Field panels separated by strips at regular spacing (strips at interior boundaries)."""
    n = max(1, int(round(L / spacing)))
    if n == 1 or strip >= 0.5 * L / n:
        return [(0.0, L, field_cls)]
    segs: list[Seg] = []
    u = 0.0
    for i in range(1, n):
        c = L * i / n
        segs += [(u, c - strip / 2, field_cls), (c - strip / 2, c + strip / 2, strip_cls)]
        u = c + strip / 2
    segs.append((u, L, field_cls))
    return segs


def _floor_edges(z0: float, z1: float, floor_h: float) -> np.ndarray:
    n = max(1, int(round((z1 - z0) / floor_h)))
    e = z0 + (z1 - z0) * np.arange(n + 1) / n
    e[-1] = z1
    return e


def _wall_rows(L: float, z0: float, z1: float, f: _Facade, at_ground: bool) -> list[tuple[float, float, list[Seg]]]:
    """Rows (v0, v1, segments (u0, u1, class)) that tile [0, L] x [z0, z1] exactly."""
    rows: list[tuple[float, float, list[Seg]]] = []
    z = z0
    if at_ground and z1 - z0 > f.ground_h + 2.5:
        zg = z0 + f.ground_h
        if L > 2 * f.ground_pier_m + 1.0:
            n = max(1, int(round(L / f.ground_bay_m)))
            rows.append((z0, zg, _bays(L, n, L / n - f.ground_pier_m, f.frame_cls, OTHERS)))
        else:
            rows.append((z0, zg, [(0.0, L, f.frame_cls)]))
        z = zg
    full = lambda c: [(0.0, L, c)]  # noqa: E731
    if f.style in (FacadeStyle.STONE_RIBBON, FacadeStyle.METAL_RIBBON):
        sp = STONE if f.style == FacadeStyle.STONE_RIBBON else METAL
        e = _floor_edges(z, z1, f.floor_h)
        for a, b in zip(e[:-1], e[1:]):
            m = b - f.spandrel_frac * (b - a)
            rows += [(a, m, full(GLASS)), (m, b, full(sp))]
    elif f.style == FacadeStyle.CURTAIN:
        cols = _columns(L, f.column_m, f.strip_m, GLASS, METAL)
        parapet = min(1.0, 0.1 * (z1 - z))
        e = _floor_edges(z, z1 - parapet, f.floor_h)
        if f.band_every:
            for k in range(0, len(e) - 1, f.band_every):
                a, b = e[k], e[min(k + f.band_every, len(e) - 1)]
                band = min(0.8, 0.3 * (b - a))
                rows += [(a, b - band, cols), (b - band, b, full(METAL))]
        else:
            rows.append((e[0], e[-1], cols))
        rows.append((z1 - parapet, z1, full(METAL)))
    elif f.style == FacadeStyle.METAL_PANEL:
        rows.append((z, z1, _columns(L, f.column_m, f.strip_m, METAL, GLASS)))
    else:  # PUNCHED
        n = max(1, int(round(L / f.column_m)))
        win = _bays(L, n, f.strip_m, STONE, GLASS)
        e = _floor_edges(z, z1, f.floor_h)
        for a, b in zip(e[:-1], e[1:]):
            s0, s1 = a + 0.3 * (b - a), a + 0.8 * (b - a)
            rows += [(a, s0, full(STONE)), (s0, s1, win), (s1, b, full(STONE))]
    merged: list[tuple[float, float, list[Seg]]] = []
    for r in rows:
        if r[1] <= r[0]:
            continue
        if merged and merged[-1][2] == r[2]:
            merged[-1] = (merged[-1][0], r[1], r[2])
        else:
            merged.append(r)
    return merged


def _wall_quads(p0: np.ndarray, p1: np.ndarray, rows) -> tuple[np.ndarray, np.ndarray]:
    """Rows in wall (u, z) coordinates -> (Q, 4, 3) quads facing right of p0 -> p1, classes."""
    L = float(np.hypot(*(p1 - p0)))
    u0, u1, v0, v1, cls = [], [], [], [], []
    for a, b, segs in rows:
        for s in segs:
            u0.append(s[0]), u1.append(s[1]), v0.append(a), v1.append(b), cls.append(s[2])
    s0, s1 = np.array(u0) / L, np.array(u1) / L
    s1[np.array(u1) == L] = 1.0

    def at(s, z):
        xy = p0[None] * (1.0 - s)[:, None] + p1[None] * s[:, None]
        return np.concatenate([xy, np.asarray(z, dtype=float)[:, None]], axis=1)

    v0a, v1a = np.array(v0), np.array(v1)
    quads = np.stack([at(s0, v0a), at(s1, v0a), at(s1, v1a), at(s0, v1a)], axis=1)
    return quads, np.array(cls, dtype=np.uint8)


#: Renovations applied to a changed facade (class remaps), tried in random order.
_RENOVATIONS: tuple[dict[int, int], ...] = (
    {STONE: GLASS},  # re-glazed: stone spandrels / piers replaced by glass
    {STONE: METAL},  # metal cladding added over stone
    {METAL: GLASS},
    {GLASS: METAL},  # windows covered by metal panels
    {METAL: STONE},
    {GLASS: OTHERS, METAL: OTHERS},  # billboards / scaffolding
)


# --------------------------------------------------------------------------------------
# layout


def _axis_layout(rng: np.random.Generator, size: float, street_w: Range, block: Range):
    """Alternate block, street, block, ..., block over [-size/2, size/2] (at least two blocks,
    so that every street has buildings on both sides) -> (streets, blocks) intervals."""
    ms, mb = sum(street_w) / 2, sum(block) / 2
    n = max(2, int(math.floor((size + ms) / (mb + ms) + 0.5)))
    s = rng.uniform(*street_w, n - 1)
    b = rng.uniform(*block, n)
    free = size - s.sum()
    if free < 10.0 * n:
        raise ValueError(f"size_m = {size} m is too small for this preset's streets and blocks")
    b = b * free / b.sum()
    streets, blocks = [], []
    x = -size / 2
    for i in range(n):
        x1 = size / 2 if i == n - 1 else x + b[i]
        blocks.append((x, x1))
        x = x1
        if i < n - 1:
            streets.append((x, x + s[i]))
            x += s[i]
    return streets, blocks


def _split(rng: np.random.Generator, lo: float, hi: float, size: Range, gap: float) -> list[tuple[float, float]]:
    L = hi - lo
    mean = sum(size) / 2
    n = max(1, int(math.floor((L + gap) / (mean + gap) + 0.5)))
    while n > 1 and (L - (n - 1) * gap) / n < 8.0:
        n -= 1
    w = rng.uniform(0.8, 1.2, n)
    sizes = (L - (n - 1) * gap) * w / w.sum()
    out, x = [], lo
    for i in range(n):
        x1 = hi if i == n - 1 else x + sizes[i]
        out.append((x, x1))
        x = x1 + gap
    return out


def _loguniform(rng: np.random.Generator, r: Range) -> float:
    return float(math.exp(rng.uniform(math.log(r[0]), math.log(r[1]))))


def _pick_style(rng: np.random.Generator, p: CityParams, previous: FacadeStyle | None) -> FacadeStyle:
    w = np.asarray(p.style_weights, dtype=float)
    w = w / w.sum()
    s = _STYLES[int(rng.choice(len(_STYLES), p=w))]
    if p.distinct_styles and previous is not None and s == previous:
        w2 = w.copy()
        w2[_STYLES.index(previous)] = 0.0
        if w2.sum() > 0:
            s = _STYLES[int(rng.choice(len(_STYLES), p=w2 / w2.sum()))]
    return s


@dataclass
class _LotPlan:
    shape: int  # 0 rect, 1 L, 2 podium+tower
    top: float
    style: FacadeStyle
    corner: int
    fa: float
    fb: float


def _plan_lot(rng: np.random.Generator, p: CityParams, previous: FacadeStyle | None) -> _LotPlan:
    w = np.asarray(p.shape_weights, dtype=float)
    shape = int(rng.choice(3, p=w / w.sum()))
    return _LotPlan(shape, _loguniform(rng, p.height_m), _pick_style(rng, p, previous), int(rng.integers(4)),
                    float(rng.uniform(0.3, 0.55)), float(rng.uniform(0.3, 0.55)))


def _lot_buildings(rng: np.random.Generator, p: CityParams, lot: np.ndarray, plan: _LotPlan, group: int,
                   first_id: int) -> list[Building]:
    """Buildings on one lot ((2, 2) rectangle) following its plan."""
    sb = rng.uniform(*p.setback_m, 4)
    x0, y0 = lot[0, 0] + sb[0], lot[0, 1] + sb[1]
    x1, y1 = lot[1, 0] - sb[2], lot[1, 1] - sb[3]
    if x1 - x0 < 6.0 or y1 - y0 < 6.0:
        return []
    roof = lambda: STONE if rng.random() < p.roof_stone_prob else OTHERS  # noqa: E731
    rect = _rect(x0, y0, x1, y1)
    top = float(np.clip(plan.top, 10.0, 150.0))
    if plan.shape == 2:
        ins = rng.uniform(*p.tower_inset_m, 4)
        tx0, ty0, tx1, ty1 = x0 + ins[0], y0 + ins[1], x1 - ins[2], y1 - ins[3]
        podium = float(rng.uniform(*p.podium_height_m))
        if tx1 - tx0 >= 10.0 and ty1 - ty0 >= 10.0 and top >= podium + 10.0:
            pod_style = FacadeStyle.PUNCHED if rng.random() < 0.3 else FacadeStyle.STONE_RIBBON
            tower_style = plan.style if plan.style not in (FacadeStyle.STONE_RIBBON, FacadeStyle.PUNCHED) else \
                (FacadeStyle.CURTAIN, FacadeStyle.METAL_RIBBON, FacadeStyle.METAL_PANEL)[int(rng.integers(3))]
            return [Building(rect, 0.0, podium, first_id, group, pod_style, roof()),
                    Building(_rect(tx0, ty0, tx1, ty1), podium, top - podium, first_id + 1, group, tower_style, roof())]
    fp = rect
    if plan.shape == 1 and x1 - x0 >= 14.0 and y1 - y0 >= 14.0:
        fp = _l_shape(rect, plan.corner, plan.fa, plan.fb)
    return [Building(fp, 0.0, top, first_id, group, plan.style, roof())]


# --------------------------------------------------------------------------------------
# trees and traffic


def _tree_mesh(rng: np.random.Generator, t: Tree) -> tuple[np.ndarray, np.ndarray]:
    """Trunk (triangular prism, 6 triangles) + crown (hexagonal spindle, 24 triangles)."""
    x, y = t.xy_m
    a0 = rng.uniform(0, 2 * math.pi)
    ang3 = a0 + np.arange(3) * 2 * math.pi / 3
    ring = lambda r, z, ang: np.stack([x + r * np.cos(ang), y + r * np.sin(ang), np.full(len(ang), z)], 1)  # noqa: E731
    trunk_top = t.crown_base_m + 0.3 * (t.crown_top_m - t.crown_base_m)
    tv = np.concatenate([ring(t.trunk_radius_m, 0.0, ang3), ring(t.trunk_radius_m, trunk_top, ang3)])
    tf = np.array([[i, (i + 1) % 3, 3 + (i + 1) % 3] for i in range(3)] + [[i, 3 + (i + 1) % 3, 3 + i] for i in range(3)])
    ang6 = a0 + np.arange(6) * math.pi / 3
    h = t.crown_top_m - t.crown_base_m
    r = t.crown_radius_m
    cv = np.concatenate([[[x, y, t.crown_base_m]], ring(r, t.crown_base_m + 0.35 * h, ang6),
                         ring(0.75 * r, t.crown_base_m + 0.75 * h, ang6 + math.pi / 6), [[x, y, t.crown_top_m]]])
    cf = []
    for i in range(6):
        j = (i + 1) % 6
        cf += [[0, 1 + j, 1 + i], [1 + i, 1 + j, 7 + i], [1 + j, 7 + j, 7 + i], [7 + i, 7 + j, 13]]
    cf = np.array(cf)
    faces = np.concatenate([_closed_mesh(tv, tf), _closed_mesh(cv, cf) + len(tv)])
    return np.concatenate([tv, cv]), faces


def _box_mesh(d: DynamicObject) -> tuple[np.ndarray, np.ndarray]:
    """A box standing on the ground (no bottom face: 10 triangles)."""
    lx, ly, lz = d.size_m
    c, s = math.cos(math.radians(d.yaw_deg)), math.sin(math.radians(d.yaw_deg))
    corners = np.array([[-lx, -ly], [lx, -ly], [lx, ly], [-lx, ly]]) / 2
    xy = corners @ np.array([[c, s], [-s, c]]) + np.asarray(d.center_m)
    v = np.concatenate([np.c_[xy, np.zeros(4)], np.c_[xy, np.full(4, lz)]])
    f = [[i, (i + 1) % 4, 4 + (i + 1) % 4] for i in range(4)] + [[i, 4 + (i + 1) % 4, 4 + i] for i in range(4)]
    f += [[4, 5, 6], [4, 6, 7]]
    return v, _closed_mesh(v, np.array(f))


def _street_side_frame(s: Street, side: int) -> tuple[np.ndarray, np.ndarray]:
    """(point on the street's edge at start, unit normal into the street) for side 0 (low) / 1 (high)."""
    if s.axis == 0:
        y = s.center_m - s.width_m / 2 if side == 0 else s.center_m + s.width_m / 2
        return np.array([s.start_m, y]), np.array([0.0, 1.0 if side == 0 else -1.0])
    x = s.center_m - s.width_m / 2 if side == 0 else s.center_m + s.width_m / 2
    return np.array([x, s.start_m]), np.array([1.0 if side == 0 else -1.0, 0.0])


def _sidewalk(p: CityParams, s: Street) -> float:
    return min(p.sidewalk_m, 0.3 * s.width_m)


def _place_trees(rng: np.random.Generator, p: CityParams, streets: list[Street], open_spaces: list[np.ndarray],
                 edges: np.ndarray, in_building) -> list[Tree]:
    cands: list[np.ndarray] = []
    for s in streets:
        off = 0.6 * _sidewalk(p, s)
        for side in (0, 1):
            a, nrm = _street_side_frame(s, side)
            n = int(s.length_m // p.street_tree_spacing_m)
            for k in range(n):
                keep = rng.random() < p.street_tree_prob
                t = (k + 0.5 + rng.uniform(-0.2, 0.2)) * p.street_tree_spacing_m
                q = a + s.direction * t + nrm * off
                if keep and not any(o is not s and o.axis != s.axis and o.contains(q)[0] for o in streets):
                    cands.append(q)
    for r in open_spaces:
        sp = p.open_lot_tree_spacing_m
        nx, ny = int((r[1, 0] - r[0, 0]) // sp), int((r[1, 1] - r[0, 1]) // sp)
        for i in range(nx):
            for j in range(ny):
                keep = rng.random() < p.open_lot_tree_prob
                q = r[0] + (np.array([i, j]) + 0.5 + rng.uniform(-0.25, 0.25, 2)) * sp
                if keep:
                    cands.append(q)
    trees: list[Tree] = []
    if not cands:
        return trees
    c = np.array(cands)
    dist = _segment_distance(c, edges).min(axis=1) if len(edges) else np.full(len(c), np.inf)
    inside = in_building(c)
    for q, d, ins in zip(c, dist, inside):
        r = float(rng.uniform(*p.crown_radius_m))
        base = float(rng.uniform(2.5, 4.0))
        height = r * float(rng.uniform(1.6, 2.4))
        trunk = float(rng.uniform(0.15, 0.3))
        r = min(r, float(d) - 0.3)
        if ins or r < 0.6 * p.crown_radius_m[0]:
            continue
        if len(trees) > TREE_ID_MAX - TREE_ID_MIN:
            raise ValueError("too many trees for the tree id range")
        trees.append(Tree((float(q[0]), float(q[1])), trunk, r, base, base + height, TREE_ID_MIN + len(trees)))
    return trees


def _place_traffic(rng: np.random.Generator, p: CityParams, streets: list[Street], trees: list[Tree]) -> list[DynamicObject]:
    objs: list[DynamicObject] = []
    trunks = np.array([t.xy_m for t in trees]) if trees else np.zeros((0, 2))

    def free(c: np.ndarray, rad: float) -> bool:
        if len(trunks) and np.min(np.linalg.norm(trunks - c, axis=1)) < rad + 0.5:
            return False
        return all(math.hypot(c[0] - o.center_m[0], c[1] - o.center_m[1]) > rad + o.radius_m + 0.3 for o in objs)

    def add(kind, c, size, yaw):
        objs.append(DynamicObject(kind, (float(c[0]), float(c[1])), size, yaw, DYNAMIC_ID_MIN + len(objs)))

    for s in streets:
        yaw = 0.0 if s.axis == 0 else 90.0
        cars = s.width_m >= p.vehicle_min_street_m
        sw = _sidewalk(p, s)
        if cars:
            road = s.width_m - 2 * sw
            lanes = [-road / 4, road / 4] if road >= 5.0 else [0.0]
            nveh = int(rng.poisson(p.vehicles_per_100m * s.length_m / 100.0))
            for _ in range(nveh):
                lane = lanes[int(rng.integers(len(lanes)))]
                size = (float(rng.uniform(4.2, 4.8)), float(rng.uniform(1.7, 1.9)), float(rng.uniform(1.4, 1.6)))
                t = rng.uniform(s.start_m + 3, s.end_m - 3)
                c = s.start_xy + s.direction * (t - s.start_m)
                c = c + np.array([0.0, lane]) if s.axis == 0 else c + np.array([lane, 0.0])
                if free(c, 0.5 * math.hypot(size[0], size[1])):
                    add("vehicle", c, size, yaw + (180.0 if rng.random() < 0.5 else 0.0))
        nped = int(rng.poisson(p.pedestrians_per_100m * s.length_m / 100.0))
        for _ in range(nped):
            side = int(rng.integers(2))
            a, nrm = _street_side_frame(s, side)
            hi = sw if cars else s.width_m - 0.4
            off = rng.uniform(0.4, max(0.5, hi))
            t = rng.uniform(0.0, s.length_m)
            size = (float(rng.uniform(0.4, 0.6)), float(rng.uniform(0.4, 0.6)), float(rng.uniform(1.55, 1.85)))
            c = a + s.direction * t + nrm * off
            if free(c, 0.5 * math.hypot(size[0], size[1])):
                add("pedestrian", c, size, float(rng.uniform(0, 360)))
    return objs


# --------------------------------------------------------------------------------------
# the city


#: Grade range of a sloping city (``PRESET-slope``): 5-10 %.
SLOPE_GRADE_RANGE = (0.05, 0.10)
_SLOPE_SALT = 404


def make_city(preset: Preset | str = "street", seed: int = 0, size_m: float | None = None,
              params: CityParams | None = None, slope: float | None = None) -> SyntheticCity:
    """Generate a synthetic city (model and reality) for a preset.

    ``size_m`` overrides the preset's side length (the city is a square of that side,
    centred on local (0, 0)); ``params`` replaces the preset's numbers altogether.

    ``slope`` (a grade, 0.08 = 8 %) or a preset named ``PRESET-slope`` (``street-slope``:
    a grade drawn in :data:`SLOPE_GRADE_RANGE` from its own random stream) sets the city on
    a tilted plane, z = grade · (x, y), in a direction drawn from the seed: every vertex of
    the model and the reality is raised by the terrain below it (walls stay vertical and
    meet the ground along their whole bottom edge, roofs and floors follow the grade; the
    ground is the tilted plane). Everything else, and a flat city's output, is unchanged.
    """
    name_in = str(preset).lower()
    if name_in.endswith("-slope"):
        name_in = name_in[: -len("-slope")]
        if slope is None:
            slope = float("nan")  # drawn below
    try:
        preset = Preset(name_in)
    except ValueError:
        raise ValueError(f"unknown preset {preset!r} (choose from {', '.join(p.value for p in Preset)})") from None
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    grade = (0.0, 0.0)
    if slope is not None:
        rng_slope = np.random.default_rng([int(seed), _PRESET_SALT[preset], _SLOPE_SALT])
        g = float(rng_slope.uniform(*SLOPE_GRADE_RANGE)) if math.isnan(slope) else float(slope)
        if not (math.isfinite(g) and 0.0 <= g <= 0.5):
            raise ValueError(f"slope must be a grade in [0, 0.5], got {slope!r}")
        a = float(rng_slope.uniform(0.0, 2.0 * math.pi))
        grade = (g * math.cos(a), g * math.sin(a))
    p = params or PRESETS[preset]
    if size_m is not None:
        if not (math.isfinite(size_m) and size_m > 0):
            raise ValueError(f"size_m must be a positive number, got {size_m!r}")
        p = replace(p, size_m=float(size_m))
    ss = np.random.SeedSequence([int(seed), _PRESET_SALT[preset]])
    rng_layout, rng_trees, rng_traffic, rng_change = (np.random.default_rng(s) for s in ss.spawn(4))
    half = p.size_m / 2
    extent = np.array([[-half, -half], [half, half]])

    # ---- streets and blocks
    xs, xb = _axis_layout(rng_layout, p.size_m, p.cross_street_width_m, p.block_length_m)
    ys, yb = _axis_layout(rng_layout, p.size_m, p.street_width_m, p.block_depth_m)
    streets = [Street(0, 0.5 * (a + b), b - a, -half, half) for a, b in ys]
    streets += [Street(1, 0.5 * (a + b), b - a, -half, half) for a, b in xs]

    # ---- lots and buildings
    buildings: list[Building] = []
    open_spaces: list[np.ndarray] = []
    group = 0
    for bx in xb:
        gap_x = float(rng_layout.uniform(*p.lot_gap_m))
        col_lots = _split(rng_layout, bx[0], bx[1], p.lot_size_m, gap_x) if p.symmetric else None
        col_plans: list[_LotPlan] | None = None
        if p.symmetric:
            col_plans = []
            for _ in col_lots:
                col_plans.append(_plan_lot(rng_layout, p, col_plans[-1].style if col_plans else None))
        for by in yb:
            gap = float(rng_layout.uniform(*p.lot_gap_m))
            lots_x = col_lots if p.symmetric else _split(rng_layout, bx[0], bx[1], p.lot_size_m, gap)
            lots_y = _split(rng_layout, by[0], by[1], p.lot_size_m, gap)
            prev: FacadeStyle | None = None
            for j, lx in enumerate(lots_x):
                for ly in lots_y:
                    lot = np.array([[lx[0], ly[0]], [lx[1], ly[1]]])
                    if p.symmetric:
                        plan = replace(col_plans[j], top=col_plans[j].top + float(rng_layout.uniform(-1, 1)) * p.height_jitter_m)
                        if rng_layout.random() < 0.15:  # the odd building in the row
                            plan = replace(plan, style=_pick_style(rng_layout, p, None))
                    else:
                        plan = _plan_lot(rng_layout, p, prev)
                    is_open = rng_layout.random() < p.open_lot_fraction
                    new = [] if is_open else _lot_buildings(rng_layout, p, lot, plan, group, len(buildings))
                    if new:
                        buildings += new
                        prev = plan.style
                        group += 1
                    else:
                        open_spaces.append(lot)
    if not buildings:
        raise ValueError("the city has no buildings (size_m too small?)")

    # ---- model mesh: walls, roofs, ground
    mesh = _Mesh()
    walls_raw: list[tuple[int, int, np.ndarray, np.ndarray, float, float]] = []
    for bi, b in enumerate(buildings):
        fac = _draw_facade(rng_layout, b.style, p)
        fp = b.footprint_m
        for k in range(len(fp)):
            p0, p1 = fp[k], fp[(k + 1) % len(fp)]
            L = float(np.hypot(*(p1 - p0)))
            rows = _wall_rows(L, b.base_m, b.top_m, fac, b.base_m == 0.0)
            quads, cls = _wall_quads(p0, p1, rows)
            mesh.add_quads(quads, cls, b.object_id, len(walls_raw))
            walls_raw.append((bi, k, p0, p1, b.base_m, b.top_m))
        tri = _triangulate(fp)
        mesh.add(np.c_[fp, np.full(len(fp), b.top_m)], tri, b.roof_class, b.object_id)
    g = extent + np.array([[-GROUND_MARGIN_M, -GROUND_MARGIN_M], [GROUND_MARGIN_M, GROUND_MARGIN_M]])
    mesh.add(np.c_[_rect(g[0, 0], g[0, 1], g[1, 0], g[1, 1]), np.zeros(4)], [[0, 1, 2], [0, 2, 3]], OTHERS, GROUND_ID)
    V, F, C, O, W = mesh.arrays()
    if grade != (0.0, 0.0):
        V = V.copy()
        V[:, 2] += V[:, 0] * grade[0] + V[:, 1] * grade[1]
    origin = np.asarray(SYNTHETIC_ORIGIN_M, dtype=float)
    name = f"synthetic-{preset.value}{'-slope' if grade != (0.0, 0.0) else ''}-{seed}"
    model = Scene(V, F, C, origin, SYNTHETIC_CRS, MATERIALS, O, name=name + "-model")

    # ---- which walls are exposed (not hidden entirely behind a neighbour)
    wb = np.array([w[0] for w in walls_raw])
    wz = np.array([[w[4], w[5]] for w in walls_raw])
    wp0, wp1 = np.array([w[2] for w in walls_raw]), np.array([w[3] for w in walls_raw])
    wd = wp1 - wp0
    probe = 0.5 * (wp0 + wp1) + 0.3 * np.c_[wd[:, 1], -wd[:, 0]] / np.hypot(wd[:, 0], wd[:, 1])[:, None]
    hidden = np.zeros(len(walls_raw), dtype=bool)
    for j, o in enumerate(buildings):
        lo, hi = o.footprint_m.min(0), o.footprint_m.max(0)
        m = (~hidden & (wb != j) & (o.base_m <= wz[:, 0]) & (o.top_m >= wz[:, 1])
             & np.all((probe >= lo) & (probe <= hi), axis=1))
        if m.any():
            hidden[np.flatnonzero(m)] = _points_in_polygon(probe[m], o.footprint_m)
    exposed = ~hidden

    # ---- reality: changed facades
    area = model.face_areas_m2()
    rc = C.copy()
    cand = np.flatnonzero(exposed)
    n_change = int(round(p.change_rate * len(cand)))
    if len(cand) and p.change_rate > 0:
        n_change = max(1, n_change)
    changed = np.zeros(len(walls_raw), dtype=bool)
    order = rng_change.permutation(cand)
    face_idx = np.argsort(W, kind="stable")
    bounds = np.searchsorted(W[face_idx], np.arange(len(walls_raw) + 1))
    for w in order:
        if changed.sum() >= n_change:
            break
        fi = face_idx[bounds[w]:bounds[w + 1]]
        cls_w, a_w = C[fi], area[fi]
        done = False
        for r in rng_change.permutation(len(_RENOVATIONS)):
            m = _RENOVATIONS[r]
            new = np.array([m.get(int(c), int(c)) for c in cls_w], dtype=np.uint8)
            if a_w[new != cls_w].sum() >= 0.25 * a_w.sum():
                rc[fi] = new
                done = True
                break
        if not done:  # wrapped: the whole facade re-clad in a material it mostly lacked
            major = int(np.bincount(cls_w, weights=a_w, minlength=6).argmax())
            opts = [c for c in (GLASS, METAL, STONE) if c != major]
            rc[fi] = opts[int(rng_change.integers(len(opts)))]
        changed[w] = True
    walls = [Wall(i, bi, k, (float(p0[0]), float(p0[1])), (float(p1[0]), float(p1[1])), float(z0), float(z1),
                  bool(exposed[i]), bool(changed[i])) for i, (bi, k, p0, p1, z0, z1) in enumerate(walls_raw)]

    # ---- reality: trees, pedestrians, vehicles
    trees = _place_trees(rng_trees, p, streets, open_spaces, _footprint_edges(buildings),
                         lambda q: _inside_any(buildings, q))
    dyn = _place_traffic(rng_traffic, p, streets, trees)
    extra = _Mesh()
    extra.nv = len(V)
    for t in trees:
        v, f = _tree_mesh(rng_trees, t)
        extra.add(v, f, FOLIAGE, t.object_id)
    for d in dyn:
        v, f = _box_mesh(d)
        extra.add(v, f, OTHERS, d.object_id)
    EV, EF, EC, EO, _ = extra.arrays()
    if grade != (0.0, 0.0) and len(EV):
        EV = EV.copy()
        EV[:, 2] += EV[:, 0] * grade[0] + EV[:, 1] * grade[1]
    reality = Scene(np.concatenate([V, EV]), np.concatenate([F, EF]), np.concatenate([rc, EC]), origin, SYNTHETIC_CRS,
                    MATERIALS, np.concatenate([O, EO]), name=name + "-reality")
    return SyntheticCity(preset, int(seed), p, model, reality, buildings, walls, W, streets, open_spaces, trees, dyn, extent, grade)
