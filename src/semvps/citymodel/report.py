"""What a load found (:class:`ModelReport`) and the load's result (:class:`LoadedModel`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from .scene import Scene

__all__ = ["ModelReport", "LoadedModel"]


@dataclass
class ModelReport:
    """What a load found. ``to_dict()`` gives plain JSON-able types."""

    files: list[str] = field(default_factory=list)
    formats: list[str] = field(default_factory=list)
    objects: int = 0  # city objects (roots: buildings, trees, ...) with triangles
    object_types: dict[str, int] = field(default_factory=dict)
    object_ids: list[str] = field(default_factory=list)  # face_object id -> object name ("file:id" for tiles)
    polygons: int = 0  # surfaces read (after LoD choice and bbox filter)
    triangles: int = 0  # triangles of the model (the added ground not included)
    crs: str | None = None  # horizontal CRS of the scene
    crs_declared: list[str | None] = field(default_factory=list)  # per file, as written
    origin_m: list[float] = field(default_factory=list)
    bbox_model: list[float] | None = None  # [xmin, ymin, zmin, xmax, ymax, zmax] in the model CRS
    bbox_wgs84: list[float] | None = None  # [lat_min, lon_min, lat_max, lon_max]
    centre_wgs84: list[float] | None = None  # [lat, lon] of the bbox centre
    lods: dict[str, int] = field(default_factory=dict)  # LoD -> objects using it
    area_per_class_m2: dict[str, float] = field(default_factory=dict)  # model only (no added ground)
    surfaces_per_rule: dict[str, int] = field(default_factory=dict)
    semantic_surfaces: dict[str, int] = field(default_factory=dict)  # semantic surfaces by type
    # how each surface's class was decided, by source, then by the surface's type:
    # {"semantic" | "normal-inferred" | "material" | "label-texture" | "object" | "default":
    #  {"WallSurface" | "RoofSurface" | "GroundSurface" | "TINRelief" | <semantic type> | "untyped": count}}
    surface_types: dict[str, dict[str, int]] = field(default_factory=dict)
    unlabelled_surfaces: int = 0  # surfaces that got the default class
    skipped_surfaces: int = 0  # surfaces dropped by a "skip" rule (ClosureSurface, ...)
    label_textures: list[str] = field(default_factory=list)
    missing_textures: list[str] = field(default_factory=list)
    degenerate_polygons: int = 0
    nonplanar_polygons: int = 0
    invalid_polygons: int = 0  # NaN vertices, indices out of range, malformed geometry
    ground_added: bool = False
    # how the ground was made (.ground.GroundInfo.to_dict()): method ("terrain file", "own terrain",
    # "tin", "flat", "none"), relief_m, bases, base_points, buildings (a mesh's split), description
    ground: dict = field(default_factory=dict)
    rules: str = ""
    warning_counts: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("object_ids")
        d["n_object_ids"] = len(self.object_ids)
        return d

    def surface_types_line(self) -> str:
        """One line for a table: ``"semantic: WallSurface 1340, RoofSurface 644; normal-inferred: ..."``
        (sources in a fixed order, types by count)."""
        order = ("semantic", "normal-inferred", "material", "label-texture", "object", "default")
        srcs = sorted(self.surface_types, key=lambda k: (order.index(k) if k in order else len(order), k))
        parts = []
        for so in srcs:
            items = sorted(self.surface_types[so].items(), key=lambda kv: (-kv[1], kv[0]))
            parts.append(f"{so}: " + ", ".join(f"{t} {n}" for t, n in items))
        return "; ".join(parts)


@dataclass
class LoadedModel:
    scene: Scene
    report: ModelReport

