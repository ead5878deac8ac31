"""Argument and input checks shared by the whole package, on the errors of :mod:`kornia.core.exceptions`.

Every error names the argument, what was expected and what was found. The shape, type and device checks never look
at values, so they cost no host synchronisation and trace cleanly under ``torch.compile`` and ``torch.export``; the
value checks (:func:`check_finite`) say so.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from kornia.core.check import KORNIA_CHECK
from kornia.core.exceptions import DeviceError, ShapeError, TypeCheckError


def _is_finite_number(value: object) -> bool:
    """A finite Python ``int`` or ``float`` (a ``bool`` is no number here): what the number checks below accept."""
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


def _is_positive_number(value: object) -> bool:
    return _is_finite_number(value) and value > 0


def check_depth_map(x: object, name: str, min_size: int = 3) -> torch.Tensor:
    """Check that ``x`` is a floating ``(B, 1, H, W)`` tensor with ``H, W >= min_size``.

    Raises:
        TypeError: if ``x`` is not a floating tensor.
        ValueError: if the shape is wrong.

    """
    tensor_4d(x, name, 1)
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
        raise not_finite_error(name, int(bad.sum()))


UNIT_RANGE_SLACK = 1e-3
"""How far an image in ``[0, 1]`` may overshoot the range (the rounding of an earlier resize); the same slack as
the monocular model's input check."""


def check_finite_all(tensors: dict[str, torch.Tensor], unit_range: str | None = None) -> None:
    """:func:`check_finite` for several tensors in one host read; the error names the first bad one.

    Args:
        tensors: the tensors to check, by the names the errors give them.
        unit_range: the name of one of them that must also lie in ``[0, 1]`` (an image), up to
            :data:`UNIT_RANGE_SLACK`: a 0-255 image is refused in the same host read.

    Raises:
        ValueError: naming the first non-finite tensor and its count of bad values, or the tensor outside ``[0, 1]``
            and the range of its values.

    """
    counts = torch.stack(value_counts(tensors, unit_range)).tolist()
    raise_for_value_counts(tensors, counts, unit_range)


def value_counts(tensors: dict[str, torch.Tensor], unit_range: str | None = None) -> list[torch.Tensor]:
    """The device-side counts :func:`check_finite_all` reads: non-finite values per tensor, then out-of-range ones.

    For a caller that adds counts of its own to the same host read, then calls :func:`raise_for_value_counts`.
    """
    counts = [(~torch.isfinite(t)).sum() for t in tensors.values()]
    if unit_range is not None:
        counts.append(outside_unit_range(tensors[unit_range]))
    return counts


def outside_unit_range(x: torch.Tensor) -> torch.Tensor:
    """The device-side count of the values of ``x`` outside ``[0, 1]`` by more than :data:`UNIT_RANGE_SLACK`."""
    x = x.detach()
    return ((x < -UNIT_RANGE_SLACK) | (x > 1.0 + UNIT_RANGE_SLACK)).sum()


def raise_for_value_counts(tensors: dict[str, torch.Tensor], counts: list[int], unit_range: str | None = None) -> None:
    """The errors of :func:`check_finite_all` from the counts of :func:`value_counts`, read on the host.

    ``counts`` may go on beyond them (a caller's own counts); they are ignored here.
    """
    for name, count in zip(tensors, counts, strict=False):
        if count:
            raise not_finite_error(name, count)
    if unit_range is not None and counts[len(tensors)]:
        raise unit_range_error(unit_range, tensors[unit_range], counts[len(tensors)])


def unit_range_error(name: str, x: torch.Tensor, count: int) -> ValueError:
    """The error for ``x`` (an image) with ``count`` values outside ``[0, 1]``, with its range and the 8-bit hint."""
    finite = x.detach().float()
    finite = finite[torch.isfinite(finite)]
    lo, hi = (float(v) for v in torch.aminmax(finite))
    hint = " (it looks like 8-bit values: divide by 255)" if hi > 1.5 else ""
    return ValueError(
        f"{name} must be in [0, 1], but {count} value(s) lie outside it (values in [{lo:.4g}, {hi:.4g}]){hint}."
    )


def not_finite_error(name: str, count: int) -> ValueError:
    """The error of :func:`check_finite`, for callers that counted the bad values themselves."""
    return ValueError(f"{name} must be finite everywhere, but it holds {count} NaN or infinite value(s).")


