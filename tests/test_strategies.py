"""The planner core in-process on a small ray-cast scene: magician, greedy, frontier, random."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from magician.schemas import Box, DroneGridSpace, Intrinsics, PlanarSpace, pose_from_angles, ObserveRequest, PlannerOptions, PlanParams, PlanStatus, SessionSpec
from magician.service.session_state import SessionState
from magician.service.strategies import STRATEGIES
from magician.simulator.scenes.spec import auto_spec
from magician.simulator.sensor import DepthSensor

from magician.service.naive_planner import naive_plan, segment_free

SENSOR = Intrinsics.from_vertical_fov(96, 54, 60.0)
PLANNING = Intrinsics.from_vertical_fov(48, 27, 60.0)


@pytest.fixture(scope="module")
def world():
    """Two towers on a ground slab, ~30 m across; depth from Embree."""
    parts = [trimesh.creation.box(extents=(40, 40, 1.0)).apply_translation((0, 0, -0.5))]
    for x, h in ((-6, 10.0), (6, 6.0)):
        parts.append(trimesh.creation.box(extents=(5, 5, h)).apply_translation((x, 0, h / 2)))
    mesh = trimesh.util.concatenate(parts)
    spec = auto_spec(mesh, "towers", seed=0)
    return mesh, spec, DepthSensor(mesh, SENSOR, max_range=spec.sensor_range)


def session(world, strategy: str, seed: int = 0, **params) -> SessionState:
    mesh, scene_spec, _ = world
    spec = SessionSpec(
        bounds=scene_spec.bounds, action_space=scene_spec.action_space(), sensor_intrinsics=SENSOR,
        planning_intrinsics=PLANNING, sensor_range=scene_spec.sensor_range, strategy=strategy, seed=seed,
        params=PlanParams(**params), planner=PlannerOptions(proxy_density=0.15),
    )
    return SessionState("test", spec, torch.device("cpu"), STRATEGIES[spec.strategy])


def observe(state: SessionState, world, poses) -> list:
    _, _, sensor = world
    frames = []
    for pose in poses:
        depth = sensor.render(pose)
        state.integrate(ObserveRequest(seq=state.n_frames, depth=depth, pose=pose))
        frames.append((depth, pose))
    return frames


def start_poses(world, n: int = 2):
    _, spec, _ = world
    space = spec.action_space()
    first = spec.start_indices[0]
    poses = [space.pose(first)]
    for _, nxt in space.neighbours(first)[: n - 1]:
        poses.append(space.pose(nxt))
    return poses


def test_magician_plan_reports_its_stages_and_a_full_horizon(world):
    state = session(world, "magician", beam_width=4, horizon=4)
    observe(state, world, start_poses(world))
    plan = state.plan(state.spec.params, return_beams=True)
    assert plan.status is PlanStatus.OK, plan.reason
    assert len(plan.actions) == 4 and plan.poses.shape == (4, 4, 4)
    assert set(plan.stats.stage_times_s) == {"occupancy", "gaussians", "render", "search"}
    assert plan.stats.n_gaussians > 0 and plan.stats.n_poses_rendered > 0
    assert plan.stats.n_poses_rendered < plan.stats.n_candidates  # beams shared renders
    assert sum(plan.gains) > 0
    assert len(plan.beams) == 4
    assert [b.gain for b in plan.beams] == sorted((b.gain for b in plan.beams), reverse=True)
    gamma = state.spec.params.discount
    assert plan.beams[0].gain == pytest.approx(sum(g * gamma**i for i, g in enumerate(plan.gains)))


def test_greedy_is_one_step_on_the_same_gain(world):
    greedy = session(world, "greedy", beam_width=8, horizon=8)
    magician = session(world, "magician", beam_width=1, horizon=1)
    for s in (greedy, magician):
        observe(s, world, start_poses(world))
    a, b = greedy.plan(greedy.spec.params), magician.plan(magician.spec.params)
    assert len(a.actions) == 1
    assert a.actions == b.actions and a.gains == pytest.approx(b.gains)


def test_same_seed_same_frames_same_plan(world):
    plans = []
    for _ in range(2):
        state = session(world, "magician", seed=5, beam_width=3, horizon=3)
        observe(state, world, start_poses(world))
        plans.append(state.plan(state.spec.params))
    assert plans[0].actions == plans[1].actions
    assert np.array_equal(plans[0].poses, plans[1].poses) and plans[0].gains == plans[1].gains


@pytest.mark.parametrize("discount", [1.0, 0.7])
def test_optimised_planner_equals_naive(world, discount):
    state = session(world, "magician", beam_width=3, horizon=3, discount=discount)
    frames = observe(state, world, start_poses(world, 3))
    fast = state.plan(state.spec.params)
    actions, gains, total, renders = naive_plan(state, frames, state.spec.params)
    assert fast.actions == actions
    assert fast.gains == pytest.approx(gains, rel=1e-4, abs=1e-3)
    assert renders > fast.stats.n_poses_rendered


def test_planned_moves_keep_clear_of_the_mapped_surface(world):
    state = session(world, "magician", beam_width=4, horizon=6)
    observe(state, world, start_poses(world))
    plan = state.plan(state.spec.params, return_beams=True)
    obstacles = state.map.points.numpy().astype(np.float64)
    radius = state.collision_radius
    for beam in plan.beams:
        path = [state.current_pose[:3, 3]] + [p[:3, 3] for p in beam.poses]
        for a, b in zip(path, path[1:]):
            assert segment_free(obstacles, a, b, radius)


def test_no_free_move_is_a_status_not_an_error():
    # A closed 6 m room, mapped all around; without rotations every move is a translation towards a wall,
    # ending 1 m from it: within the 4.5 m radius and within a quarter of it (the last margin tried).
    room = trimesh.creation.box(extents=(6.0, 6.0, 6.0))
    box = Box(min=(-3, -3, -3), max=(3, 3, 3))
    space = DroneGridSpace(camera_box=box, nx=3, ny=3, nz=3, n_elevation=1, n_azimuth=1)
    spec = SessionSpec(bounds=box, action_space=space, sensor_intrinsics=SENSOR, planning_intrinsics=PLANNING,
                       sensor_range=20.0, strategy="magician", params=PlanParams(beam_width=2, horizon=2),
                       planner=PlannerOptions(proxy_density=0.05, collision_radius=4.5))
    state = SessionState("room", spec, torch.device("cpu"), STRATEGIES[spec.strategy])
    sensor = DepthSensor(room, SENSOR, max_range=20.0)
    views = [(0.0, a) for a in (0.0, np.pi / 2, np.pi, 3 * np.pi / 2)] + [(1.2, 0.0), (-1.2, 0.0)]
    for seq, (elevation, azimuth) in enumerate(views + [(0.0, 0.0)]):
        pose = pose_from_angles((0, 0, 0), elevation, azimuth)
        state.integrate(ObserveRequest(seq=seq, depth=sensor.render(pose), pose=pose))
    plan = state.plan(state.spec.params)
    assert plan.status is PlanStatus.NO_FREE_MOVE and plan.actions == [] and "obstacle" in plan.reason
    assert plan.stats.n_rejected == 6


def test_explored_once_the_gain_falls_below_the_first_plans_fraction(world):
    state = session(world, "magician", beam_width=2, horizon=2)
    observe(state, world, start_poses(world, 1))
    first = state.plan(state.spec.params)
    discounted = sum(state.spec.params.discount**k * g for k, g in enumerate(first.gains))  # the beam's score
    assert first.status is PlanStatus.OK and state.first_plan_gain == pytest.approx(discounted)
    state.first_plan_gain = 1e12  # as if the first plan had seen far more novel surface
    later = state.plan(state.spec.params)
    assert later.status is PlanStatus.EXPLORED and "first plan" in later.reason
    assert len(later.actions) == 2  # the trajectory is still given


def test_frontier_heads_for_never_seen_space(world):
    state = session(world, "frontier", horizon=20)
    observe(state, world, start_poses(world, 1))
    plan = state.plan(state.spec.params)
    assert plan.status is PlanStatus.OK, plan.reason
    assert 1 <= len(plan.actions) <= 20
    assert all(np.allclose(p[3], [0, 0, 0, 1]) for p in plan.poses)


def test_frontier_goes_to_the_pose_that_sees_most_when_none_sees_enough(world, monkeypatch):
    """Late in an episode no pose sees MIN_FRONTIER_FRACTION of a scattered frontier; the strategy
    must still head for the frontier, not report 'explored' while some of it is in reach."""
    from magician.service import frontier

    monkeypatch.setattr(frontier, "MIN_FRONTIER_FRACTION", 2.0)  # twice the frontier: no pose can see that much
    state = session(world, "frontier", horizon=20)
    observe(state, world, start_poses(world, 1))
    plan = state.plan(state.spec.params)
    assert plan.status is PlanStatus.OK, plan.reason
    assert 1 <= len(plan.actions) <= 20


def test_count_in_view_counts_what_each_camera_projects_into_its_image():
    """The batched count (it dominates the frontier BFS) against a plain per-camera projection."""
    from scipy.spatial.transform import Rotation

    from magician.service.frontier import count_in_view

    rng = np.random.default_rng(3)
    intrinsics = Intrinsics.from_vertical_fov(48, 27, 60.0)
    points = rng.uniform(-30, 30, (2000, 3))
    poses = np.tile(np.eye(4), (50, 1, 1))
    poses[:, :3, :3] = Rotation.random(50, random_state=4).as_matrix()
    poses[:, :3, 3] = rng.uniform(-20, 20, (50, 3))
    want = []
    for pose in poses:
        cam = (points - pose[:3, 3]) @ pose[:3, :3]
        z = cam[:, 2]
        ahead = z > 0
        u = np.full(len(points), -1.0)
        v = np.full(len(points), -1.0)
        u[ahead] = intrinsics.fx * cam[ahead, 0] / z[ahead] + intrinsics.cx
        v[ahead] = intrinsics.fy * cam[ahead, 1] / z[ahead] + intrinsics.cy
        seen = ahead & (u >= 0) & (u < intrinsics.width) & (v >= 0) & (v < intrinsics.height)
        want.append(int((seen & (np.linalg.norm(points - pose[:3, 3], axis=1) <= 25.0)).sum()))
    got = count_in_view(points, poses, intrinsics, 25.0)
    assert got.tolist() == want and sum(want) > 0
    assert count_in_view(np.zeros((0, 3)), poses, intrinsics, 25.0).tolist() == [0] * 50


def test_random_walk_is_seeded_and_avoids_the_mapped_surface(world):
    plans = []
    for seed in (1, 1, 2):
        state = session(world, "random", seed=seed, horizon=8)
        observe(state, world, start_poses(world))
        plans.append(state.plan(state.spec.params))
    assert plans[0].actions == plans[1].actions and plans[0].actions != plans[2].actions
    obstacles = state.map.points.numpy().astype(np.float64)
    path = [state.current_pose[:3, 3]] + [p[:3, 3] for p in plans[2].poses]
    assert all(segment_free(obstacles, a, b, state.collision_radius) for a, b in zip(path, path[1:]))


def test_magician_plans_for_a_wheeled_robot_too(world):
    _, scene_spec, _ = world
    lo, hi = scene_spec.camera_box.min, scene_spec.camera_box.max
    area = Box(min=(lo[0], lo[1], 0.0), max=(hi[0], hi[1], 3.0))
    planar = PlanarSpace(area=area, camera_height=2.0, step=2.0, turn_deg=30.0)
    state = session(world, "magician", beam_width=3, horizon=4)
    state.spec = state.spec.model_copy(update={"action_space": planar})
    start = (float(lo[0]) + 1.0, float(lo[1]) + 1.0, np.pi / 4)  # a corner, facing the towers
    observe(state, world, [planar.pose(start)])
    plan = state.plan(state.spec.params)
    assert plan.status is PlanStatus.OK, plan.reason
    assert len(plan.actions) == 4 and set(plan.actions) <= {"forward", "turn_left", "turn_right"}
    assert np.allclose(plan.poses[:, 2, 3], 2.0)  # the camera stays at its height


@pytest.mark.parametrize("strategy", ["magician", "frontier"])
def test_a_move_the_robot_did_not_make_is_not_planned_again(world, strategy):
    state = session(world, strategy, beam_width=3, horizon=3)
    observe(state, world, start_poses(world, 1))
    first = state.plan(state.spec.params)
    for _ in range(10):  # execute rotations until the plan starts with a translation
        if first.actions[0][0] in "xyz":
            break
        observe(state, world, [first.poses[0]])
        first = state.plan(state.spec.params)
    assert first.actions[0][0] in "xyz", "the test needs a plan that translates"
    refused = first.poses[0][:3, 3]
    assert state.plan(state.spec.params).actions == first.actions  # a retry without a frame is no news
    observe(state, world, [state.current_pose])  # a new frame from where the robot still is
    again = state.plan(state.spec.params)
    assert len(state.refused_segments) == 1
    assert not np.allclose(again.poses[0][:3, 3], refused) or again.actions[0][0] not in "xyz"


def test_observe_sweeps_the_robots_path_as_free_space(world):
    state = session(world, "magician")
    space = state.spec.action_space
    first = world[1].start_indices[0]
    label, nxt = next((l, n) for l, n in space.neighbours(first) if l[0] in "xyz")
    a, b = space.pose(first), space.pose(nxt)
    observe(state, world, [a, b])
    p = state.proxies.positions.numpy().astype(np.float64)
    ta, tb = a[:3, 3], b[:3, 3]
    t = np.clip((p - ta) @ (tb - ta) / ((tb - ta) @ (tb - ta)), 0.0, 1.0)
    along = np.linalg.norm(p - (ta + t[:, None] * (tb - ta)), axis=1) < state.collision_radius - 1e-3
    assert along.sum() > 0 and state.proxies.swept.numpy()[along].all()
    # A frame far from the last one (a client streaming a dataset, not one move) frees a ball only.
    far = b.copy()
    far[:3, 3] = tb + 3.0 * np.max(space.step) * np.array([1.0, 0.0, 0.0])
    before = state.proxies.swept.clone()
    observe(state, world, [far])
    midway = np.linalg.norm(p - (tb + far[:3, 3]) / 2, axis=1) < 0.5 * state.collision_radius
    assert midway.any() and not (state.proxies.swept & ~before).numpy()[midway].any()
    ball = np.linalg.norm(p - far[:3, 3], axis=1) < state.collision_radius - 1e-3
    assert state.proxies.swept.numpy()[ball].all()


def test_the_robot_is_not_boxed_in_by_the_shell_imagined_around_it():
    """Regression (statue start 3 of the default suite): a metre from the statue, the shell imagined
    behind the surface it had just seen closed around the camera and only rotations were left for
    95 steps. The space the robot's body has been in is free, so a translation stays possible."""
    from magician.service.pipeline import collision_checker
    from magician.service.gaussians import build_gaussians
    from magician.simulator.episode import EpisodeConfig, execute_action, session_spec_for
    from magician.simulator.scenes import load_scene

    scene = load_scene("statue")
    sensor = DepthSensor(scene.mesh, max_range=scene.spec.sensor_range)
    robot = scene.spec.make_robot(scene.mesh)
    spec = session_spec_for(scene, EpisodeConfig(start=3), sensor)
    state = SessionState("statue", spec, torch.device("cpu"), STRATEGIES[spec.strategy])
    space, pose = spec.action_space, scene.spec.start_pose(3)
    for step in range(10):
        state.integrate(ObserveRequest(seq=step, depth=sensor.render(pose), pose=pose))
        checker = collision_checker(state.view(), build_gaussians(state.proxies, state.occupancy.predict(state.proxies)))
        here = space.snap(pose)
        moves = [(l, n) for l, n in space.neighbours(here) if l[0] in "xyz"]
        ends = np.array([space.camera_centre(n) for _, n in moves])
        free = checker.segments_free(np.repeat(space.camera_centre(here)[None], len(ends), 0), ends)
        assert free.any(), f"step {step}: every translation from {here} is blocked"
        plan = state.plan(spec.params)
        target = execute_action(space, pose, plan.actions[0])
        if robot.try_move(pose, target):
            pose = target


