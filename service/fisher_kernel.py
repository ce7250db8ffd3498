"""The compiled (numba) pass of :func:`magician.service.fisher.compiled_information`: the Fisher
information of each blended fragment, read where the numba compositor left the fragments.

Its own module so that numba is imported only where it runs (as :mod:`.render.compiled`, whose
threading-layer set-up it shares by importing it). ``tests/test_baselines.py`` holds it to the
tensor reduction :func:`magician.service.fisher.fragment_information`.
"""

from __future__ import annotations

import math

import numpy as np

from .render.compiled import AVAILABLE, numba
from .render.settings import ALPHA_MAX

LOG_ALPHA_MAX = math.log(ALPHA_MAX)

if not AVAILABLE:  # pragma: no cover - exercised only where numba is absent
    raise ImportError("the compiled Fisher information needs numba (pip install numba)")


@numba.njit(parallel=True, cache=True, nogil=True)
def information_views(first, soff, splat_g, splat_z, splat_f, foff, fcount, frag_pix, frag_splat, frag_w, rotation,
                       camera, H, W, out_offset, out_view, out_gaussian, info):  # pragma: no cover - compiled
    """:func:`magician.service.fisher.fragment_information`, fragment by fragment: a pass for each pixel's totals, then one
    front to back with each pixel's running sums. View k's fragments go to the output rows from
    ``out_offset[k]`` on, in the order the compositor left them."""
    fx, fy, cx, cy = camera[0], camera[1], camera[2], camera[3]
    for k in numba.prange(foff.shape[0] - 1):
        b = first + k
        opaque = np.zeros(H * W)
        depth_sum = np.zeros(H * W)
        for f in range(foff[k], foff[k] + fcount[k]):
            p = soff[b] + frag_splat[f]
            opaque[frag_pix[f]] += frag_w[f]
            depth_sum[frag_pix[f]] += frag_w[f] * splat_z[p]
        front_w = np.zeros(H * W)
        front_wz = np.zeros(H * W)
        R = rotation[k]
        for f in range(foff[k], foff[k] + fcount[k]):
            p = soff[b] + frag_splat[f]
            i = frag_pix[f]
            w, z = np.float64(frag_w[f]), np.float64(splat_z[p])
            T = max(1.0 - front_w[i], 1e-12)
            A = max(opaque[i], 1e-12)
            behind = depth_sum[i] - front_wz[i] - w * z
            front_w[i] += w
            front_wz[i] += w * z
            alpha = min(w / T, ALPHA_MAX)
            d_alpha = (T * z - (behind + depth_sum[i] / A * (1.0 - A)) / (1.0 - alpha)) / A
            u, v, a, bb, c, lo = splat_f[p, 0], splat_f[p, 1], splat_f[p, 2], splat_f[p, 3], splat_f[p, 4], splat_f[p, 5]
            dx = (i % W) + 0.5 - u
            dy = (i // W) + 0.5 - v
            footprint = d_alpha * alpha
            if lo - 0.5 * (a * dx * dx + 2.0 * bb * dx * dy + c * dy * dy) >= LOG_ALPHA_MAX:
                footprint = 0.0
            gu, gv = a * dx + bb * dy, bb * dx + c * dy
            tx, ty = (u - cx) / fx, (v - cy) / fy
            j0 = footprint * gu * fx / z
            j1 = footprint * gv * fy / z
            j2 = w / A - footprint * (gu * fx * tx + gv * fy * ty) / z
            row = out_offset[k] + f - foff[k]
            out_view[row] = b
            out_gaussian[row] = splat_g[p]
            for axis in range(3):
                d = j0 * R[0, axis] + j1 * R[1, axis] + j2 * R[2, axis]
                info[row, axis] = d * d
            o = footprint / math.exp(lo)
            info[row, 3] = o * o
