"""Occupancy of the proxy points, ``σ̂(x | C_t) ∈ [0, 1]`` (DESIGN §6.3), behind one interface.

Every model follows the same three rules: carved points are free (0), points never in view keep
the prior 0.5, and only seen, uncarved points get a model-specific value. The Imagined Gaussians
keep the points with occupancy strictly above 0.5, so the prior itself never becomes a Gaussian.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from .proxies import DEFAULT_THICKNESS_FACTOR, ProxyPoints

PRIOR_OCCUPANCY = 0.5
"""Occupancy of a point nothing is known about (official ``proxy_proba`` initial value)."""


@runtime_checkable
class OccupancyModel(Protocol):
    """Predicts the occupancy of every proxy point from its state.

    ``predict`` returns a [P] float32 tensor in [0, 1] on the proxies' device, indexed like
    ``proxies.positions``. A neural model (SCONE / MACARONS style, DESIGN §6.3) will implement the
    same call: its inputs are the observed surface points around each query point (kNN
    neighbourhoods at 3 scales), the point's ``view_hist`` (expanded into spherical harmonics in the
    prediction camera's frame), and the carving state (``carved``, ``n_in_frustum``) for the fixed
    rules. Such a model only needs to re-predict the points whose inputs changed, i.e. those
    flagged by ``ProxyPoints.integrate``'s ``FrameUpdate`` since its last call, and cache the rest.
    """

    def predict(self, proxies: ProxyPoints) -> torch.Tensor: ...


class GeometricOccupancy:
    """Carving plus a surface-thickness prior; needs no weights.

    - carved → 0;
    - never in view (``n_in_frustum == 0``) → exactly 0.5;
    - seen and uncarved → ``0.5 + (max_occupancy - 0.5) * exp(-0.5 * (d / thickness)^2)`` with ``d``
      the distance to the nearest observed surface point and ``thickness = thickness_factor *
      spacing``; exactly 0.5 where ``d > 3 * thickness`` (no Gaussian), which is also where
      ``ProxyPoints`` stops tracking ``d`` by default.

    Seen, uncarved points near the surface are the matter behind (and on) what was observed: the
    prior says a surface is a shell about ``thickness`` deep, and beyond it the model knows nothing.
    It costs a few element-wise operations per point, so it is evaluated for all P at every plan
    rather than incrementally.
    """

    def __init__(self, thickness_factor: float = DEFAULT_THICKNESS_FACTOR, max_occupancy: float = 0.99):
        if not thickness_factor > 0:
            raise ValueError(f"thickness_factor must be > 0 (proxy spacings), got {thickness_factor}")
        if not PRIOR_OCCUPANCY < max_occupancy <= 1.0:
            raise ValueError(f"max_occupancy must be in (0.5, 1], got {max_occupancy}")
        self.thickness_factor = float(thickness_factor)
        self.max_occupancy = float(max_occupancy)

    def predict(self, proxies: ProxyPoints) -> torch.Tensor:
        """[P] float32 occupancy in [0, 1] on the proxies' device."""
        thickness = self.thickness_factor * proxies.spacing  # metres
        d = proxies.surface_distance  # +inf where no surface point is near: exp(-inf) = 0 → 0.5
        shell = PRIOR_OCCUPANCY + (self.max_occupancy - PRIOR_OCCUPANCY) * torch.exp(-0.5 * (d / thickness) ** 2)
        shell = torch.where(d > 3.0 * thickness, torch.full_like(shell, PRIOR_OCCUPANCY), shell)
        unseen = proxies.n_in_frustum == 0
        occupancy = torch.where(unseen, torch.full_like(shell, PRIOR_OCCUPANCY), shell)
        return torch.where(proxies.carved, torch.zeros_like(occupancy), occupancy)
