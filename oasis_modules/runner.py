r"""``FrameRunner``: inference of an :class:`~oasis_modules.OASISDC` by one CUDA-graph replay per frame.

A frame of the default model dispatches about 3,000 ATen operations (``benchmarks/bench_ops.py``); on a GPU each is at
least one kernel launch of a few microseconds, so launch overhead, not arithmetic, sets a 352x1216 frame's latency.
With ``sync_free=True`` the forward reads nothing on the host (``poisson_prior``, ``align_scale_shift``), so it can
be captured once into a CUDA graph and replayed: one launch per frame. :class:`FrameRunner` does that at a fixed
shape, batch, dtype and device (one graph per combination it meets, at most ``max_graphs`` kept), or compiles the
model instead (``mode="compile"``: ``torch.compile(fullgraph=True)``, on the CPU too), or runs it eagerly.

What runs outside the captured (or compiled) region, on the host, before every frame: the model's own checks,
:meth:`~oasis_modules.OASISDC.check_inputs` (shapes, and with ``check_inputs=True`` in one host read a finite
``image`` and ``relative``, an image in ``[0, 1]``, at least 2 anchors per sample within ``d_max`` with scale
alignment). Shape checks cost nothing and always run. With ``check_inputs=False`` bad values are not caught: they
come out as NaN, never as a plausible number. In ``"eager"`` mode the model's forward makes these checks itself.
"""

from __future__ import annotations

from collections import OrderedDict

import torch

from oasis_modules import _checks as chk
from oasis_modules.oasisdc import OASISDC, OASISDCOutput

__all__ = ["RUNNER_MODES", "FrameRunner"]

RUNNER_MODES = ("auto", "cuda-graph", "compile", "eager")
"""``auto``: a CUDA graph on a CUDA device, eager elsewhere; the others as named."""


