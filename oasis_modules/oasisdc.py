r"""``OASISDC``: the full depth completion model, the Poisson prior followed by the residual head and the refiner."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from torch import nn

from oasis_modules import _align, _policy
from oasis_modules import _checks as chk
from oasis_modules._anchor_rule import MIN_DEPTH, valid_anchors
from oasis_modules._image_cue import IMAGE_CHANNELS
from oasis_modules._poisson_solve import check_solver_options, solve_prior
from oasis_modules.anchors import TrustedAnchors
from oasis_modules.prior import PoissonPrior
from oasis_modules.refiner import HyperbolicAffinityRefiner
from oasis_modules.residual_head import ResidualHead

__all__ = ["OASISDC", "OASISDCOutput"]


@dataclass
class OASISDCOutput:
    """The outputs of :class:`OASISDC`, every map ``(B, ., H, W)`` in metres unless said otherwise.

    Attributes:
        depth: ``(B, 1, H, W)`` the final, refined depth, in ``[0, d_max]``.
        init: ``(B, 1, H, W)`` the initial depth ``D0 = clamp(P + R, 0, d_max)`` the refiner starts from.
        prior: ``(B, 1, H, W)`` the Poisson prior ``P``.
        residual: ``(B, 1, H, W)`` the head's residual ``R`` before the clamp (zeros with ``use_residual=False``).
        alpha: ``(B, 1, H, W)`` the refiner's anchoring weight (dimensionless, in ``(0, 1)``).
        gates: ``(B, K, H, W)`` the refiner's kernel gates (dimensionless, sum 1 over ``K``).
        guide: ``(B, 1, H, W)`` the monocular map the prior followed and the head saw (``E``): the aligned map with
            ``use_scale=True``, the input ``relative`` itself with ``use_scale=False``.

    """

    depth: torch.Tensor
    init: torch.Tensor
    prior: torch.Tensor
    residual: torch.Tensor
    alpha: torch.Tensor
    gates: torch.Tensor
    guide: torch.Tensor


def _register_pytree() -> None:
    # lets torch.compile / torch.export return the dataclass
    with contextlib.suppress(ValueError, AttributeError):  # already registered, or an old torch
        torch.export.register_dataclass(OASISDCOutput, serialized_type_name="oasis_modules.OASISDCOutput")


_register_pytree()


_AMP_DTYPES = (None, torch.bfloat16, torch.float16)


def _module_d_max(module: nn.Module) -> float | None:
    value = getattr(module, "d_max", None)
    return None if value is None else float(value)


class OASISDC(nn.Module):
    r"""OASIS-DC: dense metric depth from an image, sparse depth and a frozen monocular model's relative map.

    ``forward(image, sparse, relative)`` runs

    1. the training-free **prior** (:class:`~oasis_modules.PoissonPrior`, no parameters): the relative map is
       aligned to the sparse depth (scale and shift) into ``E``, then the Poisson equation guided by ``E`` with the
       sparse depth as hard constraints gives ``P``;
    2. the **residual head** (:class:`~oasis_modules.residual_head.ResidualHead`): ``D0 = clamp(P + R, 0, d_max)``
       and the guidance features ``F``, from the image, ``P``, ``E`` and the LiDAR mask;
    3. the **refiner** (:class:`~oasis_modules.refiner.HyperbolicAffinityRefiner`): ``T`` centre-tethered
       propagation steps from ``D0`` with hyperbolic affinities on ``F``, anchored to the sparse depth.

    The two ablation switches of the paper:

    * ``use_residual=False``: no residual, ``D0 = clamp(P, 0, d_max)``. The head still computes the features ``F``
      that guide the refiner (its residual layer is unused and receives no gradient; with the default
      ``guidance="encoder"`` of the head only its encoder's first level runs, the rest receives no gradient either).
    * ``use_scale=False``: no sparse scale-and-shift alignment. The guide ``E`` is the input ``relative`` **as it
      is**, clamped to ``[MIN_DEPTH, d_max]``: the prior follows its gradients in the units it has, and only the
      Poisson constraints tie it to the sparse depth. Pass a map that is already depth-like (a metric monocular
      model, or a relative depth); an affine-invariant disparity used this way is the ablation's weak baseline.

    Freezing the monocular model is not this module's concern: it takes the relative map as an input. The prior's
    solve is differentiable (gradients reach ``relative`` if it requires them), but iterative with data-dependent
    stopping, so the whole model does not export with ``torch.export`` / ONNX; :meth:`refine_prior`, the learnable
    part given a precomputed prior, does.

    Args:
        prior: the :class:`~oasis_modules.PoissonPrior`; default ``PoissonPrior(space="disparity", d_max=d_max)``.
        head: the :class:`~oasis_modules.residual_head.ResidualHead`; default ``ResidualHead(3, d_max=d_max)``.
        refiner: the :class:`~oasis_modules.refiner.HyperbolicAffinityRefiner`; default
            ``HyperbolicAffinityRefiner(head.out_channels, (3, 5, 7), iterations=6, embed_dim=8, d_max=d_max)``.
        use_residual: add the head's residual to the prior.
        use_scale: align the relative map to the sparse depth before the Poisson solve.
        d_max: largest depth in metres (80 for KITTI, 10 for NYUv2). ``None``: the given head's or refiner's, else
            80. Every given module must agree with it.
        sync_free: run the prior without host reads (:class:`~oasis_modules.PoissonPrior` ``sync_free``), so that
            the whole forward and backward read nothing on the host: ``torch.compile(model, fullgraph=True)`` and
            CUDA-graph capture (:class:`~oasis_modules.runner.FrameRunner`) need it. ``None`` keeps the prior's
            setting (``False`` for the default prior); ``True`` / ``False`` set it, also on a given ``prior``. The
            attribute :attr:`sync_free` reads and sets it later. The head and the refiner read nothing on the host in
            either mode.
        amp_dtype: ``torch.bfloat16`` or ``torch.float16``: run the head and the refiner under autocast to that
            dtype (their convolutions; the refiner's distances and propagation stay float32), ``None`` (default):
            float32. The prior always runs in float32 (autocast is switched off around it, also when the caller
            turns it on): the solve needs the precision. The outputs are float32 either way. The accuracy cost and
            the speed are measured in ``docs/results/performance.md`` (``benchmarks/bench_amp.py``).
        anchor_filter: an optional :class:`~oasis_modules.TrustedAnchors` (our addition; the paper keeps every
            point): :meth:`filter_anchors` zeroes the points it does not trust (LiDAR returns seen through a
            foreground edge) at the start of ``forward``, so the prior's constraints, the alignment, the head's LiDAR
            mask and the refiner's learned ``alpha`` (which blends the sparse depth back in) all see the same
            filtered map; the filter gets ``forward``'s image (its image cue, with the filter's ``use_image``, which
            needs a head of 1 or 3 image channels: a ``ValueError`` otherwise). ``None`` (default): every valid point
            is used. ``docs/results/anchors.md`` has the measurements.

    Shape:
        - image: :math:`(B, 3, H, W)` in ``[0, 1]``
        - sparse: :math:`(B, 1, H, W)` metres, 0 = missing; at least 2 points per sample with ``use_scale=True``
        - relative: :math:`(B, 1, H, W)`, the monocular map (affine-invariant disparity for the default prior)
        - output: an :class:`OASISDCOutput`

    Examples:
        >>> model = OASISDC(d_max=10.0)
        >>> depth = 2.0 + torch.rand(1, 1, 24, 32)
        >>> sparse = torch.zeros_like(depth)
        >>> sparse[..., ::4, ::4] = depth[..., ::4, ::4]
        >>> out = model(torch.rand(1, 3, 24, 32), sparse, 1.0 / depth)
        >>> out.depth.shape, out.gates.shape, torch.equal(out.init, out.prior)  # untrained head: D0 = P
        (torch.Size([1, 1, 24, 32]), torch.Size([1, 3, 24, 32]), True)
        >>> sum(p.numel() for p in model.parameters())
        197249

    """

    def __init__(
        self,
        prior: PoissonPrior | None = None,
        head: ResidualHead | None = None,
        refiner: HyperbolicAffinityRefiner | None = None,
        use_residual: bool = True,
        use_scale: bool = True,
        d_max: float | None = None,
        sync_free: bool | None = None,
        amp_dtype: torch.dtype | None = None,
        anchor_filter: TrustedAnchors | None = None,
    ) -> None:
        super().__init__()
        for name, module, kind in (
            ("prior", prior, PoissonPrior),
            ("head", head, ResidualHead),
            ("refiner", refiner, HyperbolicAffinityRefiner),
            ("anchor_filter", anchor_filter, TrustedAnchors),
        ):
            if module is not None and not isinstance(module, kind):
                raise TypeError(f"{name} must be a {kind.__name__} or None, got {type(module).__name__}.")
        if d_max is None:
            given = [_module_d_max(m) for m in (head, refiner) if m is not None]
            d_max = given[0] if given else 80.0
        self.d_max = chk.number_above(d_max, "d_max", MIN_DEPTH, allow_none=False)
        self.use_residual = bool(use_residual)
        self.use_scale = bool(use_scale)
        if amp_dtype not in _AMP_DTYPES:
            raise ValueError(f"amp_dtype must be one of {_AMP_DTYPES}, got {amp_dtype!r}.")
        self.amp_dtype = amp_dtype
        if prior is None:
            prior = PoissonPrior(space="disparity", d_max=self.d_max)
        if head is None:
            head = ResidualHead(3, d_max=self.d_max)
        if refiner is None:
            refiner = HyperbolicAffinityRefiner(head.out_channels, d_max=self.d_max)
        for name, module in (("prior", prior), ("head", head), ("refiner", refiner)):
            module_d_max = _module_d_max(module)
            if module_d_max is not None and module_d_max != self.d_max:
                raise ValueError(
                    f"{name}.d_max ({module_d_max}) must equal the model's d_max ({self.d_max}): the modules clamp "
                    "and normalise with it."
                )
        if refiner.feature_channels != head.out_channels:
            raise ValueError(
                f"refiner.feature_channels ({refiner.feature_channels}) must equal the head's feature channels "
                f"(head.out_channels = {head.out_channels})."
            )
        if anchor_filter is not None and anchor_filter.use_image and head.in_image_channels not in IMAGE_CHANNELS:
            raise ValueError(
                f"anchor_filter's image cue reads an RGB or grey image, but the head takes "
                f"{head.in_image_channels} image channels: give TrustedAnchors(use_image=False)."
            )
        self.prior = prior
        self.head = head
        self.refiner = refiner
        self.anchor_filter = anchor_filter
        if sync_free is not None:
            self.sync_free = sync_free

    @property
    def sync_free(self) -> bool:
        """Whether the prior runs without host reads (the head and the refiner never read on the host)."""
        return self.prior.sync_free

    @sync_free.setter
    def sync_free(self, value: bool) -> None:
        self.prior.sync_free = bool(value)

    def filter_anchors(self, sparse: torch.Tensor, image: torch.Tensor | None = None) -> torch.Tensor:
        """``sparse`` as the model uses it: 0 where a value is not an anchor or is not trusted.

        Not an anchor: not finite, or not in ``(MIN_DEPTH, d_max]`` (:func:`~oasis_modules.anchor_mask`); not
        trusted: the ``anchor_filter`` drops it (with its image cue when ``image`` is given and the filter's
        ``use_image`` is on).

        ``forward`` applies the same selection; callers of :meth:`compute_prior` and :meth:`refine_prior` (a
        training loop with a cached prior) call it first, once per frame. No gradient flows through the selection,
        only through the kept values.
        """
        keep = valid_anchors(sparse, None, self.d_max)  # the package's rule: finite, in (MIN_DEPTH, d_max]
        if self.anchor_filter is not None:
            keep = keep & self.anchor_filter(sparse, image=image)  # its checks: a public method checks its inputs
        return self._zero_off(sparse, keep)

    def _anchors(self, sparse: torch.Tensor, image: torch.Tensor | None) -> torch.Tensor:
        """The anchor rule (finite, in ``(MIN_DEPTH, d_max]``) and the ``anchor_filter``: the anchors the model uses."""
        anchors = valid_anchors(sparse, None, self.d_max)
        if self.anchor_filter is not None:
            anchors = self.anchor_filter.forward_unchecked(sparse, anchors, image)
        return anchors

    @staticmethod
    def _zero_off(sparse: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        return torch.where(anchors, sparse, torch.zeros_like(sparse))

    def _prior_anchors(self, sparse: torch.Tensor, anchors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The anchors the prior uses and the mask that words its errors: narrowed by the prior's own filter, if any."""
        if not self.use_scale or self.prior.anchor_filter is None:
            return anchors, None
        trusted = self.prior.anchor_filter.forward_unchecked(sparse, anchors)
        return trusted, trusted

    def check_inputs(
        self, image: torch.Tensor, sparse: torch.Tensor, relative: torch.Tensor, values: bool = True
    ) -> None:
        """The checks of ``forward``, for a caller that runs it where no value may be read (a CUDA graph).

        The shapes, types and devices of the three inputs; with ``values``, in one host read, a finite ``image`` and
        ``relative``, an ``image`` in ``[0, 1]`` and (``sync_free`` with ``use_scale``) at least 2 anchors per sample
        (the anchors ``forward`` uses: ``d_max`` and the ``anchor_filter`` applied) over which ``relative`` is not
        constant. :class:`~oasis_modules.runner.FrameRunner` calls it before every replay.

        Raises:
            TypeError: if an input is not a floating tensor.
            ValueError: on a wrong shape, a non-finite input, an image outside ``[0, 1]``, or a sample that cannot
                be aligned.

        """
        self._check_shapes(image, sparse, relative)
        if values:
            anchors = self._anchors(sparse, image)
            self._check_values(image, self._zero_off(sparse, anchors), relative, anchors)

    def _check_shapes(self, image: torch.Tensor, sparse: torch.Tensor, relative: torch.Tensor) -> None:
        """Types, shapes and devices of ``forward``'s inputs, each once (no host read)."""
        chk.tensor_4d(image, "image", self.head.in_image_channels)
        chk.tensor_4d(sparse, "sparse", 1)
        chk.check_depth_map(relative, "relative")  # the solve needs 3x3 pixels
        chk.same_grid(image, sparse, "image", "sparse")
        chk.same_grid(image, relative, "image", "relative")

    def _check_values(
        self, image: torch.Tensor | None, sparse: torch.Tensor, relative: torch.Tensor, anchors: torch.Tensor
    ) -> None:
        """The value checks of the inputs, in one host read; ``sparse`` is zero off its ``anchors``.

        A finite ``image`` (when given, also in ``[0, 1]``) and ``relative``; in the ``sync_free`` mode with
        ``use_scale`` also what the alignment's default path would refuse (fewer than 2 anchors, a constant
        ``relative`` over them), which that path reads on the host anyway and raises itself.
        """
        tensors = {"relative": relative} if image is None else {"image": image, "relative": relative}
        unit_range = None if image is None else "image"
        counts = chk.value_counts(tensors, unit_range)
        aligned = self.use_scale and self.sync_free
        if aligned:
            prior_anchors, mask = self._prior_anchors(sparse, anchors)
            n, constant, centre = _align.anchor_flags(relative, prior_anchors)
            counts = torch.cat([torch.stack(counts), n, constant])
        else:
            counts = torch.stack(counts)
        counts = counts.tolist()  # the one host read
        chk.raise_for_value_counts(tensors, counts, unit_range)
        if aligned:
            _align.raise_for_anchor_flags(counts[len(counts) - 2 * n.numel() :], centre, sparse, mask, self.prior.d_max)

    def compute_prior(self, sparse: torch.Tensor, relative: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The prior ``P`` and the guide ``E`` it followed (aligned with ``use_scale``, else ``relative`` clamped).

        Always in float32 at least: autocast is switched off around it. ``relative`` is checked as in ``forward``
        (shape, at least 3x3 pixels, finite: one host read, skipped in the ``sync_free`` mode while ``torch.compile``
        traces or a CUDA graph is captured); errors name ``relative`` and ``sparse``, never the internal guide.

        Raises:
            TypeError: if an input is not a floating tensor.
            ValueError: on a wrong shape, a map under 3x3 pixels, a non-finite ``relative``, or what the prior
                refuses (a sample with fewer than 2 anchors with ``use_scale``).

        """
        self._check_maps(sparse, relative)
        anchors = valid_anchors(sparse, None, self.d_max)
        if self._host_reads_allowed(relative.device):
            self._check_values(None, sparse, relative, anchors)
        return self._prior_of(sparse, relative, anchors)

    def _check_maps(self, sparse: torch.Tensor, relative: torch.Tensor) -> None:
        """The shape checks of ``sparse`` and ``relative``, naming them (no host read)."""
        chk.check_depth_map(relative, "relative")  # the solve needs 3x3 pixels
        chk.tensor_4d(sparse, "sparse", 1)
        chk.same_grid(relative, sparse, "relative", "sparse")

    def _host_reads_allowed(self, device: torch.device) -> bool:
        """Whether the value checks of ``forward`` and :meth:`compute_prior` run.

        Never while compiling or capturing in the ``sync_free`` mode; always in the default mode, whose solve reads
        on the host anyway.
        """
        return not self.sync_free or _policy.host_reads_allowed(device)

    def _prior_of(
        self, sparse: torch.Tensor, relative: torch.Tensor, anchors: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(P, E)`` from checked inputs; ``sparse`` is zero off ``anchors``. Autocast is off: the solve is float32."""
        with _policy.no_autocast(relative.device):
            if self.use_scale:
                prior_anchors, mask = self._prior_anchors(sparse, anchors)
                return self.prior.forward_unchecked(relative, sparse, prior_anchors, mask)
            guide = relative.clamp(MIN_DEPTH, self.d_max)
            prior, _ = solve_prior(
                guide,
                sparse,
                anchors,
                tol=self.prior.tol,
                iters=check_solver_options(self.prior.tol, self.prior.max_iter, self.prior.sync_free),
                sync_free=self.prior.sync_free,
                d_max=self.d_max,  # the prior within [0, d_max]
            )
            return prior, guide

    def refine_prior(
        self, image: torch.Tensor, sparse: torch.Tensor, prior: torch.Tensor, guide: torch.Tensor
    ) -> OASISDCOutput:
        """The learnable stages (head and refiner) from a precomputed prior ``P`` and guide ``E``.

        The inputs are checked as ``forward`` checks its own: shapes, and (one host read, skipped while
        ``torch.compile`` traces or a CUDA graph is captured) a finite ``image``, ``prior`` and ``guide`` and an
        ``image`` in ``[0, 1]``.

        Raises:
            TypeError: if an input is not a floating tensor.
            ValueError: on a wrong shape, a non-finite input, or an image outside ``[0, 1]`` (a 0-255 image, say).

        """
        chk.tensor_4d(image, "image", self.head.in_image_channels)
        for name, x in (("sparse", sparse), ("prior", prior), ("guide", guide)):
            chk.tensor_4d(x, name, 1)
            chk.same_grid(image, x, "image", name)
        if _policy.host_reads_allowed(image.device):  # one host read, never when compiled or captured
            chk.check_finite_all({"image": image, "prior": prior, "guide": guide}, unit_range="image")
        anchors = valid_anchors(sparse, None, self.d_max)
        return self._refine(image, self._zero_off(sparse, anchors), prior, guide, anchors)

    def _refine(
        self, image: torch.Tensor, sparse: torch.Tensor, prior: torch.Tensor, guide: torch.Tensor, anchors: torch.Tensor
    ) -> OASISDCOutput:
        """The head and the refiner on checked inputs (under autocast with ``amp_dtype``); ``sparse`` is zero off
        ``anchors``, which are the LiDAR mask of the head and the pixels the refiner blends back in.
        """  # noqa: D205
        if self.amp_dtype is None:
            return self._refine_unchecked(image, sparse, prior, guide, anchors)
        with torch.autocast(image.device.type, dtype=self.amp_dtype):
            return self._refine_unchecked(image, sparse, prior, guide, anchors)

    def _refine_unchecked(
        self, image: torch.Tensor, sparse: torch.Tensor, prior: torch.Tensor, guide: torch.Tensor, anchors: torch.Tensor
    ) -> OASISDCOutput:
        if self.use_residual:
            init, feats, residual = self.head.forward_unchecked(image, prior, guide, anchors, return_residual=True)
        else:
            feats = self.head.encode_unchecked(image, prior, guide, anchors)
            init = prior.to(torch.promote_types(prior.dtype, torch.float32)).clamp(0.0, self.d_max)
            residual = torch.zeros_like(init)
        depth, extras = self.refiner.forward_unchecked(feats, init, sparse, anchors, return_extras=True)
        return OASISDCOutput(
            depth=depth,
            init=init,
            prior=prior,
            residual=residual,
            alpha=extras.alpha,
            gates=extras.gates,
            guide=guide,
        )

    def forward(self, image: torch.Tensor, sparse: torch.Tensor, relative: torch.Tensor) -> OASISDCOutput:
        """Complete ``sparse`` into dense depth; see the class docstring.

        Each input is checked once, here: shapes (``relative`` at least 3x3 pixels), and in one host read (skipped in
        the ``sync_free`` mode while ``torch.compile`` traces or a CUDA graph is captured) a finite ``image`` and
        ``relative`` and an ``image`` in ``[0, 1]`` (up to 1e-3): a 0-255 image is refused, not completed. The anchor
        rule and the ``anchor_filter`` run once; the prior, the head and the refiner then run unchecked.
        """
        self._check_shapes(image, sparse, relative)
        anchors = self._anchors(sparse, image)
        sparse = self._zero_off(sparse, anchors)
        if self._host_reads_allowed(image.device):  # one host read, never when captured
            self._check_values(image, sparse, relative, anchors)
        prior, guide = self._prior_of(sparse, relative, anchors)
        return self._refine(image, sparse, prior, guide, anchors)

    def extra_repr(self) -> str:
        return (
            f"use_residual={self.use_residual}, use_scale={self.use_scale}, d_max={self.d_max}, "
            f"sync_free={self.sync_free}"
            + (f", amp_dtype={self.amp_dtype}" if self.amp_dtype is not None else "")
            + (f", anchor_filter={self.anchor_filter!r}" if self.anchor_filter is not None else "")
        )
