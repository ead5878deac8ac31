r"""``ResidualHead``: a tiny encoder-decoder that corrects the Poisson prior and produces the refiner's features."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as nnf

from oasis_modules import _checks as chk
from oasis_modules import _policy

__all__ = ["ResidualHead"]

_SLOPE = 0.1  # LeakyReLU slope (in place on the normalised map: one temporary less per layer)
_GROUPS = 4  # groups of the group normalisation
GUIDANCE = ("encoder", "decoder")
"""Where the refiner's guidance features ``F`` come from: the encoder's full-resolution output (the paper's) or the
decoder's (our variant)."""


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    conv = nn.Conv2d(cin, cout, 3, stride=stride, padding=1)
    nn.init.kaiming_normal_(conv.weight, a=_SLOPE, nonlinearity="leaky_relu")
    nn.init.zeros_(conv.bias)
    return conv


def _norm(channels: int) -> nn.GroupNorm:
    """Group normalisation in groups of (up to) 4 channels' worth: per sample, so any batch size works."""
    return nn.GroupNorm(math.gcd(_GROUPS, channels), channels)


class _Block(nn.Sequential):
    """Two 3x3 convolutions, each with group normalisation and LeakyReLU; the first one may stride."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__(
            _conv(cin, cout, stride),
            _norm(cout),
            nn.LeakyReLU(_SLOPE, inplace=True),
            _conv(cout, cout),
            _norm(cout),
            nn.LeakyReLU(_SLOPE, inplace=True),
        )


def _replicate_bottom_right(x: torch.Tensor, pad_h: int, pad_w: int) -> torch.Tensor:
    """Edge-replicate ``pad_h`` rows below and ``pad_w`` columns right of ``(B, C, H, W)``.

    ``nnf.pad(mode="replicate")`` by concatenation: the same values, but a backward of plain slicing sums, since
    Inductor (torch 2.13, CPU) fails on ``replication_pad2d_backward`` for a channels-last gradient at odd sizes.
    """
    if pad_h:
        x = torch.cat([x, x[..., -1:, :].expand(*x.shape[:-2], pad_h, x.shape[-1])], -2)
    if pad_w:
        x = torch.cat([x, x[..., -1:].expand(*x.shape[:-1], pad_w)], -1)
    return x


class ResidualHead(nn.Module):
    r"""Predict a residual ``R`` on top of the prior, ``D0 = clamp(P + R, 0, d_max)``, and guidance features ``F``.

    Inputs are the image, the prior ``P``, the aligned monocular map ``E`` (``relative``) and the LiDAR mask ``M``.
    Depths enter normalised, :math:`\bar P = \mathrm{clamp}(P, 0, d_{max}) / d_{max}` and
    :math:`\bar E = \mathrm{clamp}(E, 0, d_{max}) / d_{max}`; the image is expected in ``[0, 1]`` and enters as
    ``image - 0.5``.

    Architecture, with ``features = (c_0, ..., c_L)``: an encoder of ``L + 1`` levels (level 0 at full resolution, each
    further level at half the previous one, by a stride-2 convolution), each a block of two 3x3 convolutions with group
    normalisation and LeakyReLU(0.1), taking the paper's :math:`X = [I, P, E, M_L]`, here ``[image - 0.5, P/d_max,
    E/d_max, M]``, at level 0; a decoder that, from the deepest level up, upsamples bilinearly by 2, concatenates the
    encoder's skip features of that level **and** :math:`\bar E` average-pooled to that level, and applies one 3x3
    convolution with group normalisation and LeakyReLU to ``c_l`` channels. So :math:`E` is injected "via the vision
    encoder and skip connections", as the paper writes. The paper gives no widths, depths or activations: those are our
    choices (``docs/model.md``). The guidance features ``F`` the refiner reads are, as the paper defines them ("let
    :math:`F` denote encoder features at the image resolution"), the encoder's full-resolution output (level 0,
    ``c_0`` channels; ``guidance="encoder"``, the default). ``guidance="decoder"`` (our variant) gives the refiner the
    decoder's full-resolution output instead, which has seen every level (``docs/results/index.md``, "Guidance
    features", has what it measured). A last 3x3 convolution ``r`` on the decoder's
    full-resolution output :math:`F_{dec}` gives the residual (:math:`R = f_{dec}(F)`), **bounded**:
    :math:`R = g\, d_{max} \tanh(r(F_{dec}))`, with the fixed gain
    :math:`g` = ``residual_gain`` (so :math:`|R| < g\, d_{max}`: 8 m at KITTI's 80 m with the default 0.1). That last
    layer is **zero-initialised**, so an untrained head returns ``D0 = clamp(P, 0, d_max)``, which is ``P`` exactly
    wherever ``0 <= P <= d_max``.

    The paper writes :math:`D_0 = P + R` with :math:`R = f_{dec}(F)` and clamps to ``[0, d_max]`` "in
    implementation"; how the decoder's last layer produces ``R`` is not given. The bound and the gain are our choice,
    for two measured reasons (``docs/model.md``): an unbounded residual can leave ``[0, d_max]``, where the clamp has a
    zero gradient, so a pixel pushed out never comes back; at a learning rate of 5e-3, 10-shot streets diverged that
    way (the residual reached 1.3e6 m, RMSE 12.4 m against the prior's 1.5 m), and with the bound they trained to
    0.77x the prior's RMSE. The group normalisation (per sample, in groups of ``gcd(4, c)`` channels) is ours as
    well: without it, 600 steps on 100 generated streets grew the features to 6e5, saturating the bound everywhere
    (RMSE 6.5 m). The gain sets the step size in metres: an adaptive optimiser (Adam) moves each weight of
    ``r`` by about the learning rate per step, so :math:`g\, d_{max}` scales how far ``D0`` moves per step.

    Inputs of any ``H, W`` are padded (edge replication) to a multiple of the encoder's stride ``2^L`` and the
    outputs cropped back.

    ``forward`` and ``encode`` refuse a non-finite ``image``, ``prior`` or ``relative`` (one NaN pixel would make the
    whole output NaN) and an ``image`` outside ``[0, 1]`` (beyond a slack of 1e-3: a 0-255 image): one host read
    per call, skipped while ``torch.compile`` traces or a CUDA graph is captured, and when the attribute
    ``check_values`` is ``False``. :class:`~oasis_modules.OASISDC` checks its own inputs once and runs
    :meth:`forward_unchecked` / :meth:`encode_unchecked`.

    Args:
        in_image_channels: channels of the image (3 for RGB, 1 for grey).
        features: channels per encoder level, from full resolution down.
        d_max: largest depth in metres (80 for KITTI, 10 for NYUv2); the normaliser and the upper clamp.
        residual_gain: the fixed factor :math:`g` of the residual, :math:`R = g\, d_{max} \tanh(r(F_{dec}))`.
        guidance: the features ``F`` returned for the refiner: ``"encoder"`` (the paper's: the encoder's
            full-resolution output) or ``"decoder"`` (the decoder's full-resolution output; our variant).

    Raises:
        ValueError: for a bad ``in_image_channels``, ``features``, ``d_max``, ``residual_gain`` or ``guidance``.

    Shape:
        - image: :math:`(B, C_{in}, H, W)`, in ``[0, 1]``
        - prior, relative: :math:`(B, 1, H, W)`, metres
        - mask: :math:`(B, 1, H, W)`, bool or 0 / 1 floats
        - output: ``init`` :math:`(B, 1, H, W)` metres, and ``features`` :math:`(B, c_0, H, W)`; with
          ``return_residual=True`` also the residual ``R`` :math:`(B, 1, H, W)` in metres, before the clamp

    Examples:
        >>> head = ResidualHead(features=(8, 16, 24), d_max=10.0)
        >>> image, prior = torch.rand(1, 3, 37, 50), 1.0 + 8.0 * torch.rand(1, 1, 37, 50)
        >>> mask = torch.rand(1, 1, 37, 50) < 0.05
        >>> init, feats = head(image, prior, prior, mask)
        >>> feats.shape, torch.equal(init, prior)  # untrained: the prior, exactly
        (torch.Size([1, 8, 37, 50]), True)

    """

    def __init__(
        self,
        in_image_channels: int = 3,
        features: tuple[int, ...] = (16, 32, 48, 64),
        d_max: float = 80.0,
        residual_gain: float = 0.1,
        guidance: str = "encoder",
    ) -> None:
        super().__init__()
        if guidance not in GUIDANCE:
            raise ValueError(f"guidance must be one of {GUIDANCE}, got {guidance!r}.")
        self.guidance = guidance
        self.in_image_channels = chk.int_at_least(in_image_channels, "in_image_channels", 1)
        self.features = chk.channels(features, "features")
        self.d_max = chk.positive_float(d_max, "d_max")
        self.residual_gain = chk.positive_float(residual_gain, "residual_gain")
        self.check_values = True
        levels = len(self.features)
        self.stride = 2 ** (levels - 1)
        cin = self.in_image_channels + 3  # X = [I, P, E, M_L]
        self.encoder = nn.ModuleList()
        for level, cout in enumerate(self.features):
            self.encoder.append(_Block(cin, cout, stride=1 if level == 0 else 2))
            cin = cout
        self.decoder = nn.ModuleList()
        for level in range(levels - 2, -1, -1):  # from the deepest level up
            cin = self.features[level + 1] + self.features[level] + 1  # upsampled, skip, E
            c = self.features[level]
            self.decoder.append(nn.Sequential(_conv(cin, c), _norm(c), nn.LeakyReLU(_SLOPE, inplace=True)))
        self.residual = nn.Conv2d(self.features[0], 1, 3, padding=1)
        nn.init.zeros_(self.residual.weight)
        nn.init.zeros_(self.residual.bias)

    @property
    def out_channels(self) -> int:
        """Channels of the features ``F`` (``features[0]``), the refiner's ``feature_channels``."""
        return self.features[0]

    def _check(self, image: object, prior: object, relative: object, mask: object) -> None:
        chk.tensor_4d(image, "image", self.in_image_channels, f" (in_image_channels={self.in_image_channels})")
        chk.tensor_4d(prior, "prior", 1)
        chk.tensor_4d(relative, "relative", 1)
        chk.mask_4d(mask, "mask")
        for name, x in (("prior", prior), ("relative", relative), ("mask", mask)):
            chk.same_grid(image, x, "image", name)
        if self.check_values and _policy.host_reads_allowed(image.device):
            chk.check_finite_all({"image": image, "prior": prior, "relative": relative}, unit_range="image")

    def encode(
        self, image: torch.Tensor, prior: torch.Tensor, relative: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """The guidance features ``F`` ``(B, c_0, H, W)`` alone, without the residual.

        With ``guidance="encoder"`` only the encoder's first level runs.
        """
        self._check(image, prior, relative, mask)
        return self.encode_unchecked(image, prior, relative, mask)

    def encode_unchecked(
        self, image: torch.Tensor, prior: torch.Tensor, relative: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """:meth:`encode` without the input checks, for a caller that checked them (:class:`~oasis_modules.OASISDC`)."""
        return self._features(image, prior, relative, mask, residual=False)[0]

    def _features(
        self, image: torch.Tensor, prior: torch.Tensor, relative: torch.Tensor, mask: torch.Tensor, residual: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(F, F_dec)``: the guidance features and the decoder's full-resolution output (``None`` unless needed)."""
        h, w = image.shape[-2:]
        dtype = self.residual.weight.dtype
        p = prior.clamp(0.0, self.d_max).to(dtype) / self.d_max
        e = relative.clamp(0.0, self.d_max).to(dtype) / self.d_max
        x = torch.cat([image.to(dtype) - 0.5, p, e, mask.to(dtype)], 1)
        # floor division, not (-h) % stride: under dynamic shapes that modulo defeats Inductor's range analysis
        pad_h = (h + self.stride - 1) // self.stride * self.stride - h
        pad_w = (w + self.stride - 1) // self.stride * self.stride - w
        if pad_h or pad_w:
            x = _replicate_bottom_right(x, pad_h, pad_w)
            e = _replicate_bottom_right(e, pad_h, pad_w)
        encoder_level0 = self.encoder[0](x)
        if self.guidance == "encoder" and not residual:
            return encoder_level0[..., :h, :w], None
        x, skips, guides = encoder_level0, [encoder_level0], [e]
        for block in self.encoder[1:]:
            x = block(x)
            skips.append(x)
            guides.append(nnf.avg_pool2d(guides[-1], 2))
        for i, block in enumerate(self.decoder):
            level = len(self.features) - 2 - i
            up = nnf.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
            x = block(torch.cat([up, skips[level], guides[level]], 1))
        decoded = x[..., :h, :w]
        return (encoder_level0[..., :h, :w] if self.guidance == "encoder" else decoded), decoded

    def forward(
        self,
        image: torch.Tensor,
        prior: torch.Tensor,
        relative: torch.Tensor,
        mask: torch.Tensor,
        return_residual: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor] | tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Return ``(init, features)``, and the residual ``R`` (metres) too with ``return_residual=True``."""
        self._check(image, prior, relative, mask)
        return self.forward_unchecked(image, prior, relative, mask, return_residual)

    def forward_unchecked(self, image: Tensor, prior: Tensor, relative: Tensor, mask: Tensor,
                          return_residual: bool = False) -> tuple[Tensor, ...]:  # fmt: skip
        """``forward`` without the input checks, for a caller that checked them (:class:`~oasis_modules.OASISDC`)."""
        feats, decoded = self._features(image, prior, relative, mask, residual=True)
        residual = torch.tanh(self.residual(decoded)) * (self.residual_gain * self.d_max)
        out_dtype = torch.promote_types(prior.dtype, torch.float32)
        init = (prior.to(out_dtype) + residual.to(out_dtype)).clamp(0.0, self.d_max)
        if return_residual:
            return init, feats, residual.to(out_dtype)
        return init, feats

    def extra_repr(self) -> str:
        return (
            f"in_image_channels={self.in_image_channels}, features={self.features}, d_max={self.d_max}, "
            f"residual_gain={self.residual_gain}, guidance={self.guidance!r}"
        )
