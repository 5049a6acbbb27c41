"""The DB follows the model: after a label update, patch only the panorama pixels that may change.

A model update (``semvps update-model``, the service's ``POST /v1/model/updates``) keeps the
geometry and changes the class of some faces.  A stored panorama pixel is the class of the
first face its ray hits; with the geometry unchanged that face is the same in the old and
the new model, so a pixel can change only where its ray's first hit is a changed face.  Every
such ray lies in a *window* of the panorama: the pixels inside the visibility cone, from the
position, of the bounding ball of a 5 m bin of changed faces (:mod:`semvps.db.patch`).  So:

1. :func:`affected_positions` (the search) casts, per position, the pixels of its windows into
   the new model (a sparse probe first) and stops at the first ray that hits a changed face:
   a position none of whose window rays does is bit-identical under the new model (depth and
   coarse levels included: they follow from level 0) and is left as it is;
2. each affected position is *patched* (:func:`semvps.db.patch.patch_unit`): the pixels of
   all its windows are cast with the new model and overwrite the stored level 0 (labels, and
   ``depth/0`` when stored); every other pixel is kept; the coarse levels are recomputed from
   the patched level 0 (the build's ``downsample_pyramid``).  A position whose windows cover
   more than half of its panorama (:data:`semvps.db.patch.WHOLE_SHARE`) is rendered whole.

A ray gives the same bits cast alone as in a full panorama's batch (same float32 origin and
direction), so the patched DB equals a build from scratch on the new model, bit for bit, at a
cost of the windows' rays (~11 % of a render where ~5 % of the facades of a district change,
``bench/db_update.py``), not of whole panoramas.  The search no longer gives up when most
positions see a change (:data:`GIVE_UP_SHARE`, what the former whole re-render did): it costs
a few % of a build, and patching an unaffected position would cost its windows' rays, its
read and its rewrite for nothing.

:func:`face_changes` compares two scenes triangle by triangle (matched on their corners in
the model CRS to 0.1 mm, in any face order: a model written back by ``update-model`` is
grouped by class): a different class, or a different label-texture content, makes a face
changed.  Faces replaced by cells that tile them (``update-model --cell-edge-m``) are a
refinement: the cells count as changed, the positions are affected when their rays meet a
cell in the new model or a replaced face in the old one, and the windows patched are those
of the cells and of the replaced faces, cast with the new model; the grid is planned again
on the new model and must keep the DB's positions.  Any other geometry change is refused
(the grid of camera positions depends on the geometry: rebuild).

:func:`update_database` writes the update into the same DB, resumably: it first records
the update (``status: updating``, the target model's hash, the units to patch and the
windows' balls) in the metadata, then clears those units' checksums (verify and readers see
them as unfinished), patches them (data first, checksum last, as the build writes a unit),
and last writes the completion marker with the new model's hash and files, a new ``build_id``
(disk caches keyed by it do not serve old chunks) and the update appended to ``updates``.
Patching a unit again gives the same unit (the window pixels are cast from the new model
whatever is stored there, the others are untouched), so an update killed at any point and
run again with the same model finishes what is missing and gives the same DB.
"""

from __future__ import annotations

import hashlib
import threading
import time
import uuid
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np

from ..citymodel.scene import Scene
from ..render import RayCaster
from . import layout as L
from . import store as S
from .build import _open_arrays, _positions, _run_local, _Spec, _unit_size, incomplete_units
from .layout import DatabaseError
from .patch import GIVE_UP_SAMPLE, GIVE_UP_SHARE, UnitPatch, affected_positions, bins, patch_units

__all__ = ["FaceDiff", "DBUpdateReport", "STATUS_UPDATING", "GIVE_UP_SHARE", "GIVE_UP_SAMPLE", "face_changes", "faces_matching",
           "changed_triangles", "affected_positions", "update_database"]

STATUS_UPDATING = "updating"
_KEY_M = 1e-4  # corners matched on a 0.1 mm grid of the model CRS (what an OBJ written by semvps keeps)


