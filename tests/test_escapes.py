"""Issue 12, section 2: no silent traps. A robot that only turns, a one-step strategy whose frames
add nothing, a start that sees nothing: each is trapped, and each way out (the frontier path, the
best move that translates, the nearest position never visited) is tested here.

Real parts as in :mod:`test_traps` (whose scenes and helpers this module shares).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from magician.schemas import Box, DroneGridSpace, MoveReport, PlanStats, PlanStatus
from magician.service.pipeline import root_exits
from magician.service.collision import CollisionChecker
from magician.service.pipeline import collision_checker
from magician.service.occupancy import GeometricOccupancy
from magician.service.shell_fallback import planning_occupancy
from magician.service.traps import Trap, escape_trap, find_trap, plan_escape, plan_new_position
from magician.simulator.episode import EpisodeConfig, _EpisodeLoop
from magician.simulator.metrics import CoverageTracker
from magician.simulator.pose_noise import PoseNoise
from magician.simulator.rig import Rig
from magician.simulator.robot import Robot
from magician.simulator.sensor import DepthSensor, RayCaster
from test_traps import SENSOR, _InProcessSession, _NoBar, make_open_field, make_state, observe, view_checker


@pytest.fixture(scope="module")
def open_field():
    return make_open_field()


@pytest.fixture
def neighbours_visited(open_field):
    """The open field after the robot visited every neighbour of (1, 2, 1) and came back: a
    position never visited is 2 moves away."""
    _, space, bounds, sensor = open_field
    state = make_state(space, bounds)
    around = [(1, 2, 1), (0, 2, 1), (1, 2, 1), (2, 2, 1), (1, 2, 1), (1, 1, 1), (1, 2, 1), (1, 3, 1), (1, 2, 1),
              (1, 2, 0), (1, 2, 1), (1, 2, 2), (1, 2, 1)]  # every neighbour visited: a new position is 2 moves away
    for i, index in enumerate(around):
        pose = space.pose((*index, 0, 0))
        observe(state, sensor, pose, MoveReport(outcome="made", target=pose[:3, 3]) if i else None)
    return state


@pytest.fixture
def turning_drone(open_field):
    """The open field with orientations (3 elevations x 4 azimuths); the robot has turned in place
    for three frames, each reported as made."""
    mesh, _, bounds, sensor = open_field
    space = DroneGridSpace(camera_box=Box(min=(-20, -20, 2), max=(20, 20, 26)), nx=5, ny=5, nz=3,
                           n_elevation=3, n_azimuth=4)
    state = make_state(space, bounds, beam_width=3, horizon=6, trap_steps=3)
    for azimuth in range(4):
        pose = space.pose((1, 2, 1, 1, azimuth))
        observe(state, sensor, pose, MoveReport(outcome="made", target=pose[:3, 3]) if azimuth else None)
    return state


def test_a_robot_that_only_turns_escapes_to_a_position_it_has_never_been_at(turning_drone):
    state = turning_drone
    assert state.frames_since_translation == 3
    off = state.plan(state.spec.params.merged(trap_steps=0))  # trap detection off: the beam search's own plan
    assert off.status is not PlanStatus.ESCAPE
    plan = state.plan(state.spec.params)
    assert plan.status is PlanStatus.ESCAPE and "no translation for 3 frames" in plan.reason, plan.reason
    assert plan.execute_steps == len(plan.actions)  # the robot goes there before it asks again
    here = state.current_pose[:3, 3]
    assert plan.actions and any(not np.allclose(p[:3, 3], here) for p in plan.poses)
    assert plan.gains == [0.0] * len(plan.actions)


@pytest.mark.parametrize("strategy", ["greedy", "scone", "random"])
def test_a_one_step_strategy_whose_frames_add_nothing_escapes(open_field, strategy):
    """Greedy on indoor_hard turned in runs of 3-5 with a forward move between, which reset the
    translation count: 36 % of its steps turned in place without gain. A one-step strategy whose
    last ``stall_steps`` frames added nothing to the map is trapped; a look-ahead one is not judged
    by it (it may cross explored space on its way to a view)."""
    _, _, bounds, sensor = open_field
    space = DroneGridSpace(camera_box=Box(min=(-20, -20, 2), max=(20, 20, 26)), nx=5, ny=5, nz=3,
                           n_elevation=3, n_azimuth=4)
    states = {name: make_state(space, bounds, strategy=name, beam_width=3, horizon=4, stall_steps=3)
              for name in (strategy, "magician")}
    for state in states.values():
        for i, x in enumerate([1, 2, 1, 2, 1]):  # back and forth: the same two views again and again
            pose = space.pose((x, 2, 1, 1, 1))
            observe(state, sensor, pose, MoveReport(outcome="made", target=pose[:3, 3]) if i else None)
        assert state.frames_since_translation == 0 and state.frames_without_growth == 3
    state = states[strategy]
    plan = state.plan(state.spec.params)
    assert plan.status is PlanStatus.ESCAPE and "the last 3 frames added almost nothing" in plan.reason, plan.reason
    visited = {tuple(np.round(p[:3, 3], 6)) for p in state.camera_poses}
    assert tuple(np.round(plan.poses[-1][:3, 3], 6)) not in visited  # to a position never visited
    assert plan.execute_steps == len(plan.actions)
    off = state.plan(state.spec.params.merged(stall_steps=0))
    assert "added almost nothing" not in off.reason
    look_ahead = states["magician"].plan(states["magician"].spec.params)
    assert "added almost nothing" not in look_ahead.reason


@pytest.mark.parametrize("strategy", ["greedy", "scone", "random"])
def test_a_stalled_one_step_strategy_translates_instead_of_turning(open_field, strategy):
    """Every pose of a 2-position, 2-heading grid seen, and two frames that show nothing new: the
    plan is the best (for random: a random) move that translates, as an escape, never a turn."""
    _, _, bounds, sensor = open_field
    space = DroneGridSpace(camera_box=Box(min=(-20, -20, 2), max=(20, 20, 26)), nx=2, ny=1, nz=1,
                           n_elevation=1, n_azimuth=2)
    state = make_state(space, bounds, strategy=strategy, stall_steps=2)
    states = [(x, 0, 0, 0, a) for x in range(2) for a in range(2)]
    for i, s in enumerate(states + states[:2]):  # every pose, then two frames that show nothing new
        pose = space.pose(s)
        observe(state, sensor, pose, MoveReport(outcome="made", target=pose[:3, 3]) if i else None)
    assert state.frames_without_growth == 2
    plan = state.plan(state.spec.params)
    assert plan.status is PlanStatus.ESCAPE and "instead" in plan.reason, plan.reason
    assert len(plan.actions) == 1 and not np.allclose(plan.poses[0][:3, 3], state.current_pose[:3, 3])
    assert state.plan(state.spec.params.merged(stall_steps=0)).status is not PlanStatus.ESCAPE


def test_a_robot_that_only_turned_with_no_frontier_pose_left_translates(open_field):
    """magician on indoor_normal start 4: a refused move, then no frontier pose at a new position in
    reach, and it turned left and right for 45 steps saying 'ok'. Now it takes its best move that
    translates."""
    _, _, bounds, sensor = open_field
    space = DroneGridSpace(camera_box=Box(min=(-20, -20, 2), max=(20, 20, 26)), nx=2, ny=1, nz=1,
                           n_elevation=1, n_azimuth=2)
    state = make_state(space, bounds, trap_steps=3)
    visits = [(0, 0, 0, 0, 0), (1, 0, 0, 0, 0), (1, 0, 0, 0, 1), (0, 0, 0, 0, 1), (0, 0, 0, 0, 0), (0, 0, 0, 0, 1),
              (0, 0, 0, 0, 0)]  # every pose, then three turns in place
    for i, s in enumerate(visits):
        pose = space.pose(s)
        observe(state, sensor, pose, MoveReport(outcome="made", target=pose[:3, 3]) if i else None)
    assert state.frames_since_translation == 3
    plan = state.plan(state.spec.params)
    assert plan.status is PlanStatus.ESCAPE and "no translation for 3 frames" in plan.reason, plan.reason
    assert "instead of a turn in place" in plan.reason
    assert not np.allclose(plan.poses[0][:3, 3], state.current_pose[:3, 3])


def test_the_last_way_out_is_the_nearest_position_never_visited(neighbours_visited):
    state = neighbours_visited
    plan = plan_new_position(state.view(), state.spec.params, view_checker(state), Trap("a test", True),
                             PlanStats(time_s=0.0), None).result
    assert plan.status is PlanStatus.ESCAPE and "nearest position not visited yet, 2 moves away" in plan.reason
    assert len(plan.actions) == plan.execute_steps == 2
    been = {tuple(np.round(p[:3, 3], 6)) for p in state.camera_poses}
    assert tuple(np.round(plan.poses[0][:3, 3], 6)) in been and tuple(np.round(plan.poses[-1][:3, 3], 6)) not in been


@pytest.mark.parametrize("must_move", [True, False])
def test_an_imagined_surface_that_closes_every_way_out_is_crossed_on_the_map(neighbours_visited, must_move):
    """magician on indoor_normal start 4 was shut in three positions by Gaussians of opacity >= 0.7
    (every way out free on the true mesh) and turned in place for 50 steps. When no way out passes
    the plan's checker, the frontier path and the nearest new position are tried again on the
    observed map alone (a strategy without Imagined Gaussians has no second round)."""
    state = neighbours_visited
    view = state.view()
    space = state.spec.action_space
    here = view.current_pose[:3, 3]
    ends = np.array([space.camera_centre(s) for _, s in space.neighbours(space.snap(view.current_pose))])
    cage = CollisionChecker((here + ends) / 2.0, state.collision_radius)  # imagined points on every move
    assert not cage.segments_free(np.repeat(here[None], len(ends), 0), ends).any()
    trap = Trap("a test", must_move)
    stats = PlanStats(time_s=0.0)
    tried = []

    def translate():
        tried.append(True)
        return None

    args = (stats, None, False)
    assert escape_trap(view, state.spec.params, trap, cage, None, translate, *args) is None
    assert tried == ([True] if must_move else [])
    plan = escape_trap(view, state.spec.params, trap, cage, lambda: collision_checker(view), translate, *args).result
    assert plan.status is PlanStatus.ESCAPE and "no way out of the imagined surface" in plan.reason, plan.reason
    assert not cage.segments_free(here[None], plan.poses[0][None, :3, 3])[0]  # its first move crosses the cage
    assert plan.execute_steps == len(plan.actions)


def test_an_escape_is_executed_whole(neighbours_visited):
    """Escaping one move at a time, a wheeled robot turned left and right between two frontier poses
    at equal distance for 50 steps (scone, indoor_simple start 0). The robot goes all the way."""
    state = neighbours_visited
    stats = PlanStats(time_s=0.0)
    escape = plan_escape(state.view(), state.spec.params, view_checker(state), Trap("a test", True), stats, None, False)
    plan = escape.result
    assert plan.status is PlanStatus.ESCAPE and "at a position not visited yet" in plan.reason, plan.reason
    assert len(plan.actions) >= 2 and plan.execute_steps == len(plan.actions), (plan.actions, plan.execute_steps)


def test_a_frame_that_maps_new_surface_ends_the_stall(open_field):
    _, _, bounds, sensor = open_field
    space = DroneGridSpace(camera_box=Box(min=(-20, -20, 2), max=(20, 20, 26)), nx=5, ny=5, nz=3,
                           n_elevation=3, n_azimuth=4)
    state = make_state(space, bounds, strategy="greedy")
    for x in [1, 1, 1]:
        observe(state, sensor, space.pose((x, 2, 1, 1, 1)))
    assert state.frames_without_growth == 2
    observe(state, sensor, space.pose((3, 2, 1, 1, 3)))  # a new view of the slab
    assert state.frames_without_growth == 0
    restored = make_state(space, bounds, strategy="greedy")
    observe(state, sensor, space.pose((3, 2, 1, 1, 3)))
    restored.load_state_dict(state.state_dict())
    assert restored.frames_without_growth == state.frames_without_growth == 1


def test_a_start_that_sees_nothing_escapes_instead_of_a_silent_ok(open_field):
    """Looking at the sky, the first frame maps nothing: no Gaussian, so every beam gains 0. That
    plan used to say 'ok' and wander in move order; now it heads for the frontier."""
    _, _, bounds, sensor = open_field
    space = DroneGridSpace(camera_box=Box(min=(-20, -20, 2), max=(20, 20, 26)), nx=5, ny=5, nz=3,
                           n_elevation=3, n_azimuth=4)
    state = make_state(space, bounds, beam_width=3, horizon=4)
    observe(state, sensor, space.pose((2, 2, 2, 2, 0)))  # top level, 60 degrees up
    assert len(state.map) == 0
    plan = state.plan(state.spec.params)
    assert plan.status is PlanStatus.ESCAPE and "best accumulated gain 0" in plan.reason, plan.reason
    assert plan.actions
    off = state.plan(state.spec.params.merged(trap_steps=0))
    assert off.status is PlanStatus.OK and sum(off.gains) == 0.0  # what every plan said before


def test_scone_judges_a_trap_by_its_own_unit_of_gain(open_field):
    """scone's gain is in proxy points, not pixels: its trap floor is half a proxy point, where the
    rendered gains' is a thousandth of the planning frame (1.3 pixels here). Looking at the sky is
    no trap for scone: the never-seen volume around it (occupancy 0.5) is worth a look."""
    _, _, bounds, sensor = open_field
    space = DroneGridSpace(camera_box=Box(min=(-20, -20, 2), max=(20, 20, 26)), nx=5, ny=5, nz=3,
                           n_elevation=3, n_azimuth=4)
    state = make_state(space, bounds, strategy="scone")
    observe(state, sensor, space.pose((2, 2, 2, 2, 0)))
    plan = state.plan(state.spec.params)
    assert plan.status is PlanStatus.OK and plan.gains[0] > 0.5, plan.reason
    exits = root_exits(state.view(), view_checker(state))
    assert find_trap(state.view(), state.spec.params, 0.4, exits, nothing=0.5) is not None
    assert find_trap(state.view(), state.spec.params, 0.6, exits, nothing=0.5) is None
    assert find_trap(state.view(), state.spec.params, 0.6, exits) is not None  # the pixel floor is 1.3


def test_an_episode_records_its_escapes(open_field):
    """The simulator's loop records 'escape' among the plan statuses (results.json counts them)."""
    mesh, _, bounds, sensor = open_field
    space = DroneGridSpace(camera_box=Box(min=(-20, -20, 2), max=(20, 20, 26)), nx=5, ny=5, nz=3,
                           n_elevation=3, n_azimuth=4)
    state = make_state(space, bounds, beam_width=3, horizon=4)
    caster = RayCaster(mesh)
    rig = Rig(caster=caster, sensor=DepthSensor(mesh, SENSOR, max_range=60.0, caster=caster),
              robot=Robot(mesh, clearance=0.5, caster=caster))
    loop = _EpisodeLoop(_InProcessSession(state), rig, CoverageTracker(np.zeros((1, 3)), 1.0), PoseNoise(), space,
                        EpisodeConfig(steps=2), space.pose((2, 2, 2, 2, 0)))
    while not loop.done():
        loop.step(_NoBar())
    assert loop.statuses[0] == "escape"


