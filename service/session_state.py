"""The state of one planning session, owned by one object.

A session is one exploration of one scene by one robot (DESIGN §5). ``integrate`` computes a frame's
contribution completely before it changes anything, so a failing frame leaves the session as it was.
``plan`` hands the session's strategy a read-only view and applies the update it returns, so a
failing plan changes nothing either.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np
import torch

from magician.schemas import (
    ErrorCode,
    ObserveReply,
    ObserveRequest,
    PlanParams,
    PlanResult,
    SessionSpec,
    check_depth_shape,
    depth_to_points,
)

from .errors import ServiceError
from .occupancy import GeometricOccupancy, OccupancyModel
from .proxies import ProxyPoints, proxy_count
from .session_view import PlanUpdate, SessionView, Strategy
from .surface_map import SurfaceMap

MAX_POINTS_PER_VOXEL = 4
MAX_MAP_POINTS = 4_000_000
"""Cap of a session's surface map (48 MB of float32 points); further points are dropped."""
MAX_REMEMBERED_SEQS = 65_536
"""Sequence numbers remembered for retry detection. A retry of a frame more than this many frames
old would be integrated again; clients retry within seconds, so this never happens in practice."""


class SessionState:
    """Surface map, camera history, counters and the seeded random generator of one session.

    ``strategy`` plans for it (the dispatcher looks it up by ``spec.strategy``)."""

    def __init__(self, session_id: str, spec: SessionSpec, device: torch.device, strategy: Strategy):
        voxel_size = spec.voxel_size
        max_cells = float(np.max(spec.bounds.extent)) / voxel_size
        if max_cells >= 2**20:
            raise ServiceError(
                ErrorCode.INVALID_ARGUMENT,
                f"map_voxel_size {voxel_size} m is too small for bounds of extent {spec.bounds.extent.tolist()} m: "
                f"{max_cells:.0f} voxels along an axis, at most {2**20 - 1} allowed",
            )
        self.session_id = session_id
        self.spec = spec
        self.device = device
        self.strategy = strategy
        self.created_at = time.time()
        self.map = SurfaceMap(
            voxel_size, MAX_POINTS_PER_VOXEL, device, origin=spec.bounds.min, max_points=MAX_MAP_POINTS
        )
        # The proxies are seeded like everything else: the same seed gives the same lattice jitter.
        self.proxies = ProxyPoints.create(spec.bounds, proxy_count(spec.planner.proxy_density), spec.seed, device)
        self.occupancy: OccupancyModel = GeometricOccupancy()
        self.reset()

    @property
    def collision_radius(self) -> float:
        """Clearance of planned moves from mapped obstacles, metres (default: the proxy spacing)."""
        return self.spec.planner.collision_radius or self.proxies.spacing

    def reset(self) -> None:
        """Forget every frame and plan; the random generator restarts from ``spec.seed``."""
        self.map.clear()
        self.proxies.reset()
        self.first_plan_gain: float | None = None  # reference of the 'explored' status
        self.refused_segments: list[tuple[np.ndarray, np.ndarray]] = []  # moves the robot did not make
        self._last_plan: tuple[np.ndarray, np.ndarray] | None = None  # (start, first target) positions
        self.camera_poses: list[np.ndarray] = []  # [4, 4] float64 camera-to-world, one per frame
        self.last_seq: int | None = None
        self._recent_seqs: set[int] = set()
        self._recent_order: deque[int] = deque()
        self.n_plans = 0
        self.rng = np.random.default_rng(self.spec.seed)

    @property
    def n_frames(self) -> int:
        return len(self.camera_poses)

    @property
    def current_pose(self) -> np.ndarray | None:
        """Camera-to-world pose of the last integrated frame, or ``None`` before any."""
        return self.camera_poses[-1] if self.camera_poses else None

    def integrate(self, request: ObserveRequest) -> ObserveReply:
        """Back-project one posed depth frame into the surface map.

        A ``seq`` seen before is acknowledged (``integrated=False``) without touching the state.
        """
        if request.seq in self._recent_seqs:
            return self._observe_reply(request.seq, integrated=False, n_valid=0, n_added=0)
        intrinsics = request.intrinsics or self.spec.sensor_intrinsics
        depth = request.depth_metres()
        try:
            check_depth_shape(depth, intrinsics)
        except ValueError as exc:
            source = "the request's intrinsics" if request.intrinsics else "the session's sensor_intrinsics"
            raise ServiceError(ErrorCode.INVALID_ARGUMENT, f"depth: {exc} (from {source})") from None
        points = depth_to_points(depth, intrinsics, request.pose, max_range=self.spec.sensor_range)
        inside = points[self.spec.bounds.contains(points)]
        self._learn_refused_move(request.pose)
        # Commit: proxies.integrate and map.add are each all-or-nothing, the rest cannot fail.
        inside_t = torch.from_numpy(inside).to(self.device)
        self.proxies.integrate(depth, intrinsics, request.pose, self.spec.sensor_range, points_world=inside_t)
        self.proxies.sweep(*self._body_path(request.pose), self.collision_radius)
        n_added = self.map.add(inside_t)
        self.camera_poses.append(np.array(request.pose, dtype=np.float64))
        self.last_seq = request.seq
        self._remember_seq(request.seq)
        return self._observe_reply(request.seq, integrated=True, n_valid=int(points.shape[0]), n_added=n_added)

    def _body_path(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The segment the robot's body swept to reach ``pose``: from the last frame's camera centre
        when the two are at most one move (x 1.5, for pose noise) apart, else just the new centre
        (a client may stream frames that were not taken one move apart, and the path between is
        unknown)."""
        here = np.asarray(pose, dtype=np.float64)[:3, 3]
        if self.current_pose is None:
            return here, here
        before = self.current_pose[:3, 3]
        reach = 1.5 * self.spec.action_space.max_move_length
        return (before if np.linalg.norm(here - before) <= reach else here), here

    def _remember_seq(self, seq: int) -> None:
        self._recent_seqs.add(seq)
        self._recent_order.append(seq)
        if len(self._recent_order) > MAX_REMEMBERED_SEQS:
            self._recent_seqs.discard(self._recent_order.popleft())

    def _observe_reply(self, seq: int, integrated: bool, n_valid: int, n_added: int) -> ObserveReply:
        return ObserveReply(
            seq=seq,
            integrated=integrated,
            n_valid_pixels=n_valid,
            n_points_added=n_added,
            n_map_points=len(self.map),
            n_frames=self.n_frames,
        )

    def view(self) -> SessionView:
        """What a strategy reads of this session (it needs at least one frame)."""
        return SessionView(
            spec=self.spec,
            camera_poses=tuple(self.camera_poses),
            map=self.map,
            proxies=self.proxies,
            occupancy=self.occupancy,
            refused_segments=tuple(self.refused_segments),
            collision_radius=self.collision_radius,
            first_plan_gain=self.first_plan_gain,
            n_plans=self.n_plans,
            rng_state=self.rng.bit_generator.state,
        )

    def plan(self, params: PlanParams, return_beams: bool = False) -> PlanResult:
        """Ask the session's strategy for a trajectory from the current pose, then apply the
        strategy's update; a strategy that raises leaves the session as it was."""
        if self.current_pose is None:
            raise ServiceError(
                ErrorCode.FAILED_PRECONDITION, "plan needs at least one observe: the current pose is unknown"
            )
        outcome = self.strategy(self.view(), params, return_beams)
        self.apply(outcome.update)
        return outcome.result

    def apply(self, update: PlanUpdate) -> None:
        """The one place a plan changes the session: the generator's draws, the reference of
        'explored', the move the robot was sent (read by the next frame), the plan count."""
        if update.rng_state is not None:
            self.rng.bit_generator.state = update.rng_state
        if self.first_plan_gain is None and update.first_plan_gain is not None:
            self.first_plan_gain = update.first_plan_gain
        self._last_plan = update.sent
        self.n_plans += 1

    def _learn_refused_move(self, pose: np.ndarray) -> None:
        """A new frame taken where the last plan started, although that plan's first move was a
        translation, means the robot's safety layer refused the move (or the robot chose not to
        go): do not plan it again. Without this a deterministic planner replans the same refused
        move forever, since the map holds nothing that blocks it (the obstacle is still unseen).
        Only a frame counts as news: plan() retried without one changes nothing."""
        if self._last_plan is None:
            return
        start, target = self._last_plan
        here = pose[:3, 3]
        length = np.linalg.norm(target - start)
        if length > 1e-6 and np.linalg.norm(here - start) < 0.25 * length:  # pose noise is not a move
            self.refused_segments.append((start, target))
        self._last_plan = None

    def map_points(self, max_points: int) -> np.ndarray:
        """At most ``max_points`` map points, [M, 3] float32, evenly strided (deterministic)."""
        points = self.map.points
        if len(points) > max_points:
            index = torch.linspace(0, len(points) - 1, max_points, device=points.device).round().long()
            points = points[index]
        return points.cpu().numpy()
