"""Material labelling rules: which class each surface of a city model gets.

Precedence (first that applies wins), as in ``semvps/data/material_rules.toml``:

(a) **label textures** -- a surface textured with image ``X.jpg`` whose labelled twin
    exists (``X.labels.png`` next to it, or ``labels/X.png``, ...: ``[label_textures]``)
    is labelled per texel: the twin's colours are read as classes of the class set's
    palette (:meth:`semvps.classes.ClassSet.from_rgb`) and attached to the Scene as a label
    texture with the face UVs (the paper's manually labelled "segmented vector maps", §3.1);
(b) **names** -- regular expressions on the texture file name, the material name and the
    group / node / DEF names (``[[names]]``, in order);
(c) **semantics** -- the semantic surface type (``[semantics]``: Window -> glass, ...); for
    a surface without one, the type inferred from its normal (untyped building and mesh
    surfaces, :mod:`.surfaces`), else its city object's type (``[objects]``);
(d) the **default** class.

Rules are TOML, parsed with :mod:`tomllib`. A user's file has the shipped file's layout;
sections it leaves out come from the shipped file of its class set
(``material_rules.toml`` for the paper's ``materials``, ``material_rules_<set>.toml`` for
``coarse`` and ``fine``). Bad rules raise :class:`RulesError` naming the file and the key.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..classes import CLASS_SETS, VOID, ClassSet
from ..errors import ModelError, RulesError  # RulesError defined there, re-exported here

#: A rule value that drops the surface (virtual surfaces: ClosureSurface, ...).
SKIP = -1

#: Rule keys used in ``ModelReport.surfaces_per_rule`` besides ``names[i]->class``,
#: ``semantic:Type``, ``inferred:Type`` and ``object:Type``.
RULE_LABEL_TEXTURE = "label-texture"
RULE_DEFAULT = "default"

_NAME_SOURCES = ("texture", "material", "name")
_TOP_KEYS = {"class_set", "default", "label_textures", "appearance", "geometry", "names", "semantics", "objects"}
_GEOMETRY_KEYS = {
    "planarity_tol_m": float,
    "infer_semantics_from_normal": bool,
    "mesh_surfaces_from_normal": bool,
    "roof_min_cos": float,
    "add_ground": str,
    "ground_margin_m": float,
    "up_axis_vrml": str,
    "up_axis_gltf": str,
    "up_axis_obj": str,
    "up_axis_ply": str,
}


_CAMEL = re.compile(r"(?<=[a-z])(?=[A-Z])|(?<=[A-Z])(?=[A-Z][a-z])|(?<=[A-Za-z])(?=[0-9])|(?<=[0-9])(?=[A-Za-z])")
_NON_ALNUM = re.compile(r"[^0-9a-z]+")


def normalize_name(name: str) -> str:
    """``"ThinTree_02.png"`` -> ``"thin tree 02 png"``: camelCase and digits split, lower case,
    everything but letters and digits a single space (so that ``\\b`` marks word starts)."""
    return _NON_ALNUM.sub(" ", _CAMEL.sub(" ", str(name)).lower()).strip()


@dataclass(frozen=True)
class NameRule:
    key: str  # report key, e.g. "names[0]->glass"
    pattern: re.Pattern
    class_id: int | None  # None: the matched text is the class name ("$0")
    on: tuple[str, ...]  # which names it looks at: texture, material, name


@dataclass(frozen=True)
class Surface:
    """What the rules look at for one surface (all optional)."""

    texture: str | None = None  # texture file name (or path)
    material: str | None = None
    names: tuple[str, ...] = ()  # group / node / DEF names, innermost first
    semantic: str | None = None  # semantic surface type
    inferred: str | None = None  # semantic type inferred from the normal
    object_type: str | None = None


@dataclass
class MaterialRules:
    """Parsed labelling rules (see the module docstring); build with :func:`load_rules`."""

    source: str
    class_set: ClassSet
    default: int
    names: tuple[NameRule, ...]
    semantics: dict[str, int]
    objects: dict[str, int]
    label_suffixes: tuple[str, ...] = (".labels.png",)
    label_folders: tuple[str, ...] = ()
    theme: str = ""
    planarity_tol_m: float = 0.05
    infer_semantics_from_normal: bool = True
    mesh_surfaces_from_normal: bool = True
    roof_min_cos: float = 0.5
    add_ground: str = "auto"
    ground_margin_m: float = 1000.0
    up_axis: dict[str, str] = field(default_factory=dict)

    # -- (b)-(d) ---------------------------------------------------------------------------
    def classify(self, s: Surface) -> tuple[int, str]:
        """Class id (or :data:`SKIP`, or VOID) and the key of the rule that gave it."""
        by_src = {
            "texture": [normalize_name(Path(s.texture).name)] if s.texture else [],
            "material": [normalize_name(s.material)] if s.material else [],
            "name": [normalize_name(n) for n in s.names if n],
        }
        for rule in self.names:
            for src in rule.on:
                for text in by_src[src]:
                    m = rule.pattern.search(text)
                    if m is None:
                        continue
                    if rule.class_id is not None:
                        return rule.class_id, rule.key
                    word = m.group(0).strip().lower()
                    if word in self.class_set.names:
                        return self.class_set.names.index(word), rule.key
        if s.semantic and s.semantic in self.semantics:
            return self.semantics[s.semantic], f"semantic:{s.semantic}"
        if s.inferred:
            # a surface type (RoofSurface, ...) or, for a mesh's own terrain, an object type (TINRelief)
            table = self.semantics if s.inferred in self.semantics else self.objects
            if s.inferred in table:
                return table[s.inferred], f"inferred:{s.inferred}"
        if s.object_type:
            ot = s.object_type.lstrip("+")
            if ot in self.objects:
                return self.objects[ot], f"object:{ot}"
        return self.default, RULE_DEFAULT

    # -- (a) -------------------------------------------------------------------------------
    def label_texture_for(self, texture_path: str | Path) -> Path | None:
        """The labelled twin of a texture image, or None when there is none; a texture that is
        itself a label image (``X.labels.png``, as ``update-model`` writes) is its own twin."""
        p = Path(texture_path)
        if p.name.lower().endswith(tuple(s.lower() for s in self.label_suffixes)):
            return p if p.is_file() else None
        stem = p.stem
        for suf in self.label_suffixes:
            c = p.with_name(stem + suf)
            if c.is_file():
                return c
        for folder in self.label_folders:
            d = Path(folder) if Path(folder).is_absolute() else p.parent / folder
            if not d.is_dir():
                continue
            for ext in (".png", ".bmp", ".tif", ".tiff", p.suffix):
                c = d / (stem + ext)
                if c.is_file():
                    return c
        return None


#: Class sets with shipped rules -> their file under ``semvps/data``.
RULES_FILES = {"materials": "material_rules.toml", "coarse": "material_rules_coarse.toml", "fine": "material_rules_fine.toml"}


def default_rules_path(class_set: str = "materials") -> Path:
    """The shipped rules of a class set (``semvps/data/material_rules.toml`` for the paper's)."""
    name = getattr(class_set, "name", class_set)
    if name not in RULES_FILES:
        raise RulesError(f"no shipped rules for class set {name!r} (shipped: {', '.join(RULES_FILES)})")
    return Path(str(resources.files("semvps").joinpath("data/" + RULES_FILES[name])))


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise RulesError(f"rules file {path}: not found") from None
    except tomllib.TOMLDecodeError as e:
        raise RulesError(f"rules file {path}: not valid TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise RulesError(f"rules file {path}: cannot be read: {e}") from None


@lru_cache(maxsize=len(RULES_FILES))
def _default_doc(class_set: str = "materials") -> dict:
    return _read_toml(default_rules_path(class_set))


def load_rules(rules: str | Path | MaterialRules | dict | None = None, class_set: str | None = None) -> MaterialRules:
    """Rules from a TOML file (or a dict of the same layout), the shipped ones for None.

    ``class_set`` (a name or ClassSet): for None rules, which shipped rules; for a user's
    rules without a ``class_set`` key, the class set they label with. Sections missing
    from a user's rules are taken from the shipped rules of their class set. A class set
    that contradicts the rules' own raises RulesError.
    """
    want = getattr(class_set, "name", class_set)
    if isinstance(rules, MaterialRules):
        if want is not None and rules.class_set.name != want:
            raise RulesError(f"rules {rules.source}: label with class set {rules.class_set.name!r}, not {want!r}")
        return rules
    if rules is None:
        name = want or "materials"
        return _parse(_default_doc(name), str(default_rules_path(name)))
    if isinstance(rules, dict):
        doc, src = rules, "<rules dict>"
    else:
        doc, src = _read_toml(Path(rules)), str(rules)
    own = doc.get("class_set")
    if own is not None and (not isinstance(own, str) or own not in CLASS_SETS):
        raise RulesError(f"rules file {src}: class_set: unknown class set {own!r} (known: {', '.join(CLASS_SETS)})")
    if want is not None and own is not None and own != want:
        raise RulesError(f"rules file {src}: class_set is {own!r}, not the requested {want!r}")
    name = own or want or "materials"
    if name not in CLASS_SETS:
        raise RulesError(f"rules file {src}: class_set: unknown class set {name!r} (known: {', '.join(CLASS_SETS)})")
    merged = dict(_default_doc(name)) if name in RULES_FILES else {}
    merged.update(doc)
    merged["class_set"] = name
    return _parse(merged, src)


def _class_value(v: Any, cs: ClassSet, src: str, key: str, allow_skip: bool = True) -> int:
    if not isinstance(v, str):
        raise RulesError(f"rules file {src}: {key}: expected a class name (string), got {v!r}")
    name = v.strip().lower()
    if name == "void":
        return VOID
    if name == "skip":
        if not allow_skip:
            raise RulesError(f"rules file {src}: {key}: 'skip' is not allowed here")
        return SKIP
    if name not in cs.names:
        raise RulesError(f"rules file {src}: {key}: unknown class {v!r} (class set {cs.name!r}: {', '.join(cs.names)}, void, skip)")
    return cs.names.index(name)


def _table(doc: dict, key: str, src: str) -> dict:
    v = doc.get(key, {})
    if not isinstance(v, dict):
        raise RulesError(f"rules file {src}: {key}: expected a table, got {type(v).__name__}")
    return v


def _str_list(v: Any, src: str, key: str) -> tuple[str, ...]:
    if isinstance(v, str):
        v = [v]
    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        raise RulesError(f"rules file {src}: {key}: expected a list of strings, got {v!r}")
    return tuple(v)


def _parse(doc: dict, src: str) -> MaterialRules:
    unknown = set(doc) - _TOP_KEYS
    if unknown:
        raise RulesError(f"rules file {src}: unknown key(s) {', '.join(sorted(unknown))} (known: {', '.join(sorted(_TOP_KEYS))})")
    cs_name = doc.get("class_set", "materials")
    if not isinstance(cs_name, str) or cs_name not in CLASS_SETS:
        raise RulesError(f"rules file {src}: class_set: unknown class set {cs_name!r} (known: {', '.join(CLASS_SETS)})")
    cs = CLASS_SETS[cs_name]
    default = _class_value(doc.get("default", "others"), cs, src, "default", allow_skip=True)

    lt = _table(doc, "label_textures", src)
    for k in set(lt) - {"suffixes", "folders"}:
        raise RulesError(f"rules file {src}: label_textures.{k}: unknown key (known: suffixes, folders)")
    suffixes = _str_list(lt.get("suffixes", [".labels.png"]), src, "label_textures.suffixes")
    folders = _str_list(lt.get("folders", []), src, "label_textures.folders")

    ap = _table(doc, "appearance", src)
    for k in set(ap) - {"theme"}:
        raise RulesError(f"rules file {src}: appearance.{k}: unknown key (known: theme)")
    theme = ap.get("theme", "")
    if not isinstance(theme, str):
        raise RulesError(f"rules file {src}: appearance.theme: expected a string, got {theme!r}")

    geo = _table(doc, "geometry", src)
    gv: dict[str, Any] = {}
    for k, v in geo.items():
        if k not in _GEOMETRY_KEYS:
            raise RulesError(f"rules file {src}: geometry.{k}: unknown key (known: {', '.join(_GEOMETRY_KEYS)})")
        typ = _GEOMETRY_KEYS[k]
        if typ is float and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if not isinstance(v, typ) or (typ is float and not np.isfinite(v)):
            raise RulesError(f"rules file {src}: geometry.{k}: expected {typ.__name__}, got {v!r}")
        gv[k] = v
    if gv.get("add_ground", "auto") not in ("auto", "always", "never"):
        raise RulesError(f"rules file {src}: geometry.add_ground: expected 'auto', 'always' or 'never', got {gv['add_ground']!r}")
    up = {}
    for fmt in ("vrml", "gltf", "obj", "ply"):
        a = gv.pop(f"up_axis_{fmt}", "y" if fmt in ("vrml", "gltf") else "z")
        if a not in ("y", "z"):
            raise RulesError(f"rules file {src}: geometry.up_axis_{fmt}: expected 'y' or 'z', got {a!r}")
        up[fmt] = a
    if gv.get("planarity_tol_m", 0.05) < 0:
        raise RulesError(f"rules file {src}: geometry.planarity_tol_m: must be >= 0")

    names_doc = doc.get("names", [])
    if not isinstance(names_doc, list):
        raise RulesError(f"rules file {src}: names: expected an array of tables ([[names]]), got {type(names_doc).__name__}")
    name_rules = []
    for i, r in enumerate(names_doc):
        key = f"names[{i}]"
        if not isinstance(r, dict):
            raise RulesError(f"rules file {src}: {key}: expected a table with 'pattern' and 'class', got {r!r}")
        for k in set(r) - {"pattern", "class", "on", "name"}:
            raise RulesError(f"rules file {src}: {key}.{k}: unknown key (known: pattern, class, on, name)")
        if "pattern" not in r or "class" not in r:
            raise RulesError(f"rules file {src}: {key}: needs both 'pattern' and 'class'")
        pat = r["pattern"]
        if not isinstance(pat, str):
            raise RulesError(f"rules file {src}: {key}.pattern: expected a string, got {pat!r}")
        try:
            rx = re.compile(pat, re.IGNORECASE)
        except re.error as e:
            raise RulesError(f"rules file {src}: {key}.pattern: bad regular expression {pat!r}: {e}") from None
        cv = r["class"]
        cid = None if cv == "$0" else _class_value(cv, cs, src, f"{key}.class")
        on = _str_list(r.get("on", list(_NAME_SOURCES)), src, f"{key}.on")
        for o in on:
            if o not in _NAME_SOURCES:
                raise RulesError(f"rules file {src}: {key}.on: unknown name source {o!r} (known: {', '.join(_NAME_SOURCES)})")
        label = r.get("name", cv if cid is None else cs.names[cid] if cid < cs.n else str(cv))
        name_rules.append(NameRule(f"{key}->{label}", rx, cid, on))

    sem = {k: _class_value(v, cs, src, f"semantics.{k}") for k, v in _table(doc, "semantics", src).items()}
    obj = {k: _class_value(v, cs, src, f"objects.{k}") for k, v in _table(doc, "objects", src).items()}
    return MaterialRules(
        source=src, class_set=cs, default=default, names=tuple(name_rules), semantics=sem, objects=obj,
        label_suffixes=suffixes, label_folders=folders, theme=theme, up_axis=up, **gv,
    )


def read_label_texture(path: str | Path, class_set: ClassSet) -> tuple[np.ndarray, dict[tuple[int, int, int], int]]:
    """A labelled twin image -> (H, W) uint8 class ids (unknown colours void) and the
    ``{colour: pixels}`` of colours not in the palette. Raises ModelError for an unreadable image."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            rgb = np.asarray(im.convert("RGB"))
    except (OSError, UnidentifiedImageError, ValueError) as e:
        raise ModelError(f"label texture {path}: cannot be read: {e}") from None
    return class_set.from_rgb(rgb)
