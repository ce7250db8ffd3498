"""Episode metrics: the coverage curve, AUC and final coverage (DESIGN §8), and the motion metrics
users expect beside them (path length, coverage against distance, rotations in place, steps to 90 %,
escapes, plan time per step).

Coverage at step t is the fraction of ground-truth points that lie within ``epsilon`` metres of a
point observed up to step t. A step's curve value counts everything observed up to and including it.

The motion metrics are pure functions of an episode's record (``EpisodeResult`` or a bench row):
``poses`` (T + 1 camera-to-world matrices, step 0 the start), ``actions`` (T labels: the action,
``refused:<action>`` or ``hold:<status>``), ``coverage`` (T + 1 values), ``plan_statuses`` and
``plan_times_s`` (one per plan). Old records can therefore be scored again without re-running them.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
from scipy.spatial import cKDTree

from magician.schemas import PlanStatus


class CoverageTracker:
    """Incremental coverage of a fixed ground-truth point set.

    Each :meth:`update` looks only at the new points, and only at the ground-truth points that are
    still uncovered, so the cost of a step does not grow with the number of past frames.

    A ground-truth point is covered when its distance to an observed point is **<= epsilon**
    (inclusive: a point exactly ``epsilon`` away counts).

    Args:
        gt_points: [M, 3] ground-truth surface points, metres.
        epsilon: coverage radius, metres (> 0).
    """

    def __init__(self, gt_points: np.ndarray, epsilon: float):
        gt = np.asarray(gt_points, dtype=np.float64).reshape(-1, 3)
        if len(gt) == 0:
            raise ValueError("coverage needs at least one ground-truth point")
        if not epsilon > 0:
            raise ValueError(f"epsilon must be positive, got {epsilon}")
        self.gt_points = gt
        self.epsilon = float(epsilon)
        self._covered = np.zeros(len(gt), dtype=bool)

    def update(self, points: np.ndarray) -> float:
        """Mark the ground-truth points within ``epsilon`` of any of ``points`` [K, 3]; return coverage."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        todo = np.flatnonzero(~self._covered)
        if len(pts) and len(todo):
            # Only uncovered points within epsilon of the frame's bounding box can be reached (exact).
            near = np.all((self.gt_points[todo] >= pts.min(0) - self.epsilon)
                          & (self.gt_points[todo] <= pts.max(0) + self.epsilon), axis=1)
            todo = todo[near]
        if len(pts) and len(todo):
            tree = cKDTree(pts, leafsize=32, balanced_tree=False, compact_nodes=False)  # build 3x faster on ~100k frame points, same answers
            # cKDTree's bound is strict (distance < r); nudging r up by one ulp makes the test <= epsilon.
            bound = np.nextafter(self.epsilon, np.inf)
            dist, _ = tree.query(self.gt_points[todo], k=1, distance_upper_bound=bound, workers=-1)
            self._covered[todo[dist <= self.epsilon]] = True
        return self.coverage

    @property
    def coverage(self) -> float:
        """Covered fraction of the ground truth, in [0, 1]."""
        return float(self._covered.mean())

    @property
    def covered(self) -> np.ndarray:
        """[M] bool mask of covered ground-truth points (a copy)."""
        return self._covered.copy()


def auc(curve: Sequence[float]) -> float:
    """Area under a coverage curve over steps 0..T, divided by T (trapezoid rule, unit steps).

    ``curve`` holds T + 1 values (step 0 is the start pose's frame). With a single value (T = 0)
    there is no interval to integrate: the AUC is that value, the limit of a constant curve.
    """
    values = np.asarray(curve, dtype=np.float64).reshape(-1)
    if len(values) == 0:
        raise ValueError("a coverage curve needs at least one value")
    if len(values) == 1:
        return float(values[0])
    return float(np.trapezoid(values) / (len(values) - 1))


def final_coverage(curve: Sequence[float]) -> float:
    """Coverage at the last step T of the curve."""
    values = np.asarray(curve, dtype=np.float64).reshape(-1)
    if len(values) == 0:
        raise ValueError("a coverage curve needs at least one value")
    return float(values[-1])


# ---------------------------------------------------------------- motion metrics

