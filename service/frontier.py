"""Frontier-based exploration (FBE): go to the nearest reachable frontier and look at it.

A frontier proxy point is seen-free (carved) and has an unknown lattice neighbour: one neither
carved nor, having been in a frustum, near the observed surface (its shell), so no ray has told
anything about it (never in a frustum, or in one but hidden behind the surface, beyond its shell). "In a frustum" alone is not "seen": with a
long sensor range a few frames put nearly every point in some frustum, and frontier exploration
would stop at once. The robot searches its action space breadth-first through moves the map allows
(the same collision test as MAGICIAN's; rotations count as moves) for the nearest pose it has not
been at that sees enough frontier points within reach, and returns the moves there. Skipping visited poses is what keeps it from
oscillating: a frontier that one pose sees but cannot resolve (it is occluded from there) would
otherwise pull the robot back to that pose forever. There is no gain model: gains are 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Hashable

import numpy as np
import torch

from magician.schemas import Intrinsics, RobotSpace

from .collision import CollisionChecker
from .proxies import ProxyPoints

MAX_BFS_STATES = 20_000
"""Search budget: states explored before giving up on finding a frontier (a 10 x 10 x 4 grid with
5 x 10 orientations has 20,000)."""
MIN_FRONTIER_FRACTION = 0.05
"""A goal must see at least this fraction of the frontier points (at least one): the nearest pose
that sees a single stray frontier point is not worth the trip."""


def frontier_points(proxies: ProxyPoints, robot_positions: np.ndarray | None = None) -> np.ndarray:
    """[F, 3] world positions of free proxies with at least one unknown 6-neighbour.

    Free: carved, or in a lattice cell the camera has been in (``robot_positions`` [K, 3]): the
    robot's own positions are known free even when its first frames saw almost nothing, so a
    robot that starts looking at the void still has a frontier around itself."""
    nx, ny, nz = proxies.lattice_shape
    carved = proxies.carved.clone()
    if robot_positions is not None and len(robot_positions):
        inside = proxies.bounds.contains(np.asarray(robot_positions, dtype=np.float64).reshape(-1, 3))
        cells = proxies.cell_index(torch.as_tensor(np.asarray(robot_positions)[inside], dtype=torch.float32,
                                                   device=proxies.device))
        carved[(cells[:, 0] * ny + cells[:, 1]) * nz + cells[:, 2]] = True
    free = carved.reshape(nx, ny, nz)
    known_solid = proxies.ever_in_view & torch.isfinite(proxies.surface_distance)  # the surface's shell
    unknown = (~carved & ~known_solid).reshape(nx, ny, nz)
    near_unknown = torch.zeros_like(unknown)
    for axis in range(3):
        for shift in (1, -1):
            rolled = torch.roll(unknown, shifts=shift, dims=axis)
            edge = [slice(None)] * 3
            edge[axis] = 0 if shift == 1 else -1  # roll wraps around: the border has no neighbour there
            rolled[tuple(edge)] = False
            near_unknown |= rolled
    mask = (free & near_unknown).reshape(-1)
    return proxies.positions[mask].cpu().numpy().astype(np.float64)


def count_in_view(points: np.ndarray, poses: np.ndarray, intrinsics: Intrinsics, max_distance: float) -> np.ndarray:
    """[K] number of ``points`` [F, 3] inside each camera's image within ``max_distance`` metres."""
    if len(points) == 0:
        return np.zeros(len(poses), dtype=np.int64)
    R = poses[:, :3, :3]
    t = poses[:, :3, 3]
    offsets = points[None] - t[:, None]  # [K, F, 3]
    # world -> camera, R^T (p - t), as a batched matmul of rows: 5x faster than the einsum it
    # replaced (the frontier BFS and fisher's targets spent most of their time here)
    cam = np.matmul(offsets, R)
    z = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intrinsics.fx * cam[..., 0] / z + intrinsics.cx
        v = intrinsics.fy * cam[..., 1] / z + intrinsics.cy
    inside = (z > 0) & (u >= 0) & (u < intrinsics.width) & (v >= 0) & (v < intrinsics.height)
    inside &= np.linalg.norm(offsets, axis=-1) <= max_distance
    return inside.sum(axis=1)


