r"""Depth-completion metrics as torchmetrics ``Metric``\ s: pixel-pooled RMSE / MAE and the KITTI devkit convention.

Every metric scores only the pixels with valid ground truth (``gt > 0`` and finite), and says how it averages:

- :class:`PooledRMSE`, :class:`PooledMAE` pool all valid pixels of all images:
  :math:`\sqrt{\sum_{i,p} e_{ip}^2 / \sum_i n_i}` and :math:`\sum_{i,p} |e_{ip}| / \sum_i n_i`, so images with more
  valid pixels weigh more.
- :class:`KITTIMetrics` follows the KITTI depth-completion devkit: RMSE, MAE, iRMSE and iMAE are computed per image
  over its valid pixels, then averaged over images (every image weighs the same); depth errors are reported in mm,
  inverse-depth errors in 1/km.

All states are sums reduced with ``dist_reduce_fx="sum"``, so the metrics are exact under DDP whatever the number of
valid pixels per batch or process. States are float64 (int64 for counts); on a device without float64 (MPS) call
``metric.set_dtype(torch.float32)``.
"""

from __future__ import annotations

import torch
from kornia.core.exceptions import ShapeError, TypeCheckError
from torchmetrics import Metric

from oasis_modules._checks import check_positive, check_same_shape_device

__all__ = ["KITTIMetrics", "PooledMAE", "PooledRMSE", "valid_depth_mask"]

_UNITS = {"m": 1.0, "mm": 1000.0}


def valid_depth_mask(target: torch.Tensor) -> torch.Tensor:
    """``True`` where the ground truth is a measurement: positive and finite.

    Examples:
        >>> valid_depth_mask(torch.tensor([0.0, 2.0, float("nan"), -1.0, float("inf")])).tolist()
        [False, True, False, False, False]

    """
    return torch.isfinite(target) & (target > 0)


def _prepare(preds: torch.Tensor, target: torch.Tensor, clamp: float | None = None):
    """Check a batch and return ``(preds, target, mask)`` as ``(B, N)`` float64 / bool tensors."""
    for name, x in (("preds", preds), ("target", target)):
        if not isinstance(x, torch.Tensor) or not x.is_floating_point():
            got = type(x).__name__ if not isinstance(x, torch.Tensor) else f"dtype {x.dtype}"
            raise TypeCheckError(f"{name} must be a floating tensor of shape (B, 1, H, W) or (B, H, W), got {got}.")
    if not (target.ndim == 3 or (target.ndim == 4 and target.shape[1] == 1)):
        raise ShapeError(
            f"target must have shape (B, 1, H, W) or (B, H, W), got {tuple(target.shape)}.",
            actual_shape=list(target.shape),
            expected_shape=["B", "1", "H", "W"],
        )
    check_same_shape_device(target, preds, "target", "preds")
    t = target.detach().flatten(1).to(torch.float64)
    p = preds.detach().flatten(1).to(torch.float64)
    mask = valid_depth_mask(t)
    bad = mask & ~torch.isfinite(p)
    if bool(bad.any()):
        raise ValueError(f"preds must be finite where target is valid, but {int(bad.sum())} such value(s) are NaN/inf.")
    if clamp is not None:
        p = p.clamp_min(clamp)
    t = torch.where(mask, t, torch.ones_like(t))  # keeps 1 / t finite off the mask
    return p, t, mask


