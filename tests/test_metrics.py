"""Tests of semvps.metrics: MATLAB bfscore reference values, the paper's eq. 9-18, QueryScorer."""

from __future__ import annotations

import doctest
import math
import os
import re
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

import semvps.metrics
from semvps.classes import VOID
from semvps.metrics import (
    QueryScorer,
    Scores,
    bfscore_per_class,
    boundary_f1,
    default_bf_threshold_px,
    dice,
    jaccard,
)

from conftest import DATA_DIR

REFERENCE_ENV = "SEMVPS_REFERENCE_DIR"


def reference_path(*parts: str) -> Path:
    """``tests/data/reference/<parts>`` (or under ``$SEMVPS_REFERENCE_DIR``).

    Raises FileNotFoundError naming the path when it is missing, so a test that needs the
    reference data fails (never skips) with a message saying where it looked.
    """
    base = Path(os.environ.get(REFERENCE_ENV) or DATA_DIR / "reference")
    path = base.joinpath(*parts)
    if not path.exists():
        raise FileNotFoundError(
            f"reference data not found: {path} (tests/data is part of the repository; or set {REFERENCE_ENV})"
        )
    return path


def load_png(name: str) -> np.ndarray:
    from PIL import Image

    with Image.open(reference_path("bfscore", name)) as im:
        return np.array(im)


def piecewise(rng: np.random.Generator, h: int, w: int, n: int, cells: int = 12, void_frac: float = 0.0) -> np.ndarray:
    """Random piecewise-constant label image (nearest of a few random seeds), optional void blobs."""
    pts = rng.random((cells, 2)) * (h, w)
    lab = rng.integers(0, n, cells)
    yy, xx = np.mgrid[0:h, 0:w]
    d = (yy[..., None] - pts[:, 0]) ** 2 + (xx[..., None] - pts[:, 1]) ** 2
    img = lab[d.argmin(-1)].astype(np.uint8)
    if void_frac:
        vpts = rng.random((3, 2)) * (h, w)
        rad = void_frac * min(h, w)
        for vy, vx in vpts:
            img[(yy - vy) ** 2 + (xx - vx) ** 2 < rad**2] = VOID
    return img


def all_scores(q, c, n, t=None) -> tuple[float, float, float]:
    return dice(q, c, n), jaccard(q, c, n), boundary_f1(q, c, n, t)


# ------------------------------------------------------------------ reference data


def test_reference_path_names_missing_path(monkeypatch, tmp_path):
    missing = tmp_path / "no" / "such" / "dir"
    monkeypatch.setenv(REFERENCE_ENV, str(missing))
    with pytest.raises(FileNotFoundError, match=re.escape(str(missing / "bfscore" / "gt_1.png"))):
        load_png("gt_1.png")


MATLAB = {
    # (pred, gt): (per-class MATLAB bfscore at 2 px, NaN classes, mean of the non-NaN ones)
    ("crf_1.png", "gt_1.png"): (
        {2: 0.6861, 4: 0.7343, 9: 0.7076, 10: 0.8700, 11: 0.6437, 12: 0.9324, 13: 1.0000, 14: 0.3448, 15: 0.9863},
        set(),
        0.7672,
    ),
    ("pred_0.png", "gt_0.png"): (
        {2: 0.7114, 3: 0.6259, 7: 0.1463, 8: 0.7828, 9: 0.8175, 15: 0.6070, 17: 0.7602},
        {1, 10, 18},
        0.6359,
    ),
}


@pytest.fixture(scope="module")
def matlab_results() -> dict[tuple[str, str], dict[int, float]]:
    return {(p, g): bfscore_per_class(load_png(p), load_png(g), threshold_px=2) for p, g in MATLAB}


@pytest.mark.parametrize(
    "pair,cls", [(pair, cls) for pair, (vals, _, _) in MATLAB.items() for cls in sorted(vals)], ids=str
)
def test_bfscore_matches_matlab_per_class(matlab_results, pair, cls):
    assert round(matlab_results[pair][cls], 4) == MATLAB[pair][0][cls]


