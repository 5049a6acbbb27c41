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


def plot_map(
    path, scene: Scene, *, truth: Pose | None = None, prior: Pose | None = None, estimate: Pose | None = None,
    radius_m: float | None = None, positions_m: np.ndarray | None = None, values: np.ndarray | None = None,
    title: str = "", value_label: str = "likelihood (best over rotations)", zoom_m: float | None = None,
) -> Path:
    """Top-down map: building roofs, candidate positions coloured by value, truth/prior/estimate with headings."""
    plt = _plt()
    from matplotlib.collections import PolyCollection

    fig, ax = plt.subplots(figsize=(7.5, 7.5))
    ax.add_collection(PolyCollection(footprint_triangles(scene), facecolors="#b9b9b9", edgecolors="none"))
    if positions_m is not None and values is not None and len(positions_m):
        sc = ax.scatter(positions_m[:, 0], positions_m[:, 1], c=values, s=18, cmap="viridis", marker="s", linewidths=0)
        fig.colorbar(sc, ax=ax, fraction=0.046, pad=0.04, label=value_label)
    center = prior or truth or estimate
    L = 6.0
    for pose, color, label, marker in ((truth, "#1a9641", "truth", "*"), (prior, "#d7191c", "prior (GNSS/IMU)", "o"),
                                       (estimate, "#2b83ba", "estimate", "X")):
        if pose is None:
            continue
        x, y = pose.position_m[0], pose.position_m[1]
        ax.plot(x, y, marker=marker, color=color, markersize=13 if marker == "*" else 10, markeredgecolor="k", linestyle="none",
                label=label)
        yr = np.deg2rad(pose.yaw_deg)
        ax.annotate("", xy=(x + L * np.sin(yr), y + L * np.cos(yr)), xytext=(x, y), arrowprops=dict(arrowstyle="->", color=color, lw=2))
    if radius_m and center is not None:
        ax.add_patch(plt.Circle(center.position_m[:2], radius_m, fill=False, ls="--", color="#d7191c", lw=1))
    if center is not None:
        z = zoom_m or (radius_m * 1.6 if radius_m else 60.0)
        ax.set_xlim(center.position_m[0] - z, center.position_m[0] + z)
        ax.set_ylim(center.position_m[1] - z, center.position_m[1] + z)
    else:
        ax.autoscale()
    ax.set_aspect("equal")
    ax.set_xlabel("east (m, local)")
    ax.set_ylabel("north (m, local)")
    ax.legend(loc="upper right", fontsize=9)
    ax.set_title(title or "top-down map (grey: buildings; arrows: yaw)", fontsize=10)
    p = _savefig_atomic(fig, path)
    plt.close(fig)
    return p


def plot_heatmap(path, grid_ij: np.ndarray, spacing_m: float, values: np.ndarray, *, truth_offset_m=None, title: str = "") -> Path:
    """Table V-style heatmap of the likelihood over the candidate grid (best over rotations)."""
    plt = _plt()
    i, j = grid_ij[:, 0], grid_ij[:, 1]
    n = int(max(np.abs(i).max(), np.abs(j).max()))
    img = np.full((2 * n + 1, 2 * n + 1), np.nan)
    img[j + n, i + n] = values
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    ext = (-(n + 0.5) * spacing_m, (n + 0.5) * spacing_m, -(n + 0.5) * spacing_m, (n + 0.5) * spacing_m)
    im = ax.imshow(img, origin="lower", extent=ext, cmap="magma", interpolation="nearest")
    fig.colorbar(im, ax=ax, label="likelihood (eq. 20), best over rotations")
    b = int(np.nanargmax(np.where(np.isnan(values), -np.inf, values)))
    ax.plot(i[b] * spacing_m, j[b] * spacing_m, "X", color="cyan", markersize=11, markeredgecolor="k", label="best candidate")
    ax.plot(0, 0, "o", color="red", markersize=8, markeredgecolor="k", label="prior")
    if truth_offset_m is not None:
        ax.plot(truth_offset_m[0], truth_offset_m[1], "*", color="lime", markersize=14, markeredgecolor="k", label="truth")
    ax.set_xlabel("east of prior (m)")
    ax.set_ylabel("north of prior (m)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title or "likelihood over candidate positions (white: excluded)", fontsize=10)
    p = _savefig_atomic(fig, path)
    plt.close(fig)
    return p
