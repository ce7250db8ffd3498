"""The benchmark report: tables in the layout of the paper's supplementary Tables 6-9, figures and
an index page, all rebuilt from ``results.jsonl`` (one JSON object per run, see
:mod:`magician.simulator.bench`).

Everything here is a pure function of the rows (plus the scene meshes for the trajectory figures),
so ``magician-bench --report-only`` gives exactly what the runs wrote.

Statistics (DESIGN §8, supplementary Fig. 9):

- a cell is ``mean ± std`` over the start poses of one scene and strategy; the std is the
  population std (``ddof = 0``), so a single start shows ``± 0.000`` rather than nothing;
- an **Average** row averages over the scenes of its group (outdoor, indoor, all): the mean of the
  per-scene means ``±`` the mean of the per-scene stds (Fig. 9 averages the per-scene stds the
  same way); a strategy missing some scenes says over how many it averaged.

Rows that carry an ``error`` (a failed run) are listed, never averaged. Rows with a ``sweep`` label
feed the sweep tables only; the main tables use the suite's own planner settings.
"""

from __future__ import annotations

import json
import math
import warnings
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Optional, Sequence

import numpy as np

STRATEGY_ORDER = ("magician", "greedy", "frontier", "random")
"""Column order of the tables (the DESIGN §7 strategies; other names follow alphabetically)."""

KINDS = ("outdoor", "indoor")

SWEEP_TITLES = {
    "horizon": "look-ahead steps N_d (layout of supplementary Table 8)",
    "proxy_density": "proxy point density, 1 = the planner's default (layout of supplementary Table 9)",
    "beam_width": "beam width N_b",
    "planning_scale": "planning render resolution relative to the sensor's",
    "execute_steps": "moves executed per plan N_f",
}

TABLES_FILE = "tables.md"
INDEX_FILE = "index.md"
STD_CHART_FILE = "std_final_coverage.png"
DRAWN_FILE = "figures.json"


# ---------------------------------------------------------------- rows


def load_results(path: str | Path) -> list[dict]:
    """The rows of a ``results.jsonl``; a line that is not valid JSON (a run killed while writing)
    is skipped with a warning rather than losing the whole file."""
    path = Path(path)
    if not path.exists():
        return []
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            warnings.warn(f"{path}:{number}: skipping a line that is not valid JSON (an interrupted write?)")
    return rows


def successful(rows: Iterable[dict]) -> list[dict]:
    """Rows of runs that finished, the last one per key (a re-run after a failure supersedes it)."""
    latest: dict[str, dict] = {}
    for row in rows:
        if not row.get("error"):
            latest[row["key"]] = row
    return list(latest.values())


def failures(rows: Iterable[dict]) -> list[dict]:
    """Failed runs whose key has no successful row (yet)."""
    rows = list(rows)
    done = {r["key"] for r in rows if not r.get("error")}
    return [r for r in rows if r.get("error") and r["key"] not in done]


def configuration_of(row: dict) -> str:
    """What makes rows comparable in one main table: steps, seed and planner settings."""
    return json.dumps({"steps": row["steps"], "seed": row["seed"], "settings": row["settings"]}, sort_keys=True)


def main_groups(rows: Iterable[dict]) -> list[list[dict]]:
    """Successful rows without a sweep label, split by configuration, largest first."""
    groups: dict[str, list[dict]] = defaultdict(list)
    for row in successful(rows):
        if not row.get("sweep"):
            groups[configuration_of(row)].append(row)
    return sorted(groups.values(), key=len, reverse=True)


def ordered_strategies(rows: Iterable[dict]) -> list[str]:
    names = {r["strategy"] for r in rows}
    return [s for s in STRATEGY_ORDER if s in names] + sorted(names - set(STRATEGY_ORDER))


def ordered_scenes(rows: Iterable[dict], kind: str) -> list[str]:
    """Scenes of one kind in first-seen order (the order the suite lists them)."""
    seen: dict[str, None] = {}
    for row in rows:
        if row.get("kind", "outdoor") == kind:
            seen.setdefault(row["scene"], None)
    return list(seen)


# ---------------------------------------------------------------- statistics


