"""The MAGICIAN planning pipeline of one session (DESIGN §6):

    proxies → occupancy → Imagined Gaussians → render (each distinct pose once) → gain → beam search

``plan_beam_search`` serves both ``magician`` (beam search) and ``greedy`` (N_b = N_d = 1 on the
same gain). It reads a :class:`~magician.service.session_view.SessionView` and returns the new
reference of the 'explored' status in its update; the stage times go into the plan's stats.

No silent traps: a plan that cannot translate says ``no_free_move`` (with what blocked the moves),
never ``ok`` with rotations only; and a robot that has not translated for ``trap_steps`` frames, or
that has nothing to gain over the whole horizon although it could move, is led by the frontier
search to the nearest reachable pose elsewhere that sees unexplored space (status ``escape``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
import torch

from magician.schemas import Beam, Intrinsics, PlanParams, PlanStats, PlanStatus

from .collision import CollisionChecker
from .frontier import frontier_path, frontier_reach
from .gain import ViewEffect, depth_threshold, depth_weight, split_view_effects
from .gaussians import ImaginedGaussians, build_gaussians
from .render import PLANNING_RENDER, GaussianBlocks, gaussian_blocks, render_batch
from .plan_reply import plan_outcome, visited_keys
from .search import beam_search
from .session_view import PlanOutcome, SessionView

TRAP_GAIN_FRACTION = 1e-3
"""A best accumulated gain below this fraction of one fully novel planning frame (its pixel count)
is nothing to gain over the horizon: with free translations, that is a trap, not exploration."""


def render_effects(
    gaussians: ImaginedGaussians, poses: np.ndarray, intrinsics: Intrinsics, d_th: float, max_range: float,
    blocks: GaussianBlocks | None = None,
) -> list[ViewEffect]:
    """Render ``poses`` [B, 4, 4] once and return what each view means to the linear gain (``blocks``:
    :func:`gaussian_blocks` of ``gaussians``, to build them once per plan)."""
    if len(gaussians) == 0:
        empty = torch.zeros(0, dtype=torch.long, device=gaussians.means.device)
        return [ViewEffect(empty, empty.float(), empty) for _ in range(len(poses))]
    c2w = torch.as_tensor(np.asarray(poses), dtype=torch.float32, device=gaussians.means.device)
    settings = replace(PLANNING_RENDER, max_range=max_range)
    out = render_batch(
        gaussians.means, gaussians.opacities, gaussians.scale, c2w, intrinsics, settings,
        pixel_weight=lambda depth: depth_weight(depth, d_th, max_range), blocks=blocks,
    )
    return split_view_effects(len(poses), out.contrib_view, out.contrib_gaussian, out.contrib_value,
                              out.seen_view, out.seen_gaussian)


def obstacle_points(view: SessionView, voxel: float, extra: torch.Tensor | None = None) -> np.ndarray:
    """Observed surface points (one per ``voxel`` metres) plus ``extra`` [K, 3] points (the occupied
    Gaussian centres), as [M, 3] float64 for the collision checker."""
    points = view.map.thinned(voxel)
    if extra is not None:
        points = torch.cat([points, extra.to(points.device)])
    return points.cpu().numpy().astype(np.float64)


def collision_checker(view: SessionView, gaussians: ImaginedGaussians | None = None) -> CollisionChecker:
    """Moves must keep the session's collision radius from the map (and the Gaussians, if given) and
    avoid the refused moves and their patches.

    A refusal never removes the last way out: when the refusal patches would block every translation
    from the current position that the map and the refused segments leave free, this plan goes without
    the patches (the refused segments themselves stay blocked both ways)."""
    radius = view.collision_radius
    extra = None if gaussians is None else gaussians.means
    points = obstacle_points(view, radius / 2.0, extra)
    checker = CollisionChecker(points, radius, view.refused_segments)
    if checker.n_patch_points:
        starts, ends = root_translations(view)
        if len(ends) and not checker.segments_free(starts, ends).any():
            bare = CollisionChecker(points, radius, view.refused_segments, patches=False)
            if bare.segments_free(starts, ends).any():
                return bare
    return checker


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


def find_trap(view: SessionView, params: PlanParams, best_total: float, exits: Exits) -> Trap | None:
    """Why the robot is trapped although it could translate, or ``None``: it has not translated for
    ``trap_steps`` frames, or the best beam gains nothing over the whole horizon (``trap_steps`` 0:
    never)."""
    if params.trap_steps == 0 or exits.n_free == 0:
        return None
    if view.frames_since_translation >= params.trap_steps:
        return Trap(f"no translation for {view.frames_since_translation} frames (trap_steps {params.trap_steps})", True)
    camera = view.spec.planning_camera
    if best_total < TRAP_GAIN_FRACTION * camera.width * camera.height:
        return Trap(f"best accumulated gain {best_total:.2g} over the horizon while {exits.n_free} translations "
                    "are free", False)
    return None


def plan_escape(view: SessionView, params: PlanParams, checker: CollisionChecker, trap: Trap, stats: PlanStats,
                first_plan_gain: float | None, return_beams: bool) -> PlanOutcome | None:
    """The frontier path to the nearest reachable pose that sees unexplored space (at a position
    never visited, if ``trap.must_move``), as an ``escape`` plan (gains 0: the path is not
    scored); ``None`` if there is none."""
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
    where = "at a position not visited yet " if trap.must_move else ""
    reason = (f"escape: {trap.reason}; heading for the nearest reachable pose {where}that sees unexplored space, "
              f"{n_moves} moves away ({n_frontier} frontier points)")
    return plan_outcome(view, params, poses, actions, gains, stats, status=PlanStatus.ESCAPE, reason=reason,
                        beams=beams, first_plan_gain=first_plan_gain)


def plan_beam_search(view: SessionView, params: PlanParams, return_beams: bool, greedy: bool = False) -> PlanOutcome:
    """Beam search (or greedy one-step search) over the Imagined-Gaussian coverage gain."""
    t0 = time.perf_counter()
    spec = view.spec
    occupancy = view.occupancy.predict(view.proxies)
    t1 = time.perf_counter()
    gaussians = build_gaussians(view.proxies, occupancy, drop_hidden=view.occupancy.drops_hidden)
    checker = collision_checker(view, gaussians)
    t2 = time.perf_counter()

    beam_width, horizon = (1, 1) if greedy else (params.beam_width, params.horizon)
    d_th = depth_threshold(spec.bounds)
    camera = spec.planning_camera
    space = spec.action_space
    blocks = gaussian_blocks(gaussians.means, gaussians.opacities, gaussians.scale) if len(gaussians) else None
    result = beam_search(
        space, space.snap(view.current_pose), gaussians.novelty,
        lambda poses: render_effects(gaussians, poses, camera, d_th, spec.sensor_range, blocks),
        checker, beam_width, horizon, frozenset(visited_keys(space, view.camera_poses)), params.discount,
    )
    best = result.best
    stats = PlanStats(
        time_s=time.perf_counter() - t0,
        stage_times_s={"occupancy": t1 - t0, "gaussians": t2 - t1, "render": result.render_time_s,
                       "search": result.search_time_s},
        n_poses_rendered=result.n_poses_rendered,
        n_gaussians=len(gaussians),
        n_candidates=result.n_candidates,
        n_rejected=result.n_rejected,
    )
    poses = [space.pose(s) for s in best.states[1:]]
    beams = None
    if return_beams:
        beams = [Beam(poses=np.stack([space.pose(s) for s in b.states[1:]]).reshape(-1, 4, 4), actions=b.actions,
                      gain=b.total) for b in result.beams]
    exits = root_exits(view, checker)
    if not best.actions or (exits.n_moves and not exits.n_free):
        return plan_outcome(view, params, poses, best.actions, best.gains, stats, status=PlanStatus.NO_FREE_MOVE,
                            beams=beams, reason=exits.blocked_reason(view.collision_radius, bool(best.actions)))
    status, reason = PlanStatus.OK, f"best of {len(result.beams)} beams, accumulated gain {best.total:.1f}"
    reference = view.first_plan_gain
    first_plan_gain = None
    if reference is None and best.total > 0:
        reference = first_plan_gain = best.total
    if reference is not None and best.total < params.explored_fraction * reference:
        status = PlanStatus.EXPLORED
        reason = (f"best accumulated gain {best.total:.2f} is below {params.explored_fraction:g} x the first "
                  f"plan's {reference:.2f}: nothing novel left within reach")
    trap = find_trap(view, params, best.total, exits)
    if trap is not None:
        escape = plan_escape(view, params, checker, trap, stats, first_plan_gain, return_beams)
        if escape is not None:
            return escape
        reason += f" ({trap.reason}, but no reachable pose that sees unexplored space is worth an escape)"
    return plan_outcome(view, params, poses, best.actions, best.gains, stats, status=status, reason=reason, beams=beams,
                        first_plan_gain=first_plan_gain)
