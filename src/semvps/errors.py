"""The project's exception classes, in one leaf module (it imports nothing from semvps).

Every input error is a :class:`SemvpsError`, itself a :class:`ValueError`: a caller that
catches ``ValueError`` (or one class below) keeps working.  Each message names the input
and the problem.  The modules that raise them re-export them (``semvps.geo.GeoError`` is
``semvps.errors.GeoError``).

The HTTP service's ``ServiceError`` (which carries a status and a code) and its
``Cancelled`` (control flow, not an input error) stay in :mod:`semvps.service.engine`.
"""

from __future__ import annotations

__all__ = [
    "SemvpsError",
    "GeoError",
    "QueryError",
    "ModelError",
    "RulesError",
    "DatabaseError",
    "LocalizeError",
    "RegionError",
    "FramesError",
    "SensorError",
    "BackendUnavailable",
    "SegmenterUnavailable",
    "UserError",
]


class SemvpsError(ValueError):
    """Base of the project's errors: an input (file, argument, environment) that cannot be used."""


class GeoError(SemvpsError):
    """A CRS or coordinate that cannot be used (names the value)."""


class QueryError(SemvpsError):
    """A query input that cannot be used; the message names the input and the problem."""


class ModelError(SemvpsError):
    """A city model (or an argument for it) that cannot be used; the message names the file and field."""


class RulesError(ModelError):
    """A rules file that cannot be used (names the file and the key)."""


class DatabaseError(SemvpsError):
    """A panorama DB (or an argument to build or open one) that cannot be used; the message says why."""


class LocalizeError(SemvpsError):
    """Bad localization input (names the problem)."""


class RegionError(SemvpsError):
    """A stated accuracy that no phone reports (<= 0, NaN, > 10 km)."""


class FramesError(SemvpsError):
    """A frame table (``--frames`` CSV) that cannot be used (names the file, row and column)."""


class SensorError(SemvpsError):
    """Sensor readings that give no orientation (zero vectors, degenerate geometry)."""


class BackendUnavailable(RuntimeError, SemvpsError):
    """The requested array backend cannot be used here (package or device missing)."""


class SegmenterUnavailable(ImportError, SemvpsError):
    """onnxruntime is not installed (the ``[onnx]`` extra)."""


class UserError(SemvpsError):
    """A command-line input that cannot be used (the CLI prints the message and exits with 2)."""
