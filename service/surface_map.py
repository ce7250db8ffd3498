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

    Args:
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
        self._thinned: dict[float, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}  # see thinned()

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
        return _pack(cell)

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
        keys = self.voxel_keys(points)
        # Points in full voxels go first (late in an episode most of a frame falls on mapped
        # surface): the exact duplicate tests below then only see the points that may be added.
        voxels = self._voxel_index()
        open_voxel = self._stored_counts(voxels, keys) < self.max_points_per_voxel
        points, keys = points[open_voxel], keys[open_voxel]
        first = _first_occurrences(points)
        points, keys = points[first], keys[first]
        stored_in_voxel, is_stored = self._match_stored(points, keys, voxels)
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
        self._update_thinned(new_keys, new_points)
        return int(accepted.numel())

    def state_dict(self) -> dict:
        """The stored points (CPU) and the voxel sizes of the thinned caches; the keys and caches are
        recomputed on load (exactly: a key is a function of its point, the cache of the map)."""
        return {
            "voxel_size": self.voxel_size,
            "max_points_per_voxel": self.max_points_per_voxel,
            "origin": self.origin.cpu().tolist(),
            "points": self._points.cpu(),
            "thinned_voxels": list(self._thinned),
        }

    def load_state_dict(self, state: dict) -> None:
        """Replace the stored points with those of :meth:`state_dict` (a map of the same layout)."""
        layout = (float(state["voxel_size"]), int(state["max_points_per_voxel"]), [float(v) for v in state["origin"]])
        mine = (self.voxel_size, self.max_points_per_voxel, self.origin.cpu().tolist())
        if layout != mine:
            raise ValueError(f"surface map state has (voxel_size, max_points_per_voxel, origin) {layout}; "
                             f"this map has {mine}")
        points = torch.as_tensor(state["points"], dtype=torch.float32).to(self.device).reshape(-1, 3)
        keys = self.voxel_keys(points)
        if keys.numel() > 1 and not bool((keys[1:] >= keys[:-1]).all()):
            raise ValueError("surface map state: points are not grouped by voxel in key order")
        self._points, self._keys, self._thinned = points, keys, {}
        for voxel in state["thinned_voxels"]:
            self.thinned(voxel)

    def thinned(self, voxel: float) -> torch.Tensor:
        """One stored point per cubic cell of ``voxel`` metres (cells anchored at the map origin):
        the cell's first point in map order, [K, 3], ordered by cell.

        Every plan asks for it (the collision obstacles) and every observe changes the map; rebuilt
        from scratch it cost 56 ms a plan on a million-point map, so ``add`` keeps it up to date
        (one voxel size per session: only the latest one asked for is kept)."""
        voxel = float(voxel)
        if voxel not in self._thinned:
            self._thinned = {voxel: self._thin_from_scratch(voxel)}
        return self._thinned[voxel][2]

    def _thin_keys(self, points: torch.Tensor, voxel: float) -> torch.Tensor:
        """Keys of the ``voxel``-metre cells (coarser than the map's voxels, so within the key range)."""
        return _pack(torch.floor((points.to(torch.float64) - self.origin) / voxel).to(torch.int64))

    def _thin_from_scratch(self, voxel: float):
        """(sorted cell keys, map voxel key of each cell's point, the points) of :meth:`thinned`."""
        keys = self._thin_keys(self._points, voxel)
        first = _first_per_key(keys)
        order = torch.sort(keys[first]).indices
        chosen = first[order]
        return keys[chosen], self._keys[chosen], self._points[chosen]

    def _update_thinned(self, new_keys: torch.Tensor, new_points: torch.Tensor) -> None:
        """Fold points just merged into the map (``new_keys`` sorted, map order) into the cache."""
        for voxel, (cells, cell_voxel, cell_points) in list(self._thinned.items()):
            keys = self._thin_keys(new_points, voxel)
            first = _first_per_key(keys)  # map order: the first new point of a cell has the smallest voxel key
            keys, vkeys, points = keys[first], new_keys[first], new_points[first]
            known = torch.zeros_like(keys, dtype=torch.bool)
            if len(cells):
                slot = torch.searchsorted(cells, keys).clamp(max=len(cells) - 1)
                known = cells[slot] == keys
                # A known cell changes hands only to a point of a voxel earlier in map order.
                earlier = known & (vkeys < cell_voxel[slot])
                cell_voxel, cell_points = cell_voxel.clone(), cell_points.clone()
                cell_voxel[slot[earlier]], cell_points[slot[earlier]] = vkeys[earlier], points[earlier]
            fresh = ~known
            cells = torch.cat([cells, keys[fresh]])
            order = torch.sort(cells).indices
            self._thinned[voxel] = (cells[order], torch.cat([cell_voxel, vkeys[fresh]])[order],
                                    torch.cat([cell_points, points[fresh]])[order])

    def _voxel_index(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(sorted voxel keys, points per voxel, index of each voxel's first point) of the map."""
        voxel_keys, voxel_count = torch.unique_consecutive(self._keys, return_counts=True)
        return voxel_keys, voxel_count, torch.cumsum(voxel_count, 0) - voxel_count

    @staticmethod
    def _stored_counts(voxels, keys: torch.Tensor) -> torch.Tensor:
        """How many stored points the voxel of each key holds."""
        voxel_keys, voxel_count, _ = voxels
        if voxel_keys.numel() == 0:
            return torch.zeros_like(keys)
        slot = torch.searchsorted(voxel_keys, keys).clamp(max=voxel_keys.numel() - 1)
        return torch.where(voxel_keys[slot] == keys, voxel_count[slot], 0)

    def _match_stored(self, points: torch.Tensor, keys: torch.Tensor, voxels) -> tuple[torch.Tensor, torch.Tensor]:
        """For each new point: how many points its voxel already holds, and whether one equals it."""
        if len(self) == 0 or len(points) == 0:
            zeros = torch.zeros_like(keys)
            return zeros, zeros.bool()
        voxel_keys, voxel_count, voxel_start = voxels
        slot = torch.searchsorted(voxel_keys, keys).clamp(max=voxel_keys.numel() - 1)
        found = voxel_keys[slot] == keys
        count = torch.where(found, voxel_count[slot], 0)
        # Compare against the (at most max_points_per_voxel) stored points of the same voxel.
        offsets = torch.arange(self.max_points_per_voxel, device=self.device)
        candidates = (voxel_start[slot, None] + offsets).clamp(max=len(self) - 1)  # [M, cap]
        equal = (self._points[candidates] == points[:, None, :]).all(-1) & (offsets < count[:, None])
        return count, equal.any(1)


def _first_occurrences(points: torch.Tensor) -> torch.Tensor:
    """Indices (ascending) of the rows of ``points`` without repeats, each at its first occurrence.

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
    return torch.sort(order[first]).values


def first_per_cell(points: torch.Tensor, cell: float) -> torch.Tensor:
    """The first of the [M, 3] ``points`` in each cube of ``cell`` metres, in input order."""
    if len(points) == 0:
        return points
    index = torch.floor((points - points.min(0).values) / cell).long()
    dims = index.max(0).values + 1
    return points[_first_per_key((index[:, 0] * dims[1] + index[:, 1]) * dims[2] + index[:, 2])]


def _first_per_key(keys: torch.Tensor) -> torch.Tensor:
    """Indices (ascending) of the first occurrence of each distinct value of ``keys`` [M]."""
    if len(keys) == 0:
        return torch.zeros(0, dtype=torch.long, device=keys.device)
    _, inverse = torch.unique(keys, return_inverse=True)
    first = torch.full((int(inverse.max()) + 1,), len(keys), dtype=torch.long, device=keys.device)
    first = first.scatter_reduce(0, inverse, torch.arange(len(keys), device=keys.device), reduce="amin")
    return torch.sort(first).values


def _pack(cell: torch.Tensor) -> torch.Tensor:
    """One int64 key per [M, 3] signed cell index (|index| < _CELL_LIMIT), ordered like the cells."""
    cell = cell + _OFFSET
    return (cell[:, 0] << (2 * _BITS)) | (cell[:, 1] << _BITS) | cell[:, 2]
