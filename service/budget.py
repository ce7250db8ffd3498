"""What a session costs in memory, so the daemon can refuse what will not fit (issue 13 §1).

A session holds two kinds of memory:

- **resident**, for as long as it is open: the proxy points' state and the occupancy model's
  (:attr:`SessionCost.proxies`), and the surface map at its cap with the camera history
  (:attr:`SessionCost.map`);
- **working**, during one call only: a plan (occupancy prediction, Imagined Gaussians, the renders of
  a search depth, the view effects of the whole search, the frontier search of an escape) or an
  observe (the frame, the proxies' update, the map's merge). A plan and an observe of one session
  never run at once, so the session needs the larger of the two (:attr:`SessionCost.working`).

Every figure is an upper bound built from the code's own allocations, per proxy point, per
Gaussian, per (view, Gaussian) pair, per pixel; the few quantities that depend on the scene (how
many proxies become Gaussians, how many frontier points a search meets) are fractions measured on
the built-in scenes with a margin, given with their measurement. ``bench/session_memory.py``
checks the estimate against the resident-set growth of real sessions (the estimate must stay an
upper bound, by at most ~2.5x).

    cost = estimate_session(spec)          # at create_session
    need = estimate_plan(spec, params)     # at each plan, with that call's params

The estimates are pure functions of the spec: they allocate nothing and touch no session.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from magician.schemas import ErrorCode, ObserveRequest, PlanParams, SessionSpec

from .errors import ServiceError
from .frontier import MAX_BFS_STATES
from .occupancy.features import CHANNELS
from .point_cloud import MAX_FACE_SIDE
from .proxies import proxy_count
from .render import PLANNING_RENDER, resolve_method
from .render.settings import PAD
from .session_state import MAX_MAP_POINTS, MAX_REMEMBERED_SEQS

MiB = 2**20

# ---------------------------------------------------------------- limits (checked at creation)

MAX_PLANNING_PIXELS = 2**17
"""Largest planning camera (width x height, 131,072 pixels: the 456 x 256 sensor at full resolution
fits). Rendering finer than the sensor buys nothing, since the gain counts what the sensor would see,
and a render chunk holds ~350 B per pixel for each of its 64 views (fragments and images, see
:data:`FRAGMENTS_PER_PIXEL`): 2.9 GB at this limit already, so the budget refuses most large cameras
before the limit does. The default planning camera is 57 x 32 (1/8 of the sensor)."""

# ---------------------------------------------------------------- resident, per proxy point

PROXY_STATE_BYTES = 128
"""ProxyPoints per point: positions 12 + n_in_frustum 4 + n_behind 4 + ever_in_view 1 + view_hist
98 (7 x 14 bool) + surface_distance 4 + swept 1 + occlusion_depth 4."""
RESIDENT_SLACK_BYTES_PER_PROXY = 20
"""What a session's resident set holds beyond its tensors, growing with its proxies: the C
allocator's free blocks between tensors that were replaced (every frame replaces the counters), and
torch's. Measured on the castle with the map at its cap: RSS growth over the tensors 26-29 MB at
densities 0.5-4 (the fixed part, :data:`HISTORY_BYTES`), 52 MB at 16, 77-97 MB at 64."""

OCCUPANCY_STATE_BYTES = {
    "geometric": 4,
    "shell_fill": 4,
    "learned": 4 + 4 * len(CHANNELS),
}
"""Occupancy model state per proxy point: the cached [P] float32 prediction, and for ``learned`` the
[P, 14] float32 feature grid. A model not listed is charged :data:`UNLISTED_MODEL_BYTES`."""
UNLISTED_MODEL_BYTES = 64

# ---------------------------------------------------------------- resident, the map and the history

MAP_POINT_BYTES = 20
"""Surface map per stored point: float32 xyz 12 + int64 voxel key 8."""
THINNED_CELL_BYTES = 28
"""Thinned obstacle cache (``SurfaceMap.thinned``) per cell: cell key 8 + voxel key 8 + float32 xyz 12."""
HISTORY_BYTES = MAX_REMEMBERED_SEQS * 110 + 32 * MiB
"""The camera and retry history of a session and what its resident set holds beyond the tensors:
MAX_REMEMBERED_SEQS sequence numbers in a set and a deque (~110 B each, 7 MB), the camera poses
(~240 B a frame: 8 MB for 35k frames), the refused moves, the Python objects, and the allocator's
slack (resident growth over the tensors: 26-29 MB at densities 0.5-4, castle, map at its cap)."""

# ---------------------------------------------------------------- working set of an observe

FRAME_BYTES_PER_PIXEL = 160
"""One depth frame per pixel: the decoded request and ``depth_metres`` copy (8), ``depth_to_points``'s
float64 temporaries (~100), the points inside the bounds and their torch copy (24), the first-per-cell
thinning and the k-d tree over them (~30)."""
OBSERVE_BYTES_PER_PROXY = 144
"""``ProxyPoints.integrate`` and ``sweep`` per proxy point: camera-frame coordinates and their pixel
(~60), the masks, signed distance and occlusion (~30), the counters' new copies (8), the dense
lattice of the surface-distance prefilter and its max-pools (16), the sweep (~30); not all alive at
once (measured: 95-125 B per proxy at densities 16 and 64)."""
FEATURE_UPDATE_BYTES_PER_PROXY = 480
"""``learned``: ``point_features`` of every changed row (all of them at the first frame): the view
histogram as float32 (392), the mean direction (12), the 14 columns and their stack (~112), the
indices (8); not all alive at once (measured: 260-415 B per proxy over the geometric model's
observe, densities 16 and 64)."""
SNAPSHOT_BYTES_PER_PROXY = 256
"""A journal snapshot per proxy point: the view histogram bit-packed through uint8 [P, 104] copies,
and ``torch.save``'s buffers (measured: 221 B per proxy at density 16, either model)."""
MERGE_BYTES_PER_NEW_POINT = 320
"""``SurfaceMap.add`` per point of the frame: the voxel keys through float64 (~100), the exact
duplicate test's bit rows and stable sorts (~90), the stored points of each point's voxel gathered
and compared ([M, 4, 3], ~100), the ranks within voxels (~30)."""
VOXEL_INDEX_BYTES = 24
"""``SurfaceMap._voxel_index`` per stored point: unique keys, counts, first indices (int64), computed
by every ``add``; torch sizes them for the map's points whatever the voxel count (measured: a frame
added to a 4M-point map peaks at ~290 MB over the 80 MB map: the index, the merged copy, the frame)."""

