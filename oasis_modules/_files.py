"""Files the package writes and reads: atomic writes, errors that name the file, the one ``.npy`` reader.

Every writer of the package (maps, predictions, checkpoints) goes through :func:`atomic_write` or :func:`atomic_path`:
the bytes go to a hidden temporary file in the destination folder, are flushed to disk, and replace the destination
in one ``os.replace``; a reader never sees half a file, and an interrupted run leaves the old file (or none) in place.

A run killed outright (``kill -9``, a power cut) cannot remove its temporary file. So the first atomic write to a
folder (again every :data:`STALE_TEMP_AGE_S` seconds in a long run) removes the stale temporary files of that folder
(:func:`remove_stale_temporaries`): regular files named exactly as :func:`atomic_path` names them
(``.<name>.<8 characters of [a-z0-9_]>.tmp``) and last modified more than :data:`STALE_TEMP_AGE_S` seconds (1 hour)
ago. A younger one may belong to a writer still at work and is kept; no other file (another name, a folder, a link)
is ever touched.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import stat
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np

STALE_TEMP_AGE_S = 3600.0
"""Seconds after which a temporary file of :func:`atomic_path` that was never renamed counts as left by a dead run."""

_TEMP_NAME = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp$")  # tempfile.mkstemp(prefix=".<name>.", suffix=".tmp")
_swept: dict[str, float] = {}  # folder -> time.monotonic() of its last sweep, in this process
_swept_lock = threading.Lock()


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


FILE_MODE = 0o666 & ~_read_umask()  # read once, at import: changing the umask later is not thread-safe


def remove_stale_temporaries(folder: Path, max_age_s: float = STALE_TEMP_AGE_S) -> list[Path]:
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
def atomic_path(path: str | os.PathLike, *, overwrite: bool = True) -> Iterator[Path]:
    r"""A temporary path beside ``path`` to write to; on a clean exit it is synced and ``os.replace``\ d into place.

    The folder is synced after the rename, so that the new name survives a power cut. With ``overwrite=False`` the
    last step never replaces a file: it links the temporary file to ``path`` (atomic, and refused by the system if
    ``path`` exists), so that of two writers of one new file the second gets a ``FileExistsError`` instead of
    replacing the first one's result, however close in time they finish.

    For writers that want a file name rather than a file object (``safetensors.torch.save_file``). On an error the
    temporary file is removed and ``path`` is left as it was. The temporary file is ``.<name>.<8 random>.tmp`` in
    ``path``'s folder; such files left by a killed run are removed once they are :data:`STALE_TEMP_AGE_S` old (see
    the module's documentation).
    """
    dest = Path(path)
    remove_stale_temporaries(dest.parent)
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, FILE_MODE)  # mkstemp makes 0600 files: give the result the usual permissions
        if overwrite:
            os.replace(tmp, dest)
        else:
            _publish_new(Path(tmp), dest)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_folder(dest.parent)


def _publish_new(tmp: Path, dest: Path) -> None:
    """Give the complete file ``tmp`` the name ``dest``, which must not exist; ``tmp`` is gone afterwards.

    Where the file system has no hard links the name is claimed by an exclusive create and the file moved onto it,
    so for that moment ``dest`` is an empty file: still never replaced, but not atomic for a reader.
    """
    taken = FileExistsError(
        errno.EEXIST, f"{str(dest)!r} exists (written meanwhile by another run?); it is not replaced", str(dest)
    )
    try:
        os.link(tmp, dest)  # atomic; EEXIST when dest exists, whoever made it and whenever
    except FileExistsError:
        raise taken from None
    except OSError:  # a file system without hard links: claim the name first, then move the file onto it
        try:
            os.close(os.open(dest, os.O_CREAT | os.O_EXCL | os.O_WRONLY, FILE_MODE))
        except FileExistsError:
            raise taken from None
        os.replace(tmp, dest)
        return
    tmp.unlink()


def fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable (its entry on disk); a no-op where folders cannot be opened (Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None], *, overwrite: bool = True) -> Path:
    """Write a file through ``write(f)`` on a temporary file in the same folder, then ``os.replace`` it into place.

    Args:
        path: destination; its folder must exist.
        write: called with the open binary temporary file.
        overwrite: replace a file already at ``path``; ``False`` refuses to, even one that appears while ``write``
            runs (:func:`atomic_path`).

    Returns:
        The destination path.

    Raises:
        FileExistsError: with ``overwrite=False``, if a file is at ``path`` when the new one is complete (nothing is
            replaced, the temporary file is removed).

    Examples:
        >>> import tempfile, pathlib
        >>> dest = pathlib.Path(tempfile.mkdtemp()) / "x.bin"
        >>> atomic_write(dest, lambda f: f.write(b"abc")).read_bytes()
        b'abc'

    """
    with atomic_path(path, overwrite=overwrite) as tmp, open(tmp, "wb") as f:
        write(f)
    return Path(path)


def load_npy(path: Path) -> np.ndarray:
    """``np.load`` without pickle support; an empty, truncated or corrupt file is a ``ValueError`` naming it."""
    if path.stat().st_size == 0:
        raise ValueError(f"map file {str(path)!r} is empty (0 bytes); expected a .npy array.")
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic == b"PK\x03\x04":  # np.load would open it as an NpzFile and the caller see "shape (1,)"
        raise ValueError(f"{str(path)!r} is a .npz archive (a zip of arrays), not a .npy array: rename it .npz, or "
                         "save the map alone with np.save.")  # fmt: skip
    try:
        return np.load(path, allow_pickle=False)
    except ValueError as err:
        if "allow_pickle" in str(err):
            raise ValueError(f"{str(path)!r} is not a plain numeric .npy array: {err}") from None
        raise file_error(path, "a .npy array", err) from err
    except (EOFError, OSError) as err:
        raise file_error(path, "a .npy array", err) from err


def file_error(path: Path, what: str, err: BaseException) -> Exception:
    """The error to raise for ``err``, raised by a library while reading ``path`` as ``what``: one naming the file.

    A system ``OSError`` that names the file (a permission error) keeps its type; anything else (numpy's
    ``EOFError`` for an empty ``.npy``, ``zipfile.BadZipFile``, h5py's ``OSError`` without a file name, scipy's
    ``MatReadError``, ``cv2.error``, ``UnicodeDecodeError``) becomes a ``ValueError`` with the file, what it should be,
    and the original error; raise it ``from err``.
    """
    if isinstance(err, OSError) and err.errno is not None and err.filename is not None:
        return OSError(err.errno, err.strerror, err.filename)
    detail = " ".join(str(err).split()) or "no details"
    return ValueError(
        f"{str(path)!r} could not be read as {what}; it may be truncated or corrupt ({type(err).__name__}: {detail})."
    )
