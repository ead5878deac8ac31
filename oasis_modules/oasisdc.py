r"""``OASISDC``: the full depth completion model, the Poisson prior followed by the residual head and the refiner."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from torch import nn

from oasis_modules import _checks as chk
from oasis_modules import poisson as _poisson
from oasis_modules._image_cue import IMAGE_CHANNELS
from oasis_modules.alignment import MIN_DEPTH
from oasis_modules.anchors import TrustedAnchors
from oasis_modules.hyperbolic import _no_autocast
from oasis_modules.poisson import poisson_prior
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
            the speed are measured in ``docs/performance.md`` (``benchmarks/bench_amp.py``).
        anchor_filter: an optional :class:`~oasis_modules.TrustedAnchors` (our addition; the paper keeps every
            point): :meth:`filter_anchors` zeroes the points it does not trust (LiDAR returns seen through a
            foreground edge) at the start of ``forward``, so the prior's constraints, the alignment, the head's LiDAR
            mask and the refiner's learned ``alpha`` (which blends the sparse depth back in) all see the same
            filtered map; the filter gets ``forward``'s image (its image cue, with the filter's ``use_image``, which
            needs a head of 1 or 3 image channels: a ``ValueError`` otherwise). ``None`` (default): every valid point
            is used. ``docs/anchors.md`` has the measurements.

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
        head.check_values = False  # forward checks the inputs once, here
        self.head = head
        refiner.check_values = False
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

        ``forward`` calls it; callers of :meth:`compute_prior` and :meth:`refine_prior` (a training loop with a
        cached prior) call it first, once per frame. No gradient flows through the selection, only through the kept
        values.
        """
        keep = _poisson._anchors(sparse, None, self.d_max)  # the package's rule: finite, in (MIN_DEPTH, d_max]
        if self.anchor_filter is not None:
            keep = keep & self.anchor_filter(sparse, image=image)
        return torch.where(keep, sparse, torch.zeros_like(sparse))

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
        if not self.use_scale and self._host_reads_allowed(relative.device):
            chk.check_finite(relative, "relative")  # (with use_scale the alignment checks it, naming it)
        return self._prior_of(sparse, relative)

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
        return not self.sync_free or _poisson._host_reads_allowed(device)

    def _prior_of(self, sparse: torch.Tensor, relative: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with _no_autocast(relative.device):
            return self._compute_prior(sparse, relative)

    def _compute_prior(self, sparse: torch.Tensor, relative: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.use_scale:
            prior, guide = self.prior(relative, sparse, return_aligned=True)
            return prior, guide
        guide = relative.clamp(MIN_DEPTH, self.d_max)
        prior = poisson_prior(
            guide,
            sparse,
            tol=self.prior.tol,
            max_iter=self.prior.max_iter,
            sync_free=self.prior.sync_free,
            d_max=self.d_max,  # the anchor rule of filter_anchors, and the prior within [0, d_max]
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
        if _poisson._host_reads_allowed(image.device):  # one host read, never when compiled or captured
            chk.check_finite_all({"image": image, "prior": prior, "guide": guide}, unit_range="image")
        return self._refine_checked(image, sparse, prior, guide)

    def _refine_checked(
        self, image: torch.Tensor, sparse: torch.Tensor, prior: torch.Tensor, guide: torch.Tensor
    ) -> OASISDCOutput:
        if self.amp_dtype is None:
            return self._refine_prior(image, sparse, prior, guide)
        with torch.autocast(image.device.type, dtype=self.amp_dtype):
            return self._refine_prior(image, sparse, prior, guide)

    def _refine_prior(
        self, image: torch.Tensor, sparse: torch.Tensor, prior: torch.Tensor, guide: torch.Tensor
    ) -> OASISDCOutput:
        mask = _poisson._anchors(sparse, None, self.d_max)
        sparse = torch.where(mask, sparse, torch.zeros_like(sparse))  # the refiner blends only anchors back
        if self.use_residual:
            init, feats, residual = self.head(image, prior, guide, mask, return_residual=True)
        else:
            feats = self.head.encode(image, prior, guide, mask)
            init = prior.to(torch.promote_types(prior.dtype, torch.float32)).clamp(0.0, self.d_max)
            residual = torch.zeros_like(init)
        depth, extras = self.refiner(feats, init, sparse, return_extras=True)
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

        The inputs are checked once: shapes (``relative`` at least 3x3 pixels), and in one host read (skipped in
        the ``sync_free`` mode while ``torch.compile`` traces or a CUDA graph is captured) a finite ``image`` and
        ``relative`` and an ``image`` in ``[0, 1]`` (up to 1e-3): a 0-255 image is refused, not completed.
        """
        chk.tensor_4d(image, "image", self.head.in_image_channels)
        chk.tensor_4d(sparse, "sparse", 1)
        chk.tensor_4d(relative, "relative", 1)
        chk.same_grid(image, sparse, "image", "sparse")
        chk.same_grid(image, relative, "image", "relative")
        self._check_maps(sparse, relative)
        if self._host_reads_allowed(image.device):  # one host read, never when captured
            chk.check_finite_all({"image": image, "relative": relative}, unit_range="image")
        sparse = self.filter_anchors(sparse, image)
        prior, guide = self._prior_of(sparse, relative)
        return self._refine_checked(image, sparse, prior, guide)

    def extra_repr(self) -> str:
        return (
            f"use_residual={self.use_residual}, use_scale={self.use_scale}, d_max={self.d_max}, "
            f"sync_free={self.sync_free}"
            + (f", amp_dtype={self.amp_dtype}" if self.amp_dtype is not None else "")
            + (f", anchor_filter={self.anchor_filter!r}" if self.anchor_filter is not None else "")
        )
