"""The frame table (FRAMES.csv) as ``semvps update-model`` reads it: the one reader of
``semvps track --frames`` (:mod:`semvps.track.frames`), with unreadable rows reported in
place (``bad_rows="report"``) so the update skips them and runs the rest.  Odometry and any
other columns are ignored here."""

from __future__ import annotations

from pathlib import Path

from ..track.frames import Frame, FramesError, read_frames as _read_frames

__all__ = ["FramesError", "Frame", "read_frames"]


def read_frames(path: str | Path) -> list[Frame]:
    """The rows of ``path`` in input order; a row that cannot be read has ``error`` set.
    Raises :class:`FramesError` (one line naming the file and column) for an unreadable
    file, a missing column or a table without rows."""
    return _read_frames(path, bad_rows="report", odometry=False)
