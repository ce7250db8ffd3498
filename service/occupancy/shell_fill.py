"""``shell_fill``: a thick shell behind what was seen, and solid columns under what was seen from
above. The non-learned baseline a learned model must beat; a few element-wise passes, no weights.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..proxies import VIEW_ELEVATION_BINS, ProxyPoints
from .base import OccupancyBase

UP_ELEVATION_BIN = VIEW_ELEVATION_BINS // 2 + 1
"""First view-histogram elevation bin of directions more than ~13 degrees above the horizon (bin 4
of 7 over [-90, 90] degrees): a vote there means a camera looked down at the point."""


@dataclass(frozen=True)
class ShellFillParameters:
    """The model's constants. The defaults were fitted by ``magician-train-occupancy fit-shell`` on
    the procedural training snapshots (27 episodes, 216 snapshots, seeds >= 1000): the thickness of
    highest likelihood among 0.5-8 spacings, and each probability the label frequency of its group,
    hence calibrated on that data (``training/fit.py:fit_shell_fill``)."""

    thickness_factor: float = 1.5
    """T in proxy spacings: seen, uncarved points at most this far behind an observed surface."""
    p_shell: float = 0.97
    """Occupancy of the thick shell (label frequency 0.972)."""
    p_column: float = 0.93
    """Occupancy of seen, uncarved points under a surface seen from above, outside the shell (0.934)."""
    p_rest: float = 0.35
    """Occupancy of the other seen, uncarved points, deep behind a surface seen from the side (0.355):
    below 0.5, so they give no Gaussian."""

    def __post_init__(self) -> None:
        if not self.thickness_factor >= 0:
            raise ValueError(f"thickness_factor must be >= 0 proxy spacings, got {self.thickness_factor}")
        for name in ("p_shell", "p_column", "p_rest"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {getattr(self, name)}")


def seen_from_above(proxies: ProxyPoints) -> torch.Tensor:
    """[P] bool: some camera looked down at the point while it lay near the surface."""
    return proxies.view_hist[:, UP_ELEVATION_BIN:, :].flatten(1).any(dim=1)


def under_a_roof(proxies: ProxyPoints) -> torch.Tensor:
    """[P] bool: an observed, uncarved point seen from above lies higher in the same lattice column.

    The proxies fill a lattice in C order over (x, y, z) cells, so a column is the last axis."""
    roof = proxies.observed & seen_from_above(proxies) & ~proxies.carved
    grid = roof.reshape(proxies.lattice_shape).to(torch.uint8)
    # roof_at_or_above[k] = any roof at k' >= k; shifted by one cell: strictly above.
    at_or_above = torch.flip(torch.cummax(torch.flip(grid, [2]), dim=2).values, [2])
    above = torch.zeros_like(at_or_above)
    above[:, :, :-1] = at_or_above[:, :, 1:]
    return above.reshape(-1).bool()


class ShellFillOccupancy(OccupancyBase):
    """Thick shell + column fill (issue 11 §2).

    - thick shell: seen, uncarved points up to ``T`` behind an observed surface (their
      ``occlusion_depth``) → ``p_shell``;
    - column fill: seen, uncarved points under a surface seen from above → ``p_column``: solids
      stand on the ground, so what lies below a roof is matter down to the floor;
    - other seen, uncarved points → ``p_rest``; carved → 0 and never seen → 0.5 (the fixed rules).
    """

    name = "shell_fill"

    def __init__(self, parameters: ShellFillParameters | None = None):
        super().__init__()
        self.parameters = parameters or ShellFillParameters()

    def raw(self, proxies: ProxyPoints) -> torch.Tensor:
        p = self.parameters
        shell = proxies.occlusion_depth <= p.thickness_factor * proxies.spacing
        column = under_a_roof(proxies)
        occupancy = torch.full((len(proxies),), p.p_rest, dtype=torch.float32, device=proxies.device)
        occupancy = torch.where(column, torch.full_like(occupancy, p.p_column), occupancy)
        return torch.where(shell, torch.full_like(occupancy, p.p_shell), occupancy)

