"""Surface types of untyped surfaces, from their normals (one implementation for every reader).

A building surface without a semantic type (CityJSON / CityGML) and every surface of a
mesh object (OBJ / glTF / PLY through trimesh, VRML shapes: no semantics) gets a type from
its polygon's unit normal ``n``:

* ``n_z >= roof_min_cos``  -> ``RoofSurface`` (up-facing),
* ``n_z <= -roof_min_cos`` -> ``GroundSurface`` (down-facing: a building's underside),
* otherwise               -> ``WallSurface``;

and, for mesh objects only, the up-facing surfaces that form the model's own terrain ->
``TINRelief`` (:func:`find_mesh_terrain`). The rules (:mod:`.labels`) then label the type
like a semantic one (``[semantics] WallSurface = "stone"``; ``TINRelief`` through
``[objects]``), after the name rules: a surface whose material or name says what it is
keeps that.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "INFERRED_TYPES", "NOT_INFERRED", "ROOF", "WALL", "GROUND", "TERRAIN",
    "BUILDING_TYPES", "MESH_TYPES", "TERRAIN_TYPES", "TERRAIN_SEMANTICS",
    "types_from_normals", "find_mesh_terrain",
]

#: Inferred type codes (index into :data:`INFERRED_TYPES`).
NOT_INFERRED, ROOF, WALL, GROUND, TERRAIN = range(5)
INFERRED_TYPES: tuple[str | None, ...] = (None, "RoofSurface", "WallSurface", "GroundSurface", "TINRelief")

#: City object types whose untyped surfaces are typed from their normals.
BUILDING_TYPES = frozenset({
    "Building", "BuildingPart", "BuildingInstallation", "BuildingConstructiveElement", "Bridge", "BridgePart",
    "BridgeInstallation", "BridgeConstructiveElement", "Tunnel", "TunnelPart", "TunnelInstallation", "OtherConstruction",
})
#: Polygon types the mesh readers give (:mod:`.mesh`: "Mesh", :mod:`.vrml`: "Shape").
MESH_TYPES = frozenset({"Mesh", "Shape"})
#: City object types / semantic surface types that are terrain: a model with any needs no added ground.
TERRAIN_TYPES = frozenset({
    "TINRelief", "ReliefFeature", "ReliefComponent", "LandUse", "Road", "Railway", "Track", "Square",
    "TransportSquare", "TransportationComplex", "WaterBody", "Waterway", "PlantCover",
})
TERRAIN_SEMANTICS = frozenset({"TrafficArea", "AuxiliaryTrafficArea", "WaterSurface"})


def types_from_normals(normals: np.ndarray, roof_min_cos: float) -> np.ndarray:
    """(P, 3) unit normals -> (P,) int64 codes ROOF / WALL / GROUND (see the module docstring)."""
    nz = np.asarray(normals, dtype=np.float64).reshape(-1, 3)[:, 2]
    return np.where(nz >= roof_min_cos, ROOF, np.where(nz <= -roof_min_cos, GROUND, WALL)).astype(np.int64)


def find_mesh_terrain(
    ring_points: np.ndarray,
    vstart: np.ndarray,
    vcount: np.ndarray,
    normals: np.ndarray,
    candidate: np.ndarray,
    *,
    up_min_cos: float = 0.5,
    span_min: float = 0.5,
    cover_min: float = 0.8,
    low_tol_m: float = 1.0,
) -> tuple[np.ndarray, bool]:
    """The up-facing polygons that are a mesh's own terrain, and whether it covers the model.

    ring_points: (K, 3) the polygons' ring vertices, flat (polygon ``p`` has
                 ``ring_points[vstart[p]:vstart[p] + vcount[p]]``); all polygons of the file
                 (they give the model's extent and lowest point).
    normals:     (P, 3) unit normals; ``candidate`` (P,) bool: the polygons that may be terrain
                 (untyped mesh polygons).

    Up-facing candidates (``n_z >= up_min_cos``) are joined into components through shared
    vertices (positions equal to 1 mm). A component is terrain when it is *at the lowest
    level* (its lowest point within ``min(low_tol_m, 10 % of the model's height)`` of the
    model's lowest point: a roof sits on walls, a terrain does not) and *spans the extent*
    (its xy bounding box at least ``span_min`` of the model's in x and in y). The model has
    its own terrain (no ground is added) when the terrain components together span
    ``cover_min`` of the extent in x and y.

    Returns ``(terrain (P,) bool, covers)``.
    """
    npoly = len(vstart)
    terrain = np.zeros(npoly, bool)
    P = np.asarray(ring_points, dtype=np.float64).reshape(-1, 3)
    if not npoly or not len(P):
        return terrain, False
    up = np.asarray(candidate, bool) & (np.asarray(normals)[:, 2] >= up_min_cos)
    if not up.any():
        return terrain, False
    lo, hi = P.min(0), P.max(0)
    ext = hi - lo
    tol = min(float(low_tol_m), 0.1 * float(ext[2]))

    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    polys = np.nonzero(up)[0]
    pid = np.repeat(np.arange(npoly), vcount)
    vmask = up[pid]
    owner = pid[vmask]  # polygon of each up-facing ring vertex
    _, vid = np.unique(np.round(P[vmask] * 1000.0).astype(np.int64), axis=0, return_inverse=True)
    vid = np.asarray(vid).reshape(-1)
    # bipartite graph: polygon nodes 0..npoly-1, vertex nodes npoly..
    nv = int(vid.max()) + 1 if len(vid) else 0
    n = npoly + nv
    g = coo_matrix((np.ones(len(owner), np.int8), (owner, npoly + vid)), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    pc = comp[owner]  # component of each up-facing ring vertex
    ucomp, pc = np.unique(pc, return_inverse=True)
    nc = len(ucomp)
    clo = np.full((nc, 3), np.inf)
    chi = np.full((nc, 3), -np.inf)
    np.minimum.at(clo, pc, P[vmask])
    np.maximum.at(chi, pc, P[vmask])
    span = chi[:, :2] - clo[:, :2]
    need = span_min * ext[:2]
    spans = np.all(span >= need - 1e-9, axis=1)
    low = clo[:, 2] <= lo[2] + tol + 1e-9
    is_terrain = spans & low
    if not is_terrain.any():
        return terrain, False
    poly_comp = np.full(npoly, -1, np.int64)
    poly_comp[owner] = pc
    terrain[polys] = is_terrain[poly_comp[polys]]
    tlo, thi = clo[is_terrain].min(0), chi[is_terrain].max(0)
    covers = bool(np.all(thi[:2] - tlo[:2] >= cover_min * ext[:2] - 1e-9))
    return terrain, covers
