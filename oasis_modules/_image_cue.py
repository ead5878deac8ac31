"""The anchor filter's image cue (``oasis_modules.anchors``; ``docs/anchors.md``, "The image cue").

Where the geometric votes of :func:`~oasis_modules.trusted_anchors` would drop a point, the image decides which
surface the camera sees at its pixel: the colour there against the background's, read just past the see-through
band, and against the mean colour of the nearer voters. Everything here is a tensor operation with Python constants:
given an image on the map's device, no host read and no host-to-device copy, so it stays capturable in a CUDA graph
(the range check of :func:`check_image` reads once, and never while compiling or capturing).
"""

from __future__ import annotations

import torch

from oasis_modules import _checks as chk
from oasis_modules import _policy

IMAGE_CHANNELS = (1, 3)
"""The images the cue reads: grey or RGB."""

_COLOUR_BLUR = 3
"""The image cue's box filter, pixels: the area a return hit (the beam's 2 mrad are 1.4 px at 721.5 px)."""

_COLOUR_MARGIN = 2.0
"""How far beyond the see-through band the image cue reads the background, pixels: the footprint rounded up."""


def check_image(image: object, sparse: torch.Tensor) -> torch.Tensor:
    """``image`` as a float ``(B, 3, H, W)`` RGB or ``(B, 1, H, W)`` grey tensor on the grid of ``sparse``."""
    if not isinstance(image, torch.Tensor) or not image.is_floating_point():
        kind = f"a {image.dtype} tensor" if isinstance(image, torch.Tensor) else type(image).__name__
        raise TypeError(f"image must be a floating (B, 3, H, W) tensor in [0, 1] (or None), got {kind}.")
    b, _, h, w = sparse.shape
    if image.ndim != 4 or image.shape[1] not in IMAGE_CHANNELS or tuple(image.shape) != (b, image.shape[1], h, w):
        raise ValueError(f"image must have shape ({b}, 3, {h}, {w}) (or one channel) like sparse, got "
                         f"{tuple(image.shape)}; without the image cue: image=None or use_image=False.")  # fmt: skip
    if _policy.host_reads_allowed(image.device):  # the range rule of every image the package takes (one host read)
        outside = int(chk.outside_unit_range(image))
        if outside:
            raise chk.unit_range_error("image", image, outside)
    return image


def lab_colours(image: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """The image cue's colours, on ``like``'s device and dtype: CIE Lab (D65) of the box-filtered sRGB, grey: 100 x.

    kornia's ``box_blur`` (reflect border) and ``rgb_to_lab`` formulae, written out with Python constants: kornia
    builds its matrix and white point with ``torch.tensor`` on every call (a host-to-device copy on CUDA, which a CUDA
    graph cannot capture) and may read a value back in ``box_blur``. The tests compare with kornia's functions.
    """
    x = image.detach().to(like.device, like.dtype)
    k = _COLOUR_BLUR // 2
    if k:
        mode = "reflect" if min(x.shape[-2:]) > k else "replicate"
        x = torch.nn.functional.avg_pool2d(torch.nn.functional.pad(x, (k, k, k, k), mode=mode), _COLOUR_BLUR, 1)
    if x.shape[1] == 1:
        return 100.0 * x
    x = torch.where(x > 0.04045, ((x + 0.055).clamp_min(0.0) / 1.055) ** 2.4, x / 12.92)  # linear RGB
    r, g, b = x[:, 0:1], x[:, 1:2], x[:, 2:3]
    xyz = ((0.412453 * r + 0.357580 * g + 0.180423 * b) / 0.95047, 0.212671 * r + 0.715160 * g + 0.072169 * b,
           (0.019334 * r + 0.119193 * g + 0.950227 * b) / 1.08883)  # fmt: skip
    fx, fy, fz = (torch.where(t > 0.008856, t.clamp_min(0.008856) ** (1 / 3), 7.787 * t + 4 / 29) for t in xyz)
    return torch.cat([116.0 * fy - 16.0, 500.0 * (fx - fy), 200.0 * (fy - fz)], dim=1)


def looks_like_background(
    lab: torch.Tensor, voted: torch.Tensor, votes: torch.Tensor, z_near: torch.Tensor, zq: torch.Tensor, geometry: tuple
) -> torch.Tensor:
    """Where q's colour is nearer the colour beyond its see-through band than its voters' mean colour (bool)."""
    scale, gx, gy, bz, u, v = geometry
    h, w = lab.shape[-2:]
    has = votes > 0
    z_n = torch.where(has, z_near, zq)  # the nearest vote gives the widest band; none: a band of 0 (not used)
    band = scale * (zq - z_n) / ((zq - bz).clamp_min(1e-6) * z_n)
    step = (band + _COLOUR_MARGIN) / scale.clamp_min(1e-12)  # along g, from p_q past r
    x = (u + step * gx) * (2.0 / max(w - 1, 1)) - 1.0
    y = (v + step * gy) * (2.0 / max(h - 1, 1)) - 1.0
    grid = torch.stack(torch.broadcast_tensors(x, y), dim=-1)[:, 0]
    beyond = torch.nn.functional.grid_sample(lab, grid, mode="bilinear", padding_mode="border", align_corners=True)
    mean_voter = voted / votes.clamp_min(1).to(lab.dtype)
    # squared distances, summed over the channels (a norm over dim 1 is 40x slower on the CPU)
    return (beyond - lab).square().sum(1, keepdim=True) < (mean_voter - lab).square().sum(1, keepdim=True)
