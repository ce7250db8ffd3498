"""Beam search on synthetic gain tables: one Gaussian per pose, its contribution is the pose's gain."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from magician.schemas import Box, DroneGridSpace, PlanarSpace, RobotSpace, pose_from_angles
from magician.service.collision import CollisionChecker, Refusal
from magician.service.gain import ViewEffect
from magician.service.search import beam_search

# A corridor of 7 positions along x, one orientation: moves are x+ and x- only.
LINE = DroneGridSpace(camera_box=Box(min=(0, 0, 0), max=(7, 1, 1)), nx=7, ny=1, nz=1, n_elevation=1, n_azimuth=1)


def table_evaluator(space, gains: dict, counter: list):
    """ViewEffect of each pose: Gaussian #ix contributes gains[ix] and is seen by that view."""

    def evaluate(poses: np.ndarray) -> list[ViewEffect]:
        counter.append(len(poses))
        out = []
        for pose in poses:
            ix = space.snap(pose)[0]
            g = torch.tensor([ix])
            out.append(ViewEffect(g, torch.tensor([float(gains.get(ix, 0.0))]), g))
        return out

    return evaluate


def novelty() -> torch.Tensor:
    return torch.ones(LINE.nx)


def test_beam_finds_the_two_step_plan_that_greedy_misses():
    # From x=3: left pays 5 then 0; right pays 4 then 10. Greedy takes left (5 < 14).
    gains = {2: 5.0, 1: 0.0, 4: 4.0, 5: 10.0}
    root = (3, 0, 0, 0, 0)
    greedy = beam_search(LINE, root, novelty(), table_evaluator(LINE, gains, []), None, beam_width=1, horizon=2)
    beam = beam_search(LINE, root, novelty(), table_evaluator(LINE, gains, []), None, beam_width=2, horizon=2)
    assert greedy.best.actions[0] == "x-" and greedy.best.total == pytest.approx(5.0)
    assert beam.best.actions == ["x+", "x+"] and beam.best.total == pytest.approx(14.0)
    assert beam.best.gains == pytest.approx([4.0, 10.0])


def test_poses_the_robot_has_been_at_are_avoided_while_another_move_is_free():
    gains = {2: 5.0, 4: 1.0}
    visited = frozenset({LINE.state_key((2, 0, 0, 0, 0))})
    result = beam_search(LINE, (3, 0, 0, 0, 0), novelty(), table_evaluator(LINE, gains, []), None, 2, 1, visited)
    assert result.best.actions == ["x+"]  # x- pays more but the robot was there
    wall = CollisionChecker(np.array([[4.5, 0.5, 0.5]]), radius=0.3)  # x+ blocked: the visited pose is all there is
    result = beam_search(LINE, (3, 0, 0, 0, 0), novelty(), table_evaluator(LINE, gains, []), wall, 2, 1, visited)
    assert result.best.actions == ["x-"]
    assert result.best.gains == [0.0]  # and it shows nothing new there
    # Deeper in the search the rule holds per beam, for real visits only: x+ x- back to x=3 is allowed.
    result = beam_search(LINE, (3, 0, 0, 0, 0), novelty(), table_evaluator(LINE, {4: 1.0}, []), None, 1, 2,
                         frozenset({LINE.state_key((5, 0, 0, 0, 0))}))
    assert result.best.actions == ["x+", "x-"]


def test_a_pose_seen_before_gains_nothing_even_where_its_gaussians_stay_novel():
    # Gaussians seen only through others (transmittance <= 0.5) are never marked seen, so without
    # the rule x+ x- x+ would count x=4's 6 twice (12); with it, nothing beats 6 (x=1 pays 5, 2 steps out).
    def evaluate(poses: np.ndarray) -> list[ViewEffect]:
        out = []
        for pose in poses:
            ix = LINE.snap(pose)[0]
            value = {4: 6.0, 1: 5.0}.get(ix, 0.0)
            out.append(ViewEffect(torch.tensor([ix]), torch.tensor([value]), torch.zeros(0, dtype=torch.long)))
        return out

    result = beam_search(LINE, (3, 0, 0, 0, 0), novelty(), evaluate, None, 10, 3)
    assert result.best.actions[0] == "x+" and result.best.total == pytest.approx(6.0)
    assert max(b.total for b in result.beams) == pytest.approx(6.0)
    visited = frozenset({LINE.state_key((4, 0, 0, 0, 0))})  # the robot was at x=4: nothing new there either
    wall = CollisionChecker(np.array([[2.5, 0.5, 0.5]]), radius=0.3)  # x- blocked: x+ is all there is
    result = beam_search(LINE, (3, 0, 0, 0, 0), novelty(), evaluate, wall, 10, 1, visited)
    assert result.best.actions == ["x+"] and result.best.gains == [0.0]


