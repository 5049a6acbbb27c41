"""Evidence per surface: a localized query's labelled pixels cast onto the model.

For one view (a query, its estimated pose and how much the localization is trusted) every
evidence pixel's ray is cast into the model at the (aligned) estimated pose; the face it
hits receives a vote for the pixel's class, weighted by

* the view: 0 unless the localization's status is ``ok`` (``low_confidence_weight``,
  default 0: low-confidence views contribute nothing), times ``1 / (1 + (acc / s)^2)``
  with ``acc`` the result's 68 % horizontal accuracy and ``s = accuracy_scale_m``;
* the class boundaries: a pixel whose label could come from a neighbouring surface under
  the remaining pose error does not vote.  ``e_px = margin_px + f * (pose_sigma_m / t +
  pose_sigma_rad)`` is that error in pixels at range ``t`` (``f`` the focal length);
  the weight ramps from 0 at ``e_px`` to 1 at ``2 e_px`` of the distance to the nearest
  edge that can mislead a pixel: an object / depth edge of the model render, a label edge of
  the query where a surface class meets one no surface takes (sky, foliage, void), or one
  between two surface classes where the model has a class edge too (within ``e_px``).  The
  query's other edges between two surface classes lie on one model surface: they are what a
  partial re-clad looks like (a shop front, a new glass entrance), and with the full margin a
  change of a metre at 20 m would keep no pixel; there the margin is ``surface_edge_margin``
  (a share, 0.5) of ``e_px`` (1: every query edge alike, as before 2026-12-24);
* the range (full to ``full_range_m``, zero from ``max_range_m``) and the incidence
  (zero below ``min_cos_incidence`` of the angle between ray and face normal).

Pixels whose class a model surface cannot take (sky, foliage: trees in front of a facade;
void: pedestrians, vehicles, unlabelled) vote for nothing; they are counted per face as
``occluded``.  The surface classes are ``surface_classes`` plus the face's own class.

Before casting, the pose is aligned to the model by a small coordinate descent on the
label agreement (position ±~1 m, yaw/pitch/roll ±~1.5°): the search leaves pitch and roll
at the IMU's values (errors of 1-2° shift facades by ten pixels), and most of a view's
surfaces are unchanged, so the agreement peaks at the true pose.  ``pose_sigma_*`` are the
residual errors assumed after that alignment.

Pixel-centre convention: that of :mod:`semvps.camera` (centres at ``j + 0.5, i + 0.5``);
the evidence image samples the query at its own pixel centres, nearest neighbour.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage

from ..camera import Intrinsics
from ..classes import VOID
from ..frames import Pose
from ..render import RayCaster

__all__ = ["EvidenceParams", "ViewEvidence", "Evidence", "resample_labels", "align_pose", "view_evidence", "view_weight"]


@dataclass(frozen=True)
class EvidenceParams:
    """How pixels become votes (see the module docstring); lengths in metres, angles in degrees."""

    width_px: int = 320  # evidence image width (the query is resampled nearest to it)
    surface_classes: tuple[str, ...] = ("stone", "glass", "metal", "others")
    margin_px: float = 1.5
    pose_sigma_m: float = 0.3
    pose_sigma_deg: float = 0.3
    full_range_m: float = 60.0
    max_range_m: float = 120.0
    min_cos_incidence: float = 0.2
    full_cos_incidence: float = 0.5
    accuracy_scale_m: float = 5.0
    low_confidence_weight: float = 0.0
    max_disagreement: float = 0.5  # after alignment; a view above it contributes nothing
    depth_edge_rel: float = 0.05  # relative range jump that counts as a model edge
    surface_edge_margin: float = 0.5  # share of the margin at the query's edges between two surface classes
    align: bool = True
    align_width_px: int = 160
    align_step_m: float = 0.5
    align_step_deg: float = 0.5
    align_min_step_m: float = 0.05
    align_min_step_deg: float = 0.05

    def __post_init__(self) -> None:
        if int(self.width_px) < 16 or int(self.align_width_px) < 16:
            raise ValueError(f"EvidenceParams: width_px and align_width_px must be >= 16, got {self.width_px}, {self.align_width_px}")
        for k in ("margin_px", "pose_sigma_m", "pose_sigma_deg", "accuracy_scale_m", "full_range_m"):
            if not (getattr(self, k) > 0):
                raise ValueError(f"EvidenceParams.{k} must be > 0, got {getattr(self, k)}")
        if not self.max_range_m > self.full_range_m:
            raise ValueError("EvidenceParams.max_range_m must exceed full_range_m")
        if not 0 <= self.min_cos_incidence < self.full_cos_incidence <= 1:
            raise ValueError("EvidenceParams: need 0 <= min_cos_incidence < full_cos_incidence <= 1")
        if not 0 <= self.surface_edge_margin <= 1:
            raise ValueError(f"EvidenceParams.surface_edge_margin must be in [0, 1], got {self.surface_edge_margin}")
        if not 0 <= self.low_confidence_weight <= 1:
            raise ValueError("EvidenceParams.low_confidence_weight must be in [0, 1]")

    def to_json(self) -> dict:
        d = asdict(self)
        d["surface_classes"] = list(self.surface_classes)
        return d


@dataclass
class ViewEvidence:
    """One view's votes: ``counts[i, c]`` weighted pixels of class ``c`` on face ``faces[i]``."""

    index: int
    name: str
    weight: float
    pose: Pose  # the pose the pixels were cast from (aligned)
    faces: np.ndarray  # (n,) int64 face ids
    counts: np.ndarray  # (n, C) float32 weighted votes (view weight not applied)
    pixels: np.ndarray  # (n,) int32 evidence pixels whose ray hit the face (any class, any weight)
    occluded: np.ndarray  # (n,) float32 weighted pixels on the face of a class it cannot take
    agreement_before: float = float("nan")  # label agreement at the localized pose
    agreement_after: float = float("nan")  # ... after alignment
    reason: str = ""
    raw: np.ndarray | None = None  # (n, C) float32 unweighted pixel votes (no boundary, range, incidence weights)

    def to_json(self) -> dict:
        return {"weight": self.weight, "faces_seen": int(len(self.faces)), "agreement_localized": self.agreement_before,
                "agreement_aligned": self.agreement_after,
                "aligned_pose": {"position_local_m": [float(v) for v in self.pose.position_m], "yaw_deg": self.pose.yaw_deg,
                                 "pitch_deg": self.pose.pitch_deg, "roll_deg": self.pose.roll_deg}}