@pytest.mark.parametrize("pair", list(MATLAB), ids=str)
def test_bfscore_matches_matlab_classes_nan_and_mean(matlab_results, pair):
    vals, nan_classes, mean = MATLAB[pair]
    got = matlab_results[pair]
    assert set(got) == set(vals) | nan_classes  # class 0 skipped
    assert {k for k, v in got.items() if math.isnan(v)} == nan_classes
    assert round(float(np.nanmean(list(got.values()))), 4) == mean


def test_bfscore_ignore_and_threshold_strictness():
    gt = np.zeros((8, 8), np.uint8)
    gt[:, 4:] = 1
    pred = np.zeros((8, 8), np.uint8)
    pred[:, 6:] = 1  # every boundary pixel 2 px from the other boundary
    assert bfscore_per_class(pred, gt, 2) == {1: 0.0}
    assert bfscore_per_class(pred, gt, 2.01) == {1: 1.0}
    assert bfscore_per_class(pred, gt, 2.01, ignore=()) == {0: 1.0, 1: 1.0}
    with pytest.raises(ValueError, match="gt is 8x8 but pred is 8x7"):
        bfscore_per_class(pred[:, :7], gt, 2)


# ------------------------------------------------------- eq. 9-14 by hand (4x4)

Q4 = np.array([[0, 0, 0, 1], [0, 0, 0, 1], [0, 0, 1, 1], [0, 0, 1, 1]], np.uint8)
C4 = np.array([[0, 0, 1, 1], [0, 0, 1, 1], [0, 0, 1, 1], [0, 0, 1, 1]], np.uint8)


def test_dice_jaccard_by_hand():
    # query: |q0| = 10, |q1| = 6; candidate: |c0| = 8, |c1| = 8; |q0∩c0| = 8, |q1∩c1| = 6; N = 16
    w0, w1 = Fraction(8, 16), Fraction(8, 16)
    d = Fraction(8) / (Fraction(1, 2) * (10 + 8)) * w0 + Fraction(6) / (Fraction(1, 2) * (6 + 8)) * w1
    j = Fraction(8, 10) * w0 + Fraction(6, 8) * w1
    assert d == Fraction(55, 63) and j == Fraction(31, 40)
    assert dice(Q4, C4, 2) == pytest.approx(float(d), abs=1e-15)
    assert jaccard(Q4, C4, 2) == pytest.approx(float(j), abs=1e-15)
    s = QueryScorer(Q4, 2).score(C4)
    assert (s.dice, s.jaccard) == (dice(Q4, C4, 2), jaccard(Q4, C4, 2))


def test_dice_jaccard_by_hand_with_void():
    q = Q4.copy()
    q[0, 0] = VOID  # that pixel leaves both images: N = 15, |q0| = 9, |c0| = 7, |q0∩c0| = 7
    w0, w1 = Fraction(7, 15), Fraction(8, 15)
    d = Fraction(7) / (Fraction(1, 2) * (9 + 7)) * w0 + Fraction(6) / (Fraction(1, 2) * (6 + 8)) * w1
    j = Fraction(7, 9) * w0 + Fraction(6, 8) * w1
    assert dice(q, C4, 2) == pytest.approx(float(d), abs=1e-15)
    assert jaccard(q, C4, 2) == pytest.approx(float(j), abs=1e-15)
    # the same void in the candidate instead gives the same numbers (only both-valid pixels count)
    c = C4.copy()
    c[0, 0] = VOID
    assert dice(Q4, c, 2) == pytest.approx(float(d), abs=1e-15)
    assert jaccard(Q4, c, 2) == pytest.approx(float(j), abs=1e-15)
    assert QueryScorer(q, 2).score(C4) == Scores(dice(q, C4, 2), jaccard(q, C4, 2), boundary_f1(q, C4, 2))


