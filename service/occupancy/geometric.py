"""The geometric occupancy: carving plus a thin surface-thickness prior; needs no weights."""

from __future__ import annotations

import torch

from ..proxies import DEFAULT_THICKNESS_FACTOR, ProxyPoints
from .base import PRIOR_OCCUPANCY, OccupancyBase


class GeometricOccupancy(OccupancyBase):
    """Carving plus a surface-thickness prior.

    - carved → 0;
    - never in view (``n_in_frustum == 0``) → exactly 0.5;
    - seen and uncarved → ``0.5 + (max_occupancy - 0.5) * exp(-0.5 * (d / thickness)^2)`` with ``d``
      the distance to the nearest observed surface point and ``thickness = thickness_factor *
      spacing``; exactly 0.5 where ``d > 3 * thickness`` (no Gaussian), which is also where
      ``ProxyPoints`` stops tracking ``d`` by default.

    Seen, uncarved points near the surface are the matter behind (and on) what was observed: the
    prior says a surface is a shell about ``thickness`` deep, and beyond it the model knows nothing,
    so a look-ahead has little more to find than one step (issue 3's diagnosis).
    """

    name = "geometric"
    drops_hidden = False  # a thin shell has few hidden cells; keeping them keeps the default's trajectories

    def __init__(self, thickness_factor: float = DEFAULT_THICKNESS_FACTOR, max_occupancy: float = 0.99):
        super().__init__()
        if not thickness_factor > 0:
            raise ValueError(f"thickness_factor must be > 0 (proxy spacings), got {thickness_factor}")
        if not PRIOR_OCCUPANCY < max_occupancy <= 1.0:
            raise ValueError(f"max_occupancy must be in (0.5, 1], got {max_occupancy}")
        self.thickness_factor = float(thickness_factor)
        self.max_occupancy = float(max_occupancy)

    def raw(self, proxies: ProxyPoints) -> torch.Tensor:
        thickness = self.thickness_factor * proxies.spacing  # metres
        d = proxies.surface_distance  # +inf where no surface point is near: exp(-inf) = 0 → 0.5
        shell = PRIOR_OCCUPANCY + (self.max_occupancy - PRIOR_OCCUPANCY) * torch.exp(-0.5 * (d / thickness) ** 2)
        return torch.where(d > 3.0 * thickness, torch.full_like(shell, PRIOR_OCCUPANCY), shell)
