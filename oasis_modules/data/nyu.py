"""``NYUv2DepthCompletion``: NYU Depth v2, from the labelled ``.mat`` file or the preprocessed ``.h5`` layout."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import torch

from oasis_modules.data._base import DepthCompletionDataset, Frame
from oasis_modules.data._io import check_dir, check_not_empty, check_root, file_error
from oasis_modules.data.crop import NYU_CROP, NYU_SIZE
from oasis_modules.mde.errors import MissingDependencyError

__all__ = [
    "NYU_INTRINSICS",
    "NYU_RESOLUTIONS",
    "NYU_SPLITS",
    "NYUv2DepthCompletion",
    "read_nyu_splits",
    "sample_sparse",
]

NYU_SPLITS = ("train", "val", "test")
NYU_RESOLUTIONS = ("240x320", "480x640")
"""Rows x columns the frames are scored at: the depth-completion community's 240x320 (centre-cropped to 228x304 by
default), or the labelled set's own 480x640, the paper's "640x480 resolution" (width x height)."""
NYU_INTRINSICS = np.array([[518.8579, 0.0, 325.5825], [0.0, 519.4696, 253.7362], [0.0, 0.0, 1.0]])
"""The NYU Depth v2 RGB camera at 640x480 (the toolbox's ``camera_params.m``)."""

_MAT_NAME = "nyu_depth_v2_labeled.mat"
_H5_LAYOUT = "the preprocessed NYUv2 .h5 layout: <root>/{train,val}/<scene>/<frame>.h5 with 'rgb' and 'depth'"


def _h5py():
    try:
        import h5py
    except ImportError:  # pragma: no cover - h5py is in the "nyu" extra
        raise MissingDependencyError(
            "reading NYUv2 (.h5 frames, v7.3 .mat) needs h5py, in the 'nyu' extra: pip install 'oasis-dc[nyu]'"
        ) from None
    return h5py


def _open_h5(path: Path, what: str):
    """``h5py.File(path, "r")``; an empty, truncated or corrupt file is a ``ValueError`` naming the file."""
    h5py = _h5py()
    check_not_empty(path, what)
    try:
        return h5py.File(path, "r")
    except Exception as err:  # noqa: BLE001 - h5py's OSError carries no file name: re-raised naming it
        raise file_error(path, what, err) from err


def _read_h5_frame(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The ``rgb`` and ``depth`` arrays of one file of the preprocessed ``.h5`` layout; errors name the file."""
    what = "an NYUv2 frame (HDF5 .h5 with 'rgb' and 'depth')"
    with _open_h5(path, what) as f:
        if "rgb" not in f or "depth" not in f:
            raise ValueError(f"{str(path)!r} must hold 'rgb' and 'depth' ({_H5_LAYOUT}), has {list(f)}.")
        try:
            return np.asarray(f["rgb"]), np.asarray(f["depth"])
        except Exception as err:  # noqa: BLE001 - a corrupt dataset: re-raised naming the file
            raise file_error(path, what, err) from err


def _split_indices(value: object, name: str, p: Path, count: int) -> np.ndarray:
    """The sorted 0-based indices of one variable of ``splits.mat``: distinct whole numbers in 1..count, else an error.

    A float index is never truncated (1.5 is not frame 1), a NaN never becomes a huge integer.
    """
    raw = np.asarray(value).reshape(-1)
    if raw.dtype.kind not in "iuf":
        raise ValueError(f"{name} in {str(p)!r} must hold numbers (MATLAB 1-based indices), got dtype {raw.dtype}.")
    if raw.size == 0:
        raise ValueError(f"{name} in {str(p)!r} must hold MATLAB 1-based indices in 1..{count}, got none.")
    whole = np.isfinite(raw) & (raw == np.round(raw)) if raw.dtype.kind == "f" else np.ones(raw.shape, bool)
    if not whole.all():
        bad = raw[~whole]
        raise ValueError(
            f"{name} in {str(p)!r} must hold whole numbers (MATLAB 1-based indices), but {bad.size} of its "
            f"{raw.size} values are not: {bad[:5].tolist()}."
        )
    outside = (raw < 1) | (raw > count)
    if outside.any():
        bad = raw[outside]
        raise ValueError(
            f"{name} in {str(p)!r} must be MATLAB 1-based indices in 1..{count}, but {bad.size} of its {raw.size} "
            f"values are not: {bad[:5].astype(np.int64).tolist()} (range [{raw.min():.0f}, {raw.max():.0f}])."
        )
    values, counts = np.unique(raw.astype(np.int64), return_counts=True)
    if (counts > 1).any():
        dup = values[counts > 1]
        raise ValueError(
            f"{name} in {str(p)!r} must list each MATLAB 1-based index once, but {dup.size} index(es) appear more "
            f"than once: {dup[:5].tolist()}{' ...' if dup.size > 5 else ''}."
        )
    return values - 1


def read_nyu_splits(path: str | os.PathLike, count: int = 1449) -> dict[str, np.ndarray]:
    """The official train / test split of the labelled set: ``splits.mat`` of the NYU Depth v2 toolbox.

    The file holds ``trainNdxs`` (795) and ``testNdxs`` (654), MATLAB's 1-based indices into the 1449 frames. A MATLAB
    v7.3 (HDF5) file is read with h5py, an older one with :func:`scipy.io.loadmat`.

    Args:
        path: the ``splits.mat`` file.
        count: number of frames in the labelled file (for the range check).

    Returns:
        ``{"train": ..., "test": ...}``: sorted 0-based int64 indices.

    Raises:
        FileNotFoundError: if the file is missing.
        ValueError: naming the file, if a variable is missing or empty, an index is not a whole number (1.5, NaN)
            or is outside ``1..count``, or the two sets overlap.

    Examples:
        >>> import tempfile, pathlib
        >>> from scipy.io import savemat
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "splits.mat"
        >>> savemat(path, {"trainNdxs": np.array([[1], [3]]), "testNdxs": np.array([[2]])})
        >>> {k: v.tolist() for k, v in read_nyu_splits(path, count=3).items()}
        {'train': [0, 2], 'test': [1]}

    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"split_file {str(p)!r} does not exist.")
    h5py = _h5py()
    check_not_empty(p, "the NYU toolbox's splits.mat (a MATLAB file)")
    if h5py.is_hdf5(p):
        what = "the NYU toolbox's splits.mat (a MATLAB v7.3 / HDF5 file)"
        with _open_h5(p, what) as f:
            try:
                raw = {k: np.asarray(f[k]) for k in ("trainNdxs", "testNdxs") if k in f}
            except Exception as err:  # noqa: BLE001 - a corrupt dataset: re-raised naming the file
                raise file_error(p, what, err) from err
    else:
        try:
            from scipy.io import loadmat
        except ImportError:  # pragma: no cover - scipy is a dev dependency
            raise MissingDependencyError(
                f"reading {str(p)!r} (a MATLAB v5 file) needs scipy, in the 'nyu' extra: pip install 'oasis-dc[nyu]'"
            ) from None
        try:
            mat = loadmat(p)
        except Exception as err:  # noqa: BLE001 - scipy raises ValueError, OSError, MatReadError...: name the file
            raise file_error(p, "the NYU toolbox's splits.mat (a MATLAB v5 file)", err) from err
        raw = {k: mat[k] for k in ("trainNdxs", "testNdxs") if k in mat}
    out = {}
    for split, name in (("train", "trainNdxs"), ("test", "testNdxs")):
        if name not in raw:
            raise ValueError(f"split_file {str(p)!r} must hold {name!r} (the NYU toolbox's splits.mat), not found.")
        out[split] = _split_indices(raw[name], name, p, count)
    if np.intersect1d(out["train"], out["test"]).size:
        raise ValueError(f"trainNdxs and testNdxs of {str(p)!r} overlap.")
    return out


def sample_sparse(gt: np.ndarray, num_samples: int, generator: torch.Generator | None = None) -> np.ndarray:
    """Keep ``num_samples`` pixels of ``gt`` drawn uniformly without replacement among its valid ones (> 0, finite).

    With fewer valid pixels than ``num_samples``, all of them are kept.

    Examples:
        >>> gt = np.arange(1, 13, dtype=np.float32).reshape(3, 4)
        >>> s = sample_sparse(gt, 5, torch.Generator().manual_seed(0))
        >>> int((s > 0).sum()), bool(np.all((s == 0) | (s == gt)))
        (5, True)

    """
    flat = gt.reshape(-1)
    valid = np.flatnonzero(np.isfinite(flat) & (flat > 0))
    pick = torch.randperm(valid.size, generator=generator)[:num_samples].numpy()
    out = np.zeros_like(flat, dtype=np.float32)
    out[valid[pick]] = flat[valid[pick]]
    return out.reshape(gt.shape)


class NYUv2DepthCompletion(DepthCompletionDataset):
    r"""NYU Depth v2 for depth completion: N random ground-truth pixels as the sparse input.

    Two layouts are read:

    - the official labelled set: ``root`` is ``nyu_depth_v2_labeled.mat`` (or a folder holding it), a MATLAB v7.3
      (HDF5) file with ``images`` (1449, 3, 640, 480) uint8 and ``depths`` (1449, 640, 480) float metres, both stored
      transposed by MATLAB; ``split_file`` is the toolbox's ``splits.mat`` (795 train / 654 test, see
      :func:`read_nyu_splits`); ``"val"`` is ``"test"``. Keys are ``labeled/<1-based index, 4 digits>``, sequences
      the ``scenes`` names of the file.
    - the preprocessed ``.h5`` layout (``<root>/train/<scene>/<frame>.h5`` and ``<root>/val/official/<frame>.h5``, each
      with ``rgb`` (3, 480, 640) uint8 and ``depth`` (480, 640) float metres); ``"test"`` is ``"val"`` (the 654
      official test frames). Keys are paths without suffix (``train/<scene>/<frame>``), sequences the scene folders.

    By default (``resolution="240x320"``) each frame is resized to 240x320: the image by area averaging
    (``cv2.INTER_AREA``), the depth by nearest neighbour (every second row and column from the first: no depth is
    interpolated), ``K`` accordingly; then, with ``center_crop``, cropped to the central 228x304. This is the
    depth-completion community's NYUv2 protocol, and **not the paper's words**: the paper writes that it adopts "the
    standard labeled subset at 640x480 resolution" (it gives no resize or crop). ``resolution="480x640"`` keeps the
    frames as the labelled set stores them, the paper's words read literally: no resize, no crop, the toolbox's ``K``.
    Scores at the two resolutions differ, so compare with the paper's NYUv2 table at the one it used. The sparse input
    is ``num_samples`` valid pixels of the result, drawn uniformly without replacement (:func:`sample_sparse`) by a
    ``torch.Generator`` seeded with a 32-bit BLAKE2b hash of ``f"{seed}/{key}"``, so every run, worker and epoch scores
    the same points; ``seed=None`` draws new points on every read.

    Args:
        root: the ``.mat`` file, a folder holding it, or the root of the ``.h5`` layout.
        split: ``"train"``, ``"val"`` or ``"test"``.
        num_samples: sparse points per frame.
        seed: seed of the sparse points, ``None`` for fresh draws.
        center_crop: crop the 240x320 frames to 228x304 (``None``, the default: at 240x320 only).
        resolution: ``"240x320"`` (resize, the community's protocol) or ``"480x640"`` (the frames as stored).
        split_file: ``splits.mat`` for the ``.mat`` layout.
        relative: a relative-map source; a folder of maps is looked up by ``key``.
        relative_space: the space of ``relative``.

    Raises:
        FileNotFoundError: if ``root``, the split's folder or ``split_file`` is missing.
        ValueError: on a bad option, a ``.mat`` layout without ``split_file``, or a file of the wrong layout.

    Examples:
        >>> import tempfile, pathlib, h5py, numpy as np
        >>> root = pathlib.Path(tempfile.mkdtemp())
        >>> (root / "val" / "official").mkdir(parents=True)
        >>> with h5py.File(root / "val" / "official" / "00001.h5", "w") as f:
        ...     f["rgb"] = np.zeros((3, 480, 640), np.uint8)
        ...     f["depth"] = np.full((480, 640), 2.5, np.float32)
        >>> sample = NYUv2DepthCompletion(root, "test")[0]
        >>> sample["key"], tuple(sample["gt"].shape), int((sample["sparse"] > 0).sum())
        ('val/official/00001', (1, 228, 304), 500)

    """

    resize_to = NYU_SIZE

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "train",
        *,
        num_samples: int = 500,
        seed: int | None = 0,
        center_crop: bool | None = None,
        split_file: str | os.PathLike | None = None,
        relative: object = None,
        relative_space: str | None = None,
        resolution: str = "240x320",
    ) -> None:
        if resolution not in NYU_RESOLUTIONS:
            raise ValueError(f"resolution must be one of {NYU_RESOLUTIONS}, got {resolution!r}.")
        full = resolution == "480x640"
        if center_crop is None:
            center_crop = not full
        elif full and center_crop:
            raise ValueError("center_crop crops the 240x320 frames to 228x304; resolution='480x640' scores the whole "
                             "frame: leave center_crop unset or False.")  # fmt: skip
        super().__init__(relative, relative_space, NYU_CROP if center_crop else None, "center")
        self.resolution = resolution
        if full:
            self.resize_to = None
        if split not in NYU_SPLITS:
            raise ValueError(f"split must be one of {NYU_SPLITS}, got {split!r}.")
        if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples must be a positive integer, got {num_samples!r}.")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise ValueError(f"seed must be an integer or None, got {seed!r}.")
        self.root = check_root(root)
        self.split = split
        self.num_samples = num_samples
        self.seed = seed
        self.has_intrinsics = True
        mat = self.root if self.root.is_file() else self.root / _MAT_NAME
        self.layout = "mat" if mat.is_file() else "h5"
        self._file = None
        if self.layout == "mat":
            self._mat = mat
            self._index_mat(split_file)
        else:
            if split_file is not None:
                raise ValueError(f"split_file applies to {_MAT_NAME}; {str(self.root)!r} is the .h5 layout.")
            self._index_h5()

    def _index_h5(self) -> None:
        folder = check_dir(self.root / ("train" if self.split == "train" else "val"), _H5_LAYOUT)
        self._paths = sorted(folder.rglob("*.h5"))
        if not self._paths:
            raise FileNotFoundError(f"no .h5 files under {str(folder)!r} ({_H5_LAYOUT}).")
        rel = [p.relative_to(self.root).with_suffix("") for p in self._paths]
        self.keys = [r.as_posix() for r in rel]
        self.sequences = [r.parent.as_posix() for r in rel]

    def _index_mat(self, split_file) -> None:
        h5py = _h5py()
        if not h5py.is_hdf5(self._mat):
            raise ValueError(f"{str(self._mat)!r} is not a MATLAB v7.3 (HDF5) file, as nyu_depth_v2_labeled.mat is.")
        with _open_h5(self._mat, f"{_MAT_NAME} (a MATLAB v7.3 / HDF5 file)") as f:
            for name, ndim in (("images", 4), ("depths", 3)):
                if name not in f or f[name].ndim != ndim:
                    got = "missing" if name not in f else f"shape {f[name].shape}"
                    raise ValueError(f"{str(self._mat)!r} must hold {name!r} with {ndim} dimensions, got {got}.")
            count = f["images"].shape[0]
            if f["images"].shape[1] != 3 or f["depths"].shape != (count, *f["images"].shape[2:]):
                raise ValueError(
                    f"{str(self._mat)!r}: expected images (N, 3, W, H) and depths (N, W, H), got "
                    f"{f['images'].shape} and {f['depths'].shape}."
                )
            scenes = self._scene_names(f, count)
        if split_file is None:
            raise ValueError(
                f"split={self.split!r} of {_MAT_NAME} needs split_file: the official 795/654 split is the "
                "splits.mat of the NYU Depth v2 toolbox (trainNdxs / testNdxs)."
            )
        self._indices = read_nyu_splits(split_file, count)["train" if self.split == "train" else "test"]
        self.keys = [f"labeled/{i + 1:04d}" for i in self._indices]
        self.sequences = [scenes[i] for i in self._indices]

    @staticmethod
    def _scene_names(f, count: int) -> list[str]:
        """The ``scenes`` cell array of the labelled file (MATLAB strings: uint16 characters behind references)."""
        if "scenes" not in f or f["scenes"].size != count:
            return ["labeled"] * count
        refs = np.asarray(f["scenes"]).reshape(-1)
        names = []
        for ref in refs:
            chars = np.asarray(f[ref]).reshape(-1)
            names.append("".join(chr(int(c)) for c in chars))
        return names

    def _handle(self):
        # One open file per worker process: h5py handles must not cross a fork.
        pid = os.getpid()
        if self._file is None or self._file[0] != pid:
            self._file = (pid, _open_h5(self._mat, f"{_MAT_NAME} (a MATLAB v7.3 / HDF5 file)"))
        return self._file[1]

    def _load(self, index: int) -> Frame:
        if self.layout == "mat":
            f = self._handle()
            i = int(self._indices[index])
            path = self._mat
            try:
                rgb = np.asarray(f["images"][i]).transpose(2, 1, 0)  # (3, W, H) -> (H, W, 3)
                depth = np.asarray(f["depths"][i]).T
            except Exception as err:  # noqa: BLE001 - a corrupt dataset: re-raised naming the file
                raise file_error(path, f"frame {i + 1} of {_MAT_NAME}", err) from err
        else:
            path = self._paths[index]
            rgb, depth = _read_h5_frame(path)
            if rgb.ndim == 3 and rgb.shape[0] == 3:
                rgb = rgb.transpose(1, 2, 0)
        key = self.keys[index]
        if rgb.dtype != np.uint8 or rgb.shape != (480, 640, 3):
            raise ValueError(
                f"the RGB of {key!r} in {str(path)!r} must be uint8 of 480x640x3 (NYUv2), got {rgb.dtype} {rgb.shape}."
            )
        depth = np.asarray(depth, dtype=np.float32)
        if depth.shape != rgb.shape[:2]:
            raise ValueError(f"the depth of {key!r} in {str(path)!r} is {depth.shape} but its RGB is {rgb.shape[:2]}.")
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0.0))
        return Frame(np.ascontiguousarray(rgb), None, depth, NYU_INTRINSICS, key, key, path)

    def _draw_sparse(self, gt: np.ndarray, key: str) -> np.ndarray:
        generator = None
        if self.seed is not None:
            # torch's CPU generator keeps only the low 32 bits of a seed: hash (seed, key) into 32 well-mixed bits
            digest = hashlib.blake2b(f"{self.seed}/{key}".encode(), digest_size=4).digest()
            generator = torch.Generator().manual_seed(int.from_bytes(digest, "little"))
        return sample_sparse(gt, self.num_samples, generator)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_file"] = None  # an open HDF5 file does not pickle (DataLoader workers under spawn)
        return state

    def _describe(self) -> list[str]:
        return [f"root={str(self.root)!r}", f"split={self.split!r}", f"layout={self.layout!r}",
                f"num_samples={self.num_samples}", f"seed={self.seed}", f"resolution={self.resolution!r}"]  # fmt: skip
