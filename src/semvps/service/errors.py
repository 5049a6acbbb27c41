"""The service's typed errors: an input problem with its HTTP status and code, and a cancelled search."""

from __future__ import annotations

__all__ = ["ServiceError", "Cancelled", "unprocessable"]


class ServiceError(Exception):
    """An input problem with its HTTP status and a machine-readable code."""

    def __init__(self, status: int, code: str, message: str):
        super().__init__(message)
        self.status = int(status)
        self.code = code
        self.message = message


class Cancelled(Exception):
    """Raised from the search's progress callback when the request timed out or the server stops."""


def unprocessable(msg: str, code: str = "invalid_input") -> ServiceError:
    return ServiceError(422, code, msg)
