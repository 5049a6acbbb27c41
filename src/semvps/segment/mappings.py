"""Source label sets (Cityscapes, ADE20K, the paper's materials) and their mapping to materials.

A *source label set* is what a labeller or a segmentation network speaks: class names in
channel / train-id order, their visualisation colours, and how a single-channel label PNG
stores them. A :class:`Mapping` sends each source class (or a raw colour or a raw value)
to a material name of the target :class:`~semvps.classes.ClassSet`, or to ``"void"``.

Material decisions of the presets (paper classes: sky, stone, glass, metal, foliage,
others; void takes no part in any score):

* **Ground surfaces -> others** (road, sidewalk, terrain, ground, earth, floor, parking,
  path, ...). The city model carries a ground surface labelled *others*, so road pixels in
  the photo match the model's ground; mapping them to void would throw away the
  ground/facade boundary and the horizon-line cue that ground pixels give.
* **Dynamic objects -> void** (person, rider, car, truck, bus, train, motorcycle,
  bicycle, and ADE20K's van, boat, ship, airplane, minibike, animal): the model has no
  such objects, so they take no part in scoring (paper §1, §5.1: "dynamic objects ... can
  be removed from positioning").
* **Street furniture made of metal -> metal** (pole, traffic light, traffic sign,
  streetlight, guard rail, railing, escalator): that is their material, they are thin so
  their share of any score is small whatever they are called, and a model that does carry
  city furniture (CityGML CityFurniture) labels them metal. Calling them *others* would
  put ground-like pixels in the middle of the sky or a facade.
* **Fences -> others**: Cityscapes/ADE20K fences are of mixed material (wood, wire mesh,
  metal, concrete), often see-through, and stand on the ground next to the ground surface
  that the model labels others; no single facade material fits.
* **Buildings -> stone** (building, wall, house, skyscraper, tower, hovel, column,
  bridge, tunnel) unless a finer class exists: windowpane / glass / mirror -> glass,
  door -> others.
* **Vegetation -> foliage** (vegetation, tree, grass, plant, palm, flower).
* **Natural terrain and water -> others** (mountain, hill, rock, sand, water, sea, ...):
  the model has no such material; *others* is its catch-all class.
* Everything else (indoor objects, signs on shops, awnings, ...) -> others.

**Other class sets** (:mod:`semvps.classes`): every preset takes the target class set.
For ``fine`` (a superset of the paper's names) the presets are the paper-set presets (a
generic segmenter has no concrete, wood or brick). For ``coarse`` (sky / building /
vegetation / ground) they have their own tables: buildings, walls, windows, doors, bridges
-> building; vegetation -> vegetation; road, sidewalk, terrain, ground, fences, water ->
ground; poles, traffic lights and signs, guard rails, street lights -> **void** (an LoD2
model has no street furniture, and "building" pixels in the sky would be mismatches);
ADE20K classes not listed (indoor objects, shop signs, distant mountains) -> void. Any
other set with a mapping from the paper's (``skyline``) gets the paper-set presets
translated through it.

Colours that two source classes share with *different* materials (ADE20K's palette gives
road and skyscraper the same grey (140, 140, 140)) cannot be told apart in a colour image;
they are read as void and reported (single-channel id PNGs have no such ambiguity).
"""

from __future__ import annotations

import json
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..classes import COARSE, MATERIALS, VOID, ClassSet, class_set_lut, from_materials_names
from ..query import QueryError

RGB = tuple[int, int, int]
WHITE: RGB = (255, 255, 255)
BLACK: RGB = (0, 0, 0)