SPACES = ("disparity", "depth")
"""The spaces in which a relative monocular map can be affine to the truth (inverse depth, or depth)."""


def check_space(space: object) -> str:
    """``space`` if it is one of :data:`SPACES`, else a ``ValueError`` naming it."""
    if space not in SPACES:
        raise ValueError(f"space must be one of {SPACES}, got {space!r}.")
    return str(space)


def check_positive(value: float | None, name: str, allow_none: bool = True) -> None:
    """Check a positive scalar hyper-parameter."""
    if value is None:
        KORNIA_CHECK(allow_none, f"{name} must be a positive number, got None.")
        return
    if not _is_positive_number(value):
        raise ValueError(f"{name} must be a positive number, got {value!r}.")


def number_above(value: object, name: str, low: float, allow_none: bool = True) -> float | None:
    """``value`` as a float if it is a finite number above ``low``; ``None`` passes when ``allow_none``.

    Raises:
        ValueError: naming ``name``, the bound and ``value``, for anything else (NaN, inf, a string, a bool).

    """
    if value is None and allow_none:
        return None
    if not _is_finite_number(value) or value <= low:
        none = "None or " if allow_none else ""
        raise ValueError(f"{name} must be {none}a finite number above {low:g}, got {value!r}.")
    return float(value)


def compute_dtype(*tensors: torch.Tensor) -> torch.dtype:
    """The dtype to compute in and to return: the promoted input dtype, at least float32.

    The package's one output-dtype policy: depth maps come out in at least float32 (bf16 holds 80 m to 0.3 m), from
    the prior, the alignment, the head and the refiner alike; float64 inputs stay float64.
    """
    out = torch.float32
    for t in tensors:
        out = torch.promote_types(out, t.dtype)
    return out


def positive_float(value: object, name: str) -> float:
    """``value`` as a float, or a ``ValueError`` unless it is a finite number above 0."""
    if not _is_positive_number(value):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}.")
    return float(value)


def non_negative_float(value: object, name: str) -> float:
    if not _is_finite_number(value) or value < 0:
        raise ValueError(f"{name} must be a non-negative finite number, got {value!r}.")
    return float(value)


