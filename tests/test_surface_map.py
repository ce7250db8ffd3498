"""SurfaceMap: a voxel never holds more than its cap, repeats are not stored, adding in pieces gives
the same map as adding at once, and stored points are exactly the given ones."""

from __future__ import annotations

import math

import pytest
import torch

from magician.service.surface_map import SurfaceMap, first_per_cell


def _rows(points: torch.Tensor) -> set[tuple[float, ...]]:
    return {tuple(p) for p in points.tolist()}


def _cloud(n: int = 5000, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand((n, 3), generator=g) * 4.0 - 2.0


def test_voxel_keeps_at_most_its_cap_in_input_order():
    m = SurfaceMap(voxel_size=1.0, max_points_per_voxel=4)
    same_voxel = torch.tensor([[0.1 * i, 0.5, 0.5] for i in range(1, 9)])
    assert m.add(same_voxel) == 4
    assert len(m) == 4 and m.n_voxels == 1
    torch.testing.assert_close(m.points, same_voxel[:4])
    assert m.add(torch.tensor([[0.95, 0.05, 0.05]])) == 0  # full voxel


def test_cap_holds_for_every_voxel_of_a_dense_cloud():
    m = SurfaceMap(voxel_size=0.5, max_points_per_voxel=3)
    m.add(_cloud())
    _, counts = torch.unique(m.voxel_keys(m.points), return_counts=True)
    assert int(counts.max()) == 3
    assert len(m) == int(counts.sum())


def test_repeated_points_are_stored_once():
    m = SurfaceMap(voxel_size=1.0, max_points_per_voxel=4)
    p = torch.tensor([[0.2, 0.2, 0.2], [0.2, 0.2, 0.2], [0.3, 0.3, 0.3]])
    assert m.add(p) == 2  # duplicate inside the batch
    assert m.add(p) == 0  # both already stored
    assert m.add(torch.tensor([[0.3, 0.3, 0.3], [0.4, 0.4, 0.4]])) == 1
    assert len(m) == 3


def test_adding_in_pieces_equals_adding_at_once():
    cloud = torch.cat([_cloud(3000, 1), _cloud(500, 1)[:200]])  # includes repeats
    batch = SurfaceMap(voxel_size=0.5, max_points_per_voxel=4)
    batch.add(cloud)
    assert len(batch) < 3000  # some voxels are full: the cap matters
    pieces = SurfaceMap(voxel_size=0.5, max_points_per_voxel=4)
    added = sum(pieces.add(chunk) for chunk in torch.split(cloud, 317))
    assert added == len(pieces) == len(batch)
    torch.testing.assert_close(pieces.points, batch.points, rtol=0, atol=0)


def test_points_are_stored_exactly_as_given():
    m = SurfaceMap(voxel_size=0.3, max_points_per_voxel=2)
    cloud = _cloud(2000, 2)
    m.add(cloud)
    assert m.points.dtype == torch.float32
    assert _rows(m.points) <= _rows(cloud)


def test_map_is_bounded_by_max_points():
    m = SurfaceMap(voxel_size=0.1, max_points_per_voxel=4, max_points=100)
    assert m.add(_cloud(1000)) == 100
    assert m.add(_cloud(1000, 5)) == 0 and len(m) == 100


def test_same_input_gives_the_same_map():
    a, b = SurfaceMap(0.2), SurfaceMap(0.2)
    a.add(_cloud(3000, 3))
    b.add(_cloud(3000, 3))
    torch.testing.assert_close(a.points, b.points, rtol=0, atol=0)


def test_clear_empties_the_map_and_negative_coordinates_work():
    m = SurfaceMap(voxel_size=1.0, origin=(-5.0, -5.0, -5.0))
    assert m.add(torch.tensor([[-4.5, -4.5, -4.5], [4.5, 4.5, 4.5]])) == 2
    assert m.n_voxels == 2
    m.clear()
    assert len(m) == 0 and m.points.shape == (0, 3)
    assert m.add(torch.empty((0, 3))) == 0


def test_bad_points_are_refused_and_change_nothing():
    m = SurfaceMap(voxel_size=0.01)
    m.add(torch.tensor([[0.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="shape"):
        m.add(torch.zeros((4, 2)))
    with pytest.raises(ValueError, match="finite"):
        m.add(torch.tensor([[float("nan"), 0.0, 0.0]]))
    with pytest.raises(ValueError, match="voxels"):
        m.add(torch.tensor([[1e5, 0.0, 0.0]]))  # beyond the 2**20-voxel key range
    assert len(m) == 1


def test_first_per_cell_keeps_the_first_point_of_each_cell_in_input_order():
    points = torch.rand(5_000, 3, generator=torch.Generator().manual_seed(0)) * torch.tensor([4.0, 3.0, 2.0]) - 1.0
    cell = 0.25
    corner = points.min(0).values
    seen, expected = set(), []
    for i, p in enumerate(points.tolist()):
        key = tuple(int(math.floor((p[k] - float(corner[k])) / cell)) for k in range(3))
        if key not in seen:
            seen.add(key)
            expected.append(i)
    thinned = first_per_cell(points, cell)
    assert 100 < len(expected) < len(points)
    assert torch.equal(thinned, points[expected])


def test_thinned_map_kept_up_to_date_equals_the_first_point_per_cell_in_map_order():
    generator = torch.Generator().manual_seed(1)
    voxel, cell = 0.1, 0.35
    incremental = SurfaceMap(voxel, 4, origin=(-1.0, -1.0, -1.0))
    incremental.thinned(cell)  # asked for before any point: then kept up to date by every add
    for _ in range(6):  # batches that overlap earlier cells, some with points of earlier voxels
        incremental.add(torch.rand(800, 3, generator=generator) * 3.0 - 1.0)
        got = incremental.thinned(cell)
        corner = incremental.origin
        seen, expected = {}, []
        for p in incremental.points.tolist():  # map order
            key = tuple(int(math.floor((p[k] - float(corner[k])) / cell)) for k in range(3))
            if key not in seen:
                seen[key] = p
        expected = torch.tensor([seen[k] for k in sorted(seen)], dtype=torch.float32)
        assert torch.equal(got, expected)
    fresh = SurfaceMap(voxel, 4, origin=(-1.0, -1.0, -1.0))
    fresh.add(incremental.points)
    assert torch.equal(fresh.thinned(cell), incremental.thinned(cell))
