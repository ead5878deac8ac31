"""Counting the ATen operations a block of code dispatches (shared by ``bench_model.py`` and ``bench_ops.py``).

Imports only torch, so that ``bench_ops.py`` can count the operations of another checkout of ``oasis_modules``.
"""

from __future__ import annotations

from torch.utils._python_dispatch import TorchDispatchMode

_NO_KERNEL = {"aten::empty", "aten::empty_like", "aten::empty_strided", "aten::new_empty", "aten::lift_fresh"}


class OpCounter(TorchDispatchMode):
    """Counts the ATen operations a block dispatches: all of them, and those that launch work (not views)."""

    def __init__(self) -> None:
        super().__init__()
        self.calls = 0
        self.kernels = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.calls += 1
        if not func.is_view and func.name() not in _NO_KERNEL:
            self.kernels += 1
        return func(*args, **(kwargs or {}))


def count_ops(fn) -> dict:
    """Operations of one run of ``fn``: on a GPU each ``kernels`` entry is at least one kernel launch."""
    with OpCounter() as counter:
        fn()
    return {"calls": counter.calls, "kernels": counter.kernels}