@dataclass(frozen=True)
class _Sweep:
    """How far a breadth-first search got: ``found`` is (states, actions) from the root, None if
    the robot can move but no state it reached sees a frontier point, ``()`` if it cannot move."""

    found: tuple[list, list[str]] | None | tuple[()]
    n_searched: int  # states reached, the root included
    budget_spent: bool  # stopped at MAX_BFS_STATES with states still unexplored


def expand_layer(space: RobotSpace, layer: list, parents: dict, free_cache: dict,
                 checker: CollisionChecker) -> tuple[list, list[Hashable], bool]:
    """One depth of a breadth-first search over the moves ``checker`` lets through (every move one
    step, rotations included): the states first reached from ``layer``, their keys, and whether any
    of those moves translates. Each new state is recorded in ``parents`` (key -> (parent key, action,
    state)), the first free way in, in BFS order; ``free_cache`` keeps the collision test of each
    (from, to) position pair, which many states share."""
    children: list[tuple[Hashable, Any, str, Hashable, tuple]] = []
    for state in layer:
        key = space.state_key(state)
        for action, nxt in space.neighbours(state):
            k = space.state_key(nxt)
            if k not in parents:
                children.append((k, nxt, action, key, (space.position_key(state), space.position_key(nxt))))
    unknown = list(dict.fromkeys(c[4] for c in children if c[4] not in free_cache))
    if unknown:
        a = np.stack([space.camera_centre(e[0]) for e in unknown]).reshape(-1, 3)
        b = np.stack([space.camera_centre(e[1]) for e in unknown]).reshape(-1, 3)
        free_cache.update(zip(unknown, checker.segments_free(a, b).tolist()))
    reached, keys, moved = [], [], False
    for k, nxt, action, parent, edge in children:
        if free_cache[edge] and k not in parents:
            parents[k] = (parent, action, nxt)
            reached.append(nxt)
            keys.append(k)
            moved |= edge[0] != edge[1]
    return reached, keys, moved


def path_to(parents: dict, key: Hashable) -> tuple[list, list[str]]:
    """(states, actions) from the BFS root to ``key``, through ``parents`` (see :func:`expand_layer`)."""
    states, actions = [], []
    while parents[key] is not None:
        key, action, state = parents[key]
        states.append(state)
        actions.append(action)
    return states[::-1], actions[::-1]


def _bfs_plan(space: RobotSpace, root: Any, frontier: np.ndarray, checker: CollisionChecker, intrinsics: Intrinsics,
              reach: float, visited: set, min_count: int,
              avoid_positions: frozenset = frozenset()) -> _Sweep:
    """Breadth-first over action-space states (every move costs one step, rotations included) to
    the nearest unvisited state that sees at least ``min_count`` frontier points; of the states at
    that depth, the one that sees the most (ties: BFS order, which follows the move order). If no
    reachable state sees that many, the nearest of those that see the most (at least one).
    ``avoid_positions``: ``space.position_key`` of positions where no state is a goal."""
    root_key = space.state_key(root)
    parents: dict[Hashable, tuple[Hashable, str, Any] | None] = {root_key: None}
    layer = [root]
    free_cache: dict[tuple, bool] = {}
    moved = False
    best: tuple[int, Hashable] = (0, root_key)  # most frontier points seen by a fresh state so far
    while layer and len(parents) < MAX_BFS_STATES:
        layer, keys, translated = expand_layer(space, layer, parents, free_cache, checker)
        moved |= translated
        if not layer:
            break
        fresh = np.array([k not in visited and space.position_key(s) not in avoid_positions for k, s in zip(keys, layer)])
        if not fresh.any():
            continue
        counts = np.zeros(len(layer), dtype=np.int64)
        counts[fresh] = count_in_view(frontier, np.stack([space.pose(s) for s, f in zip(layer, fresh) if f]),
                                      intrinsics, reach)
        if counts.max() >= min_count:
            return _Sweep(path_to(parents, keys[int(np.argmax(counts))]), len(parents), False)
        if counts.max() > best[0]:
            best = (int(counts.max()), keys[int(np.argmax(counts))])
    budget_spent = bool(layer) and len(parents) >= MAX_BFS_STATES
    if best[0] > 0:
        # No pose sees min_count any more (late in an episode the frontier is scattered in small
        # pieces): the nearest of those that see the most of it, rather than stopping early.
        return _Sweep(path_to(parents, best[1]), len(parents), budget_spent)
    return _Sweep(None if moved or space.can_rotate else (), len(parents), budget_spent)


