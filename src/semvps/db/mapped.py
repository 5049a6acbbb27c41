"""A panorama DB served in another class set through a pure merge (a 256-entry LUT).

A DB rendered in the paper's ``materials`` serves a search in ``coarse`` (stone, glass, metal
-> building; foliage -> vegetation; others -> ground) without re-rendering: every DB class
goes to one class of the target set and every target class is the image of one (a merge, never
a split). The other way round (coarse -> materials) would invent facade materials the DB
never stored, and is refused with the command that fixes it.
"""

from __future__ import annotations

import numpy as np

from ..classes import VOID, ClassSet, class_set_lut
from .layout import DatabaseError


def merge_lut(src: ClassSet, dst: ClassSet) -> np.ndarray | None:
    """(256,) uint8 LUT of ``src`` ids -> ``dst`` ids when it is a pure merge, else None.

    A pure merge: every ``src`` class maps to a ``dst`` class (none to void), and mapping each
    ``dst`` class into ``src`` and back gives itself (``dst`` is a coarsening of ``src``).
    """
    if src == dst:
        return class_set_lut(src, dst)
    try:
        fwd, back = class_set_lut(src, dst), class_set_lut(dst, src)
    except (KeyError, ValueError):
        return None
    if np.any(fwd[: src.n] == VOID):
        return None
    ids = np.arange(dst.n)
    if np.any(back[ids] == VOID) or not np.array_equal(fwd[back[ids]], ids):
        return None
    return fwd


class _SceneInSet:
    """What :meth:`PanoramaDB.check_scene` reads of a scene, with another class set."""

    def __init__(self, scene, class_set: ClassSet):
        self.name, self.crs, self.origin_m, self.class_set = scene.name, scene.crs, scene.origin_m, class_set


class ClassMappedDB:
    """``db`` (a :class:`~semvps.db.PanoramaDB`) whose panoramas are read through
    :func:`merge_lut` into ``class_set``; every other attribute is the DB's own.
    :meth:`semvps.Localizer` takes it as its ``db``."""

    def __init__(self, db, class_set: ClassSet):
        lut = merge_lut(db.class_set, class_set)
        if lut is None:
            raise DatabaseError(class_set_mismatch_message(db, class_set))
        self._db, self.class_set, self.stored_class_set, self._lut = db, class_set, db.class_set, lut
        self.levels = getattr(db, "levels", None)

    def __getattr__(self, name):
        return getattr(self._db, name)

    def _map(self, a: np.ndarray) -> np.ndarray:
        from ..search.panoramas import apply_lut

        return apply_lut(self._lut, a)

    def panoramas(self, positions_m: np.ndarray, height_px: int) -> np.ndarray:
        return self._map(self._db.panoramas(positions_m, height_px))

    def read(self, indices, level: int = 0) -> np.ndarray:
        return self._map(self._db.read(indices, level))

    def check_scene(self, scene, strict: bool = False) -> None:
        """The DB's check (CRS, origin) with the DB's own class set standing for the scene's,
        after checking the scene is in the served set. ``strict`` (the content hash) cannot
        hold across class sets: the scene's labels differ from the stored ones by the merge."""
        if scene.class_set.name != self.class_set.name or tuple(scene.class_set.names) != tuple(self.class_set.names):
            raise DatabaseError(f"panorama DB {self._db.path} is served in class set {self.class_set.name!r}, "
                                f"scene {scene.name!r} is in {scene.class_set.name!r}")
        self._db.check_scene(_SceneInSet(scene, self.stored_class_set), strict=False)

    def close(self) -> None:
        if hasattr(self._db, "close"):
            self._db.close()


def class_set_mismatch_message(db, class_set: ClassSet) -> str:
    """Why a DB cannot serve ``class_set``, and the two commands that fix it."""
    return (f"panorama DB {db.path} holds class set {db.class_set.name!r}, the run matches in {class_set.name!r}, "
            f"and {db.class_set.name!r} cannot be merged into {class_set.name!r}: rebuild it with "
            f"`semvps build ... --class-set {class_set.name}` or localize with --class-set {db.class_set.name}")


def db_for_class_set(db, class_set: ClassSet):
    """``db`` itself when it is in ``class_set``, a :class:`ClassMappedDB` when its set merges
    into ``class_set``; raises :class:`DatabaseError` naming both fixes otherwise."""
    if db.class_set.name == class_set.name and tuple(db.class_set.names) == tuple(class_set.names):
        return db
    return ClassMappedDB(db, class_set)
