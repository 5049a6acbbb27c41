"""Write a Scene as OBJ + MTL in model-CRS coordinates (x east, y north, z up; metres).

Material names are the class names, so any reader (``semvps`` included) recovers the
classes from ``usemtl``. Written by hand rather than with trimesh because trimesh's
exporter works in float32-precision defaults and renames materials; OBJ is text and this
keeps full float64 coordinates (HK1980-size eastings need ~mm precision).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io import atomic_write_text
from .scene import Scene


def save_obj(scene: Scene, path: str | Path) -> Path:
    """Save ``scene`` as ``path`` (.obj) + a sibling .mtl; faces grouped by class name."""
    path = Path(path)
    if path.suffix.lower() != ".obj":
        raise ValueError(f"save_obj writes .obj files, got {path}")
    mtl = path.with_suffix(".mtl")
    cs = scene.class_set
    lines = [f"# semvps scene {scene.name}; CRS {scene.crs or 'none'}; x east, y north, z up (m)", f"mtllib {mtl.name}"]
    v = scene.to_model(scene.vertices_m)
    lines.extend(f"v {x:.4f} {y:.4f} {z:.4f}" for x, y, z in v)
    for cid in np.unique(scene.face_class):
        name = cs.names[cid] if cid < cs.n else "void"
        lines.append(f"g {name}")
        lines.append(f"usemtl {name}")
        f = scene.faces[scene.face_class == cid] + 1
        lines.extend(f"f {a} {b} {c}" for a, b, c in f)
    mlines = []
    for i, name in enumerate(cs.names):
        r, g, b = (c / 255.0 for c in cs.colors_rgb[i])
        mlines += [f"newmtl {name}", f"Kd {r:.4f} {g:.4f} {b:.4f}", ""]
    mlines += ["newmtl void", "Kd 1 1 1", ""]
    atomic_write_text(mtl, "\n".join(mlines))
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def save_bare_obj(scene: Scene, path: str | Path, *, unshared: bool = False, buildings_only: bool = True) -> Path:
    """Save ``scene`` as one bare mesh, as many LoD2 downloads are: ``v`` and ``f`` lines
    only (no groups, objects, materials or MTL), model-CRS coordinates. ``buildings_only``:
    leave out faces of object id < 0 (the ground) and of trees and traffic (ids from
    500 000); ``unshared``: every face written with its own three vertices."""
    path = Path(path)
    if path.suffix.lower() != ".obj":
        raise ValueError(f"save_bare_obj writes .obj files, got {path}")
    faces = scene.faces
    if buildings_only:
        o = scene.face_object
        faces = faces[(o >= 0) & (o < 500_000)]
    if not len(faces):
        raise ValueError(f"scene {scene.name!r}: no faces to write")
    v = scene.to_model(scene.vertices_m)
    if unshared:
        v = v[faces].reshape(-1, 3)
        faces = np.arange(len(v)).reshape(-1, 3)
    else:
        used = np.unique(faces)
        remap = np.full(len(v), -1, np.int64)
        remap[used] = np.arange(len(used))
        v, faces = v[used], remap[faces]
    lines = [f"# {scene.name}; CRS {scene.crs or 'none'}; x east, y north, z up (m)"]
    lines.extend(f"v {x:.4f} {y:.4f} {z:.4f}" for x, y, z in v)
    lines.extend(f"f {a} {b} {c}" for a, b, c in faces + 1)
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path