@dataclass
class FaceDiff:
    """Which faces of ``new`` differ from ``old``: ``changed`` (indices into ``new``: another label,
    or added by a refinement), ``removed`` (indices into ``old``: faces a refinement replaced)."""

    changed: np.ndarray
    n_faces: int
    classes: dict  # "old->new": count
    removed: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def refined(self) -> bool:
        return bool(len(self.removed))

    def to_json(self) -> dict:
        return {"faces_changed": int(len(self.changed)), "faces": self.n_faces, "changes_by_class": dict(self.classes),
                "faces_replaced": int(len(self.removed))}


def _triangle_keys(scene: Scene) -> np.ndarray:
    """(F, 9) int64: each face's corners in the model CRS on the 0.1 mm grid, corners sorted."""
    c = np.round(scene.to_model(scene.triangles_m()) / _KEY_M).astype(np.int64)  # (F, 3, 3)
    order = np.lexsort((c[:, :, 2], c[:, :, 1], c[:, :, 0]), axis=1)
    return np.take_along_axis(c, order[:, :, None], axis=1).reshape(-1, 9)


def _texture_keys(scene: Scene) -> np.ndarray:
    """(F,) int64: a hash of each face's label texture content and UVs (0 = untextured)."""
    out = np.zeros(scene.n_faces, np.int64)
    if scene.face_uv is None or not scene.label_textures:
        return out
    th = [int.from_bytes(hashlib.sha256(np.ascontiguousarray(t).tobytes() + repr(t.shape).encode()).digest()[:7], "little")
          for t in scene.label_textures]
    tex = scene.face_texture
    for f in np.flatnonzero(tex >= 0).tolist():
        uv = np.round(scene.face_uv[f].astype(np.float64) * 1e6).astype(np.int64).tobytes()
        out[f] = th[tex[f]] ^ int.from_bytes(hashlib.sha256(uv).digest()[:7], "little") | 1
    return out


def _refinement(old: Scene, new: Scene, removed: np.ndarray, added: np.ndarray) -> None:
    """Raise unless the ``added`` faces of ``new`` tile the ``removed`` faces of ``old`` (same area,
    every added face lying on a removed one): a face split into cells, nothing moved."""
    a_r, a_a = float(old.face_areas_m2()[removed].sum()), float(new.face_areas_m2()[added].sum())
    if not len(removed) or not len(added) or abs(a_r - a_a) > 1e-6 * max(1.0, a_r):
        raise DatabaseError(f"the geometry changed ({len(removed)} triangles of {a_r:.1f} m² removed, {len(added)} of {a_a:.1f} m² "
                            "added): the DB follows label updates and faces split into cells only; rebuild it (semvps build --overwrite)")
    sub = Scene(old.vertices_m, old.faces[removed], old.face_class[removed], old.origin_m, old.crs, old.class_set)
    t = new.triangles_m()[added]
    c = t.mean(1)
    nrm = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    with RayCaster(sub) as rc:
        h = rc.cast(c + 0.01 * nrm, -nrm)
    off = int((~(h.t < 0.02)).sum())
    if off:
        raise DatabaseError(f"the geometry changed ({off} of {len(added)} new triangles lie on no removed face): the DB follows "
                            "label updates and faces split into cells only; rebuild it (semvps build --overwrite)")


