"""semvps.update.accumulate: the accumulator is update_model's code path and decide()'s rule
(the same changes from the same views), thread-safe, bounded, and deaf to low-confidence views."""

from __future__ import annotations

import json
import threading
from types import SimpleNamespace

import numpy as np
import pytest

import semvps
from semvps.citymodel.scene import Scene
from semvps.classes import GLASS
from semvps.errors import SemvpsError
from semvps.update import DecisionRule, EvidenceParams, decide, update_model
from semvps.update.accumulate import EvidenceAccumulator

from test_update import CRS, HALF, TOP, K, StubLocalizer, box_world, frames_at, views_of


#: coarser evidence and alignment images than the defaults (the same code, a faster test)
FAST = EvidenceParams(width_px=200, align_width_px=96)


def _result(pose, status="ok", accuracy_m=0.5):
    return SimpleNamespace(pose=pose, status=status, reason="" if status == "ok" else "test",
                           uncertainty=SimpleNamespace(horizontal_accuracy_m=accuracy_m))


def _partial_south_world():
    """Three of the south wall's four panel columns re-clad in glass (a partial change of one surface)."""
    model, reality, W = box_world(None)
    cen = model.triangles_m().mean(1)
    rc = reality.face_class.copy()
    part = (W == "south") & (cen[:, 0] < 5.0)
    rc[part] = GLASS
    reality = Scene(reality.vertices_m, reality.faces, rc, reality.origin_m, reality.crs,
                                           reality.class_set, reality.face_object, name="half-south")
    return model, reality, W, part


def _views():
    return views_of("south") + views_of("east") + [views_of("south")[0]]  # a repeated position counts once


def _cases():
    model, reality, W = box_world("south")
    yield "south", model, reality
    model, reality, _, _ = _partial_south_world()
    yield "half-south", model, reality


@pytest.mark.parametrize("pool", [True, False])
def test_same_changes_as_update_model_and_decide(pool):
    rule = DecisionRule(pool_surfaces=pool)
    for name, model, reality in _cases():
        frames = frames_at(model, reality, _views())
        res = update_model(StubLocalizer(model), frames, K, rule=rule, params=FAST)
        assert res.changes, name  # the case has something to decide
        batch = [c.to_json() for c in decide(res.evidence, rule)]  # the rule on the stored views
        assert [c.to_json() for c in res.changes] == batch, name
        acc = EvidenceAccumulator(StubLocalizer(model), FAST, rule)
        for fr in frames:
            p = semvps.frames.Pose(tuple(model.to_local(np.array(fr.position_model))), fr.yaw_deg, fr.pitch_deg, fr.roll_deg)
            rec = acc.add(fr.labels, K, _result(p), name=fr.name, index=fr.index)
            assert rec["used"], rec
        assert [c.to_json() for c in acc.changes()] == batch, name
        s = acc.summary()
        assert s["views_used"] == len(frames) == res.n_used and s["faces_changed"] == len(batch)
        assert s["faces_seen"] == len(res.evidence.seen_faces())


def test_partial_change_stays_partial():
    model, reality, W, part = _partial_south_world()
    acc = EvidenceAccumulator(StubLocalizer(model))
    with semvps.render.RayCaster(reality) as rc:
        for p in views_of("south"):
            acc.add(rc.perspective(p, K).labels, K, _result(p))
    changed = {c.face for c in acc.changes()}
    truth = set(np.flatnonzero(part).tolist())
    assert changed and changed <= truth and len(changed) >= 0.75 * len(truth)


