"""Figures of an episode: coverage against steps and against distance travelled, and a top-down
trajectory over the scene footprint."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .metrics import coverage_vs_distance, rotation_fraction


def draw_footprint(ax, mesh, max_faces: int = 60_000) -> None:
    """Draw the mesh from above, faces shaded by height (upward faces only, tallest on top)."""
    from matplotlib.collections import PolyCollection

    faces = mesh.faces
    up = mesh.face_normals[:, 2] > 0.2
    faces = faces[up]
    if len(faces) > max_faces:
        faces = faces[np.linspace(0, len(faces) - 1, max_faces).astype(int)]
    tris = mesh.vertices[faces]
    height = tris[:, :, 2].mean(axis=1)
    order = np.argsort(height)
    coll = PolyCollection(tris[order][:, :, :2], array=height[order], cmap="Greys", edgecolors="none", alpha=0.9)
    ax.add_collection(coll)
    return coll


def plot_episode(result, mesh, path: str | Path, bounds=None, camera_box=None) -> Path:
    """Write a PNG with the coverage curve against steps (left), against metres travelled
    (middle) and the top-down trajectory (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_cov, ax_dist, ax_top) = plt.subplots(1, 3, figsize=(17, 5.2), gridspec_kw={"width_ratios": [1, 1, 1.15]})

    cov = np.asarray(result.coverage)
    ax_cov.plot(np.arange(len(cov)), cov, lw=2, color="tab:blue")
    ax_cov.fill_between(np.arange(len(cov)), cov, alpha=0.15, color="tab:blue")
    ax_cov.set(xlabel="step", ylabel="coverage of visible surface", ylim=(0, 1), xlim=(0, max(1, len(cov) - 1)),
               title=f"{result.strategy}: AUC {result.auc:.3f}, final {result.final_coverage:.3f}")
    ax_cov.grid(alpha=0.3)
    _draw_distance_curve(ax_dist, result)

    coll = draw_footprint(ax_top, mesh)
    fig.colorbar(coll, ax=ax_top, label="surface height (m)", shrink=0.8)
    poses = np.asarray(result.poses)
    xy = poses[:, :2, 3]
    t = np.arange(len(xy))
    ax_top.plot(xy[:, 0], xy[:, 1], color="tab:orange", lw=1, alpha=0.6)
    sc = ax_top.scatter(xy[:, 0], xy[:, 1], c=t, cmap="viridis", s=18, zorder=3)
    heading = poses[:, :2, 2]
    norm = np.linalg.norm(heading, axis=1, keepdims=True)
    heading = np.divide(heading, norm, out=np.zeros_like(heading), where=norm > 1e-6)
    ax_top.quiver(xy[:, 0], xy[:, 1], heading[:, 0], heading[:, 1], t, cmap="viridis", scale=25, width=0.004, zorder=3)
    ax_top.scatter(*xy[0], marker="*", s=220, color="tab:green", edgecolor="k", zorder=4, label="start")
    ax_top.scatter(*xy[-1], marker="X", s=120, color="tab:red", edgecolor="k", zorder=4, label="end")
    fig.colorbar(sc, ax=ax_top, label="step", shrink=0.8)
    for box, style, label in ((bounds, "--", "scene bounds"), (camera_box, ":", "camera box")):
        if box is not None:
            lo, hi = np.asarray(box.min), np.asarray(box.max)
            ax_top.plot([lo[0], hi[0], hi[0], lo[0], lo[0]], [lo[1], lo[1], hi[1], hi[1], lo[1]], style,
                        color="k", lw=1, label=label)
    ax_top.set_aspect("equal")
    ax_top.autoscale_view()
    ax_top.set(xlabel="x (m)", ylabel="y (m)",
               title=f"{result.scene}: top-down trajectory ({len(xy) - 1} steps, {result.refused_moves} refused)")
    ax_top.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=4, fontsize=8, frameon=False)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _draw_distance_curve(ax, result) -> None:
    """Coverage against metres travelled; a rotation in place is a vertical step at one distance."""
    distance, cov = coverage_vs_distance(result.poses, result.coverage)
    ax.plot(distance, cov, lw=2, color="tab:purple")
    right = 1.03 * float(distance[-1]) if distance[-1] > 0 else 1.0
    ax.set(xlabel="distance travelled (m)", ylabel="coverage of visible surface", ylim=(0, 1),
           xlim=(-0.02 * right, right),  # room left of 0: a run that only turned is a vertical line there
           title=f"path {distance[-1]:.1f} m, {100 * rotation_fraction(result.poses, result.actions):.0f} % of steps "
           "turning in place")
    ax.grid(alpha=0.3)


def summary_table(rows: Sequence[tuple[str, str]]) -> str:
    """A two-column plain-text table."""
    kw = max(len(k) for k, _ in rows)
    vw = max(len(v) for _, v in rows)
    line = "+" + "-" * (kw + 2) + "+" + "-" * (vw + 2) + "+"
    body = "\n".join(f"| {k.ljust(kw)} | {v.ljust(vw)} |" for k, v in rows)
    return f"{line}\n{body}\n{line}"