def test_a_learned_session_whose_plans_find_little_falls_back_on_the_shell(open_field):
    """Magician with the learned occupancy planned ~1 % of its first plan's gain for 30 steps on
    laikago_chassis while coverage stayed flat: once ``gain_stall_plans`` plans in a row found
    under ``GAIN_STALL_FRACTION`` of the first plan's gain, it plans with the geometric shell
    added, for the rest of the episode. A reference far above every gain (as if the first view
    had been rich) makes each plan low."""
    _, _, bounds, sensor = open_field
    space = DroneGridSpace(camera_box=Box(min=(-20, -20, 2), max=(20, 20, 26)), nx=5, ny=5, nz=3,
                           n_elevation=3, n_azimuth=4)
    state = make_state(space, bounds, beam_width=3, horizon=4, gain_stall_plans=3, occupancy="learned")
    observe(state, sensor, space.pose((1, 2, 1, 1, 1)))
    first = state.plan(state.spec.params)
    assert first.status is PlanStatus.OK and state.plans_without_gain == 0
    state.first_plan_gain = 1e3 * sum(first.gains)
    low = [state.plan(state.spec.params) for _ in range(3)]
    assert state.plans_without_gain == 3 and all("shell added" not in p.reason for p in low)
    learned_only = state.plan(state.spec.params.merged(gain_stall_plans=0))
    plan = state.plan(state.spec.params)
    assert "with the geometric shell added" in plan.reason, plan.reason
    assert "shell added" not in learned_only.reason
    model = state.occupancy.predict(state.proxies)
    shell = GeometricOccupancy().predict(state.proxies)
    planned = planning_occupancy(state.view(), state.spec.params, look_ahead=True)
    assert torch.equal(planned, torch.maximum(model, shell)) and bool((planned > model).any())
    assert torch.equal(planning_occupancy(state.view(), state.spec.params, look_ahead=False), model)  # greedy
    state.first_plan_gain = sum(first.gains)  # a plan that finds much no longer ends the fallback
    assert "shell added" in state.plan(state.spec.params).reason and state.plans_without_gain >= 3
    restored = make_state(space, bounds, beam_width=3, horizon=4, gain_stall_plans=3, occupancy="learned")
    restored.load_state_dict(state.state_dict())
    assert restored.plans_without_gain == state.plans_without_gain


