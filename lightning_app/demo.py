"""``oasis-dc demo``: the training-free Poisson prior on a generated street-like scene.

It builds a scene with exact metric depth, a 64-line LiDAR-like sparse input and a simulated monocular map (an
affine copy of the disparity with smooth distortion and blurred edges, standing in for a real model: no weights are
downloaded), runs :class:`~oasis_modules.PoissonPrior`, and prints

* the difference between the fast solver and an exact SciPy sparse direct solve of the same system, and
* the errors of the aligned monocular map and of the prior against the true depth.
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from oasis_modules import PoissonPrior, align_scale_shift, anchor_mask, poisson_prior


def street_scene(height: int = 352, width: int = 1216, seed: int = 0) -> torch.Tensor:
    """Exact depth ``(1, 1, H, W)`` of a simple street: road plane, two building walls, boxes; sky at 80 m."""
    g = torch.Generator().manual_seed(seed)
    f, cam_h = 0.6 * width, 1.65
    v = torch.arange(height, dtype=torch.float64).view(-1, 1) - 0.42 * height
    u = torch.arange(width, dtype=torch.float64).view(1, -1) - width / 2
    depth = torch.full((height, width), 80.0, dtype=torch.float64)
    road = torch.where(v > 0, f * cam_h / v.clamp_min(1e-6), torch.full_like(v, math.inf)).expand(height, width)
    depth = torch.minimum(depth, road)
    for side in (-1, 1):  # walls at lateral offset x = side * 7 m: depth z = f * x / u
        x = side * (7.0 + torch.rand(1, generator=g).item())
        wall = torch.where(u * side > 0, f * x / u.where(u != 0, torch.ones_like(u)), torch.full_like(u, math.inf))
        depth = torch.minimum(depth, wall.expand(height, width).abs().where(wall > 0, torch.full_like(depth, 80.0)))
    for _ in range(6):  # boxes ("cars") standing on the road
        z = 6.0 + 30.0 * torch.rand(1, generator=g).item()
        x0 = (torch.rand(1, generator=g).item() - 0.5) * 8.0
        bw, bh = 1.8, 1.5
        c0, c1 = int(width / 2 + f * (x0 - bw / 2) / z), int(width / 2 + f * (x0 + bw / 2) / z)
        r1 = int(0.42 * height + f * cam_h / z)
        r0 = int(0.42 * height + f * (cam_h - bh) / z)
        c0, c1, r0, r1 = max(c0, 0), min(c1, width), max(r0, 0), min(r1, height)
        if c1 > c0 and r1 > r0:
            depth[r0:r1, c0:c1] = torch.minimum(depth[r0:r1, c0:c1], torch.full_like(depth[r0:r1, c0:c1], z))
    return depth.clamp(1.0, 80.0).float().view(1, 1, height, width)


def lidar_like(depth: torch.Tensor, lines: int = 64, density: float = 0.35, seed: int = 0) -> torch.Tensor:
    """Sparse depth on ``lines`` slightly curved scan lines in the lower 2/3 of the image, 0 elsewhere."""
    g = torch.Generator().manual_seed(seed)
    _, _, h, w = depth.shape
    sparse = torch.zeros_like(depth)
    cols = torch.arange(w)
    for k in range(lines):
        base = h / 3 + k * (h - 2 - h / 3) / (lines - 1)
        bend = (torch.rand(1, generator=g).item() - 0.5) * 6
        rows = (base + bend * ((cols - w / 2) / (w / 2)) ** 2).round().long().clamp(0, h - 1)
        hit = torch.rand(w, generator=g) < density
        sparse[0, 0, rows[hit], cols[hit]] = depth[0, 0, rows[hit], cols[hit]]
    return sparse


def monocular_like(depth: torch.Tensor, seed: int = 0) -> torch.Tensor:
    """A simulated relative disparity: unknown scale and shift, smooth distortion, edges blurred."""
    import kornia

    g = torch.Generator().manual_seed(seed)
    _, _, h, w = depth.shape
    disp = 1.0 / depth
    yy, xx = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    phase = 2 * math.pi * torch.rand(2, generator=g)
    warp = 1.0 + 0.08 * torch.sin(2 * math.pi * xx + phase[0]) * torch.cos(math.pi * yy + phase[1])
    disp = kornia.filters.gaussian_blur2d(disp * warp, (9, 9), (2.0, 2.0))
    return 3.7 * disp + 0.02


def main(argv: list[str] | None = None) -> int:
    """Run the demo; returns the process exit code."""
    parser = argparse.ArgumentParser(prog="oasis-dc demo", description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=352)
    parser.add_argument("--width", type=int, default=1216)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--fast", action="store_true", help="a smaller scene, for CI")
    args = parser.parse_args(argv)
    h, w = (96, 320) if args.fast else (args.height, args.width)
    depth = street_scene(h, w, args.seed)
    sparse = lidar_like(depth, seed=args.seed)
    relative = monocular_like(depth, seed=args.seed)
    module = PoissonPrior(space="disparity", d_max=80.0)
    print(module)
    t0 = time.perf_counter()
    prior, aligned = module(relative, sparse, return_aligned=True)
    elapsed = time.perf_counter() - t0
    _, info = poisson_prior(aligned, sparse, return_info=True)
    known = anchor_mask(sparse)
    print(f"scene {h}x{w}: {int(known.sum())} sparse points ({100 * known.float().mean().item():.1f} % of pixels)")
    print(f"prior in {1e3 * elapsed:.1f} ms, {int(info.iterations[0])} CG iterations, residual {info.residual[0]:.1e}")
    try:
        from oasis_modules.reference import poisson_prior_scipy
    except ImportError:  # pragma: no cover - scipy is a dev extra
        poisson_prior_scipy = None
    if poisson_prior_scipy is not None:
        exact = torch.from_numpy(poisson_prior_scipy(aligned, sparse)).float()
        print(f"fast solver vs exact SciPy solve: max |diff| = {(prior - exact).abs().max().item() * 1e3:.3f} mm")
    _, scale, shift = align_scale_shift(relative, sparse, d_max=80.0)
    print(f"alignment: scale {scale.item():.4f}, shift {shift.item():.4f}")
    print(f"{'method':<26}{'RMSE [m]':>10}{'MAE [m]':>10}")
    for name, est in (("aligned monocular map", aligned), ("Poisson prior", prior)):
        err = est - depth
        print(f"{name:<26}{err.pow(2).mean().sqrt().item():>10.3f}{err.abs().mean().item():>10.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
