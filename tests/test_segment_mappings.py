"""Cityscapes / ADE20K / custom label images mapped to materials (independent class tables)."""

import numpy as np
import pytest
from PIL import Image

from semvps.classes import MATERIALS, SKYLINE, VOID
from semvps.query import QueryError, read_label_image
from semvps.segment.mappings import ade20k_mapping, cityscapes_mapping, load_mapping, mapping_from_dict, parse_color

SKY, STONE, GLASS, METAL, FOLIAGE, OTHERS = range(6)

# Cityscapes train classes, colours from cityscapesScripts, and the material we expect.
CITYSCAPES = [
    ("road", (128, 64, 128), OTHERS), ("sidewalk", (244, 35, 232), OTHERS), ("building", (70, 70, 70), STONE),
    ("wall", (102, 102, 156), STONE), ("fence", (190, 153, 153), OTHERS), ("pole", (153, 153, 153), METAL),
    ("traffic light", (250, 170, 30), METAL), ("traffic sign", (220, 220, 0), METAL),
    ("vegetation", (107, 142, 35), FOLIAGE), ("terrain", (152, 251, 152), OTHERS), ("sky", (70, 130, 180), SKY),
    ("person", (220, 20, 60), VOID), ("rider", (255, 0, 0), VOID), ("car", (0, 0, 142), VOID),
    ("truck", (0, 0, 70), VOID), ("bus", (0, 60, 100), VOID), ("train", (0, 80, 100), VOID),
    ("motorcycle", (0, 0, 230), VOID), ("bicycle", (119, 11, 32), VOID),
]  # fmt: skip

# A few ADE20K classes: (0-based index, colour in the CSAIL/mmseg palette, expected material)
ADE = [
    ("wall", 0, (120, 120, 120), STONE), ("building", 1, (180, 120, 120), STONE), ("sky", 2, (6, 230, 230), SKY),
    ("floor", 3, (80, 50, 50), OTHERS), ("tree", 4, (4, 200, 3), FOLIAGE), ("windowpane", 8, (230, 230, 230), GLASS),
    ("grass", 9, (4, 250, 7), FOLIAGE), ("sidewalk", 11, (235, 255, 7), OTHERS), ("person", 12, (150, 5, 61), VOID),
    ("earth", 13, (120, 120, 70), OTHERS), ("door", 14, (8, 255, 51), OTHERS), ("plant", 17, (204, 255, 4), FOLIAGE),
    ("car", 20, (0, 102, 200), VOID), ("house", 25, (255, 9, 224), STONE), ("fence", 32, (255, 184, 6), OTHERS),
    ("signboard", 43, (255, 5, 153), METAL), ("palm", 72, (0, 82, 255), FOLIAGE), ("bus", 80, (255, 0, 245), VOID),
    ("truck", 83, (255, 0, 20), VOID), ("streetlight", 87, (0, 71, 255), METAL), ("pole", 93, (51, 0, 255), METAL),
    ("van", 102, (163, 255, 0), VOID), ("bicycle", 127, (255, 245, 0), VOID), ("traffic light", 136, (41, 0, 255), METAL),
    ("glass", 147, (25, 194, 194), GLASS), ("flag", 149, (92, 0, 255), OTHERS),
]  # fmt: skip


def bands(colors, h=4, w=3):
    """RGB image of vertical colour bands, each w wide."""
    img = np.zeros((h, w * len(colors), 3), np.uint8)
    for i, c in enumerate(colors):
        img[:, i * w : (i + 1) * w] = c
    return img


def expected_bands(values, h=4, w=3):
    return np.repeat(np.asarray(values, np.uint8), w)[None].repeat(h, 0)


def save(tmp_path, name, arr):
    p = tmp_path / name
    Image.fromarray(arr).save(p)
    return p


