"""The Scene: labelled triangles in a local ENU frame.

Vertices are stored relative to ``origin_m`` (a point of the model CRS, metres) so that
float32 geometry stays exact at HK1980-size coordinates (~830 000, 820 000 m).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..classes import MATERIALS, ClassSet


@dataclass
class Scene:
    """Triangles with a material class per face.

    vertices_m:   (V, 3) float64, local ENU metres (model CRS minus ``origin_m``)
    faces:        (F, 3) int64 vertex indices
    face_class:   (F,) uint8 class id per face (in ``class_set``)
    face_object:  (F,) int32 object (building, tree, ...) id per face, -1 = none
    face_uv:      optional (F, 3, 2) float32 texture coordinates per face corner
    face_texture: optional (F,) int32 index into ``label_textures``, -1 = none
    label_textures: list of (H, W) uint8 class-id images ("segmented vector maps", paper
                  §3.1), sampled nearest at the hit point's UV (v up, as in OBJ/glTF)
    origin_m:     (3,) float64 model-CRS point that local (0, 0, 0) stands for
    crs:          CRS of the model ("EPSG:2326", ...) or None for a purely local scene
    """

    vertices_m: np.ndarray
    faces: np.ndarray
    face_class: np.ndarray
    origin_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    crs: str | None = None
    class_set: ClassSet = MATERIALS
    face_object: np.ndarray | None = None
    face_uv: np.ndarray | None = None
    face_texture: np.ndarray | None = None
    label_textures: list[np.ndarray] = field(default_factory=list)
    name: str = "scene"

    def __post_init__(self) -> None:
        self.vertices_m = np.asarray(self.vertices_m, dtype=np.float64).reshape(-1, 3)
        self.faces = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)
        self.face_class = np.asarray(self.face_class, dtype=np.uint8).reshape(-1)
        self.origin_m = np.asarray(self.origin_m, dtype=np.float64).reshape(3)
        nf = len(self.faces)
        if len(self.face_class) != nf:
            raise ValueError(f"scene {self.name!r}: {nf} faces but {len(self.face_class)} face classes")
        if nf and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices_m)):
            raise ValueError(f"scene {self.name!r}: face indices outside 0..{len(self.vertices_m) - 1}")
        if self.face_object is None:
            self.face_object = np.full(nf, -1, dtype=np.int32)
        self.face_object = np.asarray(self.face_object, dtype=np.int32).reshape(-1)
        if self.face_uv is not None:
            self.face_uv = np.asarray(self.face_uv, dtype=np.float32).reshape(nf, 3, 2)
            if self.face_texture is None:
                raise ValueError(f"scene {self.name!r}: face_uv given without face_texture")
            self.face_texture = np.asarray(self.face_texture, dtype=np.int32).reshape(nf)
            if self.face_texture.max(initial=-1) >= len(self.label_textures):
                raise ValueError(f"scene {self.name!r}: face_texture refers to a missing label texture")
        bad = self.face_class[(self.face_class >= self.class_set.n) & (self.face_class != 255)]
        if bad.size:
            raise ValueError(f"scene {self.name!r}: face classes {sorted(set(bad.tolist()))} not in class set {self.class_set.name!r}")

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def triangles_m(self) -> np.ndarray:
        """(F, 3, 3) float64 triangle corners in the local frame."""
        return self.vertices_m[self.faces]

    def bounds_m(self) -> np.ndarray:
        """(2, 3) local-frame bounding box [min, max]."""
        if not len(self.vertices_m):
            return np.zeros((2, 3))
        return np.stack([self.vertices_m.min(0), self.vertices_m.max(0)])

    def to_local(self, points_model_m: np.ndarray) -> np.ndarray:
        return np.asarray(points_model_m, dtype=np.float64) - self.origin_m

    def to_model(self, points_local_m: np.ndarray) -> np.ndarray:
        return np.asarray(points_local_m, dtype=np.float64) + self.origin_m

    def face_areas_m2(self) -> np.ndarray:
        t = self.triangles_m()
        return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)

    def area_per_class_m2(self) -> dict[str, float]:
        a = self.face_areas_m2()
        return {name: float(a[self.face_class == i].sum()) for i, name in enumerate(self.class_set.names)}

    @staticmethod
    def concatenate(scenes: list["Scene"], name: str = "scene") -> "Scene":
        """Merge scenes that share origin, CRS and class set (textures are re-indexed)."""
        if not scenes:
            raise ValueError("concatenate needs at least one scene")
        first = scenes[0]
        for s in scenes[1:]:
            if not np.allclose(s.origin_m, first.origin_m) or s.crs != first.crs or s.class_set != first.class_set:
                raise ValueError(f"cannot concatenate scene {s.name!r}: origin, CRS or class set differ from {first.name!r}")
        verts, faces, cls, obj, uvs, tex, textures = [], [], [], [], [], [], []
        off = 0
        any_uv = any(s.face_uv is not None for s in scenes)
        for s in scenes:
            verts.append(s.vertices_m)
            faces.append(s.faces + off)
            off += len(s.vertices_m)
            cls.append(s.face_class)
            obj.append(s.face_object)
            if any_uv:
                if s.face_uv is None:
                    uvs.append(np.zeros((s.n_faces, 3, 2), np.float32))
                    tex.append(np.full(s.n_faces, -1, np.int32))
                else:
                    uvs.append(s.face_uv)
                    tex.append(np.where(s.face_texture >= 0, s.face_texture + len(textures), -1))
                    textures.extend(s.label_textures)
        return Scene(
            np.concatenate(verts), np.concatenate(faces), np.concatenate(cls), first.origin_m, first.crs, first.class_set,
            np.concatenate(obj), np.concatenate(uvs) if any_uv else None, np.concatenate(tex) if any_uv else None,
            textures, name,
        )