# ---------------------------------------------------------------- working set of a plan

GAUSSIAN_FRACTION = {
    "geometric": 0.40,
    "shell_fill": 0.30,
    "learned": 0.25,
}
"""Imagined Gaussians per proxy point at density 1, at most; at density d a session has
``fraction * d ** (-1/3)`` per proxy point. The Gaussians lie on a skin a few spacings thick
around the observed surfaces (a thin shell, or the skin ``drop_hidden`` leaves of a filled volume),
so their number grows as (surface / spacing^2), the proxies' as (volume / spacing^3). Measured on
the castle, scaled to density 1: geometric 0.21-0.30 (100 steps at density 0.5; 25 at 1; 20 at 4
and 16), learned 0.13-0.15 (60 steps at 0.5; 20 at 1, 4 and 16). A model not listed is charged
:data:`UNLISTED_GAUSSIAN_FRACTION`: every proxy may become a Gaussian."""
UNLISTED_GAUSSIAN_FRACTION = 1.0
VISIBLE_FRACTION = 0.9
"""(view, Gaussian) pairs of a view that survive culling, per Gaussian: the drone looks at the scene
from outside it and sees most of it (castle: 0.6-0.83 projected, 0.71-0.89 block candidates)."""
CONTRIBUTIONS_PER_PIXEL = 4.0
"""Gaussians blended at least once in a view, per planning pixel, at most (castle, 57 x 32: 0.9-2.4)."""
FRAGMENTS_PER_PIXEL = 24.0
"""Blended fragments per pixel of a planning view, at most (castle, 57 x 32, t_stop 1e-2: 7-20)."""

