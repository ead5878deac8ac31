"""The DPT decoder of Depth Anything V2: four ViT token maps in, one dense map out.

The module names follow the official checkpoints (``depth_head.projects``, ``depth_head.resize_layers``,
``depth_head.scratch.layer{1-4}_rn``, ``depth_head.scratch.refinenet{1-4}``, ``depth_head.scratch.output_conv1``,
``depth_head.scratch.output_conv2``), so that their ``depth_head.*`` weights load with ``strict=True`` and no renaming.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as nnf

__all__ = ["DPTHead"]

_PATCH = 14  # DINOv2 patch size: the head returns a map of 14 x 14 pixels per token
_HEAD_HIDDEN = 32  # channels of the last hidden convolution, the same in every official configuration
_ACTIVATIONS = ("relu", "sigmoid")


class _ResidualConvUnit(nn.Module):
    """``x + conv2(relu(conv1(relu(x))))`` with 3 x 3 convolutions (pre-activation residual unit)."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, kernel_size=3, padding=1)
        self.conv2 = nn.Conv2d(features, features, kernel_size=3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv1(nnf.relu(x))
        return x + self.conv2(nnf.relu(out))


class _FusionBlock(nn.Module):
    """Add the (refined) lateral map to the coarser path, refine, upsample and project with a 1 x 1 convolution."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, kernel_size=1)
        self.resConfUnit1 = _ResidualConvUnit(features)  # noqa: N815 - the checkpoint's name
        self.resConfUnit2 = _ResidualConvUnit(features)  # noqa: N815 - the checkpoint's name

    def forward(
        self, path: torch.Tensor, lateral: torch.Tensor | None = None, size: Sequence[int] | None = None
    ) -> torch.Tensor:
        if lateral is not None:
            path = path + self.resConfUnit1(lateral)
        path = self.resConfUnit2(path)
        if size is None:
            path = nnf.interpolate(path, scale_factor=2.0, mode="bilinear", align_corners=True)
        else:
            path = nnf.interpolate(path, size=tuple(size), mode="bilinear", align_corners=True)
        return self.out_conv(path)


class DPTHead(nn.Module):
    r"""The dense prediction (DPT) head of Depth Anything V2.

    The four token maps of the encoder, each ``(B, N, D)`` with ``N = h * w`` patch tokens, are laid out as images
    ``(B, D, h, w)``, projected to ``out_channels[i]`` channels by 1 x 1 convolutions and brought to the scales
    ``4, 2, 1, 1/2`` of the patch grid (transposed convolutions of stride 4 and 2, identity, a stride-2 convolution).
    Each is mapped to ``features`` channels (3 x 3, no bias), then fused from coarse to fine by four refinement blocks
    (residual units, bilinear upsampling with ``align_corners=True``, 1 x 1 projection). The result, at 8 times the
    patch grid, goes through a 3 x 3 convolution to ``features // 2`` channels, is resized bilinearly to
    ``(14 h, 14 w)`` and ends in ``conv 3x3 -> ReLU -> conv 1x1 -> activation``.

    Args:
        in_channels: width ``D`` of the encoder tokens.
        features: channels of the fusion path (64, 128, 256 or 384 in the official models).
        out_channels: channels of the four projected maps.
        activation: ``"relu"`` (relative models) or ``"sigmoid"`` (metric models, before the scaling by
            ``max_depth``).

    Raises:
        ValueError: on non-positive widths, a wrong number of ``out_channels`` or an unknown activation.

    Shape:
        - tokens: four tensors :math:`(B, h w, D)`
        - output: :math:`(B, 1, 14 h, 14 w)`

    Examples:
        >>> head = DPTHead(in_channels=16, features=8, out_channels=(4, 8, 16, 16))
        >>> tokens = [torch.rand(2, 3 * 5, 16) for _ in range(4)]
        >>> head(tokens, 3, 5).shape
        torch.Size([2, 1, 42, 70])

    """

    def __init__(
        self,
        in_channels: int,
        features: int,
        out_channels: Sequence[int],
        activation: str = "relu",
    ) -> None:
        super().__init__()
        out_channels = tuple(out_channels)
        if len(out_channels) != 4:
            raise ValueError(f"out_channels must hold 4 channel counts, got {len(out_channels)}: {out_channels}.")
        for name, value in (("in_channels", in_channels), ("features", features)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 2:
                raise ValueError(f"{name} must be an integer >= 2, got {value!r}.")
        if any(isinstance(c, bool) or not isinstance(c, int) or c < 1 for c in out_channels):
            raise ValueError(f"out_channels must be positive integers, got {out_channels}.")
        if activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {_ACTIVATIONS}, got {activation!r}.")
        self.in_channels = in_channels
        self.features = features
        self.out_channels = out_channels
        self.activation = activation

        self.projects = nn.ModuleList(nn.Conv2d(in_channels, c, kernel_size=1) for c in out_channels)
        c0, c1, _, c3 = out_channels
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(c0, c0, kernel_size=4, stride=4),
                nn.ConvTranspose2d(c1, c1, kernel_size=2, stride=2),
                nn.Identity(),
                nn.Conv2d(c3, c3, kernel_size=3, stride=2, padding=1),
            ]
        )
        scratch = nn.Module()
        for i, c in enumerate(out_channels, start=1):
            setattr(scratch, f"layer{i}_rn", nn.Conv2d(c, features, kernel_size=3, padding=1, bias=False))
        for i in range(1, 5):
            setattr(scratch, f"refinenet{i}", _FusionBlock(features))
        scratch.output_conv1 = nn.Conv2d(features, features // 2, kernel_size=3, padding=1)
        scratch.output_conv2 = nn.Sequential(
            nn.Conv2d(features // 2, _HEAD_HIDDEN, kernel_size=3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(_HEAD_HIDDEN, 1, kernel_size=1),
            nn.ReLU(inplace=True) if activation == "relu" else nn.Sigmoid(),
        )
        self.scratch = scratch

    def forward(self, tokens: Sequence[torch.Tensor], patch_h: int, patch_w: int) -> torch.Tensor:
        """Decode the four token maps of a ``patch_h x patch_w`` patch grid into a ``(B, 1, 14 h, 14 w)`` map."""
        if len(tokens) != 4:
            raise ValueError(f"tokens must hold the 4 encoder outputs, got {len(tokens)}.")
        maps = []
        for i, t in enumerate(tokens):
            if t.ndim != 3 or t.shape[1] != patch_h * patch_w or t.shape[2] != self.in_channels:
                raise ValueError(
                    f"tokens[{i}] must have shape (B, {patch_h} * {patch_w}, {self.in_channels}), got {tuple(t.shape)}."
                )
            x = t.transpose(1, 2).reshape(t.shape[0], t.shape[2], patch_h, patch_w)
            maps.append(self.resize_layers[i](self.projects[i](x)))
        s = self.scratch
        l1, l2, l3, l4 = (getattr(s, f"layer{i + 1}_rn")(m) for i, m in enumerate(maps))
        path = s.refinenet4(l4, size=l3.shape[-2:])
        path = s.refinenet3(path, l3, size=l2.shape[-2:])
        path = s.refinenet2(path, l2, size=l1.shape[-2:])
        path = s.refinenet1(path, l1)
        out = s.output_conv1(path)
        out = nnf.interpolate(out, size=(patch_h * _PATCH, patch_w * _PATCH), mode="bilinear", align_corners=True)
        return s.output_conv2(out)

    def extra_repr(self) -> str:
        return (
            f"in_channels={self.in_channels}, features={self.features}, out_channels={self.out_channels}, "
            f"activation={self.activation!r}"
        )
