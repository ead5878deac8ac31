"""The package's error for a dependency that is missing or does not work: the user's set-up, not a bug."""

from __future__ import annotations

__all__ = ["MissingDependencyError"]


class MissingDependencyError(ImportError):
    """A dependency is missing, or is installed in a release that lacks what the package needs.

    The message says what to install (the extra, or the pinned version range). ``oasis-dc`` prints it as one line
    and exits with status 2 (``--debug`` shows the traceback), as it does for any other error of the user's
    set-up; any other ``ImportError`` is a bug and keeps its traceback.

    Examples:
        >>> err = MissingDependencyError("reading NYUv2 needs h5py: pip install 'oasis-dc[nyu]'")
        >>> isinstance(err, ImportError)
        True

    """
