"""Reading and writing single-channel float maps (``.npy``, 16-bit ``.png`` with a scale, ``.pfm``), atomically.

Every writer goes through :func:`atomic_write` (:mod:`oasis_modules._files`, re-exported here with
:func:`atomic_path`, :data:`FILE_MODE` and :data:`STALE_TEMP_AGE_S`): a reader never sees half a file, an
interrupted run leaves the old file (or none) in place, and the temporary files of a killed run are swept.

Every reader names the file in its errors: a missing, empty, truncated or corrupt file, a PFM header that is cut or
holds a zero or non-finite scale.
"""

from __future__ import annotations

import io
import math
import os
import re
from pathlib import Path

import cv2
import numpy as np

from oasis_modules._files import FILE_MODE as FILE_MODE
from oasis_modules._files import STALE_TEMP_AGE_S as STALE_TEMP_AGE_S
from oasis_modules._files import atomic_path as atomic_path
from oasis_modules._files import atomic_write, file_error, load_npy

__all__ = ["MAP_SUFFIXES", "atomic_write", "read_map", "write_map"]

MAP_SUFFIXES = (".npy", ".png", ".pfm")
"""The file formats of precomputed maps."""

_PNG_MAX = 65535
_PFM_HEADER = re.compile(rb"^(P[Ff])\s+(\d+)\s+(\d+)\s+(\S+)[ \t\r]*\n")  # the scale's line ends at its LF


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in MAP_SUFFIXES:
        raise ValueError(f"a map file must end in one of {MAP_SUFFIXES}, got {str(path)!r}.")
    return suffix


def _as_map(array: np.ndarray, source: str) -> np.ndarray:
    """Squeeze a ``(H, W)``, ``(1, H, W)`` or ``(1, 1, H, W)`` array to a float32 ``(H, W)`` one."""
    a = np.asarray(array)
    while a.ndim > 2 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2 or a.size == 0:
        raise ValueError(f"{source} must hold one (H, W) map, got an array of shape {tuple(np.shape(array))}.")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"{source} must hold numbers, got dtype {a.dtype}.")
    return np.ascontiguousarray(a, dtype=np.float32)


def _read_pfm(data: bytes, source: str) -> np.ndarray:
    if not data:
        raise ValueError(f"{source} is empty (0 bytes); expected a PFM file.")
    m = _PFM_HEADER.match(data[:256])  # the header is a few dozen bytes: never scan the payload
    if m is None:
        raise ValueError(
            f"{source} is not a PFM file or its header is cut (expected 'Pf <width> <height> <scale>' ending in a "
            f"newline, got {data[:40]!r})."
        )
    kind, width, height = m.group(1), int(m.group(2)), int(m.group(3))
    if kind != b"Pf":
        raise ValueError(f"{source} is a 3-channel PFM ('PF'); a map must be single-channel ('Pf').")
    text = m.group(4).decode("ascii", "replace")
    try:
        scale = float(text)
    except ValueError:
        scale = math.nan
    if not math.isfinite(scale) or scale == 0:
        raise ValueError(
            f"{source}: the PFM scale must be a finite non-zero number (its sign gives the byte order), got {text!r}."
        )
    if width < 1 or height < 1:
        raise ValueError(f"{source}: the PFM size must be positive, got {width} x {height}.")
    dtype = "<f4" if scale < 0 else ">f4"
    payload = data[m.end() :]
    if len(payload) < 4 * width * height:
        raise ValueError(f"{source} is truncated: {len(payload)} bytes of data for a {width} x {height} map.")
    if len(payload) > 4 * width * height:
        raise ValueError(
            f"{source} holds {len(payload)} bytes of data, but its header declares a {width} x {height} single-channel "
            f"map ({4 * width * height} bytes): a 3-channel map under a 'Pf' header, or a corrupt file."
        )
    rows = np.frombuffer(payload, dtype=dtype, count=width * height).reshape(height, width)
    return rows[::-1].astype(np.float32)  # PFM stores the bottom row first


