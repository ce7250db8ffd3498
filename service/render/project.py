"""Culling blocks of Gaussians (shared by both compositors), the inputs every chunk of views of one
render call shares (:class:`RenderCall`), and the projection of the Gaussians into views as sorted splats."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional

import torch
from torch import Tensor

from magician.schemas import Intrinsics

from .settings import _INDEX_BITS, _Z_BITS, LOG_ALPHA_MIN, RenderSettings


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
    """The culling blocks :func:`magician.service.render.render_batch` uses for N Gaussians ([N, 3] means,
    [N] opacities) of std ``scale``; pass them back as ``render_batch(..., blocks=)`` to render them again."""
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


PixelWeight = Callable[[Tensor], Tensor]
"""``W = pixel_weight(depth)``: [b, H, W] median depth -> [b, H, W] pixel weight."""


@dataclass(frozen=True)
class PreparedGaussians:
    """The N Gaussians of one render call as the compositors read them.

    means: [N, 3] float32 world centres, metres. opacities: [N] float32 in (0, 1].
    scale: the shared isotropic world std, metres. blocks: their culling blocks (:func:`gaussian_blocks`).
    """

    means: Tensor
    opacities: Tensor
    scale: float
    blocks: GaussianBlocks

    @classmethod
    def prepare(cls, means: Tensor, opacities: Tensor, scale: float,
                blocks: Optional[GaussianBlocks] = None) -> "PreparedGaussians":
        """The Gaussians as float32 on ``means.device``, their count checked, their blocks built unless given.

        Args:
            means: [N, 3] (or [..., 3]) world centres, metres; any float dtype.
            opacities: [N] in (0, 1], on any device.
            scale: the shared isotropic world std, metres.
            blocks: :func:`gaussian_blocks` of these Gaussians, or None to build them.
        """
        means = means.to(torch.float32).reshape(-1, 3)
        n_gaussians = means.shape[0]
        if n_gaussians >= 1 << _INDEX_BITS:  # the sort keys hold the Gaussian index in _INDEX_BITS
            raise ValueError(f"at most {(1 << _INDEX_BITS) - 1} Gaussians per call, got {n_gaussians}")
        opacities = opacities.to(device=means.device, dtype=torch.float32).reshape(n_gaussians)
        if blocks is None:
            blocks = gaussian_blocks(means, opacities, scale)
        return cls(means, opacities, scale, blocks)


@dataclass(frozen=True)
class RenderCall:
    """What every chunk of views of one :func:`magician.service.render.render_batch` call shares; a
    chunk adds only its poses. Built once per call, so the compositors and the projection take it
    whole instead of the same list of loose arguments.

    gaussians: the prepared Gaussians. intrinsics: pinhole camera of every view.
    settings: :class:`RenderSettings`. novelty: [N] float32 per-Gaussian novelty, or None.
    pixel_weight: the pixel weight of the contributions, or None for ``depth > 0``.
    """

    gaussians: PreparedGaussians
    intrinsics: Intrinsics
    settings: RenderSettings
    novelty: Optional[Tensor]
    pixel_weight: Optional[PixelWeight]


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


def jacobian_clamp(intrinsics: Intrinsics, fov_clamp: Optional[float]) -> tuple[float, float, float, float]:
    """(tx_min, tx_max, ty_min, ty_max): the image's angular extent widened ``fov_clamp`` times, where
    the EWA Jacobian's x/z and y/z are clamped (infinite when ``fov_clamp`` is None)."""
    if fov_clamp is None:
        return -math.inf, math.inf, -math.inf, math.inf
    fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    W, H = intrinsics.width, intrinsics.height
    return (-((fov_clamp - 1) / 2 * W + cx) / fx, ((fov_clamp + 1) / 2 * W - cx) / fx,
            -((fov_clamp - 1) / 2 * H + cy) / fy, ((fov_clamp + 1) / 2 * H - cy) / fy)


def visible_blocks(call: RenderCall, w2c: Tensor) -> Tensor:
    """[B, K] bool: block k of ``call``'s Gaussians may hold one whose footprint reaches view b (conservative).

    Args:
        call: the Gaussians, camera and settings of the render call.
        w2c: [B, 4, 4] float32 world-to-camera poses of the views.
    """
    settings, intrinsics, scale, blocks = call.settings, call.intrinsics, call.gaussians.scale, call.gaussians.blocks
    near, max_range, dilation, fov_clamp = settings.near, settings.max_range, settings.dilation, settings.fov_clamp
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
        tx_min, tx_max, ty_min, ty_max = jacobian_clamp(intrinsics, fov_clamp)
        lim_x, lim_y = max(abs(tx_min), abs(tx_max)), max(abs(ty_min), abs(ty_max))
        root_cut = math.sqrt(blocks.max_cutoff)
        a1 = root_cut * math.sqrt(max(dilation, 0.0))
        for f, c, size, lim, coord in ((fx, cx, W, lim_x, bx), (fy, cy, H, lim_y, by)):
            a0 = root_cut * scale * f * math.sqrt(1.0 + lim * lim)
            # u + h_u >= 0:  f x + (c + a1) z + a0 >= 0;  u - h_u <= size:  -f x + (size - c + a1) z + a0 >= 0
            for sign, offset in ((1.0, c + a1), (-1.0, size - c + a1)):
                keep &= sign * f * coord + offset * bz + a0 + math.hypot(f, offset) * r >= 0
    return keep


def project_gaussians(call: RenderCall, w2c: Tensor) -> Splats:
    """Project the N Gaussians of ``call`` into B views.

    Args:
        call: the Gaussians, camera and settings of the render call.
        w2c: [B, 4, 4] float32 world-to-camera poses of the views.
    """
    settings, intrinsics = call.settings, call.intrinsics
    gaussians = call.gaussians
    means, opacities, scale, blocks = gaussians.means, gaussians.opacities, gaussians.scale, gaussians.blocks
    near, max_range, dilation, fov_clamp = settings.near, settings.max_range, settings.dilation, settings.fov_clamp
    device = means.device
    B = w2c.shape[0]
    fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    W, H = intrinsics.width, intrinsics.height

    keep = visible_blocks(call, w2c)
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
        tx_min, tx_max, ty_min, ty_max = jacobian_clamp(intrinsics, fov_clamp)
        tx, ty = tx.clamp(tx_min, tx_max), ty.clamp(ty_min, ty_max)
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
