"""The Poisson prior's computation: the masked system, its self-adjoint solve, and the two paths that run it.

:func:`solve_prior` is what :func:`~oasis_modules.poisson_prior` runs once its inputs are checked, and what the
model runs on the inputs it checked itself: it trusts its caller (shapes, devices, finite values, the anchors).
"""

from __future__ import annotations

import warnings

import torch

from oasis_modules import _policy
from oasis_modules._anchor_rule import masked_not_finite
from oasis_modules._checks import compute_dtype, not_finite_error
from oasis_modules._multigrid import MultigridHierarchy
from oasis_modules._pcg import pcg_solve

DEFAULT_MAX_ITER = 500
"""Default iteration cap of :func:`~oasis_modules.poisson_prior`; the multigrid-preconditioned solver needs 10-30
iterations."""

DEFAULT_SYNC_FREE_ITER = 20
"""Default iteration count of :func:`~oasis_modules.poisson_prior` with ``sync_free=True``, which always runs all
of them."""

MAX_ITER_BOUND = 100_000
"""Largest ``max_iter`` :func:`~oasis_modules.poisson_prior` accepts: 200 times :data:`DEFAULT_MAX_ITER`, thousands
of times the 10-30 iterations the multigrid-preconditioned solver needs (even unpreconditioned CG on a 2048x2048
image converges in a few thousand). A larger cap is a mistake (``10**30``), and with ``sync_free=True``, which runs
every iteration, a hang."""


def neighbour_sum(x: torch.Tensor) -> torch.Tensor:
    """Sum of the 4 neighbours of every pixel of ``(B, 1, H, W)``, with zeros outside the image."""
    p = torch.nn.functional.pad(x, (1, 1, 1, 1))
    return p[..., :-2, 1:-1] + p[..., 2:, 1:-1] + p[..., 1:-1, :-2] + p[..., 1:-1, 2:]


def _border_mask(h: int, w: int, device: torch.device) -> torch.Tensor:
    border = torch.ones(h, w, dtype=torch.bool, device=device)
    border[1:-1, 1:-1] = False
    return border


def host_checks(guide: torch.Tensor, sparse: torch.Tensor, mask: torch.Tensor | None) -> None:
    """The value checks of the sync-free path, all in one host read: a finite guide, finite ``sparse`` under ``mask``.

    Raises the errors of :func:`~oasis_modules._checks.check_finite` and
    :func:`~oasis_modules.anchor_mask`, in that order.
    """
    counts = [(~torch.isfinite(guide)).sum()]
    if mask is not None:
        counts.append((mask & ~torch.isfinite(sparse)).sum())
    counts = torch.stack(counts)
    if not bool(counts.any()):  # the one host read; the counts are read only to word an error
        return
    bad_guide, *bad_mask = counts.tolist()
    raise not_finite_error("guide", bad_guide) if bad_guide else masked_not_finite(bad_mask[0])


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


def check_solver_options(tol: float, max_iter: int | None, sync_free: bool = False) -> int:
    """Check ``tol`` and ``max_iter``; return the iteration cap (``max_iter``, or its default for ``sync_free``)."""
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


def solve_prior(
    guide: torch.Tensor,
    sparse: torch.Tensor,
    anchors: torch.Tensor,
    *,
    tol: float,
    iters: int,
    sync_free: bool,
    d_max: float | None,
    return_info: bool = False,
) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None]:
    """The prior ``P`` and (``return_info``) its ``(iterations, residual, converged)`` from checked inputs.

    The arithmetic of :func:`~oasis_modules.poisson_prior` without its checks: ``tol``, ``iters`` (the resolved
    ``max_iter``) and ``d_max`` are checked, ``guide`` is finite, ``anchors`` is the anchor rule applied to
    ``sparse``. The default path warns when a sample misses ``tol``.
    """
    work = compute_dtype(guide, sparse)  # computed and returned in it
    g = guide.to(work)
    s = sparse.to(work)
    b = g.shape[0]
    zero = torch.zeros((), dtype=work, device=g.device)
    s_clean = torch.where(anchors, s, zero)
    # the equation is linear: solve it at unit scale so that no norm overflows (a guide of 1e20, say)
    # (a power of two: scaling by it is exact, so the result does not change by a rounding error)
    largest = torch.maximum(g.detach().abs().amax((1, 2, 3)), s_clean.detach().abs().amax((1, 2, 3)))
    _, exponent = torch.frexp(largest)
    unit = torch.ldexp(torch.ones_like(largest), exponent - 1).view(b, 1, 1, 1)
    if sync_free:
        out, info = _sync_free_solve(g / unit, s_clean / unit, anchors, zero, tol, iters, work, return_info)
        return _in_range((out * unit).to(work), d_max), info
    if not bool(anchors.any()):
        out = _in_range(g.clone().to(work), d_max)
        info = (
            torch.zeros(b, dtype=torch.int64, device=g.device),
            torch.zeros(b, dtype=work, device=g.device),
            torch.ones(b, dtype=torch.bool, device=g.device),
        )
        return out, info if return_info else None
    unknown, rhs = _system(g / unit, s_clean / unit, anchors, zero)
    solve = _solve_untraced if torch.compiler.is_compiling() else _solve
    x, iterations, residual, converged = solve(rhs, unknown, work, tol, iters, _policy.check_every(g.device))
    out = _in_range(torch.where(anchors, s_clean, g + x * unit).to(work), d_max)
    if not torch.compiler.is_compiling() and not bool(converged.all()):
        failed = (~converged).nonzero().flatten().tolist()
        warnings.warn(
            f"poisson_prior: sample(s) {failed} did not reach tol={tol:g} in max_iter={iters} iterations (relative "
            f"residual {[float(residual[i]) for i in failed]}); the prior is approximate there.",
            RuntimeWarning,
            stacklevel=3,
        )
    return out, (iterations, residual, converged) if return_info else None


def _in_range(out: torch.Tensor, d_max: float | None) -> torch.Tensor:
    """The prior within ``[0, d_max]`` when ``d_max`` is given (every anchor already is)."""
    return out if d_max is None else out.clamp(0.0, d_max)


def _system(g: torch.Tensor, s_clean: torch.Tensor, anchors: torch.Tensor, zero: torch.Tensor):
    """The unknown pixels ``U`` and the right-hand side ``b`` of the correction ``x = P - g`` (zero off ``U``)."""
    unknown = ~(anchors | _border_mask(g.shape[-2], g.shape[-1], g.device))
    delta = torch.where(anchors, s_clean - g, zero)
    return unknown, torch.where(unknown, neighbour_sum(delta), zero)


def _sync_free_solve(
    g: torch.Tensor,
    s_clean: torch.Tensor,
    anchors: torch.Tensor,
    zero: torch.Tensor,
    tol: float,
    iters: int,
    work: torch.dtype,
    return_info: bool,
) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None]:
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
        return out, (iterations, residual, converged)
    return out, None
