"""Material class sets (paper eq. 4) and their palettes.

A class set is data: ids 0..n-1 with names and RGB colours. ``VOID`` (255) marks
pixels that take no part in any score (unlabelled, dynamic objects).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

VOID = 255


@dataclass(frozen=True)
class ClassSet:
    """An ordered set of material classes; class id = index in ``names``."""

    name: str
    names: tuple[str, ...]
    colors_rgb: tuple[tuple[int, int, int], ...]

    def __post_init__(self) -> None:
        if len(self.names) != len(self.colors_rgb):
            raise ValueError(f"class set {self.name!r}: {len(self.names)} names but {len(self.colors_rgb)} colours")
        if len(self.names) >= VOID:
            raise ValueError(f"class set {self.name!r}: at most {VOID} classes")

    @property
    def n(self) -> int:
        return len(self.names)

    def id(self, name: str) -> int:
        try:
            return self.names.index(name.lower())
        except ValueError:
            raise KeyError(f"class {name!r} not in class set {self.name!r} ({', '.join(self.names)})") from None

    def palette(self) -> np.ndarray:
        """(256, 3) uint8 lookup table: class id -> RGB; void and unused ids are white."""
        lut = np.full((256, 3), 255, dtype=np.uint8)
        lut[: self.n] = np.asarray(self.colors_rgb, dtype=np.uint8)
        return lut

    def colorize(self, labels: np.ndarray) -> np.ndarray:
        """Class-id image (H, W) uint8 -> RGB image (H, W, 3) uint8 in this set's palette."""
        return self.palette()[np.asarray(labels, dtype=np.uint8)]

    def from_rgb(self, rgb: np.ndarray) -> tuple[np.ndarray, dict[tuple[int, int, int], int]]:
        """RGB image in this palette -> class ids; unknown colours become VOID.

        Returns the labels and ``{colour: pixel_count}`` of the colours not in the palette
        (white is read as void and not reported).
        """
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] < 3:
            raise ValueError(f"expected an RGB image (H, W, 3), got shape {rgb.shape}")
        code = (rgb[..., 0].astype(np.int32) << 16) | (rgb[..., 1].astype(np.int32) << 8) | rgb[..., 2].astype(np.int32)
        labels = np.full(code.shape, VOID, dtype=np.uint8)
        known = np.zeros(code.shape, dtype=bool)
        for cid, (r, g, b) in enumerate(self.colors_rgb):
            m = code == ((r << 16) | (g << 8) | b)
            labels[m] = cid
            known |= m
        known |= code == 0xFFFFFF
        unknown: dict[tuple[int, int, int], int] = {}
        if not known.all():
            vals, counts = np.unique(code[~known], return_counts=True)
            for v, c in zip(vals.tolist(), counts.tolist()):
                unknown[((v >> 16) & 255, (v >> 8) & 255, v & 255)] = int(c)
        return labels, unknown


#: The paper's six classes and colours (sky black, stone blue, glass green, metal orange,
#: foliage yellow, others light blue).
MATERIALS = ClassSet(
    name="materials",
    names=("sky", "stone", "glass", "metal", "foliage", "others"),
    colors_rgb=((0, 0, 0), (0, 0, 255), (0, 255, 0), (255, 165, 0), (255, 255, 0), (173, 216, 230)),
)

#: Sky / non-sky: what skyline matching (the paper's baseline [21]) uses.
SKYLINE = ClassSet(name="skyline", names=("sky", "nonsky"), colors_rgb=((0, 0, 0), (255, 255, 255)))

SKY, STONE, GLASS, METAL, FOLIAGE, OTHERS = range(6)

CLASS_SETS: dict[str, ClassSet] = {c.name: c for c in (MATERIALS, SKYLINE)}


def to_skyline(labels: np.ndarray) -> np.ndarray:
    """Map a MATERIALS label image to the SKYLINE set (void stays void)."""
    labels = np.asarray(labels)
    out = np.where(labels == SKY, 0, 1).astype(np.uint8)
    out[labels == VOID] = VOID
    return out
