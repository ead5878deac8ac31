"""The input pipeline of Depth Anything V2: keep-aspect bicubic resize to multiples of 14, ImageNet normalisation."""

from __future__ import annotations

import math

import torch
from kornia.enhance import normalize
from kornia.geometry.transform import resize

from oasis_modules import _checks as chk

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "PATCH_SIZE", "depth_anything_input_size", "depth_anything_preprocess"]

PATCH_SIZE = 14
"""Side of a DINOv2 patch in pixels: the network's input sides are multiples of it."""

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _to_multiple(x: float, min_val: int) -> int:
    """Round ``x`` to the nearest multiple of 14 (ties to even), going up to the next one if that falls below."""
    y = round(x / PATCH_SIZE) * PATCH_SIZE
    if y < min_val:
        y = math.ceil(x / PATCH_SIZE) * PATCH_SIZE
    return int(y)


def depth_anything_input_size(height: int, width: int, input_size: int = 518) -> tuple[int, int]:
    r"""The size the official Depth Anything V2 pipeline resizes an ``height x width`` image to.

    Both sides are scaled by the same factor :math:`s = \max(n / H, n / W)` (``n = input_size``), so that the
    shorter side becomes ``n``; each scaled side is then rounded to the nearest multiple of 14 and, if that falls
    below ``n``, rounded up instead. Both returned sides are therefore multiples of 14 and at least ``n``.

    Args:
        height: image height in pixels.
        width: image width in pixels.
        input_size: the lower bound ``n`` of both sides (518 in the official code; larger gives finer detail).

    Returns:
        ``(new_height, new_width)``.

    Raises:
        ValueError: if a side is not a positive integer or ``input_size < 14``.

    Examples:
        >>> depth_anything_input_size(375, 1242)  # a KITTI frame
        (518, 1722)
        >>> depth_anything_input_size(480, 640), depth_anything_input_size(518, 518)
        ((518, 686), (518, 518))

    """
    for name, value in (("height", height), ("width", width)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}.")
    n = chk.int_at_least(input_size, "input_size", PATCH_SIZE)
    scale = max(n / height, n / width)
    return _to_multiple(scale * height, n), _to_multiple(scale * width, n)


def depth_anything_preprocess(images: torch.Tensor, input_size: int = 518) -> torch.Tensor:
    r"""Turn RGB images into the network input of Depth Anything V2, as the official ``image2tensor`` does.

    The batch is resized (bicubic, no antialiasing, half-pixel centres) to
    :func:`depth_anything_input_size` of its size, then normalised with the ImageNet statistics:
    :math:`x' = (x - \mu) / \sigma`, :math:`\mu = (0.485, 0.456, 0.406)`, :math:`\sigma = (0.229, 0.224, 0.225)`.
    The resize and the normalisation are Kornia's (:func:`kornia.geometry.transform.resize`,
    :func:`kornia.enhance.normalize`) and run in float32 (float64 for a float64 batch).

    Args:
        images: ``(B, 3, H, W)`` RGB, uint8 or floating in ``[0, 1]``.
        input_size: the lower bound of both network sides (518 in the official code).

    Returns:
        ``(B, 3, H', W')`` normalised images with ``H'`` and ``W'`` multiples of 14, on the device of ``images``.

    Raises:
        TypeError: if ``images`` is not a uint8 or floating tensor.
        ValueError: if it is not ``(B, 3, H, W)``, holds non-finite values or values outside ``[0, 1]``, or
            ``input_size < 14``.

    Shape:
        - images: :math:`(B, 3, H, W)`
        - output: :math:`(B, 3, H', W')`

    Examples:
        >>> x = depth_anything_preprocess(torch.rand(2, 3, 30, 40), input_size=56)
        >>> x.shape
        torch.Size([2, 3, 56, 70])

    """
    x = chk.rgb_images(images)
    n = chk.int_at_least(input_size, "input_size", PATCH_SIZE)
    if x.dtype != torch.float64:
        x = x.float()
    h, w = depth_anything_input_size(int(x.shape[-2]), int(x.shape[-1]), n)
    if (h, w) != tuple(x.shape[-2:]):
        x = resize(x, (h, w), interpolation="bicubic", align_corners=False, antialias=False)
    mean = torch.tensor(IMAGENET_MEAN, dtype=x.dtype, device=x.device)
    std = torch.tensor(IMAGENET_STD, dtype=x.dtype, device=x.device)
    return normalize(x, mean, std)
