"""``DepthAnythingV2``: Kornia's DINOv2 encoder and a DPT head, in the layout of the official checkpoints."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from kornia.core.exceptions import DeviceError, ShapeError, TypeCheckError
from kornia.geometry.transform import resize
from torch import nn

from oasis_modules import _checks as chk
from oasis_modules._checks import check_positive
from oasis_modules.mde.dpt_head import DPTHead
from oasis_modules.mde.errors import MissingDependencyError
from oasis_modules.mde.preprocess import PATCH_SIZE, depth_anything_preprocess

__all__ = ["DEPTH_ANYTHING_V2_CONFIGS", "KINDS", "DepthAnythingV2", "EncoderConfig", "MonocularPrediction"]

KINDS = ("relative", "metric")
_SPACE_OF_KIND = {"relative": "disparity", "metric": "depth"}
_IMG_SIZE = 518  # the training resolution: the positional embedding holds (518 / 14)^2 = 37 x 37 patches


@dataclass(frozen=True)
class EncoderConfig:
    """One official Depth Anything V2 configuration: the DINOv2 encoder and the width of its DPT head."""

    embed_dim: int
    depth: int
    num_heads: int
    features: int
    out_channels: tuple[int, int, int, int]
    layers: tuple[int, int, int, int]
    ffn: str  # "mlp" or "swiglufused"


DEPTH_ANYTHING_V2_CONFIGS: dict[str, EncoderConfig] = {
    "vits": EncoderConfig(384, 12, 6, 64, (48, 96, 192, 384), (2, 5, 8, 11), "mlp"),
    "vitb": EncoderConfig(768, 12, 12, 128, (96, 192, 384, 768), (2, 5, 8, 11), "mlp"),
    "vitl": EncoderConfig(1024, 24, 16, 256, (256, 512, 1024, 1024), (4, 11, 17, 23), "mlp"),
    "vitg": EncoderConfig(1536, 40, 24, 384, (1536, 1536, 1536, 1536), (9, 19, 29, 39), "swiglufused"),
}
"""The four official configurations, by encoder name: widths, depths, heads, head widths and the tapped blocks."""

_DINOV2_MODULE = "kornia.feature.dedode.transformer.dinov2"
"""Kornia's DINOv2 (DeDoDe's copy): an internal-looking path, pinned in ``pyproject.toml`` (tested with 0.9.2)."""

_KORNIA_TESTED = "0.9.2"
_KORNIA_RANGE = ">=0.8,<0.10"  # pyproject.toml's pin

_BUILDER_NAMES = {"vits": "vit_small", "vitb": "vit_base", "vitl": "vit_large", "vitg": "vit_giant2"}


def _in_pinned_range(version: str) -> bool:
    """Whether a kornia ``version`` (``"0.9.2"``, ``"0.10.0rc1"``) lies in :data:`_KORNIA_RANGE` (0.8 <= v < 0.10).

    An unparseable version is outside it.

    Examples:
        >>> _in_pinned_range("0.9.2"), _in_pinned_range("0.10.0rc1"), _in_pinned_range("0.7.4")
        (True, False, False)

    """
    from packaging.specifiers import SpecifierSet
    from packaging.version import InvalidVersion, Version

    try:
        return SpecifierSet(_KORNIA_RANGE).contains(Version(version), prereleases=True)
    except InvalidVersion:
        return False


def _dinov2_builder(encoder: str):
    """Kornia's DINOv2 builder of ``encoder``, imported when a model is built.

    Imported here rather than with the package, so a kornia release that moves the module breaks only the building
    of a Depth Anything model (with an error that names the versions), not ``import oasis_modules``.

    Raises:
        MissingDependencyError: if :data:`_DINOV2_MODULE` (or its builder) cannot be imported from this kornia; the
            message names this kornia's version, the tested one, the pinned range and the underlying error.

    """
    import importlib

    try:
        module = importlib.import_module(_DINOV2_MODULE)
        return getattr(module, _BUILDER_NAMES[encoder])
    except (ImportError, AttributeError) as err:
        import kornia

        version = getattr(kornia, "__version__", "unknown")
        cause = " ".join(str(err).split()) or type(err).__name__
        if _in_pinned_range(version):
            advice = (
                f"this kornia is within the range pyproject.toml pins ('kornia{_KORNIA_RANGE}'; tested with "
                f"{_KORNIA_TESTED}), so its installation looks broken: reinstall it, e.g. pip install "
                f"--force-reinstall 'kornia{_KORNIA_RANGE}'"
            )
        else:
            advice = (
                f"oasis-dc is tested with kornia {_KORNIA_TESTED} and pyproject.toml pins 'kornia{_KORNIA_RANGE}': "
                f"pip install 'kornia{_KORNIA_RANGE}'"
            )
        raise MissingDependencyError(
            f"oasis-dc builds Depth Anything V2 on {_DINOV2_MODULE}.{_BUILDER_NAMES[encoder]}, which could not be "
            f"imported from this kornia ({version}): {type(err).__name__}: {cause}; {advice}."
        ) from err


class MonocularPrediction(NamedTuple):
    """A monocular map and what it means.

    ``value`` is ``(B, 1, H, W)``; ``space`` is ``"disparity"`` (affine-invariant inverse depth, from a relative
    model: pass it on as ``align_scale_shift(value, sparse, space="disparity")``) or ``"depth"`` (metres, from a
    metric model).
    """

    value: torch.Tensor
    space: str


def _check_encoder(encoder: object) -> str:
    if encoder not in DEPTH_ANYTHING_V2_CONFIGS:
        raise ValueError(f"encoder must be one of {tuple(DEPTH_ANYTHING_V2_CONFIGS)}, got {encoder!r}.")
    return str(encoder)


def _check_kind(kind: object, max_depth: object) -> float | None:
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}.")
    if kind == "relative":
        if max_depth is not None:
            raise ValueError(f"max_depth applies to kind='metric' only; kind='relative' got max_depth={max_depth!r}.")
        return None
    if max_depth is None:
        raise ValueError(
            "kind='metric' needs max_depth in metres: 20 for the indoor (Hypersim) models, 80 for the outdoor "
            "(Virtual KITTI) ones."
        )
    check_positive(max_depth, "max_depth", allow_none=False)
    return float(max_depth)  # type: ignore[arg-type]


class DepthAnythingV2(nn.Module):
    r"""Depth Anything V2: a DINOv2 ViT encoder (Kornia's) and a DPT head, loadable from the official checkpoints.

    The parameter names are those of the official files (``pretrained.*`` for the encoder, ``depth_head.*`` for the
    head), so ``model.load_state_dict(torch.load(path, weights_only=True))`` works with ``strict=True``; for files on
    disk, prefer :func:`~oasis_modules.mde.load_depth_anything_v2`, which checks them and returns a frozen model.

    The encoder runs the blocks ``layers`` of the configuration (e.g. 2, 5, 8, 11 for ``vits``) and hands their
    layer-normalised patch tokens to the head. A ``"relative"`` model ends in a ReLU and predicts an affine-invariant
    disparity (unknown scale and shift, larger = nearer); a ``"metric"`` model ends in a sigmoid scaled by
    ``max_depth`` and predicts depth in metres.

    * ``forward(x)`` is the network itself: ``x`` is an already normalised batch whose sides are multiples of 14, and
      the raw output comes back at that size.
    * :meth:`infer` takes RGB images in ``[0, 1]`` of any size, applies the official preprocessing
      (:func:`~oasis_modules.mde.depth_anything_preprocess`), runs the network and resizes the prediction back
      (bilinear, ``align_corners=True``), returning it with its meaning (:class:`MonocularPrediction`).

    A new model has random weights and all parameters trainable. The encoder keeps its 518 x 518 positional
    embedding, interpolated (bicubic) for other input sizes as DINOv2 does.

    Args:
        encoder: ``"vits"``, ``"vitb"``, ``"vitl"`` or ``"vitg"`` (see :data:`DEPTH_ANYTHING_V2_CONFIGS`).
        kind: ``"relative"`` or ``"metric"``.
        max_depth: the metric range in metres (20 indoor, 80 outdoor); only, and then necessarily, for ``"metric"``.
        input_size: the default lower bound of both network sides in :meth:`infer` (518 in the official code).

    Raises:
        ValueError: on an unknown encoder or kind, a missing or non-positive ``max_depth`` for a metric model, a
            ``max_depth`` for a relative one, or ``input_size < 14``.

    Shape:
        - forward: :math:`(B, 3, 14 h, 14 w) \to (B, 1, 14 h, 14 w)`
        - infer: :math:`(B, 3, H, W) \to (B, 1, H, W)`

    Examples:
        >>> model = DepthAnythingV2("vits").eval()
        >>> model.forward(torch.randn(1, 3, 28, 42)).shape
        torch.Size([1, 1, 28, 42])
        >>> pred = model.infer(torch.rand(1, 3, 20, 30), input_size=28)
        >>> pred.value.shape, pred.space
        (torch.Size([1, 1, 20, 30]), 'disparity')

    """

    def __init__(
        self,
        encoder: str = "vitl",
        kind: str = "relative",
        max_depth: float | None = None,
        input_size: int = _IMG_SIZE,
    ) -> None:
        super().__init__()
        self.encoder = _check_encoder(encoder)
        self.max_depth = _check_kind(kind, max_depth)
        self.kind = kind
        self.input_size = chk.int_at_least(input_size, "input_size", PATCH_SIZE)
        cfg = DEPTH_ANYTHING_V2_CONFIGS[self.encoder]
        self.config = cfg
        # drop_path_uniform only avoids a tensor .item() (the rate is 0), so that the model can be built on "meta".
        self.pretrained = _dinov2_builder(self.encoder)(
            img_size=_IMG_SIZE,
            patch_size=PATCH_SIZE,
            init_values=1.0,
            ffn_layer=cfg.ffn,
            block_chunks=0,
            drop_path_uniform=True,
        )
        self.pretrained.requires_grad_(True)  # Kornia freezes its backbone; a new model is trainable throughout
        self.depth_head = DPTHead(
            cfg.embed_dim, cfg.features, cfg.out_channels, activation="relu" if kind == "relative" else "sigmoid"
        )

    @property
    def output_space(self) -> str:
        """``"disparity"`` for a relative model, ``"depth"`` (metres) for a metric one."""
        return _SPACE_OF_KIND[self.kind]

    def _param(self) -> torch.Tensor:
        return self.pretrained.cls_token

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Run the network on a normalised ``(B, 3, 14 h, 14 w)`` batch; return the raw ``(B, 1, 14 h, 14 w)`` map.

        The input is cast to the dtype of the parameters.
        """
        if not isinstance(x, torch.Tensor) or not x.is_floating_point():
            got = type(x).__name__ if not isinstance(x, torch.Tensor) else f"dtype {x.dtype}"
            raise TypeCheckError(f"x must be a floating torch.Tensor of shape (B, 3, H, W), got {got}.")
        if x.ndim != 4 or x.shape[1] != 3 or x.shape[0] == 0:
            raise ShapeError(
                f"x must have shape (B, 3, H, W) with B >= 1, got {tuple(x.shape)}.",
                actual_shape=list(x.shape),
                expected_shape=["B", "3", "H", "W"],
            )
        h, w = int(x.shape[-2]), int(x.shape[-1])
        if h < PATCH_SIZE or w < PATCH_SIZE or h % PATCH_SIZE or w % PATCH_SIZE:
            raise ShapeError(
                f"x must have sides that are positive multiples of {PATCH_SIZE}, got {h} x {w}; "
                "use infer() for images of any size.",
                actual_shape=list(x.shape),
                expected_shape=["B", "3", "14*h", "14*w"],
            )
        p = self._param()
        if x.device != p.device:
            raise DeviceError(
                f"x must be on the model's device {p.device}, got {x.device}.",
                actual_devices=[x.device],
                expected_device=p.device,
            )
        x = x.to(p.dtype)
        tokens = self.pretrained.get_intermediate_layers(x, list(self.config.layers), return_class_token=True)
        out = self.depth_head([t for t, _ in tokens], h // PATCH_SIZE, w // PATCH_SIZE)
        if self.kind == "metric":
            out = out * self.max_depth
        return out

    def infer(self, images: torch.Tensor, input_size: int | None = None) -> MonocularPrediction:
        """Predict the monocular map of RGB images of any size, with the official pre- and post-processing.

        Args:
            images: ``(B, 3, H, W)`` RGB, uint8 or floating in ``[0, 1]``, on the model's device.
            input_size: lower bound of both network sides; ``None`` for the model's ``input_size`` (518).

        Returns:
            ``MonocularPrediction(value, space)``: ``value`` ``(B, 1, H, W)`` in the floating dtype of ``images``
            (float32 for uint8), ``space`` is :attr:`output_space`. Gradients flow when the model or the images
            require them; wrap the call in ``torch.no_grad()`` otherwise to save memory.

        Raises:
            ValueError: on a batch that is not ``(B, 3, H, W)`` RGB in ``[0, 1]``, or on another device.

        """
        x = chk.rgb_images(images)
        n = self.input_size if input_size is None else chk.int_at_least(input_size, "input_size", PATCH_SIZE)
        out_dtype = x.dtype
        h, w = int(x.shape[-2]), int(x.shape[-1])
        raw = self.forward(depth_anything_preprocess(x, n))
        work = torch.float64 if out_dtype == torch.float64 else torch.float32
        value = resize(raw.to(work), (h, w), interpolation="bilinear", align_corners=True)
        return MonocularPrediction(value.to(out_dtype), self.output_space)

    def extra_repr(self) -> str:
        return f"encoder={self.encoder!r}, kind={self.kind!r}, max_depth={self.max_depth}, input_size={self.input_size}"

    def __repr__(self) -> str:
        return f"{self.__class__.__name__}({self.extra_repr()})"
