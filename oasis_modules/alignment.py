"""Per-sample scale-and-shift alignment of a relative monocular map to sparse metric depth."""

from __future__ import annotations

import torch

from oasis_modules._checks import (
    check_depth_map,
    check_finite,
    check_mask,
    check_positive,
    check_same_shape_device,
    compute_dtype,
)
from oasis_modules.poisson import anchor_mask

__all__ = ["MIN_DEPTH", "align_scale_shift"]

MIN_DEPTH = 1e-3
"""Smallest depth (metres) :func:`align_scale_shift` returns."""

_FAR_FACTOR = 10.0  # without d_max, depth is capped at this multiple of the farthest anchor
_ROBUST_STEPS = 12
_CAUCHY_C = 2.385  # 95% efficiency of the Cauchy estimator under Gaussian noise
_SPACES = ("disparity", "depth")


def _weighted_fit(x: torch.Tensor, y: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted least squares ``y ~ a x + b`` per row of ``(B, N)`` tensors; zero-weight entries are ignored."""
    sw = w.sum(1).clamp_min(torch.finfo(x.dtype).tiny)
    mx = (w * x).sum(1) / sw
    my = (w * y).sum(1) / sw
    dx = x - mx[:, None]
    dy = y - my[:, None]
    var = (w * dx * dx).sum(1)
    cov = (w * dx * dy).sum(1)
    # A sample whose anchors all see the same relative value has no defined scale: fit a constant.
    degenerate = var <= torch.finfo(x.dtype).eps * (w * x * x).sum(1).clamp_min(torch.finfo(x.dtype).tiny)
    a = torch.where(degenerate, torch.zeros_like(var), cov / torch.where(degenerate, torch.ones_like(var), var))
    return a, my - a * mx


def _moment_fit(moments: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_weighted_fit` from the columns ``[1, x, y, x^2, x y]`` ``(B, N, 5)`` of centred ``x, y``.

    One matrix product gives the five weighted sums, so a reweighting step costs a handful of operations; ``x`` and
    ``y`` are centred beforehand so that the sums do not cancel.
    """
    tiny = torch.finfo(moments.dtype).tiny
    s = torch.bmm(w.unsqueeze(1), moments).squeeze(1)  # (B, 5)
    s0 = s[:, 0].clamp_min(tiny)
    # s0 * [sum w x^2, sum w x y] - sum w x * [sum w x, sum w y] = s0^2 * [var, cov]
    var_cov = torch.addcmul(s0[:, None] * s[:, 3:5], s[:, 1:2], s[:, 1:3], value=-1.0)
    var, cov = var_cov.unbind(1)
    # a constant x has xc = 0 exactly, so var = cov = 0 and a = 0 (the final fit treats near-constant x exactly)
    a = cov / var.clamp_min(tiny)
    return a, torch.addcmul(s[:, 2], a, s[:, 1], value=-1.0) / s0


def _pack_anchors(
    rel: torch.Tensor, s: torch.Tensor, valid: torch.Tensor, n: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gather the anchors of every row of ``(B, HW)`` into ``(B, n)`` arrays; the padding has ``valid = False``."""
    b = rel.shape[0]
    pos = valid.cumsum(1) - 1
    pos = torch.where(valid, pos, torch.full_like(pos, n))  # non-anchors go to a spill column, dropped below
    x = rel.new_zeros(b, n + 1).scatter_(1, pos, rel)[:, :n]
    y = rel.new_ones(b, n + 1).scatter_(1, pos, torch.where(valid, s, torch.ones_like(s)))[:, :n]
    counts = valid.sum(1, keepdim=True)
    packed_valid = torch.arange(n, device=rel.device).view(1, -1) < counts
    return x, torch.where(packed_valid, y, torch.ones_like(y)), packed_valid


def _farthest(s: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    return torch.where(anchors, s, torch.zeros_like(s)).flatten(1).amax(1)


def _robust_scale(res: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """1.4826 * median absolute residual over the valid entries of every row (a robust standard deviation)."""
    return 1.4826 * torch.where(valid, res.abs(), float("nan")).nanmedian(dim=1).values


def align_scale_shift(
    relative: torch.Tensor,
    sparse: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    space: str = "disparity",
    robust: bool = True,
    d_max: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    r"""Fit a per-sample scale and shift of a relative monocular map to the sparse anchors, and apply it.

    In ``space="disparity"`` (Depth Anything, MiDaS: affine-invariant inverse depth) it fits
    :math:`a\,r + b \approx 1 / s` on the anchors and returns the metric depth :math:`1 / (a\,r + b)`; in
    ``space="depth"`` it fits :math:`a\,r + b \approx s` and returns :math:`a\,r + b`. Only the anchors enter the fit,
    never ground truth. With ``robust=True`` the fit is iteratively reweighted with Cauchy weights on residuals
    normalised by their median absolute deviation, starting from an L1 fit, so that outliers such as LiDAR returns
    bleeding through at depth edges lose their pull.

    The returned depth lies in ``[MIN_DEPTH, d_max]``; without ``d_max`` the upper bound is ten times the farthest
    anchor of the sample (a disparity at or below zero, "beyond infinity", maps to that bound).

    Args:
        relative: ``(B, 1, H, W)`` relative map; must be finite.
        sparse: ``(B, 1, H, W)`` sparse metric depth, 0 / negative / non-finite = missing.
        mask: optional ``(B, 1, H, W)`` bool anchor mask used instead of ``sparse > 0``.
        space: ``"disparity"`` or ``"depth"``, the space in which ``relative`` is affine to the truth.
        robust: down-weight outliers.
        d_max: optional largest depth in metres.

    Returns:
        ``(metric, scale, shift)``: the aligned map ``(B, 1, H, W)`` in metres and the per-sample ``(B,)`` scale and
        shift in the chosen space. Differentiable with respect to ``relative`` and the anchor values (the robust
        weights are treated as constants).

    Raises:
        ValueError: on bad shapes or devices, a non-finite ``relative``, an unknown ``space``, a non-positive
            ``d_max``, or a sample with fewer than 2 usable anchors (the error names the sample).

    Shape:
        - relative, sparse, mask: :math:`(B, 1, H, W)`
        - metric: :math:`(B, 1, H, W)`; scale, shift: :math:`(B,)`

    Examples:
        >>> depth = torch.linspace(2.0, 10.0, 64).view(1, 1, 8, 8)
        >>> relative = 3.0 / depth + 0.5  # an affine copy of the disparity
        >>> sparse = torch.zeros_like(depth)
        >>> sparse[..., ::3, ::3] = depth[..., ::3, ::3]
        >>> metric, scale, shift = align_scale_shift(relative, sparse)
        >>> torch.allclose(metric, depth, rtol=1e-4), round(scale.item(), 4), round(shift.item(), 4)
        (True, 0.3333, -0.1667)

    """
    check_depth_map(relative, "relative", min_size=1)
    check_depth_map(sparse, "sparse", min_size=1)
    check_same_shape_device(relative, sparse, "relative", "sparse")
    if mask is not None:
        check_mask(mask, sparse, "sparse")
    if space not in _SPACES:
        raise ValueError(f"space must be one of {_SPACES}, got {space!r}.")
    check_positive(d_max, "d_max")
    check_finite(relative, "relative")
    out_dtype, work = compute_dtype(relative, sparse)
    rel = relative.to(work)
    s = sparse.to(work)
    anchors = anchor_mask(s, mask)
    if space == "disparity":
        bad_anchor = anchors & (s <= 0)
        if bool(bad_anchor.any()):
            raise ValueError(
                f"sparse must be positive at the anchors in space='disparity', but {int(bad_anchor.sum())} are not."
            )
    b = rel.shape[0]
    counts = anchors.flatten(1).sum(1)
    few = (counts < 2).nonzero().flatten().tolist()
    if few:
        raise ValueError(
            f"align_scale_shift needs at least 2 anchors per sample; sample(s) {few} have "
            f"{[int(counts[i]) for i in few]}."
        )
    x, y, valid = _pack_anchors(rel.flatten(1), s.flatten(1), anchors.flatten(1), int(counts.max()))
    if space == "disparity":
        y = 1.0 / y
    w0 = valid.to(work)
    if robust:
        with torch.no_grad():
            y_size = y.abs().amax(1, keepdim=True)
            floor = (1e-6 * y_size).clamp_min(torch.finfo(work).tiny)  # of |residual|, in the L1 start
            sigma_floor = (1e-9 * y_size).clamp_min(torch.finfo(work).tiny)  # of the Cauchy scale
            n_valid = w0.sum(1, keepdim=True)
            xc = (x - (w0 * x).sum(1, keepdim=True) / n_valid) * w0
            yc = (y - (w0 * y).sum(1, keepdim=True) / n_valid) * w0
            moments = torch.stack([w0, xc, yc, xc * xc, xc * yc], 2)
            w = w0
            for step in range(_ROBUST_STEPS):
                a, c = _moment_fit(moments, w)
                res = yc - torch.addcmul(c[:, None], a[:, None], xc)
                if step < _ROBUST_STEPS // 3:  # L1 start: robust, no scale estimate needed
                    w = w0 / res.abs().clamp_min_(floor)
                else:
                    cauchy = _robust_scale(res, valid)[:, None].mul_(_CAUCHY_C).clamp_min_(_CAUCHY_C * sigma_floor)
                    w = w0 / res.div_(cauchy).square_().add_(1.0)
        scale, shift = _weighted_fit(x, y, w)
    else:
        scale, shift = _weighted_fit(x, y, w0)
    far = _farthest(s, anchors) * _FAR_FACTOR if d_max is None else torch.full((b,), float(d_max))
    far = far.to(device=rel.device, dtype=work).view(b, 1, 1, 1)
    fitted = scale.view(b, 1, 1, 1) * rel + shift.view(b, 1, 1, 1)
    if space == "disparity":
        metric = 1.0 / torch.maximum(fitted, 1.0 / far)
    else:
        metric = torch.minimum(fitted, far)
    metric = metric.clamp_min(MIN_DEPTH)
    return metric.to(out_dtype), scale.to(out_dtype), shift.to(out_dtype)
