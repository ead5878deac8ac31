r"""Beam labels of a projected spinning-LiDAR depth map, and line subsampling (64 to 32 or 16 beams).

KITTI's ``velodyne_raw`` maps are one Velodyne HDL-64E sweep projected into the camera. To emulate a sensor with
fewer beams, every point is given the index of its laser ("beam label", 0 = the highest beam seen in the image) and
only every second (32 beams) or fourth (16 beams) label is kept.

The label comes from the point's elevation angle in the LiDAR frame. Each pixel ``(u, v)`` with depth ``z`` is
back-projected with ``K``, moved into the LiDAR frame with the inverse of ``lidar_to_camera``, and its elevation is
measured from the height of the laser emitters, not the sensor origin: the HDL-64E reports points in a frame whose
origin lies about 0.2 m below its upper block of lasers and 0.12 m below its lower block, so measured from the
origin one laser's elevation drifts by up to a degree with range (more than the 1/3 degree between lasers).
With the emitter heights, a laser's elevation is constant to 0.002 degrees (fitted on raw KITTI scans), and the
elevations of all the points of a frame form one sharp peak per laser. The peaks of a smoothed histogram are the
beams; each point takes the label of the nearest peak.
"""

from __future__ import annotations

import math

import torch
from kornia.core.check import KORNIA_CHECK_SHAPE
from kornia.filters import get_gaussian_kernel1d
from torch.nn.functional import conv1d, pad

__all__ = [
    "HDL64E_BLOCK_BOUNDARY",
    "HDL64E_EMITTER_HEIGHTS",
    "HDL64E_MIN_SEPARATION",
    "VELODYNE_TO_CAMERA_AXES",
    "beam_labels",
    "lidar_elevations",
    "subsample_lidar_lines",
]

HDL64E_EMITTER_HEIGHTS = (0.205, 0.12)
"""Heights (metres) of the HDL-64E's upper and lower laser blocks above its reporting origin, fitted on KITTI scans."""

HDL64E_BLOCK_BOUNDARY = -8.55
"""Elevation (degrees) between the HDL-64E's upper block (+2 to -8.3) and lower block (-8.8 and below)."""

VELODYNE_TO_CAMERA_AXES = torch.tensor(
    [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]], dtype=torch.float64
)
"""``lidar_to_camera`` of a LiDAR at the camera centre: LiDAR axes x forward, y left, z up; camera x right, y down."""

_BIN = 0.01  # degrees: histogram bin
_SIGMA = 0.03  # degrees: histogram smoothing, above the 0.04 degree rounding of a pixel row at f = 720 px
HDL64E_MIN_SEPARATION = (0.12, 0.3)
"""Smallest elevation gap (degrees) between two beams of the upper and of the lower block (measured: 0.18 and 0.39).

Two histogram peaks closer than this are one beam: KITTI's HDL-64E has two lasers 0.03 degrees apart near -8.3, and
the lower block's near-range road points of ``velodyne_raw`` maps sometimes split one beam into two peaks 0.17 apart.
"""
_MIN_PEAK = 0.02  # a peak lower than this fraction of the highest one is noise between beams


def _check(sparse: torch.Tensor, K: torch.Tensor, lidar_to_camera: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
    if not isinstance(sparse, torch.Tensor) or not sparse.is_floating_point():
        raise TypeError(f"sparse must be a floating torch.Tensor of shape (1, H, W) or (H, W), got {sparse!r:.80}.")
    if sparse.ndim == 3:
        msg = f"sparse must be (1, H, W) or (H, W), got {tuple(sparse.shape)}"
        KORNIA_CHECK_SHAPE(sparse, ["1", "H", "W"], msg=msg)
    elif sparse.ndim != 2:
        raise ValueError(f"sparse must be (1, H, W) or (H, W), got shape {tuple(sparse.shape)}.")
    K = torch.as_tensor(K, dtype=torch.float64)
    if K.shape != (3, 3) or not bool(torch.isfinite(K).all()) or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"K must be a finite (3, 3) camera matrix with fx, fy > 0, got {K.tolist()}.")
    T = VELODYNE_TO_CAMERA_AXES if lidar_to_camera is None else torch.as_tensor(lidar_to_camera, dtype=torch.float64)
    if T.shape != (4, 4) or not bool(torch.isfinite(T).all()):
        raise ValueError(f"lidar_to_camera must be a finite (4, 4) rigid transform, got shape {tuple(T.shape)}.")
    R = T[:3, :3]
    if not torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-3):
        raise ValueError(f"lidar_to_camera's rotation block is not orthonormal: {R.tolist()}.")
    return sparse, K, T


