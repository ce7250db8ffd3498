"""Voxel-hashed map of observed surface points (DESIGN §6.1), pure torch, CPU or CUDA.

Each voxel keeps at most ``max_points_per_voxel`` points: the first distinct ones it was given, in
the order they were added. Points are stored exactly as given (no snapping to voxel centres). The
memory is bounded by ``max_points_per_voxel`` times the number of surface voxels, and by an optional
``max_points`` over the whole map.
"""

from __future__ import annotations

from typing import Sequence

import torch

# A voxel key packs three signed 21-bit cell coordinates (relative to ``origin``) into one int64, so
# sorting keys sorts voxels and ``searchsorted`` finds a voxel among the stored ones.
_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_CELL_LIMIT = _OFFSET  # |cell| must stay below this on every axis


class SurfaceMap:
    """Surface points hashed into cubic voxels of edge ``voxel_size`` metres.

    Parameters
    ----------
    voxel_size: voxel edge, metres.
    max_points_per_voxel: cap on the points a voxel keeps.
    device: torch device of the stored tensors.
    origin: world point (metres) of the corner of voxel (0, 0, 0); keys reach
        ``2**20 * voxel_size`` metres either side of it.
    max_points: cap on the whole map; points beyond it are dropped (``None``: no cap).
    """

    def __init__(
        self,
        voxel_size: float,
        max_points_per_voxel: int = 4,
        device: torch.device | str = "cpu",
        origin: Sequence[float] = (0.0, 0.0, 0.0),
        max_points: int | None = None,
    ):
        if not voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0 metres, got {voxel_size}")
        if max_points_per_voxel < 1:
            raise ValueError(f"max_points_per_voxel must be >= 1, got {max_points_per_voxel}")
        self.voxel_size = float(voxel_size)
        self.max_points_per_voxel = int(max_points_per_voxel)
        self.max_points = max_points
        self.device = torch.device(device)
        self.origin = torch.as_tensor(origin, dtype=torch.float64, device=self.device).reshape(3)
        self.clear()

    def clear(self) -> None:
        # Invariant: ``_keys`` is sorted; within one voxel points keep their insertion order.
        self._points = torch.empty((0, 3), dtype=torch.float32, device=self.device)
        self._keys = torch.empty((0,), dtype=torch.int64, device=self.device)
        self._thinned: dict[float, torch.Tensor] = {}

    @property
    def points(self) -> torch.Tensor:
        """Stored points, [N, 3] float32 world metres, grouped by voxel."""
        return self._points

    def __len__(self) -> int:
        return int(self._points.shape[0])

    @property
    def n_voxels(self) -> int:
        return int(torch.unique_consecutive(self._keys).numel())

    def voxel_keys(self, points: torch.Tensor) -> torch.Tensor:
        """int64 key of the voxel holding each of the [M, 3] points."""
        cell = torch.floor((points.to(torch.float64) - self.origin) / self.voxel_size).to(torch.int64)
        if cell.numel() and int(cell.abs().max()) >= _CELL_LIMIT:
            raise ValueError(
                f"points lie more than {_CELL_LIMIT} voxels of {self.voxel_size} m from the map origin; "
                "use a larger voxel_size or move the origin"
            )
        cell = cell + _OFFSET
        return (cell[:, 0] << (2 * _BITS)) | (cell[:, 1] << _BITS) | cell[:, 2]

    def add(self, points: torch.Tensor) -> int:
        """Add the [M, 3] world points (metres) that fit; return how many were added.

        A point is dropped when it equals a stored point or an earlier point of the batch, when its
        voxel is full, or when the map is full. The map changes only once everything is computed.
        """
        points = torch.as_tensor(points, dtype=torch.float32, device=self.device)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must have shape [M, 3], got {list(points.shape)}")
        if not bool(torch.isfinite(points).all()):
            raise ValueError("points must be finite")
        if points.shape[0] == 0:
            return 0
        points = _first_occurrences(points)
        keys = self.voxel_keys(points)
        stored_in_voxel, is_stored = self._match_stored(points, keys)
        points, keys, stored_in_voxel = points[~is_stored], keys[~is_stored], stored_in_voxel[~is_stored]

        # Rank each new point within its voxel (in input order) and keep those that still fit.
        order = torch.sort(keys, stable=True).indices
        _, group, group_size = torch.unique_consecutive(keys[order], return_inverse=True, return_counts=True)
        group_start = torch.cumsum(group_size, 0) - group_size
        rank = torch.arange(order.numel(), device=self.device) - group_start[group]
        fits = rank + stored_in_voxel[order] < self.max_points_per_voxel
        accepted = torch.sort(order[fits]).values  # back to input order
        if self.max_points is not None:
            accepted = accepted[: max(0, self.max_points - len(self))]
        if accepted.numel() == 0:
            return 0

        # Merge into the sorted map without sorting it again (it grows to millions of points): new
        # points go after the stored ones of their voxel, in input order among themselves.
        new_keys, by_key = torch.sort(keys[accepted], stable=True)
        new_points = points[accepted][by_key]
        n_old, n_new = len(self._keys), len(new_keys)
        at = torch.searchsorted(self._keys, new_keys, right=True) + torch.arange(n_new, device=self.device)
        old_slot = torch.ones(n_old + n_new, dtype=torch.bool, device=self.device)
        old_slot[at] = False
        merged_keys = torch.empty(n_old + n_new, dtype=self._keys.dtype, device=self.device)
        merged_points = torch.empty((n_old + n_new, 3), dtype=self._points.dtype, device=self.device)
        merged_keys[at], merged_points[at] = new_keys, new_points
        merged_keys[old_slot], merged_points[old_slot] = self._keys, self._points
        self._keys, self._points = merged_keys, merged_points
        self._thinned = {}
        return int(accepted.numel())

    def thinned(self, voxel: float) -> torch.Tensor:
        """The first stored point of each cubic cell of ``voxel`` metres, [K, 3], in map order.
        Cached until the map changes: every plan asks for it, and only observe changes it."""
        voxel = float(voxel)
        if voxel not in self._thinned:
            points = self._points
            if len(points):
                cell = torch.floor((points - points.min(0).values) / voxel).long()
                dims = cell.max(0).values + 1
                key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
                _, inverse = torch.unique(key, return_inverse=True)
                first = torch.full((int(inverse.max()) + 1,), len(key), dtype=torch.long, device=key.device)
                first = first.scatter_reduce(0, inverse, torch.arange(len(key), device=key.device), reduce="amin")
                points = points[torch.sort(first).values]
            self._thinned = {voxel: points}  # one voxel size per session: keep only the latest
        return self._thinned[voxel]

    def _match_stored(self, points: torch.Tensor, keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """For each new point: how many points its voxel already holds, and whether one equals it."""
        if len(self) == 0:
            zeros = torch.zeros_like(keys)
            return zeros, zeros.bool()
        voxel_keys, voxel_count = torch.unique_consecutive(self._keys, return_counts=True)
        voxel_start = torch.cumsum(voxel_count, 0) - voxel_count
        slot = torch.searchsorted(voxel_keys, keys).clamp(max=voxel_keys.numel() - 1)
        found = voxel_keys[slot] == keys
        count = torch.where(found, voxel_count[slot], 0)
        # Compare against the (at most max_points_per_voxel) stored points of the same voxel.
        offsets = torch.arange(self.max_points_per_voxel, device=self.device)
        candidates = (voxel_start[slot, None] + offsets).clamp(max=len(self) - 1)  # [M, cap]
        equal = (self._points[candidates] == points[:, None, :]).all(-1) & (offsets < count[:, None])
        return count, equal.any(1)


def _first_occurrences(points: torch.Tensor) -> torch.Tensor:
    """The rows of ``points`` without repeats, each kept at its first occurrence, in input order.

    Exact, on the float bits: two stable sorts (z, then the packed x/y bits) bring equal rows
    together with the first occurrence first; ``torch.unique(dim=0)`` does the same but is ~20x
    slower on a CPU.
    """
    bits = points.contiguous().view(torch.int32).to(torch.int64) & 0xFFFFFFFF  # [M, 3] raw float bits
    xy = (bits[:, 0] << 32) | bits[:, 1]  # wraps into the sign bit: still one value per (x, y)
    order = torch.sort(bits[:, 2], stable=True).indices
    order = order[torch.sort(xy[order], stable=True).indices]
    rows = bits[order]
    first = torch.ones(len(order), dtype=torch.bool, device=points.device)
    first[1:] = (rows[1:] != rows[:-1]).any(dim=1)
    return points[torch.sort(order[first]).values]
