r"""``HyperbolicAffinityRefiner``: centre-tethered spatial propagation with hyperbolic multi-kernel affinities."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor, nn
from torch.nn import functional as nnf

from oasis_modules import _checks as chk
from oasis_modules import _policy
from oasis_modules._ball import arcosh1p, ball_factor
from oasis_modules.hyperbolic import expmap0

__all__ = ["HyperbolicAffinityRefiner", "RefinerExtras"]

_CURVATURE_MIN = 1e-4  # c = softplus(raw) + _CURVATURE_MIN: bounded away from 0, where 1 / sqrt(c) blows up
_TAU_MIN = 1e-3  # tau_k = softplus(raw_k) + _TAU_MIN
_FAR = 1e30  # stands for the distance to a neighbour outside the image


def _softplus_inverse(y: float) -> float:
    """``x`` with ``softplus(x) = y`` (``y > 0``), stable for large ``y``."""
    return y + math.log(-math.expm1(-y))


class RefinerExtras(NamedTuple):
    r"""What :class:`HyperbolicAffinityRefiner` returns beside the depth with ``return_extras=True``.

    Attributes:
        gates: ``(B, K, H, W)`` the per-pixel kernel gates :math:`\sigma_k(p)`, summing to 1 over ``K``.
        alpha: ``(B, 1, H, W)`` the anchoring weight :math:`\alpha(p)` (used at LiDAR pixels only).
        affinity: ``(B, n^2, H, W)`` the combined propagation kernel :math:`W(p, q) = \sum_k \sigma_k(p) A_k(p, q)`
            on the largest window (``n`` the largest kernel size), neighbours in row-major window order, the centre
            at index ``n^2 // 2``; zero outside each kernel's window and outside the image, rows sum to 1.

    """

    gates: torch.Tensor
    alpha: torch.Tensor
    affinity: torch.Tensor


class HyperbolicAffinityRefiner(nn.Module):
    r"""Refine an initial depth map by propagation with affinities measured on the Poincaré ball.

    From guidance features ``F`` (``(B, C, H, W)``), an initial depth ``D0`` and sparse depth ``D_s`` (0 = missing,
    anchors ``M = D_s > 0``):

    1. **Embedding.** :math:`h_p = \exp_0^c(W_f F(p))`, a 1x1 convolution to ``embed_dim`` channels mapped onto the
       ball of curvature :math:`-c`; one learnable :math:`c = \mathrm{softplus}(\cdot) + 10^{-4}` for all kernels.
    2. **Affinities.** For every kernel size ``k`` and every neighbour ``q`` of ``p`` in the ``k x k`` window,
       :math:`A_k(p, q) = \mathrm{softmax}_q(-d_c(h_p, h_q) / \tau_k)` with a learnable
       :math:`\tau_k = \mathrm{softplus}(\cdot) + 10^{-3}`. Neighbours outside the image are left out of the
       softmax (their weight is exactly 0, no zero padding enters the average); every row sums to 1.
    3. **Gates.** :math:`\sigma(p) = \mathrm{softmax}_k(g(F)(p))` from a 3x3 convolution (none for one kernel).
       The kernels combine into one :math:`W(p, q) = \sum_k \sigma_k(p) A_k(p, q)`, computed once per forward: the
       affinities depend on the features only.
    4. **Centre-tethered propagation**, ``T`` iterations from :math:`D^0 = D_0`: in every window the centre value
       is :math:`D_0(p)`, not the current estimate,

       .. math::

           D_{mix}^{t+1}(p) = W(p, p)\, D_0(p) + \sum_{q \neq p} W(p, q)\, D^t(q),

       followed by the **learned anchoring** at LiDAR pixels, with :math:`\alpha(p) = \mathrm{sigmoid}(W_\alpha
       F(p))`: :math:`D^{t+1} = (1 - \alpha M)\, D_{mix}^{t+1} + \alpha M D_s`.
    5. The result :math:`D^T` is clamped to ``[0, d_max]``. With ``T = 0`` it is ``D0`` (clamped).

    A constant field (``D0`` and the anchors equal to one value) is a fixed point, since the rows sum to 1. The
    module uses only convolutions, shifted views and elementwise operations (no custom kernels): it runs on any
    device, under ``torch.compile``, and exports with ``torch.export`` and to ONNX. The distances and the propagation
    are computed in float32 (float64 for a float64 module) also under autocast.

    ``forward`` refuses non-finite ``features`` or ``init`` (one NaN would spread through the propagation): one host
    read per call, skipped while ``torch.compile`` traces or a CUDA graph is captured, and when the attribute
    ``check_values`` is ``False``. :class:`~oasis_modules.OASISDC` checks its own inputs once and runs
    :meth:`forward_unchecked`.

    Args:
        feature_channels: ``C``, channels of the guidance features.
        kernel_sizes: distinct odd window sizes.
        iterations: ``T >= 0``, the default number of propagation steps (``forward`` can override it).
        embed_dim: dimension of the hyperbolic embedding.
        d_max: largest depth in metres (80 for KITTI, 10 for NYUv2), the output's upper bound.
        curvature_init: initial :math:`c`.
        tau_init: initial temperature of every kernel.
        alpha_init: initial anchoring weight, in ``(0, 1)``: the :math:`\alpha` convolution starts with zero weights
            and the bias ``logit(alpha_init)``, so an untrained refiner has :math:`\alpha = ` ``alpha_init``
            everywhere.

    Shape:
        - features: :math:`(B, C, H, W)`
        - init: :math:`(B, 1, H, W)`, metres
        - sparse: :math:`(B, 1, H, W)`, metres, 0 (or negative, NaN, inf) = missing
        - output: :math:`(B, 1, H, W)`, metres, in the dtype of ``init`` (float32 at least)

    Examples:
        >>> refiner = HyperbolicAffinityRefiner(16, kernel_sizes=(3, 5), iterations=4, d_max=10.0)
        >>> features, init = torch.randn(2, 16, 30, 40), torch.full((2, 1, 30, 40), 4.0)
        >>> sparse = torch.zeros(2, 1, 30, 40)
        >>> sparse[..., ::5, ::5] = 4.0
        >>> depth, extras = refiner(features, init, sparse, return_extras=True)
        >>> depth.shape, torch.allclose(depth, init), extras.gates.shape, extras.affinity.shape
        (torch.Size([2, 1, 30, 40]), True, torch.Size([2, 2, 30, 40]), torch.Size([2, 25, 30, 40]))
        >>> noisy = init + torch.rand_like(init)
        >>> torch.equal(refiner(features, noisy, sparse, iterations=0), noisy)  # T = 0 returns D0
        True

    """

    def __init__(
        self,
        feature_channels: int,
        kernel_sizes: tuple[int, ...] = (3, 5, 7),
        iterations: int = 6,
        embed_dim: int = 8,
        d_max: float = 80.0,
        curvature_init: float = 1.0,
        tau_init: float = 1.0,
        alpha_init: float = 0.5,
    ) -> None:
        super().__init__()
        self.feature_channels = chk.int_at_least(feature_channels, "feature_channels", 1)
        self.kernel_sizes = chk.kernel_sizes(kernel_sizes)
        self.iterations = chk.int_at_least(iterations, "iterations", 0)
        self.embed_dim = chk.int_at_least(embed_dim, "embed_dim", 1)
        self.d_max = chk.positive_float(d_max, "d_max")
        curvature_init = chk.positive_float(curvature_init, "curvature_init")
        tau_init = chk.positive_float(tau_init, "tau_init")
        self.alpha_init = chk.open_unit(alpha_init, "alpha_init")
        self.check_values = True
        if curvature_init <= _CURVATURE_MIN:
            raise ValueError(f"curvature_init must be above {_CURVATURE_MIN}, got {curvature_init!r}.")
        if tau_init <= _TAU_MIN:
            raise ValueError(f"tau_init must be above {_TAU_MIN}, got {tau_init!r}.")

        n_kernels = len(self.kernel_sizes)
        self.embed = nn.Conv2d(self.feature_channels, self.embed_dim, 1)
        self.gate = nn.Conv2d(self.feature_channels, n_kernels, 3, padding=1) if n_kernels > 1 else None
        self.alpha = nn.Conv2d(self.feature_channels, 1, 1)
        self.curvature_raw = nn.Parameter(torch.tensor(_softplus_inverse(curvature_init - _CURVATURE_MIN)))
        self.tau_raw = nn.Parameter(torch.full((n_kernels,), _softplus_inverse(tau_init - _TAU_MIN)))
        with torch.no_grad():
            if self.gate is not None:  # uniform gates at the start
                self.gate.weight.zero_()
                self.gate.bias.zero_()
            self.alpha.weight.zero_()
            self.alpha.bias.fill_(math.log(self.alpha_init / (1 - self.alpha_init)))

    # ------------------------------------------------------------------------------------------ parameters
    @property
    def curvature(self) -> torch.Tensor:
        """The curvature magnitude :math:`c > 0` (a scalar tensor; the ball has curvature :math:`-c`)."""
        return nnf.softplus(self.curvature_raw) + _CURVATURE_MIN

    @property
    def temperatures(self) -> torch.Tensor:
        r"""The per-kernel temperatures :math:`\tau_k > 0`, shape ``(K,)``."""
        return nnf.softplus(self.tau_raw) + _TAU_MIN

    @property
    def window(self) -> int:
        """The largest kernel size, the side of the window the combined affinity lives on."""
        return max(self.kernel_sizes)

    # ---------------------------------------------------------------------------------------------- parts
    def _check(self, features: object, init: object, sparse: object) -> None:
        chk.tensor_4d(features, "features", self.feature_channels, f" (feature_channels={self.feature_channels})")
        chk.tensor_4d(init, "init", 1)
        chk.tensor_4d(sparse, "sparse", 1)
        chk.same_grid(features, init, "features", "init")
        chk.same_grid(features, sparse, "features", "sparse")
        if self.check_values and _policy.host_reads_allowed(features.device):  # one host read, never when captured
            chk.check_finite_all({"features": features, "init": init})

    def affinity(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The combined kernel ``W`` ``(B, n^2, H, W)`` and the gates ``(B, K, H, W)`` for guidance ``features``."""
        b, _, h, w = features.shape
        n = self.window
        r = n // 2
        work = torch.float64 if features.dtype == torch.float64 else torch.float32
        c = self.curvature.to(work)
        emb = expmap0(self.embed(features), c, dim=1)  # (B, E, H, W), float32 / float64 also under autocast
        if self.gate is not None:
            gates = torch.softmax(self.gate(features).to(work), dim=1)
        else:
            gates = torch.ones(b, 1, h, w, dtype=work, device=features.device)
        with _policy.no_autocast(features.device):
            # sqrt(2c) / (1 - c |h|^2) per pixel: the argument of arcosh(1 + z) is z = |h_p - h_q|^2 inv_p inv_q
            inv = (2 * c).sqrt() / ball_factor(emb.square().sum(1, keepdim=True), c)
            emb_pad = nnf.pad(emb, (r, r, r, r))
            inv_pad = nnf.pad(inv, (r, r, r, r))

            # u_o(p) = sqrt(c) d_c(h_p, h_{p+o}) on the n x n window, computed once per unordered pair of pixels:
            # for the half window o > 0 (row-major after the centre), then u_{-o}(p) = u_o(p - o) by symmetry.
            half = [(dy, dx) for dy in range(r + 1) for dx in range(-r, r + 1) if dy > 0 or dx > 0]
            # a neighbour outside the image gets u = _FAR, so its weight exp(-huge) is 0 (a finite value: no
            # inf * 0 in the gradients): the bias of p + o is 0 inside the image and _FAR outside
            outside = nnf.pad(torch.zeros_like(inv), (r, r, r, r), value=_FAR)
            # without a graph the temporaries are reused in place: at KITTI size every fresh map of E channels or
            # of k^2 window offsets is tens of MB of new pages (oasis_modules.allocator)
            graph = torch.is_grad_enabled() and (emb.requires_grad or gates.requires_grad or c.requires_grad)
            diff = None if graph else torch.empty_like(emb)
            upper = []
            for dy in range(r + 1):  # one window row at a time: few operations, temporaries of n maps
                args, bias = [], []
                for dx in range(-r, r + 1) if dy > 0 else range(1, r + 1):
                    ys, xs = slice(r + dy, r + dy + h), slice(r + dx, r + dx + w)
                    if diff is None:
                        diff_sq = (emb - emb_pad[..., ys, xs]).square().sum(1, keepdim=True)
                    else:
                        # in place, not out=: torch.export may trace this branch with autograd on
                        diff_sq = diff.copy_(emb).sub_(emb_pad[..., ys, xs]).square_().sum(1, keepdim=True)
                    args.append(diff_sq * inv * inv_pad[..., ys, xs])
                    bias.append(outside[..., ys, xs])
                upper.append(arcosh1p(torch.cat(args, 1)) + torch.cat(bias, 1))
            upper = torch.cat(upper, 1)  # (B, n^2 // 2, H, W)
            # u_{-o}(p) = u_o(p - o), and _FAR where p - o is outside the image
            upper_pad = nnf.pad(upper, (r, r, r, r), value=_FAR)
            lower = [
                upper_pad[:, i : i + 1, r - dy : r - dy + h, r - dx : r - dx + w] for i, (dy, dx) in enumerate(half)
            ]
            u_all = torch.cat([*lower[::-1], torch.zeros_like(inv), upper], 1).view(b, n, n, h, w)

            # softmax_q(-d / tau_k) without the max shift: the centre's logit is 0 and every other one is <= 0, so
            # every row sum is >= 1. Largest kernel first; the smaller ones add into the centre of its window.
            scales = -1.0 / (c.sqrt() * self.temperatures.to(work))
            weights = None
            for i in sorted(range(len(self.kernel_sizes)), key=lambda j: -self.kernel_sizes[j]):
                k = self.kernel_sizes[i]
                p = (n - k) // 2
                e = u_all[:, p : p + k, p : p + k] * scales[i]
                e = torch.exp(e) if graph else e.exp_()
                factor = (gates[:, i] / e.sum((1, 2))).unsqueeze(1).unsqueeze(1)
                term = e * factor if graph else e.mul_(factor)
                if weights is None:
                    weights = term
                else:
                    weights[:, p : p + k, p : p + k] += term
            assert weights is not None
            return weights.view(b, n * n, h, w), gates

    def anchoring(self, features: torch.Tensor) -> torch.Tensor:
        r"""The anchoring weight :math:`\alpha = \mathrm{sigmoid}(W_\alpha F)` ``(B, 1, H, W)``."""
        work = torch.float64 if features.dtype == torch.float64 else torch.float32
        return torch.sigmoid(self.alpha(features).to(work))

    def _propagate(
        self, weights: torch.Tensor, init: torch.Tensor, sparse: torch.Tensor, anchor_w: torch.Tensor, steps: int
    ) -> torch.Tensor:
        r"""``steps`` centre-tethered iterations; ``anchor_w`` is :math:`\alpha M`."""
        n = self.window
        r = n // 2
        h, w = init.shape[-2:]
        centre = (n * n) // 2
        taps = [tap.unsqueeze(1) for tap in weights.unbind(1)]  # one (B, 1, H, W) map per window offset
        tether = taps[centre] * init  # W(p, p) D0(p), the same every iteration
        keep = 1 - anchor_w
        anchored = anchor_w * sparse
        offsets = [divmod(j, n) for j in range(n * n) if j != centre]
        taps = [taps[j] for j in range(n * n) if j != centre]
        depth = init
        if torch.is_grad_enabled() and any(t.requires_grad for t in (weights, init, sparse, anchor_w)):
            # autograd keeps every step's shifted views: a new padded map per step
            for _ in range(steps):
                padded = nnf.pad(depth, (r, r, r, r))
                mixed = tether
                for tap, (dy, dx) in zip(taps, offsets, strict=True):
                    mixed = torch.addcmul(mixed, tap, padded[..., dy : dy + h, dx : dx + w])
                depth = torch.addcmul(anchored, keep, mixed)
            return depth
        # no graph: one padded buffer whose shifted views are made once, refilled in place every step
        padded = nnf.pad(depth, (r, r, r, r))
        interior = padded[..., r : r + h, r : r + w]
        shifted = [padded[..., dy : dy + h, dx : dx + w] for dy, dx in offsets]
        for step in range(steps):
            if step:
                interior.copy_(depth)
            mixed = torch.addcmul(tether, taps[0], shifted[0])
            for tap, view in zip(taps[1:], shifted[1:], strict=True):
                mixed.addcmul_(tap, view)
            depth = torch.addcmul(anchored, keep, mixed)
        return depth

    def forward(
        self,
        features: torch.Tensor,
        init: torch.Tensor,
        sparse: torch.Tensor,
        return_extras: bool = False,
        iterations: int | None = None,
    ) -> torch.Tensor | tuple[torch.Tensor, RefinerExtras]:
        """Refine ``init`` with ``iterations`` (default ``self.iterations``) steps; see the class docstring."""
        self._check(features, init, sparse)
        if iterations is not None:
            chk.int_at_least(iterations, "iterations", 0)
        anchors = (sparse > 0) & torch.isfinite(sparse)
        return self.forward_unchecked(features, init, sparse, anchors, return_extras, iterations)

    def forward_unchecked(self, features: Tensor, init: Tensor, sparse: Tensor, anchors: Tensor,
                          return_extras: bool = False, iterations: int | None = None,
                          ) -> Tensor | tuple[Tensor, RefinerExtras]:  # fmt: skip
        """``forward`` without the input checks, for a caller that checked its inputs (:class:`~oasis_modules.OASISDC`).

        ``anchors`` is the ``(B, 1, H, W)`` bool mask of the pixels of ``sparse`` blended back in (``forward``: its
        positive finite values); ``iterations`` is ``None`` or a checked step count.
        """
        steps = self.iterations if iterations is None else iterations
        work = torch.float64 if init.dtype == torch.float64 else torch.float32
        d0 = init.to(work)
        s = torch.where(anchors, sparse, torch.zeros_like(sparse)).to(work)
        depth = d0
        if steps > 0 or return_extras:
            alpha = self.anchoring(features)
            weights, gates = self.affinity(features)
            if steps > 0:
                depth = self._propagate(weights.to(work), d0, s, alpha.to(work) * anchors.to(work), steps)
        out = depth.clamp(0.0, self.d_max).to(torch.promote_types(init.dtype, torch.float32))
        if return_extras:
            return out, RefinerExtras(gates=gates, alpha=alpha, affinity=weights)
        return out

    def extra_repr(self) -> str:
        return (
            f"feature_channels={self.feature_channels}, kernel_sizes={self.kernel_sizes}, "
            f"iterations={self.iterations}, embed_dim={self.embed_dim}, d_max={self.d_max}"
        )