def test_class_absent_from_both_contributes_nothing():
    assert dice(Q4, C4, 2) == dice(Q4, C4, 6)
    assert jaccard(Q4, C4, 2) == jaccard(Q4, C4, 6)
    assert boundary_f1(Q4, C4, 2, 1.5) == boundary_f1(Q4, C4, 6, 1.5)


# ------------------------------------------------------------ identical / disjoint


@pytest.mark.parametrize("void_frac", [0.0, 0.15])
def test_identical_images_score_one(void_frac):
    rng = np.random.default_rng(3)
    q = piecewise(rng, 40, 50, 6, void_frac=void_frac)
    c = q.copy()
    if void_frac:
        c[q == VOID] = 2  # whatever the candidate has under the query's void
    for t in (None, 1.0, 3.0):
        d, j, b = all_scores(q, c, 6, t)
        assert d == pytest.approx(1.0, abs=1e-12) and j == pytest.approx(1.0, abs=1e-12) and b == 1.0
        s = QueryScorer(q, 6, t).score(c)
        assert (s.dice, s.jaccard, s.bf) == (d, j, b)


def test_single_class_identical_images_score_one():
    q = np.full((5, 7), 3, np.uint8)
    assert all_scores(q, q, 6) == (1.0, 1.0, 1.0)
    assert QueryScorer(q, 6).score(q) == Scores(1.0, 1.0, 1.0)


def test_disjoint_classes_score_zero():
    rng = np.random.default_rng(4)
    q = piecewise(rng, 30, 30, 2)  # classes 0, 1
    c = piecewise(rng, 30, 30, 2) + 2  # classes 2, 3
    assert all_scores(q, c, 4) == (0.0, 0.0, 0.0)
    assert QueryScorer(q, 4).score(c) == Scores(0.0, 0.0, 0.0)
    assert all_scores(np.zeros((4, 4), np.uint8), np.ones((4, 4), np.uint8), 2) == (0.0, 0.0, 0.0)


def test_all_void_or_empty_scores_zero():
    v = np.full((6, 6), VOID, np.uint8)
    c = Q4.repeat(2, 0).repeat(2, 1)[:6, :6]
    for a, b in ((v, c), (c, v), (v, v)):
        assert all_scores(a, b, 2) == (0.0, 0.0, 0.0)
        assert QueryScorer(a, 2).score(b) == Scores(0.0, 0.0, 0.0)
    empty = np.zeros((0, 0), np.uint8)
    assert (dice(empty, empty, 2), jaccard(empty, empty, 2)) == (0.0, 0.0)


# ------------------------------------------------------------------- eq. 15-18


def edge_image(h: int, w: int, col: int) -> np.ndarray:
    img = np.zeros((h, w), np.uint8)
    img[:, col:] = 1
    return img


@pytest.mark.parametrize("t", [1.0, 2.0, 2.5, 3.0, 3.0001])
@pytest.mark.parametrize("d", [0, 1, 2, 3, 4])
def test_threshold_is_strict(d, t):
    # every boundary pixel of the candidate is exactly d px from the query's (and back)
    q = edge_image(12, 20, 8)
    c = edge_image(12, 20, 8 + d)
    want = 1.0 if d < t else 0.0
    assert boundary_f1(q, c, 2, t) == want
    assert QueryScorer(q, 2, t).score(c).bf == want


def test_default_threshold():
    assert default_bf_threshold_px(750, 1000) == pytest.approx(9.375)
    assert default_bf_threshold_px(188, 250) == pytest.approx(0.0075 * math.hypot(188, 250))
    with pytest.raises(ValueError, match="positive"):
        default_bf_threshold_px(0, 10)
    # at 1000x750 the default is 9.375 px: a 9 px shift matches, a 10 px one does not
    q = edge_image(750, 1000, 500)
    s = QueryScorer(q, 2)
    assert s.score(edge_image(750, 1000, 509)).bf == 1.0
    assert s.score(edge_image(750, 1000, 510)).bf == 0.0
    assert boundary_f1(q, edge_image(750, 1000, 509), 2) == 1.0
    assert boundary_f1(q, edge_image(750, 1000, 510), 2) == 0.0


