"""The alignment's computation: the robust per-sample scale-and-shift fit of a relative map to the anchors.

:func:`align` is what :func:`~oasis_modules.align_scale_shift` runs once its inputs are checked, and what the prior
and the model run on the inputs they checked themselves; :func:`host_checks` holds the sync-free path's value checks
in one host read.
"""

from __future__ import annotations

import torch

from oasis_modules._anchor_rule import MIN_DEPTH, masked_not_finite, valid_anchors
from oasis_modules._checks import compute_dtype, not_finite_error

FAR_FACTOR = 10.0  # without d_max, depth is capped at this multiple of the farthest anchor
_ROBUST_STEPS = 12
_L1_STEPS = 4  # the first steps: an L1 start, with residuals floored at _L1_FLOOR robust standard deviations
_L1_FLOOR = 0.1
_CAUCHY_C = 2.385  # 95% efficiency of the Cauchy estimator under Gaussian noise
_MAD_TO_SIGMA = 1.4826  # median |residual| -> standard deviation under Gaussian noise
_MEDIAN_BANDWIDTH = 0.03  # of the smoothed median, relative to the previous step's median |residual|
_MEDIAN_NEWTON_STEPS = 2
_SHOWN_SAMPLES = 4  # samples explained in a "needs at least 2 anchors" error


