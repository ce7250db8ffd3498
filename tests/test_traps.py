"""Issue 12, sections 1-2: refusals that say what happened, and no silent traps.

Real parts throughout: ray-cast depth of small procedural scenes, the simulator's safety layer, and
an in-process :class:`SessionState` with its strategy (the daemon would only add Zenoh around it).
Each trap class found becomes a scene here: coarse grids on large scenes, refusals next to walls,
eaves and overhangs, a robot that only turns, a start that sees nothing.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from pydantic import ValidationError

from magician.schemas import (
    Box, DroneGridSpace, Intrinsics, MoveReport, ObserveRequest, PlanarSpace, PlannerOptions, PlanParams, PlanStatus,
    SessionSpec, pack, unpack,
)
from magician.service.collision import CollisionChecker
from magician.service.occupancy import create_occupancy
from magician.service.gaussians import build_gaussians
from magician.service.pipeline import collision_checker, obstacle_points, root_exits, root_translations
from magician.service.session_state import SessionState
from magician.service.session_view import PlanUpdate
from magician.service.strategies import STRATEGIES
from magician.simulator.episode import EpisodeConfig, _EpisodeLoop, execute_action
from magician.simulator.metrics import CoverageTracker
from magician.simulator.pose_noise import PoseNoise
from magician.simulator.rig import Rig
from magician.simulator.robot import PlanarRobot, Robot
from magician.simulator.sensor import DepthSensor, RayCaster

SENSOR = Intrinsics.from_vertical_fov(96, 54, 60.0)
PLANNING = Intrinsics.from_vertical_fov(48, 27, 60.0)


def slab(lo, hi) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    return trimesh.creation.box(extents=hi - lo).apply_translation((lo + hi) / 2)


def make_state(space, bounds: Box, strategy: str = "magician", radius: float | None = None, sensor_range: float = 60.0,
               occupancy: str = "geometric", **params) -> SessionState:
    spec = SessionSpec(bounds=bounds, action_space=space, sensor_intrinsics=SENSOR, planning_intrinsics=PLANNING,
                       sensor_range=sensor_range, strategy=strategy, params=PlanParams(**params),
                       planner=PlannerOptions(proxy_density=0.15, collision_radius=radius, occupancy=occupancy))
    return SessionState("traps", spec, torch.device("cpu"), STRATEGIES[strategy], create_occupancy(spec.planner))


def observe(state: SessionState, sensor: DepthSensor, pose: np.ndarray, last_move=None) -> None:
    state.integrate(ObserveRequest(seq=state.n_frames, depth=sensor.render(pose), pose=pose, last_move=last_move))


def moved(pose: np.ndarray, offset) -> np.ndarray:
    out = pose.copy()
    out[:3, 3] += offset
    return out


def view_checker(state: SessionState) -> CollisionChecker:
    """The checker a magician plan would use now (map, Gaussians, refusals, the last-way-out rule)."""
    return collision_checker(state.view(), build_gaussians(state.proxies, state.occupancy.predict(state.proxies)))


# ---------------------------------------------------------------- the report on the wire


@pytest.mark.parametrize("bad, says", [
    ({"outcome": "made", "travelled": 0.3}, "a move that was made"),
    ({"outcome": "refused", "travelled": 1.5}, "less than or equal to 1"),
    ({"outcome": "refused", "contact": [1.0, 2.0]}, "at least 3"),
    ({"outcome": "refused", "contact": [1.0, 2.0, float("nan")]}, "finite"),
    ({"outcome": "bumped"}, "'made' or 'refused'"),
    ({"outcome": "made", "distance": 2.0}, "Extra inputs"),
])
def test_a_move_report_is_validated_strictly(bad, says):
    with pytest.raises(ValidationError, match=says):
        MoveReport(**bad)


def test_a_move_report_travels_with_its_frame():
    report = MoveReport(outcome="refused", target=np.array([1.0, 2.0, 3.0]), travelled=0.25, contact=[1.0, 2.0, 2.5])
    request = ObserveRequest(seq=3, depth=np.zeros((4, 6), np.float32), pose=np.eye(4), last_move=report)
    back = ObserveRequest.model_validate(unpack(pack(request)))
    assert back.last_move == report and back.last_move.target == [1.0, 2.0, 3.0]
    assert ObserveRequest.model_validate(unpack(pack(request.model_copy(update={"last_move": None})))).last_move is None


# ---------------------------------------------------------------- honoured reports, no guessing from noise


@pytest.fixture(scope="module")
def open_field():
    return make_open_field()


def make_open_field():
    """A tower on a 60 m ground slab; a 5 x 5 x 3 grid of 8 m moves, no rotations (every move translates)."""
    mesh = trimesh.util.concatenate([slab((-30, -30, -1), (30, 30, 0)), slab((12, -4, 0), (20, 4, 14))])
    space = DroneGridSpace(camera_box=Box(min=(-20, -20, 2), max=(20, 20, 26)), nx=5, ny=5, nz=3,
                           n_elevation=1, n_azimuth=1)
    bounds = Box(min=(-30, -30, -1), max=(30, 30, 30))
    return mesh, space, bounds, DepthSensor(mesh, SENSOR, max_range=60.0)


def _first_plan(open_field) -> tuple[SessionState, np.ndarray, np.ndarray]:
    mesh, space, bounds, sensor = open_field
    state = make_state(space, bounds, beam_width=2, horizon=2)
    start = space.pose((1, 2, 1, 0, 0))
    observe(state, sensor, start)
    plan = state.plan(state.spec.params)
    return state, start, plan.poses[0]


def test_an_explicit_refusal_is_honoured_where_the_pose_guess_would_miss_it(open_field):
    *_, sensor = open_field
    state, start, target = _first_plan(open_field)
    # The frame after the refusal carries so much pose noise that it lies half a move from the start:
    # the guess (a frame where the plan started) would take the move as made.
    noisy = moved(start, 0.5 * (target[:3, 3] - start[:3, 3]))
    observe(state, sensor, noisy, MoveReport(outcome="refused", travelled=0.5))
    (refusal,) = state.refused_segments
    np.testing.assert_allclose(refusal.start, start[:3, 3])  # the grid pose it was planned from, not the noisy one
    np.testing.assert_allclose(refusal.target, target[:3, 3])
    assert refusal.travelled == 0.5 and state.frames_since_translation == 1
    checker = view_checker(state)
    assert not checker.segments_free(start[None, :3, 3], target[None, :3, 3])[0]
    again = state.plan(state.spec.params)
    assert not np.allclose(again.poses[0][:3, 3], target[:3, 3])


def test_pose_noise_alone_is_never_taken_for_a_refusal(open_field):
    *_, sensor = open_field
    state, start, target = _first_plan(open_field)
    # Made, but the noisy frame lies next to the start: the guess would call that a refusal.
    near_start = moved(start, 0.1 * (target[:3, 3] - start[:3, 3]))
    observe(state, sensor, near_start, MoveReport(outcome="made"))
    assert state.refused_segments == [] and state.frames_since_translation == 0  # it did translate
    # A client that reports is not guessed for: a later frame without a report, back at the plan's
    # start, is not a refusal either.
    plan = state.plan(state.spec.params)
    observe(state, sensor, near_start)
    assert state.refused_segments == [] and plan.actions


def test_a_client_that_never_reports_still_gets_the_guess(open_field):
    *_, sensor = open_field
    state, start, target = _first_plan(open_field)
    observe(state, sensor, start)  # still where the plan started: refused
    (refusal,) = state.refused_segments
    assert refusal.travelled is None and refusal.contact is None
    np.testing.assert_allclose(refusal.target, target[:3, 3])


def test_a_refused_move_the_client_names_is_learnt_without_a_plan(open_field):
    """Moves after the first of a multi-step plan (or the robot's own) name their target."""
    *_, space, _, sensor = open_field
    state, start, _ = _first_plan(open_field)
    aside = space.pose((1, 3, 1, 0, 0))
    contact = (start[:3, 3] + aside[:3, 3]) / 2
    observe(state, sensor, start, MoveReport(outcome="refused", target=aside[:3, 3], contact=contact))
    (refusal,) = state.refused_segments
    np.testing.assert_allclose(refusal.target, aside[:3, 3])
    np.testing.assert_allclose(refusal.obstacle_centre(state.collision_radius), contact)


def test_the_simulator_reports_a_refusal_with_the_clear_fraction(open_field):
    """magician-sim's loop tells the planner what its safety layer did, pose noise or not."""
    mesh, space, bounds, sensor = open_field
    state = make_state(space, bounds, beam_width=2, horizon=2)
    caster = RayCaster(mesh)
    rig = Rig(caster=caster, sensor=DepthSensor(mesh, SENSOR, max_range=60.0, caster=caster),
              robot=Robot(mesh, clearance=0.5, caster=caster))
    config = EpisodeConfig(steps=3, pose_noise_m=1.5)  # noise of a fifth of a move per axis
    noise = PoseNoise(config.pose_noise_m, 0.0, seed=(0, 0))
    tracker = CoverageTracker(np.zeros((1, 3)), 1.0)
    loop = _EpisodeLoop(_InProcessSession(state), rig, tracker, noise, space, config, space.pose((3, 2, 0, 0, 0)))
    # From x = 8 m towards x = 16 m, inside the tower (its face at x = 12 m): refused.
    assert not loop._execute("x+", space.pose((4, 2, 0, 0, 0)))
    (refusal,) = state.refused_segments
    clear = (12.0 - 0.5 - 8.0) / 8.0  # the drone may come within its 0.5 m clearance of the face
    assert refusal.travelled == pytest.approx(clear, abs=0.01)
    np.testing.assert_allclose(refusal.start, space.camera_centre((3, 2, 0, 0, 0)))
    assert loop._execute("y+", space.pose((3, 3, 0, 0, 0)))  # made: whatever the noise, no new refusal
    assert len(state.refused_segments) == 1 and rig.robot.refused_moves == 1


class _InProcessSession:
    """What :class:`_EpisodeLoop` needs of a client ``Session``, served by a SessionState in this
    process (the daemon would add Zenoh between the two, nothing else)."""

    def __init__(self, state: SessionState):
        self.state = state

    def observe(self, depth, pose, timeout=None, last_move=None):
        return self.state.integrate(ObserveRequest(seq=self.state.n_frames, depth=depth, pose=pose, last_move=last_move))

    def plan(self, timeout=None):
        return self.state.plan(self.state.spec.params)


def test_the_safety_layer_says_how_far_the_way_is_clear():
    wall = slab((5, -5, -5), (6, 5, 5))
    drone = Robot(wall, clearance=0.5)
    assert drone.free_fraction(np.zeros(3), np.array([10.0, 0, 0])) == pytest.approx(0.45, abs=1e-3)
    assert drone.free_fraction(np.zeros(3), np.array([-10.0, 0, 0])) == 1.0
    wheels = PlanarRobot(wall, radius=1.0)
    assert wheels.free_fraction(np.zeros(3), np.array([8.0, 0, 0])) == pytest.approx(0.5, abs=1e-3)


# ---------------------------------------------------------------- refusals that do not box the robot in


def refuse(state: SessionState, sensor: DepthSensor, robot: Robot, pose: np.ndarray, label: str, report: bool) -> None:
    """The robot tries ``label`` from ``pose``, its safety layer refuses on the true mesh, and the
    planner hears of it: from the robot's report (with the clear fraction), or by the guess (the
    plan sent it, and the next frame is still at the start)."""
    space = state.spec.action_space
    target = execute_action(space, pose, label)
    assert not robot.try_move(pose, target), f"the scene should refuse {label}"
    if report:
        travelled = robot.free_fraction(pose[:3, 3], target[:3, 3])
        observe(state, sensor, pose, MoveReport(outcome="refused", target=target[:3, 3], travelled=travelled))
    else:
        state.apply(PlanUpdate(sent=(pose[:3, 3].copy(), target[:3, 3].copy())))
        observe(state, sensor, pose)


def free_moves(state: SessionState, index) -> set[str]:
    """Labels of the translations the planner allows from grid pose ``index`` now."""
    space = state.spec.action_space
    checker = view_checker(state)
    moves = [(label, n) for label, n in space.neighbours(index) if label[0] in "xyz"]
    here = np.repeat(space.camera_centre(index)[None], len(moves), axis=0)
    free = checker.segments_free(here, np.array([space.camera_centre(n) for _, n in moves]))
    return {label for (label, _), ok in zip(moves, free) if ok}


@pytest.fixture(scope="module")
def corner():
    """A 160 m compound on a coarse 10 x 10 x 3 grid (15 m moves). The start is the grid's corner
    column at mid height, behind an L-shaped screen wall (top 27 m) that it has not seen: it looks
    out of the scene. Moves into the scene (x-, y-) are refused at the two lower levels."""
    parts = [slab((-80, -80, -1), (80, 80, 0)), slab((59, 49, 0), (60, 79, 27)), slab((49, 59, 0), (79, 60, 27))]
    for x0, y0, x1, y1, h in ((-45, -45, -15, -15, 40), (8, -50, 33, -30, 25), (-50, 15, -30, 45, 30), (15, 15, 35, 35, 18)):
        parts.append(slab((x0, y0, 0), (x1, y1, h)))
    mesh = trimesh.util.concatenate(parts)
    space = DroneGridSpace(camera_box=Box(min=(-75, -75, 0), max=(75, 75, 45)), nx=10, ny=10, nz=3)
    return mesh, space, Box(min=(-80, -80, -1), max=(80, 80, 45))


@pytest.mark.parametrize("report", [False, True], ids=["guessed", "reported"])
def test_two_refusals_on_a_coarse_grid_no_longer_box_the_robot_in(corner, report):
    """Regression (issue 12): each refusal used to add a square wall one move (15 m) either side of
    its target. The two walls blocked x- and y- from every level of the corner column within reach,
    and the robot turned and climbed inside the column for good (15 plans, all 'ok'; the same scene
    on the old code). Patches the size of the collision radius leave the level above open."""
    mesh, space, bounds = corner
    sensor, robot = DepthSensor(mesh, SENSOR, max_range=150.0), Robot(mesh, clearance=0.5)
    state = make_state(space, bounds, sensor_range=150.0, beam_width=4, horizon=4, trap_steps=0)  # no escapes: the refusal model alone
    pose = space.pose((9, 9, 1, 2, 1))
    observe(state, sensor, pose)
    for label in ("x-", "y-"):
        refuse(state, sensor, robot, pose, label, report)
    assert len(state.refused_segments) == 2
    assert {"x-", "y-"} <= free_moves(state, (9, 9, 2, 2, 1))  # from the level above, the way into the scene is open
    for _ in range(6):
        plan = state.plan(state.spec.params)
        assert plan.status is not PlanStatus.NO_FREE_MOVE, plan.reason
        target = execute_action(space, pose, plan.actions[0])
        if robot.try_move(pose, target):
            pose = target
        observe(state, sensor, pose, MoveReport(outcome="made", target=plan.poses[0][:3, 3]) if report else None)
    cells = {space.snap(p)[:2] for p in state.camera_poses}
    assert cells - {(9, 9)}, "the robot never left the corner column"


def test_a_refusal_under_an_eave_leaves_the_climb_beside_it_open():
    """Eaves and overhangs: the camera looks at the wall, never at the roof slab above it, and the
    climb is refused. The same climb one cell out from under the eave is free, in the planner as on
    the true mesh; only the refused move leaves the robot's options."""
    mesh = trimesh.util.concatenate([slab((-30, -30, -1), (30, 30, 0)), slab((0, -10, 0), (20, 10, 10)),
                                     slab((-6, -12, 10), (22, 12, 10.5))])  # the roof overhangs 6 m
    space = DroneGridSpace(camera_box=Box(min=(-30, -30, 2), max=(30, 30, 26)), nx=6, ny=6, nz=3)
    sensor, robot = DepthSensor(mesh, SENSOR, max_range=60.0), Robot(mesh, clearance=0.5)
    state = make_state(space, Box(min=(-30, -30, -1), max=(30, 30, 26)), radius=2.5)
    under = (2, 3, 0, 2, 0)  # (-5, 5, 6): under the eave, facing the wall at x = 0
    pose = space.pose(under)
    observe(state, sensor, pose)
    before = free_moves(state, under)
    assert "z+" in before, "the planner has not seen the eave"
    refuse(state, sensor, robot, pose, "z+", report=True)
    assert free_moves(state, under) == before - {"z+"}
    beside = (1, 3, 0, 2, 0)  # (-15, 5, 6): out from under the eave
    assert "z+" in free_moves(state, beside) and robot.try_move(space.pose(beside), space.pose((1, 3, 1, 2, 0)))


def test_a_refusal_next_to_a_wall_takes_only_the_refused_move():
    """Refusals next to walls: 3 m from a mapped wall, the robot is refused the move along it by a
    pillar it has not seen, and knows nothing more of where. Only that move leaves its options, and
    the same move one cell away from the wall (past the pillar) stays free: a wall one move wide
    across the refused move, meeting the mapped one, used to close that way too."""
    mesh = trimesh.util.concatenate([slab((-30, -30, -1), (30, 30, 0)), slab((-30, 3, 0), (30, 4, 20)),
                                     slab((8, -2, 0), (9, 2, 20))])  # the wall along x, the pillar
    space = DroneGridSpace(camera_box=Box(min=(-25, -15, 2), max=(15, 5, 14)), nx=4, ny=2, nz=2)
    sensor, robot = DepthSensor(mesh, SENSOR, max_range=60.0), Robot(mesh, clearance=0.5)
    state = make_state(space, Box(min=(-30, -30, -1), max=(30, 30, 26)), radius=2.5)
    start = (2, 1, 0, 2, 2)  # (0, 0, 5), facing the wall (azimuth 72 deg): the pillar is out of view
    pose = space.pose(start)
    observe(state, sensor, pose)
    before = free_moves(state, start)
    assert {"x+", "x-", "y-"} <= before
    refuse(state, sensor, robot, pose, "x+", report=False)  # (0, 0) -> (10, 0): through the pillar
    assert free_moves(state, start) == before - {"x+"}
    aside = (2, 0, 0, 2, 2)  # (0, -10, 5)
    assert "x+" in free_moves(state, aside) and robot.try_move(space.pose(aside), space.pose((3, 0, 0, 2, 2)))


def test_a_refusal_in_a_narrow_street_leaves_the_way_over_the_obstacle_open():
    """Narrow gaps between buildings: in a 12 m street the robot, looking at a facade, is refused
    the move along the street by a low bridge it has not seen. The same move one level up, over the
    bridge, stays free (a wall one move wide reached that level too)."""
    mesh = trimesh.util.concatenate([slab((-30, -30, -1), (30, 30, 0)), slab((-30, 6, 0), (30, 12, 20)),
                                     slab((-30, -12, 0), (30, -6, 20)), slab((4, -6, 3), (6, 6, 7))])
    space = DroneGridSpace(camera_box=Box(min=(-25, -5, 2), max=(15, 5, 18)), nx=4, ny=1, nz=2)
    sensor, robot = DepthSensor(mesh, SENSOR, max_range=60.0), Robot(mesh, clearance=0.5)
    state = make_state(space, Box(min=(-30, -30, -1), max=(30, 30, 26)), radius=2.5)
    street = (2, 0, 0, 2, 3)  # (0, 0, 6), facing the north facade 6 m away (azimuth 108 deg)
    pose = space.pose(street)
    observe(state, sensor, pose)
    before = free_moves(state, street)
    assert "x+" in before, "the planner has not seen the bridge"
    refuse(state, sensor, robot, pose, "x+", report=True)
    assert free_moves(state, street) == before - {"x+"}
    above = (2, 0, 1, 2, 3)  # (0, 0, 14): 7 m over the bridge
    assert "x+" in free_moves(state, above) and robot.try_move(space.pose(above), space.pose((3, 0, 1, 2, 3)))


def test_two_refusals_side_by_side_close_the_same_move_beside_them():
    """A shelf board the camera never looked at (it faces out over the board's edge): refused the
    descent at one cell, the robot used to step one cell aside and be refused again, cell after
    cell (a warehouse pod from pybullet_data, 24 refusals in 60 steps). One refusal is a spot: the
    descent one cell aside stays free. Two side by side are a surface: the descent from the cells
    beside them is closed too; the moves along the board and the way back up stay open, and a
    descent farther away than WALL_REACH move lengths is not taken for the same board."""
    board = slab((-20, -20, 9.0), (20, 20, 9.3))
    mesh = trimesh.util.concatenate([slab((-60, -60, -1), (60, 60, 0)), board])
    space = DroneGridSpace(camera_box=Box(min=(-16, -16, 4), max=(40, 16, 16)), nx=7, ny=4, nz=2,
                           n_elevation=1, n_azimuth=4)
    sensor, robot = DepthSensor(mesh, SENSOR, max_range=80.0), Robot(mesh, clearance=0.5)
    state = make_state(space, Box(min=(-60, -60, -1), max=(60, 60, 20)), radius=1.0, sensor_range=80.0)
    a, b, c = (1, 1, 1, 0, 2), (1, 2, 1, 0, 2), (2, 1, 1, 0, 2)  # above the board, looking along it (azimuth 180)
    pose = space.pose(a)
    observe(state, sensor, pose)
    assert "z-" in free_moves(state, a), "the planner has not seen the board"
    refuse(state, sensor, robot, pose, "z-", report=True)
    assert "z-" in free_moves(state, b), "one refusal is a spot: the descent beside it stays open"
    pose = space.pose(b)
    observe(state, sensor, pose, MoveReport(outcome="made", target=pose[:3, 3]))
    refuse(state, sensor, robot, pose, "z-", report=True)
    assert len(state.refused_segments) == 2
    for beside in (c, (0, 1, 1, 0, 2), (0, 2, 1, 0, 2)):
        assert "z-" not in free_moves(state, beside), f"{beside}: the same board"
        assert not robot.try_move(space.pose(beside), execute_action(space, space.pose(beside), "z-"))
    assert {"x+", "x-", "y-"} <= free_moves(state, a) and {"x+", "x-", "y+"} <= free_moves(state, b)
    far = (6, 1, 1, 0, 2)  # 28 m aside: off the board, where the descent is free on the true mesh as well
    assert "z-" in free_moves(state, far) and robot.try_move(space.pose(far), space.pose((6, 1, 0, 0, 2)))


def test_refusals_of_other_directions_or_planes_are_no_wall():
    from magician.service.collision import Refusal, wall_reach

    down = Refusal(np.array([0.0, 0.0, 10.0]), np.array([0.0, 0.0, 4.0]), travelled=0.1)
    aside = Refusal(np.array([4.0, 0.0, 10.0]), np.array([4.0, 0.0, 4.0]), travelled=0.1)
    lower = Refusal(np.array([4.0, 0.0, 8.0]), np.array([4.0, 0.0, 2.0]), travelled=0.1)  # stopped 2 m lower
    sideways = Refusal(np.array([4.0, 0.0, 10.0]), np.array([10.0, 0.0, 10.0]), travelled=0.1)
    far = Refusal(np.array([40.0, 0.0, 10.0]), np.array([40.0, 0.0, 4.0]), travelled=0.1)
    assert wall_reach([down, aside], 1.0) == pytest.approx([4.0, 4.0])
    assert wall_reach([down, lower, sideways, far], 1.0) == [0.0] * 4
    assert wall_reach([down], 1.0) == [0.0]


# ---------------------------------------------------------------- the last way out, and saying no_free_move


def test_patches_never_remove_the_last_way_out_and_refusals_of_every_move_are_no_free_move():
    """A 2 x 2 grid of 1 m moves, 0.5 m clearance. Refused x+ at A (stopped near the end),
    the robot goes y+ to B and is refused the way back. Forward from B passes the first refusal's
    patch: with it, nothing would translate, and the robot would turn in place under 'ok'. This
    plan goes without the patch (the refused segments stay blocked). Refused that move too, nothing
    translates, and the plan says so, with what blocked the moves."""
    mesh = slab((-10, -10, -1), (10, 10, 0))
    space = DroneGridSpace(camera_box=Box(min=(0, 0, 4.5), max=(2, 2, 5.5)), nx=2, ny=2, nz=1, n_elevation=1, n_azimuth=4)
    sensor = DepthSensor(mesh, SENSOR, max_range=30.0)
    state = make_state(space, Box(min=(-10, -10, -1), max=(10, 10, 10)), radius=0.5, sensor_range=30.0,
                       beam_width=2, horizon=3)
    a, b, c = (space.camera_centre(i) for i in ((0, 0, 0, 0, 0), (0, 1, 0, 0, 0), (1, 1, 0, 0, 0)))
    observe(state, sensor, space.pose((0, 0, 0, 0, 0)))
    observe(state, sensor, space.pose((0, 0, 0, 0, 0)),
            MoveReport(outcome="refused", target=space.camera_centre((1, 0, 0, 0, 0)), travelled=0.9))
    observe(state, sensor, space.pose((0, 1, 0, 0, 0)), MoveReport(outcome="made", target=b))
    observe(state, sensor, space.pose((0, 1, 0, 0, 0)), MoveReport(outcome="refused", target=a, travelled=0.9))
    view = state.view()
    gaussians = build_gaussians(state.proxies, state.occupancy.predict(state.proxies))
    starts, ends = root_translations(view)
    assert len(ends) == 2
    with_patches = CollisionChecker(obstacle_points(view, 0.25, gaussians.means), 0.5, view.refused_segments)
    assert not with_patches.segments_free(starts, ends).any()  # the first patch blocks B -> C
    exits = root_exits(view, collision_checker(view, gaussians))
    assert (exits.n_free, exits.n_refused, exits.patches_left_out) == (1, 1, True)
    plan = state.plan(state.spec.params)
    assert plan.status is not PlanStatus.NO_FREE_MOVE, plan.reason

    observe(state, sensor, space.pose((0, 1, 0, 0, 0)), MoveReport(outcome="refused", target=c, travelled=0.9))
    stuck = state.plan(state.spec.params)
    assert stuck.status is PlanStatus.NO_FREE_MOVE and "refusals blocked 2 of the 2 moves" in stuck.reason
    assert stuck.actions and all(a.startswith("azim") for a in stuck.actions)  # it may still look around


def test_a_wheeled_robot_refused_forward_turns_and_drives_on():
    """A wheeled robot has one translation per heading: refused forward, it has not run out of
    moves (turning first is a way out), so the plan is not no_free_move."""
    mesh = slab((-10, -10, -1), (10, 10, 0))
    space = PlanarSpace(area=Box(min=(-8, -8, 0), max=(8, 8, 3)), camera_height=2.0, step=1.0, turn_deg=90.0)
    sensor = DepthSensor(mesh, SENSOR, max_range=30.0)
    state = make_state(space, Box(min=(-10, -10, -1), max=(10, 10, 4)), radius=0.5, sensor_range=30.0,
                       beam_width=2, horizon=3)
    observe(state, sensor, space.pose((0.0, 0.0, 0.0)))
    observe(state, sensor, space.pose((0.0, 0.0, 0.0)), MoveReport(outcome="refused", target=[1.0, 0.0, 2.0]))
    exits = root_exits(state.view(), view_checker(state))
    assert (exits.n_moves, exits.n_refused, exits.n_free) == (4, 1, 3)
    plan = state.plan(state.spec.params)
    assert plan.status is not PlanStatus.NO_FREE_MOVE and "forward" in plan.actions, plan.reason


def test_a_drone_walled_in_by_its_map_is_no_free_move_not_ok_with_rotations():
    """Every translation from the centre of a closed, mapped room passes too close to a wall, even at
    a quarter of the radius (each move ends 1 m from a wall; 4.5 m / 4 = 1.125 m): the drone can
    still turn, and the plan does so, but its status is no_free_move, not ok."""
    room = trimesh.creation.box(extents=(6.0, 6.0, 6.0))
    box = Box(min=(-3, -3, -3), max=(3, 3, 3))
    space = DroneGridSpace(camera_box=box, nx=3, ny=3, nz=3, n_elevation=3, n_azimuth=4)
    sensor = DepthSensor(room, SENSOR, max_range=20.0)
    state = make_state(space, box, radius=4.5, sensor_range=20.0, beam_width=2, horizon=2)
    for elevation, azimuth in [(1, k) for k in range(4)] + [(0, 0), (2, 0)]:  # around, down, up
        observe(state, sensor, space.pose((1, 1, 1, elevation, azimuth)))
    plan = state.plan(state.spec.params)
    assert plan.status is PlanStatus.NO_FREE_MOVE, plan.reason
    assert "6 translations blocked" in plan.reason and "only rotations" in plan.reason
    assert plan.actions and all(a.startswith(("elev", "azim")) for a in plan.actions)


def test_a_margin_wider_than_the_room_never_removes_the_last_way_out():
    """The same room with a 2.5 m radius: every move ends 1 m from a wall, inside the radius, yet the
    drone (its safety layer keeps 0.5 m) can make them. The plan tries half and a quarter of the
    radius before it gives up, and at 0.625 m the moves are free: it translates, status ok."""
    room = trimesh.util.concatenate([slab(lo, hi) for lo, hi in (  # six walls: the drone's air is free
        ((-3.1, -3, -3), (-3, 3, 3)), ((3, -3, -3), (3.1, 3, 3)), ((-3, -3.1, -3), (3, -3, 3)),
        ((-3, 3, -3), (3, 3.1, 3)), ((-3, -3, -3.1), (3, 3, -3)), ((-3, -3, 3), (3, 3, 3.1)))])
    box = Box(min=(-3, -3, -3), max=(3, 3, 3))
    space = DroneGridSpace(camera_box=box, nx=3, ny=3, nz=3, n_elevation=3, n_azimuth=4)
    sensor = DepthSensor(room, SENSOR, max_range=20.0)
    state = make_state(space, box, radius=2.5, sensor_range=20.0, beam_width=2, horizon=2)
    for elevation, azimuth in [(1, k) for k in range(4)] + [(0, 0), (2, 0)]:
        observe(state, sensor, space.pose((1, 1, 1, elevation, azimuth)))
    checker = view_checker(state)
    assert checker.radius == pytest.approx(2.5 / 4)
    starts, ends = root_translations(state.view())
    assert checker.segments_free(starts, ends).all()
    drone = Robot(room, clearance=0.5)
    assert all(drone.segment_is_free(a, b) for a, b in zip(starts, ends))  # the robot agrees
    plan = state.plan(state.spec.params)
    assert plan.status is not PlanStatus.NO_FREE_MOVE, plan.reason
    assert any(a.endswith(("+", "-")) and not a.startswith(("elev", "azim")) for a in plan.actions), plan.actions


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def set_postfix(self, **kwargs) -> None:
        pass
