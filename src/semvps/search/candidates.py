"""Candidate pose distribution around the prior (paper §3.6).

Positions on a square grid inside a disc around the prior; positions inside a building,
under an overhang or within ``wall_clearance_m`` of a wall are dropped; the camera
height comes from the ground below (lowest surface under the point) plus the camera
height (``camera_height_m``, default the preset's ``height_above_ground_m``), or from the
prior's altitude (``altitude_m``: a prior with a stated vertical accuracy).
:func:`height_warning` compares the two. Rotations on a regular grid
around the prior's yaw/pitch/roll.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from ..frames import Pose, wrap_deg
from ..render import RayCaster


class PresetName(StrEnum):
    PAPER_FULL = "paper-full"
    PAPER_IMU = "paper-imu"
    DEMO = "demo"
    SMALL = "small"
    TINY = "tiny"


@dataclass(frozen=True)
class SearchPreset:
    """A search space. Ranges are half-widths around the prior (±)."""

    name: str
    radius_m: float
    spacing_m: float
    yaw_range_deg: float
    yaw_step_deg: float
    pitch_range_deg: float = 0.0
    pitch_step_deg: float = 1.0
    roll_range_deg: float = 0.0
    roll_step_deg: float = 1.0
    #: "ground": camera at the ground below + height_above_ground_m; "prior": the prior's altitude
    altitude: str = "ground"
    height_above_ground_m: float = 1.5

    def __post_init__(self) -> None:
        object.__setattr__(self, "name", str(self.name))  # a plain string, never an enum repr in messages
        for k in ("radius_m", "spacing_m", "yaw_step_deg", "pitch_step_deg", "roll_step_deg"):
            if not getattr(self, k) > 0:
                raise ValueError(f"search preset {self.name!r}: {k} must be > 0, got {getattr(self, k)}")
        for k in ("yaw_range_deg", "pitch_range_deg", "roll_range_deg"):
            if not getattr(self, k) >= 0:
                raise ValueError(f"search preset {self.name!r}: {k} must be >= 0, got {getattr(self, k)}")
        if self.altitude not in ("ground", "prior"):
            raise ValueError(f"search preset {self.name!r}: altitude must be 'ground' or 'prior', got {self.altitude!r}")

    def with_(self, **kw) -> "SearchPreset":
        return replace(self, **kw)

    def offsets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Yaw, pitch, roll offsets (deg) around the prior."""

        def grid(rng: float, step: float) -> np.ndarray:
            n = int(np.floor(rng / step + 1e-9))
            return np.arange(-n, n + 1) * step

        return (grid(self.yaw_range_deg, self.yaw_step_deg), grid(self.pitch_range_deg, self.pitch_step_deg),
                grid(self.roll_range_deg, self.roll_step_deg))


#: Named presets (data, not code). paper-full is §3.6; paper-imu keeps altitude, pitch and
#: roll from the IMU as §4.3/§4.5 recommend.
PRESETS: dict[str, SearchPreset] = {
    p.name: p
    for p in (
        SearchPreset(PresetName.PAPER_FULL, 40.0, 1.0, 30.0, 1.0, 3.0, 1.0, 3.0, 1.0, altitude="prior"),
        SearchPreset(PresetName.PAPER_IMU, 40.0, 1.0, 30.0, 1.0, altitude="prior"),
        SearchPreset(PresetName.DEMO, 16.0, 1.5, 30.0, 2.0),
        SearchPreset(PresetName.SMALL, 6.0, 1.0, 10.0, 2.0),
        SearchPreset(PresetName.TINY, 2.0, 1.0, 4.0, 2.0),
    )
}


def get_preset(name: str) -> SearchPreset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown search preset {name!r} (known: {', '.join(PRESETS)})") from None


