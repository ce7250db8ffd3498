"""The figures of the benchmark report: coverage curves (against steps and against distance
travelled), the Fig. 9 std chart, and trajectory figures (top-down and an oblique ray-cast view, the
path coloured by step)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..metrics import coverage_vs_distance
from .report_rows import (
    STRATEGY_ORDER,
    cell_stats,
    metric_value,
    ordered_scenes,
    ordered_strategies,
    std_of_final_coverage,
)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _strategy_colours(strategies: Sequence[str]) -> dict[str, str]:
    fixed = {"magician": "tab:red", "greedy": "tab:blue", "frontier": "tab:green", "random": "tab:gray",
             "scone": "tab:cyan", "fisher": "tab:purple"}
    spare = iter(["tab:orange", "tab:brown", "tab:pink", "tab:olive"])
    return {s: fixed.get(s) or next(spare, "k") for s in strategies}


def plot_curves(rows: Sequence[dict], scene: str, path: str | Path) -> Path:
    """Coverage curves of one scene: mean over starts per strategy with a ± 1 std band."""
    plt = _pyplot()
    mine = [r for r in rows if r["scene"] == scene]
    strategies = ordered_strategies(mine)
    colours = _strategy_colours(strategies)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    steps = 1
    for strategy in strategies:
        curves = np.stack([np.asarray(r["coverage"], dtype=float) for r in mine if r["strategy"] == strategy])
        mean, std = curves.mean(0), curves.std(0)
        steps = max(steps, len(mean) - 1)
        x = np.arange(len(mean))
        ax.plot(x, mean, color=colours[strategy], lw=2, label=f"{strategy} (n={len(curves)})")
        ax.fill_between(x, np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1), color=colours[strategy], alpha=0.15)
    ax.set(xlabel="step", ylabel="coverage of the visible surface", xlim=(0, steps), ylim=(0, 1.02),
           title=f"{scene}: mean ± std over starts")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_distance_curves(rows: Sequence[dict], scene: str, path: str | Path) -> Path:
    """Coverage against metres travelled in one scene: one line per run (the runs travel different
    distances, so there is no common axis to average on), its end marked, and per strategy the
    mean path length and coverage-vs-distance AUC in the legend."""
    plt = _pyplot()
    mine = [r for r in rows if r["scene"] == scene and r.get("poses") is not None]
    strategies = ordered_strategies(mine)
    colours = _strategy_colours(strategies)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    farthest = 0.0
    for strategy in strategies:
        runs = [r for r in mine if r["strategy"] == strategy]
        curves = [coverage_vs_distance(r["poses"], r["coverage"]) for r in runs]
        aucs = [v for v in (metric_value(r, "coverage_distance_auc") for r in runs) if v is not None]
        label = (f"{strategy} (n={len(runs)}, path {np.mean([d[-1] for d, _ in curves]):.1f} m"
                 + (f", dist. AUC {np.mean(aucs):.3f})" if aucs else ")"))
        for i, (distance, coverage) in enumerate(curves):
            farthest = max(farthest, float(distance[-1]))
            ax.plot(distance, coverage, color=colours[strategy], lw=1.5, alpha=0.75, label=label if i == 0 else None)
            ax.scatter([distance[-1]], [coverage[-1]], color=colours[strategy], marker="x", s=30, zorder=3)
    right = 1.03 * farthest if farthest > 0 else 1.0
    # A little room left of 0: a run that only turned is a vertical line at 0 m, not hidden by the axis.
    ax.set(xlabel="distance travelled (m)", ylabel="coverage of the visible surface", xlim=(-0.02 * right, right),
           ylim=(0, 1.02), title=f"{scene}: coverage against distance, one line per start (x: end)")
    ax.grid(alpha=0.3)
    if strategies:
        ax.legend(loc="upper left", fontsize=8)  # the curves rise to the right: the upper left stays clear
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_std_chart(rows: Sequence[dict], path: str | Path) -> Path:
    """Supplementary Fig. 9: bars of the std of the final coverage per scene and strategy, and
    their average over all scenes."""
    plt = _pyplot()
    std = std_of_final_coverage(rows)
    strategies = ordered_strategies(rows)
    scenes = ordered_scenes(rows, "outdoor") + ordered_scenes(rows, "indoor")
    colours = _strategy_colours(strategies)
    labels = scenes + ["Average"]
    width = 0.8 / max(1, len(strategies))
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(labels) + 2), 4.2))
    for i, strategy in enumerate(strategies):
        values = [std.get((scene, strategy), np.nan) for scene in scenes]
        present = [v for v in values if not math.isnan(v)]
        values.append(float(np.mean(present)) if present else np.nan)
        x = np.arange(len(labels)) + (i - (len(strategies) - 1) / 2) * width
        ax.bar(x, values, width, color=colours[strategy], label=strategy)
    ax.set_xticks(np.arange(len(labels)), labels, rotation=30, ha="right")
    ax.axvline(len(scenes) - 0.5, color="k", lw=0.8, ls=":")
    n_starts = max((s.n for s in cell_stats(rows, "final_coverage").values()), default=0)
    top = max([v for v in std.values() if not math.isnan(v)], default=0.0)
    ax.set_ylim(0.0, max(0.05, 1.15 * top))
    title = f"std of the final coverage over {n_starts} start poses"
    if n_starts < 2:
        title = "std of the final coverage: one start pose, so no spread yet"
    ax.set(ylabel="std of final coverage", title=title)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def trajectory_row(rows: Sequence[dict], scene: str) -> Optional[dict]:
    """The run a scene's trajectory figure shows: its first start, magician if it ran (else the
    first strategy in table order)."""
    mine = [r for r in rows if r["scene"] == scene]
    if not mine:
        return None
    first = min(r["start"] for r in mine)
    mine = [r for r in mine if r["start"] == first]
    # magician first, then table order (STRATEGY_ORDER no longer starts with magician: issue 14).
    return min(mine, key=lambda r: (r["strategy"] != "magician",
                                    STRATEGY_ORDER.index(r["strategy"]) if r["strategy"] in STRATEGY_ORDER else 99))


def cutaway_height(scene) -> Optional[float]:
    """Height above which an indoor scene is cut away for drawing (its ceiling would hide the
    rooms): 70 % of the way from the floor to the ceiling, or for a planar robot without that
    metadata, halfway from its camera to the top of the bounds. ``None`` outdoors."""
    meta = scene.mesh.metadata
    if meta.get("ceiling_z") is not None:
        floor = float(meta.get("floor_z", 0.0))
        return floor + 0.7 * (float(meta["ceiling_z"]) - floor)
    if scene.spec.robot == "planar":
        return 0.5 * (scene.spec.planar.camera_height + scene.spec.bounds.max[2])
    return None


def oblique_pose(bounds_min, bounds_max, vfov_deg: float, azimuth_deg: float = -60.0, elevation_deg: float = 35.0) -> np.ndarray:
    """A camera-to-world pose [4, 4] (OpenCV axes) above and behind the scene, looking at the
    centre of the bounds from ``azimuth_deg`` (about +Z from +X) and ``elevation_deg`` above the
    horizontal, far enough that the bounds' enclosing sphere fits the vertical field of view."""
    lo, hi = np.asarray(bounds_min, dtype=float), np.asarray(bounds_max, dtype=float)
    centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) / 2
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    back = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    eye = centre + back * radius / math.sin(math.radians(vfov_deg) / 2) * 1.02
    forward = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = eye
    return pose


