"""Pixel patching of a DB after a label update (semvps.db.patch): only the windows' pixels are
cast, the rest is kept from the store, and the patched DB equals a full rebuild bit for bit."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

import semvps.db.follow as follow
from semvps.citymodel.scene import Scene
from semvps.classes import GLASS, METAL, OTHERS, STONE
from semvps.db import Area, build_database, verify_database
from semvps.db import layout as L
from semvps.db import patch as P
from semvps.db.build import _open_arrays, _positions, _Spec
from semvps.db.follow import face_changes, update_database
from semvps.projection import equirect_coords_from_dirs, equirect_dirs
from semvps.render import RayCaster, _pano_dirs
from semvps.update.decide import Change

KW = dict(pano_res_deg=1.0, levels_deg=(2.0, 4.0), spacing_m=2.0, depth=True, chunk_positions=2)
AREA = Area.disc((0.0, 11.0), 7.0)
H, W = 180, 360


def _quad(x0, x1, y, z0, z1):
    return [[x0, y, z0], [x1, y, z0], [x1, y, z1], [x0, y, z1]]


def _court() -> Scene:
    """Ground, a 2 x 2 m glass quad (faces 0, 1) on a stone wall at y = 10 (faces 2, 3), a an "others"
    screen at y = 20 (faces 4, 5) hiding part of the wall from the far side, stone walls around."""
    quads = [(_quad(-1, 1, 10.01, 0, 2), GLASS), (_quad(-6, 6, 10, 0, 5), STONE), (_quad(-3, 3, 20, 0, 3), OTHERS),
             (_quad(-15, 15, 30, 0, 8), STONE), ([[-15, 2, 0], [-15, 30, 0], [-15, 30, 8], [-15, 2, 8]], STONE),
             ([[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]], STONE)]
    v, f, c = [], [], []
    for q, k in quads:
        i = len(v)
        v += q
        f += [[i, i + 1, i + 2], [i, i + 2, i + 3]]
        c += [k, k]
    return Scene(np.array(v, float), np.array(f), np.array(c))


def _relabel(scene: Scene, faces, cls) -> Scene:
    c = scene.face_class.copy()
    c[faces] = cls
    return Scene(scene.vertices_m, scene.faces, c, scene.origin_m, scene.crs, scene.class_set, name="relabelled")


def _meta(path: Path) -> dict:
    import zarr

    return dict(zarr.open_group(store=str(path), mode="r").attrs[L.ATTRS_KEY])


def _arrays(path: Path) -> dict[str, np.ndarray]:
    import zarr

    g = zarr.open_group(store=str(path), mode="r")
    return {k: np.asarray(g[k][:]) for k in ("labels/0", "labels/1", "labels/2", "depth/0", "checksums") if k in g}


def _assert_same(a: Path, b: Path) -> None:
    x, y = _arrays(a), _arrays(b)
    assert x.keys() == y.keys() and len(x) == 5
    for k in x:  # raw bits: float16 depth (inf = sky) compared as integers
        xa, ya = (x[k].view(np.uint16), y[k].view(np.uint16)) if x[k].dtype == np.float16 else (x[k], y[k])
        assert np.array_equal(xa, ya), k


class _Recorder(RayCaster):
    """A caster that records the (position, directions) of every render_dirs call (the patch's casts)."""

    def __init__(self, scene):
        super().__init__(scene)
        self.calls: list[tuple[np.ndarray, np.ndarray]] = []

    def render_dirs(self, position_m, dirs_world, with_range=True):
        self.calls.append((np.asarray(position_m, float).copy(), np.asarray(dirs_world).reshape(-1, 3).copy()))
        return super().render_dirs(position_m, dirs_world, with_range)


@pytest.fixture(scope="module")
def court(tmp_path_factory):
    """(old model, old DB, new model (the glass quad made metal), DB built from scratch on it)."""
    d = tmp_path_factory.mktemp("patch")
    old = _court()
    new = _relabel(old, [0, 1], METAL)
    build_database(old, AREA, out=d / "old.zarr", **KW)
    build_database(new, AREA, out=d / "scratch.zarr", **KW)
    return old, d / "old.zarr", new, d / "scratch.zarr"


def _pixel_index(dirs: np.ndarray) -> np.ndarray:
    rows, cols = equirect_coords_from_dirs(dirs.astype(np.float64), H, W)
    return np.round(rows).astype(np.int64) * W + np.round(cols).astype(np.int64)


def test_patch_equals_a_full_rebuild_and_casts_only_the_windows(tmp_path, court):
    old, old_db, new, scratch = court
    db = tmp_path / "db.zarr"
    shutil.copytree(old_db, db)
    with _Recorder(new) as rc:
        rep = update_database(db, new, old_scene=old, caster=rc)
    _assert_same(db, scratch)  # every level, depth and the checksums, bit for bit
    assert verify_database(db).ok
    n = rep.n_positions
    a0, s0 = _arrays(old_db)["labels/0"].reshape(n, -1), _arrays(scratch)["labels/0"].reshape(n, -1)
    changed = (a0 != s0).any(1)
    assert 0 < changed.sum() < n and rep.n_affected == changed.sum()
    assert rep.n_rendered_whole == 0 and rep.n_patched == rep.n_rerendered >= rep.n_affected  # whole units of 2
    # the rays cast: exactly each patched position's windows, and every pixel that changes is among them
    pos = _positions(db)
    centres, radii = P.bins(new, [0, 1])
    assert len(rc.calls) == rep.n_patched and sum(len(dd) for _, dd in rc.calls) == rep.pixels_cast
    assert rep.pixels_cast < 0.1 * rep.n_patched * H * W and rep.pixels_cast_share == rep.pixels_cast / (n * H * W)
    for p, dd in rc.calls:
        i = int(np.flatnonzero((pos == p).all(1))[0])
        cast = np.zeros(H * W, bool)
        cast[_pixel_index(dd)] = True
        assert cast.sum() == len(dd)  # no pixel twice
        assert np.array_equal(cast, P.window_mask(p, centres, radii, H, W).reshape(-1))  # nothing outside the windows
        assert not ((a0[i] != s0[i]) & ~cast).any()  # the changed pixels (old DB vs rebuild) all lie in the windows
    rec = _meta(db)["updates"][-1]
    assert rec["positions_patched"] == rep.n_patched and rec["pixels_cast_share"] == rep.pixels_cast_share


def test_pixels_outside_the_windows_are_kept_and_window_pixels_recast(tmp_path, court):
    """A sentinel outside a position's windows survives the patch; garbage inside them is replaced
    by the new model's pixels (what makes patching idempotent)."""
    old, old_db, new, scratch = court
    import zarr

    db = tmp_path / "db.zarr"
    shutil.copytree(old_db, db)
    n = len(_positions(db))
    s0 = _arrays(scratch)["labels/0"].reshape(n, -1)
    i = int(np.flatnonzero((_arrays(old_db)["labels/0"].reshape(n, -1) != s0).any(1))[0])  # an affected position
    centres, radii = P.bins(new, [0, 1])
    m = P.window_mask(_positions(db)[i], centres, radii, H, W).reshape(-1)
    out_px, in_px = int(np.flatnonzero(~m)[0]), np.flatnonzero(m)
    g = zarr.open_group(store=str(db), mode="r+")
    lab, dep = np.asarray(g["labels/0"][i]).reshape(-1), np.asarray(g["depth/0"][i]).reshape(-1)
    lab[out_px], dep[out_px] = 77, np.float16(1234.0)
    lab[in_px], dep[in_px] = 99, np.float16(-1.0)
    g["labels/0"][i] = lab.reshape(H, W)
    g["depth/0"][i] = dep.reshape(H, W)
    update_database(db, new, old_scene=old)
    lab, dep = _arrays(db)["labels/0"][i].reshape(-1), _arrays(db)["depth/0"][i].reshape(-1)
    assert lab[out_px] == 77 and dep[out_px] == 1234.0  # kept: never cast
    want_d = _arrays(scratch)["depth/0"][i].reshape(-1)
    assert np.array_equal(lab[in_px], s0[i, in_px]) and np.array_equal(dep[in_px].view(np.uint16), want_d[in_px].view(np.uint16))
    assert verify_database(db).ok  # the checksums describe what is stored (the sentinel included)


def test_patching_a_unit_twice_changes_nothing(tmp_path, court):
    old, old_db, new, scratch = court
    db = tmp_path / "db.zarr"
    shutil.copytree(old_db, db)
    update_database(db, new, old_scene=old)

    meta = _meta(db)
    spec = _Spec.from_meta(meta)
    centres, radii = P.bins(new, [0, 1])
    with RayCaster(new) as rc:
        for u in range(spec.n_units):
            P.patch_unit(rc, _open_arrays(db, spec), spec, _positions(db), u, centres, radii)
    _assert_same(db, scratch)


def test_a_killed_update_resumes_to_the_rebuild_also_when_begun_by_an_older_semvps(tmp_path, court, monkeypatch):
    """Killed after half the units: resuming patches the rest; an update recorded without the
    windows' balls (begun by an older semvps) is finished by whole renders. Both equal the rebuild."""
    import zarr

    old, old_db, new, scratch = court
    real = follow.patch_units

    def die_half_way(caster, arrs, spec, positions, todo, centres, radii, n_workers, on_done):
        real(caster, arrs, spec, positions, todo[: len(todo) // 2], centres, radii, n_workers, on_done)
        raise KeyboardInterrupt

    for legacy in (False, True):
        db = tmp_path / f"db-{legacy}.zarr"
        shutil.copytree(old_db, db)
        monkeypatch.setattr(follow, "patch_units", die_half_way)
        with pytest.raises(KeyboardInterrupt):
            update_database(db, new, old_scene=old)
        monkeypatch.setattr(follow, "patch_units", real)
        if legacy:
            g = zarr.open_group(store=str(db), mode="r+")
            meta = _meta(db)
            meta["pending_update"] = {k: v for k, v in meta["pending_update"].items() if k != "patch_balls"}
            g.attrs.put({L.ATTRS_KEY: meta})
        rep = update_database(db, new)
        assert rep.resumed and 0 < rep.n_already_done and rep.n_rerendered > 0
        assert (rep.n_rendered_whole, rep.n_patched) == ((rep.n_rerendered, 0) if legacy else (0, rep.n_rerendered))
        _assert_same(db, scratch)
        assert verify_database(db).ok


def test_a_refinement_is_patched_to_the_rebuild(tmp_path, court):
    """The glass quad split into 0.5 m cells, half of them made metal (update-model --cell-edge-m):
    the windows of the cells and of the replaced faces, cast with the new model."""
    from semvps.update.split import refined_scene, split_faces

    old, old_db, _, _ = court
    which = np.zeros(old.n_faces, bool)
    which[[0, 1]] = True
    cells, parent = split_faces(old, 0.5, which)
    sub = np.flatnonzero(np.isin(parent, [0, 1]))
    ch = [Change(int(f), 0, "glass", "metal", 1.0, 0.0, [0], [], {}, 0, 0.0) for f in sub[::2]]
    new, _ = refined_scene(old, cells, parent, ch)
    assert face_changes(old, new).refined
    db = tmp_path / "db.zarr"
    shutil.copytree(old_db, db)
    rep = update_database(db, new, old_scene=old)
    build_database(new, AREA, out=tmp_path / "scratch.zarr", **KW)
    assert 0 < rep.n_affected < rep.n_positions and rep.pixels_cast_share < 0.1
    _assert_same(db, tmp_path / "scratch.zarr")
    assert verify_database(db).ok


def test_embree_gives_a_ray_the_same_bits_alone_in_a_subset_and_in_the_whole_batch():
    rng = np.random.default_rng(0)
    c = rng.uniform(-20, 20, (3000, 1, 3))
    tri = c + rng.normal(0, 1.5, (3000, 3, 3))
    sc = Scene(tri.reshape(-1, 3), np.arange(9000).reshape(-1, 3), rng.integers(1, 5, 3000))
    dirs = _pano_dirs(90, 180).reshape(-1, 3)
    with RayCaster(sc) as rc:
        for p in ([0.3, -0.2, 0.1], [5.0, 7.0, -3.0]):
            full = rc.cast(p, dirs)
            labs = rc.cast_labels(p, dirs)
            assert (full.prim >= 0).mean() > 0.5
            for idx in (rng.choice(len(dirs), 5000, replace=False), np.arange(0, len(dirs), 7), np.array([123])):
                part = rc.cast(p, dirs[idx])
                for a, b in ((part.prim, full.prim), (part.t, full.t), (part.u, full.u), (part.v, full.v)):
                    assert np.array_equal(a.view(np.int32), b[idx].view(np.int32))
                assert np.array_equal(rc.cast_labels(p, dirs[idx]), labs[idx])


def test_windows_hold_every_ray_that_meets_a_ball():
    """Independent truth: a pixel whose centre direction (float64) is within asin(r / d) of a ball's
    centre is in the window mask, at the poles, across the azimuth seam and inside a ball."""
    rng = np.random.default_rng(4)
    h, w = 90, 180
    d64 = equirect_dirs(h, w).reshape(-1, 3)
    centres = np.array([[10.0, 0.0, 1.0], [0.0, 0.5, 9.0], [-8.0, -0.1, 0.0], [0.2, 0.0, -6.0]])  # east, up, seam, down
    radii = np.array([2.0, 3.0, 1.0, 1.5])
    for p in [np.zeros(3), *rng.uniform(-3, 3, (20, 3))]:
        mask = P.window_mask(p, centres, radii, h, w).reshape(-1)
        v = centres - p
        dist = np.linalg.norm(v, axis=1)
        cos = d64 @ (v / dist[:, None]).T  # (pixels, balls)
        inside = (cos >= np.cos(np.arcsin(np.minimum(1.0, radii / dist)))).any(1)
        assert not (inside & ~mask).any()
        assert inside.sum() > 0 and mask.mean() < 0.6
    assert P.window_mask(centres[0] + 0.5, centres, radii, h, w).all()  # inside a ball: the whole panorama
    assert P.window_rects(np.zeros(3), centres[1:2], radii[1:2], h, w)[0, 3:].tolist() == [0, w]  # a pole: every azimuth
