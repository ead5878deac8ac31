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
  which stays a 5-point operator with variable edge weights and an extra Dirichlet diagonal, with the edges scaled by
  ``_EDGE_SCALE`` and the Dirichlet mass by ``_DIRICHLET_SCALE`` (piecewise-constant aggregation over-estimates the
  coarse operator by about two);
* the smoother is red-black Gauss-Seidel, red then black before the coarse correction and black then red after it,
  which keeps the cycle symmetric; the coarsest level (at most ``_MAX_DENSE`` cells) is solved exactly with the
  Cholesky factor of its dense matrix.

Any symmetric positive definite coarse operator with a convergent symmetric smoother gives a symmetric positive definite
V-cycle, so the conjugate-gradient iteration is guaranteed to converge; the scaling only changes its speed.

Vectors live in a flat, padded layout per level: ``(B, (Hs + 2) * (Ws + 1))``, one zero row above and below the
``Hs x Ws`` cells and one zero column after each row, so that the four neighbours of every cell are contiguous slices
at offsets ``+-1`` and ``+-(Ws + 1)``. Values at padding and at inactive cells are always zero.

The cycle is written for few, fixed operations, since on a GPU each one is a kernel launch and the small levels cost
nothing but launches: every level owns zero-initialised work vectors whose neighbour views are made once, the
smoother's weights are stored already divided by the diagonal of their colour (a Gauss-Seidel half-sweep is then four
fused multiply-adds), and every operation writes into a work vector (``out=``). One V-cycle costs 23 operations per
level and none to make views; the coarsest level is one batched pair of triangular solves.

Under ``torch.compile`` the hierarchy is built *functional* instead (``functional=None`` picks it while tracing): no
work vectors, no ``out=`` writes into views (which Dynamo cannot trace, and whose aliasing broke Inductor), every
vector a new tensor. It performs the same floating-point operations in the same order, so its results are
bit-identical to the eager cycle's. With ``sync_free=True`` the coarsest level is factorised by
``torch.linalg.cholesky_ex``, without the host-side error check; :attr:`MultigridHierarchy.factor_ok` reports per sample
whether the factorisation succeeded.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

_EDGE_SCALE = 0.5
_DIRICHLET_SCALE = 0.9
_MAX_DENSE = 512


class _Vec:
    """A flat padded work vector ``data`` ``(B, L)`` of one level (zero), with its core and its four neighbour views."""

    def __init__(self, data: torch.Tensor, hs: int, ws: int) -> None:
        batch, wp = data.shape[0], ws + 1
        n = hs * wp
        self.data = d = data
        self.core = d[:, wp : wp + n]
        self.nbrs = (d[:, wp + 1 : wp + 1 + n], d[:, wp - 1 : wp - 1 + n], d[:, 2 * wp : 2 * wp + n], d[:, :n])
        self.cells = d.view(batch, hs + 2, wp)[:, 1 : hs + 1, :ws]


def _stencil(out: torch.Tensor, base: torch.Tensor | None, weights, nbrs) -> None:
    """``out = base + sum_q w_q x_q`` over the east, west, south and north neighbour views ``nbrs``."""
    (w_e, w_w, w_s, w_n), (x_e, x_w, x_s, x_n) = weights, nbrs
    if base is None:
        torch.mul(w_e, x_e, out=out)
    else:
        torch.addcmul(base, w_e, x_e, out=out)
    out.addcmul_(w_w, x_w).addcmul_(w_s, x_s).addcmul_(w_n, x_n)


def _unit_stencil(out: torch.Tensor, base: torch.Tensor | None, scale: torch.Tensor, nbrs, scratch) -> None:
    """``out = base + scale * sum_q x_q``: the finest level, whose edges all weigh 1 between unknown cells."""
    x_e, x_w, x_s, x_n = nbrs
    torch.add(x_e, x_w, out=scratch)
    scratch.add_(x_s).add_(x_n)
    if base is None:
        torch.mul(scale, scratch, out=out)
    else:
        torch.addcmul(base, scale, scratch, out=out)


