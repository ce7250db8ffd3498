"""No silent traps: what blocks the robot's way out, and the escape when it is trapped.

A plan that cannot translate says ``no_free_move`` (with what blocked the moves), never ``ok`` with
rotations only; and a robot that has not translated for ``trap_steps`` frames, or that has nothing
to gain over the whole horizon although it could move, is led by the frontier search to the
nearest reachable pose elsewhere that sees unexplored space (status ``escape``).

A one-step strategy (greedy, scone, random) is also trapped when its last ``stall_steps`` frames
added almost nothing to the map: each of its moves is chosen for what the next frame will show,
so frames in a row that show nothing mean its gain is wrong here. Greedy on indoor_hard turned in
runs of 3-5 with a forward move between, which reset the translation count, and spent 36 % of
its steps turning without gain. It then takes its best move that translates: the frontier path
instead was worse (on indoor_simple, scone's frontier poses showed nothing for 29 frames, and
"nothing reachable sees unexplored space" came while its own moves still found new rooms). A
look-ahead strategy may cross explored space for several frames on its way to a view it expects
to pay; its horizon's gain is what the trap test judges.

Every strategy tries its ways out through :func:`escape_trap`: first under the plan's own collision
checker, then, if none leads anywhere, the frontier path and the nearest new position again with
the observed map alone as obstacles (the Imagined Gaussians can close a pocket the true mesh leaves
open; the robot's safety layer refuses what the map missed).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from magician.schemas import Beam, PlanParams, PlanStats, PlanStatus

from .collision import CollisionChecker
from .frontier import MAX_BFS_STATES, expand_layer, frontier_path, frontier_reach, path_to
from .plan_reply import plan_outcome, visited_keys
from .session_view import PlanOutcome, SessionView

TRAP_GAIN_FRACTION = 1e-3
"""A best accumulated gain below this fraction of one fully novel planning frame (its pixel count)
is nothing to gain over the horizon: with free translations, that is a trap, not exploration."""

PAST_IMAGINED = "no way out of the imagined surface; "
"""What an escape's reason says when only the observed map's checker let it through (:func:`escape_trap`)."""

STALL_GROWTH_FRACTION = 5e-3
"""A frame that adds fewer new map points than this fraction of its points within the bounds added
(almost) nothing: on indoor_hard, frames with no ground-truth gain added at most 0.6 % (depth
noise lands a few points in voxels that are not full yet), frames with a gain of 0.05 % of the
surface 0.8 % or more."""


def added_nothing(n_added: int, n_points: int) -> bool:
    """The frame's ``n_added`` new map points, of its ``n_points`` within the bounds, are (almost)
    nothing (see :data:`STALL_GROWTH_FRACTION`); a frame with no point within the bounds is."""
    return n_added < STALL_GROWTH_FRACTION * n_points or n_points == 0



def root_translations(view: SessionView, max_turns: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """(starts, ends) [K, 3]: the translations from the current position, from the current pose or
    any pose turning in place reaches (a wheeled robot turns before it drives); ``max_turns`` caps
    the orientations visited."""
    space = view.spec.action_space
    root = space.snap(view.current_pose)
    here, position = space.camera_centre(root), space.position_key(root)
    seen, todo, ends = {space.state_key(root)}, [root], {}
    while todo and len(seen) <= max_turns:
        for _, state in space.neighbours(todo.pop()):
            if space.position_key(state) != position:
                end = space.camera_centre(state)
                ends.setdefault(tuple(np.round(end, 6)), end)
            elif space.state_key(state) not in seen:
                seen.add(space.state_key(state))
                todo.append(state)
    ends_array = np.array(list(ends.values())).reshape(-1, 3)
    return np.repeat(here[None], len(ends_array), axis=0), ends_array


@dataclass(frozen=True)
class Exits:
    """The translations from the current position (see :func:`root_translations`) and what blocks them."""

    n_moves: int
    """Translations the action space offers here."""
    n_free: int
    n_refused: int
    """Blocked because the robot refused them before (either way)."""
    patches_left_out: bool
    """The refusal patches were left out of this plan: they would have blocked every translation."""

    def blocked_reason(self, radius: float, rotations: bool) -> str:
        """Why no translation is free (``rotations``: the plan turns in place instead)."""
        if self.n_moves == 0:
            text = "the action space offers no translation from the current position"
        else:
            text = f"no free translation from the current position: refusals blocked {self.n_refused} of the " \
                   f"{self.n_moves} moves, mapped or imagined obstacles within {radius:.2f} m the other " \
                   f"{self.n_moves - self.n_refused}"
            if self.n_refused == 0:
                text = f"every move from the current position passes within {radius:.2f} m of a mapped obstacle " \
                       f"(or an imagined one): {self.n_moves} translations blocked"
            if self.patches_left_out:
                text += " (the refusal patches were left out, and still nothing translates)"
        return text + ("; only rotations are planned" if rotations else "")


def root_exits(view: SessionView, checker: CollisionChecker) -> Exits:
    """Count the translations from the current position that ``checker`` lets through."""
    starts, ends = root_translations(view)
    free = checker.segments_free(starts, ends)
    refused = sum(checker.is_refused(a, b) for a, b in zip(starts, ends))
    return Exits(len(ends), int(free.sum()), int(refused), bool(checker.refusals) and not checker.patches)


@dataclass(frozen=True)
class Trap:
    """Why the robot is trapped, and whether the way out must be a translation."""

    reason: str
    must_move: bool
    """The robot has only turned for a while: the escape goes to a position it has never been at."""
    stalled: bool = False
    """A one-step strategy's frames added nothing (``stall_steps``): it takes its best move that
    translates (:func:`best_translation`), and the frontier path only if none is free."""


def find_trap(view: SessionView, params: PlanParams, best_total: float, exits: Exits,
              nothing: float | None = None, one_step: bool = False) -> Trap | None:
    """Why the robot is trapped although it could translate, or ``None``: it has not translated for
    ``trap_steps`` frames, or (``one_step``: a strategy that scores the next frame only) its last
    ``stall_steps`` frames added nothing to the map, or the best beam gains nothing over the whole
    horizon (``trap_steps`` 0: never). ``nothing``: the gain that counts as nothing, in the
    strategy's own unit (default: :data:`TRAP_GAIN_FRACTION` of the planning frame's pixels, for
    the rendered gains)."""
    if params.trap_steps == 0 or exits.n_free == 0:
        return None
    if view.frames_since_translation >= params.trap_steps:
        return Trap(f"no translation for {view.frames_since_translation} frames (trap_steps {params.trap_steps})", True)
    if one_step and params.stall_steps and view.frames_without_growth >= params.stall_steps:
        return Trap(f"the last {view.frames_without_growth} frames added almost nothing to the map "
                    f"(stall_steps {params.stall_steps})", True, stalled=True)
    camera = view.spec.planning_camera
    if nothing is None:
        nothing = TRAP_GAIN_FRACTION * camera.width * camera.height
    if best_total < nothing:
        return Trap(f"best accumulated gain {best_total:.2g} over the horizon while {exits.n_free} translations "
                    "are free", False)
    return None


def plan_escape(view: SessionView, params: PlanParams, checker: CollisionChecker, trap: Trap, stats: PlanStats,
                first_plan_gain: float | None, return_beams: bool, past_imagined: bool = False) -> PlanOutcome | None:
    """The frontier path to the nearest reachable pose that sees unexplored space (at a position
    never visited, if ``trap.must_move``), as an ``escape`` plan whose moves are all to be executed
    (up to the horizon; gains 0: the path is not scored); ``None`` if there is none.
    ``past_imagined``: ``checker`` is the map's alone (see :func:`escape_trap`)."""
    t0 = time.perf_counter()
    space = view.spec.action_space
    avoid = frozenset(space.position_key(space.snap(pose)) for pose in view.camera_poses) if trap.must_move else frozenset()
    status, states, actions, n_frontier = frontier_path(
        space, space.snap(view.current_pose), view.proxies, checker, view.spec.planning_camera,
        frontier_reach(space, view.spec.sensor_range), visited_keys(space, view.camera_poses),
        np.array([pose[:3, 3] for pose in view.camera_poses]), avoid_positions=avoid,
    )
    if status != "ok":
        return None
    n_moves = len(actions)
    states, actions = states[: params.horizon], actions[: params.horizon]
    poses = [space.pose(s) for s in states]
    gains = [0.0] * len(actions)
    elapsed = time.perf_counter() - t0
    stats = stats.model_copy(update={"time_s": stats.time_s + elapsed,
                                     "stage_times_s": {**stats.stage_times_s, "escape": elapsed}})
    beams = [Beam(poses=np.stack(poses), actions=actions, gain=0.0)] if return_beams else None
    where = "at a position not visited yet " if avoid else ""
    past = PAST_IMAGINED if past_imagined else ""
    reason = (f"escape: {trap.reason}; {past}heading for the nearest reachable pose {where}that sees unexplored space, "
              f"{n_moves} moves away ({n_frontier} frontier points)")
    # The robot goes there before it asks again (up to the horizon). Escaping one move at a time, a
    # wheeled robot turned left and right between two frontier poses at equal distance for 50 steps
    # (scone, indoor_simple start 0: coverage stuck at 0.27 from step 25 on).
    travel = params.merged(execute_steps=len(actions))
    return plan_outcome(view, travel, poses, actions, gains, stats, status=PlanStatus.ESCAPE, reason=reason,
                        beams=beams, first_plan_gain=first_plan_gain)


