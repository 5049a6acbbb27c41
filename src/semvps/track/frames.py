"""The frame table of ``semvps track --frames`` (DESIGN.md "The frame table").

CSV with a header row.  Required: ``image`` (path relative to the CSV's folder, or
absolute), ``t_s``, and a prior position, either ``E,N`` (model CRS, optional ``U``) or
``lat,lon`` (WGS84, optional ``h``).  Optional: ``accuracy_m`` (68 % horizontal radius),
IMU ``yaw_deg,pitch_deg,roll_deg`` (``yaw_accuracy_deg``), odometry
``odom_x,odom_y,odom_z,odom_yaw_deg``.  Extra columns are ignored.

Odometry convention: a pose in the odometry's own gravity-aligned frame (ARCore/ARKit
world frame, z up), ``odom_yaw_deg`` the camera heading measured like ``yaw_deg``
(clockwise from the odometry frame's +y axis).  Its origin, its yaw offset to grid north
(``theta = yaw_world - odom_yaw``), its scale (a few %) are unknown to the caller: the
filter estimates them.  A vector of azimuth ``a`` in the odometry frame has azimuth
``a + theta`` in the world.  Rows without odometry (empty cells) are allowed.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import SemvpsError

__all__ = ["FramesError", "Frame", "read_frames", "REQUIRED_ALWAYS"]

REQUIRED_ALWAYS = ("image", "t_s")
_ODOM = ("odom_x", "odom_y", "odom_z", "odom_yaw_deg")


class FramesError(SemvpsError):
    """A frame table that cannot be used (the message names the file, row and column)."""


@dataclass(frozen=True)
class Frame:
    """One row of the frame table (``image`` resolved to a path; None = absent cell)."""

    index: int  # 0-based row index (input order)
    image: Path
    t_s: float = 0.0
    position_model: tuple[float, ...] | None = None  # (E, N[, U]) model CRS
    latlon: tuple[float, ...] | None = None  # (lat, lon[, h]) WGS84
    accuracy_m: float | None = None
    yaw_deg: float | None = None
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    yaw_accuracy_deg: float | None = None
    odom: tuple[float, float, float, float] | None = None  # (x, y, z, yaw_deg) in the odometry frame
    image_text: str = ""  # the cell as written
    labels: np.ndarray | None = None  # (H, W) uint8 in place of ``image`` (library callers with images in memory)
    error: str = ""  # a row that cannot be used (``read_frames(bad_rows="report")``): why

    @property
    def has_odometry(self) -> bool:
        return self.odom is not None

    @property
    def name(self) -> str:
        return self.image_text or (str(self.image) if self.image is not None else f"frame {self.index}")


def bad_frame(index: int, image: Path | None, error: str, image_text: str = "") -> Frame:
    """A row that cannot be used, kept in its place so the batch reports it and runs the rest."""
    return Frame(index, image, math.nan, None, None, None, None, 0.0, 0.0, None, None, image_text, None, error)


def _num(text: str | None, path: Path, row: int, col: str, *, optional: bool) -> float | None:
    t = (text or "").strip()
    if not t:
        if optional:
            return None
        raise FramesError(f"{path}: row {row}: column {col!r} is empty")
    try:
        v = float(t)
    except ValueError:
        raise FramesError(f"{path}: row {row}: column {col!r} = {t!r} is not a number") from None
    if not math.isfinite(v):
        raise FramesError(f"{path}: row {row}: column {col!r} = {t!r} is not finite")
    return v


def read_frames(path: str | Path, *, bad_rows: str = "error", odometry: bool = True) -> list[Frame]:
    """The rows of a FRAMES.csv in input order; raises :class:`FramesError` (one line) when the
    file is unreadable, has no rows or required columns are missing.  A row whose cells cannot
    be read raises too with ``bad_rows="error"``; with ``"report"`` it becomes a Frame with
    ``error`` set (the batch reports it and the rest runs).  ``odometry=False`` ignores the
    odometry columns (``semvps update-model``)."""
    if bad_rows not in ("error", "report"):
        raise ValueError(f"bad_rows must be 'error' or 'report', got {bad_rows!r}")
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except OSError as e:
        raise FramesError(f"frame table {str(p)!r}: cannot read it ({e.strerror or e})") from None
    reader = csv.DictReader(text.splitlines())
    header = [h.strip() for h in (reader.fieldnames or [])]
    if not header:
        raise FramesError(f"{p}: empty frame table (no header row: need columns image, t_s and E,N or lat,lon)")
    reader.fieldnames = header
    have = set(header)
    missing = [c for c in REQUIRED_ALWAYS if c not in have]
    has_en, has_ll = {"E", "N"} <= have, {"lat", "lon"} <= have
    if not (has_en or has_ll):
        missing.append("E,N (or lat,lon)")
    if missing:
        raise FramesError(f"{p}: missing required column(s) {', '.join(missing)} (have: {', '.join(header)})")
    partial = [c for c in _ODOM if c in have] if odometry else []
    if partial and len(partial) < 4:
        raise FramesError(f"{p}: odometry needs all of {', '.join(_ODOM)}; missing {', '.join(c for c in _ODOM if c not in have)}")
    frames: list[Frame] = []
    for i, r in enumerate(reader):
        try:
            frames.append(_row(p, i, r, has_en, has_ll, partial))
        except FramesError as e:
            if bad_rows == "error":
                raise
            img = (r.get("image") or "").strip()
            frames.append(bad_frame(i, (Path(img) if Path(img).is_absolute() else p.parent / img) if img else None, str(e), img))
    if not frames:
        raise FramesError(f"{p}: empty frame table (no frame rows after the header)")
    good = [f for f in frames if not f.error]
    ts = [f.t_s for f in good]
    if any(b < a for a, b in zip(ts, ts[1:])):
        k = next(j for j in range(1, len(ts)) if ts[j] < ts[j - 1])
        raise FramesError(f"{p}: row {good[k].index + 2}: column 't_s' goes back in time ({ts[k]:g} after {ts[k - 1]:g})")
    return frames


def _row(p: Path, i: int, r: dict, has_en: bool, has_ll: bool, partial: list[str]) -> Frame:
    row = i + 2  # the file's line number (header = 1)
    img = (r.get("image") or "").strip()
    if not img:
        raise FramesError(f"{p}: row {row}: column 'image' is empty")
    ip = Path(img)
    ip = ip if ip.is_absolute() else p.parent / ip
    t = _num(r.get("t_s"), p, row, "t_s", optional=False)
    pos = ll = None
    if has_en and (r.get("E") or "").strip():
        pos = tuple(v for v in (_num(r.get("E"), p, row, "E", optional=False), _num(r.get("N"), p, row, "N", optional=False),
                                _num(r.get("U"), p, row, "U", optional=True)) if v is not None)
    elif has_ll:
        ll = tuple(v for v in (_num(r.get("lat"), p, row, "lat", optional=False), _num(r.get("lon"), p, row, "lon", optional=False),
                               _num(r.get("h"), p, row, "h", optional=True)) if v is not None)
    else:
        raise FramesError(f"{p}: row {row}: column 'E' is empty")
    acc = _num(r.get("accuracy_m"), p, row, "accuracy_m", optional=True)
    if acc is not None and acc <= 0:
        acc = None  # 0 = "not stated" (DESIGN.md), never "exact"
    yacc = _num(r.get("yaw_accuracy_deg"), p, row, "yaw_accuracy_deg", optional=True)
    if yacc is not None and yacc <= 0:
        yacc = None
    odom = None
    if partial:
        vals = [_num(r.get(c), p, row, c, optional=True) for c in _ODOM]
        if all(v is not None for v in vals):
            odom = tuple(float(v) for v in vals)
        elif any(v is not None for v in vals):
            raise FramesError(f"{p}: row {row}: odometry cells must be all given or all empty "
                              f"(empty: {', '.join(c for c, v in zip(_ODOM, vals) if v is None)})")
    return Frame(i, ip, float(t), pos, ll, acc, _num(r.get("yaw_deg"), p, row, "yaw_deg", optional=True),
                 _num(r.get("pitch_deg"), p, row, "pitch_deg", optional=True) or 0.0,
                 _num(r.get("roll_deg"), p, row, "roll_deg", optional=True) or 0.0, yacc, odom, img)