def _weighted_fit(x: torch.Tensor, y: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted least squares ``y ~ a x + b`` per row of ``(B, N)`` tensors; zero-weight entries are ignored."""
    sw = w.sum(1).clamp_min(torch.finfo(x.dtype).tiny)
    mx = (w * x).sum(1) / sw
    my = (w * y).sum(1) / sw
    dx = x - mx[:, None]
    dy = y - my[:, None]
    var = (w * dx * dx).sum(1)
    cov = (w * dx * dy).sum(1)
    # A sample whose anchors all see the same relative value has no defined scale: fit a constant.
    degenerate = var <= torch.finfo(x.dtype).eps * (w * x * x).sum(1).clamp_min(torch.finfo(x.dtype).tiny)
    a = torch.where(degenerate, torch.zeros_like(var), cov / torch.where(degenerate, torch.ones_like(var), var))
    return a, my - a * mx


def _moment_fit(moments: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_weighted_fit` from the rows ``[1, x, y, x^2, x y]`` ``(B, 5, N)`` of centred ``x, y``.

    One matrix product gives the five weighted sums, so a reweighting step costs a handful of operations; ``x`` and
    ``y`` are centred beforehand so that the sums do not cancel.
    """
    tiny = torch.finfo(moments.dtype).tiny
    s = torch.bmm(moments, w.unsqueeze(2)).squeeze(2)  # (B, 5); faster on the CPU than (B, 1, N) @ (B, N, 5)
    s0 = s[:, 0].clamp_min(tiny)
    # s0 * [sum w x^2, sum w x y] - sum w x * [sum w x, sum w y] = s0^2 * [var, cov]
    var_cov = torch.addcmul(s0[:, None] * s[:, 3:5], s[:, 1:2], s[:, 1:3], value=-1.0)
    var, cov = var_cov.unbind(1)
    # a constant x has xc = 0 exactly, so var = cov = 0 and a = 0 (the final fit treats near-constant x exactly)
    a = cov / var.clamp_min(tiny)
    return a, torch.addcmul(s[:, 2], a, s[:, 1], value=-1.0) / s0


def _pack_anchors(
    rel: torch.Tensor, s: torch.Tensor, valid: torch.Tensor, n: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gather the anchors of every row of ``(B, HW)`` into ``(B, n)`` arrays; the padding has ``valid = False``."""
    b = rel.shape[0]
    pos = valid.cumsum(1) - 1
    pos = torch.where(valid, pos, torch.full_like(pos, n))  # non-anchors go to a spill column, dropped below
    x = rel.new_zeros(b, n + 1).scatter_(1, pos, rel)[:, :n]
    y = rel.new_ones(b, n + 1).scatter_(1, pos, torch.where(valid, s, torch.ones_like(s)))[:, :n]
    counts = valid.sum(1, keepdim=True)
    packed_valid = torch.arange(n, device=rel.device).view(1, -1) < counts
    return x, torch.where(packed_valid, y, torch.ones_like(y)), packed_valid


def _farthest(s: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    return torch.where(anchors, s, torch.zeros_like(s)).flatten(1).amax(1)


def _smoothed_median(
    res: torch.Tensor,
    valid: torch.Tensor,
    padding: torch.Tensor,
    previous: torch.Tensor | None,
    min_bandwidth: torch.Tensor,
) -> torch.Tensor:
    """A smooth median of ``|res|`` over the valid entries of every row of ``(B, N)``, as ``(B, 1)``.

    The root ``t`` of ``mean_i sigmoid((t - |res_i|) / h) = 1/2`` (the median of the logistic-smoothed empirical
    distribution), by Newton steps from the exact median, each clamped to ``[-h, h]``. The exact median is piecewise
    linear and passes its whole derivative to the one residual it selects; after the Newton steps the result depends
    on it only to second order and spreads its derivative over the residuals within a few ``h`` of it. ``h`` is
    ``_MEDIAN_BANDWIDTH`` times ``previous`` (the previous step's smoothed median, itself smooth) or, without it,
    times the exact median; at least ``min_bandwidth``. ``padding`` is 0 at the valid entries and huge elsewhere.
    """
    tiny = torch.finfo(res.dtype).tiny
    r = res.abs()
    t = torch.where(valid, r, float("nan")).nanmedian(dim=1, keepdim=True).values
    h = (_MEDIAN_BANDWIDTH * (t if previous is None else previous)).clamp_min(min_bandwidth)
    r_h = r / h + padding  # the padding far beyond every t / h: its sigmoid and the sigmoid's derivative are exactly 0
    half = 0.5 * valid.sum(1, keepdim=True).to(res.dtype)
    for _ in range(_MEDIAN_NEWTON_STEPS):
        p = torch.sigmoid(t / h - r_h)
        s1 = p.sum(1, keepdim=True)
        # Newton: (cdf - 1/2) / density = h (sum p - n/2) / sum p (1 - p)
        t = t - h * ((s1 - half) / (s1 - (p * p).sum(1, keepdim=True)).clamp_min(tiny)).clamp(-1.0, 1.0)
    return t


def _robust_weights(x: torch.Tensor, y: torch.Tensor, w0: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """IRLS weights of the packed anchors ``(B, N)``: an L1 start, then Cauchy weights on MAD-normalised residuals.

    The robust standard deviation is ``1.4826`` times a smoothed median of ``|residual|`` (:func:`_smoothed_median`);
    the L1 steps floor ``|residual|`` at ``_L1_FLOOR`` of it, so that their weights and the derivatives of the weights
    stay bounded (``docs/poisson.md``). Every step is an out-of-place torch operation on ``(B, N)`` arrays, so when
    ``x`` or ``y`` requires grad autograd records the unrolled iteration and the weights carry their exact derivative
    (of one side at the kinks of the floors and clamps); otherwise no graph is built. The loop reads nothing on the
    host.
    """
    tiny = torch.finfo(x.dtype).tiny
    y_size = torch.where(valid, y.abs(), 0.0).amax(1, keepdim=True)  # over the anchors: not the padding
    floor = (1e-6 * y_size).clamp_min(tiny)  # of |residual|, in the L1 start
    sigma_floor = (1e-9 * y_size).clamp_min(tiny)  # of the Cauchy scale
    n_valid = w0.sum(1, keepdim=True)
    # the mean kept within the anchors' range: a constant x then gives xc = 0 exactly, hence a = 0 and no gradient
    # through the slope, rather than a slope fitted to the rounding error of the mean
    x_lo = torch.where(valid, x, torch.inf).amin(1, keepdim=True)
    x_hi = torch.where(valid, x, -torch.inf).amax(1, keepdim=True)
    xc = (x - ((w0 * x).sum(1, keepdim=True) / n_valid).clamp(x_lo, x_hi)) * w0
    yc = (y - (w0 * y).sum(1, keepdim=True) / n_valid) * w0
    moments = torch.stack([w0, xc, yc, xc * xc, xc * yc], 1)
    padding = torch.zeros_like(x).masked_fill(~valid, torch.finfo(x.dtype).max / 4)
    w = w0
    median = None
    for step in range(_ROBUST_STEPS):
        a, c = _moment_fit(moments, w)
        res = yc - torch.addcmul(c[:, None], a[:, None], xc)
        median = _smoothed_median(res, valid, padding, median, _MEDIAN_BANDWIDTH * sigma_floor)
        sigma = _MAD_TO_SIGMA * median
        if step < _L1_STEPS:  # L1 start (Huber with a threshold of 0.1 sigma): robust, bounded weights
            w = w0 / res.abs().clamp_min(torch.maximum(_L1_FLOOR * sigma, floor))
        else:
            cauchy = (_CAUCHY_C * sigma).clamp_min(_CAUCHY_C * sigma_floor)
            w = w0 / (res / cauchy).square().add(1.0)
    return w


def _rejected(s: torch.Tensor, mask: torch.Tensor | None, d_max: float | None) -> str:
    """Why the present (nonzero) values of one sample's ``sparse`` are not anchors, as counts (host reads: an error)."""
    s = s.detach()
    present = s != 0  # 0 is "missing" by convention; NaN != 0
    finite = torch.isfinite(s)
    reasons = [
        ((present & ~finite), "not finite"),
        ((finite & (s < 0)), "negative"),
        ((finite & (s > 0) & (s <= MIN_DEPTH)), f"at or below MIN_DEPTH={MIN_DEPTH:g} m"),
    ]
    ok = finite & (s > MIN_DEPTH)
    if d_max is not None:
        reasons.append((ok & (s > d_max), f"above d_max={d_max:g}"))
        ok = ok & (s <= d_max)
    if mask is not None:
        reasons.append((ok & ~mask, "outside mask (or refused by anchor_filter)"))
    n_present = int(present.sum())
    if n_present == 0:
        return "sparse holds no nonzero value (0 is missing)"
    counts = [(int(m.sum()), why) for m, why in reasons]
    shown = ", ".join(f"{n} {why}" for n, why in counts if n)
    if not shown:  # every present value is an anchor: there are just too few of them
        return f"its {n_present} nonzero sparse value(s) are all anchors, too few"
    if d_max is not None and any(why.startswith("above") and n == n_present for n, why in counts):
        shown += " (is d_max, or the depth unit of sparse, wrong?)"
    return f"of {n_present} nonzero sparse value(s): {shown}"


def _few_anchors_error(
    few: list[int], counts: list[int], s: torch.Tensor, mask: torch.Tensor | None, d_max: float | None
) -> ValueError:
    """The error for samples with fewer than 2 anchors, saying why their sparse values were rejected."""
    why = "; ".join(
        f"sample {i}: {_rejected(s[i], None if mask is None else mask[i], d_max)}" for i in few[:_SHOWN_SAMPLES]
    )
    more = f"; and {len(few) - _SHOWN_SAMPLES} more sample(s)" if len(few) > _SHOWN_SAMPLES else ""
    return ValueError(
        f"align_scale_shift needs at least 2 anchors per sample; sample(s) {few} have {counts} (an anchor is a "
        f"finite sparse value in (MIN_DEPTH, d_max]). {why}{more}."
    )


def to_metric(fitted: torch.Tensor, far: torch.Tensor | float, space: str) -> torch.Tensor:
    """Metric depth from the fitted map: ``1 / fitted`` (disparity) or ``fitted`` (depth), in ``[MIN_DEPTH, far]``."""
    if not isinstance(far, torch.Tensor):
        far = torch.full_like(fitted, far)
    metric = 1.0 / torch.maximum(fitted, 1.0 / far) if space == "disparity" else torch.minimum(fitted, far)
    return metric.clamp_min(MIN_DEPTH)


def _range(rel: torch.Tensor, anchors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per sample ``(B,)``: the mid-range and half-range of ``rel`` over the anchors, and whether it is constant."""
    r = rel.detach()
    inf = torch.tensor(float("inf"), dtype=r.dtype, device=r.device)
    lo = torch.where(anchors, r, inf).amin((1, 2, 3))
    hi = torch.where(anchors, r, -inf).amax((1, 2, 3))
    centre, half = lo / 2 + hi / 2, hi / 2 - lo / 2
    return centre, half, half <= torch.finfo(r.dtype).eps * torch.maximum(lo.abs(), hi.abs())


def _constant_error(samples: list[int], values: list[float]) -> ValueError:
    return ValueError(
        f"relative is constant over the anchors of sample(s) {samples} (value {values}): a map without variation "
        "carries no depth to align; use oasis_modules.baselines.laplace_fill for a completion without a guide."
    )


def _power_of_two(rel: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """Per sample, two factors ``(2, B, 1, 1, 1)`` whose product is ``2**-e``, ``2**(e-1) <= max |rel| < 2**e``.

    Multiplying by it is exact (a power of two; a subnormal scaled up keeps every bit) and brings the anchors' largest
    magnitude into ``[0.5, 1)``, so the range of a map scaled by 1e-40 (subnormal in float32) or 1e38 is a normal
    number. The maximum is over the anchors (a factor of 1 without any); two factors, applied in turn, because
    ``2**149`` alone overflows float32.
    """
    b = rel.shape[0]
    r = rel.detach()
    top = torch.where(anchors, r.abs(), torch.zeros_like(r)).amax((1, 2, 3))
    top = torch.where(torch.isfinite(top), top, torch.zeros_like(top))
    e = torch.frexp(top).exponent.to(torch.int64)  # frexp(0) = (0, 0): a factor of 1
    first = torch.div(-e, 2, rounding_mode="floor")
    one = torch.ones(b, dtype=r.dtype, device=r.device)
    return torch.stack([torch.ldexp(one, first), torch.ldexp(one, -e - first)]).view(2, b, 1, 1, 1)


def _normalised(rel: torch.Tensor, anchors: torch.Tensor, sync_free: bool) -> tuple[torch.Tensor, ...]:
    """``(p rel - c) / k`` per sample: ``p`` a power of two, ``c`` and ``k`` the mid-range and half-range of ``p rel``.

    The fit is affine-invariant, so this changes nothing but the range of the numbers it works with: any finite
    nonzero scale of the map (1e38, 1e-30, a subnormal 1e-40) aligns like the unscaled one. ``p`` (exact:
    :func:`_power_of_two`) brings the anchors' largest magnitude into ``[0.5, 1)`` first, so that the half-range is a
    normal number even where the map's is not. ``p``, ``c`` and ``k`` carry no gradient (the result does not depend
    on them). A map that is constant over a sample's anchors has nothing to align: the default path raises; the
    sync-free path (no host read) gives that sample a zero map, so its fit is the constant one, the mean anchor.

    Returns:
        ``(normalised, c / k, k / p)``: the map and, per sample ``(B,)``, the ratio of its mid-range to its half-range
        and the half-range in the units of ``rel`` as given (0 where ``1 / p`` underflows, for a subnormal map; the
        map itself does not).

    """
    b = rel.shape[0]
    factors = _power_of_two(rel, anchors)
    rel = rel * factors[0] * factors[1]
    p = factors[0].view(b) * factors[1].view(b)  # may overflow: only the returned k / p uses it
    centre, half, constant = _range(rel, anchors)
    if not sync_free and bool(constant.any()):
        idx = constant.nonzero().flatten().tolist()
        raise _constant_error(idx, [float(centre[i] / factors[0].view(b)[i] / factors[1].view(b)[i]) for i in idx])
    tiny = torch.finfo(rel.dtype).tiny
    ok = torch.isfinite(half) & (half > tiny) & ~constant
    centre = torch.where(ok, centre, torch.zeros_like(centre)).view(b, 1, 1, 1)
    half = torch.where(ok, half, torch.full_like(half, float("inf"))).view(b, 1, 1, 1)
    return (rel - centre) / half, centre.view(b) / half.view(b), half.view(b) / p


def host_checks(rel: torch.Tensor, s: torch.Tensor, mask: torch.Tensor | None, d_max: float | None = None) -> None:
    """The value checks of ``sync_free=True``, all in one host read, raising the default path's errors in its order.

    A finite ``relative``; ``sparse`` finite under ``mask``; at least 2 anchors per sample; a ``relative`` that is not
    constant over them.
    """
    anchors = valid_anchors(s, mask, d_max)
    zero = torch.zeros((), dtype=torch.int64, device=rel.device)
    bad_mask = zero if mask is None else (mask & ~torch.isfinite(s)).sum()
    counts, constant, centre = anchor_flags(rel, anchors)
    flags = torch.cat([torch.stack([(~torch.isfinite(rel)).sum(), bad_mask]), counts, constant])
    bad_rel, n_mask, *rest = flags.tolist()  # the one host read
    if bad_rel:
        raise not_finite_error("relative", bad_rel)
    if n_mask:
        raise masked_not_finite(n_mask)
    raise_for_anchor_flags(rest, centre, s, mask, d_max)


def anchor_flags(rel: torch.Tensor, anchors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per sample ``(B,)`` on the device: the anchor count, whether ``rel`` is constant over them (as a count), and
    the mid-range of ``rel`` over them (read only to word the error). No host read.
    """  # noqa: D205
    counts = anchors.flatten(1).sum(1)
    factors = _power_of_two(rel, anchors)  # as _normalised: the range of a subnormal map is not rounded away
    centre, _, constant = _range(rel * factors[0] * factors[1], anchors)
    centre = centre / factors[0].flatten() / factors[1].flatten()
    return counts, constant.to(counts.dtype), centre


def raise_for_anchor_flags(
    flags: list[int], centre: torch.Tensor, s: torch.Tensor, mask: torch.Tensor | None, d_max: float | None
) -> None:
    """The alignment's errors from the flags of :func:`anchor_flags` read on the host (counts, then constants).

    Raises:
        ValueError: for a sample with fewer than 2 anchors, then for a ``relative`` constant over a sample's anchors.

    """
    per_sample, flat = flags[: len(flags) // 2], flags[len(flags) // 2 :]
    few = [i for i, c in enumerate(per_sample) if c < 2]
    if few:
        raise _few_anchors_error(few, [per_sample[i] for i in few], s, mask, d_max)
    if any(flat):
        idx = [i for i, c in enumerate(flat) if c]
        raise _constant_error(idx, [float(centre[i]) for i in idx])


def align(
    relative: torch.Tensor,
    sparse: torch.Tensor,
    anchors: torch.Tensor,
    mask: torch.Tensor | None,
    *,
    space: str,
    robust: bool,
    d_max: float | None,
    sync_free: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(metric, scale, shift)`` of :func:`~oasis_modules.align_scale_shift` from checked inputs and their anchors.

    ``anchors`` is the anchor rule applied to ``sparse`` within ``mask`` (``mask`` only words the error of a sample
    with fewer than 2 anchors, which the default path raises; it reads the anchor counts on the host anyway to pack
    them). ``space`` and ``d_max`` are checked, ``relative`` is finite.
    """
    work = compute_dtype(relative, sparse)  # computed and returned in it
    rel = relative.to(work)
    s = sparse.to(work)
    b = rel.shape[0]
    if sync_free:
        rel, centre_ratio, half = _normalised(rel, anchors, sync_free)
        valid = anchors.flatten(1)
        x = torch.where(valid, rel.flatten(1), 0.0)  # what the packing pads with, but in place
        y = torch.where(valid, s.flatten(1), 1.0)
    else:
        counts = anchors.flatten(1).sum(1)
        few = (counts < 2).nonzero().flatten().tolist()
        if few:
            raise _few_anchors_error(few, [int(counts[i]) for i in few], s, mask, d_max)
        rel, centre_ratio, half = _normalised(rel, anchors, sync_free)
        x, y, valid = _pack_anchors(rel.flatten(1), s.flatten(1), anchors.flatten(1), int(counts.max()))
    if space == "disparity":
        y = 1.0 / y
    w0 = valid.to(work)
    scale, shift = _weighted_fit(x, y, _robust_weights(x, y, w0, valid) if robust else w0)
    far = _farthest(s, anchors) * FAR_FACTOR if d_max is None else rel.new_full((b,), float(d_max))
    far = far.view(b, 1, 1, 1)
    metric = to_metric(scale.view(b, 1, 1, 1) * rel + shift.view(b, 1, 1, 1), far, space)
    # the fit's scale and shift in the units of the relative map as given
    scale, shift = scale / half, shift - scale * centre_ratio
    return metric.to(work), scale.to(work), shift.to(work)