def resample_labels(labels: np.ndarray, intrinsics: Intrinsics, width_px: int) -> tuple[np.ndarray, Intrinsics]:
    """Nearest resampling of a label image to ``width_px`` (never up), with its camera."""
    labels = np.asarray(labels)
    h, w = labels.shape
    if width_px >= w:
        return labels, intrinsics
    k = intrinsics.scaled(width_px / w)
    # output pixel centre (j + 0.5) / s -> the source pixel containing it
    cols = np.minimum(((np.arange(k.width) + 0.5) * (w / k.width)).astype(np.int64), w - 1)
    rows = np.minimum(((np.arange(k.height) + 0.5) * (h / k.height)).astype(np.int64), h - 1)
    return labels[np.ix_(rows, cols)], k


def _agreement(caster: RayCaster, labels: np.ndarray, rays_cam: np.ndarray, valid: np.ndarray, pose: Pose) -> float:
    dirs = rays_cam[valid] @ pose.world_from_camera.T
    hits = caster.cast(np.asarray(pose.position_m, dtype=float), dirs)
    return float(np.mean(caster.labels_from_hits(hits) == labels[valid]))


def align_pose(caster: RayCaster, labels: np.ndarray, intrinsics: Intrinsics, pose: Pose, params: EvidenceParams = EvidenceParams()
               ) -> tuple[Pose, float, float]:
    """Coordinate descent on the label agreement over (east, north, yaw, pitch, roll) with step
    halving; returns (aligned pose, agreement before, agreement after)."""
    lab, k = resample_labels(labels, intrinsics, params.align_width_px)
    valid = lab != VOID
    if not valid.any():
        return pose, float("nan"), float("nan")
    rays = k.rays_in_camera()
    best = _agreement(caster, lab, rays, valid, pose)
    a0 = best
    cur = pose
    sm, sd = params.align_step_m, params.align_step_deg
    for _ in range(40):
        improved = False
        for axis in range(5):
            for sign in (1.0, -1.0):
                p = list(cur.position_m)
                y, pi, r = cur.yaw_deg, cur.pitch_deg, cur.roll_deg
                if axis < 2:
                    p[axis] += sign * sm
                elif axis == 2:
                    y += sign * sd
                elif axis == 3:
                    pi = float(np.clip(pi + sign * sd, -89.0, 89.0))
                else:
                    r += sign * sd
                cand = Pose(tuple(p), y, pi, r)
                a = _agreement(caster, lab, rays, valid, cand)
                if a > best + 1e-6:
                    best, cur, improved = a, cand, True
                    break
        if not improved:
            if sm <= params.align_min_step_m and sd <= params.align_min_step_deg:
                break
            sm, sd = max(sm / 2, params.align_min_step_m), max(sd / 2, params.align_min_step_deg)
    return cur, a0, best


