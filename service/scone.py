"""``scone``: SCONE-style next best view (NeurIPS 2022): one step, scored by a volumetric
integral of a visibility gain over the proxy points. No Gaussian rendering.

For each move the action space offers from the current pose (the moves the collision test lets
through, as ``greedy`` expands them), the gain of the view it leads to is the Monte-Carlo integral
over the proxy points in its frustum of

    occupancy(p) x visibility(p) x novelty(p)

- occupancy: the session's occupancy model (``view.occupancy.predict``), the probability that p is
  matter;
- visibility: the probability that the ray from the camera to p is not stopped before it, the
  product of ``1 - occupancy`` over the lattice cells it crosses (marched every half proxy spacing,
  each cell once, p's own cell and anything outside the bounds left out);
- novelty: 1 where p is not on the observed surface yet (``ProxyPoints.observed``), else 0.

The integrand is 0 wherever occupancy x novelty is, so the samples are drawn uniformly among the
frustum's points where it is not (:data:`SAMPLES_PER_VIEW`, from the session's seeded generator):
the estimate is that support's size times the mean over the samples, in proxy points (about
``spacing^3`` of volume each). A support no larger than the sample count is integrated exactly.

The plan handles a blocked or trapped robot as ``greedy`` does (``no_free_move``, ``explored``
against the first plan's gain, the frontier escape of :mod:`.traps`), so a comparison of the two
is a comparison of their gains.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Any

import numpy as np
import torch
from torch import Tensor

from magician.schemas import Beam, Intrinsics, PlanParams, PlanStats, PlanStatus, RobotSpace

from .collision import CollisionChecker
from .gaussians import build_gaussians
from .pipeline import collision_checker
from .plan_reply import plan_outcome, visited_keys
from .proxies import ProxyPoints
from .session_view import PlanOutcome, SessionView
from .traps import best_translation, escape_trap, find_trap, root_exits, stall_reason

SAMPLES_PER_VIEW = 512
"""Monte-Carlo samples per candidate view (SCONE samples a few thousand points per view on a GPU)."""
NOTHING_TO_SEE = 0.5
"""A visibility gain below half a proxy point (of novel, occupied, visible volume) is nothing to
gain: the trap test's floor in scone's unit (the rendered gains' floor is in pixels)."""
MARCH_STEP_SPACINGS = 0.5
"""Ray-marching step of the visibility, in proxy spacings: no lattice cell a ray crosses by more
than half a spacing is skipped."""


def in_frustum(points: Tensor, c2w: np.ndarray, intrinsics: Intrinsics, max_distance: float) -> Tensor:
    """[P] bool: the ``points`` [P, 3] (world metres) in front of the camera ``c2w`` [4, 4], inside its
    image and within ``max_distance`` metres of it."""
    pose = torch.as_tensor(np.asarray(c2w), dtype=torch.float32, device=points.device)
    relative = points - pose[:3, 3]
    camera = relative @ pose[:3, :3]  # R^T (p - t) for row vectors
    z = camera[:, 2]
    z_safe = torch.where(z > 0, z, torch.ones_like(z))
    u = intrinsics.fx * camera[:, 0] / z_safe + intrinsics.cx
    v = intrinsics.fy * camera[:, 1] / z_safe + intrinsics.cy
    inside = (z > 0) & (u >= 0) & (u < intrinsics.width) & (v >= 0) & (v < intrinsics.height)
    return inside & (torch.linalg.vector_norm(relative, dim=1) <= max_distance)


def ray_visibility(origin: np.ndarray, targets: Tensor, target_index: Tensor, occupancy: Tensor,
                   proxies: ProxyPoints) -> Tensor:
    """[M] probability that nothing occupied stops the ray from ``origin`` [3] (world metres) to each
    of the ``targets`` [M, 3] before it reaches them: the product of ``1 - occupancy`` [P] over the
    lattice cells the ray crosses, each once, leaving out the target's own cell (``target_index``
    [M], its proxy = its lattice cell) and the ray's part outside the bounds (free)."""
    if targets.shape[0] == 0:
        return torch.zeros(0, device=targets.device)
    device = targets.device
    start = torch.as_tensor(np.asarray(origin, dtype=np.float64), dtype=torch.float32, device=device)
    delta = targets - start
    distance = torch.linalg.vector_norm(delta, dim=1).clamp_min(1e-9)
    direction = delta / distance[:, None]
    step = MARCH_STEP_SPACINGS * proxies.spacing
    t = torch.arange(1, int(math.ceil(float(distance.max()) / step)) + 1, device=device, dtype=torch.float32) * step
    samples = start + t[None, :, None] * direction[:, None, :]  # [M, S, 3]
    shape = torch.as_tensor(proxies.lattice_shape, device=device)
    origin = torch.as_tensor(proxies.origin, dtype=torch.float32, device=device)
    size = torch.as_tensor(proxies.cell_size, dtype=torch.float32, device=device)
    cell = torch.floor((samples - origin) / size).long()  # unclamped (cell_index clamps): outside stays outside
    inside = ((cell >= 0) & (cell < shape)).all(-1) & (t[None, :] < distance[:, None])
    flat = (cell[..., 0].clamp(0, shape[0] - 1) * shape[1] + cell[..., 1].clamp(0, shape[1] - 1)) * shape[2] \
        + cell[..., 2].clamp(0, shape[2] - 1)
    repeated = torch.zeros_like(inside)
    repeated[:, 1:] = flat[:, 1:] == flat[:, :-1]  # consecutive samples in one cell: count the cell once
    counted = inside & ~repeated & (flat != target_index[:, None])
    blocked = torch.where(counted, occupancy.to(device).index_select(0, flat.reshape(-1)).reshape(flat.shape),
                          torch.zeros((), device=device))
    return torch.prod(1.0 - blocked, dim=1)


def scone_gain(c2w: np.ndarray, proxies: ProxyPoints, occupancy: Tensor, novelty: Tensor, intrinsics: Intrinsics,
               max_distance: float, rng: np.random.Generator, samples: int = SAMPLES_PER_VIEW) -> float:
    """The Monte-Carlo estimate of ``sum_p occupancy x visibility x novelty`` over the proxies in the
    frustum of ``c2w`` [4, 4] (module docstring); ``novelty`` [P] in {0, 1}."""
    weight = occupancy * novelty
    support = (in_frustum(proxies.positions, c2w, intrinsics, max_distance) & (weight > 0)).nonzero().squeeze(1)
    n = int(support.numel())
    if n == 0:
        return 0.0
    if n > samples:  # uniform over the support, with replacement: unbiased for its sum
        support = support[torch.as_tensor(rng.integers(n, size=samples), device=support.device)]
    visible = ray_visibility(np.asarray(c2w)[:3, 3], proxies.positions[support], support, occupancy, proxies)
    return float((weight[support] * visible).sum()) * n / int(support.numel())


def free_moves(space: RobotSpace, root: Any, checker: CollisionChecker, visited: set) -> list[tuple[str, Any]]:
    """The moves from ``root`` the checker lets through, in the action space's order; those onto a
    pose the robot has been at are dropped while another is left (as the beam search does)."""
    moves = space.neighbours(root)
    if not moves:
        return []
    here = space.camera_centre(root)
    ends = np.stack([space.camera_centre(state) for _, state in moves]).reshape(-1, 3)
    free = checker.segments_free(np.repeat(here[None], len(moves), 0), ends)
    kept = [m for m, ok in zip(moves, free) if ok]
    fresh = [m for m in kept if space.state_key(m[1]) not in visited]
    return fresh or kept


def plan_scone(view: SessionView, params: PlanParams, return_beams: bool = False) -> PlanOutcome:
    """SCONE-style next best view: the free move whose view has the largest visibility gain (ties:
    the action space's move order). One step, whatever ``params.horizon`` says."""
    t0 = time.perf_counter()
    spec, space, proxies = view.spec, view.spec.action_space, view.proxies
    occupancy = view.occupancy.predict(proxies).to(torch.float32)
    t1 = time.perf_counter()
    # The occupied proxies are obstacles, as for every strategy; nothing here renders them.
    checker = collision_checker(view, build_gaussians(proxies, occupancy, drop_hidden=view.occupancy.drops_hidden))
    t2 = time.perf_counter()
    root = space.snap(view.current_pose)
    moves = free_moves(space, root, checker, visited_keys(space, view.camera_poses))
    rng = view.rng()
    novelty = (~proxies.observed).to(torch.float32)
    gains = [scone_gain(space.pose(state), proxies, occupancy, novelty, spec.planning_camera, spec.sensor_range, rng)
             for _, state in moves]
    t3 = time.perf_counter()
    n_moves = len(space.neighbours(root))
    stats = PlanStats(time_s=t3 - t0, stage_times_s={"occupancy": t1 - t0, "gaussians": t2 - t1, "search": t3 - t2},
                      n_candidates=n_moves, n_rejected=n_moves - len(moves))  # n_gaussians 0: nothing rendered
    drawn = rng.bit_generator.state
    exits = root_exits(view, checker)
    if not moves:
        return plan_outcome(view, params, [], [], [], stats, status=PlanStatus.NO_FREE_MOVE, rng_state=drawn,
                            reason=exits.blocked_reason(view.collision_radius, rotations=False))
    best = int(np.argmax(gains))
    action, state = moves[best]
    poses, actions, step_gains = [space.pose(state)], [action], [gains[best]]
    beams = None
    if return_beams:
        ranked = sorted(range(len(moves)), key=lambda i: (-gains[i], i))
        beams = [Beam(poses=space.pose(moves[i][1])[None], actions=[moves[i][0]], gain=gains[i]) for i in ranked]
    if exits.n_moves and not exits.n_free:
        return plan_outcome(view, params, poses, actions, step_gains, stats, status=PlanStatus.NO_FREE_MOVE, beams=beams,
                            reason=exits.blocked_reason(view.collision_radius, rotations=True), rng_state=drawn)
    status, reason = PlanStatus.OK, f"best of {len(moves)} moves, visibility gain {gains[best]:.1f} proxy points"
    reference, first_plan_gain = view.first_plan_gain, None
    if reference is None and gains[best] > 0:
        reference = first_plan_gain = gains[best]
    if reference is not None and gains[best] < params.explored_fraction * reference:
        status = PlanStatus.EXPLORED
        reason = (f"best visibility gain {gains[best]:.2f} is below {params.explored_fraction:g} x the first plan's "
                  f"{reference:.2f}: nothing novel left within reach")
    trap = find_trap(view, params, gains[best], exits, nothing=NOTHING_TO_SEE, one_step=True)
    if trap is not None:
        def translate() -> PlanOutcome | None:
            move = best_translation(space, root, [state for _, state in moves], gains)
            if move is None:
                return None
            return plan_outcome(view, params, [space.pose(moves[move][1])], [moves[move][0]], [gains[move]], stats,
                                status=PlanStatus.ESCAPE, reason=stall_reason(trap, moves[move][0]), beams=beams,
                                first_plan_gain=first_plan_gain)

        escape = escape_trap(view, params, trap, checker, lambda: collision_checker(view), translate, stats,
                             first_plan_gain, return_beams)
        if escape is not None:  # the frontier's path or the best move that translates; the draws still happened
            return replace(escape, update=replace(escape.update, rng_state=drawn))
    if trap is not None:
        reason += f" ({trap.reason}, but no reachable pose that sees unexplored space is worth an escape)"
    return plan_outcome(view, params, poses, actions, step_gains, stats, status=status, reason=reason, beams=beams,
                        rng_state=drawn, first_plan_gain=first_plan_gain)
