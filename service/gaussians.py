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


def hidden_inside(occupied: torch.Tensor, lattice_shape: tuple[int, int, int]) -> torch.Tensor:
    """[P] bool: occupied lattice cells whose six face neighbours are all occupied too. A ray reaches
    them only through an occupied neighbour, so they add render time and almost nothing to the
    gain; a filled volume (``shell_fill``'s columns, a learned solid) keeps only its skin. Cells on
    the lattice's boundary are never hidden (outside the lattice counts as free)."""
    grid = torch.nn.functional.pad(occupied.reshape(lattice_shape)[None, None].float(), (1, 1, 1, 1, 1, 1))[0, 0]
    inner = grid[1:-1, 1:-1, 1:-1] > 0
    for axis in range(3):
        for shift in (0, 2):
            sl = [slice(1, -1)] * 3
            sl[axis] = slice(shift, grid.shape[axis] - 2 + shift)
            inner &= grid[tuple(sl)] > 0
    return inner.reshape(-1)


def build_gaussians(proxies: ProxyPoints, occupancy: torch.Tensor, scale_factor: float = 0.5,
                    drop_hidden: bool = False) -> ImaginedGaussians:
    """Gaussians at the proxies with ``occupancy > 0.5`` (strict, as the official code); with
    ``drop_hidden``, not those :func:`hidden_inside` an occupied volume (the models that fill
    volumes ask for it; the geometric shell keeps every Gaussian, as it always has).

    Args:
        proxies: the session's proxy points.
        occupancy: [P] occupancy of each proxy (an ``OccupancyModel``'s prediction).
        scale_factor: Gaussian std in proxy spacings (official: half the proxy spacing).
        drop_hidden: leave out the Gaussians whose six lattice neighbours are all occupied.
    """
    if occupancy.shape != (len(proxies),):
        raise ValueError(f"occupancy must have shape [{len(proxies)}], got {list(occupancy.shape)}")
    if not scale_factor > 0:
        raise ValueError(f"scale_factor must be > 0, got {scale_factor}")
    occupancy = occupancy.to(device=proxies.device, dtype=torch.float32)
    occupied = occupancy > PRIOR_OCCUPANCY
    if drop_hidden:
        occupied &= ~hidden_inside(occupied, proxies.lattice_shape)
    index = occupied.nonzero().squeeze(1)
    return ImaginedGaussians(
        means=proxies.positions[index],
        opacities=occupancy[index],
        scale=scale_factor * proxies.spacing,
        novelty=1.0 - proxies.observed[index].to(torch.float32),
        proxy_index=index,
    )
