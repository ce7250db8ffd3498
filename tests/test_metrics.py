"""Coverage tracking, AUC and final coverage, and the motion metrics (path length, rotation in place,
steps to 90 %, coverage against distance), on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from magician.simulator import metrics
from magician.simulator.metrics import CoverageTracker, auc, final_coverage

# Four ground-truth points 10 m apart on the x axis; epsilon 1 m keeps them independent.
GT = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [20.0, 0.0, 0.0], [30.0, 0.0, 0.0]])


def toy_curve() -> list[float]:
    """Step 0 sees nothing, then one point, then two more, then only an already covered one."""
    tracker = CoverageTracker(GT, epsilon=1.0)
    curve = [tracker.coverage]
    curve.append(tracker.update([[0.2, 0.3, 0.0]]))
    curve.append(tracker.update([[10.0, 0.5, 0.0], [19.5, 0.0, 0.1], [50.0, 0.0, 0.0]]))
    curve.append(tracker.update([[0.0, 0.0, 0.4]]))
    return curve


def test_coverage_curve_of_the_toy_case():
    assert toy_curve() == pytest.approx([0.0, 0.25, 0.75, 0.75])


def test_auc_of_the_toy_case_is_the_trapezoid_divided_by_steps():
    # (0 + .25)/2 + (.25 + .75)/2 + (.75 + .75)/2 = 1.375 over T = 3 steps
    assert auc(toy_curve()) == pytest.approx(1.375 / 3)


def test_final_coverage_is_the_last_value():
    assert final_coverage(toy_curve()) == pytest.approx(0.75)


def test_auc_of_a_single_value_is_that_value():
    assert auc([0.4]) == pytest.approx(0.4)


def test_auc_of_a_linear_ramp_is_one_half():
    assert auc(np.linspace(0.0, 1.0, 101)) == pytest.approx(0.5)


def test_empty_curve_is_an_error():
    with pytest.raises(ValueError):
        auc([])
    with pytest.raises(ValueError):
        final_coverage([])


def test_a_point_exactly_epsilon_away_covers():
    tracker = CoverageTracker([[0.0, 0.0, 0.0]], epsilon=0.5)
    assert tracker.update([[0.5, 0.0, 0.0]]) == 1.0


def test_a_point_just_beyond_epsilon_does_not_cover():
    tracker = CoverageTracker([[0.0, 0.0, 0.0]], epsilon=0.5)
    assert tracker.update([[np.nextafter(0.5, 1.0), 0.0, 0.0]]) == 0.0


def test_incremental_updates_equal_one_batch_update():
    rng = np.random.default_rng(3)
    gt = rng.uniform(0, 10, size=(2000, 3))
    frames = [rng.uniform(0, 10, size=(300, 3)) for _ in range(6)]
    incremental = CoverageTracker(gt, epsilon=0.4)
    for frame in frames:
        incremental.update(frame)
    batch = CoverageTracker(gt, epsilon=0.4)
    batch.update(np.concatenate(frames))
    assert 0.0 < batch.coverage < 1.0
    np.testing.assert_array_equal(incremental.covered, batch.covered)


def test_covered_mask_marks_the_covered_points():
    tracker = CoverageTracker(GT, epsilon=1.0)
    tracker.update([[30.0, 0.9, 0.0]])
    np.testing.assert_array_equal(tracker.covered, [False, False, False, True])


def test_an_empty_frame_changes_nothing():
    tracker = CoverageTracker(GT, epsilon=1.0)
    tracker.update([[0.0, 0.0, 0.0]])
    assert tracker.update(np.zeros((0, 3))) == 0.25


def test_non_finite_points_are_ignored():
    tracker = CoverageTracker(GT, epsilon=1.0)
    assert tracker.update([[np.nan, 0.0, 0.0], [np.inf, 0.0, 0.0]]) == 0.0


# ---------------------------------------------------------------- motion metrics


def pose(x: float, y: float, yaw_deg: float = 0.0) -> np.ndarray:
    """A camera-to-world pose at (x, y, 1) turned ``yaw_deg`` about +z."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [x, y, 1.0]
    return T


