"""The OSCP GeoPose protocol as its README defines it, for the tests: the strict JSON schema
transcribed from the README's TypeScript interfaces (``tests/data/geopose/``, source and
licence in ``tests/data/SOURCES.md``), and a client written from the same interfaces that
builds each protocol object from the keys it finds (as the protocol's own Python client does:
``GeoPoseAccuracy(**jdata["accuracy"])``), so an unknown key inside a protocol object fails it.

Every GeoPose answer the service tests receive through ``LiveServer.client()`` is validated
here (``check_answer``, an httpx response hook), and counted in ``VALIDATED``."""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass
from functools import lru_cache

from conftest import data_path

SCHEMA_PATH = data_path("geopose", "geopose_protocol.schema.json")
#: the routes whose 200 answers are GeoPose responses
GEOPOSE_ROUTES = ("/geopose", "/v1/localize", "/v1/localize/upload")
VALIDATED: Counter = Counter()


@lru_cache(maxsize=1)
def _validator():
    import jsonschema

    schema = json.loads(SCHEMA_PATH.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def schema_errors(doc: dict, definition: str | None = None) -> list[str]:
    """Every violation of the protocol schema (root: GeoPoseResp; or one of its ``$defs``)."""
    v = _validator()
    if definition is not None:
        v = v.evolve(schema={"$ref": f"#/$defs/{definition}", "$defs": v.schema["$defs"]})
    return [f"{'/'.join(map(str, e.absolute_path)) or '<root>'}: {e.message}" for e in v.iter_errors(doc)]


def validate_answer(doc: dict) -> None:
    errors = schema_errors(doc)
    assert not errors, "not a protocol GeoPoseResp: " + "; ".join(errors[:5])


def is_geopose_route(path: str) -> bool:
    return path in GEOPOSE_ROUTES or (path.startswith("/v1/sessions/") and path.endswith("/frames"))


def check_answer(response) -> None:
    """httpx response hook: a 200 answer of a GeoPose route must validate."""
    if response.status_code != 200 or not is_geopose_route(response.request.url.path):
        return
    response.read()
    validate_answer(response.json())
    VALIDATED[response.request.url.path.split("/")[-1] if "sessions" not in response.request.url.path else "frames"] += 1


# --- a client written from the README's interfaces ------------------------------------------------

@dataclass
class Position:
    lon: float
    lat: float
    h: float


@dataclass
class Quaternion:
    x: float
    y: float
    z: float
    w: float


@dataclass
class GeoPoseAccuracy:
    position: float
    orientation: float


@dataclass
class GeoPose:
    position: Position
    quaternion: Quaternion


@dataclass
class GeoPoseResp:
    id: str
    timestamp: float
    accuracy: GeoPoseAccuracy
    type: str
    geopose: GeoPose


def parse_geopose_resp(jdata: dict) -> GeoPoseResp:
    """Build the protocol's objects from the keys each JSON object holds (``Cls(**obj)``): a key the
    protocol does not define inside one of its objects is a TypeError, as in the protocol's client."""
    g = jdata["geopose"]
    geopose = GeoPose(position=Position(**g["position"]), quaternion=Quaternion(**g["quaternion"]))
    return GeoPoseResp(id=jdata["id"], timestamp=jdata["timestamp"], accuracy=GeoPoseAccuracy(**jdata["accuracy"]),
                       type=jdata["type"], geopose=geopose)
