"""Class compatibility between a city model and a query: match only on classes both can produce.

Most open city models carry walls / roofs / ground or nothing, no glass, metal or trees; a
segmenter may never output some class the model has. Scoring a query class the model
cannot produce only adds mismatches (the paper's model has no trees: "Foliage is only
recognized in the smartphone image", §2, and is identified "such that it can be removed
from positioning", §5.1). :func:`resolve_classes` decides, once per query (pure numpy,
well under 5 ms), which classes are matched and how the others are merged:

* a class both sides can produce is kept; **sky is always kept** (the model "produces"
  sky wherever a ray hits nothing);
* a **facade** class (role ``facade`` in the class set: stone, glass, metal; in the fine
  set also concrete, wood, brick) that one side lacks is matched as the dominant facade
  class (by model area) of those both sides have;
* any other class one side lacks (foliage, vegetation, a ground class) is **void**: it
  takes no part in any score;
* a model / query pair with no class in common except sky raises
  :class:`ClassCompatibilityError` (a ``ValueError``) naming both class sets, before any
  search.

"The model has" a class when its labelled area (:func:`model_class_area_m2`: triangle
areas, label textures by their texel histograms, the added ground included) is at least
``min_area_m2``. "The query can produce" a class when its labels hold it, or when the
source it comes from can output it (``query_classes``, e.g.
``semvps.segment.mappings.Mapping.output_classes``: Cityscapes gives no glass).

The result holds two 256-entry LUTs, one for each side, that send class ids to the ids
actually matched (both in the model's class set): apply ``mapping`` to the query labels and
``model_mapping`` to the model's rendered labels (or :func:`remap_scene` once). For a
fully labelled model and a query that can produce every class both are the identity
(:attr:`ClassResolution.identity`) and nothing changes.

>>> import numpy as np
>>> from semvps.classes import MATERIALS
>>> area = {"stone": 900.0, "others": 5000.0}  # an LoD2 model: walls and ground only
>>> q = np.array([[0, 0, 2], [1, 4, 5]], np.uint8)  # sky, sky, glass / stone, foliage, others
>>> r = resolve_classes(area, q, MATERIALS)
>>> r.classes_used
('sky', 'stone', 'others')
>>> [MATERIALS.names[i] if i != 255 else "void" for i in r.apply(q).ravel()]
['sky', 'sky', 'stone', 'stone', 'void', 'others']
>>> print("\\n".join(r.warnings))
the model has no glass: query glass is matched as stone (the model's facade class)
the model has no foliage: query foliage is void (not matched)
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from .classes import VOID, ClassSet, class_set_lut
from .errors import SemvpsError

if TYPE_CHECKING:  # typing only: this module needs no city-model code
    from .citymodel.scene import Scene

__all__ = [
    "ClassCompatibilityError", "ClassResolution", "resolve_classes", "resolve_for_scene", "model_class_area_m2",
    "remap_scene", "DEFAULT_MIN_AREA_M2", "AUTO", "ClassSetChoice", "choose_class_set", "choose_for_scene", "scene_in_class_set",
]

#: A model "has" a class with at least this much labelled area.
DEFAULT_MIN_AREA_M2 = 1.0


class ClassCompatibilityError(SemvpsError):
    """A model and a query with no class in common except sky (the message names both class sets)."""


@dataclass(frozen=True)
class ClassResolution:
    """Which classes a model / query pair is matched on, and how the rest are merged.

    mapping:        (256,) uint8: query label (ids of ``query_class_set``) -> matched label
                    (ids of ``class_set``, VOID = not matched); VOID -> VOID
    model_mapping:  (256,) uint8: model label (ids of ``class_set``) -> matched label
    classes_used:   names of the classes both sides can produce (sky included), class-set order
    warnings:       one line per merged class present on either side (stable texts: a front end
                    can say each once per session)
    query_merged / model_merged: class name -> the class it is matched as, or "void"
                    (only the classes that change)
    """

    class_set: ClassSet
    query_class_set: ClassSet
    mapping: np.ndarray
    model_mapping: np.ndarray
    classes_used: tuple[str, ...]
    warnings: tuple[str, ...] = ()
    query_merged: dict[str, str] = field(default_factory=dict)
    model_merged: dict[str, str] = field(default_factory=dict)

    @property
    def identity(self) -> bool:
        """Both LUTs leave every class of the set as it is (nothing to apply)."""
        ident = np.arange(256) < self.class_set.n
        ok = np.where(ident, np.arange(256), VOID).astype(np.uint8)
        same_set = self.query_class_set == self.class_set
        return bool(same_set and np.array_equal(self.mapping, ok) and np.array_equal(self.model_mapping, ok))

    def apply(self, query_labels: np.ndarray) -> np.ndarray:
        """Query label image -> the labels matched (uint8, same shape)."""
        return self.mapping[np.asarray(query_labels, dtype=np.uint8)]

    def apply_model(self, model_labels: np.ndarray) -> np.ndarray:
        """A label image rendered from the model (or a panorama) -> the labels matched."""
        return self.model_mapping[np.asarray(model_labels, dtype=np.uint8)]

    def to_json(self) -> dict:
        """``{"class_set", "query_class_set", "classes_used", "query_merged", "model_merged", "warnings"}``."""
        return {
            "class_set": self.class_set.name, "query_class_set": self.query_class_set.name,
            "classes_used": list(self.classes_used), "query_merged": dict(self.query_merged),
            "model_merged": dict(self.model_merged), "warnings": list(self.warnings),
        }


def _area_vector(model_class_area_m2, class_set: ClassSet) -> np.ndarray:
    n = class_set.n
    if isinstance(model_class_area_m2, dict):
        a = np.zeros(n)
        for k, v in model_class_area_m2.items():
            if isinstance(k, str):
                if k == "void":
                    continue
                if k not in class_set.names:
                    raise ValueError(f"model_class_area_m2: class {k!r} is not in class set {class_set.name!r} "
                                     f"({', '.join(class_set.names)})")
                i = class_set.names.index(k)
            else:
                i = int(k)
                if i == VOID:
                    continue
                if not 0 <= i < n:
                    raise ValueError(f"model_class_area_m2: class id {i} is not in class set {class_set.name!r} (0..{n - 1})")
            a[i] += float(v)
    else:
        a = np.asarray(model_class_area_m2, dtype=np.float64).reshape(-1)
        if a.size == 256:
            a = a[:n]
        if a.size != n:
            raise ValueError(f"model_class_area_m2: expected {n} areas (class set {class_set.name!r}) or a dict, got {a.size}")
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ValueError(f"model_class_area_m2: areas must be finite and >= 0, got {a.tolist()}")
    return a


def _class_ids(classes: Iterable, cs: ClassSet, what: str) -> set[int]:
    out: set[int] = set()
    for c in classes:
        if isinstance(c, str):
            if c not in cs.names:
                raise ValueError(f"{what}: class {c!r} is not in class set {cs.name!r} ({', '.join(cs.names)})")
            out.add(cs.names.index(c))
        else:
            i = int(c)
            if i == VOID:
                continue
            if not 0 <= i < cs.n:
                raise ValueError(f"{what}: class id {i} is not in class set {cs.name!r} (0..{cs.n - 1})")
            out.add(i)
    return out


def resolve_classes(
    model_class_area_m2: dict | np.ndarray,
    query_labels: np.ndarray,
    class_set: ClassSet,
    *,
    query_class_set: ClassSet | None = None,
    query_classes: Iterable[int | str] | None = None,
    min_area_m2: float = DEFAULT_MIN_AREA_M2,
) -> ClassResolution:
    """Resolve the classes a model and a query are matched on (see the module docstring).

    model_class_area_m2: the model's labelled area per class of ``class_set``: an (n,) or
                 (256,) array by class id, or a dict by class name or id (a "void" key is
                 ignored) -- :func:`model_class_area_m2` of the Scene.
    query_labels: the query label image (uint8 ids of ``query_class_set``, VOID = 255).
    class_set:   the model's class set (the one matched in).
    query_class_set: the query's class set when it differs (converted through
                 :func:`semvps.classes.class_set_lut`); default ``class_set``.
    query_classes: the classes (names or ids of ``query_class_set``) the query's source can
                 ever produce, e.g. ``mapping.output_classes(query_class_set)``; default
                 every class. Classes present in ``query_labels`` always count.
    min_area_m2: a model class with less labelled area counts as absent.

    Raises ClassCompatibilityError when no class but sky is left on both sides, ValueError
    for malformed input.
    """
    cs = class_set
    qcs = query_class_set or cs
    area = _area_vector(model_class_area_m2, cs)
    q = np.asarray(query_labels)
    if q.dtype != np.uint8:
        raise ValueError(f"query_labels: expected uint8 class ids, got dtype {q.dtype}")
    counts = np.bincount(q.reshape(-1), minlength=256)
    bad = np.nonzero(counts[qcs.n:VOID])[0]
    if bad.size:
        raise ValueError(f"query_labels: values {(bad + qcs.n).tolist()} not in class set {qcs.name!r} (0..{qcs.n - 1}, {VOID} void)")
    conv = class_set_lut(qcs, cs)  # query ids -> model-set ids
    present_q = [int(i) for i in np.nonzero(counts[: qcs.n])[0]]
    producible_q = set(range(qcs.n)) if query_classes is None else _class_ids(query_classes, qcs, "query_classes")
    producible_q |= set(present_q)

    sky = set(cs.ids_with_role("sky"))
    model_has = {i for i in range(cs.n) if area[i] >= min_area_m2 and i not in sky}
    query_has = {int(conv[i]) for i in producible_q} - {VOID}
    common = (model_has & query_has) | sky
    facades = sorted((i for i in common if cs.roles[i] == "facade"), key=lambda i: (-area[i], i))
    dominant = facades[0] if facades else None

    r = np.full(256, VOID, dtype=np.uint8)
    for c in range(cs.n):
        if c in common:
            r[c] = c
        elif cs.roles[c] == "facade" and dominant is not None:
            r[c] = dominant
    mapping = r[conv]
    model_mapping = r

    # no class in common except sky: nothing but the skyline could be matched
    q_matched = {int(mapping[i]) for i in present_q} - {VOID} - sky
    m_matched = {int(r[i]) for i in model_has} - {VOID}
    if not q_matched & m_matched:
        def names(ids, s):
            return ", ".join(s.names[i] for i in sorted(ids)) or "none"
        raise ClassCompatibilityError(
            f"model (class set {cs.name!r}; classes with >= {min_area_m2:g} m²: {names(model_has, cs)}) and query "
            f"(class set {qcs.name!r}; classes in the labels: {names(present_q, qcs)}) have no class in common except sky: "
            f"nothing to match (use a class set / rules that give the model the query's classes, or a segmenter that "
            f"outputs the model's)")

    def target_name(t: int) -> str:
        return "void" if t == VOID else cs.names[t]

    warnings: list[str] = []
    query_merged: dict[str, str] = {}
    for i in range(qcs.n):
        nat, t = int(conv[i]), int(mapping[i])
        if nat == VOID or t == nat:
            continue
        query_merged[qcs.names[i]] = target_name(t)
        if i not in present_q:
            continue
        what = f"the model has no {cs.names[nat]}: query {qcs.names[i]}"
        if t == VOID:
            extra = " (and no facade class in common)" if cs.roles[nat] == "facade" else ""
            warnings.append(f"{what} is void (not matched){extra}")
        else:
            warnings.append(f"{what} is matched as {cs.names[t]} (the model's facade class)")
    model_merged: dict[str, str] = {}
    for m in range(cs.n):
        t = int(r[m])
        if t == m or m in sky:
            continue
        model_merged[cs.names[m]] = target_name(t)
        if m not in model_has or m in query_has:
            continue  # absent from the model, or merged for lack of a model class: nothing to say here
        what = f"the query has no {cs.names[m]}: model {cs.names[m]}"
        if t == VOID:
            warnings.append(f"{what} is rendered as void (not matched)")
        else:
            warnings.append(f"{what} is rendered as {cs.names[t]} (the query's facade class)")
    return ClassResolution(
        class_set=cs, query_class_set=qcs, mapping=mapping, model_mapping=model_mapping,
        classes_used=tuple(cs.names[i] for i in sorted(common)), warnings=tuple(warnings),
        query_merged=query_merged, model_merged=model_merged,
    )


def model_class_area_m2(scene: "Scene", *, cache: bool = True) -> np.ndarray:
    """(n,) float64 labelled area per class of ``scene.class_set`` (m²), the added ground included.

    Untextured faces count with their face class. A label-textured face counts through its
    texture's class histogram (its area split by the texels' class shares; void texels keep
    the face's class, as the renderer does). Void faces count nowhere. The result is cached
    on the scene (recomputed when its geometry, classes or textures are replaced; in-place
    edits of those arrays are not seen -- pass ``cache=False``).
    """
    key = (scene.vertices_m, scene.faces, scene.face_class, scene.face_texture, scene.label_textures, len(scene.label_textures))
    hit = getattr(scene, "_semvps_class_area", None) if cache else None
    if hit is not None and len(hit[0]) == len(key) and all(a is b for a, b in zip(hit[0][:-1], key[:-1])) and hit[0][-1] == key[-1]:
        return hit[1].copy()
    n = scene.class_set.n
    t = scene.vertices_m[scene.faces]
    a = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    cls = np.asarray(scene.face_class, dtype=np.int64)
    tex = scene.face_texture if (scene.face_texture is not None and scene.label_textures) else None
    plain = np.ones(len(cls), bool) if tex is None else tex < 0
    out = np.bincount(cls[plain], weights=a[plain], minlength=256)[:n].astype(np.float64)
    if tex is not None:
        for ti in np.unique(tex[tex >= 0]).tolist():
            sel = tex == ti
            h = np.bincount(np.asarray(scene.label_textures[ti], dtype=np.uint8).reshape(-1), minlength=256).astype(np.float64)
            total = h.sum()
            if total <= 0:
                out += np.bincount(cls[sel], weights=a[sel], minlength=256)[:n]
                continue
            labelled = h[:n] / total
            keep_face = 1.0 - labelled.sum()  # void (and out-of-set) texels keep the face's class
            out += labelled * a[sel].sum()
            if keep_face > 0:
                out += np.bincount(cls[sel], weights=a[sel] * keep_face, minlength=256)[:n]
    if cache:
        try:
            object.__setattr__(scene, "_semvps_class_area", (key, out.copy()))
        except (AttributeError, TypeError):
            pass
    return out


def resolve_for_scene(scene: "Scene", query_labels: np.ndarray, *, query_class_set: ClassSet | None = None,
                      query_classes: Iterable[int | str] | None = None,
                      min_area_m2: float = DEFAULT_MIN_AREA_M2) -> ClassResolution:
    """:func:`resolve_classes` with the scene's labelled areas and class set (areas cached on the scene)."""
    return resolve_classes(model_class_area_m2(scene), query_labels, scene.class_set, query_class_set=query_class_set,
                           query_classes=query_classes, min_area_m2=min_area_m2)


