"""``PoissonPrior``: the training-free pseudo-depth prior of OASIS-DC as an ``nn.Module``."""

from __future__ import annotations

import os
import sys
import warnings

import torch
from torch import nn

from oasis_modules import _align
from oasis_modules._anchor_rule import check_d_max, valid_anchors
from oasis_modules._checks import check_depth_map, check_space
from oasis_modules._poisson_solve import DEFAULT_MAX_ITER, DEFAULT_SYNC_FREE_ITER, check_solver_options, solve_prior
from oasis_modules.alignment import align_scale_shift
from oasis_modules.anchors import TrustedAnchors
from oasis_modules.poisson import poisson_prior

__all__ = ["PoissonPrior"]

_TORCH_MODULES = os.path.dirname(nn.Module.__call__.__code__.co_filename)  # torch/nn/modules: Module.__call__


def _caller_stacklevel() -> int:
    """The ``stacklevel`` of ``warnings.warn`` in the caller of this function that names the user's line.

    It skips the frames of this file and of ``torch.nn.modules`` (``Module.__call__`` and its helpers), so a warning
    of ``forward`` points at the line that called the module (``prior(relative, sparse)``), however it was called.
    """
    level, frame = 1, sys._getframe(1)
    while frame is not None and (
        frame.f_code.co_filename == __file__ or os.path.dirname(frame.f_code.co_filename) == _TORCH_MODULES
    ):
        frame, level = frame.f_back, level + 1
    return level


