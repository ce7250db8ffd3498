"""``fisher``: FisherRF-style active view selection (ECCV 2024) on the Imagined Gaussians.

The targets are frontier poses, as in FisherRF's active-mapping setup: breadth-first through the
moves the map allows (the collision-checked paths of :mod:`.frontier`), the nearest
:data:`MAX_CANDIDATES` poses the robot has not been at that see the frontier. Each is scored by the
expected information gain of its rendered depth about the Gaussians' parameters, relative to what
the executed views already carry, and the robot takes the path to the best.

The information (diagonal Fisher, one Gaussian parameter at a time)
---------------------------------------------------------------------
The observation is each pixel's normalised depth ``D(p) = sum_k w_k z_k / A`` with the renderer's
compositing weights ``w_k = alpha_k T_k`` in front-to-back order and ``A = sum_k w_k = 1 - T_final``
(the depth 3DGS mappers render and fit). Normalising leaves no background depth to choose for the
rays that return nothing: a splat alone against the sky says where it is, not how opaque it is.
With a depth noise of one proxy spacing ``s`` and Gaussian priors (std ``s`` on each coordinate of a
centre, 0.5 on an opacity), the gain ``I / (H + prior)`` is, in units of ``s^-2``,
``sum_p J^2 / (H + lambda)`` with ``J = dD(p)/d theta`` and ``lambda = s^2 / prior_std^2``
(:func:`information_priors`: 1 for a coordinate, ``4 s^2`` for an opacity).

Per blended fragment (pixel p, Gaussian g), with ``B_g = sum_{k > g} w_k z_k`` what lies behind:

- ``dD/d alpha_g = (T_g z_g - (B_g + D T_final) / (1 - alpha_g)) / A`` (closed form: every weight
  behind g, and ``T_final``, carry the factor ``1 - alpha_g``);
- opacity: ``dD/d o_g = (alpha_g / o_g) dD/d alpha_g`` (``alpha = o exp(-q/2)``);
- centre: ``dD/d mu_g = dD/d alpha_g * alpha_g (Sigma2D^-1 d)^T J_proj R + (w_g / A) r_3``: the
  footprint moving under the pixel (``d`` = pixel centre - projected centre, ``J_proj`` the
  perspective Jacobian of the centre, ``R`` world-to-camera) plus the Gaussian's own depth moving
  (``r_3`` the optical axis). Left out: the footprint's change of size and shape as the centre moves
  (it scales with ``scale / z``: a few per cent for a splat a few pixels wide, see the tests) and
  the region where alpha sits at its 0.99 clamp (no alpha derivative there).

These are the derivatives of the renderer's own compositing, read from its blended fragments: the
batched renderer's projection and compositing stages (:mod:`.render`) run unchanged, and this module
reduces their fragments instead of resolving them into coverage contributions. Both compositors
(the numba one on a CPU, the tensor one elsewhere) emit each pixel's fragments front to back.

The score of a candidate is ``sum_g sum_theta I_theta,g(view) / (H_theta,g + lambda_theta)`` over the
observed and the Imagined Gaussians alike (FisherRF's gain, the trace of the candidate's
information against the posterior's, with a diagonal Hessian), where ``H`` is the information the
executed views (the session's camera poses, at most :data:`MAX_HISTORY_VIEWS`, rendered with the
current Gaussians at plan time) already give. An Imagined Gaussian no executed view reached has
``H = 0``: a view of it gains by the prior alone; an observed Gaussian seen from many views is well
constrained and gains little. The per-axis centre terms reward a new direction of view: a camera
along the same ray as before adds information to the same axis.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any, Hashable, Iterator

import numpy as np
import torch
from torch import Tensor

from magician.schemas import Beam, Intrinsics, PlanParams, PlanStats, PlanStatus, RobotSpace

from .collision import CollisionChecker
from .frontier import (MAX_BFS_STATES, MIN_FRONTIER_FRACTION, count_in_view, expand_layer, frontier_points, frontier_reach,
                       path_to)
from .gaussians import ImaginedGaussians, build_gaussians
from .pipeline import collision_checker
from .plan_reply import plan_outcome, visited_keys
from .render import PLANNING_RENDER, RenderSettings, gaussian_blocks, resolve_method
from .render.project import PreparedGaussians, RenderCall
from .render.settings import ALPHA_MAX, PAD
from .session_view import PlanOutcome, SessionView
from .traps import root_exits

MAX_CANDIDATES = 24
"""Frontier poses scored per plan: the nearest ones in moves (FisherRF scores a bounded set of
frontier-sampled poses too). Each costs one planning render."""
MAX_HISTORY_VIEWS = 48
"""Executed views whose information is recomputed at each plan; past that many, evenly spaced ones
(the latest always among them), so a plan's cost stops growing with the episode."""
POSITION_PRIOR_SPACINGS = 1.0
"""Prior std of a Gaussian's centre, in proxy spacings: it is known to lie in its lattice cell."""
OPACITY_PRIOR_STD = 0.5
"""Prior std of a Gaussian's opacity (it lies in (0.5, 1])."""
N_PARAMETERS = 4
"""Information columns per Gaussian: centre x, y, z (world axes), opacity."""
LOG_ALPHA_MAX = math.log(ALPHA_MAX)


