"""When the package may read a value on the host, and how it keeps its float32 numerics under autocast.

One policy for every module: the value checks (finite inputs, enough anchors) and the solver's stopping test read a
value back on the host, which stalls a GPU's queue, cannot be traced by ``torch.compile`` and breaks a CUDA-graph
capture. :func:`host_reads_allowed` says when such a read may run; :func:`check_every` how often an iterative solver
looks at its stopping test; :func:`no_autocast` switches autocast off around the computations that need float32
(the Poisson solve, the Poincaré-ball distances).
"""

from __future__ import annotations

import contextlib

import torch


def host_reads_allowed(device: torch.device) -> bool:
    """False while ``torch.compile`` traces or a CUDA graph is being captured: no value may be read on the host."""
    if torch.compiler.is_compiling():
        return False
    return not (device.type == "cuda" and torch.cuda.is_current_stream_capturing())


def check_every(device: torch.device) -> int:
    """How many solver iterations pass between two reads of the stopping test.

    On the CPU reading a flag costs nothing; elsewhere it stalls the queue, so the solver looks every few iterations.
    """
    return 1 if device.type == "cpu" else 8


def no_autocast(device: torch.device):
    """A context that disables autocast on ``device`` when it is on (and costs nothing, traced or not, when off)."""
    if torch.is_autocast_enabled(device.type):
        return torch.autocast(device_type=device.type, enabled=False)
    return contextlib.nullcontext()