def test_bf_by_hand_with_class_in_one_image():
    q = edge_image(6, 8, 4)
    c = q.copy()
    c[0:2, 0:2] = 2  # a class only the candidate has, inside class 0
    # class 0: candidate boundary = column 3 (6 px) + (0,2), (1,2), (2,0), (2,1); query = column 3.
    # At 1.5 px (d² <= 2): column 3 and (0,2), (1,2) match, (2,0), (2,1) do not -> P = 8/10, R = 1.
    f0 = 2 * 0.8 * 1.0 / 1.8
    want = (f0 + 1.0 + 0.0) / 3  # class 1 identical, class 2 present in one image only -> 0
    assert boundary_f1(q, c, 3, 1.5) == pytest.approx(want, abs=1e-15)
    assert QueryScorer(q, 3, 1.5).score(c).bf == boundary_f1(q, c, 3, 1.5)


def test_void_blob_creates_no_boundary():
    q = edge_image(20, 20, 10)
    c = q.copy()
    q[3:8, 2:6] = VOID  # a "car" masked in the photo inside class 0
    q[12:16, 12:18] = VOID  # and one inside class 1
    assert boundary_f1(q, c, 2, 1.0) == 1.0
    assert QueryScorer(q, 2, 1.0).score(c).bf == 1.0
    q[8:12, 8:12] = VOID  # a blob over the edge: the edge left visible still matches exactly
    assert boundary_f1(q, c, 2, 1.0) == 1.0
    assert QueryScorer(q, 2, 1.0).score(c).bf == 1.0


@pytest.mark.parametrize("seed", range(4))
def test_pixels_under_void_change_nothing(seed):
    rng = np.random.default_rng(seed)
    q = piecewise(rng, 30, 40, 6, void_frac=0.2)
    c = piecewise(rng, 30, 40, 6, void_frac=0.1 if seed % 2 else 0.0)
    c2 = c.copy()
    under = q == VOID
    c2[under] = rng.integers(0, 6, int(under.sum()))
    c2[under & (rng.random(q.shape) < 0.3)] = VOID
    q2 = q.copy()
    under_c = c == VOID
    q2[under_c] = rng.integers(0, 6, int(under_c.sum()))
    for t in (None, 2.0, 4.5):
        base = all_scores(q, c, 6, t)
        assert all_scores(q, c2, 6, t) == base
        assert all_scores(q2, c, 6, t) == base
        assert tuple(QueryScorer(q, 6, t).score_many(np.stack([c, c2]))[1]) == base


# ------------------------------------------------------ QueryScorer == functions


