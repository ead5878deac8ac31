r"""Training losses for depth completion, masked to the pixels with valid ground truth.

:class:`DepthCompletionLoss`'s defaults follow the paper (its equations for the L1 + L2 and the scale-invariant log
loss): both losses are computed on depths divided by ``d_max`` ("all losses are computed in this normalized space";
the functions :func:`l1_l2_loss` and :func:`silog_loss` compute in the units they are given unless their ``d_max`` is
passed, ``None`` by default, so pass it for the paper's space), the SI-log loss is the variance
form :math:`\overline{d^2} - \bar d^{\,2}` (no square root, :math:`\lambda = 1`) with
:math:`d = \log(\hat D^+ + \varepsilon) - \log(D_{gt} + \varepsilon)`, and :class:`DepthCompletionLoss` sums the two
1:1. The metre-valued objective with a square-root SI-log at :math:`\lambda = 0.85` weighted 0.1, which this package
used before, stays reachable by arguments (``d_max=None, sqrt=True, variance_focus=0.85, w_silog=0.1``); it is a
deviation from the paper (see ``docs/model.md``).

A pixel is **valid** where the ground truth is positive and finite (0, negative, NaN and inf mark missing ground
truth, as KITTI and NYUv2 store it: the paper's :math:`M = \mathbb 1[D_{gt} > 0]`), and where the optional bool
``mask`` is True.

Reductions (``reduction=``):

* ``"mean"`` (default): the loss of each sample over its own valid pixels (the paper's
  :math:`\frac1n \sum`, :math:`n = \max(1, \sum M)`), then the mean over the samples **that have valid pixels**;
  every such image weighs the same, whatever its ground-truth density, and an image without ground truth neither
  counts nor dilutes the others (the paper sets its term to zero and does not say how a batch is reduced: our choice).
* ``"pixel"``: all valid pixels of the batch pooled into one set (images with more ground truth weigh more).
* ``"none"``: the ``(B,)`` per-sample losses.

Without any valid pixel (for a sample, or for the whole batch) a loss is exactly 0, and its gradient exactly 0 (never
NaN), whatever the prediction holds at the invalid pixels.
"""

from __future__ import annotations

import torch
from torch import nn

from oasis_modules import _checks as chk

__all__ = ["DepthCompletionLoss", "l1_l2_loss", "silog_loss"]

_REDUCTIONS = ("mean", "pixel", "none")


