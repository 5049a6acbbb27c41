"""Pictures people look at: query vs candidate overlays, likelihood heatmaps (Table V), maps."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .citymodel.scene import Scene
from .classes import VOID, ClassSet
from .frames import Pose
from .io import atomic_write


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_png_atomic(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB (H, W, 3) or label (H, W) uint8 image as PNG atomically."""
    from PIL import Image

    return atomic_write(path, lambda tmp: Image.fromarray(np.ascontiguousarray(rgb)).save(tmp, format="PNG"))


def _savefig_atomic(fig, path: Path) -> Path:
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight"))


def _legend(ax, class_set: ClassSet) -> None:
    from matplotlib.patches import Patch

    handles = [Patch(facecolor=np.array(c) / 255.0, edgecolor="k", label=n) for n, c in zip(class_set.names, class_set.colors_rgb)]
    handles.append(Patch(facecolor="white", edgecolor="k", label="void"))
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.02), ncol=len(handles), fontsize=8, frameon=False)


def disagreement_rgb(query: np.ndarray, candidate: np.ndarray) -> np.ndarray:
    """Agreement map: grey where the classes agree, red where they differ, white where either is void."""
    out = np.full((*query.shape, 3), 255, np.uint8)
    valid = (query != VOID) & (candidate != VOID)
    out[valid & (query == candidate)] = (150, 150, 150)
    out[valid & (query != candidate)] = (220, 30, 30)
    return out


