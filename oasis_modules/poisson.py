"""The Poisson pseudo-depth prior: follow a guide's gradients, with sparse depth as hard constraints."""

from __future__ import annotations

from typing import NamedTuple

import torch

from oasis_modules import _policy
from oasis_modules._anchor_rule import MIN_DEPTH, anchor_mask, check_d_max, valid_anchors
from oasis_modules._checks import check_depth_map, check_finite, check_mask, check_same_shape_device, compute_dtype
from oasis_modules._poisson_solve import (
    DEFAULT_MAX_ITER,
    DEFAULT_SYNC_FREE_ITER,
    MAX_ITER_BOUND,
    check_solver_options,
    host_checks,
    solve_prior,
)

__all__ = ["DEFAULT_MAX_ITER", "DEFAULT_SYNC_FREE_ITER", "MAX_ITER_BOUND", "MIN_DEPTH", "PoissonInfo", "poisson_prior"]


class PoissonInfo(NamedTuple):
    """Per-sample convergence report of :func:`poisson_prior`.

    Attributes:
        iterations: ``(B,)`` int64, conjugate-gradient iterations each sample took.
        residual: ``(B,)`` the true relative residual ``||b - A x|| / ||b||`` of the returned solution, recomputed
            after the iterations (0 for a sample with nothing to solve).
        converged: ``(B,)`` bool, whether the sample reached ``tol`` within ``max_iter`` iterations; never ``True``
            for a NaN residual, nor (``sync_free=True``) for a failed coarse factorisation or a non-finite output.

    """

    iterations: torch.Tensor
    residual: torch.Tensor
    converged: torch.Tensor


