"""The 3DGS-style tile compositor that ``render_alternatives.py`` measures against the service's compositors.

(Gaussian, 4x4 tile) pairs, per-tile lists in depth order, 16 Gaussians per tile per round, dense
cumprod; a tile stops when all its pixels are done. Same semantics and outputs as the tensor
compositor of :mod:`magician.service.render.tensor`, whose projection and resolve stages it reuses.
On the castle benchmark (2 CPU cores) front-to-back is faster at 57 x 32 and with more Gaussians
(its work follows the fragments in front of the stop, the tiles' the depth complexity of a tile),
tiles are up to ~15 % faster at 114 x 64 with 1 m spacing: not enough to keep it in the service.
"""

from __future__ import annotations

import math
from functools import partial
from typing import Any

import torch

from magician.service.render import RenderOutput, RenderSettings
from magician.service.render.dispatch import render_views
from magician.service.render.project import Splats
from magician.service.render.settings import ALPHA_MAX, LOG_ALPHA_MIN, PAD, T_MEDIAN
from magician.service.render.tensor import Canvas, Fragments, render_chunk

TILE = 4
"""Tile side, pixels (deps.md §2: 4 px tiles beat 8 and 16 on a CPU)."""
TILE_GAUSSIANS = 16
"""Splats composited per tile per round."""


def render_batch_tiles(*args: Any, **kwargs: Any) -> RenderOutput:
    """:func:`magician.service.render.render_batch` with the tile compositor, same arguments
    (``settings.method`` is not read)."""
    return render_views(partial(render_chunk, compositor=composite_tiles), *args, **kwargs)


def composite_tiles(splats: Splats, B: int, H: int, W: int, settings: RenderSettings) -> tuple[Canvas, Fragments, dict]:
    """3DGS-style alternative: per-tile depth-ordered lists, 16 splats per tile per round, dense.

    A (splat, 4 x 4 tile) pair is made for every tile the footprint box touches; one stable sort by
    tile gives each tile its list in depth order. Each round takes the next 16 splats of every
    unfinished tile and composites them densely, [A tiles, 16 splats, 16 pixels], with a cumprod
    along the splats; a tile finishes when its list ends or all its pixels are done.
    """
    device = splats.z.device
    t_stop = settings.t_stop
    canvas = Canvas.blank(B, H, W, device)
    Wp = W + PAD
    owner, counts, starts, tile_x, tile_y, base = _tile_lists(splats, H, W)
    o = torch.arange(TILE, device=device)
    pixel_offsets = (o[:, None] * Wp + o[None, :]).reshape(-1)  # [16], row-major in the tile
    centre_offsets = o.to(torch.float32) + 0.5
    slots = torch.arange(TILE_GAUSSIANS, device=device)
    tile_xf, tile_yf = tile_x.to(torch.float32), tile_y.to(torch.float32)
    active = torch.arange(counts.numel(), device=device)
    stores = []
    counters = dict(rounds=0, generated=0, kept=0)
    step = 0
    while active.numel():
        counters["rounds"] += 1
        A = active.numel()
        valid = (step + slots)[None, :] < counts.index_select(0, active)[:, None]  # [A, 16]
        pos = torch.where(valid, starts.index_select(0, active)[:, None] + step + slots[None, :], 0)
        sp = owner.index_select(0, pos.view(-1))  # [A * 16] splat of each slot
        counters["generated"] += int(valid.sum()) * TILE * TILE
        # The exponent log o - q / 2 separates over the tile's rows and columns (see
        # magician.service.render.tensor._window_fragments).
        du = tile_xf.index_select(0, active)[:, None] - splats.u.index_select(0, sp).view(A, -1)
        dv = tile_yf.index_select(0, active)[:, None] - splats.v.index_select(0, sp).view(A, -1)
        dx = du[:, :, None] + centre_offsets  # [A, 16 splats, 4 columns]
        dy = dv[:, :, None] + centre_offsets  # [A, 16 splats, 4 rows]
        a, b, c = splats.conic.index_select(0, sp).view(A, TILE_GAUSSIANS, 3, 1).unbind(2)
        log_o = torch.where(valid, splats.log_opacity.index_select(0, sp).view(A, -1), -math.inf)[:, :, None]
        row = (log_o - 0.5 * c * dy * dy)[:, :, :, None]
        col = (-0.5 * a * dx * dx)[:, :, None, :]
        e = (row + col + (-b * dy)[:, :, :, None] * dx[:, :, None, :]).view(A, TILE_GAUSSIANS, TILE * TILE)
        pix = base.index_select(0, active)[:, None] + pixel_offsets[None, :]  # [A, 16 px]
        flat_pix = pix.view(-1)
        live = canvas.live.index_select(0, flat_pix).view(A, 1, -1)
        ok = (e >= LOG_ALPHA_MIN) & live
        alpha = torch.where(ok, torch.exp(e).clamp_max_(ALPHA_MAX), 0.0)  # [A, 16 splats, 16 px]
        one_minus = 1.0 - alpha
        T_in = canvas.T.index_select(0, flat_pix).view(A, 1, -1)
        T_after = T_in * torch.cumprod(one_minus, dim=1)
        # T_in >= t_stop always and skipped splats leave T unchanged, so "the pixel stopped at or
        # before this slot" is just T_after < t_stop (T only decreases along the slots).
        above = T_after >= t_stop
        blended = ok & above
        T_before = T_after / one_minus
        seen = blended & (T_before > T_MEDIAN)
        counters["kept"] += int(ok.sum())
        canvas.T.index_copy_(0, flat_pix, torch.where(above, T_after, T_in).amin(dim=1).view(-1))
        canvas.live.index_copy_(0, flat_pix, (live[:, 0] & above[:, -1]).view(-1))
        z = splats.z.index_select(0, sp).view(A, -1, 1)
        last_seen_z = torch.where(seen, z, 0.0).amax(dim=1).view(-1)  # z grows along the slots
        old_depth = canvas.depth.index_select(0, flat_pix)
        canvas.depth.index_copy_(0, flat_pix, torch.where(last_seen_z > 0, last_seen_z, old_depth))
        flat = blended.view(-1).nonzero().squeeze(1)
        tile_slot = torch.div(flat, TILE * TILE, rounding_mode="floor")  # tile * 16 + splat slot
        in_tile = flat - tile_slot * (TILE * TILE)
        tile_pixel = torch.div(tile_slot, TILE_GAUSSIANS, rounding_mode="floor") * (TILE * TILE) + in_tile
        stores.append((
            flat_pix.index_select(0, tile_pixel).to(torch.int32),
            sp.index_select(0, tile_slot),
            alpha.view(-1).index_select(0, flat) * T_before.view(-1).index_select(0, flat),
            seen.view(-1).index_select(0, flat),
        ))
        step += TILE_GAUSSIANS
        still = (counts.index_select(0, active) > step) & canvas.live.index_select(0, flat_pix).view(A, -1).any(1)
        active = active[still]
    return canvas, Fragments.cat(stores, device), counters


