"""Geometric occupancy of the proxy points and the Imagined Gaussians built from it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from magician.schemas import Box, Intrinsics, pose_from_angles
from magician.service.gaussians import ImaginedGaussians, build_gaussians
from magician.service.occupancy import GeometricOccupancy, OccupancyModel
from magician.service.proxies import ProxyPoints
from magician.simulator.sensor import DepthSensor

K = Intrinsics.from_vertical_fov(64, 48)
BOUNDS = Box(min=(-4.0, -8.0, -6.0), max=(14.0, 8.0, 6.0))
WALL_X = 9.5
RANGE = 30.0
CAMERA = pose_from_angles((0.0, 0.0, 0.0), 0.0, 0.0)
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def wall_frame_proxies(device: str = "cpu") -> ProxyPoints:
    wall = trimesh.creation.box(extents=(1.0, 40.0, 40.0))
    wall.apply_translation((WALL_X + 0.5, 0.0, 0.0))
    proxies = ProxyPoints.create(BOUNDS, 24_000, 0, device)
    proxies.integrate(DepthSensor(wall, K, max_range=RANGE).render(CAMERA), K, CAMERA, RANGE)
    return proxies


@pytest.fixture(scope="module")
def wall_proxies() -> ProxyPoints:
    return wall_frame_proxies()


def hand_set_proxies() -> ProxyPoints:
    """Eight proxies in a 2 m cube (spacing 1 m) whose state is written by hand."""
    proxies = ProxyPoints.create(Box(min=(0.0, 0.0, 0.0), max=(2.0, 2.0, 2.0)), 8, 0)
    assert len(proxies) == 8 and proxies.spacing == pytest.approx(1.0)
    thickness = 1.5  # default thickness_factor x spacing
    proxies.n_in_frustum[:] = torch.tensor([0, 0, 4, 4, 4, 4, 4, 4], dtype=torch.int32)
    proxies.n_behind[:] = torch.tensor([0, 0, 3, 4, 4, 4, 4, 4], dtype=torch.int32)  # #2: 3/4 < 0.95
    distance = [0.0, math.inf, 0.0, 0.0, thickness, 3 * thickness - 1e-3, 3 * thickness + 1e-3, math.inf]
    proxies.surface_distance[:] = torch.tensor(distance)
    return proxies


def test_geometric_occupancy_of_each_case():
    proxies = hand_set_proxies()
    occupancy = GeometricOccupancy(thickness_factor=1.5, max_occupancy=0.99).predict(proxies)
    assert occupancy.dtype == torch.float32 and occupancy.shape == (8,)
    got = occupancy.tolist()
    assert got[0] == 0.5 and got[1] == 0.5  # never in view: the prior, even on a surface point
    assert got[2] == 0.0  # carved
    assert got[3] == pytest.approx(0.99)  # seen, uncarved, on the surface
    assert got[4] == pytest.approx(0.5 + 0.49 * math.exp(-0.5))  # one thickness away
    assert 0.5 < got[5] < 0.51  # just inside 3 thicknesses: a faint bump
    assert got[6] == 0.5 and got[7] == 0.5  # beyond 3 thicknesses or no surface near: exactly the prior


def test_geometric_occupancy_on_a_wall_frame(wall_proxies):
    occupancy = GeometricOccupancy().predict(wall_proxies).numpy()
    carved = wall_proxies.carved.numpy()
    seen = wall_proxies.n_in_frustum.numpy() > 0
    d = wall_proxies.surface_distance.numpy()
    thickness = 1.5 * wall_proxies.spacing
    assert carved.sum() > 1000 and (~seen).sum() > 1000
    assert (occupancy[carved] == 0.0).all()
    assert (occupancy[~seen] == 0.5).all()
    shell = seen & ~carved & (d <= 3 * thickness)
    assert shell.sum() > 500
    np.testing.assert_allclose(occupancy[shell], 0.5 + 0.49 * np.exp(-0.5 * (d[shell] / thickness) ** 2), rtol=1e-6)
    assert (occupancy[seen & ~carved & (d > 3 * thickness)] == 0.5).all()
    # The matter just behind the observed wall is believed occupied.
    x = wall_proxies.positions[:, 0].numpy()
    assert (occupancy[seen & (x > WALL_X) & (x < WALL_X + 0.5 * thickness)] > 0.9).all()


def test_gaussians_exist_only_where_occupancy_is_above_one_half(wall_proxies):
    occupancy = GeometricOccupancy().predict(wall_proxies)
    occupancy[:10] = 0.5  # exactly the prior: strictly above is required
    gaussians = build_gaussians(wall_proxies, occupancy)
    expected = (occupancy > 0.5).nonzero().squeeze(1)
    assert len(gaussians) == len(expected) > 500
    assert torch.equal(gaussians.proxy_index, expected)
    assert torch.equal(gaussians.means, wall_proxies.positions[expected])
    assert torch.equal(gaussians.opacities, occupancy[expected])
    assert torch.equal(gaussians.novelty, 1.0 - wall_proxies.observed[expected].float())
    assert 0 < int(gaussians.novelty.sum()) < len(gaussians)  # both the observed wall and the unseen matter
    assert gaussians.scale == pytest.approx(0.5 * wall_proxies.spacing)


def test_gaussians_scale_follows_the_scale_factor_and_bad_occupancy_is_rejected(wall_proxies):
    occupancy = GeometricOccupancy().predict(wall_proxies)
    assert build_gaussians(wall_proxies, occupancy, scale_factor=2.0).scale == pytest.approx(2.0 * wall_proxies.spacing)
    with pytest.raises(ValueError, match="shape"):
        build_gaussians(wall_proxies, occupancy[:-1])


def test_no_gaussians_before_any_frame():
    proxies = ProxyPoints.create(BOUNDS, 2_000, 0)
    occupancy = GeometricOccupancy().predict(proxies)
    assert (occupancy == 0.5).all()
    gaussians = build_gaussians(proxies, occupancy)
    assert len(gaussians) == 0 and gaussians.means.shape == (0, 3)


def test_geometric_occupancy_implements_the_model_interface():
    assert isinstance(GeometricOccupancy(), OccupancyModel)
    with pytest.raises(ValueError):
        GeometricOccupancy(max_occupancy=0.5)
    with pytest.raises(ValueError):
        GeometricOccupancy(thickness_factor=0.0)


@pytest.mark.parametrize("device", DEVICES)
def test_occupancy_and_gaussians_stay_on_the_proxies_device(device):
    proxies = wall_frame_proxies(device)
    occupancy = GeometricOccupancy().predict(proxies)
    gaussians = build_gaussians(proxies, occupancy)
    assert isinstance(gaussians, ImaginedGaussians) and len(gaussians) > 0
    for tensor in (occupancy, gaussians.means, gaussians.opacities, gaussians.novelty, gaussians.proxy_index):
        assert tensor.device.type == torch.device(device).type
