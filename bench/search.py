"""Search benchmark: the fast path vs exhaustive exact scoring on the paper's search space.

placeholder: filled in below
"""

from __future__ import annotations

import numpy as np


class StoredPanoramas:
    """A PanoramaProvider over panoramas already in memory (``{height: (P, H, 2H)}`` for the
    positions ``positions_m``), falling back to ``fallback`` for other heights/positions.

    Timing the search against it measures the search, not the rendering (report that apart).
    """

    def __init__(self, positions_m: np.ndarray, store: dict[int, np.ndarray], fallback=None):
        self.store = {int(h): np.asarray(v) for h, v in store.items()}
        self.index = {self._key(p): i for i, p in enumerate(np.asarray(positions_m, float))}
        self.fallback = fallback

    @staticmethod
    def _key(p) -> tuple:
        return (round(float(p[0]), 4), round(float(p[1]), 4), round(float(p[2]), 4))

    def panoramas(self, positions_m: np.ndarray, height_px: int) -> np.ndarray:
        pos = np.asarray(positions_m, float).reshape(-1, 3)
        arr = self.store.get(int(height_px))
        if arr is not None:
            try:
                return arr[[self.index[self._key(p)] for p in pos]]
            except KeyError:
                pass
        if self.fallback is None:
            raise KeyError(f"no stored panoramas at height {height_px} for these positions")
        out = self.fallback.panoramas(pos, height_px)
        return out
