"""``EvidenceAccumulator``: the model update fed one localized view at a time (issue 15).

The one code path of :func:`semvps.update.update_model` (a batch of frames) and of the
service's learning option (its own traffic, :mod:`semvps.service.learning`):

    acc = EvidenceAccumulator(localizer)          # or a RayCaster of the scene
    acc.add(labels, intrinsics, result, name="q1")  # -> the view's record: used / skipped and why
    acc.summary()                                 # views used / skipped, faces seen, changes if decided now
    acc.changes()                                 # list[Change] under the decision rule
    acc.write("updated.obj", "CHANGES.json")      # decide, write the model and the report (atomically)

A view whose localization is not ``ok`` (low confidence, failed) contributes nothing (the
weight of :func:`.evidence.view_weight`), nor does one that disagrees with the model after
alignment; :meth:`record_skip` records a view that could not be localized at all.

The decision is that of :func:`.decide.decide` (the same posterior, the same thresholds, the
same order of float sums: the same changes for the same views), computed from running sums
instead of the stored views, so memory is bounded whatever the traffic:

* per surface (G, the pooled surfaces of :func:`.decide.surface_groups`, or the faces) and
  class (C): the posterior votes and the count of agreeing views, O(G x C); per face the
  votes of the partial-change test, O(F x C); per surface pixels and occluded pixels, O(G);
* per (surface, class) at most ``rule.min_views`` independent view positions (the greedy
  count of the rule stops mattering once it reaches ``min_views``);
* per surface the ids of at most ``max_view_ids`` voting views (the ``views`` /
  ``views_against`` lists of a change; their counts stay exact), None = all;
* with ``running_votes=False`` none of these sums but the views per face (the decision then
  runs on the kept views: :func:`.split.decide_regions` for cells, whose regions are found at
  decision time; :meth:`changes` is empty): O(F) for a split scene of millions of cells;
* the last ``max_records`` per-view records (None = all) and, with ``keep_views``, every
  :class:`.evidence.ViewEvidence` (the batch call keeps them for its plots and tests), or the
  last ``max_views`` of them (the service's cell learning: a region of cells is decided on
  each view's votes pooled over the region, which running sums cannot give;
  :meth:`kept` is a consistent copy of them and their clients' keys).

Copies count once (traffic a client can repeat at will): a view may carry the (hashed) key of
its client and a content hash of its labels; a view whose content hash was seen (the last
``max_hashes``), or whose pose is within ``dup_distance_m`` and ``dup_angle_deg`` (yaw, pitch
and roll) of an earlier view of the same key (its last ``max_poses_per_key``), is recorded
as a duplicate and contributes nothing.  With ``min_keys`` > 1 a surface changes only when
views of at least that many keys agree on the new class (one client cannot decide a change
alone); the default 1 keeps the batch rule of :func:`.decide.decide`.

Thread-safe: :meth:`add` casts the view's rays outside the lock (the caster is shared
read-only) and folds its votes in under it.  Concurrent adds give the same votes as
sequential ones up to the order of float additions.
"""

from __future__ import annotations

import hashlib
import threading
import time
from collections import Counter, OrderedDict, deque
from pathlib import Path

import numpy as np

from ..errors import SemvpsError
from ..io import atomic_write_json
from .decide import Change, DecisionRule, _view_shares, surface_groups
from .evidence import Evidence, EvidenceParams, ViewEvidence, view_evidence, view_weight

__all__ = ["EvidenceAccumulator", "is_cityjson", "content_hash"]

DEFAULT_MAX_RECORDS = 1000
DEFAULT_MAX_VIEW_IDS = 32
#: Near-identical views of one key: within this distance and these angles count once.
DUP_DISTANCE_M = 0.2
DUP_ANGLE_DEG = 0.5
DEFAULT_MAX_HASHES = 100_000
DEFAULT_MAX_POSES_PER_KEY = 256
DEFAULT_MAX_KEYS = 10_000


def content_hash(labels: np.ndarray) -> str:
    """A content hash of a label image: SHA-256 of its shape, dtype and bytes (hex, 32 characters)."""
    a = np.ascontiguousarray(labels)
    h = hashlib.sha256(f"{a.shape}|{a.dtype.str}|".encode())
    h.update(a.tobytes())
    return h.hexdigest()[:32]


