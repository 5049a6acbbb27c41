"""Sequences: localize a walk, a drive or a photo burst, not only one photo (issue 14, paper §5.2).

``read_frames`` (the FRAMES.csv table), ``track`` (per-frame search in the predicted
region + a forward filter and a backward smoother over the per-frame likelihood maps),
``TrackResult.to_json()`` (the ``semvps track`` OUT.json).  The design and its measurements
are in :mod:`semvps.track.filter`'s docstring.
"""

from __future__ import annotations

from .frames import Frame, FramesError, read_frames
from .filter import FrameObservation, MotionParams, forward_backward
from .run import TrackOptions, TrackResult, track

__all__ = ["Frame", "FramesError", "read_frames", "FrameObservation", "MotionParams", "forward_backward",
           "TrackOptions", "TrackResult", "track"]
