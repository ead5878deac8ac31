"""A surrogate for a relative monocular depth model: true depth in, plausibly wrong relative disparity out.

This is a **simulation**, not a network. It lets the demo, the benchmarks and the tests run the whole method without
weights. It reproduces the failure modes that matter to OASIS-DC, each scaled by one ``strength``:

* the output is affine-invariant disparity, with an unknown scale and shift (as Depth Anything and MiDaS);
* a smooth, low-frequency multiplicative distortion (monocular models bend large surfaces);
* a depth-dependent compression of far ranges (a mild power law on disparity);
* blur across depth edges (the map is smoother than the scene);
* thin structures (poles, legs) are lost: a grey opening removes foreground details thinner than a few pixels.

With ``strength=1`` the AbsRel after a least-squares scale-and-shift fit (in disparity, on all valid pixels) is about
0.08 on the synthetic street and indoor scenes, in the range of published zero-shot relative-depth results
(``tests/test_synthetic.py`` checks it).
"""

from __future__ import annotations

import math

import kornia
import torch

from oasis_modules import _checks as chk
from oasis_modules._anchor_rule import check_d_max
from oasis_modules.alignment import align_scale_shift

__all__ = ["SURROGATE_ABSREL", "fitted_absrel", "simulate_relative_depth"]

SURROGATE_ABSREL = 0.08
"""Target AbsRel of :func:`simulate_relative_depth` at ``strength=1`` after a scale-and-shift fit."""

# amplitudes at strength 1, calibrated on street_scene(0..5) and indoor_scene(0..5) (see fitted_absrel)
_WARP = 0.115
_GAMMA = 0.06
_BLUR_SIGMA = 1.5
_OPENING = 2  # half-size of the structuring element in pixels


def _low_frequency_field(shape: tuple[int, int], g: torch.Generator, waves: int = 4) -> torch.Tensor:
    h, w = shape
    yy, xx = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    field = torch.zeros(h, w)
    for _ in range(waves):
        fx, fy = (torch.rand(2, generator=g) * 1.5).tolist()
        ph = 2 * math.pi * torch.rand(1, generator=g).item()
        amp = 0.5 + 0.5 * torch.rand(1, generator=g).item()
        field += amp * torch.cos(2 * math.pi * (fx * xx + fy * yy) + ph)
    return field / math.sqrt(waves / 2)


def simulate_relative_depth(depth: torch.Tensor, strength: float = 1.0, seed: int = 0) -> torch.Tensor:
    """Turn metric depth ``(B, 1, H, W)`` (0 = sky / no surface) into a surrogate relative disparity.

    Args:
        depth: true depth in metres; 0 where there is no surface (its disparity is 0, "infinitely far").
        strength: scales every distortion; 0 gives an exact affine copy of the disparity.
        seed: seed of the random scale, shift and distortion field (one draw per sample).

    Returns:
        ``(B, 1, H, W)`` non-negative relative disparity, larger is closer, with an unknown scale and shift.

    Raises:
        ValueError: if ``strength`` is negative or ``depth`` is not ``(B, 1, H, W)``.

    Examples:
        >>> d = torch.linspace(2, 20, 32 * 48).view(1, 1, 32, 48)
        >>> rel = simulate_relative_depth(d, strength=0.0)
        >>> from oasis_modules import align_scale_shift
        >>> metric, _, _ = align_scale_shift(rel, d, robust=False)
        >>> torch.allclose(metric, d, rtol=1e-3)
        True

    """
    chk.tensor_4d(depth, "depth", 1)
    if not strength >= 0:
        raise ValueError(f"strength must be >= 0, got {strength!r}.")
    g = torch.Generator().manual_seed(seed)
    b, _, h, w = depth.shape
    d = depth.float()
    valid = (d > 0) & torch.isfinite(d)
    disp = torch.where(valid, 1.0 / d.clamp_min(1e-3), torch.zeros_like(d))
    out = []
    for i in range(b):
        x = disp[i : i + 1]
        if strength > 0:
            k = 2 * max(int(round(_OPENING * strength)), 0) + 1
            if k > 1:
                kernel = torch.ones(k, k)
                x = kornia.morphology.opening(x, kernel)
            sigma = _BLUR_SIGMA * strength
            ks = 2 * int(math.ceil(3 * sigma)) + 1
            x = kornia.filters.gaussian_blur2d(x, (ks, ks), (sigma, sigma), border_type="replicate")
            scale_ref = x.amax().clamp_min(1e-6)
            gamma = 1.0 + _GAMMA * strength * (2 * torch.rand(1, generator=g).item() - 1) - _GAMMA * strength
            x = scale_ref * (x / scale_ref).clamp_min(0) ** gamma
            x = x * torch.exp(_WARP * strength * _low_frequency_field((h, w), g)).view(1, 1, h, w)
        a = 10 ** (2 * torch.rand(1, generator=g).item() - 0.5)  # scale in [0.3, 30]
        c = 0.05 * torch.rand(1, generator=g).item() * float(x.amax())
        out.append(a * (x + c))
    return torch.cat(out).clamp_min(0)


def fitted_absrel(relative: torch.Tensor, depth: torch.Tensor, d_max: float | None = None) -> float:
    """AbsRel of ``relative`` against ``depth`` after a least-squares scale and shift in disparity on all valid pixels.

    Valid pixels are ``0 < depth <= d_max``. This is the zero-shot relative-depth protocol the surrogate is
    calibrated with. ``d_max``: ``None`` or a finite number above :data:`~oasis_modules.MIN_DEPTH`.
    """
    d_max = check_d_max(d_max)
    valid = (depth > 0) & torch.isfinite(depth)
    if d_max is not None:
        valid &= depth <= d_max
    metric, _, _ = align_scale_shift(relative, torch.where(valid, depth, torch.zeros_like(depth)), robust=False)
    return float(((metric - depth).abs() / depth.clamp_min(1e-6))[valid].mean())
