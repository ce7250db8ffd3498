"""Closed loop across processes: the simulator plays the robot, a real daemon plans over Zenoh."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from magician.simulator.episode import EpisodeConfig, run_episode
from magician.simulator.ground_truth import visible_surface
from magician.simulator.novel_views import select_novel_views
from magician.simulator.robot import Robot
from magician.simulator.scenes import load_scene
from magician.simulator.sensor import DepthSensor, RayCaster


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("gt-cache")


@pytest.fixture(scope="module")
def castle(cache_dir):
    scene = load_scene("castle")
    return scene, visible_surface(scene, cache_dir=cache_dir, progress=False)


def _env(cache_dir) -> dict:
    return {**os.environ, "MAGICIAN_CACHE_DIR": str(cache_dir)}


def test_an_episode_reports_its_coverage_of_the_novel_views(client, castle):
    scene, gt = castle
    caster = RayCaster(scene.mesh)
    sensor = DepthSensor(scene.mesh, max_range=scene.spec.sensor_range, caster=caster)
    robot = Robot(scene.mesh, clearance=scene.spec.robot_clearance, caster=caster)
    views = select_novel_views(sensor, robot, gt, scene.spec.bounds.min, scene.spec.bounds.max,
                               scene.spec.coverage_epsilon, seed=0, n_views=3, candidates=10,
                               intrinsics=sensor.intrinsics.scaled(0.125))
    result = run_episode(client, scene, gt, EpisodeConfig(steps=4, strategy="random"), progress=False, novel_views=views)
    assert 0.0 < result.extra["novel_view_coverage"] <= 1.0


def test_episode_coverage_grows_and_every_step_is_recorded(client, castle):
    scene, gt = castle
    result = run_episode(client, scene, gt, EpisodeConfig(steps=8, seed=3), progress=False)  # magician
    assert len(result.coverage) == 9 and len(result.poses) == 9 and len(result.actions) == 8
    assert result.coverage[0] > 0
    assert all(b >= a for a, b in zip(result.coverage, result.coverage[1:])), "coverage never decreases"
    assert result.final_coverage == result.coverage[-1]
    assert 0 < result.auc <= result.final_coverage
    assert len(result.plan_times_s) >= 1 and len(result.observe_times_s) == 1 + 8


def test_an_explored_plan_with_moves_is_still_executed(client, castle):
    """'explored' says the robot may stop; a benchmark episode spends its whole budget, so it goes on
    with the plan's moves (with explored_fraction 1 nearly every plan after the first says so)."""
    scene, gt = castle
    result = run_episode(client, scene, gt, EpisodeConfig(steps=6, strategy="greedy", explored_fraction=1.0),
                         progress=False)
    assert "explored" in result.plan_statuses
    explored_moves = [a for a, s in zip(result.actions, result.plan_statuses) if s == "explored"]
    assert explored_moves and not any(a.startswith("hold:") for a in explored_moves)


@pytest.mark.parametrize("strategy", ["random", "magician"])
def test_same_seed_gives_the_same_trajectory(client, castle, strategy):
    scene, gt = castle
    a = run_episode(client, scene, gt, EpisodeConfig(steps=4, seed=11, strategy=strategy), progress=False)
    b = run_episode(client, scene, gt, EpisodeConfig(steps=4, seed=11, strategy=strategy), progress=False)
    assert np.array_equal(np.asarray(a.poses), np.asarray(b.poses))
    assert a.coverage == b.coverage and a.actions == b.actions


def test_another_seed_gives_another_random_walk(client, castle):
    scene, gt = castle
    a = run_episode(client, scene, gt, EpisodeConfig(steps=6, seed=11, strategy="random"), progress=False)
    c = run_episode(client, scene, gt, EpisodeConfig(steps=6, seed=12, strategy="random"), progress=False)
    assert not np.array_equal(np.asarray(a.poses), np.asarray(c.poses))


def test_moves_through_the_true_mesh_are_refused(client, castle):
    """The robot's safety layer refuses a move into a wall and counts it; the pose stays."""
    scene, gt = castle
    from magician.simulator.robot import Robot

    robot = Robot(scene.mesh, clearance=scene.spec.robot_clearance)
    start = scene.spec.start_pose(0)
    into_ground = start.copy()
    into_ground[2, 3] = -5.0  # below the ground slab
    assert not robot.try_move(start, into_ground)
    assert robot.refused_moves == 1


def test_sim_run_on_a_y_up_mesh_file_that_is_not_watertight(daemon, tmp_path, cache_dir):
    # A tower and an open ground quad, written Y-up as many OBJ exporters do.
    tower = trimesh.creation.box(extents=(6.0, 6.0, 12.0))
    tower.apply_translation((0.0, 0.0, 6.0))
    ground = trimesh.Trimesh(vertices=[[-20, -20, 0], [20, -20, 0], [20, 20, 0], [-20, 20, 0]], faces=[[0, 1, 2], [0, 2, 3]])
    mesh = trimesh.util.concatenate([tower, ground])
    assert not mesh.is_watertight
    mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, (1, 0, 0)))  # Z-up -> Y-up
    path = tmp_path / "tower.obj"
    mesh.export(path)

    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "magician.simulator.cli", "run", "--scene", str(path), "--up-axis", "y",
           "--steps", "4", "--connect", daemon.endpoint, "--planner", daemon.planner, "--out", str(out), "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=_env(cache_dir))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "final coverage" in proc.stdout
    result = json.loads((out / "result.json").read_text())
    assert len(result["coverage"]) == 5 and result["final_coverage"] > 0
    assert np.asarray(result["poses"]).shape == (5, 4, 4)
    # Z-up after conversion: every camera is above the ground.
    assert min(p[2][3] for p in result["poses"]) > 0
    # The motion metrics are in the file too, consistent with its poses.
    centres = np.asarray(result["poses"])[:, :3, 3]
    assert result["extra"]["path_length_m"] == pytest.approx(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum())
    assert 0.0 <= result["extra"]["rotation_fraction"] <= 1.0
    assert (out / "episode.png").stat().st_size > 10_000


def test_demo_runs_the_whole_system_and_stops_its_daemon(tmp_path, cache_dir):
    out = tmp_path / "demo"
    cmd = [sys.executable, "-m", "magician.simulator.demo", "demo", "--steps", "5", "--out", str(out), "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=_env(cache_dir))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "daemon stopped (exit code 0)" in proc.stdout
    line = next(l for l in proc.stdout.splitlines() if "final coverage" in l)
    assert float(line.split("|")[2]) > 0
    assert (out / "episode.png").exists() and (out / "result.json").exists()