def test_cityscapes_colour_image(tmp_path):
    colors = [c for _, c, _ in CITYSCAPES] + [(0, 0, 0)]
    want = [m for _, _, m in CITYSCAPES] + [VOID]
    p = save(tmp_path, "cs.png", bands(colors))
    for pal in ("cityscapes", "auto"):
        li = read_label_image(p, palette=pal)
        np.testing.assert_array_equal(li.labels, expected_bands(want))
    assert read_label_image(p).source == "rgb:cityscapes (auto)"


def test_cityscapes_dynamic_objects_are_void(tmp_path):
    dyn = [c for n, c, _ in CITYSCAPES if n in ("person", "rider", "car", "truck", "bus", "train", "motorcycle", "bicycle")]
    assert len(dyn) == 8
    li = read_label_image(save(tmp_path, "dyn.png", bands(dyn)), palette="cityscapes")
    assert (li.labels == VOID).all()


def test_cityscapes_gtfine_extra_colours(tmp_path):
    extras = [(81, 0, 81), (250, 170, 160), (180, 165, 180), (150, 100, 100), (111, 74, 0), (0, 0, 90)]
    li = read_label_image(save(tmp_path, "x.png", bands(extras)), palette="cityscapes")
    np.testing.assert_array_equal(li.labels, expected_bands([OTHERS, OTHERS, METAL, STONE, VOID, VOID]))


def test_cityscapes_train_id_png(tmp_path):
    ids = np.array([list(range(19)) + [255]], np.uint8).repeat(3, 0)
    li = read_label_image(save(tmp_path, "tid.png", ids), palette="cityscapes")
    np.testing.assert_array_equal(li.labels[0], [m for _, _, m in CITYSCAPES] + [VOID])
    with pytest.raises(QueryError, match="19: 3 px"):
        read_label_image(save(tmp_path, "bad.png", np.full((3, 1), 19, np.uint8)), palette="cityscapes")


def test_ade20k_colour_image(tmp_path):
    colors = [c for *_, c, _ in ADE] + [(0, 0, 0)]
    want = [m for *_, m in ADE] + [VOID]
    p = save(tmp_path, "ade.png", bands(colors))
    for pal in ("ade20k", "auto"):
        li = read_label_image(p, palette=pal)
        np.testing.assert_array_equal(li.labels, expected_bands(want))
        assert li.warnings == ()
    assert read_label_image(p).source == "rgb:ade20k (auto)"


def test_ade20k_index_png_is_one_based(tmp_path):
    vals = [i + 1 for _, i, _, _ in ADE] + [0]
    ids = np.array([vals], np.uint8).repeat(2, 0)
    li = read_label_image(save(tmp_path, "ade_ids.png", ids), palette="ade20k")
    np.testing.assert_array_equal(li.labels[0], [m for *_, m in ADE] + [VOID])


def test_ade20k_shared_colour_is_void_with_a_warning(tmp_path):
    # the ADE palette gives road (6) and skyscraper (48) the same grey
    li = read_label_image(save(tmp_path, "amb.png", bands([(140, 140, 140), (6, 230, 230)])), palette="ade20k")
    np.testing.assert_array_equal(li.labels, expected_bands([VOID, SKY]))
    assert len(li.warnings) == 1 and "road" in li.warnings[0] and "skyscraper" in li.warnings[0]
    # single-channel ids have no such ambiguity
    li2 = read_label_image(save(tmp_path, "amb_ids.png", np.array([[7, 49]], np.uint8)), palette="ade20k")
    np.testing.assert_array_equal(li2.labels, [[OTHERS, STONE]])


def test_every_ade20k_class_has_a_material():
    lut = ade20k_mapping().class_lut(MATERIALS)
    assert lut.shape == (150,) and set(lut.tolist()) <= {0, 1, 2, 3, 4, 5, VOID}
    assert cityscapes_mapping().class_lut(MATERIALS).shape == (19,)


