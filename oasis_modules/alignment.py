"""Per-sample scale-and-shift alignment of a relative monocular map to sparse metric depth."""

from __future__ import annotations

from collections.abc import Callable

import torch

from oasis_modules import _policy
from oasis_modules._align import align, host_checks
from oasis_modules._anchor_rule import MIN_DEPTH, anchor_mask, check_d_max, valid_anchors
from oasis_modules._checks import (
    check_depth_map,
    check_finite,
    check_mask,
    check_same_shape_device,
    check_space,
    compute_dtype,
)

__all__ = ["MIN_DEPTH", "align_scale_shift"]


def align_scale_shift(
    relative: torch.Tensor,
    sparse: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    space: str = "disparity",
    robust: bool = True,
    d_max: float | None = None,
    sync_free: bool = False,
    anchor_filter: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    r"""Fit a per-sample scale and shift of a relative monocular map to the sparse anchors, and apply it.

    In ``space="disparity"`` (Depth Anything, MiDaS: affine-invariant inverse depth) it fits
    :math:`a\,r + b \approx 1 / s` on the anchors and returns the metric depth :math:`1 / (a\,r + b)`; in
    ``space="depth"`` it fits :math:`a\,r + b \approx s` and returns :math:`a\,r + b`. Only the anchors enter the fit,
    never ground truth. With ``robust=True`` the fit is iteratively reweighted with Cauchy weights on residuals
    normalised by their median absolute deviation, starting from an L1 fit, so that outliers such as LiDAR returns
    bleeding through at depth edges lose their pull. Twelve reweighting steps: four L1 steps with weights
    :math:`1 / \max(|r_i|, 0.1\,\sigma)` (a Huber start: bounded by :math:`10 / \sigma`), then eight Cauchy steps with
    weights :math:`1 / (1 + (r_i / 2.385\,\sigma)^2)`, where :math:`\sigma` is 1.4826 times a smoothed median of
    :math:`|r_i|`: the root of :math:`\frac{1}{N} \sum_i \mathrm{sigmoid}((t - |r_i|) / h) = \frac{1}{2}`, two
    Newton steps from the exact median, with :math:`h` 3 % of the previous step's median. Both bound the derivatives
    of the weights, so the fit is a smooth function of its inputs but for the kinks of a few floors and clamps, whose
    effect is negligible (``docs/results/alignment.md`` has the measurements).

    The returned depth lies in ``[MIN_DEPTH, d_max]``; without ``d_max`` the upper bound is ten times the farthest
    anchor of the sample (a disparity at or below zero, "beyond infinity", maps to that bound).

    Args:
        relative: ``(B, 1, H, W)`` relative map; must be finite.
        sparse: ``(B, 1, H, W)`` sparse metric depth, 0 / negative / non-finite = missing.
        mask: optional ``(B, 1, H, W)`` bool mask of the pixels that may be anchors: it selects among the values
            :func:`~oasis_modules.anchor_mask` accepts (finite, in ``(MIN_DEPTH, d_max]``), never adds one.
        space: ``"disparity"`` or ``"depth"``, the space in which ``relative`` is affine to the truth.
        robust: down-weight outliers.
        d_max: optional largest depth in metres, a finite number above :data:`~oasis_modules.MIN_DEPTH`.
        sync_free: read nothing on the host, for ``torch.compile(fullgraph=True)`` and CUDA graphs. The anchors are
            not packed into an array of the largest anchor count (that count is a host read): the fit runs over
            every pixel with zero weight off the anchors, the same arithmetic but for the order of the sums (the
            result equals the default path's to float rounding), at a cost that grows with ``H W`` instead of the
            anchor count. The value checks (a finite ``relative``, ``sparse`` finite under ``mask``, positive
            anchors in disparity space, 2 anchors per sample) run first in one host read, except while
            ``torch.compile`` traces or a CUDA graph is captured: there a sample with fewer than 2 anchors comes
            out NaN (and so does the prior built on it, which reports ``converged=False``), as does a non-finite
            ``relative``.
        anchor_filter: optional ``sparse -> (B, 1, H, W) bool`` (a :class:`~oasis_modules.TrustedAnchors`): only the
            anchors it marks enter the fit (and ``mask``'s, when both are given). ``None``: every valid point.

    Returns:
        ``(metric, scale, shift)``: the aligned map ``(B, 1, H, W)`` in metres and the per-sample ``(B,)`` scale and
        shift in the chosen space. Differentiable with respect to ``relative`` and the anchor values, with the exact
        gradient of the returned values: with ``robust=True`` autograd differentiates through all the reweighting
        steps (unrolled on the packed anchors; when no input requires grad no graph is recorded). The floors of the
        L1 weights, of the Cauchy scale and the clamps of the Newton steps are piecewise differentiable; at their
        kinks autograd takes the derivative of one side. This gradient is well-behaved also on a KITTI frame (23,548
        anchors, 1 % noise, 5 % outliers): within 0.4 % of the gradient of the robust fit run to convergence, equal
        to central finite differences to 6e-5 (relative) at a step of 1e-4 and to 6e-8 at 1e-6, and the same in
        float32 as in float64 to 5e-5. Without the floor of the L1 weights it would be 1400 times too large, its
        finite differences never settling; with the exact median most of it would go to the one anchor the median
        selects (``docs/results/alignment.md``).

    Raises:
        ValueError: on bad shapes or devices, a non-finite ``relative``, an unknown ``space``, a ``d_max`` that
            is not ``None`` or a finite number above ``MIN_DEPTH``, or a sample with fewer than 2 usable anchors
            (the error names the sample).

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
    check_space(space)
    d_max = check_d_max(d_max)
    if anchor_filter is not None:
        trusted = anchor_filter(sparse)
        mask = trusted if mask is None else mask & trusted
    if not sync_free:
        check_finite(relative, "relative")
    elif _policy.host_reads_allowed(relative.device):
        host_checks(relative, sparse, mask, d_max)
    s = sparse.to(compute_dtype(relative, sparse))
    if sync_free:
        anchors = valid_anchors(s, mask, d_max)  # checked by host_checks, where a host read is allowed
    else:
        anchors = anchor_mask(s, mask, d_max)
    return align(relative, s, anchors, mask, space=space, robust=robust, d_max=d_max, sync_free=sync_free)