def test_a_discount_takes_a_view_now_over_a_slightly_better_one_later():
    # From x=3: x- sees 10 at once; x+ x+ x+ sees 10.5, but only on the third step.
    gains = {2: 10.0, 6: 10.5}
    plain = beam_search(LINE, (3, 0, 0, 0, 0), novelty(), table_evaluator(LINE, gains, []), None, 10, 3)
    assert plain.best.actions == ["x+", "x+", "x+"] and plain.best.total == pytest.approx(10.5)
    discounted = beam_search(LINE, (3, 0, 0, 0, 0), novelty(), table_evaluator(LINE, gains, []), None, 10, 3,
                             discount=0.5)
    assert discounted.best.actions[0] == "x-" and discounted.best.total == pytest.approx(10.0)
    assert discounted.best.gains[0] == pytest.approx(10.0)  # per-step gains stay undiscounted


def test_a_path_never_scores_the_same_gaussians_twice():
    # Going right then back left revisits x=4: its Gaussian is no longer novel on that path.
    gains = {4: 10.0}
    result = beam_search(LINE, (3, 0, 0, 0, 0), novelty(), table_evaluator(LINE, gains, []), None, beam_width=4, horizon=3)
    for beam in result.beams:
        assert beam.total <= 10.0 + 1e-9
    assert result.best.total == pytest.approx(10.0)


def test_each_distinct_pose_is_rendered_once_per_plan():
    calls: list[int] = []
    result = beam_search(LINE, (3, 0, 0, 0, 0), novelty(), table_evaluator(LINE, {5: 1.0}, calls), None, beam_width=10, horizon=6)
    assert sum(calls) == result.n_poses_rendered
    assert result.n_poses_rendered <= LINE.nx  # only 7 poses exist in the corridor
    assert result.n_candidates > result.n_poses_rendered  # beams shared renders


def test_ties_are_broken_deterministically_by_move_order():
    flat = {i: 1.0 for i in range(LINE.nx)}
    a = beam_search(LINE, (3, 0, 0, 0, 0), novelty(), table_evaluator(LINE, flat, []), None, beam_width=3, horizon=3)
    b = beam_search(LINE, (3, 0, 0, 0, 0), novelty(), table_evaluator(LINE, flat, []), None, beam_width=3, horizon=3)
    assert [x.actions for x in a.beams] == [x.actions for x in b.beams]
    assert a.best.actions[0] == "x+"  # MOVES order: x+ before x-


def test_collisions_prune_moves_and_no_free_move_leaves_an_empty_best():
    gains = {4: 10.0, 2: 1.0}
    wall = np.array([[4.5, 0.5, 0.5]])  # exactly the position of x=4
    checker = CollisionChecker(wall, radius=0.3)
    result = beam_search(LINE, (3, 0, 0, 0, 0), novelty(), table_evaluator(LINE, gains, []), checker, beam_width=2, horizon=1)
    assert result.best.actions == ["x-"] and result.n_rejected == 1
    boxed = CollisionChecker(np.array([[4.5, 0.5, 0.5], [2.5, 0.5, 0.5]]), radius=0.3)
    stuck = beam_search(LINE, (3, 0, 0, 0, 0), novelty(), table_evaluator(LINE, gains, []), boxed, beam_width=2, horizon=3)
    assert stuck.best.actions == [] and stuck.depth_reached == 0


def test_collision_checker_is_exact_between_samples_and_ignores_rotations():
    checker = CollisionChecker(np.array([[5.0, 0.29, 0.0]]), radius=0.3)
    assert not checker.segments_free(np.array([[0.0, 0, 0]]), np.array([[10.0, 0, 0]]))[0]
    far = CollisionChecker(np.array([[5.0, 0.31, 0.0]]), radius=0.3)
    assert far.segments_free(np.array([[0.0, 0, 0]]), np.array([[10.0, 0, 0]]))[0]
    assert checker.segments_free(np.array([[5.0, 0.29, 0.0]]), np.array([[5.0, 0.29, 0.0]]))[0]  # rotation in place


def test_a_refused_move_blocks_itself_and_a_patch_where_the_robot_stopped_not_its_neighbours():
    start, target = np.array([0.0, 0.0, 0.0]), np.array([-2.0, 0.0, 0.0])
    checker = CollisionChecker(np.zeros((0, 3)), radius=0.5, blocked_segments=[(start, target)])
    moves = {  # (start, end) -> free?
        ((0, 0, 0), (-2, 0, 0)): False,  # the refused move
        ((-2, 0, 0), (0, 0, 0)): False,  # and back
        ((0, 0.5, 0), (-2, 0.5, 0)): False,  # through the patch just ahead of the start (nothing said of the stop)
        ((-0.75, -2, 0), (-0.75, 2, 0)): False,  # across it
        ((0, 2, 0), (-2, 2, 0)): True,  # the same move one step to the side: no wall one move wide any more
        ((0, 0, 2), (-2, 0, 2)): True,  # one step up
        ((0, 0, 0), (0, 2, 0)): True,  # sideways from where it was stopped
        ((0, 0, 0), (2, 0, 0)): True,  # away from it
        ((0, 0, 0), (0, 0, -2)): True,
    }
    starts = np.array([a for a, _ in moves], dtype=float)
    ends = np.array([b for _, b in moves], dtype=float)
    assert checker.segments_free(starts, ends).tolist() == list(moves.values())


