"""Proxy points: the jittered lattice and the per-point state each depth frame updates.

The scenes are boxes ray cast by the simulator's Embree sensor; expectations are recomputed here in
float64 numpy from the proxies' positions, away from decision boundaries (pixel borders, the
carving tolerance, the range) where float32 rounding could flip a test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from magician.schemas import Box, Intrinsics, depth_to_points, pose_from_angles
from magician.service.proxies import ProxyConfig, ProxyPoints, view_direction_bins
from magician.simulator.sensor import DepthSensor

K = Intrinsics.from_vertical_fov(64, 48)
BOUNDS = Box(min=(-4.0, -8.0, -6.0), max=(14.0, 8.0, 6.0))
WALL_X = 9.5  # front face of the wall the level camera at the origin looks at along +X
RANGE = 30.0
CAMERA = pose_from_angles((0.0, 0.0, 0.0), 0.0, 0.0)

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def wall_mesh() -> trimesh.Trimesh:
    wall = trimesh.creation.box(extents=(1.0, 40.0, 40.0))
    wall.apply_translation((WALL_X + 0.5, 0.0, 0.0))
    return wall


def make_proxies(count: int = 24_000, seed: int = 0, device: str = "cpu") -> ProxyPoints:
    return ProxyPoints.create(BOUNDS, count, seed, device)


def camera_view(proxies: ProxyPoints, T_wc: np.ndarray, margin: float = 0.02):
    """float64 reference: camera-frame z, pixel (u, v), distance, and 'clearly inside the image'."""
    p = proxies.positions.cpu().numpy().astype(np.float64)
    relative = p - T_wc[:3, 3]
    camera = relative @ T_wc[:3, :3]
    z = camera[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K.fx * camera[:, 0] / z + K.cx
        v = K.fy * camera[:, 1] / z + K.cy
    inside = (z > 0) & (u > margin) & (u < K.width - margin) & (v > margin) & (v < K.height - margin)
    outside = (z <= 0) | (u < -margin) | (u > K.width + margin) | (v < -margin) | (v > K.height + margin)
    return z, u, v, np.linalg.norm(relative, axis=1), inside, outside


def snapshot(proxies: ProxyPoints) -> dict[str, torch.Tensor]:
    names = ("n_in_frustum", "n_behind", "ever_in_view", "view_hist", "surface_distance", "swept")
    return {name: getattr(proxies, name).clone() for name in names}


def assert_same_state(proxies: ProxyPoints, before: dict[str, torch.Tensor]) -> None:
    for name, value in before.items():
        assert torch.equal(getattr(proxies, name), value), name


@pytest.fixture(scope="module")
def wall_depth() -> np.ndarray:
    return DepthSensor(wall_mesh(), K, max_range=RANGE).render(CAMERA)


@pytest.fixture(scope="module")
def wall_proxies(wall_depth) -> ProxyPoints:
    proxies = make_proxies()
    proxies.integrate(wall_depth, K, CAMERA, RANGE)
    return proxies


# --- the lattice -------------------------------------------------------------------------------

def test_jittered_grid_holds_one_point_per_cell_in_lattice_order():
    proxies = make_proxies(count=5_000)
    nx, ny, nz = proxies.lattice_shape
    assert len(proxies) == nx * ny * nz
    assert abs(len(proxies) - 5_000) / 5_000 < 0.05
    cell = np.floor((proxies.positions.numpy() - np.asarray(BOUNDS.min)) / proxies.cell_size).astype(int)
    flat = (cell[:, 0] * ny + cell[:, 1]) * nz + cell[:, 2]
    np.testing.assert_array_equal(flat, np.arange(len(proxies)))
    assert BOUNDS.contains(proxies.positions.numpy(), margin=0.0).all()
    # Roughly cubic cells; the scalar spacing is their mean edge.
    assert proxies.cell_size.max() / proxies.cell_size.min() < 1.15
    assert proxies.spacing == pytest.approx(float(np.mean(proxies.cell_size)))


def test_jittered_grid_is_jittered_not_a_regular_lattice():
    proxies = make_proxies(count=5_000)
    offsets = (proxies.positions.numpy() - np.asarray(BOUNDS.min)) / proxies.cell_size % 1.0
    # Uniform offsets in the unit cell: mean ~0.5, spread ~1/sqrt(12), both halves populated.
    assert np.allclose(offsets.mean(0), 0.5, atol=0.03)
    assert np.allclose(offsets.std(0), 1 / math.sqrt(12), atol=0.02)


def test_jittered_grid_is_deterministic_per_seed():
    a, b, c = make_proxies(seed=3), make_proxies(seed=3), make_proxies(seed=4)
    assert torch.equal(a.positions, b.positions)
    assert not torch.equal(a.positions, c.positions)
    assert a.lattice_shape == c.lattice_shape


# --- carving and the frustum -------------------------------------------------------------------

def test_wall_carves_free_space_in_front_and_keeps_what_lies_behind(wall_proxies):
    x = wall_proxies.positions[:, 0].numpy()
    _, _, _, _, inside, _ = camera_view(wall_proxies, CAMERA)
    carved = wall_proxies.carved.numpy()
    tol = wall_proxies.carving_tolerance
    assert (wall_proxies.n_in_frustum.numpy()[inside] == 1).all()
    front = inside & (x < WALL_X - tol - 1e-3)
    behind_band = inside & (x > WALL_X - tol + 1e-3)
    assert front.sum() > 1000 and behind_band.sum() > 1000
    assert carved[front].all()
    assert not carved[behind_band].any()
    # Just behind the surface: seen, uncarved.
    just_behind = inside & (x > WALL_X) & (x < WALL_X + 1.0)
    assert just_behind.sum() > 100
    assert wall_proxies.ever_in_view.numpy()[just_behind].all()
    assert (wall_proxies.n_behind.numpy()[just_behind] == 1).all()


def test_points_on_the_wall_are_observed_and_points_off_it_are_not(wall_proxies):
    x = wall_proxies.positions[:, 0].numpy()
    _, u, v, _, inside, _ = camera_view(wall_proxies, CAMERA, margin=2.0)
    observed = wall_proxies.observed.numpy()
    s = wall_proxies.spacing
    on_wall = inside & (np.abs(x - WALL_X) < 0.5 * s)
    assert on_wall.sum() > 50
    assert observed[on_wall].all()
    off_wall = np.abs(x - WALL_X) > wall_proxies.observed_tolerance + 1e-3
    assert not observed[off_wall].any()
    # Distances are tracked up to max_surface_distance only.
    d = wall_proxies.surface_distance.numpy()
    assert np.isinf(d[inside & (x < WALL_X - wall_proxies.max_surface_distance - 1e-3)]).all()


def test_points_outside_the_frustum_or_beyond_range_are_untouched(wall_depth):
    short_range = 7.0  # the wall is 9.5 m away: only the free space before 7 m is in the frustum
    proxies = make_proxies()
    proxies.integrate(wall_depth, K, CAMERA, short_range)
    _, _, _, distance, inside, outside = camera_view(proxies, CAMERA)
    untouched = outside | (distance > short_range + 1e-3)
    assert outside.sum() > 1000 and (inside & (distance > short_range + 1e-3)).sum() > 1000
    assert (proxies.n_in_frustum.numpy()[untouched] == 0).all()
    assert (proxies.n_behind.numpy()[untouched] == 0).all()
    assert not proxies.ever_in_view.numpy()[untouched].any()
    assert not proxies.view_hist.numpy()[untouched].any()
    counted = inside & (distance < short_range - 1e-3)
    assert (proxies.n_in_frustum.numpy()[counted] == 1).all()


def test_sky_pixels_carve_along_their_rays_up_to_the_range():
    sensor_range = 6.0  # shorter than the wall: the sensor sees only +inf
    depth = DepthSensor(wall_mesh(), K, max_range=sensor_range).render(CAMERA)
    assert np.isposinf(depth).all()
    proxies = make_proxies()
    update = proxies.integrate(depth, K, CAMERA, sensor_range)
    _, _, _, distance, inside, _ = camera_view(proxies, CAMERA)
    near, far = inside & (distance < sensor_range - 1e-3), inside & (distance > sensor_range + 1e-3)
    assert near.sum() > 100 and far.sum() > 1000
    assert proxies.carved.numpy()[near].all()
    assert (proxies.n_in_frustum.numpy()[far] == 0).all()
    assert update.n_points == 0 and np.isinf(proxies.surface_distance.numpy()).all()


def test_invalid_pixels_change_nothing(wall_depth):
    proxies = make_proxies()
    proxies.integrate(wall_depth, K, pose_from_angles((0.0, 2.0, 1.0), 0.1, 0.2), RANGE)
    before = snapshot(proxies)
    for fill in (0.0, np.nan):
        proxies.integrate(np.full_like(wall_depth, fill), K, CAMERA, RANGE)
        assert_same_state(proxies, before)


def test_invalid_half_of_a_frame_changes_only_the_valid_half(wall_depth):
    depth = wall_depth.copy()
    depth[:, : K.width // 2] = np.nan
    proxies = make_proxies()
    proxies.integrate(depth, K, CAMERA, RANGE)
    _, u, _, _, inside, _ = camera_view(proxies, CAMERA)
    counts = proxies.n_in_frustum.numpy()
    assert (counts[inside & (u < K.width // 2 - 0.02)] == 0).all()
    assert (counts[inside & (u > K.width // 2 + 0.02)] == 1).all()


def test_a_point_stays_uncarved_while_at_least_95_percent_of_its_frames_keep_it():
    proxies = make_proxies()
    _, _, _, distance, inside, _ = camera_view(proxies, CAMERA)
    x = proxies.positions[:, 0].numpy()
    probe = inside & (x > 3.0) & (distance < 20.0)
    near_wall = np.full((K.height, K.width), 1.0, np.float32)  # every probe point is behind it
    far_wall = np.full((K.height, K.width), 100.0, np.float32)  # every probe point is in front of it
    for _ in range(19):
        proxies.integrate(near_wall, K, CAMERA, 200.0, points_world=np.empty((0, 3), np.float32))
    proxies.integrate(far_wall, K, CAMERA, 200.0, points_world=np.empty((0, 3), np.float32))
    assert (proxies.n_in_frustum.numpy()[probe] == 20).all()
    assert (proxies.n_behind.numpy()[probe] == 19).all()
    assert not proxies.carved.numpy()[probe].any()  # 19 / 20 = 0.95 >= 0.95
    proxies.integrate(far_wall, K, CAMERA, 200.0, points_world=np.empty((0, 3), np.float32))
    assert proxies.carved.numpy()[probe].all()  # 19 / 21 < 0.95


# --- view histogram ----------------------------------------------------------------------------

def test_view_direction_bins_of_known_directions():
    directions = torch.tensor([
        [1.0, 0.0, 0.0],  # elevation 0 → bin 3 (of 7 over [-90, 90]); azimuth 0 → bin 0
        [0.0, 1.0, 0.0],  # azimuth 90° → bin 3 (each azimuth bin spans 360/14 = 25.7°)
        [1.0, -1e-4, 0.0],  # azimuth just below 360° → bin 13
        [-1.0, -1e-3, 0.0],  # azimuth just above 180° → bin 7
        [0.0, 0.0, -1.0],  # straight down → elevation bin 0
        [0.0, 0.0, 1.0],  # straight up → elevation bin 6
        [1.0, 1.0, math.sqrt(2.0)],  # elevation 45° → bin 5; azimuth 45° → bin 1
    ])
    expected = [3 * 14 + 0, 3 * 14 + 3, 3 * 14 + 13, 3 * 14 + 7, 0 * 14 + 0, 6 * 14 + 0, 5 * 14 + 1]
    assert view_direction_bins(directions).tolist() == expected


def test_view_histogram_records_the_direction_towards_the_camera(wall_depth):
    T = pose_from_angles((0.0, -1.0, 2.0), -0.1, 0.15)
    proxies = make_proxies()
    proxies.integrate(DepthSensor(wall_mesh(), K, max_range=RANGE).render(T), K, T, RANGE)
    z, _, _, _, inside, _ = camera_view(proxies, T)
    x = proxies.positions[:, 0].numpy()
    in_band = inside & (x < WALL_X + 2.0 * proxies.spacing)
    # Far behind the wall: more than the 3-spacing band behind it along every ray (up to ~47° off axis).
    hidden = inside & (x > WALL_X + 6.0 * proxies.spacing)
    assert in_band.sum() > 1000 and hidden.sum() > 100
    hist = proxies.view_hist.reshape(len(proxies), -1).numpy()
    to_camera = T[:3, 3] - proxies.positions.numpy().astype(np.float64)
    elevation = np.degrees(np.arcsin(to_camera[:, 2] / np.linalg.norm(to_camera, axis=1)))
    azimuth = np.degrees(np.arctan2(to_camera[:, 1], to_camera[:, 0])) % 360.0
    e, a = (elevation + 90.0) / (180.0 / 7), azimuth / (360.0 / 14)
    expected = (np.floor(e) * 14 + np.floor(a)).astype(int)
    clear = in_band & (np.abs(e - np.round(e)) > 1e-4) & (np.abs(a - np.round(a)) > 1e-4)  # off bin edges
    assert (hist[in_band].sum(1) == 1).all()
    np.testing.assert_array_equal(hist[clear].argmax(1), expected[clear])
    assert not hist[hidden].any()
    assert (proxies.n_in_frustum.numpy()[hidden] == 1).all()


# --- distance to the observed surface ----------------------------------------------------------

def test_surface_distance_over_frames_equals_the_distance_to_all_points_at_once():
    pillar = trimesh.creation.box(extents=(1.0, 1.0, 6.0))
    pillar.apply_translation((5.0, -2.0, -1.0))
    mesh = trimesh.util.concatenate([wall_mesh(), pillar])
    sensor = DepthSensor(mesh, K, max_range=RANGE)
    poses = [pose_from_angles((-2.0, y, z), e, a) for y, z, e, a in
             [(0.0, 0.0, 0.0, 0.0), (4.0, 2.0, -0.2, -0.4), (-5.0, -3.0, 0.3, 0.5)]]
    proxies = ProxyPoints.create(BOUNDS, 12_000, 0, config=ProxyConfig(surface_sample_factor=0.0))  # exact
    thinned = make_proxies(count=12_000)  # the default: each frame's points thinned before the query
    all_points = []
    for T in poses:
        depth = sensor.render(T)
        proxies.integrate(depth, K, T, RANGE)
        thinned.integrate(depth, K, T, RANGE)
        points = depth_to_points(depth, K, T, max_range=RANGE)
        all_points.append(points[BOUNDS.contains(points)])
    reference, _ = cKDTree(np.concatenate(all_points)).query(
        proxies.positions.numpy(), distance_upper_bound=proxies.max_surface_distance)
    # Only uncarved points are kept up to date (nothing reads a free point's distance); none of
    # these points is carved and then uncarved again, so theirs are exact.
    kept = ~proxies.carved.numpy()
    got = proxies.surface_distance.numpy()
    assert np.isfinite(got[kept]).sum() > 1000 and proxies.carved.numpy().sum() > 1000
    np.testing.assert_array_equal(np.isinf(got[kept]), np.isinf(reference[kept]))
    finite = kept & np.isfinite(got)
    np.testing.assert_allclose(got[finite], reference[finite], rtol=1e-6, atol=1e-6)
    # Thinned: never shorter than the exact distance, at most sqrt(3) sample cells longer.
    bound = math.sqrt(3.0) * thinned.config.surface_sample_factor * thinned.spacing
    approx = thinned.surface_distance.numpy()
    assert np.array_equal(thinned.carved.numpy(), proxies.carved.numpy())
    both = finite & np.isfinite(approx)
    assert (approx[both] >= reference[both] - 1e-5).all() and (approx[both] <= reference[both] + bound + 1e-5).all()
    assert not np.isfinite(approx[kept & ~np.isfinite(reference)]).any()
    lost = finite & ~np.isfinite(approx)
    assert (reference[lost] > thinned.max_surface_distance - bound).all()  # lost only at the cap


def test_a_coarse_lattice_smaller_than_the_search_reach_gets_exact_distances(wall_depth):
    # Cells of ~4 m: the 4.5-spacing reach spans the whole lattice. Exact distances (no thinning).
    proxies = ProxyPoints.create(BOUNDS, 60, 0, config=ProxyConfig(surface_sample_factor=0.0))
    proxies.integrate(wall_depth, K, CAMERA, RANGE)
    points = depth_to_points(wall_depth, K, CAMERA, max_range=RANGE)
    reference, _ = cKDTree(points[BOUNDS.contains(points)]).query(
        proxies.positions.numpy(), distance_upper_bound=proxies.max_surface_distance)
    kept = ~proxies.carved.numpy()  # carved points are not updated
    assert np.isfinite(reference[kept]).sum() > 5
    np.testing.assert_allclose(proxies.surface_distance.numpy()[kept], reference[kept], rtol=1e-6)


def test_given_points_and_tensor_depth_give_the_same_state_as_computed_ones(wall_depth):
    a, b = make_proxies(), make_proxies()
    a.integrate(wall_depth, K, CAMERA, RANGE)
    points = depth_to_points(wall_depth, K, CAMERA, max_range=RANGE)
    b.integrate(torch.from_numpy(wall_depth), K, torch.from_numpy(CAMERA), RANGE,
                points_world=torch.from_numpy(points[BOUNDS.contains(points)]))
    assert_same_state(b, snapshot(a))


def test_frame_update_reports_what_changed(wall_depth):
    proxies = make_proxies()
    first = proxies.integrate(wall_depth, K, CAMERA, RANGE)
    assert torch.equal(first.in_frustum, proxies.n_in_frustum > 0)
    assert torch.equal(first.surface_changed, torch.isfinite(proxies.surface_distance))
    again = proxies.integrate(wall_depth, K, CAMERA, RANGE)
    assert not again.surface_changed.any()  # the same points bring no closer surface
    assert again.n_points == first.n_points > 0


def test_a_frame_that_fails_leaves_the_state_as_it_was(wall_depth):
    proxies = make_proxies()
    proxies.integrate(wall_depth, K, CAMERA, RANGE)
    before = snapshot(proxies)
    with pytest.raises(ValueError, match="shape"):
        proxies.integrate(wall_depth[:, :-1], K, CAMERA, RANGE)
    with pytest.raises(ValueError, match="finite"):
        proxies.integrate(wall_depth, K, CAMERA, RANGE, points_world=np.full((3, 3), np.nan, np.float32))
    assert_same_state(proxies, before)


def test_sweep_frees_the_points_along_the_robots_path_and_nothing_else():
    proxies = make_proxies()
    a, b, radius = np.array([0.0, -3.0, 0.0]), np.array([4.0, 1.0, 1.0]), 1.2
    proxies.sweep(a, b, radius)
    p = proxies.positions.numpy().astype(np.float64)
    t = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
    d = np.linalg.norm(p - (a + t[:, None] * (b - a)), axis=1)
    carved = proxies.carved.numpy()
    assert carved[d < radius - 1e-3].all() and not carved[d > radius + 1e-3].any()
    assert (d < radius - 1e-3).sum() > 100  # the capsule holds many points at this density
    proxies.sweep(b, b, radius)  # a zero-length path is a ball
    assert torch.equal(proxies.carved, torch.as_tensor((d < radius) | (np.linalg.norm(p - b, axis=1) < radius)))


def test_reset_forgets_every_frame(wall_depth):
    proxies = make_proxies()
    positions = proxies.positions.clone()
    proxies.integrate(wall_depth, K, CAMERA, RANGE)
    proxies.sweep(np.zeros(3), np.ones(3), 1.0)
    proxies.reset()
    assert_same_state(proxies, snapshot(make_proxies()))
    assert torch.equal(proxies.positions, positions)


def test_tolerances_scale_with_the_spacing():
    config = ProxyConfig(carving_tolerance_factor=2.0)
    proxies = ProxyPoints.create(BOUNDS, 3_000, 0, config=config)
    assert proxies.carving_tolerance == pytest.approx(2.0 * proxies.spacing)
    assert proxies.observed_tolerance == pytest.approx(0.5 * math.sqrt(3.0) * proxies.spacing)
    assert proxies.max_surface_distance == pytest.approx(4.5 * proxies.spacing)
    with pytest.raises(ValueError):
        ProxyConfig(score_threshold=1.5)


@pytest.mark.parametrize("device", DEVICES)
def test_state_stays_on_the_proxies_device(device, wall_depth):
    proxies = make_proxies(device=device)
    update = proxies.integrate(wall_depth, K, CAMERA, RANGE)
    tensors = [proxies.positions, proxies.n_in_frustum, proxies.n_behind, proxies.ever_in_view,
               proxies.view_hist, proxies.surface_distance, proxies.carved, proxies.observed,
               update.in_frustum, update.surface_changed]
    assert all(t.device.type == torch.device(device).type for t in tensors)
    # The same points on every device (offsets are drawn on the CPU).
    assert torch.equal(proxies.positions.cpu(), make_proxies().positions)
