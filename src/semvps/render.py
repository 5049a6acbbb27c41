"""Label (and range) rendering of a Scene by ray casting on Embree (``embreex``).

One :class:`RayCaster` per scene: the BVH is built once and shared; ``cast`` splits the
rays over a thread pool in about equal chunks (embreex releases the GIL, so both cores work).
:meth:`RayCaster.with_classes` gives a caster of the same geometry with other face classes
(a class-remapped copy of the scene) sharing the BVH: nothing is rebuilt.

Outputs:
* labels: uint8 class ids; rays that hit nothing see ``sky`` (paper §3.1: "Sky is
  identified by the empty space in the 3D city model").
* range_m: float32 distance along the ray to the hit, ``inf`` for sky.

Images:
* ``panorama``: equirectangular, conventions in :mod:`semvps.projection`.
* ``perspective``: pinhole, conventions in :mod:`semvps.camera` / :mod:`semvps.frames`.
* ``cube``: six 90° faces (paper §3.2), and the paper's path cube → equirect → perspective.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .camera import Intrinsics
from .citymodel.scene import Scene
from .classes import VOID
from .frames import Pose
from . import projection

#: Rays per thread task; small enough to balance, large enough to amortise the call.
_CHUNK = 65536


@dataclass(frozen=True)
class Hits:
    prim: np.ndarray  # (N,) int32 face index, -1 = no hit
    t: np.ndarray  # (N,) float32 distance along the (unit) ray; inf where no hit
    u: np.ndarray  # (N,) float32 barycentric u (weight of corner 1)
    v: np.ndarray  # (N,) float32 barycentric v (weight of corner 2)


@dataclass(frozen=True)
class Rendering:
    labels: np.ndarray  # (H, W) uint8
    range_m: np.ndarray | None  # (H, W) float32, inf = sky


@lru_cache(maxsize=8)
def _pano_dirs(height_px: int, width_px: int) -> np.ndarray:
    """Panorama ray directions, float32, cached: they depend only on the resolution."""
    d = np.ascontiguousarray(projection.equirect_dirs(height_px, width_px), dtype=np.float32)
    d.setflags(write=False)
    return d


#: Environment variable capping the threads a process's ray casting and fast search use
#: (``localize-batch`` sets it in each worker: its share of the machine's cores).
THREADS_ENV = "SEMVPS_THREADS"


def default_threads() -> int:
    """Threads for ray casting and scoring: ``$SEMVPS_THREADS`` if set, else the CPU count (at most 8)."""
    v = os.environ.get(THREADS_ENV, "").strip()
    if v:
        try:
            return max(1, int(v))
        except ValueError:
            raise ValueError(f"{THREADS_ENV}={v!r}: expected a whole number of threads") from None
    return max(1, min(8, os.cpu_count() or 1))


_n_threads = default_threads


def _build_bvh(scene: Scene):
    """The Embree scene of ``scene``'s triangles (local frame, float32: exact to ~mm for scenes a
    few km across, the origin being shifted)."""
    try:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh
    except ImportError as e:  # pragma: no cover - embreex is a core dependency
        raise RuntimeError("semvps needs the 'embreex' package for rendering: pip install embreex") from e
    bvh = rtcore_scene.EmbreeScene()
    TriangleMesh(bvh, scene.triangles_m().astype(np.float32))
    return bvh


class RayCaster:
    """Build the Embree BVH of a scene once; cast rays; turn hits into labels."""

    def __init__(self, scene: Scene, n_threads: int | None = None, *, _bvh=None):
        if scene.n_faces == 0:
            raise ValueError(f"scene {scene.name!r} has no triangles to render")
        self.scene = scene
        self._embree = _bvh if _bvh is not None else _build_bvh(scene)
        self._face_class = scene.face_class
        self._n_threads = n_threads or _n_threads()
        self._pool = ThreadPoolExecutor(self._n_threads) if self._n_threads > 1 else None
        self._has_textures = scene.face_uv is not None and bool(scene.label_textures)

    def with_classes(self, scene: Scene) -> "RayCaster":
        """A caster of ``scene``, which must be this caster's geometry with other face classes
        and label textures (:func:`semvps.classcompat.remap_scene`), sharing this caster's BVH
        (Embree scenes are safe to intersect from many threads). Its own thread pool; closing
        either leaves the other working."""
        g = self.scene
        same = scene.faces is g.faces or (scene.faces.shape == g.faces.shape and np.array_equal(scene.faces, g.faces))
        same = same and (scene.vertices_m is g.vertices_m or (scene.vertices_m.shape == g.vertices_m.shape
                                                               and np.array_equal(scene.vertices_m, g.vertices_m)))
        if not same:
            raise ValueError(f"with_classes: scene {scene.name!r} does not have the geometry of {g.name!r}")
        return RayCaster(scene, self._n_threads, _bvh=self._embree)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None

    def __enter__(self) -> "RayCaster":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- rays ---------------------------------------------------------------------
    def _cast_chunk(self, origins: np.ndarray, dirs: np.ndarray):
        return self._embree.run(origins, dirs, output=1)

    @staticmethod
    def _rays(origins_m, dirs) -> tuple[np.ndarray, np.ndarray]:
        dirs = np.ascontiguousarray(np.asarray(dirs, dtype=np.float32).reshape(-1, 3))
        origins = np.asarray(origins_m, dtype=np.float32)
        origins = np.ascontiguousarray(np.broadcast_to(origins.reshape(-1, 3), dirs.shape))
        return origins, dirs

    def _chunks(self, n: int) -> list[tuple[int, int]]:
        """(start, end) of about equal chunks of at most ``_CHUNK`` rays, a multiple of the
        threads in number (three 64 k chunks on two threads would leave one idle a third of the time)."""
        k = -(-n // _CHUNK)
        if self._pool is not None and n >= 4096:
            k = -(-max(k, 1) // self._n_threads) * self._n_threads
        k = max(1, k)
        b = np.linspace(0, n, k + 1).round().astype(np.int64)
        return [(int(s), int(e)) for s, e in zip(b[:-1], b[1:]) if e > s]

    def _run(self, work, chunks) -> None:
        if self._pool is None or len(chunks) == 1:
            for c in chunks:
                work(c)
        else:
            list(self._pool.map(work, chunks))

    def cast(self, origins_m: np.ndarray, dirs: np.ndarray) -> Hits:
        """Closest hit of each ray. origins (N, 3) or (3,), dirs (N, 3) unit vectors, local frame."""
        origins, dirs = self._rays(origins_m, dirs)
        n = len(dirs)
        prim = np.empty(n, np.int32)
        t = np.empty(n, np.float32)
        u = np.empty(n, np.float32)
        v = np.empty(n, np.float32)

        def work(c: tuple[int, int]) -> None:
            s, e = c
            r = self._cast_chunk(origins[s:e], dirs[s:e])
            prim[s:e] = r["primID"]
            t[s:e] = r["tfar"]
            u[s:e] = r["u"]
            v[s:e] = r["v"]

        self._run(work, self._chunks(n))
        t[prim < 0] = np.inf
        return Hits(prim, t, u, v)

    def cast_labels(self, origins_m: np.ndarray, dirs: np.ndarray, sky: int = 0) -> np.ndarray:
        """``labels_from_hits(cast(origins, dirs), sky)``: the class each ray sees. Without label
        textures only the hit faces are asked of Embree (no distances, barycentrics, normals)."""
        if self._has_textures:
            return self.labels_from_hits(self.cast(origins_m, dirs), sky)
        origins, dirs = self._rays(origins_m, dirs)
        n = len(dirs)
        out = np.empty(n, np.uint8)
        fc = self._face_class

        def work(c: tuple[int, int]) -> None:
            s, e = c
            prim = self._embree.run(origins[s:e], dirs[s:e])  # face index, -1 where nothing is hit
            hit = prim >= 0
            lab = np.full(e - s, sky, np.uint8)
            lab[hit] = fc[prim[hit]]
            out[s:e] = lab

        self._run(work, self._chunks(n))
        return out

    def labels_from_hits(self, hits: Hits, sky: int = 0) -> np.ndarray:
        """Class per ray: face class, or the label texture sampled nearest at the hit UV; sky where nothing is hit."""
        hit = hits.prim >= 0
        out = np.full(hits.prim.shape, sky, dtype=np.uint8)
        prim = hits.prim[hit]
        out[hit] = self._face_class[prim]
        if self._has_textures:
            sc = self.scene
            tex = sc.face_texture[prim]
            textured = tex >= 0
            if textured.any():
                p = prim[textured]
                uu, vv = hits.u[hit][textured], hits.v[hit][textured]
                uv = sc.face_uv[p]
                w0 = 1.0 - uu - vv
                uvh = w0[:, None] * uv[:, 0] + uu[:, None] * uv[:, 1] + vv[:, None] * uv[:, 2]
                lab = np.empty(len(p), np.uint8)
                for ti in np.unique(tex[textured]):
                    sel = tex[textured] == ti
                    img = sc.label_textures[ti]
                    h, w = img.shape
                    # UV: u right, v up (OBJ/glTF/VRML); wrap for repeating textures; nearest texel.
                    col = np.floor(np.mod(uvh[sel, 0], 1.0) * w).astype(np.int64).clip(0, w - 1)
                    row = np.floor((1.0 - np.mod(uvh[sel, 1], 1.0)) * h).astype(np.int64).clip(0, h - 1)
                    lab[sel] = img[row, col]
                sub = out[hit]
                # a texel that is void (unlabelled) keeps the face's own class
                sub[textured] = np.where(lab == VOID, sub[textured], lab)
                out[hit] = sub
        return out

    # -- images -------------------------------------------------------------------
    def render_dirs(self, position_m, dirs_world: np.ndarray, with_range: bool = True) -> Rendering:
        shape = dirs_world.shape[:-1]
        if not with_range:
            return Rendering(self.cast_labels(np.asarray(position_m, dtype=float), dirs_world.reshape(-1, 3)).reshape(shape), None)
        hits = self.cast(np.asarray(position_m, dtype=float), dirs_world.reshape(-1, 3))
        return Rendering(self.labels_from_hits(hits).reshape(shape), hits.t.reshape(shape))

    def panorama(self, position_m, height_px: int, width_px: int | None = None, with_range: bool = False) -> Rendering:
        """Equirectangular label panorama (H, 2H by default) at a position."""
        width_px = width_px or 2 * height_px
        return self.render_dirs(position_m, _pano_dirs(height_px, width_px), with_range)

    def perspective(self, pose: Pose, intrinsics: Intrinsics, with_range: bool = False) -> Rendering:
        """Pinhole label image at a pose; range_m is the distance along each pixel's ray."""
        rays_cam = intrinsics.rays_in_camera()
        dirs = rays_cam @ pose.world_from_camera.T
        return self.render_dirs(pose.position_m, dirs, with_range)

    def cube(self, position_m, face_px: int, with_range: bool = False) -> Rendering:
        """The six 90° faces (paper §3.2) in ``projection.CUBE_FACES`` order: (6, N, N)."""
        k = projection.cube_face_intrinsics(face_px)
        rays_cam = k.rays_in_camera()
        dirs = np.stack([rays_cam @ projection.cube_face_rotation(f).T for f in projection.CUBE_FACES])
        return self.render_dirs(position_m, dirs, with_range)

    def perspective_via_cube(self, pose: Pose, intrinsics: Intrinsics, face_px: int = 512, pano_height_px: int = 720) -> np.ndarray:
        """The paper's path: cube faces (§3.2) → equirectangular (§3.3, cached LUT) → perspective (§3.4)."""
        faces = self.cube(pose.position_m, face_px).labels
        pano = projection.cube_to_equirect(faces, pano_height_px, 2 * pano_height_px, interpolation="nearest")
        return projection.equirect_to_perspective(pano, intrinsics, pose.world_from_camera, interpolation="nearest")


def depth_mm_uint16(range_m: np.ndarray) -> np.ndarray:
    """A range image (m, inf = sky) as 16-bit millimetres: 0 = sky or beyond 65.535 m (the PNG encoding
    the CLI's ``--depth`` and the service's ``depth`` use)."""
    d = np.asarray(range_m, dtype=np.float64)
    return np.where(np.isfinite(d) & (d * 1000.0 < 65535.5), np.round(d * 1000.0), 0).astype(np.uint16)