def poisson_prior(
    guide: torch.Tensor,
    sparse: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    tol: float = 1e-6,
    max_iter: int | None = None,
    return_info: bool = False,
    sync_free: bool = False,
    d_max: float | None = None,
) -> torch.Tensor | tuple[torch.Tensor, PoissonInfo]:
    r"""Solve the OASIS-DC Poisson equation: the guide's gradients everywhere, the sparse depth where measured.

    The result ``P`` is the unique solution of

    .. math::

        P_p = s_p \text{ at anchors}, \quad P_p = g_p \text{ on the image border (non-anchors)}, \quad
        (L P)_p = (L g)_p \text{ elsewhere},

    with :math:`L` the 5-point negative Laplacian :math:`(L x)_p = 4 x_p - \sum_{q \sim p} x_q`. This is the
    paper's :math:`A_{UU} x_U = (L E - L v_{known})_U`. It is solved exactly (to ``tol``) for the whole batch at once
    by matrix-free multigrid-preconditioned conjugate gradients started from the guide, each sample with its own mask
    and its own convergence. Gradients with respect to ``guide`` and the anchor values of ``sparse`` come from the
    adjoint solve, without keeping a graph through the iterations; double backward works too.

    Args:
        guide: ``(B, 1, H, W)`` the guide, usually the aligned monocular depth in metres; must be finite.
        sparse: ``(B, 1, H, W)`` sparse metric depth; a pixel is an anchor where it is finite and above
            :data:`MIN_DEPTH` (and at most ``d_max``, when given): :func:`anchor_mask`. Everything else is missing.
        mask: optional ``(B, 1, H, W)`` bool mask of the pixels that may be anchors: it selects among the values
            :func:`anchor_mask` accepts, never adds one; ``sparse`` must be finite where it is True.
        tol: relative residual :math:`\|b - A x\| / \|b\|` at which a sample stops, with ``b`` the right-hand side
            of the correction :math:`x = P - g` on the unknown pixels (the residual of the guide itself).
        max_iter: iteration cap; ``None`` means :data:`DEFAULT_MAX_ITER`, ample for images up to 2048x2048. With
            ``sync_free=True`` the fixed iteration count; ``None`` means :data:`DEFAULT_SYNC_FREE_ITER`. At most
            :data:`MAX_ITER_BOUND` (100000).
        return_info: also return a :class:`PoissonInfo`.
        sync_free: read nothing on the host during the solve, for ``torch.compile(fullgraph=True)`` and CUDA graphs:
            exactly ``max_iter`` iterations, each sample masked on the device once it has converged (it stops
            changing), no no-anchor shortcut (a sample without anchors returns the guide through a ``torch.where``),
            the coarsest multigrid level factorised without the error check (a failure is reported as
            ``converged=False``). The result equals the default path's to the solver tolerance. The value checks
            (a finite ``guide``; ``sparse`` finite where ``mask`` is True) still run before the solve, in one host
            read, except while ``torch.compile`` traces or a CUDA graph is captured, where they cannot: there
            non-finite values propagate and the sample reports ``converged=False``. The backward (the adjoint
            solve) is sync-free too; it does not warn when the adjoint solve misses ``tol``.
        d_max: optional largest depth in metres, a finite number above :data:`MIN_DEPTH`: sparse values above it
            are not anchors (:func:`anchor_mask`), and the output is clamped to ``[0, d_max]`` (as
            :class:`~oasis_modules.PoissonPrior`'s): the solution follows the guide, which may leave the range (a
            guide beyond ``d_max``, an overshoot near a strong guide edge). ``info`` describes the solve before the
            clamp; the clamp passes no gradient where it acts.

    The system is solved on the inputs divided by a per-sample scale (the largest magnitude of the guide and the
    anchors, rounded to a power of two: the equation is linear, so this changes nothing but the range of the
    intermediate norms), so any finite
    guide works, 1e20 included. The default path warns (``RuntimeWarning``, naming the samples) when a sample misses
    ``tol`` within ``max_iter`` iterations.

    Returns:
        ``P`` ``(B, 1, H, W)`` in the promoted dtype of ``guide`` and ``sparse``, at least float32 (the package's
        output-dtype policy), and
        with ``return_info=True`` the :class:`PoissonInfo` too.

    Raises:
        TypeError: if an input is not a floating tensor or ``mask`` is not bool.
        ValueError: on a wrong shape, ``H`` or ``W`` under 3, mismatched shapes or devices, a non-finite guide, or
            invalid ``tol`` / ``max_iter`` / ``d_max``.

    Shape:
        - guide: :math:`(B, 1, H, W)`
        - sparse: :math:`(B, 1, H, W)`
        - mask: :math:`(B, 1, H, W)`, optional
        - output: :math:`(B, 1, H, W)`

    Examples:
        >>> guide = torch.linspace(1.0, 2.0, 16).expand(1, 1, 16, 16).contiguous()
        >>> sparse = torch.zeros(1, 1, 16, 16)
        >>> sparse[0, 0, 8, 8] = 3.0
        >>> prior, info = poisson_prior(guide, sparse, return_info=True)
        >>> prior[0, 0, 8, 8].item(), prior[0, 0, 0, 5].item() == guide[0, 0, 0, 5].item()
        (3.0, True)
        >>> bool(info.converged.all())
        True

    """
    check_depth_map(guide, "guide")
    check_depth_map(sparse, "sparse")
    check_same_shape_device(guide, sparse, "guide", "sparse")
    if mask is not None:
        check_mask(mask, sparse, "sparse")
    iters = check_solver_options(tol, max_iter, sync_free)
    d_max = check_d_max(d_max)
    if not sync_free:
        check_finite(guide, "guide")
    elif _policy.host_reads_allowed(guide.device):
        host_checks(guide, sparse, mask)
    s = sparse.to(compute_dtype(guide, sparse))
    if sync_free:
        anchors = valid_anchors(s, mask, d_max)  # checked by host_checks, where a host read is allowed
    else:
        anchors = anchor_mask(s, mask, d_max)
    out, info = solve_prior(
        guide, s, anchors, tol=tol, iters=iters, sync_free=sync_free, d_max=d_max, return_info=return_info
    )
    return (out, PoissonInfo(*info)) if return_info else out
