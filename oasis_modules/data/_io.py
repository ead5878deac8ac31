"""Reading the files of depth-completion datasets: RGB images, 16-bit depth PNGs, intrinsics and KITTI calibration.

Every reader checks what it reads and names the file in its errors: a missing file, an undecodable one, a depth PNG
that is not 16-bit single-channel, an image and a depth map of different sizes.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff")
"""The file types an RGB image may have."""


def check_dir(path: Path, what: str) -> Path:
    """Raise ``FileNotFoundError`` naming ``what`` (the layout it belongs to) unless ``path`` is a folder."""
    if not path.is_dir():
        raise FileNotFoundError(f"expected folder {str(path)!r} ({what}), not found.")
    return path


def check_root(root: str | os.PathLike, name: str = "root") -> Path:
    """The dataset root as a ``Path``; ``FileNotFoundError`` if it does not exist."""
    if not isinstance(root, (str, os.PathLike)):
        raise TypeError(f"{name} must be a path (str or os.PathLike), got {type(root).__name__}.")
    path = Path(root).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"{name} {str(path)!r} does not exist.")
    return path


def _imread(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"file {str(path)!r} does not exist.")
    # imdecode rather than imread: it handles non-ASCII paths and never prints warnings instead of failing.
    data = np.fromfile(str(path), dtype=np.uint8)
    array = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if array is None:
        raise ValueError(f"{str(path)!r} could not be decoded as an image (empty, truncated or not an image file).")
    return array


def read_rgb(path: Path) -> np.ndarray:
    """Read an image as ``(H, W, 3)`` uint8 RGB.

    Colour files are converted from OpenCV's BGR order; a grey image is repeated over the three channels; an alpha
    channel is dropped; a 16-bit image is scaled to 8 bits (``v / 257``).
    """
    a = _imread(path)
    if a.dtype == np.uint16:
        a = np.round(a.astype(np.float32) / 257.0).astype(np.uint8)
    if a.dtype != np.uint8:
        raise ValueError(f"RGB image {str(path)!r} must be 8- or 16-bit, got dtype {a.dtype}.")
    if a.ndim == 2:
        return np.repeat(a[:, :, None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ValueError(f"RGB image {str(path)!r} must have 1, 3 or 4 channels, got shape {a.shape}.")
    code = cv2.COLOR_BGRA2RGB if a.shape[2] == 4 else cv2.COLOR_BGR2RGB
    return cv2.cvtColor(a, code)


def read_depth_png(path: Path, scale: float) -> np.ndarray:
    """Read a 16-bit single-channel depth PNG as float32 metres: ``value / scale``, 0 = missing."""
    a = _imread(path)
    if a.dtype != np.uint16 or a.ndim != 2:
        channels = 1 if a.ndim == 2 else a.shape[2]
        raise ValueError(
            f"depth PNG {str(path)!r} must be 16-bit single-channel (uint16), got {a.dtype} with {channels} "
            "channel(s): a colour-mapped or 8-bit export is not a depth map."
        )
    return a.astype(np.float32) / np.float32(scale)


def read_depth_npy(path: Path) -> np.ndarray:
    """Read a ``(H, W)`` float ``.npy`` depth map in metres; non-finite and non-positive values become 0 (missing)."""
    if not path.is_file():
        raise FileNotFoundError(f"file {str(path)!r} does not exist.")
    try:
        a = np.load(path, allow_pickle=False)
    except ValueError as err:
        raise ValueError(f"{str(path)!r} is not a plain numeric .npy array: {err}") from None
    a = np.asarray(a)
    while a.ndim > 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2 or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"depth map {str(path)!r} must be one numeric (H, W) array, got {a.dtype} {a.shape}.")
    a = a.astype(np.float32)
    return np.where(np.isfinite(a) & (a > 0), a, np.float32(0.0))


def read_depth(path: Path, scale: float) -> np.ndarray:
    """A depth map from a 16-bit ``.png`` (``value / scale``) or a float ``.npy`` (metres)."""
    if path.suffix.lower() == ".npy":
        return read_depth_npy(path)
    return read_depth_png(path, scale)


def read_numbers(path: Path) -> np.ndarray:
    """All the numbers of a whitespace- or comma-separated text file, as float64."""
    if not path.is_file():
        raise FileNotFoundError(f"file {str(path)!r} does not exist.")
    try:
        return np.array([float(t) for t in path.read_text().replace(",", " ").split()], dtype=np.float64)
    except ValueError as err:
        raise ValueError(f"{str(path)!r} must hold only numbers: {err}") from None


def read_intrinsics(path: Path) -> np.ndarray:
    """A ``(3, 3)`` camera matrix from a text file of 9 (``K``, row-major) or 12 (``P``, 3x4) numbers."""
    v = read_numbers(path)
    if v.size not in (9, 12):
        raise ValueError(
            f"intrinsics file {str(path)!r} must hold 9 numbers (K, 3x3 row-major) or 12 (P, 3x4), got {v.size}."
        )
    k = v.reshape(3, -1)[:, :3]
    if not (np.isfinite(k).all() and k[0, 0] > 0 and k[1, 1] > 0 and np.allclose(k[2], [0, 0, 1])):
        raise ValueError(f"intrinsics file {str(path)!r} is not a camera matrix (fx, fy > 0, last row 0 0 1): {k}.")
    return k


def read_calib(path: Path) -> dict[str, np.ndarray]:
    """A KITTI calibration file (``key: numbers`` lines) as a dict; non-numeric entries (``calib_time``) are skipped."""
    if not path.is_file():
        raise FileNotFoundError(f"calibration file {str(path)!r} does not exist.")
    out: dict[str, np.ndarray] = {}
    for line in path.read_text().splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            continue
        try:
            out[key.strip()] = np.array([float(t) for t in value.split()], dtype=np.float64)
        except ValueError:
            continue
    return out


def calib_entry(calib: dict[str, np.ndarray], key: str, size: int, path: Path) -> np.ndarray:
    """``calib[key]`` with ``size`` numbers, or a ``ValueError`` naming the file."""
    if key not in calib or calib[key].size != size:
        got = "missing" if key not in calib else f"{calib[key].size} numbers"
        raise ValueError(f"calibration file {str(path)!r} must have {key!r} with {size} numbers, got {got}.")
    return calib[key]


def find_with_suffix(stem: Path, suffixes: tuple[str, ...], what: str) -> Path:
    """The one existing file ``stem + suffix``; ``FileNotFoundError`` if none, ``ValueError`` if several."""
    found = [stem.with_name(stem.name + s) for s in suffixes if stem.with_name(stem.name + s).is_file()]
    if not found:
        raise FileNotFoundError(f"no {what} for {str(stem)!r}: expected {stem.name}{{{','.join(suffixes)}}}.")
    if len(found) > 1:
        raise ValueError(f"several {what} files for {str(stem)!r}: {[p.name for p in found]}; keep one.")
    return found[0]
