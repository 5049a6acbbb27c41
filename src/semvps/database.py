"""A second name for :mod:`semvps.db` (the panorama database), kept until its last importers
import ``semvps.db``; new code imports :mod:`semvps.db`."""

from __future__ import annotations

from .db import (
    Area,
    DBBuildReport,
    DatabaseError,
    GridPlan,
    PanoramaDB,
    VerifyReport,
    build_database,
    candidates_from_db,
    check_db_matches_scene,
    db_info,
    downsample_labels,
    enclosed_by_backfaces,
    pano_shape,
    plan_grid,
    pyramid,
    verify_database,
)

__all__ = [
    "Area",
    "DBBuildReport",
    "DatabaseError",
    "GridPlan",
    "PanoramaDB",
    "VerifyReport",
    "build_database",
    "candidates_from_db",
    "check_db_matches_scene",
    "db_info",
    "downsample_labels",
    "enclosed_by_backfaces",
    "pano_shape",
    "plan_grid",
    "pyramid",
    "verify_database",
]
