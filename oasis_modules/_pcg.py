"""Multigrid-preconditioned conjugate gradients over a :class:`~oasis_modules._multigrid.MultigridHierarchy`.

The private solver loop of :func:`oasis_modules.poisson_prior` and :func:`oasis_modules.baselines.laplace_fill`:
batched, with a per-sample stopping rule, and host reads of the stopping flag only every ``check_every`` iterations
(reading a flag stalls a GPU's queue). With ``sync_free=True`` it reads nothing on the host: it runs exactly
``max_iter`` iterations, and a sample that has converged keeps its ``x``, ``r`` and ``p`` (masked on the device).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from oasis_modules._multigrid import MultigridHierarchy


@dataclass
class _PCGResult:
    x: torch.Tensor  # (B, H, W)
    iterations: torch.Tensor  # (B,) int64
    residual: torch.Tensor  # (B,) relative residual ||b - A x|| / ||b||, recomputed at the end
    converged: torch.Tensor  # (B,) bool: reached tol, with a finite true residual (and a coarse factor)


def _vecdot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.linalg.vecdot(a, b).unsqueeze(1)


def pcg_solve(
    hierarchy: MultigridHierarchy,
    rhs: torch.Tensor,
    tol: float,
    max_iter: int,
    check_every: int,
    sync_free: bool = False,
) -> _PCGResult:
    """Solve ``A x = rhs`` for every sample by multigrid-preconditioned conjugate gradients from ``x = 0``.

    Each sample stops updating once its recursive residual is below ``tol * ||rhs||``; the loop ends when all have
    stopped (checked on the host every ``check_every`` iterations) or after ``max_iter`` iterations. With
    ``sync_free`` there is no host check: exactly ``max_iter`` iterations, in which a sample that has stopped keeps
    ``x``, ``r`` and ``p`` as they are. A sample is reported converged only if it stopped below ``tol`` with a finite
    true residual (a NaN never counts as converged) and, where the hierarchy reports it, a successful coarse factor.
    """
    h = hierarchy
    b = h.to_flat(rhs).mul_(h.levels[0].act)
    x = torch.zeros_like(b)
    r = b.clone()
    b_norm2 = _vecdot(b, b)
    threshold = (tol * tol) * b_norm2
    active = _vecdot(r, r) > threshold
    iterations = torch.zeros(b.shape[0], dtype=torch.int64, device=b.device)
    z = h.vcycle(r)
    p = z.clone()
    rz = _vecdot(r, z)
    tiny = torch.finfo(b.dtype).tiny
    zero = torch.zeros((), dtype=b.dtype, device=b.device)
    for it in range(max_iter):
        if not sync_free and it % check_every == 0 and not bool(active.any()):
            break
        ap = h.apply(p)
        # a sample that has stopped takes steps of length 0: alpha = beta = 0 keeps x and r as they are
        alpha = torch.where(active, rz / _vecdot(p, ap).clamp_min_(tiny), zero)
        x.addcmul_(alpha, p)
        r.addcmul_(alpha, ap, value=-1.0)
        iterations += active.squeeze(1)
        active &= _vecdot(r, r) > threshold
        z = h.vcycle(r)
        rz_new = _vecdot(r, z)
        beta = torch.where(active, rz_new / rz.clamp_min_(tiny), zero)
        # a stopped sample: alpha = 0 keeps x and r; with sync_free its p is kept as well (the default path gives it
        # p = z, unused)
        p = torch.where(active, z.addcmul_(beta, p), p) if sync_free else z.addcmul_(beta, p)
        rz = rz_new
    true_r = b - h.apply(x)
    rel = (_vecdot(true_r, true_r) / b_norm2.clamp_min(tiny)).sqrt().squeeze(1)
    rel = torch.where(b_norm2.squeeze(1) == 0, torch.zeros_like(rel), rel)  # nothing to solve; a NaN stays NaN
    # stopped, and not by a NaN (a NaN residual is never "> threshold", so it stops a sample at once)
    converged = ~active.squeeze(1) & torch.isfinite(rel)
    if h.factor_ok is not None:
        converged = converged & h.factor_ok
    return _PCGResult(h.from_flat(x), iterations, rel, converged)
