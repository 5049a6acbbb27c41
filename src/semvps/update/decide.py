"""The decision rule: when does a surface's label change, and on what evidence.

Per surface (``pool_surfaces``, the default: the faces of one object, one current class and
one plane, :func:`surface_groups`; else per face) ``f`` with current class ``c0`` and the classes ``A`` it may take (the surface
classes and ``c0``), each view ``v`` that voted on it gives its class shares
``s_v = n_v / sum(n_v)`` (``n_v``: its weighted pixel votes on ``f`` over ``A``) with the
weight ``w_v = view weight x min(1, sum(n_v) / saturation_px)``: a view is one vote however
many pixels it has, and a face seen by a few pixels counts less.  The face's class shares
``theta`` get a Dirichlet prior with the current label as its mode,

    alpha_k = pseudo_count + prior_strength * [k == c0],

and the posterior ``alpha'_k = alpha_k + sum_v w_v s_v,k``.  The label changes to
``k* = argmax alpha'`` (``k* != c0``) only when

* the posterior mean share ``alpha'_k* / sum(alpha')`` >= ``min_share``, and
* at least ``min_views`` independent views (positions at least ``min_separation_m`` apart)
  each give ``k*`` a share >= ``min_view_share``.

With the defaults (prior worth one full view on ``c0``, pseudo-count 0.1, ``min_share``
0.5, 2 views): one view never changes a label; two agreeing views of weight >= ~0.75 with
no disagreeing one do (the new class then holds the majority of the posterior mass); each
disagreeing view needs about one more agreeing one.  A face of a changed surface whose own
(pooled over views) votes favour ``c0`` over ``k*`` keeps ``c0``.  Every change records its
evidence: the surface's views for and against, its votes per class, pixels, occluded pixels.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .evidence import Evidence

__all__ = ["DecisionRule", "Change", "decide"]


@dataclass(frozen=True)
class DecisionRule:
    prior_strength: float = 1.0
    pseudo_count: float = 0.1
    min_share: float = 0.5
    min_views: int = 2
    min_view_share: float = 0.5
    saturation_px: float = 20.0
    min_separation_m: float = 1.0
    pool_surfaces: bool = True  # decide per surface (object, class, plane), not per triangle

    def __post_init__(self) -> None:
        if not (self.prior_strength >= 0 and self.pseudo_count > 0 and self.saturation_px > 0 and self.min_separation_m >= 0):
            raise ValueError("DecisionRule: prior_strength >= 0, pseudo_count > 0, saturation_px > 0, min_separation_m >= 0")
        if not (0 < self.min_share <= 1 and 0 < self.min_view_share <= 1) or int(self.min_views) < 1:
            raise ValueError("DecisionRule: min_share and min_view_share in (0, 1], min_views >= 1")

    def to_json(self) -> dict:
        return asdict(self)


@dataclass
class Change:
    """One relabelled face and its evidence."""

    face: int
    object: int
    old_class: str
    new_class: str
    share: float  # posterior mean share of the new class
    old_share: float  # ... of the old class
    views: list[int]  # frame indices of the views that voted for the new class (share >= min_view_share)
    views_against: list[int]  # views that voted on the face with another majority
    votes: dict[str, float]  # sum of w_v s_v,k per class (prior not included)
    pixels: int  # evidence pixels that hit the face over all used views
    occluded: float  # weighted pixels of classes the face cannot take (trees, sky, void)
    surface_group: int = -1  # the pooled surface (decide.surface_groups) the decision was made on
    surface: dict | None = None  # the model file's surface (CityJSON object id, surface index), when known
    triangle_model_m: list | None = None  # the face's 3 corners in the model CRS (write.annotate_triangles): the DB update finds it by them

    def to_json(self) -> dict:
        d = asdict(self)
        if d["triangle_model_m"] is None:
            del d["triangle_model_m"]
        d["share"] = round(self.share, 4)
        d["old_share"] = round(self.old_share, 4)
        d["votes"] = {k: round(v, 4) for k, v in self.votes.items() if v > 0}
        d["occluded"] = round(self.occluded, 2)
        return d


def _independent(positions: list[tuple[float, ...]], sep_m: float) -> int:
    """Greedy count of positions at least ``sep_m`` from every one counted before."""
    kept: list[np.ndarray] = []
    for p in positions:
        q = np.asarray(p[:2], dtype=float)
        if all(np.hypot(*(q - k)) >= sep_m for k in kept):
            kept.append(q)
    return len(kept)


def surface_groups(scene) -> np.ndarray:
    """(F,) surface id per face: faces of one object, one current class and one plane
    (normal to ~0.6°, offset to 5 cm) form one surface (a wall's stone bands, a glass curtain)."""
    tri = scene.triangles_m()
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    off = np.einsum("fk,fk->f", n, tri[:, 0])
    key = np.column_stack([scene.face_object.astype(np.int64), scene.face_class.astype(np.int64),
                           np.round(n * 100).astype(np.int64), np.round(off / 0.05).astype(np.int64)])
    _, g = np.unique(key, axis=0, return_inverse=True)
    return np.asarray(g).reshape(-1)


def _view_shares(v, allowed: np.ndarray, ids: np.ndarray, n_ids: int, rule: DecisionRule):
    """One view's (unique ids, shares (n, C), weights (n,), pixels (n,), occluded (n,)) per id (face or surface)."""
    u, inv = np.unique(ids[v.faces], return_inverse=True)
    cnt = np.zeros((len(u), v.counts.shape[1]))
    np.add.at(cnt, inv, np.where(allowed[v.faces], v.counts, 0.0))
    pix = np.bincount(inv, weights=v.pixels, minlength=len(u))
    occ = np.bincount(inv, weights=v.occluded, minlength=len(u))
    tot = cnt.sum(1)
    ok = tot > 0
    s = np.zeros_like(cnt)
    s[ok] = cnt[ok] / tot[ok, None]
    w = np.where(ok, v.weight * np.minimum(1.0, tot / rule.saturation_px), 0.0)
    return u, s, w, pix, occ


def posterior(ev: Evidence, rule: DecisionRule = DecisionRule(), ids: np.ndarray | None = None):
    """Per id (``ids``: (F,) surface id per face; None = per face): posterior alpha' (G, C),
    vote sums (G, C), count of views whose share of class c >= min_view_share (G, C)."""
    sc = ev.scene
    F, C = sc.n_faces, ev.n_classes
    ids = np.arange(F) if ids is None else np.asarray(ids)
    G = int(ids.max()) + 1 if len(ids) else 0
    allowed = ev.allowed()
    votes = np.zeros((G, C))
    agree = np.zeros((G, C), np.int64)
    for v in ev.views:
        if v.weight <= 0 or not len(v.faces):
            continue
        u, s, w, _, _ = _view_shares(v, allowed, ids, G, rule)
        votes[u] += w[:, None] * s
        agree[u] += (s >= rule.min_view_share) & (w[:, None] > 0)
    first = np.zeros(G, np.int64)
    first[ids[::-1]] = np.arange(F)[::-1]  # a face of each id (same class and allowed set within an id)
    fc = sc.face_class.astype(np.int64)[first]
    alpha = np.where(allowed[first], rule.pseudo_count, 0.0)
    own = fc < C
    alpha[np.flatnonzero(own), fc[own]] += rule.prior_strength
    return alpha + votes, votes, agree


def decide(ev: Evidence, rule: DecisionRule = DecisionRule(), ids: np.ndarray | None = None) -> list[Change]:
    """The faces whose label changes under ``rule``, each with its evidence.

    With ``rule.pool_surfaces`` the rule runs per surface (:func:`surface_groups`: the votes
    of all its faces pooled per view) and a face of a changed surface keeps its label when
    its own votes favour the old class over the new one (partial changes stay partial).
    ``ids`` ((F,) group per face, one current class within a group) replaces the grouping
    (the regions of :func:`semvps.update.split.decide_regions`)."""
    sc = ev.scene
    names = sc.class_set.names
    C, F = ev.n_classes, sc.n_faces
    if ids is not None:
        ids = np.asarray(ids, dtype=np.int64).reshape(F)
    else:
        ids = surface_groups(sc) if rule.pool_surfaces else np.arange(F)
    G = int(ids.max()) + 1 if F else 0
    alpha, votes, agree = posterior(ev, rule, ids)
    total = alpha.sum(1)
    best = alpha.argmax(1)
    first = np.zeros(G, np.int64)
    first[ids[::-1]] = np.arange(F)[::-1]
    gc = sc.face_class.astype(np.int64)[first]
    share = alpha[np.arange(G), best] / np.maximum(total, 1e-12)
    cand = np.flatnonzero((best != gc) & (share >= rule.min_share) & (agree[np.arange(G), best] >= rule.min_views) & (gc < C))
    if not len(cand):
        return []
    is_cand = np.zeros(G, bool)
    is_cand[cand] = True
    allowed = ev.allowed()
    detail = {int(g): {"for": [], "against": [], "pos": [], "pixels": 0, "occluded": 0.0} for g in cand}
    face_votes = np.zeros((F, C))
    for v in ev.views:
        if v.weight <= 0 or not len(v.faces):
            continue
        u, s, w, pix, occ = _view_shares(v, allowed, ids, G, rule)
        for i in np.flatnonzero(is_cand[u]):
            g = int(u[i])
            d = detail[g]
            d["pixels"] += int(pix[i])
            d["occluded"] += float(occ[i])
            if w[i] <= 0:
                continue
            if s[i, best[g]] >= rule.min_view_share:
                d["for"].append(v.index)
                d["pos"].append(v.pose.position_m)
            else:
                d["against"].append(v.index)
        if rule.pool_surfaces:
            fu, fs, fw, _, _ = _view_shares(v, allowed, np.arange(F), F, rule)
            face_votes[fu] += fw[:, None] * fs
    out = []
    for g in cand.tolist():
        d = detail[g]
        if _independent(d["pos"], rule.min_separation_m) < rule.min_views:
            continue
        new, old = int(best[g]), int(gc[g])
        for f in np.flatnonzero(ids == g).tolist():
            if rule.pool_surfaces and face_votes[f, old] > face_votes[f, new]:
                continue  # this face's own views say it kept its label
            out.append(Change(face=f, object=int(sc.face_object[f]), old_class=names[old], new_class=names[new],
                              share=float(share[g]), old_share=float(alpha[g, old] / total[g]), views=sorted(d["for"]),
                              views_against=sorted(d["against"]), votes={names[c]: float(votes[g, c]) for c in range(C)},
                              pixels=d["pixels"], occluded=d["occluded"], surface_group=int(g)))
    return out
