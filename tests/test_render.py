"""The batched Gaussian renderer against the slow literal reference, and its invariants."""

from __future__ import annotations

import importlib.util
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from magician.schemas import Intrinsics
from magician.schemas.geometry import pose_from_angles
from magician.service.render import METHODS, PLANNING_RENDER, RenderSettings, gaussian_blocks, render_batch, resolve_method
from magician.service.render import compiled
from magician.service.render.reference import reference_render

INTRINSICS = Intrinsics.from_vertical_fov(32, 24, 60.0)
SCALE = 0.25


def load_bench_tiles():
    """``bench/render_tiles.py``, the benchmark's tile compositor, loaded from its file (bench/ is no
    package): its comparisons only mean something while it renders what the service renders."""
    path = Path(__file__).resolve().parents[1] / "bench" / "render_tiles.py"
    spec = importlib.util.spec_from_file_location("bench_render_tiles", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


TILES = load_bench_tiles()
VARIANTS = METHODS + ("tiles",)


def render(method, means, opacities, scale, c2w, settings=RenderSettings(), **inputs):
    """``render_batch`` by ``method`` with ``settings``; "tiles" is the benchmark's compositor."""
    if method == "tiles":
        return TILES.render_batch_tiles(means, opacities, scale, c2w, INTRINSICS, settings, **inputs)
    return render_batch(means, opacities, scale, c2w, INTRINSICS, replace(settings, method=method), **inputs)


def weight(depth: torch.Tensor) -> torch.Tensor:
    """A planner-like pixel weight: min(1, (D / 3)^2) on covered pixels."""
    return torch.clamp(depth / 3.0, max=1.0) ** 2 * (depth > 0)


def random_scene(seed: int, n: int = 150):
    """Gaussians in a 6 x 6 x 2 m box, cameras inside and around it (so some Gaussians are behind a
    camera, some off-screen, many overlapping, some close and far off-axis). Gaussians 0-9 are an
    opaque stack on camera 0's axis, which drives its central pixels to the 1e-4 stop; 10-14 are
    faint (opacity near 1/255) so their footprints are a few pixels at the alpha cut-off."""
    rng = np.random.default_rng(seed)
    means = rng.uniform([-3, -3, 0], [3, 3, 2], (n, 3))
    opacities = rng.uniform(0.5, 1.0, n)
    means[:10] = np.stack([np.linspace(-3.5, -1.5, 10), rng.normal(0, 0.05, 10), 1.0 + rng.normal(0, 0.05, 10)], 1)
    opacities[:10] = rng.uniform(0.97, 1.0, 10)
    opacities[10:15] = rng.uniform(0.005, 0.02, 5)
    poses = [pose_from_angles([-6.0, 0.0, 1.0], 0.0, 0.0)]
    for _ in range(3):
        position = rng.uniform([-4, -4, 0.3], [4, 4, 2.5])
        poses.append(pose_from_angles(position, rng.uniform(-0.6, 0.6), rng.uniform(0, 2 * math.pi)))
    novelty = rng.uniform(0, 1, n)
    return (torch.tensor(means, dtype=torch.float32), torch.tensor(opacities, dtype=torch.float32),
            torch.tensor(np.stack(poses), dtype=torch.float32), torch.tensor(novelty, dtype=torch.float32))


def as_dict(view, gaussian, value=None) -> dict:
    values = [1.0] * len(view) if value is None else value.tolist()
    return {(int(b), int(i)): float(v) for b, i, v in zip(view, gaussian, values)}


def assert_matches_reference(out, ref):
    np.testing.assert_allclose(out.depth.numpy(), ref.depth, atol=1e-4, rtol=0)
    np.testing.assert_allclose(out.alpha.numpy(), ref.alpha, atol=1e-4, rtol=0)
    if ref.novelty is not None:
        np.testing.assert_allclose(out.novelty.numpy(), ref.novelty, atol=1e-4, rtol=0)
    fast = as_dict(out.contrib_view, out.contrib_gaussian, out.contrib_value)
    assert set(fast) == set(ref.contrib)
    for key, value in ref.contrib.items():
        assert abs(fast[key] - value) <= 1e-4 * abs(value) + 1e-6, (key, fast[key], value)
    assert set(as_dict(out.seen_view, out.seen_gaussian)) == ref.seen


def assert_sorted_unique(view, gaussian):
    key = view * (int(gaussian.max()) + 1 if gaussian.numel() else 1) + gaussian
    assert torch.all(key[1:] > key[:-1])


def test_random_scenes_exercise_the_edge_cases():
    for seed in range(5):
        means, opacities, c2w, _ = random_scene(seed, n=200)
        ref = reference_render(means.numpy(), opacities.numpy(), SCALE, c2w.numpy(), INTRINSICS)
        assert ref.stopped[0].any(), "camera 0 must reach the T * (1 - alpha) < 1e-4 stop"
        assert (ref.depth > 0).any() and (ref.depth == 0).any()
        z = camera_z(means, c2w)
        assert (z < 0).any(dim=1).sum() >= 2, "Gaussians behind cameras"
        w2c = torch.linalg.inv(c2w.double())
        p = torch.einsum("bij,nj->bni", w2c[:, :3, :3], means.double()) + w2c[:, None, :3, 3]
        u = INTRINSICS.fx * p[..., 0] / p[..., 2] + INTRINSICS.cx
        contributing = torch.zeros_like(z, dtype=torch.bool)
        for b, i in ref.contrib:
            contributing[b, i] = True
        off_screen = (u < 0) | (u > INTRINSICS.width)
        assert (contributing & off_screen).any(), "partly visible Gaussians centred off-screen"
        assert any(int(i) in range(10, 15) for _, i in ref.contrib), "faint Gaussians at the alpha cut-off"


@pytest.mark.parametrize("method", VARIANTS)
@pytest.mark.parametrize("seed", range(5))
def test_matches_reference_on_random_scenes(method, seed):
    means, opacities, c2w, novelty = random_scene(seed, n=200 if seed % 2 else 60)
    inputs = dict(novelty=novelty, pixel_weight=weight)
    out = render(method, means, opacities, SCALE, c2w, RenderSettings(chunk=16), **inputs)
    ref = reference_render(means.numpy(), opacities.numpy(), SCALE, c2w.numpy(), INTRINSICS, **inputs)
    assert_matches_reference(out, ref)
    assert_sorted_unique(out.contrib_view, out.contrib_gaussian)
    assert_sorted_unique(out.seen_view, out.seen_gaussian)


@pytest.mark.parametrize("method", VARIANTS)
def test_matches_reference_with_other_options(method):
    """Unclamped Jacobian (the literal EWA), no dilation but a little, tight near / far, small N."""
    means, opacities, c2w, novelty = random_scene(3, n=40)
    settings = RenderSettings(near=0.5, max_range=5.0, dilation=0.1, fov_clamp=None)
    out = render(method, means, opacities, SCALE, c2w, settings, novelty=novelty)
    ref = reference_render(means.numpy(), opacities.numpy(), SCALE, c2w.numpy(), INTRINSICS, settings, novelty=novelty)
    assert_matches_reference(out, ref)


def test_planning_settings_are_the_3dgs_defaults_but_the_stop_and_the_dilation():
    assert replace(PLANNING_RENDER, t_stop=RenderSettings().t_stop, dilation=RenderSettings().dilation) == RenderSettings()
    assert (PLANNING_RENDER.t_stop, PLANNING_RENDER.dilation) == (1e-2, 0.0)


@pytest.mark.parametrize("method", VARIANTS)
@pytest.mark.parametrize("seed", (1, 2))
def test_matches_reference_with_the_planning_settings(method, seed):
    """The planner's early stop (T < 1e-2) and no dilation: more pixels end early, on both paths."""
    means, opacities, c2w, novelty = random_scene(seed, n=200)
    inputs = dict(novelty=novelty, pixel_weight=weight)
    out = render(method, means, opacities, SCALE, c2w, replace(PLANNING_RENDER, chunk=16), **inputs)
    ref = reference_render(means.numpy(), opacities.numpy(), SCALE, c2w.numpy(), INTRINSICS, PLANNING_RENDER, **inputs)
    default = reference_render(means.numpy(), opacities.numpy(), SCALE, c2w.numpy(), INTRINSICS,
                               RenderSettings(dilation=0.0), novelty=novelty.numpy(), pixel_weight=weight)
    assert ref.stopped.sum() > default.stopped.sum(), "the earlier stop must end more pixels"
    assert len(ref.contrib) < len(default.contrib)
    assert_matches_reference(out, ref)


def test_settings_are_validated():
    for bad in (0.0, 0.5, -1.0):
        with pytest.raises(ValueError, match="t_stop"):
            RenderSettings(t_stop=bad)
    for bad in (0, 513):
        with pytest.raises(ValueError, match="view_chunk"):
            RenderSettings(view_chunk=bad)
    with pytest.raises(ValueError, match="unknown method"):
        RenderSettings(method="magic")
    with pytest.raises(ValueError, match="unknown method"):
        replace(RenderSettings(), method="tiles")  # the benchmark's, not the service's


@pytest.mark.parametrize("method", VARIANTS)
def test_off_axis_close_gaussians_are_anisotropic_and_exact(method):
    """Gaussians close to the camera near the image corners: strongly stretched EWA ellipses."""
    c2w = torch.tensor(pose_from_angles([0.0, 0.0, 1.0], 0.0, 0.0)[None], dtype=torch.float32)
    # camera looks along +X; image right is -Y, image down is -Z
    means = torch.tensor([[0.8, -0.7, 0.6], [0.7, 0.6, 1.45], [1.2, 0.0, 1.0], [0.5, -0.45, 1.3]])
    opacities = torch.tensor([0.9, 0.8, 0.7, 0.95])
    out = render(method, means, opacities, 0.1, c2w, novelty=torch.ones(4))
    ref = reference_render(means.numpy(), opacities.numpy(), 0.1, c2w.numpy(), INTRINSICS, novelty=np.ones(4))
    assert len(ref.contrib) == 4
    assert_matches_reference(out, ref)


@pytest.mark.parametrize("method", VARIANTS)
def test_equal_depth_ties_are_broken_by_gaussian_index(method):
    c2w = torch.tensor(pose_from_angles([0.0, 0.0, 0.0], 0.0, 0.0)[None], dtype=torch.float32)
    means = torch.tensor([[4.0, 0.25, 0.0], [4.0, -0.25, 0.0]])  # same z = 4 in the camera
    for opacities in (torch.tensor([0.9, 0.6]), torch.tensor([0.6, 0.9])):
        out = render(method, means, opacities, 0.5, c2w)
        ref = reference_render(means.numpy(), opacities.numpy(), 0.5, c2w.numpy(), INTRINSICS)
        assert_matches_reference(out, ref)


@pytest.mark.parametrize("method", VARIANTS)
def test_weighted_novelty_image_equals_novelty_weighted_contributions(method):
    means, opacities, c2w, novelty = random_scene(4)
    out = render(method, means, opacities, SCALE, c2w, novelty=novelty, pixel_weight=weight)
    per_view_image = (weight(out.depth) * out.novelty).sum(dim=(1, 2)).double()
    per_view_sparse = torch.zeros(c2w.shape[0], dtype=torch.float64).index_add_(
        0, out.contrib_view, (novelty[out.contrib_gaussian] * out.contrib_value).double())
    assert (per_view_image > 0).sum() >= 2
    torch.testing.assert_close(per_view_image, per_view_sparse, rtol=1e-5, atol=1e-7)


def camera_z(means: torch.Tensor, c2w: torch.Tensor) -> torch.Tensor:
    """[B, N] view-space z."""
    w2c = torch.linalg.inv(c2w.double())
    return (torch.einsum("bij,nj->bni", w2c[:, :3, :3], means.double()) + w2c[:, None, :3, 3])[..., 2]


def test_max_range_culls_far_gaussians():
    means, opacities, c2w, novelty = random_scene(5)
    settings = RenderSettings(max_range=4.0)
    out = render_batch(means, opacities, SCALE, c2w, INTRINSICS, settings)
    z = camera_z(means, c2w)
    assert z.max() > 5.0
    assert torch.all(z[out.contrib_view, out.contrib_gaussian] <= 4.0)
    assert out.depth.max() <= 4.0
    ref = reference_render(means.numpy(), opacities.numpy(), SCALE, c2w.numpy(), INTRINSICS, settings)
    assert_matches_reference(out, ref)


def test_near_plane_culls_gaussians_at_or_in_front_of_it():
    c2w = torch.tensor(pose_from_angles([0.0, 0.0, 0.0], 0.0, 0.0)[None], dtype=torch.float32)
    means = torch.tensor([[0.05, 0.0, 0.0], [3.0, 0.0, 0.0]])  # z = 0.05 and 3 in the camera
    opacities = torch.tensor([0.9, 0.9])
    default = render_batch(means, opacities, 0.2, c2w, INTRINSICS)
    assert default.contrib_gaussian.tolist() == [1]
    close = render_batch(means, opacities, 0.2, c2w, INTRINSICS, RenderSettings(near=0.01))
    assert close.contrib_gaussian.tolist() == [0, 1]
    assert close.depth[0, 12, 16] == pytest.approx(0.05)


@pytest.mark.parametrize("method", VARIANTS)
def test_empty_scene_renders_nothing(method):
    c2w = torch.tensor(pose_from_angles([0.0, 0.0, 0.0], 0.0, 0.0)[None].repeat(2, 0), dtype=torch.float32)
    out = render(method, torch.zeros(0, 3), torch.zeros(0), 0.3, c2w, novelty=torch.zeros(0))
    assert out.depth.shape == out.alpha.shape == out.novelty.shape == (2, 24, 32)
    assert not out.depth.any() and not out.alpha.any() and not out.novelty.any()
    assert out.contrib_view.numel() == out.seen_view.numel() == 0


def test_no_views_gives_empty_batch():
    out = render_batch(torch.zeros(3, 3), torch.ones(3), 0.3, torch.zeros(0, 4, 4), INTRINSICS)
    assert out.depth.shape == (0, 24, 32) and out.contrib_view.numel() == 0


@pytest.mark.parametrize("method", VARIANTS)
def test_view_looking_away_sees_nothing(method):
    means, opacities, _, _ = random_scene(6)
    c2w = torch.tensor(np.stack([pose_from_angles([0.0, 0.0, 1.0], 0.0, 0.0),
                                 pose_from_angles([0.0, 0.0, 30.0], 1.2, 0.0)]), dtype=torch.float32)  # sky
    out = render(method, means, opacities, SCALE, c2w)
    assert out.alpha[0].max() > 0.5
    assert not out.alpha[1].any() and not out.depth[1].any()
    assert torch.all(out.contrib_view == 0) and torch.all(out.seen_view == 0)


@pytest.mark.parametrize("method", VARIANTS)
def test_rendering_is_deterministic(method):
    means, opacities, c2w, novelty = random_scene(7)
    a = render(method, means, opacities, SCALE, c2w, novelty=novelty)
    b = render(method, means, opacities, SCALE, c2w, novelty=novelty)
    for name in ("depth", "alpha", "novelty", "contrib_view", "contrib_gaussian", "contrib_value",
                 "seen_view", "seen_gaussian"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


@pytest.mark.parametrize("method", VARIANTS)
def test_batch_equals_views_one_at_a_time(method):
    means, opacities, c2w, novelty = random_scene(8)
    inputs = dict(novelty=novelty, pixel_weight=weight)
    together = render(method, means, opacities, SCALE, c2w, **inputs)
    in_chunks = render(method, means, opacities, SCALE, c2w, RenderSettings(view_chunk=3), **inputs)
    singles = [render(method, means, opacities, SCALE, c2w[b:b + 1], **inputs) for b in range(len(c2w))]
    for other in (in_chunks, None):
        depth = torch.cat([s.depth for s in singles]) if other is None else other.depth
        alpha = torch.cat([s.alpha for s in singles]) if other is None else other.alpha
        torch.testing.assert_close(together.depth, depth, rtol=0, atol=1e-6)
        torch.testing.assert_close(together.alpha, alpha, rtol=0, atol=1e-6)
    contrib = {}
    seen = set()
    for b, s in enumerate(singles):
        contrib.update(as_dict(s.contrib_view + b, s.contrib_gaussian, s.contrib_value))
        seen |= set(as_dict(s.seen_view + b, s.seen_gaussian))
    for other in (together, in_chunks):
        got = as_dict(other.contrib_view, other.contrib_gaussian, other.contrib_value)
        assert set(got) == set(contrib)
        assert all(abs(got[k] - v) <= 1e-5 * abs(v) + 1e-7 for k, v in contrib.items())
        assert set(as_dict(other.seen_view, other.seen_gaussian)) == seen


@pytest.mark.parametrize("other", ("tiles", "compiled"))
def test_methods_agree_on_a_larger_scene(other):
    means, opacities, c2w, novelty = random_scene(9, n=2000)
    inputs = dict(novelty=novelty, pixel_weight=weight)
    a = render("front_to_back", means, opacities, 0.1, c2w, **inputs)
    b = render(other, means, opacities, 0.1, c2w, **inputs)
    for name in ("depth", "alpha", "novelty"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=0, atol=1e-5)
    assert torch.equal(a.contrib_view, b.contrib_view) and torch.equal(a.seen_view, b.seen_view)
    assert torch.equal(a.contrib_gaussian, b.contrib_gaussian) and torch.equal(a.seen_gaussian, b.seen_gaussian)
    torch.testing.assert_close(a.contrib_value, b.contrib_value, rtol=1e-5, atol=1e-7)


def test_auto_is_the_compiled_renderer_on_a_cpu_with_numba():
    means, opacities, c2w, novelty = random_scene(11)
    assert resolve_method(torch.device("cpu")) == "compiled"  # numba is a dependency of the service
    auto = render_batch(means, opacities, SCALE, c2w, INTRINSICS, novelty=novelty)
    compiled_out = render("compiled", means, opacities, SCALE, c2w, novelty=novelty)
    assert torch.equal(auto.depth, compiled_out.depth) and torch.equal(auto.contrib_value, compiled_out.contrib_value)


def test_compiled_renderer_splits_views_to_bound_fragment_memory(monkeypatch):
    """With a fragment budget below one view's worst case every view is composited on its own; the
    result must not change."""
    means, opacities, c2w, novelty = random_scene(12)
    inputs = dict(novelty=novelty, pixel_weight=weight)
    whole = render("compiled", means, opacities, SCALE, c2w, **inputs)
    monkeypatch.setattr(compiled, "FRAGMENT_BUDGET", 1)
    split = render("compiled", means, opacities, SCALE, c2w, **inputs)
    assert split.meta["rounds"] == len(c2w) > whole.meta["rounds"]
    for name in ("depth", "alpha", "novelty", "contrib_view", "contrib_gaussian", "contrib_value", "seen_gaussian"):
        assert torch.equal(getattr(whole, name), getattr(split, name)), name


def test_compiled_renderer_is_safe_from_several_threads():
    means, opacities, c2w, novelty = random_scene(13, n=600)
    inputs = dict(novelty=novelty, pixel_weight=weight)
    expected = render("compiled", means, opacities, SCALE, c2w, **inputs)
    with ThreadPoolExecutor(4) as pool:
        outs = list(pool.map(lambda _: render("compiled", means, opacities, SCALE, c2w, **inputs), range(8)))
    for out in outs:
        assert torch.equal(out.depth, expected.depth) and torch.equal(out.contrib_value, expected.contrib_value)


@pytest.mark.parametrize("method", VARIANTS)
def test_reused_blocks_give_the_same_render(method):
    means, opacities, c2w, novelty = random_scene(14)
    inputs = dict(novelty=novelty, pixel_weight=weight)
    fresh = render(method, means, opacities, SCALE, c2w, **inputs)
    reused = render(method, means, opacities, SCALE, c2w, blocks=gaussian_blocks(means, opacities, SCALE), **inputs)
    assert torch.equal(fresh.depth, reused.depth) and torch.equal(fresh.contrib_value, reused.contrib_value)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    means, opacities, c2w, novelty = random_scene(10, n=500)
    cpu = render_batch(means, opacities, SCALE, c2w, INTRINSICS, novelty=novelty, pixel_weight=weight)
    gpu = render_batch(means.cuda(), opacities.cuda(), SCALE, c2w.cuda(), INTRINSICS,
                       novelty=novelty.cuda(), pixel_weight=weight)
    assert gpu.depth.is_cuda and gpu.contrib_value.is_cuda
    torch.testing.assert_close(cpu.depth, gpu.depth.cpu(), rtol=0, atol=1e-4)
    torch.testing.assert_close(cpu.alpha, gpu.alpha.cpu(), rtol=0, atol=1e-4)
    assert torch.equal(cpu.contrib_gaussian, gpu.contrib_gaussian.cpu())