@dataclass
class _Level:
    """One level of the hierarchy in the flat padded layout (see the module docstring)."""

    hs: int
    ws: int
    fy: int = 1
    fx: int = 1
    act: torch.Tensor = field(default=None)  # (B, L) 1 at active cells
    diag: torch.Tensor = field(default=None)  # (B, L)
    inv_r: torch.Tensor = field(default=None)  # (B, L) 1 / diag at active red cells
    inv_b: torch.Tensor = field(default=None)  # (B, L) 1 / diag at active black cells
    inv: torch.Tensor = field(default=None)  # (B, L) 1 / diag at active cells
    # core-length (E, W, S, N) edge weights divided by the diagonal, at black and at red cells; None: unit weights
    w_black: tuple[torch.Tensor, ...] | None = None
    w_red: tuple[torch.Tensor, ...] | None = None
    dense_chol: torch.Tensor | None = None  # (B, n, n) Cholesky factor of the coarsest level's operator
    rin: object = None  # the level's input work vector (a _Vec; (B, n) on the coarsest level); None on the finest
    ec: torch.Tensor | None = None  # (B, n, 1) the coarsest level's solution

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
        """A new flat padded vector holding ``cells`` ``(B, Hs', Ws')`` (at most ``Hs x Ws``, zero beyond)."""
        b, h, w = cells.shape
        return torch.nn.functional.pad(cells, (0, self.wp - w, 1, self.hs + 1 - h)).view(b, self.length)

    def core(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, self.wp : self.wp + self.n]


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
    lv.diag = lv.flat(diag)
    lv.inv = lv.act / lv.diag.clamp_min(torch.finfo(act.dtype).tiny)
    lv.inv_r = lv.inv * red
    lv.inv_b = lv.inv - lv.inv_r
    if w_e is None:  # finest level: unit weights between unknown neighbours
        return
    wp, n = lv.wp, lv.n
    e_full, s_full = lv.flat(w_e), lv.flat(w_s)
    raw = torch.stack([e_full[:, wp : wp + n], e_full[:, wp - 1 : wp - 1 + n], s_full[:, wp : wp + n], s_full[:, :n]])
    lv.w_black = tuple(raw * lv.core(lv.inv_b))  # four (B, n) views each
    lv.w_red = tuple(raw * lv.core(lv.inv_r))


def _build_dense_factor(
    lv: _Level, act: torch.Tensor, diag: torch.Tensor, w_e: torch.Tensor, w_s: torch.Tensor, sync_free: bool
) -> torch.Tensor | None:
    """Set the Cholesky factor of the coarsest level; with ``sync_free``, return ``(B,)`` bool: factorised."""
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
    # Cholesky, not LU: the matrix is SPD, and batched LU in some MKL builds fails after torch.set_num_threads.
    # Inactive cells have identity rows and no edges, so their solution is 0 for the 0 right-hand side they get. The
    # factor is kept, not an inverse: two triangular solves per cycle cost less than inverting once (O(n^3)).
    if not sync_free:
        lv.dense_chol = torch.linalg.cholesky(mat)  # raises on failure: a host read of the error code
        return None
    # no host read: a failure (never seen: the matrix is SPD by construction) is reported per sample
    lv.dense_chol, info = torch.linalg.cholesky_ex(mat)
    return info == 0


