"""Procedural street-like and indoor-like scenes with exact metric depth, ray-cast in torch.

These are simulations made for testing and for a self-contained demo: they have the geometry that matters for depth
completion (planes, occluding boxes, thin structures, sky or far walls) but are not photographs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from oasis_modules.synthetic.raycast import Box, Cylinder, Material, Plane, camera_rays, cast, shade

__all__ = ["SyntheticScene", "indoor_scene", "street_scene"]

# KITTI image_02 intrinsics (2011_09_26) after the bottom-centre 1216x352 crop, and NYUv2's RGB camera at 640x480
_KITTI_K = (721.5377, 721.5377, 596.5593, 149.854, 1216, 352)
_NYU_K = (518.8579, 519.4696, 325.5825, 253.7362, 640, 480)


@dataclass
class SyntheticScene:
    """A rendered scene.

    Attributes:
        image: ``(1, 3, H, W)`` RGB in [0, 1].
        depth: ``(1, 1, H, W)`` exact metric depth (z), 0 where a ray hits nothing (sky).
        intrinsics: ``(3, 3)`` pinhole matrix.
        primitives: the scene geometry, camera frame (x right, y down, z forward), for the LiDAR simulator.
        kind: ``"street"`` or ``"indoor"``.
        seed: the seed it was generated from.

    """

    image: torch.Tensor
    depth: torch.Tensor
    intrinsics: torch.Tensor
    primitives: list
    kind: str
    seed: int


def _intrinsics(spec, height: int, width: int) -> torch.Tensor:
    fx, fy, cx, cy, w0, h0 = spec
    sx, sy = width / w0, height / h0
    return torch.tensor([[fx * sx, 0.0, cx * sx], [0.0, fy * sy, cy * sy], [0.0, 0.0, 1.0]])


def _render(primitives, k, height, width, light, sky, seed, kind) -> SyntheticScene:
    rays = camera_rays(k, height, width)
    origin = torch.zeros(3)
    hits = cast(origin, rays, primitives)
    depth = torch.where(torch.isfinite(hits.t), hits.t, torch.zeros_like(hits.t))
    rgb = shade(hits, rays, primitives, light=light, sky=sky, seed=seed)
    return SyntheticScene(
        image=rgb.permute(2, 0, 1).unsqueeze(0).contiguous().float(),
        depth=depth.view(1, 1, height, width).float(),
        intrinsics=k.float(),
        primitives=primitives,
        kind=kind,
        seed=seed,
    )


def street_scene(seed: int = 0, height: int = 352, width: int = 1216) -> SyntheticScene:
    """A KITTI-like street: road, sidewalks, building blocks, parked and driving cars, poles with signs, sky.

    The camera is 1.65 m above the road with the KITTI intrinsics (scaled to ``height x width``); a tree line closes
    the street at 70-90 m, so depth lies in about (2, 90] m and is 0 on the sky.

    Examples:
        >>> scene = street_scene(seed=1, height=64, width=224)
        >>> scene.image.shape, scene.depth.shape, bool((scene.depth == 0).any())
        (torch.Size([1, 3, 64, 224]), torch.Size([1, 1, 64, 224]), True)

    """
    g = torch.Generator().manual_seed(seed)

    def rnd(a: float, b: float) -> float:
        return a + (b - a) * torch.rand(1, generator=g).item()

    cam_h = 1.65
    road_half = rnd(3.5, 6.0)
    walk = rnd(2.0, 3.5)
    asphalt = Material((0.32, 0.32, 0.34), "noise", 0.6, 0.3)
    prims: list = [
        Plane((0.0, 1.0, 0.0), cam_h, asphalt),
        Box((-road_half - walk, cam_h - 0.15, 0.0), (-road_half, cam_h + 0.01, 200.0), Material((0.55, 0.53, 0.5))),
        Box((road_half, cam_h - 0.15, 0.0), (road_half + walk, cam_h + 0.01, 200.0), Material((0.55, 0.53, 0.5))),
        Box((-0.08, cam_h - 0.001, 0.0), (0.08, cam_h + 0.01, 200.0), Material((0.9, 0.9, 0.85), "stripes", 3.0)),
    ]
    far = rnd(70.0, 90.0)
    trees = Material((0.2, 0.35, 0.2), "noise", 2.0)
    prims.append(Box((-80.0, -rnd(4.0, 8.0), far), (80.0, cam_h + 0.1, far + 2.0), trees))
    palette = [(0.6, 0.35, 0.3), (0.7, 0.68, 0.6), (0.45, 0.45, 0.5), (0.75, 0.6, 0.45), (0.5, 0.55, 0.6)]
    for side in (-1.0, 1.0):
        z = rnd(0.0, 4.0)
        x0 = road_half + walk + rnd(0.0, 2.0)
        while z < far - 5:
            length = rnd(8.0, 25.0)
            top = -rnd(4.0, 15.0)
            color = palette[int(rnd(0, len(palette) - 1e-6))]
            tex = "bricks" if rnd(0, 1) < 0.5 else "noise"
            lo, hi = sorted((side * x0, side * (x0 + 12.0)))
            prims.append(Box((lo, top, z), (hi, cam_h, z + length), Material(color, tex, rnd(0.8, 2.0))))
            z += length + (rnd(2.0, 10.0) if rnd(0, 1) < 0.4 else 0.0)
    car_colors = [(0.7, 0.1, 0.1), (0.1, 0.2, 0.6), (0.8, 0.8, 0.8), (0.1, 0.1, 0.1), (0.6, 0.6, 0.2)]
    for _ in range(int(rnd(3, 9))):
        lane = [-road_half + 1.2, -1.8, 1.8, road_half - 1.2][int(rnd(0, 4 - 1e-6))]
        z = rnd(5.0, 50.0)
        color = car_colors[int(rnd(0, len(car_colors) - 1e-6))]
        body = Material(color, "plain", 1.0, 0.1)
        prims.append(Box((lane - 0.9, cam_h - 1.0, z), (lane + 0.9, cam_h - 0.25, z + 4.2), body))
        prims.append(Box((lane - 0.8, cam_h - 1.5, z + 1.0), (lane + 0.8, cam_h - 0.99, z + 3.2), body))
        tyre = Material((0.05, 0.05, 0.05))
        for wz in (z + 0.8, z + 3.4):  # wheels
            prims.append(Box((lane - 0.95, cam_h - 0.6, wz - 0.3), (lane + 0.95, cam_h, wz + 0.3), tyre))
    for side in (-1.0, 1.0):
        z = rnd(3.0, 12.0)
        while z < 60.0:
            x = side * (road_half + rnd(0.3, 0.8))
            height_m = rnd(3.0, 6.0)
            radius = rnd(0.05, 0.12)
            prims.append(Cylinder(x, z, radius, cam_h - height_m, cam_h, Material((0.4, 0.4, 0.42), "plain")))
            if rnd(0, 1) < 0.6:  # a sign
                top = cam_h - height_m
                sign = Material((0.9, 0.9, 0.2) if rnd(0, 1) < 0.5 else (0.1, 0.3, 0.8), "plain")
                prims.append(Box((x - 0.35, top, z - 0.05), (x + 0.35, top + 0.6, z + 0.02), sign))
            z += rnd(8.0, 25.0)
    k = _intrinsics(_KITTI_K, height, width)
    return _render(prims, k, height, width, light=(0.4, 1.0, 0.6), sky=(0.55, 0.7, 0.95), seed=seed, kind="street")


def indoor_scene(seed: int = 0, height: int = 240, width: int = 320) -> SyntheticScene:
    """An NYU-like room: floor, walls, ceiling, tables and chairs with thin legs, cabinets, a lamp.

    The camera (NYUv2 intrinsics scaled to ``height x width``) stands 1.1-1.6 m above the floor inside a room of
    3.5-7 m x 4-9 m; every ray hits something, so depth lies in about (0.5, 10] m.

    Examples:
        >>> scene = indoor_scene(seed=2, height=48, width=64)
        >>> scene.depth.shape, bool((scene.depth > 0).all()), float(scene.depth.max()) < 12
        (torch.Size([1, 1, 48, 64]), True, True)

    """
    g = torch.Generator().manual_seed(seed)

    def rnd(a: float, b: float) -> float:
        return a + (b - a) * torch.rand(1, generator=g).item()

    cam_h = rnd(1.1, 1.6)
    room_h = rnd(2.5, 3.0)
    left, right = -rnd(1.5, 3.5), rnd(1.5, 3.5)
    back = rnd(4.0, 9.0)
    wall = Material((rnd(0.6, 0.9), rnd(0.6, 0.85), rnd(0.55, 0.8)), "noise", 2.0, 0.08)
    prims: list = [
        Plane((0.0, 1.0, 0.0), cam_h, Material((0.45, 0.3, 0.2), "checker", 0.5, 0.3)),
        Plane((0.0, 1.0, 0.0), cam_h - room_h, Material((0.9, 0.9, 0.88), "plain")),
        Plane((1.0, 0.0, 0.0), left, wall),
        Plane((1.0, 0.0, 0.0), right, wall),
        Plane((0.0, 0.0, 1.0), back, Material((0.7, 0.75, 0.8), "noise", 1.5, 0.1)),
        Plane((0.0, 0.0, 1.0), -2.0, wall),
    ]
    wood = Material((0.55, 0.38, 0.22), "stripes", 0.15, 0.15)
    for _ in range(int(rnd(1, 4))):  # tables with four thin legs
        w_t, d_t, h_t = rnd(0.8, 1.6), rnd(0.6, 1.0), rnd(0.7, 0.8)
        x = rnd(left + w_t / 2 + 0.1, right - w_t / 2 - 0.1)
        z = rnd(1.2, back - d_t - 0.1)
        top = cam_h - h_t
        prims.append(Box((x - w_t / 2, top, z), (x + w_t / 2, top + 0.04, z + d_t), wood))
        for lx in (x - w_t / 2 + 0.05, x + w_t / 2 - 0.05):
            for lz in (z + 0.05, z + d_t - 0.05):
                prims.append(Box((lx - 0.025, top, lz - 0.025), (lx + 0.025, cam_h, lz + 0.025), wood))
    for _ in range(int(rnd(1, 4))):  # chairs: seat, back, legs
        x, z = rnd(left + 0.4, right - 0.4), rnd(1.0, back - 0.6)
        seat = cam_h - 0.45
        mat = Material((rnd(0.1, 0.8), rnd(0.1, 0.6), rnd(0.1, 0.5)), "plain")
        prims.append(Box((x - 0.22, seat, z), (x + 0.22, seat + 0.04, z + 0.44), mat))
        prims.append(Box((x - 0.22, seat - 0.45, z + 0.4), (x + 0.22, seat, z + 0.44), mat))
        for lx in (x - 0.2, x + 0.2):
            for lz in (z + 0.02, z + 0.42):
                prims.append(Box((lx - 0.015, seat, lz - 0.015), (lx + 0.015, cam_h, lz + 0.015), mat))
    for _ in range(int(rnd(1, 3))):  # cabinets and shelves against a wall
        w_c, d_c, h_c = rnd(0.6, 1.8), rnd(0.35, 0.6), rnd(0.8, 2.2)
        if rnd(0, 1) < 0.5:
            x0 = left if rnd(0, 1) < 0.5 else right - d_c
            z0 = rnd(1.0, back - w_c)
            lo, hi = (x0, cam_h - h_c, z0), (x0 + d_c, cam_h, z0 + w_c)
        else:
            x0 = rnd(left, right - w_c)
            lo, hi = (x0, cam_h - h_c, back - d_c), (x0 + w_c, cam_h, back)
        prims.append(Box(lo, hi, Material((rnd(0.3, 0.9), rnd(0.3, 0.8), rnd(0.3, 0.7)), "bricks", 0.4, 0.1)))
    lamp_x, lamp_z = rnd(left + 0.3, right - 0.3), rnd(1.5, back - 0.3)
    prims.append(Cylinder(lamp_x, lamp_z, 0.02, cam_h - 1.6, cam_h, Material((0.2, 0.2, 0.2), "plain")))
    prims.append(Cylinder(lamp_x, lamp_z, 0.2, cam_h - 1.85, cam_h - 1.6, Material((0.95, 0.9, 0.7), "plain")))
    k = _intrinsics(_NYU_K, height, width)
    light = (rnd(-0.5, 0.5), 1.0, rnd(0.2, 0.8))
    return _render(prims, k, height, width, light=light, sky=(0.0, 0.0, 0.0), seed=seed, kind="indoor")