def face_changes(old: Scene, new: Scene) -> FaceDiff:
    """The faces of ``new`` whose label differs from the same triangle's in ``old`` (module docstring).

    A refinement (faces of ``old`` replaced by cells that tile them, as ``update-model
    --cell-edge-m`` writes) is allowed: the cells count as changed, the replaced faces as
    ``removed``.  Any other geometry change raises :class:`DatabaseError`."""
    if old.class_set.names != new.class_set.names:
        raise DatabaseError(f"the old and new models are in different class sets ({old.class_set.name}, {new.class_set.name})")
    ko, kn = _triangle_keys(old), _triangle_keys(new)
    allk = np.concatenate([ko, kn])
    _, inv = np.unique(allk, axis=0, return_inverse=True)
    inv = np.asarray(inv).reshape(-1)
    io, inn = inv[:len(ko)], inv[len(ko):]
    # pair the i-th occurrence of a key in old with its i-th occurrence in new
    so, sn = np.argsort(io, kind="stable"), np.argsort(inn, kind="stable")
    rank_o = np.empty(len(io), np.int64)
    rank_n = np.empty(len(inn), np.int64)
    for arr, srt, rank in ((io, so, rank_o), (inn, sn, rank_n)):
        k = arr[srt]
        first = np.r_[0, np.flatnonzero(np.diff(k)) + 1]
        rank[srt] = np.arange(len(k)) - np.repeat(first, np.diff(np.r_[first, len(k)]))
    key_o = io * (len(allk) + 1) + rank_o
    key_n = inn * (len(allk) + 1) + rank_n
    common, ia, ib = np.intersect1d(key_o, key_n, return_indices=True)
    removed = np.setdiff1d(np.arange(old.n_faces), ia)
    added = np.setdiff1d(np.arange(new.n_faces), ib)
    if len(removed) or len(added):
        _refinement(old, new, removed, added)
    cls_o, tex_o = old.face_class[ia], _texture_keys(old)[ia]
    diff = (cls_o != new.face_class[ib]) | (tex_o != _texture_keys(new)[ib])
    changed = np.union1d(ib[diff], added)
    names = list(new.class_set.names) + ["void"]
    counts: dict[str, int] = {}
    for a, b in zip(cls_o[diff].tolist(), new.face_class[ib[diff]].tolist()):
        k = f"{names[min(a, len(names) - 1)]}->{names[min(b, len(names) - 1)]}"
        counts[k] = counts.get(k, 0) + 1
    if len(added):
        counts["cells"] = int(len(added))
    return FaceDiff(changed, new.n_faces, counts, removed)


def faces_matching(scene: Scene, triangles_model_m) -> np.ndarray:
    """Indices of ``scene``'s faces whose corners (model CRS, any order) are among ``triangles_model_m``
    ((K, 3, 3)); raises :class:`DatabaseError` naming how many triangles match no face."""
    t = np.asarray(triangles_model_m, dtype=np.float64).reshape(-1, 3, 3)
    if not len(t):
        return np.zeros(0, np.int64)
    c = np.round(t / _KEY_M).astype(np.int64)
    order = np.lexsort((c[:, :, 2], c[:, :, 1], c[:, :, 0]), axis=1)
    want = np.take_along_axis(c, order[:, :, None], axis=1).reshape(-1, 9)
    have = _triangle_keys(scene)
    allk = np.concatenate([have, want])
    _, inv = np.unique(allk, axis=0, return_inverse=True)
    inv = np.asarray(inv).reshape(-1)
    hk, wk = inv[:len(have)], inv[len(have):]
    hit = np.isin(hk, wk)
    missing = int((~np.isin(wk, hk)).sum())
    if missing:
        raise DatabaseError(f"{missing} of {len(want)} changed triangles are not faces of the new model: "
                            "is it the model the changes were written to?")
    return np.flatnonzero(hit)


def changed_triangles(doc: dict, where: str = "CHANGES.json") -> np.ndarray | None:
    """(K, 3, 3) the changed faces' corners (model CRS) of a CHANGES.json document (``update-model
    --report``, the service's ``POST /v1/model/updates``), or None when its changes do not carry
    ``triangle_model_m`` (then the old model is needed). Bad content: :class:`DatabaseError` naming ``where``."""
    ch = doc.get("changes") if isinstance(doc, dict) else None
    if not isinstance(ch, list):
        raise DatabaseError(f"{where}: no 'changes' list (is it the report of semvps update-model?)")
    if not ch:
        return np.zeros((0, 3, 3))
    if any(not isinstance(c, dict) or "triangle_model_m" not in c for c in ch):
        return None
    try:
        t = np.asarray([c["triangle_model_m"] for c in ch], dtype=np.float64)
    except (TypeError, ValueError):
        raise DatabaseError(f"{where}: changes[].triangle_model_m must be 3 corners of 3 numbers each") from None
    if t.shape[1:] != (3, 3) or not np.isfinite(t).all():
        raise DatabaseError(f"{where}: changes[].triangle_model_m must be 3 corners of 3 finite numbers, got shape {t.shape[1:]}")
    return t