def remap_scene(scene: "Scene", model_mapping: np.ndarray) -> "Scene":
    """A copy of ``scene`` whose face classes and label textures went through ``model_mapping``
    (geometry shared, not copied): render it instead of applying the LUT to every rendering."""
    lut = np.asarray(model_mapping, dtype=np.uint8).reshape(256)
    return replace(scene, face_class=lut[scene.face_class], label_textures=[lut[t] for t in scene.label_textures])


# ----------------------------------------------------------------------------- which class set to match in

#: What ``--class-set`` may name besides a class set: pick one from the model and the query.
AUTO = "auto"
#: A generic segmenter's metal is street furniture (poles, signs, lights; semvps.segment.mappings),
#: not a facade material: it does not count as telling facade materials apart.
_STREET_FURNITURE = frozenset({"metal"})


@dataclass(frozen=True)
class ClassSetChoice:
    """The class set a model / query pair is matched in (:func:`choose_class_set`) and why."""

    class_set: ClassSet
    reason: str
    model_facades: tuple[str, ...] = ()   # the model's facade classes (>= min area), in its own class set
    query_facades: tuple[str, ...] = ()   # the facade materials the query can produce (paper's names, metal excluded)

    @property
    def name(self) -> str:
        return self.class_set.name

    def to_json(self) -> dict:
        return {"class_set": self.name, "reason": self.reason, "model_facades": list(self.model_facades),
                "query_facades": list(self.query_facades)}


