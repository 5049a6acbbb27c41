"""A terrain model (GeoTIFF DTM) as the ground of a city model: ``load_model(..., terrain=PATH)``.

Mapping offices publish 0.5-1 m DTM rasters beside their LoD2 buildings. :func:`terrain_part`
reads the raster (rasterio; any CRS: the model's extent is transformed into the raster's
CRS with pyproj to find the window), averages it down to at most ``max_triangles``
triangles (two per cell of the sample grid, its rim included), moves the sample points (cell centres) into
the model's CRS with pyproj, triangulates the grid (cells with a nodata corner are left
out) and extends its rim ``margin_m`` outward at the rim's heights, so that rays below the
horizon hit ground beyond the raster too. Heights are taken as they are: the DTM must be in
the model's vertical datum (a mapping office's DTM and LoD2 are). The faces are labelled
as the added ground (``others``; object -1).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import ModelError
from .ground import GroundInfo

__all__ = ["terrain_part", "DEFAULT_MAX_TRIANGLES", "CLIP_MARGIN_M"]

#: Triangles of a terrain at most (the raster is averaged down to fit).
DEFAULT_MAX_TRIANGLES = 200_000
#: The raster is read over the model's extent plus this much on every side.
CLIP_MARGIN_M = 200.0


def terrain_part(path: str | Path, model_crs: str | None, lo_m: np.ndarray, hi_m: np.ndarray, origin: np.ndarray, cls: int,
                 margin_m: float = 1000.0, max_triangles: int = DEFAULT_MAX_TRIANGLES,
                 clip_margin_m: float = CLIP_MARGIN_M) -> tuple[dict, GroundInfo]:
    """The terrain of ``path`` over the model bbox ``lo_m``..``hi_m`` (model CRS) as a Scene
    part in the local frame around ``origin``, and how it was made."""
    try:
        import rasterio
        from rasterio.enums import Resampling
        from rasterio.transform import Affine
        from rasterio.windows import Window, from_bounds
    except ImportError:
        raise ModelError(f"terrain {path}: reading a GeoTIFF DTM needs rasterio: pip install 'semvps[terrain]'") from None
    from pyproj import CRS, Transformer
    from pyproj.exceptions import CRSError

    path = Path(path)
    if not path.is_file():
        raise ModelError(f"terrain {path}: no such file")
    if model_crs is None:
        raise ModelError(f"terrain {path}: the model has no CRS (crs='local'); a DTM needs the model's CRS")
    if int(max_triangles) < 2:
        raise ModelError(f"terrain {path}: max_triangles must be >= 2, got {max_triangles}")
    try:
        ds = rasterio.open(path)
    except rasterio.errors.RasterioIOError as e:
        raise ModelError(f"terrain {path}: cannot be read as a raster ({e})") from None
    with ds:
        if ds.crs is None:
            raise ModelError(f"terrain {path}: the raster has no CRS (a GeoTIFF DTM names its CRS)")
        try:
            rcrs = CRS.from_user_input(ds.crs.to_wkt())
            to_r = Transformer.from_crs(CRS.from_user_input(model_crs), rcrs, always_xy=True)
            to_m = Transformer.from_crs(rcrs, CRS.from_user_input(model_crs), always_xy=True)
        except CRSError as e:
            raise ModelError(f"terrain {path}: CRS {ds.crs} cannot be transformed to the model's {model_crs} ({e})") from None
        c = float(clip_margin_m)
        b = to_r.transform_bounds(lo_m[0] - c, lo_m[1] - c, hi_m[0] + c, hi_m[1] + c, densify_pts=21)
        if not all(math.isfinite(v) for v in b):
            raise ModelError(f"terrain {path}: the model's extent cannot be transformed into the raster's CRS {ds.crs}")
        win = from_bounds(*b, transform=ds.transform)
        full = Window(0, 0, ds.width, ds.height)
        try:
            win = win.round_offsets(op="floor").round_lengths(op="ceil").intersection(full)
        except rasterio.errors.WindowError:
            raise ModelError(f"terrain {path}: the raster does not cover the model's extent "
                             f"(model bbox {lo_m[0]:.1f},{lo_m[1]:.1f}..{hi_m[0]:.1f},{hi_m[1]:.1f} in {model_crs})") from None
        w, h = int(win.width), int(win.height)
        if w < 2 or h < 2:
            raise ModelError(f"terrain {path}: fewer than 2 x 2 raster cells over the model's extent")
        # samples ow x oh (+ the rim: (ow + 2) x (oh + 2) grid points, 2 triangles a cell) within the budget
        f = max(1.0, math.sqrt(2.0 * (w + 1) * (h + 1) / int(max_triangles)))
        while True:
            ow, oh = max(2, min(w, int(math.floor(w / f)))), max(2, min(h, int(math.floor(h / f))))
            if 2 * (ow + 1) * (oh + 1) <= int(max_triangles) or (ow == 2 and oh == 2):
                break
            f *= 1.02
        z = ds.read(1, window=win, out_shape=(oh, ow), resampling=Resampling.average, masked=True)
        wt = ds.window_transform(win) @ Affine.scale(w / ow, h / oh)
        geographic = rcrs.is_geographic
    zz = np.ma.filled(z.astype(np.float64), np.nan)
    zz[~np.isfinite(zz)] = np.nan
    if not np.isfinite(zz).any():
        raise ModelError(f"terrain {path}: no valid height over the model's extent (all nodata)")
    cols, rows = np.meshgrid(np.arange(ow) + 0.5, np.arange(oh) + 0.5)
    xr, yr = wt.c + wt.a * cols + wt.b * rows, wt.f + wt.d * cols + wt.e * rows
    # the rim, margin_m outward (in the raster's units), at the rim's heights
    mx = my = float(margin_m)
    if geographic:
        lat = float(np.nanmean(yr))
        my = margin_m / 111_320.0
        mx = my / max(0.05, math.cos(math.radians(lat)))
    dx = np.sign(wt.a) * mx
    dy = np.sign(wt.e) * my
    xr = np.pad(xr, 1, mode="edge")
    yr = np.pad(yr, 1, mode="edge")
    xr[:, 0] -= dx
    xr[:, -1] += dx
    yr[0, :] -= dy
    yr[-1, :] += dy
    zz = np.pad(zz, 1, mode="edge")
    xm, ym = to_m.transform(xr, yr)
    V = np.column_stack([np.ravel(xm), np.ravel(ym), np.ravel(zz)])
    H, W = zz.shape
    idx = np.arange(H * W).reshape(H, W)
    a, b_, c_, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    T = np.concatenate([np.stack([a, b_, c_], 1), np.stack([a, c_, d], 1)])
    good = np.all(np.isfinite(V[T][:, :, 2]), axis=1) & np.all(np.isfinite(V[T][:, :, :2]), axis=(1, 2))
    T = T[good]
    if not len(T):
        raise ModelError(f"terrain {path}: no triangle of valid heights over the model's extent")
    t = V[T]
    up = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])[:, 2] >= 0
    T[~up] = T[~up][:, [0, 2, 1]]
    used = np.zeros(len(V), bool)
    used[T] = True
    remap = np.cumsum(used) - 1
    part = {"verts": V[used] - origin, "faces": remap[T], "obj": np.full(len(T), -1, np.int32),
            "cls": np.full(len(T), cls, np.uint8), "tex": np.full(len(T), -1, np.int32), "uv": None}
    inner = zz[1:-1, 1:-1]
    return part, GroundInfo("terrain file", float(np.nanmax(inner) - np.nanmin(inner)), source=str(path))
