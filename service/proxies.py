"""Proxy points: a fixed lattice of points filling the session's bounds, with per-point state that
every observed depth frame updates (DESIGN §6.2). Pure torch, on the device the points were created
on; the only host work is a scipy k-d tree over each frame's surface points.

One frame flows through :meth:`ProxyPoints.integrate` as

    project the proxies into the camera → frustum test (valid pixel, within range)
    → signed distance to the depth map → carving counters → view-direction histogram
    → distance to the nearest observed surface point (lattice prefilter + k-d tree).

Conventions (DESIGN §3): world Z up, metres; camera OpenCV (+X right, +Y down, +Z forward); pose
``T_wc`` is camera-to-world; depth is z-depth in metres, ``0``/``NaN`` = invalid pixel (no
information), ``+inf`` = no return within the sensor range (free space along the whole ray).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

from magician.schemas import Box, Intrinsics, depth_to_points

from .surface_map import first_per_cell

DEFAULT_PROXY_COUNT = 64_000
"""Proxy points of a session at density 1. The official code uses 800k uniform random points on a
GPU; 64k keeps one frame's update at ~35 ms on a 2-core CPU (456x256 frame, ~40k points) while
giving about a metre of spacing over a 50 x 50 x 25 m scene. A session asks for
``proxy_count(density)`` = ``DEFAULT_PROXY_COUNT * density`` (supplementary Table 9 studies this
density; scale it up on a GPU)."""

DEFAULT_THICKNESS_FACTOR = 1.5
"""Thickness of the geometric occupancy prior (``occupancy.GeometricOccupancy``) in proxy spacings.
Defined here because it also sets how far the proxies track the distance to the surface."""

VIEW_ELEVATION_BINS = 7
VIEW_AZIMUTH_BINS = 14
"""The official 7 x 14 = 98-bin view-direction histogram (SCONE / MACARONS view states)."""


def proxy_count(density: float = 1.0) -> int:
    """Number of proxy points for a density multiplier: ``round(DEFAULT_PROXY_COUNT * density)``."""
    if not density > 0:
        raise ValueError(f"proxy density must be > 0, got {density}")
    return max(1, round(DEFAULT_PROXY_COUNT * density))


@dataclass(frozen=True)
class ProxyConfig:
    """Per-point update constants, in units of the proxy spacing ``s`` (except the score).

    The official values are in the official scene units (10 x metres) against a proxy spacing of
    about 0.72-0.84 units (800k points); expressing ours in spacings keeps them meaningful at any
    density and scene size.
    """

    score_threshold: float = 0.95
    """Official 0.95, unitless: a seen point stays uncarved while at least 95 % of the frames that
    saw it found it behind, or within the tolerance in front of, the observed surface."""

    carving_tolerance_factor: float = 1.0
    """Official 10 units, i.e. ~12-14 spacings. Ours is 1 spacing: the official occupancy network
    learnt to correct the thick uncarved band in front of every surface that such a tolerance
    leaves, whereas our geometric occupancy turns every uncarved seen point near the surface into
    a Gaussian, so a 12-spacing band would put imagined matter in front of every wall. One spacing
    keeps the proxies that lie on the surface (within ``observed_tolerance``, ~0.87 s) uncarved and
    absorbs depth noise and the nearest-pixel sampling error (a fraction of a pixel footprint)."""

    view_band_factor: float = 3.0
    """Official 3 x spacing: a point votes in the view histogram only when it is less than this far
    behind the observed surface (hidden points did not really see the camera)."""

    observed_tolerance_factor: float = 0.5 * math.sqrt(3.0)
    """No official counterpart (the official "observed" is a surface-point feature). Half the cell
    diagonal: any point of a lattice cell lies within s*sqrt(3)/2 of the cell's centre, so a surface
    crossing a cell passes within about that distance of the cell's (jittered) point. The band is
    ~1.7 spacings thick, so an observed surface marks on average ~1.7 proxies per lattice column
    across it, without reaching the layer of unseen matter behind it."""

    max_surface_distance_factor: float = 3.0 * DEFAULT_THICKNESS_FACTOR
    """No official counterpart. Distances to the surface are tracked up to 3 x the occupancy prior's
    thickness, where the geometric prior has fallen back to exactly 0.5; beyond it they stay +inf."""

    surface_sample_factor: float = 0.125
    """No official counterpart. Before the distance query a frame's surface points are thinned to
    the first of each cube of this many spacings (0: every point, exact distances). An indoor frame
    holds ~117k points millimetres apart, and the k-d tree query time grows with that density
    (10 us a query, 50 ms a frame); thinned, the distances stay within sqrt(3) x 0.125 = 0.22
    spacings of the exact ones (never shorter) and the query takes 8-11 ms."""

    def __post_init__(self) -> None:
        if not 0.0 < self.score_threshold <= 1.0:
            raise ValueError(f"score_threshold must be in (0, 1], got {self.score_threshold}")
        for name in ("carving_tolerance_factor", "view_band_factor", "observed_tolerance_factor",
                     "max_surface_distance_factor", "surface_sample_factor"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0 (in proxy spacings), got {getattr(self, name)}")


class DepthView(NamedTuple):
    """One pinhole depth image of a frame, posed (see :meth:`ProxyPoints.integrate` for the conventions)."""

    depth: torch.Tensor | np.ndarray  # [H, W] float32 z-depth, metres
    intrinsics: Intrinsics
    T_wc: torch.Tensor | np.ndarray  # [4, 4] camera-to-world


class FrameUpdate(NamedTuple):
    """What one ``integrate`` call changed, for callers that re-predict only changed points."""

    in_frustum: torch.Tensor  # [P] bool: counted in n_in_frustum this frame
    surface_changed: torch.Tensor  # [P] bool: surface_distance decreased this frame
    n_points: int  # surface points of the frame used for the distances


def view_direction_bins(directions: torch.Tensor) -> torch.Tensor:
    """Flat view-histogram bin (``elevation_bin * 14 + azimuth_bin``) of each [N, 3] direction.

    Elevation (asin(z / |d|), world Z up) falls in 7 equal bins over [-90°, 90°] (the poles go to the
    end bins); azimuth (atan2(y, x), from +X towards +Y about +Z) in 14 equal bins over [0°, 360°).
    The official code instead snaps to the nearest of the bin centres -67.5°..67.5° (step 22.5°) in
    a Y-up frame; equal bins cover the sphere without its clamping quirk, and our neural model will
    be trained on this layout.
    """
    r = torch.linalg.vector_norm(directions, dim=-1).clamp_min(1e-12)
    elevation = torch.asin((directions[:, 2] / r).clamp(-1.0, 1.0))
    azimuth = torch.remainder(torch.atan2(directions[:, 1], directions[:, 0]), 2.0 * math.pi)
    e = torch.floor((elevation + math.pi / 2) / (math.pi / VIEW_ELEVATION_BINS)).long()
    a = torch.floor(azimuth / (2.0 * math.pi / VIEW_AZIMUTH_BINS)).long()
    e = e.clamp(0, VIEW_ELEVATION_BINS - 1)
    a = torch.remainder(a, VIEW_AZIMUTH_BINS)  # an azimuth that rounds to 2*pi wraps to bin 0
    return e * VIEW_AZIMUTH_BINS + a


def _pack_bits(flags: torch.Tensor) -> torch.Tensor:
    """[N, B] bool -> [N, ceil(B / 8)] uint8, most significant bit first."""
    n, b = flags.shape
    padded = F.pad(flags.to(torch.uint8), (0, -b % 8)).reshape(n, (b + 7) // 8, 8)
    weights = torch.tensor([128, 64, 32, 16, 8, 4, 2, 1], dtype=torch.uint8, device=flags.device)
    return (padded * weights).sum(-1, dtype=torch.uint8)


def _unpack_bits(packed: torch.Tensor, n_bits: int) -> torch.Tensor:
    """Inverse of :func:`_pack_bits`: [N, ceil(n_bits / 8)] uint8 -> [N, n_bits] bool."""
    weights = torch.tensor([128, 64, 32, 16, 8, 4, 2, 1], dtype=torch.uint8, device=packed.device)
    return ((packed[:, :, None] & weights) != 0).reshape(len(packed), packed.shape[1] * 8)[:, :n_bits]


def _lattice_shape(extent: np.ndarray, count: int) -> tuple[int, int, int]:
    """Cells per axis, roughly cubic, with a product as close to ``count`` as floor/ceil allow."""
    edge = (float(np.prod(extent)) / count) ** (1.0 / 3.0)
    ideal = extent / edge
    options = [(int(a), int(b), int(c))
               for a in {max(1, math.floor(ideal[0])), max(1, math.ceil(ideal[0]))}
               for b in {max(1, math.floor(ideal[1])), max(1, math.ceil(ideal[1]))}
               for c in {max(1, math.floor(ideal[2])), max(1, math.ceil(ideal[2]))}]
    return min(sorted(options), key=lambda n: abs(n[0] * n[1] * n[2] - count))


class ProxyPoints:
    """The proxy points of one session and their per-point state.

    The points form a **jittered grid**: the bounds are cut into ``nx * ny * nz`` (≈ count) roughly
    cubic cells and each cell holds one point at a uniform random offset inside it. Compared with
    the official uniform random points this gives even coverage without clumps or holes, so a fixed
    count is the best-spread Monte-Carlo support of the volume; the lattice index of a point *is*
    its index (C order over ``(nx, ny, nz)``), which gives O(1) neighbourhood lookups; and the jitter
    avoids aliasing with axis-aligned architecture (a wall exactly between two lattice planes).

    State, all on ``device``, indexed like ``positions``:

    - ``n_in_frustum`` [P] int32: frames whose frustum held the point: z > 0, projecting inside the
      image onto a valid pixel (not 0 / NaN), Euclidean distance to the camera < sensor range;
    - ``n_behind`` [P] int32: of those, frames where ``z - D(pixel) >= -carving_tolerance``;
    - ``ever_in_view`` [P] bool: ``n_in_frustum > 0``, kept as its own mask;
    - ``view_hist`` [P, 7, 14] bool: directions (point → camera) it was seen from while less than
      ``view_band`` behind the surface (see :func:`view_direction_bins`);
    - ``surface_distance`` [P] float32: metres to the nearest observed surface point so far,
      ``+inf`` when none is within ``max_surface_distance``. Only uncarved points are updated:
      nothing reads the distance of a carved (free) point, and skipping them halves the query on
      outdoor scenes. A point that a later frame uncarves again keeps a distance that may be too
      long until a frame with surface near it arrives;
    - ``swept`` [P] bool: within the robot's body radius of where the camera has been
      (:meth:`sweep`), hence free whatever the frames say;
    - ``occlusion_depth`` [P] float32: metres, the minimum over the frames that found the point
      behind (or on) the observed surface of how far behind it lay (z-depth minus observed depth,
      clamped at 0); ``+inf`` until one did. Small on the seen surface and just behind it, large
      deep inside what was seen only from one side: what a thick-shell prior reads.

    Derived: :attr:`carved`, :attr:`observed`.
    """

    def __init__(self, bounds: Box, positions: torch.Tensor, lattice_shape: tuple[int, int, int],
                 config: ProxyConfig | None = None):
        self.bounds = bounds
        self.positions = positions  # [P, 3] float32 world metres
        self.device = positions.device
        self.lattice_shape = tuple(int(n) for n in lattice_shape)
        extent = np.asarray(bounds.extent, dtype=np.float64)
        self.cell_size = extent / np.asarray(self.lattice_shape)  # per-axis spacing, metres (float64)
        self.origin = np.asarray(bounds.min, dtype=np.float64)  # world corner of cell (0, 0, 0)
        self.spacing = float(np.mean(self.cell_size))
        self.config = config or ProxyConfig()
        if positions.shape != (int(np.prod(self.lattice_shape)), 3):
            raise ValueError(f"positions {list(positions.shape)} do not fill a lattice of shape {self.lattice_shape}")
        self._origin_t = torch.as_tensor(self.origin, dtype=torch.float32, device=self.device)
        self._cell_t = torch.as_tensor(self.cell_size, dtype=torch.float32, device=self.device)
        self.reset()

    @classmethod
    def create(cls, bounds: Box, count: int = DEFAULT_PROXY_COUNT, seed: int = 0,
               device: torch.device | str = "cpu", config: ProxyConfig | None = None) -> "ProxyPoints":
        """A jittered grid of about ``count`` points over ``bounds``, reproducible from ``seed``.

        The offsets are drawn on the CPU, so the points are the same on every device.
        """
        if count < 1:
            raise ValueError(f"proxy count must be >= 1, got {count}")
        extent = np.asarray(bounds.extent, dtype=np.float64)
        shape = _lattice_shape(extent, int(count))
        cells = torch.stack(torch.meshgrid(*(torch.arange(n, dtype=torch.float64) for n in shape), indexing="ij"), -1)
        generator = torch.Generator(device="cpu").manual_seed(int(seed))
        offsets = torch.rand(cells.shape, generator=generator, dtype=torch.float64)
        cell_size = torch.as_tensor(extent / np.asarray(shape))
        positions = torch.as_tensor(bounds.min, dtype=torch.float64) + (cells + offsets) * cell_size
        positions = positions.reshape(-1, 3).to(torch.float32)
        # float32 rounding may push a point onto the far face; keep it inside its cell's box.
        positions = torch.minimum(positions, torch.as_tensor(bounds.max, dtype=torch.float32))
        return cls(bounds, positions.to(device), shape, config)

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    def reset(self) -> None:
        """Forget every frame (the points stay where they are)."""
        p, dev = len(self), self.device
        self.n_in_frustum = torch.zeros(p, dtype=torch.int32, device=dev)
        self.n_behind = torch.zeros(p, dtype=torch.int32, device=dev)
        self.ever_in_view = torch.zeros(p, dtype=torch.bool, device=dev)
        self.view_hist = torch.zeros((p, VIEW_ELEVATION_BINS, VIEW_AZIMUTH_BINS), dtype=torch.bool, device=dev)
        self.surface_distance = torch.full((p,), math.inf, dtype=torch.float32, device=dev)
        self.swept = torch.zeros(p, dtype=torch.bool, device=dev)
        self.occlusion_depth = torch.full((p,), math.inf, dtype=torch.float32, device=dev)

    _STATE_FIELDS = ("n_in_frustum", "n_behind", "ever_in_view", "surface_distance", "swept", "occlusion_depth")

    def state_dict(self) -> dict:
        """Positions and per-point state, on the CPU; the view histogram bit-packed ([P, 13] uint8
        instead of [P, 98] bool: it is most of a snapshot otherwise)."""
        state = {name: getattr(self, name).cpu() for name in self._STATE_FIELDS}
        state.update(lattice_shape=list(self.lattice_shape), positions=self.positions.cpu(),
                     view_hist_bits=_pack_bits(self.view_hist.reshape(len(self), -1)).cpu())
        return state

    def load_state_dict(self, state: dict) -> None:
        """Take the positions and per-point state of :meth:`state_dict` (same lattice), onto ``device``."""
        if [int(n) for n in state["lattice_shape"]] != list(self.lattice_shape):
            raise ValueError(f"proxy state is for a lattice of shape {list(state['lattice_shape'])}; "
                             f"these proxies fill {list(self.lattice_shape)}")
        # Copies: integrate() updates these tensors in place, and the state may be loaded again.
        loaded = {name: state[name].to(self.device, copy=True) for name in (*self._STATE_FIELDS, "positions")}
        hist = _unpack_bits(state["view_hist_bits"], VIEW_ELEVATION_BINS * VIEW_AZIMUTH_BINS)
        loaded["view_hist"] = hist.reshape(-1, VIEW_ELEVATION_BINS, VIEW_AZIMUTH_BINS).to(self.device)
        for name, value in loaded.items():
            mine = getattr(self, name)
            if value.shape != mine.shape or value.dtype != mine.dtype:
                raise ValueError(f"proxy state {name}: {value.dtype} {list(value.shape)}, expected "
                                 f"{mine.dtype} {list(mine.shape)}")
        for name, value in loaded.items():
            setattr(self, name, value)

    # Tolerances in metres.
    @property
    def carving_tolerance(self) -> float:
        return self.config.carving_tolerance_factor * self.spacing

    @property
    def view_band(self) -> float:
        return self.config.view_band_factor * self.spacing

    @property
    def observed_tolerance(self) -> float:
        return self.config.observed_tolerance_factor * self.spacing

    @property
    def max_surface_distance(self) -> float:
        return self.config.max_surface_distance_factor * self.spacing

    @property
    def carved(self) -> torch.Tensor:
        """[P] bool: known free. Seen and found in front of the surface in more than 5 % of its
        frames, or swept by the robot's body."""
        return self._carved(self.n_in_frustum, self.n_behind) | self.swept

    def _carved(self, n_in_frustum: torch.Tensor, n_behind: torch.Tensor) -> torch.Tensor:
        threshold = self.config.score_threshold * n_in_frustum.to(torch.float32)
        return (n_in_frustum > 0) & (n_behind.to(torch.float32) < threshold)

    def sweep(self, start: np.ndarray, end: np.ndarray, radius: float,
              band: tuple[float, float] | None = None) -> torch.Tensor:
        """Mark free the points within ``radius`` metres of the segment ``start`` → ``end`` [3]
        (world metres): space the robot's body has been in. Returns the [P] bool mask of the
        points this call newly marked. With ``band`` (bottom, top) z the body is a vertical
        cylinder: the points in that band within ``radius`` of the segment horizontally.

        Carving alone never frees the space right around the camera: the frustum is narrow near its
        apex and points beside or behind the camera are never in view. There the geometric prior
        imagines matter (the shell of a surface a metre away) which engulfs the robot: every move
        then passes through an occupied Gaussian and only rotations are left (statue start 3 of
        the default suite turned on the spot for 95 steps).
        """
        if not radius > 0:
            return torch.zeros(len(self), dtype=torch.bool, device=self.device)
        flat = np.array([1.0, 1.0, 0.0 if band is not None else 1.0])
        a = torch.as_tensor(np.asarray(start, dtype=np.float64) * flat, dtype=torch.float32, device=self.device)
        b = torch.as_tensor(np.asarray(end, dtype=np.float64) * flat, dtype=torch.float32, device=self.device)
        positions = self.positions * torch.as_tensor(flat, dtype=torch.float32, device=self.device)
        ab = b - a
        length2 = float(ab @ ab)
        relative = positions - a
        t = (relative @ ab / length2).clamp(0.0, 1.0) if length2 > 0 else torch.zeros(len(self), device=self.device)
        distance = torch.linalg.vector_norm(relative - t[:, None] * ab, dim=1)
        inside = distance < radius
        if band is not None:
            z = self.positions[:, 2]
            inside &= (z >= band[0]) & (z <= band[1])
        newly = inside & ~self.swept
        self.swept |= newly
        return newly

    @property
    def observed(self) -> torch.Tensor:
        """[P] bool: lies on the observed surface (within ``observed_tolerance`` of a surface point)."""
        return self.surface_distance <= self.observed_tolerance

    def cell_index(self, points: torch.Tensor) -> torch.Tensor:
        """[M, 3] lattice cell of each world point, clamped into the lattice (int64)."""
        cell = torch.floor((points - self._origin_t) / self._cell_t).long()
        return torch.minimum(cell.clamp_min(0), torch.as_tensor(self.lattice_shape, device=points.device) - 1)

    def integrate(self, depth: torch.Tensor | np.ndarray, intrinsics: Intrinsics, T_wc: torch.Tensor | np.ndarray,
                  sensor_range: float, points_world: torch.Tensor | np.ndarray | None = None) -> FrameUpdate:
        """Update every point's state with one posed depth frame.

        Args:
            depth: [H, W] float32 z-depth, metres; 0 / NaN (and negative) pixels carry no
                information, +inf means free space up to ``sensor_range``.
            intrinsics: the frame's pinhole intrinsics; (H, W) must match ``depth``.
            T_wc: [4, 4] camera-to-world pose.
            sensor_range: metres; points farther (Euclidean) from the camera are not in the frustum.
            points_world: [M, 3] world points of the frame's valid pixels inside the bounds, if the
                caller has them already; otherwise back-projected here (``depth_to_points``).

        The depth is read at the **nearest** pixel, not bilinearly as in the official code: a
        bilinear sample at a silhouette would mix +inf (or a far background) with the object's depth
        and turn into +inf or a depth that is neither surface. Everything is computed before any
        state changes, so a frame that raises leaves the state as it was.
        """
        view = self._checked_view(DepthView(depth, intrinsics, T_wc))
        if not sensor_range > 0:
            raise ValueError(f"sensor_range must be > 0 metres, got {sensor_range}")
        if points_world is None:
            depth_np = view.depth.detach().cpu().numpy().astype(np.float32, copy=False)
            points = depth_to_points(depth_np, intrinsics, view.T_wc.cpu().numpy(), max_range=sensor_range)
            points_world = points[self.bounds.contains(points)]
        return self.integrate_views([view], sensor_range, points_world)

    def integrate_views(self, views: Sequence[DepthView], sensor_range: float,
                        points_world: torch.Tensor | np.ndarray | None) -> FrameUpdate:
        """Update every point's state with one frame seen through several pinhole depth views (a
        point cloud's cube of views, :mod:`.point_cloud`; a depth frame is one view).

        Each view carves, counts and votes as :meth:`integrate` describes for one depth frame (the
        counts add up over the views: views that do not overlap count a point at most once); the
        distances to the surface come from ``points_world`` [M, 3], the frame's world points inside
        the bounds. All-or-nothing like :meth:`integrate`.
        """
        if not sensor_range > 0:
            raise ValueError(f"sensor_range must be > 0 metres, got {sensor_range}")
        views = [self._checked_view(view) for view in views]
        in_frustum = torch.zeros(len(self), dtype=torch.bool, device=self.device)
        n_in_frustum, n_behind, occlusion = self.n_in_frustum, self.n_behind, self.occlusion_depth
        votes = []
        for depth, intrinsics, T in views:
            seen, behind, signed, vote_index, vote_bin = self._carve(depth.to(torch.float32), intrinsics, T,
                                                                     sensor_range)
            in_frustum |= seen
            n_in_frustum = n_in_frustum + seen.to(torch.int32)
            n_behind = n_behind + behind.to(torch.int32)
            occlusion = torch.minimum(occlusion, torch.where(behind, signed.clamp_min(0.0),
                                                             torch.full_like(signed, math.inf)))
            votes.append((vote_index, vote_bin))
        carved_after = self._carved(n_in_frustum, n_behind) | self.swept
        new_distance, candidates = self._surface_distances(points_world, skip=carved_after)

        # Commit.
        self.n_in_frustum = n_in_frustum
        self.n_behind = n_behind
        self.ever_in_view |= in_frustum
        self.occlusion_depth = occlusion
        for vote_index, vote_bin in votes:
            self.view_hist.view(len(self), -1)[vote_index, vote_bin] = True
        surface_changed = torch.zeros_like(in_frustum)
        if candidates is not None:
            old = self.surface_distance[candidates]
            closer = new_distance < old
            self.surface_distance[candidates] = torch.minimum(old, new_distance)
            surface_changed[candidates] = closer
        n_points = 0 if points_world is None else int(points_world.shape[0])
        return FrameUpdate(in_frustum=in_frustum, surface_changed=surface_changed, n_points=n_points)

    def _checked_view(self, view: DepthView) -> DepthView:
        """``view`` with its depth and pose as tensors on this device, shapes checked."""
        depth = torch.as_tensor(view.depth, device=self.device)
        intrinsics = view.intrinsics
        if depth.shape != (intrinsics.height, intrinsics.width):
            raise ValueError(f"depth shape {list(depth.shape)} does not match intrinsics "
                             f"(height, width) = {[intrinsics.height, intrinsics.width]}")
        T = torch.as_tensor(view.T_wc, dtype=torch.float64, device=self.device)
        if T.shape != (4, 4):
            raise ValueError(f"T_wc must be 4x4, got {list(T.shape)}")
        return DepthView(depth, intrinsics, T)

    def _carve(self, depth: torch.Tensor, intrinsics: Intrinsics, T: torch.Tensor, sensor_range: float):
        """Frustum mask, carving vote and view-histogram votes of one frame (no state change)."""
        R = T[:3, :3].to(torch.float32)
        t = T[:3, 3].to(torch.float32)
        relative = self.positions - t  # [P, 3] camera centre → point, world frame
        camera = relative @ R  # R^T (p - t) for row vectors: camera-frame coordinates
        z = camera[:, 2]
        front = z > 0
        z_safe = torch.where(front, z, torch.ones_like(z))
        u = intrinsics.fx * camera[:, 0] / z_safe + intrinsics.cx  # pixel (0, 0) spans [0, 1)^2
        v = intrinsics.fy * camera[:, 1] / z_safe + intrinsics.cy
        width, height = intrinsics.width, intrinsics.height
        inside = front & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        inside &= torch.linalg.vector_norm(relative, dim=1) < sensor_range
        column = u.clamp(0, width - 1).floor().long()
        row = v.clamp(0, height - 1).floor().long()
        sampled = depth.reshape(-1)[row * width + column]  # nearest pixel
        # NaN > 0 is False; +inf > 0 is True (free space); 0 and negative carry no information.
        in_frustum = inside & (sampled > 0)
        signed = z - sampled  # +inf depth → -inf: in front of everything → carving vote
        behind = in_frustum & (signed >= -self.carving_tolerance)
        voting = in_frustum & (signed < self.view_band)
        vote_index = voting.nonzero().squeeze(1)
        vote_bin = view_direction_bins(-relative[vote_index])  # point → camera
        return in_frustum, behind, signed, vote_index, vote_bin

    def _surface_distances(self, points_world, skip: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Distances (capped at ``max_surface_distance``) from the proxies that may lie near the
        frame's points to the nearest of them (thinned, see ``surface_sample_factor``), and the
        indices of those proxies; proxies flagged in ``skip`` [P] bool are left out.

        Candidates come from the lattice: the cells holding a point, dilated by as many cells as a
        proxy within ``max_surface_distance`` can be away (separable max-pooling on the dense
        lattice). Only they are queried, with an upper bound, in a k-d tree of the frame's points
        (built on the host; scipy has no device back-end).
        """
        if points_world is None or len(points_world) == 0:
            return torch.empty(0, device=self.device), None
        points = torch.as_tensor(points_world, dtype=torch.float32, device=self.device).reshape(-1, 3)
        if not bool(torch.isfinite(points).all()):
            raise ValueError("points_world must be finite")
        cells = self.cell_index(points)
        occupied = torch.zeros(self.lattice_shape, dtype=torch.float32, device=self.device)
        occupied[cells[:, 0], cells[:, 1], cells[:, 2]] = 1.0
        # A proxy n cells away along an axis is more than (n - 1) cells from any point of the cell.
        reach = np.floor(self.max_surface_distance / self.cell_size).astype(int) + 1
        grid = occupied[None, None]
        for axis in range(3):
            kernel = [1, 1, 1]
            kernel[axis] = 2 * int(reach[axis]) + 1
            padding = [k // 2 for k in kernel]
            grid = F.max_pool3d(grid, kernel_size=kernel, stride=1, padding=padding)
        near = grid.reshape(-1) > 0
        if skip is not None:
            near &= ~skip
        candidates = near.nonzero().squeeze(1)
        if self.config.surface_sample_factor > 0:
            points = first_per_cell(points, self.config.surface_sample_factor * self.spacing)
        # Unbalanced, uncompacted, 32-point leaves: the fastest build + query measured for ~40k frame points.
        tree = cKDTree(points.cpu().numpy(), leafsize=32, balanced_tree=False, compact_nodes=False)
        queries = self.positions[candidates].cpu().numpy()
        distance, _ = tree.query(queries, distance_upper_bound=self.max_surface_distance)
        return torch.as_tensor(distance, dtype=torch.float32).to(self.device), candidates