@dataclass(frozen=True)
class CandidateSet:
    """Candidate positions (P, 3) and rotation offsets; candidates = positions × rotations."""

    positions_m: np.ndarray  # (P, 3) camera centres, local frame
    grid_ij: np.ndarray  # (P, 2) integer grid indices (i along east, j along north) relative to the prior
    yaw_deg: np.ndarray  # (Y,) absolute yaws
    pitch_deg: np.ndarray  # (T,)
    roll_deg: np.ndarray  # (R,)
    spacing_m: float
    n_dropped: int  # grid points inside buildings / under overhangs / at walls
    #: (P,) height of the ground below each position (local frame; NaN where unknown, as from a DB)
    ground_m: np.ndarray | None = None

    @property
    def n_rotations(self) -> int:
        return len(self.yaw_deg) * len(self.pitch_deg) * len(self.roll_deg)

    @property
    def n_candidates(self) -> int:
        return len(self.positions_m) * self.n_rotations

    def rotations(self) -> np.ndarray:
        """(Y*T*R, 3) [yaw, pitch, roll] in C order (yaw slowest)."""
        y, p, r = np.meshgrid(self.yaw_deg, self.pitch_deg, self.roll_deg, indexing="ij")
        return np.stack([y.ravel(), p.ravel(), r.ravel()], axis=1)

    def pose(self, position_index: int, rotation_index: int) -> Pose:
        y, p, r = self.rotations()[rotation_index]
        return Pose(tuple(float(c) for c in self.positions_m[position_index]), float(y), float(p), float(r))