def plot_match(path, query: np.ndarray, candidate: np.ndarray, class_set: ClassSet, title: str = "") -> Path:
    """Query | best candidate | disagreement, side by side with a class legend."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.4))
    dis = disagreement_rgb(query, candidate)
    valid = (query != VOID) & (candidate != VOID)
    share = float((query[valid] != candidate[valid]).mean()) if valid.any() else float("nan")
    for ax, img, t in zip(
        axes,
        (class_set.colorize(query), class_set.colorize(candidate), dis),
        ("query (segmented photo)", "best candidate (rendered model)", f"disagreement: red = classes differ ({share:.1%})"),
    ):
        ax.imshow(img, interpolation="nearest")
        ax.set_title(t, fontsize=10)
        ax.set_axis_off()
    _legend(axes[1], class_set)
    if title:
        fig.suptitle(title, fontsize=11)
    p = _savefig_atomic(fig, path)
    plt.close(fig)
    return p


def footprint_triangles(scene: Scene, min_up: float = 0.7) -> np.ndarray:
    """(K, 3, 2) xy of upward-facing faces above the lowest level (roofs): a top-down map of the buildings."""
    tri = scene.triangles_m()
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    up = np.abs(n[:, 2]) / np.maximum(norm, 1e-12) > min_up
    zmin = tri[:, :, 2].min()
    raised = tri[:, :, 2].min(axis=1) > zmin + 1.0
    return tri[up & raised][:, :, :2]


#: One colour map and one axis convention for every likelihood picture (heatmap, map, viewer).
LIKELIHOOD_CMAP = "viridis"
AXIS_X_LABEL = "east of the prior (m, model grid)"
AXIS_Y_LABEL = "north of the prior (m, model grid)"
#: Marks, drawn in this order (higher z on top): the truth above the estimate above the prior.
_MARKS = {  # name: (colour, marker, size, zorder)
    "prior": ("#d7191c", "o", 9, 5),
    "estimate": ("#2b83ba", "X", 11, 6),
    "truth": ("#1a9641", "*", 15, 7),
}


def _mark(ax, name: str, xy, label: str, yaw_deg: float | None = None, arrow_m: float = 0.0) -> None:
    color, marker, size, z = _MARKS[name]
    ax.plot(xy[0], xy[1], marker=marker, color=color, markersize=size, markeredgecolor="k", linestyle="none", label=label,
            zorder=z)
    if yaw_deg is not None and arrow_m > 0:
        yr = np.deg2rad(yaw_deg)  # clockwise from grid north
        ax.annotate("", xy=(xy[0] + arrow_m * np.sin(yr), xy[1] + arrow_m * np.cos(yr)), xytext=(xy[0], xy[1]),
                    arrowprops=dict(arrowstyle="->", color=color, lw=2), zorder=z)


def _circles(ax, centre_xy, radius_m: float | None, estimate_xy, accuracy_m: float | None) -> None:
    from matplotlib.patches import Circle

    if radius_m:
        ax.add_patch(Circle(centre_xy, radius_m, fill=False, ls="--", color="#d7191c", lw=1, zorder=4,
                            label=f"search region ({radius_m:.1f} m)"))
    if accuracy_m and estimate_xy is not None and np.isfinite(accuracy_m):
        ax.add_patch(Circle(estimate_xy, accuracy_m, fill=False, ls="-", color="#2b83ba", lw=1.5, zorder=4,
                            label=f"68 % radius of the estimate ({accuracy_m:.1f} m)"))


def map_figure(
    scene: Scene, *, truth: Pose | None = None, prior: Pose | None = None, estimate: Pose | None = None,
    radius_m: float | None = None, positions_m: np.ndarray | None = None, values: np.ndarray | None = None,
    title: str = "", value_label: str = "likelihood (eq. 20), best over rotations", zoom_m: float | None = None,
    accuracy_m: float | None = None,
):
    """The figure :func:`plot_map` saves (matplotlib Figure; axes: metres from the prior)."""
    plt = _plt()
    from matplotlib.collections import PolyCollection

    center = prior or truth or estimate
    c0 = np.zeros(2) if center is None else np.asarray(center.position_m[:2], float)
    fig, ax = plt.subplots(figsize=(7.5, 7.5))
    tri = footprint_triangles(scene)
    ax.add_collection(PolyCollection(tri - c0 if len(tri) else tri, facecolors="#b9b9b9", edgecolors="none",
                                     label="buildings (roofs)", zorder=1))
    if positions_m is not None and values is not None and len(positions_m):
        xy = np.asarray(positions_m, float)[:, :2] - c0
        sc = ax.scatter(xy[:, 0], xy[:, 1], c=values, s=18, cmap=LIKELIHOOD_CMAP, marker="s", linewidths=0, zorder=2,
                        label="candidate positions (colour: likelihood)")
        fig.colorbar(sc, ax=ax, fraction=0.046, pad=0.04, label=value_label)
    est_xy = None if estimate is None else np.asarray(estimate.position_m[:2], float) - c0
    _circles(ax, (0.0, 0.0), radius_m, est_xy, accuracy_m)
    for pose, name, label in ((prior, "prior", "prior (GNSS/IMU)"), (estimate, "estimate", "estimate"), (truth, "truth", "truth")):
        if pose is not None:
            _mark(ax, name, np.asarray(pose.position_m[:2], float) - c0, label, pose.yaw_deg, 6.0)
    z = zoom_m or (radius_m * 1.6 if radius_m else 60.0)
    ax.set_xlim(-z, z)
    ax.set_ylim(-z, z)
    ax.set_aspect("equal")
    ax.set_xlabel(AXIS_X_LABEL)
    ax.set_ylabel(AXIS_Y_LABEL)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title or "top-down map (arrows: yaw, clockwise from grid north)", fontsize=10)
    return fig


def plot_map(path, scene: Scene, **kw) -> Path:
    """Top-down map: building roofs, candidate positions coloured by likelihood, truth / prior /
    estimate with headings, the search circle and the estimate's 68 % circle, in metres from the
    prior (the heatmap's axes and colour map). Keywords: :func:`map_figure`'s."""
    plt = _plt()
    fig = map_figure(scene, **kw)
    p = _savefig_atomic(fig, path)
    plt.close(fig)
    return p


def heatmap_figure(grid_ij: np.ndarray, spacing_m: float, values: np.ndarray, *, truth_offset_m=None, title: str = "",
                   estimate_offset_m=None, accuracy_m: float | None = None, radius_m: float | None = None,
                   grid_offset_m=(0.0, 0.0)):
    """The figure :func:`plot_heatmap` saves. ``grid_offset_m``: where grid node (0, 0) lies
    east/north of the prior (a DB grid is aligned to its nodes, not to the prior)."""
    plt = _plt()
    i, j = np.asarray(grid_ij)[:, 0], np.asarray(grid_ij)[:, 1]
    n = int(max(np.abs(i).max(), np.abs(j).max()))
    img = np.full((2 * n + 1, 2 * n + 1), np.nan)
    img[j + n, i + n] = values
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    ox, oy = float(grid_offset_m[0]), float(grid_offset_m[1])
    h = (n + 0.5) * spacing_m  # one cell per grid node, spacing_m wide, centred on the node
    im = ax.imshow(img, origin="lower", extent=(ox - h, ox + h, oy - h, oy + h), cmap=LIKELIHOOD_CMAP,
                   interpolation="nearest", zorder=1)
    fig.colorbar(im, ax=ax, label="likelihood (eq. 20), best over rotations")
    b = int(np.nanargmax(np.where(np.isnan(values), -np.inf, values)))
    best = (ox + i[b] * spacing_m, oy + j[b] * spacing_m)
    ax.plot(*best, "s", color="none", markersize=10, markeredgecolor="cyan", markeredgewidth=2, linestyle="none",
            label="best grid candidate", zorder=5)
    _circles(ax, (0.0, 0.0), radius_m, estimate_offset_m, accuracy_m)
    _mark(ax, "prior", (0.0, 0.0), "prior")
    if estimate_offset_m is not None:
        _mark(ax, "estimate", estimate_offset_m, "estimate (refined)")
    if truth_offset_m is not None:
        _mark(ax, "truth", truth_offset_m, "truth")
    ax.set_xlabel(AXIS_X_LABEL)
    ax.set_ylabel(AXIS_Y_LABEL)
    ax.set_aspect("equal")
    from matplotlib.patches import Patch

    handles, _ = ax.get_legend_handles_labels()
    handles.append(Patch(facecolor="white", edgecolor="k", label="no candidate (building, wall) or not scored"))
    ax.legend(handles=handles, loc="upper right", fontsize=7)
    ax.set_title(title or f"likelihood over candidate positions ({spacing_m:g} m grid)", fontsize=10)
    return fig


def plot_heatmap(path, grid_ij: np.ndarray, spacing_m: float, values: np.ndarray, **kw) -> Path:
    """Table V-style heatmap of the likelihood over the candidate grid (best over rotations),
    in the map's colour map and axes (metres from the prior). Keywords: :func:`heatmap_figure`'s."""
    plt = _plt()
    fig = heatmap_figure(grid_ij, spacing_m, values, **kw)
    p = _savefig_atomic(fig, path)
    plt.close(fig)
    return p
