"""``retain_freed_memory``: large temporaries reuse freed memory instead of page-faulting in new pages (glibc)."""

import subprocess
import sys
import textwrap

import pytest

from oasis_modules import allocator, retain_freed_memory

_PROBE = textwrap.dedent(
    """
    import resource, sys, torch
    from oasis_modules import retain_freed_memory
    if sys.argv[1] == "retain":
        assert retain_freed_memory()
    x = torch.rand(21_000_000)  # 84 MB, far above glibc's largest mmap threshold
    for _ in range(10):  # warm up: glibc settles within a few temporaries (2-5 here), then faults no more
        torch.exp(x)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        torch.exp(x)  # a new 84 MB tensor each time, freed at once
    print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) // 5)
    """
)

glibc = pytest.mark.skipif(allocator._glibc() is None, reason="the setting exists on glibc only")


def _faults_per_temporary(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


@glibc
def test_large_temporaries_stop_page_faulting():
    default, retained = _faults_per_temporary("default"), _faults_per_temporary("retain")
    assert default > 10_000  # 84 MB of new 4 KiB pages: about 20,000 faults per temporary
    assert retained < default / 100


def test_does_nothing_without_glibc(monkeypatch):
    monkeypatch.setattr(allocator, "_glibc", lambda: None)
    assert retain_freed_memory() is False and retain_freed_memory(False) is False
