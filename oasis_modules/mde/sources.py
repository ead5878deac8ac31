"""Where the monocular map ``E`` comes from: a model, maps precomputed on disk, or any callable.

The rest of the package asks a :class:`RelativeDepthSource` for the map of a batch and never cares which it is:
``source(images, names) -> MonocularPrediction(value, space)``, with ``value`` ``(B, 1, H, W)`` at the size of the
images and ``space`` telling :func:`~oasis_modules.align_scale_shift` how to fit it.
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import torch
from kornia.core.exceptions import ShapeError, TypeCheckError

from oasis_modules import _checks as chk
from oasis_modules.mde.depth_anything import DepthAnythingV2, MonocularPrediction
from oasis_modules.mde.maps_io import MAP_SUFFIXES, read_map

__all__ = [
    "MANIFEST_NAME",
    "CallableSource",
    "ModelSource",
    "PrecomputedSource",
    "RelativeDepthSource",
    "as_relative_source",
    "map_key",
]

MANIFEST_NAME = "mde_manifest.json"
"""The file ``oasis-dc precompute-mde`` writes beside the maps: settings, format and PNG scale."""


@runtime_checkable
class RelativeDepthSource(Protocol):
    """Anything that returns the monocular map of a batch of images.

    ``space`` is ``"disparity"`` or ``"depth"``; ``names`` identify the images (their file names, see
    :func:`map_key`) for sources that look maps up rather than compute them.
    """

    space: str

    def __call__(self, images: torch.Tensor, names: Sequence[str] | None = None) -> MonocularPrediction: ...


def map_key(name: str | os.PathLike) -> str:
    """The key of an image's map: its path relative to the image folder, without the extension, with ``/``.

    Examples:
        >>> map_key("0000000005.png"), map_key("drive_01/0005.jpg")
        ('0000000005', 'drive_01/0005')

    """
    p = Path(name)
    if p.is_absolute() or ".." in p.parts:
        raise ValueError(f"an image name must be relative to its folder and stay inside it, got {str(name)!r}.")
    return p.with_suffix("").as_posix()


class ModelSource:
    """A monocular model as a source: ``DepthAnythingV2.infer`` under ``torch.no_grad()``; ``names`` are ignored.

    Args:
        model: the model (usually from :func:`~oasis_modules.mde.load_depth_anything_v2`).
        input_size: lower bound of the network sides, ``None`` for the model's.

    Examples:
        >>> source = ModelSource(DepthAnythingV2("vits").eval(), input_size=28)
        >>> pred = source(torch.rand(2, 3, 16, 20))
        >>> pred.value.shape, pred.space
        (torch.Size([2, 1, 16, 20]), 'disparity')

    """

    def __init__(self, model: DepthAnythingV2, input_size: int | None = None) -> None:
        if not isinstance(model, DepthAnythingV2):
            raise TypeCheckError(f"model must be a DepthAnythingV2, got {type(model).__name__}.")
        self.model = model
        self.input_size = input_size
        self.space = model.output_space

    def __call__(self, images: torch.Tensor, names: Sequence[str] | None = None) -> MonocularPrediction:
        with torch.no_grad():
            return self.model.infer(images, input_size=self.input_size)

    def __repr__(self) -> str:
        return f"ModelSource({self.model!r}, input_size={self.input_size})"


class CallableSource:
    """Any callable ``images (B, 3, H, W) -> (B, 1, H, W)`` as a source, its output checked.

    Args:
        fn: the callable.
        space: what its output is: ``"disparity"`` (affine-invariant inverse depth) or ``"depth"``.

    Examples:
        >>> source = CallableSource(lambda x: x.mean(1, keepdim=True), space="disparity")
        >>> source(torch.rand(2, 3, 8, 8)).value.shape
        torch.Size([2, 1, 8, 8])

    """

    def __init__(self, fn: Callable[[torch.Tensor], torch.Tensor], space: str = "disparity") -> None:
        if not callable(fn):
            raise TypeCheckError(f"fn must be callable, got {type(fn).__name__}.")
        self.fn = fn
        self.space = chk.check_space(space)

    def __call__(self, images: torch.Tensor, names: Sequence[str] | None = None) -> MonocularPrediction:
        x = chk.rgb_images(images)
        out = self.fn(images)
        b, _, h, w = x.shape
        if not isinstance(out, torch.Tensor) or not out.is_floating_point():
            got = type(out).__name__ if not isinstance(out, torch.Tensor) else f"dtype {out.dtype}"
            raise TypeCheckError(f"the source callable must return a floating tensor (B, 1, H, W), got {got}.")
        if tuple(out.shape) != (b, 1, h, w):
            raise ShapeError(
                f"the source callable must return shape {(b, 1, h, w)} for images {tuple(x.shape)}, "
                f"got {tuple(out.shape)}.",
                actual_shape=list(out.shape),
                expected_shape=[b, 1, h, w],
            )
        return MonocularPrediction(out, self.space)

    def __repr__(self) -> str:
        return f"CallableSource({self.fn!r}, space={self.space!r})"


class PrecomputedSource:
    """Maps precomputed on disk (``.npy``, 16-bit ``.png`` with a scale, ``.pfm``), looked up by image name.

    The map of image ``name`` is ``folder / (map_key(name) + suffix)``. When ``folder`` holds the manifest that
    ``oasis-dc precompute-mde`` writes, the suffix, the PNG scale and the space default to what it records. Maps are
    kept in a least-recently-used cache of ``cache_size`` entries (CPU float32), so a map read once is not read
    again while it stays in the cache.

    Args:
        folder: the folder of maps.
        space: ``"disparity"`` or ``"depth"``; ``None`` for the manifest's (``"disparity"`` without one).
        suffix: ``".npy"``, ``".png"`` or ``".pfm"``; ``None`` for the manifest's (``".npy"`` without one).
        png_scale: the PNG scale (stored value = map * scale); ``None`` for the manifest's.
        cache_size: number of maps kept in memory (0 disables the cache).

    Raises:
        FileNotFoundError: if ``folder`` does not exist; on call, if a map is missing (the error names it).
        ValueError: on a bad option; on call, without ``names``, or if a map's size differs from its image's.

    Examples:
        >>> import tempfile, pathlib, numpy as np
        >>> from oasis_modules.mde.maps_io import write_map
        >>> folder = pathlib.Path(tempfile.mkdtemp())
        >>> _ = write_map(folder / "a.npy", np.ones((4, 6)))
        >>> source = PrecomputedSource(folder)
        >>> source(torch.rand(1, 3, 4, 6), names=["a.png"]).value.shape
        torch.Size([1, 1, 4, 6])

    """

    def __init__(
        self,
        folder: str | os.PathLike,
        *,
        space: str | None = None,
        suffix: str | None = None,
        png_scale: float | None = None,
        cache_size: int = 128,
    ) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"map folder {str(self.folder)!r} does not exist.")
        manifest = self._manifest()
        self.space = chk.check_space(space if space is not None else manifest.get("space", "disparity"))
        self.suffix = suffix if suffix is not None else manifest.get("suffix", ".npy")
        if self.suffix not in MAP_SUFFIXES:
            raise ValueError(f"suffix must be one of {MAP_SUFFIXES}, got {self.suffix!r}.")
        self.png_scale = png_scale if png_scale is not None else manifest.get("png_scale")
        if self.suffix == ".png" and self.png_scale is None:
            raise ValueError("suffix='.png' needs png_scale (the stored uint16 is map * png_scale).")
        if isinstance(cache_size, bool) or not isinstance(cache_size, int) or cache_size < 0:
            raise ValueError(f"cache_size must be a non-negative integer, got {cache_size!r}.")
        self.cache_size = cache_size
        self._cache: OrderedDict[str, torch.Tensor] = OrderedDict()

    def _manifest(self) -> dict:
        path = self.folder / MANIFEST_NAME
        if not path.is_file():
            return {}
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise ValueError(f"the manifest {str(path)!r} is not valid JSON: {err}") from None

    def path_of(self, name: str) -> Path:
        """The map file of image ``name``."""
        return self.folder / (map_key(name) + self.suffix)

    def load(self, name: str) -> torch.Tensor:
        """The ``(1, H, W)`` float32 map of image ``name``, from the cache or the disk (shared with the cache)."""
        key = map_key(name)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        path = self.path_of(name)
        if not path.is_file():
            raise FileNotFoundError(
                f"no precomputed map for image {name!r}: {str(path)!r} does not exist (run oasis-dc precompute-mde)."
            )
        value = torch.from_numpy(read_map(path, png_scale=self.png_scale)).unsqueeze(0)
        if self.cache_size:
            self._cache[key] = value
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return value

    def __call__(self, images: torch.Tensor, names: Sequence[str] | None = None) -> MonocularPrediction:
        x = chk.rgb_images(images)
        if names is None or isinstance(names, str) or len(names) != x.shape[0]:
            got = "None" if names is None else repr(names) if isinstance(names, str) else f"{len(names)} names"
            raise ValueError(f"a PrecomputedSource needs one name per image ({x.shape[0]}), got {got}.")
        maps = []
        for name in names:
            m = self.load(name)
            if tuple(m.shape[-2:]) != tuple(x.shape[-2:]):
                raise ShapeError(
                    f"the map of {name!r} ({str(self.path_of(name))!r}) is {m.shape[-2]} x {m.shape[-1]}, its image "
                    f"is {x.shape[-2]} x {x.shape[-1]}: the map was made for another size (or crop) of the image.",
                    actual_shape=list(m.shape),
                    expected_shape=[1, int(x.shape[-2]), int(x.shape[-1])],
                )
            maps.append(m)
        dtype = x.dtype if x.is_floating_point() else torch.float32
        return MonocularPrediction(torch.stack(maps).to(device=x.device, dtype=dtype), self.space)

    def __repr__(self) -> str:
        return (
            f"PrecomputedSource({str(self.folder)!r}, space={self.space!r}, suffix={self.suffix!r}, "
            f"png_scale={self.png_scale}, cache_size={self.cache_size})"
        )


def as_relative_source(obj: object, space: str | None = None) -> RelativeDepthSource:
    """Turn a model, a folder of maps, a source or a callable into a :class:`RelativeDepthSource`.

    Args:
        obj: a :class:`DepthAnythingV2` (-> :class:`ModelSource`), a folder path (-> :class:`PrecomputedSource`), a
            :class:`RelativeDepthSource` (returned as is), or a callable ``images -> (B, 1, H, W)``
            (-> :class:`CallableSource`).
        space: the space of a callable's output (default ``"disparity"``) or of a folder's maps (default: its
            manifest's); for a model or a source it must be ``None`` or agree with theirs.

    Raises:
        TypeError: if ``obj`` is none of these.
        ValueError: if ``space`` contradicts the model's or the source's.

    Examples:
        >>> as_relative_source(lambda x: x[:, :1]).space
        'disparity'

    """
    if isinstance(obj, DepthAnythingV2):
        source: RelativeDepthSource = ModelSource(obj)
    elif isinstance(obj, (str, os.PathLike)):
        return PrecomputedSource(obj, space=space)
    elif isinstance(obj, RelativeDepthSource) and not isinstance(obj, torch.nn.Module):
        source = obj
    elif callable(obj):
        return CallableSource(obj, space="disparity" if space is None else space)
    else:
        raise TypeCheckError(
            f"a relative-depth source must be a DepthAnythingV2, a folder of maps, a RelativeDepthSource or a "
            f"callable, got {type(obj).__name__}."
        )
    if space is not None and chk.check_space(space) != source.space:
        raise ValueError(f"space={space!r} contradicts the source, whose output is {source.space!r}.")
    return source