@dataclass(frozen=True)
class SourceLabels:
    """A label set as a labeller or network writes it.

    ``names[i]`` is class ``i`` (network output channel / train id); ``colors_rgb[i]`` its
    visualisation colour (``None`` where there is none). A single-channel PNG stores class
    ``i`` as the value ``i + id_offset``; the values in ``void_ids`` mean void, and so do
    the colours in ``void_colors``.
    """

    name: str
    names: tuple[str, ...]
    colors_rgb: tuple[RGB | None, ...]
    id_offset: int = 0
    void_ids: tuple[int, ...] = (VOID,)
    void_colors: tuple[RGB, ...] = ()

    def __post_init__(self) -> None:
        if len(self.names) != len(self.colors_rgb):
            raise QueryError(f"label set {self.name!r}: {len(self.names)} names but {len(self.colors_rgb)} colours")
        if len(set(self.names)) != len(self.names):
            dup = sorted({n for n in self.names if self.names.count(n) > 1})
            raise QueryError(f"label set {self.name!r}: duplicate class names {dup}")

    @property
    def n(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        key = _norm_name(name)
        for i, n in enumerate(self.names):
            if _norm_name(n) == key:
                return i
        raise QueryError(f"class {name!r} is not in label set {self.name!r} ({', '.join(self.names)})")


def _norm_name(name: str) -> str:
    return " ".join(str(name).strip().lower().replace("_", " ").split())


# --- Cityscapes -------------------------------------------------------------------------
# The 19 train classes (train ids 0..18) with the colours of cityscapesScripts' labels.py.
_CITYSCAPES: tuple[tuple[str, RGB, str], ...] = (
    ("road", (128, 64, 128), "others"),
    ("sidewalk", (244, 35, 232), "others"),
    ("building", (70, 70, 70), "stone"),
    ("wall", (102, 102, 156), "stone"),
    ("fence", (190, 153, 153), "others"),
    ("pole", (153, 153, 153), "metal"),
    ("traffic light", (250, 170, 30), "metal"),
    ("traffic sign", (220, 220, 0), "metal"),
    ("vegetation", (107, 142, 35), "foliage"),
    ("terrain", (152, 251, 152), "others"),
    ("sky", (70, 130, 180), "sky"),
    ("person", (220, 20, 60), "void"),
    ("rider", (255, 0, 0), "void"),
    ("car", (0, 0, 142), "void"),
    ("truck", (0, 0, 70), "void"),
    ("bus", (0, 60, 100), "void"),
    ("train", (0, 80, 100), "void"),
    ("motorcycle", (0, 0, 230), "void"),
    ("bicycle", (119, 11, 32), "void"),
)
# Colours of the non-train classes that appear in gtFine *_color.png images.
_CITYSCAPES_EXTRA_COLORS: dict[RGB, str] = {
    (111, 74, 0): "void",  # dynamic
    (81, 0, 81): "others",  # ground
    (250, 170, 160): "others",  # parking
    (230, 150, 140): "others",  # rail track
    (180, 165, 180): "metal",  # guard rail
    (150, 100, 100): "stone",  # bridge
    (150, 120, 90): "stone",  # tunnel
    (0, 0, 90): "void",  # caravan
    (0, 0, 110): "void",  # trailer
}

# --- ADE20K (SceneParsing, 150 classes) ------------------------------------------------
# Names and palette as in mmsegmentation's ADE20KDataset (the CSAIL colour table); class i
# is network channel i (reduce_zero_label), stored as i + 1 in the official annotation
# PNGs, where 0 is "other objects" (void).
_ADE_NAMES = (
    "wall", "building", "sky", "floor", "tree", "ceiling", "road", "bed", "windowpane", "grass",
    "cabinet", "sidewalk", "person", "earth", "door", "table", "mountain", "plant", "curtain", "chair",
    "car", "water", "painting", "sofa", "shelf", "house", "sea", "mirror", "rug", "field",
    "armchair", "seat", "fence", "desk", "rock", "wardrobe", "lamp", "bathtub", "railing", "cushion",
    "base", "box", "column", "signboard", "chest of drawers", "counter", "sand", "sink", "skyscraper", "fireplace",
    "refrigerator", "grandstand", "path", "stairs", "runway", "case", "pool table", "pillow", "screen door", "stairway",
    "river", "bridge", "bookcase", "blind", "coffee table", "toilet", "flower", "book", "hill", "bench",
    "countertop", "stove", "palm", "kitchen island", "computer", "swivel chair", "boat", "bar", "arcade machine", "hovel",
    "bus", "towel", "light", "truck", "tower", "chandelier", "awning", "streetlight", "booth", "television receiver",
    "airplane", "dirt track", "apparel", "pole", "land", "bannister", "escalator", "ottoman", "bottle", "buffet",
    "poster", "stage", "van", "ship", "fountain", "conveyer belt", "canopy", "washer", "plaything", "swimming pool",
    "stool", "barrel", "basket", "waterfall", "tent", "bag", "minibike", "cradle", "oven", "ball",
    "food", "step", "tank", "trade name", "microwave", "pot", "animal", "bicycle", "lake", "dishwasher",
    "screen", "blanket", "sculpture", "hood", "sconce", "vase", "traffic light", "tray", "ashcan", "fan",
    "pier", "crt screen", "plate", "monitor", "bulletin board", "shower", "radiator", "glass", "clock", "flag",
)  # fmt: skip
_ADE_PALETTE: tuple[RGB, ...] = (
    (120, 120, 120), (180, 120, 120), (6, 230, 230), (80, 50, 50), (4, 200, 3), (120, 120, 80), (140, 140, 140),
    (204, 5, 255), (230, 230, 230), (4, 250, 7), (224, 5, 255), (235, 255, 7), (150, 5, 61), (120, 120, 70),
    (8, 255, 51), (255, 6, 82), (143, 255, 140), (204, 255, 4), (255, 51, 7), (204, 70, 3), (0, 102, 200),
    (61, 230, 250), (255, 6, 51), (11, 102, 255), (255, 7, 71), (255, 9, 224), (9, 7, 230), (220, 220, 220),
    (255, 9, 92), (112, 9, 255), (8, 255, 214), (7, 255, 224), (255, 184, 6), (10, 255, 71), (255, 41, 10),
    (7, 255, 255), (224, 255, 8), (102, 8, 255), (255, 61, 6), (255, 194, 7), (255, 122, 8), (0, 255, 20),
    (255, 8, 41), (255, 5, 153), (6, 51, 255), (235, 12, 255), (160, 150, 20), (0, 163, 255), (140, 140, 140),
    (250, 10, 15), (20, 255, 0), (31, 255, 0), (255, 31, 0), (255, 224, 0), (153, 255, 0), (0, 0, 255),
    (255, 71, 0), (0, 235, 255), (0, 173, 255), (31, 0, 255), (11, 200, 200), (255, 82, 0), (0, 255, 245),
    (0, 61, 255), (0, 255, 112), (0, 255, 133), (255, 0, 0), (255, 163, 0), (255, 102, 0), (194, 255, 0),
    (0, 143, 255), (51, 255, 0), (0, 82, 255), (0, 255, 41), (0, 255, 173), (10, 0, 255), (173, 255, 0),
    (0, 255, 153), (255, 92, 0), (255, 0, 255), (255, 0, 245), (255, 0, 102), (255, 173, 0), (255, 0, 20),
    (255, 184, 184), (0, 31, 255), (0, 255, 61), (0, 71, 255), (255, 0, 204), (0, 255, 194), (0, 255, 82),
    (0, 10, 255), (0, 112, 255), (51, 0, 255), (0, 194, 255), (0, 122, 255), (0, 255, 163), (255, 153, 0),
    (0, 255, 10), (255, 112, 0), (143, 255, 0), (82, 0, 255), (163, 255, 0), (255, 235, 0), (8, 184, 170),
    (133, 0, 255), (0, 255, 92), (184, 0, 255), (255, 0, 31), (0, 184, 255), (0, 214, 255), (255, 0, 112),
    (92, 255, 0), (0, 224, 255), (112, 224, 255), (70, 184, 160), (163, 0, 255), (153, 0, 255), (71, 255, 0),
    (255, 0, 163), (255, 204, 0), (255, 0, 143), (0, 255, 235), (133, 255, 0), (255, 0, 235), (245, 0, 255),
    (255, 0, 122), (255, 245, 0), (10, 190, 212), (214, 255, 0), (0, 204, 255), (20, 0, 255), (255, 255, 0),
    (0, 153, 255), (0, 41, 255), (0, 255, 204), (41, 0, 255), (41, 255, 0), (173, 0, 255), (0, 245, 255),
    (71, 0, 255), (122, 0, 255), (0, 255, 184), (0, 92, 255), (184, 255, 0), (0, 133, 255), (255, 214, 0),
    (25, 194, 194), (102, 255, 0), (92, 0, 255),
)  # fmt: skip
# ADE20K classes that are not "others" (the default for the remaining ~100 classes: indoor
# objects, shop signs, awnings, natural terrain, water ...). See the module docstring.
_ADE_MATERIALS: dict[str, str] = {
    "sky": "sky",
    # buildings and built structure
    "wall": "stone", "building": "stone", "house": "stone", "skyscraper": "stone", "tower": "stone",
    "hovel": "stone", "column": "stone", "bridge": "stone",
    # glass
    "windowpane": "glass", "glass": "glass", "mirror": "glass",
    # metal street furniture
    "pole": "metal", "streetlight": "metal", "traffic light": "metal", "signboard": "metal",
    "railing": "metal", "escalator": "metal",
    # vegetation
    "tree": "foliage", "grass": "foliage", "plant": "foliage", "palm": "foliage", "flower": "foliage",
    # dynamic objects
    "person": "void", "car": "void", "bus": "void", "truck": "void", "van": "void", "boat": "void",
    "ship": "void", "airplane": "void", "minibike": "void", "bicycle": "void", "animal": "void",
    # explicitly others (finer than "building"): doors, ground surfaces, fences
    "door": "others", "screen door": "others", "road": "others", "sidewalk": "others", "floor": "others",
    "earth": "others", "field": "others", "path": "others", "land": "others", "dirt track": "others",
    "runway": "others", "fence": "others",
}  # fmt: skip


# --- coarse class set (sky / building / vegetation / ground) ---------------------------
_CITYSCAPES_COARSE: dict[str, str] = {
    "road": "ground", "sidewalk": "ground", "building": "building", "wall": "building", "fence": "ground",
    "pole": "void", "traffic light": "void", "traffic sign": "void", "vegetation": "vegetation", "terrain": "ground",
    "sky": "sky", "person": "void", "rider": "void", "car": "void", "truck": "void", "bus": "void", "train": "void",
    "motorcycle": "void", "bicycle": "void",
}  # fmt: skip
_CITYSCAPES_EXTRA_COLORS_COARSE: dict[RGB, str] = {
    (111, 74, 0): "void", (81, 0, 81): "ground", (250, 170, 160): "ground", (230, 150, 140): "ground",
    (180, 165, 180): "void", (150, 100, 100): "building", (150, 120, 90): "building", (0, 0, 90): "void", (0, 0, 110): "void",
}  # fmt: skip
# ADE20K -> coarse; classes not listed are void (indoor objects, shop signs, mountains ...).
_ADE_COARSE: dict[str, str] = {
    "sky": "sky",
    "wall": "building", "building": "building", "house": "building", "skyscraper": "building", "tower": "building",
    "hovel": "building", "column": "building", "bridge": "building", "windowpane": "building", "door": "building",
    "screen door": "building", "awning": "building", "canopy": "building", "booth": "building",
    "tree": "vegetation", "grass": "vegetation", "plant": "vegetation", "palm": "vegetation", "flower": "vegetation",
    "road": "ground", "sidewalk": "ground", "floor": "ground", "earth": "ground", "field": "ground", "path": "ground",
    "land": "ground", "dirt track": "ground", "runway": "ground", "fence": "ground", "sand": "ground", "rock": "ground",
    "water": "ground", "sea": "ground", "river": "ground", "lake": "ground", "stairs": "ground", "stairway": "ground",
    "step": "ground",
}  # fmt: skip


def _translate(table: dict, class_set: ClassSet) -> dict:
    """A paper-set preset table (values: material names or "void") for another class set,
    through that set's mapping from the paper's; unchanged for sets without one."""
    if class_set.name == MATERIALS.name:
        return dict(table)
    try:
        fm = from_materials_names(class_set)
    except KeyError:
        return dict(table)
    return {k: (v if v == "void" else fm.get(v, v)) for k, v in table.items()}


def cityscapes_labels() -> SourceLabels:
    """Cityscapes' 19 train classes; single-channel PNGs hold train ids (255 = ignore)."""
    return SourceLabels("cityscapes", tuple(n for n, _, _ in _CITYSCAPES), tuple(c for _, c, _ in _CITYSCAPES),
                        id_offset=0, void_ids=(VOID,), void_colors=(BLACK,))


def ade20k_labels() -> SourceLabels:
    """ADE20K SceneParsing's 150 classes; single-channel PNGs hold 1..150 (0 = other/void)."""
    return SourceLabels("ade20k", _ADE_NAMES, _ADE_PALETTE, id_offset=1, void_ids=(0,), void_colors=(BLACK,))


def materials_labels(class_set: ClassSet = MATERIALS) -> SourceLabels:
    """A class set read as itself: ids 0..n-1, its palette, 255 / white = void."""
    return SourceLabels(class_set.name, class_set.names, class_set.colors_rgb, id_offset=0,
                        void_ids=(VOID,), void_colors=(WHITE,))


@dataclass(frozen=True)
class Mapping:
    """Source labels -> target material names (or ``"void"``).

    Lookup order for a colour: ``color_to_material`` (explicit colours win), then the
    colour of a source class, mapped through ``class_to_material``. For a single-channel
    value: ``id_to_material``, then ``value - id_offset`` as a source class. A source class
    missing from ``class_to_material`` takes ``default`` (an error when ``default`` is None).
    """

    name: str
    labels: SourceLabels | None
    class_to_material: dict[str, str] = field(default_factory=dict)
    color_to_material: dict[RGB, str] = field(default_factory=dict)
    id_to_material: dict[int, str] = field(default_factory=dict)
    default: str | None = None

    @property
    def n_classes(self) -> int | None:
        return None if self.labels is None else self.labels.n

    def output_classes(self, class_set: ClassSet = MATERIALS) -> frozenset[int]:
        """The class ids of ``class_set`` this mapping can produce (void excluded): what a
        segmenter or labeller speaking it can ever output (for :mod:`semvps.classcompat`)."""
        out: set[int] = set()
        if self.labels is not None:
            out.update(int(v) for v in self.class_lut(class_set))
        out.update(self.id_table(class_set).values())
        out.update(self.color_table(class_set)[0].values())
        out.discard(VOID)
        return frozenset(out)

    def material_of_class(self, index: int) -> str:
        if self.labels is None:
            raise QueryError(f"mapping {self.name!r} has no source classes (only colours / values)")
        src = self.labels.names[index]
        key = _norm_name(src)
        for k, v in self.class_to_material.items():
            if _norm_name(k) == key:
                return v
        if self.default is None:
            raise QueryError(f"mapping {self.name!r} does not say which material class {src!r} is")
        return self.default

    def class_lut(self, class_set: ClassSet = MATERIALS) -> np.ndarray:
        """(n_source,) uint8: source class index (network channel) -> target class id / VOID."""
        if self.labels is None:
            raise QueryError(f"mapping {self.name!r} has no source classes; a segmenter needs a label set")
        return np.array([_target_id(self.material_of_class(i), class_set, self.name) for i in range(self.labels.n)], np.uint8)

    def id_table(self, class_set: ClassSet = MATERIALS) -> dict[int, int]:
        """Single-channel value -> target id, for every value this mapping knows."""
        table: dict[int, int] = {}
        if self.labels is not None:
            lut = self.class_lut(class_set)
            for i in range(self.labels.n):
                v = i + self.labels.id_offset
                if 0 <= v <= 255:
                    table[v] = int(lut[i])
            for v in self.labels.void_ids:
                table[int(v)] = VOID
        for v, m in self.id_to_material.items():
            table[int(v)] = _target_id(m, class_set, self.name)
        return table

    def color_table(self, class_set: ClassSet = MATERIALS) -> tuple[dict[int, int], dict[int, tuple[str, ...]]]:
        """RGB code (r<<16|g<<8|b) -> target id, and the ambiguous codes (read as void)
        with the source classes that share them."""
        table: dict[int, int] = {}
        owners: dict[int, list[str]] = {}
        ambiguous: dict[int, tuple[str, ...]] = {}
        if self.labels is not None:
            for c in self.labels.void_colors:
                table[_code(c)] = VOID
            lut = self.class_lut(class_set)
            for i, c in enumerate(self.labels.colors_rgb):
                if c is None:
                    continue
                k = _code(c)
                if k in owners and table[k] != int(lut[i]):
                    ambiguous[k] = (*owners[k], self.labels.names[i])
                owners.setdefault(k, []).append(self.labels.names[i])
                table[k] = int(lut[i]) if k not in ambiguous else VOID
        for c, m in self.color_to_material.items():
            k = _code(c)
            table[k] = _target_id(m, class_set, self.name)
            ambiguous.pop(k, None)
        for k in ambiguous:
            table[k] = VOID
        return table, ambiguous


def _code(c: RGB) -> int:
    r, g, b = (int(x) for x in c)
    return (r << 16) | (g << 8) | b


def code_to_rgb(k: int) -> RGB:
    return ((k >> 16) & 255, (k >> 8) & 255, k & 255)


def _target_id(material: str, class_set: ClassSet, where: str) -> int:
    m = _norm_name(material)
    if m == "void":
        return VOID
    if m in class_set.names:
        return class_set.names.index(m)
    raise QueryError(f"mapping {where!r}: {material!r} is not a class of {class_set.name!r} "
                     f"({', '.join(class_set.names)}) nor 'void'")


def cityscapes_mapping(class_set: ClassSet = MATERIALS) -> Mapping:
    """Cityscapes train classes (+ the gtFine colours of the non-train classes) -> classes of
    ``class_set`` (the paper's materials by default; see the module docstring)."""
    if class_set.name == "coarse":
        return Mapping("cityscapes", cityscapes_labels(), dict(_CITYSCAPES_COARSE), dict(_CITYSCAPES_EXTRA_COLORS_COARSE))
    return Mapping("cityscapes", cityscapes_labels(), _translate({n: m for n, _, m in _CITYSCAPES}, class_set),
                   _translate(_CITYSCAPES_EXTRA_COLORS, class_set))


def ade20k_mapping(class_set: ClassSet = MATERIALS) -> Mapping:
    """ADE20K's 150 classes -> classes of ``class_set`` (materials: unlisted classes -> others;
    coarse: unlisted classes -> void)."""
    if class_set.name == "coarse":
        return Mapping("ade20k", ade20k_labels(), dict(_ADE_COARSE), default="void")
    return Mapping("ade20k", ade20k_labels(), _translate(_ADE_MATERIALS, class_set),
                   default=_translate({"_": "others"}, class_set)["_"])


def materials_mapping(class_set: ClassSet = MATERIALS) -> Mapping:
    """The identity: a label image already in ``class_set``'s ids / palette."""
    return Mapping(class_set.name, materials_labels(class_set), {n: n for n in class_set.names})


def class_set_mapping(src: ClassSet, dst: ClassSet = MATERIALS) -> Mapping:
    """A label image in ``src``'s ids / palette read into ``dst`` (through
    :func:`semvps.classes.class_set_lut`: coarse building -> stone, paper glass -> building ...)."""
    lut = class_set_lut(src, dst)
    table = {n: ("void" if lut[i] == VOID else dst.names[int(lut[i])]) for i, n in enumerate(src.names)}
    return Mapping(src.name, materials_labels(src), table)


def own_palette_mapping(class_set: ClassSet = MATERIALS) -> Mapping:
    """``class_set``'s own palette plus the paper's colours translated into it (the paper's
    blue stone is coarse building): what ``palette="materials"`` reads in any class set.
    Ids are the set's own."""
    m = materials_mapping(class_set)
    if class_set.name == MATERIALS.name:
        return m
    own = {tuple(c) for c in class_set.colors_rgb}
    paper = class_set_mapping(MATERIALS, class_set)
    extra = {tuple(c): paper.class_to_material[n] for n, c in zip(MATERIALS.names, MATERIALS.colors_rgb) if tuple(c) not in own}
    return Mapping(class_set.name, m.labels, m.class_to_material, extra)


def auto_candidates(class_set: ClassSet = MATERIALS) -> list[Mapping]:
    """The palettes ``palette="auto"`` tries on a colour image, in tie-break order: the class
    set's own (with the paper's colours), the coarse set's, Cityscapes', ADE20K's, the fine
    set's, each read into ``class_set`` whichever set it is."""
    out = [own_palette_mapping(class_set)]
    if class_set.name != COARSE.name:
        out.append(class_set_mapping(COARSE, class_set))
    for make in (cityscapes_mapping, ade20k_mapping):
        try:
            m = make(class_set)
            m.class_lut(class_set)
        except QueryError:
            continue  # the class set lacks a class these presets use
        out.append(m)
    from ..classes import FINE

    if class_set.name not in (FINE.name, "skyline"):
        out.append(class_set_mapping(FINE, class_set))
    return out


#: Palette names every class set reads: "materials" is the set's own palette (plus the
#: paper's colours), "paper" / "coarse" / "fine" that set's palette translated.
PRESETS = ("materials", "paper", "coarse", "fine", "cityscapes", "ade20k")


def preset(name: str, class_set: ClassSet = MATERIALS) -> Mapping:
    from ..classes import CLASS_SETS

    key = _norm_name(name)
    if key in ("materials", _norm_name(class_set.name)):
        return own_palette_mapping(class_set)
    if key == "paper":
        return class_set_mapping(MATERIALS, class_set)
    if key in CLASS_SETS and key != "skyline":
        return class_set_mapping(CLASS_SETS[key], class_set)
    if key == "cityscapes":
        return cityscapes_mapping(class_set)
    if key in ("ade20k", "ade"):
        return ade20k_mapping(class_set)
    raise QueryError(f"unknown label set / mapping {name!r} (presets: {', '.join(PRESETS)}, or a .toml mapping file)")


#: What a generic segmenter calls each role of a class set (a class name overrides its role):
#: how ``semvps render --palette cityscapes|ade20k`` writes a model's labels.
_RENDER_AS: dict[str, dict[str, str]] = {
    "cityscapes": {"sky": "sky", "facade": "building", "vegetation": "vegetation", "ground": "road", "other": "road"},
    "ade20k": {"sky": "sky", "facade": "building", "vegetation": "tree", "ground": "sidewalk", "other": "sidewalk",
               "glass": "windowpane"},
}
#: Output palettes of ``semvps render --palette``.
OUTPUT_PALETTES = ("materials", "paper", "coarse", "fine", "cityscapes", "ade20k", "ids")


def output_colors(name: str, class_set: ClassSet = MATERIALS) -> np.ndarray:
    """(256, 3) uint8: the colour each class id of ``class_set`` is written in (void included).

    ``materials``: the set's own palette (the paper's for the paper's set), void white;
    ``paper`` / ``coarse`` / ``fine``: the labels converted into that set
    (:func:`semvps.classes.class_set_lut`) in its palette; ``cityscapes`` / ``ade20k``: the
    colour of the class a generic segmenter of that data set gives the surface (every facade
    material is "building", ADE20K's glass "windowpane"; ground "road" / "sidewalk"), void
    black -- the image that segmenter would produce of the model, which ``palette="auto"``
    reads back (with the merges that data set implies: Cityscapes has no glass).
    """
    from ..classes import CLASS_SETS

    key = _norm_name(name)
    out = np.zeros((256, 3), np.uint8)
    if key in ("materials", _norm_name(class_set.name)) or key == "paper" and class_set.name == MATERIALS.name:
        out[:] = WHITE
        out[: class_set.n] = np.asarray(class_set.colors_rgb, np.uint8)
        return out
    if key == "paper" or (key in CLASS_SETS and key != "skyline"):
        dst = MATERIALS if key == "paper" else CLASS_SETS[key]
        lut = class_set_lut(class_set, dst)
        pal = np.full((256, 3), WHITE, np.uint8)
        pal[: dst.n] = np.asarray(dst.colors_rgb, np.uint8)
        return pal[lut]
    if key in _RENDER_AS:
        src = cityscapes_labels() if key == "cityscapes" else ade20k_labels()
        table = _RENDER_AS[key]
        for i, n in enumerate(class_set.names):
            out[i] = src.colors_rgb[src.index(table.get(n, table[class_set.role(i)]))]
        return out  # void and unused ids: black, both data sets' "unlabelled"
    raise QueryError(f"unknown output palette {name!r} (choose from {', '.join(OUTPUT_PALETTES)})")


def colorize(labels: np.ndarray, name: str, class_set: ClassSet = MATERIALS) -> np.ndarray:
    """(H, W) class ids of ``class_set`` -> (H, W, 3) uint8 in the output palette ``name``
    (:func:`output_colors`); ``"ids"`` returns the ids unchanged."""
    a = np.asarray(labels, dtype=np.uint8)
    if _norm_name(name) == "ids":
        return a
    return output_colors(name, class_set)[a]


# --- custom mappings ---------------------------------------------------------------------

_HEX = re.compile(r"^#?([0-9a-fA-F]{6})$")


def parse_color(text) -> RGB:
    """``"#rrggbb"``, ``"rrggbb"``, ``"r,g,b"`` or a 3-sequence of 0..255 -> (r, g, b)."""
    if isinstance(text, (list, tuple)):
        parts = list(text)
    else:
        s = str(text).strip()
        m = _HEX.match(s)
        if m:
            v = int(m.group(1), 16)
            return code_to_rgb(v)
        parts = [p for p in re.split(r"[,\s]+", s.strip("()[] ")) if p]
    try:
        vals = [int(p) for p in parts]
    except (TypeError, ValueError):
        raise QueryError(f"colour {text!r}: expected '#rrggbb' or 'r,g,b' with integers 0..255") from None
    if len(vals) != 3 or not all(0 <= v <= 255 for v in vals):
        raise QueryError(f"colour {text!r}: expected '#rrggbb' or 'r,g,b' with integers 0..255")
    return (vals[0], vals[1], vals[2])


def mapping_from_dict(d: dict, name: str = "custom", class_set: ClassSet = MATERIALS) -> Mapping:
    """Build a mapping from a parsed TOML/JSON table.

    Keys (all optional, at least one of ``classes``/``colors``/``ids``/``base``)::

        base = "cityscapes"            # start from a preset: its classes, colours, choices
        labels = ["bg", "wall", ...]   # or: a custom source label set (network channels)
        default = "others"             # material of source classes not listed in [classes]
        [classes]                      # source class name -> material name | "void"
        "traffic sign" = "void"
        [class_colors]                 # colours of custom source classes (with `labels`)
        wall = "#808080"
        [colors]                       # colour ("#rrggbb" / "r,g,b") -> material | "void"
        "#ff00ff" = "glass"
        [ids]                          # single-channel value -> material | "void"
        "7" = "others"
    """
    if not isinstance(d, dict):
        raise QueryError(f"mapping {name!r}: expected a table, got {type(d).__name__}")
    allowed = {"base", "labels", "default", "classes", "class_colors", "colors", "ids", "name", "id_offset", "void_ids"}
    bad = sorted(set(d) - allowed)
    if bad:
        raise QueryError(f"mapping {name!r}: unknown keys {bad} (allowed: {sorted(allowed)})")
    name = str(d.get("name", name))
    base: Mapping | None = None
    if "base" in d:
        b = d["base"]
        if not isinstance(b, str):
            raise QueryError(f"mapping {name!r}: base must be a preset name ({', '.join(PRESETS)})")
        base = preset(b, class_set)
    labels = base.labels if base else None
    if "labels" in d:
        if base is not None:
            raise QueryError(f"mapping {name!r}: give either base or labels, not both")
        names = d["labels"]
        if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
            raise QueryError(f"mapping {name!r}: labels must be a non-empty list of class names")
        cc = d.get("class_colors", {})
        if not isinstance(cc, dict):
            raise QueryError(f"mapping {name!r}: class_colors must be a table name -> colour")
        known = {_norm_name(n) for n in names}
        for k in cc:
            if _norm_name(k) not in known:
                raise QueryError(f"mapping {name!r}: class_colors names {k!r}, which is not in labels")
        ccn = {_norm_name(k): parse_color(v) for k, v in cc.items()}
        void_ids = d.get("void_ids", [VOID])
        labels = SourceLabels(name, tuple(names), tuple(ccn.get(_norm_name(n)) for n in names),
                              id_offset=int(d.get("id_offset", 0)), void_ids=tuple(int(v) for v in void_ids))
    elif "class_colors" in d:
        raise QueryError(f"mapping {name!r}: class_colors needs a labels list")
    classes = dict(base.class_to_material) if base else {}
    colors = dict(base.color_to_material) if base else {}
    ids = dict(base.id_to_material) if base else {}
    default = d.get("default", base.default if base else None)
    for k, v in _table(d, "classes", name).items():
        if labels is None:
            raise QueryError(f"mapping {name!r}: [classes] names source classes, so it needs base = "
                             f"'cityscapes'|'ade20k'|'materials' or a labels list")
        labels.index(k)  # raises naming the class when it is not in the label set
        classes[k] = _material_name(v, name, class_set)
    for k, v in _table(d, "colors", name).items():
        colors[parse_color(k)] = _material_name(v, name, class_set)
    for k, v in _table(d, "ids", name).items():
        try:
            iv = int(k)
        except ValueError:
            raise QueryError(f"mapping {name!r}: [ids] key {k!r} is not an integer") from None
        if not 0 <= iv <= 255:
            raise QueryError(f"mapping {name!r}: [ids] key {iv} is outside 0..255")
        ids[iv] = _material_name(v, name, class_set)
    if default is not None:
        default = _material_name(default, name, class_set)
    if labels is None and not colors and not ids:
        raise QueryError(f"mapping {name!r} maps nothing: give base, labels + classes, colors or ids")
    m = Mapping(name, labels, classes, colors, ids, default)
    if labels is not None:
        m.class_lut(class_set)  # every source class must resolve (or there is a default)
    return m


def _table(d: dict, key: str, name: str) -> dict:
    t = d.get(key, {})
    if not isinstance(t, dict):
        raise QueryError(f"mapping {name!r}: [{key}] must be a table")
    return t


def _material_name(v, where: str, class_set: ClassSet) -> str:
    if not isinstance(v, str):
        raise QueryError(f"mapping {where!r}: material {v!r} must be a class name string")
    _target_id(v, class_set, where)
    return _norm_name(v)


def load_mapping(path: str | Path, class_set: ClassSet = MATERIALS) -> Mapping:
    """Read a custom mapping from a ``.toml`` (or ``.json``) file; see :func:`mapping_from_dict`."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise QueryError(f"cannot read mapping file {p}: {e.strerror or e}") from None
    try:
        d = json.loads(text) if p.suffix.lower() == ".json" else tomllib.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise QueryError(f"mapping file {p} is not valid {'JSON' if p.suffix.lower() == '.json' else 'TOML'}: {e}") from None
    return mapping_from_dict(d, name=p.stem, class_set=class_set)


def resolve_mapping(spec, class_set: ClassSet = MATERIALS) -> Mapping:
    """A preset name, a mapping file path, a table (dict) or a :class:`Mapping`."""
    if isinstance(spec, Mapping):
        return spec
    if isinstance(spec, dict):
        return mapping_from_dict(spec, class_set=class_set)
    if isinstance(spec, Path) or (isinstance(spec, str) and (spec.lower().endswith((".toml", ".json")) or "/" in spec)):
        return load_mapping(spec, class_set)
    if isinstance(spec, str):
        return preset(spec, class_set)
    raise QueryError(f"mapping must be a preset name, a file path or a table, got {type(spec).__name__}")


# --- applying mappings -------------------------------------------------------------------


def rgb_codes(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    return (rgb[..., 0].astype(np.int32) << 16) | (rgb[..., 1].astype(np.int32) << 8) | rgb[..., 2].astype(np.int32)


def _apply_table(values: np.ndarray, table: dict[int, int]) -> tuple[np.ndarray, dict[int, int]]:
    """values (any int array) -> uint8 via table; unmatched -> VOID, returned with counts."""
    uniq, inv = np.unique(values.ravel(), return_inverse=True)
    lut = np.full(uniq.shape, VOID, dtype=np.uint8)
    unknown: dict[int, int] = {}
    counts = None
    for i, v in enumerate(uniq.tolist()):
        t = table.get(v)
        if t is None:
            if counts is None:
                counts = np.bincount(inv, minlength=uniq.size)
            unknown[v] = int(counts[i])
        else:
            lut[i] = t
    return lut[inv].reshape(values.shape), unknown


def map_colors(rgb: np.ndarray, mapping: Mapping, class_set: ClassSet = MATERIALS,
               valid: np.ndarray | None = None) -> tuple[np.ndarray, dict[RGB, int], dict[RGB, tuple[tuple[str, ...], int]]]:
    """RGB (H, W, 3) -> (labels, unknown {colour: count}, ambiguous {colour: (classes, count)}).

    Unknown and ambiguous colours become VOID; ``valid`` False pixels (e.g. transparent)
    become VOID and are not reported.
    """
    codes = rgb_codes(rgb)
    if valid is not None:
        codes = np.where(valid, codes, -1)
    table, ambiguous = mapping.color_table(class_set)
    table = dict(table)
    table[-1] = VOID
    labels, unknown = _apply_table(codes, table)
    amb: dict[RGB, tuple[tuple[str, ...], int]] = {}
    if ambiguous:
        for k, names in ambiguous.items():
            c = int(np.count_nonzero(codes == k))
            if c:
                amb[code_to_rgb(k)] = (names, c)
    return labels, {code_to_rgb(k): c for k, c in unknown.items()}, amb


def map_ids(values: np.ndarray, mapping: Mapping, class_set: ClassSet = MATERIALS) -> tuple[np.ndarray, dict[int, int]]:
    """Single-channel values (H, W) -> (labels, unknown {value: count}); unknown -> VOID."""
    return _apply_table(np.asarray(values).astype(np.int64), mapping.id_table(class_set))


def describe_counts(counts: dict, limit: int = 12, fmt=None) -> str:
    """"(r, g, b): 1234 px, ..." biggest first, at most ``limit`` then "and N more"."""
    items = sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))
    f = fmt or (lambda k: str(k))
    s = ", ".join(f"{f(k)}: {v} px" for k, v in items[:limit])
    if len(items) > limit:
        s += f", and {len(items) - limit} more ({sum(v for _, v in items[limit:])} px)"
    return s

