"""Class sets (paper eq. 4), their palettes, and how they map onto each other.

A class set is data: ids 0..n-1 with names, RGB colours and a *role* per class (``sky``,
``facade``, ``vegetation``, ``ground``, ``other``: what :mod:`semvps.classcompat` needs to
merge classes a model or a query lacks). ``VOID`` (255) marks pixels that take no part in
any score (unlabelled, dynamic objects).

Sets, by name in :data:`CLASS_SETS` (:func:`get_class_set`):

* ``materials`` -- the paper's six: sky, stone, glass, metal, foliage, others (the default);
* ``coarse``    -- sky, building, vegetation, ground: LoD2 models (walls / roofs / terrain,
  no materials) with a generic segmenter (Cityscapes, ADE20K);
* ``fine``      -- the paper's future-work set (§5.2): sky, concrete, stone, glass, metal,
  wood, brick, foliage, others;
* ``skyline``   -- sky / non-sky, the skyline-matching baseline.

Every set maps to and from the paper's ``materials`` (:func:`class_set_lut`), and any two
sets through it. Colours a set shares with the paper's keep the paper's colours.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

VOID = 255

#: What a class is, for merging classes a model or a query lacks (:mod:`semvps.classcompat`).
ROLES = ("sky", "facade", "vegetation", "ground", "other")


@dataclass(frozen=True)
class ClassSet:
    """An ordered set of material classes; class id = index in ``names``."""

    name: str
    names: tuple[str, ...]
    colors_rgb: tuple[tuple[int, int, int], ...]
    #: role per class (:data:`ROLES`); empty: "sky" for a class named sky, "other" for the rest.
    #: Not part of equality: a set read back from a DB's metadata (names and colours) equals
    #: the shipped set of that name.
    roles: tuple[str, ...] = field(default=(), compare=False)

    def __post_init__(self) -> None:
        if len(self.names) != len(self.colors_rgb):
            raise ValueError(f"class set {self.name!r}: {len(self.names)} names but {len(self.colors_rgb)} colours")
        if len(self.names) >= VOID:
            raise ValueError(f"class set {self.name!r}: at most {VOID} classes")
        if not self.roles:
            object.__setattr__(self, "roles", tuple("sky" if n == "sky" else "other" for n in self.names))
        if len(self.roles) != len(self.names) or not set(self.roles) <= set(ROLES):
            raise ValueError(f"class set {self.name!r}: roles must be one of {ROLES} per class, got {self.roles}")

    def role(self, class_id: int) -> str:
        """The role of a class id ("sky", "facade", "vegetation", "ground", "other")."""
        return self.roles[class_id]

    def ids_with_role(self, role: str) -> tuple[int, ...]:
        return tuple(i for i, r in enumerate(self.roles) if r == role)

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
    roles=("sky", "facade", "facade", "facade", "vegetation", "other"),
)

#: Sky / non-sky: what skyline matching (the paper's baseline [21]) uses.
SKYLINE = ClassSet(name="skyline", names=("sky", "nonsky"), colors_rgb=((0, 0, 0), (255, 255, 255)))

#: Sky / building / vegetation / ground: LoD2 models with a generic segmenter. Colours:
#: sky black (as the paper's), the rest Cityscapes' building grey, vegetation olive, road purple.
COARSE = ClassSet(
    name="coarse",
    names=("sky", "building", "vegetation", "ground"),
    colors_rgb=((0, 0, 0), (70, 70, 70), (107, 142, 35), (128, 64, 128)),
    roles=("sky", "facade", "vegetation", "ground"),
)

#: The paper's §5.2 future-work materials: concrete, stone, glass, metal, wood, brick, with
#: sky, foliage and others; the paper's classes keep the paper's colours.
FINE = ClassSet(
    name="fine",
    names=("sky", "concrete", "stone", "glass", "metal", "wood", "brick", "foliage", "others"),
    colors_rgb=((0, 0, 0), (128, 128, 128), (0, 0, 255), (0, 255, 0), (255, 165, 0), (139, 69, 19), (178, 34, 34),
                (255, 255, 0), (173, 216, 230)),
    roles=("sky", "facade", "facade", "facade", "facade", "facade", "facade", "vegetation", "other"),
)

SKY, STONE, GLASS, METAL, FOLIAGE, OTHERS = range(6)

CLASS_SETS: dict[str, ClassSet] = {c.name: c for c in (MATERIALS, SKYLINE, COARSE, FINE)}

#: class name of each set -> class name of the paper's ``materials`` (and back). Lossy where
#: the sets differ: coarse "building" is stone (the paper's generic facade class), fine
#: concrete and brick are stone, fine wood is others (the shipped materials rules call wood
#: others); materials "others" (ground, roofs, doors) is coarse "ground".
_TO_MATERIALS: dict[str, dict[str, str]] = {
    "materials": {n: n for n in MATERIALS.names},
    "skyline": {"sky": "sky", "nonsky": "others"},
    "coarse": {"sky": "sky", "building": "stone", "vegetation": "foliage", "ground": "others"},
    "fine": {"sky": "sky", "concrete": "stone", "stone": "stone", "glass": "glass", "metal": "metal", "wood": "others",
             "brick": "stone", "foliage": "foliage", "others": "others"},
}
_FROM_MATERIALS: dict[str, dict[str, str]] = {
    "materials": {n: n for n in MATERIALS.names},
    "skyline": {"sky": "sky", "stone": "nonsky", "glass": "nonsky", "metal": "nonsky", "foliage": "nonsky", "others": "nonsky"},
    "coarse": {"sky": "sky", "stone": "building", "glass": "building", "metal": "building", "foliage": "vegetation",
               "others": "ground"},
    "fine": {n: n for n in MATERIALS.names},
}

#: Pairs where going through the paper's set would lose the role: fine wood is a facade
#: material (coarse building), though the paper's set calls wood others.
_DIRECT: dict[tuple[str, str], dict[str, str]] = {("fine", "coarse"): {"wood": "building"}}


def get_class_set(name: "str | ClassSet") -> ClassSet:
    """A class set by name ("materials", "coarse", "fine", "skyline"); KeyError listing the known ones."""
    if isinstance(name, ClassSet):
        return name
    key = str(name).strip().lower()
    if key not in CLASS_SETS:
        raise KeyError(f"unknown class set {name!r} (known: {', '.join(CLASS_SETS)})")
    return CLASS_SETS[key]


def to_materials_names(class_set: ClassSet) -> dict[str, str]:
    """Class name of ``class_set`` -> class name of the paper's set."""
    try:
        return dict(_TO_MATERIALS[class_set.name])
    except KeyError:
        raise KeyError(f"class set {class_set.name!r} has no mapping to the paper's materials") from None