def _fine_only() -> frozenset[str]:
    from .classes import FINE, MATERIALS

    return frozenset(n for n in FINE.names if n not in MATERIALS.names)


def choose_class_set(
    model_class_set: ClassSet,
    model_class_area_m2: dict | np.ndarray,
    query_class_set: ClassSet | None = None,
    query_classes: Iterable[int | str] | None = None,
    query_labels: np.ndarray | None = None,
    *,
    min_area_m2: float = DEFAULT_MIN_AREA_M2,
) -> ClassSetChoice:
    """The class set ``auto`` stands for, from the model's labelled area per class and what the
    query can produce (its palette's classes, ``query_classes``, plus those in ``query_labels``;
    None: every class of ``query_class_set``). The rule, first that applies:

    1. a model labelled ``coarse`` (or ``skyline``) stays in its set: it can produce nothing finer;
    2. **fine** when the model's rules gave it one of the fine set's own facade materials
       (concrete, wood, brick: ``>= min_area_m2``) and the query can produce one too;
    3. **coarse** when the model's facades carry at most one facade class (an LoD2 model: walls,
       roofs, terrain) and the query cannot tell facade materials apart (at most one facade class
       besides metal, which a generic segmenter gives only for poles and signs: Cityscapes has no
       glass) -- no facade material could be matched on either side;
    4. **materials** (the paper's six) otherwise; compatibility (:func:`resolve_classes`) still
       merges what one side lacks.

    Pure bookkeeping on a few class names (a bincount of the query labels at most): well under 1 ms.
    """
    from .classes import CLASS_SETS, COARSE, FINE, MATERIALS, to_materials_names

    mcs = model_class_set
    qcs = query_class_set or mcs
    area = _area_vector(model_class_area_m2, mcs)
    model_facades = tuple(mcs.names[i] for i in mcs.ids_with_role("facade") if area[i] >= min_area_m2)
    if mcs.name not in (MATERIALS.name, FINE.name) and mcs.name in CLASS_SETS:
        return ClassSetChoice(mcs, f"the model is labelled in the {mcs.name!r} class set: it can produce nothing finer",
                              model_facades)
    can = set(range(qcs.n)) if query_classes is None else _class_ids(query_classes, qcs, "query_classes")
    if query_labels is not None:
        q = np.asarray(query_labels, dtype=np.uint8)
        can |= {int(i) for i in np.nonzero(np.bincount(q.reshape(-1), minlength=256)[: qcs.n])[0]}
    q_names = {qcs.names[i] for i in can}
    fine_only = _fine_only()
    model_fine = sorted(set(model_facades) & fine_only) if mcs.name == FINE.name else []
    query_fine = sorted(q_names & fine_only) if qcs.name == FINE.name else []
    try:
        q_to_m = to_materials_names(qcs)
        m_to_m = to_materials_names(mcs)
    except KeyError:
        q_to_m = m_to_m = None
    if q_to_m is None:  # a class set of one's own: nothing to choose
        return ClassSetChoice(mcs, f"class set {mcs.name!r} has no mapping to the paper's: matched as loaded", model_facades)
    q_fac = sorted({q_to_m[n] for n in q_names if qcs.roles[qcs.names.index(n)] == "facade"} - _STREET_FURNITURE
                   | ({n for n in query_fine}))
    m_fac = sorted({m_to_m[n] for n in model_facades} | set(model_fine))
    if model_fine and query_fine:
        return ClassSetChoice(FINE, f"the model carries fine facade materials ({', '.join(model_fine)}) and the query can "
                                    f"produce them ({', '.join(query_fine)})", model_facades, tuple(q_fac))
    if len(m_fac) <= 1 and len(q_fac) <= 1:
        return ClassSetChoice(COARSE, f"the model's facades carry {len(m_fac)} facade class ({', '.join(m_fac) or 'none'}) "
                                      f"and the query cannot tell facade materials apart "
                                      f"({', '.join(q_fac) or 'no facade class'})", model_facades, tuple(q_fac))
    why = (f"the model's facades carry {len(m_fac)} facade classes ({', '.join(m_fac)})" if len(m_fac) > 1 else
           f"the query can tell facade materials apart ({', '.join(q_fac)})")
    return ClassSetChoice(MATERIALS, why, model_facades, tuple(q_fac))


