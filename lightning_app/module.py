"""``OASISLitModule``: few-shot training, evaluation and prediction of :class:`~oasis_modules.OASISDC` in Lightning."""

from __future__ import annotations

import math
import warnings
from collections import OrderedDict
from typing import Literal

import lightning.pytorch as pl
import torch
from torch import nn

from lightning_app.spec import build_model, model_spec_of
from oasis_modules.alignment import MIN_DEPTH
from oasis_modules.losses import DepthCompletionLoss
from oasis_modules.metrics import KITTIMetrics, PooledMAE, PooledRMSE
from oasis_modules.oasisdc import OASISDC, OASISDCOutput

__all__ = ["MAX_SKIPPED_IN_A_ROW", "OASISLitModule"]

_SCHEDULES = ("onecycle", "cosine", "constant")
_BAD_FRAMES = ("skip", "stop")
MAX_SKIPPED_IN_A_ROW = 10
"""With ``bad_frames="skip"``, a run stops after this many training steps in a row were skipped: the data or the
settings are broken, not one frame."""


def _relative(batch: dict) -> torch.Tensor:
    """The batch's relative maps; ``ValueError`` naming the frames when the dataset gave none."""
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
      ``w_l1l2``, ``w_silog``, ``loss_normalised``, ``silog_variance_focus`` and ``silog_sqrt`` reach a metre /
      square-root form, a deviation);
    * training only on the few-shot subset, with a step budget that grows with the subset size (the paper: "from
      ~100 iterations for 1-shot up to 3,000 for 100-shot"; the configs set ``max_steps``);
    * the frozen prior: it has no parameters and no gradient reaches it during training.

    Our choices, where the paper gives nothing: AdamW with weight decay, the warm-up + cosine schedule, the learning
    rate, the batch size (in the configs), random crops (``train_crop``) and horizontal flips (``hflip``). They are
    measured in ``docs/results/index.md`` (the ablation and the shot sweep of ``benchmarks/bench_ablation.py``).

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
            ``eps`` is then 1e-4 of ``d_max``); ``False`` computes them in metres (a deviation; ``eps`` 1e-3 m).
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
            labelled frame, where the residual overfits it: ``docs/results/index.md``). Our choice; the paper trains
            both.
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
        model_spec: the architecture as a dict (what :func:`~lightning_app.spec.model_spec_of` returns); it is saved
            with the hyper-parameters, so that ``load_from_checkpoint`` rebuilds a custom ``model`` without being given
            it.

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
