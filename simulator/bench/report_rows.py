"""Benchmark rows (one JSON object per run of ``results.jsonl``): loading, selecting, ordering, and
the per-cell statistics the tables and figures share (see :mod:`.report`)."""

from __future__ import annotations

import json
import warnings
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Optional, Sequence

import numpy as np

from magician.schemas import STRATEGY_NAMES, default_discount

from ..metrics import episode_metrics
from .config import canonical_settings, setting_of

STRATEGY_ORDER = STRATEGY_NAMES
"""Column order of the tables (the DESIGN §7 strategies in the order of the supplementary Tables 6-7:
random, scone, greedy, fisher, frontier, magician; other names follow alphabetically)."""

KINDS = ("outdoor", "indoor")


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


EPISODE_METRICS = ("path_length_m", "coverage_distance_auc", "max_move_length_m", "rotation_fraction",
                   "idle_rotation_fraction", "steps_to_90", "escapes", "plan_s_per_step")
"""Row fields derived from the episode's record (:func:`magician.simulator.metrics.episode_metrics`)."""

_RECORD = ("poses", "actions", "coverage", "plan_statuses", "plan_times_s")


def with_episode_metrics(rows: Iterable[dict],
                         move_length: Optional[Callable[[dict], Optional[float]]] = None) -> list[dict]:
    """The rows, each with the :data:`EPISODE_METRICS` it lacks computed from its own record, so
    that a ``results.jsonl`` written before those fields existed still reports them.

    A row's own values win; a row without a record (a failed run) is passed through as it is.
    ``move_length(row)`` gives the action space's longest move for a row that does not carry
    ``max_move_length_m`` (the report asks the row's scene); without it, or when it returns
    ``None``, that row's coverage-vs-distance AUC stays unknown."""
    out = []
    for row in rows:
        missing = [name for name in EPISODE_METRICS if row.get(name) is None]
        if not missing or row.get("error") or any(row.get(name) is None for name in _RECORD):
            out.append(row)
            continue
        length = row.get("max_move_length_m")
        if length is None and move_length is not None:
            length = move_length(row)
        derived = episode_metrics(*(row[name] for name in _RECORD), max_move_length=length)
        out.append({**row, **{name: derived[name] for name in missing}})
    return out


ROBOT_KINDS = {"drone": "drone_grid", "planar": "planar"}
"""A row's ``robot`` (the scene spec's) -> its action space's kind, which picks its default discount."""


def configuration_of(row: dict) -> str:
    """What makes rows comparable in one main table: steps, seed and planner settings. A discount
    that is the row's robot's default counts as "the robot's": a suite of drones and planar robots
    at their defaults is one configuration."""
    settings = dict(canonical_settings(row["settings"]))
    robot_default = default_discount(ROBOT_KINDS.get(row.get("robot", "drone"), "drone_grid"),
                                     setting_of(row["settings"], "occupancy"))
    if setting_of(row["settings"], "discount") == robot_default:
        settings["discount"] = "robot"
    return json.dumps({"steps": row["steps"], "seed": row["seed"], "settings": settings}, sort_keys=True)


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