def _prepare(
    pred: object, gt: object, mask: object | None, reduction: str, d_max: float | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Check the inputs; return ``(pred, gt, valid)``, divided by ``d_max`` if given, zeroed off the valid pixels."""
    chk.tensor_4d(pred, "pred", 1)
    chk.tensor_4d(gt, "gt", 1)
    chk.same_grid(pred, gt, "pred", "gt")
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}.")
    if d_max is not None:
        d_max = chk.positive_float(d_max, "d_max")
    work = torch.float64 if torch.float64 in (pred.dtype, gt.dtype) else torch.float32
    valid = (gt > 0) & torch.isfinite(gt)
    if mask is not None:
        chk.mask_4d(mask, "mask")
        chk.same_grid(pred, mask, "pred", "mask")
        valid = valid & (mask if mask.dtype == torch.bool else mask > 0)
    zero = torch.zeros((), dtype=work, device=pred.device)
    # Select before any arithmetic, so that nothing at an invalid pixel (an inf gt, a NaN prediction) reaches a
    # gradient: torch.where sends exactly 0 to the branch it did not pick.
    p = torch.where(valid, pred.to(work), zero)
    g = torch.where(valid, gt.to(work), zero)
    if d_max is not None:
        p, g = p / d_max, g / d_max
    return p, g, valid


def _per_sample_mean(x: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(B,)`` means of ``x`` over the valid pixels of each sample (0 without any), and the ``(B,)`` counts."""
    count = valid.flatten(1).sum(1)
    total = x.flatten(1).sum(1)
    return total / count.clamp_min(1).to(x.dtype), count


def _reduce_samples(per_sample: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    has = count > 0
    n = has.sum().clamp_min(1).to(per_sample.dtype)
    return torch.where(has, per_sample, torch.zeros_like(per_sample)).sum() / n


def l1_l2_loss(
    pred: torch.Tensor,
    gt: torch.Tensor,
    mask: torch.Tensor | None = None,
    reduction: str = "mean",
    d_max: float | None = None,
) -> torch.Tensor:
    r"""The L1 + L2 loss of the paper: the mean over the valid pixels of :math:`|e| + e^2`.

    With ``d_max`` the error is taken on normalised depths, :math:`e = (\text{pred} - \text{gt}) / d_{max}` (the
    paper's space); without it, in the units given (metres: then the L2 term dominates for errors above 1 m).

    Args:
        pred: ``(B, 1, H, W)`` predicted depth.
        gt: ``(B, 1, H, W)`` ground truth; valid where positive and finite.
        mask: optional ``(B, 1, H, W)`` bool (or 0 / 1) mask further restricting the valid pixels.
        reduction: ``"mean"``, ``"pixel"`` or ``"none"`` (see the module docstring).
        d_max: optional normaliser in metres (80 for KITTI, 10 for NYUv2); ``None``: no normalisation.

    Returns:
        A scalar (``(B,)`` for ``"none"``) in float32 (float64 if an input is float64).

    Raises:
        ValueError: on a bad shape, an unknown ``reduction`` or a non-positive ``d_max``.

    Shape:
        - pred, gt, mask: :math:`(B, 1, H, W)`
        - output: :math:`()`, or :math:`(B,)` with ``reduction="none"``

    Examples:
        >>> gt = torch.tensor([[[[2.0, 0.0], [4.0, 5.0]]]])  # 0 = no ground truth
        >>> pred = torch.tensor([[[[2.5, 9.0], [3.0, 5.0]]]])
        >>> l1_l2_loss(pred, gt)  # ((0.5 + 0.25) + (1 + 1) + 0) / 3
        tensor(0.9167)
        >>> l1_l2_loss(pred, gt, d_max=10.0)  # ((0.05 + 0.0025) + (0.1 + 0.01) + 0) / 3
        tensor(0.0542)
        >>> l1_l2_loss(pred, torch.zeros_like(gt))
        tensor(0.)

    """
    return _l1_l2(*_prepare(pred, gt, mask, reduction, d_max), reduction)


def _l1_l2(p: torch.Tensor, g: torch.Tensor, valid: torch.Tensor, reduction: str) -> torch.Tensor:
    """:func:`l1_l2_loss` of checked, prepared maps (what :func:`_prepare` returns)."""
    e = p - g
    err = e.abs() + e.square()
    if reduction == "pixel":
        return err.sum() / valid.sum().clamp_min(1).to(err.dtype)
    per_sample, count = _per_sample_mean(err, valid)
    return per_sample if reduction == "none" else _reduce_samples(per_sample, count)


def _check_variance_focus(value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 1:
        raise ValueError(f"variance_focus must be a number in [0, 1], got {value!r}.")


def _safe_sqrt(x: torch.Tensor) -> torch.Tensor:
    """``sqrt(max(x, 0))``, exactly 0 with a zero gradient where ``x <= 0``."""
    positive = x > 0
    return torch.where(positive, torch.where(positive, x, torch.ones_like(x)).sqrt(), torch.zeros_like(x))


def silog_loss(
    pred: torch.Tensor,
    gt: torch.Tensor,
    mask: torch.Tensor | None = None,
    variance_focus: float = 1.0,
    eps: float = 1e-4,
    reduction: str = "mean",
    d_max: float | None = None,
    sqrt: bool = False,
) -> torch.Tensor:
    r"""The scale-invariant log loss, by default the paper's variance form :math:`\overline{d^2} - \bar d^{\,2}`.

    With :math:`d = \log(\max(\text{pred}, 0) + \epsilon) - \log(\text{gt} + \epsilon)` and the means over the valid
    pixels, it is :math:`\overline{d^2} - \lambda\,\bar d^{\,2}`, or its square root with ``sqrt=True`` (Eigen et al.
    2014). :math:`\lambda` (``variance_focus``) in ``[0, 1]`` sets how far a global scale error is forgiven:
    :math:`\lambda = 1` (the paper's) is fully scale-invariant, :math:`\lambda = 0` the mean square of the log error.
    Both maps are divided by ``d_max`` first if it is given; ``eps`` is in the units the logarithm sees (normalised
    with ``d_max``, else metres). A negative prediction counts as 0; a prediction of 0 gives a finite loss and a
    finite gradient. The square root is guarded: exactly 0, with a zero gradient, at a perfect prediction.

    The form with :math:`\lambda = 1` and no square root does not depend on ``d_max`` except through ``eps``.

    Args:
        pred: ``(B, 1, H, W)`` predicted depth.
        gt: ``(B, 1, H, W)`` ground truth; valid where positive and finite.
        mask: optional ``(B, 1, H, W)`` bool (or 0 / 1) mask further restricting the valid pixels.
        variance_focus: :math:`\lambda \in [0, 1]`.
        eps: the :math:`\epsilon` added inside both logarithms.
        reduction: ``"mean"``, ``"pixel"`` or ``"none"`` (see the module docstring).
        d_max: optional normaliser in metres; ``None``: no normalisation.
        sqrt: return the square root of the variance (a deviation from the paper).

    Returns:
        A scalar (``(B,)`` for ``"none"``) in float32 (float64 if an input is float64).

    Raises:
        ValueError: on a bad shape, an unknown ``reduction``, ``variance_focus`` outside ``[0, 1]``, or a
            non-positive ``eps`` or ``d_max``.

    Shape:
        - pred, gt, mask: :math:`(B, 1, H, W)`
        - output: :math:`()`, or :math:`(B,)` with ``reduction="none"``

    Examples:
        >>> gt = torch.linspace(1.0, 3.0, 128).view(2, 1, 8, 8)
        >>> round(silog_loss(2.0 * gt, gt, eps=1e-9).item(), 6)  # a pure scale error is forgiven (lambda = 1)
        0.0
        >>> round(silog_loss(2.0 * gt, gt, variance_focus=0.0, eps=1e-9, sqrt=True).item(), 4)  # |log 2|
        0.6931

    """
    prepared = _prepare(pred, gt, mask, reduction, d_max)
    _check_variance_focus(variance_focus)
    return _silog(*prepared, reduction, float(variance_focus), chk.positive_float(eps, "eps"), sqrt)


def _silog(
    p: torch.Tensor, g: torch.Tensor, valid: torch.Tensor, reduction: str, variance_focus: float, eps: float, sqrt: bool
) -> torch.Tensor:
    """:func:`silog_loss` of checked, prepared maps (what :func:`_prepare` returns) and checked options."""
    one = torch.ones((), dtype=p.dtype, device=p.device)
    # invalid pixels: log(1) - log(1) = 0, and no gradient through the where
    lp = torch.where(valid, p.clamp_min(0.0) + eps, one).log()
    lg = torch.where(valid, g + eps, one).log()
    d = lp - lg
    if reduction == "pixel":
        n = valid.sum().clamp_min(1).to(d.dtype)
        mean, mean_sq = d.sum() / n, d.square().sum() / n
    else:
        mean, count = _per_sample_mean(d, valid)
        mean_sq, _ = _per_sample_mean(d.square(), valid)
    per = mean_sq - variance_focus * mean.square()
    # the variance can come out a rounding error below 0 where d is constant: 0 there
    per = _safe_sqrt(per) if sqrt else per.clamp_min(0.0)
    if reduction in ("pixel", "none"):
        return per
    return _reduce_samples(per, count)


class DepthCompletionLoss(nn.Module):
    r"""The paper's training objective: ``w_l1l2 * L1L2 + w_silog * SILog`` on depths divided by ``d_max``.

    With the defaults (``d_max`` given, weights 1 and 1, :math:`\lambda = 1`, no square root) it is the paper's
    :math:`\mathcal L = \mathcal L_{L1+L2} + \mathcal L_{SI\text{-}Log}` transcribed: both maps are divided by
    ``d_max`` and both terms summed 1:1. The former metre-valued objective of this package,
    ``DepthCompletionLoss(d_max=None, w_silog=0.1, variance_focus=0.85, sqrt=True, eps=1e-3)``, is a deviation
    (in it the L2 term is about 77 % of the loss on KITTI and the SI-log term 0.3 %; in the paper's form L1 is about
    78 %, L2 3 % and SI-log 19 %). A term with weight 0 is not computed.

    Args:
        w_l1l2: weight of the L1 + L2 term.
        w_silog: weight of the scale-invariant log term.
        d_max: the normaliser in metres (80 for KITTI, 10 for NYUv2); ``None`` computes in metres (a deviation).
        variance_focus: :math:`\lambda` of the SILog term.
        eps: the SILog :math:`\epsilon`, in the units the logarithm sees (normalised with ``d_max``).
        sqrt: take the square root of the SILog term (a deviation).
        reduction: ``"mean"``, ``"pixel"`` or ``"none"``, for both terms.

    Raises:
        ValueError: on a negative weight, both weights 0, a non-positive ``d_max`` or ``eps``, ``variance_focus``
            outside ``[0, 1]`` or an unknown ``reduction``.

    Shape:
        - pred, gt, mask: :math:`(B, 1, H, W)`, metres
        - output: :math:`()`, or :math:`(B,)` with ``reduction="none"``

    Examples:
        >>> loss = DepthCompletionLoss(d_max=10.0)
        >>> gt = torch.linspace(1.0, 3.0, 128).view(2, 1, 8, 8)
        >>> pred = (gt + 0.1).requires_grad_()
        >>> total, terms = loss(pred, gt, return_terms=True)
        >>> sorted(terms), bool(torch.isclose(total, terms["l1_l2"] + terms["silog"]))
        (['l1_l2', 'silog'], True)

    """

    def __init__(
        self,
        w_l1l2: float = 1.0,
        w_silog: float = 1.0,
        d_max: float | None = 80.0,
        variance_focus: float = 1.0,
        eps: float = 1e-4,
        sqrt: bool = False,
        reduction: str = "mean",
    ) -> None:
        super().__init__()
        self.w_l1l2 = chk.non_negative_float(w_l1l2, "w_l1l2")
        self.w_silog = chk.non_negative_float(w_silog, "w_silog")
        if self.w_l1l2 == 0 and self.w_silog == 0:
            raise ValueError("at least one of w_l1l2 and w_silog must be positive.")
        self.d_max = None if d_max is None else chk.positive_float(d_max, "d_max")
        _check_variance_focus(variance_focus)
        if reduction not in _REDUCTIONS:
            raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}.")
        self.variance_focus = float(variance_focus)
        self.eps = chk.positive_float(eps, "eps")
        self.sqrt = bool(sqrt)
        self.reduction = reduction

    def forward(
        self,
        pred: torch.Tensor,
        gt: torch.Tensor,
        mask: torch.Tensor | None = None,
        return_terms: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The weighted loss, and with ``return_terms=True`` also the unweighted terms by name."""
        # one check and one normalisation of the maps for both terms
        prepared = _prepare(pred, gt, mask, self.reduction, self.d_max)
        terms: dict[str, torch.Tensor] = {}
        if self.w_l1l2 > 0:
            terms["l1_l2"] = _l1_l2(*prepared, self.reduction)
        if self.w_silog > 0:
            terms["silog"] = _silog(*prepared, self.reduction, self.variance_focus, self.eps, self.sqrt)
        weights = {"l1_l2": self.w_l1l2, "silog": self.w_silog}
        total = sum(weights[name] * value for name, value in terms.items())
        return (total, terms) if return_terms else total

    def extra_repr(self) -> str:
        return (
            f"w_l1l2={self.w_l1l2}, w_silog={self.w_silog}, d_max={self.d_max}, variance_focus={self.variance_focus}, "
            f"eps={self.eps}, sqrt={self.sqrt}, reduction={self.reduction!r}"
        )
