r"""Operations on the Poincaré ball of curvature :math:`-c` (:math:`c > 0`), for the hyperbolic affinity refiner.

The ball is :math:`\mathbb{D}^n_c = \{x \in \mathbb{R}^n : c\|x\|^2 < 1\}` with the metric
:math:`g_x = \lambda_x^2 \, g^E`, :math:`\lambda_x = 2 / (1 - c\|x\|^2)`. With this (standard) conformal factor the
geodesic distance is

.. math::

    d_c(x, y) = \frac{2}{\sqrt c} \operatorname{artanh}\!\big(\sqrt c\, \|(-x) \oplus_c y\|\big)
              = \frac{1}{\sqrt c} \operatorname{arcosh}\!\Big(1 + \frac{2 c \|x - y\|^2}
                {(1 - c\|x\|^2)(1 - c\|y\|^2)}\Big),

and as :math:`c \to 0` it tends to **twice** the Euclidean distance, :math:`d_c(x, y) \to 2\|x - y\|` (the ball's
metric at the origin is :math:`4 g^E`), while :func:`expmap0` tends to the identity.

Every function accepts tensors of any shape whose vectors lie along ``dim`` (default the last one), broadcasts ``x``
against ``y``, and takes ``c`` as a positive Python number or a positive tensor (a learnable curvature) that
broadcasts against the inputs with ``dim`` of size 1 (a scalar tensor always does). A tensor ``c`` is not checked
for positivity (that would stall the device queue); a number is. They always compute in float32 or float64:
float16 and bfloat16 inputs are promoted to float32, and autocast is switched off inside, so that the results stay
accurate under mixed precision. The results have that computation dtype.

Numerical guards keep values and gradients finite everywhere: norms are clamped away from zero (so the functions are
differentiable at the origin and where ``x = y``, with a zero subgradient for the distance there), points are kept a
dtype-dependent margin inside the ball (:func:`project`), and the distance uses the ``log1p`` form of ``arcosh``,
which has no cancellation for nearby points.
"""

from __future__ import annotations

import torch

from oasis_modules._ball import BALL_EPS, arcosh1p, ball_factor
from oasis_modules._policy import no_autocast

__all__ = ["BALL_EPS", "expmap0", "logmap0", "mobius_add", "poincare_distance", "project"]

_NORM_MIN = {torch.float32: 1e-15, torch.float64: 1e-30}  # smallest squared norm used in a division
_ARTANH_MAX = {torch.float32: 1.0 - 1e-6, torch.float64: 1.0 - 1e-12}


def _work_dtype(*tensors: torch.Tensor) -> torch.dtype:
    dtype = tensors[0].dtype
    for t in tensors[1:]:
        dtype = torch.promote_types(dtype, t.dtype)
    if not dtype.is_floating_point:
        raise TypeError(f"Poincaré-ball operations need floating point tensors, got dtype {dtype}.")
    return torch.float64 if dtype == torch.float64 else torch.float32


def _curvature(c: float | torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    if isinstance(c, torch.Tensor):
        if not c.is_floating_point():
            raise TypeError(f"c must be a positive float or a floating point tensor, got dtype {c.dtype}.")
        return c.to(device=like.device, dtype=like.dtype)
    if isinstance(c, bool) or not isinstance(c, (int, float)) or not c > 0 or c == float("inf"):
        raise ValueError(f"c must be a positive finite number (the ball has curvature -c), got {c!r}.")
    return torch.tensor(float(c), dtype=like.dtype, device=like.device)


def _prepare(c: float | torch.Tensor, *xs: torch.Tensor) -> tuple[torch.Tensor, ...]:
    for i, x in enumerate(xs):
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"argument {i} must be a torch.Tensor, got {type(x).__name__}.")
    work = _work_dtype(*xs, *([c] if isinstance(c, torch.Tensor) else []))
    xs = tuple(x.to(work) for x in xs)
    return (*xs, _curvature(c, xs[0]))


def _sq_norm(x: torch.Tensor, dim: int) -> torch.Tensor:
    return x.square().sum(dim, keepdim=True)


