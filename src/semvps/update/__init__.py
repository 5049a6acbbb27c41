"""The model learns from the photos (issue 15): evidence per surface from localized queries,
a decision rule with the current label as prior, and the updated model written back.

``update_model`` (:mod:`.run`) is the library call over a frame table;
``EvidenceAccumulator`` (:mod:`.accumulate`) the same evidence fed one localized view at a
time (the service's ``--learn``); ``update_model_command`` (:mod:`.cli`)
the ``semvps update-model`` command; :mod:`.evidence` and :mod:`.decide` state the rules.
"""

from __future__ import annotations

from .accumulate import EvidenceAccumulator
from .decide import Change, DecisionRule, decide
from .evidence import Evidence, EvidenceParams, ViewEvidence, align_pose, view_evidence, view_weight
from .frames import Frame, FramesError, read_frames
from .run import UpdateResult, update_model
from .write import updated_scene, write_cityjson, write_obj

__all__ = ["EvidenceAccumulator", "Change", "DecisionRule", "decide", "Evidence", "EvidenceParams", "ViewEvidence",
           "align_pose", "view_evidence", "view_weight", "Frame", "FramesError", "read_frames", "UpdateResult", "update_model",
           "updated_scene", "write_cityjson", "write_obj"]
