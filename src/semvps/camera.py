"""Pinhole intrinsics and pixel <-> ray.

Pixel-centre convention (stated once, used everywhere): pixel (row i, column j) covers
[j, j+1) x [i, i+1) in image coordinates; its centre is (u, v) = (j + 0.5, i + 0.5).
The principal point of a centred camera is therefore (width / 2, height / 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for k in ("fx", "fy", "cx", "cy"):
            v = float(getattr(self, k))
            if not math.isfinite(v):
                raise ValueError(f"camera {k} must be finite, got {v}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"camera focal lengths must be > 0, got fx={self.fx}, fy={self.fy}")
        if int(self.width) < 1 or int(self.height) < 1:
            raise ValueError(f"camera size must be >= 1x1, got {self.width}x{self.height}")

    @classmethod
    def from_fov(cls, fov_deg: float = 120.0, width: int = 1000, height: int = 750, kind: str = "diagonal") -> "Intrinsics":
        """Square-pixel centred camera from a field of view (paper §3.5: 120° diagonal, 1000x750)."""
        if not (0.0 < fov_deg < 180.0):
            raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
        span = {"diagonal": math.hypot(width, height), "horizontal": float(width), "vertical": float(height)}
        if kind not in span:
            raise ValueError(f"fov kind must be one of {sorted(span)}, got {kind!r}")
        f = 0.5 * span[kind] / math.tan(math.radians(fov_deg) / 2.0)
        return cls(f, f, width / 2.0, height / 2.0, int(width), int(height))

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) as numpy shapes go."""
        return (self.height, self.width)

    @property
    def diagonal_fov_deg(self) -> float:
        d = math.hypot(self.width / self.fx, self.height / self.fy) / 2.0
        return math.degrees(2.0 * math.atan(d))

    def scaled(self, factor: float) -> "Intrinsics":
        """The same camera at ``factor`` times the resolution (e.g. 0.25 -> 250x188 from 1000x750)."""
        w, h = max(1, round(self.width * factor)), max(1, round(self.height * factor))
        sx, sy = w / self.width, h / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, w, h)

    def pixel_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) of every pixel centre, each (H, W)."""
        u = np.arange(self.width) + 0.5
        v = np.arange(self.height) + 0.5
        return np.meshgrid(u, v)

    def rays_in_camera(self, u: np.ndarray | None = None, v: np.ndarray | None = None) -> np.ndarray:
        """Unit rays (..., 3) in the camera frame through pixel coordinates (u, v); all pixels by default."""
        if u is None or v is None:
            u, v = self.pixel_grid()
        x = (np.asarray(u, dtype=float) - self.cx) / self.fx
        y = (np.asarray(v, dtype=float) - self.cy) / self.fy
        d = np.stack([x, y, np.ones_like(x)], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def project(self, points_in_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera-frame points (..., 3) -> (u, v, in_front) with in_front = z > 0."""
        p = np.asarray(points_in_camera, dtype=float)
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * p[..., 0] / z + self.cx
            v = self.fy * p[..., 1] / z + self.cy
        return u, v, z > 0


def parse_key_values(spec: str, what: str, error: type[ValueError] = ValueError, expected: str = "") -> dict[str, float]:
    """``"a=1,b=2.5"`` -> ``{"a": 1.0, "b": 2.5}``; ``error`` naming ``what`` for a bad pair or number."""
    kv: dict[str, float] = {}
    for part in spec.split(","):
        if "=" not in part:
            raise error(f"{what} {spec!r}: expected key=value pairs{expected}, got {part!r}")
        k, v = part.split("=", 1)
        try:
            kv[k.strip()] = float(v)
        except ValueError:
            raise error(f"{what} {spec!r}: {k.strip()}={v!r} is not a number") from None
    return kv


def parse_camera(spec: str | None) -> Intrinsics:
    """Parse ``fov_deg=120,width=1000,height=750`` or ``fx=..,fy=..,cx=..,cy=..,width=..,height=..``."""
    if not spec:
        return Intrinsics.from_fov()
    kv = parse_key_values(spec, "camera spec")
    allowed = {"fov_deg", "width", "height", "fx", "fy", "cx", "cy"}
    bad = set(kv) - allowed
    if bad:
        raise ValueError(f"camera spec {spec!r}: unknown keys {sorted(bad)} (allowed: {sorted(allowed)})")
    w, h = int(kv.get("width", 1000)), int(kv.get("height", 750))
    if "fx" in kv:
        fx = kv["fx"]
        return Intrinsics(fx, kv.get("fy", fx), kv.get("cx", w / 2.0), kv.get("cy", h / 2.0), w, h)
    return Intrinsics.from_fov(kv.get("fov_deg", 120.0), w, h)
