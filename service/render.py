"""Batched renderer of isotropic "Imagined Gaussians" for the planner (DESIGN §6.5).

One functional entry point, :func:`render_batch`: tensors in, tensors out, batched over cameras,
CPU or CUDA (every tensor is created on ``means.device``). Two implementations of the same
semantics: the tensor path here (pure torch, any device) and the compiled CPU path of
:mod:`magician.service.render_compiled` (numba), which ``method="auto"`` picks on a CPU: on the
castle benchmark (2 cores) it renders a plan's views about 4x faster (bench/plan_latency.py).
``tests/reference_renderer.py`` is the slow literal implementation of the same semantics and
``tests/test_render.py`` compares both paths with it.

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
1. :func:`magician.service.render_project.project_gaussians`: Gaussians are grouped into spatial
   blocks; a block is dropped for a view when its bounding sphere fails the near/far planes or four
   conservative side planes (the footprint's worst-case half-width is linear in z, so "footprint
   touches the image" implies a plane inequality). Surviving (view, Gaussian) pairs get the exact
   projection, conic, footprint bounding box and cull, then one sort on the unique key (view, z
   bits, Gaussian index).
2. :func:`magician.service.render_tensor.composite_front_to_back`: all views advance in lockstep
   through their depth-sorted lists in windows of ``chunk`` ranks (growing by ``growth`` per round).
   Before a window, a Gaussian whose footprint box holds no live pixel (a summed-area table of the
   per-pixel "not done" mask) is culled: exact, because a done pixel takes no more Gaussians.
   Survivors emit fragments over dense ``K x K`` patches (K in :data:`PATCH_SIDES`, larger boxes
   pixel by pixel); fragments with alpha >= 1/255 at live pixels are sorted by (pixel, depth rank)
   and composited with a segmented log-space cumulative sum (float64), which keeps the stop rule
   exact because T only decreases along a pixel. Work scales with fragments in front of the stop,
   not with depth complexity.
3. :func:`magician.service.render_tensor.resolve_outputs`: depth, alpha, novelty images and the
   sparse contributions from the blended fragments.

``method="tiles"`` (:func:`magician.service.render_tiles.composite_tiles`) is the 3DGS-style
alternative kept for the benchmark: (Gaussian, 4x4 tile) pairs, per-tile lists in depth order, 16
Gaussians per tile per round, dense cumprod; a tile stops when all its pixels are done. Both are
exact; on the castle benchmark (2 CPU cores) front-to-back is faster at 57 x 32 and with more
Gaussians (its work follows the fragments in front of the stop, the tiles' the depth complexity of a
tile), tiles are up to ~15 % faster at 114 x 64 with 1 m spacing. Either way the cost is bound by
the number of blended fragments, which the stop rule makes large: a pixel ends only on a Gaussian
whose alpha would take T below 1e-4, so it lingers at T ~ 1e-3 collecting faint fragments (about 12
blended fragments per pixel at 57 x 32, 45 % of them with weight < 1e-3). ``torch.compile`` of the
dense kernels was measured slower than eager on this CPU and is not offered.

Precision: float32 throughout, except the camera inversion and the running log-transmittance sum
(float64). Device: every tensor is created on ``means.device``; the tensor path has no CPU-only code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Optional

import torch
from torch import Tensor

from magician.schemas import Intrinsics

if TYPE_CHECKING:
    from .render_project import GaussianBlocks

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
        from .render_project import gaussian_blocks  # imports this module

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
            from .render_tensor import render_chunk_tensors  # imports this module

            part, counters = render_chunk_tensors(means, opacities, scale, views, intrinsics, blocks, method,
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
