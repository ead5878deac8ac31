"""Keep freed memory in the process on glibc, so that large CPU temporaries stop costing page faults.

On Linux, glibc's ``malloc`` serves every block above its mmap threshold (128 KiB by default, at most 32 MiB) with a
fresh ``mmap`` and returns it to the system on ``free``. PyTorch's CPU allocator calls ``malloc`` for every
temporary, so at KITTI size (one ``(1, 49, 352, 1216)`` float32 map is 84 MB) each large temporary is new memory that
the kernel zero-fills page by page on first touch: ``torch.exp`` of such a map takes 82 ms into a new tensor and
22 ms into an existing one (one thread, AVX2). :func:`retain_freed_memory` asks glibc (``mallopt``) to serve large
blocks from its heap and not to trim that heap, so that a freed temporary is reused by the next one without page
faults (after the first few: a repeatedly allocated 84 MB temporary stops faulting after 0-5 repetitions). At
352x1216 on one thread of a 2-core machine (``benchmarks/bench_ops.py --allocator default retain``) the whole
``OASISDC`` forward takes about 0.7 of its time without the setting.

The cost: the process keeps its peak memory instead of returning it (an inference process at a fixed size reaches
its peak on the first frame anyway), and it applies to the whole process, so the library never calls it on import:
the ``oasis-dc`` command line does (``OASIS_DC_MALLOC=default`` turns that off), and a user calls it in their own
program. It does nothing (and says so) where the C library is not glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["retain_freed_memory"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_TRIM_THRESHOLD = 1 << 30  # keep up to 1 GiB of free heap before trimming it
_DEFAULT_MMAP_MAX = 65536
_DEFAULT_TRIM_THRESHOLD = 128 * 1024


def _glibc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.gnu_get_libc_version.restype = ctypes.c_char_p
        libc.gnu_get_libc_version()  # only glibc has it: musl raises AttributeError here
        return libc
    except (OSError, AttributeError):
        return None


def retain_freed_memory(enable: bool = True) -> bool:
    """Make glibc keep freed memory for reuse (``enable=True``) or restore its defaults (``enable=False``).

    Args:
        enable: keep freed memory (no ``mmap`` for large blocks, a 1 GiB trim threshold), or restore glibc's
            default values (large blocks by ``mmap`` again, a 128 KiB trim threshold).

    Returns:
        Whether the setting was applied: ``False`` where the C library is not glibc, or ``mallopt`` refused.

    Examples:
        >>> applied = retain_freed_memory()
        >>> isinstance(applied, bool)
        True
        >>> _ = retain_freed_memory(False)  # glibc's defaults again

    """
    libc = _glibc()
    if libc is None:
        return False
    mmap_max, trim = (0, _TRIM_THRESHOLD) if enable else (_DEFAULT_MMAP_MAX, _DEFAULT_TRIM_THRESHOLD)
    return bool(libc.mallopt(_M_MMAP_MAX, mmap_max)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, trim))