PREDICT_BYTES_PER_PROXY = {
    "geometric": 48,
    "shell_fill": 48,
    "learned": 2 * 4 * len(CHANNELS) + 760,
}
"""Occupancy prediction per proxy point: the model's element-wise temporaries and ``apply_rules``;
for ``learned`` the feature volume and its device copy (2 x 56) plus the 3-D U-Net's activations at
their peak (measured 570-710 B per lattice cell, 64k to 1M cells)."""
UNLISTED_PREDICT_BYTES = 1024
GAUSSIAN_BYTES = 96
"""Per Imagined Gaussian for the whole plan: ImaginedGaussians 36 (means, opacity, novelty, index),
the culling blocks' order 8, the compiled renderer's float64 copies in block order 32, the masks of
``build_gaussians``/``hidden_inside`` per Gaussian's share (~20)."""
GAUSSIAN_MASK_BYTES_PER_PROXY = 12
"""``build_gaussians`` per proxy point: occupied and observed masks, ``hidden_inside``'s padded grid."""
OBSTACLE_POINT_BYTES = 72
"""Collision checker per obstacle point (thinned map cells and Gaussian centres): the float64 copy
(24), the concatenated array (24), the k-d tree's index and nodes (~24)."""

SPLAT_BYTES = {"compiled": 80, "front_to_back": 200}
"""Per (view, Gaussian) pair of a render chunk. compiled: the splat arrays (gaussian 4, z 4, six
float64 48, box 16; reserved per block candidate, written per pair) and the resolve scratch.
front_to_back: the exact projection's per-candidate temporaries (the pose rows alone are 48) and
the sorted splats with their keys, not all alive at once (measured with the fragments: 160-190 B a
pair, castle, densities 1 and 4)."""
FRAGMENT_BYTES = {"compiled": 13, "front_to_back": 16}
"""Per blended fragment, kept until the chunk resolves: pixel 4 + splat 4 + weight 4 + seen 1
(front_to_back: a window's generated fragments, sort keys and running sums come and go with the
window, counted in its pairs)."""
IMAGE_BYTES = {"compiled": 32, "front_to_back": 64}
"""Per pixel of each view of a chunk: T, depth, weight, novelty and alpha images (and for
front_to_back the padded canvas, its live mask and summed-area table)."""
EFFECT_BYTES = 28
"""Per (view, Gaussian) contribution kept for the whole search: the joined COO outputs each
ViewEffect is a view of (view 8 + Gaussian 8 + value 4, and the seen pairs, 16 each, about half
of the contributions)."""
DISTINCT_POSE_FRACTION = 0.5
"""Distinct poses a search depth renders, per (beam, move) child: beams near one another share
children, and each distinct pose is rendered once (castle, 10 x 10 beams x moves: 19-37 %)."""
BEAM_NOVELTY_BYTES = 8
"""Per Gaussian and beam: each beam's float32 novelty vector, two generations alive per depth."""

