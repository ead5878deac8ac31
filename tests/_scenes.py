"""Mask patterns and scenes shared by the tests."""

from __future__ import annotations

import math

import torch


def lidar_rows(h: int, w: int, lines: int = 64, density: float = 0.4, seed: int = 0) -> torch.Tensor:
    """(1, 1, H, W) bool: LiDAR-like scan lines in the lower part of the image."""
    g = torch.Generator().manual_seed(seed)
    m = torch.zeros(1, 1, h, w, dtype=torch.bool)
    cols = torch.arange(w)
    for k in range(lines):
        base = h / 3 + k * (h - 1 - h / 3) / max(lines - 1, 1)
        bend = (torch.rand(1, generator=g).item() - 0.5) * 3
        rows = (base + bend * ((cols - w / 2) / (w / 2)) ** 2).round().long().clamp(0, h - 1)
        hit = torch.rand(w, generator=g) < density
        m[0, 0, rows[hit], cols[hit]] = True
    return m


def uniform_points(h: int, w: int, n: int = 500, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    m = torch.zeros(h * w, dtype=torch.bool)
    m[torch.randperm(h * w, generator=g)[:n]] = True
    return m.view(1, 1, h, w)


def clustered_points(h: int, w: int, clusters: int = 4, per_cluster: int = 40, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    m = torch.zeros(1, 1, h, w, dtype=torch.bool)
    for _ in range(clusters):
        cy, cx = torch.randint(2, h - 2, (1,), generator=g).item(), torch.randint(2, w - 2, (1,), generator=g).item()
        ys = (cy + torch.randn(per_cluster, generator=g) * h / 20).round().long().clamp(0, h - 1)
        xs = (cx + torch.randn(per_cluster, generator=g) * w / 20).round().long().clamp(0, w - 1)
        m[0, 0, ys, xs] = True
    return m


def single_anchor(h: int, w: int) -> torch.Tensor:
    m = torch.zeros(1, 1, h, w, dtype=torch.bool)
    m[0, 0, h // 2, w // 3] = True
    return m


MASKS = {
    "lidar64": lambda h, w: lidar_rows(h, w),
    "uniform500": lambda h, w: uniform_points(h, w, 500),
    "clustered": lambda h, w: clustered_points(h, w),
    "single": single_anchor,
}


def smooth_depth(h: int, w: int, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    """(1, 1, H, W) a smooth positive depth field with a step edge, in metres."""
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, h, dtype=dtype), torch.linspace(0, 1, w, dtype=dtype), indexing="ij")
    ph = 2 * math.pi * torch.rand(2, generator=g, dtype=dtype)
    d = 5 + 3 * torch.sin(3 * xx + ph[0]) * torch.cos(2 * yy + ph[1]) + 10 * yy
    d = torch.where(xx > 0.6, d + 4, d)
    return d.view(1, 1, h, w)
