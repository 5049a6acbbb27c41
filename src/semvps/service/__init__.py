"""HTTP localization service: OSCP GeoPose requests in, GeoPose + accuracy out, and a viewer.

Optional extra ``semvps[service]`` (FastAPI, uvicorn, python-multipart, fastapi-offline for
an offline ``/docs``). Start it with ``semvps serve --model synthetic:street:2`` or
``python -m semvps.service --model ...``; build the app in code with
:func:`semvps.service.app.create_app`. Nothing is loaded at import time.
"""

from __future__ import annotations

__all__ = ["create_app", "serve"]


def __getattr__(name):
    if name == "create_app":
        from .app import create_app

        return create_app
    if name == "serve":
        from .server import serve

        return serve
    raise AttributeError(name)
