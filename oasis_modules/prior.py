"""``PoissonPrior``: the training-free pseudo-depth prior of OASIS-DC as an ``nn.Module``."""

from __future__ import annotations

import torch
from torch import nn

from oasis_modules._checks import check_positive
from oasis_modules.alignment import _SPACES, align_scale_shift
from oasis_modules.anchors import TrustedAnchors
from oasis_modules.poisson import DEFAULT_MAX_ITER, DEFAULT_SYNC_FREE_ITER, _check_solver_options, poisson_prior

__all__ = ["PoissonPrior"]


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
            addition: the paper keeps every point). ``None`` (default, as the paper): every valid point is an anchor.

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
    ) -> None:
        super().__init__()
        if anchor_filter is not None and not isinstance(anchor_filter, TrustedAnchors):
            raise TypeError(f"anchor_filter must be a TrustedAnchors or None, got {type(anchor_filter).__name__}.")
        if space not in _SPACES:
            raise ValueError(f"space must be one of {_SPACES}, got {space!r}.")
        check_positive(d_max, "d_max")
        _check_solver_options(tol, max_iter, sync_free)
        self.space = space
        self.robust = bool(robust)
        self.d_max = None if d_max is None else float(d_max)
        self.tol = float(tol)
        self.max_iter = max_iter
        self.sync_free = bool(sync_free)
        self.anchor_filter = anchor_filter

    def forward(
        self,
        relative: torch.Tensor,
        sparse: torch.Tensor,
        mask: torch.Tensor | None = None,
        return_aligned: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Return the prior ``P`` (and, with ``return_aligned=True``, the aligned monocular map ``E``)."""
        if self.anchor_filter is not None:
            trusted = self.anchor_filter(sparse)
            mask = trusted if mask is None else mask & trusted
        aligned, _, _ = align_scale_shift(
            relative, sparse, mask, space=self.space, robust=self.robust, d_max=self.d_max, sync_free=self.sync_free
        )
        prior = poisson_prior(
            aligned, sparse, mask, tol=self.tol, max_iter=self.max_iter, sync_free=self.sync_free, d_max=self.d_max
        )
        if self.d_max is not None:  # the solution can overshoot the anchors' range near a strong guide edge
            prior = prior.clamp(0.0, self.d_max)
        return (prior, aligned) if return_aligned else prior

    def extra_repr(self) -> str:
        default = DEFAULT_SYNC_FREE_ITER if self.sync_free else DEFAULT_MAX_ITER
        max_iter = self.max_iter if self.max_iter is not None else f"None ({default})"
        return (
            f"space={self.space!r}, robust={self.robust}, d_max={self.d_max}, tol={self.tol:g}, max_iter={max_iter}, "
            f"sync_free={self.sync_free}" + (f", anchor_filter={self.anchor_filter!r}" if self.anchor_filter else "")
        )

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}({self.extra_repr()})"
