"""The benchmark report: tables in the layout of the paper's supplementary Tables 6-9, figures and
an index page, all rebuilt from ``results.jsonl`` (one JSON object per run, see
:mod:`.runner`).

Everything here is a pure function of the rows (plus the scene meshes for the trajectory figures),
so ``magician-bench --report-only`` gives exactly what the runs wrote. Rows written before the
motion metrics (path length, coverage against distance, rotation in place, steps to 90 %, escapes,
plan time per step) get them computed from their own poses, actions and coverage; the
coverage-vs-distance AUC of such a row also needs its scene's longest move, from the scene when it
still loads with the same mesh, else it shows "–".

Statistics (DESIGN §8, supplementary Fig. 9):

- a cell is ``mean ± std`` over the start poses of one scene and strategy; the std is the
  population std (``ddof = 0``), so a single start shows ``± 0.000`` rather than nothing;
- an **Average** row averages over the scenes of its group (outdoor, indoor, all): the mean of the
  per-scene means ``±`` the mean of the per-scene stds (Fig. 9 averages the per-scene stds the
  same way); a strategy missing some scenes says over how many it averaged.

Rows that carry an ``error`` (a failed run) are listed, never averaged. Rows with a ``sweep`` label
feed the sweep tables only; the main tables use the suite's own planner settings.

The parts: :mod:`.report_rows` (loading, selecting and the statistics), :mod:`.report_tables` (the
markdown), :mod:`.report_figures` (the plots); this module writes them and the index.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, Iterable, Optional, Sequence

from .report_figures import plot_curves, plot_distance_curves, plot_std_chart, plot_trajectory, trajectory_row
from .report_rows import failures, main_groups, ordered_scenes, successful, with_episode_metrics
from .report_tables import tables_markdown

TABLES_FILE = "tables.md"
INDEX_FILE = "index.md"
STD_CHART_FILE = "std_final_coverage.png"
DRAWN_FILE = "figures.json"


def curves_file(scene: str) -> str:
    return f"curves_{scene}.png"


def trajectory_file(scene: str) -> str:
    return f"trajectory_{scene}.png"


def distance_curves_file(scene: str) -> str:
    return f"distance_curves_{scene}.png"


def move_length_from(scene_of: Optional[Callable[[dict], object]]) -> Optional[Callable[[dict], Optional[float]]]:
    """``move_length(row)`` for :func:`.report_rows.with_episode_metrics`: the longest move of the
    row's scene, for rows written before they carried it (``None`` when the scene cannot be had:
    no ``scene_of``, a changed mesh, a scene that no longer loads)."""
    if scene_of is None:
        return None

    def move_length(row: dict) -> Optional[float]:
        try:
            scene = scene_of(row)
        except (ValueError, OSError, KeyError):  # an unknown scene, a mesh file gone, a row without its source
            return None
        return None if scene is None else float(scene.spec.action_space().max_move_length)

    return move_length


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
             f"- [Tables: AUC, final coverage, std, novel views, refused moves, path length, coverage against "
             f"distance, rotation in place, steps to 90 %, escapes, plan time]({TABLES_FILE})",
             "- [Raw results, one JSON line per run](results.jsonl)"]
    if figures.get("std"):
        parts += [f"- [Std of the final coverage (Fig. 9)]({STD_CHART_FILE})"]
    parts += [""] + list(notes) + ([""] if notes else [])
    if figures.get("std"):
        parts += ["## Std of the final coverage over starts", "", f"![std of final coverage]({STD_CHART_FILE})", ""]
    for scene in figures.get("scenes", []):
        parts += [f"## {scene}", ""]
        curve, distance, trajectory = curves_file(scene), distance_curves_file(scene), trajectory_file(scene)
        if curve in figures.get("files", []):
            parts += [f"[coverage curves]({curve})", "", f"![coverage curves of {scene}]({curve})", ""]
        if distance in figures.get("files", []):
            parts += [f"[coverage against distance]({distance})", "",
                      f"![coverage against distance in {scene}]({distance})", ""]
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
    rows = with_episode_metrics(rows, move_length_from(scene_of))  # rows older than the motion metrics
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
            if any(r["scene"] == scene and r.get("poses") is not None for r in main):
                plot_distance_curves(main, scene, out / distance_curves_file(scene))
            row = trajectory_row(main, scene)
            stale = row is not None and (drawn.get(scene) != row["key"] or not (out / trajectory_file(scene)).exists())
            world = scene_of(row) if (scene_of is not None and stale) else None
            if world is not None:
                plot_trajectory(row, world, out / trajectory_file(scene))
                drawn[scene] = row["key"]
        names = (curves_file(scene), distance_curves_file(scene), trajectory_file(scene))
        figures["files"] += [name for name in names if (out / name).exists()]
    drawn_path.write_text(json.dumps(drawn, indent=1) + "\n")
    if len(groups) > 1:
        notes = list(notes) + [f"This folder holds {len(groups)} configurations (see {TABLES_FILE}); the figures show "
                               f"the largest ({len(main)} runs)."]
    index = out / INDEX_FILE
    index.write_text(index_markdown(rows, figures, notes))
    return index
