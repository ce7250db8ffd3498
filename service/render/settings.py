"""The renderer's constants, its settings (:class:`RenderSettings`) and its output (:class:`RenderOutput`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

from torch import Tensor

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
METHODS = ("front_to_back", "compiled")
"""Compositors; ``method="auto"`` (the default) is ``compiled`` on a CPU with numba installed, else
``front_to_back``."""


@dataclass(frozen=True)
class RenderSettings:
    """How :func:`magician.service.render.render_batch` renders; the defaults are those of 3DGS.

    near, max_range: view-space z limits, metres (culled if ``z <= near`` or ``z > max_range``).
    dilation: added to the 2-D covariance diagonal, pixels^2 (the 3DGS low-pass filter).
    fov_clamp: widening of the image's angular extent at which the EWA Jacobian is clamped
        (3DGS uses 1.3); None for the unclamped Jacobian.
    t_stop: early-termination transmittance in (0, 0.5) (3DGS: 1e-4; see the package docstring).
    method: "auto" (default: "compiled" on a CPU with numba, else "front_to_back"), "front_to_back"
        (tensor passes, any device) or "compiled" (numba, CPU).
    view_chunk: views rendered together; bounds memory (castle benchmark, 300 views: peak RSS
        growth 110-430 MB with 64, from 57 x 32 at 1 m spacing to 114 x 64 at 0.7 m).
    chunk, growth: depth-rank window of the first front-to-back round and its growth per round.

    The reference renderer reads the first five; the compositors ignore what is not theirs.
    """

    near: float = 0.1
    max_range: float = math.inf
    dilation: float = 0.3
    fov_clamp: Optional[float] = 1.3
    t_stop: float = T_STOP
    method: str = "auto"
    view_chunk: int = 64
    chunk: int = 128
    growth: float = 1.25

    def __post_init__(self) -> None:
        if self.method != "auto" and self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; expected 'auto' or one of {METHODS}")
        if not 0.0 < self.t_stop < T_MEDIAN:
            raise ValueError(f"t_stop must be in (0, {T_MEDIAN}), got {self.t_stop}")
        if not 1 <= self.view_chunk <= 1 << _VIEW_BITS:
            raise ValueError(f"view_chunk must be in [1, {1 << _VIEW_BITS}], got {self.view_chunk}")


PLANNING_RENDER = RenderSettings(t_stop=1e-2, dilation=0.0)
"""Renderer settings of the gain, where they differ from the 3DGS defaults of ``render_batch``.

``t_stop``: a pixel ends once its transmittance would fall below 1 % (3DGS: 0.01 %): what is left
could change a pixel's weighted novelty by at most 1 %, while the faint fragments behind were half
of all blended ones. ``dilation``: no 0.3 px^2 low-pass; it is an anti-aliasing filter for training
at full resolution, and at the planning resolution it only widened every footprint. Together they
cut the render time of a plan by about a third on the castle benchmark (bench/plan_latency.py)."""


@dataclass
class RenderOutput:
    """What :func:`magician.service.render.render_batch` returns for B views of an H x W image.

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
