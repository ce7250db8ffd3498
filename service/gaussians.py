"""Imagined Gaussians (DESIGN §6.4): one isotropic Gaussian per proxy point believed occupied.

They are rebuilt from the proxies' state at every plan (as in the official code); the renderer
composites them to get per-pixel depth and novelty for candidate cameras.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .occupancy import PRIOR_OCCUPANCY
from .proxies import ProxyPoints


@dataclass
class ImaginedGaussians:
    """N isotropic Gaussians, all tensors on the proxies' device.

    - ``means`` [N, 3] float32: world metres (the proxy points);
    - ``opacities`` [N] float32: the occupancy, in (0.5, 1];
    - ``scale``: isotropic standard deviation, metres, shared by all;
    - ``novelty`` [N] float32: 1 where the point is not on an observed surface, else 0;
    - ``proxy_index`` [N] int64: the proxy each Gaussian came from.
    """

    means: torch.Tensor
    opacities: torch.Tensor
    scale: float
    novelty: torch.Tensor
    proxy_index: torch.Tensor

    def __len__(self) -> int:
        return int(self.means.shape[0])


def build_gaussians(proxies: ProxyPoints, occupancy: torch.Tensor, scale_factor: float = 0.5) -> ImaginedGaussians:
    """Gaussians at the proxies with ``occupancy > 0.5`` (strict, as the official code).

    Args:
        proxies: the session's proxy points.
        occupancy: [P] occupancy of each proxy (an ``OccupancyModel``'s prediction).
        scale_factor: Gaussian std in proxy spacings (official: half the proxy spacing).
    """
    if occupancy.shape != (len(proxies),):
        raise ValueError(f"occupancy must have shape [{len(proxies)}], got {list(occupancy.shape)}")
    if not scale_factor > 0:
        raise ValueError(f"scale_factor must be > 0, got {scale_factor}")
    occupancy = occupancy.to(device=proxies.device, dtype=torch.float32)
    index = (occupancy > PRIOR_OCCUPANCY).nonzero().squeeze(1)
    return ImaginedGaussians(
        means=proxies.positions[index],
        opacities=occupancy[index],
        scale=scale_factor * proxies.spacing,
        novelty=1.0 - proxies.observed[index].to(torch.float32),
        proxy_index=index,
    )
