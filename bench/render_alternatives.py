"""Imagined-Gaussian renderer alternatives side by side on the built-in castle: ms per view, Gaussians
in the frustum, fragments, and the error of each variant against the exact reference renderer.
A script that measures and prints, not a test.

    python bench/render_alternatives.py                       # the full table (a few minutes)
    python bench/render_alternatives.py --batches 100 --spacings 1.0 --repeats 3
    python bench/render_alternatives.py --device cuda

Scene: a jittered lattice of spacing s over the scene bounds, kept within 1.5 s of the mesh surface
(the shells the planner's Imagined Gaussians sit in), scale = s / 2, opacities uniform in
(0.55, 1.0). Cameras: random grid poses whose position is at least ``--clearance`` metres from the
surface, as the planner's collision check keeps candidates out of the shells (inside a shell every
Gaussian is a few decimetres away and covers the whole image, which no planned view does).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from magician.schemas import Intrinsics
from magician.service.device import resolve_device
from magician.service.render import RenderSettings, render_batch
from magician.service.render.reference import reference_render
from magician.simulator.scenes import load_scene

from render_tiles import render_batch_tiles  # next to this script: the benchmark's tile compositor


def imagined_gaussians(scene, spacing: float, seed: int, surface_samples: int = 200_000):
    """Lattice points of ``spacing`` within 1.5 spacing of the surface; returns (means, opacities, scale,
    surface tree)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(scene.spec.bounds.min), np.asarray(scene.spec.bounds.max)
    axes = [np.arange(a + spacing / 2, b, spacing) for a, b in zip(lo, hi)]
    lattice = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    lattice += rng.uniform(-0.25 * spacing, 0.25 * spacing, lattice.shape)
    surface, _ = trimesh.sample.sample_surface(scene.mesh, surface_samples, seed=seed)
    tree = cKDTree(surface)
    distance, _ = tree.query(lattice)
    means = lattice[distance < 1.5 * spacing]
    opacities = rng.uniform(0.55, 1.0, len(means))
    return means, opacities, spacing / 2, tree


def grid_cameras(scene, tree, count: int, clearance: float, seed: int) -> np.ndarray:
    """[count, 4, 4] random grid poses with positions at least ``clearance`` m from the surface."""
    rng = np.random.default_rng(seed + 1)
    space = scene.spec.action_space()
    positions = space.positions()
    distance, _ = tree.query(positions.reshape(-1, 3))
    cells = np.argwhere(distance.reshape(positions.shape[:3]) >= clearance)
    poses = []
    for _ in range(count):
        ix, iy, iz = cells[rng.integers(len(cells))]
        ie, ia = rng.integers(space.n_elevation), rng.integers(space.n_azimuth)
        poses.append(space.pose((int(ix), int(iy), int(iz), int(ie), int(ia))))
    return np.stack(poses)


def parse_variant(text: str) -> tuple[str, dict]:
    """``tiles``, ``compiled`` or ``front_to_back`` or ``front_to_back:chunk=256:growth=1.5``."""
    name, *options = text.split(":")
    kwargs = {}
    for option in options:
        key, value = option.split("=")
        kwargs[key] = float(value) if key == "growth" else int(value)
    return name, kwargs


def render_variant(name: str, kwargs: dict, means, opacities, scale, c2w, intrinsics, **inputs):
    """``render_batch`` with method ``name`` and the settings ``kwargs``; ``tiles`` is this folder's."""
    if name == "tiles":
        return render_batch_tiles(means, opacities, scale, c2w, intrinsics, RenderSettings(**kwargs), **inputs)
    return render_batch(means, opacities, scale, c2w, intrinsics, RenderSettings(method=name, **kwargs), **inputs)


def parse_args(argv) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="cpu, cuda or auto (default: %(default)s)")
    parser.add_argument("--variants", nargs="+", default=["front_to_back", "tiles", "compiled"])
    parser.add_argument("--spacings", type=float, nargs="+", default=[1.0, 0.7], help="lattice spacing s, metres")
    parser.add_argument("--resolutions", nargs="+", default=["57x32", "114x64"], help="WxH, vertical fov 60 deg")
    parser.add_argument("--batches", type=int, nargs="+", default=[32, 100, 300])
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per cell (median reported)")
    parser.add_argument("--clearance", type=float, default=3.0, help="camera distance to the surface, metres")
    parser.add_argument("--error-views", type=int, default=3, help="views checked against the reference (0: skip)")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/bench/render_alternatives.json")
    return parser.parse_args(argv)


