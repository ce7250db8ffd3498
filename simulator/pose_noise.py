"""Localisation noise on the poses the planner receives (supplementary B.3).

The paper stress-tests the planner with Gaussian noise of sigma = 0.5 m on the translation and 3
degrees on the rotation of every camera pose it is given. Here each frame's pose is perturbed
independently (a localisation error, not a drift): the translation by ``N(0, sigma_m)`` per world
axis, the rotation by a rotation about a uniformly random axis through an angle ``N(0, sigma_deg)``,
applied in the world frame (``R' = dR @ R``), so the noisy pose is still exactly rigid. The robot's
true pose, what it executes and the coverage metric are not affected.
"""

from __future__ import annotations

import math

import numpy as np

NOISE_STREAM = 0x6E6F6973
"""Mixed into the seed so that pose noise draws from its own stream (independent of other seeded choices)."""


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix [3, 3] of ``angle`` radians about the unit ``axis`` [3] (Rodrigues)."""
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


class PoseNoise:
    """A seeded source of noisy camera-to-world poses.

    Args:
        sigma_m: standard deviation of the translation noise per world axis, metres (>= 0).
        sigma_deg: standard deviation of the rotation angle, degrees (>= 0).
        seed: the episode seed (and any further integers, e.g. the start index): the same seeds
            give the same sequence of perturbations.
    """

    def __init__(self, sigma_m: float = 0.0, sigma_deg: float = 0.0, seed: int | tuple[int, ...] = 0):
        for label, value in (("pose noise sigma_m", sigma_m), ("pose noise sigma_deg", sigma_deg)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{label} must be a finite number >= 0, got {value}")
        self.sigma_m = float(sigma_m)
        self.sigma_rad = math.radians(sigma_deg)
        seeds = (seed,) if isinstance(seed, int) else tuple(seed)
        self._rng = np.random.default_rng([NOISE_STREAM, *(int(s) for s in seeds)])

    @property
    def enabled(self) -> bool:
        return self.sigma_m > 0 or self.sigma_rad > 0

    def __call__(self, T_wc: np.ndarray) -> np.ndarray:
        """A noisy copy [4, 4] float64 of the pose ``T_wc``; an exact copy when both sigmas are 0."""
        T = np.array(T_wc, dtype=np.float64)
        if not self.enabled:
            return T
        # Always draw all five numbers, so that one sigma being 0 does not shift the other's stream.
        offset = self._rng.normal(0.0, 1.0, 3) * self.sigma_m
        axis = self._rng.normal(0.0, 1.0, 3)
        angle = self._rng.normal(0.0, 1.0) * self.sigma_rad
        axis /= max(float(np.linalg.norm(axis)), 1e-12)
        T[:3, :3] = rotation_about(axis, angle) @ T[:3, :3]
        T[:3, 3] += offset
        return T