def lidar_elevations(
    sparse: torch.Tensor,
    K: torch.Tensor,
    lidar_to_camera: torch.Tensor | None = None,
    emitter_heights: tuple[float, float] = HDL64E_EMITTER_HEIGHTS,
    block_boundary: float = HDL64E_BLOCK_BOUNDARY,
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""Elevation angle (degrees, up positive) of every LiDAR point of a projected depth map, in the LiDAR frame.

    With :math:`X = (R, t)^{-1} z K^{-1} (u, v, 1)^\top` the point in the LiDAR frame (x forward, y left, z up), the
    elevation is :math:`\operatorname{atan2}(X_z - h, \sqrt{X_x^2 + X_y^2})` with ``h`` the upper block's emitter
    height, or the lower block's where that angle falls below ``block_boundary``.

    Args:
        sparse: ``(1, H, W)`` or ``(H, W)`` depth in metres, 0 / non-finite = no point.
        K: ``(3, 3)`` camera matrix of the map.
        lidar_to_camera: ``(4, 4)`` transform from LiDAR to camera coordinates (for KITTI
            ``[I | K^-1 p_4] · R_rect_00 · Tr_velo_to_cam``); ``None`` for a LiDAR at the camera centre.
        emitter_heights: ``(upper, lower)`` block heights in metres; ``(0, 0)`` for a sensor whose points are
            reported from its emitters.
        block_boundary: elevation in degrees between the two blocks.

    Returns:
        ``(index, elevation)``: flat indices into ``H * W`` of the points, and their float64 elevations in degrees.

    Examples:
        >>> K = torch.tensor([[100.0, 0, 50], [0, 100, 20], [0, 0, 1]])
        >>> d = torch.zeros(1, 40, 100)
        >>> d[0, 30, 50] = 10.0  # 10 rows below the principal point, 10 m away: 0.1 rad down
        >>> idx, elev = lidar_elevations(d, K, emitter_heights=(0.0, 0.0))
        >>> idx.tolist(), round(elev.item(), 3)
        ([3050], -5.711)

    """
    sparse, K, T = _check(sparse, K, lidar_to_camera)
    z = sparse.detach().reshape(-1).to(torch.float64)
    index = torch.nonzero(torch.isfinite(z) & (z > 0)).squeeze(1)
    w = sparse.shape[-1]
    z = z[index]
    v, u = (index // w).to(torch.float64), (index % w).to(torch.float64)
    pix = torch.stack([u * z, v * z, z])  # (3, N)
    cam = torch.linalg.solve(K, pix)
    lidar = T[:3, :3].T @ (cam - T[:3, 3:])
    rho = torch.hypot(lidar[0], lidar[1])
    upper, lower = emitter_heights
    elev = torch.rad2deg(torch.atan2(lidar[2] - upper, rho))
    low = elev < block_boundary
    elev = torch.where(low, torch.rad2deg(torch.atan2(lidar[2] - lower, rho)), elev)
    return index, elev


def _beam_centres(elev: torch.Tensor, block_boundary: float, min_separation: tuple[float, float]) -> torch.Tensor:
    """Elevations of the beams (histogram peaks), sorted from the highest."""
    lo, hi = float(elev.min()) - 10 * _SIGMA, float(elev.max()) + 10 * _SIGMA
    bins = max(int(math.ceil((hi - lo) / _BIN)), 1)
    hist = torch.histc(elev, bins=bins, min=lo, max=hi)
    ksize = 2 * int(math.ceil(3 * _SIGMA / _BIN)) + 1
    kernel = get_gaussian_kernel1d(ksize, _SIGMA / _BIN, dtype=torch.float64)
    smooth = conv1d(hist.view(1, 1, -1), kernel.view(1, 1, -1), padding=ksize // 2).view(-1)
    padded = pad(smooth.view(1, 1, -1), (1, 1), value=-1.0).view(-1)
    is_peak = (smooth > padded[:-2]) & (smooth >= padded[2:]) & (smooth > _MIN_PEAK * smooth.max())
    peaks = torch.nonzero(is_peak).squeeze(1)
    centres = lo + (peaks.to(torch.float64) + 0.5) * (hi - lo) / bins
    kept: list[float] = []
    for p in torch.argsort(smooth[peaks], descending=True).tolist():  # non-maximum suppression, highest peak first
        c = float(centres[p])
        gap = min_separation[0] if c >= block_boundary else min_separation[1]
        if all(abs(c - k) >= gap for k in kept):
            kept.append(c)
    return torch.tensor(sorted(kept, reverse=True), dtype=torch.float64)


def beam_labels(
    sparse: torch.Tensor,
    K: torch.Tensor,
    lidar_to_camera: torch.Tensor | None = None,
    emitter_heights: tuple[float, float] = HDL64E_EMITTER_HEIGHTS,
    block_boundary: float = HDL64E_BLOCK_BOUNDARY,
    min_separation: tuple[float, float] = HDL64E_MIN_SEPARATION,
) -> torch.Tensor:
    """The beam (scan line) of every point of a projected spinning-LiDAR depth map.

    Labels count the beams seen in the map from the highest (0) down; a beam with no point in the map gets no label,
    so the labels below it shift by one. ``min_separation`` is the smallest elevation gap between two beams of the
    ``(upper, lower)`` block (:data:`HDL64E_MIN_SEPARATION`); the other arguments are those of
    :func:`lidar_elevations`.

    Returns:
        ``(1, H, W)`` int64 labels, ``-1`` where there is no point.

    Examples:
        >>> K = torch.tensor([[100.0, 0, 50], [0, 100, 5], [0, 0, 1]])
        >>> d = torch.zeros(1, 40, 100)
        >>> d[0, 10::6, 45:56] = 8.0  # five scan lines on a wall 8 m ahead
        >>> labels = beam_labels(d, K, emitter_heights=(0.0, 0.0))
        >>> labels[0, 10::6, 50].tolist(), int(labels.max())
        ([0, 1, 2, 3, 4], 4)

    """
    index, elev = lidar_elevations(sparse, K, lidar_to_camera, emitter_heights, block_boundary)
    labels = torch.full((sparse.shape[-2] * sparse.shape[-1],), -1, dtype=torch.int64)
    if index.numel():
        centres = _beam_centres(elev, block_boundary, min_separation).flip(0)  # ascending
        mids = (centres[1:] + centres[:-1]) / 2
        labels[index] = centres.numel() - 1 - torch.bucketize(elev, mids)
    return labels.view(1, *sparse.shape[-2:]).to(sparse.device)


def subsample_lidar_lines(
    sparse: torch.Tensor,
    K: torch.Tensor,
    beams: int = 32,
    lidar_to_camera: torch.Tensor | None = None,
    source_beams: int = 64,
    emitter_heights: tuple[float, float] = HDL64E_EMITTER_HEIGHTS,
    block_boundary: float = HDL64E_BLOCK_BOUNDARY,
    min_separation: tuple[float, float] = HDL64E_MIN_SEPARATION,
) -> torch.Tensor:
    """Keep every ``source_beams // beams``-th beam of a projected LiDAR map: 64 to 32 or 16 beams.

    The kept beams are the labels ``0, s, 2s, ...`` of :func:`beam_labels` (``s = source_beams // beams``), counted
    from the highest beam in the image; the other points are set to 0 (missing).

    Args:
        sparse: ``(1, H, W)`` or ``(H, W)`` depth in metres.
        K: ``(3, 3)`` camera matrix.
        beams: beams to keep; must divide ``source_beams``.
        lidar_to_camera: ``(4, 4)`` LiDAR-to-camera transform, see :func:`lidar_elevations`.
        source_beams: beams of the sensor that made ``sparse``.
        emitter_heights: see :func:`lidar_elevations`.
        block_boundary: see :func:`lidar_elevations`.
        min_separation: see :func:`beam_labels`.

    Returns:
        The subsampled map, same shape, dtype and device as ``sparse``.

    Raises:
        ValueError: if ``beams`` does not divide ``source_beams``, or on bad shapes.

    Examples:
        >>> K = torch.tensor([[100.0, 0, 50], [0, 100, 5], [0, 0, 1]])
        >>> d = torch.zeros(1, 40, 100)
        >>> d[0, 10::6, 45:56] = 8.0
        >>> kept = subsample_lidar_lines(d, K, beams=32, emitter_heights=(0.0, 0.0))
        >>> kept[0, 10::6, 50].tolist()
        [8.0, 0.0, 8.0, 0.0, 8.0]

    """
    for name, value in (("beams", beams), ("source_beams", source_beams)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}.")
    if source_beams % beams:
        raise ValueError(f"beams must divide source_beams ({source_beams}): 32 or 16 of 64, got beams={beams}.")
    step = source_beams // beams
    if step == 1:
        return sparse.clone()
    labels = beam_labels(sparse, K, lidar_to_camera, emitter_heights, block_boundary, min_separation)
    keep = (labels.view(sparse.shape) >= 0) & (labels.view(sparse.shape) % step == 0)
    return torch.where(keep, sparse, torch.zeros_like(sparse))
