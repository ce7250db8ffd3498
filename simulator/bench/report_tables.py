"""The markdown tables of the benchmark report, in the layout of supplementary Tables 6-9."""

from __future__ import annotations

from collections import defaultdict
from typing import Optional, Sequence

import numpy as np

from .config import setting_of
from .report_rows import (
    KINDS,
    STRATEGY_ORDER,
    Stat,
    cell_stats,
    configuration_of,
    failures,
    group_average,
    main_groups,
    metric_value,
    ordered_scenes,
    ordered_strategies,
    std_of_final_coverage,
    successful,
    with_episode_metrics,
)

SWEEP_TITLES = {
    "horizon": "look-ahead steps N_d (layout of supplementary Table 8)",
    "proxy_density": "proxy point density, 1 = the planner's default (layout of supplementary Table 9)",
    "beam_width": "beam width N_b",
    "planning_scale": "planning render resolution relative to the sensor's",
    "execute_steps": "moves executed per plan N_f",
}


def _markdown(header: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return "\n".join(lines)


def metric_table(rows: Sequence[dict], metric: str, digits: int = 3, scale: float = 1.0) -> str:
    """One row per scene grouped outdoor / indoor, one column per strategy, an Average row per
    group and one over all scenes (the layout of supplementary Tables 6-7). ``scale`` multiplies
    the values for display (1000: seconds shown as milliseconds)."""
    strategies = ordered_strategies(rows)
    stats = {key: Stat(stat.mean * scale, stat.std * scale, stat.n) for key, stat in cell_stats(rows, metric).items()}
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
    """Per strategy: runs, plans, plan time p50 / p95, plan time per step (all plan time over the
    steps, the mean over runs), mean episode wall time."""
    body = []
    for strategy in ordered_strategies(rows):
        mine = [r for r in rows if r["strategy"] == strategy]
        plans = np.concatenate([np.asarray(r["plan_times_s"], dtype=float) for r in mine]) if mine else np.array([])
        p50 = f"{1000 * np.median(plans):.0f}" if len(plans) else "–"
        p95 = f"{1000 * np.percentile(plans, 95):.0f}" if len(plans) else "–"
        per_step = [v for v in (metric_value(r, "plan_s_per_step") for r in mine) if v is not None]
        per_step_text = f"{1000 * np.mean(per_step):.0f}" if per_step else "–"
        wall = np.mean([r.get("end_to_end_s", r["wall_time_s"]) for r in mine])
        body.append([strategy, str(len(mine)), str(len(plans)), p50, p95, per_step_text, f"{wall:.1f}"])
    return _markdown(["strategy", "runs", "plans", "plan p50 (ms)", "plan p95 (ms)", "plan per step (ms, mean)",
                      "episode wall (s, mean)"], body)


IDLE_ROTATION_LIMIT = 0.30
"""The acceptance bound: no run spends more than this fraction of its steps rotating in place
without gaining coverage."""

MOTION_NOTE = (
    "From each run's poses, actions and coverage. **Path length**: metres the camera centre travelled. "
    "**Coverage-vs-distance AUC**: the area under coverage against metres travelled over [0, B], divided by B, "
    "where B = steps × the scene's longest move (the farthest the step budget can take the robot), trapezoid "
    "rule; past the run's own path the coverage stays at its final value, so a run that never moves scores "
    "its final coverage. **Rotation in place**: a step whose camera turned without its centre moving "
    "(a refused move or a hold is not a rotation); *without coverage gain* when the coverage did not rise over "
    "that step, not by one ground-truth point. **Steps to 90 %**: the first step at which the coverage "
    "reached 90 % of the run's own final coverage. **Escapes**: plans with status `escape`. "
    "**Plan time per step**: all plan time divided by the steps.")


def idle_rotation_table(rows: Sequence[dict], limit: float = IDLE_ROTATION_LIMIT) -> str:
    """Per strategy, the acceptance check on single runs (a mean hides the worst run): runs, the
    mean and the largest fraction of steps rotating in place without gaining coverage, which run
    that was, and how many runs exceed ``limit``."""
    body = []
    for strategy in ordered_strategies(rows):
        mine = [(value, r) for r in rows if r["strategy"] == strategy
                and (value := metric_value(r, "idle_rotation_fraction")) is not None]
        if not mine:
            body.append([strategy, "0", "–", "–", "–"])
            continue
        worst, worst_row = max(mine, key=lambda pair: pair[0])
        over = sum(1 for value, _ in mine if value > limit)
        where = f" ({worst_row['scene']} start {worst_row['start']})" if worst > 0 else ""
        body.append([strategy, str(len(mine)), f"{np.mean([v for v, _ in mine]):.3f}", f"{worst:.3f}{where}", str(over)])
    return _markdown(["strategy", "runs", "mean", "max (run)", f"runs over {100 * limit:.0f} %"], body)


def motion_sections(group: Sequence[dict]) -> list[str]:
    """The markdown lines of the motion tables of one configuration (none when no row of it has
    a record to compute them from)."""
    if not any(metric_value(r, "path_length_m") is not None for r in group):
        return []
    parts = ["### Motion", "", MOTION_NOTE, ""]
    for title, metric, digits, scale in (
            ("Path length (m)", "path_length_m", 1, 1.0),
            ("Coverage-vs-distance AUC (distance budget: steps × longest move)", "coverage_distance_auc", 3, 1.0),
            ("Steps to 90 % of the final coverage", "steps_to_90", 1, 1.0),
            ("Rotation in place (fraction of steps)", "rotation_fraction", 3, 1.0)):
        parts += [f"#### {title}", "", metric_table(group, metric, digits, scale), ""]
    parts += [f"#### Rotation in place without coverage gain (fraction of steps; acceptance: no run over "
              f"{100 * IDLE_ROTATION_LIMIT:.0f} %)", "", idle_rotation_table(group), "",
              metric_table(group, "idle_rotation_fraction"), ""]
    parts += ["#### Escapes per run", "", metric_table(group, "escapes", digits=1), ""]
    parts += ["#### Plan time per step (ms)", "", metric_table(group, "plan_s_per_step", digits=0, scale=1000.0), ""]
    return parts


def describe_settings(settings: dict) -> str:
    s = settings
    return (f"N_d (horizon) {s['horizon']}, N_b (beam width) {s['beam_width']}, N_f (execute steps) "
            f"{s['execute_steps']}, planning resolution x{s['planning_scale']:g}, proxy density x{s['proxy_density']:g}, "
            f"occupancy {setting_of(s, 'occupancy')}, discount {setting_of(s, 'discount'):g}")


def sweep_tables(rows: Sequence[dict]) -> list[tuple[str, str]]:
    """``(title, markdown)`` per swept parameter: one column per value, one row per strategy and
    metric; a cell averages the per-scene means over the scenes that ran it (Tables 8-9 report
    one number per value, over all scenes).

    The runs of a value are found by their settings (the base settings with that one parameter
    changed), so the base run serves as the sweep's point at the base value. Every value is taken
    over the same runs: the (strategy, scene, start) that the sweep ran, so that a sweep over some
    scenes of a suite is not compared with the base value over all of them."""
    done = successful(rows)
    sweeps: dict[tuple[str, str], set] = defaultdict(set)  # (configuration of the base, parameter) -> values
    bases: dict[str, dict] = {}
    for row in done:
        for name, value in (row.get("sweep") or {}).items():
            base = {**row, "settings": row["base_settings"]}
            sweeps[(configuration_of(base), name)].add(value)
            sweeps[(configuration_of(base), name)].add(setting_of(row["base_settings"], name))
            bases[configuration_of(base)] = base
    out = []
    for (config, name), values in sorted(sweeps.items(), key=lambda kv: kv[0][1]):
        base = bases[config]
        values = sorted(values)
        covered = {(r["strategy"], r["scene"], r["start"]) for r in done
                   if (r.get("sweep") or {}).get(name) is not None
                   and configuration_of({**r, "settings": r["base_settings"]}) == config}
        per_value = {}
        for value in values:
            settings = {**base["settings"], name: value}
            want = configuration_of({**base, "settings": settings})
            per_value[value] = [r for r in done if configuration_of(r) == want
                                and (r["strategy"], r["scene"], r["start"]) in covered]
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
        out.append((title, _markdown([name] + [f"{v:g}" if isinstance(v, (int, float)) else str(v) for v in values], body)))
    return out


def tables_markdown(rows: Sequence[dict]) -> str:
    """The whole ``tables.md``; rows written before the motion metrics existed get them computed
    from their record (:func:`.report_rows.with_episode_metrics`)."""
    rows = with_episode_metrics(rows)
    parts = ["# Benchmark tables", "",
             "Cells are `mean ± std` over start poses (population std, ddof = 0). An **Average** row is the "
             "mean of its scenes' means ± the mean of their stds. Strategies are named as in DESIGN §7, in "
             "the column order of supplementary Tables 6-7: `random` a random walk, `scone` a SCONE-style "
             "one-step volumetric visibility gain, `greedy` the one-step best view on MAGICIAN's gain "
             "(MACARONS-style), `fisher` a FisherRF-style choice among frontier poses, `frontier` a "
             "frontier-based explorer. They are this project's implementations, not the papers' code or "
             "numbers.", ""]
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
        parts += motion_sections(group)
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