def test_unknown_colour_in_cityscapes_image(tmp_path):
    img = bands([(70, 70, 70), (1, 1, 1)])
    with pytest.raises(QueryError, match=r"\(1, 1, 1\): 12 px"):
        read_label_image(save(tmp_path, "u.png", img), palette="cityscapes")


# --- custom TOML mappings ----------------------------------------------------------------


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_toml_colours_and_ids(tmp_path):
    m = write(tmp_path, "mine.toml", """
[colors]
"#ff00ff" = "glass"
"10, 20, 30" = "Stone"
"255,255,255" = "void"
[ids]
"1" = "sky"
"2" = "foliage"
""")
    li = read_label_image(save(tmp_path, "c.png", bands([(255, 0, 255), (10, 20, 30), (255, 255, 255)])), palette=m)
    np.testing.assert_array_equal(li.labels, expected_bands([GLASS, STONE, VOID]))
    li2 = read_label_image(save(tmp_path, "g.png", np.array([[1, 2]], np.uint8)), palette=str(m))
    np.testing.assert_array_equal(li2.labels, [[SKY, FOLIAGE]])


def test_toml_class_names_over_a_preset(tmp_path):
    m = write(tmp_path, "cs_custom.toml", """
base = "cityscapes"
[classes]
"traffic sign" = "void"
terrain = "foliage"
""")
    img = bands([(220, 220, 0), (152, 251, 152), (70, 70, 70)])
    li = read_label_image(save(tmp_path, "c.png", img), palette=m)
    np.testing.assert_array_equal(li.labels, expected_bands([VOID, FOLIAGE, STONE]))


def test_toml_custom_labeller(tmp_path):
    m = write(tmp_path, "labeller.toml", """
labels = ["Unlabelled", "Facade", "Window", "Tree"]
id_offset = 0
void_ids = [0]
[class_colors]
Facade = "#808080"
Window = "#00ffff"
Tree = "0,128,0"
[classes]
Unlabelled = "void"
Facade = "stone"
Window = "glass"
Tree = "foliage"
""")
    li = read_label_image(save(tmp_path, "c.png", bands([(128, 128, 128), (0, 255, 255), (0, 128, 0)])), palette=m)
    np.testing.assert_array_equal(li.labels, expected_bands([STONE, GLASS, FOLIAGE]))
    li2 = read_label_image(save(tmp_path, "i.png", np.array([[0, 1, 2, 3]], np.uint8)), palette=m)
    np.testing.assert_array_equal(li2.labels, [[VOID, STONE, GLASS, FOLIAGE]])


@pytest.mark.parametrize("text,match", [
    ('[colors]\n"#ff00ff" = "wood"', "wood"),
    ('[colors]\n"#ff00" = "glass"', "#ff00"),
    ('[classes]\nroad = "others"', "needs base"),
    ('base = "cityscapes"\n[classes]\nlamppost = "metal"', "lamppost"),
    ('base = "pascal"', "pascal"),
    ('colours = 1', "unknown keys"),
    ('labels = ["a", "b"]\n[classes]\na = "sky"', "'b'"),
    ('[colors', "not valid TOML"),
])  # fmt: skip
def test_toml_errors_name_the_problem(tmp_path, text, match):
    p = write(tmp_path, "bad.toml", text)
    with pytest.raises(QueryError, match=match):
        load_mapping(p)


def test_mapping_into_another_class_set():
    m = mapping_from_dict({"colors": {"#000000": "sky", "#ffffff": "nonsky"}}, class_set=SKYLINE)
    table, _ = m.color_table(SKYLINE)
    assert table == {0: 0, 0xFFFFFF: 1}
    with pytest.raises(QueryError, match="not a class of 'skyline'"):
        cityscapes_mapping().class_lut(SKYLINE)


def test_parse_color():
    assert parse_color("#0A0b0C") == (10, 11, 12) == parse_color("10,11,12") == parse_color([10, 11, 12])
    for bad in ("#12345", "1,2", "1,2,300", "a,b,c"):
        with pytest.raises(QueryError):
            parse_color(bad)