def best_translation(space, root, states, gains) -> int | None:
    """Index of the best-gain state of ``states`` (children of ``root``) at another position than
    ``root``'s (ties: the first), or ``None`` if none translates: what a stalled one-step strategy
    takes instead of one more turn in place."""
    here = space.position_key(root)
    moving = [i for i, state in enumerate(states) if space.position_key(state) != here]
    return max(moving, key=lambda i: (gains[i], -i)) if moving else None


def stall_reason(trap: Trap, action: str) -> str:
    return f"escape: {trap.reason}; its best move that translates ({action}) instead of a turn in place"


def trap_ways_out(trap: Trap) -> tuple[str, ...]:
    """The ways out a trapped plan tries, in order: ``"frontier"`` (:func:`plan_escape`) and
    ``"translate"`` (the strategy's best move that translates, :func:`best_translation`) and
    ``"new_position"`` (:func:`plan_new_position`). A stalled
    one-step strategy translates first; a robot that has only turned takes the frontier path, else
    translates, else goes to the nearest new position (with no frontier pose at a new position in
    reach, magician turned left and right for 45 steps on indoor_normal start 4, saying 'ok'); one
    with nothing to gain takes the frontier path, else goes to the nearest new position."""
    if trap.stalled:
        return "translate", "frontier"
    return ("frontier", "translate", "new_position") if trap.must_move else ("frontier", "new_position")


