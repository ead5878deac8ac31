"""Reading the files of depth-completion datasets: RGB images, 16-bit depth PNGs, intrinsics and KITTI calibration.

Every reader checks what it reads and names the file in its errors: a missing file, an empty or undecodable one, a
depth PNG that is not 16-bit single-channel, an image and a depth map of different sizes, a truncated ``.npy``, a
non-finite calibration entry. An error raised by a library while parsing a file (numpy, OpenCV, h5py, scipy) is
re-raised as a ``ValueError`` that names the file (see :func:`_file_error`).

:func:`read_rgb` (``uint8``) and :func:`read_rgb_float` (``float32`` in ``[0, 1]``) are the one image reader of the
package: the datasets and ``oasis-dc precompute-mde`` decode an image file the same way, so a precomputed map always
matches the image a dataset loads.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from oasis_modules._files import file_error as file_error
from oasis_modules._files import load_npy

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


_RGB_ACCEPTED = "8-bit (uint8) or 16-bit (uint16) images with 1, 3 or 4 channels"


def check_not_empty(path: Path, what: str) -> None:
    """``ValueError`` naming ``path`` if the file holds 0 bytes (a crashed copy or download)."""
    if path.stat().st_size == 0:
        raise ValueError(f"{str(path)!r} is empty (0 bytes); expected {what}.")


def read_text(path: Path, what: str) -> str:
    """The text of ``path``; a ``ValueError`` naming it if it is not text (a binary or corrupt file)."""
    try:
        return path.read_text()
    except UnicodeDecodeError as err:
        raise file_error(path, f"text ({what})", err) from err


def imread(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"file {str(path)!r} does not exist.")
    # imdecode rather than imread: it handles non-ASCII paths and never prints warnings instead of failing.
    data = np.fromfile(str(path), dtype=np.uint8)
    if not data.size:
        raise ValueError(f"{str(path)!r} could not be decoded as an image: the file is empty (0 bytes).")
    try:
        array = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    except cv2.error as err:
        raise file_error(path, "an image", err) from err
    if array is None:
        raise ValueError(f"{str(path)!r} could not be decoded as an image (truncated, corrupt or not an image file).")
    return array


def _read_rgb_array(path: Path) -> np.ndarray:
    """An image file as ``(H, W, 3)`` RGB of its own depth, ``uint8`` or ``uint16``; any other dtype is refused."""
    a = imread(path)
    if a.dtype not in (np.uint8, np.uint16):
        raise ValueError(
            f"image {str(path)!r} has dtype {a.dtype}; accepted: {_RGB_ACCEPTED}. A float or signed image (a float "
            "TIFF or EXR, an HDR or depth export) is not read as RGB: convert it to an 8- or 16-bit image first."
        )
    if a.ndim == 2:
        return np.repeat(a[:, :, None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ValueError(f"RGB image {str(path)!r} has shape {a.shape}; accepted: {_RGB_ACCEPTED}.")
    code = cv2.COLOR_BGRA2RGB if a.shape[2] == 4 else cv2.COLOR_BGR2RGB
    return cv2.cvtColor(a, code)


def read_rgb(path: Path) -> np.ndarray:
    """Read an image as ``(H, W, 3)`` uint8 RGB.

    Colour files are converted from OpenCV's BGR order; a grey image is repeated over the three channels; an alpha
    channel is dropped; a 16-bit image is scaled to 8 bits (``v / 257``). The file is decoded as stored (no EXIF
    rotation). Any other pixel type (float, signed, 32-bit integer) is refused.

    Raises:
        FileNotFoundError: if the file does not exist.
        ValueError: naming the file, if it is empty or undecodable, or its dtype or channel count is not accepted.

    """
    a = _read_rgb_array(path)
    if a.dtype == np.uint16:
        a = np.round(a.astype(np.float32) / 257.0).astype(np.uint8)
    return a


def read_rgb_float(path: Path) -> np.ndarray:
    """Read an image as ``(H, W, 3)`` float32 RGB in ``[0, 1]``: 8-bit values ``/ 255``, 16-bit values ``/ 65535``.

    The same decoding and checks as :func:`read_rgb` (BGR to RGB, grey repeated, alpha dropped, float and other
    depths refused), without rounding a 16-bit image to 8 bits first.

    Raises:
        FileNotFoundError: if the file does not exist.
        ValueError: naming the file, if it is empty or undecodable, or its dtype or channel count is not accepted.

    """
    a = _read_rgb_array(path)
    scale = np.float32(65535.0 if a.dtype == np.uint16 else 255.0)
    return a.astype(np.float32) / scale


def read_depth_png(path: Path, scale: float) -> np.ndarray:
    """Read a 16-bit single-channel depth PNG as float32 metres: ``value / scale``, 0 = missing."""
    a = imread(path)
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
    a = load_npy(path)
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
    text = read_text(path, "numbers")
    try:
        return np.array([float(t) for t in text.replace(",", " ").split()], dtype=np.float64)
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
    """A KITTI calibration file (``key: numbers`` lines) as a dict; non-numeric entries (``calib_time``) are skipped.

    Entries are returned as read, NaN and inf included: :func:`calib_entry` refuses a non-finite entry that is used.
    A numeric key that appears twice (two ``P2:`` lines) is refused, naming the file and the key.
    """
    if not path.is_file():
        raise FileNotFoundError(f"calibration file {str(path)!r} does not exist.")
    out: dict[str, np.ndarray] = {}
    for line in read_text(path, "a KITTI calibration file").splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            continue
        try:
            numbers = np.array([float(t) for t in value.split()], dtype=np.float64)
        except ValueError:
            continue
        key = key.strip()
        if key in out:  # which one is meant? taking the last silently would calibrate with a guess
            raise ValueError(
                f"calibration file {str(path)!r} holds the entry {key!r} more than once; expected each key once."
            )
        out[key] = numbers
    return out


def calib_entry(calib: dict[str, np.ndarray], key: str, size: int, path: Path) -> np.ndarray:
    """``calib[key]`` with ``size`` finite numbers, or a ``ValueError`` naming the file and the key.

    A NaN or inf would project every LiDAR point to nowhere (0 points, silently), so it is refused here.
    """
    if key not in calib or calib[key].size != size:
        got = "missing" if key not in calib else f"{calib[key].size} numbers"
        raise ValueError(f"calibration file {str(path)!r} must have {key!r} with {size} numbers, got {got}.")
    values = np.asarray(calib[key])
    if not np.isfinite(values).all():
        bad = [float(v) for v in values.reshape(-1) if not np.isfinite(v)]
        raise ValueError(
            f"calibration file {str(path)!r}: {key!r} must hold {size} finite numbers, got non-finite {bad[:3]} "
            f"({len(bad)} of {size})."
        )
    return calib[key]


def find_with_suffix(stem: Path, suffixes: tuple[str, ...], what: str) -> Path:
    """The one existing file ``stem + suffix``; ``FileNotFoundError`` if none, ``ValueError`` if several."""
    found = [stem.with_name(stem.name + s) for s in suffixes if stem.with_name(stem.name + s).is_file()]
    if not found:
        raise FileNotFoundError(f"no {what} for {str(stem)!r}: expected {stem.name}{{{','.join(suffixes)}}}.")
    if len(found) > 1:
        raise ValueError(f"several {what} files for {str(stem)!r}: {[p.name for p in found]}; keep one.")
    return found[0]