def _safe_norm(x: torch.Tensor, dim: int) -> torch.Tensor:
    """``||x||`` clamped away from zero, so that its gradient at the origin is zero rather than NaN."""
    return _sq_norm(x, dim).clamp_min(_NORM_MIN[x.dtype]).sqrt()


def project(x: torch.Tensor, c: float | torch.Tensor = 1.0, dim: int = -1) -> torch.Tensor:
    r"""Pull points back inside the ball: rescale ``x`` where :math:`\sqrt c\|x\| > 1 - \epsilon`.

    :math:`\epsilon` is :data:`BALL_EPS` of the computation dtype (4e-3 in float32, 1e-5 in float64), the margin
    that keeps :math:`1 - c\|x\|^2` representable. Points already inside are returned unchanged (bit for bit).

    Args:
        x: points, vectors along ``dim``.
        c: the curvature magnitude, :math:`c > 0`.
        dim: the vector dimension.

    Returns:
        Tensor of the shape of ``x``, in float32 or float64.

    Examples:
        >>> x = torch.tensor([[3.0, 4.0], [0.1, 0.2]])
        >>> y = project(x, c=1.0)
        >>> y.norm(dim=-1)
        tensor([0.9960, 0.2236])

    """
    x, c = _prepare(c, x)
    with no_autocast(x.device):
        norm = _safe_norm(x, dim)
        max_norm = (1.0 - BALL_EPS[x.dtype]) / c.sqrt()
        return torch.where(norm > max_norm, x / norm * max_norm, x)


def expmap0(v: torch.Tensor, c: float | torch.Tensor = 1.0, dim: int = -1) -> torch.Tensor:
    r"""Exponential map at the origin: :math:`\exp_0^c(v) = \tanh(\sqrt c\|v\|)\, v / (\sqrt c\|v\|)`.

    The result is :func:`project`-ed, since ``tanh`` rounds to 1 for large arguments. It is smooth at ``v = 0``
    (Jacobian the identity) and tends to the identity as ``c -> 0``.

    Args:
        v: tangent vectors at the origin, along ``dim``.
        c: the curvature magnitude, :math:`c > 0`.
        dim: the vector dimension.

    Returns:
        Points of the ball, shape of ``v``, in float32 or float64.

    Examples:
        >>> v = torch.tensor([[0.0, 0.0], [0.3, 0.4], [30.0, 40.0]])
        >>> expmap0(v, c=1.0).norm(dim=-1)  # tanh(||v||), kept inside the ball
        tensor([0.0000, 0.4621, 0.9960])

    """
    v, c = _prepare(c, v)
    with no_autocast(v.device):
        sqrt_c = c.sqrt()
        norm = _safe_norm(v, dim)
        out = torch.tanh(sqrt_c * norm) / (sqrt_c * norm) * v
        return project(out, c, dim=dim)


def logmap0(x: torch.Tensor, c: float | torch.Tensor = 1.0, dim: int = -1) -> torch.Tensor:
    r"""Logarithmic map at the origin, the inverse of :func:`expmap0`: :math:`\operatorname{artanh}(\sqrt c\|x\|)
    \, x / (\sqrt c\|x\|)`.

    Examples:
        >>> v = torch.tensor([0.3, -0.2, 0.5])
        >>> torch.allclose(logmap0(expmap0(v, c=2.0), c=2.0), v)
        True

    """  # noqa: D205
    x, c = _prepare(c, x)
    with no_autocast(x.device):
        sqrt_c = c.sqrt()
        norm = _safe_norm(x, dim)
        arg = (sqrt_c * norm).clamp_max(_ARTANH_MAX[x.dtype])
        return torch.atanh(arg) / (sqrt_c * norm) * x


