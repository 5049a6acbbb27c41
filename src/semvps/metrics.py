"""Matching scores between a segmented query image and rendered candidates (paper Sect. 3.9).

Label images are 2-D integer arrays of class ids ``0..n_classes-1`` with
:data:`semvps.classes.VOID` (255) for pixels that take no part in any score.

Public API
----------
- :func:`dice` (eq. 9-11), :func:`jaccard` (eq. 12-14), :func:`boundary_f1` (eq. 15-18):
  straightforward per-class implementations, one query against one candidate.
- :class:`QueryScorer`: the same three scores, exactly (bit-identical results), for many
  candidates against one query; the query side is precomputed once.  This is the hot path
  of the exhaustive pose search.
- :func:`bfscore_per_class`: MATLAB ``bfscore`` semantics (no void handling, per-class
  dict, NaN for undefined classes), checked against MATLAB's own numbers.
- :func:`default_bf_threshold_px`: the default BF distance threshold.

Design decisions
----------------
Void.  A pixel takes part only where *both* images are non-void; every count below is over
these valid pixels, and ``N_total`` (eq. 10) is their number.  For the boundary metric the
two images are first restricted to this common valid domain (pixels void in either image
are void in both).  Consequently changing the candidate where the query is void (or the
query where the candidate is void) changes none of the three scores.

Boundary (for :func:`boundary_f1` / :class:`QueryScorer`).  A pixel of class ``k`` is a
boundary pixel of ``k`` when one of its 4-neighbours holds a *different non-void* class.  A
class/void edge is not a boundary (a car masked as void in the photo creates no fake edge),
and the outside of the image is not a different class (image-border pixels are not boundary
because of the border).  Boundaries of different classes are disjoint pixel sets.

Averaging (eq. 18).  The BF score is the mean of the per-class F over the classes present
(at least one valid pixel) in either image.  A class present in only one image scores 0.
A class present in both whose boundary is empty in both images (e.g. both images are that
one class) scores 1; one whose boundary is empty in exactly one image scores 0.  The paper
divides by ``n_class = 6`` whatever the images contain, which would give a class absent
from both images either 0 (lowering every score by a constant that depends on the scene)
or an undefined 0/0, so we average over the classes actually seen instead.  No valid pixel
at all gives 0.0 for all three scores.

Distances are Euclidean, in pixels; a boundary pixel matches when its distance to the
other image's boundary of the same class is *strictly* less than the threshold (eq. 15-16).
Because squared pixel distances are integers, ``d < t`` is evaluated exactly as
``d**2 <= m`` with ``m`` the largest integer whose square root is below ``t``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from collections.abc import Iterable

import cv2
import numpy as np

from semvps.classes import VOID

__all__ = [
    "Scores",
    "QueryScorer",
    "dice",
    "jaccard",
    "boundary_f1",
    "bfscore_per_class",
    "default_bf_threshold_px",
]

#: Above this radius (in px) the scorer uses one distance transform per class instead of
#: the bit-parallel dilation (whose cost grows linearly with the radius).
_MAX_DILATION_RADIUS = 32

#: cv2.calcHist counts in float32, exact up to 2**24; larger images fall back to bincount.
_CALCHIST_MAX_PIXELS = 1 << 24


# ----------------------------------------------------------------------------- helpers


def default_bf_threshold_px(height: int, width: int) -> float:
    """Default boundary-matching distance threshold: 0.75 % of the image diagonal, in px.

    This is MATLAB ``bfscore``'s default (the paper's MATLAB implementation): at the paper's
    1000x750 smartphone resolution it is 9.375 px, consistent with the ``< 10`` of eq. 15-16
    (the paper's text says 5 px, which contradicts its own equations), and it scales with
    the resolution, so low-resolution searches match boundaries over the same fraction of
    the field of view.

    >>> default_bf_threshold_px(750, 1000)
    9.375
    >>> round(default_bf_threshold_px(188, 250), 3)
    2.346
    """
    if height <= 0 or width <= 0:
        raise ValueError(f"image size must be positive, got {height}x{width}")
    return 0.0075 * math.hypot(height, width)


def _max_sq_below(threshold_px: float, cap: int) -> int:
    """Largest integer ``m`` with ``sqrt(m) < threshold_px``, at most ``cap`` (-1 if none).

    ``cap`` is the largest squared distance that can occur (the squared image diagonal):
    every larger threshold matches the same pixels.
    """
    t = float(threshold_px)
    if not math.isfinite(t) or t <= 0:
        raise ValueError(f"threshold_px must be a positive finite number of pixels, got {threshold_px!r}")
    if t > math.sqrt(cap) + 1:
        return cap
    m = math.floor(t * t)
    while m >= 0 and not math.sqrt(m) < t:
        m -= 1
    while math.sqrt(m + 1) < t:
        m += 1
    return min(m, cap)


def _resolve_threshold(threshold_px: float | None, shape: tuple[int, int]) -> int:
    """Threshold -> the largest matching integer squared distance, capped at the diagonal."""
    h, w = shape
    t = default_bf_threshold_px(h, w) if threshold_px is None else threshold_px
    return _max_sq_below(t, (h - 1) ** 2 + (w - 1) ** 2)


def _check_n_classes(n_classes: int) -> int:
    if isinstance(n_classes, bool) or not isinstance(n_classes, (int, np.integer)):
        raise ValueError(f"n_classes must be an int, got {n_classes!r}")
    n = int(n_classes)
    if not 1 <= n <= VOID:
        raise ValueError(f"n_classes must be in 1..{VOID} (id {VOID} is VOID), got {n}")
    return n


def _as_uint8_labels(x: np.ndarray, name: str, ndim: int = 2) -> np.ndarray:
    """Validate an integer label array of ``ndim`` dims and return it as uint8 (no copy if uint8)."""
    a = np.asarray(x)
    if a.ndim != ndim:
        want = "(H, W)" if ndim == 2 else "(N, H, W)"
        raise ValueError(f"{name} must be a {ndim}-D label array {want}, got shape {a.shape}")
    if a.dtype == np.uint8:
        return a
    if a.dtype.kind not in "iu":
        raise ValueError(f"{name} must hold integer class ids, got dtype {a.dtype}")
    if a.size and (int(a.min()) < 0 or int(a.max()) > 255):
        raise ValueError(f"{name} has labels outside 0..255 (min {int(a.min())}, max {int(a.max())})")
    return a.astype(np.uint8)


def _bad_labels(a: np.ndarray, n: int) -> list[int]:
    vals = np.unique(a)
    return [int(v) for v in vals if v >= n and v != VOID]


def _check_values(a: np.ndarray, name: str, n: int) -> None:
    counts = np.bincount(a.ravel(), minlength=256)
    if counts[n:VOID].any():
        bad = [int(v) for v in np.flatnonzero(counts[n:VOID]) + n]
        raise ValueError(f"{name} has labels {bad} outside 0..{n - 1} and VOID ({VOID})")


def _check_same_shape(query: np.ndarray, candidate: np.ndarray, what: str = "candidate") -> None:
    if query.shape != candidate.shape:
        qh, qw = query.shape
        ch, cw = candidate.shape
        raise ValueError(f"query is {qh}x{qw} but {what} is {ch}x{cw}")


def _labels_pair(query, candidate, n_classes) -> tuple[np.ndarray, np.ndarray, int]:
    n = _check_n_classes(n_classes)
    q = _as_uint8_labels(query, "query")
    c = _as_uint8_labels(candidate, "candidate")
    _check_same_shape(q, c)
    _check_values(q, "query", n)
    _check_values(c, "candidate", n)
    return q, c, n


# -------------------------------------------------------- shared final formulas (exact)


def _region_scores(inter: np.ndarray, nq: np.ndarray, nc: np.ndarray, n_total: int) -> tuple[float, float]:
    """Eq. 9-14 from per-class counts over valid pixels -> (dice, jaccard)."""
    if n_total == 0:
        return 0.0, 0.0
    inter = inter.astype(np.float64)
    denom = (nq + nc).astype(np.float64)
    union = denom - inter
    sim_d = np.divide(2.0 * inter, denom, out=np.zeros_like(denom), where=denom > 0)
    sim_j = np.divide(inter, union, out=np.zeros_like(union), where=union > 0)
    w = nc.astype(np.float64) / float(n_total)
    return float(np.dot(sim_d, w)), float(np.dot(sim_j, w))


def _bf_from_counts(
    nq: np.ndarray, nc: np.ndarray, bq: np.ndarray, bc: np.ndarray, mq: np.ndarray, mc: np.ndarray
) -> float:
    """Eq. 15-18 from per-class counts.

    ``nq``/``nc``: valid pixels of each class in query/candidate; ``bq``/``bc``: boundary
    pixels; ``mq``: query boundary pixels matched to the candidate (recall numerator);
    ``mc``: candidate boundary pixels matched to the query (precision numerator).
    """
    present = (nq > 0) | (nc > 0)
    if not present.any():
        return 0.0
    both = (nq > 0) & (nc > 0)
    bq = bq.astype(np.float64)
    bc = bc.astype(np.float64)
    p = np.divide(mc.astype(np.float64), bc, out=np.zeros_like(bc), where=bc > 0)
    r = np.divide(mq.astype(np.float64), bq, out=np.zeros_like(bq), where=bq > 0)
    s = p + r
    f = np.divide(2.0 * p * r, s, out=np.zeros_like(s), where=s > 0)
    f[both & (bq == 0) & (bc == 0)] = 1.0
    f[~both] = 0.0
    return float(f[present].mean())


# --------------------------------------------------- simple per-class implementations


def _class_boundary(lab: np.ndarray, k: int) -> np.ndarray:
    """Pixels of class ``k`` with a 4-neighbour of a different non-void class (void = VOID)."""
    mask = lab == k
    other = np.pad((lab != k) & (lab != VOID), 1, constant_values=False)
    nb = other[:-2, 1:-1] | other[2:, 1:-1] | other[1:-1, :-2] | other[1:-1, 2:]
    return mask & nb


def _mask_boundary(mask: np.ndarray) -> np.ndarray:
    """Mask pixels with a 4-neighbour outside the mask (the image border is not 'outside')."""
    p = np.pad(mask, 1, constant_values=True)
    inner = p[:-2, 1:-1] & p[2:, 1:-1] & p[1:-1, :-2] & p[1:-1, 2:]
    return mask & ~inner


def _within(boundary: np.ndarray, m_max: int) -> np.ndarray:
    """Bool map of pixels whose Euclidean distance to ``boundary`` (non-empty) is < threshold."""
    # cv2's exact (Felzenszwalb) L2 transform measured ~5x faster than scipy's EDT
    # (7.8 ms vs 39 ms at 1000x750); its float32 output squared and rounded is the exact
    # integer squared distance (error < 0.2 up to ~1000 px).
    d = cv2.distanceTransform(np.where(boundary, 0, 1).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    d = d.astype(np.float64)
    return np.rint(d * d) <= m_max


def dice(query: np.ndarray, candidate: np.ndarray, n_classes: int) -> float:
    """Area-weighted Dice score of a candidate against the query (paper eq. 9-11).

    ``sum_c sim_c * N_c(candidate) / N_total`` with ``sim_c = |A∩B| / (0.5 (|A| + |B|))``,
    counting only pixels that are non-void in both images (``N_total`` = their number).  A
    class absent from both images contributes 0; no valid pixel at all gives 0.0.
    Identical images without void give 1 (the weights sum to 1).

    >>> q = np.array([[0, 0, 1, 1], [0, 0, 1, 1]], dtype=np.uint8)
    >>> c = np.array([[0, 1, 1, 1], [0, 1, 1, 1]], dtype=np.uint8)
    >>> dice(q, c, 2)  # sim = (2/3, 4/5), weights = (2/8, 6/8)
    0.7666666666666667
    """
    q, c, n = _labels_pair(query, candidate, n_classes)
    inter, nq, nc, n_total = _region_counts(q, c, n)
    return _region_scores(inter, nq, nc, n_total)[0]


def jaccard(query: np.ndarray, candidate: np.ndarray, n_classes: int) -> float:
    """Area-weighted Jaccard score of a candidate against the query (paper eq. 12-14).

    ``sum_c |A∩B| / |A∪B| * N_c(candidate) / N_total`` over pixels non-void in both images;
    same weighting and empty-mask rules as :func:`dice`.

    >>> q = np.array([[0, 0, 1, 1], [0, 0, 1, 1]], dtype=np.uint8)
    >>> c = np.array([[0, 1, 1, 1], [0, 1, 1, 1]], dtype=np.uint8)
    >>> jaccard(q, c, 2)  # sim = (1/2, 2/3), weights = (2/8, 6/8)
    0.625
    """
    q, c, n = _labels_pair(query, candidate, n_classes)
    inter, nq, nc, n_total = _region_counts(q, c, n)
    return _region_scores(inter, nq, nc, n_total)[1]


def _region_counts(q: np.ndarray, c: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    valid = (q != VOID) & (c != VOID)
    inter = np.zeros(n, np.int64)
    nq = np.zeros(n, np.int64)
    nc = np.zeros(n, np.int64)
    for k in range(n):
        a = (q == k) & valid
        b = (c == k) & valid
        inter[k] = np.count_nonzero(a & b)
        nq[k] = np.count_nonzero(a)
        nc[k] = np.count_nonzero(b)
    return inter, nq, nc, int(np.count_nonzero(valid))


def boundary_f1(query: np.ndarray, candidate: np.ndarray, n_classes: int, threshold_px: float | None = None) -> float:
    """Boundary F1 score of a candidate against the query (paper eq. 15-18).

    Per class ``k``: precision = fraction of the candidate's boundary pixels of ``k`` within
    ``threshold_px`` (strictly less) of the query's boundary of ``k``; recall = the same
    with the roles swapped; F = 2PR/(P+R) (0 when P+R = 0).  The score is the mean F over
    the classes present in either image.  Boundaries and presence are taken over the pixels
    non-void in both images, a class/void edge is not a boundary, and the image border is
    not either (see the module docstring for the rules and why).  ``threshold_px=None``
    uses :func:`default_bf_threshold_px` of the image size.

    >>> q = np.zeros((6, 8), np.uint8); q[:, 4:] = 1        # vertical edge after column 3
    >>> c = np.zeros((6, 8), np.uint8); c[:, 5:] = 1        # the same edge 1 px to the right
    >>> boundary_f1(q, c, 2, threshold_px=2), boundary_f1(q, c, 2, threshold_px=1)
    (1.0, 0.0)
    """
    q, c, n = _labels_pair(query, candidate, n_classes)
    m_max = _resolve_threshold(threshold_px, q.shape)
    invalid = (q == VOID) | (c == VOID)
    qv = np.where(invalid, VOID, q).astype(np.uint8)
    cv = np.where(invalid, VOID, c).astype(np.uint8)
    nq = np.zeros(n, np.int64)
    nc = np.zeros(n, np.int64)
    bq = np.zeros(n, np.int64)
    bc = np.zeros(n, np.int64)
    mq = np.zeros(n, np.int64)
    mc = np.zeros(n, np.int64)
    for k in range(n):
        nq[k] = np.count_nonzero(qv == k)
        nc[k] = np.count_nonzero(cv == k)
        if nq[k] == 0 or nc[k] == 0:
            continue
        b_q = _class_boundary(qv, k)
        b_c = _class_boundary(cv, k)
        bq[k] = np.count_nonzero(b_q)
        bc[k] = np.count_nonzero(b_c)
        if bq[k] and bc[k]:
            mc[k] = np.count_nonzero(b_c & _within(b_q, m_max))
            mq[k] = np.count_nonzero(b_q & _within(b_c, m_max))
    return _bf_from_counts(nq, nc, bq, bc, mq, mc)


def bfscore_per_class(
    pred: np.ndarray, gt: np.ndarray, threshold_px: float, ignore: Iterable[int] = (0,)
) -> dict[int, float]:
    """Per-class contour matching score with MATLAB ``bfscore`` semantics.

    For every label occurring in ``pred`` or ``gt`` (except those in ``ignore``): boundary =
    mask pixels with a 4-neighbour outside the mask (image-border pixels are not boundary
    because of the border; MATLAB's reference values are reproduced either way); a boundary
    pixel matches when its Euclidean distance to the other boundary is strictly less than
    ``threshold_px``; precision = matched pred boundary / pred boundary, recall = matched gt
    boundary / gt boundary, F = 2PR/(P+R) (0 when P+R = 0).  As in MATLAB, a class whose
    boundary is empty in either image (e.g. it occurs only in the prediction) gets NaN
    (0/0).  There is no void handling here: every label value is a class.  Use
    ``np.nanmean(list(result.values()))`` for MATLAB's mean.

    >>> gt = np.zeros((6, 8), np.uint8); gt[:, 4:] = 1
    >>> pred = np.zeros((6, 8), np.uint8); pred[:, 5:] = 1; pred[0, 0] = 2
    >>> bfscore_per_class(pred, gt, threshold_px=2)
    {1: 1.0, 2: nan}
    """
    p = np.asarray(pred)
    g = np.asarray(gt)
    if p.ndim != 2 or g.ndim != 2:
        raise ValueError(f"pred and gt must be 2-D label arrays, got shapes {p.shape} and {g.shape}")
    if p.shape != g.shape:
        raise ValueError(f"gt is {g.shape[0]}x{g.shape[1]} but pred is {p.shape[0]}x{p.shape[1]}")
    if p.dtype.kind not in "iu" or g.dtype.kind not in "iu":
        raise ValueError(f"pred and gt must hold integer labels, got dtypes {p.dtype} and {g.dtype}")
    m_max = _max_sq_below(threshold_px, (p.shape[0] - 1) ** 2 + (p.shape[1] - 1) ** 2)
    skip = {int(v) for v in ignore}
    out: dict[int, float] = {}
    for k in np.union1d(np.unique(p), np.unique(g)).tolist():
        if int(k) in skip:
            continue
        b_p = _mask_boundary(p == k)
        b_g = _mask_boundary(g == k)
        n_p = np.count_nonzero(b_p)
        n_g = np.count_nonzero(b_g)
        if n_p == 0 or n_g == 0:
            out[int(k)] = math.nan
            continue
        prec = np.count_nonzero(b_p & _within(b_g, m_max)) / n_p
        rec = np.count_nonzero(b_g & _within(b_p, m_max)) / n_g
        out[int(k)] = 0.0 if prec + rec == 0 else float(2 * prec * rec / (prec + rec))
    return out


# --------------------------------------------------------------------- fast scorer


@dataclass(frozen=True)
class Scores:
    """The three matching scores of one candidate (paper eq. 11, 14, 18)."""

    dice: float
    jaccard: float
    bf: float


def _edge_boundary(lab: np.ndarray) -> np.ndarray:
    """All classes at once: pixels with a 4-neighbour of a different non-void class."""
    nv = lab != VOID
    out = np.zeros(lab.shape, bool)
    e = lab[:, :-1] != lab[:, 1:]
    e &= nv[:, :-1]
    e &= nv[:, 1:]
    out[:, :-1] |= e
    out[:, 1:] |= e
    e = lab[:-1, :] != lab[1:, :]
    e &= nv[:-1, :]
    e &= nv[1:, :]
    out[:-1, :] |= e
    out[1:, :] |= e
    return out


def _within_bits(idx: np.ndarray, cls: np.ndarray, shape: tuple[int, int], nbytes: int, m_max: int) -> np.ndarray:
    """Bit map ``(H, W*nbytes)`` uint8: bit ``k`` of pixel ``p`` (byte ``p*nbytes + k//8``, bit
    ``k%8``) is set when ``p`` lies at distance < threshold of a boundary pixel of class ``k``.

    ``idx``: flat indices of boundary pixels, ``cls``: their classes.  Small radii use an
    exact bit-parallel dilation by the digital disk ``dx²+dy² <= m_max`` (all classes in one
    pass); large ones one distance transform per class.
    """
    h, w = shape
    wb = w * nbytes
    if idx.size == 0 or m_max < 0:
        return np.zeros((h, wb), np.uint8)
    r = math.isqrt(m_max)
    byte = cls >> 3
    bit = (np.uint8(1) << (cls & 7).astype(np.uint8)).astype(np.uint8)
    if r > _MAX_DILATION_RADIUS:
        out = np.zeros((h * w, nbytes), np.uint8)
        for k in np.unique(cls).tolist():
            b = np.zeros(h * w, bool)
            b[idx[cls == k]] = True
            inside = _within(b.reshape(h, w), m_max).ravel()
            out[inside, k >> 3] |= np.uint8(1 << (k & 7))
        return out.reshape(h, wb)
    y, x = np.divmod(idx, w)
    # padded horizontally only; vertically just the slab of rows holding boundary pixels
    pad = np.zeros((h, (w + 2 * r) * nbytes), np.uint8)
    pad[y, (x + r) * nbytes + byte] = bit
    y0 = int(y.min())
    y1 = int(y.max()) + 1
    slab = pad[y0:y1]
    half = [math.isqrt(m_max - dy * dy) for dy in range(r + 1)]  # disk half-width per |dy|
    by_width: dict[int, list[int]] = {}
    for dy, hw in enumerate(half):
        by_width.setdefault(hw, []).append(dy)
    out = np.zeros((h, wb), np.uint8)
    cur = slab[:, r * nbytes : r * nbytes + wb].copy()  # OR over |dx| <= hw, grown below
    for hw in range(r + 1):
        if hw:
            cur |= slab[:, (r + hw) * nbytes : (r + hw) * nbytes + wb]
            cur |= slab[:, (r - hw) * nbytes : (r - hw) * nbytes + wb]
        for dy in by_width.get(hw, ()):
            for s in {dy, -dy}:  # out[yo] |= row yo + s of the image, i.e. cur[yo + s - y0]
                lo = max(0, y0 - s)
                hi = min(h, y1 - s)
                if lo < hi:
                    out[lo:hi] |= cur[lo + s - y0 : hi + s - y0]
    return out


class QueryScorer:
    """Scores many candidates against one query, exactly as :func:`dice`, :func:`jaccard`
    and :func:`boundary_f1` would (same rules, bit-identical floats), but fast.

    The query's void mask, boundaries and per-class "within threshold of the boundary" bit
    maps are computed once.  Per candidate: one joint 2-D histogram of (query, candidate)
    labels gives every intersection and count (all classes at once), one vectorised pass
    finds all candidate boundaries, and one bit-parallel dilation (every class in one byte
    per pixel) gives the recall side, while the precision side is a lookup in the query's
    precomputed map.  Candidates with void pixels where the query is valid change the
    common valid domain and hence possibly the query's boundary; that case recomputes the
    query side for that candidate.

    >>> q = np.zeros((6, 8), np.uint8); q[:, 4:] = 1
    >>> s = QueryScorer(q, n_classes=2, threshold_px=2)
    >>> s.score(q)
    Scores(dice=1.0, jaccard=1.0, bf=1.0)
    >>> c = np.roll(q, 1, axis=1)  # edge 1 px right, and a new class-1 column 0 (P = 1/2, R = 1)
    >>> s.score_many(np.stack([q, c])).round(4).tolist()
    [[1.0, 1.0, 1.0], [0.75, 0.6, 0.6667]]
    """

    def __init__(self, query: np.ndarray, n_classes: int, threshold_px: float | None = None) -> None:
        n = _check_n_classes(n_classes)
        q = _as_uint8_labels(query, "query")
        _check_values(q, "query", n)
        self._n = n
        self._shape: tuple[int, int] = (int(q.shape[0]), int(q.shape[1]))
        self._m_max = _resolve_threshold(threshold_px, self._shape)
        self._nbytes = (n + 7) // 8
        self._q = np.ascontiguousarray(q)
        qvoid = q == VOID
        # query ids with void -> n, for the joint histogram; 255 where void, 0 elsewhere, to
        # void the candidate there with one np.maximum
        self._q_hist = np.where(qvoid, n, q).astype(np.uint8)
        self._q_void255 = np.where(qvoid, VOID, 0).astype(np.uint8)
        self._q_side = self._query_side(self._q)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the query (and of every candidate)."""
        return self._shape

    @property
    def n_classes(self) -> int:
        return self._n

    def _query_side(self, q_joint: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Boundary of the (domain-restricted) query -> (flat idx, classes, counts, within bits)."""
        idx = np.flatnonzero(_edge_boundary(q_joint))
        cls = q_joint.ravel()[idx].astype(np.intp)
        counts = np.bincount(cls, minlength=self._n)
        within = _within_bits(idx, cls, self._shape, self._nbytes, self._m_max)
        return idx, cls, counts, within

    def _lookup(self, within: np.ndarray, idx: np.ndarray, cls: np.ndarray) -> np.ndarray:
        """Per-class counts of the pixels ``idx`` (classes ``cls``) whose class bit is set."""
        flat = within.ravel()
        if self._nbytes == 1:
            v = flat[idx]
        else:
            v = flat[idx * self._nbytes + (cls >> 3)]
        hit = (v >> (cls & 7).astype(np.uint8)) & 1
        return np.bincount(cls[hit.astype(bool)], minlength=self._n)

    def _confusion(self, c: np.ndarray, which: str) -> np.ndarray:
        """(n+1, 256) int64 joint histogram: rows query id (n = void), columns candidate label."""
        n = self._n
        if c.size <= _CALCHIST_MAX_PIXELS:
            # measured at 1000x750: 2-D calcHist 1.5 ms vs code add + np.bincount 2.6 ms (+0.9 ms LUT)
            hist = cv2.calcHist([self._q_hist, c], [0, 1], None, [n + 1, 256], [0, n + 1, 0, 256])
            m = np.rint(hist).astype(np.int64)
        else:
            code = self._q_hist.astype(np.intp) * 256 + c
            m = np.bincount(code.ravel(), minlength=(n + 1) * 256).reshape(n + 1, 256)
        if m[:, n:VOID].any():
            bad = [int(v) for v in np.flatnonzero(m[:, n:VOID].sum(0)) + n]
            raise ValueError(f"{which} has labels {bad} outside 0..{n - 1} and VOID ({VOID})")
        return m

    def _score_checked(self, c: np.ndarray, which: str) -> tuple[float, float, float]:
        n = self._n
        m = self._confusion(c, which)
        conf = m[:n, :n]
        nq = conf.sum(axis=1)
        nc = conf.sum(axis=0)
        n_total = int(nq.sum())
        d, j = _region_scores(np.diagonal(conf).copy(), nq, nc, n_total)
        if n_total == 0:
            return d, j, 0.0
        # candidate restricted to the common valid domain (void where the query is void)
        c_joint = np.maximum(c, self._q_void255)
        c_idx = np.flatnonzero(_edge_boundary(c_joint))
        c_cls = c_joint.ravel()[c_idx].astype(np.intp)
        bc = np.bincount(c_cls, minlength=n)
        q_idx, q_cls, bq, q_within = self._q_side
        if m[:n, VOID].any():  # candidate void where the query is valid: restrict the query too
            q_joint = np.maximum(self._q, np.where(c == VOID, VOID, 0).astype(np.uint8))
            qb = _edge_boundary(q_joint)
            if np.count_nonzero(qb) != q_idx.size:  # (the restricted boundary is a subset)
                q_idx, q_cls, bq, q_within = self._query_side(q_joint)
        mc = self._lookup(q_within, c_idx, c_cls)
        c_within = _within_bits(c_idx, c_cls, self._shape, self._nbytes, self._m_max)
        mq = self._lookup(c_within, q_idx, q_cls)
        return d, j, _bf_from_counts(nq, nc, bq, bc, mq, mc)

    def _check_candidate(self, candidate: np.ndarray) -> np.ndarray:
        c = _as_uint8_labels(candidate, "candidate")
        if c.shape != self._shape:
            raise ValueError(f"query is {self._shape[0]}x{self._shape[1]} but candidate is {c.shape[0]}x{c.shape[1]}")
        return np.ascontiguousarray(c)

    def score(self, candidate: np.ndarray) -> Scores:
        """Dice, Jaccard and BF of one candidate label image (same shape as the query).

        >>> s = QueryScorer(np.array([[0, 0, 1, 1], [0, 0, 1, 1]], np.uint8), 2)
        >>> s.score(np.array([[0, 1, 1, 1], [0, 1, 1, 1]], np.uint8)).jaccard
        0.625
        """
        d, j, b = self._score_checked(self._check_candidate(candidate), "candidate")
        return Scores(dice=d, jaccard=j, bf=b)

    def score_many(self, candidates: np.ndarray) -> np.ndarray:
        """``(N, H, W)`` candidate label images -> ``(N, 3)`` float64 ``[dice, jaccard, bf]``.

        >>> s = QueryScorer(np.array([[0, 0, 1, 1], [0, 0, 1, 1]], np.uint8), 2)
        >>> s.score_many(np.zeros((2, 2, 4), np.uint8)).round(4).tolist()  # all class 0: bf 0
        [[0.6667, 0.5, 0.0], [0.6667, 0.5, 0.0]]
        """
        cs = _as_uint8_labels(candidates, "candidates", ndim=3)
        if cs.shape[1:] != self._shape:
            raise ValueError(
                f"query is {self._shape[0]}x{self._shape[1]} but candidates are {cs.shape[1]}x{cs.shape[2]}"
            )
        out = np.empty((cs.shape[0], 3), np.float64)
        for i in range(cs.shape[0]):
            out[i] = self._score_checked(np.ascontiguousarray(cs[i]), f"candidate {i}")
        return out
