"""Independent reference solutions with SciPy: the test oracle of the Poisson solver (also read by the benchmarks).

These assemble the sparse matrix of the Poisson system explicitly and solve it with a direct sparse solver, sample by
sample, in float64 on the host. They share no code with the matrix-free solver. SciPy is imported lazily: it is a
test and benchmark dependency, not a run-time one.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["laplacian_system", "poisson_prior_scipy"]


def laplacian_system(unknown: np.ndarray):
    """The matrix ``A_UU`` (CSR) of the 5-point negative Laplacian on the ``True`` pixels of ``unknown`` ``(H, W)``.

    Returns:
        ``(A, index)`` with ``index`` an ``(H, W)`` int array giving each unknown pixel's row, -1 elsewhere.

    """
    import scipy.sparse as sp

    unknown = np.asarray(unknown, dtype=bool)
    h, w = unknown.shape
    index = -np.ones((h, w), dtype=np.int64)
    ii, jj = np.nonzero(unknown)
    n = ii.size
    index[ii, jj] = np.arange(n)
    rows, cols, vals = [np.arange(n)], [np.arange(n)], [np.full(n, 4.0)]
    for di, dj in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        ni, nj = ii + di, jj + dj
        inside = (ni >= 0) & (ni < h) & (nj >= 0) & (nj < w)
        ni, nj, src = ni[inside], nj[inside], np.arange(n)[inside]
        nb = unknown[ni, nj]
        rows.append(src[nb])
        cols.append(index[ni[nb], nj[nb]])
        vals.append(-np.ones(int(nb.sum())))
    a = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    return a, index


def poisson_prior_scipy(
    guide: torch.Tensor | np.ndarray, sparse: torch.Tensor | np.ndarray, mask: torch.Tensor | np.ndarray | None = None
) -> np.ndarray:
    """Solve the system of :func:`oasis_modules.poisson_prior` with ``scipy.sparse.linalg.spsolve``, in float64.

    The system is assembled in the paper's form ``A_UU x_U = (L g)_U - (L v_known)_U``, with ``v_known`` the
    anchors and the border, independently of the correction form the fast solver uses.

    Args:
        guide: ``(B, 1, H, W)`` or ``(H, W)``.
        sparse: same shape; anchors where positive and finite.
        mask: optional bool anchors, same shape.

    Returns:
        float64 array of the shape of ``guide``.

    """
    from scipy.sparse.linalg import spsolve

    g = np.asarray(guide.detach().cpu() if isinstance(guide, torch.Tensor) else guide, dtype=np.float64)
    s = np.asarray(sparse.detach().cpu() if isinstance(sparse, torch.Tensor) else sparse, dtype=np.float64)
    shape = g.shape
    g2, s2 = g.reshape(-1, *shape[-2:]), s.reshape(-1, *shape[-2:])
    if mask is None:
        with np.errstate(invalid="ignore"):
            m2 = np.isfinite(s2) & (s2 > 0)
    else:
        m2 = np.asarray(mask.cpu() if isinstance(mask, torch.Tensor) else mask, dtype=bool).reshape(s2.shape)
    out = np.empty_like(g2)
    h, w = shape[-2:]
    for k in range(g2.shape[0]):
        anchors = m2[k]
        border = np.zeros((h, w), dtype=bool)
        border[0, :] = border[-1, :] = border[:, 0] = border[:, -1] = True
        known = anchors | border
        unknown = ~known
        v = np.where(anchors, np.where(anchors, s2[k], 0.0), g2[k])  # known values: anchors, then the border guide
        a, index = laplacian_system(unknown)
        lap_g = 4 * g2[k] - _shift_sum(g2[k])  # L applied to the guide; only read at unknown (interior) pixels
        lap_known = 4 * np.where(known, v, 0.0) - _shift_sum(np.where(known, v, 0.0))
        rhs = (lap_g - lap_known)[unknown]
        x = spsolve(a.tocsc(), rhs) if rhs.size else rhs
        res = v.copy()
        res[unknown] = x
        out[k] = res
    return out.reshape(shape)


def _shift_sum(x: np.ndarray) -> np.ndarray:
    p = np.pad(x, 1)
    return p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:]
