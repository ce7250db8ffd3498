"""The compiled CPU compositor (numba, ``method="compiled"``, the default on a CPU with numba installed).

Why it exists: the tensor path pays for every (view, Gaussian) pair and every fragment several times
over (gather, sort, cumulative sum, scatter), and about 11 fragments per pixel are blended before a
pixel stops (:mod:`magician.service.render.tensor` docstring). Walking each view's depth-sorted
splats and touching each live pixel of a footprint once does the minimum work: on the castle
benchmark (2 CPU cores) it is several times faster (``bench/render_alternatives.py --variants
front_to_back compiled``). It is optional: without numba, or on CUDA, the tensor path runs.

Per chunk of views, three kernels, each parallel over views:

1. project: the Gaussians of every block that :func:`magician.service.render.project.visible_blocks`
   keeps (torch, shared with the tensor path) are projected and culled exactly as
   :func:`magician.service.render.project.project_gaussians` does, then sorted by (z as float32, index);
2. composite: front to back, one pixel at a time, in float64 transmittance, keeping every blended
   fragment (the contributions need the final depth);
3. resolve: after ``pixel_weight`` (torch) has turned the depth images into weights, the weighted
   contributions, the seen flags and the novelty image.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from magician.schemas import Intrinsics

from .project import RenderCall, jacobian_clamp, visible_blocks
from .settings import _INDEX_BITS, ALPHA_MAX, ALPHA_MIN, LOG_ALPHA_MIN, T_MEDIAN, RenderOutput

try:  # optional: the planner runs without it (tensor path)
    import numba
except ImportError:  # pragma: no cover - exercised only where numba is absent
    numba = None
else:
    # torch's OpenMP threads spin for a while after each torch op; numba's own workqueue threads then
    # fight them for the cores (measured: 2 threads no faster than 1). The "omp" layer loads the
    # libgomp.so.1 torch has already loaded and runs on the same pool. Falls back where it cannot.
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]

AVAILABLE = numba is not None
FRAGMENT_BUDGET = 8_000_000
"""Fragments reserved at once (13 bytes each): views are composited in groups whose worst case fits,
so memory stays bounded however close a Gaussian comes to a camera."""

# numba's workqueue threading layer (the fallback when neither OpenMP nor TBB is there) must not be
# entered from two threads at once, and the daemon plans on --workers threads (a program embedding
# the planner core may use more). Kernels take milliseconds, so one lock costs little.
_KERNEL_LOCK = threading.Lock()


def render_chunk(call: RenderCall, w2c: Tensor) -> tuple[RenderOutput, dict]:
    """Render the b views of ``w2c``; view indices in the output are local to the chunk.
    Returns the output and counters (pairs, candidates, generated, blended).

    Args:
        call: the inputs every chunk of the render call shares; its Gaussians on the CPU.
        w2c: [b, 4, 4] float32 world-to-camera poses of the chunk's views.
    """
    if not AVAILABLE:
        raise RuntimeError("method='compiled' needs numba (pip install numba); use method='front_to_back'")
    if call.gaussians.means.device.type != "cpu":
        raise ValueError("method='compiled' runs on the CPU only; use method='front_to_back' on CUDA")
    splats = _project(call, w2c)
    T, depth, groups = _composite(splats, call.intrinsics, call.settings.t_stop)
    out = _resolve(splats, T, depth, groups, call)
    blended = int(sum(int(g[3].sum()) for g in groups))
    counters = dict(pairs=int(splats.count.sum()), candidates=int(splats.candidates.sum()),
                    generated=int(splats.area.sum()), kept=blended, blended=blended, rounds=len(groups))
    return out, counters


@dataclass
class _Splats:
    """The P splats of b views, each view's slice ``[offset[b], offset[b] + count[b])`` sorted front to
    back, in the kernels' numpy arrays: gaussian [P] int32, z [P] float32, f [P, 6] float64 (u, v,
    conic a, b, c, log opacity), box [P, 4] int32 (x0, x1, y0, y1, inclusive, inside the image);
    offset [b + 1], count [b], area [b] (pixels of the footprint boxes), candidates [b] (pairs that
    reached the exact projection), all int64."""

    gaussian: np.ndarray
    z: np.ndarray
    f: np.ndarray
    box: np.ndarray
    offset: np.ndarray
    count: np.ndarray
    area: np.ndarray
    candidates: np.ndarray


def _project(call: RenderCall, w2c: Tensor) -> _Splats:
    """Kernel 1 over the blocks that :func:`visible_blocks` keeps."""
    intrinsics, settings, gaussians, blocks = call.intrinsics, call.settings, call.gaussians, call.gaussians.blocks
    B, H, W = w2c.shape[0], intrinsics.height, intrinsics.width
    keep = visible_blocks(call, w2c).numpy()
    block_count = blocks.count.numpy()
    candidates = keep.astype(np.int64) @ block_count  # [B] pairs reaching the exact projection
    soff = _offsets(candidates)
    P = int(soff[-1])
    clamp = np.array(jacobian_clamp(intrinsics, settings.fov_clamp))
    camera = np.array([intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy])
    splats = _Splats(np.empty(P, np.int32), np.empty(P, np.float32), np.empty((P, 6), np.float64),
                     np.empty((P, 4), np.int32), soff, np.zeros(B, np.int64), np.zeros(B, np.int64), candidates)
    with _KERNEL_LOCK:
        # Means and opacities in block order, so a block's Gaussians are contiguous in memory.
        _project_views(w2c.to(torch.float64).numpy(), keep, blocks.start.numpy(), block_count, blocks.order.numpy(),
                       gaussians.means.index_select(0, blocks.order).to(torch.float64).numpy(),
                       torch.log(gaussians.opacities.index_select(0, blocks.order)).to(torch.float64).numpy(),
                       gaussians.scale, camera, clamp, H, W, settings.near, settings.max_range, settings.dilation, soff,
                       splats.gaussian, splats.z, splats.f, splats.box, splats.count, splats.area)
    return splats


def _composite(splats: _Splats, intrinsics: Intrinsics, t_stop: float) -> tuple[np.ndarray, np.ndarray, list]:
    """Kernel 2 on groups of views whose worst-case fragments fit :data:`FRAGMENT_BUDGET`.

    Returns T and depth [b, H, W] and per group (first view, end view, fragment offsets, fragment
    counts, pixel, splat, weight, seen)."""
    B, H, W = splats.count.shape[0], intrinsics.height, intrinsics.width
    # Worst case of a view's fragments: every pixel of every footprint box, but no pixel blends more
    # than log(t_stop) / log(1 - 1/255) of them (each multiplies T by at most 1 - 1/255).
    per_pixel = int(math.ceil(math.log(t_stop) / math.log1p(-ALPHA_MIN))) + 1
    bound = np.minimum(splats.area, H * W * per_pixel)
    T = np.ones((B, H, W), np.float32)
    depth = np.zeros((B, H, W), np.float32)
    groups = []
    first = 0
    while first < B:
        last = first + 1
        while last < B and bound[first:last + 1].sum() <= FRAGMENT_BUDGET:
            last += 1
        foff = _offsets(bound[first:last])
        total = int(foff[-1])
        frag_pix, frag_splat = np.empty(total, np.int32), np.empty(total, np.int32)
        frag_w, frag_seen = np.empty(total, np.float32), np.empty(total, np.bool_)
        fcount = np.zeros(last - first, np.int64)
        with _KERNEL_LOCK:
            _composite_views(first, splats.offset, splats.count, splats.z, splats.f, splats.box, H, W, t_stop, foff,
                             T, depth, frag_pix, frag_splat, frag_w, frag_seen, fcount)
        groups.append((first, last, foff, fcount, frag_pix, frag_splat, frag_w, frag_seen))
        first = last
    return T, depth, groups


def _resolve(splats: _Splats, T, depth, groups, call: RenderCall) -> RenderOutput:
    """Kernel 3 after ``call.pixel_weight`` (torch) has weighted the depth images."""
    n_gaussians, novelty, pixel_weight = call.gaussians.means.shape[0], call.novelty, call.pixel_weight
    B, H, W = depth.shape
    P = splats.gaussian.shape[0]
    soff = splats.offset
    depth_t = torch.from_numpy(depth)
    weight_img = (depth_t > 0) if pixel_weight is None else pixel_weight(depth_t)
    weight_img = weight_img.to(torch.float32).contiguous().numpy().reshape(B, H * W)
    has_novelty = novelty is not None
    novelty_np = novelty.to(torch.float32).numpy() if has_novelty else np.zeros(0, np.float32)
    nov_img = np.zeros((B, H, W), np.float32)
    contrib_g, contrib_v = np.empty(P, np.int32), np.empty(P, np.float32)
    seen_g = np.empty(P, np.int32)
    ccount, vcount = np.zeros(B, np.int64), np.zeros(B, np.int64)
    with _KERNEL_LOCK:
        for first, last, foff, fcount, frag_pix, frag_splat, frag_w, frag_seen in groups:
            _resolve_views(first, last, n_gaussians, soff, splats.count, splats.gaussian, foff, fcount, frag_pix,
                           frag_splat, frag_w, frag_seen, weight_img, has_novelty, novelty_np,
                           nov_img.reshape(B, H * W), contrib_g, contrib_v, seen_g, ccount, vcount)
        c_idx = _compact(soff, ccount)
        s_idx = _compact(soff, vcount)
    views = np.arange(B, dtype=np.int64)
    return RenderOutput(
        depth=depth_t, alpha=torch.from_numpy(1.0 - T), novelty=torch.from_numpy(nov_img) if has_novelty else None,
        contrib_view=torch.from_numpy(np.repeat(views, ccount)),
        contrib_gaussian=torch.from_numpy(contrib_g[c_idx].astype(np.int64)),
        contrib_value=torch.from_numpy(contrib_v[c_idx]),
        seen_view=torch.from_numpy(np.repeat(views, vcount)),
        seen_gaussian=torch.from_numpy(seen_g[s_idx].astype(np.int64)),
    )


def _offsets(counts: np.ndarray) -> np.ndarray:
    """[n] counts -> [n + 1] int64 start offsets (the last one is the total)."""
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)


if AVAILABLE:

    @numba.njit(parallel=True, cache=True, nogil=True)
    def _project_views(w2c, keep, block_start, block_count, order, means, log_opacity, scale, camera, clamp, H, W,
                       near, max_range, dilation, soff, splat_g, splat_z, splat_f, splat_box, scount,
                       area):  # pragma: no cover - compiled
        fx, fy, cx, cy = camera[0], camera[1], camera[2], camera[3]
        s2 = scale * scale
        for b in numba.prange(w2c.shape[0]):
            R = w2c[b]
            base = soff[b]
            n = 0
            for k in range(keep.shape[1]):
                if not keep[b, k]:
                    continue
                for slot in range(block_start[k], block_start[k] + block_count[k]):
                    mx, my, mz = means[slot, 0], means[slot, 1], means[slot, 2]
                    z = R[2, 0] * mx + R[2, 1] * my + R[2, 2] * mz + R[2, 3]
                    if not (z > near and z <= max_range):
                        continue
                    x = R[0, 0] * mx + R[0, 1] * my + R[0, 2] * mz + R[0, 3]
                    y = R[1, 0] * mx + R[1, 1] * my + R[1, 2] * mz + R[1, 3]
                    inv_z = 1.0 / z
                    tx, ty = x * inv_z, y * inv_z
                    u, v = fx * tx + cx, fy * ty + cy
                    tx = min(max(tx, clamp[0]), clamp[1])
                    ty = min(max(ty, clamp[2]), clamp[3])
                    s2_z2 = s2 * inv_z * inv_z
                    sxx = s2_z2 * fx * fx * (1.0 + tx * tx) + dilation
                    syy = s2_z2 * fy * fy * (1.0 + ty * ty) + dilation
                    sxy = s2_z2 * fx * fy * tx * ty
                    lo = log_opacity[slot]
                    cutoff = 2.0 * (lo - LOG_ALPHA_MIN)
                    if cutoff <= 0.0:
                        continue
                    hu = math.sqrt(cutoff * sxx) + 1e-3
                    hv = math.sqrt(cutoff * syy) + 1e-3
                    x0 = max(math.ceil(u - hu - 0.5), 0.0)
                    x1 = min(math.floor(u + hu - 0.5), W - 1.0)
                    y0 = max(math.ceil(v - hv - 0.5), 0.0)
                    y1 = min(math.floor(v + hv - 0.5), H - 1.0)
                    if x0 > x1 or y0 > y1:
                        continue
                    inv_det = 1.0 / (sxx * syy - sxy * sxy)
                    i = base + n
                    splat_g[i] = order[slot]
                    splat_z[i] = z
                    splat_f[i, 0], splat_f[i, 1] = u, v
                    splat_f[i, 2], splat_f[i, 3], splat_f[i, 4] = syy * inv_det, -sxy * inv_det, sxx * inv_det
                    splat_f[i, 5] = lo
                    splat_box[i, 0], splat_box[i, 1] = int(x0), int(x1)
                    splat_box[i, 2], splat_box[i, 3] = int(y0), int(y1)
                    n += 1
            scount[b] = n
            # Front to back by z as float32, ties by Gaussian index (the tensor path's order): z > 0,
            # so its IEEE-754 bits order like z, and the key is unique.
            key = (splat_z[base:base + n].view(np.int32).astype(np.int64) << _INDEX_BITS) | splat_g[base:base + n]
            perm = _bucket_argsort(splat_z[base:base + n], key) + base
            splat_g[base:base + n] = splat_g[perm]
            splat_z[base:base + n] = splat_z[perm]
            splat_f[base:base + n] = splat_f[perm]
            splat_box[base:base + n] = splat_box[perm]
            total = 0
            for i in range(base, base + n):
                total += (splat_box[i, 1] - splat_box[i, 0] + 1) * (splat_box[i, 3] - splat_box[i, 2] + 1)
            area[b] = total

    @numba.njit(parallel=True, cache=True, nogil=True)
    def _composite_views(first, soff, scount, splat_z, splat_f, splat_box, H, W, t_stop, foff, T_out, depth_out,
                         frag_pix, frag_splat, frag_w, frag_seen, fcount):  # pragma: no cover - compiled
        for k in numba.prange(foff.shape[0] - 1):
            b = first + k
            T = np.ones(H * W, np.float64)
            depth = np.zeros(H * W, np.float32)
            live = np.ones(H * W, np.bool_)
            n_live = H * W
            out = foff[k]
            for p in range(soff[b], soff[b] + scount[b]):
                if n_live == 0:
                    break
                x0, x1, y0, y1 = splat_box[p, 0], splat_box[p, 1], splat_box[p, 2], splat_box[p, 3]
                pu, pv, a, bxy, c, lo = (splat_f[p, 0], splat_f[p, 1], splat_f[p, 2], splat_f[p, 3], splat_f[p, 4],
                                         splat_f[p, 5])
                for y in range(y0, y1 + 1):
                    dy = y + 0.5 - pv
                    for x in range(x0, x1 + 1):
                        i = y * W + x
                        if not live[i]:
                            continue
                        dx = x + 0.5 - pu
                        e = lo - 0.5 * (a * dx * dx + 2.0 * bxy * dx * dy + c * dy * dy)
                        if e < LOG_ALPHA_MIN:
                            continue
                        alpha = min(ALPHA_MAX, math.exp(e))
                        T_before = T[i]
                        T_after = T_before * (1.0 - alpha)
                        if T_after < t_stop:  # the pixel is done; this fragment is not blended
                            live[i] = False
                            n_live -= 1
                            continue
                        frag_pix[out] = i
                        frag_splat[out] = p - soff[b]
                        frag_w[out] = alpha * T_before
                        frag_seen[out] = T_before > T_MEDIAN
                        if T_before > T_MEDIAN:
                            depth[i] = splat_z[p]
                        T[i] = T_after
                        out += 1
            fcount[k] = out - foff[k]
            for y in range(H):
                for x in range(W):
                    T_out[b, y, x] = T[y * W + x]
                    depth_out[b, y, x] = depth[y * W + x]

    @numba.njit(parallel=True, cache=True, nogil=True)
    def _resolve_views(first, last, n_gaussians, soff, scount, splat_g, foff, fcount, frag_pix, frag_splat, frag_w, frag_seen,
                       weight_img, has_novelty, novelty, nov_img, contrib_g, contrib_v, seen_g, ccount,
                       vcount):  # pragma: no cover - compiled
        for k in numba.prange(last - first):
            b = first + k
            n = scount[b]
            value = np.zeros(n, np.float64)
            hit = np.zeros(n, np.bool_)
            seen = np.zeros(n, np.bool_)
            for f in range(foff[k], foff[k] + fcount[k]):
                s, i = frag_splat[f], frag_pix[f]
                w = frag_w[f]
                value[s] += weight_img[b, i] * w
                hit[s] = True
                if frag_seen[f]:
                    seen[s] = True
                if has_novelty:
                    nov_img[b, i] += novelty[splat_g[soff[b] + s]] * w
            # Sparse outputs sorted by Gaussian index within the view: a scan over all N indices costs
            # less than sorting the view's few thousand (numba's sorts are several times numpy's).
            slot = np.full(n_gaussians, -1, np.int32)
            for j in range(n):
                if hit[j]:
                    slot[splat_g[soff[b] + j]] = j
            nc = nv = 0
            for g in range(n_gaussians):
                j = slot[g]
                if j < 0:
                    continue
                contrib_g[soff[b] + nc] = g
                contrib_v[soff[b] + nc] = value[j]
                nc += 1
                if seen[j]:
                    seen_g[soff[b] + nv] = g
                    nv += 1
            ccount[b] = nc
            vcount[b] = nv

    @numba.njit(cache=True, nogil=True)
    def _bucket_argsort(z, key):  # pragma: no cover - compiled
        """Permutation sorting ``key`` [n] int64 (unique), where ``z`` [n] > 0 is monotone in it: one
        bucket per element by z, then insertion sort by key within a bucket. Expected O(n); numba's
        own argsort is ~6x slower than numpy's and was most of the projection time."""
        n = z.shape[0]
        perm = np.empty(n, np.int64)
        if n == 0:
            return perm
        lo, hi = z.min(), z.max()
        scale = (n - 1) / (hi - lo) if hi > lo else 0.0
        start = np.zeros(n + 1, np.int64)
        bucket = np.empty(n, np.int64)
        for i in range(n):
            bucket[i] = min(n - 1, int((z[i] - lo) * scale))
            start[bucket[i] + 1] += 1
        for k in range(n):
            start[k + 1] += start[k]
        fill = start[:n].copy()
        for i in range(n):
            perm[fill[bucket[i]]] = i
            fill[bucket[i]] += 1
        for k in range(n):
            for i in range(start[k] + 1, start[k + 1]):
                item = perm[i]
                j = i - 1
                while j >= start[k] and key[perm[j]] > key[item]:
                    perm[j + 1] = perm[j]
                    j -= 1
                perm[j + 1] = item
        return perm

    @numba.njit(cache=True, nogil=True)
    def _compact(offsets, count):  # pragma: no cover - compiled
        keep = np.empty(count.sum(), np.int64)
        j = 0
        for k in range(count.shape[0]):
            for i in range(offsets[k], offsets[k] + count[k]):
                keep[j] = i
                j += 1
        return keep