def view_weight(status: str, horizontal_accuracy_m: float | None, params: EvidenceParams = EvidenceParams()) -> float:
    """How much one localized view is trusted: 0 for failed, ``low_confidence_weight`` x the
    accuracy term for low confidence, ``1 / (1 + (acc / accuracy_scale_m)^2)`` for ok."""
    if status not in ("ok", "low_confidence"):
        return 0.0
    acc = horizontal_accuracy_m
    w = 1.0 if acc is None or not math.isfinite(acc) else 1.0 / (1.0 + (float(acc) / params.accuracy_scale_m) ** 2)
    return w * (1.0 if status == "ok" else params.low_confidence_weight)


def _edges(img: np.ndarray) -> np.ndarray:
    """Pixels with a 4-neighbour of another value."""
    e = np.zeros(img.shape, bool)
    d = img[:, 1:] != img[:, :-1]
    e[:, 1:] |= d
    e[:, :-1] |= d
    d = img[1:] != img[:-1]
    e[1:] |= d
    e[:-1] |= d
    return e


def _distance_to(edges: np.ndarray) -> np.ndarray:
    if not edges.any():
        return np.full(edges.shape, np.inf, np.float32)
    return ndimage.distance_transform_edt(~edges).astype(np.float32)


def _ramp(x: np.ndarray, lo, hi) -> np.ndarray:
    return np.clip((x - lo) / np.maximum(hi - lo, 1e-9), 0.0, 1.0)


class Evidence:
    """The votes of every view on one scene (built once per scene; views are added one by one)."""

    def __init__(self, caster: RayCaster, params: EvidenceParams = EvidenceParams()):
        self.caster = caster
        self.scene = caster.scene
        self.params = params
        cs = self.scene.class_set
        self.n_classes = cs.n
        self.surface_ids = np.array(sorted({cs.id(n) for n in params.surface_classes if n in cs.names}), np.int64)
        tri = self.scene.triangles_m()
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        self.views: list[ViewEvidence] = []

    def allowed(self) -> np.ndarray:
        """(F, C) bool: the classes each face may take (surface classes and its own)."""
        a = np.zeros((self.scene.n_faces, self.n_classes), bool)
        a[:, self.surface_ids] = True
        fc = self.scene.face_class.astype(np.int64)
        ok = fc < self.n_classes
        a[np.flatnonzero(ok), fc[ok]] = True
        return a

    def add(self, view: ViewEvidence) -> None:
        self.views.append(view)

    def totals(self) -> tuple[np.ndarray, np.ndarray]:
        """(F, C) weighted votes summed over views (view weights applied) and (F,) views with any vote."""
        tot = np.zeros((self.scene.n_faces, self.n_classes))
        nv = np.zeros(self.scene.n_faces, np.int64)
        for v in self.views:
            if v.weight > 0 and len(v.faces):
                tot[v.faces] += v.weight * v.counts
                nv[v.faces] += (v.counts.sum(1) > 0)
        return tot, nv

    def seen_faces(self) -> np.ndarray:
        """Faces that received any weighted vote from a view with weight > 0."""
        _, nv = self.totals()
        return np.flatnonzero(nv > 0)