BFS_LAYER_FRACTION = 0.14
"""The largest breadth-first layer of the frontier search, per state of the action space it may
visit (at most ``frontier.MAX_BFS_STATES``): the castle's 10 x 10 x 4 x 5 x 10 grid has 20,000
states and, from its centre, a largest layer of 2,739 (0.137); collisions only thin the layers."""
FRONTIER_FRACTION = 0.004
"""Frontier points per proxy point while the frontier search is deep, at density 1; at density d,
``fraction * d ** (-1/3)``: the frontier is a surface (free space next to unknown space), so it
grows as the Gaussians do (:data:`GAUSSIAN_FRACTION`). A deep search happens late, when the frontier
is small. Castle, 100 frontier steps: the largest ``count_in_view`` call held 737 poses x 399 points
= 294k pairs (4.6 per proxy) at density 1, 323k (1.3) at 4, 1.47M (1.4) at 16; the bound, the
largest layer (~2,800 poses) x 0.4 % of the proxies, allows 11 per proxy at density 1."""
FRONTIER_PAIR_BYTES = 112
"""``frontier.count_in_view`` per (pose, frontier point) pair: two [K, F, 3] float64 arrays (the
offsets and the camera-frame points, 48), u and v (16), the distance test's offsets and squares
(~24), the masks (measured: 106 B a pair, 1.5M and 6M pairs). The call is not chunked over poses,
so this term grows as (layer x frontier) without bound."""
FRONTIER_MASK_BYTES_PER_PROXY = 24
"""``frontier_points`` per proxy point: the carved copy, unknown and rolled masks, the positions."""
BFS_BYTES = 600 * MAX_BFS_STATES
"""The breadth-first search's Python state (parents, free-move cache, layers): ~600 B a state."""

STRATEGY_SEARCHES = {
    "magician": ("render", "escape"),
    "greedy": ("render", "escape"),
    "frontier": ("gaussians", "frontier"),
    # scone marches rays through the lattice (a few MB) instead of rendering; fisher renders at most
    # MAX_HISTORY_VIEWS + MAX_CANDIDATES views, charged here as a beam search's renders (more).
    "scone": ("gaussians", "escape"),
    "fisher": ("render", "frontier"),
    "random": (),
}
"""What one plan of each strategy runs beyond the collision checker: renders of a beam search, an
escape through the frontier search (when ``trap_steps`` > 0), the Gaussians as obstacles, the
frontier search itself. A strategy not listed is charged everything."""
UNLISTED_STRATEGY = ("render", "escape", "frontier")


@dataclass(frozen=True)
class SessionCost:
    """Bytes one session may hold: resident ``proxies`` and ``map``, working ``planning`` (one plan
    with the session's default params) and ``observe`` (one sensor-sized frame)."""

    proxies: int
    """Proxy state and occupancy model state, for as long as the session is open."""
    map: int
    """Surface map at its cap (``MAX_MAP_POINTS``), its obstacle cache, the camera history."""
    planning: int
    """Working set of one plan with the spec's params (:func:`estimate_plan`)."""
    observe: int
    """Working set of one observe (or journal snapshot) of a frame of the sensor's size."""

    @property
    def resident(self) -> int:
        return self.proxies + self.map

    @property
    def working(self) -> int:
        """A session runs one call at a time: the larger of a plan and an observe."""
        return max(self.planning, self.observe)

    @property
    def total(self) -> int:
        return self.resident + self.working

    def describe(self) -> str:
        """E.g. ``proxies 9 MB + map 112 MB + planning 180 MB = 301 MB``."""
        work = "planning" if self.planning >= self.observe else "observe"
        return (f"proxies {_mb(self.proxies)} + map {_mb(self.map)} + {work} {_mb(self.working)} "
                f"= {_mb(self.total)}")

    def as_dict(self) -> dict[str, int]:
        """The figures in bytes (for error details and metrics)."""
        return {**asdict(self), "resident": self.resident, "working": self.working, "total": self.total}


def estimate_session(spec: SessionSpec, device: torch.device | str = "cpu") -> SessionCost:
    """Upper bound of the memory of a session created with ``spec`` on ``device``, with its
    default params for the plans (:class:`SessionCost`)."""
    n = proxy_count(spec.planner.proxy_density)
    model = spec.planner.occupancy
    proxies = n * (PROXY_STATE_BYTES + RESIDENT_SLACK_BYTES_PER_PROXY
                   + OCCUPANCY_STATE_BYTES.get(model, UNLISTED_MODEL_BYTES))
    cells = _thinned_cells(spec, n)
    history = HISTORY_BYTES
    map_bytes = MAX_MAP_POINTS * MAP_POINT_BYTES + cells * THINNED_CELL_BYTES + history
    return SessionCost(proxies=proxies, map=map_bytes, planning=estimate_plan(spec, spec.params, device),
                       observe=estimate_observe(spec))


