"""Panorama database: the offline stage at city scale (paper §3.1-3.4, eq. 8's database X).

Label panoramas of a grid of street-level positions, rendered from a labelled city model
and stored in a chunked, compressed Zarr v3 store that many processes write in parallel
and a service reads (see :mod:`semvps.db.layout` for the store layout, the metadata, the
checksums and the downsampling rule of the coarse levels).

Build (resumable, parallel on both cores or on a Dask cluster)::

    from semvps.db import Area, build_database
    rep = build_database(scene, Area.disc((0, 0), 40), out="city.zarr", spacing_m=1.0,
                         pano_res_deg=0.25, levels_deg=(1.0, 2.0), progress=cb)

Read::

    db = PanoramaDB.open("city.zarr")          # metadata only
    idx = db.within((x, y), 10.0)              # KD-tree on the grid
    panos = db.read(idx, level=1)              # (n, 180, 360) uint8 at 1°
    panos = db.panoramas(positions, 720)       # PanoramaProvider protocol
    cands = candidates_from_db(db, prior, preset)

Check: ``db_info(path)``, ``verify_database(path, model_files)``.

A city as tiles (``build_tiled(..., tile_m=T)``: one DB per tile and ``catalog.json``)::

    db = open_db("city-tiles")                 # TiledPanoramaDB for a catalog, PanoramaDB for one DB

The parts:

* :mod:`.area`    where to build: a disc, a box or (GeoJSON) polygons, in the scene's local frame
* :mod:`.layout`  the Zarr store layout, metadata, checksums, label downsampling, errors
* :mod:`.build`   grid planning and the (parallel, resumable, Dask-capable) build
* :mod:`.reader`  :class:`PanoramaDB` (read-only, a ``PanoramaProvider``) and ``candidates_from_db``
* :mod:`.verify`  ``db_info`` and ``verify_database``
* :mod:`.catalog` the tiled layout's catalog
* :mod:`.tiled`   :class:`TiledPanoramaDB` (a tiled DB's reader) and ``open_db`` (either kind)
* :mod:`.tiles`   ``build_tiled``, ``tiled_info`` and ``verify_tiled``
"""
from __future__ import annotations

from .area import Area
from .build import DBBuildReport, GridPlan, build_database, enclosed_by_backfaces, plan_grid
from .catalog import is_catalog
from .tiled import TiledPanoramaDB, open_db
from .layout import DatabaseError, downsample_labels, pano_shape, pyramid
from .reader import PanoramaDB, candidates_from_db, check_db_matches_scene
from .tiles import TiledBuildReport, build_tiled, tiled_info, verify_tiled
from .verify import VerifyReport, db_info, verify_database

__all__ = [
    "Area",
    "DBBuildReport",
    "DatabaseError",
    "GridPlan",
    "PanoramaDB",
    "TiledBuildReport",
    "TiledPanoramaDB",
    "VerifyReport",
    "build_database",
    "build_tiled",
    "candidates_from_db",
    "check_db_matches_scene",
    "db_info",
    "downsample_labels",
    "enclosed_by_backfaces",
    "is_catalog",
    "open_db",
    "pano_shape",
    "plan_grid",
    "pyramid",
    "tiled_info",
    "verify_database",
    "verify_tiled",
]
