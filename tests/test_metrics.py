"""Coverage tracking, AUC and final coverage on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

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