def estimate_observe(spec: SessionSpec, pixels: int | None = None) -> int:
    """Working bytes of one observe of a ``pixels``-pixel frame (default: the sensor's size)."""
    n = proxy_count(spec.planner.proxy_density)
    if pixels is None:
        pixels = spec.sensor_intrinsics.width * spec.sensor_intrinsics.height
    per_proxy = OBSERVE_BYTES_PER_PROXY
    if spec.planner.occupancy == "learned" or spec.planner.occupancy not in OCCUPANCY_STATE_BYTES:
        per_proxy += FEATURE_UPDATE_BYTES_PER_PROXY
    frame = pixels * (FRAME_BYTES_PER_PIXEL + MERGE_BYTES_PER_NEW_POINT)
    # The merge builds the new map beside the old one; the voxel index is computed first and kept.
    merge = MAX_MAP_POINTS * (MAP_POINT_BYTES + VOXEL_INDEX_BYTES)
    return max(frame + n * per_proxy + merge, n * SNAPSHOT_BYTES_PER_PROXY)


CLOUD_BYTES_PER_POINT = 120
"""One point-cloud frame per point, besides its merge into the map (``point_cloud.cloud_frame``): the
decoded request and its copy (24), the sensor-frame coordinates, their norm, face index and masks
(~40), a face's coordinates, pixels and depth (~30), the world points in range and those inside the
bounds (~25). Measured with the merge, the proxies' update and the k-d tree: 90-120 B per point of
peak resident growth for 0.25-4M points at density 1, against 440 estimated here (the map merge's
per-point bound dominates)."""
CLOUD_FACE_BYTES = 6 * MAX_FACE_SIDE**2 * 12
"""The six face images at their finest: depth and its copy on the proxies' device (8 per pixel), and
the occupancy grid a face's resolution is chosen on (4 per pixel, one face at a time)."""
CLOUD_BYTES_PER_PROXY = 48
"""``integrate_views`` per proxy point beyond one depth view: the running counts, occlusion and
frustum masks (13) and the kept view-histogram votes (index and bin, int64: 16), with slack."""


def estimate_observe_cloud(spec: SessionSpec, n_points: int) -> int:
    """Working bytes of one observe of an ``n_points``-point cloud: an observe of no pixels, plus the
    points (each also merged into the map) and the cube of face images at their finest."""
    cloud = n_points * (CLOUD_BYTES_PER_POINT + MERGE_BYTES_PER_NEW_POINT) + CLOUD_FACE_BYTES
    return estimate_observe(spec, pixels=0) + cloud + proxy_count(spec.planner.proxy_density) * CLOUD_BYTES_PER_PROXY


def estimate_frame(spec: SessionSpec, request: ObserveRequest) -> int:
    """Working bytes of the observe of ``request``: its depth image (which may bring its own
    intrinsics, up to 8.4 MP) or its point cloud."""
    if request.points is not None:
        return estimate_observe_cloud(spec, len(request.points))
    return estimate_observe(spec, int(request.depth.size))


def estimate_plan(spec: SessionSpec, params: PlanParams, device: torch.device | str = "cpu",
                  method: str | None = None) -> int:
    """Working bytes of one plan call of a session of ``spec`` with ``params``, on ``device``
    (the session's resident memory excluded): the sum of :func:`plan_breakdown`'s live terms.
    ``method``: the compositor, when not the one ``method="auto"`` picks on ``device``."""
    parts = plan_breakdown(spec, params, device, method)
    # The prediction's temporaries are gone before the Gaussians are built; the search's renders
    # and view effects are gone before an escape searches the frontier.
    during_search = parts["render_chunk"] + parts["view_effects"]
    return max(parts["predict"],
               parts["gaussians"] + parts["collision"] + max(during_search, parts["frontier"]))