def reference_errors(variants, means_np, opacities_np, scale, cameras_np, novelty, weight, spacing,
                     views) -> list[dict]:
    """Each variant's error against the reference on the first ``views`` cameras at 57 x 32."""
    device = novelty.device
    means = torch.tensor(means_np, dtype=torch.float32, device=device)
    opacities = torch.tensor(opacities_np, dtype=torch.float32, device=device)
    cameras = torch.tensor(cameras_np[:views], dtype=torch.float32, device=device)
    intrinsics = Intrinsics.from_vertical_fov(57, 32, 60.0)
    c2w = cameras_np[:views]
    start = time.perf_counter()
    ref = reference_render(means_np, opacities_np, scale, c2w, intrinsics, novelty=novelty.cpu().numpy(),
                           pixel_weight=weight)
    ref_seconds = time.perf_counter() - start
    errors = []
    for name, kwargs in variants:
        out = render_variant(name, kwargs, means, opacities, scale, cameras, intrinsics, novelty=novelty,
                             pixel_weight=weight)
        fast = {(int(b), int(i)): float(v) for b, i, v in
                zip(out.contrib_view.cpu(), out.contrib_gaussian.cpu(), out.contrib_value.cpu())}
        keys = set(fast) | set(ref.contrib)
        scale_c = max(max(abs(v) for v in ref.contrib.values()), 1e-12) if ref.contrib else 1.0
        seen = {(int(b), int(i)) for b, i in zip(out.seen_view.cpu(), out.seen_gaussian.cpu())}
        err = dict(
            variant=":".join([name] + [f"{k}={v}" for k, v in kwargs.items()]), spacing=spacing,
            views=views, width=57, height=32, reference_seconds=ref_seconds,
            depth_max_abs=float(np.abs(out.depth.cpu().numpy() - ref.depth).max()),
            alpha_max_abs=float(np.abs(out.alpha.cpu().numpy() - ref.alpha).max()),
            novelty_max_abs=float(np.abs(out.novelty.cpu().numpy() - ref.novelty).max()),
            contrib_max_abs_over_max=max(abs(fast.get(k, 0.0) - ref.contrib.get(k, 0.0)) for k in keys) / scale_c
            if keys else 0.0,
            contrib_pairs_equal=set(fast) == set(ref.contrib),
            seen_pairs_equal=seen == ref.seen,
        )
        errors.append(err)
        print(f"  error vs reference, {err['variant']}, {views} views 57x32: depth {err['depth_max_abs']:.1e} m,"
              f" alpha {err['alpha_max_abs']:.1e}, novelty {err['novelty_max_abs']:.1e},"
              f" contributions {err['contrib_max_abs_over_max']:.1e} (of the largest),"
              f" pairs equal {err['contrib_pairs_equal']}, seen equal {err['seen_pairs_equal']}"
              f"  (reference {ref_seconds:.0f} s)", flush=True)
    return errors


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        device = resolve_device(args.device)
    except (RuntimeError, ValueError) as exc:
        print(f"render_alternatives: {exc}", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    variants = [parse_variant(v) for v in args.variants]
    scene = load_scene("castle")
    print(f"torch {torch.__version__}, device {device}, torch.get_num_threads() = {torch.get_num_threads()}")
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    rows, errors = [], []
    for spacing in args.spacings:
        means_np, opacities_np, scale, tree = imagined_gaussians(scene, spacing, args.seed)
        cameras_np = grid_cameras(scene, tree, max(args.batches), args.clearance, args.seed)
        means = torch.tensor(means_np, dtype=torch.float32, device=device)
        opacities = torch.tensor(opacities_np, dtype=torch.float32, device=device)
        cameras = torch.tensor(cameras_np, dtype=torch.float32, device=device)
        novelty = torch.rand(len(means), generator=torch.Generator().manual_seed(args.seed)).to(device)
        # The planner's weight (DESIGN §6.5): min(1, (D / D_th)^2) on covered pixels, D_th = half the scene scale.
        d_th = float(np.mean(scene.spec.bounds.extent)) / 2

        def weight(depth):
            return torch.clamp(depth / d_th, max=1.0) ** 2 * (depth > 0)

        print(f"\ns = {spacing} m: N = {len(means)} Gaussians, scale {scale} m")
        for resolution in args.resolutions:
            width, height = (int(x) for x in resolution.split("x"))
            intrinsics = Intrinsics.from_vertical_fov(width, height, 60.0)
            for batch in args.batches:
                c2w = cameras[:batch]
                for name, kwargs in variants:
                    def run():
                        sync()
                        start = time.perf_counter()
                        out = render_variant(name, kwargs, means, opacities, scale, c2w, intrinsics, novelty=novelty,
                                             pixel_weight=weight)
                        sync()
                        return time.perf_counter() - start, out

                    run()  # warm-up
                    timings = []
                    for _ in range(args.repeats):
                        seconds, out = run()
                        timings.append(seconds)
                    meta = out.meta
                    row = dict(
                        variant=":".join([name] + [f"{k}={v}" for k, v in kwargs.items()]),
                        spacing=spacing, n_gaussians=len(means), width=width, height=height, batch=batch,
                        ms_per_view=1e3 * statistics.median(timings) / batch,
                        ms_per_view_min=1e3 * min(timings) / batch,
                        in_frustum_per_view=meta["pairs"] / batch,
                        blended_fragments_per_view=meta["blended"] / batch,
                        generated_fragments_per_view=meta["generated"] / batch,
                        kept_fragments_per_view=meta["kept"] / batch,
                        rounds=meta["rounds"],
                    )
                    rows.append(row)
                    print(f"  {row['variant']:<34} {width:>3}x{height:<3} B={batch:<4} {row['ms_per_view']:7.2f} ms/view"
                          f"  in-frustum {row['in_frustum_per_view']:7.0f}  blended {row['blended_fragments_per_view']:8.0f}"
                          f"  generated {row['generated_fragments_per_view']:8.0f}  rounds {row['rounds']}", flush=True)

        if args.error_views:
            errors += reference_errors(variants, means_np, opacities_np, scale, cameras_np, novelty, weight, spacing,
                                       args.error_views)

    out_path = Path(args.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(dict(
        torch=torch.__version__, device=str(device), threads=torch.get_num_threads(), machine=platform.machine(),
        processor=platform.processor(), clearance=args.clearance, seed=args.seed, rows=rows, errors=errors,
    ), indent=2))
    print(f"\nwrote {out_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