TRANSLATION_TOL_M = 1e-6
"""A step whose camera centre moved at most this far did not translate (float noise of the poses)."""
ROTATION_TOL_RAD = 1e-6
"""A step whose camera turned by at most this angle did not rotate."""
ESCAPE_STATUS = PlanStatus.ESCAPE.value
"""The plan status of a plan that leads the robot out of a dead end (counted, not judged)."""

MOVE, ROTATE, REFUSED, HOLD, STILL = "move", "rotate", "refused", "hold", "still"
"""What a step did (:func:`step_kinds`)."""


def _poses(poses) -> np.ndarray:
    T = np.asarray(poses, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
        raise ValueError(f"poses must be [T + 1, 4, 4] with T >= 0, got shape {T.shape}")
    return T


def step_lengths(poses) -> np.ndarray:
    """[T] metres the camera centre moved in each step (straight line: every move of both action
    spaces is one straight segment, and a refused move or a hold moves nothing)."""
    T = _poses(poses)
    return np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)


def path_length(poses) -> float:
    """Metres the camera centre travelled over the episode (sum of :func:`step_lengths`)."""
    return float(step_lengths(poses).sum())


def step_rotations(poses) -> np.ndarray:
    """[T] angle in radians by which the camera turned in each step.

    From the chord: the Frobenius norm of R_b - R_a is 2 sqrt(2) sin(angle / 2), which stays
    accurate for tiny angles (the arccos of the trace loses half the digits there)."""
    R = _poses(poses)[:, :3, :3]
    chord = np.linalg.norm(np.diff(R, axis=0), axis=(1, 2)) / (2.0 * np.sqrt(2.0))
    return 2.0 * np.arcsin(np.clip(chord, 0.0, 1.0))


def step_kinds(poses, actions: Sequence[str]) -> list[str]:
    """Per step, what it did: ``move`` (the camera centre moved), ``rotate`` (turned in place:
    no translation beyond :data:`TRANSLATION_TOL_M` but a turn beyond :data:`ROTATION_TOL_RAD`),
    ``refused`` (the robot refused the move), ``hold`` (the plan had no move) or ``still``
    (executed, yet the pose did not change).

    The labels decide refusals and holds, the poses the rest: a refused turn is a refusal, not a
    rotation, whatever the poses say.

    Raises:
        ValueError: ``actions`` does not hold one label per step of ``poses``.
    """
    lengths, angles = step_lengths(poses), step_rotations(poses)
    if len(actions) != len(lengths):
        raise ValueError(f"{len(actions)} actions for {len(lengths)} steps")
    kinds = []
    for action, length, angle in zip(actions, lengths, angles):
        if action.startswith("hold:"):
            kinds.append(HOLD)
        elif action.startswith("refused:"):
            kinds.append(REFUSED)
        elif length > TRANSLATION_TOL_M:
            kinds.append(MOVE)
        elif angle > ROTATION_TOL_RAD:
            kinds.append(ROTATE)
        else:
            kinds.append(STILL)
    return kinds


def rotation_fraction(poses, actions: Sequence[str]) -> float:
    """Fraction of the T steps spent rotating in place (0 for an episode of no steps)."""
    kinds = step_kinds(poses, actions)
    return kinds.count(ROTATE) / len(kinds) if kinds else 0.0


def idle_rotation_fraction(poses, actions: Sequence[str], coverage: Sequence[float], min_gain: float = 0.0) -> float:
    """Fraction of the T steps spent rotating in place *without gaining coverage*: rotations after
    which the coverage rose by no more than ``min_gain`` (0: not a single ground-truth point more).

    This is the number the acceptance check bounds (no run over 30 %): turning on the spot to
    look around is fine while it finds surface, and a planner stuck turning is what it catches."""
    kinds = step_kinds(poses, actions)
    values = np.asarray(coverage, dtype=np.float64).reshape(-1)
    if len(values) != len(kinds) + 1:
        raise ValueError(f"{len(values)} coverage values for {len(kinds)} steps (want T + 1)")
    gains = np.diff(values)
    idle = sum(1 for kind, gain in zip(kinds, gains) if kind == ROTATE and gain <= min_gain)
    return idle / len(kinds) if kinds else 0.0