def plan_breakdown(spec: SessionSpec, params: PlanParams, device: torch.device | str = "cpu",
                   method: str | None = None) -> dict[str, int]:
    """The terms of :func:`estimate_plan`, in bytes (for the benchmark and for messages):
    ``predict``, ``gaussians``, ``collision``, ``render_chunk`` (one chunk of views, the largest),
    ``view_effects`` (every pose the search renders), ``frontier`` (the frontier search)."""
    n = proxy_count(spec.planner.proxy_density)
    model = spec.planner.occupancy
    searches = STRATEGY_SEARCHES.get(spec.strategy, UNLISTED_STRATEGY)
    escape = "escape" in searches and params.trap_steps > 0
    renders = "render" in searches
    gaussians = _gaussians(spec, n) if searches else 0
    parts = dict.fromkeys(("predict", "gaussians", "collision", "render_chunk", "view_effects", "frontier"), 0)
    if searches:
        parts["predict"] = n * PREDICT_BYTES_PER_PROXY.get(model, UNLISTED_PREDICT_BYTES)
        parts["gaussians"] = n * GAUSSIAN_MASK_BYTES_PER_PROXY + gaussians * GAUSSIAN_BYTES
    parts["collision"] = (_thinned_cells(spec, n) + gaussians) * OBSTACLE_POINT_BYTES
    if renders:
        beam_width, horizon = (1, 1) if spec.strategy == "greedy" else (params.beam_width, params.horizon)
        parts["render_chunk"], parts["view_effects"] = _render_bytes(spec, beam_width, horizon, gaussians,
                                                                     method or _method(device))
        parts["gaussians"] += beam_width * gaussians * BEAM_NOVELTY_BYTES
    if escape or "frontier" in searches:
        parts["frontier"] = n * FRONTIER_MASK_BYTES_PER_PROXY + frontier_pairs(spec) * FRONTIER_PAIR_BYTES + BFS_BYTES
    return parts


def check_limits(spec: SessionSpec) -> None:
    """Raise :class:`~magician.service.errors.ServiceError` (``resource_exhausted``, with the
    figures) when ``spec`` exceeds a limit no budget can meet (:data:`MAX_PLANNING_PIXELS`)."""
    camera = spec.planning_camera
    pixels = camera.width * camera.height
    if pixels > MAX_PLANNING_PIXELS:
        raise ServiceError(
            ErrorCode.RESOURCE_EXHAUSTED,
            f"planning camera of {camera.width} x {camera.height} = {pixels:,} pixels exceeds the limit of "
            f"{MAX_PLANNING_PIXELS:,}: planning renders at a fraction of the sensor's resolution (default 1/8)",
            {"planning_pixels": pixels, "limit": MAX_PLANNING_PIXELS},
        )


# ---------------------------------------------------------------- the machine


