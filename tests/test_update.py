"""semvps.update: evidence from views at known poses on a box scene, the decision rule,
frame handling, and the written models (OBJ reload, CityJSON round trip)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

import semvps
from semvps.camera import Intrinsics
from semvps.citymodel.scene import Scene
from semvps.classes import FOLIAGE, GLASS, MATERIALS, OTHERS, STONE, VOID
from semvps.frames import Pose
from semvps.render import RayCaster
from semvps.update import (Evidence, EvidenceParams, Frame, FramesError, read_frames, update_model,
                           view_evidence, view_weight, write_cityjson, write_obj)

CRS = "EPSG:2326"
ORIGIN = np.array([836000.0, 818000.0, 0.0])
K = Intrinsics.from_fov(90.0, 320, 240)
HALF, TOP = 10.0, 15.0  # box: x, y in [-10, 10], z in [0, 15]


def _wall_quads(p0, p1, nu=4, nv=3):
    """Panels of the vertical wall over p0 -> p1 (outward to the right of p0 -> p1)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    v, f = [], []
    for i in range(nu):
        for j in range(nv):
            a, b = p0 + (p1 - p0) * i / nu, p0 + (p1 - p0) * (i + 1) / nu
            z0, z1 = TOP * j / nv, TOP * (j + 1) / nv
            q = [[*a, z0], [*b, z0], [*b, z1], [*a, z1]]
            n = len(v)
            v += q
            f += [[n, n + 1, n + 2], [n, n + 2, n + 3]]
    return v, f


def _box_parts():
    """(vertices, faces, class, object, wall name per face) of ground + box (walls stone, roof others)."""
    corners = [(-HALF, -HALF), (HALF, -HALF), (HALF, HALF), (-HALF, HALF)]
    names = ["south", "east", "north", "west"]  # p0 -> p1 counter-clockwise: outward to the right
    V, F, C, O, W = [], [], [], [], []
    for k, name in enumerate(names):
        v, f = _wall_quads(corners[k], corners[(k + 1) % 4])
        F += [[a + len(V), b + len(V), c + len(V)] for a, b, c in f]
        V += v
        C += [STONE] * len(f)
        O += [0] * len(f)
        W += [name] * len(f)
    n = len(V)
    V += [[x, y, TOP] for x, y in corners]
    F += [[n, n + 1, n + 2], [n, n + 2, n + 3]]
    C += [OTHERS] * 2
    O += [0] * 2
    W += ["roof"] * 2
    n = len(V)
    g = 200.0
    V += [[-g, -g, 0], [g, -g, 0], [g, g, 0], [-g, g, 0]]
    F += [[n, n + 1, n + 2], [n, n + 2, n + 3]]
    C += [OTHERS] * 2
    O += [-1] * 2
    W += ["ground"] * 2
    return np.array(V, float), np.array(F), np.array(C, np.uint8), np.array(O), np.array(W)


