"""A tiny vectorised ray caster: planes, axis-aligned boxes and vertical cylinders, with procedural textures.

Everything is in the camera convention of OpenCV and KITTI: ``x`` right, ``y`` down, ``z`` forward, metres. A ray is
``o + t d``; with ``d_z = 1`` the hit parameter ``t`` of a camera ray is the metric depth itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["Box", "Cylinder", "Material", "Plane", "RayHits", "camera_rays", "cast", "shade"]


@dataclass(frozen=True)
class Material:
    """Base colour (RGB in [0, 1]), a procedural texture kind and its scale in metres."""

    color: tuple[float, float, float]
    texture: str = "noise"  # "noise", "checker", "stripes", "bricks", "plain"
    scale: float = 1.0
    contrast: float = 0.25


@dataclass(frozen=True)
class Plane:
    """The infinite plane ``n . p = offset`` (``n`` need not be unit length)."""

    normal: tuple[float, float, float]
    offset: float
    material: Material


@dataclass(frozen=True)
class Box:
    """An axis-aligned box ``lo <= p <= hi``."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    material: Material


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder of ``radius`` around ``(x, z)``, from ``y_top`` down to ``y_bottom`` (``y`` points down)."""

    x: float
    z: float
    radius: float
    y_top: float
    y_bottom: float
    material: Material


@dataclass
class RayHits:
    """Nearest hit of every ray: parameter ``t`` (inf on a miss), unit normal, and the index of the primitive (-1)."""

    t: torch.Tensor
    normal: torch.Tensor
    index: torch.Tensor
    points: torch.Tensor


def camera_rays(k: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Rays ``K^{-1} [u, v, 1]`` through the pixel centres, ``(H, W, 3)`` with ``z = 1``."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=k.dtype, device=k.device),
        torch.arange(width, dtype=k.dtype, device=k.device),
        indexing="ij",
    )
    x = (u - k[0, 2]) / k[0, 0]
    y = (v - k[1, 2]) / k[1, 1]
    return torch.stack([x, y, torch.ones_like(x)], dim=-1)


def _hit_plane(o, d, p: Plane):
    n = torch.tensor(p.normal, dtype=d.dtype, device=d.device)
    n = n / n.norm()
    off = p.offset / math.sqrt(sum(c * c for c in p.normal))
    denom = d @ n
    t = (off - o @ n) / torch.where(denom.abs() > 1e-12, denom, torch.full_like(denom, 1e-12))
    t = torch.where((t > 1e-6) & (denom.abs() > 1e-12), t, torch.full_like(t, math.inf))
    normal = (-torch.sign(denom)).unsqueeze(-1) * n  # facing the ray
    return t, normal


def _hit_boxes(o, d, lo, hi, chunk: int = 16384):
    """Nearest hit of every ray with a set of boxes ``lo, hi`` ``(N, 3)``: ``(t, box index, normal)``."""
    flat = d.reshape(-1, 3)
    t_all = torch.full(flat.shape[:1], math.inf, dtype=d.dtype, device=d.device)
    idx_all = torch.zeros(flat.shape[:1], dtype=torch.long, device=d.device)
    normal_all = torch.zeros_like(flat)
    for start in range(0, flat.shape[0], chunk):
        dc = flat[start : start + chunk]
        inv = 1.0 / torch.where(dc.abs() > 1e-12, dc, torch.full_like(dc, 1e-12))
        t0 = (lo[None] - o) * inv[:, None]  # (R, N, 3)
        t1 = (hi[None] - o) * inv[:, None]
        tmin = torch.minimum(t0, t1)
        t_near = tmin.amax(-1)
        t_far = torch.maximum(t0, t1).amin(-1)
        t = torch.where((t_far >= t_near) & (t_near > 1e-6), t_near, torch.full_like(t_near, math.inf))
        best, which = t.min(-1)
        axis = tmin.gather(1, which.view(-1, 1, 1).expand(-1, 1, 3))[:, 0].argmax(-1)
        normal = torch.zeros_like(dc)
        normal.scatter_(-1, axis.unsqueeze(-1), -torch.sign(dc.gather(-1, axis.unsqueeze(-1))))
        t_all[start : start + chunk], idx_all[start : start + chunk] = best, which
        normal_all[start : start + chunk] = normal
    return t_all.view(d.shape[:-1]), idx_all.view(d.shape[:-1]), normal_all.view(d.shape)


def _hit_cylinder(o, d, c: Cylinder):
    ox, oz = o[0] - c.x, o[2] - c.z
    dx, dz = d[..., 0], d[..., 2]
    a = dx * dx + dz * dz
    b = 2 * (ox * dx + oz * dz)
    cc = ox * ox + oz * oz - c.radius * c.radius
    disc = b * b - 4 * a * cc
    sq = disc.clamp_min(0).sqrt()
    t = (-b - sq) / (2 * a).clamp_min(1e-12)
    y = o[1] + t * d[..., 1]
    hit = (disc >= 0) & (t > 1e-6) & (y >= c.y_top) & (y <= c.y_bottom)
    t = torch.where(hit, t, torch.full_like(t, math.inf))
    px, pz = ox + t * dx, oz + t * dz
    normal = torch.stack([px, torch.zeros_like(px), pz], -1) / c.radius
    return t, torch.nan_to_num(normal, nan=0.0, posinf=0.0, neginf=0.0)


_BATCH_RAYS = 65536


class _flat_keeper:  # noqa: N801 - used like a function
    """Keeps the nearest hit per ray on flat copies of the running arrays, updated on subsets of rays."""

    def __init__(self, t, normal, index):
        self.t = t.reshape(-1).clone()
        self.normal = normal.reshape(-1, 3).clone()
        self.index = index.reshape(-1).clone()

    def __call__(self, sel, t, n, i):
        closer = t < self.t[sel]
        rows = sel[closer]
        self.t[rows] = t[closer]
        self.normal[rows] = n[closer]
        self.index[rows] = i

    def result(self, shape):
        return self.t.view(shape[:-1]), self.normal.view(shape), self.index.view(shape[:-1])


def cast(origin: torch.Tensor, directions: torch.Tensor, primitives: list) -> RayHits:
    """Nearest intersection of the rays ``origin + t * directions`` ``(..., 3)`` with the primitives."""
    o = origin.to(directions.dtype)
    t_best = torch.full(directions.shape[:-1], math.inf, dtype=directions.dtype, device=directions.device)
    normal = torch.zeros_like(directions)
    index = torch.full(directions.shape[:-1], -1, dtype=torch.long, device=directions.device)

    def keep(t, n, idx):
        nonlocal t_best, normal, index
        closer = t < t_best
        t_best = torch.where(closer, t, t_best)
        normal = torch.where(closer.unsqueeze(-1), n, normal)
        index = torch.where(closer, idx, index)

    boxes = [i for i, p in enumerate(primitives) if isinstance(p, Box)]
    if boxes:
        lo = torch.tensor([primitives[i].lo for i in boxes], dtype=directions.dtype, device=directions.device)
        hi = torch.tensor([primitives[i].hi for i in boxes], dtype=directions.dtype, device=directions.device)
        if directions[..., 0].numel() <= _BATCH_RAYS:  # few rays (a LiDAR sweep): all boxes at once
            t, which, n = _hit_boxes(o, directions, lo, hi)
            keep(t, n, torch.tensor(boxes, device=directions.device)[which])
        else:  # an image: box by box, each on the rays inside its angular bounding rectangle only
            flat_d = directions.reshape(-1, 3)
            _keep_flat = _flat_keeper(t_best, normal, index)
            dz = flat_d[:, 2]
            rx = torch.where(dz > 0, flat_d[:, 0] / dz, torch.full_like(dz, math.inf))
            ry = torch.where(dz > 0, flat_d[:, 1] / dz, torch.full_like(dz, math.inf))
            for j, i in enumerate(boxes):
                corners = torch.stack(torch.meshgrid(*[torch.stack([lo[j, a], hi[j, a]]) for a in range(3)],
                                                     indexing="ij"), -1).reshape(-1, 3) - o  # fmt: skip
                if bool((corners[:, 2] > 1e-6).all()):
                    cx, cy = corners[:, 0] / corners[:, 2], corners[:, 1] / corners[:, 2]
                    sel = ((rx >= cx.min()) & (rx <= cx.max()) & (ry >= cy.min()) & (ry <= cy.max())).nonzero()[:, 0]
                else:
                    sel = torch.arange(flat_d.shape[0], device=flat_d.device)
                if sel.numel() == 0:
                    continue
                t, _, n = _hit_boxes(o, flat_d[sel], lo[j : j + 1], hi[j : j + 1])
                _keep_flat(sel, t, n, i)
            t_best, normal, index = _keep_flat.result(directions.shape)
    for i, prim in enumerate(primitives):
        if isinstance(prim, Box):
            continue
        hitter = _hit_plane if isinstance(prim, Plane) else _hit_cylinder
        t, n = hitter(o, directions, prim)
        keep(t, n, torch.full_like(index, i))
    points = o + torch.nan_to_num(t_best, posinf=0.0).unsqueeze(-1) * directions
    return RayHits(t_best, normal, index, points)


def _hash(ix: torch.Tensor, iy: torch.Tensor, seed: int) -> torch.Tensor:
    h = torch.sin(ix * 127.1 + iy * 311.7 + seed * 74.7) * 43758.5453
    return h - torch.floor(h)


def _value_noise(u: torch.Tensor, v: torch.Tensor, seed: int) -> torch.Tensor:
    iu, iv = torch.floor(u), torch.floor(v)
    fu, fv = u - iu, v - iv
    fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
    a, b = _hash(iu, iv, seed), _hash(iu + 1, iv, seed)
    c, e = _hash(iu, iv + 1, seed), _hash(iu + 1, iv + 1, seed)
    return (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + e * fu) * fv


def _texture(kind: str, u: torch.Tensor, v: torch.Tensor, seed: int) -> torch.Tensor:
    """A pattern in [0, 1] from surface coordinates."""
    if kind == "plain":
        return torch.full_like(u, 0.5)
    if kind == "checker":
        return ((torch.floor(u) + torch.floor(v)) % 2) * 0.8 + 0.1 * _value_noise(8 * u, 8 * v, seed)
    if kind == "stripes":
        return 0.5 + 0.5 * torch.sin(2 * math.pi * u) * (0.7 + 0.3 * _value_noise(4 * v, 4 * u, seed))
    if kind == "bricks":
        row = torch.floor(v * 4)
        uu = u * 2 + 0.5 * (row % 2)
        mortar = ((v * 4 - row) < 0.1) | ((uu - torch.floor(uu)) < 0.05)
        return torch.where(mortar, torch.full_like(u, 0.9), 0.3 + 0.3 * _value_noise(uu, row, seed))
    # "noise": a few octaves of value noise
    return (
        0.5 * _value_noise(u, v, seed)
        + 0.3 * _value_noise(4 * u, 4 * v, seed + 1)
        + 0.2 * _value_noise(16 * u, 16 * v, seed + 2)
    )


def shade(
    hits: RayHits,
    directions: torch.Tensor,
    primitives: list,
    light: tuple[float, float, float],
    sky: tuple[float, float, float],
    seed: int = 0,
) -> torch.Tensor:
    """Lambert-shaded, textured colour ``(..., 3)`` in [0, 1]; rays that hit nothing get a sky gradient."""
    l_dir = torch.tensor(light, dtype=hits.t.dtype, device=hits.t.device)
    l_dir = l_dir / l_dir.norm()
    out = torch.zeros(*hits.t.shape, 3, dtype=hits.t.dtype, device=hits.t.device)
    p = hits.points
    for i, prim in enumerate(primitives):
        sel = hits.index == i
        if not bool(sel.any()):
            continue
        m = prim.material
        n = hits.normal[sel]
        q = p[sel] / m.scale
        # surface coordinates: drop the coordinate along the dominant normal axis
        axis = n.abs().argmax(-1)
        u = torch.where(axis == 0, q[:, 2], q[:, 0])
        v = torch.where(axis == 1, q[:, 2], q[:, 1])
        pattern = _texture(m.texture, u, v, seed + 13 * i)
        base = torch.tensor(m.color, dtype=out.dtype, device=out.device)
        albedo = base * (1 - m.contrast + 2 * m.contrast * pattern)[:, None]
        diffuse = (n @ (-l_dir)).clamp_min(0)
        out[sel] = albedo * (0.35 + 0.65 * diffuse)[:, None]
    miss = hits.index < 0
    if bool(miss.any()):
        sky_c = torch.tensor(sky, dtype=out.dtype, device=out.device)
        d = directions[miss]
        elevation = (-d[:, 1] / d.norm(dim=-1)).clamp(0, 1)  # brighter towards the horizon
        out[miss] = sky_c * (1.0 - 0.35 * elevation)[:, None] + 0.1 * (1 - elevation)[:, None]
    return out.clamp(0, 1)
