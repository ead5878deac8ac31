"""The Poisson pseudo-depth prior: follow a guide's gradients, with sparse depth as hard constraints."""

from __future__ import annotations

import warnings
from typing import NamedTuple

import torch

from oasis_modules._checks import (
    check_depth_map,
    check_finite,
    check_mask,
    check_same_shape_device,
    compute_dtype,
    not_finite_error,
    number_above,
)
from oasis_modules._multigrid import MultigridHierarchy
from oasis_modules._pcg import pcg_solve

__all__ = ["DEFAULT_MAX_ITER", "DEFAULT_SYNC_FREE_ITER", "MAX_ITER_BOUND", "MIN_DEPTH", "PoissonInfo", "poisson_prior"]

MIN_DEPTH = 1e-3
"""Smallest depth in metres: sparse values at or below it are missing (:func:`anchor_mask`), and
:func:`~oasis_modules.align_scale_shift` returns nothing nearer."""

DEFAULT_MAX_ITER = 500
"""Default iteration cap of :func:`poisson_prior`; the multigrid-preconditioned solver needs 10-30 iterations."""

DEFAULT_SYNC_FREE_ITER = 20
"""Default iteration count of :func:`poisson_prior` with ``sync_free=True``, which always runs all of them."""

MAX_ITER_BOUND = 100_000
"""Largest ``max_iter`` :func:`poisson_prior` accepts: 200 times :data:`DEFAULT_MAX_ITER`, thousands of times the
10-30 iterations the multigrid-preconditioned solver needs (even unpreconditioned CG on a 2048x2048 image converges
in a few thousand). A larger cap is a mistake (``10**30``), and with ``sync_free=True``, which runs every iteration,
a hang."""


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


def _neighbour_sum(x: torch.Tensor) -> torch.Tensor:
    """Sum of the 4 neighbours of every pixel of ``(B, 1, H, W)``, with zeros outside the image."""
    p = torch.nn.functional.pad(x, (1, 1, 1, 1))
    return p[..., :-2, 1:-1] + p[..., 2:, 1:-1] + p[..., 1:-1, :-2] + p[..., 1:-1, 2:]


def _border_mask(h: int, w: int, device: torch.device) -> torch.Tensor:
    border = torch.ones(h, w, dtype=torch.bool, device=device)
    border[1:-1, 1:-1] = False
    return border


def _check_every(device: torch.device) -> int:
    # On the CPU reading a flag costs nothing; elsewhere it stalls the queue, so look every few iterations.
    return 1 if device.type == "cpu" else 8


def _host_reads_allowed(device: torch.device) -> bool:
    """False while ``torch.compile`` traces or a CUDA graph is being captured: no value may be read on the host."""
    if torch.compiler.is_compiling():
        return False
    return not (device.type == "cuda" and torch.cuda.is_current_stream_capturing())


def _host_checks(guide: torch.Tensor, sparse: torch.Tensor, mask: torch.Tensor | None) -> None:
    """The value checks of the sync-free path, all in one host read: a finite guide, finite ``sparse`` under ``mask``.

    Raises the errors of :func:`~oasis_modules._checks.check_finite` and :func:`anchor_mask`, in that order.
    """
    counts = [(~torch.isfinite(guide)).sum()]
    if mask is not None:
        counts.append((mask & ~torch.isfinite(sparse)).sum())
    counts = torch.stack(counts)
    if not bool(counts.any()):  # the one host read; the counts are read only to word an error
        return
    bad_guide, *bad_mask = counts.tolist()
    raise not_finite_error("guide", bad_guide) if bad_guide else _masked_not_finite(bad_mask[0])


class _MaskedPoissonSolve(torch.autograd.Function):
    """``x = A_UU^{-1} rhs_U`` (zero off ``U``) by multigrid PCG; self-adjoint, so backward is the same solve."""

    @staticmethod
    def forward(rhs, hierarchy, tol, max_iter, check_every, sync_free):  # type: ignore[override]
        res = pcg_solve(hierarchy, rhs[:, 0], tol, max_iter, check_every, sync_free)
        return res.x.unsqueeze(1).contiguous(), res.iterations, res.residual, res.converged

    @staticmethod
    def setup_context(ctx, inputs, output):  # type: ignore[override]
        _, hierarchy, tol, max_iter, check_every, sync_free = inputs
        ctx.hierarchy, ctx.tol, ctx.max_iter, ctx.check_every = hierarchy, tol, max_iter, check_every
        ctx.sync_free = sync_free
        ctx.mark_non_differentiable(output[1], output[2], output[3])

    @staticmethod
    def backward(ctx, grad_x, *_):  # type: ignore[override]
        if grad_x is None:
            return None, None, None, None, None, None
        # The adjoint of x = U A^{-1} U rhs is the same map: A is symmetric.
        grad, _, _, converged = _MaskedPoissonSolve.apply(
            grad_x, ctx.hierarchy, ctx.tol, ctx.max_iter, ctx.check_every, ctx.sync_free
        )
        if not ctx.sync_free and not bool(converged.all()):  # sync-free: no host read, so no warning
            warnings.warn(
                f"poisson_prior backward: the adjoint solve did not reach tol={ctx.tol} in max_iter={ctx.max_iter} "
                "iterations for some samples; the gradient is approximate.",
                RuntimeWarning,
                stacklevel=2,
            )
        return grad, None, None, None, None, None