def test_every_strategy_name_has_a_plan_function():
    from magician.schemas import STRATEGY_NAMES

    assert tuple(STRATEGIES) == STRATEGY_NAMES


@pytest.mark.parametrize("strategy", ["magician", "random"])
def test_a_strategy_reads_the_view_and_changes_the_session_only_through_its_update(world, strategy):
    state = session(world, strategy, beam_width=2, horizon=3)
    observe(state, world, start_poses(world, 2))
    view = state.view()
    before = (state.n_plans, state.rng.bit_generator.state, state.first_plan_gain, state._last_plan)
    first = state.strategy(view, state.spec.params, False)
    again = state.strategy(view, state.spec.params, False)
    assert (state.n_plans, state.rng.bit_generator.state, state.first_plan_gain, state._last_plan) == before
    assert first.result.actions == again.result.actions and first.result.gains == again.result.gains
    assert first.update.rng_state == again.update.rng_state and first.update.first_plan_gain == again.update.first_plan_gain
    assert first.update.sent is not None
    np.testing.assert_array_equal(first.update.sent[0], state.current_pose[:3, 3])
    np.testing.assert_array_equal(first.update.sent[1], first.result.poses[0, :3, 3])
    if strategy == "random":
        assert first.update.rng_state != view.rng_state  # it drew
    else:
        assert first.update.rng_state is None and first.update.first_plan_gain > 0  # the first plan sets the reference

    state.apply(first.update)
    assert state.n_plans == 1 and state._last_plan is first.update.sent
    if strategy == "random":
        assert state.rng.bit_generator.state == first.update.rng_state
    else:
        assert state.first_plan_gain == first.update.first_plan_gain


def test_a_session_replayed_from_its_frames_and_plan_updates_plans_the_same(world):
    """What a journal needs: frames and the recorded plan updates rebuild a session that plans alike."""
    live = session(world, "random", horizon=3)
    journal = []
    poses = start_poses(world, 3)
    for seq, pose in enumerate(poses):
        live.integrate(ObserveRequest(seq=seq, depth=world[2].render(pose), pose=pose))
        outcome = live.strategy(live.view(), live.spec.params, False)
        live.apply(outcome.update)
        journal.append((pose, outcome.update))
    replayed = session(world, "random", horizon=3)
    for seq, (pose, update) in enumerate(journal):
        replayed.integrate(ObserveRequest(seq=seq, depth=world[2].render(pose), pose=pose))
        replayed.apply(update)
    assert replayed.rng.bit_generator.state == live.rng.bit_generator.state
    assert (replayed.n_plans, replayed.refused_segments) == (live.n_plans, live.refused_segments)
    assert replayed.plan(replayed.spec.params).actions == live.plan(live.spec.params).actions
