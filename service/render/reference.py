"""The slow, literal float64 reference of :func:`magician.service.render.render_batch` (numpy).

Per view, per pixel, a Python loop over every Gaussian in front of the camera sorted by (z, index),
implementing the semantics of the package docstring word for word, with its own literal constants
(nothing shared with the fast paths but :class:`RenderSettings`). No culling beyond near /
max_range is needed: a Gaussian whose footprint misses the image has alpha < 1/255 at every pixel
and is skipped there anyway.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import torch

from magician.schemas import Intrinsics

from .settings import RenderSettings


@dataclass
class ReferenceOutput:
    depth: np.ndarray  # [B, H, W]
    alpha: np.ndarray  # [B, H, W]
    novelty: Optional[np.ndarray]  # [B, H, W]
    contrib: dict  # (view, gaussian) -> c_i(b), for every pair blended at least once
    seen: set  # (view, gaussian) pairs blended with T before > 0.5
    stopped: np.ndarray  # [B, H, W] bool: the pixel ended on the T * (1 - alpha) < t_stop rule


def reference_render(
    means,
    opacities,
    scale: float,
    c2w,
    intrinsics: Intrinsics,
    settings: RenderSettings = RenderSettings(),
    *,
    novelty=None,
    pixel_weight: Optional[Callable[[torch.Tensor], torch.Tensor]] = None,
) -> ReferenceOutput:
    """``render_batch(means, opacities, scale, c2w, intrinsics, settings, novelty=, pixel_weight=)``,
    literally (``settings.method`` and the chunking fields do not apply)."""
    means = np.asarray(means, dtype=np.float64).reshape(-1, 3)
    opacities = np.asarray(opacities, dtype=np.float64).reshape(-1)
    c2w = np.asarray(c2w, dtype=np.float64).reshape(-1, 4, 4)
    nov = None if novelty is None else np.asarray(novelty, dtype=np.float64).reshape(-1)
    K = intrinsics
    H, W = K.height, K.width
    B = c2w.shape[0]
    depth = np.zeros((B, H, W))
    alpha_img = np.zeros((B, H, W))
    nov_img = np.zeros((B, H, W))
    stopped = np.zeros((B, H, W), dtype=bool)
    contrib: dict = {}
    seen: set = set()
    for b in range(B):
        front, z, u, v, conic = project_view(means, np.linalg.inv(c2w[b]), scale, K, settings)
        o = opacities[front]
        pairs = []  # (pixel y, pixel x, gaussian, weight) of every blended Gaussian
        for py in range(H):
            for px in range(W):
                dx = px + 0.5 - u
                dy = py + 0.5 - v
                q = conic[:, 0, 0] * dx * dx + 2 * conic[:, 0, 1] * dx * dy + conic[:, 1, 1] * dy * dy
                alpha = np.minimum(0.99, o * np.exp(-0.5 * q))
                T = 1.0
                novelty_sum = 0.0
                for k in np.nonzero(alpha >= 1.0 / 255.0)[0]:  # the others are skipped
                    a = alpha[k]
                    if T * (1.0 - a) < settings.t_stop:
                        stopped[b, py, px] = True
                        break
                    gaussian = int(front[k])
                    weight = a * T
                    if T > 0.5:
                        depth[b, py, px] = z[k]
                        seen.add((b, gaussian))
                    if nov is not None:
                        novelty_sum += nov[gaussian] * weight
                    pairs.append((py, px, gaussian, weight))
                    T *= 1.0 - a
                alpha_img[b, py, px] = 1.0 - T
                nov_img[b, py, px] = novelty_sum
        if pixel_weight is None:
            W_img = (depth[b] > 0).astype(np.float64)
        else:
            W_img = pixel_weight(torch.from_numpy(depth[b][None].copy())).double().numpy()[0]
        for py, px, gaussian, weight in pairs:
            contrib[(b, gaussian)] = contrib.get((b, gaussian), 0.0) + W_img[py, px] * weight
    return ReferenceOutput(depth, alpha_img, None if nov is None else nov_img, contrib, seen, stopped)


def project_view(means: np.ndarray, w2c: np.ndarray, scale: float, K: Intrinsics, settings: RenderSettings):
    """The Gaussians in front of one camera (``w2c`` [4, 4]) sorted by (z, index): their indices, z, u,
    v and conics [n, 2, 2] of Sigma2D."""
    near, max_range, dilation, fov_clamp = settings.near, settings.max_range, settings.dilation, settings.fov_clamp
    H, W = K.height, K.width
    p = means @ w2c[:3, :3].T + w2c[:3, 3]
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    front = np.nonzero((z > near) & (z <= max_range))[0]
    front = front[np.lexsort((front, z[front]))]  # by z, ties by index
    x, y, z = x[front], y[front], z[front]
    u = K.fx * x / z + K.cx
    v = K.fy * y / z + K.cy
    tx, ty = x / z, y / z
    if fov_clamp is not None:
        tx = np.clip(tx, -((fov_clamp - 1) / 2 * W + K.cx) / K.fx, ((fov_clamp + 1) / 2 * W - K.cx) / K.fx)
        ty = np.clip(ty, -((fov_clamp - 1) / 2 * H + K.cy) / K.fy, ((fov_clamp + 1) / 2 * H - K.cy) / K.fy)
    # J = [[fx/z, 0, -fx tx/z], [0, fy/z, -fy ty/z]];  Sigma2D = scale^2 J J^T + dilation I
    J = np.zeros((len(front), 2, 3))
    J[:, 0, 0] = K.fx / z
    J[:, 0, 2] = -K.fx * tx / z
    J[:, 1, 1] = K.fy / z
    J[:, 1, 2] = -K.fy * ty / z
    sigma = scale**2 * J @ J.transpose(0, 2, 1) + dilation * np.eye(2)
    return front, z, u, v, np.linalg.inv(sigma)
