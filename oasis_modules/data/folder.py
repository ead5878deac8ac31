"""``DepthFolder``: a generic folder layout for any sensor, frames matched by name."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from oasis_modules._checks import check_positive
from oasis_modules.data._base import DepthCompletionDataset, Frame
from oasis_modules.data._io import (
    IMAGE_SUFFIXES,
    check_dir,
    check_root,
    find_with_suffix,
    read_depth,
    read_intrinsics,
    read_rgb,
)

__all__ = ["DEPTH_SUFFIXES", "DepthFolder", "check_name_pattern"]

DEPTH_SUFFIXES = (".png", ".npy")
"""Depth files: 16-bit PNG (``value / depth_scale`` metres) or float ``.npy`` (metres)."""


def _check_intrinsics(K: object) -> np.ndarray:
    a = np.asarray(K.detach().cpu() if isinstance(K, torch.Tensor) else K, dtype=np.float64)
    if a.shape != (3, 3) or not np.isfinite(a).all() or a[0, 0] <= 0 or a[1, 1] <= 0:
        raise ValueError(f"intrinsics must be a (3, 3) camera matrix with fx, fy > 0, got {a.tolist()}.")
    return a


def check_name_pattern(pattern: str | None, option: str = "pattern") -> None:
    """Raise ``ValueError`` naming ``option`` unless ``pattern`` is ``None`` or a file name with exactly one ``*``.

    The ``*`` stands for the frame's name (``"rgb_*.jpg"``, ``"sync_depth_*"``); ``/``, ``?`` and ``[ ]`` are refused.

    Examples:
        >>> check_name_pattern("rgb_*")
        >>> check_name_pattern("rgb_*_*", "rgb_glob")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: rgb_glob must be a file name with exactly one * (the frame's name) ... got 'rgb_*_*'.

    """
    if pattern is None:
        return
    if not isinstance(pattern, str) or pattern.count("*") != 1 or "/" in pattern or any(c in pattern for c in "?[]"):
        raise ValueError(
            f"{option} must be a file name with exactly one * (the frame's name) and no / ? [ ], e.g. 'rgb_*.jpg' or "
            f"'rgb_*', got {pattern!r}."
        )


def _files_by_frame(folder: Path, pattern: str | None, suffixes: tuple[str, ...]) -> dict[str, Path]:
    """The files of ``folder`` (recursively) with one of ``suffixes``, by frame name, as ``pattern`` pairs them.

    ``pattern`` holds one ``*``, which stands for the frame's name: ``"rgb_*.jpg"`` gives ``rgb_00050.jpg`` the
    name ``00050``. A pattern that ends in none of ``suffixes`` is matched against the file's name without its suffix
    (``"rgb_*"`` takes any of them); ``None`` is ``"*"``, the file's name itself. Files that do not match, and hidden
    ones, are left out; in a sub-folder the name keeps its folder (``seq_01/00050``).

    Raises:
        ValueError: for a bad ``pattern``, or two files that give one frame name (``a.png`` and ``a.npy``).

    Examples:
        >>> import tempfile, pathlib
        >>> root = pathlib.Path(tempfile.mkdtemp())
        >>> for name in ("rgb_00050.jpg", "rgb_00100.jpg", "notes.txt"):
        ...     (root / name).touch()
        >>> sorted(_files_by_frame(root, "rgb_*", (".jpg", ".png")))
        ['00050', '00100']

    """
    check_name_pattern(pattern)
    prefix, _, rest = (pattern or "*").partition("*")
    suffix = next((s for s in suffixes if rest.lower().endswith(s)), None)  # a suffix matches in any case
    rest = rest if suffix is None else rest[: -len(suffix)]
    out: dict[str, Path] = {}
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder)
        if path.suffix.lower() not in suffixes or any(part.startswith(".") for part in rel.parts) or not path.is_file():
            continue
        if suffix is not None and path.suffix.lower() != suffix:
            continue
        name = rel.name[: -len(path.suffix)]
        if len(name) <= len(prefix) + len(rest) or not (name.startswith(prefix) and name.endswith(rest)):
            continue
        frame = name[len(prefix) : len(name) - len(rest)]
        key = frame if rel.parent == Path(".") else f"{rel.parent.as_posix()}/{frame}"
        if key in out:
            raise ValueError(
                f"{str(out[key])!r} and {str(path)!r} both give the frame {key!r} (pattern {pattern or '*'!r}); "
                "keep one, or make the pattern narrower."
            )
        out[key] = path
    return out


class DepthFolder(DepthCompletionDataset):
    r"""Depth completion from a plain folder: ``rgb/``, ``sparse/``, optional ``gt/`` and ``relative/``.

    .. code-block:: text

        root/rgb/<name>.{png,jpg,...}       RGB (any OpenCV-readable 8- or 16-bit image)
        root/sparse/<name>.{png,npy}        sparse depth: 16-bit PNG = metres * depth_scale, or float .npy metres
        root/gt/<name>.{png,npy}            optional ground truth, same encoding (gt_depth_scale)
        root/relative/<name>.npy            optional precomputed relative maps (see oasis_modules.mde)
        root/intrinsics.txt                 optional K for every frame (9 numbers, row-major, or a 3x4 P)
        root/intrinsics/<name>.txt          optional K per frame

    The frames are the files of ``sparse/`` (searched recursively: ``<name>`` may be ``seq_01/000123``, and then
    ``seq_01`` is its sequence; flat names belong to one sequence, the folder's name); each needs its RGB image, and
    its ground truth when ``gt/`` exists. 0, negative and non-finite depths are missing. The key of a frame is
    ``<name>``; a folder of relative maps is searched by the RGB file's name (``<name>.npy`` here) and per-frame
    intrinsics by the key (``intrinsics/<name>.txt``).

    Files named differently in each sub-folder are paired by name patterns: ``rgb_glob="rgb_*"`` and
    ``gt_glob="sync_depth_*"`` pair ``rgb/rgb_00050.jpg`` with ``gt/sync_depth_00050.png`` (frame ``00050``, the
    ``*``); a pattern without a suffix takes any of the sub-folder's suffixes, a suffix matches in any case. Hidden
    files and files that do not match the pattern are then left out. The key is the ``*`` (with its sub-folder);
    relative maps are still named after the RGB file (``relative/rgb_00050.npy``, as ``precompute-mde`` writes them),
    per-frame intrinsics after the key (``intrinsics/00050.txt``). ``unmatched_gt`` lists the ground-truth frames
    without a sparse map.

    Args:
        root: the folder.
        depth_scale: PNG value per metre of ``sparse/`` (256 for KITTI, 1000 for millimetre sensors, 5000 for TUM).
        gt_depth_scale: the same for ``gt/``; ``None`` for ``depth_scale``.
        rgb_dir: name of the RGB folder.
        sparse_dir: name of the sparse-depth folder.
        gt_dir: name of the ground-truth folder; ``None`` to ignore it.
        relative: a relative-map source; ``None`` uses ``root/relative`` when it exists.
        relative_space: the space of ``relative``.
        intrinsics: a ``(3, 3)`` K for all frames, a file (``.txt``) or a folder of per-frame files; ``None`` uses
            ``root/intrinsics.txt`` or ``root/intrinsics/`` when present.
        crop_size: ``(h, w)`` crop of every frame, or ``None`` (frames of different sizes then need a custom
            collation).
        crop_mode: ``"bottom"`` or ``"center"``.
        anchor_filter: drop LiDAR points seen through foreground edges, see
            :class:`~oasis_modules.data.DepthCompletionDataset` (default: keep every point, as the paper).
        rgb_glob: a file-name pattern with one ``*`` (the frame's name) for the files of ``rgb_dir``; ``None``: the
            frame's name itself.
        sparse_glob: the same for ``sparse_dir``.
        gt_glob: the same for ``gt_dir``.

    Raises:
        FileNotFoundError: if ``root`` or a needed folder or file is missing (the error names it).
        ValueError: on a bad option or pattern, two files that give one frame; at read time, for a depth PNG that is
            not 16-bit or sizes that differ.

    Examples:
        >>> import tempfile, pathlib, numpy as np, cv2
        >>> root = pathlib.Path(tempfile.mkdtemp())
        >>> for sub in ("rgb", "sparse", "gt"):
        ...     (root / sub).mkdir()
        >>> _ = cv2.imwrite(str(root / "rgb" / "a.png"), np.zeros((6, 8, 3), np.uint8))
        >>> _ = cv2.imwrite(str(root / "sparse" / "a.png"), np.full((6, 8), 1500, np.uint16))
        >>> np.save(root / "gt" / "a.npy", np.full((6, 8), 1.5, np.float32))
        >>> sample = DepthFolder(root, depth_scale=1000.0)[0]
        >>> sample["key"], sample["sparse"].max().item(), sample["gt"].max().item()
        ('a', 1.5, 1.5)

    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        depth_scale: float = 256.0,
        gt_depth_scale: float | None = None,
        rgb_dir: str = "rgb",
        sparse_dir: str = "sparse",
        gt_dir: str | None = "gt",
        relative: object = None,
        relative_space: str | None = None,
        intrinsics: str | os.PathLike | np.ndarray | torch.Tensor | None = None,
        crop_size: tuple[int, int] | None = None,
        crop_mode: str = "center",
        anchor_filter: object = None,
        rgb_glob: str | None = None,
        sparse_glob: str | None = None,
        gt_glob: str | None = None,
    ) -> None:
        self.root = check_root(root)
        if relative is None and (self.root / "relative").is_dir():
            relative = self.root / "relative"
        super().__init__(relative, relative_space, crop_size, crop_mode, anchor_filter)
        check_positive(depth_scale, "depth_scale", allow_none=False)
        check_positive(gt_depth_scale, "gt_depth_scale")
        self.depth_scale = float(depth_scale)
        self.gt_depth_scale = self.depth_scale if gt_depth_scale is None else float(gt_depth_scale)
        layout = "the DepthFolder layout: rgb/, sparse/, optional gt/"
        folders = self.layout_folders(self.root, rgb_dir, sparse_dir)
        self.rgb_dir, self.sparse_dir = (check_dir(p, layout) for p in folders)
        self.gt_dir = None if gt_dir is None or not (self.root / gt_dir).is_dir() else self.root / gt_dir
        self.has_gt = self.gt_dir is not None
        self.globs = {"rgb_glob": rgb_glob, "sparse_glob": sparse_glob, "gt_glob": gt_glob}
        for option, pattern in self.globs.items():
            check_name_pattern(pattern, option)
        if any(pattern is not None for pattern in self.globs.values()):
            self._items, self.unmatched_gt = self._pair_by_pattern()
        else:
            self._items, self.unmatched_gt = self._pair_by_name()
        self.keys = [k for k, *_ in self._items]
        self.sequences = [k.rsplit("/", 1)[0] if "/" in k else self.root.name for k in self.keys]
        self._K, self._K_dir = self._intrinsics(intrinsics)
        if self._K_dir is not None:
            for key in self.keys:
                if not (self._K_dir / f"{key}.txt").is_file():
                    raise FileNotFoundError(f"intrinsics of {key!r} not found: expected {str(self._K_dir / key)}.txt.")
        self.has_intrinsics = self._K is not None or self._K_dir is not None

    @staticmethod
    def layout_folders(root: str | os.PathLike, rgb_dir: str = "rgb", sparse_dir: str = "sparse") -> tuple[Path, Path]:
        """The folders under ``root`` that a ``DepthFolder`` needs (each must exist): the RGB and the sparse one.

        Examples:
            >>> [p.as_posix() for p in DepthFolder.layout_folders("data", sparse_dir="velodyne_raw")]
            ['data/rgb', 'data/velodyne_raw']

        """
        return Path(root) / rgb_dir, Path(root) / sparse_dir

    def _pair_by_name(self) -> tuple[list, list[str]]:
        """The frames of ``sparse_dir`` with the RGB image and ground truth of the same relative name."""
        sparse = sorted(p for p in self.sparse_dir.rglob("*") if p.is_file() and p.suffix.lower() in DEPTH_SUFFIXES)
        if not sparse:
            raise FileNotFoundError(f"no depth files ({', '.join(DEPTH_SUFFIXES)}) in {str(self.sparse_dir)!r}.")
        items = []
        for path in sparse:
            name = path.relative_to(self.sparse_dir).with_suffix("")
            image = find_with_suffix(self.rgb_dir / name, IMAGE_SUFFIXES, "RGB image")
            gt = None if self.gt_dir is None else find_with_suffix(self.gt_dir / name, DEPTH_SUFFIXES, "ground truth")
            items.append((name.as_posix(), image, path, gt))
        keys = [key for key, *_ in items]
        if len(set(keys)) != len(keys):
            dup = next(k for k in keys if keys.count(k) > 1)
            raise ValueError(f"two depth files of {str(self.sparse_dir)!r} share the name {dup!r} (.png and .npy).")
        if self.gt_dir is None:
            return items, []
        names = {
            p.relative_to(self.gt_dir).with_suffix("").as_posix()
            for p in self.gt_dir.rglob("*")
            if p.is_file() and p.suffix.lower() in DEPTH_SUFFIXES
        }
        return items, sorted(names - set(keys))

    def _pair_by_pattern(self) -> tuple[list, list[str]]:
        """The frames of ``sparse_dir`` as ``sparse_glob`` names them, with the files the other patterns pair."""
        frames = _files_by_frame(self.sparse_dir, self.globs["sparse_glob"], DEPTH_SUFFIXES)
        if not frames:
            raise FileNotFoundError(
                f"no depth files ({', '.join(DEPTH_SUFFIXES)}) matching {self.globs['sparse_glob'] or '*'!r} in "
                f"{str(self.sparse_dir)!r}."
            )
        images = _files_by_frame(self.rgb_dir, self.globs["rgb_glob"], IMAGE_SUFFIXES)
        gts = {} if self.gt_dir is None else _files_by_frame(self.gt_dir, self.globs["gt_glob"], DEPTH_SUFFIXES)
        items = []
        for key, sparse in frames.items():
            for what, found, folder, option in (("RGB image", images, self.rgb_dir, "rgb_glob"),
                                                ("ground truth", gts, self.gt_dir, "gt_glob")):  # fmt: skip
                if folder is not None and key not in found:
                    where = folder if "/" not in key else folder / key.rsplit("/", 1)[0]
                    raise FileNotFoundError(
                        f"no {what} for frame {key!r} ({str(sparse)!r}) in {str(where)!r}: expected a file matching "
                        f"{self.globs[option] or '*'!r} with * = {key.rsplit('/', 1)[-1]!r}."
                    )
            items.append((key, images[key], sparse, gts.get(key)))
        return items, sorted(set(gts) - set(frames))

    def _intrinsics(self, intrinsics) -> tuple[np.ndarray | None, Path | None]:
        if intrinsics is None:
            if (self.root / "intrinsics.txt").is_file():
                return read_intrinsics(self.root / "intrinsics.txt"), None
            if (self.root / "intrinsics").is_dir():
                return None, self.root / "intrinsics"
            return None, None
        if isinstance(intrinsics, (str, os.PathLike)):
            path = Path(intrinsics)
            if not path.is_absolute() and not path.exists():
                path = self.root / path
            if path.is_dir():
                return None, path
            return read_intrinsics(path), None
        return _check_intrinsics(intrinsics), None

    def _load(self, index: int) -> Frame:
        key, image_path, sparse_path, gt_path = self._items[index]
        image = read_rgb(image_path)
        sparse = read_depth(sparse_path, self.depth_scale)
        gt = None if gt_path is None else read_depth(gt_path, self.gt_depth_scale)
        K = self._K if self._K_dir is None else read_intrinsics(self._K_dir / f"{key}.txt")
        name = image_path.relative_to(self.rgb_dir).as_posix()
        return Frame(image, sparse, gt, K, key, name, image_path, sparse_path, gt_path)

    def _describe(self) -> list[str]:
        globs = [f"{option}={pattern!r}" for option, pattern in self.globs.items() if pattern is not None]
        return [f"root={str(self.root)!r}", *globs, f"depth_scale={self.depth_scale:g}"]