def random_pair(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    h, w = (int(v) for v in rng.integers(4, 48, 2))
    if rng.random() < 0.5:
        q = piecewise(rng, h, w, n, void_frac=float(rng.choice([0.0, 0.15])))
        c = piecewise(rng, h, w, n, void_frac=float(rng.choice([0.0, 0.0, 0.1])))
    else:  # noisy: many tiny regions
        q = rng.integers(0, n, (h, w)).astype(np.uint8)
        c = q.copy()
        c[rng.random((h, w)) < 0.3] = rng.integers(0, n)
        q[rng.random((h, w)) < 0.05] = VOID
        c[rng.random((h, w)) < 0.05] = VOID
    return q, c


@pytest.mark.parametrize("n", [1, 2, 6, 9, 17])
@pytest.mark.parametrize("dilation", [True, False], ids=["dilation", "distance-transform"])
def test_scorer_identical_to_functions(n, dilation, monkeypatch):
    if not dilation:
        monkeypatch.setattr(semvps.metrics, "_MAX_DILATION_RADIUS", 0)
    rng = np.random.default_rng(100 + n)
    for _ in range(12):
        q, c = random_pair(rng, n)
        t = [None, 0.5, 1.0, 1.5, 2.0, 3.3, 7.0, 40.0][int(rng.integers(0, 8))]
        want = all_scores(q, c, n, t)
        scorer = QueryScorer(q, n, t)
        assert scorer.score(c) == Scores(*want)
        many = scorer.score_many(np.stack([c, q, c]))
        assert many.dtype == np.float64 and many.shape == (3, 3)
        assert tuple(many[0]) == want and tuple(many[2]) == want
        assert tuple(many[1]) == all_scores(q, q, n, t)


def test_scorer_accepts_other_integer_dtypes():
    rng = np.random.default_rng(7)
    q, c = random_pair(rng, 6)
    s = QueryScorer(q.astype(np.int64), 6, 2.0)
    assert s.score(c.astype(np.int32)) == QueryScorer(q, 6, 2.0).score(c)
    assert s.shape == q.shape and s.n_classes == 6


# ------------------------------------------------------------------- validation


def test_shape_mismatch_is_named():
    s = QueryScorer(np.zeros((750, 1000), np.uint8), 6)
    with pytest.raises(ValueError, match="query is 750x1000 but candidate is 188x250"):
        s.score(np.zeros((188, 250), np.uint8))
    with pytest.raises(ValueError, match="query is 750x1000 but candidates are 188x250"):
        s.score_many(np.zeros((2, 188, 250), np.uint8))
    with pytest.raises(ValueError, match="query is 4x4 but candidate is 4x3"):
        dice(Q4, C4[:, :3], 2)
    with pytest.raises(ValueError, match=r"\(N, H, W\)"):
        s.score_many(np.zeros((750, 1000), np.uint8))
    with pytest.raises(ValueError, match=r"2-D label array"):
        s.score(np.zeros((1, 750, 1000), np.uint8))


def test_bad_labels_and_dtypes_are_named():
    s = QueryScorer(Q4, 2)
    bad = C4.copy()
    bad[0, 0] = 7
    with pytest.raises(ValueError, match=r"candidate has labels \[7\] outside 0..1"):
        s.score(bad)
    with pytest.raises(ValueError, match=r"candidate 1 has labels \[7\]"):
        s.score_many(np.stack([C4, bad]))
    with pytest.raises(ValueError, match=r"query has labels \[7\]"):
        QueryScorer(bad, 2)
    with pytest.raises(ValueError, match=r"candidate has labels \[7\]"):
        jaccard(Q4, bad, 2)
    with pytest.raises(ValueError, match="dtype float64"):
        s.score(C4.astype(np.float64))
    with pytest.raises(ValueError, match="outside 0..255"):
        s.score(C4.astype(np.int32) - 1)
    with pytest.raises(ValueError, match="n_classes"):
        QueryScorer(Q4, 0)
    with pytest.raises(ValueError, match="n_classes"):
        dice(Q4, C4, 256)
    with pytest.raises(ValueError, match="threshold_px"):
        QueryScorer(Q4, 2, threshold_px=0)
    with pytest.raises(ValueError, match="threshold_px"):
        boundary_f1(Q4, C4, 2, threshold_px=float("nan"))


# ---------------------------------------------------------------------- doctests


def test_docstring_examples():
    result = doctest.testmod(semvps.metrics, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 10
    assert result.failed == 0


def test_huge_threshold_matches_everything():
    q = edge_image(10, 30, 3)
    c = edge_image(10, 30, 25)
    assert boundary_f1(q, c, 2, 1e300) == 1.0
    assert QueryScorer(q, 2, 1e300).score(c).bf == 1.0
    assert bfscore_per_class(c, q, 1e300) == {1: 1.0}
