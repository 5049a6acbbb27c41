"""Truth-free map of a track: buildings, GNSS fixes, estimates with 68 % circles and yaw arrows,
and the odometry path as the filter aligned it (its yaw offset and scale, anchored at the
first estimate)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..viz import _plt, _savefig_atomic, footprint_triangles

__all__ = ["plot_track", "odometry_path"]


def odometry_path(res) -> np.ndarray | None:
    """(N, 2) local-frame path of the frames' odometry, rotated by the filter's yaw offset,
    scaled by its scale and anchored at the first frame with both odometry and an estimate;
    None without odometry or without that fit."""
    from .motion import rotate_cw

    fit = (res.filter or {}).get("odometry") or {}
    theta, scale = fit.get("yaw_offset_deg"), fit.get("scale") or 1.0
    if theta is None:
        return None
    rows = [(f.frame.odom, getattr(f, res.mode)) for f in res.frames if f.frame.odom is not None]
    anchor = next(((o, est) for o, est in rows if est is not None), None)
    if anchor is None:
        return None
    o0, e0 = np.array(anchor[0][:2], float), np.array(anchor[1]["position_local_m"][:2], float)
    d = np.array([o[:2] for o, _ in rows], float) - o0
    return e0 + float(scale) * rotate_cw(d, float(theta))


def plot_track(path, res, truths=None, title: str = "") -> Path:
    plt = _plt()
    from matplotlib.collections import PolyCollection

    scene = res.scene
    fig, ax = plt.subplots(figsize=(8, 8))
    ax.add_collection(PolyCollection(footprint_triangles(scene), facecolors="#b9b9b9", edgecolors="none"))
    g, e = [], []
    for f in res.frames:
        fr = f.frame
        if fr.position_model is not None:
            v = list(fr.position_model) + [scene.origin_m[2]] * (3 - len(fr.position_model))
            g.append(scene.to_local(np.array(v, float))[:2])
        est = getattr(f, res.mode)
        if est is not None:
            p = est["position_local_m"]
            e.append(p[:2])
            ax.add_patch(plt.Circle(p[:2], est["horizontal_accuracy_m"], fill=False, color="#2b83ba", lw=0.8))
            y = np.radians(est["yaw_deg"])
            ax.annotate("", xy=(p[0] + 3 * np.sin(y), p[1] + 3 * np.cos(y)), xytext=(p[0], p[1]),
                        arrowprops=dict(arrowstyle="->", color="#2b83ba", lw=1))
    pts = []
    if g:
        g = np.array(g)
        ax.plot(g[:, 0], g[:, 1], "o", color="#d7191c", ms=4, label="GNSS")
        pts.append(g)
    if e:
        e = np.array(e)
        ax.plot(e[:, 0], e[:, 1], "-X", color="#2b83ba", ms=6, label=f"estimate ({res.mode}, 68 % circles)")
        pts.append(e)
    od = odometry_path(res)
    if od is not None:
        fit = res.filter["odometry"]
        ax.plot(od[:, 0], od[:, 1], "--", color="#7b3294", lw=1.2,
                label=f"odometry (aligned: yaw offset {fit['yaw_offset_deg']:.1f}°, scale {fit.get('scale') or 1.0:.3f})")
        pts.append(od)
    if truths is not None:
        t = np.array([p.position_m[:2] for p in truths])
        ax.plot(t[:, 0], t[:, 1], "*", color="#1a9641", ms=8, label="truth")
    if pts:
        a = np.vstack(pts)
        lo, hi = a.min(axis=0) - 20, a.max(axis=0) + 20
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("east (m, local)")
    ax.set_ylabel("north (m, local)")
    ax.legend(loc="upper right", fontsize=9)
    ax.set_title(title or "track (grey: buildings)", fontsize=10)
    p = _savefig_atomic(fig, Path(path))
    plt.close(fig)
    return p