def is_cityjson(path: str | Path | None) -> bool:
    """Whether ``path`` is a CityJSON document (suffix .json / .cityjson and the type in its head)."""
    if path is None:
        return False
    path = Path(path)
    if path.suffix.lower() not in (".json", ".cityjson") or not path.is_file():
        return False
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096).decode("utf-8", "ignore")
    except OSError:
        return False
    return '"CityJSON"' in head


def _reason_key(reason: str) -> str:
    """A skip reason without its particulars (for counting): up to the first ' (' or ':'."""
    for sep in (" (", ":"):
        i = reason.find(sep)
        if i > 0:
            reason = reason[:i]
    return reason.strip()


class EvidenceAccumulator:
    """Evidence from localized views, folded into bounded running sums (see the module docstring)."""

    def __init__(self, source, params: EvidenceParams = EvidenceParams(), rule: DecisionRule = DecisionRule(), *,
                 model_path: str | Path | None = None, max_records: int | None = DEFAULT_MAX_RECORDS,
                 max_view_ids: int | None = DEFAULT_MAX_VIEW_IDS, keep_views: bool = False,
                 max_views: int | None = None, running_votes: bool = True, min_keys: int = 1,
                 dup_distance_m: float = DUP_DISTANCE_M, dup_angle_deg: float = DUP_ANGLE_DEG,
                 max_hashes: int = DEFAULT_MAX_HASHES, max_poses_per_key: int = DEFAULT_MAX_POSES_PER_KEY,
                 max_keys: int = DEFAULT_MAX_KEYS):
        caster = getattr(source, "caster", source)
        if not hasattr(caster, "cast") or not hasattr(caster, "scene"):
            raise TypeError(f"EvidenceAccumulator needs a Localizer or a RayCaster, got {type(source).__name__}")
        for name, v in (("max_records", max_records), ("max_view_ids", max_view_ids), ("max_views", max_views)):
            if v is not None and int(v) < 1:
                raise ValueError(f"EvidenceAccumulator: {name} must be >= 1 or None, got {v}")
        self.params, self.rule = params, rule
        self.model_path = None if model_path is None else Path(model_path)
        self.max_records = None if max_records is None else int(max_records)
        self.max_view_ids = None if max_view_ids is None else int(max_view_ids)
        self.keep_views = bool(keep_views)
        self.max_views = None if max_views is None else int(max_views)
        if int(min_keys) < 1 or min(int(max_hashes), int(max_poses_per_key), int(max_keys)) < 1:
            raise ValueError("EvidenceAccumulator: min_keys, max_hashes, max_poses_per_key and max_keys must be >= 1")
        if not (dup_distance_m >= 0 and dup_angle_deg >= 0):
            raise ValueError("EvidenceAccumulator: dup_distance_m and dup_angle_deg must be >= 0")
        self.min_keys = int(min_keys)
        self.dup_distance_m, self.dup_angle_deg = float(dup_distance_m), float(dup_angle_deg)
        self.max_hashes, self.max_poses_per_key, self.max_keys = int(max_hashes), int(max_poses_per_key), int(max_keys)
        self.evidence = Evidence(caster, params)
        self.scene = sc = caster.scene
        F, C = sc.n_faces, self.evidence.n_classes
        self.running_votes = bool(running_votes)
        if not self.running_votes and not self.keep_views:
            raise ValueError("EvidenceAccumulator: running_votes=False decides on the kept views: needs keep_views")
        self._ids = (surface_groups(sc) if rule.pool_surfaces else np.arange(F)) if self.running_votes else np.zeros(0, np.int64)
        self._G = G = int(self._ids.max()) + 1 if len(self._ids) else 0
        self._allowed = self.evidence.allowed() if self.running_votes else np.zeros((0, C), bool)
        first = np.zeros(G, np.int64)
        if G:
            first[self._ids[::-1]] = np.arange(F)[::-1]  # a face of each surface (one class and allowed set within it)
        self._group_class = sc.face_class.astype(np.int64)[first]
        alpha = np.where(self._allowed[first], rule.pseudo_count, 0.0)
        own = self._group_class < C
        alpha[np.flatnonzero(own), self._group_class[own]] += rule.prior_strength
        self._alpha0 = alpha
        order = np.argsort(self._ids, kind="stable")
        self._faces_by_group = np.split(order, np.searchsorted(self._ids[order], np.arange(1, G)))
        self._lock = threading.Lock()
        self.reset()

    # -- state ----------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget every view (sums, records, kept views); the scene and the rules stay."""
        F, C, G = self.scene.n_faces, self.evidence.n_classes, self._G
        with self._lock:
            self._votes = np.zeros((G, C))
            self._agree = np.zeros((G, C), np.int64)
            self._pixels = np.zeros(G)
            self._occluded = np.zeros(G)
            self._face_votes = np.zeros((F, C)) if self.rule.pool_surfaces and self.running_votes else None
            self._face_views = np.zeros(F, np.int32)  # views with a weighted vote on the face
            self._voters: dict[int, list[tuple[int, int]]] = {}  # surface -> [(view index, class bitmask of its majority)]
            self._positions: dict[tuple[int, int], list[np.ndarray]] = {}  # (surface, class) -> independent positions
            self._keys: dict[tuple[int, int], set] = {}  # (surface, class) -> keys of agreeing views (at most min_keys)
            self._hashes: OrderedDict[str, int] = OrderedDict()  # content hash -> view index (the last max_hashes)
            self._poses: OrderedDict[str, deque] = OrderedDict()  # key -> (view index, x, y, z, yaw, pitch, roll)
            self._records: deque = deque(maxlen=self.max_records)
            self._skips: Counter = Counter()
            self.evidence.views = []
            self._view_keys: dict[int, str | None] = {}  # kept view index -> its client's key
            self.views_forgotten = 0  # kept views dropped beyond max_views (oldest first)
            self.n_views = self.n_used = 0
            self._next_index = 0
            self.evidence_s = 0.0

    def _index(self, index: int | None) -> int:
        with self._lock:
            if index is None:
                index = self._next_index
            self._next_index = max(self._next_index, int(index) + 1)
            return int(index)

    def _keep(self, rec: dict) -> None:  # under the lock
        self.n_views += 1
        if rec["used"]:
            self.n_used += 1
        else:
            self._skips[_reason_key(rec["reason"])] += 1
        self._records.append(rec)

    def record_skip(self, reason: str, *, name: str = "", index: int | None = None) -> dict:
        """Record a view that never reached the evidence (unreadable, not localized) and why."""
        rec = {"index": self._index(index), "image": name, "used": False, "reason": str(reason)}
        with self._lock:
            self._keep(rec)
        return rec

    def _duplicate(self, rec: dict, key: str | None, chash: str | None, pose) -> str | None:  # under the lock
        """Why the view is a copy of an earlier one (see the module docstring), else None; registers it."""
        if chash is not None:
            first = self._hashes.get(chash)
            if first is not None:
                self._hashes.move_to_end(chash)
                return f"duplicate view: the same image as view {first}"
            self._hashes[chash] = rec["index"]
            while len(self._hashes) > self.max_hashes:
                self._hashes.popitem(last=False)
        if key is None or pose is None:
            return None
        p = np.array([*map(float, pose.position_m), float(pose.yaw_deg), float(pose.pitch_deg), float(pose.roll_deg)])
        mine = self._poses.get(key)
        if mine is not None:
            self._poses.move_to_end(key)
            for q in mine:
                da = np.abs((p[3:] - q[4:] + 180.0) % 360.0 - 180.0)
                if float(np.linalg.norm(p[:3] - q[1:4])) <= self.dup_distance_m and float(da.max()) <= self.dup_angle_deg:
                    return (f"near-identical view: within {self.dup_distance_m:g} m and {self.dup_angle_deg:g}° of view "
                            f"{int(q[0])} of the same key")
        else:
            mine = self._poses[key] = deque(maxlen=self.max_poses_per_key)
            while len(self._poses) > self.max_keys:
                self._poses.popitem(last=False)
        mine.append(np.concatenate([[rec["index"]], p]))
        return None

    def add(self, labels: np.ndarray, intrinsics, result, *, name: str = "", index: int | None = None,
            key: str | None = None, content_hash: str | None = None) -> dict:
        """Cast one localized view (``result``: a :class:`semvps.localize.LocalizationResult`
        or anything with ``pose``, ``status``, ``reason``, ``uncertainty``) and fold its votes
        in; returns its record: ``index``, ``image`` (the name), ``key`` and ``content_hash``
        (as given: the client's hashed key, the labels' hash), ``used``, ``reason`` (why it
        was skipped), ``localization``, ``evidence``, ``weight``.  A copy of an earlier view
        (module docstring) is recorded, not cast."""
        rec = {"index": self._index(index), "image": name, "key": key, "content_hash": content_hash, "used": False,
               "reason": ""}
        unc = getattr(result, "uncertainty", None)
        # the view is weighed by the posterior's spread (what the status reads; what the studies
        # were measured with): the basin's 68 % radius says how precise the pose is if its basin is
        # the right one, the spread how sure the match is of that basin; the record's
        # ``horizontal_accuracy_m`` is the value weighed (a replay weighs it the same)
        spread = getattr(unc, "spread_m", None) if unc is not None else None
        acc = (spread if spread is not None else unc.horizontal_accuracy_m) if unc is not None else None
        pose = result.pose
        rec["localization"] = {"status": result.status, "reason": result.reason, "horizontal_accuracy_m": acc,
                               "position_local_m": [float(v) for v in pose.position_m], "yaw_deg": pose.yaw_deg,
                               "pitch_deg": pose.pitch_deg, "roll_deg": pose.roll_deg}
        w = view_weight(result.status, acc, self.params)
        if w <= 0:
            rec["reason"] = f"localization {result.status}" + (f" ({result.reason})" if result.reason else "") + ": contributes nothing"
            with self._lock:
                self._keep(rec)
            return rec
        with self._lock:
            dup = self._duplicate(rec, key, content_hash, pose)
            if dup is not None:
                rec["reason"] = dup
                self._keep(rec)
                return rec
        t0 = time.perf_counter()
        v: ViewEvidence = view_evidence(self.evidence, labels, intrinsics, pose, w, index=rec["index"], name=name)
        fold = self._shares(v) if self.running_votes and v.weight > 0 and len(v.faces) else None
        dt = time.perf_counter() - t0
        rec["evidence"] = v.to_json()
        if v.weight <= 0:
            rec["reason"] = v.reason
        else:
            rec["used"] = True
            rec["weight"] = v.weight
        with self._lock:
            self.evidence_s += dt
            if fold is not None:
                self._fold(v, *fold, key=key)
            if v.weight > 0 and len(v.faces):
                self._face_views[v.faces] += (v.counts.sum(1) > 0)
            if rec["used"] and self.keep_views:
                self._keep_view(v, key)
            self._keep(rec)
        return rec

    def _keep_view(self, v: ViewEvidence, key: str | None) -> None:  # under the lock
        views = self.evidence.views
        views.append(v)
        self._view_keys[v.index] = key
        extra = 0 if self.max_views is None else len(views) - self.max_views
        if extra > 0:
            for old in views[:extra]:
                self._view_keys.pop(old.index, None)
            del views[:extra]
            self.views_forgotten += extra

    def _shares(self, v: ViewEvidence):
        u, s, w, pix, occ = _view_shares(v, self._allowed, self._ids, self._G, self.rule)
        face = _view_shares(v, self._allowed, np.arange(self.scene.n_faces), self.scene.n_faces, self.rule)[:3] \
            if self.rule.pool_surfaces else None
        return u, s, w, pix, occ, face

    def _fold(self, v: ViewEvidence, u, s, w, pix, occ, face, key: str | None = None) -> None:  # under the lock
        r = self.rule
        self._votes[u] += w[:, None] * s
        maj = (s >= r.min_view_share) & (w[:, None] > 0)
        self._agree[u] += maj
        self._pixels[u] += pix
        self._occluded[u] += occ
        if face is not None:
            fu, fs, fw = face
            self._face_votes[fu] += fw[:, None] * fs
        xy = np.asarray(v.pose.position_m[:2], dtype=float)
        cap = self.max_view_ids
        for i in np.flatnonzero(w > 0).tolist():
            g = int(u[i])
            lst = self._voters.setdefault(g, [])
            mask = 0
            for c in np.flatnonzero(maj[i]).tolist():
                mask |= 1 << c
                kept = self._positions.setdefault((g, c), [])
                if len(kept) < r.min_views and all(np.hypot(*(xy - k)) >= r.min_separation_m for k in kept):
                    kept.append(xy)
                if self.min_keys > 1:
                    ks = self._keys.setdefault((g, c), set())
                    if len(ks) < self.min_keys:
                        ks.add(key)
            if cap is None or len(lst) < cap:
                lst.append((v.index, mask))

    # -- reading ----------------------------------------------------------------------------
    def records(self) -> list[dict]:
        """The kept per-view records, oldest first (the last ``max_records``)."""
        with self._lock:
            return list(self._records)

    def kept(self) -> tuple[Evidence, dict[int, str | None], dict]:
        """(a copy of :attr:`evidence` holding the views kept now (``keep_views``), safe to decide on
        while views arrive; their clients' keys: view index -> the key given to :meth:`add`; the
        :meth:`summary` of that state without changes), one consistent state."""
        import copy

        with self._lock:
            ev = copy.copy(self.evidence)
            ev.views = list(self.evidence.views)
            return ev, dict(self._view_keys), self._summary([])

    def memory_bytes(self) -> dict:
        """Bytes of the running sums (O(surfaces x classes)) and of the kept views' arrays."""
        with self._lock:
            sums = [self._votes, self._agree, self._pixels, self._occluded, self._face_views, self._face_votes]
            views = list(self.evidence.views)
        return {"running_sums": int(sum(a.nbytes for a in sums if a is not None)),
                "kept_views": int(sum(a.nbytes for v in views for a in (v.faces, v.counts, v.pixels, v.occluded, v.raw)
                                      if a is not None))}

    def _changes(self) -> list[Change]:  # under the lock: decide.decide on the running sums
        sc, r = self.scene, self.rule
        names = sc.class_set.names
        C, G = self.evidence.n_classes, self._G
        if not G:
            return []
        alpha = self._alpha0 + self._votes
        total = alpha.sum(1)
        best = alpha.argmax(1)
        gc = self._group_class
        share = alpha[np.arange(G), best] / np.maximum(total, 1e-12)
        cand = np.flatnonzero((best != gc) & (share >= r.min_share) & (self._agree[np.arange(G), best] >= r.min_views) & (gc < C))
        out = []
        for g in cand.tolist():
            new, old = int(best[g]), int(gc[g])
            if len(self._positions.get((g, new), ())) < r.min_views:
                continue
            if self.min_keys > 1 and len(self._keys.get((g, new), ())) < self.min_keys:
                continue  # one client's views alone do not decide a change
            voters = self._voters.get(g, [])
            views = sorted(i for i, m in voters if m >> new & 1)
            against = sorted(i for i, m in voters if not m >> new & 1)
            votes = {names[c]: float(self._votes[g, c]) for c in range(C)}
            for f in self._faces_by_group[g].tolist():
                if self._face_votes is not None and self._face_votes[f, old] > self._face_votes[f, new]:
                    continue  # this face's own views say it kept its label
                out.append(Change(face=f, object=int(sc.face_object[f]), old_class=names[old], new_class=names[new],
                                  share=float(share[g]), old_share=float(alpha[g, old] / total[g]), views=list(views),
                                  views_against=list(against), votes=dict(votes), pixels=int(self._pixels[g]),
                                  occluded=float(self._occluded[g]), surface_group=int(g)))
        return out

    def changes(self) -> list[Change]:
        """The faces whose label would change if decided now (:func:`.decide.decide`'s rule)."""
        with self._lock:
            return self._changes()

    def votes(self) -> np.ndarray:
        """(G, C) copy of the vote sums ``sum_v w_v s_v,c`` per surface (:func:`.decide.surface_groups`
        with ``rule.pool_surfaces``, else per face) and class (the decision's evidence, prior excluded)."""
        with self._lock:
            return self._votes.copy()

    def seen_faces(self, min_views: int = 1) -> np.ndarray:
        """Faces that received a weighted vote from at least ``min_views`` used views."""
        with self._lock:
            return np.flatnonzero(self._face_views >= max(1, int(min_views)))

    @staticmethod
    def change_counts(changes: list[Change]) -> dict:
        by_pair: dict[str, int] = {}
        for c in changes:
            k = f"{c.old_class}->{c.new_class}"
            by_pair[k] = by_pair.get(k, 0) + 1
        return {"faces_changed": len(changes), "objects_changed": len({c.object for c in changes}), "changes_by_class": by_pair}

    def _summary(self, changes: list[Change]) -> dict:  # under the lock
        return {"views": self.n_views, "views_used": self.n_used, "views_skipped": self.n_views - self.n_used,
                "skip_reasons": dict(self._skips), "faces": int(self.scene.n_faces),
                "faces_seen": int(np.count_nonzero(self._face_views)),
                "faces_seen_2_views": int(np.count_nonzero(self._face_views >= 2)),
                "records_kept": len(self._records), **self.change_counts(changes)}

    def summary(self) -> dict:
        """Views used / skipped (and the skip reasons), faces seen, the changes a decision now would make."""
        with self._lock:
            return self._summary(self._changes())

    def snapshot(self) -> tuple[dict, list[Change]]:
        """(:meth:`summary`, :meth:`changes`) from one consistent state."""
        with self._lock:
            changes = self._changes()
            return self._summary(changes), changes

    @staticmethod
    def top_changes(changes: list, n: int = 5) -> list[dict]:
        """The ``n`` changed surfaces with the highest posterior share (faces pooled per surface);
        ``changes``: :class:`Change` objects or their JSON."""
        by_g: dict[int, dict] = {}
        for c in changes:
            c = c.to_json() if isinstance(c, Change) else c
            d = by_g.get(c["surface_group"])
            if d is None:
                by_g[c["surface_group"]] = {"surface_group": c["surface_group"], "object": c["object"],
                                            "old_class": c["old_class"], "new_class": c["new_class"], "faces": 1,
                                            "share": c["share"], "views": len(c["views"]),
                                            "views_against": len(c["views_against"]), "pixels": c["pixels"]}
            else:
                d["faces"] += 1
        return sorted(by_g.values(), key=lambda d: (-d["share"], -d["faces"], d["surface_group"]))[:n]

    def report(self, changes: list[Change], outputs: dict | None = None) -> dict:
        """A CHANGES.json-like document for ``changes`` (model, rules, summary, changes, kept records)."""
        sc = self.scene
        with self._lock:
            summary = self._summary(changes)
            records = list(self._records)
        return {"model": sc.name, "crs": sc.crs, "classes": list(sc.class_set.names), "decision_rule": self.rule.to_json(),
                "evidence_params": self.params.to_json(), "summary": summary, "changes": [c.to_json() for c in changes],
                "views": records, "outputs": dict(outputs or {})}

    def write(self, out_path: str | Path, report_path: str | Path | None = None) -> dict:
        """Decide now and write the updated model to ``out_path`` (atomically): ``.obj`` (+ .mtl)
        for any model, ``.json`` (CityJSON) when ``model_path`` is the CityJSON the scene was
        loaded from; ``report_path`` (optional) gets the returned CHANGES-like JSON.  Raises
        :class:`SemvpsError` when no view was used yet or the output kind does not fit."""
        from .write import updated_scene, write_cityjson, write_obj

        out_path = Path(out_path)
        kind = out_path.suffix.lower()
        if kind not in (".obj", ".json"):
            raise SemvpsError(f"{out_path}: write .obj (OBJ + MTL) or .json (CityJSON), got {out_path.suffix or 'no suffix'!r}")
        if kind == ".json" and not is_cityjson(self.model_path):
            raise SemvpsError(f"{out_path}: CityJSON output needs the CityJSON model the scene was loaded from "
                              f"(model_path {str(self.model_path) if self.model_path else 'not given'}); write .obj instead")
        with self._lock:
            if not self.n_used:
                raise SemvpsError(f"no view has been used yet ({self.n_views} received, all skipped): nothing to write")
            changes = self._changes()
        outputs: dict = {}
        if kind == ".obj":
            outputs["model"] = str(write_obj(updated_scene(self.scene, changes), out_path))
            outputs["mtl"] = str(out_path.with_suffix(".mtl"))
        else:
            outputs["cityjson"] = write_cityjson(self.model_path, self.scene, changes, out_path)
            outputs["model"] = str(out_path)
        if report_path is not None:
            outputs["report"] = str(report_path)
        doc = self.report(changes, outputs)
        if report_path is not None:
            atomic_write_json(report_path, doc)
        return doc
