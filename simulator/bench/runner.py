"""The runs of ``magician-bench`` (:mod:`.cli`): scenes with their ground truth and novel views,
one episode per run, the resumable ``results.jsonl``, the wall-time estimate, and the report
rewritten after every run.

Every finished run is one JSON line in ``DIR/results.jsonl``, keyed by what determines its result
(scene and mesh hash, strategy, start, steps, seed, planner settings), so a re-run skips what is
already there and an interrupted suite resumes where it stopped. A failed run (planner error,
timeout) is written with its error, does not stop the suite, and is retried next time. After every
run the report (:mod:`.report`) is rewritten under ``DIR``: tables, coverage curves, the std
chart, trajectory figures and ``index.md``.

Novel views (supplementary B.1) are selected once per scene from the seed, cached in
``DIR/novel_views/`` and given to every episode of that scene, so that every strategy is scored on
the same views.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from concurrent.futures import ThreadPoolExecutor, as_completed
from typing import Iterable, Iterator, Optional, Sequence

import numpy as np

from .config import RESULTS_FILE, SUITES, BenchConfigError, PlannerSettings, Run, Suite
from .connection import PlannerConnection
from .report import write_report
from .report_rows import KINDS, STRATEGY_ORDER, load_results, successful


class Terminated(KeyboardInterrupt):
    """SIGTERM, turned into the same clean stop as Ctrl-C: a plain SIGTERM would end the bench
    without stopping the daemon it started."""


# ---------------------------------------------------------------- scenes, ground truth, novel views


def scene_kind(scene) -> str:
    """``indoor`` for the indoor floors and any planar-robot spec, else ``outdoor``."""
    kind = scene.mesh.metadata.get("kind")
    if kind in KINDS:
        return kind
    return "indoor" if scene.spec.robot == "planar" else "outdoor"


class BenchScenes:
    """The scenes of a bench with their ground truth and novel views, each made once and only when
    a pending run needs it (a resumed suite whose runs are all done loads no ground truth)."""

    def __init__(self, seed: int, out_dir: Path, cache_dir: Optional[str], n_views: int, candidates: int,
                 novel_views: bool, progress: bool):
        self.seed, self.out_dir, self.cache_dir = seed, out_dir, cache_dir
        self.n_views, self.candidates, self.use_novel_views, self.progress = n_views, candidates, novel_views, progress
        self._scenes: dict = {}
        self._gt: dict = {}
        self._views: dict = {}
        self.prepare_s: dict[str, float] = {}

    def scene(self, name: str):
        if name not in self._scenes:
            from ..scenes.library import load_scene

            try:
                self._scenes[name] = load_scene(name, seed=self.seed)
            except ValueError as exc:
                raise BenchConfigError(str(exc)) from None
        return self._scenes[name]

    def ground_truth(self, name: str) -> np.ndarray:
        if name not in self._gt:
            from ..ground_truth import visible_surface

            t0 = time.perf_counter()
            self._gt[name] = visible_surface(self.scene(name), cache_dir=self.cache_dir, progress=self.progress)
            self.prepare_s[name] = self.prepare_s.get(name, 0.0) + time.perf_counter() - t0
        return self._gt[name]

    def novel_views(self, name: str):
        if not self.use_novel_views:
            return None
        if name not in self._views:
            t0 = time.perf_counter()
            self._views[name] = cached_novel_views(self.scene(name), self.ground_truth(name), self.out_dir / "novel_views",
                                                   self.seed, self.n_views, self.candidates)
            self.prepare_s[name] = self.prepare_s.get(name, 0.0) + time.perf_counter() - t0
        return self._views[name]


def _points_digest(points: np.ndarray) -> str:
    import hashlib

    return hashlib.sha256(np.ascontiguousarray(points, dtype="<f4").tobytes()).hexdigest()[:16]


def cached_novel_views(scene, gt: np.ndarray, folder: Path, seed: int, n_views: int, candidates: int):
    """The scene's novel views (:func:`~magician.simulator.novel_views.select_novel_views`), from
    ``folder`` when already selected for this mesh, seed, count and ground truth, else selected
    and saved there (``.npz``: poses, packed visibility masks, a digest of the ground truth)."""
    from ..novel_views import NovelViews, select_novel_views
    from ..rig import simulator_for

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{scene.name}-{scene.hash}-seed{seed}-{n_views}x{candidates}.npz"
    digest = _points_digest(gt)
    if path.exists():
        with np.load(path) as data:
            if str(data["gt_digest"]) == digest:
                seen = np.unpackbits(data["seen"], axis=1, count=len(gt)).astype(bool)
                return NovelViews(poses=data["poses"], seen=seen)
    spec = scene.spec
    rig = simulator_for(scene)
    views = select_novel_views(rig.sensor, rig.robot, gt, spec.bounds.min, spec.bounds.max, spec.coverage_epsilon,
                               seed=seed, n_views=n_views, candidates=candidates)
    np.savez_compressed(path, poses=views.poses, seen=np.packbits(views.seen, axis=1), gt_digest=np.array(digest))
    return views


# ---------------------------------------------------------------- results


class ResultStore:
    """``results.jsonl``: append-only, one JSON object per run, flushed as soon as it is written."""

    def __init__(self, path: Path):
        self.path = path
        self.rows = load_results(path)

    @property
    def done(self) -> set[str]:
        """Keys of runs that finished (failed runs are retried)."""
        return {r["key"] for r in self.rows if not r.get("error")}

    def append(self, row: dict) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # A line cut short by a kill would swallow the next one: start on a fresh line.
        fresh = False
        if self.path.exists() and self.path.stat().st_size > 0:
            with self.path.open("rb") as f:
                f.seek(-1, os.SEEK_END)
                fresh = f.read(1) != b"\n"
        with self.path.open("a") as f:
            f.write(("\n" if fresh else "") + json.dumps(row) + "\n")
            f.flush()
        self.rows.append(row)


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def base_row(run: Run, scene, suite: Suite) -> dict:
    return {
        "key": run.key(scene), "suite": suite.name, "scene": scene.name, "scene_source": run.scene, "scene_hash": scene.hash,
        "kind": scene_kind(scene), "robot": scene.spec.robot, "strategy": run.strategy, "start": run.start,
        "steps": run.steps, "seed": run.seed, "settings": run.settings_on(scene).as_dict(),
        "base_settings": suite.planner.on_robot(scene.spec.action_space().kind).as_dict(),
        "sweep": {name: value for name, value in run.sweep},
    }


def execute_run(run: Run, suite: Suite, scenes: BenchScenes, connection: PlannerConnection, plan_timeout: float,
                viz=None) -> dict:
    """Run one episode and return its row; a planner error becomes a row with ``error`` set. With
    ``viz`` (a :class:`~magician.simulator.viz.VizSpec`) the episode is shown in the live viewer."""
    from magician.client import PlannerError

    from ..episode import EpisodeConfig, run_episode
    from ..metrics import episode_metrics

    scene = scenes.scene(run.scene)
    row = base_row(run, scene, suite)
    gt = scenes.ground_truth(run.scene)
    views = scenes.novel_views(run.scene)
    s = run.settings_on(scene)
    config = EpisodeConfig(steps=run.steps, start=run.start, strategy=run.strategy, seed=run.seed, horizon=s.horizon,
                           beam_width=s.beam_width, execute_steps=s.execute_steps, planning_scale=s.planning_scale,
                           proxy_density=s.proxy_density, occupancy=s.occupancy, discount=s.discount,
                           occupancy_weights=s.occupancy_weights, gain_stall_plans=s.gain_stall_plans,
                           plan_timeout=plan_timeout)
    t0 = time.perf_counter()
    try:
        client = connection.client()
        observers = []
        if viz is not None:  # magician-bench --viz: the first run in the live viewer
            from ..viz import open_episode_viz

            config = dataclasses.replace(config, return_beams=True)
            observers.append(open_episode_viz(viz, scene, f"bench {run.key(scene)}"))
        result = run_episode(client, scene, gt, config, progress=False, novel_views=views, observers=observers)
    except PlannerError as exc:
        return {**row, "error": f"{type(exc).__name__}: {exc}", "end_to_end_s": time.perf_counter() - t0, "finished_at": _now()}
    health = connection.health
    motion = episode_metrics(result.poses, result.actions, result.coverage, result.plan_statuses, result.plan_times_s,
                             max_move_length=scene.spec.action_space().max_move_length)
    return {
        **dataclasses.asdict(result), **row, "error": None,
        "novel_view_coverage": result.extra.get("novel_view_coverage"), **motion,
        "end_to_end_s": time.perf_counter() - t0, "finished_at": _now(),
        "planner_version": getattr(health, "version", None), "planner_device": getattr(health, "device", None),
        "daemon_threads": connection.threads if connection.owns_daemon else None,
    }


# ---------------------------------------------------------------- wall-time estimate


class WallTimeEstimate:
    """Seconds the pending runs will take, from the seconds per step measured so far: per (scene,
    strategy, planner settings) where that was measured, else per (strategy, settings), else per
    strategy. Plan cost differs between scenes, so the estimate is rough until every scene has
    run once (the start-major order gets there after one pass over the scenes)."""

    def __init__(self, rows: Iterable[dict] = ()):
        self._rates: dict[tuple, list[float]] = {}
        for row in rows:
            self.add(row)

    def add(self, row: dict) -> None:
        if row.get("error") or not row.get("steps"):
            return
        rate = row.get("end_to_end_s", row.get("wall_time_s", 0.0)) / row["steps"]
        settings = json.dumps(row["settings"], sort_keys=True)
        for key in ((row["scene"], row["strategy"], settings), (row["strategy"], settings), (row["strategy"],)):
            self._rates.setdefault(key, []).append(rate)

    def seconds_per_step(self, scene: str, strategy: str, settings: PlannerSettings) -> Optional[float]:
        text = json.dumps(settings.as_dict(), sort_keys=True)
        for key in ((scene, strategy, text), (strategy, text), (strategy,)):
            if key in self._rates:
                return float(np.mean(self._rates[key]))
        return None

    def measured_scenes(self) -> set[str]:
        return {key[0] for key in self._rates if len(key) == 3}

    def remaining_s(self, runs: Sequence[Run], scene_names: dict[str, str]) -> Optional[float]:
        """``None`` until every strategy among ``runs`` has a measurement. ``scene_names`` maps a
        run's scene argument to the scene's name (they differ for mesh files)."""
        total = 0.0
        for run in runs:
            rate = self.seconds_per_step(scene_names[run.scene], run.strategy, run.settings)
            if rate is None:
                return None
            total += rate * run.steps
        return total

    def rates_text(self) -> str:
        per_strategy = sorted(((k[0], v) for k, v in self._rates.items() if len(k) == 1),
                              key=lambda kv: STRATEGY_ORDER.index(kv[0]) if kv[0] in STRATEGY_ORDER else 99)
        return ", ".join(f"{s} {np.mean(r):.2f} s/step" for s, r in per_strategy)


def duration_text(seconds: float) -> str:
    return f"{seconds / 3600:.1f} h" if seconds >= 5400 else f"{seconds / 60:.0f} min" if seconds >= 90 else f"{seconds:.0f} s"


# ---------------------------------------------------------------- the bench


@dataclass
class BenchOutcome:
    planned: int
    skipped: int
    finished: int
    failed: int
    wall_s: float
    interrupted: Optional[str] = None  # "SIGINT" or "SIGTERM"


def _executed(pending: Sequence[Run], suite: Suite, scenes: BenchScenes, connection, plan_timeout: float,
              parallel: int, viz=None) -> Iterator[tuple[Run, dict]]:
    """``(run, row)`` of every pending run, in the order they finish: one after the other, or
    ``parallel`` at once (each episode is a simulator of its own talking to the planner pool)."""
    if parallel <= 1:
        for run in pending:
            yield run, execute_run(run, suite, scenes, connection, plan_timeout, viz if run is pending[0] else None)
        return
    for name in dict.fromkeys(run.scene for run in pending):  # the scene caches fill here, not in the threads
        scenes.ground_truth(name)
        scenes.novel_views(name)
    with ThreadPoolExecutor(parallel, thread_name_prefix="bench-run") as pool:
        futures = {pool.submit(execute_run, run, suite, scenes, connection, plan_timeout,
                               viz if run is pending[0] else None): run for run in pending}
        try:
            for future in as_completed(futures):
                yield futures[future], future.result()
        finally:
            for future in futures:
                future.cancel()


def run_bench(suite: Suite, runs: Sequence[Run], out_dir: Path, connection: PlannerConnection, scenes: BenchScenes,
              plan_timeout: float = 300.0, progress: bool = True, log=print, parallel: int = 1,
              viz=None) -> BenchOutcome:
    """Run every ``run`` not yet in ``out_dir/results.jsonl`` and rewrite the report after each;
    ``parallel`` runs at once (with a planner pool); ``viz`` shows the first of them in the live viewer.

    Ctrl-C stops after writing what finished (the caller's ``connection`` stops the daemon)."""
    from tqdm import tqdm

    t_begin = time.perf_counter()
    store = ResultStore(out_dir / RESULTS_FILE)
    done = store.done
    pending = [r for r in runs if r.key(scenes.scene(r.scene)) not in done]
    skipped = len(runs) - len(pending)
    log(f"[bench] suite {suite.name}: {len(runs)} runs, {skipped} already in {store.path}, {len(pending)} to go")
    estimate = WallTimeEstimate(store.rows)
    names = {r.scene: scenes.scene(r.scene).name for r in runs}
    planned = {r.key(scenes.scene(r.scene)) for r in runs}
    earlier_s = sum(r.get("end_to_end_s", 0.0) for r in successful(store.rows) if r["key"] in planned)
    announced: set[str] = set()
    report_s: list[float] = []

    def announce(left: list[Run]) -> None:
        """Print the estimate once it exists, and again once every scene has run (more exact)."""
        seconds = estimate.remaining_s(left, names)
        seconds = None if seconds is None else seconds / parallel  # episodes overlap; the planners scale them
        every_scene = set(names.values()) <= estimate.measured_scenes()
        stage = "every scene" if every_scene else "first"
        if seconds is None or not left or stage in announced:
            return
        announced.update({"first", stage})
        unprepared = {r.scene for r in left} - set(scenes.prepare_s)
        prep = float(np.mean(list(scenes.prepare_s.values()))) * len(unprepared) if scenes.prepare_s else 0.0
        prep += float(np.mean(report_s)) * len(left) if report_s else 0.0  # the report is rewritten after each run
        spent = earlier_s + time.perf_counter() - t_begin
        caveat = ("from every scene's own runs" if every_scene else
                  "rough: plan cost differs between scenes, refined once every scene has run")
        log(f"[bench] estimate: {len(left)} run(s) to go, about {duration_text(seconds + prep)} more; the whole suite "
            f"about {duration_text(spent + seconds + prep)} ({estimate.rates_text()}"
            f"{f'; plus {duration_text(prep)} of ground truth, novel views and reports' if prep >= 1 else ''}; {caveat})")

    def scene_of(row: dict):
        scene = scenes.scene(row["scene_source"]) if row["seed"] == scenes.seed else None
        return scene if scene is not None and scene.hash == row["scene_hash"] else None

    finished = failed = 0
    bar = tqdm(total=len(runs), initial=skipped, disable=not progress, unit="run", dynamic_ncols=True)
    try:
        left = list(pending)
        for run, row in _executed(pending, suite, scenes, connection, plan_timeout, parallel, viz):
            bar.set_description(run.label())
            left.remove(run)
            store.append(row)
            estimate.add(row)
            if row.get("error"):
                failed += 1
                log(f"[bench] {run.label()} failed: {row['error']}")
            else:
                finished += 1
            t_report = time.perf_counter()
            write_report(out_dir, store.rows, scene_of=scene_of, only_scenes=[names[run.scene]],
                                notes=suite_notes(store.rows))
            report_s.append(time.perf_counter() - t_report)
            seconds = estimate.remaining_s(left, names)
            if seconds is not None:
                bar.set_postfix_str(f"left ≈ {duration_text(seconds / parallel)}")
            announce(left)
            bar.update(1)
    except KeyboardInterrupt as exc:
        bar.close()
        how = "SIGTERM" if isinstance(exc, Terminated) else "SIGINT"
        log(f"[bench] interrupted ({how}): {finished} runs finished now, written to {store.path}; "
            "the same command resumes from there")
        return BenchOutcome(len(runs), skipped, finished, failed, time.perf_counter() - t_begin, interrupted=how)
    bar.close()
    return BenchOutcome(len(runs), skipped, finished, failed, time.perf_counter() - t_begin)


def rebuild_report(out_dir: Path) -> Path:
    """``--report-only``: every table and figure from ``results.jsonl`` (scenes regenerated from
    their names and seeds for the trajectory figures; a scene whose mesh hash no longer matches
    the rows is not drawn)."""
    from ..scenes.library import load_scene

    rows = load_results(out_dir / RESULTS_FILE)
    if not rows:
        raise BenchConfigError(f"no results in {out_dir / RESULTS_FILE}: nothing to report")
    cache: dict = {}

    def scene_of(row: dict):
        name = (row.get("scene_source", row["scene"]), row["seed"])
        if name not in cache:
            try:
                scene = load_scene(name[0], seed=row["seed"])
            except ValueError:
                scene = None
            cache[name] = scene if scene is not None and scene.hash == row["scene_hash"] else None
        return cache[name]

    return write_report(out_dir, rows, scene_of=scene_of, notes=suite_notes(rows))


def suite_notes(rows: Iterable[dict]) -> list[str]:
    """Index-page lines describing the suites the rows came from."""
    names = sorted({r.get("suite") for r in rows if r.get("suite")})
    return [f"- Suite **{name}**: {SUITES[name].description}." for name in names if name in SUITES]
