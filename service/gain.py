"""Coverage gain of a candidate view (supplementary Eq. 5-6), in its linear form.

``G(c) = sum_{p: D(p) > 0} w(p) I(p)`` with ``w(p) = min(1, (D(p) / D_th)^2)`` and nothing beyond the
sensor range. Because the novelty image is ``I(p) = sum_i n_i alpha_i T_i`` (no background term), the
gain is linear in the per-Gaussian novelty: ``G(c) = sum_i n_i c_i(c)`` where ``c_i(c)`` depends only
on geometry. So each distinct pose is rendered once per plan, and every beam that reaches it scores
it with its own novelty by a sparse dot product.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from magician.schemas import Box


def depth_threshold(bounds: Box) -> float:
    """D_th: half the scene scale, the scene scale being the mean extent of the bounds (metres)."""
    return float(bounds.extent.mean()) / 2.0


def depth_weight(depth: torch.Tensor, d_th: float, max_range: float = math.inf) -> torch.Tensor:
    """Per-pixel weight ``min(1, (D/D_th)^2)`` where ``0 < D <= max_range``, else 0.

    depth: [B, H, W] median depth in metres (0 where no Gaussian contributed). Near pixels are
    down-weighted because they oversample the surface (supplementary A.2.2); pixels beyond the
    sensor range are worth nothing because the sensor will not return them.
    """
    valid = (depth > 0) & (depth <= max_range)
    return torch.where(valid, torch.clamp((depth / d_th) ** 2, max=1.0), torch.zeros((), dtype=depth.dtype))


@dataclass(frozen=True)
class ViewEffect:
    """What one rendered view means to the search, independent of any beam's novelty.

    gaussians / contribution: [K] indices and values of the sparse ``c_i(c)``;
    seen: [S] indices of the Gaussians this view observes (they stop being novel after it).
    """

    gaussians: torch.Tensor
    contribution: torch.Tensor
    seen: torch.Tensor

    def gain(self, novelty: torch.Tensor) -> float:
        """G(c) under the per-Gaussian ``novelty`` [N] of one beam."""
        if self.gaussians.numel() == 0:
            return 0.0
        return float(torch.dot(novelty[self.gaussians], self.contribution))


def split_view_effects(
    n_views: int,
    contrib_view: torch.Tensor,
    contrib_gaussian: torch.Tensor,
    contrib_value: torch.Tensor,
    seen_view: torch.Tensor,
    seen_gaussian: torch.Tensor,
) -> list[ViewEffect]:
    """Cut the renderer's COO outputs (sorted by view) into one :class:`ViewEffect` per view."""
    c_counts = torch.bincount(contrib_view, minlength=n_views).tolist()
    s_counts = torch.bincount(seen_view, minlength=n_views).tolist()
    gauss = torch.split(contrib_gaussian, c_counts)
    value = torch.split(contrib_value, c_counts)
    seen = torch.split(seen_gaussian, s_counts)
    return [ViewEffect(g, v, s) for g, v, s in zip(gauss, value, seen)]
