"""Request and response models of the HTTP service (pydantic v2).

The request follows the OSCP GeoPose protocol request (``GeoPoseReq``: ``id``,
``timestamp``, ``type``, ``sensors``, ``sensorReadings`` with ``cameraReadings`` and
``geolocationReadings``, optional ``priorPoses``); unknown fields are ignored, as an OSCP
client may send more (``privacy``, ``wifiReadings``, ...). semvps adds:

* ``sensorReadings.orientationReadings``: ``{yaw, pitch, roll}`` of the camera, degrees,
  yaw = heading of the optical axis clockwise from true north (see :mod:`semvps.frames`
  for pitch and roll);
* ``sensorReadings.gravityReadings`` (Android ``TYPE_GRAVITY``, device frame) with
  ``headingReadings`` (compass heading of the optical axis, true north); the OSCP
  ``accelerometerReadings`` stand in for gravity when the device is at rest, and with the
  OSCP ``magnetometerReadings`` give a tilt-compensated heading (:mod:`.sensors`);
* top-level options ``preset``, ``scorer``, ``palette``, ``unknown``, ``working_width_px``,
  ``image_kind`` (``labels`` or ``photo`` with a server-side segmenter), ``visualize``.

Accuracies of 0 (what OSCP clients send for "unknown") or absent mean "not stated". No
orientation reading at all means a compass-free search (the full circle of yaw). Every
number must be finite (NaN / Infinity are refused with 422).
"""

from __future__ import annotations

import typing
from typing import Any, Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

_NUM = 1e9  # bound for free-form numbers (timestamps aside)
_MAX_ACCURACY_M = 10_000.0  # semvps.search.region.MAX_ACCURACY_M
#: OSCP timestamps: milliseconds since the Unix epoch (some clients send an ISO string)
Timestamp = Optional[Union[float, str]]


def _admits(annotation, kind) -> bool:
    """Whether a field's type takes a JSON value of Python type ``kind`` (itself, Any, or a union /
    container holding one)."""
    if annotation is kind or annotation is Any:
        return True
    return any(_admits(a, kind) for a in typing.get_args(annotation))


def _admits_bool(annotation) -> bool:
    """Whether a field's type takes a JSON boolean (bool, Any, or a union / container holding one)."""
    return _admits(annotation, bool)


def _numeric(annotation) -> bool:
    return _admits(annotation, float) or _admits(annotation, int)


def _list_item(annotation):
    """The item type of the list in ``annotation`` (``Optional[list[float]]`` -> float), else None."""
    if typing.get_origin(annotation) is list:
        args = typing.get_args(annotation)
        return args[0] if args else Any
    for a in typing.get_args(annotation):
        item = _list_item(a)
        if item is not None:
            return item
    return None


def _check_number(name: str, v, annotation) -> None:
    """JSON ``true`` is not the number 1 and ``"1.5"`` is not 1.5 (pydantic's lax mode takes both)."""
    if isinstance(v, bool) and not _admits(annotation, bool):
        raise ValueError(f"{name} must not be a boolean")
    if isinstance(v, str) and _numeric(annotation) and not _admits(annotation, str):
        raise ValueError(f"{name} must be a number, not a string")