@dataclass(frozen=True)
class Stat:
    """``mean ± std`` of ``n`` values (or, for an Average row, over ``n`` scenes)."""

    mean: float
    std: float
    n: int

    def format(self, digits: int = 3) -> str:
        return f"{self.mean:.{digits}f} ± {self.std:.{digits}f}"


def metric_value(row: dict, metric: str) -> Optional[float]:
    """A run's scalar ``metric``: a row field, or ``novel_view_coverage`` from ``extra`` too."""
    value = row.get(metric)
    if value is None:
        value = row.get("extra", {}).get(metric)
    return None if value is None else float(value)


def cell_stats(rows: Iterable[dict], metric: str) -> dict[tuple[str, str], Stat]:
    """Per (scene, strategy): mean and population std of ``metric`` over the starts."""
    values: dict[tuple[str, str], list[float]] = defaultdict(list)
    for row in rows:
        value = metric_value(row, metric)
        if value is not None:
            values[(row["scene"], row["strategy"])].append(value)
    return {key: Stat(float(np.mean(v)), float(np.std(v)), len(v)) for key, v in values.items()}


def group_average(stats: dict[tuple[str, str], Stat], scenes: Sequence[str], strategy: str) -> Optional[Stat]:
    """The Average row's cell: mean of the per-scene means ± mean of the per-scene stds, over the
    ``scenes`` this strategy has results for (``n`` = how many)."""
    cells = [stats[(scene, strategy)] for scene in scenes if (scene, strategy) in stats]
    if not cells:
        return None
    return Stat(float(np.mean([c.mean for c in cells])), float(np.mean([c.std for c in cells])), len(cells))


def std_of_final_coverage(rows: Iterable[dict]) -> dict[tuple[str, str], float]:
    """Supplementary Fig. 9: per (scene, strategy), the std of the final coverage over starts."""
    return {key: stat.std for key, stat in cell_stats(rows, "final_coverage").items()}


# ---------------------------------------------------------------- markdown


