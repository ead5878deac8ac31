r"""Training losses for depth completion, masked to the pixels with valid ground truth.

A pixel is **valid** where the ground truth is positive and finite (0, negative, NaN and inf mark missing ground
truth, as KITTI and NYUv2 store it), and where the optional bool ``mask`` is True.

Reductions (``reduction=``):

* ``"mean"`` (default): the loss of each sample over its own valid pixels, then the mean over the samples **that
  have valid pixels**; every such image weighs the same, whatever its ground-truth density, and an image without
  ground truth neither counts nor dilutes the others.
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
    pred: object, gt: object, mask: object | None, reduction: str
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Check the inputs; return ``(pred, gt, valid)`` with ``pred`` and ``gt`` zeroed off the valid pixels."""
    chk.tensor_4d(pred, "pred", 1)
    chk.tensor_4d(gt, "gt", 1)
    chk.same_grid(pred, gt, "pred", "gt")
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}.")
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
    pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None = None, reduction: str = "mean"
) -> torch.Tensor:
    r"""The L1 + L2 loss: the mean over the valid pixels of :math:`|e| + e^2`, :math:`e = \text{pred} - \text{gt}`.

    In metres: the L1 term dominates for errors under 1 m, the L2 term above.

    Args:
        pred: ``(B, 1, H, W)`` predicted depth.
        gt: ``(B, 1, H, W)`` ground truth; valid where positive and finite.
        mask: optional ``(B, 1, H, W)`` bool (or 0 / 1) mask further restricting the valid pixels.
        reduction: ``"mean"``, ``"pixel"`` or ``"none"`` (see the module docstring).

    Returns:
        A scalar (``(B,)`` for ``"none"``) in float32 (float64 if an input is float64).

    Examples:
        >>> gt = torch.tensor([[[[2.0, 0.0], [4.0, 5.0]]]])  # 0 = no ground truth
        >>> pred = torch.tensor([[[[2.5, 9.0], [3.0, 5.0]]]])
        >>> l1_l2_loss(pred, gt)  # ((0.5 + 0.25) + (1 + 1) + 0) / 3
        tensor(0.9167)
        >>> l1_l2_loss(pred, torch.zeros_like(gt))
        tensor(0.)

    """
    p, g, valid = _prepare(pred, gt, mask, reduction)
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
    variance_focus: float = 0.85,
    eps: float = 1e-3,
    reduction: str = "mean",
) -> torch.Tensor:
    r"""The scale-invariant log loss :math:`\sqrt{\overline{g^2} - \lambda\,\bar g^{\,2}}` (Eigen et al. 2014).

    With :math:`g = \log \max(\text{pred}, \epsilon) - \log \max(\text{gt}, \epsilon)` and the means over the
    valid pixels. :math:`\lambda` (``variance_focus``) in ``[0, 1]`` sets how far a global scale error is
    forgiven: :math:`\lambda = 1` is fully scale-invariant, :math:`\lambda = 0` the RMSE of log depth. The
    prediction is clamped at ``eps`` metres before the logarithm (a refiner output can be 0), so the loss is finite
    for any non-negative prediction; below ``eps`` its gradient is 0. The square root is guarded: exactly 0, with a
    zero gradient, at a perfect prediction and without valid pixels.

    Args:
        pred: ``(B, 1, H, W)`` predicted depth, metres.
        gt: ``(B, 1, H, W)`` ground truth; valid where positive and finite.
        mask: optional ``(B, 1, H, W)`` bool (or 0 / 1) mask further restricting the valid pixels.
        variance_focus: :math:`\lambda \in [0, 1]`.
        eps: the clamp, in metres, of both maps before the logarithm.
        reduction: ``"mean"``, ``"pixel"`` or ``"none"`` (see the module docstring).

    Returns:
        A scalar (``(B,)`` for ``"none"``) in float32 (float64 if an input is float64).

    Examples:
        >>> gt = torch.linspace(1.0, 3.0, 128).view(2, 1, 8, 8)
        >>> round(silog_loss(2.0 * gt, gt, variance_focus=1.0).item(), 6)  # a pure scale error is forgiven, lambda = 1
        0.0
        >>> round(silog_loss(2.0 * gt, gt, variance_focus=0.0).item(), 4)  # |log 2|
        0.6931

    """
    p, g, valid = _prepare(pred, gt, mask, reduction)
    _check_variance_focus(variance_focus)
    eps = chk.positive_float(eps, "eps")
    one = torch.ones((), dtype=p.dtype, device=p.device)
    # invalid pixels: log(1) - log(1) = 0, and no gradient through the where
    lp = torch.where(valid, p.clamp_min(eps), one).log()
    lg = torch.where(valid, g.clamp_min(eps), one).log()
    d = lp - lg
    if reduction == "pixel":
        n = valid.sum().clamp_min(1).to(d.dtype)
        mean, mean_sq = d.sum() / n, d.square().sum() / n
    else:
        mean, count = _per_sample_mean(d, valid)
        mean_sq, _ = _per_sample_mean(d.square(), valid)
    per = _safe_sqrt(mean_sq - variance_focus * mean.square())
    if reduction in ("pixel", "none"):
        return per
    return _reduce_samples(per, count)