class _Work:
    """The work vectors of one level and the views of them one V-cycle uses (made once, at build time)."""

    def __init__(self, lv: _Level, coarse: _Level, batch: int) -> None:
        like = lv.act
        self.zr, self.q, self.z, self.t, self.y = (_Vec(v, lv.hs, lv.ws) for v in like.new_zeros(5, batch, lv.length))
        self.scratch = like.new_zeros(batch, lv.n) if lv.w_black is None else None
        self.inv_r_core, self.inv_b_core = lv.core(lv.inv_r), lv.core(lv.inv_b)
        hc, wc = lv.hs // lv.fy, lv.ws // lv.fx

        def blocks(cells: torch.Tensor) -> torch.Tensor:
            return cells.unflatten(2, (wc, lv.fx)).unflatten(1, (hc, lv.fy))

        t_blocks, d_blocks = blocks(self.t.cells), blocks(lv.cells(lv.diag))
        # the (a, c) child of every block, for the restriction: sum over a block of D t
        self.children = [(d_blocks[:, :, a, :, c], t_blocks[:, :, a, :, c]) for a in range(lv.fy) for c in range(lv.fx)]
        self.z_blocks, self.act_blocks = blocks(self.z.cells), blocks(lv.cells(lv.act))
        if coarse.dense_chol is not None:  # the coarsest level: plain (B, n) vectors, no padding
            coarse.rin = like.new_zeros(batch, coarse.hs * coarse.ws)
            coarse.ec = like.new_zeros(batch, coarse.hs * coarse.ws, 1)
            self.restricted = coarse.rin.view(batch, coarse.hs, coarse.ws)[:, :hc, :wc]
            ec_cells = coarse.ec.view(batch, coarse.hs, coarse.ws)
        else:
            coarse.rin = _Vec(like.new_zeros(batch, coarse.length), coarse.hs, coarse.ws)
            self.restricted = coarse.rin.cells[:, :hc, :wc]
            ec_cells = None  # set by the coarse level's own _Work: its t vector holds its result
        self.ec_cells = ec_cells
        self.hc, self.wc = hc, wc

    def link(self, coarse_work: _Work) -> None:
        self.ec_cells = coarse_work.t.cells

    @property
    def ec(self) -> torch.Tensor:
        return self.ec_cells[:, : self.hc, : self.wc].unsqueeze(2).unsqueeze(4)