def test_concurrent_adds_give_the_sequential_votes():
    model, reality, W = box_world("south")
    frames = frames_at(model, reality, views_of("south") + views_of("east") + views_of("north"))
    loc = StubLocalizer(model)
    items = [(fr.labels, _result(semvps.frames.Pose(tuple(model.to_local(np.array(fr.position_model))), fr.yaw_deg,
                                                    fr.pitch_deg, fr.roll_deg)), fr.index) for fr in frames]
    seq = EvidenceAccumulator(loc, FAST)
    for lab, r, i in items:
        seq.add(lab, K, r, index=i)
    par = EvidenceAccumulator(loc, FAST)
    gate = threading.Barrier(2)
    errors = []

    def run(part):
        gate.wait()
        try:
            for lab, r, i in part:
                par.add(lab, K, r, index=i)
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    ts = [threading.Thread(target=run, args=(items[j::2],)) for j in range(2)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert not errors
    assert np.allclose(par.votes(), seq.votes(), rtol=1e-12, atol=1e-12) and seq.votes().sum() > 0
    a, b = seq.changes(), par.changes()
    assert [(c.face, c.new_class, c.views, c.views_against, c.pixels) for c in a] == \
        [(c.face, c.new_class, c.views, c.views_against, c.pixels) for c in b]
    assert [c.share for c in a] == pytest.approx([c.share for c in b], rel=1e-12)
    assert {k: v for k, v in seq.summary().items() if k != "records_kept"} == {k: v for k, v in par.summary().items()
                                                                                if k != "records_kept"}
    assert sorted(r["index"] for r in par.records()) == list(range(len(items)))


def test_low_confidence_views_contribute_nothing():
    model, reality, W = box_world("south")
    loc = StubLocalizer(model)
    south, east = views_of("south"), views_of("east")
    with semvps.render.RayCaster(reality) as rc:
        lab = {id(p): rc.perspective(p, K).labels for p in south + east}
    only_ok = EvidenceAccumulator(loc)
    mixed = EvidenceAccumulator(loc)
    for p in east:
        only_ok.add(lab[id(p)], K, _result(p))
        mixed.add(lab[id(p)], K, _result(p))
    for p in south:  # the changed wall, seen only by doubtful localizations
        rec = mixed.add(lab[id(p)], K, _result(p, "low_confidence"))
        assert not rec["used"] and "contributes nothing" in rec["reason"] and "evidence" not in rec
        assert not mixed.add(lab[id(p)], K, _result(p, "failed"))["used"]
    assert np.array_equal(mixed.votes(), only_ok.votes())
    assert mixed.changes() == [] and only_ok.changes() == []
    s = mixed.summary()
    assert (s["views"], s["views_used"], s["views_skipped"]) == (12, 4, 8)
    assert s["skip_reasons"] == {"localization low_confidence": 4, "localization failed": 4}
    assert s["faces_seen"] == only_ok.summary()["faces_seen"]
    nothing = EvidenceAccumulator(loc)
    nothing.add(lab[id(south[0])], K, _result(south[0], "low_confidence"))
    with pytest.raises(SemvpsError, match="no view has been used"):
        nothing.write("x.obj")


def test_bounded_records_and_view_ids_keep_the_decision(tmp_path):
    model, reality, W = box_world("south")
    frames = frames_at(model, reality, views_of("south"))
    loc = StubLocalizer(model)
    full, small = EvidenceAccumulator(loc), EvidenceAccumulator(loc, max_records=2, max_view_ids=1)
    for fr in frames:
        r = _result(semvps.frames.Pose(tuple(model.to_local(np.array(fr.position_model))), fr.yaw_deg, fr.pitch_deg, fr.roll_deg))
        full.add(fr.labels, K, r, index=fr.index)
        small.add(fr.labels, K, r, index=fr.index)
    assert [r["index"] for r in small.records()] == [2, 3] and small.summary()["views_used"] == 4
    a, b = full.changes(), small.changes()
    assert [(c.face, c.new_class, c.share) for c in a] == [(c.face, c.new_class, c.share) for c in b] and a
    assert all(len(c.views) == 1 and c.views[0] in c.views for c in b) and all(len(c.views) >= 2 for c in a)
    # the explicit write: OBJ + MTL that semvps reads back with the new labels, and the report
    doc = full.write(tmp_path / "up.obj", tmp_path / "CHANGES.json")
    back = semvps.load_scene(str(tmp_path / "up.obj"), CRS)
    assert back.n_faces == model.n_faces
    area, before = back.area_per_class_m2(), model.area_per_class_m2()  # faces come back grouped by class
    assert area["glass"] == pytest.approx(2 * HALF * TOP) and area["stone"] == pytest.approx(before["stone"] - 2 * HALF * TOP)
    rep = json.loads((tmp_path / "CHANGES.json").read_text())
    assert rep["summary"]["faces_changed"] == int((W == "south").sum()) == len(doc["changes"])
    assert rep["outputs"]["model"] == str(tmp_path / "up.obj")
    with pytest.raises(SemvpsError, match="CityJSON output needs"):
        full.write(tmp_path / "up.json")
    full.reset()
    assert full.summary()["views"] == 0 and full.changes() == [] and not full.votes().any()


def test_bad_sources_and_limits_are_named():
    with pytest.raises(TypeError, match="Localizer or a RayCaster"):
        EvidenceAccumulator(object())
    model, _, _ = box_world(None)
    with pytest.raises(ValueError, match="max_records"):
        EvidenceAccumulator(StubLocalizer(model), max_records=0)


def test_write_cityjson_from_a_cityjson_model(tmp_path):
    from test_update import ORIGIN, _box_cityjson

    src = tmp_path / "box.json"
    src.write_text(json.dumps(_box_cityjson()))
    model = semvps.load_scene(src)
    tri = model.to_model(model.vertices_m[model.faces])
    south = (np.abs(tri[:, :, 1] - (ORIGIN[1] - HALF)) < 1e-6).all(1) & (model.face_object >= 0)
    rc = model.face_class.copy()
    rc[south] = GLASS
    reality = Scene(model.vertices_m, model.faces, rc, model.origin_m, model.crs, model.class_set, model.face_object)
    acc = EvidenceAccumulator(StubLocalizer(model), FAST, model_path=src)
    with semvps.render.RayCaster(reality) as cast:
        for p in views_of("south"):
            assert acc.add(cast.perspective(p, K).labels, K, _result(p))["used"]
    doc = acc.write(tmp_path / "updated.json", tmp_path / "CHANGES.json")
    assert {c["face"] for c in doc["changes"]} == set(np.flatnonzero(south).tolist())
    assert doc["outputs"]["cityjson"] == {"surfaces_changed": 1, "faces_not_written": []}
    back = semvps.load_scene(tmp_path / "updated.json")
    assert back.n_faces == model.n_faces and back.area_per_class_m2()["glass"] == pytest.approx(2 * HALF * TOP)
    assert json.loads((tmp_path / "CHANGES.json").read_text())["changes"][0]["surface"]["object"] == "bldg-1"