def choose_for_scene(scene: "Scene", query_class_set: ClassSet | None = None, query_classes=None, query_labels=None,
                     *, min_area_m2: float = DEFAULT_MIN_AREA_M2) -> ClassSetChoice:
    """:func:`choose_class_set` with the scene's class set and labelled areas (cached on the scene)."""
    return choose_class_set(scene.class_set, model_class_area_m2(scene), query_class_set, query_classes, query_labels,
                            min_area_m2=min_area_m2)


def scene_in_class_set(scene: "Scene", class_set: ClassSet, *, building_faces: np.ndarray | None = None) -> "Scene":
    """``scene`` relabelled into ``class_set`` (:func:`semvps.classes.class_set_lut`; geometry
    shared). ``building_faces`` (bool per face): faces of buildings, which never become a
    ground-role class (the paper's ``others`` on a roof or door is ``building`` in coarse, as
    the coarse rules label roofs). The same scene when it is already in ``class_set``."""
    if scene.class_set == class_set:
        return scene
    lut = class_set_lut(scene.class_set, class_set)
    fc = lut[scene.face_class]
    if building_faces is not None:
        b = np.asarray(building_faces, dtype=bool)
        if b.shape != fc.shape:
            raise ValueError(f"building_faces: expected {fc.shape[0]} flags (one per face), got shape {b.shape}")
        ground = np.isin(fc, class_set.ids_with_role("ground"))
        facade = class_set.ids_with_role("facade")
        if facade:
            fc = np.where(b & ground, np.uint8(facade[0]), fc).astype(np.uint8)
    return replace(scene, face_class=fc, label_textures=[lut[t] for t in scene.label_textures], class_set=class_set,
                   name=f"{scene.name}-{class_set.name}")


#: The segmenter ``semvps build --class-set auto`` builds for: a generic street-scene network
#: (Cityscapes' classes: no glass, metal only for poles and signs).
GENERIC_SEGMENTER = "cityscapes"


def choose_for_generic_segmenter(scene: "Scene", *, min_area_m2: float = DEFAULT_MIN_AREA_M2) -> ClassSetChoice:
    """What ``localize --class-set auto`` picks for ``scene`` and a query from a generic
    segmenter (:data:`GENERIC_SEGMENTER`'s palette): ``semvps build``'s default class set,
    so that a DB built with the defaults serves the default localization."""
    from .segment.mappings import preset

    m = preset(GENERIC_SEGMENTER, scene.class_set)
    return choose_for_scene(scene, scene.class_set, query_classes=sorted(m.output_classes(scene.class_set)),
                            min_area_m2=min_area_m2)
