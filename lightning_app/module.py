"""``OASISLitModule``: few-shot training, evaluation and prediction of :class:`~oasis_modules.OASISDC` in Lightning."""

from __future__ import annotations

import math
import warnings
from collections import OrderedDict
from typing import Any, Literal

import lightning.pytorch as pl
import torch
from torch import nn

from oasis_modules.alignment import MIN_DEPTH
from oasis_modules.losses import DepthCompletionLoss
from oasis_modules.metrics import KITTIMetrics, PooledMAE, PooledRMSE
from oasis_modules.oasisdc import OASISDC, OASISDCOutput

__all__ = ["OASISLitModule", "build_model", "check_checkpoint", "load_checkpoint", "model_spec_of"]

_SCHEDULES = ("onecycle", "cosine", "constant")
_BAD_FRAMES = ("skip", "stop")
MAX_SKIPPED_IN_A_ROW = 10
"""With ``bad_frames="skip"``, a run stops after this many training steps in a row were skipped: the data or the
settings are broken, not one frame."""


def _relative(batch: dict) -> torch.Tensor:
    """The batch's relative maps; ``ValueError`` naming the frames when the dataset gave none (a KeyError before)."""
    if batch.get("relative") is None:
        raise ValueError(
            f"frame(s) {_frame_names(batch)} have no relative map: OASIS-DC reads one per frame, and the dataset was "
            "built without any; pass relative= (a folder of maps from `oasis-dc precompute-mde`; --data.relative)."
        )
    return batch["relative"]


def _frame_names(batch: dict) -> list:
    """The keys of a batch's frames (their file stems), or their indices when the batch has none."""
    keys = batch.get("key")
    return list(keys) if isinstance(keys, (list, tuple)) else list(range(int(batch["image"].shape[0])))


MODEL_SPEC_VERSION = 3
"""Architecture version saved with checkpoints; 2: E at the encoder input, group normalisation, bounded residual;
3: the head's ``guidance`` (the refiner's features ``F``) saved, default the encoder's (a version-2 checkpoint was
trained with the decoder's, and is built so: the weights are the same)."""


def model_spec_of(model: OASISDC) -> dict:
    """The architecture of ``model`` as plain data (initial values of learned quantities are not needed)."""
    head, refiner, prior = model.head, model.refiner, model.prior
    return {
        "version": MODEL_SPEC_VERSION,
        "d_max": model.d_max,
        "use_residual": model.use_residual,
        "use_scale": model.use_scale,
        "prior": {"space": prior.space, "robust": prior.robust, "tol": prior.tol, "max_iter": prior.max_iter},
        "head": {
            "in_image_channels": head.in_image_channels,
            "features": list(head.features),
            "residual_gain": head.residual_gain,
            "guidance": head.guidance,
        },
        "refiner": {
            "kernel_sizes": list(refiner.kernel_sizes),
            "iterations": refiner.iterations,
            "embed_dim": refiner.embed_dim,
        },
        "anchor_filter": _filter_spec(model.anchor_filter),
    }


def _filter_spec(f) -> dict | None:
    if f is None:
        return None
    offset = None if f.lidar_offset is None else list(f.lidar_offset)
    k = None if f.intrinsics is None else f.intrinsics.tolist()
    return {"window": list(f.window), "min_parallax": f.min_parallax, "min_votes": f.min_votes, "lidar_offset": offset,
            "intrinsics": k, "use_image": f.use_image}  # fmt: skip