@dataclass
class DBUpdateReport:
    path: str
    status: str
    n_positions: int
    faces_changed: int
    n_affected: int  # positions that see a changed face
    n_rerendered: int  # positions written this run (their whole units: window pixels patched, or rendered whole)
    n_already_done: int  # positions of affected units finished by an earlier, interrupted run
    rays_cast: int  # visibility rays of the search (a panorama is height x width)
    seconds: float
    seconds_search: float
    seconds_render: float  # the patch (and whole renders) of this run
    old_scene_sha256: str
    new_scene_sha256: str
    build_id: str
    resumed: bool
    noop: bool
    changes: dict = field(default_factory=dict)
    #: the search gave up and every position was re-rendered (an update begun by an older semvps);
    #: update_database no longer gives up (module docstring)
    rerender_all: bool = False
    n_patched: int = 0  # positions of this run whose window pixels were re-cast into the stored panorama
    n_rendered_whole: int = 0  # positions of this run rendered whole (windows over WHOLE_SHARE of the panorama)
    pixels_cast: int = 0  # rays cast by this run's patch (window pixels, whole panoramas)
    pixels_cast_share: float = 0.0  # pixels_cast over a full build's rays (n_positions x height x width)

    def to_json(self) -> dict:
        return asdict(self)


def _same_grid(out: S.Location, meta: dict, caster: RayCaster, positions: np.ndarray) -> None:
    """Raise unless planning the DB's grid on the new (refined) model keeps exactly its positions."""
    from .area import Area
    from .build import plan_grid

    g = meta["grid"]
    plan = plan_grid(caster, Area.from_json(g["area"]), g["spacing_m"], g["height_m"], g["wall_clearance_m"], g["backface_test"])
    if plan.positions_local.shape != positions.shape or not np.array_equal(plan.positions_local, positions):
        raise DatabaseError(f"on the new model the grid of {out} keeps {len(plan.positions_local)} positions, not the DB's "
                            f"{len(positions)} (or others): rebuild it (semvps build --overwrite)")


def _put_meta(out: S.Location, meta: dict) -> None:
    import zarr

    zarr.open_group(store=S.open_store(out, read_only=False), mode="r+").attrs.put({L.ATTRS_KEY: meta})