@dataclass(frozen=True)
class FrontierSearch:
    """What :func:`frontier_search` found: ``status`` "ok" (``states`` and ``actions`` lead to the
    goal), "explored" (no frontier left, or none seen from a pose the search reached) or
    "no_free_move" (the robot cannot move at all)."""

    status: str
    states: list
    actions: list[str]
    n_frontier: int
    n_searched: int = 0
    """States the breadth-first search reached (the robot's own included)."""
    budget_spent: bool = False
    """The search stopped at :data:`MAX_BFS_STATES` with reachable states left unexplored."""
    reach: float = math.inf
    """How far a frontier point may be from a pose that looks at it, metres."""

    @property
    def reason(self) -> str:
        """Why the status, in words that agree with it (a plan's ``reason``)."""
        if self.status == "ok":
            return f"nearest pose that sees some of the {self.n_frontier} frontier points is {len(self.actions)} moves away"
        if self.status == "no_free_move":
            return "every translation from here passes too close to a mapped obstacle"
        if self.n_frontier == 0:
            return "explored: no frontier left between seen-free and unknown space"
        sees = "sees one" + (f" within {self.reach:g} m" if math.isfinite(self.reach) else "")
        if self.budget_spent:
            return (f"explored as far as the search reaches: {self.n_frontier} frontier points remain, but none of the "
                    f"{self.n_searched:,} poses nearest the robot (the search budget, MAX_BFS_STATES) that it has not "
                    f"been at {sees}; poses farther away were not searched")
        return (f"explored: {self.n_frontier} frontier points remain, but no pose the robot can reach (all "
                f"{self.n_searched:,} searched) and has not been at {sees}: the rest of the frontier is out of reach")


def frontier_search(space: RobotSpace, root: Any, proxies: ProxyPoints, checker: CollisionChecker,
                    intrinsics: Intrinsics, reach: float, visited: set | None = None,
                    robot_positions: np.ndarray | None = None,
                    avoid_positions: frozenset = frozenset()) -> FrontierSearch:
    """The moves to the nearest reachable pose that sees the frontier, and why not if there is none.

    ``visited``: ``space.state_key`` of every pose the robot has been at
    (the root counts as visited whether listed or not); none of them is a goal.
    ``robot_positions``: [K, 3] camera centres so far (known free, see :func:`frontier_points`).
    ``avoid_positions``: ``space.position_key`` of positions where no pose is a goal (an escape
    from a robot that only turns goes to a position it has never been at: back and forth between
    two known ones is no escape)."""
    visited = set(visited or ()) | {space.state_key(root)}
    frontier = frontier_points(proxies, robot_positions)
    if len(frontier) == 0:
        return FrontierSearch("explored", [], [], 0, reach=reach)
    min_count = max(1, math.ceil(MIN_FRONTIER_FRACTION * len(frontier)))
    sweep = _bfs_plan(space, tuple(root), frontier, checker, intrinsics, reach, visited, min_count, avoid_positions)
    found = sweep.found
    if found is None:  # the robot can move, but no pose in reach is worth going to
        status, states, actions = "explored", [], []
    elif not found or not found[1]:
        status, states, actions = "no_free_move", [], []
    else:
        status, (states, actions) = "ok", found
    return FrontierSearch(status, states, actions, len(frontier), sweep.n_searched, sweep.budget_spent, reach)


def frontier_path(space: RobotSpace, root: Any, proxies: ProxyPoints, checker: CollisionChecker, intrinsics: Intrinsics,
                  reach: float, visited: set | None = None, robot_positions: np.ndarray | None = None,
                  avoid_positions: frozenset = frozenset()) -> tuple[str, list, list[str], int]:
    """(status, states, actions, n_frontier) of :func:`frontier_search` (same arguments)."""
    search = frontier_search(space, root, proxies, checker, intrinsics, reach, visited, robot_positions, avoid_positions)
    return search.status, search.states, search.actions, search.n_frontier


def frontier_reach(space: RobotSpace, sensor_range: float) -> float:
    """How far a frontier may be from the camera to count as looked at: a few moves, within range."""
    step = space.max_move_length
    return min(sensor_range, 3.0 * step if math.isfinite(step) else sensor_range)