def build_model(spec: dict) -> OASISDC:
    """An :class:`OASISDC` of the architecture ``spec`` (see :func:`model_spec_of`).

    A version-2 spec (saved before the head's ``guidance`` was saved) builds the head it was trained with,
    ``guidance="decoder"``: the weights are the same, only the refiner's features differ.

    Raises:
        ValueError: for a spec of an older, incompatible architecture (a checkpoint saved before the monocular map
            entered the head's encoder and the residual was bounded, issue 10).

    """
    from oasis_modules import HyperbolicAffinityRefiner, PoissonPrior, ResidualHead

    version = spec.get("version", 1)
    if version == 2:  # the same weights; the refiner read the decoder's features then
        spec = {**spec, "version": MODEL_SPEC_VERSION, "head": {**spec["head"], "guidance": "decoder"}}
        version = MODEL_SPEC_VERSION
    if version != MODEL_SPEC_VERSION:
        raise ValueError(
            f"this checkpoint holds an OASIS-DC of architecture version {version}, but this oasis-dc builds version "
            f"{MODEL_SPEC_VERSION} (since issue 10 the head's encoder also reads the monocular map, its convolutions "
            "are group-normalised and its residual is tanh-bounded): its weights do not fit; fine-tune again with "
            "this version."
        )

    d_max = float(spec["d_max"])
    head = ResidualHead(d_max=d_max, **{**spec["head"], "features": tuple(spec["head"]["features"])})
    refiner = HyperbolicAffinityRefiner(
        head.out_channels, d_max=d_max, **{**spec["refiner"], "kernel_sizes": tuple(spec["refiner"]["kernel_sizes"])}
    )
    prior = PoissonPrior(d_max=d_max, **spec["prior"])
    filt = spec.get("anchor_filter")  # absent in checkpoints saved before issue 12: no filter
    if filt is not None:
        from oasis_modules import TrustedAnchors

        k = filt.get("intrinsics")
        filt = TrustedAnchors(
            filt["window"],  # an int (older specs) or a [rows, columns] list
            filt["min_parallax"],
            filt["lidar_offset"],
            None if k is None else torch.tensor(k),
            min_votes=filt.get("min_votes", 1),  # checkpoints saved before min_votes existed ran the one-vote rule
            use_image=filt.get("use_image", False),  # and those saved before the image cue, the sparse map alone
        )
    return OASISDC(prior, head, refiner, spec["use_residual"], spec["use_scale"], d_max=d_max, anchor_filter=filt)


def _warmup_cosine(step: int, warmup: int, total: int) -> float:
    """Learning-rate factor: linear warm-up over ``warmup`` steps, then cosine decay to 1 % at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(max(step - warmup, 0) / max(total - warmup, 1), 1.0)
    return 0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * progress))


class _PriorCache:
    """A bounded LRU cache of ``(prior, guide)`` per sample key.

    The prior has no parameters and, for a fixed frame, never changes during training, while it costs more than the
    whole learnable network on the CPU.
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.store: OrderedDict[str, tuple[torch.Tensor, torch.Tensor]] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def get(self, key: str) -> tuple[torch.Tensor, torch.Tensor] | None:
        item = self.store.get(key)
        if item is None:
            self.misses += 1
            return None
        self.store.move_to_end(key)
        self.hits += 1
        return item

    def put(self, key: str, value: tuple[torch.Tensor, torch.Tensor]) -> None:
        self.store[key] = value
        self.store.move_to_end(key)
        while len(self.store) > self.capacity:
            self.store.popitem(last=False)