def render_oblique(scene, pose: np.ndarray, intrinsics, cut_z: Optional[float] = None) -> tuple[np.ndarray, np.ndarray]:
    """Ray cast the scene from ``pose`` with the depth sensor's Embree caster: returns the shade
    [H, W] in [0, 1] (NaN for sky) and the z-depth [H, W] (inf for sky).

    Shading is Lambertian on the hit triangle's normal (turned towards the camera, so the winding
    does not matter) under a light from the camera's upper left, dimmed with depth so that near
    and far walls separate. With ``cut_z`` the rays start where they cross that height: a
    clipping plane that opens an indoor floor like a doll's house."""
    from magician.schemas import pixel_rays

    from ..sensor import DepthSensor

    sensor = DepthSensor(scene.mesh, intrinsics, max_range=1e6)
    rays = pixel_rays(intrinsics).reshape(-1, 3)
    directions = rays @ pose[:3, :3].T  # world, z-depth 1 per unit t
    eye = pose[:3, 3]
    t0 = np.zeros(len(directions))
    if cut_z is not None and eye[2] > cut_z:
        going_down = directions[:, 2] < 0
        t0 = np.where(going_down, (cut_z - eye[2]) / np.where(going_down, directions[:, 2], -1.0), np.inf)
    origins = eye + directions * np.where(np.isfinite(t0), t0, 0.0)[:, None]
    t, prim = sensor.caster.cast(origins, directions)
    t = np.where(np.isfinite(t0), t + t0, np.inf)
    hit = np.isfinite(t) & (prim >= 0)
    normals = sensor.caster.face_normals[np.clip(prim, 0, None)]
    unit = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    normals = np.where((np.einsum("ij,ij->i", normals, unit) > 0)[:, None], -normals, normals)
    light = pose[:3, :3] @ np.array([-0.4, -0.8, -0.45])
    light /= np.linalg.norm(light)
    shade = 0.25 + 0.75 * np.clip(normals @ light, 0.0, 1.0)
    if hit.any():
        near, far = np.percentile(t[hit], [2, 98])
        shade *= 1.0 - 0.35 * np.clip((t - near) / max(far - near, 1e-9), 0.0, 1.0)
    shade = np.where(hit, shade, np.nan)
    return shade.reshape(intrinsics.height, intrinsics.width), t.reshape(intrinsics.height, intrinsics.width)


