"""VRML97 reader: a real-format .wrl with a Transform, a textured IndexedFaceSet and a
labelled twin of its texture (the paper's "segmented vector map")."""

from __future__ import annotations

import gzip

import numpy as np
import pytest
from PIL import Image

from semvps.classes import GLASS, MATERIALS, METAL, STONE
from semvps.citymodel.load import ModelError, load_model
from semvps.citymodel.vrml import parse, transform_matrix

# A 20 m x 12 m facade in the VRML x-y plane (y up), placed by a Transform at (836000, 0,
# -818500) and turned 90 degrees about y. Texture: v = y / 12, u = x / 20 (v up).
# Twin layout (image rows from the top): upper half (v > 0.5) glass; lower half: left
# (u < 0.5) stone, right metal. The facade is split into 4 quads along those lines, so that
# every triangle lies in one label region.
WRL = """#VRML V2.0 utf8
# semvps test fixture
WorldInfo { title "test block" info [ "written by test_citymodel_vrml" ] }
NavigationInfo { type [ "EXAMINE", "ANY" ] }
DEF Block_7 Transform {
  translation 836000 0 -818500
  rotation 0 1 0 1.5707963267948966
  children [
    DEF Facade_North Shape {
      appearance Appearance {
        material DEF Mat_Facade Material { diffuseColor 0.8 0.8 0.8 }
        texture ImageTexture { url [ "facade_7.jpg" ] repeatS FALSE repeatT FALSE }
      }
      geometry IndexedFaceSet {
        solid FALSE
        creaseAngle 0.5
        coord Coordinate {
          point [ 0 0 0, 10 0 0, 20 0 0,
                  0 6 0, 10 6 0, 20 6 0,
                  0 12 0, 10 12 0, 20 12 0 ]
        }
        coordIndex [ 0 1 4 3 -1, 1 2 5 4 -1, 3 4 7 6 -1, 4 5 8 7 -1 ]
        texCoord TextureCoordinate {
          point [ 0 0, 0.5 0, 1 0,  0 0.5, 0.5 0.5, 1 0.5,  0 1, 0.5 1, 1 1 ]
        }
        texCoordIndex [ 0 1 4 3 -1, 1 2 5 4 -1, 3 4 7 6 -1, 4 5 8 7 -1 ]
      }
    }
    DEF Roof Shape {
      appearance Appearance { material DEF RoofMetal Material { diffuseColor 0.3 0.3 0.3 } }
      geometry IndexedFaceSet {
        coord Coordinate { point [ 0 12 0, 20 12 0, 20 12 -8, 0 12 -8 ] }
        coordIndex [ 0 1 2 3 ]
      }
    }
  ]
}
ROUTE Block_7.translation_changed TO Block_7.set_translation
"""


def _write_fixture(folder, twin=True):
    Image.new("RGB", (64, 32), (180, 170, 160)).save(folder / "facade_7.jpg")
    if twin:
        lab = np.zeros((32, 64, 3), np.uint8)
        lab[:16] = MATERIALS.colors_rgb[GLASS]  # top rows = v > 0.5
        lab[16:, :32] = MATERIALS.colors_rgb[STONE]
        lab[16:, 32:] = MATERIALS.colors_rgb[METAL]
        Image.fromarray(lab).save(folder / "facade_7.labels.png")
    p = folder / "block_7.wrl"
    p.write_text(WRL)
    return p


def _expected_class(local_xyz_model):
    """Label by position on the facade (independent of UVs): height > 6 m glass, else the
    first 10 m along the facade stone, the rest metal."""
    z = local_xyz_model[:, 2]
    along = local_xyz_model[:, 1] - 818500  # rotated: VRML x -> model -y ... see below
    return np.where(z > 6, GLASS, np.where(along < 10, STONE, METAL))


