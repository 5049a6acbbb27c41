"""A city as tiles: the catalog of a tiled panorama DB (its reader is :mod:`.tiled`).

A tiled DB (``semvps build --tile-m T``, :func:`semvps.db.tiles.build_tiled`) is a folder
or prefix holding one ordinary, independently valid panorama DB per tile and, written last
(atomically: a rename on disk, one PUT on an object store), the catalog::

    ROOT/catalog.json                 format, tile edge, the common grid, one entry per tile
    ROOT/tiles/x{ix}_y{iy}.zarr       the tile's panorama DB (semvps.db.layout)

Tiles lie on a square grid of ``tile_m`` (a whole multiple ``k`` of the DB grid's spacing)
aligned to the grid's origin: tile (ix, iy) holds the grid nodes (i, j) with ``i // k = ix``
and ``j // k = iy``, so every node of the area is in exactly one tile and the tiles'
positions together are the positions of the same build untiled (the same floats). A tile's
``extent_m`` is its square [ix T, (ix + 1) T) x [iy T, (iy + 1) T) in the DB's local frame
(half-open: a node on the upper edge belongs to the next tile).
"""


from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass

import numpy as np

from . import layout as L
from . import store as S
from .layout import DatabaseError

CATALOG_FORMAT = "semvps.panorama-db-catalog"
CATALOG_VERSION = 1
CATALOG_KEY = "catalog.json"
TILES_PREFIX = "tiles"


# -- the tile grid ----------------------------------------------------------------------------


@dataclass(frozen=True)
class TileGrid:
    """Square tiles of ``nodes_per_tile`` grid nodes a side (``tile_m`` = that x ``spacing_m``)."""

    tile_m: float
    spacing_m: float
    nodes_per_tile: int

    @staticmethod
    def make(tile_m: float, spacing_m: float) -> "TileGrid":
        try:
            t, s = float(tile_m), float(spacing_m)
        except (TypeError, ValueError):
            raise DatabaseError(f"tile_m must be a number of metres, got {tile_m!r}") from None
        if not (math.isfinite(t) and t > 0):
            raise DatabaseError(f"tile_m must be > 0, got {tile_m!r}")
        k = int(round(t / s))
        if k < 1 or abs(t / s - k) > 1e-9:
            raise DatabaseError(f"tile_m {t:g} must be a whole multiple of the grid spacing {s:g} m "
                                "(tiles are made of whole grid nodes)")
        return TileGrid(t, s, k)

    def tile_of_nodes(self, ij) -> np.ndarray:
        """(N, 2) tile (ix, iy) of each grid node (i, j)."""
        return np.floor_divide(np.asarray(ij, dtype=np.int64).reshape(-1, 2), self.nodes_per_tile)

    def node_range(self, ix: int, iy: int) -> tuple[int, int, int, int]:
        """(i0, j0, i1, j1): the first and last grid node of a tile on each axis."""
        k = self.nodes_per_tile
        return ix * k, iy * k, ix * k + k - 1, iy * k + k - 1

    def node_box(self, ix: int, iy: int) -> tuple[float, float, float, float]:
        """The box through the tile's outermost nodes (xmin, ymin, xmax, ymax), the nodes' own floats."""
        i0, j0, i1, j1 = self.node_range(ix, iy)
        s = self.spacing_m
        return float(i0) * s, float(j0) * s, float(i1) * s, float(j1) * s

    def extent(self, ix: int, iy: int) -> tuple[float, float, float, float]:
        """The tile's square [xmin, xmax) x [ymin, ymax) (local frame)."""
        k, s = self.nodes_per_tile, self.spacing_m
        return float(ix * k) * s, float(iy * k) * s, float((ix + 1) * k) * s, float((iy + 1) * k) * s


def tile_id(ix: int, iy: int) -> str:
    return f"x{int(ix)}_y{int(iy)}"


def tile_path(ix: int, iy: int) -> str:
    """The tile's DB relative to the catalog root."""
    return f"{TILES_PREFIX}/{tile_id(ix, iy)}.zarr"


def child(root: S.Location, rel: str) -> S.Location:
    """The location ``rel`` (a relative key path) under ``root``."""
    rel = rel.strip("/")
    if not rel or ".." in rel.split("/"):
        raise DatabaseError(f"catalog {root}: tile path {rel!r} must be relative, inside the catalog's folder")
    return S.Location(root.protocol, f"{root.path.rstrip('/')}/{rel}")


# -- the catalog ------------------------------------------------------------------------------


