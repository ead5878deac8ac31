"""A spinning-LiDAR simulator for the synthetic scenes: KITTI-like beams, parallax, occlusion bleeding, noise.

The sensor sits where the Velodyne HDL-64E sits relative to KITTI's left colour camera (about 0.27 m behind it and
0.08 m above it). Each beam is ray-cast from the sensor, the returns are perturbed with range noise and dropped at
random, then projected into the camera with a z-buffer (nearest return per pixel), exactly as KITTI's
``velodyne_raw`` maps are made. Because the sensor does not sit at the camera centre, some returns from surfaces the
camera cannot see land on foreground pixels: the "bleeding" at occlusion edges that real LiDAR maps show.
"""

from __future__ import annotations

import math

import torch

from oasis_modules.synthetic.raycast import cast
from oasis_modules.synthetic.scenes import SyntheticScene

__all__ = ["KITTI_LIDAR_OFFSET", "hdl64_elevations", "simulate_lidar", "uniform_samples"]

KITTI_LIDAR_OFFSET = (0.0, -0.08, -0.27)
"""The LiDAR centre in the camera frame (x right, y down, z forward), metres."""


def hdl64_elevations(beams: int = 64) -> torch.Tensor:
    """Elevation angles (degrees, up positive) of a Velodyne HDL-64E: +2 to -8.33 in 1/3 deg, -8.83 to -24.33 in 1/2.

    ``beams`` of 32 or 16 keeps every second or fourth beam, the usual way of emulating sparser sensors on KITTI.
    """
    if beams not in (16, 32, 64):
        raise ValueError(f"beams must be 64, 32 or 16, got {beams!r}.")
    upper = 2.0 - torch.arange(32, dtype=torch.float64) / 3.0
    lower = -8.83 - 0.5 * torch.arange(32, dtype=torch.float64)
    return torch.cat([upper, lower])[:: 64 // beams]


def simulate_lidar(
    scene: SyntheticScene,
    beams: int = 64,
    *,
    azimuth_step: float = 0.18,
    range_noise: float = 0.02,
    dropout: float = 0.05,
    max_range: float = 120.0,
    offset: tuple[float, float, float] = KITTI_LIDAR_OFFSET,
    seed: int = 0,
) -> torch.Tensor:
    """Simulate one LiDAR sweep of ``scene`` projected into its camera.

    Args:
        scene: a scene from :func:`~oasis_modules.synthetic.street_scene` or ``indoor_scene``.
        beams: 64, 32 or 16 (HDL-64E elevation angles, thinned).
        azimuth_step: horizontal resolution in degrees; 0.18 gives the about 2000 returns per beam and
            125k per sweep of the KITTI scans (115-127k in the shared KITTI object frames).
        range_noise: standard deviation of the range noise in metres.
        dropout: probability that a return is lost.
        max_range: returns beyond this range are lost.
        offset: the sensor centre in the camera frame.
        seed: seed of the noise and dropout.

    Returns:
        ``(1, 1, H, W)`` sparse depth in metres, 0 = no return.

    Examples:
        >>> from oasis_modules.synthetic import street_scene
        >>> scene = street_scene(seed=0, height=64, width=224)
        >>> sparse = simulate_lidar(scene, beams=16)
        >>> sparse.shape, bool((sparse > 0).any())
        (torch.Size([1, 1, 64, 224]), True)

    """
    g = torch.Generator().manual_seed(seed)
    _, _, h, w = scene.depth.shape
    k = scene.intrinsics.double()
    half_fov = math.degrees(math.atan(max(k[0, 2].item(), w - k[0, 2].item()) / k[0, 0].item())) + 2.0
    azimuth = torch.arange(-half_fov, half_fov, azimuth_step, dtype=torch.float64)
    elevation = hdl64_elevations(beams)
    el, az = torch.meshgrid(torch.deg2rad(elevation), torch.deg2rad(azimuth), indexing="ij")
    dirs = torch.stack([el.cos() * az.sin(), -el.sin(), el.cos() * az.cos()], dim=-1).reshape(-1, 3)
    origin = torch.tensor(offset, dtype=torch.float64)
    hits = cast(origin, dirs, scene.primitives)
    rng = hits.t + range_noise * torch.randn(hits.t.shape, generator=g, dtype=torch.float64)
    keep = torch.isfinite(hits.t) & (hits.t < max_range) & (torch.rand(hits.t.shape, generator=g) >= dropout)
    pts = origin + rng[keep].unsqueeze(-1) * dirs[keep]
    z = pts[:, 2]
    front = z > 0.1
    pts, z = pts[front], z[front]
    u = torch.floor(k[0, 0] * pts[:, 0] / z + k[0, 2]).long()
    v = torch.floor(k[1, 1] * pts[:, 1] / z + k[1, 2]).long()
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    flat = v[inside] * w + u[inside]
    depth = torch.full((h * w,), math.inf, dtype=torch.float64)
    depth.scatter_reduce_(0, flat, z[inside], reduce="amin")
    depth = torch.where(torch.isfinite(depth), depth, torch.zeros_like(depth))
    return depth.view(1, 1, h, w).float()


def uniform_samples(depth: torch.Tensor, n: int = 500, seed: int = 0) -> torch.Tensor:
    """Keep ``n`` valid pixels of a dense ``(B, 1, H, W)`` depth map drawn uniformly (the NYUv2 protocol).

    Examples:
        >>> d = torch.rand(2, 1, 20, 30) + 1
        >>> s = uniform_samples(d, n=50)
        >>> (s > 0).flatten(1).sum(1).tolist()
        [50, 50]

    """
    g = torch.Generator().manual_seed(seed)
    out = torch.zeros_like(depth)
    for b in range(depth.shape[0]):
        valid = ((depth[b] > 0) & torch.isfinite(depth[b])).flatten().nonzero().flatten()
        pick = valid[torch.randperm(valid.numel(), generator=g)[: min(n, valid.numel())]]
        out[b].view(-1)[pick] = depth[b].reshape(-1)[pick]
    return out
