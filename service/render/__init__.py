"""Batched renderer of isotropic "Imagined Gaussians" for the planner (DESIGN §6.5).

One functional entry point, :func:`render_batch`: tensors in, tensors out, batched over cameras,
CPU or CUDA (every tensor is created on ``means.device``), configured by a :class:`RenderSettings`.
Two implementations of the same semantics: the tensor compositor of :mod:`.tensor` (pure torch,
any device) and the compiled CPU one of :mod:`.compiled` (numba), which ``method="auto"`` picks on
a CPU: on the castle benchmark (2 cores) it renders a plan's views about 4x faster
(bench/plan_latency.py). :mod:`.reference` is the slow literal implementation of the same
semantics and ``tests/test_render.py`` compares both with it.

Semantics (exact; the reference implements them literally)
----------------------------------------------------------
Gaussian i has centre ``mu_i`` (world metres), opacity ``o_i`` and the shared isotropic world std
``scale``. For each view b, ``w2c = inverse(c2w[b])`` and ``p = w2c @ [mu, 1] = (x, y, z)`` in the
OpenCV camera frame (+X right, +Y down, +Z forward). ``near``, ``max_range``, ``fov_clamp``,
``dilation`` and ``t_stop`` are fields of :class:`RenderSettings`.

* Culling: i is dropped from view b if ``z <= near``, ``z > max_range``, or its footprint (below) has
  no pixel centre inside the image.
* Projection: ``u = fx x/z + cx``, ``v = fy y/z + cy``; pixel (px, py) has its centre at
  (px + 0.5, py + 0.5). 2-D covariance by the EWA Jacobian
  ``J = [[fx/z, 0, -fx tx/z], [0, fy/z, -fy ty/z]]`` with ``(tx, ty) = (x/z, y/z)`` clamped to the
  image's angular extent widened ``fov_clamp`` times (1.3, the clamp of 3DGS / RaDe-GS
  ``computeCov2D``; ``None`` disables it): ``Sigma2D = scale^2 J J^T + dilation I``. The clamp
  matters: without it a Gaussian just in front of the camera plane but far to the side gets an
  ellipse (the ``x^2/z^2`` term) that spans the whole image although its 3-D extent is outside the
  frustum. No opacity compensation for the dilation.
* ``alpha_i(p) = min(0.99, o_i exp(-0.5 d^T Sigma2D^-1 d))``, ``d = pixel centre - (u, v)``; alphas
  below 1/255 are skipped (the footprint is the set of pixels where alpha >= 1/255).
* Front to back in the order of z (ties by Gaussian index); T = 1 at first. For each Gaussian in
  order: skip it if its alpha is skipped; if ``T (1 - alpha) < t_stop`` the pixel is done (this
  Gaussian is not blended and nothing after it is); else blend with weight ``alpha T`` and
  ``T *= 1 - alpha``. (So T never falls below ``t_stop``: a pixel ends on the first Gaussian whose
  alpha would take it there, as in 3DGS, whose ``t_stop`` is 1e-4, the default here.)
* Per pixel: median depth ``D`` = z of the last Gaussian blended while the T before it was > 0.5
  (0 when nothing was blended); ``alpha = 1 - T_final``; novelty ``I = sum_i n_i alpha_i T_i`` for a
  per-Gaussian ``novelty`` vector (no background term: leftover transmittance is not novel).
* Per (view, Gaussian), sparse: contribution ``c_i(b) = sum_p W_b(p) alpha_i(p) T_i(p)`` with
  ``W = pixel_weight(D)`` computed after compositing (default ``D > 0``), listed for every Gaussian
  blended at least once in view b; "seen" = blended at some pixel with T before it > 0.5. Hence
  ``sum_p W(p) I(p) == sum_i n_i c_i(b)`` for every view.

Precision: float32 throughout, except the camera inversion and the running log-transmittance sum
(float64). Device: every tensor is created on ``means.device``; the tensor path has no CPU-only code.
"""

from .dispatch import render_batch, resolve_method, warm_up_renderer
from .project import GaussianBlocks, gaussian_blocks
from .settings import METHODS, PLANNING_RENDER, RenderOutput, RenderSettings

__all__ = [
    "METHODS", "PLANNING_RENDER", "GaussianBlocks", "RenderOutput", "RenderSettings", "gaussian_blocks",
    "render_batch", "resolve_method", "warm_up_renderer",
]
