"""The MAGICIAN planning pipeline of one session (DESIGN §6):

    proxies → occupancy → Imagined Gaussians → render (each distinct pose once) → gain → beam search

``plan_beam_search`` serves both ``magician`` (beam search) and ``greedy`` (N_b = N_d = 1 on the
same gain). It reads a :class:`~magician.service.session_view.SessionView` and returns the new
reference of the 'explored' status in its update; the stage times go into the plan's stats.

No silent traps (:mod:`.traps`): a plan that cannot translate says ``no_free_move``, and a trapped
robot gets an ``escape`` plan instead of its best beam.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import torch

from magician.schemas import Beam, Intrinsics, PlanParams, PlanStats, PlanStatus

from .collision import CollisionChecker
from .gain import ViewEffect, depth_threshold, depth_weight, split_view_effects
from .gaussians import ImaginedGaussians, build_gaussians
from .render import PLANNING_RENDER, GaussianBlocks, gaussian_blocks, render_batch
from .plan_reply import plan_outcome, visited_keys
from .search import beam_search
from .session_view import PlanOutcome, SessionView
from .shell_fallback import fallback_note, low_gain_count, planning_occupancy
from .traps import best_translation, escape_trap, find_trap, root_exits, root_translations, stall_reason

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
    """Observed surface points (one per ``voxel`` metres) plus ``extra`` [K, 3] points (the centres of
    the Gaussians that count as obstacles), as [M, 3] float64 for the collision checker."""
    points = view.map.thinned(voxel)
    if extra is not None:
        points = torch.cat([points, extra.to(points.device)])
    return points.cpu().numpy().astype(np.float64)


OBSTACLE_OPACITY = 0.7
"""An Imagined Gaussian blocks a move only when its opacity (the model's occupancy) is at least this.
The weakest ones, 0.5-0.7, are guesses into space the robot has hardly seen: the geometric prior's
shell past a door jamb filled the doorways of the indoor floors with them, so no plan led out of an
explored room (indoor_simple: 3 of the 4 door crossings the robot could drive were blocked at 0.5,
none at 0.7). An obstacle the map missed is still caught: the robot's safety layer refuses the move
and the refusal blocks it from then on."""


def obstacle_gaussians(gaussians: ImaginedGaussians) -> torch.Tensor:
    """[K, 3] centres of the Gaussians that count as obstacles (see :data:`OBSTACLE_OPACITY`)."""
    return gaussians.means[gaussians.opacities >= OBSTACLE_OPACITY]


def body_band(view: SessionView, radius: float) -> tuple[float, float] | None:
    """The height band of a cylinder body in which the map's obstacles block a move, or ``None`` for a
    sphere body. Its bottom is raised by one proxy spacing above the body's: the map cannot tell an
    obstacle that low from the floor, and the Imagined Gaussians of the floor's own shell lie there
    (with the body's true bottom they blocked every doorway of the indoor floors)."""
    band = view.spec.action_space.body_band(radius)
    if band is None:
        return None
    bottom, top = band
    return min(bottom + view.proxies.spacing, top), top


MARGIN_FRACTIONS = (1.0, 0.5, 0.25)
"""The fractions of the collision radius a plan tries, in turn, until some translation from the
current position keeps it. The radius is a margin for a sparse map, not the robot's size (the
drone's safety layer keeps 0.5 m; the planner's radius is a tenth of a move, 1.5 m on amphitheatre),
so a robot can stand where every move passes within the radius of something: fisher on
amphitheatre descended into the seating and then only turned for 88 steps while climbing out was
free. The robot's safety layer still refuses a move that would really hit, and the refusal then
blocks it."""


def collision_checker(view: SessionView, gaussians: ImaginedGaussians | None = None) -> CollisionChecker:
    """Moves must keep the session's collision radius from the map (and the Gaussians, if given) and
    avoid the refused moves and their patches.

    Neither a margin nor a refusal removes the last way out. When the refusal patches would block
    every translation from the current position that the map and the refused segments leave free,
    this plan goes without the patches (the refused segments themselves stay blocked both ways); when
    no translation keeps the radius even so, it plans with the largest of :data:`MARGIN_FRACTIONS` of
    it that lets one through (none does: the full radius, and the plan says ``no_free_move``)."""
    extra = None if gaussians is None else obstacle_gaussians(gaussians)
    starts, ends = root_translations(view)
    full, free = _checker_at(view, view.collision_radius, extra, starts, ends)
    if free or not len(ends):
        return full
    for fraction in MARGIN_FRACTIONS[1:]:
        checker, free = _checker_at(view, view.collision_radius * fraction, extra, starts, ends)
        if free:
            return checker
    return full


def _checker_at(view: SessionView, radius: float, extra: torch.Tensor | None, starts: np.ndarray,
                ends: np.ndarray) -> tuple[CollisionChecker, bool]:
    """The checker of ``radius`` (without the refusal patches if they alone would block every one of
    the translations ``starts`` -> ``ends``) and whether it lets any of them through."""
    points = obstacle_points(view, radius / 2.0, extra)
    band = body_band(view, radius)
    checker = CollisionChecker(points, radius, view.refused_segments, band=band)
    if not len(ends):
        return checker, False
    if checker.segments_free(starts, ends).any():
        return checker, True
    if checker.n_patch_points:
        bare = CollisionChecker(points, radius, view.refused_segments, patches=False, band=band)
        if bare.segments_free(starts, ends).any():
            return bare, True
    return checker, False


def translation_escape(view: SessionView, params: PlanParams, novelty: torch.Tensor, evaluate, checker: CollisionChecker,
                       trap, stats: PlanStats, first_plan_gain: float | None, beams) -> PlanOutcome | None:
    """Every free move's view (``evaluate``, the beam search's), then the best that translates, as
    an ``escape`` plan of one move; ``None`` if no free move translates."""
    space = view.spec.action_space
    root = space.snap(view.current_pose)
    every = beam_search(space, root, novelty, evaluate, checker, space.max_moves, 1,
                        frozenset(visited_keys(space, view.camera_poses)))
    move = best_translation(space, root, [b.states[-1] for b in every.beams], [b.total for b in every.beams])
    if move is None:
        return None
    chosen = every.beams[move]
    return plan_outcome(view, params, [space.pose(chosen.states[-1])], chosen.actions, chosen.gains, stats,
                        status=PlanStatus.ESCAPE, reason=stall_reason(trap, chosen.actions[0]), beams=beams,
                        first_plan_gain=first_plan_gain)


def plan_beam_search(view: SessionView, params: PlanParams, return_beams: bool, greedy: bool = False) -> PlanOutcome:
    """Beam search (or greedy one-step search) over the Imagined-Gaussian coverage gain."""
    t0 = time.perf_counter()
    spec = view.spec
    occupancy = planning_occupancy(view, params, look_ahead=not greedy)
    t1 = time.perf_counter()
    gaussians = build_gaussians(view.proxies, occupancy, drop_hidden=view.occupancy.drops_hidden)
    checker = collision_checker(view, gaussians)
    t2 = time.perf_counter()

    beam_width, horizon = (1, 1) if greedy else (params.beam_width, params.horizon)
    d_th = depth_threshold(spec.bounds)
    camera = spec.planning_camera
    space = spec.action_space
    blocks = gaussian_blocks(gaussians.means, gaussians.opacities, gaussians.scale) if len(gaussians) else None

    def evaluate(poses: np.ndarray) -> list[ViewEffect]:
        return render_effects(gaussians, poses, camera, d_th, spec.sensor_range, blocks)

    result = beam_search(
        space, space.snap(view.current_pose), gaussians.novelty, evaluate, checker, beam_width, horizon,
        frozenset(visited_keys(space, view.camera_poses)),
        params.discount if params.discount is not None else spec.params.discount,  # None: the session's
        stop=view.stop.status,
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
    if result.stopped is not None:  # no 'explored' verdict, no reference and no escape from a cut search
        why = "cancelled" if result.stopped == PlanStatus.CANCELLED else f"deadline_s {params.deadline_s:g} s passed"
        return plan_outcome(view, params, poses, best.actions, best.gains, stats, status=result.stopped, beams=beams,
                            reason=f"{why} after {result.depth_reached} of {horizon} depths: best beam so far, "
                            f"accumulated gain {best.total:.1f}")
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
    low_gain_plans = None if greedy else low_gain_count(view, params, best.total, reference)
    reason += fallback_note(view, params, look_ahead=not greedy)
    trap = find_trap(view, params, best.total, exits, one_step=greedy)

    outcome = None
    if trap is not None:
        outcome = escape_trap(
            view, params, trap, checker, lambda: collision_checker(view),
            lambda: translation_escape(view, params, gaussians.novelty, evaluate, checker, trap, stats, first_plan_gain,
                                       beams),
            stats, first_plan_gain, return_beams)
        if outcome is None:
            reason += f" ({trap.reason}, but no reachable pose that sees unexplored space is worth an escape)"
    if outcome is None:
        outcome = plan_outcome(view, params, poses, best.actions, best.gains, stats, status=status, reason=reason,
                               beams=beams, first_plan_gain=first_plan_gain)
    return PlanOutcome(outcome.result, replace(outcome.update, plans_without_gain=low_gain_plans))
