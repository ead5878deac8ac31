"""The anchor rule: which values of a sparse depth map are measurements (anchors) and which are missing.

The one rule of the package, used by the alignment, the Poisson prior, the anchor filter, the model and the
baselines: an anchor is a finite value in ``(MIN_DEPTH, d_max]``, within an optional mask. :func:`anchor_mask` is the
public, checked form (re-exported as ``oasis_modules.anchor_mask``); :func:`valid_anchors` is the computation alone,
for callers that checked their inputs.
"""

from __future__ import annotations

import torch

from oasis_modules._checks import number_above

MIN_DEPTH = 1e-3
"""Smallest depth in metres: sparse values at or below it are missing (:func:`anchor_mask`), and
:func:`~oasis_modules.align_scale_shift` returns nothing nearer."""


def check_d_max(d_max: object) -> float | None:
    """``d_max`` as a float, or ``None``: a finite number above :data:`MIN_DEPTH`, else a ``ValueError`` naming it.

    A NaN, an inf or a bound at or below 1 mm would leave no value that can be an anchor (or every value), silently.
    """
    return number_above(d_max, "d_max", MIN_DEPTH)


def masked_not_finite(count: int) -> ValueError:
    """The error for a ``mask`` that marks ``count`` non-finite values of ``sparse``."""
    return ValueError(f"sparse must be finite where mask is True, but {count} masked value(s) are not.")


def valid_anchors(sparse: torch.Tensor, mask: torch.Tensor | None, d_max: float | None = None) -> torch.Tensor:
    """:func:`anchor_mask` without the checks (no host read): ``d_max`` already checked, ``mask`` trusted."""
    ok = (sparse > MIN_DEPTH) & torch.isfinite(sparse)
    if d_max is not None:
        ok = ok & (sparse <= d_max)
    return ok if mask is None else mask & ok


def anchor_mask(sparse: torch.Tensor, mask: torch.Tensor | None = None, d_max: float | None = None) -> torch.Tensor:
    """The anchors of a sparse depth map: the finite values in ``(MIN_DEPTH, d_max]``, within ``mask`` if given.

    The one rule of the package for what a measurement is: 0, negative, NaN and infinite values are missing, and so
    are values at or below :data:`MIN_DEPTH` (1 mm) and, when ``d_max`` is given, above ``d_max`` (a 500 m return
    with ``d_max=80`` is out of the model's range, not a constraint). ``mask`` selects among the values the rule
    accepts; it cannot make a missing value an anchor.

    Args:
        sparse: ``(B, 1, H, W)`` sparse metric depth, 0 (or negative, NaN, inf) = missing.
        mask: optional ``(B, 1, H, W)`` bool mask of the pixels that may be anchors.
        d_max: optional largest depth in metres, a finite number above :data:`MIN_DEPTH`.

    Returns:
        ``(B, 1, H, W)`` bool.

    Raises:
        ValueError: if ``mask`` marks a pixel whose value is not finite, or ``d_max`` is not ``None`` or a finite
            number above :data:`MIN_DEPTH`.

    Examples:
        >>> s = torch.tensor([0.0, 0.0005, 5.0, 500.0, float("nan"), -2.0]).view(1, 1, 1, 6)
        >>> anchor_mask(s, d_max=80.0).flatten().tolist()
        [False, False, True, False, False, False]

    """
    d_max = check_d_max(d_max)
    if mask is not None:
        bad = mask & ~torch.isfinite(sparse)
        if bool(bad.any()):
            raise masked_not_finite(int(bad.sum()))
    return valid_anchors(sparse, mask, d_max)


def check_samples_have_anchors(anchors: torch.Tensor, name: str) -> None:
    """A ``ValueError`` naming ``name`` and the samples of ``anchors`` ``(B, 1, H, W)`` without any (a host read)."""
    counts = anchors.flatten(1).sum(1)
    empty = (counts == 0).nonzero().flatten().tolist()
    if empty:
        raise ValueError(
            f"{name} needs at least one valid (positive, finite) pixel per sample; sample(s) {empty} have none."
        )