def _markdown(header: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return "\n".join(lines)


def metric_table(rows: Sequence[dict], metric: str, digits: int = 3) -> str:
    """One row per scene grouped outdoor / indoor, one column per strategy, an Average row per
    group and one over all scenes (the layout of supplementary Tables 6-7)."""
    strategies = ordered_strategies(rows)
    stats = cell_stats(rows, metric)
    most_starts = max((s.n for s in stats.values()), default=0)

    def cell(stat: Optional[Stat], total_scenes: int = 0) -> str:
        if stat is None:
            return "–"
        text = stat.format(digits)
        if total_scenes and stat.n < total_scenes:
            text += f" ({stat.n}/{total_scenes} scenes)"
        elif not total_scenes and stat.n < most_starts:
            text += f" (n={stat.n})"
        return text

    body: list[list[str]] = []
    all_scenes: list[str] = []
    kinds = [k for k in KINDS if ordered_scenes(rows, k)]
    for kind in kinds:
        scenes = ordered_scenes(rows, kind)
        all_scenes += scenes
        body.append([f"**{kind.capitalize()}**"] + [""] * len(strategies))
        for scene in scenes:
            body.append([scene] + [cell(stats.get((scene, s))) for s in strategies])
        body.append([f"**Average** ({kind})"] + [cell(group_average(stats, scenes, s), len(scenes)) for s in strategies])
    if len(kinds) > 1:
        body.append(["**Average** (all)"] + [cell(group_average(stats, all_scenes, s), len(all_scenes)) for s in strategies])
    return _markdown(["Scene"] + strategies, body)


def std_table(rows: Sequence[dict]) -> str:
    """Fig. 9 as numbers: std of the final coverage per scene and strategy, averaged per group."""
    strategies = ordered_strategies(rows)
    std = std_of_final_coverage(rows)
    body = []
    every = []
    for kind in KINDS:
        scenes = ordered_scenes(rows, kind)
        every += scenes
        for scene in scenes:
            body.append([scene] + [f"{std[(scene, s)]:.3f}" if (scene, s) in std else "–" for s in strategies])
    averages = []
    for s in strategies:
        values = [std[(scene, s)] for scene in every if (scene, s) in std]
        averages.append(f"{np.mean(values):.3f}" if values else "–")
    body.append(["**Average**"] + averages)
    return _markdown(["Scene"] + strategies, body)


def timing_table(rows: Sequence[dict]) -> str:
    """Per strategy: runs, plans, plan time p50 / p95, mean episode wall time."""
    body = []
    for strategy in ordered_strategies(rows):
        mine = [r for r in rows if r["strategy"] == strategy]
        plans = np.concatenate([np.asarray(r["plan_times_s"], dtype=float) for r in mine]) if mine else np.array([])
        p50 = f"{1000 * np.median(plans):.0f}" if len(plans) else "–"
        p95 = f"{1000 * np.percentile(plans, 95):.0f}" if len(plans) else "–"
        wall = np.mean([r.get("end_to_end_s", r["wall_time_s"]) for r in mine])
        body.append([strategy, str(len(mine)), str(len(plans)), p50, p95, f"{wall:.1f}"])
    return _markdown(["strategy", "runs", "plans", "plan p50 (ms)", "plan p95 (ms)", "episode wall (s, mean)"], body)


def describe_settings(settings: dict) -> str:
    s = settings
    return (f"N_d (horizon) {s['horizon']}, N_b (beam width) {s['beam_width']}, N_f (execute steps) "
            f"{s['execute_steps']}, planning resolution x{s['planning_scale']:g}, proxy density x{s['proxy_density']:g}")


def sweep_tables(rows: Sequence[dict]) -> list[tuple[str, str]]:
    """``(title, markdown)`` per swept parameter: one column per value, one row per strategy and
    metric; a cell averages the per-scene means over the scenes that ran it (Tables 8-9 report
    one number per value, over all scenes).

    The runs of a value are found by their settings (the base settings with that one parameter
    changed), so the base run serves as the sweep's point at the base value."""
    done = successful(rows)
    sweeps: dict[tuple[str, str], set] = defaultdict(set)  # (configuration of the base, parameter) -> values
    bases: dict[str, dict] = {}
    for row in done:
        for name, value in (row.get("sweep") or {}).items():
            base = {**row, "settings": row["base_settings"]}
            sweeps[(configuration_of(base), name)].add(value)
            sweeps[(configuration_of(base), name)].add(row["base_settings"][name])
            bases[configuration_of(base)] = base
    out = []
    for (config, name), values in sorted(sweeps.items(), key=lambda kv: kv[0][1]):
        base = bases[config]
        values = sorted(values)
        per_value = {}
        for value in values:
            settings = {**base["settings"], name: value}
            want = configuration_of({**base, "settings": settings})
            per_value[value] = [r for r in done if configuration_of(r) == want]
        swept_strategies = sorted({r["strategy"] for r in done if (r.get("sweep") or {}).get(name) is not None},
                                  key=lambda s: STRATEGY_ORDER.index(s) if s in STRATEGY_ORDER else 99)
        body = []
        for strategy in swept_strategies:
            for label, metric in (("AUC", "auc"), ("Cov.", "final_coverage")):
                cells = []
                for value in values:
                    mine = [r for r in per_value[value] if r["strategy"] == strategy]
                    stats = cell_stats(mine, metric)
                    avg = group_average(stats, sorted({r["scene"] for r in mine}), strategy)
                    cells.append(avg.format() if avg else "–")
                body.append([f"{strategy} {label}"] + cells)
            plan_cells, run_cells = [], []
            for value in values:
                mine = [r for r in per_value[value] if r["strategy"] == strategy]
                times = [t for r in mine for t in r["plan_times_s"]]
                plan_cells.append(f"{1000 * np.median(times):.0f}" if times else "–")
                run_cells.append(str(len(mine)))
            body.append([f"{strategy} plan p50 (ms)"] + plan_cells)
            body.append([f"{strategy} runs"] + run_cells)
        title = f"{name}: {SWEEP_TITLES.get(name, name)}; others at {describe_settings(base['settings'])}"
        out.append((title, _markdown([name] + [f"{v:g}" for v in values], body)))
    return out


def tables_markdown(rows: Sequence[dict]) -> str:
    """The whole ``tables.md``."""
    parts = ["# Benchmark tables", "",
             "Cells are `mean ± std` over start poses (population std, ddof = 0). An **Average** row is the "
             "mean of its scenes' means ± the mean of their stds. Strategies are named as in DESIGN §7 "
             "(`greedy` is the one-step best view on the same gain, `frontier` a frontier-based explorer, "
             "`random` a random walk); they are not the paper's SCONE / MACARONS / FisherRF rows.", ""]
    groups = main_groups(rows)
    if not groups:
        parts += ["No finished run yet.", ""]
    for number, group in enumerate(groups):
        first = group[0]
        suites = sorted({r.get("suite", "?") for r in group})
        starts = sorted({r["start"] for r in group})
        heading = "## Results" if len(groups) == 1 else f"## Configuration {number + 1}"
        parts += [heading, "",
                  f"Suite {', '.join(suites)}; {first['steps']} steps; seed {first['seed']}; starts "
                  f"{', '.join(map(str, starts))}; planner: {describe_settings(first['settings'])}; {len(group)} runs.", ""]
        parts += ["### AUC (layout of supplementary Table 6)", "", metric_table(group, "auc"), ""]
        parts += ["### Final coverage (layout of supplementary Table 7)", "", metric_table(group, "final_coverage"), ""]
        parts += ["### Std of the final coverage over starts (supplementary Fig. 9)", "", std_table(group), ""]
        if any(metric_value(r, "novel_view_coverage") is not None for r in group):
            parts += ["### Novel-view coverage (supplementary B.1)", "",
                      "Covered fraction of the surface that the scene's novel views see, at the end of the run.", "",
                      metric_table(group, "novel_view_coverage"), ""]
        parts += ["### Refused moves per run", "", metric_table(group, "refused_moves", digits=1), ""]
        parts += ["### Plan time", "", timing_table(group), ""]
    sweeps = sweep_tables(rows)
    if sweeps:
        parts += ["## Sweeps", "", "One parameter changed at a time; each cell averages the per-scene means "
                  "± per-scene stds over the scenes that ran that value.", ""]
        for title, table in sweeps:
            parts += [f"### {title}", "", table, ""]
    failed = failures(rows)
    if failed:
        parts += ["## Failed runs", "", "Retried by the next `magician-bench` with the same arguments.", ""]
        parts += [_markdown(["scene", "strategy", "start", "error"],
                            [[r["scene"], r["strategy"], str(r["start"]), r["error"].replace("|", "/")] for r in failed]), ""]
    return "\n".join(parts)


# ---------------------------------------------------------------- figures


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _strategy_colours(strategies: Sequence[str]) -> dict[str, str]:
    fixed = {"magician": "tab:red", "greedy": "tab:blue", "frontier": "tab:green", "random": "tab:gray"}
    spare = iter(["tab:purple", "tab:orange", "tab:brown", "tab:pink", "tab:olive", "tab:cyan"])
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
    return min(mine, key=lambda r: STRATEGY_ORDER.index(r["strategy"]) if r["strategy"] in STRATEGY_ORDER else 99)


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

    from .sensor import DepthSensor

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
    from matplotlib.collections import LineCollection

    from magician.schemas import Intrinsics

    from .plots import _footprint

    plt = _pyplot()
    poses = np.asarray(row["poses"], dtype=float)
    xyz = poses[:, :3, 3]
    steps = np.arange(len(xyz))
    norm = plt.Normalize(0, max(1, len(xyz) - 1))
    cut = cutaway_height(scene)
    spec = scene.spec

    fig, (ax_top, ax_obl) = plt.subplots(1, 2, figsize=(13, 5.4), gridspec_kw={"width_ratios": [1, 1.25]})

    # Top-down: the footprint of what lies below the cut, and the walls' section at the cut.
    mesh = scene.mesh
    if cut is not None:
        mesh = mesh.submesh([np.flatnonzero(mesh.triangles_center[:, 2] < cut)], append=True)
    _footprint(ax_top, mesh)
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
    sm = plt.cm.ScalarMappable(cmap="viridis", norm=norm)
    fig.colorbar(sm, ax=ax_obl, label="step", shrink=0.8)
    fig.suptitle(f"{row['scene']}: {row['strategy']} from start {row['start']}, {len(xyz) - 1} steps, "
                 f"final coverage {row['final_coverage']:.3f}, {row['refused_moves']} refused")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# ---------------------------------------------------------------- report


def curves_file(scene: str) -> str:
    return f"curves_{scene}.png"


def trajectory_file(scene: str) -> str:
    return f"trajectory_{scene}.png"


def index_markdown(rows: Sequence[dict], figures: dict[str, list[str]], notes: Sequence[str] = ()) -> str:
    """``index.md``: what ran, where the tables are, and every figure (embedded and linked)."""
    done = successful(rows)
    failed = failures(rows)
    wall = sum(r.get("end_to_end_s", r["wall_time_s"]) for r in done)
    suites = sorted({r.get("suite", "?") for r in done}) or ["–"]
    devices = sorted({r.get("planner_device") or "?" for r in done}) or ["–"]
    parts = ["# Benchmark report", "",
             f"{len(done)} finished runs (suite {', '.join(suites)}; planner device {', '.join(devices)}), "
             f"{len(failed)} failed; run time of the finished runs {wall / 60:.1f} min. "
             "Regenerate with `magician-bench --report-only --out <this folder>`.", "",
             f"- [Tables: AUC, final coverage, std, novel views, refused moves, plan time]({TABLES_FILE})",
             "- [Raw results, one JSON line per run](results.jsonl)"]
    if figures.get("std"):
        parts += [f"- [Std of the final coverage (Fig. 9)]({STD_CHART_FILE})"]
    parts += [""] + list(notes) + ([""] if notes else [])
    if figures.get("std"):
        parts += ["## Std of the final coverage over starts", "", f"![std of final coverage]({STD_CHART_FILE})", ""]
    for scene in figures.get("scenes", []):
        parts += [f"## {scene}", ""]
        curve, trajectory = curves_file(scene), trajectory_file(scene)
        if curve in figures.get("files", []):
            parts += [f"[coverage curves]({curve})", "", f"![coverage curves of {scene}]({curve})", ""]
        if trajectory in figures.get("files", []):
            parts += [f"[trajectory]({trajectory})", "", f"![trajectory in {scene}]({trajectory})", ""]
    return "\n".join(parts)


def write_report(
    out_dir: str | Path,
    rows: Sequence[dict],
    scene_of: Optional[Callable[[dict], object]] = None,
    only_scenes: Optional[Iterable[str]] = None,
    notes: Sequence[str] = (),
) -> Path:
    """Write ``tables.md``, the figures and ``index.md`` under ``out_dir``; return the index path.

    ``scene_of(row)`` gives the :class:`~magician.simulator.scenes.Scene` of a row for its
    trajectory figure (``None`` skips it; without ``scene_of`` there are no trajectory figures).
    ``only_scenes`` redraws the per-scene figures of those scenes only (the bench passes the scene
    that just finished a run, so that a long suite does not redraw every figure after every run);
    the tables, the std chart and the index are always rewritten."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / TABLES_FILE).write_text(tables_markdown(rows))
    groups = main_groups(rows)
    main = groups[0] if groups else []
    scenes = ordered_scenes(main, "outdoor") + ordered_scenes(main, "indoor")
    redraw = set(scenes if only_scenes is None else only_scenes)
    figures: dict[str, list[str]] = {"scenes": scenes, "files": []}
    if main:
        plot_std_chart(main, out / STD_CHART_FILE)
        figures["std"] = [STD_CHART_FILE]
    # The run each trajectory figure shows, so that a figure is redrawn only when that run changes
    # (a ray-cast view and two panels take about a second; a long suite finishes hundreds of runs).
    drawn_path = out / DRAWN_FILE
    drawn = json.loads(drawn_path.read_text()) if drawn_path.exists() and only_scenes is not None else {}
    for scene in scenes:
        if scene in redraw:
            plot_curves(main, scene, out / curves_file(scene))
            row = trajectory_row(main, scene)
            stale = row is not None and (drawn.get(scene) != row["key"] or not (out / trajectory_file(scene)).exists())
            world = scene_of(row) if (scene_of is not None and stale) else None
            if world is not None:
                plot_trajectory(row, world, out / trajectory_file(scene))
                drawn[scene] = row["key"]
        figures["files"] += [name for name in (curves_file(scene), trajectory_file(scene)) if (out / name).exists()]
    drawn_path.write_text(json.dumps(drawn, indent=1) + "\n")
    if len(groups) > 1:
        notes = list(notes) + [f"This folder holds {len(groups)} configurations (see {TABLES_FILE}); the figures show "
                               f"the largest ({len(main)} runs)."]
    index = out / INDEX_FILE
    index.write_text(index_markdown(rows, figures, notes))
    return index