class MultigridHierarchy:
    """The multigrid hierarchy of a batch of unknown masks.

    It owns work vectors, so one hierarchy serves one solve at a time.

    Args:
        unknown: ``(B, H, W)`` bool, the unknown pixels; the caller guarantees that every connected part touches a
            fixed pixel (the image border is always fixed in :func:`~oasis_modules.poisson_prior`).
        dtype: the floating dtype to compute in.
        free_border: with ``False`` (the Poisson prior) the 4-neighbourhood of a pixel always has 4 members and those
            outside the image count as fixed at zero (Dirichlet); with ``True`` neighbours outside the image do not
            exist (a natural, Neumann boundary), so unknown pixels may lie on the border.
        sync_free: factorise the coarsest level without the host-side error check (``torch.linalg.cholesky_ex``);
            :attr:`factor_ok` then says per sample whether it succeeded. With ``False`` a failure raises and
            :attr:`factor_ok` is ``None``.
        functional: use the functional V-cycle (no work vectors, no ``out=``; the same results bit for bit), which
            ``torch.compile`` can trace. ``None``: functional while ``torch.compile`` traces, else the eager cycle.

    """

    def __init__(
        self,
        unknown: torch.Tensor,
        dtype: torch.dtype,
        free_border: bool = False,
        *,
        sync_free: bool = False,
        functional: bool | None = None,
    ) -> None:
        b, h, w = unknown.shape
        self.batch, self.height, self.width = b, h, w
        self.functional = torch.compiler.is_compiling() if functional is None else bool(functional)
        self.factor_ok: torch.Tensor | None = None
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
            # the padding to a multiple of the factor, written with floor division: under dynamic shapes a Python
            # modulo of a negative size becomes a PythonMod that Inductor's range analysis cannot bound
            ph, pw = (hs + fy - 1) // fy * fy - hs, (ws + fx - 1) // fx * fx - ws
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
                self.factor_ok = _build_dense_factor(lv, act, diag, w_e, w_s, sync_free)
                break
            act, dirichlet, w_e, w_s = self._coarsen(act, dirichlet, w_e, w_s, fy, fx)
            hs, ws = hs // fy, ws // fx
        lv0 = self.levels[0]
        self._act_core = lv0.core(lv0.act)
        if self.functional:  # no work vectors: the cycle makes new tensors
            return
        self._work = [_Work(self.levels[k], self.levels[k + 1], b) for k in range(len(self.levels) - 1)]
        for fine, coarse in zip(self._work[:-1], self._work[1:], strict=True):
            fine.link(coarse)
        self._ec = [wk.ec for wk in self._work]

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
        return self.levels[0].flat(image)

    def from_flat(self, x: torch.Tensor) -> torch.Tensor:
        """The finest level's flat padded vector to a ``(B, H, W)`` image."""
        return self.levels[0].cells(x)[:, : self.height, : self.width]

    # ---------------------------------------------------------------------------------------------- cycle
    def _half_sweep(self, k: int, out: torch.Tensor, base: torch.Tensor | None, black: bool, src: _Vec) -> None:
        """One colour's Gauss-Seidel update ``out = base + D^-1 sum_q w_q src_q`` (cores) on that colour's cells."""
        lv, wk = self.levels[k], self._work[k]
        if lv.w_black is None:
            scale = wk.inv_b_core if black else wk.inv_r_core
            _unit_stencil(out, base, scale, src.nbrs, wk.scratch)
        else:
            _stencil(out, base, lv.w_black if black else lv.w_red, src.nbrs)

    def _cycle(self, k: int, r: torch.Tensor) -> torch.Tensor:
        """The V-cycle from level ``k`` for ``r`` (flat padded, zero off the active cells).

        Returns a work vector of the level, except at level 0, whose caller keeps the result: a new vector there.
        """
        lv = self.levels[k]
        if lv.dense_chol is not None:
            return torch.cholesky_solve(lv.rin.unsqueeze(2), lv.dense_chol, out=lv.ec)
        wk = self._work[k]
        # pre-smoothing from z = 0, red cells then black cells, into one vector: z = q + D^-1 sum_q w_q zr_q with
        # q = D^-1 r and zr its red part (the neighbours of a black cell are red, and the weights at red cells are 0)
        torch.mul(lv.inv_r, r, out=wk.zr.data)
        torch.mul(lv.inv, r, out=wk.q.data)
        self._half_sweep(k, wk.z.core, wk.q.core, True, wk.zr)
        # the residual is zero at black cells; at red cells it is D (D^-1 sum_q w_q z_q)
        self._half_sweep(k, wk.t.core, None, False, wk.z)
        (d0, t0), *rest = wk.children
        torch.mul(d0, t0, out=wk.restricted)
        for d, t in rest:
            wk.restricted.addcmul_(d, t)
        nxt = self.levels[k + 1]
        self._cycle(k + 1, nxt.rin if nxt.dense_chol is not None else nxt.rin.data)
        # coarse correction, then post-smoothing: black cells (y: new black values, q = D^-1 r at red cells), then
        # red cells, y + D^-1 sum_q w_q y_q, which keeps the black values
        wk.z_blocks.addcmul_(wk.act_blocks, self._ec[k])
        self._half_sweep(k, wk.y.core, wk.q.core, True, wk.z)
        out = wk.y.data.clone() if k == 0 else wk.t.data
        self._half_sweep(k, lv.core(out), wk.y.core, False, wk.y)
        return out

    # ---------------------------------------------------------------------------------------------- functional cycle
    def _sweep_f(self, k: int, base: torch.Tensor | None, black: bool, src: torch.Tensor) -> torch.Tensor:
        """:meth:`_half_sweep` as a new core-length tensor, from the flat padded vector ``src``."""
        lv = self.levels[k]
        wp, n = lv.wp, lv.n
        x_e, x_w, x_s, x_n = (
            src[:, wp + 1 : wp + 1 + n],
            src[:, wp - 1 : wp - 1 + n],
            src[:, 2 * wp : 2 * wp + n],
            src[:, :n],
        )
        if lv.w_black is None:
            scale = lv.core(lv.inv_b if black else lv.inv_r)
            total = torch.add(x_e, x_w).add_(x_s).add_(x_n)
            return torch.mul(scale, total) if base is None else torch.addcmul(base, scale, total)
        w_e, w_w, w_s, w_n = lv.w_black if black else lv.w_red
        out = torch.mul(w_e, x_e) if base is None else torch.addcmul(base, w_e, x_e)
        return out.addcmul_(w_w, x_w).addcmul_(w_s, x_s).addcmul_(w_n, x_n)

    def _cycle_f(self, k: int, r: torch.Tensor) -> torch.Tensor:
        """:meth:`_cycle` without work vectors: every vector a new tensor, the same operations in the same order."""
        lv = self.levels[k]
        if lv.dense_chol is not None:
            return torch.cholesky_solve(r.unsqueeze(2), lv.dense_chol)
        b, wp = r.shape[0], lv.wp
        hc, wc = lv.hs // lv.fy, lv.ws // lv.fx

        def pad(core: torch.Tensor) -> torch.Tensor:  # a core-length tensor to a flat padded vector
            return torch.nn.functional.pad(core, (wp, wp))

        def blocks(cells: torch.Tensor) -> torch.Tensor:
            return cells.unflatten(2, (wc, lv.fx)).unflatten(1, (hc, lv.fy))

        zr = torch.mul(lv.inv_r, r)
        q_core = lv.core(torch.mul(lv.inv, r))
        z = pad(self._sweep_f(k, q_core, True, zr))
        t = pad(self._sweep_f(k, None, False, z))
        t_blocks, d_blocks = blocks(lv.cells(t)), blocks(lv.cells(lv.diag))
        children = [(d_blocks[:, :, a, :, c], t_blocks[:, :, a, :, c]) for a in range(lv.fy) for c in range(lv.fx)]
        (d0, t0), *rest = children
        restricted = torch.mul(d0, t0)
        for d, tc in rest:
            restricted = restricted.addcmul_(d, tc)
        nxt = self.levels[k + 1]
        if nxt.dense_chol is not None:
            rin = torch.nn.functional.pad(restricted, (0, nxt.ws - wc, 0, nxt.hs - hc)).reshape(b, -1)
            ec = self._cycle_f(k + 1, rin).view(b, nxt.hs, nxt.ws)[:, :hc, :wc]
        else:
            ec = nxt.cells(self._cycle_f(k + 1, nxt.flat(restricted)))[:, :hc, :wc]
        z_cells = torch.addcmul(blocks(lv.cells(z)), blocks(lv.cells(lv.act)), ec.unsqueeze(2).unsqueeze(4))
        z = lv.flat(z_cells.reshape(b, lv.hs, lv.ws))
        y_core = self._sweep_f(k, q_core, True, z)
        return pad(self._sweep_f(k, y_core, False, pad(y_core)))

    def vcycle(self, r: torch.Tensor) -> torch.Tensor:
        """One symmetric V(1,1)-cycle applied to ``r`` (zero off the active cells), from a zero initial guess.

        Returns a new vector.
        """
        if self.levels[0].dense_chol is not None:
            lv = self.levels[0]
            cells = lv.cells(r).reshape(r.shape[0], -1, 1)
            return lv.flat(torch.cholesky_solve(cells, lv.dense_chol).view(r.shape[0], lv.hs, lv.ws))
        return self._cycle_f(0, r) if self.functional else self._cycle(0, r)

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        """``A x`` on the finest level for ``x`` zero off the active cells; zero off the active cells."""
        lv = self.levels[0]
        wp, n = lv.wp, lv.n
        out = lv.diag * x
        nb = torch.add(x[:, wp + 1 : wp + 1 + n], x[:, wp - 1 : wp - 1 + n])
        nb.add_(x[:, 2 * wp : 2 * wp + n]).add_(x[:, :n])
        out[:, wp : wp + n].addcmul_(self._act_core, nb, value=-1.0)
        return out