class OASISLitModule(pl.LightningModule):
    """Train the learnable core of OASIS-DC on a few labelled frames; evaluate with the KITTI devkit metrics.

    What follows the paper:

    * the objective, by default: masked L1 + L2 plus the variance-form scale-invariant log loss, both on depths
      divided by ``d_max``, summed 1:1 (:class:`~oasis_modules.DepthCompletionLoss` with ``d_max``; the knobs
      ``w_l1l2``, ``w_silog``, ``loss_normalised``, ``silog_variance_focus`` and ``silog_sqrt`` reach the metre /
      square-root form this package used before, a deviation);
    * training only on the few-shot subset, with a step budget that grows with the subset size (the paper: "from
      ~100 iterations for 1-shot up to 3,000 for 100-shot"; the configs set ``max_steps``);
    * the frozen prior: it has no parameters and no gradient reaches it during training.

    Our choices, where the paper gives nothing: AdamW with weight decay, the warm-up + cosine schedule, the learning
    rate, the batch size (in the configs), random crops (``train_crop``) and horizontal flips (``hflip``). They are
    measured in ``docs/results.md`` (the ablation and the shot sweep of ``benchmarks/bench_ablation.py``).

    The Poisson prior is training-free: during training it is computed once per frame (and per horizontal flip) and
    cached, so that the steps only run the residual head and the refiner.

    Args:
        model: the network; ``None`` builds ``OASISDC(d_max=d_max)``.
        d_max: largest depth in metres (80 for KITTI, 10 for NYUv2), used when ``model`` is ``None``.
        lr: peak learning rate of AdamW.
        weight_decay: AdamW weight decay.
        w_l1l2: weight of the L1 + L2 loss (the paper: 1).
        w_silog: weight of the scale-invariant log loss (the paper: 1).
        loss_normalised: compute the losses on depths divided by the model's ``d_max`` (the paper; the SI-log
            ``eps`` is then 1e-4 of ``d_max``); ``False`` computes them in metres (a deviation; ``eps`` 1e-3 m, the
            former default).
        silog_variance_focus: lambda of the SI-log loss (the paper: 1, fully scale-invariant).
        silog_sqrt: take the square root of the SI-log variance (a deviation; the paper has none).
        schedule: ``"onecycle"`` (warm-up then cosine decay), ``"cosine"`` or ``"constant"``.
        warmup_fraction: share of the steps spent warming up with ``"onecycle"``.
        hflip: randomly flip training frames left-right (the prior is flip-equivariant, so the cache stays exact).
        prior_cache: how many training frames' priors to keep, per orientation (0 disables the cache).
        train_crop: ``(height, width)`` of random training crops, taken after the prior of the whole frame was
            computed (so the crop sees the same prior as inference does); ``None`` trains on whole frames.
        train_residual: train the head's residual layer; ``False`` keeps it at its zero initialisation, so that
            ``D0 = P`` and only the features that guide the refiner are learned (what the recipe does with one
            labelled frame, where the residual overfits it: ``docs/results.md``). Our choice; the paper trains both.
        anchor_filter: give the model a :class:`~oasis_modules.TrustedAnchors` (KITTI's LiDAR geometry, the image cue on
            for a 1- or 3-channel image) if it has none, so that training, evaluation, prediction and the saved
            checkpoint drop the LiDAR points seen through foreground edges (``docs/anchors.md``; our addition, off by
            default as in the paper). A dataset can filter instead, with each frame's ``K``: ``dataset_args:
            {anchor_filter: true}``.
        bad_frames: what a training step does with a batch it cannot learn from (a frame the prior refuses, such
            as one with fewer than 2 LiDAR points; a non-finite loss; a non-finite gradient): ``"skip"`` (default)
            warns, naming the frames, and takes no optimiser step, so no weight is touched; after
            :data:`MAX_SKIPPED_IN_A_ROW` skipped steps in a row (a refused frame, a non-finite loss or a non-finite
            gradient alike) the run stops. ``"stop"`` raises at once, naming the frames. Validation and test always
            stop on a frame the model refuses, naming it.
        cuda_graph: on a GPU, predict through :class:`~oasis_modules.runner.FrameRunner` (the sync-free forward
            replayed as one CUDA graph per batch shape); ``False``: the eager forward. Training and validation are
            never captured.
        model_spec: the architecture as a dict (what :func:`model_spec` returns); it is saved with the
            hyper-parameters, so that ``load_from_checkpoint`` rebuilds a custom ``model`` without being given it.

    """

    def __init__(
        self,
        model: OASISDC | None = None,
        d_max: float = 80.0,
        lr: float = 2e-3,
        weight_decay: float = 1e-4,
        w_l1l2: float = 1.0,
        w_silog: float = 1.0,
        loss_normalised: bool = True,
        silog_variance_focus: float = 1.0,
        silog_sqrt: bool = False,
        schedule: Literal["onecycle", "cosine", "constant"] = "onecycle",
        warmup_fraction: float = 0.1,
        hflip: bool = True,
        prior_cache: int = 512,
        train_crop: tuple[int, int] | None = None,
        train_residual: bool = True,
        anchor_filter: bool = False,
        bad_frames: Literal["skip", "stop"] = "skip",
        cuda_graph: bool = True,
        model_spec: dict | None = None,
    ) -> None:
        super().__init__()
        if schedule not in _SCHEDULES:
            raise ValueError(f"schedule must be one of {_SCHEDULES}, got {schedule!r}.")
        if bad_frames not in _BAD_FRAMES:
            raise ValueError(f"bad_frames must be one of {_BAD_FRAMES}, got {bad_frames!r}.")
        if not 0 <= warmup_fraction < 1:
            raise ValueError(f"warmup_fraction must be in [0, 1), got {warmup_fraction!r}.")
        if not (isinstance(prior_cache, int) and prior_cache >= 0):
            raise ValueError(f"prior_cache must be a non-negative integer, got {prior_cache!r}.")
        if train_crop is not None and (len(train_crop) != 2 or min(train_crop) < 8):
            raise ValueError(f"train_crop must be (height, width) of at least 8 pixels each, got {train_crop!r}.")
        if model is None:
            model = build_model(model_spec) if model_spec is not None else OASISDC(d_max=d_max)
        if anchor_filter and model.anchor_filter is None:
            from oasis_modules import TrustedAnchors
            from oasis_modules._image_cue import IMAGE_CHANNELS

            model.anchor_filter = TrustedAnchors(use_image=model.head.in_image_channels in IMAGE_CHANNELS)
        self.save_hyperparameters(ignore=["model", "model_spec"])
        self.hparams["model_spec"] = model_spec_of(model)
        self.model = model
        self.criterion = DepthCompletionLoss(
            w_l1l2=w_l1l2,
            w_silog=w_silog,
            d_max=model.d_max if loss_normalised else None,
            variance_focus=silog_variance_focus,
            sqrt=silog_sqrt,
            eps=1e-4 if loss_normalised else 1e-3,
        )
        self._cache = _PriorCache(prior_cache)
        self._runner = None
        self._skipped_in_a_row = 0
        self._loss_ok = False  # set by training_step, read by on_before_optimizer_step
        self._step_frames: list = []
        if not train_residual:
            self.model.head.residual.requires_grad_(False)
        self.val_metrics = self._make_metrics()
        self.test_metrics = self._make_metrics()

    # ------------------------------------------------------------------------------------------------ metrics
    @staticmethod
    def _make_metrics() -> nn.ModuleDict:
        """Pixel-pooled RMSE / MAE (mm) and the KITTI devkit's per-image RMSE, MAE (mm), iRMSE, iMAE (1/km)."""
        return nn.ModuleDict(
            {
                "pooled_rmse_mm": PooledRMSE(unit="mm"),
                "pooled_mae_mm": PooledMAE(unit="mm"),
                # the refiner may return 0 depth; the devkit's inverse errors need a floor
                "kitti": KITTIMetrics(clamp_pred=MIN_DEPTH),
            }
        )

    # ------------------------------------------------------------------------------------------------ forward
    def forward(self, image: torch.Tensor, sparse: torch.Tensor, relative: torch.Tensor) -> OASISDCOutput:
        return self.model(image, sparse, relative)

    def _prior(self, batch: dict, flips: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The prior and guide of a (possibly flipped) training batch, from the cache where possible."""
        sparse, relative = batch["sparse"], _relative(batch)
        keys = batch.get("key")
        if self._cache.capacity == 0 or keys is None:
            with torch.no_grad():
                return self.model.compute_prior(sparse, relative)
        priors, guides, todo = [None] * len(keys), [None] * len(keys), []
        for i, key in enumerate(keys):
            flip = bool(flips[i]) if flips is not None else False
            item = self._cache.get(f"{key}|flip={flip}")
            if item is None:
                todo.append(i)
            else:
                priors[i], guides[i] = item
        if todo:
            idx = torch.tensor(todo, device=sparse.device)
            with torch.no_grad():
                p, g = self.model.compute_prior(sparse[idx], relative[idx])
            for j, i in enumerate(todo):
                flip = bool(flips[i]) if flips is not None else False
                priors[i], guides[i] = p[j : j + 1], g[j : j + 1]
                self._cache.put(f"{keys[i]}|flip={flip}", (priors[i], guides[i]))
        return torch.cat(priors), torch.cat(guides)

    @staticmethod
    def _flip(batch: dict, flips: torch.Tensor) -> dict:
        out = dict(batch)
        for name in ("image", "sparse", "relative", "gt"):
            if name in batch and isinstance(batch[name], torch.Tensor):
                x = batch[name]
                out[name] = torch.where(flips.view(-1, 1, 1, 1), x.flip(-1), x)
        return out

    @staticmethod
    def _random_crop(maps: dict[str, torch.Tensor], size) -> dict[str, torch.Tensor]:
        """The same random window of every map, drawn per sample (whole frames smaller than ``size`` stay whole)."""
        h, w = maps["image"].shape[-2:]
        ch, cw = min(int(size[0]), h), min(int(size[1]), w)
        b = maps["image"].shape[0]
        tops = torch.randint(0, h - ch + 1, (b,)).tolist()
        lefts = torch.randint(0, w - cw + 1, (b,)).tolist()
        windows = list(enumerate(zip(tops, lefts, strict=True)))
        return {k: torch.stack([v[i, :, t : t + ch, lf : lf + cw] for i, (t, lf) in windows]) for k, v in maps.items()}

    # ------------------------------------------------------------------------------------------------ steps
    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor | None:
        self._step_frames = _frame_names(batch)
        self._loss_ok = False
        _relative(batch)  # a dataset without relative maps stops the run here (it is no bad frame to skip)
        try:
            loss, terms = self._training_loss(batch)
        except ValueError as err:  # a frame the prior refuses: named, then skipped or stopped on (``bad_frames``)
            return self._bad_step(str(err))
        if not bool(torch.isfinite(loss)):
            return self._bad_step(f"the loss is {float(loss)}")
        self._loss_ok = True  # the run of skipped steps ends only once the optimiser step is taken, gradients checked
        bs = batch["image"].shape[0]
        self.log("train/loss", loss, prog_bar=True, batch_size=bs)
        if self._trainer is not None and self.trainer.optimizers:
            self.log("train/lr", self.trainer.optimizers[0].param_groups[0]["lr"], batch_size=bs)
        for name, value in terms.items():
            self.log(f"train/{name}", value, batch_size=bs)
        return loss

    def _training_loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        # the anchors the model uses, before the flip (the anchor filter's geometry is not mirror-symmetric)
        batch = {**batch, "sparse": self.model.filter_anchors(batch["sparse"], batch["image"])}
        flips = None
        if self.hparams.hflip:
            flips = torch.rand(batch["image"].shape[0], device=batch["image"].device) < 0.5
            batch = self._flip(batch, flips)
        prior, guide = self._prior(batch, flips)
        maps = {"image": batch["image"], "sparse": batch["sparse"], "gt": batch["gt"], "prior": prior, "guide": guide}
        if self.hparams.train_crop is not None:
            maps = self._random_crop(maps, self.hparams.train_crop)
        out = self.model.refine_prior(maps["image"], maps["sparse"], maps["prior"], maps["guide"])
        return self.criterion(out.depth, maps["gt"], return_terms=True)

    def _bad_step(self, why: str) -> None:
        """Skip this training step (no optimiser step) or stop, as ``bad_frames`` says; the message names the frames."""
        message = f"training step {self.global_step}, frame(s) {self._step_frames}: {why}"
        if self.hparams.get("bad_frames", "skip") == "stop":
            raise ValueError(f"{message} (bad_frames='stop'; bad_frames='skip' skips such steps)")
        self._skipped_in_a_row += 1
        if self._skipped_in_a_row >= MAX_SKIPPED_IN_A_ROW:
            raise RuntimeError(f"{self._skipped_in_a_row} training steps in a row were skipped, the last: {message}")
        warning = f"{message}; the step is skipped, no weight changes (bad_frames='skip')"
        warnings.warn(warning, RuntimeWarning, stacklevel=2)
        return None

    def on_before_optimizer_step(self, optimizer) -> None:
        """A non-finite gradient never reaches the weights: the step is dropped as a bad step (``bad_frames``).

        Lightning calls this hook after every training step, also one :meth:`training_step` skipped (no loss): that
        step was counted there. A step whose gradient is finite ends the run of skipped steps; one whose gradient is
        not counts towards :data:`MAX_SKIPPED_IN_A_ROW` like a skipped loss.
        """
        grads = [p.grad for p in self.model.parameters() if p.grad is not None]
        if not grads or bool(torch.stack([torch.isfinite(g).all() for g in grads]).all()):
            if self._loss_ok:  # an optimiser step is taken (a skipped loss has no gradient, and was counted)
                self._skipped_in_a_row = 0
            return
        for p in self.model.parameters():
            p.grad = None  # the optimiser skips parameters without a gradient: nothing moves
        self._bad_step("the gradient is not finite")

    def _evaluate(self, batch: dict, metrics: nn.ModuleDict, stage: str) -> OASISDCOutput:
        try:
            out = self.model(batch["image"], batch["sparse"], _relative(batch))
        except ValueError as err:
            raise ValueError(f"{stage}, frame(s) {_frame_names(batch)}: {err}") from err
        gt = batch["gt"]
        loss = self.criterion(out.depth, gt)
        bs = batch["image"].shape[0]
        self.log(f"{stage}/loss", loss, batch_size=bs, sync_dist=True)
        for metric in metrics.values():
            metric.update(out.depth, gt)
        return out

    def _log_metrics(self, metrics: nn.ModuleDict, stage: str) -> dict[str, float]:
        values: dict[str, torch.Tensor] = {}
        for name, metric in metrics.items():
            if getattr(metric, "_update_count", 1) == 0:
                continue
            result = metric.compute()
            if isinstance(result, dict):
                values.update({f"{stage}/{k}": v for k, v in result.items()})
            else:
                values[f"{stage}/{name}"] = result
            metric.reset()
        if values:
            self.log_dict({k: v.float() for k, v in values.items()}, prog_bar=stage == "val")
        return {k: float(v) for k, v in values.items()}

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._evaluate(batch, self.val_metrics, "val")

    def on_validation_epoch_end(self) -> None:
        self._log_metrics(self.val_metrics, "val")

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self._evaluate(batch, self.test_metrics, "test")

    def on_test_epoch_end(self) -> None:
        self._log_metrics(self.test_metrics, "test")

    def predict_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> dict:
        if self.hparams.get("cuda_graph", True) and batch["image"].device.type == "cuda":
            from oasis_modules.runner import FrameRunner

            if self._runner is None:  # one graph per batch shape; the last, smaller batch gets its own
                self._runner = FrameRunner(self.model, "cuda-graph")
            out = self._runner(batch["image"], batch["sparse"], _relative(batch))
        else:
            out = self.model(batch["image"], batch["sparse"], _relative(batch))
        return {"depth": out.depth, "prior": out.prior, "key": batch.get("key")}

    # ------------------------------------------------------------------------------------------------ optim
    def configure_optimizers(self):
        params = [p for p in self.model.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)
        if self.hparams.schedule == "constant":
            return opt
        total = int(self.trainer.estimated_stepping_batches) if self.trainer is not None else 1000
        total = max(total, 1) if math.isfinite(total) else 1000
        warmup = int(round(self.hparams.warmup_fraction * total)) if self.hparams.schedule == "onecycle" else 0
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: _warmup_cosine(step, warmup, total))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


_SHOWN_KEYS = 5  # keys named in a "does not fit" message


def _keys(keys: list[str], quote: bool = True) -> str:
    shown = ", ".join(map(repr, keys[:_SHOWN_KEYS]) if quote else keys[:_SHOWN_KEYS])
    return shown + (f" and {len(keys) - _SHOWN_KEYS} more" if len(keys) > _SHOWN_KEYS else "")


def _check_fit(module: nn.Module, state_dict: dict, source: str) -> None:
    """Refuse a state dict whose keys or shapes are not those of ``module``, naming the keys (nothing is loaded)."""
    expected = module.state_dict()
    missing = [k for k in expected if k not in state_dict]
    unexpected = [k for k in state_dict if k not in expected]
    shapes = [
        f"{k!r} (the checkpoint's {tuple(state_dict[k].shape)}, this model's {tuple(v.shape)})"
        for k, v in expected.items()
        if k in state_dict and tuple(state_dict[k].shape) != tuple(v.shape)
    ]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing key(s): {_keys(missing)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected key(s): {_keys(unexpected)}")
    if shapes:
        problems.append(f"{len(shapes)} tensor(s) of another shape: {_keys(shapes, quote=False)}")
    if problems:
        raise ValueError(f"{source} does not fit this oasis-dc: {'; '.join(problems)}.")


def _tensor_bad(t: torch.Tensor) -> str | None:
    """A short description of the non-finite values of a floating tensor, or None when all are finite."""
    if not t.is_floating_point() or t.numel() == 0:
        return None
    wide = t if t.element_size() > 1 else t.float()  # float8 lacks some kernels
    if bool(torch.isfinite(wide).all()):
        return None
    nan, inf = int(torch.isnan(wide).sum()), int(torch.isinf(wide).sum())
    return f"{t.numel()} values: " + ", ".join([f"{nan} NaN"] * bool(nan) + [f"{inf} inf"] * bool(inf))


def _float_bad(v: float) -> str | None:
    return None if math.isfinite(v) else f"the value {v!r}"


def _walk_bad(obj, where: str, bad: list[str], floats: bool) -> None:
    """Collect ``where`` names of non-finite tensors (and Python floats when ``floats``) inside ``obj``."""
    if isinstance(obj, torch.Tensor):
        why = _tensor_bad(obj)
    elif floats and isinstance(obj, float):
        why = _float_bad(obj)
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _walk_bad(v, f"{where}, {k}" if where else str(k), bad, floats)
        return
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _walk_bad(v, f"{where}[{i}]", bad, floats)
        return
    else:
        return
    if why is not None:
        bad.append(f"{where} ({why})")


def _check_training_state(ckpt: dict, source: str) -> None:
    """Refuse optimiser or scheduler states with a NaN or an inf, which a resumed step would write into the weights.

    Every floating tensor of ``optimizer_states`` (Adam's ``exp_avg``, ``exp_avg_sq``, ``step``, ...) and of
    ``lr_schedulers`` must be finite, and so must the numbers of the optimiser's ``param_groups`` (``lr``, ``betas``,
    ``eps``, ``weight_decay``). A scheduler's Python floats are not checked: ``ReduceLROnPlateau`` starts from
    ``best=inf``.
    """
    bad: list[str] = []
    optimizers = ckpt.get("optimizer_states")
    if isinstance(optimizers, (list, tuple)):
        for i, opt in enumerate(optimizers):
            if not isinstance(opt, dict):
                continue
            state = opt.get("state")
            if isinstance(state, dict):
                for param, entries in state.items():
                    _walk_bad(entries, f"optimizer_states[{i}] state of parameter {param}", bad, floats=False)
            groups = opt.get("param_groups")
            if isinstance(groups, (list, tuple)):
                for j, group in enumerate(groups):
                    if isinstance(group, dict):
                        group = {k: v for k, v in group.items() if k != "params"}
                    _walk_bad(group, f"optimizer_states[{i}] param_groups[{j}]", bad, floats=True)
    schedulers = ckpt.get("lr_schedulers")
    if isinstance(schedulers, (list, tuple)):
        for i, sched in enumerate(schedulers):
            _walk_bad(sched, f"lr_schedulers[{i}]", bad, floats=False)
    if bad:
        from oasis_modules.mde import CheckpointError

        more = f"; and {len(bad) - _SHOWN_KEYS} more" if len(bad) > _SHOWN_KEYS else ""
        shown = "; ".join(bad[:_SHOWN_KEYS]) + more
        raise CheckpointError(
            f"{source} is corrupt: its training state holds values that are not finite (expected finite optimiser "
            f"and scheduler state; a resumed step would write NaN into the weights): {shown}. The file is damaged or "
            "its run diverged; resume from an earlier checkpoint."
        )


def _read_checkpoint(path) -> tuple[Any, str]:
    """Read ``path`` as :func:`check_checkpoint` does (size first, weights only); the object and its ``source``."""
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist or is not a file.")
    from oasis_modules.mde.reading import _check_declared_size, _load_torch

    _check_declared_size(path)  # refuse an archive that would inflate to gigabytes, before reading it
    # weights_only: a pickle that wants code is refused, naming what it asked for
    return _load_torch(path), f"checkpoint {str(path)!r}"


def _check_read(ckpt: Any, source: str) -> OASISLitModule:
    """The checks of :func:`check_checkpoint` on a checkpoint already read; the module its weights were loaded into."""
    from oasis_modules.mde.reading import _check_finite

    hparams = ckpt.get("hyper_parameters") if isinstance(ckpt, dict) else None
    spec = hparams.get("model_spec") if isinstance(hparams, dict) else None
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt or not isinstance(spec, dict):
        found = sorted(ckpt)[:6] if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(
            f"{source} is not an OASIS-DC checkpoint from `oasis-dc fit` (expected 'state_dict' and "
            f"'hyper_parameters' with a 'model_spec'; found {found}). Depth Anything V2 weights are the monocular "
            "model: `oasis-dc complete --weights`, `oasis-dc precompute-mde --weights`."
        )
    state_dict = ckpt["state_dict"]
    if not isinstance(state_dict, dict):
        raise ValueError(f"{source}: its 'state_dict' must be a dict of tensors, got {type(state_dict).__name__}.")
    not_tensors = [str(k) for k, v in state_dict.items() if not isinstance(v, torch.Tensor)]
    if not_tensors:
        raise ValueError(f"{source}: its 'state_dict' holds {len(not_tensors)} entries that are not tensors: "
                         f"{_keys(not_tensors)}.")  # fmt: skip
    _check_finite(state_dict, source)  # NaN, inf or bit-flipped (beyond 1e10) weights, naming the keys
    _check_training_state(ckpt, source)  # NaN or inf in Adam's moments: a resumed step would poison the weights
    hparams = dict(hparams)
    try:
        import inspect

        known = set(inspect.signature(OASISLitModule.__init__).parameters) - {"self", "model", "model_spec"}
        # the CLI saves its own bookkeeping (``_instantiator``, ...) beside the module's arguments
        module = OASISLitModule(**{k: v for k, v in hparams.items() if k in known}, model_spec=spec)
    except (TypeError, ValueError, RuntimeError, KeyError) as err:
        first = str(err).strip().splitlines()[0]
        raise ValueError(f"{source} does not fit this oasis-dc: {first}") from None
    _check_fit(module, state_dict, source)
    try:
        module.load_state_dict(state_dict)
    except (TypeError, ValueError, RuntimeError, KeyError) as err:
        lines = [line.strip() for line in str(err).strip().splitlines() if line.strip()]
        detail = "; ".join(lines[1:4] if len(lines) > 1 else lines)  # past torch's "Error(s) in loading ..." line
        raise ValueError(f"{source} does not fit this oasis-dc: {detail}") from None
    return module


def _read_checked(path) -> tuple[dict, OASISLitModule]:
    """The checks of :func:`check_checkpoint`; returns the checkpoint and the module its weights were loaded into."""
    ckpt, source = _read_checkpoint(path)
    return ckpt, _check_read(ckpt, source)


def check_checkpoint(path) -> dict:
    """Check a checkpoint of ``oasis-dc fit`` as :func:`load_checkpoint` does; return it as read.

    For callers that hand the file to Lightning afterwards (``--ckpt_path``): every check of
    :func:`load_checkpoint` runs, in one read of the file, before anything else happens.

    * the file exists; its archive does not declare gigabytes (refused before it is inflated);
    * it is read with ``torch.load(weights_only=True)``: a pickle that asks for code is refused and nothing runs;
    * it is an OASIS-DC checkpoint (``state_dict``, ``hyper_parameters`` with a ``model_spec``), not a Depth
      Anything V2 state dict;
    * every weight is finite and within ±1e10 (a NaN, an inf, a bit flip in an exponent), naming the bad keys;
    * every floating tensor of the optimiser and scheduler states (Adam's ``exp_avg``, ...) and every number of the
      optimiser's ``param_groups`` is finite, naming the state key (a resumed step would write NaN into the weights);
    * the weights fit the architecture the checkpoint records: the missing, unexpected and reshaped keys are named.

    Args:
        path: the checkpoint file.

    Returns:
        The checkpoint dict (``state_dict``, ``hyper_parameters``, and Lightning's entries when it has them), its
        tensors on the CPU.

    Raises:
        FileNotFoundError: if ``path`` is not a file.
        ValueError: if any check fails (:class:`~oasis_modules.mde.CheckpointError`, a ``ValueError``, for an
            unreadable, unsafe, oversized or corrupt file); the message names the file.

    """
    return _read_checked(path)[0]


def load_checkpoint(path) -> OASISLitModule:
    """An :class:`OASISLitModule` from a checkpoint of ``oasis-dc fit``, in eval mode on the CPU.

    The file is read as the monocular weights are (:func:`~oasis_modules.mde.read_state_dict`'s reader):
    ``torch.load(weights_only=True)``, tensors and plain containers only, so a pickle that asks for anything else is
    refused and nothing in it runs; an archive that declares gigabytes is refused before it is inflated. The checks
    are those of :func:`check_checkpoint`: non-finite or bit-flipped weights, and a NaN or an inf in the optimiser
    or scheduler state (a damaged file, or a diverged run), are refused naming the keys, and weights that do not fit
    name the missing, unexpected or reshaped keys.

    Raises:
        FileNotFoundError: if ``path`` is not a file.
        ValueError: if it is not a readable torch file, or not an OASIS-DC checkpoint (a Depth Anything V2 checkpoint,
            say), or its weights are not finite or do not fit its architecture; the message names the file.

    """
    return _read_checked(path)[1].eval()
