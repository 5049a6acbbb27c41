"""Real city models localize queries rendered from themselves in the Cityscapes palette (issue 13
item 5): the shared Zurich and Rotterdam LoD2 CityJSON models (walls / roofs / ground, no
materials) and a synthetic city exported as a bare OBJ (no MTL, no semantics: surface types
from the normals). Each query is what a generic segmenter would write (an RGB PNG in the
Cityscapes colours: buildings grey, ground purple, sky blue), loaded with
``palette="cityscapes"``: the model has stone (walls) and others (roofs, ground), the query
can give no glass, so both are matched on sky / stone / others."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import semvps
from semvps.camera import Intrinsics
from semvps.citymodel.load import load_model
from semvps.citymodel.synthetic import make_city
from semvps.classes import MATERIALS, VOID
from semvps.frames import Pose, wrap_deg
from semvps.localize import LocalizeError
from semvps.render import RayCaster
from semvps.search.candidates import free_space, ground_below
from semvps.segment import mappings as mp

from conftest import bare_obj

#: What a Cityscapes segmenter calls each paper class (the inverse of the shipped preset:
#: stone and glass are "building", metal is "pole", foliage "vegetation", others "road").
CITYSCAPES_NAME = {"sky": "sky", "stone": "building", "glass": "building", "metal": "pole", "foliage": "vegetation",
                   "others": "road"}
#: The query camera: 100° diagonal at 400 x 300 (the search works at 250 px wide anyway).
QUERY_FOV_DEG = 100.0
QUERY_K = Intrinsics.from_fov(QUERY_FOV_DEG, 400, 300)
CAMERA = f"fov_deg={QUERY_FOV_DEG:g}"
CONFIG = semvps.CONFIGS["auto"].with_(escalate=False)
#: the prior: a few metres and 10° off, stated as a good phone would (10 m disc, ±24° searched).
#: Whole metres and degrees: the truth lies on the 1 m / 1° candidate grid around the prior, so
#: a query rendered from the model itself has an exact match to find (a lone LoD2 building seen
#: from 0.5 m off the grid leaves ~1 m of play along the line of sight).
PRIOR_OFFSET_M = (2.0, -1.0)
PRIOR_YAW_OFFSET_DEG = 10.0


def cityscapes_rgb(labels: np.ndarray) -> np.ndarray:
    """A paper-class label image as a Cityscapes segmenter's colour output (void black)."""
    cs = mp.cityscapes_labels()
    lut = np.zeros((256, 3), np.uint8)  # black: Cityscapes' void colour
    for i, n in enumerate(MATERIALS.names):
        lut[i] = cs.colors_rgb[cs.index(CITYSCAPES_NAME[n])]
    lut[VOID] = 0
    return lut[np.asarray(labels, np.uint8)]


def write_cityscapes_png(path: Path, labels: np.ndarray) -> Path:
    Image.fromarray(cityscapes_rgb(labels)).save(path)
    return path


