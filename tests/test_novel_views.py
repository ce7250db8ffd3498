"""Novel-view selection (supplementary B.1) on a toy scene, and the score it gives a reconstruction."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from magician.schemas import Intrinsics, pose_from_angles
from magician.simulator.novel_views import points_seen, random_poses, select_novel_views
from magician.simulator.robot import Robot
from magician.simulator.sensor import DepthSensor

CAMERA = Intrinsics.from_vertical_fov(64, 48, 60.0)


@pytest.fixture(scope="module")
def toy():
    """Three boxes on a slab: each face is seen from some places only."""
    parts = [trimesh.creation.box(extents=(20, 20, 0.5)).apply_translation((0, 0, -0.25))]
    for x, y, h in ((-4, 0, 3.0), (4, 2, 5.0), (0, -5, 2.0)):
        parts.append(trimesh.creation.box(extents=(2, 2, h)).apply_translation((x, y, h / 2)))
    mesh = trimesh.util.concatenate(parts)
    gt, _ = trimesh.sample.sample_surface_even(mesh, 3000, seed=0)
    gt = gt[gt[:, 2] > -0.01]  # the slab's top and the boxes (the slab's underside is never visible)
    sensor = DepthSensor(mesh, CAMERA, max_range=60.0)
    return mesh, gt, sensor, Robot(mesh, clearance=0.3)


def test_a_point_behind_a_wall_is_not_seen(toy):
    _, _, sensor, _ = toy
    pose = pose_from_angles([-9.0, 0.0, 1.0], 0.0, 0.0)  # looks along +X
    front = np.array([[-5.0, 0.0, 1.0]])  # the near face of the box at x = -4
    behind = np.array([[-3.0, 0.0, 1.0]])  # its far face
    assert points_seen(sensor, pose, front, CAMERA, 0.1)[0]
    assert not points_seen(sensor, pose, behind, CAMERA, 0.1)[0]


def test_greedy_views_jointly_see_more_than_random_views(toy):
    _, gt, sensor, robot = toy
    lo, hi = (-9, -9, 0.5), (9, 9, 8)
    views = select_novel_views(sensor, robot, gt, lo, hi, tolerance=0.15, seed=0, n_views=5, candidates=20,
                               intrinsics=CAMERA)
    assert views.poses.shape == (5, 4, 4) and views.seen.shape == (5, len(gt))
    assert np.allclose(views.poses[:, :3, :3] @ views.poses[:, :3, :3].transpose(0, 2, 1), np.eye(3), atol=1e-9)
    rng = np.random.default_rng(1)
    for _ in range(3):  # random 5-view sets, same sampler
        poses = random_poses(robot, lo, hi, 5, rng)
        random_union = np.any([points_seen(sensor, p, gt, CAMERA, 0.15) for p in poses], axis=0)
        assert views.visible.sum() > random_union.sum()
    gains = [int((views.seen[k] & ~views.seen[:k].any(axis=0)).sum()) for k in range(5)]
    assert gains[0] > 0 and all(g >= 0 for g in gains)


def test_selection_is_reproducible_and_scores_a_reconstruction(toy):
    _, gt, sensor, robot = toy
    kw = dict(tolerance=0.15, n_views=3, candidates=10, intrinsics=CAMERA)
    a = select_novel_views(sensor, robot, gt, (-9, -9, 0.5), (9, 9, 8), seed=3, **kw)
    b = select_novel_views(sensor, robot, gt, (-9, -9, 0.5), (9, 9, 8), seed=3, **kw)
    assert np.array_equal(a.poses, b.poses) and np.array_equal(a.seen, b.seen)
    visible = np.flatnonzero(a.visible)
    covered = np.zeros(len(gt), dtype=bool)
    assert a.coverage_of(covered) == 0.0
    covered[visible[: len(visible) // 4]] = True
    covered[~a.visible] = True  # covering what no novel view sees does not count
    assert a.coverage_of(covered) == pytest.approx((len(visible) // 4) / len(visible))