def project_points(points: np.ndarray, pose: np.ndarray, intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates [N, 2] and z-depths [N] of world ``points`` [N, 3] in a camera at ``pose``."""
    cam = (np.asarray(points, dtype=float) - pose[:3, 3]) @ pose[:3, :3]
    z = cam[:, 2]
    safe = np.where(z > 1e-9, z, np.nan)
    uv = np.stack([intrinsics.fx * cam[:, 0] / safe + intrinsics.cx, intrinsics.fy * cam[:, 1] / safe + intrinsics.cy], 1)
    return uv, z


def plot_trajectory(row: dict, scene, path: str | Path) -> Path:
    """Two panels of one run (supplementary Figs. 10-11): the path over the top-down footprint, and
    the path projected into an oblique ray-cast view of the mesh, both coloured by step; in the
    oblique view the stretches hidden behind the scene are drawn faint."""
    plt = _pyplot()
    poses = np.asarray(row["poses"], dtype=float)
    xyz = poses[:, :3, 3]
    steps = np.arange(len(xyz))
    norm = plt.Normalize(0, max(1, len(xyz) - 1))
    cut = cutaway_height(scene)

    fig, (ax_top, ax_obl) = plt.subplots(1, 2, figsize=(13, 5.4), gridspec_kw={"width_ratios": [1, 1.25]})
    _draw_top_down(ax_top, scene, xyz, steps, norm, cut)
    _draw_oblique(ax_obl, plt, scene, xyz, steps, norm, cut)
    sm = plt.cm.ScalarMappable(cmap="viridis", norm=norm)
    fig.colorbar(sm, ax=ax_obl, label="step", shrink=0.8)
    fig.suptitle(f"{row['scene']}: {row['strategy']} from start {row['start']}, {len(xyz) - 1} steps, "
                 f"final coverage {row['final_coverage']:.3f}, {row['refused_moves']} refused")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _draw_top_down(ax_top, scene, xyz: np.ndarray, steps: np.ndarray, norm, cut: Optional[float]) -> None:
    """The left panel of :func:`plot_trajectory`: the path over the footprint, bounds and robot area."""
    from matplotlib.collections import LineCollection

    from ..plots import draw_footprint

    spec = scene.spec
    # Top-down: the footprint of what lies below the cut, and the walls' section at the cut.
    mesh = scene.mesh
    if cut is not None:
        mesh = mesh.submesh([np.flatnonzero(mesh.triangles_center[:, 2] < cut)], append=True)
    draw_footprint(ax_top, mesh)
    if cut is not None:
        import trimesh

        section = trimesh.intersections.mesh_plane(scene.mesh, plane_normal=[0, 0, 1], plane_origin=[0, 0, cut])
        ax_top.add_collection(LineCollection(section[:, :, :2], colors="k", linewidths=1.0))
    segments = np.stack([xyz[:-1, :2], xyz[1:, :2]], axis=1)
    ax_top.add_collection(LineCollection(segments, cmap="viridis", norm=norm, array=steps[:-1], linewidths=2, zorder=3))
    ax_top.scatter(xyz[:, 0], xyz[:, 1], c=steps, cmap="viridis", norm=norm, s=12, zorder=4)
    ax_top.scatter(*xyz[0, :2], marker="*", s=220, color="tab:green", edgecolor="k", zorder=5, label="start")
    ax_top.scatter(*xyz[-1, :2], marker="X", s=120, color="tab:red", edgecolor="k", zorder=5, label="end")
    box = spec.planar.area if spec.robot == "planar" else spec.camera_box
    for b, style, label in ((spec.bounds, "--", "scene bounds"), (box, ":", "robot area" if spec.robot == "planar" else "camera box")):
        lo, hi = np.asarray(b.min), np.asarray(b.max)
        ax_top.plot([lo[0], hi[0], hi[0], lo[0], lo[0]], [lo[1], lo[1], hi[1], hi[1], lo[1]], style, color="k", lw=0.8, label=label)
    ax_top.set_aspect("equal")
    ax_top.autoscale_view()
    ax_top.set(xlabel="x (m)", ylabel="y (m)", title=f"top-down{' (cut at z = %.1f m)' % cut if cut is not None else ''}")
    ax_top.legend(loc="upper center", bbox_to_anchor=(0.5, -0.11), ncol=4, fontsize=8, frameon=False)


def _draw_oblique(ax_obl, plt, scene, xyz: np.ndarray, steps: np.ndarray, norm, cut: Optional[float]) -> None:
    """The right panel of :func:`plot_trajectory`: the path projected into an oblique ray-cast view."""
    from matplotlib.collections import LineCollection

    from magician.schemas import Intrinsics

    spec = scene.spec
    # Oblique: a ray-cast view from above and behind, the path projected into it.
    intrinsics = Intrinsics.from_vertical_fov(720, 480, 45.0)
    elevation = 55.0 if cut is not None else 35.0
    pose = oblique_pose(spec.bounds.min, spec.bounds.max, 45.0, elevation_deg=elevation)
    shade, depth = render_oblique(scene, pose, intrinsics, cut)
    cmap = plt.get_cmap("bone").copy()
    cmap.set_bad("white")
    ax_obl.imshow(np.ma.masked_invalid(shade), cmap=cmap, vmin=0.0, vmax=1.15, interpolation="bilinear")
    uv, z = project_points(xyz, pose, intrinsics)
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < intrinsics.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intrinsics.height)
    scale = float(np.linalg.norm(np.subtract(spec.bounds.max, spec.bounds.min)))
    hidden = np.zeros(len(xyz), dtype=bool)
    px = np.clip(np.nan_to_num(uv).astype(int), 0, [intrinsics.width - 1, intrinsics.height - 1])
    hidden[inside] = depth[px[inside, 1], px[inside, 0]] < z[inside] - 0.01 * scale
    ok = inside[:-1] & inside[1:]
    segs = np.stack([uv[:-1], uv[1:]], axis=1)[ok]
    alphas = np.where((hidden[:-1] | hidden[1:])[ok], 0.3, 1.0)
    colours = plt.get_cmap("viridis")(norm(steps[:-1][ok]))
    colours[:, 3] = alphas
    ax_obl.add_collection(LineCollection(segs, colors=colours, linewidths=2.2, zorder=3))
    dot = plt.get_cmap("viridis")(norm(steps[inside]))
    dot[:, 3] = np.where(hidden[inside], 0.3, 1.0)
    ax_obl.scatter(uv[inside, 0], uv[inside, 1], color=dot, s=10, zorder=4)
    if inside[0]:
        ax_obl.scatter(*uv[0], marker="*", s=220, color="tab:green", edgecolor="k", zorder=5)
    if inside[-1]:
        ax_obl.scatter(*uv[-1], marker="X", s=120, color="tab:red", edgecolor="k", zorder=5)
    # Crop to what was drawn: the scene's pixels and the path (the sphere fit leaves wide margins).
    rows_hit, cols_hit = np.nonzero(np.isfinite(shade))
    us = np.concatenate([cols_hit, uv[inside, 0]]) if len(cols_hit) else uv[inside, 0]
    vs = np.concatenate([rows_hit, uv[inside, 1]]) if len(rows_hit) else uv[inside, 1]
    if len(us):
        pad = 0.04 * max(np.ptp(us), np.ptp(vs), 1.0)
        ax_obl.set_xlim(max(0, us.min() - pad), min(intrinsics.width, us.max() + pad))
        ax_obl.set_ylim(min(intrinsics.height, vs.max() + pad), max(0, vs.min() - pad))
    ax_obl.set_axis_off()
    ax_obl.set_title("oblique ray-cast view (faint: path behind the scene)")
