"""Matrix-free multigrid-preconditioned conjugate gradients for the masked 5-point Laplacian.

This is the private numerical core of :func:`oasis_modules.poisson_prior`. It solves, for a batch of masks at once,

.. math::

    A_{UU} x_U = b_U,

where ``U`` is the set of unknown pixels of each sample and :math:`A_{UU}` is the 5-point negative Laplacian restricted
to them (``4 x_p`` minus the unknown 4-neighbours). Every pixel outside ``U`` is a homogeneous Dirichlet node: the
system is symmetric positive definite whenever every connected part of ``U`` touches a fixed pixel, which the image
border guarantees.

The preconditioner is one symmetric V(1,1)-cycle of an aggregation multigrid:

* levels are built by summing 2x2 blocks of cells (1x2 or 2x1 once a side is down to two cells);
* the coarse operator is the exact Galerkin product :math:`P^T A P` for the piecewise-constant prolongation ``P``,
  which stays a 5-point operator with variable edge weights and an extra Dirichlet diagonal, scaled by
  ``_COARSE_SCALE`` (piecewise-constant aggregation over-estimates the coarse operator by about two);
* the smoother is red-black Gauss-Seidel, red then black before the coarse correction and black then red after it,
  which keeps the cycle symmetric; the coarsest level (at most ``_MAX_DENSE`` cells) is solved exactly by a dense
  inverse.

Any symmetric positive definite coarse operator with a convergent symmetric smoother gives a symmetric positive definite
V-cycle, so the conjugate-gradient iteration is guaranteed to converge; the scaling only changes its speed.

Vectors live in a flat, padded layout per level: ``(B, (Hs + 2) * (Ws + 1))``, one zero row above and below the
``Hs x Ws`` cells and one zero column after each row, so that the four neighbours of every cell are contiguous slices
at offsets ``+-1`` and ``+-(Ws + 1)``. Values at padding and at inactive cells are always zero.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

_EDGE_SCALE = 0.5
_DIRICHLET_SCALE = 0.9
_MAX_DENSE = 512


@dataclass
class _Level:
    """One level of the hierarchy in the flat padded layout (see the module docstring)."""

    hs: int
    ws: int
    fy: int = 1
    fx: int = 1
    act: torch.Tensor = field(default=None)  # (B, L) 1 at active cells
    act_r: torch.Tensor = field(default=None)  # (B, L) 1 at active red cells
    diag: torch.Tensor = field(default=None)  # (B, L)
    inv_r: torch.Tensor = field(default=None)  # (B, L) 1 / diag at active red cells
    inv_b: torch.Tensor = field(default=None)  # (B, L) 1 / diag at active black cells
    weights: tuple[torch.Tensor, ...] | None = None  # core-length (E, W, S, N) edge weights; None: unit weights
    dense_inv: torch.Tensor | None = None  # (B, n, n) exact inverse on the coarsest level

    @property
    def wp(self) -> int:
        return self.ws + 1

    @property
    def length(self) -> int:
        return (self.hs + 2) * (self.ws + 1)

    @property
    def n(self) -> int:
        return self.hs * (self.ws + 1)

    def cells(self, x: torch.Tensor) -> torch.Tensor:
        """The ``(B, Hs, Ws)`` view of the cells of a flat padded vector."""
        return x.view(x.shape[0], self.hs + 2, self.wp)[:, 1 : self.hs + 1, : self.ws]

    def flat(self, cells: torch.Tensor) -> torch.Tensor:
        """A new flat padded vector holding ``cells`` ``(B, Hs, Ws)``."""
        out = cells.new_zeros(cells.shape[0], self.length)
        self.cells(out).copy_(cells)
        return out

    def neighbour_sum(self, x: torch.Tensor, base: torch.Tensor | None = None) -> torch.Tensor:
        """``base + sum_q w_pq x_q`` over the 4 neighbours ``q`` of every cell.

        ``x`` must be zero at padding. The result has zero padding rows and junk at the padding columns and at
        inactive cells: callers mask it.
        """
        wp, n = self.wp, self.n
        out = torch.empty_like(x)
        out[:, :wp].zero_()
        out[:, wp + n :].zero_()
        core = out[:, wp : wp + n]
        east, west = x[:, wp + 1 : wp + 1 + n], x[:, wp - 1 : wp - 1 + n]
        south, north = x[:, 2 * wp : 2 * wp + n], x[:, :n]
        if self.weights is None:
            if base is None:
                torch.add(east, west, out=core)
            else:
                torch.add(base[:, wp : wp + n], east, out=core).add_(west)
            core.add_(south).add_(north)
        else:
            w_e, w_w, w_s, w_n = self.weights
            if base is None:
                torch.mul(w_e, east, out=core)
            else:
                torch.addcmul(base[:, wp : wp + n], w_e, east, out=core)
            core.addcmul_(w_w, west).addcmul_(w_s, south).addcmul_(w_n, north)
        return out

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        """``A x`` for a vector that is zero off the active cells; zero off the active cells."""
        return (self.diag * x).sub_(self.neighbour_sum(x).mul_(self.act))


def _edge_total(w_e: torch.Tensor, w_s: torch.Tensor) -> torch.Tensor:
    """Sum of the four edge weights of every cell, from the east and south weights ``(B, Hs, Ws)``."""
    total = w_e + w_s
    total[:, :, 1:] += w_e[:, :, :-1]
    total[:, 1:, :] += w_s[:, :-1, :]
    return total


def _finish_level(lv: _Level, act, diag, w_e, w_s) -> None:
    """Fill the flat arrays of ``lv`` from ``(B, Hs, Ws)`` cell arrays; ``w_e=None`` keeps unit weights."""
    dev = act.device
    rows = torch.arange(lv.hs + 2, device=dev, dtype=torch.int32).view(-1, 1)
    cols = torch.arange(lv.wp, device=dev, dtype=torch.int32).view(1, -1)
    red = ((rows + cols + 1) & 1).to(act.dtype).view(1, -1)  # cell (i, j) sits on row i + 1: red when i + j even
    lv.act = lv.flat(act)
    lv.act_r = lv.act * red
    lv.diag = lv.flat(diag)
    inv = lv.act / lv.diag.clamp_min(torch.finfo(act.dtype).tiny)
    lv.inv_r = inv * red
    lv.inv_b = inv.sub_(lv.inv_r)
    if w_e is None:  # finest level: unit weights between unknown neighbours
        return
    wp, n = lv.wp, lv.n
    e_full = lv.flat(w_e)
    s_full = lv.flat(w_s)
    lv.weights = (
        e_full[:, wp : wp + n].contiguous(),
        e_full[:, wp - 1 : wp - 1 + n].contiguous(),
        s_full[:, wp : wp + n].contiguous(),
        s_full[:, :n].contiguous(),
    )


def _build_dense_inverse(lv: _Level, act: torch.Tensor, diag: torch.Tensor, w_e: torch.Tensor, w_s: torch.Tensor):
    b, hs, ws = diag.shape
    n = hs * ws
    a = act.reshape(b, n)
    mat = torch.diag_embed(diag.reshape(b, n) + (1 - a))
    e = w_e.reshape(b, n)[:, :-1]
    s = w_s.reshape(b, n)[:, :-ws] if hs > 1 else None
    off = torch.diag_embed(e, offset=1)
    if s is not None and s.shape[1] > 0:
        off = off + torch.diag_embed(s, offset=ws)
    mat = mat - off - off.transpose(1, 2)
    # Cholesky, not LU: the matrix is SPD, and batched LU in some MKL builds fails once torch.set_num_threads was called
    inv = torch.cholesky_inverse(torch.linalg.cholesky(mat))
    lv.dense_inv = inv * a[:, :, None] * a[:, None, :]


class MultigridHierarchy:
    """The multigrid hierarchy of a batch of unknown masks.

    Args:
        unknown: ``(B, H, W)`` bool, the unknown pixels; the caller guarantees that every connected part touches a
            fixed pixel (the image border is always fixed in :func:`~oasis_modules.poisson_prior`).
        dtype: the floating dtype to compute in.
        free_border: with ``False`` (the Poisson prior) the 4-neighbourhood of a pixel always has 4 members and those
            outside the image count as fixed at zero (Dirichlet); with ``True`` neighbours outside the image do not
            exist (a natural, Neumann boundary), so unknown pixels may lie on the border.

    """

    def __init__(self, unknown: torch.Tensor, dtype: torch.dtype, free_border: bool = False) -> None:
        b, h, w = unknown.shape
        self.batch, self.height, self.width = b, h, w
        u = unknown.to(dtype)
        self.levels: list[_Level] = []
        # cell arrays of the current level: activity, Dirichlet mass, east and south edge weights
        w_e = torch.zeros_like(u)
        w_e[:, :, :-1] = u[:, :, :-1] * u[:, :, 1:]
        w_s = torch.zeros_like(u)
        w_s[:, :-1, :] = u[:, :-1, :] * u[:, 1:, :]
        act = u
        neighbours = torch.full((h, w), 4.0, dtype=dtype, device=u.device)
        if free_border:
            neighbours[0, :] -= 1
            neighbours[-1, :] -= 1
            neighbours[:, 0] -= 1
            neighbours[:, -1] -= 1
        dirichlet = neighbours * u - _edge_total(w_e, w_s)
        hs, ws = h, w
        while True:
            dense = hs * ws <= _MAX_DENSE or (hs <= 2 and ws <= 2)
            fy = 1 if dense or hs <= 2 else 2
            fx = 1 if dense or ws <= 2 else 2
            ph, pw = (-hs) % fy, (-ws) % fx
            if ph or pw:
                pad = (0, pw, 0, ph)
                act, dirichlet, w_e, w_s = (torch.nn.functional.pad(t, pad) for t in (act, dirichlet, w_e, w_s))
                hs, ws = hs + ph, ws + pw
            diag = (dirichlet + _edge_total(w_e, w_s)) * act
            lv = _Level(hs=hs, ws=ws, fy=fy, fx=fx)
            unit = not self.levels  # the finest level has unit weights between unknown neighbours
            _finish_level(lv, act, diag, None if unit else w_e, None if unit else w_s)
            self.levels.append(lv)
            if dense:
                _build_dense_inverse(lv, act, diag, w_e, w_s)
                break
            act, dirichlet, w_e, w_s = self._coarsen(act, dirichlet, w_e, w_s, fy, fx)
            hs, ws = hs // fy, ws // fx

    @staticmethod
    def _coarsen(act, dirichlet, w_e, w_s, fy, fx):
        """Scaled Galerkin product ``P^T A P`` of piecewise-constant ``fy x fx`` aggregation.

        Edges inside a block cancel, edges between blocks add up, and the Dirichlet mass of the children adds up.
        """

        def block_sum(t, rows, cols):
            parts = [t[:, a::fy, c::fx] for a in rows for c in cols]
            return parts[0] if len(parts) == 1 else sum(parts[1:], parts[0])

        act_c = (block_sum(act, range(fy), range(fx)) > 0).to(act.dtype)
        dir_c = block_sum(dirichlet, range(fy), range(fx))
        w_e_c = block_sum(w_e, range(fy), [fx - 1])
        w_s_c = block_sum(w_s, [fy - 1], range(fx))
        return act_c, _DIRICHLET_SCALE * dir_c, _EDGE_SCALE * w_e_c, _EDGE_SCALE * w_s_c

    # ---------------------------------------------------------------------------------------------- layout
    def to_flat(self, image: torch.Tensor) -> torch.Tensor:
        """``(B, H, W)`` image to the finest level's flat padded vector."""
        lv = self.levels[0]
        out = image.new_zeros(image.shape[0], lv.length)
        lv.cells(out)[:, : self.height, : self.width].copy_(image)
        return out

    def from_flat(self, x: torch.Tensor) -> torch.Tensor:
        """The finest level's flat padded vector to a ``(B, H, W)`` image."""
        return self.levels[0].cells(x)[:, : self.height, : self.width]

    # ---------------------------------------------------------------------------------------------- cycle
    def _restrict(self, k: int, res: torch.Tensor) -> torch.Tensor:
        lv, lc = self.levels[k], self.levels[k + 1]
        fine = lv.cells(res)
        out = res.new_zeros(res.shape[0], lc.length)
        view = lc.cells(out)[:, : lv.hs // lv.fy, : lv.ws // lv.fx]
        parts = [fine[:, a :: lv.fy, c :: lv.fx] for a in range(lv.fy) for c in range(lv.fx)]
        if len(parts) == 1:
            view.copy_(parts[0])
            return out
        torch.add(parts[0], parts[1], out=view)
        for p in parts[2:]:
            view.add_(p)
        return out

    def _prolong_add(self, k: int, z: torch.Tensor, ec: torch.Tensor) -> None:
        lv, lc = self.levels[k], self.levels[k + 1]
        b = z.shape[0]
        hc, wc = lv.hs // lv.fy, lv.ws // lv.fx
        zc = lv.cells(z).unflatten(2, (wc, lv.fx)).unflatten(1, (hc, lv.fy))
        ac = lv.cells(lv.act).unflatten(2, (wc, lv.fx)).unflatten(1, (hc, lv.fy))
        ecv = lc.cells(ec)[:, :hc, :wc].reshape(b, hc, 1, wc, 1)
        zc.addcmul_(ac, ecv)

    def vcycle(self, r: torch.Tensor, k: int = 0) -> torch.Tensor:
        """One symmetric V(1,1)-cycle applied to ``r`` (zero off the active cells), from a zero initial guess."""
        lv = self.levels[k]
        if lv.dense_inv is not None:
            cells = lv.cells(r).reshape(r.shape[0], -1, 1)
            sol = torch.bmm(lv.dense_inv, cells).reshape(r.shape[0], lv.hs, lv.ws)
            return lv.flat(sol)
        zr = lv.inv_r * r
        zb = lv.neighbour_sum(zr, base=r).mul_(lv.inv_b)
        res = lv.neighbour_sum(zb).mul_(lv.act_r)
        z = zr.add_(zb)
        ec = self.vcycle(self._restrict(k, res), k + 1)
        self._prolong_add(k, z, ec)
        zb = lv.neighbour_sum(z, base=r).mul_(lv.inv_b)
        zr = lv.neighbour_sum(zb, base=r).mul_(lv.inv_r)
        return zr.add_(zb)

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        return self.levels[0].apply(x)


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
    b = h.to_flat(rhs) * h.levels[0].act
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
    for it in range(max_iter):
        if it % check_every == 0 and not bool(active.any()):
            break
        ap = h.apply(p)
        p_ap = _vecdot(p, ap)
        alpha = torch.where(active, rz / p_ap.clamp_min(tiny), torch.zeros_like(rz))
        x.addcmul_(alpha, p)
        r.addcmul_(alpha, ap, value=-1.0)
        iterations += active.squeeze(1)
        active = active & (_vecdot(r, r) > threshold)
        z = h.vcycle(r)
        rz_new = _vecdot(r, z)
        beta = torch.where(active, rz_new / rz.clamp_min(tiny), torch.zeros_like(rz))
        p = z.addcmul_(beta, p)
        rz = rz_new
    true_r = b - h.apply(x)
    rel = (_vecdot(true_r, true_r) / b_norm2.clamp_min(tiny)).sqrt().squeeze(1)
    rel = torch.where(b_norm2.squeeze(1) > 0, rel, torch.zeros_like(rel))
    converged = ~active.squeeze(1)
    return _PCGResult(h.from_flat(x), iterations, rel, converged)