class DepthCompletionLoss(nn.Module):
    r"""A weighted sum of :func:`l1_l2_loss` and :func:`silog_loss`: ``w_l1l2 * L1L2 + w_silog * SILog``.

    The default weights are a starting point, not values tuned for a data set. A term with weight 0 is not computed.

    Args:
        w_l1l2: weight of the L1 + L2 term (metres and square metres).
        w_silog: weight of the scale-invariant log term (dimensionless).
        variance_focus: :math:`\lambda` of the SILog term.
        eps: the SILog clamp, in metres.
        reduction: ``"mean"``, ``"pixel"`` or ``"none"``, for both terms.

    Examples:
        >>> loss = DepthCompletionLoss(w_l1l2=1.0, w_silog=0.5)
        >>> gt = torch.linspace(1.0, 3.0, 128).view(2, 1, 8, 8)
        >>> pred = (gt + 0.1).requires_grad_()
        >>> total, terms = loss(pred, gt, return_terms=True)
        >>> sorted(terms), bool(torch.isclose(total, terms["l1_l2"] + 0.5 * terms["silog"]))
        (['l1_l2', 'silog'], True)

    """

    def __init__(
        self,
        w_l1l2: float = 1.0,
        w_silog: float = 1.0,
        variance_focus: float = 0.85,
        eps: float = 1e-3,
        reduction: str = "mean",
    ) -> None:
        super().__init__()
        self.w_l1l2 = chk.non_negative_float(w_l1l2, "w_l1l2")
        self.w_silog = chk.non_negative_float(w_silog, "w_silog")
        if self.w_l1l2 == 0 and self.w_silog == 0:
            raise ValueError("at least one of w_l1l2 and w_silog must be positive.")
        _check_variance_focus(variance_focus)
        if reduction not in _REDUCTIONS:
            raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}.")
        self.variance_focus = float(variance_focus)
        self.eps = chk.positive_float(eps, "eps")
        self.reduction = reduction

    def forward(
        self,
        pred: torch.Tensor,
        gt: torch.Tensor,
        mask: torch.Tensor | None = None,
        return_terms: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The weighted loss, and with ``return_terms=True`` also the unweighted terms by name."""
        terms: dict[str, torch.Tensor] = {}
        if self.w_l1l2 > 0:
            terms["l1_l2"] = l1_l2_loss(pred, gt, mask, reduction=self.reduction)
        if self.w_silog > 0:
            terms["silog"] = silog_loss(
                pred, gt, mask, variance_focus=self.variance_focus, eps=self.eps, reduction=self.reduction
            )
        weights = {"l1_l2": self.w_l1l2, "silog": self.w_silog}
        total = sum(weights[name] * value for name, value in terms.items())
        return (total, terms) if return_terms else total

    def extra_repr(self) -> str:
        return (
            f"w_l1l2={self.w_l1l2}, w_silog={self.w_silog}, variance_focus={self.variance_focus}, eps={self.eps}, "
            f"reduction={self.reduction!r}"
        )