def _cube(center, size, cls, obj):
    c, s = np.asarray(center, float), np.asarray(size, float) / 2
    v = np.array([[c[0] + sx * s[0], c[1] + sy * s[1], c[2] + sz * s[2]] for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)])
    f = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4], [2, 6, 3], [3, 6, 7], [0, 4, 2],
                  [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    return v, f, np.full(len(f), cls, np.uint8), np.full(len(f), obj)


def box_world(changed_wall: str | None = "south", occluders: bool = False):
    """(model, reality, wall name per model face): the reality re-clads ``changed_wall`` in
    glass and, with ``occluders``, has a tree (foliage) before the east wall and a
    pedestrian (void) before the north wall."""
    V, F, C, O, W = _box_parts()
    model = Scene(V, F, C, ORIGIN, CRS, MATERIALS, O, name="box-model")
    rc = C.copy()
    if changed_wall:
        rc[W == changed_wall] = GLASS
    parts = [(V, F, rc, O)]
    if occluders:
        parts.append(_cube((HALF + 4.0, 0.0, 4.0), (2.5, 5.0, 8.0), FOLIAGE, 500_000))
        parts.append(_cube((0.0, HALF + 3.0, 0.9), (0.6, 0.6, 1.8), VOID, 1_000_000))
    vs, fs, cs, os_ = [], [], [], []
    n = 0
    for v, f, c, o in parts:
        vs.append(v)
        fs.append(f + n)
        cs.append(c)
        os_.append(o)
        n += len(v)
    reality = Scene(np.concatenate(vs), np.concatenate(fs), np.concatenate(cs), ORIGIN, CRS, MATERIALS, np.concatenate(os_),
                    name="box-reality")
    return model, reality, W


def views_of(wall: str) -> list[Pose]:
    """Four poses 22-28 m in front of a wall, looking at it, a little up."""
    out = []
    for lateral, dist, yaw_off in ((-4.0, 24.0, 8.0), (3.0, 22.0, -6.0), (0.0, 28.0, 0.0), (6.0, 25.0, -12.0)):
        if wall == "south":
            xy, yaw = (lateral, -HALF - dist), 0.0
        elif wall == "north":
            xy, yaw = (lateral, HALF + dist), 180.0
        elif wall == "east":
            xy, yaw = (HALF + dist, lateral), -90.0
        else:
            xy, yaw = (-HALF - dist, lateral), 90.0
        out.append(Pose((xy[0], xy[1], 1.5), yaw + yaw_off, 15.0, 0.0))
    return out


class StubLocalizer:
    """A localizer that answers each prior with that very pose (known poses), with a fixed status."""

    def __init__(self, scene: Scene, status: str = "ok", accuracy_m: float = 0.5, fail_index: int | None = None):
        self.scene, self.caster = scene, RayCaster(scene)
        self.status, self.accuracy_m, self.fail_index = status, accuracy_m, fail_index
        self.calls = 0

    def localize(self, query, prior, config=None):
        self.calls += 1
        if self.fail_index is not None and self.calls - 1 == self.fail_index:
            raise semvps.api.LocalizeError("no free camera position within 10 m of the prior")
        p = self.scene.to_local(np.array(prior.position_model))
        return SimpleNamespace(pose=Pose(tuple(p), prior.yaw_deg, prior.pitch_deg, prior.roll_deg), status=self.status,
                               reason="" if self.status == "ok" else "test",
                               uncertainty=SimpleNamespace(horizontal_accuracy_m=self.accuracy_m))


def frames_at(scene: Scene, reality: Scene, poses: list[Pose]) -> list[Frame]:
    with RayCaster(reality) as rc:
        return [Frame(i, None, float(i), position_model=tuple(scene.to_model(np.array(p.position_m))), yaw_deg=p.yaw_deg,
                      pitch_deg=p.pitch_deg, roll_deg=p.roll_deg, accuracy_m=1.0, labels=rc.perspective(p, K).labels)
                for i, p in enumerate(poses)]


@pytest.fixture(scope="module")
def south_update():
    model, reality, W = box_world("south")
    loc = StubLocalizer(model)
    res = update_model(loc, frames_at(model, reality, views_of("south") + views_of("east")), K)
    return model, W, res


def test_views_repaint_exactly_the_changed_wall(south_update):
    model, W, res = south_update
    changed = {c.face for c in res.changes}
    assert changed == set(np.flatnonzero(W == "south").tolist())
    for c in res.changes:
        assert (c.old_class, c.new_class) == ("stone", "glass")
        assert len(c.views) >= 2 and set(c.views) <= {0, 1, 2, 3}  # the south views, not the east ones
        assert c.share >= 0.5 and c.votes["glass"] > 1.0 and c.pixels > 0
    js = res.to_json()
    assert js["summary"]["frames_used"] == 8 and js["summary"]["faces_changed"] == 24
    json.dumps(js)  # plain JSON
    assert np.all(res.scene.face_class[W == "south"] == GLASS)
    assert np.all(res.scene.face_class[W != "south"] == model.face_class[W != "south"])


def test_one_view_never_changes_a_label():
    model, reality, W = box_world("south")
    res = update_model(StubLocalizer(model), frames_at(model, reality, views_of("south")[:1]), K)
    assert res.changes == []
    assert res.evidence.views[0].counts[:, GLASS].sum() > 0  # the evidence is there, the rule wants a second view


def test_tree_and_pedestrian_in_front_do_not_repaint():
    model, reality, W = box_world(None, occluders=True)
    ev = Evidence(RayCaster(model), EvidenceParams())
    res = update_model(StubLocalizer(model), frames_at(model, reality, views_of("east") + views_of("north")), K)
    assert res.changes == []
    east = np.flatnonzero(W == "east")
    occl = sum(float(v.occluded[np.isin(v.faces, east)].sum()) for v in res.evidence.views)
    assert occl > 50  # the tree's pixels were seen on the east wall and set aside
    votes = sum(v.counts[np.isin(v.faces, east)].sum(0) for v in res.evidence.views)
    assert votes[FOLIAGE] == 0 and votes[STONE] > 0
    assert ev.allowed()[east[0], FOLIAGE] == False  # noqa: E712 - a wall cannot become foliage


def test_low_confidence_views_contribute_nothing():
    model, reality, W = box_world("south")
    res = update_model(StubLocalizer(model, status="low_confidence"), frames_at(model, reality, views_of("south")), K)
    assert res.changes == [] and res.n_used == 0
    assert all("low_confidence" in f["reason"] for f in res.frames)
    assert view_weight("low_confidence", 1.0) == 0.0 and view_weight("failed", 1.0) == 0.0
    assert view_weight("ok", 5.0) == pytest.approx(0.5) and view_weight("ok", None) == 1.0


def test_evidence_pixels_at_class_boundaries_do_not_vote():
    model, reality, W = box_world("south")
    caster = RayCaster(model)
    ev = Evidence(caster, EvidenceParams(align=False))
    pose = views_of("south")[2]
    lab = RayCaster(reality).perspective(pose, K).labels
    v = view_evidence(ev, lab, K, pose, 1.0)
    hits = v.pixels.sum()
    assert 0 < v.counts.sum() < hits  # boundary, grazing and far pixels are down-weighted
    south = np.isin(v.faces, np.flatnonzero(W == "south"))
    assert v.counts[south, GLASS].sum() > 0.9 * v.counts[south].sum()


def test_frames_unreadable_failed_and_empty(tmp_path):
    model, reality, W = box_world("south")
    from PIL import Image

    poses = views_of("south")
    with RayCaster(reality) as rc:
        for i, p in enumerate(poses[:3]):
            Image.fromarray(rc.perspective(p, K).labels).save(tmp_path / f"f{i}.png")
    rows = ["image,t_s,E,N,U,accuracy_m,yaw_deg,pitch_deg,roll_deg,odom_x"]
    for i, p in enumerate(poses[:3]):
        e, n, u = model.to_model(np.array(p.position_m))
        rows.append(f"f{i}.png,{i},{e},{n},{u},1.0,{p.yaw_deg},{p.pitch_deg},{p.roll_deg},")
    rows.append(f"missing.png,3,{e},{n},{u},1.0,0,0,0,")
    rows.append(f"f0.png,4,{e},north,{u},1.0,0,0,0,")
    (tmp_path / "FRAMES.csv").write_text("\n".join(rows) + "\n")
    table = read_frames(tmp_path / "FRAMES.csv")
    assert len(table) == 5 and "column 'N'" in table[4].error
    res = update_model(StubLocalizer(model, fail_index=1), table, "fov_deg=90", palette="ids")
    r = {f["index"]: f for f in res.frames}
    assert r[0]["used"] and r[2]["used"] and not r[1]["used"] and "failed to localize" in r[1]["reason"]
    assert "unreadable image" in r[3]["reason"] and "unreadable row" in r[4]["reason"]
    assert len(res.changes) == 24  # two usable views of the wall are enough
    (tmp_path / "empty.csv").write_text("image,t_s,E,N\n")
    with pytest.raises(FramesError, match="empty"):
        read_frames(tmp_path / "empty.csv")
    (tmp_path / "nocol.csv").write_text("image,E,N\nf0.png,1,2\n")
    with pytest.raises(FramesError, match="t_s"):
        read_frames(tmp_path / "nocol.csv")
    with pytest.raises(ValueError, match="empty"):
        update_model(StubLocalizer(model), [], K)


def test_written_obj_reloads_with_the_new_labels(south_update, tmp_path):
    model, W, res = south_update
    p = write_obj(res.scene, tmp_path / "updated.obj")
    back = semvps.load_scene(p, crs=CRS)
    a_new, a_back = res.scene.area_per_class_m2(), back.area_per_class_m2()
    assert a_back["glass"] == pytest.approx(2 * HALF * TOP) and a_new["glass"] == pytest.approx(a_back["glass"])
    assert a_back["stone"] == pytest.approx(a_new["stone"])
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temp files


def _box_cityjson() -> dict:
    """The box as one CityJSON Building: an LoD2 Solid, one polygon per wall, with semantics."""
    s = 0.001
    pts = [(-HALF, -HALF, 0), (HALF, -HALF, 0), (HALF, HALF, 0), (-HALF, HALF, 0),
           (-HALF, -HALF, TOP), (HALF, -HALF, TOP), (HALF, HALF, TOP), (-HALF, HALF, TOP)]
    verts = [[round((x + ORIGIN[0] - 836000.0) / s), round((y + ORIGIN[1] - 818000.0) / s), round(z / s)] for x, y, z in pts]
    shell = [[[0, 3, 2, 1]], [[4, 5, 6, 7]], [[0, 1, 5, 4]], [[1, 2, 6, 5]], [[2, 3, 7, 6]], [[3, 0, 4, 7]]]
    return {"type": "CityJSON", "version": "2.0", "transform": {"scale": [s, s, s], "translate": [836000.0, 818000.0, 0.0]},
            "metadata": {"referenceSystem": "https://www.opengis.net/def/crs/EPSG/0/2326"},
            "CityObjects": {"bldg-1": {"type": "Building", "geometry": [{
                "type": "Solid", "lod": "2", "boundaries": [shell],
                "semantics": {"surfaces": [{"type": "GroundSurface"}, {"type": "RoofSurface"}, {"type": "WallSurface"}],
                              "values": [[0, 1, 2, 2, 2, 2]]}}]}},
            "vertices": verts}


def test_cityjson_round_trip_keeps_geometry_and_ids(tmp_path):
    from semvps.update.decide import Change

    src = tmp_path / "box.json"
    doc = _box_cityjson()
    src.write_text(json.dumps(doc))
    scene = semvps.load_scene(src)
    tri = scene.to_model(scene.vertices_m[scene.faces])
    south = np.flatnonzero((np.abs(tri[:, :, 1] - (ORIGIN[1] - HALF)) < 1e-6).all(1) & (scene.face_object >= 0))
    assert len(south) == 2 and np.all(scene.face_class[south] == STONE)
    changes = [Change(int(f), 0, "stone", "glass", 0.8, 0.2, [0, 1], [], {"glass": 2.0}, 100, 0.0) for f in south]
    info = write_cityjson(src, scene, changes, tmp_path / "updated.json")
    assert info["surfaces_changed"] == 1 and info["faces_not_written"] == []
    assert changes[0].surface == {"object": "bldg-1", "geometry": 0, "surface": 2}
    out = json.loads((tmp_path / "updated.json").read_text())
    g0, g1 = doc["CityObjects"]["bldg-1"]["geometry"][0], out["CityObjects"]["bldg-1"]["geometry"][0]
    assert out["vertices"] == doc["vertices"] and out["transform"] == doc["transform"]
    assert list(out["CityObjects"]) == list(doc["CityObjects"]) and g1["boundaries"] == g0["boundaries"]
    assert g1["semantics"]["surfaces"][g1["semantics"]["values"][0][2]] == {"type": "WallSurface", "semvps_class": "glass",
                                                                            "semvps_previous_class": "stone"}
    back = semvps.load_scene(tmp_path / "updated.json")
    assert back.n_faces == scene.n_faces
    assert back.area_per_class_m2()["glass"] == pytest.approx(2 * HALF * TOP)
    assert back.area_per_class_m2()["stone"] == pytest.approx(scene.area_per_class_m2()["stone"] - 2 * HALF * TOP)


def test_cli_errors_are_one_line(tmp_path):
    import typer
    from typer.testing import CliRunner

    from semvps.update.cli import update_model_command

    app = typer.Typer()
    app.command("update-model")(update_model_command)
    app.command("noop")(lambda: None)
    (tmp_path / "empty.csv").write_text("image,t_s,E,N\n")
    r = CliRunner().invoke(app, ["update-model", "--model", "synthetic:street:0", "--frames", str(tmp_path / "empty.csv"),
                                 "--camera", "fov_deg=90", "--out", str(tmp_path / "u.obj")])
    assert r.exit_code == 2 and "empty frame table" in r.output and len(r.output.strip().splitlines()) == 1
    r = CliRunner().invoke(app, ["update-model", "--model", "synthetic:street:0", "--frames", str(tmp_path / "empty.csv"),
                                 "--camera", "fov_deg=90", "--out", str(tmp_path / "u.json")])
    assert r.exit_code == 2 and "CityJSON output needs a CityJSON --model" in r.output
    assert not (tmp_path / "u.obj").exists()


def test_update_package_imports_no_front_end():
    import subprocess
    import sys

    code = ("import sys, semvps.update, semvps.update.cli, semvps.update.plots; "
            "bad = [m for m in sys.modules if m.split('.')[:2] in "
            "(['semvps','cli'], ['semvps','service'], ['semvps','evaluate'], ['semvps','demo'])]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
