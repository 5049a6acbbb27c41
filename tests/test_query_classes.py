"""``Query.producible_classes``: the classes a query's source can ever output, from its palette
mapping (a Cityscapes segmenter gives no glass), and what class compatibility makes of it."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

import semvps
from semvps.classcompat import resolve_classes
from semvps.classes import COARSE, FINE, MATERIALS, VOID
from semvps.query import load_query, producible_classes, read_label_image
from semvps.segment import mappings as mp

SKY, STONE, GLASS, METAL, FOLIAGE, OTHERS = range(6)
# Cityscapes colours: sky, building, road, vegetation, pole, car
CS_SKY, CS_BUILDING, CS_ROAD, CS_VEG, CS_POLE, CS_CAR = (70, 130, 180), (70, 70, 70), (128, 64, 128), (107, 142, 35), \
    (153, 153, 153), (0, 0, 142)
NO_GLASS = (SKY, STONE, METAL, FOLIAGE, OTHERS)


def bands(colors, h=4, w_each=3) -> np.ndarray:
    cols = np.repeat(np.arange(len(colors)), w_each)
    return np.broadcast_to(np.asarray(colors, np.uint8)[cols], (h, len(cols), 3)).copy()


def save(tmp_path, name, arr) -> str:
    p = tmp_path / name
    Image.fromarray(arr).save(p)
    return str(p)


@pytest.fixture
def cityscapes_png(tmp_path):
    return save(tmp_path, "cs.png", bands([CS_SKY, CS_BUILDING, CS_ROAD, CS_VEG, CS_POLE, CS_CAR]))


def test_cityscapes_palette_cannot_produce_glass(cityscapes_png):
    q = load_query(cityscapes_png, palette="cityscapes", camera_spec="fov_deg=90")
    assert q.producible_classes == NO_GLASS
    assert GLASS not in q.producible_classes
    # the labels hold what the palette says; the car is void
    assert set(np.unique(q.labels).tolist()) == {SKY, STONE, OTHERS, FOLIAGE, METAL, VOID}
    li = read_label_image(cityscapes_png, palette="cityscapes")
    assert li.producible_classes == NO_GLASS


def test_auto_palette_that_picks_cityscapes_says_so(cityscapes_png):
    li = read_label_image(cityscapes_png)
    assert li.source == "rgb:cityscapes (auto)" and li.producible_classes == NO_GLASS


def test_cityscapes_train_ids_greyscale(tmp_path):
    ids = np.array([[10, 2, 0, 8, 5, 13, 255]], np.uint8)  # sky building road vegetation pole car ignore
    q = load_query(save(tmp_path, "ids.png", ids), palette="cityscapes", camera_spec="fov_deg=90")
    assert q.source == "ids:cityscapes" and q.producible_classes == NO_GLASS


def test_ids_and_the_paper_palette_can_produce_everything(tmp_path):
    ids = np.array([[0, 1, 5, 255]], np.uint8)
    assert load_query(save(tmp_path, "ids.png", ids), camera_spec="fov_deg=90").producible_classes is None
    assert load_query(save(tmp_path, "ids2.png", ids), palette="ids", camera_spec="fov_deg=90").producible_classes is None
    rgb = MATERIALS.colorize(np.array([[0, 1, 2, 3, 4, 5]], np.uint8))
    for pal in ("auto", "materials"):
        assert load_query(save(tmp_path, f"m-{pal}.png", rgb), palette=pal, camera_spec="fov_deg=90").producible_classes is None


def test_ade20k_has_every_paper_class():
    # windowpane -> glass, pole -> metal, tree -> foliage: every class is possible
    assert producible_classes(mp.ade20k_mapping(), MATERIALS) is None


def test_toml_mapping(tmp_path):
    m = tmp_path / "mine.toml"
    m.write_text('[colors]\n"#ff00ff" = "sky"\n"10, 20, 30" = "stone"\n"1,2,3" = "void"\n')
    p = save(tmp_path, "c.png", bands([(255, 0, 255), (10, 20, 30)]))
    q = load_query(p, palette=str(m), camera_spec="fov_deg=90")
    assert q.producible_classes == (SKY, STONE)
    # over a preset: cityscapes with its metal classes (and the guard-rail colour) void has no metal either
    m2 = tmp_path / "cs.toml"
    m2.write_text('base = "cityscapes"\n[classes]\n"traffic sign" = "void"\npole = "void"\n"traffic light" = "void"\n'
                  '[colors]\n"180,165,180" = "void"\n')
    q2 = load_query(save(tmp_path, "c2.png", bands([CS_SKY, CS_BUILDING])), palette=str(m2), camera_spec="fov_deg=90")
    assert q2.producible_classes == (SKY, STONE, FOLIAGE, OTHERS)


def test_a_mapping_object_as_palette(cityscapes_png):
    li = read_label_image(cityscapes_png, palette=mp.cityscapes_mapping())
    assert li.producible_classes == NO_GLASS


def test_other_class_sets(cityscapes_png):
    # coarse: Cityscapes gives sky, building, vegetation and ground -- everything
    li = read_label_image(cityscapes_png, palette="cityscapes", class_set=COARSE)
    assert li.producible_classes is None
    # fine: a generic segmenter has no concrete, glass, wood or brick
    li = read_label_image(cityscapes_png, palette="cityscapes", class_set=FINE)
    assert li.producible_classes == tuple(FINE.id(n) for n in ("sky", "stone", "metal", "foliage", "others"))


def test_public_load_query_passes_it_on(cityscapes_png):
    q = semvps.load_query(cityscapes_png, palette="cityscapes", camera="fov_deg=90")
    assert q.producible_classes == NO_GLASS


def test_compatibility_uses_it(cityscapes_png):
    """A glass-bearing model and a Cityscapes query (no glass pixels, and none possible): the model's
    glass is matched as its facade class; with every class possible, glass is kept."""
    q = load_query(cityscapes_png, palette="cityscapes", camera_spec="fov_deg=90")
    area = {"stone": 500.0, "glass": 200.0, "metal": 10.0, "foliage": 0.0, "others": 3000.0}
    r = resolve_classes(area, q.labels, MATERIALS, query_classes=q.producible_classes)
    assert r.classes_used == ("sky", "stone", "metal", "others")  # the model has no foliage
    assert r.model_merged["glass"] == "stone" and r.query_merged["foliage"] == "void"
    assert r.model_mapping[GLASS] == STONE
    assert any("query has no glass" in w for w in r.warnings)
    r_all = resolve_classes(area, q.labels, MATERIALS, query_classes=None)
    assert "glass" in r_all.classes_used and r_all.model_mapping[GLASS] == GLASS
