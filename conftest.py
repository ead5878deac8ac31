import os
import shutil
import tempfile

import pytest
import torch

_PRIVATE_INDUCTOR_CACHE: str | None = None


def pytest_configure(config):
    # Inductor's default cache (/tmp/torchinductor_<user>) is shared by every process of the user and survives
    # between runs, and its precompiled C++ headers stay there whatever TORCHINDUCTOR_CACHE_DIR says. A header left
    # by another process or an interrupted run broke a kernel's build once in CI ("'at::vec' has not been declared",
    # tests/test_refiner.py::test_torch_compile_inductor). The suite compiles into a fresh private folder, precompiled
    # headers included, unless the caller chose a cache folder. (Set before importing Inductor: that import writes
    # the default folder into the environment.)
    global _PRIVATE_INDUCTOR_CACHE
    if "TORCHINDUCTOR_CACHE_DIR" in os.environ:
        return
    _PRIVATE_INDUCTOR_CACHE = tempfile.mkdtemp(prefix="oasis-dc-inductor-")
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = _PRIVATE_INDUCTOR_CACHE
    import torch._inductor.codecache as codecache

    headers = os.path.join(_PRIVATE_INDUCTOR_CACHE, "precompiled_headers")
    codecache._HEADER_DIR, codecache._HEADER_LOCK_DIR = headers, os.path.join(headers, "locks")


def pytest_unconfigure(config):
    if _PRIVATE_INDUCTOR_CACHE is not None:
        os.environ.pop("TORCHINDUCTOR_CACHE_DIR", None)
        shutil.rmtree(_PRIVATE_INDUCTOR_CACHE, ignore_errors=True)


@pytest.fixture(autouse=True)
def _doctest_namespace(doctest_namespace):
    doctest_namespace["torch"] = torch