def escape_trap(view: SessionView, params: PlanParams, trap: Trap, checker: CollisionChecker,
                map_only: Callable[[], CollisionChecker] | None, translate: Callable[[], PlanOutcome | None],
                stats: PlanStats, first_plan_gain: float | None, return_beams: bool) -> PlanOutcome | None:
    """The first of :func:`trap_ways_out` that leads somewhere, or ``None``: the frontier path and the
    nearest new position under ``checker``, the strategy's own ``translate``, then (``map_only``, the
    observed map's checker without Imagined Gaussians) the frontier path and the new position again
    past the imagined surface. That surface can close a pocket the map leaves open: on indoor_normal
    start 4, magician was shut in three positions whose ways out were all free on the true mesh and
    all through Gaussians of opacity >= 0.7, and it turned in place for 50 steps. The robot's safety
    layer refuses a move into what the map missed, and the refusal then blocks it."""
    ways = trap_ways_out(trap)
    rounds = [(checker, False)] + ([(map_only, True)] if map_only is not None else [])
    for chosen, past_imagined in rounds:
        if past_imagined:
            chosen = chosen()
        for way_out in ways:
            if way_out == "translate":
                outcome = None if past_imagined else translate()
            elif way_out == "new_position":
                outcome = plan_new_position(view, params, chosen, trap, stats, first_plan_gain, past_imagined)
            else:
                outcome = plan_escape(view, params, chosen, trap, stats, first_plan_gain, return_beams, past_imagined)
            if outcome is not None:
                return outcome
    return None


def plan_new_position(view: SessionView, params: PlanParams, checker: CollisionChecker, trap: Trap, stats: PlanStats,
                      first_plan_gain: float | None, past_imagined: bool = False) -> PlanOutcome | None:
    """The shortest free path (turns included) to a position the robot has never been at, as an
    ``escape`` plan executed whole (up to the horizon), or ``None``: the way out when no move from
    the current heading translates (magician on indoor_normal start 4 turned left and right where
    only a half turn led on, and the free translations of :func:`root_exits` need turns first).
    ``past_imagined``: ``checker`` is the map's alone (see :func:`escape_trap`)."""
    space = view.spec.action_space
    root = space.snap(view.current_pose)
    been = {space.position_key(space.snap(pose)) for pose in view.camera_poses}
    path = nearest_new_position(space, root, been, checker)
    if path is None:
        return None
    states, actions = path
    n_moves = len(actions)
    states, actions = states[: params.horizon], actions[: params.horizon]
    reason = (f"escape: {trap.reason}; {PAST_IMAGINED if past_imagined else ''}"
              f"no move from this heading translates: heading for the nearest position not visited yet, "
              f"{n_moves} moves away")
    return plan_outcome(view, params.merged(execute_steps=len(actions)), [space.pose(s) for s in states],
                        actions, [0.0] * len(actions), stats, status=PlanStatus.ESCAPE, reason=reason,
                        first_plan_gain=first_plan_gain)


def nearest_new_position(space, root, been: set, checker: CollisionChecker) -> tuple[list, list[str]] | None:
    """(states, actions) of the shortest path ``checker`` lets through (breadth first, turns
    included) from ``root`` to a position key not in ``been``, or ``None`` if none is in reach."""
    parents: dict = {space.state_key(root): None}
    layer, free_cache = [root], {}
    while layer and len(parents) < MAX_BFS_STATES:
        layer, keys, _ = expand_layer(space, layer, parents, free_cache, checker)
        goal = next((key for key, state in zip(keys, layer) if space.position_key(state) not in been), None)
        if goal is not None:
            return path_to(parents, goal)
    return None