# Six steps: forward 1 m, a turn that gains coverage, a refusal, a hold, a turn that gains nothing,
# then 2 m to the side (the step budget's longest move is 2 m).
TOY_POSES = [pose(0, 0), pose(1, 0), pose(1, 0, 90), pose(1, 0, 90), pose(1, 0, 90), pose(1, 0, 180), pose(1, 2, 180)]
TOY_ACTIONS = ["forward", "turn_left", "refused:forward", "hold:no_free_move", "turn_left", "y+"]
TOY_COVERAGE = [0.1, 0.3, 0.5, 0.5, 0.5, 0.5, 0.8]


def test_step_kinds_tell_moves_rotations_refusals_and_holds_apart():
    assert metrics.step_kinds(TOY_POSES, TOY_ACTIONS) == ["move", "rotate", "refused", "hold", "rotate", "move"]


def test_a_refused_turn_is_a_refusal_even_if_the_pose_turned():
    assert metrics.step_kinds([pose(0, 0), pose(0, 0, 30)], ["refused:turn_left"]) == ["refused"]


def test_path_length_sums_the_straight_moves():
    np.testing.assert_allclose(metrics.step_lengths(TOY_POSES), [1, 0, 0, 0, 0, 2], atol=1e-12)
    assert metrics.path_length(TOY_POSES) == pytest.approx(3.0)
    assert metrics.path_length([pose(0, 0), pose(3, 4)]) == pytest.approx(5.0)  # one diagonal move


def test_step_rotations_are_the_turn_angles():
    np.testing.assert_allclose(metrics.step_rotations(TOY_POSES), np.radians([0, 90, 0, 0, 90, 0]), atol=1e-12)
    assert metrics.step_rotations([pose(0, 0), pose(0, 0, 180)])[0] == pytest.approx(np.pi)
    assert metrics.step_rotations([pose(0, 0), pose(0, 0, 1e-3)])[0] == pytest.approx(np.radians(1e-3), rel=1e-6)


def test_float_jitter_is_neither_a_move_nor_a_rotation():
    jitter = pose(1e-9, 0, 1e-9)
    assert metrics.step_kinds([pose(0, 0), jitter], ["forward"]) == ["still"]
    assert metrics.step_kinds([pose(0, 0), pose(1e-9, 0, 30)], ["turn_left"]) == ["rotate"]


def test_rotation_fractions_count_over_all_steps():
    assert metrics.rotation_fraction(TOY_POSES, TOY_ACTIONS) == pytest.approx(2 / 6)
    # the first turn gained 0.2; the second gained nothing
    assert metrics.idle_rotation_fraction(TOY_POSES, TOY_ACTIONS, TOY_COVERAGE) == pytest.approx(1 / 6)
    # with a minimum gain above 0.2 the first turn counts as idle too
    assert metrics.idle_rotation_fraction(TOY_POSES, TOY_ACTIONS, TOY_COVERAGE, min_gain=0.25) == pytest.approx(2 / 6)
    assert metrics.rotation_fraction([pose(0, 0)], []) == 0.0


def test_steps_to_a_fraction_of_the_final_coverage():
    assert metrics.steps_to_fraction(TOY_COVERAGE, 0.9) == 6  # 0.72 is first reached at the last step
    assert metrics.steps_to_fraction(TOY_COVERAGE, 0.5) == 2  # 0.4: step 2 has 0.5
    assert metrics.steps_to_fraction([0.0, 0.44, 0.5], 0.9) == 2
    assert metrics.steps_to_fraction([0.0, 0.9, 1.0], 0.9) == 1  # reaching exactly 90 % counts
    assert metrics.steps_to_fraction([0.0, 0.18, 0.2], 0.9) == 1  # also where 0.9 * 0.2 rounds one ulp above 0.18
    assert metrics.steps_to_fraction([0.0, 0.0], 0.9) == 0  # nothing to reach