def densest_cluster(scene) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) local xy box of the buildings within 80 m of the building with the most
    neighbours there (ties: the largest); LoD2 extracts scatter buildings over kilometres."""
    objs = np.unique(scene.face_object[scene.face_object >= 0])
    lo, hi = [], []
    for o in objs:
        v = scene.vertices_m[np.unique(scene.faces[scene.face_object == o])]
        lo.append(v.min(0)[:2])
        hi.append(v.max(0)[:2])
    lo, hi = np.array(lo), np.array(hi)
    c = (lo + hi) / 2
    near = np.linalg.norm(c[:, None] - c[None], axis=2) < 80.0
    size = np.prod(hi - lo, axis=1)
    k = max(range(len(objs)), key=lambda i: (int(near[i].sum()), size[i]))
    return lo[near[k]].min(0), hi[near[k]].max(0)


def street_pose(caster: RayCaster, lo: np.ndarray, hi: np.ndarray, seed: int = 0) -> Pose:
    """A free camera position (ground + 1.5 m, 2 m clear of walls and roofs) near the box
    ``lo``..``hi``, looking at its centre, whose view holds buildings and sky."""
    rng = np.random.default_rng(seed)
    k = Intrinsics.from_fov(QUERY_FOV_DEG, 160, 120)
    centre = (lo + hi) / 2
    for _ in range(300):
        xy = rng.uniform(lo - 10.0, hi + 10.0)
        zg, ok = ground_below(caster, xy[None])
        if not ok[0]:
            continue
        p = np.array([xy[0], xy[1], zg[0] + 1.5])
        if not free_space(caster, p[None], wall_clearance_m=2.0)[0]:
            continue
        yaw = math.degrees(math.atan2(centre[0] - xy[0], centre[1] - xy[1]))
        pose = Pose(tuple(float(v) for v in p), float(wrap_deg(yaw)), 0.0, 0.0)
        h = np.bincount(caster.perspective(pose, k).labels.ravel(), minlength=256) / (k.width * k.height)
        if 0.2 < h[MATERIALS.id("stone")] < 0.7 and h[MATERIALS.id("sky")] > 0.1:
            return pose
    raise AssertionError("no free street position with buildings and sky in view")


def localize_rendered(scene, truth: Pose, png: Path, render_from=None):
    """Render the query at ``truth`` (from ``render_from``, default the scene), write it as a
    Cityscapes PNG, load it back and localize it around a prior a few metres / 10° off."""
    caster = RayCaster(render_from if render_from is not None else scene)
    try:
        labels = caster.perspective(truth, QUERY_K).labels
    finally:
        caster.close()
    write_cityscapes_png(png, labels)
    query = semvps.load_query(png, palette="cityscapes", camera=CAMERA)
    p = np.asarray(truth.position_m, float) + np.array([*PRIOR_OFFSET_M, 0.0])
    prior = semvps.Prior(position_model=tuple(float(v) for v in scene.to_model(p)), yaw_deg=truth.yaw_deg + PRIOR_YAW_OFFSET_DEG,
                         accuracy_m=3.0, yaw_accuracy_deg=8.0)
    with semvps.Localizer(scene) as loc:
        res = loc.localize(query, prior, CONFIG)
    return query, res


#: Tolerances that fail the input: the prior is 2.24 m / 10° off and the nearest other grid node 1 m / 1°.
#: A query rendered from the model itself has an exact match on the grid (measured: Zurich 0.00 m / 0.06°,
#: Rotterdam 0.31 m / 0.38° after refinement), so half a grid step / 0.75° fails both the prior and a neighbour.
EXACT_MAX_M, EXACT_MAX_DEG = 0.5, 0.75


def assert_close(res, truth: Pose, what: str, max_m: float = EXACT_MAX_M, max_deg: float = EXACT_MAX_DEG) -> None:
    e = res.pose
    d = math.hypot(e.position_m[0] - truth.position_m[0], e.position_m[1] - truth.position_m[1])
    dy = abs(float(wrap_deg(e.yaw_deg - truth.yaw_deg)))
    assert d <= max_m and dy <= max_deg, f"{what}: {d:.2f} m, {dy:.2f}° off (at most {max_m} m, {max_deg}°; {res.status}: {res.reason})"


def check_lod2_result(query, res) -> None:
    assert query.producible_classes is not None and MATERIALS.id("glass") not in query.producible_classes
    # walls stone, roofs and ground others; the query speaks Cityscapes: no glass, and the model
    # has no metal nor foliage -> matched on sky, stone, others
    assert res.classes_used == ["sky", "stone", "others"]
    assert res.to_json()["classes_used"] == ["sky", "stone", "others"]


@pytest.mark.parametrize("which", ["zurich", "rotterdam"])
def test_lod2_cityjson_localizes_a_cityscapes_query(request, tmp_path, which):
    scene = request.getfixturevalue(which)
    with RayCaster(scene) as rc:
        truth = street_pose(rc, *densest_cluster(scene))
    query, res = localize_rendered(scene, truth, tmp_path / f"{which}.png")
    check_lod2_result(query, res)
    assert res.warnings == []  # the query shows no class the model lacks
    # Table I's CDFs saturate on a clean LoD2 query (Zurich: 0.9642 at the truth, 0.9640 at 1.24 m): the
    # posterior pick is drawn towards the prior across that plateau (measured 1.24 m / 2.0°, Rotterdam
    # 0.76 m / 1.2°); 1.5 m / 2.5° still fails the prior (2.24 m / 10°)
    assert_close(res, truth, which, max_m=1.5, max_deg=2.5)


def test_bare_obj_of_a_synthetic_city_localizes_a_cityscapes_query(tmp_path):
    """The synthetic street city exported as OBJ and stripped of its MTL (every surface typed from
    its normal: walls stone, roofs and ground others); the query is the city with its materials
    as a Cityscapes segmenter sees it (stone and glass both "building", metal "pole")."""
    city = make_city("street", 0)
    _, bare = bare_obj(city.model, tmp_path)
    m = load_model(bare, crs="local")
    scene = m.scene
    assert m.report.area_per_class_m2["glass"] == 0 and m.report.area_per_class_m2["stone"] > 0
    rng = np.random.default_rng(3)
    xy = city.sample_street_position(rng, margin_m=2.0)
    # the synthetic city's local frame -> the OBJ scene's (the loader picks its own origin)
    with RayCaster(city.model) as rc:
        zg, _ = ground_below(rc, xy[None])
    p_city = np.array([xy[0], xy[1], zg[0] + 1.5])
    p_obj = scene.to_local(city.model.to_model(p_city))
    yaw = float(rng.uniform(-180, 180))
    truth_obj = Pose(tuple(float(v) for v in p_obj), yaw, 0.0, 0.0)
    truth_city = Pose(tuple(float(v) for v in p_city), yaw, 0.0, 0.0)
    png = tmp_path / "street.png"
    with RayCaster(city.model) as rc:
        write_cityscapes_png(png, rc.perspective(truth_city, QUERY_K).labels)
    query = semvps.load_query(png, palette="cityscapes", camera=CAMERA)
    prior = semvps.Prior(position_model=tuple(scene.to_model(np.asarray(p_obj) + np.array([*PRIOR_OFFSET_M, 0.0]))),
                         yaw_deg=yaw + PRIOR_YAW_OFFSET_DEG, accuracy_m=3.0, yaw_accuracy_deg=8.0)
    with semvps.Localizer(scene) as loc:
        res = loc.localize(query, prior, CONFIG)
    check_lod2_result(query, res)
    # query metal (poles, frames) has no model class: it is matched as the model's facade class
    if (query.labels == MATERIALS.id("metal")).any():
        assert "the model has no metal: query metal is matched as stone (the model's facade class)" in res.warnings
    # Not an exact match: the query shows the city's materials, the bare model only what its normals give
    # (17 % of the pixels disagree at the truth), and the refined optimum (likelihood 0.64 against 0.58 at the
    # truth, which the grid search alone returns exactly) lies 1.0 m off.  1.5 m / 2.5° still fail the prior
    # (2.24 m / 10°) and the grid node two steps away.
    assert_close(res, truth_obj, "synthetic street as bare OBJ", max_m=1.5, max_deg=2.5)


def test_nothing_in_common_but_sky_is_an_error_before_any_search(rotterdam, tmp_path):
    """A park photo (sky and trees) against an LoD2 model (walls, roofs, ground): nothing to match."""
    labels = np.full((60, 80), MATERIALS.id("foliage"), np.uint8)
    labels[:25] = MATERIALS.id("sky")
    png = write_cityscapes_png(tmp_path / "park.png", labels)
    query = semvps.load_query(png, palette="cityscapes", camera=CAMERA)
    loc = semvps.Localizer(rotterdam)

    def no_search(done, total):  # every search reports its progress (the cascade after each level)
        raise AssertionError("searched although nothing can be matched")

    c = (rotterdam.bounds_m()[0] + rotterdam.bounds_m()[1]) / 2
    prior = semvps.Prior(position_model=tuple(rotterdam.to_model(c)[:2]), yaw_deg=0.0, accuracy_m=3.0, yaw_accuracy_deg=8.0)
    with pytest.raises(LocalizeError, match="no class in common except sky") as e:
        loc.localize(query, prior, CONFIG, progress=no_search)
    assert "materials" in str(e.value) and "foliage" in str(e.value)
    loc.close()


# --- the LoD2-like inputs of the materials study (semvps.evaluate.materials), no search ---------


def test_strip_materials_and_generic_segmenter():
    from semvps.classcompat import model_class_area_m2
    from semvps.evaluate.materials import generic_segmenter, strip_materials

    city = make_city("street", 0)
    m = city.model
    s = strip_materials(m)
    a0, a = model_class_area_m2(m, cache=False), model_class_area_m2(s, cache=False)
    sky, stone, glass, metal, foliage, others = range(6)
    assert a[glass] == a[metal] == a[foliage] == 0
    assert a[stone] == pytest.approx(a0[stone] + a0[glass] + a0[metal])
    assert a[others] == pytest.approx(a0[others] + a0[foliage])
    assert np.array_equal(s.vertices_m, m.vertices_m) and s.name.endswith("-lod2")
    assert (m.face_class == glass).any()  # the original is untouched
    q = np.array([[sky, stone, glass, metal, foliage, others, VOID]], np.uint8)
    g, producible = generic_segmenter(q)
    assert g.tolist() == [[sky, stone, stone, metal, foliage, others, VOID]]
    assert producible == (sky, stone, metal, foliage, others)


def test_materials_markdown_from_records():
    from semvps.evaluate.materials import materials_markdown, summarize_materials

    def case(err, status="ok", yaw=1.0):
        return {"failed": False, "status": status, "horizontal_error_m": err, "yaw_error_deg": yaw, "time_s": 2.0,
                "classes_used": ["sky", "stone", "others"]}

    recs = [{"scenario": "street", "index": i, "cases": {"materials": case(0.5 + i), "lod2": case(1.0, "low_confidence"),
                                                         "skyline": case(8.0)}} for i in range(2)]
    recs += [{"scenario": "foliage", "index": 0, "cases": {"materials": case(2.5), "lod2": case(9.0), "skyline": case(20.0),
                                                           "no-compat": case(30.0, "failed")}}]
    summ = summarize_materials(recs)
    assert summ["street"]["materials"]["mean_m"] == pytest.approx(1.0)
    assert summ["street"]["materials"]["ok_among_within_2m"] == 1.0
    assert summ["street"]["lod2"]["ok_among_within_2m"] == 0.0 and summ["street"]["lod2"]["within_2m"] == 1.0
    assert "no-compat" not in summ["street"] and summ["all"]["materials"]["n"] == 3
    md = materials_markdown({"config": {"n_queries": 2, "seed": 0}, "summary": summ})
    assert "| street | LoD2 + generic segmenter | 2 | 1.00 | 1.00 | 1.0 | 100 % | 0 % (2) | – (0) | 0 | 2.0 |" in md
    assert summ["foliage"]["skyline"]["ok_among_over_2m"] == 1.0  # a wrong answer that says ok
    assert "| foliage | skyline [21] | 1 | 20.00 | 20.00 | 1.0 | 0 % | – (0) | 100 % (1) |" in md
    assert "| foliage | 1 | 2.50 | 30.00 |" in md  # compatibility rule on vs off
    assert "foliage, compatibility rule on, `auto`: mean 2.50 m — **meets**" in md
    assert "street, materials stripped + generic segmenter, `auto`: mean 1.00 m — **meets** the goal of ≤ 2.0 m; " \
           "status ok in 0 % of the queries within 2 m — **misses**" in md
