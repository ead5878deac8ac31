"""Shared helpers of the tests of ``oasis_modules.mde``: fast random-weight models and the official key layout."""

from __future__ import annotations

import math

import torch

from oasis_modules.mde import DepthAnythingV2

# The official configurations, written out again from the Depth Anything V2 README and dpt.py (not imported from
# the package): width, blocks, heads, head features, projected channels, tapped blocks, SwiGLU.
OFFICIAL = {
    "vits": (384, 12, 6, 64, (48, 96, 192, 384), (2, 5, 8, 11), False),
    "vitb": (768, 12, 12, 128, (96, 192, 384, 768), (2, 5, 8, 11), False),
    "vitl": (1024, 24, 16, 256, (256, 512, 1024, 1024), (4, 11, 17, 23), False),
    "vitg": (1536, 40, 24, 384, (1536, 1536, 1536, 1536), (9, 19, 29, 39), True),
}


def official_layout(encoder: str) -> dict[str, tuple[int, ...]]:
    """Every key of an official ``depth_anything_v2_<encoder>.pth`` with its shape, from the architecture alone."""
    d, depth, _, f, oc, _, swiglu = OFFICIAL[encoder]
    shapes: dict[str, tuple[int, ...]] = {
        "pretrained.cls_token": (1, 1, d),
        "pretrained.pos_embed": (1, 37 * 37 + 1, d),
        "pretrained.mask_token": (1, d),
        "pretrained.patch_embed.proj.weight": (d, 3, 14, 14),
        "pretrained.patch_embed.proj.bias": (d,),
        "pretrained.norm.weight": (d,),
        "pretrained.norm.bias": (d,),
    }
    hidden = (int(4 * d * 2 / 3) + 7) // 8 * 8
    for i in range(depth):
        b = f"pretrained.blocks.{i}."
        shapes.update({b + "norm1.weight": (d,), b + "norm1.bias": (d,), b + "norm2.weight": (d,)})
        shapes.update({b + "norm2.bias": (d,), b + "ls1.gamma": (d,), b + "ls2.gamma": (d,)})
        shapes.update({b + "attn.qkv.weight": (3 * d, d), b + "attn.qkv.bias": (3 * d,)})
        shapes.update({b + "attn.proj.weight": (d, d), b + "attn.proj.bias": (d,)})
        if swiglu:
            shapes.update({b + "mlp.w12.weight": (2 * hidden, d), b + "mlp.w12.bias": (2 * hidden,)})
            shapes.update({b + "mlp.w3.weight": (d, hidden), b + "mlp.w3.bias": (d,)})
        else:
            shapes.update({b + "mlp.fc1.weight": (4 * d, d), b + "mlp.fc1.bias": (4 * d,)})
            shapes.update({b + "mlp.fc2.weight": (d, 4 * d), b + "mlp.fc2.bias": (d,)})
    h = "depth_head."
    for i, c in enumerate(oc):
        shapes.update({f"{h}projects.{i}.weight": (c, d, 1, 1), f"{h}projects.{i}.bias": (c,)})
        shapes[f"{h}scratch.layer{i + 1}_rn.weight"] = (f, c, 3, 3)
    shapes.update({f"{h}resize_layers.0.weight": (oc[0], oc[0], 4, 4), f"{h}resize_layers.0.bias": (oc[0],)})
    shapes.update({f"{h}resize_layers.1.weight": (oc[1], oc[1], 2, 2), f"{h}resize_layers.1.bias": (oc[1],)})
    shapes.update({f"{h}resize_layers.3.weight": (oc[3], oc[3], 3, 3), f"{h}resize_layers.3.bias": (oc[3],)})
    for r in range(1, 5):
        p = f"{h}scratch.refinenet{r}."
        shapes.update({p + "out_conv.weight": (f, f, 1, 1), p + "out_conv.bias": (f,)})
        for u in (1, 2):
            for c in (1, 2):
                shapes[f"{p}resConfUnit{u}.conv{c}.weight"] = (f, f, 3, 3)
                shapes[f"{p}resConfUnit{u}.conv{c}.bias"] = (f,)
    shapes.update({f"{h}scratch.output_conv1.weight": (f // 2, f, 3, 3), f"{h}scratch.output_conv1.bias": (f // 2,)})
    shapes.update({f"{h}scratch.output_conv2.0.weight": (32, f // 2, 3, 3), f"{h}scratch.output_conv2.0.bias": (32,)})
    shapes.update({f"{h}scratch.output_conv2.2.weight": (1, 32, 1, 1), f"{h}scratch.output_conv2.2.bias": (1,)})
    return shapes


def fill_random_(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Give every parameter a seeded random value in the spirit of a trained network, fast (no truncated normal).

    Matrices and kernels get N(0, 1 / fan_in), biases N(0, 0.05^2), norm weights and layer scales 1, tokens and the
    positional embedding N(0, 0.02^2).
    """
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith(("cls_token", "mask_token", "pos_embed")):
                p.normal_(0.0, 0.02, generator=g)
            elif p.ndim >= 2:
                p.normal_(0.0, 1.0 / math.sqrt(p[0].numel()), generator=g)
            elif name.endswith("gamma") or (".norm" in name and name.endswith("weight")) or name.startswith("norm"):
                p.fill_(1.0)
            else:
                p.normal_(0.0, 0.05, generator=g)
    return model


def random_model(
    encoder: str = "vits",
    kind: str = "relative",
    max_depth: float | None = None,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
) -> DepthAnythingV2:
    """A random-weight ``DepthAnythingV2`` in eval mode, built on the meta device and filled (seconds, not minutes)."""
    with torch.device("meta"):
        model = DepthAnythingV2(encoder, kind=kind, max_depth=max_depth)
    model = model.to_empty(device="cpu")
    fill_random_(model, seed)
    return model.to(dtype).eval()


def meta_model(encoder: str, kind: str = "relative", max_depth: float | None = None) -> DepthAnythingV2:
    """The model on the meta device: shapes and keys only, no memory."""
    with torch.device("meta"):
        return DepthAnythingV2(encoder, kind=kind, max_depth=max_depth)
