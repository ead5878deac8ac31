"""Multigrid-preconditioned conjugate gradients over a :class:`~oasis_modules._multigrid.MultigridHierarchy`.

The private solver loop of :func:`oasis_modules.poisson_prior` and :func:`oasis_modules.baselines.laplace_fill`:
batched, with a per-sample stopping rule, and host reads of the stopping flag only every ``check_every`` iterations
(reading a flag stalls a GPU's queue).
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
    converged: torch.Tensor  # (B,) bool


def _vecdot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.linalg.vecdot(a, b).unsqueeze(1)


def pcg_solve(
    hierarchy: MultigridHierarchy,
    rhs: torch.Tensor,
    tol: float,
    max_iter: int,
    check_every: int,
) -> _PCGResult:
    """Solve ``A x = rhs`` for every sample by multigrid-preconditioned conjugate gradients from ``x = 0``.

    Each sample stops updating once its recursive residual is below ``tol * ||rhs||``; the loop ends when all have
    stopped (checked on the host every ``check_every`` iterations) or after ``max_iter`` iterations.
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
        if it % check_every == 0 and not bool(active.any()):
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
        p = z.addcmul_(beta, p)
        rz = rz_new
    true_r = b - h.apply(x)
    rel = (_vecdot(true_r, true_r) / b_norm2.clamp_min(tiny)).sqrt().squeeze(1)
    rel = torch.where(b_norm2.squeeze(1) > 0, rel, torch.zeros_like(rel))
    converged = ~active.squeeze(1)
    return _PCGResult(h.from_flat(x), iterations, rel, converged)