class PoissonPrior(nn.Module):
    r"""Align a relative monocular map to sparse depth, then solve the Poisson equation guided by it.

    ``forward`` runs :func:`~oasis_modules.align_scale_shift` (scale and shift fitted on the anchors) and then
    :func:`~oasis_modules.poisson_prior` with the aligned map as the guide. The module has no parameters and is
    differentiable with respect to both inputs; through the robust alignment the gradient is the exact one of the
    reweighting steps it runs, see :func:`~oasis_modules.align_scale_shift`.

    Args:
        space: ``"disparity"`` (Depth Anything, MiDaS) or ``"depth"``: where the relative map is affine to the truth.
        robust: down-weight outlying anchors in the alignment.
        d_max: optional largest depth in metres (80 for KITTI, 10 for NYUv2): sparse values above it are not anchors
            (:func:`~oasis_modules.anchor_mask`), and the aligned map and the prior lie in ``[0, d_max]``.
        tol: relative residual at which the solver stops.
        max_iter: solver iteration cap, ``None`` for the default (with ``sync_free``: the fixed iteration count,
            ``None`` for :data:`~oasis_modules.poisson.DEFAULT_SYNC_FREE_ITER`).
        sync_free: read nothing on the host in ``forward``, for ``torch.compile(fullgraph=True)`` and CUDA graphs:
            both stages run with ``sync_free=True`` (:func:`~oasis_modules.align_scale_shift`,
            :func:`~oasis_modules.poisson_prior`; what it changes is said there). The value checks run once
            before, in one host read each, except while ``torch.compile`` traces or a CUDA graph is captured.
        anchor_filter: an optional :class:`~oasis_modules.TrustedAnchors`: only the anchors it trusts enter the
            alignment and the Poisson constraints (LiDAR points seen through foreground edges are dropped, our
            addition: the paper keeps every point); ``forward``'s ``image`` reaches it for its image cue. ``None``
            (default, as the paper): every valid point is an anchor.
        few_anchors: a sample with fewer than 2 anchors (a random crop above the top LiDAR beam) cannot be aligned:
            ``"error"`` (default) raises for the batch, naming the sample (and ``few_anchors="batch"`` when other
            samples could lend their fit); ``"batch"`` aligns it with the median
            scale and shift of the other samples of the batch and warns (a ``RuntimeWarning`` naming it; an error
            still if no sample has 2 anchors). Its Poisson solve keeps whatever anchor it has. Not in the
            ``sync_free`` path, which has no host read to find such samples (there they come out NaN).

    Shape:
        - relative: :math:`(B, 1, H, W)`
        - sparse: :math:`(B, 1, H, W)`, metres, 0 = missing
        - mask: :math:`(B, 1, H, W)` bool, optional
        - output: :math:`(B, 1, H, W)`, or a pair of them with ``return_aligned=True``

    Examples:
        >>> depth = 2.0 + torch.rand(1, 1, 24, 32)
        >>> relative = 1.0 / depth  # a monocular disparity, up to scale and shift
        >>> sparse = torch.zeros_like(depth)
        >>> sparse[..., ::4, ::4] = depth[..., ::4, ::4]
        >>> prior, aligned = PoissonPrior(d_max=10.0)(relative, sparse, return_aligned=True)
        >>> prior.shape, torch.allclose(prior, depth, atol=1e-4)
        (torch.Size([1, 1, 24, 32]), True)

    """

    def __init__(
        self,
        space: str = "disparity",
        robust: bool = True,
        d_max: float | None = None,
        tol: float = 1e-6,
        max_iter: int | None = None,
        sync_free: bool = False,
        anchor_filter: TrustedAnchors | None = None,
        few_anchors: str = "error",
    ) -> None:
        super().__init__()
        if few_anchors not in ("error", "batch"):
            raise ValueError(f"few_anchors must be 'error' or 'batch', got {few_anchors!r}.")
        if anchor_filter is not None and not isinstance(anchor_filter, TrustedAnchors):
            raise TypeError(f"anchor_filter must be a TrustedAnchors or None, got {type(anchor_filter).__name__}.")
        check_space(space)
        d_max = check_d_max(d_max)
        check_solver_options(tol, max_iter, sync_free)
        self.space = space
        self.robust = bool(robust)
        self.d_max = d_max
        self.tol = float(tol)
        self.max_iter = max_iter
        self.sync_free = bool(sync_free)
        self.anchor_filter = anchor_filter
        self.few_anchors = few_anchors

    def forward(
        self,
        relative: torch.Tensor,
        sparse: torch.Tensor,
        mask: torch.Tensor | None = None,
        return_aligned: bool = False,
        image: torch.Tensor | None = None,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Return the prior ``P`` (and, with ``return_aligned=True``, the aligned monocular map ``E``).

        ``image`` (optional, ``(B, 3, H, W)`` in ``[0, 1]``) is read by the ``anchor_filter`` only (its image cue).
        """
        check_depth_map(relative, "relative")  # the solve needs 3x3 pixels: say so of the caller's map
        if self.anchor_filter is not None:
            trusted = self.anchor_filter(sparse, image=image)
            mask = trusted if mask is None else mask & trusted
        aligned = self._align(relative, sparse, mask)
        # with d_max, poisson_prior clamps to [0, d_max]: the solution can overshoot near a strong guide edge
        prior = poisson_prior(
            aligned, sparse, mask, tol=self.tol, max_iter=self.max_iter, sync_free=self.sync_free, d_max=self.d_max
        )
        return (prior, aligned) if return_aligned else prior

    def forward_unchecked(
        self, relative: torch.Tensor, sparse: torch.Tensor, anchors: torch.Tensor, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``forward(relative, sparse, mask, return_aligned=True)`` without the input checks: ``(P, E)``.

        For a caller that checked ``relative`` and ``sparse`` (shapes, devices, finite values; in the ``sync_free``
        mode also the anchor counts) and applied the anchor rule itself (:class:`~oasis_modules.OASISDC`):
        ``anchors`` is the ``(B, 1, H, W)`` bool mask of the anchors the prior uses (within ``mask`` and the
        ``anchor_filter``'s mask, when there are any); ``mask`` only words the error of a sample with fewer than 2
        anchors, which the default mode still raises.
        """
        aligned = self._align(relative, sparse, mask, anchors)
        iters = check_solver_options(self.tol, self.max_iter, self.sync_free)
        prior, _ = solve_prior(
            aligned, sparse, anchors, tol=self.tol, iters=iters, sync_free=self.sync_free, d_max=self.d_max
        )
        return prior, aligned

    def _fit(
        self, relative: torch.Tensor, sparse: torch.Tensor, mask: torch.Tensor | None, anchors: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The alignment: checked (:func:`~oasis_modules.align_scale_shift`) without ``anchors``, else trusted."""
        kwargs = {"space": self.space, "robust": self.robust, "d_max": self.d_max, "sync_free": self.sync_free}
        if anchors is None:
            return align_scale_shift(relative, sparse, mask, **kwargs)
        return _align.align(relative, sparse, anchors, mask, **kwargs)

    def _anchor_counts(
        self, sparse: torch.Tensor, mask: torch.Tensor | None, anchors: torch.Tensor | None
    ) -> torch.Tensor:
        if anchors is None:
            anchors = valid_anchors(sparse, mask, self.d_max)
        return anchors.flatten(1).sum(1)

    def _align(
        self,
        relative: torch.Tensor,
        sparse: torch.Tensor,
        mask: torch.Tensor | None,
        anchors: torch.Tensor | None = None,
    ) -> torch.Tensor:
        if self.few_anchors == "error" or self.sync_free:
            return self._align_all(relative, sparse, mask, anchors)
        counts = self._anchor_counts(sparse, mask, anchors)
        few = counts < 2
        if not bool(few.any()) or bool(few.all()):  # all fine, or nothing to borrow from: the usual path (or error)
            return self._align_all(relative, sparse, mask, anchors)
        good = ~few
        aligned_good, scale, shift = self._fit(
            relative[good],
            sparse[good],
            None if mask is None else mask[good],
            None if anchors is None else anchors[good],
        )
        a, b = scale.median(), shift.median()  # the other samples' fit, for the samples without one
        rel = relative[few].to(aligned_good.dtype)
        far = self.d_max if self.d_max is not None else float(_align.FAR_FACTOR * sparse[good].nan_to_num(0.0).amax())
        borrowed = _align.to_metric(a * rel + b, far, self.space)  # the alignment's own mapping and bounds
        warnings.warn(
            f"PoissonPrior: sample(s) {few.nonzero().flatten().tolist()} have fewer than 2 anchors "
            f"({counts[few].tolist()}): aligned with the median scale and shift of the other samples "
            "(few_anchors='batch').",
            RuntimeWarning,
            stacklevel=_caller_stacklevel(),
        )
        out = aligned_good.new_empty((relative.shape[0], *aligned_good.shape[1:]))
        out[good] = aligned_good
        out[few] = borrowed
        return out

    def _align_all(
        self, relative: torch.Tensor, sparse: torch.Tensor, mask: torch.Tensor | None, anchors: torch.Tensor | None
    ) -> torch.Tensor:
        """The alignment of the whole batch; a sample with < 2 anchors names the option ``few_anchors``."""
        try:
            return self._fit(relative, sparse, mask, anchors)[0]
        except ValueError as err:
            few = self._anchor_counts(sparse, mask, anchors) < 2
            if self.sync_free or not bool(few.any()):
                raise
            if bool(few.all()):  # no sample to borrow from: few_anchors="batch" would not help either
                if self.few_anchors == "error":
                    raise
                hint = "few_anchors='batch' borrows the other samples' scale and shift, but no sample has 2 anchors"
            else:
                hint = (
                    "PoissonPrior(few_anchors='batch') aligns such a sample with the median scale and shift of the "
                    "other samples of the batch instead (and warns)"
                )
            raise ValueError(f"PoissonPrior: {err} {hint}.") from err

    def extra_repr(self) -> str:
        default = DEFAULT_SYNC_FREE_ITER if self.sync_free else DEFAULT_MAX_ITER
        max_iter = self.max_iter if self.max_iter is not None else f"None ({default})"
        return (
            f"space={self.space!r}, robust={self.robust}, d_max={self.d_max}, tol={self.tol:g}, max_iter={max_iter}, "
            f"sync_free={self.sync_free}"
            + (f", anchor_filter={self.anchor_filter!r}" if self.anchor_filter else "")
            + (f", few_anchors={self.few_anchors!r}" if self.few_anchors != "error" else "")
        )

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}({self.extra_repr()})"
