"""The tensor compositor (``method="front_to_back"``, the default on CUDA): pure torch, any device.

Per chunk of views, three stages:

1. :func:`magician.service.render.project.project_gaussians`: Gaussians are grouped into spatial
   blocks; a block is dropped for a view when its bounding sphere fails the near/far planes or four
   conservative side planes (the footprint's worst-case half-width is linear in z, so "footprint
   touches the image" implies a plane inequality). Surviving (view, Gaussian) pairs get the exact
   projection, conic, footprint bounding box and cull, then one sort on the unique key (view, z
   bits, Gaussian index).
2. :func:`composite_front_to_back`: all views advance in lockstep through their depth-sorted lists
   in windows of ``chunk`` ranks (growing by ``growth`` per round). Before a window, a Gaussian
   whose footprint box holds no live pixel (a summed-area table of the per-pixel "not done" mask) is
   culled: exact, because a done pixel takes no more Gaussians. Survivors emit fragments over dense
   ``K x K`` patches (K in :data:`PATCH_SIDES`, larger boxes pixel by pixel); fragments with alpha
   >= 1/255 at live pixels are sorted by (pixel, depth rank) and composited with a segmented
   log-space cumulative sum (float64), which keeps the stop rule exact because T only decreases
   along a pixel. Work scales with fragments in front of the stop, not with depth complexity.
3. :func:`resolve_outputs`: depth, alpha, novelty images and the sparse contributions from the
   blended fragments.

The cost is bound by the number of blended fragments, which the stop rule makes large: a pixel
ends only on a Gaussian whose alpha would take T below 1e-4, so it lingers at T ~ 1e-3 collecting
faint fragments (about 12 blended fragments per pixel at 57 x 32, 45 % of them with weight < 1e-3).
``torch.compile`` of the dense kernels was measured slower than eager on this CPU and is not
offered. The 3DGS-style tile compositor that ``bench/render_alternatives.py`` measures against this
one (``bench/render_tiles.py``) plugs into :func:`render_chunk` as its ``compositor``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional

import torch
from torch import Tensor

from .project import RenderCall, Splats, project_gaussians
from .settings import ALPHA_MAX, LOG_ALPHA_MIN, LOG_T_MEDIAN, PAD, PATCH_SIDES, RenderOutput, RenderSettings


Compositor = Callable[[Splats, int, int, int, RenderSettings], tuple["Canvas", "Fragments", dict]]
"""``compositor(splats, b, H, W, settings)`` -> (final canvas, blended fragments, counters):
:func:`composite_front_to_back` or the benchmark's tiles."""


def render_chunk(call: RenderCall, w2c: Tensor, *,
                 compositor: Optional[Compositor] = None) -> tuple[RenderOutput, dict]:
    """Render the b views of ``w2c``: project, composite, resolve; view indices in the output are local
    to the chunk. Returns the output and counters.

    Args:
        call: the inputs every chunk of the render call shares.
        w2c: [b, 4, 4] float32 world-to-camera poses of the chunk's views.
        compositor: replaces :func:`composite_front_to_back` (the benchmark's tiles).
    """
    H, W = call.intrinsics.height, call.intrinsics.width
    splats = project_gaussians(call, w2c)
    canvas, fragments, counters = (compositor or composite_front_to_back)(splats, w2c.shape[0], H, W, call.settings)
    part = resolve_outputs(splats, canvas, fragments, call)
    counters.update(pairs=splats.z.numel(), candidates=splats.n_candidates, blended=fragments.pixel.numel())
    return part, counters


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
    splats: Splats, B: int, H: int, W: int, settings: RenderSettings
) -> tuple[Canvas, Fragments, dict]:
    """Composite B views' depth-sorted splats (H x W images) in lockstep windows of depth ranks
    (``settings.chunk`` ranks at first, ``settings.growth`` times more each round).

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
    lo, width = 0, float(settings.chunk)
    while lo < longest:
        hi = min(longest, lo + max(1, int(width)))
        lo_this, lo, width = lo, hi, width * settings.growth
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
        stores.append(_composite_window(splats, canvas, pair, rank, hi - lo_this, math.log(settings.t_stop), *frag))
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


def resolve_outputs(splats: Splats, canvas: Canvas, fragments: Fragments, call: RenderCall) -> RenderOutput:
    """Images [b, H, W] and sparse (view, Gaussian) outputs of one chunk of b views.

    Args:
        splats: the chunk's projected Gaussians.
        canvas: its final compositing state.
        fragments: its blended fragments.
        call: the render call (the number of Gaussians, ``novelty`` and ``pixel_weight``).
    """
    n_gaussians, novelty, pixel_weight = call.gaussians.means.shape[0], call.novelty, call.pixel_weight
    H, W = canvas.H, canvas.W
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