def test_coverage_vs_distance_is_the_cumulative_path():
    distance, coverage = metrics.coverage_vs_distance(TOY_POSES, TOY_COVERAGE)
    np.testing.assert_allclose(distance, [0, 1, 1, 1, 1, 1, 3], atol=1e-12)
    np.testing.assert_allclose(coverage, TOY_COVERAGE)


def test_coverage_distance_auc_of_the_toy_case():
    # budget 6 steps x 2 m = 12 m: (0.1 + 0.3) / 2 * 1 + (0.5 + 0.8) / 2 * 2 + 0.8 * (12 - 3) = 8.7
    assert metrics.distance_budget(6, 2.0) == 12.0
    assert metrics.coverage_distance_auc(TOY_POSES, TOY_COVERAGE, 12.0) == pytest.approx(8.7 / 12)


def test_a_path_longer_than_the_budget_is_cut_at_the_budget():
    # at 2 m the last move is half done: coverage 0.5 + 0.5 * 0.3 = 0.65; 0.2 + (0.5 + 0.65) / 2 = 0.775
    assert metrics.coverage_distance_auc(TOY_POSES, TOY_COVERAGE, 2.0) == pytest.approx(0.775 / 2)
    # cut exactly at the end of the turns (1 m): the turns' coverage is not the one scored
    assert metrics.coverage_distance_auc(TOY_POSES, TOY_COVERAGE, 1.0) == pytest.approx(0.2)


def test_full_length_moves_give_the_step_auc():
    poses = [pose(2.0 * t, 0) for t in range(5)]
    curve = [0.0, 0.4, 0.5, 0.9, 1.0]
    assert metrics.coverage_distance_auc(poses, curve, metrics.distance_budget(4, 2.0)) == pytest.approx(auc(curve))


def test_a_run_that_never_moves_scores_its_final_coverage():
    poses = [pose(0, 0, 30 * t) for t in range(4)]
    assert metrics.coverage_distance_auc(poses, [0.1, 0.2, 0.3, 0.35], 6.0) == pytest.approx(0.35)


def test_motion_metrics_reject_mismatched_records():
    with pytest.raises(ValueError):
        metrics.step_kinds(TOY_POSES, TOY_ACTIONS[:-1])
    with pytest.raises(ValueError):
        metrics.idle_rotation_fraction(TOY_POSES, TOY_ACTIONS, TOY_COVERAGE[:-1])
    with pytest.raises(ValueError):
        metrics.coverage_distance_auc(TOY_POSES, TOY_COVERAGE, 0.0)
    with pytest.raises(ValueError):
        metrics.steps_to_fraction(TOY_COVERAGE, 0.0)
    with pytest.raises(ValueError):
        metrics.path_length(np.eye(4))


def test_episode_metrics_gathers_the_row_fields():
    statuses = ["ok", "escape", "no_free_move", "ok", "escape", "ok"]
    got = metrics.episode_metrics(TOY_POSES, TOY_ACTIONS, TOY_COVERAGE, statuses, [0.1, 0.2, 0.3], max_move_length=2.0)
    assert got == pytest.approx({
        "path_length_m": 3.0, "coverage_distance_auc": 8.7 / 12, "max_move_length_m": 2.0,
        "rotation_fraction": 2 / 6, "idle_rotation_fraction": 1 / 6, "steps_to_90": 6, "escapes": 2,
        "plan_s_per_step": 0.1})
    unknown = metrics.episode_metrics(TOY_POSES, TOY_ACTIONS, TOY_COVERAGE, statuses, [0.1], max_move_length=None)
    assert unknown["coverage_distance_auc"] is None and unknown["max_move_length_m"] is None
