"""``magician-bench``: the quick suite end to end (real daemon over loopback Zenoh, real Embree),
resuming, ``--report-only``, failures, Ctrl-C, and the table arithmetic on hand-made rows.

The daemons these tests start run torch on one thread (``--daemon-threads 1``): on two cores shared
with the bench process and other jobs, two torch threads made plans about 30x slower.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from magician.schemas import DEFAULT_OCCUPANCY_WEIGHTS, PlanParams
from magician.simulator.bench import report, report_rows, report_tables
from magician.simulator.scenes import load_scene
from magician.simulator.bench.config import (
    SUITES,
    BenchConfigError,
    PlannerSettings,
    Run,
    parse_sweep,
    plan_runs,
    run_key,
)

QUICK = SUITES["quick"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def bench(*args: str, env: dict | None = None, timeout: float = 300.0) -> tuple[subprocess.CompletedProcess, float]:
    """Run ``magician-bench`` (as ``python -m``, what the console script calls) and time it."""
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "magician.simulator.bench", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)
    return done, time.perf_counter() - t0


def common(out: Path, cache: Path) -> list[str]:
    return ["--out", str(out), "--cache-dir", str(cache), "--device", "cpu", "--daemon-threads", "1", "--no-progress"]


def rows_of(out: Path) -> list[dict]:
    return report_rows.load_results(out / "results.jsonl")


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("gt-cache")


@pytest.fixture(scope="module")
def quick(tmp_path_factory, cache):
    """The quick suite, run once for the module: (output folder, its wall time in seconds)."""
    out = tmp_path_factory.mktemp("quick")
    done, wall = bench("--suite", "quick", *common(out, cache))
    assert done.returncode == 0, f"stdout:\n{done.stdout}\nstderr:\n{done.stderr}"
    return out, wall, done.stdout


# ---------------------------------------------------------------- the quick suite end to end


def test_quick_suite_writes_one_row_per_scene_strategy_and_start(quick):
    out, wall, _ = quick
    rows = rows_of(out)
    got = sorted((r["scene"], r["strategy"], r["start"]) for r in rows)
    want = sorted((scene, strategy, start) for scene in QUICK.scenes for strategy in QUICK.strategies
                  for start in range(QUICK.starts))
    assert got == want
    assert all(r["error"] is None and len(r["coverage"]) == QUICK.steps + 1 for r in rows)
    assert {r["kind"] for r in rows} == {"outdoor", "indoor"}
    assert {r["robot"] for r in rows if r["kind"] == "indoor"} == {"planar"}
    assert wall < 300, f"the quick suite took {wall:.0f} s (its budget is 5 minutes)"


def test_quick_suite_scores_every_run_on_the_scene_s_novel_views(quick):
    out, _, _ = quick
    rows = rows_of(out)
    assert all(0.0 <= r["novel_view_coverage"] <= 1.0 for r in rows)
    assert sorted(p.name.split("-")[0] for p in (out / "novel_views").glob("*.npz")) == sorted(QUICK.scenes)


def test_quick_suite_tables_follow_the_supplementary_layout(quick):
    out, _, _ = quick
    tables = (out / "tables.md").read_text()
    for heading in ("AUC (layout of supplementary Table 6)", "Final coverage (layout of supplementary Table 7)",
                    "Std of the final coverage", "Novel-view coverage", "Refused moves", "Plan time"):
        assert heading in tables
    assert "| **Average** (outdoor) |" in tables and "| **Average** (indoor) |" in tables
    assert "| Scene | random | greedy | frontier | magician |" in tables


def test_quick_suite_figures_are_pngs_linked_from_the_index(quick):
    out, _, _ = quick
    index = (out / "index.md").read_text()
    names = ["std_final_coverage.png"] + [f"{kind}_{scene}.png" for scene in QUICK.scenes for kind in ("curves", "trajectory")]
    for name in names:
        assert (out / name).read_bytes()[:8] == PNG_MAGIC, name
        assert f"]({name})" in index, name
    assert "](tables.md)" in index


def test_quick_suite_rows_carry_the_motion_metrics_of_their_record(quick):
    from magician.simulator import metrics

    out, _, _ = quick
    rows = rows_of(out)
    for row in rows:
        assert row["path_length_m"] == pytest.approx(metrics.path_length(row["poses"]))
        assert row["max_move_length_m"] > 0 and 0.0 <= row["coverage_distance_auc"] <= 1.0
        assert 0.0 <= row["idle_rotation_fraction"] <= row["rotation_fraction"] <= 1.0
        assert 0 <= row["steps_to_90"] <= row["steps"] and row["escapes"] == row["plan_statuses"].count("escape")
        assert row["plan_s_per_step"] == pytest.approx(sum(row["plan_times_s"]) / row["steps"])
        # no step travels farther than the longest move, so the path fits the distance budget
        assert row["path_length_m"] <= row["steps"] * row["max_move_length_m"] + 1e-9
    assert any(row["path_length_m"] > 0 for row in rows)
    tables = (out / "tables.md").read_text()
    assert "### Motion" in tables and "acceptance: no run over 30 %" in tables
    index = (out / "index.md").read_text()
    for scene in QUICK.scenes:
        assert (out / f"distance_curves_{scene}.png").read_bytes()[:8] == PNG_MAGIC
        assert f"](distance_curves_{scene}.png)" in index


def test_quick_suite_prints_a_wall_time_estimate(quick):
    _, _, stdout = quick
    assert "[bench] estimate:" in stdout


def test_a_rerun_skips_the_finished_runs(quick, cache):
    out, wall, _ = quick
    before = (out / "results.jsonl").read_text()
    done, rerun = bench("--suite", "quick", *common(out, cache))
    assert done.returncode == 0, done.stderr
    assert (out / "results.jsonl").read_text() == before
    assert f"{len(rows_of(out))} already in" in done.stdout and "0 to go" in done.stdout
    assert rerun < 0.5 * wall, f"re-run took {rerun:.1f} s against {wall:.1f} s"


def test_report_only_rebuilds_the_report_from_the_jsonl(quick, tmp_path):
    out, _, _ = quick
    copy = tmp_path / "copy"
    copy.mkdir()
    (copy / "results.jsonl").write_text((out / "results.jsonl").read_text())
    done, _ = bench("--report-only", "--out", str(copy))
    assert done.returncode == 0, done.stderr
    assert (copy / "tables.md").read_text() == (out / "tables.md").read_text()
    for scene in QUICK.scenes:
        assert (copy / f"trajectory_{scene}.png").read_bytes()[:8] == PNG_MAGIC
    assert (copy / "index.md").read_text() == (out / "index.md").read_text()


def test_report_only_without_results_is_a_clear_error(tmp_path):
    done, _ = bench("--report-only", "--out", str(tmp_path / "nothing"))
    assert done.returncode == 2 and "no results" in done.stderr


# ---------------------------------------------------------------- failures and Ctrl-C


def test_the_bench_runs_against_a_daemon_given_by_connect(daemon, tmp_path, cache):
    out = tmp_path / "out"
    done, _ = bench("--suite", "quick", "--scenes", "statue", "--strategies", "random", "--steps", "2", "--no-novel-views",
                    "--connect", daemon.endpoint, "--planner", daemon.planner, "--out", str(out), "--cache-dir", str(cache),
                    "--no-progress")
    assert done.returncode == 0, done.stdout + done.stderr
    assert [(r["strategy"], r["error"], r["daemon_threads"]) for r in rows_of(out)] == [("random", None, None)]
    assert not (out / "service.log").exists(), "no daemon of its own"


def test_pool_runs_the_episodes_over_every_alive_planner_at_once(spawn_daemon, tmp_path, cache):
    from magician.client import PlannerClient

    planners = [spawn_daemon("bench-pool-a"), spawn_daemon("bench-pool-b")]
    out = tmp_path / "out"
    done, _ = bench("--suite", "quick", "--scenes", "statue", "--strategies", "random", "--starts", "2", "--steps", "2",
                    "--no-novel-views", "--pool", "--connect", planners[0].endpoint, "--connect", planners[1].endpoint,
                    "--out", str(out), "--cache-dir", str(cache), "--no-progress")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "pool: bench-pool-a, bench-pool-b; 2 episode(s) at once" in done.stdout
    assert sorted((r["start"], r["error"]) for r in rows_of(out)) == [(0, None), (1, None)]
    for d in planners:  # each planner had a session of its own
        with PlannerClient(d.endpoint, planner=d.planner) as c:
            c.wait_until_ready(10.0)
            assert c.metrics().served.get("create_session", 0) == 1


def test_pool_without_connect_is_a_clear_error(tmp_path):
    done, _ = bench("--pool", "--out", str(tmp_path / "out"), "--no-progress")
    assert done.returncode == 2 and "--pool needs --connect" in done.stderr


def test_a_daemon_that_cannot_start_is_a_clear_error_with_its_log(tmp_path, cache):
    torch = pytest.importorskip("torch")
    if torch.cuda.is_available():
        pytest.skip("needs a machine without CUDA")
    args = ["--suite", "quick", "--scenes", "statue", "--strategies", "random", "--steps", "1", "--no-novel-views",
            "--out", str(tmp_path), "--cache-dir", str(cache), "--device", "cuda", "--no-progress"]
    done, wall = bench(*args)
    assert done.returncode == 1, done.stdout + done.stderr
    assert "no planner daemon" in done.stderr and "exited with code 2" in done.stderr
    assert "--device cuda requested" in done.stderr  # the daemon's own words, from its log
    assert wall < 50, "reported when the daemon exits, not after the 60 s ready timeout"


def test_connect_and_device_exclude_each_other(tmp_path):
    done, _ = bench("--connect", "tcp/127.0.0.1:1", "--device", "cpu", "--out", str(tmp_path))
    assert done.returncode == 2 and "not allowed with argument" in done.stderr




def test_a_failed_run_is_recorded_and_retried_by_the_next_invocation(tmp_path, cache):
    out = tmp_path / "out"
    args = ["--suite", "quick", "--scenes", "statue", "--strategies", "random", "frontier", "--steps", "2",
            "--no-novel-views", *common(out, cache)]
    done, _ = bench(*args, "--plan-timeout", "0.000001")
    assert done.returncode == 1, done.stdout + done.stderr
    rows = rows_of(out)
    assert len(rows) == 2 and all(r["error"].startswith("PlannerTimeout") for r in rows), rows
    assert "## Failed runs" in (out / "tables.md").read_text()

    done, _ = bench(*args)
    assert done.returncode == 0, done.stderr
    rows = rows_of(out)
    assert len(rows) == 4 and [r["error"] for r in rows[2:]] == [None, None]
    assert "## Failed runs" not in (out / "tables.md").read_text()


def _processes_with(text: str) -> list[int]:
    """Pids whose command line contains ``text`` (Linux /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if text in (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


@pytest.mark.parametrize("signum, rc", [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["ctrl-c", "sigterm"])
def test_an_interrupt_keeps_the_finished_runs_and_stops_the_daemon(tmp_path, cache, signum, rc):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "magician.simulator.bench", "--suite", "quick", "--scenes", "statue",
           "--strategies", "random", "magician", "--steps", "40", "--no-novel-views", *common(out, cache)]
    # A shell that starts the test suite in the background (nohup, `cmd &`, some CI runners) hands its
    # children SIGINT ignored, and Python then installs no KeyboardInterrupt handler: the bench
    # finished both runs with code 0. A user's Ctrl-C reaches a bench started from a terminal, so
    # the child starts with SIGINT at its default, as there.
    process = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    planner = f"bench-{process.pid}"
    deadline = time.monotonic() + 180
    # The random run finishes first and the report is rewritten; then the magician run is under way.
    while time.monotonic() < deadline and not ((out / "results.jsonl").exists() and (out / "index.md").exists()):
        time.sleep(0.5)
    assert (out / "results.jsonl").exists(), "no run finished in time"
    assert _processes_with(f"--planner {planner}"), "the bench's daemon is not running"
    process.send_signal(signum)
    stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == rc, stdout + stderr
    assert "interrupted" in stdout
    assert [r["strategy"] for r in rows_of(out)] == ["random"]
    assert not _processes_with(f"--planner {planner}"), "the daemon outlived the bench"


# ---------------------------------------------------------------- planning the runs


def test_sweeps_add_runs_for_the_strategies_they_mean_something_for():
    runs = plan_runs(QUICK, seed=0, sweeps={"horizon": [15], "proxy_density": [2.0]})
    extra = [r for r in runs if r.sweep]
    assert {(r.strategy, r.sweep) for r in extra} == {
        ("magician", (("horizon", 15),)), ("magician", (("proxy_density", 2.0),)), ("greedy", (("proxy_density", 2.0),))}
    assert all(r.settings == QUICK.planner.replace(**dict(r.sweep)) for r in extra)
    assert len(extra) == 3 * len(QUICK.scenes) * QUICK.starts


def test_a_sweep_value_equal_to_the_base_setting_is_the_base_run():
    base = plan_runs(QUICK, seed=0, sweeps={})
    assert plan_runs(QUICK, seed=0, sweeps={"horizon": [QUICK.planner.horizon]}) == base


def test_the_base_grid_is_start_major():
    runs = plan_runs(SUITES["default"], seed=0, sweeps={})
    assert [r.start for r in runs] == sorted(r.start for r in runs)
    first_pass = runs[: len(SUITES["default"].scenes) * 4]
    assert {r.scene for r in first_pass} == set(SUITES["default"].scenes)


def test_the_default_suite_has_six_outdoor_and_three_indoor_scenes():
    from magician.simulator.scenes import BUILTIN_SCENES

    suite = SUITES["default"]
    indoor = [s for s in suite.scenes if BUILTIN_SCENES[s](0).metadata.get("kind") == "indoor"]
    assert len(indoor) >= 3 and len(suite.scenes) - len(indoor) >= 6
    assert (suite.starts, suite.steps, suite.strategies) == (5, 100, ("magician", "greedy", "frontier", "random"))


def test_a_run_key_does_not_depend_on_how_a_default_was_spelt():
    spelt = PlannerSettings(horizon=PlannerSettings().horizon, proxy_density=1)

    class Scene:
        name, hash = "statue", "abc"
        spec = load_scene("statue").spec

    assert Run("statue", "magician", 0, 8, 0, spelt).key(Scene) == Run("statue", "magician", 0, 8, 0, PlannerSettings()).key(Scene)
    # The robot's discount spelt out is the default too; on a drone grid it is the discount rows
    # recorded before it depended on the robot ran at, so their keys hold.
    drone = Run("statue", "magician", 0, 8, 0, PlannerSettings(discount=0.7)).key(Scene)
    assert drone == Run("statue", "magician", 0, 8, 0, PlannerSettings()).key(Scene) and "discount" not in drone
    assert run_key("statue", "abc", "magician", 0, 8, 0, {"horizon": 15}) != run_key("statue", "abc", "magician", 0, 8, 0, {"horizon": 10})


def test_a_planar_run_is_keyed_with_its_discount_and_its_cylinder_body():
    """Indoor rows recorded with the sphere body and a discount of 0.7 are not taken for runs of the
    cylinder at the planar robot's 1.0."""
    scene = load_scene("indoor_simple")
    key = json.loads(Run("indoor_simple", "magician", 0, 8, 0, PlannerSettings()).key(scene))[-1]
    assert key["discount"] == 1.0 and key["body"] == "cylinder"
    assert (key["turn_deg"], key["arcs"]) == (60.0, True)  # rows of 30-degree turns are not reused either
    old_moves = scene.spec.model_copy(update={"planar": scene.spec.planar.model_copy(update={"turn_deg": 30.0,
                                                                                          "arcs": False})})
    old = json.loads(Run("indoor_simple", "magician", 0, 8, 0, PlannerSettings()).key(
        scene.__class__(name=scene.name, mesh=scene.mesh, spec=old_moves, hash=scene.hash)))[-1]
    assert "turn_deg" not in old and "arcs" not in old and old["body"] == "cylinder"
    assert Run("indoor_simple", "magician", 0, 8, 0, PlannerSettings(discount=1.0)).key(scene) == \
        Run("indoor_simple", "magician", 0, 8, 0, PlannerSettings()).key(scene)
    legacy = json.loads(Run("indoor_simple", "magician", 0, 8, 0, PlannerSettings(discount=0.7)).key(scene))[-1]
    assert "discount" not in legacy


def test_a_learned_run_is_keyed_with_its_shell_fallback_and_a_geometric_run_is_not():
    """Learned rows recorded before the fallback (``gain_stall_plans``) are not taken for runs with
    it; the geometric model never falls back on itself, so its rows keep their keys."""
    scene = load_scene("statue")
    learned = PlannerSettings(occupancy="learned")
    key = json.loads(Run("statue", "magician", 0, 8, 0, learned).key(scene))[-1]
    assert key["gain_stall_plans"] == PlanParams().gain_stall_plans > 0
    before = json.loads(Run("statue", "magician", 0, 8, 0, learned.replace(gain_stall_plans=0)).key(scene))[-1]
    assert "gain_stall_plans" not in before
    geometric = json.loads(Run("statue", "magician", 0, 8, 0, PlannerSettings()).key(scene))[-1]
    greedy = json.loads(Run("statue", "greedy", 0, 8, 0, learned).key(scene))[-1]
    assert "gain_stall_plans" not in geometric and "gain_stall_plans" not in greedy  # neither falls back
    assert plan_runs(QUICK, seed=0, sweeps={"gain_stall_plans": [0, 5]})  # a sweep parameter


def test_weights_of_the_learned_model_are_a_setting_of_their_own_and_only_for_it():
    learned = QUICK.planner.replace(occupancy="learned")
    runs = plan_runs(dataclasses.replace(QUICK, planner=learned), seed=0, sweeps={"occupancy_weights": ["mine"]})
    extra = [r for r in runs if r.sweep]
    assert extra and all(r.settings.occupancy_weights == "mine" and r.settings.occupancy == "learned" for r in extra)
    # The default weights are spelt out: a row of the weights shipped before is not taken for a run of these.
    assert learned.as_dict()["occupancy_weights"] == DEFAULT_OCCUPANCY_WEIGHTS
    assert "occupancy_weights" not in QUICK.planner.as_dict()  # geometric rows keep their keys
    assert learned.replace(occupancy_weights="mine").as_dict()["occupancy_weights"] == "mine"
    with pytest.raises(BenchConfigError, match="'learned' model only"):
        PlannerSettings(occupancy_weights="mine")


@pytest.mark.parametrize("text", ["horizon", "depth=3", "horizon=ten", "proxy_density="])
def test_a_bad_sweep_is_a_clear_error(text):
    with pytest.raises(BenchConfigError):
        parse_sweep(text)


def test_invalid_planner_settings_are_rejected_once_at_the_boundary():
    with pytest.raises(BenchConfigError, match="execute_steps"):
        PlannerSettings(horizon=3, execute_steps=5)
    assert parse_sweep("proxy-density=0.5,1,1,2") == ("proxy_density", [0.5, 1.0, 2.0])


# ---------------------------------------------------------------- the table arithmetic


def _row(scene: str, kind: str, strategy: str, start: int, auc: float, final: float, **extra) -> dict:
    settings = PlannerSettings().as_dict()
    return {"key": f"{scene}/{strategy}/{start}", "scene": scene, "kind": kind, "strategy": strategy, "start": start,
            "steps": 10, "seed": 0, "settings": settings, "base_settings": settings, "sweep": {}, "error": None,
            "auc": auc, "final_coverage": final, "refused_moves": 0, "plan_times_s": [0.1], "wall_time_s": 1.0,
            "coverage": [0.0, final], **extra}


HAND_MADE = [
    _row("a", "outdoor", "magician", 0, 0.5, 0.9), _row("a", "outdoor", "magician", 1, 0.7, 0.7),
    _row("b", "outdoor", "magician", 0, 0.2, 0.4), _row("b", "outdoor", "magician", 1, 0.4, 0.6),
    _row("a", "outdoor", "random", 0, 0.1, 0.2),
    _row("c", "indoor", "magician", 0, 0.3, 0.5),
]


def test_cells_are_the_mean_and_population_std_over_starts():
    stats = report_rows.cell_stats(HAND_MADE, "auc")
    assert stats[("a", "magician")].mean == pytest.approx(0.6, abs=1e-12)
    assert stats[("a", "magician")].std == pytest.approx(0.1, abs=1e-12)  # ddof = 0
    assert stats[("a", "random")] == report_rows.Stat(0.1, 0.0, 1)


def test_the_average_row_is_the_mean_of_scene_means_and_of_scene_stds():
    stats = report_rows.cell_stats(HAND_MADE, "auc")
    avg = report_rows.group_average(stats, ["a", "b"], "magician")
    assert (avg.mean, avg.std, avg.n) == (pytest.approx(0.45, abs=1e-12), pytest.approx(0.1, abs=1e-12), 2)
    assert report_rows.group_average(stats, ["a", "b"], "random").n == 1  # random ran on one of the two scenes


def test_the_metric_table_groups_outdoor_and_indoor_with_average_rows():
    table = report_tables.metric_table(HAND_MADE, "auc")
    lines = table.splitlines()
    assert lines[0] == "| Scene | random | magician |"
    assert "| a | 0.100 ± 0.000 (n=1) | 0.600 ± 0.100 |" in lines
    assert "| **Average** (outdoor) | 0.100 ± 0.000 (1/2 scenes) | 0.450 ± 0.100 |" in lines
    assert "| **Average** (indoor) | – | 0.300 ± 0.000 |" in lines
    assert "| **Average** (all) | 0.100 ± 0.000 (1/3 scenes) | 0.400 ± 0.067 |" in lines
    assert lines.index("| **Outdoor** |  |  |") < lines.index("| a | 0.100 ± 0.000 (n=1) | 0.600 ± 0.100 |")


def test_the_std_table_averages_the_per_scene_stds_of_final_coverage():
    table = report_tables.std_table(HAND_MADE)
    assert "| a | 0.000 | 0.100 |" in table and "| b | – | 0.100 |" in table
    assert "| **Average** | 0.000 | 0.067 |" in table


def test_sweep_tables_use_the_base_runs_at_the_base_value_on_the_swept_runs_only():
    base = PlannerSettings().as_dict()
    swept = {**base, "horizon": 20}
    rows = [_row("a", "outdoor", "magician", 0, 0.5, 0.9), _row("a", "outdoor", "magician", 1, 0.7, 0.7),
            _row("b", "outdoor", "magician", 0, 0.1, 0.2),  # a scene the sweep did not run
            {**_row("a", "outdoor", "magician", 0, 0.8, 1.0), "key": "h20a0", "settings": swept, "sweep": {"horizon": 20}},
            {**_row("a", "outdoor", "magician", 1, 0.6, 1.0), "key": "h20a1", "settings": swept, "sweep": {"horizon": 20}}]
    (title, table), = report_tables.sweep_tables(rows)
    assert title.startswith("horizon")
    assert "| horizon | 10 | 20 |" in table
    assert "| magician AUC | 0.600 ± 0.100 | 0.700 ± 0.100 |" in table  # scene b left out of the base value
    assert "| magician runs | 2 | 2 |" in table


def test_a_failed_run_is_listed_not_averaged_and_a_later_success_supersedes_it():
    failed = {**_row("a", "outdoor", "magician", 0, 0.0, 0.0), "error": "PlannerTimeout: slow"}
    assert report_rows.failures(HAND_MADE + [failed]) == []  # key a/magician/0 finished
    lone = {**failed, "key": "other"}
    assert report_rows.failures(HAND_MADE + [lone]) == [lone]
    assert report_rows.cell_stats(report_rows.successful(HAND_MADE + [lone]), "auc") == report_rows.cell_stats(HAND_MADE, "auc")


def test_a_torn_last_line_is_skipped_and_the_next_row_starts_a_fresh_line(tmp_path):
    from magician.simulator.bench.runner import ResultStore

    path = tmp_path / "results.jsonl"
    path.write_text(json.dumps(HAND_MADE[0]) + "\n" + '{"key": "torn", "sc')
    with pytest.warns(UserWarning, match="not valid JSON"):
        store = ResultStore(path)
    store.append(HAND_MADE[1])
    with pytest.warns(UserWarning):
        assert [r["key"] for r in report_rows.load_results(path)] == [HAND_MADE[0]["key"], HAND_MADE[1]["key"]]


def test_the_report_of_hand_made_rows_links_every_figure_it_draws(tmp_path):
    swept = {**PlannerSettings().as_dict(), "horizon": 20}
    rows = HAND_MADE + [{**_row("a", "outdoor", "magician", 0, 0.8, 1.0), "key": "h20", "settings": swept,
                         "sweep": {"horizon": 20}}]
    index = report.write_report(tmp_path, rows)  # no scene_of: no trajectory figures
    text = index.read_text()
    for name in ("std_final_coverage.png", "curves_a.png", "curves_b.png", "curves_c.png"):
        assert (tmp_path / name).read_bytes()[:8] == PNG_MAGIC and f"]({name})" in text
    assert not list(tmp_path.glob("trajectory_*.png"))
    tables = (tmp_path / "tables.md").read_text()
    assert "## Sweeps" in tables and "| horizon | 10 | 20 |" in tables


# ---------------------------------------------------------------- motion metrics in rows and tables


def _recorded(scene: str, strategy: str, start: int, steps: str, **extra) -> dict:
    """A hand-made row with a record, written before the motion fields existed. ``steps`` spells
    the moves: ``m`` 1 m forward, ``r`` a quarter turn that gains 0.1 coverage, ``i`` one that
    gains nothing, ``f`` a refused move, ``h`` a hold; a forward move gains 0.1."""
    poses, actions, coverage = [np.eye(4)], [], [0.0]
    for code in steps:
        T = poses[-1].copy()
        if code == "m":
            T[:3, 3] += T[:3, 0]
        elif code in "ri":
            T[:3, :3] = T[:3, :3] @ np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        poses.append(T)
        actions.append({"m": "forward", "r": "turn_left", "i": "turn_left", "f": "refused:forward",
                        "h": "hold:no_free_move"}[code])
        coverage.append(coverage[-1] + (0.1 if code in "mr" else 0.0))
    record = {"steps": len(steps), "coverage": coverage, "poses": [T.tolist() for T in poses], "actions": actions,
              "plan_statuses": ["ok"] * len(steps), "plan_times_s": [0.02] * len(steps)}
    return _row(scene, "outdoor", strategy, start, 0.0, coverage[-1], **{**record, **extra})


RECORDED = [_recorded("a", "magician", 0, "mrmm"), _recorded("a", "magician", 1, "miii"),
            _recorded("a", "random", 0, "iimf")]


def test_rows_without_motion_fields_get_them_from_their_record():
    old = _recorded("a", "magician", 0, "mrifh", plan_statuses=["ok", "escape", "ok", "ok", "no_free_move"])
    (row,) = report_rows.with_episode_metrics([old], move_length=lambda r: 1.0)
    assert row["path_length_m"] == pytest.approx(1.0)
    assert (row["rotation_fraction"], row["idle_rotation_fraction"]) == (pytest.approx(2 / 5), pytest.approx(1 / 5))
    assert (row["steps_to_90"], row["escapes"], row["max_move_length_m"]) == (2, 1, 1.0)
    # budget 5 x 1 m: the first metre from 0 to 0.1, then 0.2 (after the turn) held for 4 m
    assert row["coverage_distance_auc"] == pytest.approx((0.05 + 0.8) / 5)
    assert row["plan_s_per_step"] == pytest.approx(0.02)
    assert "path_length_m" not in old, "the input rows are not changed"


def test_a_row_s_own_motion_fields_win_and_rows_without_a_record_pass_through():
    own = {**RECORDED[0], "path_length_m": 99.0}
    (row,) = report_rows.with_episode_metrics([own])
    assert row["path_length_m"] == 99.0 and row["rotation_fraction"] == pytest.approx(0.25)
    assert row["coverage_distance_auc"] is None  # no move length known
    assert report_rows.with_episode_metrics(HAND_MADE) == HAND_MADE


def test_the_idle_rotation_check_names_the_worst_run_and_counts_runs_over_30_percent():
    table = report_tables.idle_rotation_table(report_rows.with_episode_metrics(RECORDED))
    assert "| strategy | runs | mean | max (run) | runs over 30 % |" in table
    assert "| magician | 2 | 0.375 | 0.750 (a start 1) | 1 |" in table
    assert "| random | 1 | 0.500 | 0.500 (a start 0) | 1 |" in table


def test_the_tables_report_the_motion_metrics_of_old_rows():
    tables = report_tables.tables_markdown(RECORDED)
    for heading in ("### Motion", "#### Path length (m)", "#### Coverage-vs-distance AUC", "#### Steps to 90 %",
                    "#### Rotation in place (fraction of steps)", "acceptance: no run over 30 %", "#### Escapes per run",
                    "#### Plan time per step (ms)"):
        assert heading in tables, heading
    assert "| a | 1.0 ± 0.0 (n=1) | 2.0 ± 1.0 |" in tables  # path length: magician 3 m and 1 m, random 1 m
    distance_auc = tables[tables.index("#### Coverage-vs-distance AUC"):tables.index("#### Steps to 90 %")]
    assert "| a | – | – |" in distance_auc  # it needs the scene's longest move, unknown here
    assert "| magician | 2 | 8 | 20 | 20 | 20 | 1.0 |" in tables  # plan per step: 20 ms a plan, one plan a step
    assert "### Motion" not in report_tables.tables_markdown(HAND_MADE), "rows without a record: no motion tables"


def test_the_distance_auc_of_old_rows_takes_the_move_length_from_their_scene():
    class Space:
        max_move_length = 1.0

    class Spec:
        def action_space(self):
            return Space()

    class Scene:
        spec = Spec()

    def scene_of(row):
        if row["start"] == 1:
            raise ValueError("that scene no longer loads")
        return Scene() if row["strategy"] == "magician" else None

    rows = report_rows.with_episode_metrics(RECORDED, report.move_length_from(scene_of))
    # magician 0, mrmm over a 4 m budget: 0.05 + 0.25 + 0.35 + 0.4 (the last metre held at 0.4)
    assert rows[0]["coverage_distance_auc"] == pytest.approx(1.05 / 4)
    assert rows[1]["coverage_distance_auc"] is None and rows[2]["coverage_distance_auc"] is None
    assert report.move_length_from(None) is None


def test_the_report_draws_coverage_against_distance_beside_the_curves(tmp_path):
    index = report.write_report(tmp_path, RECORDED).read_text()
    assert (tmp_path / "distance_curves_a.png").read_bytes()[:8] == PNG_MAGIC
    assert index.index("](curves_a.png)") < index.index("](distance_curves_a.png)")
    assert not (report.write_report(tmp_path / "old", HAND_MADE).parent / "distance_curves_a.png").exists()
