"""Where candidate panoramas come from: rendered on demand (cached) or read from a PanoramaDB.

Both implement :class:`PanoramaProvider`, so the exact and fast searches never care which.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Protocol

import numpy as np

from ..classes import SKY, VOID
from ..render import RayCaster


class PanoramaProvider(Protocol):
    def panoramas(self, positions_m: np.ndarray, height_px: int) -> np.ndarray:
        """(N, 3) local-frame positions -> (N, H, 2H) uint8 label panoramas at height H."""
        ...


class RenderedPanoramas:
    """Ray-cast panoramas on demand, keeping the most recent ``cache_size`` in memory.

    ``localize --model`` without a DB renders only what its search needs through this.
    """

    def __init__(self, caster: RayCaster, cache_size: int = 4096):
        self.caster = caster
        self.cache_size = cache_size
        self._cache: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self.rendered = 0

    def panorama(self, position_m, height_px: int) -> np.ndarray:
        key = (round(float(position_m[0]), 4), round(float(position_m[1]), 4), round(float(position_m[2]), 4), int(height_px))
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        img = self.caster.panorama(position_m, height_px).labels
        self.rendered += 1
        self._cache[key] = img
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return img

    def panoramas(self, positions_m: np.ndarray, height_px: int) -> np.ndarray:
        pos = np.asarray(positions_m, dtype=float).reshape(-1, 3)
        return np.stack([self.panorama(p, height_px) for p in pos]) if len(pos) else np.zeros((0, height_px, 2 * height_px), np.uint8)


class FallbackPanoramas:
    """Read from ``primary`` (a PanoramaDB) where it holds the asked-for height, else ``fallback``.

    A DB built without some pyramid level (``--levels-deg ''``) still serves a search that asks
    for it: the missing level is ray-cast on demand instead of failing the request.
    """

    def __init__(self, primary: PanoramaProvider, fallback: PanoramaProvider):
        self.primary, self.fallback = primary, fallback
        levels = getattr(primary, "levels", None)  # PanoramaDB.levels: [{"height_px": ..., ...}, ...]
        self._heights = {int(lv["height_px"]) for lv in levels} if levels else None

    def panoramas(self, positions_m: np.ndarray, height_px: int) -> np.ndarray:
        if self._heights is not None and int(height_px) not in self._heights:
            return self.fallback.panoramas(positions_m, height_px)
        return self.primary.panoramas(positions_m, height_px)


def apply_lut(lut: np.ndarray, a: np.ndarray) -> np.ndarray:
    """``lut[a]`` for a uint8 array: cv2.LUT where it applies (about 3x faster than numpy's
    fancy indexing on a batch of panoramas, same values)."""
    a = np.asarray(a)
    if a.dtype != np.uint8 or a.ndim < 2 or a.size == 0 or not a.flags.c_contiguous:
        return lut[a]
    import cv2

    return cv2.LUT(a.reshape(-1, a.shape[-1]), lut).reshape(a.shape)


class SkylinePanoramas:
    """A :class:`PanoramaProvider` mapping another provider's MATERIALS panoramas to the
    2-class SKYLINE set (sky 0, everything else 1, void kept): the skyline baseline [21]."""

    def __init__(self, inner: PanoramaProvider):
        self.inner = inner
        lut = np.where(np.arange(256) == SKY, 0, 1).astype(np.uint8)
        lut[VOID] = VOID
        self._lut = lut

    def panoramas(self, positions_m: np.ndarray, height_px: int) -> np.ndarray:
        return apply_lut(self._lut, self.inner.panoramas(positions_m, height_px))


class MappedPanoramas:
    """Another provider's panoramas through a 256-entry class LUT (model/query class compatibility)."""

    def __init__(self, inner: PanoramaProvider, lut: np.ndarray):
        self.inner = inner
        self._lut = np.asarray(lut, dtype=np.uint8).reshape(256)
        self.levels = getattr(inner, "levels", None)

    def panoramas(self, positions_m: np.ndarray, height_px: int) -> np.ndarray:
        return apply_lut(self._lut, self.inner.panoramas(positions_m, height_px))