def test_the_patch_stands_where_the_robot_says_it_was_stopped():
    start, target = np.array([0.0, 0.0, 0.0]), np.array([-4.0, 0.0, 0.0])
    across = (np.array([[-3.25, -2.0, 0.0], [-0.75, -2.0, 0.0], [-2.0, -2.0, 0.0]]),
              np.array([[-3.25, 2.0, 0.0], [-0.75, 2.0, 0.0], [-2.0, 2.0, 0.0]]))  # crossing at 3.25, 0.75, 2 m
    halfway = CollisionChecker(np.zeros((0, 3)), 0.5, [Refusal(start, target, travelled=0.625)])  # stopped 2.5 m on
    assert halfway.segments_free(*across).tolist() == [False, True, True]
    touched = CollisionChecker(np.zeros((0, 3)), 0.5, [Refusal(start, target, contact=np.array([-2.0, 0.0, 0.0]))])
    assert touched.segments_free(*across).tolist() == [True, True, False]
    bare = CollisionChecker(np.zeros((0, 3)), 0.5, [Refusal(start, target, travelled=0.625)], patches=False)
    assert bare.n_patch_points == 0 and bare.segments_free(*across).all()
    assert not bare.segments_free(start[None], target[None])[0]  # the refused segment stays blocked


def test_planar_states_are_keyed_modulo_a_full_turn():
    space = PlanarSpace(area=Box(min=(0, 0, 0), max=(5, 5, 1)), turn_deg=90)
    assert space.state_key((1.0, 2.0, 0.0)) == space.state_key((1.0, 2.0, 2 * np.pi))
    assert space.state_key((1.0, 2.0, 0.0)) != space.state_key((1.0, 2.0, np.pi / 2))


def test_collision_checker_agrees_with_a_brute_force_test_on_random_segments():
    from magician.service.naive_planner import segment_free

    rng = np.random.default_rng(3)
    points = rng.uniform(0.0, 10.0, size=(400, 3))
    checker = CollisionChecker(points, radius=0.6)
    starts = rng.uniform(0.0, 10.0, size=(300, 3))
    ends = starts + rng.normal(0.0, 1.5, size=(300, 3))
    ends[:20] = starts[:20]  # rotations: always free
    got = checker.segments_free(starts, ends)
    expected = np.array([segment_free(points, a, b, 0.6) for a, b in zip(starts, ends)])
    assert np.array_equal(got, expected)
    assert got[:20].all() and 50 < (~got).sum() < 280  # both outcomes are well represented


class Rail(RobotSpace):
    """A third kind of robot, defined here only: a camera on a rail along x, 1 m per move."""

    length: int = 7

    def pose(self, state):
        return pose_from_angles((state + 0.5, 0.5, 0.5), 0.0, 0.0)

    def camera_centre(self, state):
        return np.array([state + 0.5, 0.5, 0.5])

    def neighbours(self, state):
        return [(label, state + d) for label, d in (("ahead", 1), ("back", -1)) if 0 <= state + d < self.length]

    def snap(self, T_wc):
        return int(np.clip(np.floor(T_wc[0, 3]), 0, self.length - 1))

    def state_key(self, state):
        return state

    def position_key(self, state):
        return state

    @property
    def max_move_length(self):
        return 1.0

    @property
    def can_rotate(self):
        return False


def test_a_new_robot_is_one_class_the_search_and_the_frontier_need_nothing_else():
    from magician.service.frontier import frontier_reach

    rail = Rail()
    gains = {2: 5.0, 1: 0.0, 4: 4.0, 5: 10.0}

    def evaluate(poses):
        out = []
        for pose in poses:
            g = torch.tensor([rail.snap(pose)])
            out.append(ViewEffect(g, torch.tensor([float(gains.get(int(g), 0.0))]), g))
        return out

    wall = CollisionChecker(np.array([[6.5, 0.5, 0.5]]), radius=0.3)
    result = beam_search(rail, 3, torch.ones(7), evaluate, wall, beam_width=2, horizon=3)
    assert result.best.actions == ["ahead", "ahead", "back"] and result.best.total == pytest.approx(14.0)
    assert result.n_rejected == 1  # 5 -> 6 ends at the wall
    assert frontier_reach(rail, 40.0) == pytest.approx(3.0)


def test_no_planner_module_asks_which_robot_it_has():
    """Robot-specific behaviour lives in the action-space classes, not in isinstance switches."""
    import ast
    from pathlib import Path

    service = Path(__file__).resolve().parents[1] / "service"
    switches = []
    for path in service.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "isinstance":
                names = {n.id for n in ast.walk(node.args[1]) if isinstance(n, ast.Name)}
                if names & {"DroneGridSpace", "PlanarSpace"}:
                    switches.append(f"{path.name}:{node.lineno}")
    assert not switches, switches
