"""Crop windows and the camera matrices that go with them: the KITTI bottom-centre crop and the NYU centre crop."""

from __future__ import annotations

import numpy as np

from oasis_modules import _checks as chk

__all__ = ["CROP_MODES", "KITTI_CROP", "NYU_CROP", "NYU_SIZE", "crop_intrinsics", "crop_window", "resize_intrinsics"]

KITTI_CROP = (352, 1216)
"""``(height, width)`` of the KITTI depth-completion crop (the size of ``val_selection_cropped`` and the test set)."""

NYU_SIZE = (240, 320)
"""``(height, width)`` NYUv2 frames are resized to (half of 480x640)."""

NYU_CROP = (228, 304)
"""``(height, width)`` of the NYUv2 centre crop of the resized frames."""

CROP_MODES = ("bottom", "center")


def crop_window(height: int, width: int, size: tuple[int, int], mode: str = "bottom") -> tuple[int, int]:
    r"""The top-left corner ``(top, left)`` of a ``size = (h, w)`` crop of a ``height x width`` image.

    ``mode="bottom"`` is the KITTI convention: the crop touches the bottom edge and is centred horizontally,
    :math:`top = H - h`, :math:`left = \lfloor (W - w) / 2 \rfloor`. ``mode="center"`` centres it both ways,
    :math:`top = \lfloor (H - h) / 2 \rfloor`.

    Args:
        height: image height.
        width: image width.
        size: ``(h, w)`` of the crop.
        mode: ``"bottom"`` or ``"center"``.

    Returns:
        ``(top, left)``, 0-based; the crop is rows ``top .. top + h - 1`` and columns ``left .. left + w - 1``.

    Raises:
        ValueError: if the crop is larger than the image, ``size`` is not two positive integers or ``mode`` unknown.

    Examples:
        >>> crop_window(375, 1242, KITTI_CROP)  # a 2011_09_26 KITTI frame: rows 23..374, columns 13..1228
        (23, 13)
        >>> crop_window(240, 320, NYU_CROP, mode="center")
        (6, 8)

    """
    h, w = chk.size_pair(size, "crop_size")
    if mode not in CROP_MODES:
        raise ValueError(f"crop mode must be one of {CROP_MODES}, got {mode!r}.")
    if h > height or w > width:
        raise ValueError(f"a {w}x{h} (WxH) crop does not fit in a {width}x{height} image.")
    top = height - h if mode == "bottom" else (height - h) // 2
    return top, (width - w) // 2


def crop_intrinsics(K: np.ndarray, top: int, left: int) -> np.ndarray:
    """The camera matrix of a crop whose top-left corner is ``(top, left)``: the principal point moves by it.

    Examples:
        >>> K = np.array([[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]])
        >>> crop_intrinsics(K, 23, 13)[:2, 2].round(4).tolist()
        [596.5593, 149.854]

    """
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 2] -= left
    out[1, 2] -= top
    return out


def resize_intrinsics(K: np.ndarray, scale_y: float, scale_x: float) -> np.ndarray:
    r"""The camera matrix after resizing an image by ``(scale_y, scale_x)`` (new size / old size).

    Pixel centres map as :math:`u' + 0.5 = s_x (u + 0.5)`, the convention of ``cv2.resize`` and of Kornia's
    ``resize(align_corners=False)``: :math:`f'_x = s_x f_x`, :math:`c'_x = s_x (c_x + 0.5) - 0.5` (and the same in y).

    Examples:
        >>> K = np.array([[518.8579, 0, 325.5825], [0, 519.4696, 253.7362], [0, 0, 1]])  # NYUv2, 640x480
        >>> resize_intrinsics(K, 0.5, 0.5).round(4).tolist()
        [[259.429, 0.0, 162.5412], [0.0, 259.7348, 126.6181], [0.0, 0.0, 1.0]]

    """
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 0] *= scale_x
    out[0, 1] *= scale_x
    out[1, 1] *= scale_y
    out[0, 2] = scale_x * (out[0, 2] + 0.5) - 0.5
    out[1, 2] = scale_y * (out[1, 2] + 0.5) - 0.5
    return out
