"""The frame table (FRAMES.csv) as ``semvps update-model`` reads it.

Same columns as ``semvps track --frames`` (DESIGN.md "The frame table"): a header row;
``image`` (relative to the CSV's folder, or absolute), ``t_s``; a prior ``E,N[,U]`` (model
CRS) or ``lat,lon[,h]`` (WGS84); optional ``accuracy_m``, ``yaw_accuracy_deg``; IMU
``yaw_deg,pitch_deg,roll_deg``.  Odometry and any other columns are ignored here.

This is a stand-in for :mod:`semvps.track.frames` (the same :class:`Frame` fields); the two
should become one reader.  The difference that matters here: a row whose cells cannot be
read does not stop the table -- it becomes a :class:`Frame` with ``error`` set, and the
update reports it as skipped (a missing column or an empty table is still an error).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import SemvpsError

__all__ = ["FramesError", "Frame", "read_frames"]


class FramesError(SemvpsError):
    """A frame table that cannot be used at all (the message names the file and the column)."""


@dataclass(frozen=True)
class Frame:
    """One row: the image and the phone's prior.  ``labels`` (H, W) uint8 may stand in for
    ``image`` (library callers with images in memory); ``error`` marks a row that cannot be used."""

    index: int
    image: Path | None
    t_s: float = 0.0
    position_model: tuple[float, ...] | None = None
    latlon: tuple[float, ...] | None = None
    accuracy_m: float | None = None
    yaw_deg: float | None = None
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    yaw_accuracy_deg: float | None = None
    labels: np.ndarray | None = None
    error: str = ""
    image_text: str = ""

    @property
    def name(self) -> str:
        return self.image_text or (str(self.image) if self.image is not None else f"frame {self.index}")


def _num(text, path: Path, row: int, col: str, optional: bool) -> float | None:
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


def read_frames(path: str | Path) -> list[Frame]:
    """The rows of ``path`` in input order.  Raises :class:`FramesError` (one line naming the file
    and column) for an unreadable file, a missing column or a table without rows."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise FramesError(f"frame table {str(p)!r}: cannot read it ({getattr(e, 'strerror', None) or e})") from None
    reader = csv.DictReader(text.splitlines())
    header = [h.strip() for h in (reader.fieldnames or [])]
    if not header:
        raise FramesError(f"{p}: empty frame table (need a header with image, t_s and E,N or lat,lon)")
    reader.fieldnames = header
    have = set(header)
    missing = [c for c in ("image", "t_s") if c not in have]
    has_en, has_ll = {"E", "N"} <= have, {"lat", "lon"} <= have
    if not (has_en or has_ll):
        missing.append("E,N (or lat,lon)")
    if missing:
        raise FramesError(f"{p}: missing column(s) {', '.join(missing)} (have: {', '.join(header)})")
    frames: list[Frame] = []
    for i, r in enumerate(reader):
        row = i + 2  # the file's line number (header = 1)
        img = (r.get("image") or "").strip()
        ip = None if not img else (Path(img) if Path(img).is_absolute() else p.parent / img)
        try:
            if not img:
                raise FramesError(f"{p}: row {row}: column 'image' is empty")
            t = _num(r.get("t_s"), p, row, "t_s", optional=False)
            pos = ll = None
            if has_en and (r.get("E") or "").strip():
                pos = tuple(v for v in (_num(r.get("E"), p, row, "E", False), _num(r.get("N"), p, row, "N", False),
                                        _num(r.get("U"), p, row, "U", True)) if v is not None)
            elif has_ll:
                ll = tuple(v for v in (_num(r.get("lat"), p, row, "lat", False), _num(r.get("lon"), p, row, "lon", False),
                                       _num(r.get("h"), p, row, "h", True)) if v is not None)
            else:
                raise FramesError(f"{p}: row {row}: column 'E' is empty")
            acc = _num(r.get("accuracy_m"), p, row, "accuracy_m", True)
            yacc = _num(r.get("yaw_accuracy_deg"), p, row, "yaw_accuracy_deg", True)
            frames.append(Frame(i, ip, float(t), pos, ll, acc if acc and acc > 0 else None,  # 0 = not stated
                                _num(r.get("yaw_deg"), p, row, "yaw_deg", True),
                                _num(r.get("pitch_deg"), p, row, "pitch_deg", True) or 0.0,
                                _num(r.get("roll_deg"), p, row, "roll_deg", True) or 0.0,
                                yacc if yacc and yacc > 0 else None, image_text=img))
        except FramesError as e:
            frames.append(Frame(i, ip, error=str(e), image_text=img))
    if not frames:
        raise FramesError(f"{p}: empty frame table (no rows after the header)")
    return frames