def _solve(rhs, unknown, work, tol, max_iter, check_every):
    """The default path's hierarchy and solve, with host reads (the stopping test, Cholesky's error check)."""
    hierarchy = MultigridHierarchy(unknown[:, 0], work)
    return _MaskedPoissonSolve.apply(rhs, hierarchy, tol, max_iter, check_every, False)


# What torch.compile calls instead: its host reads cannot be traced, so it runs eagerly behind a clean boundary.
_solve_untraced = torch.compiler.disable(_solve)


def _check_solver_options(tol: float, max_iter: int | None, sync_free: bool = False) -> int:
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not 0 < tol < 1:
        raise ValueError(f"tol must be a number in (0, 1), got {tol!r}.")
    if max_iter is None:
        return DEFAULT_SYNC_FREE_ITER if sync_free else DEFAULT_MAX_ITER
    if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
        raise ValueError(f"max_iter must be a positive integer or None, got {max_iter!r}.")
    if max_iter > MAX_ITER_BOUND:
        raise ValueError(
            f"max_iter must be at most MAX_ITER_BOUND={MAX_ITER_BOUND} (the solver needs 10-30 iterations; "
            f"sync_free=True runs all of them), got {max_iter!r}."
        )
    return max_iter


def _check_d_max(d_max: object) -> float | None:
    """``d_max`` as a float, or ``None``: a finite number above :data:`MIN_DEPTH`, else a ``ValueError`` naming it.

    A NaN, an inf or a bound at or below 1 mm would leave no value that can be an anchor (or every value), silently.
    """
    return number_above(d_max, "d_max", MIN_DEPTH)


def anchor_mask(sparse: torch.Tensor, mask: torch.Tensor | None = None, d_max: float | None = None) -> torch.Tensor:
    """The anchors of a sparse depth map: the finite values in ``(MIN_DEPTH, d_max]``, within ``mask`` if given.

    The one rule of the package for what a measurement is: 0, negative, NaN and infinite values are missing, and so
    are values at or below :data:`MIN_DEPTH` (1 mm) and, when ``d_max`` is given, above ``d_max`` (a 500 m return
    with ``d_max=80`` is out of the model's range, not a constraint). ``mask`` selects among the values the rule
    accepts; it cannot make a missing value an anchor.

    Args:
        sparse: ``(B, 1, H, W)`` sparse metric depth, 0 (or negative, NaN, inf) = missing.
        mask: optional ``(B, 1, H, W)`` bool mask of the pixels that may be anchors.
        d_max: optional largest depth in metres, a finite number above :data:`MIN_DEPTH`.

    Returns:
        ``(B, 1, H, W)`` bool.

    Raises:
        ValueError: if ``mask`` marks a pixel whose value is not finite, or ``d_max`` is not ``None`` or a finite
            number above :data:`MIN_DEPTH`.

    Examples:
        >>> s = torch.tensor([0.0, 0.0005, 5.0, 500.0, float("nan"), -2.0]).view(1, 1, 1, 6)
        >>> anchor_mask(s, d_max=80.0).flatten().tolist()
        [False, False, True, False, False, False]

    """
    d_max = _check_d_max(d_max)
    if mask is not None:
        bad = mask & ~torch.isfinite(sparse)
        if bool(bad.any()):
            raise _masked_not_finite(int(bad.sum()))
    return _anchors(sparse, mask, d_max)


def _anchors(sparse: torch.Tensor, mask: torch.Tensor | None, d_max: float | None = None) -> torch.Tensor:
    """:func:`anchor_mask` without the value check (no host read)."""
    ok = (sparse > MIN_DEPTH) & torch.isfinite(sparse)
    if d_max is not None:
        ok = ok & (sparse <= d_max)
    return ok if mask is None else mask & ok


