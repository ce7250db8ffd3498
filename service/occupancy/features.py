"""The learned model's input: a dense feature grid over the proxy lattice, kept up to date in place.

Every proxy is one lattice cell (C order over (nx, ny, nz)), so the features form a
[C, nx, ny, nz] volume a 3-D convolution reads directly: no k-NN point clouds. A frame changes the
features of the points it saw or swept only; :class:`FeatureGrid` rewrites those rows and nothing
else. ``FEATURE_VERSION`` names this exact layout: weights trained on one are refused by another.
"""

from __future__ import annotations

import math

import torch

from ..proxies import VIEW_AZIMUTH_BINS, VIEW_ELEVATION_BINS, ProxyPoints

FEATURE_VERSION = 1
CHANNELS = (
    "carved", "swept", "seen_uncarved", "never_seen", "observed",
    "surface_proximity",  # exp(-surface distance / spacing); 0 where untracked (+inf)
    "log_frustum_count",  # log1p(n_in_frustum) / log1p(64)
    "occluded_fraction",  # n_behind / n_in_frustum; 0 when never seen
    "view_x", "view_y", "view_z",  # mean of the view histogram's bin directions (world, Z up)
    "view_bins_fraction",  # fraction of the 98 histogram bins set
    "relative_height",  # (z - bounds min z) / bounds height
    "occlusion_proximity",  # exp(-occlusion depth / spacing); 0 where never behind a surface
)
"""Input channels of the learned occupancy, in order (``FEATURE_VERSION`` 1)."""
DIRECTION_CHANNELS = (CHANNELS.index("view_x"), CHANNELS.index("view_y"), CHANNELS.index("view_z"))


def bin_directions(device: torch.device | str = "cpu") -> torch.Tensor:
    """[98, 3] unit vector of each view-histogram bin centre, flat index ``e * 14 + a``."""
    e = (torch.arange(VIEW_ELEVATION_BINS, dtype=torch.float64) + 0.5) * math.pi / VIEW_ELEVATION_BINS - math.pi / 2
    a = (torch.arange(VIEW_AZIMUTH_BINS, dtype=torch.float64) + 0.5) * 2 * math.pi / VIEW_AZIMUTH_BINS
    e, a = torch.meshgrid(e, a, indexing="ij")
    d = torch.stack([torch.cos(e) * torch.cos(a), torch.cos(e) * torch.sin(a), torch.sin(e)], -1)
    return d.reshape(-1, 3).to(device=device, dtype=torch.float32)


def point_features(proxies: ProxyPoints, index: torch.Tensor | None = None) -> torch.Tensor:
    """[N, C] features of the points ``index`` (all when ``None``), ``CHANNELS`` order."""
    sel = slice(None) if index is None else index
    s = proxies.spacing
    n_in = proxies.n_in_frustum[sel]
    n_behind = proxies.n_behind[sel]
    seen = n_in > 0
    carved = proxies.carved[sel]
    hist = proxies.view_hist[sel].flatten(1).to(torch.float32)
    n_bins = hist.sum(1, keepdim=True)
    direction = hist @ bin_directions(proxies.device) / n_bins.clamp_min(1.0)
    distance = proxies.surface_distance[sel]
    z = proxies.positions[sel, 2]
    height = float(proxies.bounds.extent[2])
    columns = [
        carved, proxies.swept[sel], seen & ~carved, ~seen, distance <= proxies.observed_tolerance,
        torch.exp(-distance / s),
        torch.log1p(n_in.to(torch.float32)) / math.log1p(64.0),
        torch.where(seen, n_behind.to(torch.float32) / n_in.clamp_min(1).to(torch.float32), torch.zeros_like(z)),
        direction[:, 0], direction[:, 1], direction[:, 2],
        n_bins[:, 0] / hist.shape[1],
        (z - float(proxies.bounds.min[2])) / height,
        torch.exp(-proxies.occlusion_depth[sel] / s),
    ]
    return torch.stack([c.to(torch.float32) for c in columns], dim=1)


class FeatureGrid:
    """The [P, C] features of a session's proxies, updated row by row as frames arrive."""

    def __init__(self, proxies: ProxyPoints):
        self.shape = proxies.lattice_shape
        self.rows = point_features(proxies)

    def update(self, proxies: ProxyPoints, changed: torch.Tensor) -> int:
        """Rewrite the rows of the ``changed`` [P] bool points; returns how many."""
        index = changed.nonzero().squeeze(1)
        if len(index):
            self.rows[index] = point_features(proxies, index)
        return int(len(index))

    def state_dict(self) -> dict:
        """The rows as they are (not recomputed on load: the incremental rows equal a recomputation
        only to rounding, and the next prediction must be exactly the uninterrupted one)."""
        return {"shape": list(self.shape), "rows": self.rows.cpu()}

    @classmethod
    def from_state_dict(cls, state: dict, device: torch.device | str) -> "FeatureGrid":
        grid = cls.__new__(cls)
        grid.shape = tuple(int(n) for n in state["shape"])
        rows = state["rows"]
        expected = (math.prod(grid.shape), len(CHANNELS))
        if tuple(rows.shape) != expected or rows.dtype != torch.float32:
            raise ValueError(f"feature grid state: rows {rows.dtype} {list(rows.shape)}, expected float32 {list(expected)}")
        grid.rows = rows.to(device, copy=True)  # a copy: update() writes rows in place
        return grid

    def volume(self) -> torch.Tensor:
        """[C, nx, ny, nz] float32 (a copy the network may keep)."""
        return self.rows.t().reshape(len(CHANNELS), *self.shape).contiguous()