def physical_memory_bytes() -> int:
    """Physical RAM (``MemTotal`` of /proc/meminfo; sysconf where there is no /proc)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def cgroup_limit_bytes() -> int | None:
    """The memory limit of this process's cgroup (v2 ``memory.max``, v1 ``memory.limit_in_bytes``),
    or ``None`` when there is none (or it is above the physical RAM, which means none)."""
    candidates: list[Path] = []
    try:
        for line in Path("/proc/self/cgroup").read_text().splitlines():
            hierarchy, controllers, path = line.split(":", 2)
            relative = path.lstrip("/")
            if hierarchy == "0" and controllers == "":  # v2, unified
                candidates.append(Path("/sys/fs/cgroup") / relative / "memory.max")
            elif "memory" in controllers.split(","):  # v1
                candidates.append(Path("/sys/fs/cgroup/memory") / relative / "memory.limit_in_bytes")
    except (OSError, ValueError):
        pass
    # Inside a container the process's own cgroup is usually mounted as the root.
    candidates += [Path("/sys/fs/cgroup/memory.max"), Path("/sys/fs/cgroup/memory/memory.limit_in_bytes")]
    physical = physical_memory_bytes()
    limits = []
    for path in candidates:
        try:
            text = path.read_text().strip()
        except OSError:
            continue
        if text.isdigit() and int(text) < physical:
            limits.append(int(text))
    return min(limits) if limits else None


def default_budget_bytes(device: torch.device | str = "cpu") -> int:
    """The daemon's default ``--max-memory``: 75 % of the physical RAM, or 90 % of the cgroup's
    limit when that is lower (the kernel kills at the limit; other processes share the RAM). For a
    CUDA device, 90 % of its memory, where the sessions' tensors live."""
    device = torch.device(device)
    if device.type == "cuda":
        return int(0.9 * torch.cuda.get_device_properties(device).total_memory)
    budget = int(0.75 * physical_memory_bytes())
    limit = cgroup_limit_bytes()
    return budget if limit is None else min(budget, int(0.9 * limit))


def process_rss_bytes() -> int:
    """Resident set size of this process now (/proc/self/statm; /proc/self/status's VmRSS)."""
    try:
        return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        pass
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