def test_a_geometric_session_never_adds_its_own_shell(open_field):
    _, _, bounds, sensor = open_field
    space = DroneGridSpace(camera_box=Box(min=(-20, -20, 2), max=(20, 20, 26)), nx=5, ny=5, nz=3,
                           n_elevation=3, n_azimuth=4)
    state = make_state(space, bounds, beam_width=3, horizon=4, gain_stall_plans=1)
    observe(state, sensor, space.pose((1, 2, 1, 1, 1)))
    first = state.plan(state.spec.params)
    state.first_plan_gain = 1e3 * sum(first.gains)
    plans = [state.plan(state.spec.params) for _ in range(2)]
    assert state.plans_without_gain == 2 and all("shell added" not in p.reason for p in plans)
    assert plans[-1].stats.n_gaussians == first.stats.n_gaussians


def test_greedy_keeps_no_count_of_low_gain_plans(open_field):
    """The one-step strategies are judged by what their frames add (``stall_steps``), not by gain."""
    _, _, bounds, sensor = open_field
    space = DroneGridSpace(camera_box=Box(min=(-20, -20, 2), max=(20, 20, 26)), nx=5, ny=5, nz=3,
                           n_elevation=3, n_azimuth=4)
    state = make_state(space, bounds, strategy="greedy", gain_stall_plans=1, occupancy="learned")
    observe(state, sensor, space.pose((1, 2, 1, 1, 1)))
    state.plan(state.spec.params)
    state.first_plan_gain *= 1e3
    plan = state.plan(state.spec.params)
    assert state.plans_without_gain == 0 and "shell added" not in plan.reason
