"""Pictures of an update: the model's facades in plan, coloured by change."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io import atomic_write

__all__ = ["plot_changes"]


def plot_changes(path: str | Path, result, truth_changed: np.ndarray | None = None, title: str = "") -> Path:
    """Plan view of the walls (faces within 30° of vertical, drawn as their horizontal extent):
    unseen light grey, seen and kept dark grey, changed in the new class's colour.  With
    ``truth_changed`` ((F,) bool, synthetic cities) missed changes are outlined red and
    false repaints marked with a black cross.  The used views' positions are dots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    sc = result.original
    cs = sc.class_set
    tri = sc.triangles_m()
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    wall = np.abs(n[:, 2]) < 0.5
    seen = np.zeros(sc.n_faces, bool)
    seen[result.evidence.seen_faces()] = True
    changed = {c.face: cs.id(c.new_class) for c in result.changes}
    segs, cols, widths = [], [], []
    for f in np.flatnonzero(wall):
        xy = tri[f, :, :2]
        d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
        i, j = np.unravel_index(np.argmax(d), d.shape)
        segs.append([xy[i], xy[j]])
        if f in changed:
            cols.append(np.asarray(cs.colors_rgb[changed[f]]) / 255.0)
            widths.append(3.5)
        elif seen[f]:
            cols.append((0.35, 0.35, 0.35))
            widths.append(1.2)
        else:
            cols.append((0.85, 0.85, 0.85))
            widths.append(0.8)
    fig, ax = plt.subplots(figsize=(9, 9))
    ax.add_collection(LineCollection(segs, colors=cols, linewidths=widths))
    if truth_changed is not None:
        wf = np.flatnonzero(wall)
        miss = [s for s, f in zip(segs, wf) if truth_changed[f] and seen[f] and f not in changed]
        if miss:
            ax.add_collection(LineCollection(miss, colors="red", linewidths=0.8, linestyles="dotted"))
        fp = [f for f in changed if not truth_changed[f]]
        if fp:
            c = tri[fp, :, :2].mean(1)
            ax.plot(c[:, 0], c[:, 1], "kx", ms=5, label=f"false repaint ({len(fp)} faces)")
    pos = np.array([v.pose.position_m[:2] for v in result.evidence.views]) if result.evidence.views else np.zeros((0, 2))
    if len(pos):
        ax.plot(pos[:, 0], pos[:, 1], "o", color="tab:red", ms=3, label=f"used views ({len(pos)})")
    for cid in sorted(set(changed.values())):
        ax.plot([], [], color=np.asarray(cs.colors_rgb[cid]) / 255.0, lw=3.5, label=f"changed to {cs.names[cid]}")
    ax.plot([], [], color=(0.35, 0.35, 0.35), lw=1.2, label="seen, kept")
    ax.autoscale()
    ax.set_aspect("equal")
    ax.set_xlabel("east (m, local)")
    ax.set_ylabel("north (m, local)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title or f"{sc.name}: {len(result.changes)} faces relabelled from {result.n_used} views")
    path = Path(path)
    out = atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight"))
    plt.close(fig)
    return out