def from_materials_names(class_set: ClassSet) -> dict[str, str]:
    """Class name of the paper's set -> class name of ``class_set``."""
    try:
        return dict(_FROM_MATERIALS[class_set.name])
    except KeyError:
        raise KeyError(f"class set {class_set.name!r} has no mapping from the paper's materials") from None


def class_set_lut(src: ClassSet, dst: ClassSet) -> np.ndarray:
    """(256,) uint8 lookup table: class id of ``src`` -> class id of ``dst`` (through the
    paper's set when neither is it); void and unused ids -> VOID. Identity for src == dst.

    >>> int(class_set_lut(FINE, COARSE)[FINE.id("brick")]) == COARSE.id("building")
    True
    """
    lut = np.full(256, VOID, dtype=np.uint8)
    if src == dst:
        lut[: src.n] = np.arange(src.n, dtype=np.uint8)
        return lut
    to_m = to_materials_names(src) if src.name != "materials" else None
    from_m = from_materials_names(dst) if dst.name != "materials" else None
    direct = _DIRECT.get((src.name, dst.name), {})
    for i, n in enumerate(src.names):
        m = to_m[n] if to_m is not None else n
        d = direct.get(n, from_m[m] if from_m is not None else m)
        lut[i] = dst.names.index(d)
    return lut


def convert_labels(labels: np.ndarray, src: ClassSet, dst: ClassSet) -> np.ndarray:
    """A label image of ``src`` ids -> ``dst`` ids (:func:`class_set_lut`; void stays void)."""
    return class_set_lut(src, dst)[np.asarray(labels, dtype=np.uint8)]


def to_skyline(labels: np.ndarray) -> np.ndarray:
    """Map a MATERIALS label image to the SKYLINE set (void stays void)."""
    labels = np.asarray(labels)
    out = np.where(labels == SKY, 0, 1).astype(np.uint8)
    out[labels == VOID] = VOID
    return out
