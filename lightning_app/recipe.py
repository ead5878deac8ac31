"""The few-shot fine-tuning recipe of the demo and the benchmarks, in one place.

:func:`finetune` trains an :class:`~oasis_modules.OASISDC` (a fresh default one, or the one given) on a few-shot
subset of a dataset with :class:`~lightning_app.module.OASISLitModule` and
:class:`~lightning_app.datamodule.DepthCompletionDataModule`, on the CPU, and returns it in eval mode. The subset
is drawn with the seed; with more than one shot, 30 % of it is held out and the checkpoint with the lowest RMSE on
those frames is kept (the paper's protocol: model selection on held-out subset frames only, never on the evaluation
split); a 1-shot run keeps its last step.

What the recipe fixes and why (our choices: the paper gives no optimiser, schedule, crop or batch) is in
``docs/training.md``; the measured effect of each choice is in ``docs/results/index.md``.
"""

from __future__ import annotations

import time
from pathlib import Path

__all__ = ["RECIPE_STEPS", "RECIPE_TRAIN_RESIDUAL", "finetune", "recipe_steps", "recipe_trains_residual"]

RECIPE_STEPS = {1: 300, 10: 600, 100: 1500}
"""Training steps per subset size (the paper: "from ~100 iterations for 1-shot up to 3,000" for 100-shot; ours are
set by measurement on the CPU budget, ``docs/results/index.md``)."""

RECIPE_TRAIN_RESIDUAL = {1: False, 10: True, 100: True}
"""Whether the head's residual layer is trained (``OASISLitModule(train_residual=...)``): with one labelled frame it
overfits that frame (``docs/results/index.md``), so a 1-shot run learns only the features that guide the refiner."""


def _regime(table: dict, shots: int):
    return table[max([s for s in table if s <= shots] or [1])]


def recipe_steps(shots: int) -> int:
    """The step budget for ``shots`` frames: the table's value, or the nearest smaller size's."""
    return _regime(RECIPE_STEPS, shots)


def recipe_trains_residual(shots: int) -> bool:
    """Whether a ``shots``-frame run trains the residual layer: the table's value, or the nearest smaller size's."""
    return _regime(RECIPE_TRAIN_RESIDUAL, shots)


def finetune(
    shots: int,
    dataset_args: dict,
    seed: int,
    workdir: Path,
    *,
    steps: int | None = None,
    crop: tuple[int, int] = (96, 192),
    batch_size: int = 2,
    lr: float = 5e-3,
    gradient_clip: float | None = 1.0,
    model=None,
    select: bool = True,
    validations: int = 4,
    module_args: dict | None = None,
):
    """Fine-tune on ``shots`` frames of the synthetic dataset ``dataset_args``; return ``(model, seconds)``.

    Args:
        shots: labelled frames in the subset.
        dataset_args: keyword arguments of :class:`~oasis_modules.synthetic.SyntheticDepthCompletion` (its
            training split is the pool the subset is drawn from).
        seed: seeds the subset, the initialisation and the run.
        workdir: where the subset list and the selection checkpoints go.
        steps: training steps (default :func:`recipe_steps`).
        crop: ``(height, width)`` of the random training crops.
        batch_size: crops per step.
        lr: peak learning rate.
        gradient_clip: clip the gradient norm to this value (``None``: no clipping).
        model: the :class:`~oasis_modules.OASISDC` to train (default: a fresh ``OASISDC(d_max)``).
        select: with more than one shot, keep the checkpoint best on the held-out subset frames.
        validations: how many times the held-out frames are scored during a run (with ``select``).
        module_args: further keyword arguments of :class:`~lightning_app.module.OASISLitModule` (by default
            ``train_residual`` is :func:`recipe_trains_residual`).

    Returns:
        The trained model in eval mode, and the wall time of the fit in seconds.

    """
    import lightning.pytorch as pl

    from lightning_app.checkpoint_io import AtomicCheckpointIO, read_checkpoint
    from lightning_app.datamodule import DepthCompletionDataModule
    from lightning_app.module import OASISLitModule
    from oasis_modules import OASISDC
    from oasis_modules.synthetic import SYNTHETIC_D_MAX

    steps = recipe_steps(shots) if steps is None else int(steps)
    d_max = SYNTHETIC_D_MAX[dataset_args.get("kind", "street")]
    workdir = Path(workdir)
    pl.seed_everything(seed, verbose=False)
    select = select and shots > 1
    per_epoch = max(steps // max(validations, 1), 1) if select else max(steps // 4, 1)
    data = DepthCompletionDataModule(
        "synthetic",
        dataset_args=dataset_args,
        shots=shots,
        subset_seed=seed,
        subset_dir=str(workdir / "subsets"),
        batch_size=batch_size,
        steps_per_epoch=per_epoch,
    )
    model = OASISDC(d_max=d_max) if model is None else model
    module_args = {"train_residual": recipe_trains_residual(shots), **(module_args or {})}
    module = OASISLitModule(model=model, d_max=d_max, train_crop=tuple(crop), lr=lr, **module_args)
    callbacks = []
    if select:
        callbacks.append(
            pl.callbacks.ModelCheckpoint(
                dirpath=str(workdir / "checkpoints"), monitor="val/rmse_mm", mode="min", save_top_k=1, save_last=False
            )
        )
    trainer = pl.Trainer(
        plugins=[AtomicCheckpointIO()],  # the selection checkpoints: a full disk never leaves half a file
        max_steps=steps,
        max_epochs=-1,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=select,
        callbacks=callbacks,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=None if select else 0,
        num_sanity_val_steps=0,
        gradient_clip_val=gradient_clip,
        default_root_dir=str(workdir),
    )
    t0 = time.perf_counter()
    trainer.fit(module, data)
    seconds = time.perf_counter() - t0
    if select and callbacks[0].best_model_path:  # read as every checkpoint is: sizes first, weights only
        module.load_state_dict(read_checkpoint(callbacks[0].best_model_path)["state_dict"])
    return module.model.eval(), seconds