def mobius_add(x: torch.Tensor, y: torch.Tensor, c: float | torch.Tensor = 1.0, dim: int = -1) -> torch.Tensor:
    r"""Möbius addition :math:`x \oplus_c y`, the ball's "translation of ``y`` by ``x``".

    .. math::

        x \oplus_c y = \frac{(1 + 2c\langle x, y\rangle + c\|y\|^2)\, x + (1 - c\|x\|^2)\, y}
                            {1 + 2c\langle x, y\rangle + c^2\|x\|^2\|y\|^2}

    The denominator is clamped away from zero (it is positive for points of the ball). ``0`` is the neutral
    element and :math:`(-x) \oplus_c x = 0`.

    Args:
        x: points of the ball, vectors along ``dim``.
        y: points of the ball, broadcasting against ``x``.
        c: the curvature magnitude, :math:`c > 0`.
        dim: the vector dimension.

    Returns:
        The broadcast shape of ``x`` and ``y``, in float32 or float64.

    Examples:
        >>> x, y = torch.tensor([0.2, 0.1]), torch.tensor([-0.3, 0.4])
        >>> mobius_add(x, torch.zeros(2)), mobius_add(-x, x)
        (tensor([0.2000, 0.1000]), tensor([0., 0.]))
        >>> mobius_add(x, y, c=1e-9)  # c -> 0: ordinary addition
        tensor([-0.1000,  0.5000])

    """
    x, y, c = _prepare(c, x, y)
    with no_autocast(x.device):
        xy = (x * y).sum(dim, keepdim=True)
        x2 = _sq_norm(x, dim)
        y2 = _sq_norm(y, dim)
        num = (1 + 2 * c * xy + c * y2) * x + (1 - c * x2) * y
        den = 1 + 2 * c * xy + c.square() * x2 * y2
        return num / den.clamp_min(_NORM_MIN[x.dtype])


def _distance_from_parts(
    diff_sq: torch.Tensor, x_factor: torch.Tensor, y_factor: torch.Tensor, c: torch.Tensor
) -> torch.Tensor:
    r""":math:`d_c` from :math:`\|x-y\|^2` and the factors :math:`1 - c\|x\|^2`, :math:`1 - c\|y\|^2` (clamped)."""
    return arcosh1p(2 * c * diff_sq / (x_factor * y_factor)) / c.sqrt()


def poincare_distance(
    x: torch.Tensor, y: torch.Tensor, c: float | torch.Tensor = 1.0, dim: int = -1, keepdim: bool = False
) -> torch.Tensor:
    r"""Geodesic distance on the Poincaré ball of curvature :math:`-c`.

    .. math::

        d_c(x, y) = \frac{1}{\sqrt c}\operatorname{arcosh}\!\Big(1 + \frac{2c\|x - y\|^2}
                    {(1 - c\|x\|^2)(1 - c\|y\|^2)}\Big)
                  = \frac{2}{\sqrt c}\operatorname{artanh}\!\big(\sqrt c\,\|(-x)\oplus_c y\|\big)

    Symmetric, zero on the diagonal, and :math:`\to 2\|x - y\|` as :math:`c \to 0` (see the module docstring for
    the factor 2). Points outside the ball are treated as if on its margin (the factors :math:`1 - c\|\cdot\|^2`
    are clamped), so the value is always finite; pass :func:`project`-ed points for exact results.

    Args:
        x: points, vectors along ``dim``.
        y: points, broadcasting against ``x``.
        c: the curvature magnitude, :math:`c > 0`, a number or a tensor (see the module docstring).
        dim: the vector dimension.
        keepdim: keep ``dim`` with size 1.

    Returns:
        The broadcast shape with ``dim`` reduced, in float32 or float64.

    Examples:
        >>> x, y = torch.tensor([0.1, 0.2]), torch.tensor([-0.4, 0.3])
        >>> d = poincare_distance(x, y, c=1.0)
        >>> round(d.item(), 4), torch.equal(d, poincare_distance(y, x)), poincare_distance(x, x).item()
        (1.1446, True, 0.0)
        >>> round(poincare_distance(x, y, c=1e-8).item(), 4), round(2 * (x - y).norm().item(), 4)
        (1.0198, 1.0198)

    """
    x, y, c = _prepare(c, x, y)
    with no_autocast(x.device):
        diff_sq = _sq_norm(x - y, dim)
        d = _distance_from_parts(diff_sq, ball_factor(_sq_norm(x, dim), c), ball_factor(_sq_norm(y, dim), c), c)
        return d if keepdim else d.squeeze(dim)
