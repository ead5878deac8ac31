"""An independent, functional Depth Anything V2 forward pass, straight from a state dict, for the tests.

Written from the official architecture (DINOv2 with layer scale, positional embedding interpolated bicubically with
the 0.1 offset; DPT head with pre-activation residual units and ``align_corners=True`` upsampling) with plain
``torch.nn.functional`` ops and explicit softmax attention; it shares no code with ``oasis_modules.mde``.
"""

from __future__ import annotations

import math

import torch
from torch.nn import functional as nnf


def _ln(x, sd, key, eps=1e-6):
    return nnf.layer_norm(x, (x.shape[-1],), sd[key + ".weight"], sd[key + ".bias"], eps=eps)


def _lin(x, sd, key):
    return nnf.linear(x, sd[key + ".weight"], sd[key + ".bias"])


def ref_block(t: torch.Tensor, sd: dict, prefix: str, heads: int) -> torch.Tensor:
    """One DINOv2 block: pre-norm attention and MLP (GELU or SwiGLU), each scaled by its layer scale."""
    b, n, d = t.shape
    y = _ln(t, sd, prefix + "norm1")
    qkv = _lin(y, sd, prefix + "attn.qkv").reshape(b, n, 3, heads, d // heads).permute(2, 0, 3, 1, 4)
    q, k, v = qkv[0], qkv[1], qkv[2]
    attn = ((q @ k.transpose(-2, -1)) / math.sqrt(d // heads)).softmax(-1)
    y = _lin((attn @ v).transpose(1, 2).reshape(b, n, d), sd, prefix + "attn.proj")
    t = t + sd[prefix + "ls1.gamma"] * y
    y = _ln(t, sd, prefix + "norm2")
    if prefix + "mlp.w12.weight" in sd:
        gate, up = _lin(y, sd, prefix + "mlp.w12").chunk(2, dim=-1)
        y = _lin(nnf.silu(gate) * up, sd, prefix + "mlp.w3")
    else:
        y = _lin(nnf.gelu(_lin(y, sd, prefix + "mlp.fc1")), sd, prefix + "mlp.fc2")
    return t + sd[prefix + "ls2.gamma"] * y


def ref_encoder(sd: dict, x: torch.Tensor, layers, heads: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``(patch tokens, class token)`` of the tapped blocks, layer-normalised, as DINOv2's get_intermediate_layers."""
    p = "pretrained."
    b, _, hh, ww = x.shape
    t = nnf.conv2d(x, sd[p + "patch_embed.proj.weight"], sd[p + "patch_embed.proj.bias"], stride=14)
    h, w = t.shape[-2:]
    t = torch.cat([sd[p + "cls_token"].expand(b, -1, -1), t.flatten(2).transpose(1, 2)], dim=1)
    pos = sd[p + "pos_embed"]
    n, d = pos.shape[1] - 1, pos.shape[2]
    side = int(math.sqrt(n))
    if h * w == n and hh == ww:
        t = t + pos
    else:
        grid = pos[:, 1:].reshape(1, side, side, d).permute(0, 3, 1, 2).float()
        grid = nnf.interpolate(grid, scale_factor=((h + 0.1) / side, (w + 0.1) / side), mode="bicubic")
        t = t + torch.cat([pos[:, :1], grid.permute(0, 2, 3, 1).reshape(1, h * w, d)], dim=1)
    depth = 1 + max(int(k.split(".")[2]) for k in sd if k.startswith(p + "blocks."))
    out = []
    for i in range(depth):
        t = ref_block(t, sd, f"{p}blocks.{i}.", heads)
        if i in layers:
            z = _ln(t, sd, p + "norm")
            out.append((z[:, 1:], z[:, 0]))
    return out


def _rcu(x, sd, key):
    y = nnf.conv2d(nnf.relu(x), sd[key + ".conv1.weight"], sd[key + ".conv1.bias"], padding=1)
    return x + nnf.conv2d(nnf.relu(y), sd[key + ".conv2.weight"], sd[key + ".conv2.bias"], padding=1)


def ref_head(sd: dict, tokens, h: int, w: int, metric: bool) -> torch.Tensor:
    """The DPT head: reassemble at scales 4, 2, 1, 1/2, fuse coarse to fine, upsample to 14 h x 14 w."""
    p = "depth_head."
    maps = []
    for i, t in enumerate(tokens):
        x = t.transpose(1, 2).reshape(t.shape[0], t.shape[2], h, w)
        x = nnf.conv2d(x, sd[f"{p}projects.{i}.weight"], sd[f"{p}projects.{i}.bias"])
        rw, rb = sd.get(f"{p}resize_layers.{i}.weight"), sd.get(f"{p}resize_layers.{i}.bias")
        if i == 0:
            x = nnf.conv_transpose2d(x, rw, rb, stride=4)
        elif i == 1:
            x = nnf.conv_transpose2d(x, rw, rb, stride=2)
        elif i == 3:
            x = nnf.conv2d(x, rw, rb, stride=2, padding=1)
        maps.append(nnf.conv2d(x, sd[f"{p}scratch.layer{i + 1}_rn.weight"], padding=1))

    def fuse(r, path, lateral, size):
        key = f"{p}scratch.refinenet{r}"
        if lateral is not None:
            path = path + _rcu(lateral, sd, key + ".resConfUnit1")
        path = _rcu(path, sd, key + ".resConfUnit2")
        if size is None:
            path = nnf.interpolate(path, scale_factor=2, mode="bilinear", align_corners=True)
        else:
            path = nnf.interpolate(path, size=size, mode="bilinear", align_corners=True)
        return nnf.conv2d(path, sd[key + ".out_conv.weight"], sd[key + ".out_conv.bias"])

    path = fuse(4, maps[3], None, maps[2].shape[-2:])
    path = fuse(3, path, maps[2], maps[1].shape[-2:])
    path = fuse(2, path, maps[1], maps[0].shape[-2:])
    path = fuse(1, path, maps[0], None)
    s = p + "scratch."
    out = nnf.conv2d(path, sd[s + "output_conv1.weight"], sd[s + "output_conv1.bias"], padding=1)
    out = nnf.interpolate(out, size=(14 * h, 14 * w), mode="bilinear", align_corners=True)
    out = nnf.relu(nnf.conv2d(out, sd[s + "output_conv2.0.weight"], sd[s + "output_conv2.0.bias"], padding=1))
    out = nnf.conv2d(out, sd[s + "output_conv2.2.weight"], sd[s + "output_conv2.2.bias"])
    return torch.sigmoid(out) if metric else nnf.relu(out)


def ref_forward(sd: dict, x: torch.Tensor, layers, heads: int, max_depth: float | None = None) -> torch.Tensor:
    """The whole network: ``(B, 1, H, W)`` relative disparity, or metric depth if ``max_depth`` is given."""
    tokens = [t for t, _ in ref_encoder(sd, x, layers, heads)]
    out = ref_head(sd, tokens, x.shape[-2] // 14, x.shape[-1] // 14, metric=max_depth is not None)
    return out * max_depth if max_depth is not None else out