def int_at_least(value: object, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        kind = "a positive integer" if low == 1 else f"an integer >= {low}"
        raise ValueError(f"{name} must be {kind}, got {value!r}.")
    return int(value)


def open_unit(value: object, name: str) -> float:
    if not _is_finite_number(value) or not 0 < value < 1:
        raise ValueError(f"{name} must be a number in (0, 1), got {value!r}.")
    return float(value)


def size_pair(size: object, name: str) -> tuple[int, int]:
    """``size`` as a ``(height, width)`` pair of positive integers (NumPy integers accepted), else a ``ValueError``."""
    ok = isinstance(size, (tuple, list)) and len(size) == 2
    ok = ok and all(
        isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s > 0
        for s in size  # type: ignore[union-attr]
    )
    if not ok:
        raise ValueError(f"{name} must be a pair of positive integers (height, width), got {size!r}.")
    return int(size[0]), int(size[1])  # type: ignore[index]


def kernel_sizes(value: object, name: str = "kernel_sizes") -> tuple[int, ...]:
    """A non-empty sequence of distinct odd positive window sizes."""
    if isinstance(value, int) and not isinstance(value, bool):
        value = (value,)
    if not isinstance(value, Sequence) or isinstance(value, str) or len(value) == 0:
        raise ValueError(f"{name} must be a non-empty sequence of odd positive integers, got {value!r}.")
    for k in value:
        if isinstance(k, bool) or not isinstance(k, int) or k < 1 or k % 2 == 0:
            raise ValueError(
                f"{name} must hold odd positive integers (a window needs a centre pixel), got {k!r} in {value!r}."
            )
    if len(set(value)) != len(value):
        raise ValueError(f"{name} must not repeat a size, got {value!r}.")
    return tuple(int(k) for k in value)


def channels(value: object, name: str) -> tuple[int, ...]:
    """A non-empty sequence of positive channel counts."""
    if not isinstance(value, Sequence) or isinstance(value, str) or len(value) == 0:
        raise ValueError(f"{name} must be a non-empty sequence of positive integers, got {value!r}.")
    for v in value:
        int_at_least(v, f"every entry of {name}", 1)
    return tuple(int(v) for v in value)


def _shape_4d(x: torch.Tensor, name: str, channels: int | None, what: str = "") -> None:
    """The ``(B, C, H, W)`` shape test of a tensor, with ``C == channels`` when given."""
    if x.ndim != 4 or (channels is not None and x.shape[1] != channels):
        c = str(channels) if channels is not None else "C"
        raise ShapeError(
            f"{name} must have shape (B, {c}, H, W){what}, got {tuple(x.shape)}.",
            actual_shape=list(x.shape),
            expected_shape=["B", c, "H", "W"],
        )
    if x.shape[0] == 0:
        raise ShapeError(
            f"{name} has batch size 0 (shape {tuple(x.shape)}): at least one sample is needed.",
            actual_shape=list(x.shape),
            expected_shape=[">=1", x.shape[1], "H", "W"],
        )


def tensor_4d(x: object, name: str, channels: int | None = None, what: str = "", floating: bool = True) -> torch.Tensor:
    """Check a ``(B, C, H, W)`` tensor, with ``C == channels`` when given, floating unless ``floating=False``."""
    if not isinstance(x, torch.Tensor):
        c = channels if channels is not None else "C"
        raise TypeCheckError(f"{name} must be a torch.Tensor of shape (B, {c}, H, W){what}, got {type(x).__name__}.")
    if floating and not x.is_floating_point():
        raise TypeCheckError(f"{name} must be a floating point tensor, got dtype {x.dtype}.")
    _shape_4d(x, name, channels, what)
    return x


def mask_4d(x: object, name: str) -> torch.Tensor:
    """Check a ``(B, 1, H, W)`` bool or floating (0 / 1) mask."""
    if not isinstance(x, torch.Tensor):
        raise TypeCheckError(f"{name} must be a bool or floating torch.Tensor of shape (B, 1, H, W).")
    if not (x.dtype == torch.bool or x.is_floating_point()):
        raise TypeCheckError(f"{name} must be a bool or floating point tensor, got dtype {x.dtype}.")
    _shape_4d(x, name, 1)
    return x


def same_grid(ref: torch.Tensor, x: torch.Tensor, ref_name: str, name: str) -> None:
    """``x`` has the batch size, height, width and device of ``ref``."""
    if x.shape[0] != ref.shape[0] or x.shape[-2:] != ref.shape[-2:]:
        raise ShapeError(
            f"{name} must have the batch size and spatial size of {ref_name}: {ref_name} has shape "
            f"{tuple(ref.shape)}, {name} has shape {tuple(x.shape)}.",
            actual_shape=list(x.shape),
            expected_shape=[ref.shape[0], x.shape[1], *ref.shape[-2:]],
        )
    if x.device != ref.device:
        raise DeviceError(
            f"{name} must be on the same device as {ref_name}: {ref_name} is on {ref.device}, {name} is on {x.device}.",
            actual_devices=[ref.device, x.device],
            expected_device=ref.device,
        )


def rgb_images(images: object, name: str = "images") -> torch.Tensor:
    """Check a ``(B, 3, H, W)`` RGB batch: uint8, or floating in ``[0, 1]``; return it as a floating tensor.

    The floating range check is one host read; it allows :data:`UNIT_RANGE_SLACK` of overshoot.
    """
    tensor_4d(images, name, 3, " (RGB)", floating=False)
    if images.shape[0] == 0 or images.shape[-1] == 0 or images.shape[-2] == 0:
        raise ShapeError(
            f"{name} must not be empty, got shape {tuple(images.shape)}.",
            actual_shape=list(images.shape),
            expected_shape=["B>=1", "3", "H>=1", "W>=1"],
        )
    if images.dtype == torch.uint8:
        return images.float() / 255.0
    if not images.is_floating_point():
        raise TypeCheckError(f"{name} must be uint8 or a floating tensor in [0, 1], got dtype {images.dtype}.")
    lo, hi = torch.aminmax(images.detach().float())
    lo, hi = float(lo), float(hi)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{name} must be finite everywhere, but it holds NaN or infinite values.")
    if lo < -UNIT_RANGE_SLACK or hi > 1.0 + UNIT_RANGE_SLACK:
        hint = " (it looks like 8-bit values: divide by 255, or pass the uint8 tensor)" if hi > 1.5 else ""
        raise ValueError(f"{name} must be RGB in [0, 1], got values in [{lo:.4g}, {hi:.4g}]{hint}.")
    return images
