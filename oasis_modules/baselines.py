"""Classical, guide-free depth completion baselines: nearest-neighbour, Laplace (harmonic) and morphological fills.

They are the yardsticks the demo and the benchmarks compare the Poisson prior and OASIS-DC against. None of them
looks at the image or a monocular map.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from oasis_modules import _policy
from oasis_modules._anchor_rule import anchor_mask, check_samples_have_anchors
from oasis_modules._checks import check_depth_map, compute_dtype
from oasis_modules._multigrid import MultigridHierarchy
from oasis_modules._pcg import pcg_solve
from oasis_modules._poisson_solve import neighbour_sum

__all__ = ["laplace_fill", "morphological_fill", "nearest_fill"]


def nearest_fill(sparse: torch.Tensor) -> torch.Tensor:
    """Give every pixel the value of its nearest valid sparse pixel (Euclidean distance).

    Args:
        sparse: ``(B, 1, H, W)`` metres, 0 / negative / non-finite = missing.

    Returns:
        ``(B, 1, H, W)`` dense depth, on the input's device, in its dtype (at least float32).

    Raises:
        ValueError: if a sample has no valid pixel.

    Examples:
        >>> s = torch.zeros(1, 1, 4, 5)
        >>> s[0, 0, 0, 0], s[0, 0, 3, 4] = 1.0, 2.0
        >>> nearest_fill(s)[0, 0].tolist()[1]
        [1.0, 1.0, 1.0, 2.0, 2.0]

    """
    check_depth_map(sparse, "sparse", min_size=1)
    anchors = anchor_mask(sparse)
    check_samples_have_anchors(anchors, "nearest_fill")
    values = torch.where(anchors, sparse, torch.zeros_like(sparse)).detach().cpu().float().numpy()
    masks = anchors.cpu().numpy()
    out = np.empty_like(values)
    for b in range(values.shape[0]):
        src = (~masks[b, 0]).astype(np.uint8)  # zeros at the anchors
        _, labels = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
        ys, xs = np.nonzero(masks[b, 0])
        # labels number the zero pixels in scan order, which is the order np.nonzero returns them in
        lut = np.concatenate([[0.0], values[b, 0][ys, xs]]).astype(np.float32)
        out[b, 0] = lut[labels]
    return torch.from_numpy(out).to(device=sparse.device, dtype=compute_dtype(sparse))


def laplace_fill(sparse: torch.Tensor, *, tol: float = 1e-6, max_iter: int = 500) -> torch.Tensor:
    r"""Harmonic interpolation of the sparse depth: :math:`\Delta P = 0` off the anchors, free image border.

    This is the Poisson prior without a guide (its gradients are zero) and with a natural (Neumann) boundary instead of
    the guide on the border, solved by the same multigrid-preconditioned CG.

    Args:
        sparse: ``(B, 1, H, W)`` metres, 0 / negative / non-finite = missing.
        tol: relative residual.
        max_iter: iteration cap.

    Returns:
        ``(B, 1, H, W)`` dense depth, equal to ``sparse`` at the anchors.

    Raises:
        ValueError: if a sample has no valid pixel.

    Examples:
        >>> s = torch.zeros(1, 1, 3, 5)
        >>> s[:, :, :, 0], s[:, :, :, 4] = 1.0, 3.0
        >>> laplace_fill(s)[0, 0, 1].round(decimals=4).tolist()
        [1.0, 1.5, 2.0, 2.5, 3.0]

    """
    check_depth_map(sparse, "sparse", min_size=1)
    anchors = anchor_mask(sparse)
    check_samples_have_anchors(anchors, "laplace_fill")
    work = torch.float64 if sparse.dtype == torch.float64 else torch.float32
    s = torch.where(anchors, sparse.to(work), torch.zeros((), dtype=work, device=sparse.device))
    unknown = ~anchors
    rhs = torch.where(unknown, neighbour_sum(s), torch.zeros_like(s))
    with torch.no_grad():
        hierarchy = MultigridHierarchy(unknown[:, 0], work, free_border=True)
        res = pcg_solve(hierarchy, rhs[:, 0], tol, max_iter, _policy.check_every(sparse.device))
    return torch.where(anchors, s, res.x.unsqueeze(1)).to(compute_dtype(sparse))


def morphological_fill(sparse: torch.Tensor, d_max: float = 100.0, extend_top: bool = True) -> torch.Tensor:
    """A classical morphological completion in the style of IP-Basic (Ku et al., 2018), written from its description.

    Depth is inverted (``d_max - d``) so that dilation favours near returns; then a 5x5 diamond dilation, a 5x5
    closing, a 7x7 dilation of the remaining small holes, an optional extension of each column's top value to the
    top of the image, a 31x31 dilation for the large holes, a 5x5 median and a 5x5 Gaussian blur that keep the valid
    pixels, and the inversion back.

    Args:
        sparse: ``(B, 1, H, W)`` metres, 0 / negative / non-finite = missing.
        d_max: the inversion constant, at least the largest depth.
        extend_top: fill each column above its top-most value with that value (LiDAR has no returns up there).

    Returns:
        ``(B, 1, H, W)`` dense depth (pixels no step could reach keep 0).

    Examples:
        >>> s = torch.zeros(1, 1, 20, 20)
        >>> s[0, 0, ::4, ::4] = 5.0
        >>> bool((morphological_fill(s) == 5.0).all())
        True

    """
    check_depth_map(sparse, "sparse", min_size=1)
    anchors = anchor_mask(sparse)
    values = torch.where(anchors, sparse, torch.zeros_like(sparse)).detach().cpu().float().numpy()
    diamond = np.array([[0, 0, 1, 0, 0], [0, 1, 1, 1, 0], [1, 1, 1, 1, 1], [0, 1, 1, 1, 0], [0, 0, 1, 0, 0]], np.uint8)
    out = np.empty_like(values)
    for b in range(values.shape[0]):
        d = values[b, 0].copy()
        valid = d > 0.1
        d[valid] = d_max - d[valid]
        d = cv2.dilate(d, diamond)
        d = cv2.morphologyEx(d, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
        holes = d < 0.1
        d[holes] = cv2.dilate(d, np.ones((7, 7), np.uint8))[holes]
        if extend_top:
            has = d > 0.1
            top = np.where(has.any(0), has.argmax(0), d.shape[0])
            for col in np.nonzero(top < d.shape[0])[0]:
                d[: top[col], col] = d[top[col], col]
        holes = d < 0.1
        d[holes] = cv2.dilate(d, np.ones((31, 31), np.uint8))[holes]
        valid = d > 0.1
        med = cv2.medianBlur(d.astype(np.float32), 5)
        d[valid] = med[valid]
        blur = cv2.GaussianBlur(d, (5, 5), 0)
        d[valid] = blur[valid]
        valid = d > 0.1
        d[valid] = d_max - d[valid]
        d[~valid] = 0.0
        out[b, 0] = d
    return torch.from_numpy(out).to(device=sparse.device, dtype=compute_dtype(sparse))