def view_evidence(ev: Evidence, labels: np.ndarray, intrinsics: Intrinsics, pose: Pose, weight: float, *, index: int = 0,
                  name: str = "") -> ViewEvidence:
    """Cast one view's labelled pixels onto the model and return its votes (see the module docstring)."""
    p = ev.params
    caster, scene, C = ev.caster, ev.scene, ev.n_classes
    a0 = a1 = float("nan")
    if weight > 0 and p.align:
        pose, a0, a1 = align_pose(caster, labels, intrinsics, pose, p)
    reason = ""
    if weight > 0 and math.isfinite(a1) and 1.0 - a1 > p.max_disagreement:
        reason = f"disagreement {1 - a1:.2f} with the model after alignment exceeds {p.max_disagreement}"
        weight = 0.0
    empty = ViewEvidence(index, name, float(weight), pose, np.zeros(0, np.int64), np.zeros((0, C), np.float32),
                         np.zeros(0, np.int32), np.zeros(0, np.float32), a0, a1, reason)
    if weight <= 0:
        return empty
    lab, k = resample_labels(labels, intrinsics, p.width_px)
    R = pose.world_from_camera
    dirs = k.rays_in_camera() @ R.T
    hits = caster.cast(np.asarray(pose.position_m, dtype=float), dirs.reshape(-1, 3))
    H, W = lab.shape
    prim = hits.prim.reshape(H, W)
    t = hits.t.reshape(H, W)
    # model edges: object changes, hit / no hit, range jumps
    obj = np.where(prim >= 0, scene.face_object[np.maximum(prim, 0)].astype(np.int64), -(2**40))
    tt = np.where(np.isfinite(t), t, 1e6)
    medges = _edges(obj)
    jump = np.abs(tt[:, 1:] - tt[:, :-1]) > p.depth_edge_rel * np.minimum(tt[:, 1:], tt[:, :-1])
    medges[:, 1:] |= jump
    medges[:, :-1] |= jump
    jump = np.abs(tt[1:] - tt[:-1]) > p.depth_edge_rel * np.minimum(tt[1:], tt[:-1])
    medges[1:] |= jump
    medges[:-1] |= jump
    f = 0.5 * (k.fx + k.fy)
    hit = prim >= 0
    e_px = p.margin_px + f * (p.pose_sigma_m / np.where(hit, tt, np.inf) + math.radians(p.pose_sigma_deg))
    # the edges that can mislead a pixel under the pose error (module docstring): the model's object and
    # depth edges, the query's edges where a surface class meets one no surface takes, and its edges between
    # two surface classes where the model has a class edge too (within e_px); the query's other edges
    # between two surface classes (a re-clad's outline on one model surface) get surface_edge_margin of it
    surf = np.isin(lab, ev.surface_ids)
    other = _edges(np.where(surf, -1, lab.astype(np.int64)))
    between = _edges(np.where(surf, lab.astype(np.int64), -1)) & ~_edges(surf)
    sm = float(p.surface_edge_margin)
    full, rest = other | medges, None  # the distance to a union of edges is the least of theirs: one transform
    if sm < 1.0:
        mclass = np.where(hit, scene.face_class[np.maximum(prim, 0)].astype(np.int64), -1)
        explained = between & (_distance_to(_edges(mclass)) <= e_px)
        full, rest = full | explained, between & ~explained
    else:  # every query edge alike (the rule before 2026-12-24)
        full = full | between
    d = _distance_to(full)
    if rest is not None and sm > 0:  # ramp(d', sm e, 2 sm e) = ramp(d' / sm, e, 2 e)
        d = np.minimum(d, _distance_to(rest) / sm)
    w = _ramp(d, e_px, 2.0 * e_px)
    cosi = np.abs(np.einsum("hwk,hwk->hw", dirs, ev.normals[np.maximum(prim, 0)]))
    w *= _ramp(cosi, p.min_cos_incidence, p.full_cos_incidence)
    w *= 1.0 - _ramp(tt, p.full_range_m, p.max_range_m)
    m = hit.reshape(-1)
    fp = prim.reshape(-1)[m].astype(np.int64)
    lp = lab.reshape(-1)[m].astype(np.int64)
    wp = w.reshape(-1)[m]
    faces, inv = np.unique(fp, return_inverse=True)
    n = len(faces)
    allowed = np.zeros((n, C + 1), bool)  # last column: void / ids outside the class set
    allowed[:, ev.surface_ids] = True
    fc = scene.face_class[faces].astype(np.int64)
    own = fc < C
    allowed[np.flatnonzero(own), fc[own]] = True
    lc = np.where(lp < C, lp, C)
    votes = allowed[inv, lc]
    counts = np.bincount(inv[votes] * C + lc[votes], weights=wp[votes], minlength=n * C).reshape(n, C).astype(np.float32)
    raw = np.bincount(inv[votes] * C + lc[votes], minlength=n * C).reshape(n, C).astype(np.float32)
    occl = np.bincount(inv[~votes], weights=wp[~votes], minlength=n).astype(np.float32)
    pix = np.bincount(inv, minlength=n).astype(np.int32)
    return ViewEvidence(index, name, float(weight), pose, faces, counts, pix, occl, a0, a1, reason, raw)
