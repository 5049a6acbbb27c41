"""Truth-free map of a track: buildings, GNSS fixes, estimates with 68 % circles and yaw arrows."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..viz import _plt, _savefig_atomic, footprint_triangles

__all__ = ["plot_track"]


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
