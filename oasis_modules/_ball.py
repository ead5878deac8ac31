r"""The numerics shared by the Poincaré-ball functions (:mod:`oasis_modules.hyperbolic`) and the refiner.

The margin kept inside the ball, the clamped conformal factor :math:`1 - c\|x\|^2`, and
:math:`\operatorname{arcosh}(1 + z)` without cancellation: the refiner computes its window distances from these parts
directly.
"""

from __future__ import annotations

import torch

BALL_EPS = {torch.float32: 4e-3, torch.float64: 1e-5}
"""Relative margin inside the ball kept by :func:`~oasis_modules.project`: points have
:math:`\\sqrt c \\|x\\| \\le 1 - \\epsilon`."""


_SQRT_GUARD = {torch.float32: 2.0**-100, torch.float64: 2.0**-1000}  # powers of 2: their square roots are exact


def arcosh1p(z: torch.Tensor) -> torch.Tensor:
    r""":math:`\operatorname{arcosh}(1 + z) = \log(1 + z + \sqrt{z (z + 2)})` for :math:`z \ge 0`, via ``log1p``.

    No cancellation for small ``z``. The square root is shifted, :math:`\sqrt{q + g} - \sqrt g` with a tiny power
    of two :math:`g`, so that it is exactly 0 at ``z = 0`` with a finite derivative there (and the chain rule then
    gives a zero subgradient where ``x = y``), at a cost of :math:`\sqrt g` (1e-15 in float32) in absolute accuracy.
    """
    guard = _SQRT_GUARD[z.dtype]
    return torch.log1p(z + ((z * (z + 2)) + guard).sqrt() - guard**0.5)


def ball_factor(x_sq: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """``1 - c ||x||^2``, clamped to the margin :func:`~oasis_modules.project` keeps (points outside stay finite)."""
    eps = BALL_EPS[x_sq.dtype]
    return (1 - c * x_sq).clamp_min(eps * (2 - eps))
