"""Reading and writing single-channel float maps (``.npy``, 16-bit ``.png`` with a scale, ``.pfm``), atomically.

Every writer goes through :func:`atomic_write`: the bytes go to a hidden temporary file in the destination folder,
are flushed to disk, and replace the destination in one ``os.replace``; a reader never sees half a file, and an
interrupted run leaves the old file (or none) in place.

A run killed outright (``kill -9``, a power cut) cannot remove its temporary file. So the first atomic write to a
folder (again every :data:`STALE_TEMP_AGE_S` seconds in a long run) removes the stale temporary files of that folder:
regular files named exactly as :func:`atomic_path` names them (``.<name>.<8 characters of [a-z0-9_]>.tmp``) and last
modified more than :data:`STALE_TEMP_AGE_S` seconds (1 hour) ago. A younger one may belong to a writer still at work
and is kept; no other file (another name, a folder, a link) is ever touched.

Every reader names the file in its errors: a missing, empty, truncated or corrupt file, a PFM header that is cut or
holds a zero or non-finite scale.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import re
import stat
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np

__all__ = ["MAP_SUFFIXES", "atomic_write", "read_map", "write_map"]

MAP_SUFFIXES = (".npy", ".png", ".pfm")
"""The file formats of precomputed maps."""

STALE_TEMP_AGE_S = 3600.0
"""Seconds after which a temporary file of :func:`atomic_path` that was never renamed counts as left by a dead run."""

_PNG_MAX = 65535
_PFM_HEADER = re.compile(rb"^(P[Ff])\s+(\d+)\s+(\d+)\s+(\S+)\s")
_TEMP_NAME = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp$")  # tempfile.mkstemp(prefix=".<name>.", suffix=".tmp")
_swept: dict[str, float] = {}  # folder -> time.monotonic() of its last sweep, in this process
_swept_lock = threading.Lock()


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


FILE_MODE = 0o666 & ~_read_umask()  # read once, at import: changing the umask later is not thread-safe


def _remove_stale_temporaries(folder: Path, max_age_s: float = STALE_TEMP_AGE_S) -> list[Path]:
    """Remove the temporary files of :func:`atomic_path` in ``folder`` older than ``max_age_s``; never raises.

    Only regular files (not links, not folders) whose name matches ``.<name>.<8 of [a-z0-9_]>.tmp`` and whose last
    modification is more than ``max_age_s`` seconds old are removed. A folder is swept at most once every
    :data:`STALE_TEMP_AGE_S` seconds per process, so a run writing thousands of maps scans it once.

    Returns:
        The files removed.

    """
    key = os.path.abspath(folder)
    now = time.monotonic()
    with _swept_lock:
        last = _swept.get(key)
        if last is not None and now - last < STALE_TEMP_AGE_S:
            return []
        _swept[key] = now
    removed: list[Path] = []
    cutoff = time.time() - max_age_s
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        if not _TEMP_NAME.match(entry.name):
            continue
        try:
            st = entry.stat(follow_symlinks=False)
            if stat.S_ISREG(st.st_mode) and st.st_mtime < cutoff:
                os.unlink(entry.path)
                removed.append(Path(entry.path))
        except OSError:  # gone meanwhile (another run swept it), or not ours to remove
            continue
    return removed


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    r"""A temporary path beside ``path`` to write to; on a clean exit it is synced and ``os.replace``\ d into place.

    For writers that want a file name rather than a file object (``safetensors.torch.save_file``). On an error the
    temporary file is removed and ``path`` is left as it was. The temporary file is ``.<name>.<8 random>.tmp`` in
    ``path``'s folder; such files left by a killed run are removed once they are :data:`STALE_TEMP_AGE_S` old (see
    the module's documentation).
    """
    dest = Path(path)
    _remove_stale_temporaries(dest.parent)
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, FILE_MODE)  # mkstemp makes 0600 files: give the result the usual permissions
        os.replace(tmp, dest)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None]) -> Path:
    """Write a file through ``write(f)`` on a temporary file in the same folder, then ``os.replace`` it into place.

    Args:
        path: destination; its folder must exist.
        write: called with the open binary temporary file.

    Returns:
        The destination path.

    Examples:
        >>> import tempfile, pathlib
        >>> dest = pathlib.Path(tempfile.mkdtemp()) / "x.bin"
        >>> atomic_write(dest, lambda f: f.write(b"abc")).read_bytes()
        b'abc'

    """
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        write(f)
    return Path(path)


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
            f"{source} is not a PFM file or its header is cut (expected 'Pf <width> <height> <scale>' and a newline, "
            f"got {data[:40]!r})."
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
    rows = np.frombuffer(payload, dtype=dtype, count=width * height).reshape(height, width)
    return rows[::-1].astype(np.float32)  # PFM stores the bottom row first


def _load_npy(path: Path) -> np.ndarray:
    """``np.load`` without pickle support; an empty, truncated or corrupt file is a ``ValueError`` naming it."""
    if path.stat().st_size == 0:
        raise ValueError(f"map file {str(path)!r} is empty (0 bytes); expected a .npy array.")
    try:
        return np.load(path, allow_pickle=False)
    except ValueError as err:
        if "allow_pickle" in str(err):
            raise ValueError(f"{str(path)!r} is not a plain numeric .npy array: {err}") from None
        raise _named(path, "a .npy array", err) from err
    except (EOFError, OSError) as err:
        raise _named(path, "a .npy array", err) from err


def _named(path: Path, what: str, err: BaseException) -> Exception:  # as data._io._file_error (no import: a cycle)
    """A ``ValueError`` naming ``path`` for a library error ``err`` (a system ``OSError`` naming it keeps its type)."""
    if isinstance(err, OSError) and err.errno is not None and err.filename is not None:
        return OSError(err.errno, err.strerror, err.filename)
    detail = " ".join(str(err).split()) or "no details"
    return ValueError(
        f"{str(path)!r} could not be read as {what}; it may be truncated or corrupt ({type(err).__name__}: {detail})."
    )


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
        return _as_map(_load_npy(p), repr(str(p)))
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
        raise _named(p, "a 16-bit single-channel PNG", err) from err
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


def write_map(path: str | os.PathLike, array: np.ndarray, *, png_scale: float | None = None) -> Path:
    """Write a single-channel map atomically, in the format its suffix names.

    Args:
        path: destination ending in ``.npy``, ``.png`` or ``.pfm``; its folder must exist.
        array: ``(H, W)`` (or ``(1, H, W)``, ``(1, 1, H, W)``) finite values; stored as float32 (``.npy``, ``.pfm``)
            or as ``round(value * png_scale)`` in uint16 (``.png``).
        png_scale: the PNG scale; required for ``.png``.

    Returns:
        The destination path.

    Raises:
        ValueError: on an unknown suffix, non-finite values, a PNG without ``png_scale``, or values a 16-bit PNG
            cannot hold at that scale (nothing is clipped; nothing is written).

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
    return atomic_write(p, lambda f: f.write(data))