def _tile_lists(splats: Splats, H: int, W: int):
    """Every tile's list of splats in depth order: (splat of each list entry [E] int32, list length and
    start [L], tile corner x and y [L] pixels, canvas index of the corner [L])."""
    device = splats.z.device
    Hp, Wp = H + PAD, W + PAD
    tiles_x, tiles_y = -(-W // TILE), -(-H // TILE)
    x0, x1, y0, y1 = splats.bbox.to(torch.int64).unbind(1)
    tx0, ty0 = x0 // TILE, y0 // TILE
    ntx, nty = x1 // TILE - tx0 + 1, y1 // TILE - ty0 + 1
    n = ntx * nty
    owner = torch.repeat_interleave(n)
    offset = torch.arange(owner.numel(), device=device) - (torch.cumsum(n, 0) - n).index_select(0, owner)
    w = ntx.index_select(0, owner)
    tile = ((splats.view.index_select(0, owner) * tiles_y + ty0.index_select(0, owner) + offset // w) * tiles_x
            + tx0.index_select(0, owner) + offset % w)
    # Splats are sorted by (view, z, index) and pairs are generated splat by splat, so a stable sort
    # by tile alone leaves every tile's list in depth order.
    tile, order = torch.sort(tile.to(torch.int32), stable=True)
    owner = owner.index_select(0, order).to(torch.int32)
    tile_ids, counts = torch.unique_consecutive(tile, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    tile_ids = tile_ids.to(torch.int64)
    rest = tile_ids % (tiles_x * tiles_y)
    tile_x = (rest % tiles_x) * TILE
    tile_y = (rest // tiles_x) * TILE
    base = ((tile_ids // (tiles_x * tiles_y)) * Hp + tile_y) * Wp + tile_x  # canvas index of corner
    return owner, counts, starts, tile_x, tile_y, base