def update_database(db, new_scene: Scene, *, old_scene: Scene | None = None, changed_faces=None, model_files=None,
                    n_workers: int = 2, progress: Callable[[int, int], None] | None = None,
                    caster: RayCaster | None = None) -> DBUpdateReport:
    """Make the DB at ``db`` (path or URL) the one a build on ``new_scene`` gives, patching only the
    pixels of the positions that see a changed face (module docstring).

    The changed faces (indices into ``new_scene``) are ``changed_faces`` when given, else
    :func:`face_changes` of ``old_scene`` (the model the DB was rendered from; its hash is
    checked against the DB's).  ``model_files``: the new model's files, hashed into the
    metadata (``verify_database`` checks them).  A DB in the middle of an update to this
    same model resumes; one already rendered from ``new_scene`` is left as it is.
    """
    t0 = time.perf_counter()
    out = S.location(db)
    meta = S.read_root_attrs(out)
    if meta is None:
        raise DatabaseError(f"panorama DB {out} not found or not a semvps DB")
    new_sha = L.scene_sha256(new_scene)
    old_sha = str(meta.get("scene", {}).get("sha256", ""))
    status = meta.get("status")
    if L.class_set_json(new_scene.class_set)["names"] != meta["class_set"]["names"]:
        raise DatabaseError(f"the new model is in class set {new_scene.class_set.name} {list(new_scene.class_set.names)}, "
                            f"the DB {out} in {meta['class_set']['name']} {meta['class_set']['names']}: load it in the DB's")
    if (new_scene.crs or None) != (meta.get("crs") or None) or not np.allclose(new_scene.origin_m, meta["origin_m"], atol=1e-6):
        raise DatabaseError(f"the new model's CRS / origin ({new_scene.crs}, {new_scene.origin_m.tolist()}) are not the DB's "
                            f"({meta.get('crs')}, {meta['origin_m']}): it is not the same model's geometry")
    spec = _Spec.from_meta(meta)
    own = caster is None
    caster = RayCaster(new_scene) if own else caster
    try:
        resumed = False
        t_search = 0.0
        rays = 0
        pending = meta.get("pending_update")
        if status == STATUS_UPDATING:
            if not isinstance(pending, dict) or pending.get("scene_sha256") != new_sha:
                want = str((pending or {}).get("scene_sha256", "?"))[:12]
                raise DatabaseError(f"the DB {out} is being updated to another model (sha256 {want}…, this one {new_sha[:12]}…): "
                                    "finish that update first")
            resumed = True
        elif status != L.STATUS_COMPLETE:
            raise DatabaseError(f"the DB {out} is not complete (status {status!r}): finish its build first")
        elif old_sha == new_sha:
            n = spec.n_positions
            if progress:
                progress(n, n)
            return DBUpdateReport(str(out), L.STATUS_COMPLETE, n, 0, 0, 0, 0, 0, time.perf_counter() - t0, 0.0, 0.0,
                                  old_sha, new_sha, str(meta.get("build_id")), False, True, {})
        else:
            if changed_faces is None:
                if old_scene is None:
                    raise DatabaseError("give the model the DB was rendered from (old_scene / --old-model) or the changed "
                                        "faces (changed_faces / --changes)")
                if L.scene_sha256(old_scene) != old_sha:
                    raise DatabaseError(f"the old model (sha256 {L.scene_sha256(old_scene)[:12]}…) is not the one the DB "
                                        f"{out} was rendered from ({old_sha[:12]}…)")
                diff = face_changes(old_scene, new_scene)
            else:
                if new_scene.n_faces != int(meta["scene"]["n_faces"]):
                    raise DatabaseError(f"the new model has {new_scene.n_faces} triangles, the DB's {meta['scene']['n_faces']} "
                                        "(faces split into cells?): give the old model to compare the geometry with")
                ch = np.unique(np.asarray(changed_faces, dtype=np.int64).reshape(-1))
                if len(ch) and (ch.min() < 0 or ch.max() >= new_scene.n_faces):
                    raise DatabaseError(f"changed faces outside 0..{new_scene.n_faces - 1}")
                diff = FaceDiff(ch, new_scene.n_faces, {})
            ts = time.perf_counter()
            positions = _positions(out)
            if diff.refined:
                _same_grid(out, meta, caster, positions)
            hit, rays = affected_positions(caster, positions, diff.changed, spec.height_px, spec.width_px, n_workers=n_workers)
            centres, radii = bins(new_scene, diff.changed)
            if diff.refined:  # rays that met a replaced face in the old model (its cells tile it: belt and braces)
                rest = np.flatnonzero(~hit)
                with RayCaster(old_scene) as oc:
                    hit_o, rays_o = affected_positions(oc, positions[rest], diff.removed, spec.height_px, spec.width_px,
                                                       n_workers=n_workers)
                hit[rest[hit_o]] = True
                rays += rays_o
                co, ro = bins(old_scene, diff.removed)  # the replaced faces' windows are patched too
                centres, radii = np.concatenate([centres, co]), np.concatenate([radii, ro])
            t_search = time.perf_counter() - ts
            units = np.unique(np.flatnonzero(hit) // spec.chunk).astype(np.int64)
            pending = {"scene_sha256": new_sha, "from_scene_sha256": old_sha, "build_id": uuid.uuid4().hex,
                       "started_utc": L.utc_now(), "units": units.tolist(), "cleared": False,
                       "n_affected": int(hit.sum()), "rays_cast": int(rays), "seconds_search": round(t_search, 3),
                       "patch_balls": np.column_stack([centres, radii]).tolist(),  # the windows' balls (m, local frame)
                       "changes": diff.to_json(), "model_files": L.model_file_records(model_files),
                       "scene": {"name": new_scene.name, "sha256": new_sha, "n_faces": int(new_scene.n_faces)}}
            meta = dict(meta, status=STATUS_UPDATING, pending_update=pending)
            _put_meta(out, meta)
        units = np.asarray(pending["units"], dtype=np.int64)
        arrs = _open_arrays(out, spec)
        if not pending.get("cleared"):
            cs = arrs["checksums"]
            for u in units.tolist():
                s, e = u * spec.chunk, min(spec.n_positions, (u + 1) * spec.chunk)
                cs[s:e] = np.full((e - s, len(spec.columns)), L.CHECKSUM_FILL, np.int64)
            pending = dict(pending, cleared=True)
            meta = dict(meta, pending_update=pending)
            _put_meta(out, meta)
        if out.is_local:
            L.remove_partials(out.local_path)
        todo = incomplete_units(arrs["checksums"], spec)
        if len(set(todo.tolist()) - set(units.tolist())):
            raise DatabaseError(f"the DB {out} has unfinished chunks outside the update ({len(todo)}): finish its build first")
        n_todo = int(sum(_unit_size(spec, int(u)) for u in todo))
        n_units_pos = int(sum(_unit_size(spec, int(u)) for u in units))
        state = {"done": n_units_pos - n_todo}
        lock = threading.Lock()

        def on_done(k: int) -> None:
            with lock:
                state["done"] += k
                d = state["done"]
            if progress:
                progress(d, n_units_pos)

        if progress:
            progress(state["done"], n_units_pos)
        tr = time.perf_counter()
        done = UnitPatch()
        balls = pending.get("patch_balls")
        if len(todo) and balls is None:  # an update begun by an older semvps: whole units, as it would have
            _run_local(caster, arrs, spec, _positions(out), todo, int(n_workers), on_done)
            done = UnitPatch(n_todo, 0, n_todo, n_todo * spec.height_px * spec.width_px)
        elif len(todo):
            b = np.asarray(balls, dtype=np.float64).reshape(-1, 4)
            done = patch_units(caster, arrs, spec, _positions(out), todo, b[:, :3], b[:, 3], int(n_workers), on_done)
        t_render = time.perf_counter() - tr
        left = incomplete_units(arrs["checksums"], spec)
        if len(left):
            raise DatabaseError(f"the update of {out} ended with {len(left)} chunks unfinished; run it again to resume")
        share = done.pixels_cast / max(1, spec.n_positions * spec.height_px * spec.width_px)
        record = {"from_scene_sha256": pending["from_scene_sha256"], "to_scene_sha256": new_sha,
                  "started_utc": pending["started_utc"], "completed_utc": L.utc_now(), "positions": spec.n_positions,
                  "positions_affected": pending["n_affected"], "units_rerendered": len(units), "changes": pending["changes"],
                  "rays_cast": pending["rays_cast"], "seconds_search": pending["seconds_search"],
                  "rerender_all": bool(pending.get("rerender_all", False)),
                  "positions_patched": done.n_patched, "positions_rendered_whole": done.n_whole, "pixels_cast": done.pixels_cast,
                  "pixels_cast_share": share, "previous_build_id": meta.get("build_id")}
        fp = dict(meta.get("fingerprint", {}), scene_sha256=new_sha)
        nbytes = S.total_bytes(out)
        final = {k: v for k, v in meta.items() if k != "pending_update"}
        final.update(status=L.STATUS_COMPLETE, build_id=pending["build_id"], fingerprint=fp, scene=pending["scene"],
                     model_files=pending["model_files"], updates=list(meta.get("updates") or []) + [record],
                     updated_utc=record["completed_utc"], bytes_on_disk=nbytes,
                     bytes_per_position=nbytes / max(1, spec.n_positions))
        _put_meta(out, final)  # the completion marker, last
        return DBUpdateReport(str(out), L.STATUS_COMPLETE, spec.n_positions, int(pending["changes"]["faces_changed"]),
                              int(pending["n_affected"]), n_todo, n_units_pos - n_todo, int(pending["rays_cast"]),
                              time.perf_counter() - t0, float(pending["seconds_search"]), t_render,
                              pending["from_scene_sha256"], new_sha, pending["build_id"], resumed, False, pending["changes"],
                              bool(pending.get("rerender_all", False)), done.n_patched, done.n_whole, done.pixels_cast, share)
    finally:
        if own:
            caster.close()