class _In(BaseModel):
    model_config = ConfigDict(extra="ignore", allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_boolean_for_a_number(cls, v, info: ValidationInfo):
        """Booleans and numeric strings are refused for numbers, in lists too (``size: [true, true]``)."""
        f = cls.model_fields.get(info.field_name)
        if f is None:
            return v
        _check_number(info.field_name, v, f.annotation)
        if isinstance(v, list):
            item = _list_item(f.annotation)
            if item is not None:
                for i, x in enumerate(v):
                    _check_number(f"{info.field_name}[{i}]", x, item)
        return v


class _Out(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=True)


# --- request ----------------------------------------------------------------------------


class Sensor(_In):
    id: str = Field(max_length=128)
    type: str = Field(max_length=64, description="camera | geolocation | orientation | gravity | heading | accelerometer | ...")
    name: Optional[str] = Field(None, max_length=256)
    model: Optional[str] = Field(None, max_length=256)


class CameraParams(_In):
    model: Optional[str] = Field(
        None, max_length=32,
        description="PINHOLE [fx, fy, cx, cy] | SIMPLE_PINHOLE [f, cx, cy] | SIMPLE_RADIAL [f, cx, cy, k] | "
                    "RADIAL [f, cx, cy, k1, k2] | OPENCV [fx, fy, cx, cy, k1, k2, p1, p2] | UNKNOWN_CAMERA",
    )
    modelParams: Optional[list[float]] = Field(None, max_length=16, description="pixels, for the image size (or `size`)")
    fov_deg: Optional[float] = Field(None, gt=0, lt=180, description="semvps: diagonal field of view instead of modelParams")


class ImageOrientation(_In):
    mirrored: bool = False
    rotation: float = Field(0.0, ge=-_NUM, le=_NUM)


class CameraReading(_In):
    timestamp: Timestamp = Field(None, description="ms since the Unix epoch")
    sensorId: Optional[str] = Field(None, max_length=128)
    sequenceNumber: Optional[int] = None
    imageFormat: str = Field("PNG", max_length=16,
                             description="PNG (label image), JPG (lossy: a warning), GRAY8 (raw class ids, needs size), "
                                         "RGBA32 (raw palette colours, needs size). PNG/JPEG bytes are read as what they "
                                         "are whatever this says (a warning when it disagrees)")
    size: Optional[list[int]] = Field(None, min_length=2, max_length=2, description="[width, height]")
    imageBytes: str = Field(description="base64 image bytes")
    imageOrientation: Optional[ImageOrientation] = None
    params: Optional[CameraParams] = None


class GeolocationReading(_In):
    timestamp: Timestamp = None
    sensorId: Optional[str] = Field(None, max_length=128)
    latitude: float = Field(ge=-90, le=90)
    longitude: float = Field(ge=-180, le=180)
    altitude: Optional[float] = Field(None, ge=-1e5, le=1e5, description="metres, the model's vertical datum")
    accuracy: Optional[float] = Field(None, ge=0, le=_MAX_ACCURACY_M,
                                      description="68 % horizontal radius, metres (Location.getAccuracy()); 0 or absent = unknown")
    altitudeAccuracy: Optional[float] = Field(None, ge=0, le=1e5)
    heading: Optional[float] = Field(None, ge=-720, le=720,
                                     description="direction of travel (W3C): the yaw prior only while moving (speed > 0) and "
                                                 "when nothing better is given")
    speed: Optional[float] = Field(None, ge=-_NUM, le=_NUM)


class OrientationReading(_In):
    timestamp: Timestamp = None
    sensorId: Optional[str] = Field(None, max_length=128)
    yaw: float = Field(ge=-720, le=720, description="heading of the optical axis, degrees clockwise from true north")
    pitch: float = Field(0.0, ge=-90, le=90, description="elevation of the optical axis, degrees (up positive)")
    roll: float = Field(0.0, ge=-180, le=180, description="about the optical axis, degrees clockwise as the photographer sees it")
    yawAccuracy: Optional[float] = Field(None, ge=0, le=180, description="68 % yaw accuracy, degrees; 0 or absent = unknown")
    tiltAccuracy: Optional[float] = Field(None, ge=0, le=180)


class Vector3Reading(_In):
    timestamp: Timestamp = None
    sensorId: Optional[str] = Field(None, max_length=128)
    x: float = Field(ge=-_NUM, le=_NUM)
    y: float = Field(ge=-_NUM, le=_NUM)
    z: float = Field(ge=-_NUM, le=_NUM)


class HeadingReading(_In):
    timestamp: Timestamp = None
    sensorId: Optional[str] = Field(None, max_length=128)
    heading: float = Field(ge=-720, le=720, description="compass heading of the optical axis, degrees clockwise from true north")
    headingAccuracy: Optional[float] = Field(None, ge=0, le=180, description="68 %, degrees; 0 or absent = unknown")


class SensorReadings(_In):
    cameraReadings: list[CameraReading] = Field(min_length=1, max_length=1, description="exactly one (the query)")
    geolocationReadings: list[GeolocationReading] = Field(min_length=1, max_length=64, description="the position prior (the last is used)")
    orientationReadings: list[OrientationReading] = Field(default_factory=list, max_length=64)
    gravityReadings: list[Vector3Reading] = Field(default_factory=list, max_length=64)
    accelerometerReadings: list[Vector3Reading] = Field(default_factory=list, max_length=64,
                                                        description="device frame, m/s² (+9.81 along the axis pointing up at rest)")
    magnetometerReadings: list[Vector3Reading] = Field(default_factory=list, max_length=64,
                                                       description="device frame, µT: with the accelerometer, a tilt-compensated "
                                                                   "(magnetic) heading")
    headingReadings: list[HeadingReading] = Field(default_factory=list, max_length=64)


class PositionModel(_In):
    lat: float = Field(ge=-90, le=90)
    lon: float = Field(ge=-180, le=180)
    h: float = Field(ge=-1e5, le=1e5)


class QuaternionModel(_In):
    x: float = Field(ge=-2, le=2)
    y: float = Field(ge=-2, le=2)
    z: float = Field(ge=-2, le=2)
    w: float = Field(ge=-2, le=2)


class GeoPoseIn(_In):
    position: PositionModel
    quaternion: QuaternionModel


class PriorAccuracy(_In):
    position: Optional[float] = Field(None, ge=0, le=1e7)
    orientation: Optional[float] = Field(None, ge=0, le=1e7)


class PriorPose(_In):
    """An earlier answer (OSCP ``GeoPoseResp``): with a ``timestamp``, a motion prior (the service's motion model)."""

    id: Optional[str] = Field(None, max_length=256)
    timestamp: Timestamp = Field(None, description="ms since the Unix epoch (or ISO 8601); without it the pose is no motion prior")
    geopose: GeoPoseIn
    accuracy: Optional[PriorAccuracy] = None


#: The OpenAPI example of a request (/docs): a 40x30 label PNG of class ids (sky, stone with a
#: glass window, others), a GNSS prior in WGS84 with its 68 % accuracy, a true-north compass.
REQUEST_EXAMPLE: dict = {
    "id": "example-1", "type": "geopose", "preset": "small",
    "sensorReadings": {
        "cameraReadings": [{
            "imageFormat": "PNG", "params": {"fov_deg": 120},
            "imageBytes": "iVBORw0KGgoAAAANSUhEUgAAACgAAAAeCAAAAAB7tgMBAAAALklEQVR42mNgGAWDEzAyEqmQiVgTWSDmQjj/qWHiUFBI/"
                          "XCkvkIWlmEU4AOoEAAqtAExZErJ1AAAAABJRU5ErkJggg==",
        }],
        "geolocationReadings": [{"latitude": 22.3045772, "longitude": 114.1738513, "accuracy": 2.0}],
        "orientationReadings": [{"yaw": -170.0, "pitch": 0.0, "roll": 0.0, "yawAccuracy": 5.0}],
    },
}


class GeoPoseRequest(_In):
    model_config = ConfigDict(extra="ignore", allow_inf_nan=False, json_schema_extra={"examples": [REQUEST_EXAMPLE]})

    id: str = Field("", max_length=256)
    timestamp: Timestamp = Field(None, description="milliseconds since the Unix epoch")
    type: Literal["geopose"] = "geopose"
    sensors: list[Sensor] = Field(default_factory=list, max_length=64)
    sensorReadings: SensorReadings
    priorPoses: list[PriorPose] = Field(default_factory=list, max_length=16,
                                        description="earlier answers: with timestamps, a constant-velocity motion prior "
                                                    "that centres the search (unless stale or inconsistent with the GNSS "
                                                    "reading); the latest's quaternion is the orientation prior when no "
                                                    "orientation reading is given")
    # semvps extensions
    preset: Optional[str] = Field(None, max_length=32, description="configuration (auto, tiny, small, ...); see GET /v1/info "
                                                                    "for the allowed ones and the default (auto)")
    scorer: Optional[str] = Field(None, max_length=32, pattern=r"^[a-z][a-z0-9_-]*$", description="matcher, passed through (exact | fast)")
    palette: Literal["auto", "ids", "materials", "paper", "coarse", "fine", "cityscapes", "ade20k"] = "auto"
    unknown: Literal["error", "void"] = "error"
    working_width_px: Optional[int] = Field(None, ge=16, le=1000)
    image_kind: Literal["labels", "photo"] = "labels"
    visualize: bool = Field(False, description="keep images for GET /v1/results/{id} (the viewer)")
    depth: bool = Field(False, description="also return the model's depth at the answer (paper §5.2 precise AR): a 16-bit "
                                           "PNG of millimetres along each pixel's ray at the working resolution, 0 = sky")


# --- response ---------------------------------------------------------------------------


class Position(_Out):
    lat: float
    lon: float
    h: float


class Quaternion(_Out):
    x: float
    y: float
    z: float
    w: float


class GeoPose(_Out):
    position: Position
    quaternion: Quaternion


class Accuracy(_Out):
    """OSCP ``GeoPoseAccuracy``: exactly the protocol's two keys."""

    position: float = Field(description="OSCP: metres (here the 68th-percentile horizontal radius)")
    orientation: float = Field(description="OSCP: degrees (here the 68th-percentile yaw accuracy)")


class AccuracyDetail(_Out):
    horizontal_m: float
    yaw_deg: float
    confidence: float
    bounded_by_search: bool
    method: str
    spread_m: Optional[float] = Field(None, description="the posterior's own 68 % radius (temperature 24), which the status "
                                                        "reads; horizontal_m is the refined answer's basin's")


class Scores(_Out):
    dice: float
    jaccard: float
    bf: float
    likelihood: float


class PoseDetail(_Out):
    lat: Optional[float]
    lon: Optional[float]
    h: float
    yaw_deg: float = Field(description="clockwise from grid north (the model CRS)")
    pitch_deg: float
    roll_deg: float
    yaw_true_deg: Optional[float] = Field(description="clockwise from true north")
    grid_convergence_deg: Optional[float] = Field(description="grid azimuth of true north at the position")
    position_model: list[float]
    position_local: list[float]
    crs: Optional[str]
    height_datum: str
    quaternion_frame: str
    quaternion_opengl: Optional[Quaternion]


class Prior(_Out):
    lat: Optional[float]
    lon: Optional[float]
    position_local: list[float]
    yaw_deg: Optional[float] = Field(description="grid yaw of the prior; null = compass-free (full circle searched)")
    pitch_deg: float
    roll_deg: float
    accuracy_m: Optional[float] = Field(None, description="the stated 68 % horizontal accuracy (null = not stated)")
    yaw_accuracy_deg: Optional[float] = None
    source: str
    position_source: str = Field("gnss", description="gnss | priorPoses: what centred the search (the motion prior)")
    motion: Optional[dict] = Field(None, description="the priorPoses' prediction and why it was (not) used")


class Extras(_Out):
    """Ours, beside the protocol's objects: ``semvps`` in a GeoPose response."""

    status: Literal["ok", "low_confidence", "failed"]
    reason: str
    scores: Scores
    disagreement: float
    candidates_evaluated: int
    positions_evaluated: int
    preset: str = Field(description="the configuration that ran (auto, tiny, ...)")
    scorer: str = Field(description="the scorer that actually ran (fast | exact)")
    method: str = "combined"
    search: Optional[dict] = Field(None, description="region {radius_m, yaw_range_deg, source, ...}, escalations, per-level counts")
    classes_used: Optional[list[str]] = None
    class_set: Optional[str] = Field(None, description="the class set matched in (materials, coarse, fine)")
    depth: Optional[dict] = Field(None, description="when asked: {width, height, encoding, unit, png_base64, min_m, median_m}")
    working_size_px: list[int]
    timing_s: dict[str, float]
    pose: PoseDetail
    prior: Prior
    accuracy: AccuracyDetail
    warnings: list[str]
    result_id: Optional[str] = None
    result_url: Optional[str] = None


class GeoPoseResponse(_Out):
    """OSCP ``GeoPoseResp``: the protocol's keys exactly, plus ours under ``semvps``."""

    id: str
    timestamp: int = Field(description="milliseconds since the Unix epoch")
    type: Literal["geopose"] = "geopose"
    geopose: Optional[GeoPose] = Field(description="null when semvps.status is failed or the scene has no CRS")
    accuracy: Accuracy
    semvps: Extras


class ErrorResponse(_Out):
    error: str = Field(description="machine-readable code")
    message: str
    status: int
    id: Optional[str] = None


class Health(_Out):
    status: Literal["ok"]
    scene: str
    workers: int
    queue_size: int
    in_flight: int
    auth_required: bool
    sessions: int = 0
    memory_used_bytes: int = 0
    memory_budget_bytes: int = 0
    uptime_s: float
    version: str


class ClassInfo(_Out):
    id: int
    name: str
    color: list[int]


class PresetInfo(_Out):
    name: str
    region: str = Field(description="auto (from the prior's stated accuracy) or the fixed preset's name")
    radius_m: Optional[float] = Field(description="null for auto")
    spacing_m: float
    yaw_range_deg: Optional[float] = Field(description="null for auto")
    yaw_step_deg: float
    pitch_range_deg: float
    roll_range_deg: float
    altitude: str
    escalate: bool
    description: str


class Info(_Out):
    service: str
    version: str
    api_version: str
    scene: dict
    crs: Optional[str]
    coverage: Optional[dict] = Field(description="GeoJSON Polygon (WGS84 lon, lat) of the model's extent")
    coverage_bbox: Optional[list[float]] = Field(description="[min lon, min lat, max lon, max lat]")
    class_set: str
    classes: list[ClassInfo]
    void: int
    palettes: list[str]
    presets: list[PresetInfo]
    default_preset: str
    scorers: list[str]
    image_formats: list[str]
    camera_models: list[str]
    segmenter: bool
    limits: dict
    quaternion_frame: str
    height_datum: str
    auth: dict
    learning: Optional[dict] = Field(None, description="whether the service learns from its traffic (--learn) and where")


class MapData(_Out):
    frame: str
    crs: Optional[str]
    origin_model: list[float]
    bounds_local: list[list[float]]
    triangles: list[list[float]] = Field(description="building roofs seen from above: [x0, y0, x1, y1, x2, y2] local metres")
    n_triangles: int
    truncated: bool
    lonlat_from_local: Optional[list[list[float]]] = Field(
        description="affine [[a, b, c], [d, e, f]]: lon = a x + b y + c, lat = d x + e y + f")
    local_from_lonlat: Optional[list[list[float]]]
    affine_max_error_m: Optional[float]


class ResultData(_Out):
    id: str
    response: dict
    images: dict[str, str] = Field(description="data: URIs of query / candidate / disagreement PNGs (working size)")
    heatmap: dict
    candidates: dict


# --- sessions -------------------------------------------------------------------------------


class SessionCreate(_In):
    ttl_s: Optional[float] = Field(None, gt=0, le=86_400, description="expiry after the last frame (capped by the server)")
    preset: Optional[str] = Field(None, max_length=32, description="default configuration of the session's frames")
    motion: Literal["pedestrian", "vehicle"] = "pedestrian"


class Odometry(_In):
    x: float = Field(ge=-1e7, le=1e7, description="metres, the odometry's own gravity-aligned frame (ARCore/ARKit world)")
    y: float = Field(ge=-1e7, le=1e7)
    z: float = Field(0.0, ge=-1e7, le=1e7)
    yaw_deg: float = Field(ge=-720, le=720, description="camera heading in the odometry frame, clockwise from its +y axis")


class SessionFrameRequest(GeoPoseRequest):
    t_s: float = Field(ge=0, le=1e12, description="seconds (any origin, increasing within the session)")
    odometry: Optional[Odometry] = None


class SessionInfo(_Out):
    id: str
    created: int = Field(description="ms since the Unix epoch")
    expires: int = Field(description="ms since the Unix epoch; every frame moves it ttl_s ahead")
    ttl_s: float
    frames: int
    preset: Optional[str]
    memory_bytes: int


class TrackPose(_Out):
    lat: Optional[float]
    lon: Optional[float]
    position_local: list[float]
    yaw_deg: float
    horizontal_accuracy_m: Optional[float] = None
    yaw_accuracy_deg: Optional[float] = None
    status: str
    source: str


class SessionFrameExtras(Extras):
    session: SessionInfo
    t_s: float
    filtered: Optional[TrackPose] = Field(description="the filtered pose at this frame (null when no frame matched yet)")
    prior_from: str = Field(description="gnss | prediction: where this frame's search was centred")
    restart: Optional[str] = Field(None, description="why the filter restarted at this frame from its own answer (a time "
                                   "gap over the server's limit), null when it did not")


class SessionFrameResponse(GeoPoseResponse):
    semvps: SessionFrameExtras


class TrackFrame(_Out):
    t_s: float
    measured: Optional[TrackPose]
    filtered: Optional[TrackPose]
    smoothed: Optional[TrackPose]


class SessionTrack(_Out):
    session: SessionInfo
    frames: list[TrackFrame]


# -- learning (semvps.service.learning: --learn --learn-out DIR) ------------------------------------

class LearnChange(_Out):
    surface_group: int = Field(description="the pooled surface (object, class, plane; with cells: the region of cells) the "
                               "decision was made on")
    object: int
    old_class: str
    new_class: str
    faces: int = Field(description="triangles (with cells: cells) of the surface that change")
    share: float = Field(description="posterior mean share of the new class")
    views: int = Field(description="views that voted for the new class (at most the kept view ids)")
    views_against: int
    pixels: int


class LearnCells(_Out):
    """With --learn-cell-edge-m: the evidence on cells (the summary's faces_seen / faces_changed then count cells)."""

    cell_edge_m: float
    cells: int = Field(description="cells the model's walls are split into (the vote arrays are O(cells x classes))")
    model_faces: int
    cells_seen: int
    cells_changed: int = Field(description="cells a write would repaint now (regions of min_change_m2 and more)")
    faces_with_changed_cells: int
    area_changed_m2: float
    min_change_m2: float
    texel_m: float = Field(description="label texture texel of partly changed faces (--learn-texel-m)")
    views_kept: int = Field(description="views whose cell evidence is kept (a region is decided on each view's votes over it)")
    views_forgotten: int = Field(description="the oldest views' cell evidence dropped beyond max_views")
    max_views: int
    running_sums_bytes: int
    kept_views_bytes: int
    faces_reassigned: Optional[int] = Field(None, description="written: model faces re-assigned whole")
    label_textures: Optional[int] = Field(None, description="written: label textures of partly changed surfaces")
    area_written_m2: Optional[float] = None


class LearnSummary(_Out):
    views: int = Field(description="views folded into the evidence (used + skipped)")
    views_used: int
    views_skipped: int = Field(description="views that contributed nothing (not ok, or disagreeing with the model)")
    skip_reasons: dict[str, int]
    faces: int
    faces_seen: int = Field(description="faces with a weighted vote from a used view")
    faces_seen_2_views: int
    records_kept: int = Field(description="per-view records kept (the last 1000)")
    faces_changed: int = Field(description="faces a write would relabel now")
    objects_changed: int
    changes_by_class: dict[str, int] = Field(description="'old->new': faces")
    cells: Optional[LearnCells] = Field(None, description="with --learn-cell-edge-m: the evidence on cells")


class LearnEvidence(LearnSummary):
    learning: bool
    views_received: int = Field(description="answered queries handed to the learning thread")
    views_dropped: int = Field(description="answered queries not learnt from: the learning queue was full")
    views_failed: int = Field(description="views whose evidence could not be cast (logged)")
    views_queued: int = Field(description="views waiting in the queue or being cast (not in the counts above yet)")
    top_changes: list[LearnChange]


class LearnDBUpdate(_Out):
    """The served DB's update to a written model (``--learn-db``: :mod:`semvps.service.learn_db`)."""

    id: str
    state: str = Field(description="queued | copying | rendering | verifying | swapping | serving (done: the new version "
                       "answers) | failed (the old version still serves; see error)")
    model: str = Field(description="the written model's file name")
    db_version: int = Field(description="the learnt version's number (the DB the server started with is 0)")
    db: str = Field(description="the new version's folder name (beside the served DB)")
    requested_utc: str
    poll: str = Field(description="where to poll this status")
    faces_changed: Optional[int] = None
    positions: Optional[int] = None
    positions_affected: Optional[int] = Field(None, description="positions whose panoramas see a changed face")
    positions_rerendered: Optional[int] = None
    seconds_search: Optional[float] = None
    seconds_render: Optional[float] = None
    seconds_verify: Optional[float] = None
    model_sha256: Optional[str] = Field(None, description="the new version's model hash (the DB's metadata)")
    previous_model_sha256: Optional[str] = None
    db_build_id: Optional[str] = None
    finished_utc: Optional[str] = None
    seconds: Optional[float] = None
    error: Optional[str] = None


class LearnWrite(_Out):
    written: bool = Field(description="false: nothing changed (no face, or the same faces as the last write), no file written")
    reason: Optional[str] = Field(None, description="why nothing was written")
    written_at: Optional[str] = Field(None, description="UTC, ISO 8601 (also in the file names)")
    format: Optional[str] = Field(None, description="obj (OBJ + MTL) | cityjson (the model is a CityJSON file)")
    model: Optional[str] = Field(None, description="the updated model's file name in the server's --learn-out folder")
    mtl: Optional[str] = None
    label_textures: list[str] = Field([], description="with --learn-cell-edge-m: the label texture PNGs of partly changed faces")
    changes: Optional[str] = Field(None, description="its CHANGES.json's file name: every change with its evidence, the "
                                   "kept view records")
    removed: list[str] = Field([], description="files of older versions deleted (beyond --learn-keep)")
    summary: LearnSummary
    top_changes: list[LearnChange]
    write_s: Optional[float] = None
    db_update: Optional[LearnDBUpdate] = Field(None, description="with --learn-db: the served DB's update to this model "
                                               "(202: queued; poll GET /v1/model/updates/latest)")