_SIZE = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)\s*(?:([kmgt])(?:i?b)?|(b))?\s*$", re.IGNORECASE)
_UNITS = {"k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40}


def parse_size(text: str | int) -> int:
    """Bytes of a size given on the command line: plain bytes (``1048576``, ``1048576B``) or a number
    with a unit K, M, G, T, optionally followed by ``B`` or ``iB`` (``512M``, ``3G``, ``3GiB``,
    ``1.5g``). Every unit is a power of 1024. Raises ``ValueError`` with what is accepted."""
    if isinstance(text, int) and not isinstance(text, bool):
        value, unit = float(text), 1
    else:
        match = _SIZE.match(str(text))
        if match is None:
            raise ValueError(f"invalid size {text!r}: expected bytes or a number with a unit K, M, G or T "
                             "(powers of 1024), e.g. 512M, 3G, 3GiB")
        value, unit = float(match.group(1)), _UNITS[match.group(2).lower()] if match.group(2) else 1
    size = value * unit
    if not size >= 1 or not math.isfinite(size):
        raise ValueError(f"invalid size {text!r}: must be at least 1 byte")
    return int(size)


# ---------------------------------------------------------------- helpers


def _thinned_cells(spec: SessionSpec, n_proxies: int) -> int:
    """Cells of the collision obstacles' thinned map (one point per collision radius / 2), at most:
    the cells of that size in the bounds, and never more than the map's points."""
    extent = [float(e) for e in spec.bounds.extent]
    volume = math.prod(max(e, 1e-9) for e in extent)
    radius = spec.planner.collision_radius or (volume / n_proxies) ** (1.0 / 3.0)  # default: the proxy spacing
    cells = math.prod(math.floor(e / (radius / 2.0)) + 1 for e in extent)
    return min(MAX_MAP_POINTS, cells)


def _gaussians(spec: SessionSpec, n_proxies: int) -> int:
    """Imagined Gaussians a plan may build, at most (see :data:`GAUSSIAN_FRACTION`)."""
    fraction = GAUSSIAN_FRACTION.get(spec.planner.occupancy)
    if fraction is None:
        return math.ceil(UNLISTED_GAUSSIAN_FRACTION * n_proxies)
    return min(n_proxies, math.ceil(fraction * spec.planner.proxy_density ** (-1.0 / 3.0) * n_proxies))


def _method(device: torch.device | str) -> str:
    """The compositor the planner's renders use on ``device``."""
    return resolve_method(torch.device(device)) if PLANNING_RENDER.method == "auto" else PLANNING_RENDER.method


def _render_bytes(spec: SessionSpec, beam_width: int, horizon: int, gaussians: int, method: str) -> tuple[int, int]:
    """(the largest render chunk's working bytes, the view effects of every rendered pose)."""
    camera = spec.planning_camera
    pixels = camera.width * camera.height
    space = spec.action_space
    per_depth = beam_width * space.max_moves  # a beam's children: at most one per move
    distinct = math.ceil(DISTINCT_POSE_FRACTION * per_depth) if beam_width > 1 else per_depth
    poses = min(distinct * horizon, getattr(space, "n_states", distinct * horizon))
    padded = (camera.width + PAD) * (camera.height + PAD)
    views = max(1, min(PLANNING_RENDER.view_chunk, per_depth, (2**31 - 1) // padded))
    visible = math.ceil(VISIBLE_FRACTION * gaussians)
    fragments = views * pixels * FRAGMENTS_PER_PIXEL
    chunk = (views * visible * SPLAT_BYTES[method] + fragments * FRAGMENT_BYTES[method]
             + views * (padded if method == "front_to_back" else pixels) * IMAGE_BYTES[method])
    contributions = min(visible, math.ceil(pixels * CONTRIBUTIONS_PER_PIXEL))
    chunk += distinct * contributions * EFFECT_BYTES  # a depth's parts, alive while they are joined
    return int(chunk), int(poses * contributions * EFFECT_BYTES)


def frontier_pairs(spec: SessionSpec) -> int:
    """(pose, frontier point) pairs of the frontier search's largest ``count_in_view`` call, at most
    (:data:`BFS_LAYER_FRACTION` x :data:`FRONTIER_FRACTION`)."""
    density = spec.planner.proxy_density
    return math.ceil(_largest_bfs_layer(spec) * FRONTIER_FRACTION * density ** (-1.0 / 3.0) * proxy_count(density))


def _largest_bfs_layer(spec: SessionSpec) -> int:
    """Poses of the largest breadth-first layer the frontier search evaluates: a fraction of the
    states it may visit (the space's, at most ``frontier.MAX_BFS_STATES``), at least one move's."""
    states = min(getattr(spec.action_space, "n_states", MAX_BFS_STATES), MAX_BFS_STATES)
    return max(spec.action_space.max_moves, math.ceil(BFS_LAYER_FRACTION * states))


def tensor_bytes(*objects: object, depth: int = 4) -> int:
    """Bytes of the distinct tensor storages reachable from ``objects`` through attributes, dicts,
    lists and tuples (``depth`` levels): what a session's proxies, map and occupancy model hold, to
    compare with :class:`SessionCost` (a diagnostic; nothing here depends on it)."""
    seen: set[tuple[str, int]] = set()
    visited: set[int] = set()
    total = 0

    def walk(obj: object, level: int) -> None:
        nonlocal total
        if isinstance(obj, torch.Tensor):
            storage = obj.untyped_storage()
            key = (str(obj.device), storage.data_ptr())
            if key not in seen:
                seen.add(key)
                total += storage.nbytes()
            return
        if level == 0 or id(obj) in visited or isinstance(obj, (str, bytes, int, float, bool, type(None))):
            return
        visited.add(id(obj))
        if isinstance(obj, dict):
            children = list(obj.values())
        elif isinstance(obj, (list, tuple, set, frozenset)):
            children = list(obj)
        elif hasattr(obj, "__dict__") and not isinstance(obj, torch.nn.Module):
            children = list(vars(obj).values())
        else:
            return
        for child in children:
            walk(child, level - 1)

    for obj in objects:
        walk(obj, depth)
    return total


def _mb(n: int) -> str:
    return f"{n / 1e6:.0f} MB" if n < 10e9 else f"{n / 1e9:.1f} GB"