def steps_to_fraction(coverage: Sequence[float], fraction: float = 0.9) -> int:
    """The first step t at which the coverage reached ``fraction`` of the episode's final coverage.

    Relative to the run's own final value, so it says how early a run got most of what it got
    (a run with final coverage 0 reaches it at step 0)."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    values = np.asarray(coverage, dtype=np.float64).reshape(-1)
    if len(values) == 0:
        raise ValueError("a coverage curve needs at least one value")
    # A hair below the target: 0.9 * final may land one ulp above a value that equals it exactly.
    target = fraction * values[-1] - 1e-12
    return int(np.argmax(values >= target))


def coverage_vs_distance(poses, coverage: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """The curve (cumulative metres travelled [T + 1], coverage [T + 1]) of an episode.

    A rotation in place adds a point at the same distance (a vertical jump in the curve)."""
    values = np.asarray(coverage, dtype=np.float64).reshape(-1)
    lengths = step_lengths(poses)
    if len(values) != len(lengths) + 1:
        raise ValueError(f"{len(values)} coverage values for {len(lengths)} steps (want T + 1)")
    return np.concatenate([[0.0], np.cumsum(lengths)]), values


def distance_budget(steps: int, max_move_length: float) -> float:
    """The reference distance of :func:`coverage_distance_auc`: ``steps`` x the action space's
    longest move, the farthest any run of that step budget can travel in that scene."""
    return float(steps) * float(max_move_length)


def coverage_distance_auc(poses, coverage: Sequence[float], budget_m: float) -> float:
    """Area under coverage as a function of metres travelled, over [0, ``budget_m``], divided by
    ``budget_m``: the mean, over distances d up to the budget, of the coverage the run had when it
    had travelled d metres.

    The curve is :func:`coverage_vs_distance` joined by straight lines (the trapezoid rule, as
    :func:`auc` uses over steps); a rotation in place has zero width and adds no area by itself,
    it lifts the coverage that the next metres are scored at. After the run's last step the
    coverage stays at its final value up to the budget (a run that travels less keeps what it
    saw); a path longer than the budget is cut at the budget. With :func:`distance_budget` the
    number lies in [0, 1] and compares strategies on one scene and scenes with one another (the
    distance axis is in units of the scene's own longest move).

    Raises:
        ValueError: ``budget_m`` is not positive.
    """
    if not budget_m > 0:
        raise ValueError(f"the distance budget must be positive, got {budget_m}")
    distance, values = coverage_vs_distance(poses, coverage)
    inside = distance <= budget_m
    d, c = distance[inside], values[inside]
    c_end = float(values[-1])
    if distance[-1] > budget_m:  # cut the path at the budget, inside the step that crosses it
        k = int(np.argmax(~inside))
        share = (budget_m - distance[k - 1]) / (distance[k] - distance[k - 1])
        c_end = float(values[k - 1] + share * (values[k] - values[k - 1]))
    d, c = np.append(d, budget_m), np.append(c, c_end)
    return float(np.trapezoid(c, d) / budget_m)


def episode_metrics(poses, actions: Sequence[str], coverage: Sequence[float], plan_statuses: Sequence[str],
                    plan_times_s: Sequence[float], max_move_length: Optional[float] = None) -> dict:
    """The motion metrics of one episode as the fields of a bench row (see the functions above).

    Args:
        poses, actions, coverage, plan_statuses, plan_times_s: the episode's record.
        max_move_length: the action space's longest move, metres; without it the coverage-vs-distance
            AUC is ``None`` (its reference distance is unknown).

    Returns:
        ``path_length_m``, ``coverage_distance_auc``, ``max_move_length_m``, ``rotation_fraction``,
        ``idle_rotation_fraction``, ``steps_to_90``, ``escapes`` (plans with status
        :data:`ESCAPE_STATUS`), ``plan_s_per_step`` (all plan time over the T steps; a plan whose
        moves serve several steps is shared among them).
    """
    steps = len(actions)
    budget = distance_budget(steps, max_move_length) if max_move_length else 0.0
    return {
        "path_length_m": path_length(poses),
        "coverage_distance_auc": coverage_distance_auc(poses, coverage, budget) if budget > 0 else None,
        "max_move_length_m": None if max_move_length is None else float(max_move_length),
        "rotation_fraction": rotation_fraction(poses, actions),
        "idle_rotation_fraction": idle_rotation_fraction(poses, actions, coverage),
        "steps_to_90": steps_to_fraction(coverage, 0.9),
        "escapes": sum(1 for status in plan_statuses if status == ESCAPE_STATUS),
        "plan_s_per_step": float(np.sum(plan_times_s)) / steps if steps else 0.0,
    }
