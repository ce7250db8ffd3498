"""Frontier-based exploration (FBE): go to the nearest reachable frontier and look at it.

A frontier proxy point is seen-free (carved) and has a never-seen lattice neighbour. The robot
searches its action space breadth-first through moves the map allows (the same collision test as
MAGICIAN's) for the nearest pose that sees frontier points within reach, and returns the moves
there. There is no gain model: gains are reported as the number of frontier points the final
pose sees, on that step only.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, Hashable

import numpy as np
import torch
from scipy.spatial import cKDTree

from magician.schemas import DroneGridSpace, Intrinsics

from .collision import CollisionChecker
from .proxies import ProxyPoints
from .search import state_key

MAX_BFS_STATES = 5000
"""Planar search budget: states explored before giving up on finding a frontier."""


def frontier_points(proxies: ProxyPoints) -> np.ndarray:
    """[F, 3] world positions of carved proxies with at least one never-seen 6-neighbour."""
    nx, ny, nz = proxies.lattice_shape
    free = proxies.carved.reshape(nx, ny, nz)
    unknown = (~proxies.ever_in_view).reshape(nx, ny, nz)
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
    cam = np.einsum("kji,kfj->kfi", R, points[None] - t[:, None])  # world -> camera: R^T (p - t)
    z = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intrinsics.fx * cam[..., 0] / z + intrinsics.cx
        v = intrinsics.fy * cam[..., 1] / z + intrinsics.cy
    inside = (z > 0) & (u >= 0) & (u < intrinsics.width) & (v >= 0) & (v < intrinsics.height)
    inside &= np.linalg.norm(points[None] - t[:, None], axis=-1) <= max_distance
    return inside.sum(axis=1)


def _drone_plan(space: DroneGridSpace, root: tuple, frontier: np.ndarray, checker: CollisionChecker,
                intrinsics: Intrinsics, reach: float) -> tuple[list[tuple], list[str]] | None:
    """States and actions from ``root`` to the nearest grid pose that sees the frontier."""
    positions = space.positions()  # [nx, ny, nz, 3]
    flat = positions.reshape(-1, 3)
    blocked = np.zeros(len(flat), dtype=bool)
    if checker.tree is not None:
        blocked = np.array([bool(n) for n in checker.tree.query_ball_point(flat, checker.radius)])
    # Only cells with a frontier point within reach can see one: test orientations there only.
    near = cKDTree(frontier).query(flat, distance_upper_bound=reach)[0] < math.inf
    orientations = [(ie, ia) for ie in range(space.n_elevation) for ia in range(space.n_azimuth)]

    def best_orientation(cell: tuple) -> tuple[int, tuple[int, int]]:
        poses = np.stack([space.pose((*cell, ie, ia)) for ie, ia in orientations])
        counts = count_in_view(frontier, poses, intrinsics, reach)
        k = int(np.argmax(counts))
        return int(counts[k]), orientations[k]

    start = tuple(root[:3])
    parents: dict[tuple, tuple | None] = {start: None}
    queue = deque([start])
    moves = [m for m in space.MOVES if m[1] < 3]  # translations only
    while queue:
        cell = queue.popleft()
        if near[np.ravel_multi_index(cell, space.shape[:3])]:
            seen, orientation = best_orientation(cell)
            if seen > 0 and not (cell == start and orientation == tuple(root[3:])):
                return _drone_path(space, root, parents, cell, orientation)
        steps = []
        for _, axis, delta in moves:
            nxt = list(cell)
            nxt[axis] += delta
            nxt = tuple(nxt)
            if nxt in parents or not 0 <= nxt[axis] < space.shape[axis]:
                continue
            if blocked[np.ravel_multi_index(nxt, space.shape[:3])]:
                continue
            steps.append(nxt)
        if steps:
            a = np.repeat(space.position(*cell)[None], len(steps), axis=0)
            b = np.stack([space.position(*s) for s in steps])
            for nxt, ok in zip(steps, checker.segments_free(a, b)):
                if ok and nxt not in parents:
                    parents[nxt] = cell
                    queue.append(nxt)
    return None


def _drone_path(space: DroneGridSpace, root: tuple, parents: dict, goal: tuple, orientation: tuple[int, int]):
    cells = [goal]
    while parents[cells[-1]] is not None:
        cells.append(parents[cells[-1]])
    cells.reverse()
    label = {(axis, delta): name for name, axis, delta in space.MOVES}
    states, actions = [], []
    ie, ia = root[3], root[4]
    for prev, cell in zip(cells, cells[1:]):
        axis = next(i for i in range(3) if prev[i] != cell[i])
        actions.append(label[(axis, cell[axis] - prev[axis])])
        states.append((*cell, ie, ia))
    while ie != orientation[0]:
        delta = 1 if orientation[0] > ie else -1
        ie += delta
        actions.append(label[(3, delta)])
        states.append((*goal, ie, ia))
    n = space.n_azimuth
    forward = (orientation[1] - ia) % n
    delta = 1 if forward <= n - forward else -1
    while ia != orientation[1]:
        ia = (ia + delta) % n
        actions.append(label[(4, delta)])
        states.append((*goal, ie, ia))
    return states, actions


def _planar_plan(space: Any, root: tuple, frontier: np.ndarray, checker: CollisionChecker,
                 intrinsics: Intrinsics, reach: float) -> tuple[list[tuple], list[str]] | None:
    """Breadth-first over (x, y, yaw) states to the nearest one that sees the frontier."""
    root_key = state_key(space, root)
    parents: dict[Hashable, tuple[Hashable, str, tuple] | None] = {root_key: None}
    states = {root_key: root}
    layer = [root]
    while layer and len(parents) < MAX_BFS_STATES:
        children: list[tuple[Hashable, tuple, str, tuple]] = []
        for state in layer:
            key = state_key(space, state)
            for action, nxt in space.neighbours(state):
                k = state_key(space, nxt)
                if k not in parents and all(k != c[0] for c in children):
                    children.append((k, nxt, action, key))
        if not children:
            return None
        a = np.stack([space.pose(states[c[3]])[:3, 3] for c in children])
        b = np.stack([space.pose(c[1])[:3, 3] for c in children])
        free = checker.segments_free(a, b)
        layer = []
        for (k, nxt, action, parent), ok in zip(children, free):
            if ok:
                parents[k] = (parent, action, nxt)
                states[k] = nxt
                layer.append(nxt)
        if layer:
            counts = count_in_view(frontier, np.stack([space.pose(s) for s in layer]), intrinsics, reach)
            hits = np.nonzero(counts > 0)[0]
            if len(hits):
                key = state_key(space, layer[int(hits[0])])
                path_states, path_actions = [], []
                while parents[key] is not None:
                    parent, action, state = parents[key]
                    path_states.append(state)
                    path_actions.append(action)
                    key = parent
                return path_states[::-1], path_actions[::-1]
    return None


def frontier_path(space: Any, root: Any, proxies: ProxyPoints, checker: CollisionChecker, intrinsics: Intrinsics,
                  reach: float) -> tuple[str, list, list[str], int]:
    """(status, states, actions, n_frontier): status is "ok", "explored" (no frontier left) or
    "no_free_move" (no frontier reachable through free moves)."""
    frontier = frontier_points(proxies)
    if len(frontier) == 0:
        return "explored", [], [], 0
    if isinstance(space, DroneGridSpace):
        found = _drone_plan(space, tuple(root), frontier, checker, intrinsics, reach)
    else:
        found = _planar_plan(space, tuple(root), frontier, checker, intrinsics, reach)
    if found is None or not found[1]:
        return "no_free_move", [], [], len(frontier)
    return "ok", found[0], found[1], len(frontier)


def frontier_reach(space: Any, sensor_range: float) -> float:
    """How far a frontier may be from the camera to count as looked at: a few moves, within range."""
    if isinstance(space, DroneGridSpace):
        step = float(np.max(space.step))
    else:
        step = space.step
    return min(sensor_range, 3.0 * step if math.isfinite(step) else sensor_range)
