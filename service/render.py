"""Batched renderer of isotropic "Imagined Gaussians" for the planner (DESIGN §6.5).

One functional entry point, :func:`render_batch`: tensors in, tensors out, batched over cameras,
CPU or CUDA (every tensor is created on ``means.device``). Two implementations of the same
semantics: the tensor path here (pure torch, any device) and the compiled CPU path of
:mod:`magician.service.render_compiled` (numba), which ``method="auto"`` picks on a CPU: on the
castle benchmark (2 cores) it renders a plan's views about 4x faster (bench/plan_latency.py). ``tests/reference_renderer.py`` is the slow
literal implementation of the same semantics and ``tests/test_render.py`` compares the two.

Semantics (exact; the reference implements them literally)
----------------------------------------------------------
Gaussian i has centre ``mu_i`` (world metres), opacity ``o_i`` and the shared isotropic world std
``scale``. For each view b, ``w2c = inverse(c2w[b])`` and ``p = w2c @ [mu, 1] = (x, y, z)`` in the
OpenCV camera frame (+X right, +Y down, +Z forward).

* Culling: i is dropped from view b if ``z <= near``, ``z > max_range``, or its footprint (below) has
  no pixel centre inside the image.
* Projection: ``u = fx x/z + cx``, ``v = fy y/z + cy``; pixel (px, py) has its centre at
  (px + 0.5, py + 0.5). 2-D covariance by the EWA Jacobian
  ``J = [[fx/z, 0, -fx tx/z], [0, fy/z, -fy ty/z]]`` with ``(tx, ty) = (x/z, y/z)`` clamped to the
  image's angular extent widened ``fov_clamp`` times (1.3, the clamp of 3DGS / RaDe-GS
  ``computeCov2D``; ``None`` disables it): ``Sigma2D = scale^2 J J^T + dilation I``. The clamp
  matters: without it a Gaussian just in front of the camera plane but far to the side gets an
  ellipse (the ``x^2/z^2`` term) that spans the whole image although its 3-D extent is outside the
  frustum. No opacity compensation for the dilation.
* ``alpha_i(p) = min(0.99, o_i exp(-0.5 d^T Sigma2D^-1 d))``, ``d = pixel centre - (u, v)``; alphas
  below 1/255 are skipped (the footprint is the set of pixels where alpha >= 1/255).
* Front to back in the order of z (ties by Gaussian index); T = 1 at first. For each Gaussian in
  order: skip it if its alpha is skipped; if ``T (1 - alpha) < t_stop`` the pixel is done (this
  Gaussian is not blended and nothing after it is); else blend with weight ``alpha T`` and
  ``T *= 1 - alpha``. (So T never falls below ``t_stop``: a pixel ends on the first Gaussian whose
  alpha would take it there, as in 3DGS, whose ``t_stop`` is 1e-4, the default here.)
* Per pixel: median depth ``D`` = z of the last Gaussian blended while the T before it was > 0.5
  (0 when nothing was blended); ``alpha = 1 - T_final``; novelty ``I = sum_i n_i alpha_i T_i`` for a
  per-Gaussian ``novelty`` vector (no background term: leftover transmittance is not novel).
* Per (view, Gaussian), sparse: contribution ``c_i(b) = sum_p W_b(p) alpha_i(p) T_i(p)`` with
  ``W = pixel_weight(D)`` computed after compositing (default ``D > 0``), listed for every Gaussian
  blended at least once in view b; "seen" = blended at some pixel with T before it > 0.5. Hence
  ``sum_p W(p) I(p) == sum_i n_i c_i(b)`` for every view.

Algorithm of the tensor path (``method="front_to_back"``, the default on CUDA)
----------------------------------------------------------------------------
1. :func:`project_gaussians`: Gaussians are grouped into spatial blocks; a block is dropped for a
   view when its bounding sphere fails the near/far planes or four conservative side planes (the
   footprint's worst-case half-width is linear in z, so "footprint touches the image" implies a
   plane inequality). Surviving (view, Gaussian) pairs get the exact projection, conic, footprint
   bounding box and cull, then one sort on the unique key (view, z bits, Gaussian index).
2. :func:`composite_front_to_back`: all views advance in lockstep through their depth-sorted lists in
   windows of ``chunk`` ranks (growing by ``growth`` per round). Before a window, a Gaussian whose
   footprint box holds no live pixel (a summed-area table of the per-pixel "not done" mask) is culled:
   exact, because a done pixel takes no more Gaussians. Survivors emit fragments over dense
   ``K x K`` patches (K in :data:`PATCH_SIDES`, larger boxes pixel by pixel); fragments with
   alpha >= 1/255 at live pixels are sorted by (pixel, depth rank) and composited with a segmented
   log-space cumulative sum (float64), which keeps the stop rule exact because T only decreases
   along a pixel. Work scales with fragments in front of the stop, not with depth complexity.
3. :func:`resolve_outputs`: depth, alpha, novelty images and the sparse contributions from the
   blended fragments.

``method="tiles"`` (:func:`magician.service.render_tiles.composite_tiles`) is the 3DGS-style alternative kept for the benchmark:
(Gaussian, 4x4 tile) pairs, per-tile lists in depth order, 16 Gaussians per tile per round, dense
cumprod; a tile stops when all its pixels are done. Both are exact; on the castle benchmark (2 CPU
cores) front-to-back is faster at 57 x 32 and with more Gaussians (its work follows the fragments in
front of the stop, the tiles' the depth complexity of a tile), tiles are up to ~15 % faster at
114 x 64 with 1 m spacing. Either way the cost is bound by the number of blended fragments, which
the stop rule makes large: a pixel ends only on a Gaussian whose alpha would take T below 1e-4, so
it lingers at T ~ 1e-3 collecting faint fragments (about 12 blended fragments per pixel at 57 x 32,
45 % of them with weight < 1e-3). ``torch.compile`` of the dense kernels was measured slower than
eager on this CPU and is not offered.

Precision: float32 throughout, except the camera inversion and the running log-transmittance sum
(float64). Device: every tensor is created on ``means.device``; the tensor path has no CPU-only code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Optional

import torch
from torch import Tensor

from magician.schemas import Intrinsics

ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
LOG_ALPHA_MIN = math.log(ALPHA_MIN)
T_STOP = 1e-4
T_MEDIAN = 0.5
LOG_T_MEDIAN = math.log(T_MEDIAN)
PATCH_SIDES = (2, 4, 8, 16)
"""Side lengths of the dense fragment patches; a footprint box of side <= K uses the K x K patch."""
PAD = PATCH_SIDES[-1]
"""Canvas padding (right and bottom, pixels): a patch that starts inside the image stays inside the
padded canvas, where padding pixels are never live, so no per-fragment bounds test is needed."""
_VIEW_BITS, _Z_BITS, _INDEX_BITS = 9, 31, 23  # sort key (view, z, Gaussian index) in 63 bits
METHODS = ("front_to_back", "tiles", "compiled")
"""Compositors; ``method="auto"`` (the default) is ``compiled`` on a CPU with numba installed, else
``front_to_back``."""


@dataclass
class RenderOutput:
    """What :func:`render_batch` returns for B views of an H x W image.

    depth: [B, H, W] median depth (view-space z, metres), 0 where nothing was blended.
    alpha: [B, H, W] accumulated opacity 1 - T_final.
    novelty: [B, H, W] novelty image, or None when no novelty vector was given.
    contrib_view, contrib_gaussian: [M] int64, the (view, Gaussian) pairs blended at least once,
        unique and sorted by (view, Gaussian); contrib_value: [M] float32, c_i(b).
    seen_view, seen_gaussian: [S] int64, the pairs blended with T before > 0.5, sorted likewise.
    meta: counters summed over view chunks (pairs, fragments, rounds, ...), for benchmarks.
    """

    depth: Tensor
    alpha: Tensor
    novelty: Optional[Tensor]
    contrib_view: Tensor
    contrib_gaussian: Tensor
    contrib_value: Tensor
    seen_view: Tensor
    seen_gaussian: Tensor
    meta: dict = field(default_factory=dict)


def render_batch(
    means: Tensor,
    opacities: Tensor,
    scale: float,
    c2w: Tensor,
    intrinsics: Intrinsics,
    *,
    novelty: Optional[Tensor] = None,
    pixel_weight: Optional[Callable[[Tensor], Tensor]] = None,
    near: float = 0.1,
    max_range: float = math.inf,
    dilation: float = 0.3,
    fov_clamp: Optional[float] = 1.3,
    t_stop: float = T_STOP,
    method: str = "auto",
    view_chunk: int = 64,
    chunk: int = 128,
    growth: float = 1.25,
    blocks: Optional["GaussianBlocks"] = None,
) -> RenderOutput:
    """Render B views of N isotropic Gaussians (semantics in the module docstring).

    Parameters
    ----------
    means: [N, 3] world centres, metres. Their device is the device of every output.
    opacities: [N] in (0, 1].
    scale: the shared world-space std of every Gaussian, metres.
    c2w: [B, 4, 4] camera-to-world poses (OpenCV camera axes).
    intrinsics: pinhole camera of every view; the image is ``height x width``.
    novelty: [N] optional per-Gaussian novelty n_i; gives the ``novelty`` image.
    pixel_weight: optional ``W = pixel_weight(depth)``, [b, H, W] -> [b, H, W], applied to the
        median depth of each chunk of at most ``view_chunk`` views; default ``(depth > 0)``.
    near, max_range: view-space z limits, metres (culled if ``z <= near`` or ``z > max_range``).
    dilation: added to the 2-D covariance diagonal, pixels^2 (the 3DGS low-pass filter).
    fov_clamp: widening of the image's angular extent at which the EWA Jacobian is clamped
        (3DGS uses 1.3); None for the unclamped Jacobian.
    t_stop: early-termination transmittance in (0, 0.5) (3DGS: 1e-4; see the module docstring).
    method: "auto" (default: "compiled" on a CPU with numba, else "front_to_back"), "front_to_back"
        (tensor passes, any device), "tiles" (the 3DGS-style alternative) or "compiled" (numba, CPU;
        :mod:`magician.service.render_compiled`).
    view_chunk: views rendered together; bounds memory (castle benchmark, 300 views: peak RSS
        growth 110-430 MB with 64, from 57 x 32 at 1 m spacing to 114 x 64 at 0.7 m).
    chunk, growth: depth-rank window of the first front-to-back round and its growth per round.
    blocks: :func:`gaussian_blocks` of these means, opacities and scale, when the caller renders the
        same Gaussians many times (the planner: once per search step); built here otherwise.
    """
    if method == "auto":
        method = resolve_method(means.device)
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected 'auto' or one of {METHODS}")
    if not 0.0 < t_stop < T_MEDIAN:
        raise ValueError(f"t_stop must be in (0, {T_MEDIAN}), got {t_stop}")
    if not 1 <= view_chunk <= 1 << _VIEW_BITS:
        raise ValueError(f"view_chunk must be in [1, {1 << _VIEW_BITS}], got {view_chunk}")
    device = means.device
    means = means.to(torch.float32).reshape(-1, 3)
    n_gaussians = means.shape[0]
    if n_gaussians >= 1 << _INDEX_BITS:
        raise ValueError(f"at most {(1 << _INDEX_BITS) - 1} Gaussians per call, got {n_gaussians}")
    opacities = opacities.to(device=device, dtype=torch.float32).reshape(n_gaussians)
    if novelty is not None:
        novelty = novelty.to(device=device, dtype=torch.float32).reshape(n_gaussians)
    c2w = c2w.to(device=device).reshape(-1, 4, 4)
    # Invert in float64 so near-the-camera Gaussians do not inherit float32 inversion error.
    w2c = torch.linalg.inv(c2w.to(torch.float64)).to(torch.float32)
    if blocks is None:
        blocks = gaussian_blocks(means, opacities, scale)
    H, W = intrinsics.height, intrinsics.width

    # Canvas pixel indices are int32: keep a chunk's padded canvas below 2^31 pixels.
    view_chunk = max(1, min(view_chunk, (2**31 - 1) // ((H + PAD) * (W + PAD))))
    parts: list[RenderOutput] = []
    meta: dict = {}
    for first in range(0, w2c.shape[0], view_chunk):
        views = w2c[first:first + view_chunk]
        if method == "compiled":
            from .render_compiled import render_chunk  # imports this module

            part, counters = render_chunk(means, opacities, scale, views, intrinsics, blocks, novelty=novelty,
                                          pixel_weight=pixel_weight, near=near, max_range=max_range,
                                          dilation=dilation, fov_clamp=fov_clamp, t_stop=t_stop)
        else:
            part, counters = _render_chunk_tensors(means, opacities, scale, views, intrinsics, blocks, method,
                                                   novelty=novelty, pixel_weight=pixel_weight, near=near,
                                                   max_range=max_range, dilation=dilation, fov_clamp=fov_clamp,
                                                   t_stop=t_stop, chunk=chunk, growth=growth)
        part.contrib_view += first
        part.seen_view += first
        parts.append(part)
        for key, value in counters.items():
            meta[key] = meta.get(key, 0) + value
    if not parts:  # B = 0
        empty_i = torch.zeros(0, dtype=torch.int64, device=device)
        empty_img = torch.zeros(0, H, W, device=device)
        return RenderOutput(empty_img, empty_img.clone(), None if novelty is None else empty_img.clone(),
                            empty_i, empty_i.clone(), torch.zeros(0, device=device), empty_i.clone(),
                            empty_i.clone(), meta)
    cat = lambda name: torch.cat([getattr(p, name) for p in parts])  # noqa: E731
    return RenderOutput(
        depth=cat("depth"), alpha=cat("alpha"), novelty=None if novelty is None else cat("novelty"),
        contrib_view=cat("contrib_view"), contrib_gaussian=cat("contrib_gaussian"),
        contrib_value=cat("contrib_value"), seen_view=cat("seen_view"), seen_gaussian=cat("seen_gaussian"),
        meta=meta,
    )


def _render_chunk_tensors(means, opacities, scale, views, intrinsics, blocks, method, *, novelty, pixel_weight,
                          near, max_range, dilation, fov_clamp, t_stop, chunk, growth) -> tuple[RenderOutput, dict]:
    """One chunk of views by the tensor path: project, composite (front to back or tiles), resolve."""
    H, W = intrinsics.height, intrinsics.width
    splats = project_gaussians(means, opacities, scale, views, intrinsics, blocks,
                               near=near, max_range=max_range, dilation=dilation, fov_clamp=fov_clamp)
    if method == "front_to_back":
        canvas, fragments, counters = composite_front_to_back(splats, views.shape[0], H, W, t_stop=t_stop,
                                                              chunk=chunk, growth=growth)
    else:
        from .render_tiles import composite_tiles  # the benchmark's alternative; imports this module

        canvas, fragments, counters = composite_tiles(splats, views.shape[0], H, W, t_stop=t_stop)
    part = resolve_outputs(splats, canvas, fragments, means.shape[0], H, W, novelty, pixel_weight)
    counters.update(pairs=splats.z.numel(), candidates=splats.n_candidates, blended=fragments.pixel.numel())
    return part, counters


def resolve_method(device: torch.device) -> str:
    """What ``method="auto"`` means on ``device``: the compiled compositor where it runs (a CPU with
    numba installed), else the tensor one."""
    if torch.device(device).type == "cpu":
        from .render_compiled import AVAILABLE

        if AVAILABLE:
            return "compiled"
    return "front_to_back"


def warm_up_renderer(device: torch.device) -> str:
    """Render one Gaussian in one tiny view with ``method="auto"`` on ``device`` (compiles or loads the
    numba kernels, initialises CUDA); returns the method ``auto`` uses there."""
    camera = Intrinsics(width=8, height=6, fx=6.0, fy=6.0, cx=4.0, cy=3.0)
    means = torch.tensor([[0.0, 0.0, 3.0]], device=device)
    render_batch(means, torch.tensor([0.9], device=device), 0.3, torch.eye(4, device=device)[None], camera,
                 novelty=torch.ones(1, device=device))
    return resolve_method(device)


# --------------------------------------------------------------------------------------------------
# Stage 1: project and cull


@dataclass
class GaussianBlocks:
    """The Gaussians grouped by a cubic grid cell, for frustum culling a block at a time.

    order: [N] int64 Gaussian indices grouped by block; block k holds
        ``order[start[k] : start[k] + count[k]]``.
    start, count: [K] int64.
    centre: [K, 3] centre of each block's bounding box, metres; radius: [K] its half-diagonal.
    max_cutoff: 2 ln(255 max o), the widest footprint cut-off (in units of Mahalanobis distance^2).
    """

    order: Tensor
    start: Tensor
    count: Tensor
    centre: Tensor
    radius: Tensor
    max_cutoff: float


def gaussian_blocks(means: Tensor, opacities: Tensor, scale: float) -> GaussianBlocks:
    """The culling blocks :func:`render_batch` uses for N Gaussians ([N, 3] means, [N] opacities) of
    std ``scale``; pass them back as ``render_batch(..., blocks=)`` to render them again."""
    return build_blocks(means.to(torch.float32).reshape(-1, 3), opacities.to(torch.float32).reshape(-1), cell=8.0 * scale)


def build_blocks(means: Tensor, opacities: Tensor, cell: float) -> GaussianBlocks:
    """Group ``means`` [N, 3] by cubic cells of edge ``cell`` metres (about 50 Gaussians each on a
    lattice of spacing 2 x scale when ``cell = 8 x scale``)."""
    device = means.device
    if means.shape[0] == 0:
        z = torch.zeros(0, dtype=torch.int64, device=device)
        return GaussianBlocks(z, z, z, torch.zeros(0, 3, device=device), torch.zeros(0, device=device), 0.0)
    extent = float((means.max(0).values - means.min(0).values).max())
    cell = max(cell, extent / 1000.0, 1e-6)  # at most ~1000 cells a side: the key fits int64
    cells = torch.floor(means / cell).to(torch.int64)
    cells -= cells.min(0).values
    dims = cells.max(0).values + 1
    key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    key, order = torch.sort(key, stable=True)
    _, count = torch.unique_consecutive(key, return_counts=True)
    start = torch.cumsum(count, 0) - count
    grouped = means.index_select(0, order)
    lo = torch.segment_reduce(grouped, "min", lengths=count, axis=0)
    hi = torch.segment_reduce(grouped, "max", lengths=count, axis=0)
    max_cutoff = 2.0 * math.log(255.0 * max(float(opacities.max()), 1e-12))
    return GaussianBlocks(order, start, count, (lo + hi) / 2, torch.linalg.norm(hi - lo, dim=1) / 2, max_cutoff)


@dataclass
class Splats:
    """The P (view, Gaussian) pairs that survive culling, sorted by (view, z, Gaussian index).

    view, gaussian: [P] int64. z: [P] view-space depth, metres. u, v: [P] projected centre, pixels.
    conic: [P, 3] (a, b, c) of Sigma2D^-1, so the Mahalanobis distance^2 is a dx^2 + 2 b dx dy + c dy^2.
    log_opacity: [P]. bbox: [P, 4] int32 inclusive pixel box x0, x1, y0, y1 of the footprint,
    clipped to the image. view_start, view_count: [B] int64, each view's slice of the pairs.
    n_candidates: pairs that reached the exact projection (after block culling).
    """

    view: Tensor
    gaussian: Tensor
    z: Tensor
    u: Tensor
    v: Tensor
    conic: Tensor
    log_opacity: Tensor
    bbox: Tensor
    view_start: Tensor
    view_count: Tensor
    n_candidates: int


def visible_blocks(
    scale: float,
    w2c: Tensor,
    intrinsics: Intrinsics,
    blocks: GaussianBlocks,
    *,
    near: float,
    max_range: float,
    dilation: float,
    fov_clamp: Optional[float],
) -> Tensor:
    """[B, K] bool: block k may hold a Gaussian whose footprint reaches view b (conservative)."""
    fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    W, H = intrinsics.width, intrinsics.height
    R, t = w2c[:, :3, :3], w2c[:, :3, 3]
    # A pair can only reach the image if u + h_u >= 0, u - h_u <= W (same in v), where
    # the footprint half-width h_u = sqrt(cutoff Sigma_uu) <= (a0 + a1 z) / z with the clamped
    # Jacobian; times z > 0 these are linear in (x, y, z): planes, tested on each block's sphere.
    centre = torch.einsum("bij,kj->bki", R, blocks.centre) + t[:, None, :]  # [B, K, 3] camera frame
    bx, by, bz = centre.unbind(-1)
    r = blocks.radius[None, :]
    keep = (bz + r > near) & (bz - r <= max_range)
    if fov_clamp is not None and blocks.max_cutoff > 0:
        lim_x = max(abs(-(fov_clamp - 1) / 2 * W - cx), abs((fov_clamp + 1) / 2 * W - cx)) / fx
        lim_y = max(abs(-(fov_clamp - 1) / 2 * H - cy), abs((fov_clamp + 1) / 2 * H - cy)) / fy
        root_cut = math.sqrt(blocks.max_cutoff)
        a1 = root_cut * math.sqrt(max(dilation, 0.0))
        for f, c, size, lim, coord in ((fx, cx, W, lim_x, bx), (fy, cy, H, lim_y, by)):
            a0 = root_cut * scale * f * math.sqrt(1.0 + lim * lim)
            # u + h_u >= 0:  f x + (c + a1) z + a0 >= 0;  u - h_u <= size:  -f x + (size - c + a1) z + a0 >= 0
            for sign, offset in ((1.0, c + a1), (-1.0, size - c + a1)):
                keep &= sign * f * coord + offset * bz + a0 + math.hypot(f, offset) * r >= 0
    return keep


def project_gaussians(
    means: Tensor,
    opacities: Tensor,
    scale: float,
    w2c: Tensor,
    intrinsics: Intrinsics,
    blocks: GaussianBlocks,
    *,
    near: float,
    max_range: float,
    dilation: float,
    fov_clamp: Optional[float],
) -> Splats:
    """Project N Gaussians ([N, 3] ``means``, [N] ``opacities``) into B views (``w2c`` [B, 4, 4])."""
    device = means.device
    B = w2c.shape[0]
    fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    W, H = intrinsics.width, intrinsics.height

    keep = visible_blocks(scale, w2c, intrinsics, blocks, near=near, max_range=max_range, dilation=dilation,
                          fov_clamp=fov_clamp)
    pair_view, pair_block = keep.nonzero(as_tuple=True)
    counts = blocks.count.index_select(0, pair_block)
    rep = torch.repeat_interleave(counts)
    first = torch.cumsum(counts, 0) - counts
    slot = blocks.start.index_select(0, pair_block).index_select(0, rep) + (
        torch.arange(rep.numel(), device=device) - first.index_select(0, rep))
    gaussian = blocks.order.index_select(0, slot)
    view = pair_view.index_select(0, rep)
    n_candidates = gaussian.numel()

    # Exact projection of the candidate pairs.
    mu = means.index_select(0, gaussian)
    Rt = w2c[:, :3, :].reshape(B, 12).index_select(0, view)
    x = Rt[:, 0] * mu[:, 0] + Rt[:, 1] * mu[:, 1] + Rt[:, 2] * mu[:, 2] + Rt[:, 3]
    y = Rt[:, 4] * mu[:, 0] + Rt[:, 5] * mu[:, 1] + Rt[:, 6] * mu[:, 2] + Rt[:, 7]
    z = Rt[:, 8] * mu[:, 0] + Rt[:, 9] * mu[:, 1] + Rt[:, 10] * mu[:, 2] + Rt[:, 11]
    z_ok = (z > near) & (z <= max_range)
    z = torch.where(z_ok, z, 1.0)  # keeps the arithmetic finite; these pairs are dropped below
    inv_z = 1.0 / z
    tx, ty = x * inv_z, y * inv_z
    u = fx * tx + cx
    v = fy * ty + cy
    if fov_clamp is not None:
        tx = tx.clamp(-((fov_clamp - 1) / 2 * W + cx) / fx, ((fov_clamp + 1) / 2 * W - cx) / fx)
        ty = ty.clamp(-((fov_clamp - 1) / 2 * H + cy) / fy, ((fov_clamp + 1) / 2 * H - cy) / fy)
    s2_z2 = (scale * scale) * inv_z * inv_z
    sxx = s2_z2 * (fx * fx) * (1.0 + tx * tx) + dilation
    syy = s2_z2 * (fy * fy) * (1.0 + ty * ty) + dilation
    sxy = s2_z2 * (fx * fy) * (tx * ty)
    log_o = torch.log(opacities.index_select(0, gaussian))
    # alpha >= 1/255  <=>  Mahalanobis^2 <= cutoff; the box of that ellipse has half-widths
    # sqrt(cutoff Sigma_uu), sqrt(cutoff Sigma_vv). Widened by 1e-3 px: the alpha test decides anyway.
    cutoff = (2.0 * (log_o - LOG_ALPHA_MIN)).clamp_min(0.0)
    hu = torch.sqrt(cutoff * sxx) + 1e-3
    hv = torch.sqrt(cutoff * syy) + 1e-3
    x0 = torch.ceil(u - hu - 0.5).clamp_min(0)
    x1 = torch.floor(u + hu - 0.5).clamp_max(W - 1)
    y0 = torch.ceil(v - hv - 0.5).clamp_min(0)
    y1 = torch.floor(v + hv - 0.5).clamp_max(H - 1)
    ok = (z_ok & (x0 <= x1) & (y0 <= y1) & (cutoff > 0)).nonzero().squeeze(1)

    view, gaussian, z = view.index_select(0, ok), gaussian.index_select(0, ok), z.index_select(0, ok)
    inv_det = 1.0 / (sxx * syy - sxy * sxy).index_select(0, ok)
    conic = torch.stack([syy.index_select(0, ok), -sxy.index_select(0, ok), sxx.index_select(0, ok)], 1)
    conic *= inv_det[:, None]
    bbox = torch.stack([x0, x1, y0, y1], 1).index_select(0, ok).to(torch.int32)
    # One sort on a unique key: z > 0, so its IEEE-754 bits order like z.
    key = (view << (_Z_BITS + _INDEX_BITS)) | (z.view(torch.int32).to(torch.int64) << _INDEX_BITS) | gaussian
    order = torch.sort(key).indices
    view = view.index_select(0, order)
    count = torch.bincount(view, minlength=B)
    return Splats(
        view=view, gaussian=gaussian.index_select(0, order), z=z.index_select(0, order),
        u=u.index_select(0, ok).index_select(0, order), v=v.index_select(0, ok).index_select(0, order),
        conic=conic.index_select(0, order), log_opacity=log_o.index_select(0, ok).index_select(0, order),
        bbox=bbox.index_select(0, order), view_start=torch.cumsum(count, 0) - count, view_count=count,
        n_candidates=n_candidates,
    )


# --------------------------------------------------------------------------------------------------
# Stage 2: composite


@dataclass
class Canvas:
    """Per-pixel compositing state of B views on a canvas padded by :data:`PAD` right and bottom.

    Flat index of pixel (x, y) of view b: ``(b * (H + PAD) + y) * (W + PAD) + x``.
    T: transmittance; depth: median depth so far; live: pixel inside the image and not done.
    """

    T: Tensor
    depth: Tensor
    live: Tensor
    H: int
    W: int

    @classmethod
    def blank(cls, B: int, H: int, W: int, device: torch.device) -> "Canvas":
        live = torch.zeros(B, H + PAD, W + PAD, dtype=torch.bool, device=device)
        live[:, :H, :W] = True
        n = live.numel()
        return cls(torch.ones(n, device=device), torch.zeros(n, device=device), live.view(-1), H, W)

    def crop(self, flat: Tensor) -> Tensor:
        """[B * (H + PAD) * (W + PAD)] -> [B, H, W]."""
        return flat.view(-1, self.H + PAD, self.W + PAD)[:, :self.H, :self.W]


@dataclass
class Fragments:
    """Blended fragments: pixel [F] int32 canvas index, pair [F] int32 index into Splats,
    weight [F] alpha * T before, seen [F] bool (T before > 0.5)."""

    pixel: Tensor
    pair: Tensor
    weight: Tensor
    seen: Tensor

    @classmethod
    def cat(cls, parts: list[tuple[Tensor, Tensor, Tensor, Tensor]], device: torch.device) -> "Fragments":
        if not parts:
            i = torch.zeros(0, dtype=torch.int32, device=device)
            return cls(i, i.clone(), torch.zeros(0, device=device), torch.zeros(0, dtype=torch.bool, device=device))
        return cls(*(torch.cat(column) for column in zip(*parts)))


def composite_front_to_back(
    splats: Splats, B: int, H: int, W: int, *, t_stop: float = T_STOP, chunk: int = 128, growth: float = 1.25
) -> tuple[Canvas, Fragments, dict]:
    """Composite B views' depth-sorted splats (H x W images) in lockstep windows of depth ranks.

    Returns the final canvas, the blended fragments and counters. The blended fragments are kept
    until :func:`resolve_outputs` needs the final depth (13 bytes each; about 22k per 57 x 32 view
    and 85k per 114 x 64 view of the castle benchmark).
    """
    device = splats.z.device
    canvas = Canvas.blank(B, H, W, device)
    Hp, Wp = H + PAD, W + PAD
    view32 = splats.view.to(torch.int32)
    bbox = splats.bbox
    corner_pixel = (view32 * Hp + bbox[:, 2]) * Wp + bbox[:, 0]
    patches = {}
    for K in PATCH_SIDES:
        o = torch.arange(K, device=device)
        patches[K] = (o.to(torch.float32) + 0.5, (o[:, None] * Wp + o[None, :]).reshape(-1).to(torch.int32))
    # Summed-area table of live pixels, one zero row and column in front.
    area = torch.zeros(B, Hp + 1, Wp + 1, dtype=torch.int32, device=device)
    stores: list[tuple[Tensor, Tensor, Tensor, Tensor]] = []
    counters = dict(rounds=0, culled=0, generated=0, kept=0)
    longest = int(splats.view_count.max()) if splats.z.numel() else 0
    lo, width = 0, float(chunk)
    while lo < longest:
        hi = min(longest, lo + max(1, int(width)))
        lo_this, lo, width = lo, hi, width * growth
        counters["rounds"] += 1
        ranks = torch.arange(lo_this, hi, device=device)
        in_view = ranks[None, :] < splats.view_count[:, None]
        pair = (splats.view_start[:, None] + ranks[None, :])[in_view].to(torch.int32)
        rank = (ranks - lo_this).expand(B, -1)[in_view].to(torch.int32)
        # Cull the window's splats whose footprint box holds no live pixel: exact, since a done
        # pixel takes nothing more and the box covers the footprint.
        area[:, 1:, 1:] = canvas.live.view(B, Hp, Wp).to(torch.int32).cumsum(1).cumsum(2)
        flat_area = area.view(-1)
        x0, x1, y0, y1 = bbox.index_select(0, pair).unbind(1)
        row0 = view32.index_select(0, pair) * ((Hp + 1) * (Wp + 1)) + y0 * (Wp + 1)
        row1 = row0 + (y1 - y0 + 1) * (Wp + 1)
        live_in_box = (flat_area.index_select(0, row1 + x1 + 1) - flat_area.index_select(0, row0 + x1 + 1)
                       - flat_area.index_select(0, row1 + x0) + flat_area.index_select(0, row0 + x0))
        alive = (live_in_box > 0).nonzero().squeeze(1)
        counters["culled"] += pair.numel() - alive.numel()
        if alive.numel() == 0:
            continue
        pair, rank = pair.index_select(0, alive), rank.index_select(0, alive)
        x0, y0 = x0.index_select(0, alive), y0.index_select(0, alive)
        box_w = x1.index_select(0, alive) - x0 + 1
        box_h = y1.index_select(0, alive) - y0 + 1
        counters["generated"] += int((box_w * box_h).sum())
        frag = _window_fragments(splats, canvas, pair, x0, y0, box_w, box_h, corner_pixel, patches, Wp)
        if frag is None:
            continue
        counters["kept"] += frag[0].numel()
        stores.append(_composite_window(splats, canvas, pair, rank, hi - lo_this, math.log(t_stop), *frag))
    return canvas, Fragments.cat(stores, device), counters


def _window_fragments(splats, canvas, pair, x0, y0, box_w, box_h, corner_pixel, patches, Wp):
    """Fragments of the window's n surviving splats with alpha >= 1/255 at live pixels.

    pair: [n] int32 splat indices; x0, y0, box_w, box_h: [n] int32 footprint boxes; corner_pixel:
    [P] int32 canvas index of every splat's box corner; patches: K -> (pixel-centre offsets [K]
    float32, canvas offsets [K * K] int32); Wp: padded canvas width.
    Returns (log alpha before the 0.99 clamp [F], canvas pixel [F] int32, index into ``pair`` [F]
    int32), or None when nothing is kept.

    A splat whose box side is <= K uses the dense K x K patch at its box corner (padding pixels are
    never live, so no bounds test); the exponent log o - q / 2 separates into a row term, a column
    term and a cross term, three dense passes. Larger boxes go pixel by pixel.
    """
    pair_l = pair.to(torch.int64)
    side = torch.maximum(box_w, box_h)
    conic = splats.conic.index_select(0, pair_l)
    du = x0.to(torch.float32) - splats.u.index_select(0, pair_l)  # dx = du + (offset + 0.5)
    dv = y0.to(torch.float32) - splats.v.index_select(0, pair_l)
    log_o = splats.log_opacity.index_select(0, pair_l)
    corner = corner_pixel.index_select(0, pair_l)
    out_e, out_pix, out_idx = [], [], []
    smaller = 0
    for K in PATCH_SIDES + (None,):
        in_class = side > smaller if K is None else (side > smaller) & (side <= K)
        idx = in_class.nonzero().squeeze(1)
        smaller = K
        if idx.numel() == 0:
            continue
        a, b, c = conic.index_select(0, idx).unbind(1)
        if K is not None:
            offs, patch_pixels = patches[K]
            dx = du.index_select(0, idx)[:, None] + offs[None, :]  # [n, K] along x
            dy = dv.index_select(0, idx)[:, None] + offs[None, :]  # [n, K] along y
            row = (log_o.index_select(0, idx)[:, None] - 0.5 * c[:, None] * dy * dy)[:, :, None]
            col = (-0.5 * a[:, None] * dx * dx)[:, None, :]
            cross = (-b[:, None] * dy)[:, :, None]
            e = (row + col + cross * dx[:, None, :]).view(idx.numel(), K * K)
            pix = corner.index_select(0, idx)[:, None] + patch_pixels[None, :]
            keep = (e >= LOG_ALPHA_MIN) & canvas.live.index_select(0, pix.view(-1)).view(pix.shape)
            flat = keep.view(-1).nonzero().squeeze(1)
            out_e.append(e.view(-1).index_select(0, flat))
            out_pix.append(pix.view(-1).index_select(0, flat))
            out_idx.append(idx.to(torch.int32).index_select(0, torch.div(flat, K * K, rounding_mode="floor")))
        else:  # large footprints: exactly the box's pixels
            n = (box_w * box_h).index_select(0, idx)
            owner = torch.repeat_interleave(n.to(torch.int64))
            offset = torch.arange(owner.numel(), device=pair.device, dtype=torch.int32) - (
                torch.cumsum(n, 0, dtype=torch.int32) - n).index_select(0, owner)
            w = box_w.index_select(0, idx).index_select(0, owner)
            oy = torch.div(offset, w, rounding_mode="floor")
            ox = offset - oy * w
            dx = du.index_select(0, idx).index_select(0, owner) + ox.to(torch.float32) + 0.5
            dy = dv.index_select(0, idx).index_select(0, owner) + oy.to(torch.float32) + 0.5
            a, b, c = a.index_select(0, owner), b.index_select(0, owner), c.index_select(0, owner)
            q = a * dx * dx + 2.0 * b * dx * dy + c * dy * dy
            e = log_o.index_select(0, idx).index_select(0, owner) - 0.5 * q
            pix = corner.index_select(0, idx).index_select(0, owner) + oy * Wp + ox
            flat = ((e >= LOG_ALPHA_MIN) & canvas.live.index_select(0, pix)).nonzero().squeeze(1)
            out_e.append(e.index_select(0, flat))
            out_pix.append(pix.index_select(0, flat))
            out_idx.append(idx.to(torch.int32).index_select(0, owner.to(torch.int32).index_select(0, flat)))
    if not out_e:
        return None
    e = torch.cat(out_e)
    if e.numel() == 0:
        return None
    return e, torch.cat(out_pix), torch.cat(out_idx)


def _composite_window(splats, canvas, pair, rank, window, log_t_stop, e, pix, idx):
    """Blend one window's F fragments into ``canvas`` (T, live, depth updated in place).

    pair: [n] int32 splats of the window; rank: [n] int32 their depth rank in it, < ``window``;
    e, pix, idx: the fragments from :func:`_window_fragments`.
    Returns the blended ones: (pixel [F'] int32, splat [F'] int32, weight alpha T [F'], seen [F']).
    """
    # Order by (pixel, depth rank); the key is unique, so any sort is deterministic. int32 keys where
    # they fit: radix sorts of int32 are about twice as fast as of int64 on CPU.
    rank = rank.index_select(0, idx)
    if canvas.T.numel() * window < 2**31:
        key = pix * window + rank
    else:
        key = pix.to(torch.int64) * window + rank
    order = torch.sort(key).indices
    pix = pix.index_select(0, order)
    idx = idx.index_select(0, order)
    alpha = torch.exp(e.index_select(0, order)).clamp_max_(ALPHA_MAX)
    log1m = torch.log1p(-alpha)
    # Within a pixel segment: log T_after = log T_in + inclusive sum of log(1 - alpha). The running
    # sum spans the whole window, so it is float64; the per-segment result fits float32 again.
    csum = torch.cumsum(log1m, 0, dtype=torch.float64)
    seg_pix, counts = torch.unique_consecutive(pix, return_counts=True)
    ends = torch.cumsum(counts, 0)
    starts = ends - counts
    seg_pix_l = seg_pix.to(torch.int64)
    T_in = canvas.T.index_select(0, seg_pix_l)
    seg_offset = torch.log(T_in).to(torch.float64) - (csum.index_select(0, starts) - log1m.index_select(0, starts))
    log_T_after = (csum + torch.repeat_interleave(seg_offset, counts)).to(torch.float32)
    log_T_before = log_T_after - log1m
    # T decreases along a segment, so "blended" (T_after >= t_stop) and "seen" (T_before > 0.5) are
    # prefixes of it: count them per segment.
    blended = log_T_after >= log_t_stop
    seen = (log_T_before > LOG_T_MEDIAN) & blended
    zero = torch.zeros(1, dtype=torch.int32, device=pix.device)
    n_blended = _segment_counts(blended, starts, ends, zero)
    n_seen = _segment_counts(seen, starts, ends, zero)
    canvas.live.index_copy_(0, seg_pix_l, n_blended == counts)
    last = (starts + n_blended - 1).clamp_min(0)
    canvas.T.index_copy_(0, seg_pix_l, torch.where(n_blended > 0, torch.exp(log_T_after.index_select(0, last)), T_in))
    has_seen = (n_seen > 0).nonzero().squeeze(1)
    last_seen = (starts + n_seen - 1).index_select(0, has_seen)
    seen_pair = pair.index_select(0, idx.index_select(0, last_seen))
    canvas.depth.index_copy_(0, seg_pix_l.index_select(0, has_seen), splats.z.index_select(0, seen_pair))
    keep = blended.nonzero().squeeze(1)
    weight = (alpha * torch.exp(log_T_before)).index_select(0, keep)
    kept_pair = pair.index_select(0, idx.index_select(0, keep))
    return pix.index_select(0, keep), kept_pair, weight, seen.index_select(0, keep)


def _segment_counts(mask: Tensor, starts: Tensor, ends: Tensor, zero: Tensor) -> Tensor:
    """Number of True in each segment [starts, ends) of ``mask``."""
    c = torch.cat([zero, torch.cumsum(mask, 0, dtype=torch.int32)])
    return c.index_select(0, ends) - c.index_select(0, starts)


# --------------------------------------------------------------------------------------------------
# Stage 3: images and sparse contributions


def resolve_outputs(
    splats: Splats,
    canvas: Canvas,
    fragments: Fragments,
    n_gaussians: int,
    H: int,
    W: int,
    novelty: Optional[Tensor],
    pixel_weight: Optional[Callable[[Tensor], Tensor]],
) -> RenderOutput:
    """Images [b, H, W] and sparse (view, Gaussian) outputs of one chunk of b views."""
    device = canvas.T.device
    depth = canvas.crop(canvas.depth).contiguous()
    alpha = 1.0 - canvas.crop(canvas.T)
    B = depth.shape[0]
    weight_img = (depth > 0).to(torch.float32) if pixel_weight is None else pixel_weight(depth).to(torch.float32)
    padded = torch.zeros(B, H + PAD, W + PAD, device=device)
    padded[:, :H, :W] = weight_img
    pair = fragments.pair
    P = splats.z.numel()
    weighted = padded.view(-1).index_select(0, fragments.pixel) * fragments.weight
    value = torch.zeros(P, device=device).index_add_(0, pair, weighted)
    hit = torch.zeros(P, dtype=torch.bool, device=device).index_fill_(0, pair.to(torch.int64), True)
    seen = torch.zeros(P, dtype=torch.bool, device=device).index_fill_(0, pair[fragments.seen].to(torch.int64), True)
    nov_img = None
    if novelty is not None:
        per_pair = novelty.index_select(0, splats.gaussian)
        nov_flat = torch.zeros_like(canvas.T).index_add_(
            0, fragments.pixel, per_pair.index_select(0, pair) * fragments.weight)
        nov_img = canvas.crop(nov_flat).contiguous()

    def sparse(mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        idx = mask.nonzero().squeeze(1)
        key, order = torch.sort(splats.view.index_select(0, idx) * n_gaussians + splats.gaussian.index_select(0, idx))
        return key // max(n_gaussians, 1), key % max(n_gaussians, 1), idx.index_select(0, order)

    cv, cg, cidx = sparse(hit)
    sv, sg, _ = sparse(seen)
    return RenderOutput(depth, alpha.contiguous(), nov_img, cv, cg, value.index_select(0, cidx), sv, sg)