def _masked_not_finite(count: int) -> ValueError:
    return ValueError(f"sparse must be finite where mask is True, but {count} masked value(s) are not.")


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
    iters = _check_solver_options(tol, max_iter, sync_free)
    d_max = _check_d_max(d_max)
    if not sync_free:
        check_finite(guide, "guide")
    elif _host_reads_allowed(guide.device):
        _host_checks(guide, sparse, mask)
    work = compute_dtype(guide, sparse)  # computed and returned in it
    g = guide.to(work)
    s = sparse.to(work)
    if sync_free:
        anchors = _anchors(s, mask, d_max)  # checked by _host_checks, where a host read is allowed
    else:
        anchors = anchor_mask(s, mask, d_max)
    b = g.shape[0]
    zero = torch.zeros((), dtype=work, device=g.device)
    s_clean = torch.where(anchors, s, zero)
    # the equation is linear: solve it at unit scale so that no norm overflows (a guide of 1e20, say)
    # (a power of two: scaling by it is exact, so the result does not change by a rounding error)
    largest = torch.maximum(g.detach().abs().amax((1, 2, 3)), s_clean.detach().abs().amax((1, 2, 3)))
    _, exponent = torch.frexp(largest)
    unit = torch.ldexp(torch.ones_like(largest), exponent - 1).view(b, 1, 1, 1)
    if sync_free:
        out = _sync_free_solve(g / unit, s_clean / unit, anchors, zero, tol, iters, work, return_info)
        if return_info:
            return _in_range((out[0] * unit).to(work), d_max), out[1]
        return _in_range((out * unit).to(work), d_max)
    if not bool(anchors.any()):
        out = _in_range(g.clone().to(work), d_max)
        info = PoissonInfo(
            torch.zeros(b, dtype=torch.int64, device=g.device),
            torch.zeros(b, dtype=work, device=g.device),
            torch.ones(b, dtype=torch.bool, device=g.device),
        )
        return (out, info) if return_info else out
    unknown, rhs = _system(g / unit, s_clean / unit, anchors, zero)
    solve = _solve_untraced if torch.compiler.is_compiling() else _solve
    x, iterations, residual, converged = solve(rhs, unknown, work, tol, iters, _check_every(g.device))
    out = _in_range(torch.where(anchors, s_clean, g + x * unit).to(work), d_max)
    if not torch.compiler.is_compiling() and not bool(converged.all()):
        failed = (~converged).nonzero().flatten().tolist()
        warnings.warn(
            f"poisson_prior: sample(s) {failed} did not reach tol={tol:g} in max_iter={iters} iterations (relative "
            f"residual {[float(residual[i]) for i in failed]}); the prior is approximate there.",
            RuntimeWarning,
            stacklevel=2,
        )
    if return_info:
        return out, PoissonInfo(iterations, residual, converged)
    return out


def _in_range(out: torch.Tensor, d_max: float | None) -> torch.Tensor:
    """The prior within ``[0, d_max]`` when ``d_max`` is given (every anchor already is)."""
    return out if d_max is None else out.clamp(0.0, d_max)


def _system(g: torch.Tensor, s_clean: torch.Tensor, anchors: torch.Tensor, zero: torch.Tensor):
    """The unknown pixels ``U`` and the right-hand side ``b`` of the correction ``x = P - g`` (zero off ``U``)."""
    unknown = ~(anchors | _border_mask(g.shape[-2], g.shape[-1], g.device))
    delta = torch.where(anchors, s_clean - g, zero)
    return unknown, torch.where(unknown, _neighbour_sum(delta), zero)


def _sync_free_solve(
    g: torch.Tensor,
    s_clean: torch.Tensor,
    anchors: torch.Tensor,
    zero: torch.Tensor,
    tol: float,
    iters: int,
    work: torch.dtype,
    return_info: bool,
) -> torch.Tensor | tuple[torch.Tensor, PoissonInfo]:
    """The solve of ``poisson_prior(..., sync_free=True)``: no host read, every branch decided by shapes alone."""
    unknown, rhs = _system(g, s_clean, anchors, zero)
    hierarchy = MultigridHierarchy(unknown[:, 0], g.dtype, sync_free=True)
    x, iterations, residual, converged = _MaskedPoissonSolve.apply(rhs, hierarchy, tol, iters, 1, True)
    out = torch.where(anchors, s_clean, g + x)
    # the no-anchor shortcut on the device: such a sample has b = 0, x = 0, and returns the guide exactly
    has_anchors = anchors.flatten(1).any(1)
    out = torch.where(has_anchors.view(-1, 1, 1, 1), out, g)
    out = out.to(work)
    if return_info:
        converged = converged & torch.isfinite(out).flatten(1).all(1)
        return out, PoissonInfo(iterations, residual, converged)
    return out