def test_vrml_texture_labels(tmp_path):
    p = _write_fixture(tmp_path)
    m = load_model(p, crs="EPSG:2326")
    s, r = m.scene, m.report
    assert r.label_textures == [str(tmp_path / "facade_7.labels.png")]
    assert r.surfaces_per_rule["label-texture"] == 4
    # the roof: DEF names "RoofMetal" / "Roof" -> metal by name
    assert r.surfaces_per_rule["names[1]->metal"] == 1
    assert s.face_uv is not None and len(s.label_textures) == 1
    tex = s.face_texture >= 0
    assert tex.sum() == 8  # 4 quads
    # sample the label texture through face_uv at the triangle barycentres (nearest, v up)
    uv = s.face_uv[tex].mean(axis=1)
    img = s.label_textures[0]
    h, w = img.shape
    col = np.clip((np.mod(uv[:, 0], 1) * w).astype(int), 0, w - 1)
    row = np.clip(((1 - np.mod(uv[:, 1], 1)) * h).astype(int), 0, h - 1)
    sampled = img[row, col]
    # facade geometry in the model frame: VRML (x, y, z) rotated 90 deg about y gives
    # x -> -z; Y-up -> Z-up turns (x, y, z) into (x, -z, y): facade x runs along model +y
    c = s.triangles_m()[tex].mean(axis=1) + s.origin_m
    assert np.allclose(c[:, 0], 836000.0)
    along = c[:, 1] - 818500.0
    height = c[:, 2]
    expect = np.where(height > 6, GLASS, np.where(along < 10, STONE, METAL))
    assert np.array_equal(sampled, expect)
    assert np.array_equal(s.face_class[tex], expect)  # face class = twin at the UV centroid
    assert r.area_per_class_m2["glass"] == pytest.approx(120.0)
    assert r.area_per_class_m2["stone"] == pytest.approx(60.0)
    assert r.area_per_class_m2["metal"] == pytest.approx(60.0 + 160.0)  # + roof
    assert [r.object_ids[i] for i in np.unique(s.face_object[s.face_object >= 0])] == ["Block_7"]  # one building


def test_vrml_without_twin_uses_rules(tmp_path):
    p = _write_fixture(tmp_path, twin=False)
    m = load_model(p, crs="EPSG:2326")
    assert m.scene.face_uv is None and m.report.label_textures == []
    # "Facade_North" / "Mat_Facade" / "facade_7.jpg" match nothing but the generic facade rule
    assert m.report.surfaces_per_rule["names[6]->stone"] == 4


def test_vrml_missing_texture_is_a_counted_warning(tmp_path):
    p = tmp_path / "block_7.wrl"
    p.write_text(WRL)
    r = load_model(p, crs="EPSG:2326").report
    assert r.warning_counts["missing-texture"] == 1
    assert any("block_7.wrl" in w and "Facade_North" in w and "facade_7.jpg" in w for w in r.warnings)


def test_vrml_gzip_and_up_axis(tmp_path):
    _write_fixture(tmp_path)
    gz = tmp_path / "block.wrz"
    gz.write_bytes(gzip.compress(WRL.encode()))
    a = load_model(tmp_path / "block_7.wrl", crs="local")
    b = load_model(gz, crs="local")
    assert a.report.triangles == b.report.triangles == 10
    z_up = load_model(gz, crs="local", rules={"geometry": {"up_axis_vrml": "z"}})
    assert z_up.report.bbox_model[5] == pytest.approx(-818500.0, abs=1e-6)  # VRML z kept as height


def test_parser_def_use_and_transform():
    nodes, warns = parse("""#VRML V2.0 utf8
    DEF G Group { children [
      DEF T Transform { translation 1 2 3 scale 2 2 2 rotation 0 0 1 3.14159265358979 center 1 0 0
        children USE S_undefined }
      USE T
    ] }
    PROTO Foo [ field SFFloat a 1 ] { Group { } }
    Foo { a 2 }
    """, "x.wrl")
    assert not warns[:0] and any("S_undefined" in w for w in warns)
    g = nodes[0]
    kids = g.fields["children"]
    assert kids[0] is kids[1]  # USE is the same node
    M = transform_matrix(kids[0])
    p = M @ [2, 0, 0, 1]  # center (1,0,0): 2 -> scaled 2 about centre -> (3,0,0) -> rotated pi about z around centre -> (-1,0,0) + t
    assert np.allclose(p[:3], [-1 + 1, 2, 3], atol=1e-9)
    assert nodes[1].type == "Foo"


def test_vrml1_rejected(tmp_path):
    p = tmp_path / "old.wrl"
    p.write_text("#VRML V1.0 ascii\nSeparator { }\n")
    with pytest.raises(ModelError, match="old.wrl.*VRML 1.0"):
        load_model(p, crs="local")


def test_vrml_index_out_of_range_is_counted(tmp_path):
    p = tmp_path / "bad.wrl"
    p.write_text(WRL.replace("coordIndex [ 0 1 2 3 ]", "coordIndex [ 0 1 2 7 ]"))
    r = load_model(p, crs="EPSG:2326").report
    assert r.warning_counts["index-out-of-range"] == 1 and r.invalid_polygons == 1
    assert any("bad.wrl" in w and "Block_7" in w and "outside" in w for w in r.warnings)
    assert r.triangles == 8  # the facade still loads


def test_vrml_truncated_is_a_model_error(tmp_path):
    p = tmp_path / "cut.wrl"
    p.write_text(WRL[: WRL.index("texCoordIndex")])
    with pytest.raises(ModelError, match=r"cut.wrl: line \d+: .*end of file"):
        load_model(p, crs="EPSG:2326")
