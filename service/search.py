"""Beam search over the action space for the trajectory of largest accumulated coverage gain.

Each beam carries its own novelty vector: a child scores its view under its parent's novelty, then
the Gaussians that view sees stop being novel for that child only (so a path never counts the same
surface twice). Every distinct pose is rendered once per plan, through the ``evaluate`` callback,
in one batch per depth, and its :class:`~magician.service.gain.ViewEffect` is shared by all beams
that reach it.

As in the official code, a beam does not step onto a pose the robot has already been at while it
has another free move: receding-horizon replanning otherwise dithers (go, replan, come back),
since each new frame reshuffles the imagined gains. A pose the robot has been at, or one earlier
on the same beam, may still be stepped onto, but gains nothing there: a static scene seen again
from the same pose shows nothing new. Its rendered gain would be the novel Gaussians it sees
through others (transmittance <= 0.5, so never marked seen), which no frame can ever show: in a
pocket of visited poses, beams of turns left and right scored ~8 per step that way, and magician
turned in place for 50 steps (indoor_normal start 4).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable, Hashable, Sequence

import numpy as np
import torch

from magician.schemas import PlanStatus, RobotSpace

from .collision import CollisionChecker
from .gain import ViewEffect

Evaluate = Callable[[np.ndarray], list[ViewEffect]]
"""poses [B, 4, 4] camera-to-world -> one ViewEffect per pose."""


@dataclass
class BeamPath:
    """One partial trajectory: the states and actions from the root, per-step gains, novelty."""

    states: list[Any]
    actions: list[str]
    gains: list[float]
    novelty: torch.Tensor
    total: float = 0.0

    @property
    def node(self) -> Any:
        return self.states[-1]


@dataclass
class SearchResult:
    best: BeamPath
    beams: list[BeamPath]
    n_poses_rendered: int = 0
    n_candidates: int = 0
    n_rejected: int = 0
    render_time_s: float = 0.0
    search_time_s: float = 0.0
    depth_reached: int = 0
    stopped: PlanStatus | None = None
    """``DEADLINE`` or ``CANCELLED`` when the search stopped before ``horizon``; ``None`` otherwise."""


class ViewCache:
    """Renders each distinct pose once per plan; batches the poses that are new at each depth."""

    def __init__(self, space: RobotSpace, evaluate: Evaluate):
        self.space = space
        self.evaluate = evaluate
        self.effects: dict[Hashable, ViewEffect] = {}
        self.render_time_s = 0.0

    def ensure(self, states: Sequence[Any]) -> None:
        missing: dict[Hashable, Any] = {}
        for s in states:
            key = self.space.state_key(s)
            if key not in self.effects and key not in missing:
                missing[key] = s
        if not missing:
            return
        t0 = time.perf_counter()
        poses = np.stack([self.space.pose(s) for s in missing.values()])
        for key, effect in zip(missing, self.evaluate(poses)):
            self.effects[key] = effect
        self.render_time_s += time.perf_counter() - t0

    def __getitem__(self, state: Any) -> ViewEffect:
        return self.effects[self.space.state_key(state)]


def expand(space: RobotSpace, beams: Sequence[BeamPath], checker: CollisionChecker | None,
           visited: frozenset = frozenset()) -> tuple[list[tuple[int, str, Any]], int]:
    """The collision-free children of ``beams`` as (beam rank, action, state), in deterministic order
    (beam rank, then the action space's move order), and the number rejected by the checker. Of a
    beam's free children, those at ``visited`` state keys are dropped if any other is left."""
    children: list[tuple[int, str, Any]] = []
    starts, ends = [], []
    for rank, beam in enumerate(beams):
        start = space.camera_centre(beam.node)
        for action, state in space.neighbours(beam.node):
            children.append((rank, action, state))
            starts.append(start)
            ends.append(space.camera_centre(state))
    if checker is None or not children:
        free = [True] * len(children)
    else:
        free = checker.segments_free(np.array(starts), np.array(ends)).tolist()
    kept = [c for c, ok in zip(children, free) if ok]
    if visited:
        fresh = {c[0] for c in kept if space.state_key(c[2]) not in visited}  # beams with a new pose
        kept = [c for c in kept if c[0] not in fresh or space.state_key(c[2]) not in visited]
    return kept, len(children) - sum(free)


def beam_search(
    space: RobotSpace,
    root: Any,
    base_novelty: torch.Tensor,
    evaluate: Evaluate,
    checker: CollisionChecker | None,
    beam_width: int,
    horizon: int,
    visited: frozenset = frozenset(),
    discount: float = 1.0,
    stop: Callable[[], PlanStatus | None] | None = None,
) -> SearchResult:
    """Keep the ``beam_width`` best partial trajectories by accumulated gain for ``horizon`` depths.

    ``visited``: state keys of the poses the robot has been at (see :func:`expand`); they gain
    nothing, nor does a pose earlier on the same beam.
    ``discount``: the gain of depth d counts ``discount ** (d - 1)`` times in a beam's total (the
    per-step ``gains`` stay undiscounted). A plain sum is symmetric under reordering the same views,
    so the first move, the only one executed, is nearly arbitrary among a plan's good views, and
    replanning after each step keeps postponing the best one.

    Ties are broken by insertion order (parent rank, then move order), so the result is
    deterministic. If no child survives at some depth the search stops there; the best beam may
    then be shorter than ``horizon`` (empty if the root itself has no free move).

    ``stop`` is polled before each depth: when it returns a status (the plan's deadline passed, or
    it was cancelled) the search keeps the beams of the depths it finished.
    """
    t_start = time.perf_counter()
    cache = ViewCache(space, evaluate)
    beams = [BeamPath(states=[root], actions=[], gains=[], novelty=base_novelty)]
    n_candidates = n_rejected = depth = 0
    stopped = None
    for depth in range(1, horizon + 1):
        if stop is not None and (stopped := stop()) is not None:
            depth -= 1
            break
        children, rejected = expand(space, beams, checker, visited)
        n_candidates += len(children) + rejected
        n_rejected += rejected
        if not children:
            depth -= 1
            break
        cache.ensure([state for _, _, state in children])
        weight = discount ** (depth - 1)
        scored = []
        on_path = [{space.state_key(s) for s in beam.states} for beam in beams]
        for order, (rank, action, state) in enumerate(children):
            key = space.state_key(state)
            gain = 0.0 if key in visited or key in on_path[rank] else cache[state].gain(beams[rank].novelty)
            scored.append((beams[rank].total + weight * gain, order, rank, action, state, gain))
        scored.sort(key=lambda c: (-c[0], c[1]))
        next_beams = []
        for total, _, rank, action, state, gain in scored[:beam_width]:
            parent = beams[rank]
            novelty = parent.novelty.clone()
            novelty[cache[state].seen] = 0.0
            next_beams.append(BeamPath(parent.states + [state], parent.actions + [action], parent.gains + [gain], novelty, total))
        beams = next_beams
    elapsed = time.perf_counter() - t_start
    return SearchResult(
        best=beams[0],
        beams=beams,
        n_poses_rendered=len(cache.effects),
        n_candidates=n_candidates,
        n_rejected=n_rejected,
        render_time_s=cache.render_time_s,
        search_time_s=elapsed - cache.render_time_s,
        depth_reached=depth,
        stopped=stopped,
    )
