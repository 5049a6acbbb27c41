"""Material labelling rules: precedence, the shipped TOML, user files and their errors."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from semvps.classes import FOLIAGE, GLASS, MATERIALS, METAL, OTHERS, STONE, VOID
from semvps.citymodel.labels import SKIP, RulesError, Surface, default_rules_path, load_rules, normalize_name
from semvps.citymodel.load import ModelError


def test_shipped_rules_parse():
    r = load_rules()
    assert r.source == str(default_rules_path()) and default_rules_path().is_file()
    assert r.class_set is MATERIALS and r.default == OTHERS
    assert r.semantics["Window"] == GLASS and r.semantics["Door"] == OTHERS and r.semantics["WallSurface"] == STONE
    assert r.semantics["RoofSurface"] == OTHERS and r.semantics["GroundSurface"] == OTHERS
    assert r.semantics["ClosureSurface"] == SKIP


def test_normalize_name():
    assert normalize_name("ThinTree_02.png") == "thin tree 02 png"
    assert normalize_name("meinBaumTop") == "mein baum top"
    assert normalize_name("HTMLWindow") == "html window"


@pytest.mark.parametrize("name,cls", [
    ("Glass_Curtain", GLASS), ("WINDOW-PANE", GLASS), ("verre_fumé", GLASS), ("Fenster3", GLASS),
    ("steel", METAL), ("Aluminium_Cladding", METAL), ("cast_iron", METAL),
    ("brick_red", STONE), ("Concrete", STONE), ("stucco", STONE), ("granite", STONE), ("Marble01", STONE), ("Cladding", STONE),
    ("oak tree", FOLIAGE), ("leaves", FOLIAGE), ("Vegetation", FOLIAGE), ("Grass", FOLIAGE), ("busch", FOLIAGE), ("Baum2", FOLIAGE),
    ("foliage", FOLIAGE), ("others", OTHERS), ("sky", MATERIALS.id("sky")),
])
def test_name_rules(name, cls):
    c, key = load_rules().classify(Surface(material=name))
    assert c == cls, (name, key)
    assert key.startswith("names[")


def test_no_false_friends():
    r = load_rules()
    for name in ("street_lamp_environment", "Ironside_Street", "UUID_aeb6892a", "Glasgow_12", "plantation"):
        c, key = r.classify(Surface(material=name, semantic="WallSurface"))
        assert key == "semantic:WallSurface", (name, key)


def test_precedence():
    r = load_rules()
    # names beat semantics
    assert r.classify(Surface(texture="Metal_Seamed.jpg", semantic="Window")) == (METAL, "names[1]->metal")
    # texture name before material name
    assert r.classify(Surface(texture="Glass.jpg", material="steel"))[0] == GLASS
    # semantics, then the object type, then inferred, then the default
    assert r.classify(Surface(semantic="Window", object_type="Building")) == (GLASS, "semantic:Window")
    assert r.classify(Surface(object_type="SolitaryVegetationObject")) == (FOLIAGE, "object:SolitaryVegetationObject")
    assert r.classify(Surface(inferred="RoofSurface", object_type="Building")) == (OTHERS, "inferred:RoofSurface")
    assert r.classify(Surface()) == (OTHERS, "default")


def test_label_texture_twin_lookup(tmp_path):
    r = load_rules()
    Image.new("RGB", (2, 2)).save(tmp_path / "a.jpg")
    assert r.label_texture_for(tmp_path / "a.jpg") is None
    (tmp_path / "labels").mkdir()
    Image.new("RGB", (2, 2)).save(tmp_path / "labels" / "a.png")
    assert r.label_texture_for(tmp_path / "a.jpg") == tmp_path / "labels" / "a.png"
    Image.new("RGB", (2, 2)).save(tmp_path / "a.labels.png")
    assert r.label_texture_for(tmp_path / "a.jpg") == tmp_path / "a.labels.png"  # next to it wins
    assert r.label_texture_for(tmp_path / "a.labels.png") == tmp_path / "a.labels.png"  # a label image textured: its own twin
    assert r.label_texture_for(tmp_path / "b.labels.png") is None  # ... when it exists


def test_user_rules_file_merges_sections(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text('default = "void"\n[semantics]\nRoofSurface = "metal"\nWallSurface = "stone"\n')
    r = load_rules(p)
    assert r.source == str(p) and r.default == VOID
    assert r.semantics == {"RoofSurface": METAL, "WallSurface": STONE}  # the section replaces the shipped one
    assert r.names  # [[names]] kept from the shipped file
    assert r.classify(Surface(semantic="Window")) == (VOID, "default")


@pytest.mark.parametrize("text,match", [
    ('default = "glas"', r"mine.toml: default: unknown class 'glas'"),
    ('[semantics]\nWindow = 3', r"mine.toml: semantics.Window: expected a class name"),
    ('[[names]]\npattern = "("\nclass = "glass"', r"mine.toml: names\[0\].pattern: bad regular expression"),
    ('[[names]]\npattern = "x"', r"mine.toml: names\[0\]: needs both"),
    ('[[names]]\npattern = "x"\nclass = "glass"\non = ["colour"]', r"mine.toml: names\[0\].on: unknown name source"),
    ('colour = 1', r"mine.toml: unknown key\(s\) colour"),
    ('[geometry]\nadd_ground = "sometimes"', r"mine.toml: geometry.add_ground"),
    ('[geometry]\nplanarity_tol_m = "x"', r"mine.toml: geometry.planarity_tol_m: expected float"),
    ('class_set = "nope"', r"mine.toml: class_set: unknown class set"),
    ('[label_textures]\nsuffixes = [1]', r"mine.toml: label_textures.suffixes: expected a list of strings"),
    ('default = [', r"mine.toml: not valid TOML"),
])
def test_bad_rules_name_file_and_key(tmp_path, text, match):
    p = tmp_path / "mine.toml"
    p.write_text(text)
    with pytest.raises(RulesError, match=match):
        load_rules(p)


def test_rules_error_is_model_error(tmp_path):
    assert issubclass(RulesError, ModelError)
    with pytest.raises(RulesError, match="nope.toml: not found"):
        load_rules(tmp_path / "nope.toml")


def test_rules_dict_and_report_counts(tmp_path):
    from test_citymodel_errors import _doc, _write

    rules = {"names": [{"pattern": r"\bmetal", "class": "glass", "name": "metal-is-glass"}]}
    m = __import__("semvps.citymodel.load", fromlist=["load_model"]).load_model(_write(tmp_path, _doc()), rules=rules)
    spr = m.report.surfaces_per_rule
    assert spr["names[0]->metal-is-glass"] == 4 and sum(spr.values()) == m.report.polygons
    assert m.report.unlabelled_surfaces == spr.get("default", 0)
    assert np.sum(m.scene.face_class == GLASS) == 8
