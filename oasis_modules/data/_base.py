"""What every dataset of :mod:`oasis_modules.data` shares: the sample format, the resize and crop, relative maps."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from kornia.core.exceptions import ShapeError
from torch.utils.data import Dataset

from oasis_modules import _checks as chk
from oasis_modules.data.crop import CROP_MODES, crop_intrinsics, crop_window, resize_intrinsics
from oasis_modules.mde.sources import PrecomputedSource, RelativeDepthSource, as_relative_source


@dataclass
class Frame:
    """One frame as read from disk, before resizing and cropping.

    ``sparse`` is ``None`` when the dataset draws it from ``gt`` after the crop (NYUv2); ``gt`` is ``None`` for splits
    without ground truth.
    """

    image: np.ndarray  # (H, W, 3) uint8 RGB
    sparse: np.ndarray | None  # (H, W) float32 metres, 0 = missing
    gt: np.ndarray | None  # (H, W) float32 metres, 0 = missing
    K: np.ndarray | None  # (3, 3) float64
    key: str
    name: str  # the image's name for a relative-map source: its path relative to the image folder
    path: Path  # the image file (or container), for error messages
    sparse_path: Path | None = None
    gt_path: Path | None = None
    lidar_offset: np.ndarray | None = None  # (3,) metres, the LiDAR centre in the camera frame, when calibrated


def _resize(a: np.ndarray, size: tuple[int, int], dense: bool) -> np.ndarray:
    h, w = size
    if a.shape[:2] == (h, w):
        return a
    if dense:  # images and relative maps: area averaging down, bilinear up
        shrink = h <= a.shape[0] and w <= a.shape[1]
        return cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return cv2.resize(a, (w, h), interpolation=cv2.INTER_NEAREST)  # depth: never mixes two measurements


def _as_anchor_filter(value: object):
    """``anchor_filter`` as a :class:`~oasis_modules.TrustedAnchors` or ``None``."""
    from oasis_modules.anchors import TrustedAnchors

    if value is None or value is False:
        return None
    if value is True:
        return TrustedAnchors()
    if isinstance(value, dict):
        return TrustedAnchors(**value)
    if isinstance(value, TrustedAnchors):
        return value
    raise TypeError(
        f"anchor_filter must be None, a bool, a dict of TrustedAnchors arguments or a TrustedAnchors, got "
        f"{type(value).__name__}."
    )


class DepthCompletionDataset(Dataset):
    """Base class: turns the :class:`Frame` a subclass reads into the sample dictionary.

    A sample holds ``image`` ``(3, H, W)`` float32 RGB in ``[0, 1]``, ``sparse`` ``(1, H, W)`` float32 metres
    (0 = missing), ``gt`` likewise (absent on splits without ground truth), ``relative`` ``(1, H, W)`` when a
    relative source is given, ``K`` ``(3, 3)`` float32 when the intrinsics are known (adjusted to the resize and the
    crop) and ``key``, a stable string id. Subclasses set ``keys``, ``sequences``, ``has_gt``, ``has_intrinsics`` and
    implement ``_load(index) -> Frame``; ``resize_to`` (``None`` here) resizes every frame before the crop.

    Args:
        relative: ``None``, a folder of precomputed maps, a callable ``image (1, 3, H, W) -> (1, 1, H, W)``, a
            :class:`~oasis_modules.mde.RelativeDepthSource` or a Depth Anything model (see
            :func:`~oasis_modules.mde.as_relative_source`).
        relative_space: ``"disparity"`` or ``"depth"`` for a callable's output or a folder without manifest.
        crop_size: ``(h, w)`` crop applied to every frame, or ``None``.
        crop_mode: ``"bottom"`` (KITTI) or ``"center"``.
        anchor_filter: drop the sparse points seen through foreground edges (:func:`~oasis_modules.trusted_anchors`,
            with the sample's ``K`` when it is known, and its image for the image cue unless ``use_image`` is off):
            ``None`` / ``False`` (default) keeps every point, ``True`` uses :class:`~oasis_modules.TrustedAnchors`
            with KITTI's geometry, a dict gives its arguments, or a :class:`~oasis_modules.TrustedAnchors`. A dataset
            that knows the LiDAR's calibration (KITTI with the raw data's ``calib_velo_to_cam.txt``) uses that
            frame's LiDAR offset instead of the filter's own. The dropped points are 0 in ``sample["sparse"]``; their
            number is ``sample["untrusted"]``.

    """

    resize_to: tuple[int, int] | None = None

    def __init__(
        self,
        relative: object = None,
        relative_space: str | None = None,
        crop_size: tuple[int, int] | None = None,
        crop_mode: str = "bottom",
        anchor_filter: object = None,
    ) -> None:
        super().__init__()
        self.anchor_filter = _as_anchor_filter(anchor_filter)
        self.crop_size = None if crop_size is None else chk.size_pair(crop_size, "crop_size")
        if crop_mode not in CROP_MODES:
            raise ValueError(f"crop_mode must be one of {CROP_MODES}, got {crop_mode!r}.")
        self.crop_mode = crop_mode
        self.relative_source: RelativeDepthSource | None = (
            None if relative is None else as_relative_source(relative, space=relative_space)
        )
        self.keys: list[str] = []
        self.sequences: list[str] = []
        self.has_gt = True
        self.has_intrinsics = False

    @property
    def relative_space(self) -> str | None:
        """``"disparity"`` or ``"depth"``: how ``sample["relative"]`` relates to depth (``None`` without a source)."""
        return None if self.relative_source is None else self.relative_source.space

    def __len__(self) -> int:
        return len(self.keys)

    def _load(self, index: int) -> Frame:  # pragma: no cover - abstract
        raise NotImplementedError

    def _draw_sparse(self, gt: np.ndarray, key: str) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError(f"{type(self).__name__} read no sparse depth for {key!r}.")

    def index_of(self, key: str) -> int:
        """The index of the sample with ``key``; ``KeyError`` if there is none."""
        if not hasattr(self, "_index") or len(self._index) != len(self.keys):
            self._index = {k: i for i, k in enumerate(self.keys)}
        if key not in self._index:
            raise KeyError(f"{type(self).__name__} has no sample with key {key!r}.")
        return self._index[key]

    def _geometry(self, h: int, w: int) -> tuple[tuple[int, int] | None, tuple[int, int] | None]:
        size = self.resize_to
        hh, ww = size if size is not None else (h, w)
        corner = None if self.crop_size is None else crop_window(hh, ww, self.crop_size, self.crop_mode)
        return size, corner

    def _apply(self, a: np.ndarray, size, corner, dense: bool) -> np.ndarray:
        if size is not None:
            a = _resize(a, size, dense)
        if corner is not None:
            top, left = corner
            a = a[top : top + self.crop_size[0], left : left + self.crop_size[1]]
        return np.ascontiguousarray(a)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor | str]:
        n = len(self)
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not -n <= index < n:
            raise IndexError(f"index {index!r} out of range for {type(self).__name__} of {n} samples.")
        frame = self._load(int(index) % n)
        h, w = frame.image.shape[:2]
        checks = (("sparse depth", frame.sparse, frame.sparse_path), ("ground truth", frame.gt, frame.gt_path))
        for what, a, p in checks:
            if a is not None and a.shape[:2] != (h, w):
                raise ValueError(
                    f"the {what} of {frame.key!r}{'' if p is None else f' ({str(p)!r})'} is {a.shape[1]}x{a.shape[0]} "
                    f"(WxH) but its image {str(frame.path)!r} is {w}x{h}: they must have the same size."
                )
        try:
            size, corner = self._geometry(h, w)
        except ValueError as err:
            raise ValueError(f"{frame.path}: {err}") from None
        image = self._apply(frame.image, size, corner, dense=True)
        gt = None if frame.gt is None else self._apply(frame.gt, size, corner, dense=False)
        if frame.sparse is None:
            sparse = self._draw_sparse(gt, frame.key)
        else:
            sparse = self._apply(frame.sparse, size, corner, dense=False)
        sample: dict[str, torch.Tensor | str] = {
            "image": torch.from_numpy(image).permute(2, 0, 1).float().div_(255.0),
            "sparse": torch.from_numpy(sparse.astype(np.float32))[None],
        }
        if gt is not None:
            sample["gt"] = torch.from_numpy(gt.astype(np.float32))[None]
        if self.relative_source is not None:
            sample["relative"] = self._relative(frame, sample["image"], (h, w), size, corner)
        if frame.K is not None:
            K = frame.K
            if size is not None:
                K = resize_intrinsics(K, size[0] / h, size[1] / w)
            if corner is not None:
                K = crop_intrinsics(K, *corner)
            sample["K"] = torch.from_numpy(K.astype(np.float32))
        if self.anchor_filter is not None:
            k = sample.get("K")
            sparse_t = sample["sparse"][None]
            offset = None if frame.lidar_offset is None else torch.from_numpy(frame.lidar_offset).float()
            keep = self.anchor_filter(
                sparse_t, intrinsics=None if k is None else k[None], lidar_offset=offset, image=sample["image"][None]
            )
            sample["untrusted"] = torch.tensor(int(((sparse_t > 0) & ~keep).sum()))
            sample["sparse"] = torch.where(keep, sparse_t, torch.zeros_like(sparse_t))[0]
        sample["key"] = frame.key
        return sample

    def _relative(self, frame: Frame, image: torch.Tensor, raw: tuple[int, int], size, corner) -> torch.Tensor:
        source = self.relative_source
        final = tuple(image.shape[-2:])
        if isinstance(source, PrecomputedSource):
            m = source.load(frame.name)[0].numpy()
            if m.shape == raw:  # made on the full frame: resize and crop it as the image
                m = self._apply(m, size, corner, dense=True)
            elif m.shape != final:
                raise ShapeError(
                    f"the relative map of {frame.key!r} ({str(source.path_of(frame.name))!r}) is "
                    f"{m.shape[1]}x{m.shape[0]} (WxH); expected the size of the image file ({raw[1]}x{raw[0]}) or "
                    f"of the sample ({final[1]}x{final[0]}).",
                    actual_shape=list(m.shape),
                    expected_shape=list(raw),
                )
            out = torch.from_numpy(np.ascontiguousarray(m, dtype=np.float32))[None]
            where = f"the relative map of {frame.key!r} ({str(source.path_of(frame.name))!r})"
        else:
            out = source(image[None], [frame.name]).value[0].detach().to("cpu", torch.float32)
            where = f"the relative map computed for {frame.key!r} ({str(frame.path)!r})"
        bad = int((~torch.isfinite(out)).sum())
        if bad:
            raise ValueError(f"{where} holds {bad} NaN or infinite value(s); it must be finite everywhere.")
        return out

    def _describe(self) -> Sequence[str]:
        return []

    def __repr__(self) -> str:
        parts = [*self._describe(), f"samples={len(self)}"]
        if self.crop_size is not None:
            parts.append(f"crop_size={self.crop_size}, crop_mode={self.crop_mode!r}")
        if self.relative_source is not None:
            parts.append(f"relative={self.relative_source!r}")
        if self.anchor_filter is not None:
            parts.append(f"anchor_filter={self.anchor_filter!r}")
        return f"{type(self).__name__}({', '.join(parts)})"
