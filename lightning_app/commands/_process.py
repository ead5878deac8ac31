"""The ``oasis-dc`` process's set-up: torch threads, the allocator, and warnings as one line.

These settings are process-wide, so the library never makes them on import: the command line does, before a command
runs (and not for ``--help``, which must not wait for torch). A program that uses the library sets them itself:
``torch.set_num_threads(n)`` and :func:`oasis_modules.retain_freed_memory`.
"""

from __future__ import annotations

import os
import sys

from lightning_app.commands._args import one_line

__all__ = ["MALLOC_ENV", "choose_threads", "prepare_process", "retain_memory_from_environment", "warn_in_one_line"]

MALLOC_ENV = "OASIS_DC_MALLOC"
"""``OASIS_DC_MALLOC=default`` keeps glibc's own allocator settings; anything else (or unset) retains freed memory."""


def retain_memory_from_environment() -> bool:
    """Retain freed memory (:func:`oasis_modules.retain_freed_memory`) unless ``OASIS_DC_MALLOC=default``.

    Large CPU temporaries then reuse freed memory instead of page-faulting in new memory (docs/performance.md).

    Returns:
        Whether the setting was applied.

    """
    if os.environ.get(MALLOC_ENV, "retain").strip().lower() == "default":
        return False
    from oasis_modules import retain_freed_memory

    return retain_freed_memory()


def choose_threads() -> None:
    """One torch thread unless ``OMP_NUM_THREADS`` says otherwise.

    The model's kernels are small (a 0.2M-parameter network on crops): on a shared 2-core machine two OpenMP threads
    spin-wait for each other and ran several times slower than one (docs/performance.md). Set ``OMP_NUM_THREADS`` to
    use more.
    """
    if "OMP_NUM_THREADS" not in os.environ:
        import torch

        torch.set_num_threads(1)


def prepare_process() -> None:
    """The set-up of a command that does real work: the allocator (:func:`retain_memory_from_environment`), threads."""
    retain_memory_from_environment()
    choose_threads()


def warn_in_one_line(command: str):
    """A ``warnings.showwarning`` that prints ``oasis-dc <command>: warning: <message>`` in one line on stderr.

    Python's form (``file.py:270: UserWarning: ...`` and the source line) names the package's code, not what the
    user typed; the message is rewritten with the command's option names (:func:`~._args.cli_names`).
    """

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        print(f"oasis-dc {command}: warning: {one_line(message, command)}", file=file or sys.stderr)

    return show