def ground_below(caster: RayCaster, xy_m: np.ndarray, max_surfaces: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Height of the lowest surface below each (x, y) (cast down through every layer) and whether anything was hit."""
    xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
    top = caster.scene.bounds_m()[1, 2] + 10.0
    z = np.full(len(xy), np.nan)
    origin_z = np.full(len(xy), top)
    active = np.arange(len(xy))
    down = np.array([0.0, 0.0, -1.0])
    for _ in range(max_surfaces):
        if not len(active):
            break
        o = np.column_stack([xy[active], origin_z[active]])
        h = caster.cast(o, np.broadcast_to(down, o.shape))
        hit = h.prim >= 0
        zh = o[:, 2] - h.t.astype(float)
        z[active[hit]] = zh[hit]
        origin_z[active[hit]] = zh[hit] - 1e-3
        active = active[hit]
    return z, np.isfinite(z)


def free_space(caster: RayCaster, points_m: np.ndarray, wall_clearance_m: float = 0.5, n_dirs: int = 16,
               up_check_m: float = 1e4) -> np.ndarray:
    """True where a camera can stand: nothing above it or within the clearance of it (no roof,
    no overhang: five vertical rays, at the point and ``wall_clearance_m`` east/west/north/south)
    and no wall within the clearance (``n_dirs`` horizontal rays)."""
    pts = np.asarray(points_m, dtype=float).reshape(-1, 3)
    c = wall_clearance_m
    ring = np.array([[0, 0, 0], [c, 0, 0], [-c, 0, 0], [0, c, 0], [0, -c, 0]], float)
    up_o = (pts[:, None, :] + ring[None]).reshape(-1, 3)
    up = caster.cast(up_o, np.broadcast_to([0.0, 0.0, 1.0], up_o.shape))
    ok = ~(up.t.reshape(len(pts), len(ring)) < up_check_m).any(axis=1)
    # the wall rays only where the vertical check passed (inside a building it never does)
    sel = np.flatnonzero(ok)
    a = np.linspace(0, 2 * np.pi, n_dirs, endpoint=False)
    dirs = np.column_stack([np.sin(a), np.cos(a), np.zeros_like(a)])
    o = np.repeat(pts[sel], n_dirs, axis=0)
    d = np.tile(dirs, (len(sel), 1))
    h = caster.cast(o, d)
    ok[sel] = (h.t.reshape(len(sel), n_dirs) >= wall_clearance_m).all(axis=1)
    return ok


def wall_distance_m(caster: RayCaster, points_m: np.ndarray, n_dirs: int = 16, max_m: float = 1e3) -> np.ndarray:
    """(N,) horizontal distance from each point to the nearest surface along ``n_dirs``
    evenly spaced horizontal rays (``max_m`` where none is hit)."""
    pts = np.asarray(points_m, dtype=float).reshape(-1, 3)
    if not len(pts):
        return np.zeros(0)
    ang = np.arange(n_dirs) * (2.0 * np.pi / n_dirs)
    dirs = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(n_dirs)])
    h = caster.cast(np.repeat(pts, n_dirs, axis=0), np.tile(dirs, (len(pts), 1)))
    t = np.where(np.isfinite(h.t), h.t, max_m).reshape(len(pts), n_dirs)
    return np.minimum(t.min(axis=1), max_m)


def ground_height_m(caster: RayCaster, position_m) -> float | None:
    """Height of the ground (the lowest surface) below one local-frame point (x, y[, z]),
    or None where nothing is below it (off the model)."""
    p = np.asarray(position_m, dtype=float).reshape(-1)
    z, ok = ground_below(caster, p[None, :2])
    return float(z[0]) if ok[0] else None


def camera_altitude_m(ground_m: float | None, camera_height_m: float, prior_altitude_m: float | None = None,
                      altitude_accuracy_m: float | None = None) -> tuple[float | None, str]:
    """Where the cameras stand (local-frame height) and why: at the prior's altitude when it
    has one with a stated vertical accuracy (``"prior"``), else the ground + the camera
    height (``"ground"``; None when the ground is unknown)."""
    if prior_altitude_m is not None and altitude_accuracy_m is not None:
        return float(prior_altitude_m), "prior"
    return (None if ground_m is None else float(ground_m) + float(camera_height_m)), "ground"


def height_warning(prior_altitude_m: float | None, ground_m: float | None, camera_height_m: float,
                   altitude_accuracy_m: float | None) -> str | None:
    """A warning when the prior's altitude and the ground + camera height disagree by more
    than the stated vertical accuracy + 1 m (both heights named; local-frame values, the
    caller adds the origin for model heights), else None. Without a stated accuracy the
    altitude is not trusted and nothing is compared."""
    if prior_altitude_m is None or ground_m is None or altitude_accuracy_m is None:
        return None
    expect = float(ground_m) + float(camera_height_m)
    diff = float(prior_altitude_m) - expect
    if abs(diff) <= float(altitude_accuracy_m) + 1.0:
        return None
    return (f"the prior's altitude {prior_altitude_m:.2f} m (±{altitude_accuracy_m:g} m) is {abs(diff):.1f} m "
            f"{'above' if diff > 0 else 'below'} the model's ground + camera height ({ground_m:.2f} + {camera_height_m:g} = "
            f"{expect:.2f} m): the cameras stand at the prior's altitude; check the model's ground (--terrain) or the altitude")


def make_candidates(
    caster: RayCaster,
    prior: Pose,
    preset: SearchPreset,
    wall_clearance_m: float = 0.5,
    *,
    camera_height_m: float | None = None,
    altitude_m: float | None = None,
) -> CandidateSet:
    """Candidate positions on a disc around the prior and rotations around its angles.

    Heights: ``altitude_m`` (local frame; the prior's altitude when it states a vertical
    accuracy) puts every camera at that height; else ``preset.altitude == "prior"`` at the
    prior pose's height; else the ground below each position + ``camera_height_m`` (default
    ``preset.height_above_ground_m``). ``CandidateSet.ground_m`` keeps the ground below
    each position either way (a height search steps from it)."""
    if camera_height_m is not None and not (np.isfinite(camera_height_m) and 0.0 <= camera_height_m <= 1000.0):
        raise ValueError(f"camera_height_m must be in [0, 1000] m, got {camera_height_m}")
    if altitude_m is not None and not np.isfinite(altitude_m):
        raise ValueError(f"altitude_m must be finite, got {altitude_m}")
    n = int(np.floor(preset.radius_m / preset.spacing_m + 1e-9))
    i, j = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1), indexing="ij")
    i, j = i.ravel(), j.ravel()
    keep = (i**2 + j**2) * preset.spacing_m**2 <= preset.radius_m**2 + 1e-9
    i, j = i[keep], j[keep]
    xy = np.column_stack([prior.position_m[0] + i * preset.spacing_m, prior.position_m[1] + j * preset.spacing_m])
    zg, has_ground = ground_below(caster, xy)
    if altitude_m is not None:
        z = np.full(len(xy), float(altitude_m))
    elif preset.altitude == "ground":
        z = zg + (preset.height_above_ground_m if camera_height_m is None else float(camera_height_m))
    else:
        z = np.full(len(xy), float(prior.position_m[2]))
    pts = np.column_stack([xy, np.where(has_ground, z, prior.position_m[2])])
    ok = has_ground.copy()
    ok[has_ground] = free_space(caster, pts[has_ground], wall_clearance_m)  # only where a camera could stand
    dy, dp, dr = preset.offsets()
    return CandidateSet(
        positions_m=pts[ok],
        grid_ij=np.column_stack([i, j])[ok],
        yaw_deg=wrap_deg(prior.yaw_deg + dy),
        pitch_deg=np.clip(prior.pitch_deg + dp, -90, 90),
        roll_deg=prior.roll_deg + dr,
        spacing_m=preset.spacing_m,
        n_dropped=int((~ok).sum()),
        ground_m=zg[ok],
    )
