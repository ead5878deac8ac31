"""The one recipe for a simulated monocular map on real data: leak-free by default, an oracle only on request.

Where no monocular network can run, a relative map has to be simulated. On generated scenes the exact depth is known
and :func:`~oasis_modules.synthetic.simulate_relative_depth` is applied to it. On real frames there is no dense true
depth, so the surrogate needs a dense depth to distort; which one decides what the comparison means:

* ``source="sparse"`` (the default, **leak-free**): a harmonic densification of the sparse input, the only depth a
  completion method is given (:func:`~oasis_modules.baselines.laplace_fill`). Nothing that is scored enters the map.
  Such a map carries no structure the Laplace fill lacks, so a method guided by it can at best roughly match that
  fill; a real monocular network adds the image's structure, which this surrogate cannot.
* ``source="gt"`` (an **oracle**, an upper bound, never a method result): a harmonic densification of the ground
  truth, completed by the sparse input where the ground truth has no value. The map then carries the scene's true
  structure, as a perfect-structure monocular model would, but it has seen the pixels it is scored on.

``oasis-dc evaluate --surrogate STRENGTH [--surrogate-source gt]`` and ``benchmarks/real_samples.py`` both use
:func:`surrogate_relative_map`.
"""

from __future__ import annotations

import torch

from oasis_modules import _checks as chk
from oasis_modules._anchor_rule import anchor_mask, check_samples_have_anchors
from oasis_modules.baselines import laplace_fill
from oasis_modules.synthetic.mde import simulate_relative_depth

__all__ = ["SURROGATE_SOURCES", "surrogate_relative_map"]

SURROGATE_SOURCES = ("sparse", "gt")
"""The dense depths :func:`surrogate_relative_map` can simulate from: the sparse input (leak-free) or the ground
truth (oracle structure, an upper bound)."""


def surrogate_relative_map(
    sparse: torch.Tensor,
    strength: float = 1.0,
    seed: int = 0,
    *,
    source: str = "sparse",
    gt: torch.Tensor | None = None,
) -> torch.Tensor:
    r"""A simulated monocular relative map of a real frame: ``simulate_relative_depth(laplace_fill(depth), ...)``.

    With the default ``source="sparse"`` the map is made from the sparse input alone (leak-free: a method compared on
    it is given nothing it is scored on). ``source="gt"`` makes it from the ground truth (completed by ``sparse`` where
    the ground truth is missing): the **oracle structure** set-up, an upper bound of what a monocular map with the
    scene's true structure would give, never to be reported as a method result.

    Args:
        sparse: sparse metric depth, the input of the completion; 0 / negative / non-finite = missing.
        strength: the surrogate's distortion strength (1 = calibrated to a fitted AbsRel of 0.08 on dense depth,
            0 = an exact affine disparity of the densified depth).
        seed: seed of the surrogate's random scale, shift and distortion (one draw per sample).
        source: ``"sparse"`` (leak-free, default) or ``"gt"`` (oracle structure).
        gt: the ground truth; required with ``source="gt"`` and refused otherwise, so that a leak-free map is
            never made with the scored depth at hand.

    Returns:
        Non-negative relative disparity (larger is closer) with an unknown scale and shift, float32.

    Raises:
        TypeError: if ``sparse`` (or ``gt``) is not a floating tensor.
        ValueError: if a shape is wrong or ``gt`` does not match ``sparse``, if ``strength`` is negative or not
            finite, if ``seed`` is not a non-negative integer, if ``source`` is unknown, if ``gt`` is missing with
            ``source="gt"`` or given with ``source="sparse"``, or if a sample has no valid pixel to densify.

    Shape:
        - sparse: :math:`(B, 1, H, W)`, with :math:`H, W \ge 3`.
        - gt: :math:`(B, 1, H, W)`, on the device of ``sparse``.
        - Output: :math:`(B, 1, H, W)`.

    Examples:
        >>> depth = torch.linspace(2, 20, 24 * 32).view(1, 1, 24, 32)
        >>> sparse = torch.zeros_like(depth)
        >>> sparse[..., ::4, ::4] = depth[..., ::4, ::4]
        >>> rel = surrogate_relative_map(sparse, 1.0, seed=0)
        >>> rel.shape, bool((rel >= 0).all())
        (torch.Size([1, 1, 24, 32]), True)
        >>> oracle = surrogate_relative_map(sparse, 1.0, seed=0, source="gt", gt=depth)  # an upper bound only
        >>> torch.equal(rel, oracle)
        False
        >>> surrogate_relative_map(sparse, gt=depth)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: gt is only read with source='gt' (the oracle); the leak-free surrogate ... pass gt=None.

    """
    chk.check_depth_map(sparse, "sparse")
    strength = chk.non_negative_float(strength, "strength")
    seed = chk.int_at_least(seed, "seed", 0)
    if source not in SURROGATE_SOURCES:
        raise ValueError(
            f"source must be 'sparse' (leak-free) or 'gt' (oracle structure, an upper bound), got {source!r}."
        )
    if source == "sparse":
        if gt is not None:
            raise ValueError(
                "gt is only read with source='gt' (the oracle); the leak-free surrogate (source='sparse') is made "
                "from the sparse input alone: pass gt=None."
            )
        check_samples_have_anchors(anchor_mask(sparse), "sparse")
        dense_from = sparse
    else:
        if gt is None:
            raise ValueError("source='gt' (the oracle-structure surrogate) needs the ground truth: pass gt=.")
        chk.check_depth_map(gt, "gt")
        chk.check_same_shape_device(sparse, gt, "sparse", "gt")
        known = anchor_mask(gt)
        dense_from = torch.where(known, gt.to(sparse.dtype), torch.where(anchor_mask(sparse), sparse, 0.0))
        check_samples_have_anchors(anchor_mask(dense_from), "gt (with sparse)")
    with torch.no_grad():
        return simulate_relative_depth(laplace_fill(dense_from.detach().float()), strength, seed=seed)