class FrameRunner:
    r"""Run an :class:`~oasis_modules.OASISDC` for inference by CUDA-graph replay, compiled, or eagerly.

    The runner switches the model to ``eval()`` and ``sync_free=True`` (both stay so; the sync-free path's fixed
    solver iteration count is the model's ``prior.max_iter``, default
    :data:`~oasis_modules.poisson.DEFAULT_SYNC_FREE_ITER`) and runs under ``torch.no_grad()``. In ``"cuda-graph"``
    mode the first call at a new input signature (shapes, dtypes, device) warms the model up on a side stream and
    captures one graph; every later call copies the inputs into the graph's static buffers, replays it and returns
    copies of the outputs (``copy_outputs=False`` returns the static buffers themselves, overwritten by the next
    call). The weights are read at replay time, so changing them in place is seen; replacing a parameter tensor or
    changing the configuration needs :meth:`reset`.

    Args:
        model: the model to run.
        mode: one of :data:`RUNNER_MODES`.
        check_inputs: run the value checks on the host before each frame (see the module docstring).
        copy_outputs: return copies of the graph's output buffers (``"cuda-graph"`` only).
        max_graphs: input signatures whose graphs are kept (least recently used dropped first).
        warmup: eager runs on a side stream before a capture.
        compile_options: keyword arguments of ``torch.compile`` for ``mode="compile"`` (default
            ``fullgraph=True, dynamic=False``).

    Raises:
        ValueError: for an unknown ``mode``, or ``"cuda-graph"`` on a non-CUDA input.

    Examples:
        >>> model = OASISDC(d_max=10.0)
        >>> runner = FrameRunner(model)  # "auto": eager on the CPU, a CUDA graph on a GPU
        >>> depth = 2.0 + torch.rand(1, 1, 24, 32)
        >>> sparse = torch.zeros_like(depth)
        >>> sparse[..., ::4, ::4] = depth[..., ::4, ::4]
        >>> out = runner(torch.rand(1, 3, 24, 32), sparse, 1.0 / depth)
        >>> out.depth.shape, runner.mode_for(depth.device)
        (torch.Size([1, 1, 24, 32]), 'eager')

    """

    def __init__(
        self,
        model: OASISDC,
        mode: str = "auto",
        *,
        check_inputs: bool = True,
        copy_outputs: bool = True,
        max_graphs: int = 4,
        warmup: int = 3,
        compile_options: dict | None = None,
    ) -> None:
        if not isinstance(model, OASISDC):
            raise TypeError(f"model must be an OASISDC, got {type(model).__name__}.")
        if mode not in RUNNER_MODES:
            raise ValueError(f"mode must be one of {RUNNER_MODES}, got {mode!r}.")
        self.model = model.eval()
        self.model.sync_free = True
        self.mode = mode
        self.check_inputs = bool(check_inputs)
        self.copy_outputs = bool(copy_outputs)
        self.max_graphs = chk.int_at_least(max_graphs, "max_graphs", 1)
        self.warmup = chk.int_at_least(warmup, "warmup", 1)
        self.compile_options = {"fullgraph": True, "dynamic": False, **(compile_options or {})}
        self._graphs: OrderedDict[tuple, tuple] = OrderedDict()
        self._compiled = None

    def mode_for(self, device: torch.device) -> str:
        """The mode a call on ``device`` runs in (``"auto"`` resolved)."""
        if self.mode == "auto":
            return "cuda-graph" if torch.device(device).type == "cuda" else "eager"
        return self.mode

    def reset(self) -> None:
        """Drop the captured graphs and the compiled model (after replacing weights or changing the model)."""
        self._graphs.clear()
        self._compiled = None

    def __call__(self, image: torch.Tensor, sparse: torch.Tensor, relative: torch.Tensor) -> OASISDCOutput:
        """Complete ``sparse``; the same outputs as ``model(image, sparse, relative)`` in its sync-free path."""
        chk.tensor_4d(image, "image", self.model.head.in_image_channels)
        mode = self.mode_for(image.device)
        if mode == "eager":  # the model's forward checks its inputs (and reads their values) itself
            with torch.no_grad():
                return self.model(image, sparse, relative)
        self.model.check_inputs(image, sparse, relative, values=self.check_inputs)
        with torch.no_grad():
            if mode == "compile":
                if self._compiled is None:
                    self._compiled = torch.compile(self.model, **self.compile_options)
                return self._compiled(image, sparse, relative)
            return self._replay(image, sparse, relative)

    # ------------------------------------------------------------------------------------------ CUDA graphs
    def _replay(self, image: torch.Tensor, sparse: torch.Tensor, relative: torch.Tensor) -> OASISDCOutput:
        if image.device.type != "cuda":
            raise ValueError(f"mode='cuda-graph' needs CUDA inputs, got inputs on {image.device}.")
        key = tuple((tuple(t.shape), t.dtype, t.device) for t in (image, sparse, relative))
        entry = self._graphs.get(key)
        if entry is None:
            entry = self._capture(image, sparse, relative)
            self._graphs[key] = entry
            while len(self._graphs) > self.max_graphs:
                self._graphs.popitem(last=False)
        self._graphs.move_to_end(key)
        graph, static_in, static_out = entry
        for buffer, value in zip(static_in, (image, sparse, relative), strict=True):
            buffer.copy_(value)
        graph.replay()
        if not self.copy_outputs:
            return static_out
        return OASISDCOutput(**{f: getattr(static_out, f).clone() for f in static_out.__dataclass_fields__})

    def _capture(self, image: torch.Tensor, sparse: torch.Tensor, relative: torch.Tensor) -> tuple:
        static_in = tuple(t.detach().clone() for t in (image, sparse, relative))
        side = torch.cuda.Stream(device=image.device)
        side.wait_stream(torch.cuda.current_stream(image.device))
        with torch.cuda.stream(side):  # lazy initialisation (cuBLAS / cuDNN handles, autotuning) before capture
            for _ in range(self.warmup):
                self.model(*static_in)
        torch.cuda.current_stream(image.device).wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            static_out = self.model(*static_in)
        return graph, static_in, static_out

    def __repr__(self) -> str:
        return (
            f"{self.__class__.__name__}(mode={self.mode!r}, check_inputs={self.check_inputs}, "
            f"copy_outputs={self.copy_outputs}, max_graphs={self.max_graphs}, graphs={len(self._graphs)})"
        )