@dataclass(frozen=True)
class TileEntry:
    """One tile of a catalog: where its DB is and what it covers."""

    id: str
    ix: int
    iy: int
    path: str  # relative to the catalog root
    extent_m: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax (local frame, half-open)
    n_positions: int
    model_sha256: str
    complete: bool
    build_id: str | None = None
    bytes_on_disk: int = 0
    centroid_xy_m: tuple[float, float] | None = None  # mean (x, y) of its positions

    def to_json(self) -> dict:
        d = asdict(self)
        d["extent_m"] = list(self.extent_m)
        d["centroid_xy_m"] = None if self.centroid_xy_m is None else list(self.centroid_xy_m)
        return d

    @staticmethod
    def from_json(d: dict, where: str) -> "TileEntry":
        try:
            return TileEntry(str(d["id"]), int(d["ix"]), int(d["iy"]), str(d["path"]),
                             tuple(float(v) for v in d["extent_m"]), int(d["n_positions"]), str(d["model_sha256"]),
                             bool(d["complete"]), d.get("build_id"), int(d.get("bytes_on_disk") or 0),
                             None if d.get("centroid_xy_m") is None else tuple(float(v) for v in d["centroid_xy_m"]))
        except (KeyError, TypeError, ValueError) as e:
            raise DatabaseError(f"catalog {where}: tile entry {d.get('id', '?') if isinstance(d, dict) else d!r} "
                                f"is malformed ({type(e).__name__}: {e})") from None


@dataclass(frozen=True)
class Catalog:
    """A parsed ``catalog.json``: ``doc`` the whole document, ``tiles`` (in (iy, ix) order)."""

    doc: dict
    tiles: tuple[TileEntry, ...]

    @property
    def tile_grid(self) -> TileGrid:
        return TileGrid.make(self.doc["tile_m"], self.doc["grid"]["spacing_m"])

    @property
    def grid(self) -> dict:
        return self.doc["grid"]

    @property
    def n_positions(self) -> int:
        return sum(t.n_positions for t in self.tiles)

    @property
    def complete(self) -> bool:
        return self.doc.get("status") == L.STATUS_COMPLETE and all(t.complete for t in self.tiles)

    def to_json(self) -> dict:
        return dict(self.doc, tiles=[t.to_json() for t in self.tiles], n_positions=self.n_positions)

    @staticmethod
    def from_json(doc, where: str) -> "Catalog":
        if not isinstance(doc, dict) or doc.get("format") != CATALOG_FORMAT:
            raise DatabaseError(f"{where} is not a semvps tile catalog (format {CATALOG_FORMAT!r})")
        if int(doc.get("format_version", 0)) > CATALOG_VERSION:
            raise DatabaseError(f"{where}: catalog format version {doc.get('format_version')} is newer than this semvps "
                                f"reads ({CATALOG_VERSION})")
        for k in ("tile_m", "grid", "tiles"):
            if k not in doc:
                raise DatabaseError(f"{where}: the catalog has no {k!r}")
        for k in ("spacing_m", "height_m", "origin_m", "class_set", "levels"):
            if k not in doc["grid"]:
                raise DatabaseError(f"{where}: the catalog's grid has no {k!r}")
        tiles = sorted((TileEntry.from_json(t, where) for t in doc["tiles"]), key=lambda t: (t.iy, t.ix))
        if len({(t.ix, t.iy) for t in tiles}) != len(tiles):
            raise DatabaseError(f"{where}: the catalog lists a tile twice")
        cat = Catalog({k: v for k, v in doc.items() if k != "tiles"}, tuple(tiles))
        cat.tile_grid  # validates tile_m against the spacing
        return cat


def read_catalog(root) -> Catalog | None:
    """The catalog at ``root`` (a path or URL), None when there is none."""
    loc = S.location(root)
    raw = S.read_bytes(loc, CATALOG_KEY)
    if raw is None:
        return None
    try:
        doc = json.loads(raw)
    except ValueError as e:
        raise DatabaseError(f"{loc}/{CATALOG_KEY}: not JSON ({e})") from None
    return Catalog.from_json(doc, f"{loc}/{CATALOG_KEY}")


def write_catalog(root, catalog: Catalog) -> None:
    """Write ``catalog.json`` at ``root`` in one atomic step (rename on disk, one PUT remotely)."""
    S.write_bytes(S.location(root), CATALOG_KEY, json.dumps(catalog.to_json(), indent=1).encode())


def is_catalog(root) -> bool:
    return S.object_exists(S.location(root), CATALOG_KEY)


