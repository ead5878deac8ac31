"""Input validation shared by the public functions, built on :mod:`kornia.core.check`.

Every error names the argument, what was expected and what was found.
"""

from __future__ import annotations

import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from kornia.core.exceptions import DeviceError, ShapeError, TypeCheckError


def check_depth_map(x: object, name: str, min_size: int = 3) -> torch.Tensor:
    """Check that ``x`` is a floating ``(B, 1, H, W)`` tensor with ``H, W >= min_size``.

    Raises:
        TypeError: if ``x`` is not a floating tensor.
        ValueError: if the shape is wrong.

    """
    if not isinstance(x, torch.Tensor):
        raise TypeCheckError(f"{name} must be a torch.Tensor of shape (B, 1, H, W), got {type(x).__name__}.")
    if not x.is_floating_point():
        raise TypeCheckError(f"{name} must be a floating point tensor, got dtype {x.dtype}.")
    KORNIA_CHECK_SHAPE(x, ["B", "1", "H", "W"], msg=f"{name} must have shape (B, 1, H, W), got {tuple(x.shape)}.")
    h, w = x.shape[-2:]
    if h < min_size or w < min_size:
        raise ShapeError(
            f"{name} must be at least {min_size}x{min_size} pixels (H, W >= {min_size}), got shape {tuple(x.shape)}.",
            actual_shape=list(x.shape),
            expected_shape=["B", "1", f">={min_size}", f">={min_size}"],
        )
    return x


def check_same_shape_device(x: torch.Tensor, y: torch.Tensor, x_name: str, y_name: str) -> None:
    """Check that ``y`` has the shape and device of ``x``, naming both arguments in the error."""
    if x.shape != y.shape:
        raise ShapeError(
            f"{y_name} must have the same shape as {x_name}: {x_name} has shape {tuple(x.shape)}, "
            f"{y_name} has shape {tuple(y.shape)}.",
            actual_shape=list(y.shape),
            expected_shape=list(x.shape),
        )
    if x.device != y.device:
        raise DeviceError(
            f"{y_name} must be on the same device as {x_name}: {x_name} is on {x.device}, {y_name} is on {y.device}.",
            actual_devices=[x.device, y.device],
            expected_device=x.device,
        )


def check_mask(mask: object, like: torch.Tensor, like_name: str, name: str = "mask") -> torch.Tensor:
    """Check an optional bool anchor mask against the tensor it describes."""
    if not isinstance(mask, torch.Tensor):
        raise TypeCheckError(
            f"{name} must be a bool torch.Tensor of shape {tuple(like.shape)}, got {type(mask).__name__}."
        )
    if mask.dtype != torch.bool:
        raise TypeCheckError(f"{name} must have dtype torch.bool, got {mask.dtype}.")
    check_same_shape_device(like, mask, like_name, name)
    return mask


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise a ``ValueError`` if ``x`` holds NaN or infinite values (one host synchronisation)."""
    bad = ~torch.isfinite(x)
    if bool(bad.any()):
        count = int(bad.sum())
        raise ValueError(f"{name} must be finite everywhere, but it holds {count} NaN or infinite value(s).")


def check_positive(value: float | None, name: str, allow_none: bool = True) -> None:
    """Check a positive scalar hyper-parameter."""
    if value is None:
        KORNIA_CHECK(allow_none, f"{name} must be a positive number, got None.")
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0 or value != value:
        raise ValueError(f"{name} must be a positive number, got {value!r}.")


def compute_dtype(*tensors: torch.Tensor) -> tuple[torch.dtype, torch.dtype]:
    """The dtype to return (the promoted input dtype) and the one to compute in (at least float32)."""
    out = tensors[0].dtype
    for t in tensors[1:]:
        out = torch.promote_types(out, t.dtype)
    work = torch.float64 if out == torch.float64 else torch.float32
    return out, work