class _PooledMetric(Metric):
    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(self, unit: str = "m", **kwargs) -> None:
        super().__init__(**kwargs)
        if unit not in _UNITS:
            raise ValueError(f"unit must be one of {tuple(_UNITS)}, got {unit!r}.")
        self.unit = unit
        self.add_state("sum_error", default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("num_pixels", default=torch.zeros((), dtype=torch.int64), dist_reduce_fx="sum")

    def _error(self, diff: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def update(self, preds: torch.Tensor, target: torch.Tensor) -> None:
        """Add the valid pixels of a batch: ``preds`` and ``target`` ``(B, 1, H, W)`` or ``(B, H, W)``, metres."""
        p, t, mask = _prepare(preds, target)
        diff = torch.where(mask, p - t, torch.zeros_like(p))
        self.sum_error += self._error(diff).sum().to(self.sum_error.dtype)
        self.num_pixels += mask.sum()

    def _mean(self) -> torch.Tensor:
        if int(self.num_pixels) == 0:
            raise RuntimeError(f"{type(self).__name__}.compute(): no valid ground-truth pixel (gt > 0) was seen.")
        return self.sum_error / self.num_pixels


class PooledRMSE(_PooledMetric):
    r"""Root-mean-square error over all valid pixels of all images: :math:`\sqrt{\sum e^2 / \sum n}`.

    Args:
        unit: ``"m"`` (metres, as NYUv2 tables) or ``"mm"``.
        kwargs: passed to :class:`torchmetrics.Metric`.

    Shape:
        - preds, target: :math:`(B, 1, H, W)` or :math:`(B, H, W)`, metres; target 0 / non-finite = missing.

    Raises:
        ValueError: at update, if ``preds`` is not finite on a valid pixel or shapes differ.
        RuntimeError: at compute, if no valid pixel was seen.

    Examples:
        >>> metric = PooledRMSE()
        >>> target = torch.tensor([[[[2.0, 0.0], [4.0, 4.0]]]])
        >>> metric.update(target + 1.0, target)  # error 1 m on the 3 valid pixels; the 0 is ignored
        >>> metric.compute().item()
        1.0

    """

    def _error(self, diff: torch.Tensor) -> torch.Tensor:
        return diff * diff

    def compute(self) -> torch.Tensor:
        return self._mean().sqrt() * _UNITS[self.unit]


class PooledMAE(_PooledMetric):
    r"""Mean absolute error over all valid pixels of all images: :math:`\sum |e| / \sum n`.

    Args:
        unit: ``"m"`` or ``"mm"``.
        kwargs: passed to :class:`torchmetrics.Metric`.

    Shape:
        - preds, target: :math:`(B, 1, H, W)` or :math:`(B, H, W)`, metres; target 0 / non-finite = missing.

    Raises:
        ValueError: at update, if ``preds`` is not finite on a valid pixel or shapes differ.
        RuntimeError: at compute, if no valid pixel was seen.

    Examples:
        >>> metric = PooledMAE(unit="mm")
        >>> metric.update(torch.full((1, 2, 2), 2.5), torch.tensor([[[2.0, 3.0], [0.0, 2.5]]]))
        >>> round(metric.compute().item(), 3)
        333.333

    """

    def _error(self, diff: torch.Tensor) -> torch.Tensor:
        return diff.abs()

    def compute(self) -> torch.Tensor:
        return self._mean() * _UNITS[self.unit]


class KITTIMetrics(Metric):
    r"""The KITTI depth-completion devkit metrics: per-image RMSE, MAE, iRMSE and iMAE, averaged over images.

    For image :math:`i` with valid pixels :math:`V_i` (``gt > 0`` and finite), :math:`n_i = |V_i|`,
    :math:`e_p = \hat d_p - d_p` in metres and :math:`\epsilon_p = 1 / \hat d_p - 1 / d_p` in 1/m:

    .. math::

        \mathrm{RMSE}_i = \sqrt{\tfrac{1}{n_i} \textstyle\sum_{V_i} e_p^2},\quad
        \mathrm{MAE}_i = \tfrac{1}{n_i} \textstyle\sum_{V_i} |e_p|,\quad
        \mathrm{iRMSE}_i = \sqrt{\tfrac{1}{n_i} \textstyle\sum_{V_i} \epsilon_p^2},\quad
        \mathrm{iMAE}_i = \tfrac{1}{n_i} \textstyle\sum_{V_i} |\epsilon_p|

    and ``compute`` returns their means over the images, times 1000: ``rmse_mm``, ``mae_mm`` (mm), ``irmse_1km``,
    ``imae_1km`` (1/km). An image without a valid pixel has no error; it is skipped and counted in ``num_skipped``
    (the devkit refuses such an image). Unlike the devkit, predictions are used as floats (not rounded to 1/256 m
    through a PNG) and are not hole-filled: they must be finite and, for the inverse errors, positive on valid pixels
    (or pass ``clamp_pred``).

    Args:
        clamp_pred: clamp predictions to at least this depth in metres before scoring (e.g. ``1e-3``); ``None``
            makes a non-positive prediction on a valid pixel an error.
        kwargs: passed to :class:`torchmetrics.Metric`.

    Shape:
        - preds, target: :math:`(B, 1, H, W)` or :math:`(B, H, W)`, metres; each batch element is one image.

    Raises:
        ValueError: at update, on non-finite or (without ``clamp_pred``) non-positive predictions on valid pixels, or
            shapes that differ.
        RuntimeError: at compute, if no image had a valid pixel.

    Examples:
        >>> metric = KITTIMetrics()
        >>> target = torch.tensor([[[10.0, 20.0]], [[10.0, 0.0]]])  # two images, the second with one valid pixel
        >>> metric.update(torch.tensor([[[11.0, 20.0]], [[10.0, 5.0]]]), target)
        >>> {k: round(v.item(), 3) for k, v in metric.compute().items()}
        {'rmse_mm': 353.553, 'mae_mm': 250.0, 'irmse_1km': 3.214, 'imae_1km': 2.273}

    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    _NAMES = ("rmse", "mae", "irmse", "imae")

    def __init__(self, clamp_pred: float | None = None, **kwargs) -> None:
        super().__init__(**kwargs)
        check_positive(clamp_pred, "clamp_pred")
        self.clamp_pred = None if clamp_pred is None else float(clamp_pred)
        for name in self._NAMES:
            self.add_state(f"sum_{name}", default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("num_images", default=torch.zeros((), dtype=torch.int64), dist_reduce_fx="sum")
        self.add_state("num_skipped", default=torch.zeros((), dtype=torch.int64), dist_reduce_fx="sum")

    def update(self, preds: torch.Tensor, target: torch.Tensor) -> None:
        """Add the per-image errors of a batch of images."""
        p, t, mask = _prepare(preds, target, self.clamp_pred)
        if self.clamp_pred is None:
            bad = mask & (p <= 0)
            if bool(bad.any()):
                raise ValueError(
                    f"preds must be positive where target is valid (inverse depth), but {int(bad.sum())} value(s) are "
                    "<= 0: pass clamp_pred (e.g. 1e-3) to clamp them."
                )
        zero = torch.zeros_like(p)
        e = torch.where(mask, p - t, zero)
        inv = torch.where(mask, 1.0 / torch.where(mask, p, torch.ones_like(p)) - 1.0 / t, zero)
        n = mask.sum(1)
        scored = n > 0
        n_f = n.clamp_min(1).to(torch.float64)
        per_image = {
            "rmse": ((e * e).sum(1) / n_f).sqrt(),
            "mae": e.abs().sum(1) / n_f,
            "irmse": ((inv * inv).sum(1) / n_f).sqrt(),
            "imae": inv.abs().sum(1) / n_f,
        }
        for name, value in per_image.items():
            state = getattr(self, f"sum_{name}")
            setattr(self, f"sum_{name}", state + torch.where(scored, value, torch.zeros_like(value)).sum().to(state))
        self.num_images += scored.sum()
        self.num_skipped += (~scored).sum()

    def compute(self) -> dict[str, torch.Tensor]:
        """``{"rmse_mm", "mae_mm", "irmse_1km", "imae_1km"}``: means over the scored images."""
        if int(self.num_images) == 0:
            raise RuntimeError("KITTIMetrics.compute(): no image with a valid ground-truth pixel (gt > 0) was seen.")
        mean = {name: getattr(self, f"sum_{name}") / self.num_images * 1000.0 for name in self._NAMES}
        return {"rmse_mm": mean["rmse"], "mae_mm": mean["mae"], "irmse_1km": mean["irmse"], "imae_1km": mean["imae"]}
