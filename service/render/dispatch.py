"""The renderer's entry point :func:`render_batch`: method choice, view chunking and the joined output."""

from __future__ import annotations

from typing import Callable, Optional

import torch
from torch import Tensor

from magician.schemas import Intrinsics

from .project import GaussianBlocks, PixelWeight, PreparedGaussians, RenderCall
from .settings import PAD, RenderOutput, RenderSettings
from .tensor import render_chunk as render_chunk_tensors

ChunkRenderer = Callable[[RenderCall, Tensor], tuple[RenderOutput, dict]]
"""``render_chunk(call, w2c)`` -> (output of the views of ``w2c`` [b, 4, 4], view indices local to
them; counters): :func:`magician.service.render.tensor.render_chunk` and
:func:`magician.service.render.compiled.render_chunk`."""


def render_batch(
    means: Tensor,
    opacities: Tensor,
    scale: float,
    c2w: Tensor,
    intrinsics: Intrinsics,
    settings: RenderSettings = RenderSettings(),
    *,
    novelty: Optional[Tensor] = None,
    pixel_weight: Optional[PixelWeight] = None,
    blocks: Optional[GaussianBlocks] = None,
) -> RenderOutput:
    """Render B views of N isotropic Gaussians (semantics in the package docstring).

    Args:
        means: [N, 3] world centres, metres. Their device is the device of every output.
        opacities: [N] in (0, 1].
        scale: the shared world-space std of every Gaussian, metres.
        c2w: [B, 4, 4] camera-to-world poses (OpenCV camera axes).
        intrinsics: pinhole camera of every view; the image is ``height x width``.
        settings: culling, filter, early stop, method and chunking (:class:`RenderSettings`; the
            defaults are those of 3DGS, the planner's are :data:`PLANNING_RENDER`).
        novelty: [N] optional per-Gaussian novelty n_i; gives the ``novelty`` image.
        pixel_weight: optional ``W = pixel_weight(depth)``, [b, H, W] -> [b, H, W], applied to the
            median depth of each chunk of at most ``settings.view_chunk`` views; default ``(depth > 0)``.
        blocks: :func:`gaussian_blocks` of these means, opacities and scale, when the caller renders the
            same Gaussians many times (the planner: once per search step); built here otherwise.
    """
    method = resolve_method(means.device) if settings.method == "auto" else settings.method
    if method == "compiled":
        from .compiled import render_chunk  # numba is imported (and set up) only where it is used
    else:
        render_chunk = render_chunk_tensors
    return render_views(render_chunk, means, opacities, scale, c2w, intrinsics, settings, novelty=novelty,
                        pixel_weight=pixel_weight, blocks=blocks)


def render_views(render_chunk: ChunkRenderer, means: Tensor, opacities: Tensor, scale: float, c2w: Tensor,
                 intrinsics: Intrinsics, settings: RenderSettings = RenderSettings(), *,
                 novelty: Optional[Tensor] = None, pixel_weight: Optional[PixelWeight] = None,
                 blocks: Optional[GaussianBlocks] = None) -> RenderOutput:
    """:func:`render_batch` with the given compositor of a chunk of views (``settings.method`` is not
    read); the benchmark's tile compositor plugs in here.

    Args:
        render_chunk: renders one chunk of views (:data:`ChunkRenderer`).
        means, opacities, scale, c2w, intrinsics, settings, novelty, pixel_weight, blocks: as for
            :func:`render_batch`.
    """
    gaussians = PreparedGaussians.prepare(means, opacities, scale, blocks)
    device = gaussians.means.device
    if novelty is not None:
        novelty = novelty.to(device=device, dtype=torch.float32).reshape(gaussians.means.shape[0])
    c2w = c2w.to(device=device).reshape(-1, 4, 4)
    # Invert in float64 so near-the-camera Gaussians do not inherit float32 inversion error.
    w2c = torch.linalg.inv(c2w.to(torch.float64)).to(torch.float32)
    return render_chunks(render_chunk, RenderCall(gaussians, intrinsics, settings, novelty, pixel_weight), w2c)


def render_chunks(render_chunk: ChunkRenderer, call: RenderCall, w2c: Tensor) -> RenderOutput:
    """Render the views of ``w2c`` a chunk of at most ``call.settings.view_chunk`` at a time and join them.

    Args:
        render_chunk: renders one chunk of views (:data:`ChunkRenderer`).
        call: the inputs every chunk shares.
        w2c: [B, 4, 4] float32 world-to-camera poses, on the Gaussians' device.
    """
    device = call.gaussians.means.device
    H, W = call.intrinsics.height, call.intrinsics.width
    # Canvas pixel indices are int32: keep a chunk's padded canvas below 2^31 pixels.
    view_chunk = max(1, min(call.settings.view_chunk, (2**31 - 1) // ((H + PAD) * (W + PAD))))
    parts: list[RenderOutput] = []
    meta: dict = {}
    for first in range(0, w2c.shape[0], view_chunk):
        part, counters = render_chunk(call, w2c[first:first + view_chunk])
        part.contrib_view += first
        part.seen_view += first
        parts.append(part)
        for key, value in counters.items():
            meta[key] = meta.get(key, 0) + value
    if not parts:  # B = 0
        empty_i = torch.zeros(0, dtype=torch.int64, device=device)
        empty_img = torch.zeros(0, H, W, device=device)
        return RenderOutput(empty_img, empty_img.clone(), None if call.novelty is None else empty_img.clone(),
                            empty_i, empty_i.clone(), torch.zeros(0, device=device), empty_i.clone(),
                            empty_i.clone(), meta)
    cat = lambda name: torch.cat([getattr(p, name) for p in parts])  # noqa: E731
    return RenderOutput(
        depth=cat("depth"), alpha=cat("alpha"), novelty=None if call.novelty is None else cat("novelty"),
        contrib_view=cat("contrib_view"), contrib_gaussian=cat("contrib_gaussian"),
        contrib_value=cat("contrib_value"), seen_view=cat("seen_view"), seen_gaussian=cat("seen_gaussian"),
        meta=meta,
    )


def resolve_method(device: torch.device) -> str:
    """What ``method="auto"`` means on ``device``: the compiled compositor where it runs (a CPU with
    numba installed), else the tensor one."""
    if torch.device(device).type == "cpu":
        from .compiled import AVAILABLE  # numba is imported (and set up) only where it is used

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
