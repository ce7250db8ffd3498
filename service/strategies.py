"""Planning strategies (DESIGN §7), chosen per session by name.

Each is a :data:`~magician.service.session_view.Strategy`: it reads a session view and returns a
trajectory of poses reachable from the current pose by the session's action space, with the update
the session applies. Register a new strategy by adding it to :data:`STRATEGIES` and its name to
``magician.schemas.STRATEGY_NAMES``; the dispatcher hands a session its strategy when it creates it.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Any

import numpy as np

from magician.schemas import Beam, PlanParams, PlanStats, PlanStatus

from .fisher import plan_fisher
from .frontier import frontier_reach, frontier_search
from .gaussians import build_gaussians
from .pipeline import collision_checker, plan_beam_search, root_exits
from .plan_reply import plan_outcome, visited_keys
from .scone import plan_scone
from .session_view import PlanOutcome, SessionView, Strategy
from .traps import escape_trap, find_trap


def plan_random(view: SessionView, params: PlanParams, return_beams: bool = False) -> PlanOutcome:
    """Random walk: ``horizon`` uniformly random valid moves from the current pose.

    A move is valid when the action space allows it and its segment keeps the collision radius
    from the observed surface (the same map-based test as the other strategies). Gains are 0: this
    baseline has no gain model. The only beam is the trajectory itself.
    """
    start = time.perf_counter()
    space = view.spec.action_space
    checker = collision_checker(view)
    rng = view.rng()
    node: Any = space.snap(view.current_pose)
    poses: list[np.ndarray] = []
    actions: list[str] = []
    n_candidates = 0
    first_moves: list = []
    for _ in range(params.horizon):
        moves = space.neighbours(node)
        here = space.pose(node)[:3, 3]
        targets = np.array([space.pose(s)[:3, 3] for _, s in moves]).reshape(-1, 3)
        moves = [m for m, ok in zip(moves, checker.segments_free(np.repeat(here[None], len(moves), 0), targets)) if ok]
        if not moves:
            break
        if not actions:
            root_position = space.position_key(node)
            first_moves = [m for m in moves if space.position_key(m[1]) != root_position]
        n_candidates += len(moves)
        action, node = moves[int(rng.integers(len(moves)))]
        poses.append(space.pose(node))
        actions.append(action)
    gains = [0.0] * len(actions)
    elapsed = time.perf_counter() - start
    stats = PlanStats(time_s=elapsed, stage_times_s={"search": elapsed}, n_candidates=n_candidates)
    if not actions:
        return plan_outcome(
            view, params, poses, actions, gains, stats,
            status=PlanStatus.NO_FREE_MOVE,
            reason=f"the action space offers no move from {node}",
            rng_state=rng.bit_generator.state,
        )
    beams = [Beam(poses=np.stack(poses), actions=actions, gain=0.0)] if return_beams else None
    exits = root_exits(view, checker)
    drawn = rng.bit_generator.state
    if exits.n_moves and not exits.n_free:  # turning in place is all it can do: say so
        return plan_outcome(view, params, poses, actions, gains, stats, status=PlanStatus.NO_FREE_MOVE, beams=beams,
                            reason=exits.blocked_reason(view.collision_radius, rotations=True), rng_state=drawn)
    # No gain model, so only the map's growth can tell it is walking in circles (a one-step strategy).
    trap = find_trap(view, params, math.inf, exits, one_step=True)
    if trap is not None:
        def translate() -> PlanOutcome | None:
            if not first_moves:
                return None
            action, node = first_moves[int(rng.integers(len(first_moves)))]
            return plan_outcome(view, params, [space.pose(node)], [action], [0.0], stats, status=PlanStatus.ESCAPE,
                                reason=f"escape: {trap.reason}; a random move that translates ({action}) instead",
                                rng_state=rng.bit_generator.state)

        # Its checker is the map's already: no second round past an imagined surface.
        escape = escape_trap(view, params, trap, checker, None, translate, stats, None, return_beams)
        if escape is not None:
            return escape if escape.update.rng_state is not None else replace(
                escape, update=replace(escape.update, rng_state=drawn))  # the frontier's path; the draws happened
    return plan_outcome(view, params, poses, actions, gains, stats, beams=beams, rng_state=drawn)


def plan_magician(view: SessionView, params: PlanParams, return_beams: bool = False) -> PlanOutcome:
    """MAGICIAN: beam search over the Imagined-Gaussian coverage gain (N_b x N_d from params)."""
    return plan_beam_search(view, params, return_beams)


def plan_greedy(view: SessionView, params: PlanParams, return_beams: bool = False) -> PlanOutcome:
    """Greedy next-best view on the same gain: N_b = N_d = 1 whatever the params say."""
    return plan_beam_search(view, params, return_beams, greedy=True)


def plan_frontier(view: SessionView, params: PlanParams, return_beams: bool = False) -> PlanOutcome:
    """Frontier-based exploration: the moves to the nearest reachable pose that sees a frontier."""
    start = time.perf_counter()
    space = view.spec.action_space
    occupancy = view.occupancy.predict(view.proxies)
    gaussians = build_gaussians(view.proxies, occupancy, drop_hidden=view.occupancy.drops_hidden)
    checker = collision_checker(view, gaussians)
    t_map = time.perf_counter()
    visited = visited_keys(space, view.camera_poses)
    search = frontier_search(
        space, space.snap(view.current_pose), view.proxies, checker, view.spec.planning_camera,
        frontier_reach(space, view.spec.sensor_range), visited,
        np.array([pose[:3, 3] for pose in view.camera_poses]),
    )
    states, actions = search.states[: params.horizon], search.actions[: params.horizon]
    poses = [space.pose(s) for s in states]
    elapsed = time.perf_counter() - start
    stats = PlanStats(time_s=elapsed, stage_times_s={"map": t_map - start, "search": elapsed - (t_map - start)},
                      n_gaussians=len(gaussians), n_candidates=search.n_frontier)
    gains = [0.0] * len(actions)
    exits = root_exits(view, checker)
    if exits.n_moves and not exits.n_free:
        return plan_outcome(view, params, poses, actions, gains, stats, status=PlanStatus.NO_FREE_MOVE,
                            reason=exits.blocked_reason(view.collision_radius, rotations=bool(actions)))
    if search.status == "explored":
        return plan_outcome(view, params, poses, actions, gains, stats, status=PlanStatus.EXPLORED, reason=search.reason)
    if search.status == "no_free_move":
        return plan_outcome(view, params, poses, actions, gains, stats, status=PlanStatus.NO_FREE_MOVE,
                            reason=search.reason)
    beams = [Beam(poses=np.stack(poses), actions=actions, gain=0.0)] if return_beams else None
    return plan_outcome(view, params, poses, actions, gains, stats, reason=search.reason, beams=beams)


STRATEGIES: dict[str, Strategy] = {
    "random": plan_random,
    "scone": plan_scone,
    "greedy": plan_greedy,
    "fisher": plan_fisher,
    "frontier": plan_frontier,
    "magician": plan_magician,
}
"""Strategy name -> plan function (DESIGN §7), one for each of ``STRATEGY_NAMES``."""