def read_map(path: str | os.PathLike, *, png_scale: float | None = None) -> np.ndarray:
    """Read a single-channel map as a float32 ``(H, W)`` array.

    ``.npy`` is read without pickle support; a 16-bit ``.png`` holds ``round(value * png_scale)`` and is divided by
    ``png_scale``; a ``.pfm`` is the little- or big-endian float format (bottom row first on disk).

    Args:
        path: the file.
        png_scale: the scale of a ``.png`` map (e.g. 256 for KITTI depth); required for ``.png``.

    Returns:
        The map, float32 ``(H, W)``.

    Raises:
        FileNotFoundError: if the file does not exist.
        ValueError: on an unknown suffix, a PNG without ``png_scale`` or not 16-bit single-channel, or a malformed
            file (empty, truncated, corrupt, a PFM scale of 0 or not finite), naming the file.

    Examples:
        >>> import tempfile, pathlib
        >>> f = pathlib.Path(tempfile.mkdtemp()) / "e.pfm"
        >>> _ = write_map(f, np.arange(6, dtype=np.float32).reshape(2, 3))
        >>> read_map(f).tolist()
        [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]]

    """
    p = Path(path)
    suffix = _suffix(p)
    if not p.is_file():
        raise FileNotFoundError(f"map file {str(p)!r} does not exist.")
    if suffix == ".npy":
        return _as_map(load_npy(p), repr(str(p)))
    if suffix == ".pfm":
        return _read_pfm(p.read_bytes(), repr(str(p)))
    if png_scale is None:
        raise ValueError(f"reading {str(p)!r} needs png_scale: the PNG holds value * png_scale as uint16.")
    _check_scale(png_scale)
    data = p.read_bytes()
    if not data:
        raise ValueError(f"map file {str(p)!r} is empty (0 bytes); expected a 16-bit single-channel PNG.")
    try:
        raw = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as err:
        raise file_error(p, "a 16-bit single-channel PNG", err) from err
    if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
        got = "undecodable" if raw is None else f"dtype {raw.dtype}, shape {raw.shape}"
        raise ValueError(f"{str(p)!r} must be a 16-bit single-channel PNG, got {got}.")
    return raw.astype(np.float32) / np.float32(png_scale)


def _check_scale(png_scale: object) -> float:
    if isinstance(png_scale, bool) or not isinstance(png_scale, (int, float)) or not png_scale > 0:
        raise ValueError(f"png_scale must be a positive number, got {png_scale!r}.")
    return float(png_scale)


def _encode(array: np.ndarray, suffix: str, png_scale: float | None, dest: str) -> bytes:
    if suffix == ".npy":
        buf = io.BytesIO()
        np.save(buf, array, allow_pickle=False)
        return buf.getvalue()
    if suffix == ".pfm":
        h, w = array.shape
        header = f"Pf\n{w} {h}\n-1.0\n".encode("ascii")
        return header + np.ascontiguousarray(array[::-1], dtype="<f4").tobytes()
    if png_scale is None:
        raise ValueError(f"writing {dest!r} needs png_scale: the PNG holds value * png_scale as uint16.")
    scale = _check_scale(png_scale)
    lo, hi = float(array.min()), float(array.max())
    if lo < 0 or hi * scale > _PNG_MAX + 0.5:
        raise ValueError(
            f"{dest!r}: values in [{lo:.6g}, {hi:.6g}] do not fit a 16-bit PNG with png_scale={scale:g} "
            f"(representable: [0, {_PNG_MAX / scale:.6g}]); use png_scale <= {_PNG_MAX / max(hi, 1e-30):.6g} "
            "or the lossless .npy / .pfm formats."
        )
    ok, png = cv2.imencode(".png", np.round(array * scale).astype(np.uint16))
    if not ok:  # pragma: no cover - OpenCV failure
        raise RuntimeError(f"OpenCV could not encode {dest!r} as PNG.")
    return png.tobytes()


def write_map(
    path: str | os.PathLike, array: np.ndarray, *, png_scale: float | None = None, overwrite: bool = True
) -> Path:
    """Write a single-channel map atomically, in the format its suffix names.

    Args:
        path: destination ending in ``.npy``, ``.png`` or ``.pfm``; its folder must exist.
        array: ``(H, W)`` (or ``(1, H, W)``, ``(1, 1, H, W)``) finite values; stored as float32 (``.npy``, ``.pfm``)
            or as ``round(value * png_scale)`` in uint16 (``.png``).
        png_scale: the PNG scale; required for ``.png``.
        overwrite: replace a file at ``path``; ``False`` refuses to, even one that appears while the map is written.

    Returns:
        The destination path.

    Raises:
        ValueError: on an unknown suffix, non-finite values, a PNG without ``png_scale``, or values a 16-bit PNG
            cannot hold at that scale (nothing is clipped; nothing is written).
        FileExistsError: with ``overwrite=False``, if a file is at ``path`` when the map is complete.

    Examples:
        >>> import tempfile, pathlib
        >>> f = pathlib.Path(tempfile.mkdtemp()) / "d.png"
        >>> _ = write_map(f, np.array([[1.0, 2.5]]), png_scale=256)
        >>> read_map(f, png_scale=256).tolist()
        [[1.0, 2.5]]

    """
    p = Path(path)
    suffix = _suffix(p)
    a = _as_map(array, "array")
    if not np.isfinite(a).all():
        raise ValueError(f"the map for {str(p)!r} must be finite, but it holds {int((~np.isfinite(a)).sum())} NaN/inf.")
    data = _encode(a, suffix, png_scale, str(p))
    return atomic_write(p, lambda f: f.write(data), overwrite=overwrite)