# ---------------------------------------------------------------- the information of rendered views


@dataclass
class Fragments:
    """The blended fragments of b views: F (pixel, Gaussian) pairs, grouped by pixel and front to back
    within a pixel. view [F] int64 (local to the chunk), pixel [F] int64 ``y * W + x``, gaussian [F]
    int64; weight [F] ``alpha T``; z, u, v [F] the splat's view-space depth (metres) and projected
    centre (pixels); conic [F, 3] (a, b, c) of ``Sigma2D^-1``; log_opacity [F]. Floats in float64."""

    view: Tensor
    pixel: Tensor
    gaussian: Tensor
    weight: Tensor
    z: Tensor
    u: Tensor
    v: Tensor
    conic: Tensor
    log_opacity: Tensor

    def sorted_by_pixel(self, n_pixels: int) -> "Fragments":
        """Grouped by (view, pixel); the stable sort keeps each pixel's front-to-back order."""
        order = torch.sort(self.view * n_pixels + self.pixel, stable=True).indices
        return Fragments(*(getattr(self, name).index_select(0, order) for name in self.__dataclass_fields__))


def blended_fragments(call: RenderCall, w2c: Tensor, method: str) -> Fragments:
    """Project and composite the views of ``w2c`` [b, 4, 4] with the renderer's own stages (``method``
    "compiled" or "front_to_back") and return their blended fragments, grouped by pixel."""
    H, W = call.intrinsics.height, call.intrinsics.width
    if method == "compiled":
        from .render.compiled import _composite, _project  # the numba stages; imported where used

        splats = _project(call, w2c)
        _, _, groups = _composite(splats, call.intrinsics, call.settings.t_stop)
        views, pixels, weights, slots = [], [], [], []
        for first, last, foff, fcount, frag_pix, frag_splat, frag_w, _ in groups:
            # Each view reserved foff[k + 1] - foff[k] slots and filled the first fcount[k].
            n = int(fcount.sum())
            used = np.repeat(foff[:-1], fcount) + (np.arange(n) - np.repeat(np.cumsum(fcount) - fcount, fcount))
            view = np.repeat(np.arange(first, last), fcount)
            views.append(view)
            pixels.append(frag_pix[used])
            weights.append(frag_w[used])
            slots.append(splats.offset[view] + frag_splat[used])
        slot = np.concatenate(slots) if slots else np.zeros(0, np.int64)
        f = torch.from_numpy(splats.f[slot])
        frags = Fragments(
            view=torch.from_numpy(np.concatenate(views) if views else np.zeros(0, np.int64)).long(),
            pixel=torch.from_numpy(np.concatenate(pixels) if pixels else np.zeros(0, np.int64)).long(),
            gaussian=torch.from_numpy(splats.gaussian[slot]).long(),
            weight=torch.from_numpy(np.concatenate(weights) if weights else np.zeros(0, np.float32)).double(),
            z=torch.from_numpy(splats.z[slot]).double(), u=f[:, 0], v=f[:, 1], conic=f[:, 2:5], log_opacity=f[:, 5],
        )
    else:
        from .render.project import project_gaussians
        from .render.tensor import composite_front_to_back

        splats = project_gaussians(call, w2c)
        _, blended, _ = composite_front_to_back(splats, w2c.shape[0], H, W, call.settings)
        pair = blended.pair.long()
        canvas = blended.pixel.long() % ((H + PAD) * (W + PAD))  # the padded canvas of its view
        frags = Fragments(
            view=splats.view.index_select(0, pair), pixel=(canvas // (W + PAD)) * W + canvas % (W + PAD),
            gaussian=splats.gaussian.index_select(0, pair), weight=blended.weight.double(),
            z=splats.z.index_select(0, pair).double(), u=splats.u.index_select(0, pair).double(),
            v=splats.v.index_select(0, pair).double(), conic=splats.conic.index_select(0, pair).double(),
            log_opacity=splats.log_opacity.index_select(0, pair).double(),
        )
    return frags.sorted_by_pixel(H * W)


def fragment_information(frags: Fragments, w2c: Tensor, intrinsics: Intrinsics) -> Tensor:
    """[F, 4] squared derivatives of each fragment's normalised pixel depth with respect to its Gaussian's
    centre (world x, y, z) and opacity (the module docstring). ``frags`` grouped by pixel, front to
    back; ``w2c`` [b, 4, 4] the chunk's world-to-camera poses."""
    device = frags.weight.device
    if frags.weight.numel() == 0:
        return torch.zeros(0, N_PARAMETERS, dtype=torch.float64, device=device)
    H, W = intrinsics.height, intrinsics.width
    w, z = frags.weight, frags.z
    key = frags.view * (H * W) + frags.pixel
    first = torch.ones_like(key, dtype=torch.bool)
    first[1:] = key[1:] != key[:-1]
    segment = torch.cumsum(first, 0) - 1
    starts = first.nonzero().squeeze(1)

    def exclusive_within_pixel(x: Tensor) -> Tensor:
        inclusive = torch.cumsum(x, 0)
        before_pixel = (inclusive - x).index_select(0, starts)  # running sum before each pixel's first
        return inclusive - x - before_pixel.index_select(0, segment)

    T = (1.0 - exclusive_within_pixel(w)).clamp_min(1e-12)  # T before g: 1 - the weights in front of it
    wz = w * z
    n_pix = len(starts)
    opaque = torch.zeros(n_pix, dtype=torch.float64, device=device).index_add_(0, segment, w)  # A = 1 - T_final
    depth_sum = torch.zeros(n_pix, dtype=torch.float64, device=device).index_add_(0, segment, wz)
    A = opaque.clamp_min(1e-12).index_select(0, segment)
    D = depth_sum.index_select(0, segment) / A  # the pixel's normalised depth
    behind = depth_sum.index_select(0, segment) - exclusive_within_pixel(wz) - wz  # sum of w z strictly behind g
    alpha = (w / T).clamp(max=ALPHA_MAX)
    # dD/d alpha_g of D = sum w z / A: every weight behind g, and T_final, carry the factor 1 - alpha_g.
    d_alpha = (T * z - (behind + D * (1.0 - A)) / (1.0 - alpha)) / A
    dx = (frags.pixel % W).double() + 0.5 - frags.u
    dy = torch.div(frags.pixel, W, rounding_mode="floor").double() + 0.5 - frags.v
    a, b, c = frags.conic.unbind(1)
    unclamped = frags.log_opacity - 0.5 * (a * dx * dx + 2.0 * b * dx * dy + c * dy * dy) < LOG_ALPHA_MAX
    footprint = torch.where(unclamped, d_alpha * alpha, torch.zeros_like(alpha))  # dD/d alpha * d alpha / d exponent
    grad_u, grad_v = a * dx + b * dy, b * dx + c * dy  # d exponent / d (u, v) = Sigma2D^-1 d
    fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    tx, ty = (frags.u - cx) / fx, (frags.v - cy) / fy  # x / z, y / z
    camera = torch.stack([footprint * grad_u * fx / z, footprint * grad_v * fy / z,
                          w / A - footprint * (grad_u * fx * tx + grad_v * fy * ty) / z], 1)
    R = w2c[:, :3, :3].to(torch.float64).index_select(0, frags.view)  # [F, 3, 3] world -> camera
    world = torch.einsum("fi,fij->fj", camera, R)  # dD / d mu (a row vector times R)
    opacity = footprint / torch.exp(frags.log_opacity)  # dD / d o = dD / d alpha * alpha / o
    return torch.cat([world * world, (opacity * opacity)[:, None]], 1)


@dataclass(frozen=True)
class ViewInformation:
    """Sparse per-fragment information of B views: view [F] int64 (global index), gaussian [F] int64,
    value [F, 4] (``J^2`` for centre x, y, z and opacity)."""

    view: Tensor
    gaussian: Tensor
    value: Tensor


def information_chunks(gaussians: ImaginedGaussians, c2w: np.ndarray, intrinsics: Intrinsics,
                       settings: RenderSettings, blocks=None) -> Iterator[ViewInformation]:
    """The information each of the views ``c2w`` [B, 4, 4] gives about each Gaussian, one chunk of
    ``settings.view_chunk`` views at a time (the renderer's memory bound), view indices global. On a
    CPU with numba, one compiled pass over the compositor's fragments (:func:`compiled_information`);
    elsewhere the tensor reduction of :func:`fragment_information`, which the tests hold it to."""
    device = gaussians.means.device
    method = resolve_method(device) if settings.method == "auto" else settings.method
    prepared = PreparedGaussians.prepare(gaussians.means, gaussians.opacities, gaussians.scale, blocks)
    call = RenderCall(prepared, intrinsics, settings, None, None)
    c2w_t = torch.as_tensor(np.asarray(c2w, dtype=np.float64).reshape(-1, 4, 4), device=device)
    w2c = torch.linalg.inv(c2w_t).to(torch.float32)  # inverted in float64, as render_batch does
    for first in range(0, w2c.shape[0], settings.view_chunk):
        chunk = w2c[first:first + settings.view_chunk]
        if method == "compiled":
            view, gaussian, value = compiled_information(call, chunk)
        else:
            frags = blended_fragments(call, chunk, method)
            view, gaussian, value = frags.view, frags.gaussian, fragment_information(frags, chunk, intrinsics)
        yield ViewInformation(view + first, gaussian, value)


def view_information(gaussians: ImaginedGaussians, c2w: np.ndarray, intrinsics: Intrinsics,
                     settings: RenderSettings, blocks=None) -> ViewInformation:
    """All of :func:`information_chunks` at once (same arguments)."""
    parts = list(information_chunks(gaussians, c2w, intrinsics, settings, blocks))
    if not parts:
        empty = torch.zeros(0, dtype=torch.int64, device=gaussians.means.device)
        return ViewInformation(empty, empty.clone(), torch.zeros(0, N_PARAMETERS, dtype=torch.float64,
                                                                 device=gaussians.means.device))
    return ViewInformation(*(torch.cat([getattr(p, name) for p in parts]) for name in ("view", "gaussian", "value")))


def compiled_information(call: RenderCall, w2c: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(view [F], gaussian [F], value [F, 4]) of the views of ``w2c`` [b, 4, 4]: the numba compositor's
    projection and compositing, then :func:`.fisher_kernel.information_views` over its fragments where it left them
    (each pixel's fragments front to back, interleaved with the other pixels': no sort needed)."""
    from .fisher_kernel import information_views  # numba is imported (and set up) only where it is used
    from .render.compiled import _composite, _project

    intrinsics = call.intrinsics
    splats = _project(call, w2c)
    _, _, groups = _composite(splats, intrinsics, call.settings.t_stop)
    camera = np.array([intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy])
    rotation = w2c[:, :3, :3].to(torch.float64).numpy()
    total = int(sum(int(g[3].sum()) for g in groups))
    view = np.empty(total, np.int64)
    gaussian = np.empty(total, np.int64)
    info = np.empty((total, N_PARAMETERS))
    out = 0
    for first, last, foff, fcount, frag_pix, frag_splat, frag_w, _ in groups:
        out_offset = out + np.concatenate([[0], np.cumsum(fcount)]).astype(np.int64)
        information_views(first, splats.offset, splats.gaussian, splats.z, splats.f, foff, fcount, frag_pix,
                           frag_splat, frag_w, rotation, camera, intrinsics.height, intrinsics.width, out_offset,
                           view, gaussian, info)
        out = int(out_offset[-1])
    return torch.from_numpy(view), torch.from_numpy(gaussian), torch.from_numpy(info)


def information_priors(spacing: float) -> Tensor:
    """[4] ``lambda`` of centre x, y, z and opacity, in the units of ``J^2`` (the module docstring):
    ``sigma^2 / prior_std^2`` with a depth noise ``sigma`` of one proxy ``spacing``."""
    position = (1.0 / POSITION_PRIOR_SPACINGS) ** 2
    return torch.tensor([position, position, position, (spacing / OPACITY_PRIOR_STD) ** 2], dtype=torch.float64)


def fisher_scores(gaussians: ImaginedGaussians, history: np.ndarray, candidates: np.ndarray, intrinsics: Intrinsics,
                  settings: RenderSettings, priors: Tensor) -> tuple[np.ndarray, Tensor]:
    """Expected information gain of each of the ``candidates`` [K, 4, 4] after the executed views
    ``history`` [M, 4, 4]: ``sum_g sum_theta I(view) / (H + lambda)``, and ``H`` [N, 4].

    Both are linear in the fragments, so neither needs the per-(view, Gaussian) sums and no more
    than one chunk of views is held at a time: ``H`` adds the history's fragments per Gaussian, then a
    candidate's score adds its fragments' ``J^2 / (H + lambda)``."""
    device = gaussians.means.device
    accumulated = torch.zeros(len(gaussians), N_PARAMETERS, dtype=torch.float64, device=device)
    scores = torch.zeros(len(candidates), dtype=torch.float64, device=device)
    if len(gaussians) == 0 or len(candidates) == 0:
        return scores.cpu().numpy(), accumulated
    blocks = gaussian_blocks(gaussians.means, gaussians.opacities, gaussians.scale)
    for info in information_chunks(gaussians, np.asarray(history).reshape(-1, 4, 4), intrinsics, settings, blocks):
        accumulated.index_add_(0, info.gaussian, info.value)
    denominator = accumulated + priors.to(device)
    for info in information_chunks(gaussians, candidates, intrinsics, settings, blocks):
        scores.index_add_(0, info.view, (info.value / denominator.index_select(0, info.gaussian)).sum(1))
    return scores.cpu().numpy(), accumulated


def history_poses(camera_poses, limit: int = MAX_HISTORY_VIEWS) -> np.ndarray:
    """[M, 4, 4] the executed views whose information a plan recomputes: all, or ``limit`` evenly
    spaced ones with the latest."""
    poses = np.stack([np.asarray(p, dtype=np.float64) for p in camera_poses])
    if len(poses) <= limit:
        return poses
    return poses[np.unique(np.round(np.linspace(0, len(poses) - 1, limit)).astype(int))]


# ---------------------------------------------------------------- the frontier targets


@dataclass(frozen=True)
class FrontierTargets:
    """What :func:`frontier_targets` found: ``paths`` (states, actions) from the root to each target,
    nearest first; ``status`` "ok", "explored" (no frontier, or no reachable pose sees it) or
    "no_free_move" (the robot cannot move at all)."""

    status: str
    paths: list[tuple[list, list[str]]]
    n_frontier: int
    n_searched: int


def frontier_targets(space: RobotSpace, root: Any, frontier: np.ndarray, checker: CollisionChecker,
                     intrinsics: Intrinsics, reach: float, visited: set, limit: int = MAX_CANDIDATES) -> FrontierTargets:
    """Breadth-first over the moves ``checker`` lets through (every move one step, rotations
    included), as :func:`magician.service.frontier.frontier_search` searches, but collecting the
    nearest ``limit`` states the robot has not been at that see at least
    :data:`~magician.service.frontier.MIN_FRONTIER_FRACTION` of the ``frontier`` [F, 3] within
    ``reach`` metres (if none does, the nearest ``limit`` that see any of it), in BFS order."""
    visited = set(visited) | {space.state_key(root)}
    if len(frontier) == 0:
        return FrontierTargets("explored", [], 0, 1)
    min_count = max(1, math.ceil(MIN_FRONTIER_FRACTION * len(frontier)))
    parents: dict[Hashable, tuple[Hashable, str, Any] | None] = {space.state_key(root): None}
    layer, free_cache, moved = [root], {}, False
    good: list[Hashable] = []
    some: list[Hashable] = []
    while layer and len(parents) < MAX_BFS_STATES and len(good) < limit:
        layer, keys, translated = expand_layer(space, layer, parents, free_cache, checker)
        moved |= translated
        fresh = [i for i, k in enumerate(keys) if k not in visited]
        if not fresh:
            continue
        counts = count_in_view(frontier, np.stack([space.pose(layer[i]) for i in fresh]), intrinsics, reach)
        for i, n in zip(fresh, counts):
            if n >= min_count:
                good.append(keys[i])
            elif n > 0 and len(some) < limit:
                some.append(keys[i])
    chosen = good[:limit] or some[:limit]
    if not chosen:
        status = "explored" if moved or space.can_rotate else "no_free_move"
        return FrontierTargets(status, [], len(frontier), len(parents))
    return FrontierTargets("ok", [path_to(parents, key) for key in chosen], len(frontier), len(parents))


# ---------------------------------------------------------------- the strategy


def plan_fisher(view: SessionView, params: PlanParams, return_beams: bool = False) -> PlanOutcome:
    """FisherRF-style: the collision-checked path to the frontier pose of largest expected
    information gain (ties: the nearest, in BFS order). The gain is on the goal's step, the moves on
    the way there gain 0 (they are not scored); the path is cut at ``params.horizon`` moves, all of
    them are to be executed (``execute_steps``), and the next plan picks again from wherever the
    robot then is."""
    t0 = time.perf_counter()
    spec = view.spec
    space = spec.action_space
    occupancy = view.occupancy.predict(view.proxies)
    gaussians = build_gaussians(view.proxies, occupancy, drop_hidden=view.occupancy.drops_hidden)
    checker = collision_checker(view, gaussians)
    t1 = time.perf_counter()
    camera = spec.planning_camera
    robot_positions = np.array([pose[:3, 3] for pose in view.camera_poses])
    targets = frontier_targets(space, space.snap(view.current_pose), frontier_points(view.proxies, robot_positions),
                               checker, camera, frontier_reach(space, spec.sensor_range),
                               visited_keys(space, view.camera_poses))
    t2 = time.perf_counter()
    goals = np.array([space.pose(states[-1]) for states, _ in targets.paths]).reshape(-1, 4, 4)  # none: explored
    history = history_poses(view.camera_poses)
    settings = replace(PLANNING_RENDER, max_range=spec.sensor_range)
    scores, _ = fisher_scores(gaussians, history, goals, camera, settings,
                              information_priors(view.proxies.spacing))
    t3 = time.perf_counter()
    stats = PlanStats(time_s=t3 - t0, stage_times_s={"map": t1 - t0, "frontier": t2 - t1, "render": t3 - t2},
                      n_poses_rendered=(len(history) + len(goals)) if len(goals) and len(gaussians) else 0,
                      n_gaussians=len(gaussians), n_candidates=len(goals))
    exits = root_exits(view, checker)
    if targets.status != "ok":
        status = PlanStatus.EXPLORED if targets.status == "explored" else PlanStatus.NO_FREE_MOVE
        if targets.n_frontier == 0:
            reason = "explored: no frontier left between seen-free and unknown space"
        elif status is PlanStatus.EXPLORED:
            reason = (f"explored: {targets.n_frontier} frontier points remain, but no pose the robot can reach (of "
                      f"{targets.n_searched:,} searched) and has not been at sees one")
        elif exits.n_moves:
            reason = exits.blocked_reason(view.collision_radius, rotations=False)
        else:
            reason = "the action space offers no move from here"
        return plan_outcome(view, params, [], [], [], stats, status=status, reason=reason)
    best = int(np.argmax(scores))  # the first of equal scores: the nearest
    states, actions = targets.paths[best]
    n_moves = len(actions)
    states, actions = states[: params.horizon], actions[: params.horizon]
    poses = [space.pose(s) for s in states]
    gains = [0.0] * len(actions)
    if n_moves <= params.horizon:
        gains[-1] = float(scores[best])
    beams = None
    if return_beams:
        ranked = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
        beams = [Beam(poses=np.stack([space.pose(s) for s in targets.paths[i][0]]), actions=targets.paths[i][1],
                      gain=float(scores[i])) for i in ranked]
    if exits.n_moves and not exits.n_free:
        return plan_outcome(view, params, poses, actions, gains, stats, status=PlanStatus.NO_FREE_MOVE, beams=beams,
                            reason=exits.blocked_reason(view.collision_radius, rotations=bool(actions)))
    reason = (f"best of {len(goals)} frontier poses by expected information gain {scores[best]:.3g}, {n_moves} moves "
              f"away ({targets.n_frontier} frontier points)")
    # FisherRF selects a view and goes there: the robot executes the whole path (up to the horizon)
    # before it asks again. Re-selecting after every move made it flip between targets on opposite
    # sides (lattice_tower: 37 distinct positions in 100 steps, final coverage 0.34).
    travel = params.merged(execute_steps=len(actions))
    return plan_outcome(view, travel, poses, actions, gains, stats, reason=reason, beams=beams)
