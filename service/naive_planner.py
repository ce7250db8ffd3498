"""The naive reference planner, as the official code plans: the optimised pipeline's executable
specification (the tests and bench/plan_latency.py compare the two).

It does everything the optimised planner shares or keeps incrementally from scratch, every time:
- it replays every past frame into fresh proxy points to get carving and observed flags (the
  official code re-renders every past camera; the cost grows with the history);
- it renders every candidate of every beam separately, coloured with that beam's novelty, and takes
  the gain from the rendered novelty image ``sum_p w(p) I(p)`` instead of the linear form;
- it tests collisions by brute-force point-to-segment distance to every obstacle point.

Same inputs, same answer: that is what ``test_optimised_planner_equals_naive`` asserts.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from magician.schemas import PlanParams, depth_to_points
from magician.service.gain import depth_threshold, depth_weight
from magician.service.collision import CollisionChecker
from magician.service.gaussians import build_gaussians
from magician.service.pipeline import body_band, obstacle_gaussians, obstacle_points
from magician.service.proxies import ProxyPoints
from magician.service.render import PLANNING_RENDER, render_batch


@dataclass
class NaiveBeam:
    states: list
    actions: list
    gains: list
    novelty: torch.Tensor
    total: float = 0.0


def replay_proxies(state, frames) -> ProxyPoints:
    """Fresh proxies of the session, with every past frame ``(depth, pose)`` integrated again."""
    spec = state.spec
    proxies = ProxyPoints.create(state.proxies.bounds, len(state.proxies), spec.seed, state.device)
    assert torch.equal(proxies.positions, state.proxies.positions)
    reach = 1.5 * spec.action_space.max_move_length
    before = None
    for depth, pose in frames:
        points = depth_to_points(depth, spec.sensor_intrinsics, pose, spec.sensor_range)
        inside = torch.from_numpy(points[spec.bounds.contains(points)])
        proxies.integrate(depth, spec.sensor_intrinsics, pose, spec.sensor_range, points_world=inside)
        here = pose[:3, 3]
        joined = before is not None and np.linalg.norm(here - before) <= reach  # one move: the body swept between
        radius = state.collision_radius
        proxies.sweep(before if joined else here, here, radius, spec.action_space.body_band(radius))
        before = here
    return proxies


def segment_free(points: np.ndarray, a: np.ndarray, b: np.ndarray, radius: float,
                 band: tuple[float, float] | None = None) -> bool:
    if band is not None:  # a cylinder body: the obstacles in its height band, horizontally
        points = points[(points[:, 2] >= band[0]) & (points[:, 2] <= band[1])] * np.array([1.0, 1.0, 0.0])
        a, b = a * np.array([1.0, 1.0, 0.0]), b * np.array([1.0, 1.0, 0.0])
    length = np.linalg.norm(b - a)
    if length < 1e-9 or len(points) == 0:
        return True
    t = np.clip((points - a) @ (b - a) / length**2, 0.0, 1.0)
    d = np.linalg.norm(points - (a + t[:, None] * (b - a)), axis=1)
    return not bool(((d < radius) & (d < np.linalg.norm(points - a, axis=1) - 1e-9)).any())


def naive_plan(state, frames, params: PlanParams):
    """Best beam of the naive search: (actions, per-step gains, total, number of renders)."""
    spec = state.spec
    space = spec.action_space
    proxies = replay_proxies(state, frames)
    gaussians = build_gaussians(proxies, state.occupancy.predict(proxies), drop_hidden=state.occupancy.drops_hidden)
    radius = state.collision_radius
    view = state.view()
    obstacles = obstacle_points(view, radius / 2.0, obstacle_gaussians(gaussians))
    band = body_band(view, radius)
    refused = CollisionChecker(np.zeros((0, 3)), radius, state.refused_segments,  # only the refused moves
                               band=band)
    d_th = depth_threshold(spec.bounds)
    camera = spec.planning_camera
    visited = {space.state_key(space.snap(pose)) for _, pose in frames}
    beams = [NaiveBeam([space.snap(state.current_pose)], [], [], gaussians.novelty.clone())]
    renders = 0
    gamma = params.discount if params.discount is not None else spec.params.discount
    for depth in range(params.horizon):
        children = []
        for beam in beams:
            here = space.pose(beam.states[-1])
            moves = []
            for action, nxt in space.neighbours(beam.states[-1]):
                pose = space.pose(nxt)
                if not segment_free(obstacles, here[:3, 3], pose[:3, 3], radius, band):
                    continue
                if not refused.segments_free(here[None, :3, 3], pose[None, :3, 3])[0]:
                    continue
                moves.append((action, nxt, pose))
            if any(space.state_key(nxt) not in visited for _, nxt, _ in moves):
                moves = [m for m in moves if space.state_key(m[1]) not in visited]  # a new pose if there is one
            for action, nxt, pose in moves:
                out = render_batch(
                    gaussians.means, gaussians.opacities, gaussians.scale,
                    torch.as_tensor(pose[None], dtype=torch.float32), camera,
                    replace(PLANNING_RENDER, max_range=spec.sensor_range), novelty=beam.novelty,
                )
                renders += 1
                gain = float((depth_weight(out.depth, d_th, spec.sensor_range) * out.novelty).sum())
                if space.state_key(nxt) in visited or any(space.state_key(nxt) == space.state_key(s) for s in beam.states):
                    gain = 0.0  # seen from there before: nothing new
                novelty = beam.novelty.clone()
                novelty[out.seen_gaussian] = 0.0
                children.append(NaiveBeam(beam.states + [nxt], beam.actions + [action], beam.gains + [gain],
                                          novelty, beam.total + gamma**depth * gain))
        if not children:
            break
        children.sort(key=lambda c: -c.total)  # stable: ties keep (beam, move) order
        beams = children[: params.beam_width]
    best = beams[0]
    return best.actions, best.gains, best.total, renders
